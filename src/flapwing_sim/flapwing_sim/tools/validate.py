"""``validate``: compare a recorded bench run with the model, offline, and write a report.

Usage::

    validate BAG [--out DIR] [--params FILE] [--set KEY=VALUE ...] [--json] [--no-trim]
    ros2 run flapwing_sim validate BAG ...          # the same; no ROS install is needed

What it does (the paper's Section 7 as a daily check):

1. Reads ``rig/wrench`` (bench thrust ``force.x`` and lift ``force.z``), ``rig/flap_state``
   (frequency, flap phase), and when present ``sim/wrench`` and ``sim/twist`` with rosbags
   (:mod:`flapwing_sim.bagio`). Topics are matched by their relative name under any namespace
   (``--namespace`` picks one when several are recorded).
2. Segments the run into steady frequency steps from the recorded flapping frequency
   (:func:`segment_steps`): one step for a steady run, several for a frequency sweep.
3. Without simulated topics it runs the model itself: the settled cycle at each step's
   frequency (:func:`flapwing_sim.core.trim.model_simulator`), read at the recorded flap phase,
   so the simulation follows the bench's kinematics sample by sample.
4. Per step: the time shift of the bench (cross-correlation, sub-sample;
   ``measured(t + shift) ≈ simulated(t)``, the paper's "shifted over time to match the phase"),
   window metrics and per-cycle metrics (:mod:`flapwing_sim.core.compare`).
5. Trims the forward speed (Section 7: "the main parameter that was tuned was the forward
   velocity"): per step by fitting the waveform (:func:`~flapwing_sim.core.trim.trim_waveform`),
   and over a sweep by fitting the mean thrust against frequency
   (:func:`~flapwing_sim.core.trim.trim_mean_thrust`, Fig. 8).
6. Writes ``report.json`` (stable keys, see :data:`SCHEMA`), ``report.md`` and PNG figures:
   lift and thrust overlays (Figs. 16-17 style), mean thrust against frequency (Fig. 8 style,
   sweeps only) and per-cycle errors (:mod:`flapwing_sim.tools.validate_report`).

Exit status: 0 on success, 1 when the bag cannot be validated (unreadable, no bench loads, no
steady step), 2 on invalid arguments.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from flapwing_sim.bagio import BagReadError, StampedFields, bag_topics, find_topic, read_fields
from flapwing_sim.core.compare import (
    DEFAULT_MAX_GAP_PERIODS,
    LoadSeries,
    WindowComparison,
    compare_cycles,
    compare_window,
    gap_free_span,
    summarise_cycles,
)
from flapwing_sim.core.identify import Identification, IdentifyError, IdentifyOptions, StepData
from flapwing_sim.core.params import ModelParams, load_params
from flapwing_sim.core.pipeline import (
    Step,
    distinct_frequencies,
    identify_run,
    segment_steps,
    step_data,
)
from flapwing_sim.core.signals import (
    SignalError,
    cycle_edges_from_frequency,
    cycle_edges_from_phase,
)
from flapwing_sim.core.trim import (
    SCAN_SPEEDS_TABLE1,
    CachedModel,
    TrimError,
    TrimResult,
    Waveform,
    model_simulator,
    trim_mean_thrust,
    trim_waveform,
)
from flapwing_sim.errors import ParameterError

__all__ = [
    'SCHEMA',
    'BagData',
    'Step',
    'StepResult',
    'Validation',
    'ValidationError',
    'ValidationOptions',
    'load_bag',
    'main',
    'segment_steps',
    'validate_bag',
]

FloatArray = NDArray[np.float64]
Curve = tuple[FloatArray, FloatArray, NDArray[np.bool_]]
TWO_PI = 2.0 * math.pi

#: Identifier of the report.json layout; bump on an incompatible change of keys.
SCHEMA = 'flapwing.validation/1'

#: Relative topic names (architecture.md, "The graph").
RIG_WRENCH, RIG_FLAP, SIM_WRENCH, SIM_TWIST, RIG_POWER = (
    'rig/wrench',
    'rig/flap_state',
    'sim/wrench',
    'sim/twist',
    'rig/power',
)
WRENCH_FIELDS = ('wrench.force.x', 'wrench.force.z')
FLAP_FIELDS = ('frequency', 'flap_phase', 'flap_angle')
POWER_FIELDS = ('electrical',)
TWIST_FIELDS = ('flap_frequency', 'flap_phase')

#: Units of the per-step keys of report.json (written into the report itself).
STEP_UNITS = {
    'start': 's',
    'end': 's',
    'frequency': 'Hz',
    'frequency_std': 'Hz',
    'cycles': '-',
    'samples': '-',
    'measured_mean_thrust': 'N',
    'measured_mean_thrust_std': 'N',
    'simulated_mean_thrust': 'N',
    'measured_mean_lift': 'N',
    'simulated_mean_lift': 'N',
    'thrust_rmse': 'N',
    'thrust_nrmse': '-',
    'thrust_correlation': '-',
    'lift_rmse': 'N',
    'lift_nrmse': '-',
    'lift_correlation': '-',
    'thrust_phase_2f_difference': 'rad',
    'lift_phase_f_difference': 'rad',
    'time_shift': 's',
    'time_shift_stderr': 's',
    'trimmed_forward_speed': 'm/s',
    'trimmed_forward_speed_stderr': 'm/s',
}


class ValidationError(RuntimeError):
    """Raised when a bag cannot be validated (no bench loads, no frequency, no steady step)."""


# --------------------------------------------------------------------------------------------
# Options and bag contents
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class ValidationOptions:
    """How :func:`validate_bag` segments, compares and trims.

    Attributes:
        namespace: Namespace of the recorded topics (None: match the relative names anywhere).
        rel_tol: A step's frequency stays within ``max(rel_tol f, abs_tol)`` of its mean [-].
        abs_tol: Absolute floor of that tolerance [Hz] (tachometer resolution at low f).
        skip_cycles: Cycles dropped at the start of each step (transient after a change) [-].
        min_cycles: Fewest cycles a step must keep after ``skip_cycles`` [-].
        trim: Identify the wing and the bench jointly over all steady steps
            (:mod:`flapwing_sim.core.identify`).
        per_step_trim: Also run the per-step waveform fits and the mean-thrust fit over a
            sweep of the first round (reported as per-step fits, not as the identification).
        identify: Run the joint identification when ``trim`` (False: the first round's
            per-step fits alone, the baseline of benchmarks/validate_speed.py).
        trim_max_cycles: Cycles from the middle of a step used for its waveform trim [-]
            (model runs, not samples, dominate the cost; more cycles mainly add correlated
            residuals).
        plot_cycles: Cycles shown in the lift and thrust overlays [-].
        figure_frequency: The overlays show the step nearest this frequency [Hz] (the paper's
            Figs. 16-17 are at 5 Hz).
        figures: Write PNG figures.
    """

    namespace: str | None = None
    rel_tol: float = 0.02
    abs_tol: float = 0.05
    skip_cycles: float = 3.0
    min_cycles: float = 5.0
    trim: bool = True
    per_step_trim: bool = False
    identify: bool = True
    trim_max_cycles: float = 20.0
    plot_cycles: float = 4.0
    figure_frequency: float = 5.0
    figures: bool = True

    def __post_init__(self) -> None:
        checks = (
            ('rel_tol', self.rel_tol, 0.0, 0.5),
            ('abs_tol', self.abs_tol, 0.0, 10.0),
            ('skip_cycles', self.skip_cycles, 0.0, 1e6),
            ('min_cycles', self.min_cycles, 1.0, 1e6),
            ('trim_max_cycles', self.trim_max_cycles, 1.0, 1e6),
            ('plot_cycles', self.plot_cycles, 0.5, 100.0),
            ('figure_frequency', self.figure_frequency, 0.0, 1e3),
        )
        for name, value, lo, hi in checks:
            if not (math.isfinite(value) and lo <= value <= hi):
                msg = f'{name} = {value!r} is outside its valid range [{lo:g}, {hi:g}]'
                raise ValueError(msg)


@dataclass(frozen=True, eq=False)
class PhaseTrack:
    """A recorded flapping frequency and unwrapped phase.

    Attributes:
        t: Stamps [s] (bag origin), shape (n,), strictly increasing.
        frequency: Flapping frequency [Hz], shape (n,).
        phase: Unwrapped flap phase θ [rad], shape (n,) (integrated from the frequency when
            the recorded phase carries no information).
        topic: Source topic.
        angle: Flap angle [rad], shape (n,), when recorded.
    """

    t: FloatArray
    frequency: FloatArray
    phase: FloatArray
    topic: str
    angle: FloatArray | None = None

    def phase_at(self, t: FloatArray) -> FloatArray:
        """Unwrapped phase [rad] at times ``t`` [s] (linear interpolation)."""
        return np.asarray(np.interp(t, self.t, self.phase))


@dataclass(frozen=True, eq=False)
class BagData:
    """What the validation reads from a bag (stamps relative to ``origin_ns``).

    Attributes:
        path: The bag.
        measured: Bench loads from ``rig/wrench``.
        simulated: Model loads from ``sim/wrench`` (None when not recorded).
        rig_phase: Frequency and phase from ``rig/flap_state`` (None when not recorded).
        sim_phase: Frequency and phase from ``sim/twist`` (None when not recorded).
        topics: Role -> topic name of what was read.
        origin_ns: Time origin of all stamps [ns since the epoch].
        messages: Messages read.
        power: Electrical power ``(t [s], P [W])`` from ``rig/power`` (None when not recorded).
    """

    path: Path
    measured: LoadSeries
    simulated: LoadSeries | None
    rig_phase: PhaseTrack | None
    sim_phase: PhaseTrack | None
    topics: Mapping[str, str]
    origin_ns: int
    messages: int
    power: tuple[FloatArray, FloatArray] | None = None

    @property
    def frequency_track(self) -> PhaseTrack:
        """The bench's frequency and phase; the simulator's when the rig's was not recorded."""
        track = self.rig_phase or self.sim_phase
        if track is None:  # load_bag refuses such bags; kept for the type checker
            msg = f'{self.path}: no rig/flap_state or sim/twist: the flapping frequency is unknown'
            raise ValidationError(msg)
        return track


def _increasing(t: FloatArray, *cols: FloatArray) -> tuple[FloatArray, ...]:
    """Sort by stamp and keep finite rows with strictly increasing stamps."""
    order = np.argsort(t, kind='stable')
    t = t[order]
    cs = [c[order] for c in cols]
    keep = np.isfinite(t)
    for c in cs:
        keep &= np.isfinite(c)
    t = t[keep]
    cs = [c[keep] for c in cs]
    if t.size:
        newer = np.concatenate([[True], np.diff(t) > 0.0])
        t = t[newer]
        cs = [c[newer] for c in cs]
    return (t, *cs)


def _loads(data: StampedFields) -> LoadSeries | None:
    t, fx, fz = _increasing(data.stamp, data[WRENCH_FIELDS[0]], data[WRENCH_FIELDS[1]])
    if t.size < 2:
        return None
    return LoadSeries(t, fx, fz)


def _phase_track(
    data: StampedFields, f_name: str, phase_name: str, angle_name: str | None = None
) -> PhaseTrack | None:
    if angle_name is not None:
        t, f, ph, angle = _increasing(data.stamp, data[f_name], data[phase_name], data[angle_name])
    else:
        t, f, ph = _increasing(data.stamp, data[f_name], data[phase_name])
        angle = None
    if t.size < 2:
        return None
    if np.ptp(ph) > 0.0:
        theta = np.unwrap(ph)
    else:
        # No phase recorded (e.g. a tachometer-only rig): integrate the frequency.
        theta = np.concatenate([[0.0], np.cumsum(TWO_PI * 0.5 * (f[1:] + f[:-1]) * np.diff(t))])
    if angle is not None and not np.ptp(angle) > 0.0:
        angle = None
    return PhaseTrack(t, f, theta, data.topic, angle)


def load_bag(
    bag: Path | str,
    *,
    namespace: str | None = None,
    progress: Callable[[int, int], None] | None = None,
) -> BagData:
    """Read the topics the validation needs from a bag.

    Args:
        bag: Bag directory (or one storage file).
        namespace: Namespace of the topics; None matches ``*/rig/wrench`` etc. anywhere.
        progress: ``progress(read, total)`` messages callback.

    Returns:
        The bag's bench loads, optional simulated loads, frequency and phase.

    Raises:
        BagReadError: Unreadable bag or ambiguous topics.
        ValidationError: No bench loads, or no topic gives the flapping frequency.
    """
    path = Path(bag)
    topics = bag_topics(path)
    names = {
        role: find_topic(topics, role, namespace)
        for role in (RIG_WRENCH, RIG_FLAP, SIM_WRENCH, SIM_TWIST, RIG_POWER)
    }
    if names[RIG_WRENCH] is None:
        msg = f'{path}: no {RIG_WRENCH} topic (bench loads) to validate; topics: {sorted(topics)}'
        raise ValidationError(msg)
    if names[RIG_FLAP] is None and names[SIM_TWIST] is None:
        msg = (
            f'{path}: neither {RIG_FLAP} nor {SIM_TWIST} is recorded, so the flapping '
            f'frequency is unknown; topics: {sorted(topics)}'
        )
        raise ValidationError(msg)
    fields_of: dict[str, tuple[str, ...]] = {RIG_WRENCH: WRENCH_FIELDS, SIM_WRENCH: WRENCH_FIELDS}
    fields_of |= {RIG_FLAP: FLAP_FIELDS, SIM_TWIST: TWIST_FIELDS, RIG_POWER: POWER_FIELDS}
    wanted = {name: fields_of[role] for role, name in names.items() if name is not None}
    data = read_fields(path, wanted, progress=progress)
    measured = _loads(data[str(names[RIG_WRENCH])])
    if measured is None:
        msg = f'{path}: {names[RIG_WRENCH]} holds fewer than 2 usable samples'
        raise ValidationError(msg)
    sim_w, rig_f, sim_t = names[SIM_WRENCH], names[RIG_FLAP], names[SIM_TWIST]
    simulated = _loads(data[sim_w]) if sim_w else None
    rig = _phase_track(data[rig_f], *FLAP_FIELDS) if rig_f else None
    power = None
    if names[RIG_POWER] is not None:
        pw = data[str(names[RIG_POWER])]
        p_t, p_w = _increasing(pw.stamp, pw[POWER_FIELDS[0]])
        power = (p_t, p_w) if p_t.size > 1 else None
    sim = _phase_track(data[sim_t], *TWIST_FIELDS) if sim_t else None
    if rig is None and sim is None:
        msg = f'{path}: the flap-state topics hold fewer than 2 usable samples'
        raise ValidationError(msg)
    origin = next(iter(data.values())).origin_ns
    return BagData(
        path=path,
        measured=measured,
        simulated=simulated,
        rig_phase=rig,
        sim_phase=sim,
        topics={role: name for role, name in names.items() if name is not None},
        origin_ns=origin,
        messages=sum(len(d) for d in data.values()),
        power=power,
    )


# --------------------------------------------------------------------------------------------
# Steady frequency steps
# --------------------------------------------------------------------------------------------


# --------------------------------------------------------------------------------------------
# Results
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class StepResult:
    """Comparison (and trim) of one step.

    Attributes:
        step: The step.
        comparison: Window metrics over the step (None when the comparison failed).
        cycles: Per-cycle metrics.
        measured: Bench loads of the step (with a margin of half a period).
        simulated: Model loads of the step (recorded, or the model read at the bench phase).
        trim: Waveform trim of the step (None when not trimmed or failed).
        status: ``'ok'`` or why the step could not be compared or trimmed.
    """

    step: Step
    comparison: WindowComparison | None
    cycles: tuple[WindowComparison, ...]
    measured: LoadSeries | None
    simulated: LoadSeries | None
    trim: TrimResult | None = None
    status: str = 'ok'

    def mean_thrust_scatter(self) -> float:
        """Cycle-to-cycle standard deviation of the measured mean thrust [N] (NaN < 2 cycles)."""
        vals = [c.thrust.mean_measured for c in self.cycles]
        return float(np.std(vals, ddof=1)) if len(vals) > 1 else math.nan


@dataclass(frozen=True, eq=False)
class Validation:
    """The full result of :func:`validate_bag` (``report`` is what report.json holds).

    Attributes:
        data: What was read from the bag.
        steps: Per-step results.
        kind: ``'steady'`` (one frequency) or ``'sweep'``.
        source: ``'bag'`` (recorded simulation) or ``'model'`` (run by the tool).
        sweep_trim: Mean-thrust trim over the sweep (None unless a sweep was trimmed).
        params: Model parameters used by the tool.
        curves: Model mean thrust over a frequency grid for the Fig. 8 plot:
            ``{label: (frequencies [Hz], mean thrust [N], settled)}``, shapes (m,); where
            ``settled`` is False the model's response was not periodic at that frequency.
        report: The JSON-ready report.
        identification: Joint identification over the steps (None: not run or failed).
        step_data: The data each step gave the identification (None: step unusable).
        identification_error: Why the identification could not run.
    """

    data: BagData
    steps: tuple[StepResult, ...]
    kind: str
    source: str
    sweep_trim: TrimResult | None
    params: ModelParams
    curves: Mapping[str, Curve] = field(default_factory=dict)
    report: dict[str, Any] = field(default_factory=dict)
    identification: Identification | None = None
    step_data: tuple[StepData | None, ...] = ()
    identification_error: str | None = None

    def figure_step(self, frequency: float) -> StepResult | None:
        """The compared step nearest ``frequency`` [Hz] (longest among equals)."""
        ok = [s for s in self.steps if s.comparison is not None and s.measured is not None]
        if not ok:
            return None
        return min(ok, key=lambda s: (abs(s.step.frequency - frequency), -s.step.cycles))


# --------------------------------------------------------------------------------------------
# Analysis
# --------------------------------------------------------------------------------------------


class _Progress:
    def __init__(self, quiet: bool) -> None:
        self.quiet = quiet
        self.t0 = time.perf_counter()

    def __call__(self, text: str) -> None:
        if not self.quiet:
            dt = time.perf_counter() - self.t0
            print(f'[validate {dt:6.2f} s] {text}', file=sys.stderr, flush=True)


def _model_series(wave: Waveform, track: PhaseTrack, start: float, end: float) -> LoadSeries:
    """The model's settled cycle read at the recorded phase over ``[start, end]`` [s]."""
    sel = (track.t >= start) & (track.t <= end)
    t = track.t[sel]
    vals = wave.evaluate(track.phase[sel])
    return LoadSeries(t, vals[:, 0], vals[:, 1])


def _edges(data: BagData, step: Step, track_sim: PhaseTrack | None) -> FloatArray:
    """Cycle boundaries inside a step on the simulation clock (flap phase crossings)."""
    track = track_sim or data.frequency_track
    sel = (track.t >= step.start - 0.5 / step.frequency) & (track.t <= step.end)
    if np.count_nonzero(sel) >= 3:
        edges = cycle_edges_from_phase(track.t[sel], track.phase[sel])
        edges = edges[(edges >= step.start) & (edges <= step.end)]
        if edges.size >= 2:
            return edges
    return cycle_edges_from_frequency(step.start, step.end, step.frequency, t_origin=step.start)


def _phase_time_series(
    measured: LoadSeries, track: PhaseTrack, frequency: float
) -> LoadSeries | None:
    """Bench loads on "phase time" ``θ(t) / (2π f)``, so a trim reads the model at the bench phase.

    :func:`~flapwing_sim.core.trim.trim_waveform` maps time to phase with one frequency; over
    tens of cycles a small frequency error would drift the phase. Feeding it the recorded phase
    (as time) removes the drift; the fitted phase offset then absorbs the load-cell delay.
    """
    inside = (measured.t >= track.t[0]) & (measured.t <= track.t[-1])
    if np.count_nonzero(inside) < 16:
        return None
    tau = track.phase_at(measured.t[inside]) / (TWO_PI * frequency)
    keep = np.concatenate([[True], np.diff(tau) > 0.0])
    if np.count_nonzero(keep) < 16:
        return None
    return LoadSeries(tau[keep], measured.thrust[inside][keep], measured.lift[inside][keep])


def _trim_step(
    res: StepResult,
    data: BagData,
    model: CachedModel,
    params: ModelParams,
    options: ValidationOptions,
) -> TrimResult:
    step = res.step
    assert res.measured is not None
    half = 0.5 * min(options.trim_max_cycles, step.cycles) / step.frequency
    mid = 0.5 * (step.start + step.end)
    part = res.measured.between(mid - half, mid + half)
    series = _phase_time_series(part, data.frequency_track, step.frequency) or part
    return trim_waveform(
        series,
        frequency=step.frequency,
        simulate=model,
        initial_forward_speed=params.flight.forward_speed,
        torsional_stiffness=params.vehicle.torsional_stiffness,
        scan_speeds=SCAN_SPEEDS_TABLE1,
    )


def _compare_step(step: Step, data: BagData, sim_wave: Waveform | None) -> StepResult:
    bound = 0.5 / step.frequency
    margin = 0.05 / step.frequency
    excluded = 0
    try:
        measured = data.measured.between(step.start - bound, step.end + bound)
        if sim_wave is not None:
            simulated = _model_series(
                sim_wave, data.frequency_track, step.start - margin, step.end + margin
            )
        else:
            assert data.simulated is not None
            simulated = data.simulated.between(step.start - margin, step.end + margin)
        # A gap (lost samples) excludes the cycles it touches, not the step: compare the
        # longest gap-free run of whole cycles.
        c_start, c_end, excluded = gap_free_span(
            step.start, step.end, step.frequency, (measured.t, simulated.t),
            DEFAULT_MAX_GAP_PERIODS,
        )  # fmt: skip
        if excluded and c_end - c_start < 2.0 / step.frequency:
            msg = f'gaps leave fewer than 2 whole cycles ({excluded} cycles excluded)'
            raise SignalError(msg)
        if excluded:
            measured = measured.between(c_start - bound, c_end + bound)
            simulated = simulated.between(c_start - margin, c_end + margin)
        comp = compare_window(
            measured,
            simulated,
            frequency=step.frequency,
            max_shift=bound,
            start=c_start,
            end=c_end,
            t_origin=step.start,
            max_gap_periods=math.inf if excluded else DEFAULT_MAX_GAP_PERIODS,
        )
        cycles = compare_cycles(
            measured,
            simulated,
            edges=_edges(data, step, data.sim_phase if sim_wave is None else None),
            time_shift=comp.time_shift,
        )
    except SignalError as err:
        return StepResult(step, None, (), None, None, status=f'comparison failed: {err}')
    status = 'ok'
    if comp.shift_estimate is not None and comp.shift_estimate.at_bound:
        status = 'time shift at the search bound (half a period): phase match is doubtful'
    if excluded:
        status = f'{status}; {excluded} cycle(s) touched by a gap excluded'
    return StepResult(step, comp, tuple(cycles), measured, simulated, status=status)


def _weighted_shift(results: Sequence[StepResult]) -> tuple[float, float, float]:
    """Inverse-variance mean of the step shifts [s], its standard error [s], and their spread."""
    shifts, errs = [], []
    for r in results:
        if r.comparison is not None and r.comparison.shift_estimate is not None:
            shifts.append(r.comparison.time_shift)
            errs.append(r.comparison.shift_estimate.stderr)
    if not shifts:
        return math.nan, math.nan, math.nan
    s, e = np.asarray(shifts), np.asarray(errs)
    spread = float(np.std(s, ddof=1)) if s.size > 1 else math.nan
    if np.all(np.isfinite(e)) and np.all(e > 0.0):
        w = 1.0 / e**2
        return float(np.sum(w * s) / np.sum(w)), float(1.0 / math.sqrt(np.sum(w))), spread
    return float(np.mean(s)), math.nan, spread


def validate_bag(
    bag: Path | str,
    *,
    params: ModelParams | None = None,
    options: ValidationOptions | None = None,
    progress: Callable[[str], None] | None = None,
) -> Validation:
    """Compare (and trim) a recorded run; the core of the ``validate`` tool, without file output.

    Args:
        bag: Bag directory or storage file.
        params: Model parameters for the model runs and trims (default: reference vehicle).
        options: Segmentation, trim and figure options.
        progress: Called with a short text at the start of each long phase.

    Returns:
        The validation, its JSON-ready ``report`` included.

    Raises:
        BagReadError: The bag cannot be read.
        ValidationError: Nothing in the bag can be validated.
    """
    opts = options or ValidationOptions()
    prm = params or load_params()
    say = progress or (lambda _text: None)
    clock = time.perf_counter()
    timing: dict[str, float] = {}

    def lap(name: str) -> None:
        nonlocal clock
        now = time.perf_counter()
        timing[name] = round(now - clock, 3)
        clock = now

    say(f'reading {bag}')
    data = load_bag(
        bag,
        namespace=opts.namespace,
        progress=lambda done, total: say(f'  {done}/{total} messages') if done < total else None,
    )
    lap('read')
    track = data.frequency_track
    steps = segment_steps(
        track.t,
        track.frequency,
        rel_tol=opts.rel_tol,
        abs_tol=opts.abs_tol,
        skip_cycles=opts.skip_cycles,
        min_cycles=opts.min_cycles,
    )
    if not steps:
        msg = (
            f'{data.path}: no steady flapping step of at least {opts.min_cycles:g} cycles '
            f'(after skipping {opts.skip_cycles:g}) in {track.topic}'
        )
        raise ValidationError(msg)
    kind = (
        'sweep' if len(distinct_frequencies(steps, opts.rel_tol, opts.abs_tol)) > 1 else 'steady'
    )
    source = 'bag' if data.simulated is not None else 'model'
    say(f'{len(steps)} steady step(s), {kind}; simulation from the {source}')

    # One cached model for everything: the model-mode simulation at the configured speed is
    # also the trims' starting region, so their runs share the cache.
    model = model_simulator(prm)
    u0, gj = prm.flight.forward_speed, prm.vehicle.torsional_stiffness
    waves: list[Waveform | None] = [None] * len(steps)
    if source == 'model':
        say(f'running the model at {len(steps)} frequencies (U = {u0:g} m/s)')
        try:
            waves = list(model.many([(u0, gj, s.frequency) for s in steps]))
        except TrimError as err:
            msg = f'the model failed on the recorded frequencies: {err}'
            raise ValidationError(msg) from err
    lap('model')
    say('comparing')
    results = [_compare_step(s, data, w) for s, w in zip(steps, waves, strict=True)]
    if all(r.comparison is None for r in results):
        msg = f'{data.path}: no step could be compared: {results[0].status}'
        raise ValidationError(msg)
    lap('compare')

    ident: Identification | None = None
    ident_error: str | None = None
    sdata: list[StepData | None] = []
    if opts.trim and opts.identify:
        say(f'identifying the wing and the bench over {len(steps)} step(s)')
        sdata = [_step_data(data, s) for s in steps]
        usable = [d for d in sdata if d is not None]
        try:
            if not usable:
                raise IdentifyError('no step has two or more cycles without a gap')
            ident = identify_run(usable, prm, IdentifyOptions(), progress=say)
        except IdentifyError as err:
            ident_error = str(err)
            say(f'identification failed: {err}')
    lap('identify')

    sweep_trim: TrimResult | None = None
    if opts.trim and opts.per_step_trim:
        trimmed = []
        for k, r in enumerate(results):
            if r.comparison is None:
                trimmed.append(r)
                continue
            say(f'trimming step {k + 1}/{len(results)} ({r.step.frequency:.3g} Hz)')
            try:
                tr = _trim_step(r, data, model, prm, opts)
                trimmed.append(replace(r, trim=tr))
            except (TrimError, SignalError) as err:
                trimmed.append(replace(r, status=f'{r.status}; trim failed: {err}'))
        results = trimmed
        ok = [r for r in results if r.comparison is not None]
        if kind == 'sweep' and len(ok) >= 2:
            say(f'trimming the mean thrust over {len(ok)} steps')
            try:
                sweep_trim = trim_mean_thrust(
                    [r.step.frequency for r in ok],
                    [r.comparison.thrust.mean_measured for r in ok if r.comparison],
                    simulate=model,
                    initial_forward_speed=u0,
                    torsional_stiffness=gj,
                    scan_speeds=SCAN_SPEEDS_TABLE1,
                )
            except TrimError as err:
                say(f'sweep trim failed: {err}')
    lap('trim')

    curves: dict[str, Curve] = {}
    if kind == 'sweep' and opts.figures:
        curves = _model_curves(model, results, prm, sweep_trim, ident)
    lap('curves')
    val = Validation(data, tuple(results), kind, source, sweep_trim, prm, curves, {}, ident,
                     tuple(sdata), ident_error)  # fmt: skip
    report = build_report(val, opts, timing)
    return replace(val, report=report)


def _step_data(data: BagData, step: Step) -> StepData | None:
    """One step's samples for the identification (pipeline.step_data on the bag's arrays)."""
    track = data.frequency_track
    m = data.measured
    p_t, p_w = data.power if data.power is not None else (None, None)
    return step_data(
        step, np.asarray(m.t, dtype=float), np.asarray(m.thrust, dtype=float),
        np.asarray(m.lift, dtype=float), track.t, track.phase, flap_angle=track.angle,
        power_t=p_t, power=p_w,
    )  # fmt: skip


def _model_curves(
    model: CachedModel,
    results: Sequence[StepResult],
    params: ModelParams,
    sweep_trim: TrimResult | None,
    ident: Identification | None = None,
) -> dict[str, Curve]:
    """Model mean thrust over the swept range: the prior, and the identified model."""
    freqs = [r.step.frequency for r in results]
    grid = np.linspace(min(freqs), max(freqs), 13)
    gj = params.vehicle.torsional_stiffness
    speeds = {
        f'prior model, U = {params.flight.forward_speed:.3g} m/s': (
            params.flight.forward_speed, gj)
    }  # fmt: skip
    if sweep_trim is not None and math.isfinite(sweep_trim.forward_speed):
        speeds[f'per-step fit (mean thrust), U = {sweep_trim.forward_speed:.3g} m/s'] = (
            sweep_trim.forward_speed, gj)  # fmt: skip
    out = {}
    for label, (u, g) in speeds.items():
        try:
            waves = model.many([(u, g, float(f)) for f in grid])
        except TrimError:
            continue
        thrust = np.array([w.mean_thrust for w in waves])
        out[label] = (grid, thrust, np.array([w.settled for w in waves], dtype=bool))
    if ident is not None:
        # The identified model through the identified bench (gain, backlash; mean thrust).
        from flapwing_sim.core.identify import WingModel

        u = ident.wing.flight.forward_speed
        g = ident.wing.vehicle.torsional_stiffness
        wm = WingModel(params, n_harmonics=4)
        try:
            waves_i = wm.waves([(u, g, float(f)) for f in grid])
        except IdentifyError:
            return out
        b = ident.bench
        mean = np.array(
            [b.gain_x * (w.thrust[0].real - b.backlash_fraction * w.peak * w.window[0].real)
             for w in waves_i]
        )  # fmt: skip
        ok = ident.parameters['flight.forward_speed'].identified
        label = f'identified model + bench, U = {u:.3g} m/s' + ('' if ok else ' (NOT identified)')
        out[label] = (grid, mean, np.array([w.settled for w in waves_i], dtype=bool))
    return out


# --------------------------------------------------------------------------------------------
# Report (JSON-ready)
# --------------------------------------------------------------------------------------------


def _num(x: float | None) -> float | None:
    """JSON has no NaN: non-finite numbers become null."""
    if x is None:
        return None
    x = float(x)
    return x if math.isfinite(x) else None


def _trim_dict(tr: TrimResult | None, method: str) -> dict[str, Any]:
    if tr is None:
        return {'method': method, 'forward_speed': None, 'forward_speed_stderr': None,
                'success': False, 'message': 'not trimmed'}  # fmt: skip
    return {
        'method': method,
        'forward_speed': _num(tr.forward_speed),
        'forward_speed_stderr': _num(tr.forward_speed_stderr),
        'success': tr.success,
        'message': tr.message,
        'residual_rms': _num(tr.residual_rms),
        'channel_rmse': {k: _num(v) for k, v in tr.channel_rmse.items()},
        'evaluations': tr.evaluations,
        'unsettled': tr.unsettled,
    }


def _step_dict(r: StepResult) -> dict[str, Any]:
    s, c = r.step, r.comparison
    est = c.shift_estimate if c is not None else None
    out: dict[str, Any] = {
        'index': s.index,
        'start': _num(s.start),
        'end': _num(s.end),
        'frequency': _num(s.frequency),
        'frequency_std': _num(s.frequency_std),
        'cycles': len(r.cycles),
        'samples': c.samples if c is not None else 0,
        'measured_mean_thrust': _num(c.thrust.mean_measured) if c else None,
        'measured_mean_thrust_std': _num(r.mean_thrust_scatter()),
        'simulated_mean_thrust': _num(c.thrust.mean_simulated) if c else None,
        'measured_mean_lift': _num(c.lift.mean_measured) if c else None,
        'simulated_mean_lift': _num(c.lift.mean_simulated) if c else None,
        'thrust_rmse': _num(c.thrust.rmse) if c else None,
        'thrust_nrmse': _num(c.thrust.nrmse) if c else None,
        'thrust_correlation': _num(c.thrust.correlation) if c else None,
        'lift_rmse': _num(c.lift.rmse) if c else None,
        'lift_nrmse': _num(c.lift.nrmse) if c else None,
        'lift_correlation': _num(c.lift.correlation) if c else None,
        'thrust_phase_2f_difference': _num(c.thrust.phase_2f_difference) if c else None,
        'lift_phase_f_difference': _num(c.lift.phase_f_difference) if c else None,
        'time_shift': _num(c.time_shift) if c else None,
        'time_shift_stderr': _num(est.stderr) if est else None,
        'shift_at_bound': bool(est.at_bound) if est else None,
        'trimmed_forward_speed': _num(r.trim.forward_speed) if r.trim else None,
        'trimmed_forward_speed_stderr': _num(r.trim.forward_speed_stderr) if r.trim else None,
        'trim_success': bool(r.trim.success) if r.trim else None,
        'status': r.status,
    }
    return out


def _cycle_dict(step: int, c: WindowComparison) -> dict[str, Any]:
    return {
        'step': step,
        'start': _num(c.window_start),
        'end': _num(c.window_end),
        'frequency': _num(c.frequency),
        'measured_mean_thrust': _num(c.thrust.mean_measured),
        'simulated_mean_thrust': _num(c.thrust.mean_simulated),
        'thrust_rmse': _num(c.thrust.rmse),
        'thrust_nrmse': _num(c.thrust.nrmse),
        'thrust_correlation': _num(c.thrust.correlation),
        'lift_rmse': _num(c.lift.rmse),
        'lift_nrmse': _num(c.lift.nrmse),
        'lift_correlation': _num(c.lift.correlation),
    }


def build_report(
    val: Validation, options: ValidationOptions, timing: Mapping[str, float]
) -> dict[str, Any]:
    """The JSON-ready report (layout :data:`SCHEMA`); NaN is written as null."""
    data = val.data
    shift, shift_err, shift_spread = _weighted_shift(val.steps)
    all_cycles = [c for r in val.steps for c in r.cycles]
    summary = summarise_cycles(all_cycles)
    warnings = [f'step {r.step.index}: {r.status}' for r in val.steps if r.status != 'ok']
    if val.sweep_trim is not None and not val.sweep_trim.success:
        warnings.append(f'sweep trim: {val.sweep_trim.message}')
    if val.kind == 'sweep':
        overall_trim = _trim_dict(val.sweep_trim, 'mean_thrust')
    else:
        best = max(
            (r for r in val.steps if r.trim is not None),
            key=lambda r: r.step.cycles,
            default=None,
        )
        overall_trim = _trim_dict(best.trim if best else None, 'waveform')
    if not options.trim:
        overall_trim['message'] = 'trim disabled (--no-trim)'
    elif not options.per_step_trim:
        overall_trim['message'] = (
            'per-step fits not run (--per-step-trim runs them); see "identification"'
        )
    overall_trim['label'] = 'per-step fit (not the joint identification)'
    identification: dict[str, Any]
    if val.identification is not None:
        identification = val.identification.to_dict()
        for key, reason in val.identification.not_identified.items():
            warnings.append(f'{key} not identified: {reason}')
        if not val.identification.residual_ok:
            warnings.append(f'identification: {val.identification.residual_note}')
    elif not options.trim:
        identification = {'error': 'identification disabled (--no-trim)'}
    elif not options.identify:
        identification = {'error': 'identification disabled'}
    else:
        identification = {'error': val.identification_error or 'not run'}
        warnings.append(f'identification failed: {identification["error"]}')
    m = data.measured
    return {
        'schema': SCHEMA,
        'bag': str(data.path),
        'created': time.strftime('%Y-%m-%dT%H:%M:%S%z'),
        'origin_ns': data.origin_ns,
        'duration': _num(float(m.t[-1] - m.t[0])),
        'messages': data.messages,
        'topics': dict(data.topics),
        'kind': val.kind,
        'simulation_source': val.source,
        'model': {
            'forward_speed': val.params.flight.forward_speed,
            'torsional_stiffness': val.params.vehicle.torsional_stiffness,
            'note': (
                'the tool ran the model on the recorded flap phase'
                if val.source == 'model'
                else 'simulation recorded in the bag; these parameters are used for trims'
            ),
        },
        'samples': {
            'measured': len(m),
            'simulated': len(data.simulated) if data.simulated is not None else 0,
        },
        'time_shift': {
            'value': _num(shift),
            'stderr': _num(shift_err),
            'spread': _num(shift_spread),
            'convention': 'measured(t + time_shift) ~ simulated(t); positive: the bench lags',
        },
        'summary': {k: _num(v) for k, v in summary.items()},
        'trim': overall_trim,
        'identification': identification,
        'steps': [_step_dict(r) for r in val.steps],
        'units': STEP_UNITS,
        'cycles': [_cycle_dict(r.step.index, c) for r in val.steps for c in r.cycles],
        'options': {
            'rel_tol': options.rel_tol,
            'abs_tol': options.abs_tol,
            'skip_cycles': options.skip_cycles,
            'min_cycles': options.min_cycles,
            'trim': options.trim,
            'per_step_trim': options.per_step_trim,
            'trim_max_cycles': options.trim_max_cycles,
        },
        'figures': {},
        'warnings': warnings,
        'timing': dict(timing),
    }


# --------------------------------------------------------------------------------------------
# Command line
# --------------------------------------------------------------------------------------------


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog='validate',
        description=(
            'Compare a recorded bench run (rig/wrench, rig/flap_state; sim/wrench optional) '
            'with the aeroelastic model: time shift, error metrics per step and per cycle, '
            'trimmed forward speed; writes report.md, report.json and PNG figures.'
        ),
    )
    p.add_argument('bag', type=Path, help='bag directory (or one .mcap/.db3 file)')
    p.add_argument(
        '--out',
        type=Path,
        default=None,
        help='output directory (default: ./<bag name>_validation)',
    )
    p.add_argument(
        '--params',
        type=Path,
        default=None,
        help='model parameter YAML (default: the reference vehicle)',
    )
    p.add_argument(
        '--set',
        dest='overrides',
        action='append',
        default=[],
        metavar='KEY=VALUE',
        help='override one model parameter, e.g. flight.forward_speed=3.5 (repeatable)',
    )
    p.add_argument(
        '--json',
        action='store_true',
        help='print report.json to stdout (instead of the per-step table)',
    )
    p.add_argument(
        '--no-trim',
        action='store_true',
        help='do not fit anything (no identification, no per-step fits)',
    )
    p.add_argument(
        '--per-step-trim',
        action='store_true',
        help='also run the per-step waveform fits and the mean-thrust fit of a sweep '
        '(reported as per-step fits beside the joint identification)',
    )
    p.add_argument('--no-figures', action='store_true', help='do not write PNG figures')
    p.add_argument(
        '--namespace',
        default=None,
        help='namespace of the recorded topics, e.g. /flapwing (default: any)',
    )
    p.add_argument(
        '--skip-cycles',
        type=float,
        default=3.0,
        help='settling cycles dropped at the start of each step (default 3)',
    )
    p.add_argument(
        '--min-cycles',
        type=float,
        default=5.0,
        help='fewest cycles a steady step must keep (default 5)',
    )
    p.add_argument(
        '--tolerance',
        type=float,
        default=0.02,
        help='relative frequency tolerance of a steady step (default 0.02)',
    )
    p.add_argument(
        '--plot-cycles',
        type=float,
        default=4.0,
        help='cycles shown in the lift/thrust overlays (default 4)',
    )
    p.add_argument(
        '--figure-frequency',
        type=float,
        default=5.0,
        help='overlays show the step nearest this frequency in Hz (default 5)',
    )
    p.add_argument('-q', '--quiet', action='store_true', help='no progress messages on stderr')
    return p  # fmt: skip


def main(argv: Sequence[str] | None = None) -> int:
    """Run the ``validate`` command line; returns the exit status (0, 1 or 2)."""
    args_in = list(sys.argv[1:] if argv is None else argv)
    if '--ros-args' in args_in:  # `ros2 run ... --ros-args ...`: nothing here is a ROS argument
        args_in = args_in[: args_in.index('--ros-args')]
    parser = _parser()
    args = parser.parse_args(args_in)
    say = _Progress(args.quiet)
    try:
        params = load_params(args.params, args.overrides)
        options = ValidationOptions(
            namespace=args.namespace,
            rel_tol=args.tolerance,
            skip_cycles=args.skip_cycles,
            min_cycles=args.min_cycles,
            trim=not args.no_trim,
            per_step_trim=args.per_step_trim,
            plot_cycles=args.plot_cycles,
            figure_frequency=args.figure_frequency,
            figures=not args.no_figures,
        )
    except (ParameterError, ValueError, OSError) as err:
        print(f'validate: error: {err}', file=sys.stderr)
        return 2
    out = args.out if args.out is not None else Path.cwd() / f'{args.bag.name}_validation'
    try:
        val = validate_bag(args.bag, params=params, options=options, progress=say)
        from flapwing_sim.tools.validate_report import write_outputs

        say(f'writing the report to {out}')
        paths = write_outputs(val, out, options)
    except (BagReadError, ValidationError) as err:
        print(f'validate: error: {err}', file=sys.stderr)
        return 1
    except OSError as err:
        print(f'validate: error: cannot write the report to {out}: {err}', file=sys.stderr)
        return 1
    if args.json:
        print(json.dumps(val.report, indent=2))
    else:
        from flapwing_sim.tools.validate_report import format_steps_table

        print(format_steps_table(val.report))
        print(f'report: {paths["markdown"]}')
    say(f'done: {paths["markdown"]}')
    return 0


if __name__ == '__main__':
    sys.exit(main())
