"""Adapter: tabulate settled cycles of the flapwing_sim model core for the virtual rig.

One batched :class:`flapwing_sim.core.solver.TorsionSolver` integrates every frequency of the grid
at once, with the same number of steps per cycle for all cases (each case's step is its own
period / steps), cycle after cycle until the cycle-mean thrust and the thrust amplitude of every
case change by less than ``settle_tol`` between two cycles. The last cycle's vehicle-total thrust,
lift and mechanical power, recorded at equally spaced flap phases, are resampled onto the table's
phase grid.

The 0 Hz row is zero: a static stand has no airflow without flapping, whatever the model's forward
speed (the paper's bench speed was an induced-flow tuning parameter, Sec. 7).

Assumed core API (flapwing_sim.core, as of this writing): ``params.load_params(path, overrides)``
-> ``ModelParams`` with ``with_values({'kinematics.frequency': f})`` and ``to_flat()``;
``solver.TorsionSolver(cases)`` with ``advance(steps, h, record)``, ``outputs(state, force, phase,
time, with_aoa)`` returning ``.loads.{thrust, lift, power}`` and ``finite()``;
``solver.StateRecord(capacity, cases, modes)``; ``solver.steps_per_cycle(params)``.
"""

from __future__ import annotations

import hashlib
import json
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from flapwing_rig.devices.load_model import FloatArray, TableLoadModel
from flapwing_rig.errors import ConfigError

__all__ = ['DEFAULT_FREQUENCIES_HZ', 'table_from_core']

DEFAULT_FREQUENCIES_HZ: tuple[float, ...] = tuple(float(f) for f in np.arange(0.0, 12.01, 0.5))
"""0-12 Hz in 0.5 Hz steps: the paper's Table 1 range (0-10 Hz) plus the virtual motor's limit."""


def table_from_core(
    params: Any = None,
    *,
    overrides: Mapping[str, object] | None = None,
    frequencies_hz: Sequence[float] = DEFAULT_FREQUENCIES_HZ,
    n_phase: int = 128,
    settle_tol: float = 1e-3,
    max_cycles: int = 40,
    cache: str | Path | None = None,
) -> TableLoadModel:
    """Tabulate settled cycles of the model core on a frequency grid.

    Args:
        params: ``flapwing_sim.core.params.ModelParams`` (None: the core's defaults, which equal
            its ``config/reference_vehicle.yaml``).
        overrides: Dotted parameter overrides (e.g. ``{'flight.forward_speed': 3.0}``).
        frequencies_hz: Increasing frequency grid [Hz], >= 0.
        n_phase: Phase samples per cycle in the table.
        settle_tol: Settling tolerance on the cycle-to-cycle change of mean thrust and thrust
            amplitude, relative to the thrust amplitude.
        max_cycles: Give up settling after this many cycles (the last cycle is used anyway and
            the table's ``source`` says so).
        cache: Optional ``.npz`` path: reused when it was made from the same inputs.

    Returns:
        The table (``source`` names the inputs and the cycles needed).

    Raises:
        ConfigError: A bad grid, or a case that diverged.
    """
    from flapwing_sim.core.params import ModelParams, load_params
    from flapwing_sim.core.solver import StateRecord, TorsionSolver, steps_per_cycle

    base: ModelParams = params if params is not None else load_params()
    if overrides:
        base = base.with_values(overrides)
    grid = np.asarray(frequencies_hz, dtype=float)
    if grid.ndim != 1 or grid.size < 1 or np.any(np.diff(grid) <= 0) or grid[0] < 0:
        msg = f'frequencies_hz={frequencies_hz!r} must be an increasing grid >= 0'
        raise ConfigError(msg)
    key = _cache_key(base.to_flat(), grid, n_phase, settle_tol, max_cycles)
    if cache is not None and Path(cache).is_file():
        cached = TableLoadModel.load(cache)
        if cached.source.startswith(key):
            return cached

    flapping = grid[grid > 0]
    thrust = np.zeros((grid.size, n_phase))
    lift = np.zeros((grid.size, n_phase))
    power = np.zeros((grid.size, n_phase))
    note = 'no flapping frequencies'
    if flapping.size:
        cases = [base.with_values({'kinematics.frequency': float(f)}) for f in flapping]
        solver = TorsionSolver(cases)
        steps = max(steps_per_cycle(c) for c in cases)
        h = (1.0 / flapping / steps).reshape(-1, 1)
        record = StateRecord(steps, len(cases), solver.modes)
        previous: FloatArray | None = None
        cycles = 0
        settled = False
        while cycles < max_cycles:
            record.clear()
            solver.advance(steps, h, record)
            cycles += 1
            if not np.all(solver.finite()):
                bad = flapping[~solver.finite()]
                msg = f'model core diverged at f = {bad.tolist()} Hz (check the parameters)'
                raise ConfigError(msg)
            out = solver.outputs(
                record.state[:steps],
                record.force[:steps],
                record.phase[:steps],
                record.time[:steps],
                with_aoa=False,
            )
            loads = out.loads
            t = np.asarray(loads.thrust)  # (steps, cases)
            metrics = np.stack([t.mean(axis=0), np.ptp(t, axis=0)])
            if previous is not None:
                scale = np.maximum(metrics[1], 1e-9)
                change = np.max(np.abs(metrics - previous) / scale)
                if change < settle_tol:
                    settled = True
                    break
            previous = metrics
        phase = np.mod(record.phase[:steps], 2.0 * np.pi)  # (steps, cases)
        target = np.arange(n_phase) * (2.0 * np.pi / n_phase)
        rows = np.flatnonzero(grid > 0)
        for j, row in enumerate(rows):
            order = np.argsort(phase[:, j])
            ph = phase[order, j]
            for dest, series in (
                (thrust, loads.thrust),
                (lift, loads.lift),
                (power, loads.power),
            ):
                values = np.asarray(series)[order, j]
                dest[row] = np.interp(target, ph, values, period=2.0 * np.pi)
        note = (
            f'{"settled" if settled else "NOT settled"} after {cycles} cycles, {steps} steps/cycle'
        )
    source = f'{key} flapwing_sim core, {note}'
    table = TableLoadModel(grid, thrust, lift, power, source)
    if cache is not None:
        table.save(cache)
    return table


def _cache_key(
    flat: Mapping[str, object], grid: FloatArray, n_phase: int, tol: float, cycles: int
) -> str:
    inputs = {
        'params': {k: str(v) for k, v in flat.items()},
        'grid': grid.tolist(),
        'n': n_phase,
        'tol': tol,
        'max_cycles': cycles,
    }
    text = json.dumps(inputs, sort_keys=True)
    return 'core:' + hashlib.sha256(text.encode()).hexdigest()[:16]
