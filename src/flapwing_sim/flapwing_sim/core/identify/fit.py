"""The joint fit: global start, local fit by variable projection, statistics, identifiability.

See the package docstring (:mod:`flapwing_sim.core.identify`) for the method.

numpy/scipy/stdlib only.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, replace

import numpy as np
import numpy.typing as npt
from scipy.optimize import least_squares

from flapwing_sim.core.bench import BENCH_SPECS, BenchParams, load_cell_response, synthesise
from flapwing_sim.core.identify.data import (
    StepData,
    StepSummary,
    drop_transient_cycles,
    estimate_walk,
    summarise_step,
)
from flapwing_sim.core.identify.power import fit_power, robust_inverse
from flapwing_sim.core.identify.problem import Problem, diff_steps
from flapwing_sim.core.identify.results import (
    Identification,
    IdentifyOptions,
    ParameterEstimate,
    StepFit,
)
from flapwing_sim.core.identify.specs import (
    GJ_KEY,
    GROUP_DELAY_KEY,
    POWER_KEYS,
    SPECS,
    U_KEY,
    IdentifyError,
)
from flapwing_sim.core.identify.wing import Wave, WingModel, apply_wing
from flapwing_sim.core.params import ModelParams
from flapwing_sim.errors import ParameterError

__all__ = ['Prepared', 'fit_prepared', 'identify', 'prepare']

FloatArray = npt.NDArray[np.float64]
TWO_PI = 2.0 * math.pi


@dataclass(frozen=True, eq=False)
class Prepared:
    """The data side of a fit, shared by the fit and the diagnosis's refits.

    Attributes:
        steps: The steps after the transient cycles were left out.
        summaries: Their harmonic summaries.
        options: The options (harmonics capped at what the data rate carries).
        fit_gj: GJ is fitted.
        cycles: Fixed model cycles.
        walk_q: Random-walk variance rates (thrust, lift) [N^2/s].
    """

    steps: tuple[StepData, ...]
    summaries: tuple[StepSummary, ...]
    options: IdentifyOptions
    fit_gj: bool
    cycles: int
    walk_q: tuple[float, float]


def prepare(
    steps: Sequence[StepData],
    prior: ModelParams,
    options: IdentifyOptions,
    say: Callable[[str], None],
) -> Prepared:
    """Summaries, the random walk and the fixed cycle count (no fit yet)."""
    opt = options
    if not steps:
        msg = 'identify: no steady steps to identify from'
        raise IdentifyError(msg)
    # Harmonics above 0.45 x the data rate alias (e.g. a decimated wrench stream): keep below.
    k_max = opt.n_harmonics
    for s in steps:
        t = np.asarray(s.time_s, dtype=float)
        if t.size > 2:
            rate = 1.0 / float(np.median(np.diff(t)))
            k_max = min(k_max, max(1, int(0.45 * rate / s.frequency_hz)))
    if k_max < opt.n_harmonics:
        say(f'identify: {k_max} harmonics (the data rate does not carry {opt.n_harmonics})')
        opt = replace(opt, n_harmonics=k_max)
    cleaned = [drop_transient_cycles(s, opt.n_harmonics) for s in steps]
    summaries = [summarise_step(s, opt.n_harmonics) for s in cleaned]
    n_freq = len({round(s.frequency_hz, 2) for s in cleaned})
    fit_gj = opt.fit_stiffness if opt.fit_stiffness is not None else n_freq >= 3
    walk = estimate_walk(summaries) if opt.model_walk else (0.0, 0.0)
    if opt.model_walk:
        say(
            f'identify: offset random walk {math.sqrt(walk[0]):.2g} (thrust), '
            f'{math.sqrt(walk[1]):.2g} (lift) N/sqrt(s)'
        )
    cycles = _cycles_needed(prior, cleaned, opt)
    if cycles > opt.cycles:
        say(f'identify: the prior needs {cycles} cycles to settle; every model run uses them')
    return Prepared(tuple(cleaned), tuple(summaries), opt, fit_gj, cycles, walk)


def identify(
    steps: Sequence[StepData],
    prior: ModelParams,
    options: IdentifyOptions | None = None,
    *,
    progress: Callable[[str], None] | None = None,
) -> Identification:
    """Identify the wing and the bench jointly over steady steps.

    Args:
        steps: The steady steps (a sweep or one frequency).
        prior: The model prior (``bench_vehicle.yaml`` or the reference vehicle): geometry, air
            data, numerics and the starting/fixed values of the wing keys.
        options: What to fit.
        progress: Called with a line of text at each stage.

    Returns:
        The identification (with ``diagnosis`` when the residual check failed and
        ``options.diagnose``).

    Raises:
        IdentifyError: No steps, or the model fails at every scan point.
    """
    opt = options or IdentifyOptions()
    say = progress or (lambda _text: None)
    prep = prepare(steps, prior, opt, say)
    ident = fit_prepared(prep, prior, say=say)
    if not ident.residual_ok and prep.options.diagnose:
        from flapwing_sim.core.identify.diagnosis import diagnose

        ident = replace(ident, diagnosis=diagnose(prep, prior, ident, say))
    return ident


def _problem(prep: Prepared, prior: ModelParams, options: IdentifyOptions) -> Problem:
    extra = tuple(options.free_wing)
    wing_keys = [U_KEY, *([GJ_KEY] if prep.fit_gj else []), *extra]
    model = WingModel(
        prior, steps_per_cycle=options.steps_per_cycle, cycles=prep.cycles,
        n_harmonics=options.n_harmonics, extra_keys=extra,
    )  # fmt: skip
    start = {U_KEY: prior.flight.forward_speed, GJ_KEY: prior.vehicle.torsional_stiffness}
    for key in extra:
        start[key] = _prior_value(prior, key)
    return Problem(
        prep.summaries, model, wing_keys, list(options.free_bench), start, options.bench,
        prep.walk_q, options.walk_origin_s,
    )  # fmt: skip


def _prior_value(prior: ModelParams, key: str) -> float:
    from flapwing_sim.core.identify.specs import STROKE_KEY

    if key == STROKE_KEY:
        k = prior.kinematics
        return 0.5 * (k.stroke_up_deg - k.stroke_down_deg)
    group, name = key.split('.', 1)
    return float(getattr(getattr(prior, group), name))


def fit_prepared(
    prep: Prepared,
    prior: ModelParams,
    *,
    options: IdentifyOptions | None = None,
    start: FloatArray | None = None,
    extra_grid: dict[str, list[float]] | None = None,
    say: Callable[[str], None] = lambda _text: None,
) -> Identification:
    """The fit over prepared data (``options``: e.g. a diagnosis's with one more key free).

    Args:
        prep: From :func:`prepare`.
        prior: The model prior.
        options: Overrides ``prep.options`` (same harmonics).
        start: Start of the parameter vector (wing keys then bench keys): skips the scan.
        extra_grid: Values of extra wing keys the scan adds to its (U, GJ) grid.
        say: Progress.
    """
    opt = options or prep.options
    prob = _problem(prep, prior, opt)
    if start is None:
        p0, scan_best = _global_start(prob, opt, say, extra_grid)
    else:
        p0 = np.clip(np.asarray(start, dtype=float), prob.lower, prob.upper)
        scan_best = prob.wing_of(p0)[:2]
    p = _local_fit(prob, p0, say)
    if opt.model_walk and prob.walk_unit is not None and _harmonics_ok(prob, p, opt):
        q = _calibrate_walk(prob, p)
        if any(qn > 1.2 * qo + 1e-30 for qn, qo in zip(q, prob.walk_q, strict=True)):
            say(
                f'identify: the step means scatter more than the walk estimated within the '
                f'steps: {math.sqrt(q[0]):.2g}, {math.sqrt(q[1]):.2g} N/sqrt(s); refitting'
            )
            prob.set_walk(q)
            p = _local_fit(prob, p, say)
    return _finish(prob, p, prep.steps, prep.summaries, opt, (scan_best[0], scan_best[1]), say)


def _harmonics_ok(prob: Problem, p: FloatArray, opt: IdentifyOptions) -> bool:
    """The residual check at ``p``.

    The walk is calibrated only on a model that fits (a misfit of the step means must fail the
    check, not widen the walk until it passes).
    """
    (waves,) = prob.waves_for([prob.wing_of(p)])
    r = prob.residual_with(waves, p)
    chi2 = float(np.sum(r**2)) / max(r.size - p.size, 1)
    return residual_check(prob, waves, prob.bench_of(p), chi2, opt)[0]


def _calibrate_walk(prob: Problem, p: FloatArray) -> tuple[float, float]:
    """The walk's ``q`` per channel raised until the step means and slopes fit as they should.

    The within-step estimate (:func:`~.data.estimate_walk`) sees lags of a few blocks only; the
    steps' means and slopes see the walk over the whole run. With ``m`` of them per channel
    and two terms (offset, drift) fitted to them alone, their whitened sum of squares should be
    about ``m - 2``: when it is larger, ``q`` is raised (bisection on a log scale) until it is.
    It is never lowered below the within-step estimate.
    """
    (waves,) = prob.waves_for([prob.wing_of(p)])
    diff = prob.predicted(waves, prob.bench_of(p)) - prob.meas
    unit = prob.walk_unit
    assert unit is not None
    out = []
    for ch in range(2):
        d = prob.dc_diff(diff, ch)
        white = prob.dc_white(ch)
        target = max(d.size - 2, 1)

        def chi2(q: float, d: FloatArray = d, white: FloatArray = white) -> float:
            cov = q * unit
            cov[np.diag_indices_from(cov)] += white
            return float(d @ np.linalg.solve(cov, d))

        q0 = prob.walk_q[ch]
        if chi2(q0) <= target:
            out.append(q0)
            continue
        lo = max(q0, 1e-16)
        hi = lo * 10.0
        while chi2(hi) > target and hi < 1.0:
            lo, hi = hi, hi * 10.0
        for _ in range(30):
            mid = math.sqrt(lo * hi)
            if chi2(mid) > target:
                lo = mid
            else:
                hi = mid
        out.append(hi)
    return out[0], out[1]


def _global_start(
    prob: Problem,
    opt: IdentifyOptions,
    say: Callable[[str], None],
    extra_grid: dict[str, list[float]] | None = None,
) -> tuple[FloatArray, tuple[float, ...]]:
    """A scan over (U, GJ) (and ``extra_grid``'s wing keys), fitting the bench at each point.

    A grid value of an extra key at which the model fails is skipped (a candidate of the
    diagnosis may reach a corner where the wing diverges); when every point fails the error is
    raised.
    """
    nw = len(prob.wing_keys)
    bench0 = np.array([getattr(opt.bench, k.split('.', 1)[1]) for k in prob.bench_keys])
    speeds = list(opt.scan_speeds)
    fit_gj = GJ_KEY in prob.wing_keys
    gj0 = prob.start[GJ_KEY]
    stiff = [gj0 * k for k in opt.scan_stiffness] if fit_gj else [gj0]
    extras = [{}] if not extra_grid else [
        dict(zip(extra_grid, combo, strict=True))
        for combo in itertools.product(*extra_grid.values())
    ]  # fmt: skip
    grid = [(u, g) for u in speeds for g in stiff]
    say(f'identify: scanning {len(grid) * len(extras)} wing points x {len(prob.summaries)} steps')

    def wing_vec(u: float, g: float, extra: dict[str, float]) -> FloatArray:
        vals = {**prob.start, U_KEY: u, GJ_KEY: g, **extra}
        return np.array([vals[k] for k in prob.wing_keys])

    best: tuple[float, FloatArray] | None = None
    last_error: IdentifyError | None = None
    for extra in extras:
        vecs = [wing_vec(u, g, extra) for u, g in grid]
        try:
            grid_waves = prob.waves_for([prob.wing_of(np.concatenate([v, bench0])) for v in vecs])
        except IdentifyError as err:
            if not extra:
                raise
            last_error = err
            continue
        for wing, waves in zip(vecs, grid_waves, strict=True):
            p_b = _fit_bench(prob, waves, wing, bench0)
            cost = float(np.sum(prob.residual_with(waves, np.concatenate([wing, p_b])) ** 2))
            if best is None or cost < best[0]:
                best = (cost, np.concatenate([wing, p_b]))
    if best is None:
        assert last_error is not None
        raise last_error
    p0 = np.clip(best[1], prob.lower, prob.upper)
    scan_best = prob.wing_of(p0)
    # Multi-start of the bench at the best scan point: the load cell's natural frequency,
    # damping and the delay trade against each other and the misfit has local minima in them.
    (waves0,) = prob.waves_for([scan_best])
    wing0 = p0[:nw]
    cost0 = float(np.sum(prob.residual_with(waves0, p0) ** 2))
    for fn in (80.0, 140.0, 250.0, 800.0):
        for zeta in (0.3, 0.8):
            start_b = p0[nw:].copy()
            for key, value in (('bench.natural_frequency_hz', fn), ('bench.damping_ratio', zeta)):
                if key in prob.bench_keys:
                    start_b[prob.bench_keys.index(key)] = value
            p_b = _fit_bench(prob, waves0, wing0, start_b)
            q = np.concatenate([wing0, p_b])
            cost = float(np.sum(prob.residual_with(waves0, q) ** 2))
            if cost < cost0:
                p0, cost0 = q, cost
    say(f'identify: best scan point U = {scan_best[0]:g} m/s, GJ = {scan_best[1]:g} N m^2')
    return p0, scan_best


def _local_fit(prob: Problem, p0: FloatArray, say: Callable[[str], None]) -> FloatArray:
    """The local fit by variable projection.

    The outer least squares moves the wing parameters (model runs), the bench terms are
    re-fitted at every outer point (no model runs).
    """
    nw = len(prob.wing_keys)
    state = {'bench': p0[nw:].copy()}

    def inner(wing: FloatArray, waves: Sequence[Wave]) -> FloatArray:
        p_b = _fit_bench(prob, waves, wing, state['bench'], multistart=False)
        return np.concatenate([wing, p_b])

    def outer_residual(wing: FloatArray) -> FloatArray:
        (waves,) = prob.waves_for([prob.wing_of(np.concatenate([wing, p0[nw:]]))])
        q = inner(wing, waves)
        state['bench'] = q[nw:]
        return prob.residual_with(waves, q)

    def outer_jac(wing: FloatArray) -> FloatArray:
        steps_w = diff_steps(prob.wing_keys, wing, prob.lower[:nw], prob.upper[:nw])
        points = [wing] + [wing + np.eye(nw)[i] * steps_w[i] for i in range(nw)]
        pads = [prob.wing_of(np.concatenate([w, p0[nw:]])) for w in points]
        all_waves = prob.waves_for(pads)
        base_bench = state['bench'].copy()
        r0 = prob.residual_with(all_waves[0], inner(wing, all_waves[0]))
        jac = np.empty((r0.size, nw))
        for i in range(nw):
            state['bench'] = base_bench
            q = inner(points[1 + i], all_waves[1 + i])
            jac[:, i] = (prob.residual_with(all_waves[1 + i], q) - r0) / steps_w[i]
        state['bench'] = base_bench
        return jac

    fit = least_squares(
        outer_residual, p0[:nw], jac=outer_jac, bounds=(prob.lower[:nw], prob.upper[:nw]),
        x_scale='jac', xtol=1e-6, ftol=1e-8, max_nfev=25,
    )  # fmt: skip
    wing = np.asarray(fit.x)
    (waves,) = prob.waves_for([prob.wing_of(np.concatenate([wing, p0[nw:]]))])
    p = np.concatenate([wing, _fit_bench(prob, waves, wing, state['bench'], multistart=False)])
    say(f'identify: local fit {fit.nfev} evaluations, {prob.model.runs} model runs')
    return p


def _cycles_needed(prior: ModelParams, steps: Sequence[StepData], opt: IdentifyOptions) -> int:
    """The fixed cycle count of the fit: ``opt.cycles``, or 1.5 x what the prior needs to settle.

    One batch of the prior at the step frequencies runs to its settle test; every later run then
    uses the same count (a count that varied with U and GJ would make the misfit jump).
    """
    from flapwing_sim.core.simulation import run_batch

    freqs = sorted({round(float(s.frequency_hz), 6) for s in steps})
    base = prior.with_values({'numerics.steps_per_cycle': opt.steps_per_cycle})
    try:
        results = run_batch([base.with_values({'kinematics.frequency': f}) for f in freqs])
    except ParameterError as err:
        raise IdentifyError(str(err)) from err
    need = max(r.cycles_run for r in results)
    return int(min(max(opt.cycles, math.ceil(1.5 * need)), prior.numerics.max_cycles))


def _fit_bench(
    prob: Problem,
    waves: Sequence[Wave],
    wing: FloatArray,
    p_b0: FloatArray,
    *,
    multistart: bool = True,
) -> FloatArray:
    """Bench terms at fixed wing parameters (model runs given): bounded least squares."""
    nw = wing.size
    lo, hi = prob.lower[nw:], prob.upper[nw:]

    def fun(pb: FloatArray) -> FloatArray:
        return prob.residual_with(waves, np.concatenate([wing, pb]))

    def jac(pb: FloatArray) -> FloatArray:
        return prob.bench_jacobian(waves, np.concatenate([wing, pb]))

    best: FloatArray | None = None
    best_cost = math.inf
    starts = [p_b0]
    if multistart and 'bench.delay_s' in prob.bench_keys:
        i = prob.bench_keys.index('bench.delay_s')
        for d in (0.005, 0.012):
            q = p_b0.copy()
            q[i] = d
            starts.append(q)
    for s in starts:
        r = least_squares(fun, np.clip(s, lo, hi), jac=jac, bounds=(lo, hi), x_scale='jac',
                          max_nfev=100, xtol=1e-10, ftol=1e-12)  # fmt: skip
        if r.cost < best_cost:
            best, best_cost = np.asarray(r.x), float(r.cost)
    assert best is not None
    return best


def residual_check(
    prob: Problem, waves: Sequence[Wave], bench: BenchParams, chi2: float, opt: IdentifyOptions
) -> tuple[bool, float, list[float], str]:
    """The residual check: ``(ok, worst fraction, per-step fractions, note)``.

    Failed when the largest per-step residual is both large against the waveform (harmonics
    1..K, ``max_residual_fraction``) and well beyond the noise (``min_significant_chi2``), or
    the reduced chi-square exceeds ``max_reduced_chi2``.
    """
    pred = prob.predicted(waves, bench)
    k = prob.k
    n_ch = 2 * k + 1
    fracs = []
    for j in range(len(prob.summaries)):
        frac = []
        for ch in range(2):
            m = prob.meas[j, ch * n_ch : (ch + 1) * n_ch]
            q = pred[j, ch * n_ch : (ch + 1) * n_ch]
            # RMS of the waveform (harmonics 1..K) and of the residual; c_k -> amplitude^2 / 2.
            sig = math.sqrt(0.5 * float(np.sum(m[1:] ** 2)))
            res = math.sqrt(0.5 * float(np.sum((m[1:] - q[1:]) ** 2)))
            frac.append(res / sig if sig > 0 else math.inf)
        fracs.append(max(frac))
    worst = max(fracs) if fracs else 0.0
    ok = not (
        (worst > opt.max_residual_fraction and chi2 > opt.min_significant_chi2)
        or chi2 > opt.max_reduced_chi2
    )
    if ok:
        note = (
            f'largest per-step residual {100 * worst:.2g} % of the waveform RMS '
            f'(limit {100 * opt.max_residual_fraction:.3g} %), reduced chi-square {chi2:.3g}'
        )
    else:
        note = (
            f'the model does not explain the data: largest per-step residual '
            f'{100 * worst:.2g} % of the waveform RMS (limit {100 * opt.max_residual_fraction:.3g}'
            f' %), reduced chi-square {chi2:.3g}; an effect the wing and bench models lack'
        )
    return ok, worst, fracs, note


def information_criterion(chi2_total: float, n_params: int, n_resid: int, name: str) -> float:
    """``chi^2 + p ln n`` (BIC) or ``chi^2 + 2 p`` (AIC) of a fit with whitened residuals.

    With the residuals divided by their standard errors, ``-2 ln L = chi^2 + const``.
    """
    if name == 'AIC':
        return chi2_total + 2.0 * n_params
    return chi2_total + n_params * math.log(max(n_resid, 1))


def _finish(
    prob: Problem,
    p: FloatArray,
    steps: Sequence[StepData],
    summaries: Sequence[StepSummary],
    opt: IdentifyOptions,
    scan_best: tuple[float, float],
    say: Callable[[str], None],
) -> Identification:
    point = prob.wing_of(p)
    (waves,) = prob.waves_for([point])
    bench = prob.bench_of(p)
    r = prob.residual_with(waves, p)
    jac = prob.jacobian(p)
    chi2_total = float(np.sum(r**2))
    dof = max(r.size - p.size, 1)
    chi2 = chi2_total / dof
    # Covariance of the whitened problem, widened by the misfit: a reduced chi-square above 1
    # says the errors are larger than the summaries' (a misfit the models do not carry).
    # A direction the data do not constrain gives its parameters an infinite error (a
    # pseudo-inverse would give them 0: "identified" to any precision).
    jtj = jac.T @ jac
    try:
        cov = robust_inverse(jtj) * max(chi2, 1.0)
    except np.linalg.LinAlgError:
        cov = np.full((p.size, p.size), np.nan)
    diag = np.diag(cov)
    se = np.where(np.isfinite(diag), np.sqrt(np.abs(diag)), np.inf)
    denom = np.outer(se, se)
    ok_d = np.isfinite(denom) & (denom > 0)
    corr = np.divide(cov, denom, out=np.full_like(cov, np.nan), where=ok_d)

    residual_ok, _, fracs, note = residual_check(prob, waves, bench, chi2, opt)
    say(f'identify: {note}')
    pred = prob.predicted(waves, bench)
    step_fits: list[StepFit] = []
    for j, (s, summ, w) in enumerate(zip(steps, summaries, waves, strict=True)):
        nrmse = _nrmse(prob, j, s, bench, w)
        step_fits.append(
            StepFit(
                frequency_hz=summ.frequency_hz,
                bench_mean_thrust=float(summ.thrust[0].real),
                model_mean_thrust=float(pred[j, 0]),
                wing_mean_thrust=float(w.thrust[0].real),
                thrust_nrmse=nrmse[0],
                lift_nrmse=nrmse[1],
                residual_fraction=fracs[j],
                samples=summ.samples,
                excluded_cycles=s.excluded_cycles,
                transient_cycles=s.transient_cycles,
                settled=w.settled,
                bench_mean_power_w=summ.mean_power_w,
            )
        )

    # Identifiability checks.
    params: dict[str, ParameterEstimate] = {}
    unsettled = [sf.frequency_hz for sf in step_fits if not sf.settled]
    nw = len(prob.wing_keys)
    for i, key in enumerate(prob.keys):
        spec = SPECS[key]
        reasons: list[str] = []
        span = spec.high - spec.low
        at_low = p[i] <= spec.low + 1e-4 * span
        # No backlash is a valid answer at the bound when the data pin it there.
        zero_backlash = key == 'bench.backlash_fraction' and at_low and se[i] <= spec.precision
        if (at_low or p[i] >= spec.high - 1e-4 * span) and not zero_backlash:
            reasons.append(f'at the bound of [{spec.low:g}, {spec.high:g}] {spec.unit}')
        for j2, other in enumerate(prob.keys):
            if j2 != i and math.isfinite(corr[i, j2]) and abs(corr[i, j2]) > opt.max_correlation:
                reasons.append(f'correlation {corr[i, j2]:+.3f} with {other}')
        need = spec.precision * (abs(p[i]) if spec.relative else 1.0)
        if not math.isfinite(se[i]) or se[i] > need:
            reasons.append(
                f'the data do not constrain it: standard error {se[i]:.3g} {spec.unit} > '
                f'{need:.3g} {spec.unit} required'
            )
        if i < nw and unsettled:
            reasons.append(f'model runs did not settle at f = {unsettled} Hz')
        # Every parameter of the joint fit, bench terms included: when the models do not
        # explain the data, none of its numbers is supported (seen on an emulated-chip bag:
        # backlash 0.379 +- 0.012 against a true 0.3, with the wing terms rejected).
        if not residual_ok:
            reasons.append('residual check failed: ' + note)
        params[key] = ParameterEstimate(
            key, float(p[i]), float(se[i]), not reasons, False,
            '; '.join(reasons) if reasons else None, spec.unit,
        )  # fmt: skip
    _group_delay(prob, p, np.asarray(cov, dtype=float), params,
                 None if residual_ok else 'residual check failed: ' + note)  # fmt: skip
    if GJ_KEY not in prob.wing_keys:
        params[GJ_KEY] = ParameterEstimate(
            GJ_KEY, point[1], math.nan, False, True, None, SPECS[GJ_KEY].unit
        )
    for spec in BENCH_SPECS:
        if spec.key not in params and spec.key not in POWER_KEYS:
            params[spec.key] = ParameterEstimate(
                spec.key, float(getattr(bench, spec.name)), math.nan, False, True, None, spec.unit
            )
    pf = fit_power(
        steps, waves, bench, enabled=opt.fit_power,
        residual_failed=None if residual_ok else note,
    )  # fmt: skip
    params.update(pf.params)
    bench = pf.bench
    step_fits = [
        replace(sf, model_mean_power_w=mp)
        for sf, mp in zip(step_fits, pf.model_mean_power_w, strict=True)
    ]
    if pf.used_samples:
        say(f'identify: power: {pf.note}')
    wing_vals = dict(zip(prob.all_wing, point, strict=True))
    wing = apply_wing(prob.model.params, wing_vals)
    freqs = prob.freqs
    final_bench = bench

    def predict(j: int, t: FloatArray, phase: FloatArray) -> tuple[FloatArray, FloatArray]:
        return _synth(prob, waves[j], final_bench, float(freqs[j]), t, phase)

    def wing_only(j: int, phase: FloatArray) -> tuple[FloatArray, FloatArray]:
        return synthesise(waves[j].thrust, phase), synthesise(waves[j].lift, phase)

    q = prob.walk_q
    return Identification(
        parameters=params,
        steps=tuple(step_fits),
        correlation=corr,
        fitted_keys=tuple(prob.keys),
        reduced_chi2=chi2,
        residual_ok=residual_ok,
        residual_note=note,
        model_runs=prob.model.runs,
        scan_best=scan_best,
        bench=bench,
        wing=wing,
        predict=predict,
        wing_only=wing_only,
        chi2=chi2_total,
        residuals=int(r.size),
        random_walk_n_per_sqrt_s=(math.sqrt(q[0]), math.sqrt(q[1])),
        power_note=pf.note,
        power_limited_samples=pf.limited_samples,
        criterion=information_criterion(chi2_total, p.size, r.size, opt.criterion),
    )


def _group_delay(
    prob: Problem,
    p: FloatArray,
    cov: FloatArray,
    params: dict[str, ParameterEstimate],
    failed: str | None = None,
) -> None:
    """Derived: the bench's total lag at low frequency, delay + zeta / (pi f_n) [s].

    At flap harmonics well below the load cell's natural frequency its phase is that of a delay
    ``2 zeta / w_n``; the data then fix the sum of the two lags better than the split (the
    delay, natural frequency and damping correlate), so the sum is reported on its own.
    """
    names = ('bench.delay_s', 'bench.natural_frequency_hz', 'bench.damping_ratio')
    if not all(n in prob.keys for n in names):
        return
    idx = [prob.keys.index(n) for n in names]
    d, fn, zeta = (float(p[i]) for i in idx)
    value = d + zeta / (math.pi * fn)
    grad = np.array([1.0, -zeta / (math.pi * fn * fn), 1.0 / (math.pi * fn)])
    sub = cov[np.ix_(idx, idx)]
    se = float(math.sqrt(max(float(grad @ sub @ grad), 0.0)))
    need = SPECS['bench.delay_s'].precision
    ok = math.isfinite(se) and se <= need
    reason = (
        None if ok else f'the data do not constrain it: standard error {se:.3g} s > {need:g} s'
    )
    if failed is not None:  # the fit as a whole is not supported (residual check)
        ok, reason = False, failed if reason is None else f'{reason}; {failed}'
    params[GROUP_DELAY_KEY] = ParameterEstimate(GROUP_DELAY_KEY, value, se, ok, False, reason, 's')


def _synth(
    prob: Problem, w: Wave, bench: BenchParams, f: float, t: FloatArray, phase: FloatArray
) -> tuple[FloatArray, FloatArray]:
    ks = np.arange(prob.k + 1)
    fk = f * ks
    tr = load_cell_response(fk, bench.natural_frequency_hz, bench.damping_ratio, prob.sample_rate)
    tr = tr * np.exp(-1j * TWO_PI * fk * bench.delay_s)
    xt = w.thrust - bench.backlash_fraction * w.peak * w.window
    ct = (xt + bench.residual_crosstalk_xz * w.lift) * tr * bench.gain_x
    cl = (w.lift + bench.residual_crosstalk_zx * xt) * tr * bench.gain_z
    thrust = synthesise(ct, phase) + bench.offset_x_n + bench.drift_x_n_per_s * t
    lift = synthesise(cl, phase) + bench.offset_z_n + bench.drift_z_n_per_s * t
    return thrust, lift


def _nrmse(prob: Problem, j: int, s: StepData, bench: BenchParams, w: Wave) -> tuple[float, float]:
    t = np.asarray(s.time_s, dtype=float)
    ph = s.phase()
    ok = np.isfinite(t) & np.isfinite(ph)
    thrust, lift = _synth(prob, w, bench, float(prob.freqs[j]), t[ok], ph[ok])
    out = []
    for meas, pred in ((s.thrust_n, thrust), (s.lift_n, lift)):
        m = np.asarray(meas, dtype=float)[ok]
        good = np.isfinite(m)
        scale = float(np.ptp(m[good])) if good.any() else 0.0
        rms = float(np.sqrt(np.mean((m[good] - pred[good]) ** 2)))
        out.append(rms / scale if scale > 0 else math.inf)
    return out[0], out[1]
