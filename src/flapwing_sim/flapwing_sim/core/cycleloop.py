"""Run control, progress and records of the compiled cycle loop (:func:`cycles_kernel`).

:func:`flapwing_sim.core.simulation.run` and :func:`~flapwing_sim.core.simulation.run_batch`
advance whole cycles in one kernel call (:meth:`TorsionSolver.advance_cycles`): per cycle the
steps, the settle test (:class:`flapwing_sim.core.metrics.SettleTracker` rule on the
fingerprint of :func:`~flapwing_sim.core.metrics.settle_quantities`) and the step guard
(:mod:`flapwing_sim.core.stepguard`) run in compiled code; only the cycles that are returned
get their full metrics, in numpy, afterwards. :class:`CycleLoop` holds what the kernel reads
and writes.
"""

from __future__ import annotations

import functools
import math

import numpy as np
from numpy.typing import NDArray

from flapwing_sim.core.kernel import CYCLE_FCTRL, CYCLE_ICTRL, RUNNING
from flapwing_sim.core.metrics import _ABS_TOL, HARMONICS
from flapwing_sim.core.params import ModelParams
from flapwing_sim.core.stepguard import (
    _AMPLITUDE_FLOOR,
    EARLY_FRACTION,
    FINAL_FRACTION,
    FIRST_CYCLE,
)

__all__ = ['SETTLE_SAMPLES', 'CycleLoop']

FloatArray = NDArray[np.float64]

# Samples per cycle used by the settle test (every stride-th step): the test compares
# waveforms between cycles, so it needs repeatability, not resolution; 16 samples carry
# harmonics 0..6 and halve the output work of batch runs.
SETTLE_SAMPLES = 16


@functools.lru_cache(maxsize=16)
def _tables(spc: int) -> tuple[NDArray[np.int64], NDArray[np.complex128], FloatArray, FloatArray]:
    """Settle rows, settle basis (Q, 7) and DFT tables (S/2, S) of the step guard."""
    divisors = [d for d in range(1, spc + 1) if spc % d == 0 and spc // d >= SETTLE_SAMPLES]
    stride = max(divisors, default=1)
    rows = np.arange(0, spc, stride, dtype=np.int64)
    q = rows.size
    k = np.arange(HARMONICS + 1, dtype=float)
    basis = np.ascontiguousarray(np.exp(-1j * (2.0 * math.pi * np.arange(q) / q)[:, None] * k) / q)
    kk = np.arange(1, spc // 2 + 1, dtype=float)[:, None]
    jj = np.arange(spc, dtype=float)[None, :]
    arg = 2.0 * math.pi * ((kk * jj) % spc) / spc
    tables = (rows, basis, np.ascontiguousarray(np.cos(arg)), np.ascontiguousarray(np.sin(arg)))
    for t in tables:
        t.setflags(write=False)
    return tables


class CycleLoop:
    """Arrays of one compiled cycle loop over a batch of cases sharing run control.

    Args:
        first: Parameters of the first case (run control: ``numerics``).
        cases: Number of cases C.
        modes: Number of modes m.
        nodes: Number of span nodes N.
        spc: Steps per cycle S.
        cycles: Fixed number of cycles, or None (until settled or ``max_cycles``).
        final_level: No further refinement: spurious cycles are failures (stepguard).
        keep_all: Record every cycle of a call (single runs) or only the last one.
        full: Evaluate all outputs of the recorded rows in the kernel.
        with_aoa: With ``full``: also the angle of attack.
    """

    def __init__(
        self,
        first: ModelParams,
        cases: int,
        modes: int,
        nodes: int,
        spc: int,
        cycles: int | None,
        final_level: bool,
        *,
        keep_all: bool,
        full: bool,
        with_aoa: bool,
    ) -> None:
        num = first.numerics
        ictrl = {
            'fixed_cycles': 0 if cycles is None else max(int(cycles), 1),
            'max_cycles': num.max_cycles,
            'min_cycles': num.min_cycles,
            'settle_cycles': num.settle_cycles,
            'first_cycle': FIRST_CYCLE,
            'final_level': int(final_level),
            'first_high_harmonic': max(spc // 4 - 1, 0) + 1,
        }
        fctrl = {
            'tolerance': num.settle_tolerance,
            'abs_tol': _ABS_TOL,
            'early_fraction': EARLY_FRACTION,
            'final_fraction': FINAL_FRACTION,
            'amplitude_floor': _AMPLITUDE_FLOOR,
        }
        self.ictrl = np.asarray([ictrl[k] for k in CYCLE_ICTRL], dtype=np.int64)
        self.fctrl = np.asarray([fctrl[k] for k in CYCLE_FCTRL], dtype=float)
        self.spc = spc
        self.cases = cases
        self.modes = modes
        self.nodes = nodes
        self.keep_all = keep_all
        self.full = full
        self.with_aoa = with_aoa
        self.count = np.zeros(cases, dtype=np.int64)
        self.streak = np.zeros(cases, dtype=np.int64)
        self.prev = np.full((cases, 3, HARMONICS + 1), np.nan + 0j)
        self.status = np.full(cases, RUNNING, dtype=np.int64)
        self.sub_rows, self.basis, self.band_cos, self.band_sin = _tables(spc)
        self.allocate(1)

    def allocate(self, limit: int) -> None:
        """Fresh record/output arrays for up to ``limit`` cycles per kernel call."""
        rows = self.spc * (limit if self.keep_all else 1)
        c, m, n = self.cases, self.modes, self.nodes
        self.limit = limit
        self.rec_state = np.empty((rows, c, 2 * m))
        self.rec_force = np.empty((rows, c, m))
        self.rec_phase = np.empty((rows, c))
        self.rec_time = np.empty((rows, c))
        out_rows = rows if self.full else 0
        self.flap = np.empty((out_rows, c, 3))
        self.fields = np.empty((out_rows, c, 4, n))
        self.loads = np.empty((out_rows, c, 5))
        self.flags = np.zeros((limit if self.keep_all else 1, c), dtype=np.bool_)
