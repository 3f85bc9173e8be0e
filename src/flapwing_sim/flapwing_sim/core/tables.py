"""Settled wing loads tabulated over flap phase and frequency (for the virtual rig).

The virtual rig needs the loads the wings put on the load cell as a function of the flap phase
at whatever frequency the emulated motor turns (``flapwing_rig.devices.load_model``
``TableLoadModel.from_core`` samples this table). :func:`load_table` runs the model to a settled
state at a list of frequencies (one batched run) and keeps each settled cycle as a truncated
Fourier series in the flap phase, so :meth:`LoadTable.at` evaluates the band-limited
interpolant at any phase (exact for the harmonics kept) and interpolates linearly in
frequency. For a live, transient-aware alternative use
:class:`~flapwing_sim.core.live.WingSimulation` with ``set_phase``.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import NamedTuple

import numpy as np
from numpy.typing import ArrayLike, NDArray

from flapwing_sim.core.params import ModelParams
from flapwing_sim.core.simulation import run_batch
from flapwing_sim.core.solver import steps_per_cycle

__all__ = ['LoadTable', 'TableLoads', 'load_table']

FloatArray = NDArray[np.float64]
_SIGNALS = ('thrust', 'lift', 'hinge_moment', 'power', 'flap_angle', 'tip_twist')


class TableLoads(NamedTuple):
    """Loads from a :class:`LoadTable` (vehicle totals, SI; arrays broadcast from the inputs).

    Attributes:
        thrust: F_X [N].
        lift: F_Z [N].
        hinge_moment: Hinge moment [N m].
        power: Mechanical power [W].
        flap_angle: gamma [rad].
        tip_twist: Tip twist [rad].
    """

    thrust: FloatArray
    lift: FloatArray
    hinge_moment: FloatArray
    power: FloatArray
    flap_angle: FloatArray
    tip_twist: FloatArray


@dataclass(frozen=True, eq=False)
class LoadTable:
    """Settled cycle loads over (frequency, flap phase).

    Attributes:
        params: Base parameters used (frequency replaced per row; steps per cycle set to the
            largest any row needs, so all rows share one sample count).
        frequencies: Row frequencies [Hz], ascending, shape (F,).
        coefficients: Complex Fourier coefficients c_k per signal, shape (6, F, K): a signal
            is sum_k Re(c_k e^{i k theta}) (c_0 the mean, c_k = 2 X_k for k >= 1); signal
            order as the fields of :class:`TableLoads`.
        settled: Whether each row's run settled, shape (F,).
        mean_thrust: Cycle-mean thrust per row [N], shape (F,).
        cycles_run: Cycles each row's run completed, shape (F,).
        errors: Per row, None or why its run stopped (e.g. divergence; ``CaseResult.error``).
    """

    params: ModelParams
    frequencies: FloatArray
    coefficients: NDArray[np.complex128]
    settled: NDArray[np.bool_]
    mean_thrust: FloatArray
    cycles_run: NDArray[np.int64] = field(default_factory=lambda: np.zeros(0, dtype=np.int64))
    errors: tuple[str | None, ...] = ()

    def at(self, frequency: ArrayLike, phase: ArrayLike) -> TableLoads:
        """Loads at a flap frequency and phase.

        Args:
            frequency: f [Hz]; clamped to the table range, linear between rows.
            phase: Flap phase theta [rad] (any real value; periodic).

        Returns:
            The interpolated loads.
        """
        f = np.clip(np.asarray(frequency, dtype=float), self.frequencies[0], self.frequencies[-1])
        theta = np.asarray(phase, dtype=float)
        f, theta = np.broadcast_arrays(f, theta)
        k = np.arange(self.coefficients.shape[-1])
        basis = np.exp(1j * theta[..., None] * k)  # (..., K)
        values = np.real(np.einsum('sfk,...k->s...f', self.coefficients, basis))  # (6, ..., F)
        if self.frequencies.size == 1:
            out = values[..., 0]
        else:
            j = np.clip(np.searchsorted(self.frequencies, f, side='right') - 1, 0,
                        self.frequencies.size - 2)  # fmt: skip
            f0 = self.frequencies[j]
            f1 = self.frequencies[j + 1]
            w = (f - f0) / (f1 - f0)
            v0 = np.take_along_axis(values, j[None, ..., None], axis=-1)[..., 0]
            v1 = np.take_along_axis(values, (j + 1)[None, ..., None], axis=-1)[..., 0]
            out = v0 + w * (v1 - v0)
        return TableLoads(*(np.asarray(out[i]) for i in range(len(_SIGNALS))))


def load_table(
    params: ModelParams, frequencies: Sequence[float], *, harmonics: int | None = None
) -> LoadTable:
    """Run the model to settled state at each frequency and tabulate the loads over phase.

    Args:
        params: Base case (all but the frequency).
        frequencies: Frequencies [Hz] (sorted ascending internally, at least one).
        harmonics: Harmonics kept (default: all that the samples resolve, S/2 - 1).

    Returns:
        The table.

    Raises:
        ParameterError: Invalid frequency.
        ValueError: No frequency given.
    """
    freqs = np.sort(np.asarray(frequencies, dtype=float))
    if freqs.size == 0:
        msg = 'load_table needs at least one frequency'
        raise ValueError(msg)
    # One sample count for all rows (the largest any frequency needs), so that every row keeps
    # the same harmonics and reproduces its samples exactly.
    steps = max(steps_per_cycle(params.with_values({'kinematics.frequency': float(f)}))
                for f in freqs)  # fmt: skip
    base = params.with_values({'numerics.steps_per_cycle': steps})
    results = run_batch({'kinematics.frequency': freqs}, base=base)
    rows = []
    for r in results:
        w = r.waveform
        spec = np.stack([np.fft.rfft(getattr(w, name)) / w.phase.size for name in _SIGNALS])
        spec[:, 1:] *= 2.0
        if w.phase.size % 2 == 0:
            spec[:, -1] /= 2.0  # the Nyquist bin is not doubled
        rows.append(spec)
    # A row the step guard refined has more samples (and bins) than the others: keep the
    # harmonics every row resolves.
    k_max = min(row.shape[1] for row in rows)
    if harmonics is not None:
        k_max = min(k_max, harmonics + 1)
    coef = np.stack([row[:, :k_max] for row in rows], axis=1)  # (6, F, K)
    return LoadTable(
        params=base,
        frequencies=freqs,
        coefficients=coef,
        settled=np.asarray([r.settled for r in results]),
        mean_thrust=np.asarray([r.metrics.mean_thrust for r in results]),
        cycles_run=np.asarray([r.cycles_run for r in results], dtype=np.int64),
        errors=tuple(r.error for r in results),
    )
