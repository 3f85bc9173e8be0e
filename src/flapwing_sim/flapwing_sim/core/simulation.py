"""Running the model offline: a single-case run and batched runs.

Both use one engine, :class:`~flapwing_sim.core.solver.TorsionSolver` and its compiled cycle
loop, so a case run alone and the same case inside a batch follow the same arithmetic (the
live stepping object, :class:`~flapwing_sim.core.live.WingSimulation`, uses it too).

* :func:`run` -- one case until settled (or a fixed number of cycles), with time series and
  per-cycle metrics (:class:`RunResult`).
* :func:`run_batch` -- many cases: per-case summary of the last cycle and its waveform over
  the flap phase (:class:`CaseResult`).

Time stepping uses ``steps_per_cycle`` steps per cycle (raised where the explicit strip terms
need it, :func:`~flapwing_sim.core.solver.steps_per_cycle`), i.e. each case has its own time
step; cycle boundaries fall on steps. :func:`run` and :func:`run_batch` check every cycle with
the step guard (:mod:`flapwing_sim.core.stepguard`) and run a case again with twice the steps
when it finds a spurious step-scale oscillation or a state that became non-finite. Runs record
the state before each step, so cycle k holds the samples at theta = 2 pi (k + i/S),
i = 0..S-1.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any, NamedTuple

import numpy as np
from numpy.typing import ArrayLike, NDArray

from flapwing_sim.core.cycleloop import CycleLoop
from flapwing_sim.core.kernel import DIVERGED, DONE, FAILED, RUNNING, SPURIOUS
from flapwing_sim.core.loads import WingLoads
from flapwing_sim.core.metrics import (
    CycleMetrics,
    cycle_arrays,
    metrics_from_columns,
)
from flapwing_sim.core.params import ModelParams
from flapwing_sim.core.solver import (
    SolverOutputs,
    TorsionSolver,
    cycle_period,
    grid_for,
    steps_per_cycle,
)
from flapwing_sim.core.stepguard import (
    CHECK_MAX_CYCLES,
    MAX_REFINE,
    STEP_TOLERANCE,
    check_quantities,
    diverged_message,
    spurious_message,
    step_deviation,
    unconverged_message,
)
from flapwing_sim.errors import ParameterError, SolverError

__all__ = [
    'CaseResult',
    'CycleWaveform',
    'RunResult',
    'run',
    'run_batch',
]

FloatArray = NDArray[np.float64]
TWO_PI = 2.0 * math.pi


# ------------------------------------------------------------------------------ batch engine
@dataclass(frozen=True, eq=False)
class CycleWaveform:
    """One cycle of a case sampled uniformly in flap phase (vehicle totals, SI).

    Attributes:
        phase: theta mod 2 pi of each sample [rad], shape (S,), from 0.
        flap_angle: gamma [rad], (S,).
        flap_rate: gamma_dot [rad/s], (S,).
        thrust: F_X [N], (S,).
        lift: F_Z [N], (S,).
        hinge_moment: Hinge moment [N m], (S,).
        power: Mechanical power [W], (S,).
        tip_twist: Tip twist [rad], (S,).
        mid_twist: Twist at b/4 [rad], (S,).
    """

    phase: FloatArray
    flap_angle: FloatArray
    flap_rate: FloatArray
    thrust: FloatArray
    lift: FloatArray
    hinge_moment: FloatArray
    power: FloatArray
    tip_twist: FloatArray
    mid_twist: FloatArray


@dataclass(frozen=True, eq=False)
class CaseResult:
    """Summary of one case of :func:`run_batch`.

    Attributes:
        params: The case parameters.
        metrics: Metrics of the last completed cycle (``metrics.settled`` as below).
        settled: The settle test passed at the last cycle.
        cycles_run: Completed cycles.
        steps_per_cycle: Time steps per cycle used.
        waveform: The last cycle over the flap phase.
        error: None, or why the case stopped (e.g. divergence).
    """

    params: ModelParams
    metrics: CycleMetrics
    settled: bool
    cycles_run: int
    steps_per_cycle: int
    waveform: CycleWaveform
    error: str | None = None


@dataclass(frozen=True, eq=False)
class RunResult:
    """Time series and per-cycle metrics of one case (:func:`run`).

    Series have one row per time step (S = steps per cycle rows per cycle); loads are vehicle
    totals (both wings), SI.

    Attributes:
        params: Case parameters.
        steps_per_cycle: Samples (= time steps) per cycle.
        time: t [s], shape (rows,).
        phase: Unwrapped flap phase [rad], (rows,).
        flap_angle: gamma [rad], (rows,).
        flap_rate: gamma_dot [rad/s], (rows,).
        span_stations: y [m], (N,).
        twist: phi [rad], (rows, N).
        twist_rate: phi_t [rad/s], (rows, N).
        angle_of_attack: alpha [rad], (rows, N).
        thrust: F_X [N], (rows,).
        thrust_inertial: Inertial part of F_X [N], (rows,).
        lift: F_Z [N], (rows,).
        hinge_moment: Hinge moment [N m], (rows,).
        power: Mechanical power [W], (rows,).
        cycles: Metrics of every completed cycle (computed at the first access and kept: most
            callers want the series, and the metrics cost more than the run itself).
        settled: The settle test passed at the last cycle.
        cycle_count: Number of completed cycles.
        metrics_source: Computes ``cycles`` (None: no cycles).
    """

    params: ModelParams
    steps_per_cycle: int
    time: FloatArray
    phase: FloatArray
    flap_angle: FloatArray
    flap_rate: FloatArray
    span_stations: FloatArray
    twist: FloatArray
    twist_rate: FloatArray
    angle_of_attack: FloatArray
    thrust: FloatArray
    thrust_inertial: FloatArray
    lift: FloatArray
    hinge_moment: FloatArray
    power: FloatArray
    settled: bool = False
    cycle_count: int = 0
    metrics_source: Callable[[], tuple[CycleMetrics, ...]] | None = field(default=None, repr=False)

    @functools.cached_property
    def cycles(self) -> tuple[CycleMetrics, ...]:
        """Metrics of every completed cycle (see the class docstring)."""
        return self.metrics_source() if self.metrics_source is not None else ()

    @property
    def cycles_run(self) -> int:
        """Number of completed cycles."""
        return self.cycle_count

    @property
    def final(self) -> CycleMetrics:
        """Metrics of the last cycle."""
        return self.cycles[-1]

    def cycle_rows(self, k: int) -> slice:
        """Rows of cycle k in the series (negative k counts from the end)."""
        if k < 0:
            k += self.cycles_run
        s = self.steps_per_cycle
        return slice(k * s, (k + 1) * s)


def _group_key(p: ModelParams, level: int = 0) -> tuple[object, ...]:
    n = p.numerics
    return (
        id(grid_for(p)),
        steps_per_cycle(p) << level,
        n.max_cycles,
        n.min_cycles,
        n.settle_tolerance,
        n.settle_cycles,
    )


def _waveform(outs: SolverOutputs, mid: FloatArray, i: int, spc: int) -> CycleWaveform:
    loads = outs.loads
    return CycleWaveform(
        phase=TWO_PI * np.arange(spc) / spc,
        flap_angle=outs.flap_angle[:, i].copy(),
        flap_rate=outs.flap_rate[:, i].copy(),
        thrust=loads.thrust[:, i].copy(),
        lift=loads.lift[:, i].copy(),
        hinge_moment=loads.hinge_moment[:, i].copy(),
        power=loads.power[:, i].copy(),
        tip_twist=outs.twist[:, i, -1].copy(),
        mid_twist=mid[:, i].copy(),
    )


def _cycle_metrics(
    outs: SolverOutputs,
    mid: FloatArray,
    columns: NDArray[np.intp],
    cycle_index: NDArray[np.intp],
    settled: NDArray[np.bool_],
    cases: Sequence[ModelParams],
) -> list[CycleMetrics]:
    """Full metrics for selected columns of stacked cycle outputs (one column per cycle/case).

    ``outs`` arrays are (S, columns); ``cycle_index``, ``settled`` and ``cases`` are per
    selected column.
    """
    spc = outs.time.shape[0]
    base = TWO_PI * np.arange(spc) / spc
    loads = outs.loads
    phase = TWO_PI * cycle_index[:, None] + base[None, :]
    arrays = cycle_arrays(
        phase,
        outs.flap_angle[:, columns].T,
        loads.thrust[:, columns].T,
        loads.thrust_inertial[:, columns].T,
        loads.lift[:, columns].T,
        loads.power[:, columns].T,
        loads.hinge_moment[:, columns].T,
        outs.twist[:, columns, -1].T,
        mid[:, columns].T,
        uniform=True,
    )
    start = outs.time[0, columns].tolist()
    return metrics_from_columns(
        arrays,
        cycle_index=cycle_index.tolist(),
        start_time=start,
        end_time=[t + cycle_period(p) for t, p in zip(start, cases, strict=True)],
        samples=spc,
        params=cases,
        settled=settled.tolist(),
    )


@dataclass(frozen=True, eq=False)
class _LazyCycles:
    """Per-cycle metrics of one run, computed when called (picklable, unlike a closure)."""

    outs: SolverOutputs  # (S, cycles) arrays
    mid: FloatArray  # mid-span twist, (S, cycles)
    settled: NDArray[np.bool_]  # settle test per cycle, (cycles,)
    params: ModelParams

    def __call__(self) -> tuple[CycleMetrics, ...]:
        n = int(self.settled.size)
        index = np.arange(n)
        return tuple(
            _cycle_metrics(self.outs, self.mid, index, index, self.settled, [self.params] * n)
        )


class _Finished(NamedTuple):
    local: int
    metrics: CycleMetrics | None
    waveform: CycleWaveform | None
    cycles: int
    settled: bool
    error: str | None
    refine: bool = False  # the step guard or the step check asks for twice the steps


def _simulate_group(
    cases: list[ModelParams],
    cycles: int | None,
    level: int = 0,
) -> list[_Finished]:
    """Run cases sharing one grid and run control to completion.

    All cycles of every case run in one compiled call (:meth:`TorsionSolver.advance_cycles`:
    steps, settle fingerprint at ``SETTLE_SAMPLES`` phases, step guard); full metrics are
    computed from the last cycle of each case afterwards. The settle decisions are those of a
    single run of the same case.

    ``level`` runs at ``2**level`` times the automatic steps per cycle. The step guard
    (:mod:`flapwing_sim.core.stepguard`) checks every cycle of every case, and every settled
    case passes the step check (:func:`_step_check`); a case that fails either
    finishes at once with ``refine=True`` and no metrics, for the caller to run again with
    twice the steps.
    """
    solver = TorsionSolver(cases)
    first = cases[0]
    spc = steps_per_cycle(first) << level
    n = len(cases)
    h = np.asarray([[cycle_period(p) / spc] for p in cases])
    total = max(int(cycles), 1) if cycles is not None else first.numerics.max_cycles
    loop = CycleLoop(first, n, solver.modes, solver.grid.nodes, spc, cycles,
                     level >= MAX_REFINE, keep_all=False, full=False, with_aoa=False)  # fmt: skip
    loop.allocate(total)
    solver.advance_cycles(spc, h, loop, total)
    status = loop.status
    count = loop.count
    settled = loop.flags[0].copy()
    # A spurious cycle, or a state that became non-finite before the last level, is a step
    # too long: the case runs again with twice the steps.
    again = (status == SPURIOUS) | ((status == DIVERGED) & (level < MAX_REFINE))
    finished = [
        _Finished(int(i), None, None, int(count[i]), False, None, True)
        for i in np.flatnonzero(again)
    ]
    cols = np.flatnonzero(~again)
    if not cols.size:
        return finished
    outs = solver.outputs(loop.rec_state[:, cols], loop.rec_force[:, cols],
                          loop.rec_phase[:, cols], loop.rec_time[:, cols], with_aoa=False,
                          cases=cols)  # fmt: skip
    mid = outs.twist @ solver.grid.mid_row
    metrics = _cycle_metrics(
        outs, mid, np.arange(cols.size), count[cols] - 1, settled[cols], [cases[i] for i in cols]
    )
    # settled runs (not fixed-cycle ones) must pass the step check (stepguard)
    checked = [
        j for j, i in enumerate(cols) if cycles is None and status[i] == DONE and settled[i]
    ]
    deviation = _step_check(
        solver, spc, h, cols[checked],
        check_quantities(outs.loads.thrust[:, checked], outs.loads.power[:, checked],
                         outs.twist[:, checked, -1]),
    )  # fmt: skip
    for j, i in enumerate(cols):
        error = None
        dev = deviation.get(int(i), 0.0)
        if dev > STEP_TOLERANCE and level < MAX_REFINE:
            finished.append(_Finished(int(i), None, None, int(count[i]), False, None, True))
            continue
        if math.isnan(dev):
            settled[i] = False
        elif dev > STEP_TOLERANCE:
            error = unconverged_message(cases[i], spc, dev)
            settled[i] = False
        elif status[i] == DIVERGED:
            error = diverged_message(cases[i], spc, int(count[i]) - 1)
        elif status[i] == FAILED:
            error = spurious_message(cases[i], spc)
        m = metrics[j]
        finished.append(
            _Finished(
                int(i),
                m if settled[i] == m.settled else dataclasses.replace(m, settled=False),
                _waveform(outs, mid, j, spc),
                int(count[i]),
                bool(settled[i]),
                error,
            )
        )
    return finished


def _step_check(
    solver: TorsionSolver,
    spc: int,
    h: FloatArray,
    cases: NDArray[np.intp],
    settled: FloatArray,
) -> dict[int, float]:
    """Estimated deviation of settled cycles from a 4x finer step (:mod:`.stepguard`).

    ``solver`` holds every case at the end of its run (``spc`` steps of ``h`` [s], (C, 1));
    ``cases`` are the indices to check and ``settled`` the
    :func:`~flapwing_sim.core.stepguard.check_quantities` of their settled cycles, (k, 5).
    Each continues with twice the steps until settled again; a deviation between half and all
    of :data:`~flapwing_sim.core.stepguard.STEP_TOLERANCE` is decided by a further
    continuation with four times the steps. The other cases do not move.

    Returns:
        ``{case index: stepguard.step_deviation}`` against the finest continuation run; NaN
        when a continuation did not settle within ``CHECK_MAX_CYCLES`` (or diverged, or the
        step guard flagged it): the finer step has no settled cycle near this one, so the case
        is reported not settled rather than refined (soft wings at high frequency, whose
        coarse-step cycle is a product of the backward-Euler damping).
    """
    result: dict[int, float] = {}
    reference = dict(zip(cases.tolist(), settled, strict=True))
    params = solver.cases
    pending = cases
    for factor in (2, 4):
        if not pending.size:
            break
        loop = CycleLoop(params[0], solver.n_cases, solver.modes, solver.grid.nodes,
                         factor * spc, None, False, keep_all=False, full=False,
                         with_aoa=False)  # fmt: skip
        loop.status[:] = DONE
        loop.status[pending] = RUNNING
        loop.allocate(CHECK_MAX_CYCLES)
        solver.advance_cycles(factor * spc, h / factor, loop, CHECK_MAX_CYCLES)
        outs = solver.outputs(loop.rec_state[:, pending], loop.rec_force[:, pending],
                              loop.rec_phase[:, pending], loop.rec_time[:, pending],
                              with_aoa=False, cases=pending)  # fmt: skip
        finer = check_quantities(outs.loads.thrust, outs.loads.power, outs.twist[:, :, -1])
        ok = (loop.status[pending] == DONE) & loop.flags[0, pending]
        ref = np.stack([reference[i] for i in pending.tolist()])
        dev = np.where(ok, step_deviation(ref, finer), np.nan)
        result.update(zip(pending.tolist(), dev.tolist(), strict=True))
        pending = pending[(dev > 0.5 * STEP_TOLERANCE) & (dev <= STEP_TOLERANCE)]
    return result


def _expand_cases(
    cases: Sequence[ModelParams] | Mapping[str, ArrayLike], base: ModelParams | None
) -> list[ModelParams]:
    if isinstance(cases, Mapping):
        root = base if base is not None else ModelParams()
        columns = {k: np.atleast_1d(np.asarray(v)) for k, v in cases.items()}
        sizes = {c.size for c in columns.values()}
        if len(sizes) > 1:
            msg = f'run_batch: value arrays have different lengths {sorted(sizes)}'
            raise ParameterError(msg)
        count = sizes.pop() if sizes else 0
        return [
            root.with_values({k: c[i].item() for k, c in columns.items()}) for i in range(count)
        ]
    return list(cases)


def run_batch(
    cases: Sequence[ModelParams] | Mapping[str, ArrayLike],
    *,
    base: ModelParams | None = None,
    cycles: int | None = None,
    progress: Callable[[int, int], None] | None = None,
    batch_size: int = 256,
) -> list[CaseResult]:
    """Run many cases vectorised; each to settled (or max cycles), or for ``cycles`` cycles.

    Cases are grouped by geometry, span resolution, steps per cycle and run-control numerics;
    each group advances as one batch (the same solver a single case uses), and cases leave the
    batch as they finish.

    Args:
        cases: A list of parameters, or ``{dotted key: values}`` (equal-length arrays) applied
            case by case to ``base``.
        base: Parameters the key/value form modifies (default: the reference vehicle).
        cycles: Run exactly this many cycles instead of stopping when settled.
        progress: Called as ``progress(done, total)`` after each batch of finished cases.
        batch_size: Largest number of cases advanced together. Per-step work is vectorised
            over the batch; beyond a few hundred cases the arrays leave the CPU caches and the
            throughput per case drops, so larger groups run as several batches.

    Returns:
        One :class:`CaseResult` per case, in input order.

    Raises:
        ParameterError: Invalid case values.
    """
    params = _expand_cases(cases, base)
    results: list[CaseResult | None] = [None] * len(params)
    total = len(params)
    count = 0
    pending = list(range(len(params)))
    level = 0
    # Cases the step guard or the step check flags run again with twice the steps
    # (stepguard.MAX_REFINE times).
    while pending:
        groups: dict[tuple[object, ...], list[int]] = {}
        for i in pending:
            groups.setdefault(_group_key(params[i], level), []).append(i)
        chunks = [
            indices[i : i + max(1, batch_size)]
            for indices in groups.values()
            for i in range(0, len(indices), max(1, batch_size))
        ]
        pending = []
        for indices in chunks:
            members = [params[i] for i in indices]
            spc = steps_per_cycle(members[0]) << level
            for f in _simulate_group(members, cycles, level=level):
                idx = indices[f.local]
                if f.refine or f.metrics is None or f.waveform is None:
                    pending.append(idx)
                    continue
                results[idx] = CaseResult(
                    params=params[idx],
                    metrics=f.metrics,
                    settled=f.settled,
                    cycles_run=f.cycles,
                    steps_per_cycle=spc,
                    waveform=f.waveform,
                    error=f.error,
                )
                count += 1
            if progress is not None:
                progress(count, total)
        pending.sort()
        level += 1
    return [r for r in results if r is not None]


def run(params: ModelParams, cycles: int | None = None, *, with_aoa: bool = True) -> RunResult:
    """Run one case with full time series.

    Args:
        params: Case parameters.
        cycles: Run exactly this many cycles; None runs until settled (at least
            ``numerics.min_cycles``, at most ``numerics.max_cycles``).
        with_aoa: Record the spanwise angle of attack.

    Returns:
        Series and per-cycle metrics.

    Raises:
        SolverError: The state became non-finite, the step guard found a spurious
            oscillation that refinement did not remove, or the settled cycle still fails the
            step check at the last refinement (:mod:`flapwing_sim.core.stepguard`).
    """
    level = 0
    while True:
        status, count, spc, parts, solver, h = _single_cycles(params, cycles, with_aoa, level)
        if status == SPURIOUS or (status == DIVERGED and level < MAX_REFINE):
            # The step guard rejected the run, or the state became non-finite: again from
            # t = 0 with twice the steps per cycle.
            level += 1
            continue
        if status == DIVERGED:
            raise SolverError(diverged_message(params, spc, count - 1))
        if status == FAILED:
            raise SolverError(spurious_message(params, spc))
        result = _assemble(params, spc, count, parts, with_aoa)
        if cycles is not None or not result.settled:
            return result
        last = result.cycle_rows(-1)
        quantities = check_quantities(result.thrust[last, None], result.power[last, None],
                                      result.twist[last, -1:])  # fmt: skip
        dev = _step_check(solver, spc, h, np.zeros(1, dtype=np.intp), quantities)[0]
        if dev <= STEP_TOLERANCE:
            return result
        if math.isnan(dev):  # no settled cycle with a finer step: not settled
            *rest, flags = parts[-1]
            parts[-1] = (*rest, np.concatenate([flags[:-1], [False]]))
            return _assemble(params, spc, count, parts, with_aoa)
        if level >= MAX_REFINE:
            raise SolverError(unconverged_message(params, spc, dev))
        # The step check rejected the settled cycle: again with twice the steps.
        level += 1


def _assemble(
    params: ModelParams,
    spc: int,
    count: int,
    parts: list[tuple[NDArray[Any], ...]],
    with_aoa: bool,
) -> RunResult:
    """The :class:`RunResult` of one case from the arrays of its kernel calls."""

    def cat(i: int) -> NDArray[Any]:
        return parts[0][i] if len(parts) == 1 else np.concatenate([p[i] for p in parts])

    time_, phase, flap, fields, loads, flags = (cat(i) for i in range(6))

    def cycle_major(x: FloatArray) -> FloatArray:
        """(rows, ...) -> (S, cycles, ...), contiguous."""
        return np.ascontiguousarray(np.swapaxes(x.reshape(count, spc, *x.shape[1:]), 0, 1))

    # Every cycle as one column: (S, cycles) arrays, metrics for all cycles in one call.
    by_cycle = SolverOutputs(
        time=cycle_major(time_),
        phase=cycle_major(phase),
        flap_angle=cycle_major(flap[:, 0]),
        flap_rate=cycle_major(flap[:, 1]),
        flap_acceleration=cycle_major(flap[:, 2]),
        twist=cycle_major(fields[:, 0, :]),
        twist_rate=np.empty((0,)),
        twist_acceleration=np.empty((0,)),
        angle_of_attack=np.empty((0,)),
        loads=WingLoads(*(cycle_major(loads[:, i]) for i in range(len(WingLoads._fields)))),
    )
    mid = by_cycle.twist @ grid_for(params).mid_row
    metrics = _LazyCycles(by_cycle, mid, flags.astype(bool), params)

    def series(x: FloatArray) -> FloatArray:
        return np.ascontiguousarray(x)

    aoa = series(fields[:, 3, :]) if with_aoa else np.empty((0, 0))
    return RunResult(
        params=params,
        steps_per_cycle=spc,
        time=series(time_),
        phase=series(phase),
        flap_angle=series(flap[:, 0]),
        flap_rate=series(flap[:, 1]),
        span_stations=grid_for(params).y,
        twist=series(fields[:, 0, :]),
        twist_rate=series(fields[:, 1, :]),
        angle_of_attack=aoa,
        thrust=series(loads[:, 0]),
        thrust_inertial=series(loads[:, 1]),
        lift=series(loads[:, 2]),
        hinge_moment=series(loads[:, 3]),
        power=series(loads[:, 4]),
        settled=bool(flags[-1]),
        cycle_count=count,
        metrics_source=metrics,
    )


def _single_cycles(
    params: ModelParams, cycles: int | None, with_aoa: bool, level: int
) -> tuple[int, int, int, list[tuple[NDArray[Any], ...]], TorsionSolver, FloatArray]:
    """One case in the compiled cycle loop (every cycle recorded with its outputs).

    Returns:
        ``(status, cycles run, steps per cycle, parts, solver, h)``: kernel status
        (:data:`~flapwing_sim.core.kernel.DONE` etc.), per kernel call the arrays
        ``(time (R,), phase (R,), flap (R, 3), fields (R, 4, N), loads (R, 5), flags (K,))``,
        and the solver at the end of the run with its step h [s], (1, 1).
    """
    solver = TorsionSolver([params])
    spc = steps_per_cycle(params) << level
    h = np.asarray([[cycle_period(params) / spc]])
    total = max(int(cycles), 1) if cycles is not None else params.numerics.max_cycles
    loop = CycleLoop(params, 1, solver.modes, solver.grid.nodes, spc, cycles, level >= MAX_REFINE,
                     keep_all=True, full=True, with_aoa=with_aoa)  # fmt: skip
    parts: list[tuple[NDArray[Any], ...]] = []
    chunk = 64
    while True:
        before = int(loop.count[0])
        limit = max(1, min(chunk, total - before))
        loop.allocate(limit)
        solver.advance_cycles(spc, h, loop, limit)
        ran = int(loop.count[0]) - before
        r = ran * spc
        parts.append((loop.rec_time[:r, 0], loop.rec_phase[:r, 0], loop.flap[:r, 0],
                      loop.fields[:r, 0], loop.loads[:r, 0], loop.flags[:ran, 0]))  # fmt: skip
        if loop.status[0] != RUNNING:
            return int(loop.status[0]), int(loop.count[0]), spc, parts, solver, h
        chunk *= 2
