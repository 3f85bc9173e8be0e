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

This module holds the command line, the bag reading (:func:`load_bag`) and the report; the
analysis is the core's ROS-free pipeline, shared with the estimator node: segmentation and the
joint identification in :mod:`flapwing_sim.core.pipeline`, the per-step comparison and trims
in :mod:`flapwing_sim.core.steps`.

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
    LoadSeries,
    WindowComparison,
    summarise_cycles,
)
from flapwing_sim.core.identify import Identification, IdentifyError, IdentifyOptions, StepData
from flapwing_sim.core.params import ModelParams, load_params
from flapwing_sim.core.pipeline import (
    Step,
    distinct_frequencies,
    identify_run,
    segment_steps,
)
from flapwing_sim.core.signals import (
    SignalError,
)
from flapwing_sim.core.steps import (
    BagData,
    PhaseTrack,
    StepResult,
    bag_step_data,
    compare_step,
    trim_step,
    weighted_shift,
)
from flapwing_sim.core.trim import (
    SCAN_SPEEDS_TABLE1,
    CachedModel,
    TrimError,
    TrimResult,
    Waveform,
    model_simulator,
    trim_mean_thrust,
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
        free: Keys the identification fits beyond its default set (``--free``: wing keys of
            :data:`~flapwing_sim.core.identify.CANDIDATE_WING_KEYS` or fixed bench terms).
        diagnose: When the residual check fails, refit with each candidate key freed in turn.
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
    free: tuple[str, ...] = ()
    diagnose: bool = True

    def __post_init__(self) -> None:
        from flapwing_sim.core.identify import valid_free_keys

        valid = valid_free_keys()
        unknown = [k for k in self.free if k not in valid]
        if unknown:
            msg = f'--free: unknown key(s) {", ".join(unknown)}; valid keys: {", ".join(valid)}'
            raise ValueError(msg)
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
    results = [compare_step(s, data, w) for s, w in zip(steps, waves, strict=True)]
    if all(r.comparison is None for r in results):
        msg = f'{data.path}: no step could be compared: {results[0].status}'
        raise ValidationError(msg)
    lap('compare')

    ident: Identification | None = None
    ident_error: str | None = None
    sdata: list[StepData | None] = []
    if opts.trim and opts.identify:
        say(f'identifying the wing and the bench over {len(steps)} step(s)')
        sdata = [bag_step_data(data, s) for s in steps]
        usable = [d for d in sdata if d is not None]
        try:
            if not usable:
                raise IdentifyError('no step has two or more cycles without a gap')
            ident = identify_run(usable, prm, identify_options(opts), progress=say)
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
                tr = trim_step(r, data, model, prm, opts.trim_max_cycles)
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


def identify_options(opts: ValidationOptions) -> IdentifyOptions:
    """The identification's options for a validation (``--free`` keys added to the fit)."""
    from flapwing_sim.core.identify import CANDIDATE_WING_KEYS, DEFAULT_FREE_BENCH

    wing = tuple(k for k in opts.free if k in CANDIDATE_WING_KEYS)
    bench = tuple(k for k in opts.free if k not in CANDIDATE_WING_KEYS)
    return IdentifyOptions(
        free_wing=wing,
        free_bench=(*DEFAULT_FREE_BENCH, *(k for k in bench if k not in DEFAULT_FREE_BENCH)),
        diagnose=opts.diagnose,
    )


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
    shift, shift_err, shift_spread = weighted_shift(val.steps)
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
        if val.identification.diagnosis is not None:
            warnings.append(f'identification diagnosis: {val.identification.diagnosis.sentence()}')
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
            'free': list(options.free),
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
        '--free',
        default='',
        metavar='KEY[,KEY]',
        help='fit these keys too (e.g. vehicle.cg_fraction; wing keys '
        'vehicle.cg_fraction, vehicle.areal_density, vehicle.ac_fraction, '
        'kinematics.stroke_amplitude_deg, aero.cl_max, or a bench term such as '
        'bench.residual_crosstalk_xz; an unknown key is an error naming the valid ones)',
    )
    p.add_argument(
        '--no-diagnosis',
        action='store_true',
        help='when the residual check fails, do not refit with each candidate key freed',
    )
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
            free=tuple(k.strip() for k in args.free.split(',') if k.strip()),
            diagnose=not args.no_diagnosis,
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
