"""Trim the model to the bench: fit forward speed U (and optionally an effective GJ).

The paper (Section 7) tuned the forward, flapping-induced, speed of its static test stand until the
simulated lift and thrust matched the bench, over 2-8 Hz. This module does that with
``scipy.optimize.least_squares`` in two forms:

- :func:`trim_waveform`: one frequency, the measured thrust/lift samples against the model's
  settled-cycle waveform (an unknown phase offset between bench and model is fitted too);
- :func:`trim_mean_thrust`: a frequency sweep, the measured mean thrust per frequency (Fig. 8).

Both take a model callable ``simulate(forward_speed, torsional_stiffness, frequency) -> Waveform``
so that they can be tested with a synthetic model; :func:`model_simulator` adapts the real model
core. Model runs are cached (:class:`CachedModel`) because each costs tens of milliseconds and
finite differences revisit points. ROS-free (numpy/scipy only).

Uncertainties are standard errors from the Jacobian at the optimum, ``cov = s² (JᵀJ)⁻¹`` with
``s² = RSS / (m − p)`` (or the given absolute sigmas). They assume independent residuals: model
error that is systematic over the cycle (e.g. the backlash the paper saw in Fig. 17) makes them
optimistic.
"""

from __future__ import annotations

import math
from collections import OrderedDict
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from functools import cached_property
from typing import TYPE_CHECKING, Any, Protocol

import numpy as np
from numpy.typing import ArrayLike
from scipy.interpolate import CubicSpline
from scipy.optimize import least_squares

from flapwing_sim.core.compare import InputArray, LoadSeries
from flapwing_sim.core.signals import FloatArray

if TYPE_CHECKING:
    from flapwing_sim.core.params import ModelParams

TWO_PI = 2.0 * math.pi

#: A coarse scan over the paper's forward-speed range (Table 1: 2-8 m/s) [m/s]. The waveform
#: misfit of the model is multimodal in U (other phase branches give local minima), so pass
#: this as ``scan_speeds`` unless the start is known to lie in the right basin.
SCAN_SPEEDS_TABLE1 = tuple(2.0 + 0.5 * i for i in range(13))

#: Default bounds for the fitted parameters. U = 0 (hover, model.md) is legal; 30 m/s is far
#: beyond a flapping MAV's flight envelope. GJ spans two decades below and three above the
#: paper's 0.0025 N m^2 (Table 1).
DEFAULT_SPEED_BOUNDS = (0.0, 30.0)
DEFAULT_STIFFNESS_BOUNDS = (2.5e-5, 2.5)


class TrimError(ValueError):
    """Raised when a trim problem is ill-posed or the model returns unusable output."""


@dataclass(frozen=True, eq=False)
class Waveform:
    """One settled flapping cycle of the model, over the kinematic phase.

    Attributes:
        phase: Kinematic phase θ [rad], shape (m,), strictly increasing within one turn
            (``γ = A sin θ + γ_0``, paper Eq. 5). A closing sample at ``phase[0] + 2π`` is dropped.
        thrust: Vehicle thrust F_X [N], shape (m,).
        lift: Vehicle lift F_Z [N], shape (m,).
        settled: False when the model's settle test failed: the cycle is then one sample of a
            response that is not periodic (the printed parameter set has such regions), and
            the loads jump between neighbouring parameters.
    """

    phase: InputArray
    thrust: InputArray
    lift: InputArray
    settled: bool = True

    def __post_init__(self) -> None:
        ph = np.asarray(self.phase, dtype=np.float64)
        th = np.asarray(self.thrust, dtype=np.float64)
        li = np.asarray(self.lift, dtype=np.float64)
        if ph.ndim != 1 or th.shape != ph.shape or li.shape != ph.shape:
            shapes = f'{ph.shape}, {th.shape}, {li.shape}'
            msg = f'waveform phase, thrust, lift must be 1-D of one length, got {shapes}'
            raise TrimError(msg)
        if ph.size >= 2 and abs(ph[-1] - ph[0] - TWO_PI) < 1e-9 * TWO_PI:
            ph, th, li = ph[:-1], th[:-1], li[:-1]
        if ph.size < 4:
            msg = f'waveform needs at least 4 phase samples, got {ph.size}'
            raise TrimError(msg)
        if not (np.all(np.isfinite(ph)) and np.all(np.isfinite(th)) and np.all(np.isfinite(li))):
            msg = 'waveform holds non-finite values (did the model diverge?)'
            raise TrimError(msg)
        if np.any(np.diff(ph) <= 0.0) or ph[-1] - ph[0] >= TWO_PI:
            msg = 'waveform phase must increase strictly within one turn of 2π rad'
            raise TrimError(msg)
        object.__setattr__(self, 'phase', ph)
        object.__setattr__(self, 'thrust', th)
        object.__setattr__(self, 'lift', li)

    @property
    def mean_thrust(self) -> float:
        """Cycle-mean thrust [N] (periodic trapezoid rule over the phase)."""
        return self._periodic_mean(self.thrust)

    @property
    def mean_lift(self) -> float:
        """Cycle-mean lift [N] (periodic trapezoid rule over the phase)."""
        return self._periodic_mean(self.lift)

    def _periodic_mean(self, y: InputArray) -> float:
        x = np.append(self.phase, self.phase[0] + TWO_PI)
        return float(np.trapezoid(np.append(y, y[0]), x) / TWO_PI)

    @cached_property
    def _spline(self) -> CubicSpline:
        x = np.append(self.phase, self.phase[0] + TWO_PI)
        y = np.column_stack([self.thrust, self.lift])
        return CubicSpline(x, np.vstack([y, y[:1]]), axis=0, bc_type='periodic')

    def evaluate(self, phase: ArrayLike) -> FloatArray:
        """Thrust and lift [N] at any phases [rad] (periodic cubic spline), shape (n, 2)."""
        ph = np.asarray(phase, dtype=np.float64)
        wrapped = np.mod(ph - self.phase[0], TWO_PI) + self.phase[0]
        return np.asarray(self._spline(wrapped))


SimulateFn = Callable[[float, float, float], Waveform]
"""``simulate(forward_speed [m/s], torsional_stiffness [N m^2], frequency [Hz]) -> Waveform``."""


Key = tuple[float, float, float]
BatchFn = Callable[[Sequence[Key]], Sequence[Waveform]]
"""Optional vectorised model: a list of ``(U, GJ, f)`` to one waveform each, in order."""


class CachedModel:
    """Memoise a model callable on exact ``(forward_speed, torsional_stiffness, frequency)``.

    Args:
        simulate: The model.
        batch: Optional vectorised form of the model, used by :meth:`many` for the misses
            (e.g. one ``run_batch`` over all frequencies of a sweep).
        maxsize: Most cached waveforms (least recently used are evicted).
    """

    def __init__(
        self, simulate: SimulateFn, *, batch: BatchFn | None = None, maxsize: int = 512
    ) -> None:
        self._simulate = simulate
        self._batch = batch
        self._cache: OrderedDict[Key, Waveform] = OrderedDict()
        self.maxsize = maxsize
        self.evaluations = 0
        self.requests = 0
        self.unsettled = 0

    @staticmethod
    def _key(forward_speed: float, torsional_stiffness: float, frequency: float) -> Key:
        return (float(forward_speed), float(torsional_stiffness), float(frequency))

    def _store(self, key: Key, wave: object) -> Waveform:
        if not isinstance(wave, Waveform):
            msg = f'simulate{key} returned {type(wave).__name__}, expected Waveform'
            raise TrimError(msg)
        self.evaluations += 1
        self.unsettled += 0 if wave.settled else 1
        self._cache[key] = wave
        if len(self._cache) > self.maxsize:
            self._cache.popitem(last=False)
        return wave

    def _lookup(self, key: Key) -> Waveform | None:
        self.requests += 1
        hit = self._cache.get(key)
        if hit is not None:
            self._cache.move_to_end(key)
        return hit

    def __call__(
        self, forward_speed: float, torsional_stiffness: float, frequency: float
    ) -> Waveform:
        """Return the (cached) settled-cycle waveform."""
        key = self._key(forward_speed, torsional_stiffness, frequency)
        hit = self._lookup(key)
        return hit if hit is not None else self._store(key, self._simulate(*key))

    def many(self, keys: Sequence[Key]) -> list[Waveform]:
        """Waveforms for several ``(U, GJ, f)``; misses go through ``batch`` when given."""
        norm = [self._key(*k) for k in keys]
        found = {k: self._lookup(k) for k in norm}
        missing = list(dict.fromkeys(k for k, w in found.items() if w is None))
        if missing:
            if self._batch is not None:
                waves = list(self._batch(missing))
                if len(waves) != len(missing):
                    msg = f'batch model returned {len(waves)} waveforms for {len(missing)} cases'
                    raise TrimError(msg)
            else:
                waves = [self._simulate(*k) for k in missing]
            for k, w in zip(missing, waves, strict=True):
                found[k] = self._store(k, w)
        out = []
        for k in norm:
            wave = found[k]
            if wave is None:  # unreachable: every miss was just stored
                msg = f'no waveform for {k}'
                raise TrimError(msg)
            out.append(wave)
        return out


@dataclass(frozen=True)
class TrimResult:
    """Result of a trim fit.

    Attributes:
        forward_speed: Fitted forward speed U [m/s].
        forward_speed_stderr: Standard error of U [m/s] (NaN without residual degrees of freedom).
        torsional_stiffness: Fitted (or the fixed) effective torsional stiffness GJ [N m^2].
        torsional_stiffness_stderr: Standard error of GJ [N m^2] (NaN when GJ was held fixed).
        phase_offset: Fitted bench-minus-model phase offset δ [rad], wrapped to (−π, π]; the bench
            lags by ``δ / (2π f)`` seconds (NaN when not fitted).
        phase_offset_stderr: Standard error of δ [rad] (NaN when not fitted).
        speed_stiffness_correlation: Correlation of the U and GJ estimates [-] (NaN if GJ fixed).
        fit_stiffness: Whether GJ was fitted.
        residual_rms: RMS of the weighted residual at the optimum [-] (dimensionless: residuals
            are divided by the channel scale or the given sigma).
        channel_rmse: RMS of model − measurement per fitted channel at the optimum [N].
        dof: Residual degrees of freedom ``m − p``.
        unsettled: Model runs of this fit whose waveform was not settled
            (see :attr:`Waveform.settled`).
        evaluations: Model runs performed by this fit (cache misses; a warm cache shared
            between fits, e.g. window after window, makes this small).
        requests: Model calls of this fit including cache hits.
        nfev: Residual evaluations by the optimiser.
        success: True when ``least_squares`` converged (status > 0), U is not on a bound and
            the model settled at the optimum.
        message: The optimiser's message, plus notes (parameter on a bound, unsettled runs).
    """

    forward_speed: float
    forward_speed_stderr: float
    torsional_stiffness: float
    torsional_stiffness_stderr: float
    phase_offset: float
    phase_offset_stderr: float
    speed_stiffness_correlation: float
    fit_stiffness: bool
    residual_rms: float
    channel_rmse: Mapping[str, float]
    dof: int
    unsettled: int
    evaluations: int
    requests: int
    nfev: int
    success: bool
    message: str


def _check_range(name: str, value: float, lo: float, hi: float) -> None:
    if not (math.isfinite(value) and lo <= value <= hi):
        msg = f'{name} = {value!r} is outside its valid range [{lo!r}, {hi!r}]'
        raise TrimError(msg)


def _as_cached(simulate: SimulateFn | CachedModel) -> CachedModel:
    return simulate if isinstance(simulate, CachedModel) else CachedModel(simulate)


class _Problem(Protocol):
    def __call__(self, p: FloatArray) -> FloatArray: ...


def _solve(
    residual: _Problem,
    x0: FloatArray,
    lower: FloatArray,
    upper: FloatArray,
    *,
    diff_step: float,
    max_nfev: int,
) -> Any:
    return least_squares(
        residual,
        x0,
        bounds=(lower, upper),
        method='trf',
        x_scale=1.0,
        diff_step=diff_step,
        max_nfev=max_nfev,
        xtol=1e-10,
        ftol=1e-10,
        gtol=1e-10,
    )


def _covariance(jac: FloatArray, fun: FloatArray, dof: int, absolute: bool) -> FloatArray:
    """Parameter covariance from the Jacobian; NaN where undetermined."""
    p = jac.shape[1]
    jtj = jac.T @ jac
    try:
        inv = np.linalg.inv(jtj)
    except np.linalg.LinAlgError:
        return np.full((p, p), math.nan)
    if absolute:
        return np.asarray(inv)
    if dof <= 0:
        return np.full((p, p), math.nan)
    return np.asarray(inv * float(fun @ fun) / dof)


def _result(
    res: Any,
    *,
    names: Sequence[str],
    scales: FloatArray,
    dof: int,
    absolute_sigma: bool,
    fixed: Mapping[str, float],
    channel_rmse: Mapping[str, float],
    model: CachedModel,
    lower: FloatArray,
    upper: FloatArray,
    settled_at_optimum: bool,
    counters_before: tuple[int, int, int],
) -> TrimResult:
    x = np.asarray(res.x) * scales
    cov = _covariance(np.asarray(res.jac), np.asarray(res.fun), dof, absolute_sigma)
    cov = cov * np.outer(scales, scales)
    stderr = np.sqrt(np.abs(np.diag(cov)))
    values = dict(zip(names, x, strict=True))
    errors = dict(zip(names, stderr, strict=True))
    notes = []
    on_bound = False
    for i, name in enumerate(names):
        if name == 'phase_offset':
            continue
        span = upper[i] - lower[i]
        if min(res.x[i] - lower[i], upper[i] - res.x[i]) <= 1e-6 * span:
            notes.append(f'{name} is on its bound')
            on_bound = on_bound or name == 'forward_speed'
    evaluations = model.evaluations - counters_before[0]
    requests = model.requests - counters_before[1]
    unsettled = model.unsettled - counters_before[2]
    if unsettled:
        notes.append(f'{unsettled} of {evaluations} model runs did not settle')
    if not settled_at_optimum:
        notes.append('the model did not settle at the optimum: the fit is not reliable')
    corr = math.nan
    if 'torsional_stiffness' in names:
        i, j = names.index('forward_speed'), names.index('torsional_stiffness')
        denom = math.sqrt(abs(cov[i, i] * cov[j, j]))
        corr = float(cov[i, j] / denom) if denom > 0.0 else math.nan
    m = np.asarray(res.fun).size
    delta = values.get('phase_offset', math.nan)
    return TrimResult(
        forward_speed=float(values['forward_speed']),
        forward_speed_stderr=float(errors['forward_speed']),
        torsional_stiffness=float(
            values.get('torsional_stiffness', fixed.get('torsional_stiffness', math.nan))
        ),
        torsional_stiffness_stderr=float(errors.get('torsional_stiffness', math.nan)),
        phase_offset=float(math.remainder(delta, TWO_PI)) if math.isfinite(delta) else math.nan,
        phase_offset_stderr=float(errors.get('phase_offset', math.nan)),
        speed_stiffness_correlation=corr,
        fit_stiffness='torsional_stiffness' in names,
        residual_rms=float(np.sqrt(np.mean(np.asarray(res.fun) ** 2))) if m else math.nan,
        channel_rmse=dict(channel_rmse),
        dof=dof,
        unsettled=unsettled,
        evaluations=evaluations,
        requests=requests,
        nfev=int(res.nfev),
        success=bool(res.status > 0) and not on_bound and settled_at_optimum,
        message='; '.join([str(res.message), *notes]),
    )


def _fit_vector(
    u0: float,
    speed_bounds: tuple[float, float],
    fit_stiffness: bool,
    torsional_stiffness: float,
    stiffness_bounds: tuple[float, float],
) -> tuple[list[str], list[float], list[float], list[float], list[float]]:
    """Names, start, scales and bounds of the fitted vector (U, then optionally GJ).

    GJ is fitted in units of its starting value so that all parameters are O(1); the fitted
    value is ``p * scale``.
    """
    names = ['forward_speed']
    x0 = [u0]
    scales = [1.0]
    lower, upper = [float(speed_bounds[0])], [float(speed_bounds[1])]
    if fit_stiffness:
        names.append('torsional_stiffness')
        x0.append(1.0)
        scales.append(torsional_stiffness)
        lower.append(stiffness_bounds[0] / torsional_stiffness)
        upper.append(stiffness_bounds[1] / torsional_stiffness)
    return names, x0, scales, lower, upper


def _best_phase(
    wave: Waveform, cols: Sequence[int], theta: InputArray, meas: FloatArray, w: FloatArray
) -> float:
    """Phase offset [rad] minimising the weighted misfit, by a 256-point scan (no model runs).

    At most 2048 evenly strided samples are used: this only seeds the fit, which refines it.
    """
    stride = max(1, theta.size // 2048)
    th, ms = theta[::stride], meas[::stride]
    grid = np.linspace(0.0, TWO_PI, 256, endpoint=False)
    costs = [float(np.sum(((wave.evaluate(th - d)[:, cols] - ms) * w) ** 2)) for d in grid]
    return float(grid[int(np.argmin(costs))])


def trim_waveform(
    measured: LoadSeries,
    *,
    frequency: float,
    simulate: SimulateFn | CachedModel,
    initial_forward_speed: float,
    torsional_stiffness: float,
    fit_stiffness: bool = False,
    fit_phase: bool = True,
    t_origin: float | None = None,
    phase_offset: float | None = None,
    channels: Sequence[str] = ('thrust', 'lift'),
    channel_scale: Mapping[str, float] | None = None,
    speed_bounds: tuple[float, float] = DEFAULT_SPEED_BOUNDS,
    stiffness_bounds: tuple[float, float] = DEFAULT_STIFFNESS_BOUNDS,
    scan_speeds: Sequence[float] | None = None,
    diff_step: float = 1e-3,
    max_nfev: int = 60,
) -> TrimResult:
    """Fit U (and optionally GJ) so the model's settled cycle matches measured thrust and lift.

    Residuals are ``(model(θ_i − δ) − measured_i) / scale`` for every measured sample and fitted
    channel, with ``θ_i = 2π f (t_i − t_origin)`` and the model's waveform interpolated by a
    periodic cubic spline. The phase offset δ (the bench lagging the model) is a nuisance
    parameter fitted alongside, since the bench phase origin is not known (the paper shifted its
    data in time); its starting value comes from a scan over one turn at the starting speed.
    Each channel's scale defaults to the standard deviation of its measured samples, which
    weighs thrust and lift alike whatever their amplitudes.

    Args:
        measured: Bench loads at one steady flapping frequency (several settled cycles).
        frequency: Flapping frequency f [Hz], > 0.
        simulate: Model ``(U, GJ, f) -> Waveform`` (wrapped in a :class:`CachedModel` if needed).
        initial_forward_speed: Starting U [m/s].
        torsional_stiffness: GJ [N m^2]: fixed value, or the start when ``fit_stiffness``.
        fit_stiffness: Also fit an effective GJ.
        fit_phase: Fit the phase offset δ (else hold ``phase_offset``, default 0).
        t_origin: Phase-zero time of the measurement [s]; default its first stamp. Matters only
            when the phase is not fitted: then it must be a kinematic phase zero.
        phase_offset: Starting (or fixed) δ [rad]; default a scan when fitted, else 0.
        channels: Channels fitted, from ``('thrust', 'lift')``.
        channel_scale: Residual divisor per channel [N]; default the measured standard deviation.
        speed_bounds: Bounds on U [m/s].
        stiffness_bounds: Bounds on GJ [N m^2].
        scan_speeds: Optional speeds [m/s] scanned first; the best becomes the starting U.
        diff_step: Relative finite-difference step of ``least_squares``. Keep it well above the
            model's numerical noise (settling tolerance), which 1e-3 is for the real core.
        max_nfev: Most residual evaluations.

    Returns:
        The fit; see :class:`TrimResult`.

    Raises:
        TrimError: On invalid arguments or model output.
    """
    if not (math.isfinite(frequency) and frequency > 0.0):
        msg = f'frequency = {frequency!r} Hz must be finite and positive'
        raise TrimError(msg)
    _check_range('initial_forward_speed', initial_forward_speed, *speed_bounds)
    if fit_stiffness:
        _check_range('torsional_stiffness', torsional_stiffness, *stiffness_bounds)
    elif not (math.isfinite(torsional_stiffness) and torsional_stiffness > 0.0):
        msg = f'torsional_stiffness = {torsional_stiffness!r} N m^2 must be finite and positive'
        raise TrimError(msg)
    cols = []
    for name in channels:
        if name not in ('thrust', 'lift'):
            msg = f"channel {name!r} is not one of ('thrust', 'lift')"
            raise TrimError(msg)
        cols.append(0 if name == 'thrust' else 1)
    if not cols:
        msg = 'channels must name at least one of thrust, lift'
        raise TrimError(msg)
    model = _as_cached(simulate)
    before = (model.evaluations, model.requests, model.unsettled)
    meas = measured.values[:, cols]
    scale = np.array(
        [
            (channel_scale or {}).get(name, float(np.std(meas[:, k])))
            for k, name in enumerate(channels)
        ]
    )
    if np.any(~np.isfinite(scale)) or np.any(scale <= 0.0):
        msg = f'channel scales {scale.tolist()} N must be positive (constant measurement?)'
        raise TrimError(msg)
    w = 1.0 / scale
    origin = float(measured.t[0]) if t_origin is None else float(t_origin)
    theta = TWO_PI * frequency * (measured.t - origin)

    def wave_at(u: float, gj: float) -> Waveform:
        return model(u, gj, frequency)

    # Starting point: optional speed scan, each speed with its best phase offset.
    u0 = float(initial_forward_speed)
    if scan_speeds:
        for u in scan_speeds:
            _check_range('scan speed', float(u), *speed_bounds)
        waves = model.many([(float(u), torsional_stiffness, frequency) for u in scan_speeds])
        costs = []
        for wave in waves:
            d = _best_phase(wave, cols, theta, meas, w) if fit_phase else (phase_offset or 0.0)
            cost = float(np.sum(((wave.evaluate(theta - d)[:, cols] - meas) * w) ** 2))
            # An unsettled run's cost is one draw of a non-periodic response: do not start there.
            costs.append(cost if wave.settled else math.inf)
        if math.isfinite(min(costs)):
            u0 = float(scan_speeds[int(np.argmin(costs))])
    if fit_phase:
        wave0 = wave_at(u0, torsional_stiffness)
        d0 = (
            _best_phase(wave0, cols, theta, meas, w)
            if phase_offset is None
            else float(phase_offset)
        )
    else:
        d0 = 0.0 if phase_offset is None else float(phase_offset)

    names, x0, scales, lower, upper = _fit_vector(
        u0, speed_bounds, fit_stiffness, torsional_stiffness, stiffness_bounds
    )
    if fit_phase:
        names.append('phase_offset')
        x0.append(d0)
        scales.append(1.0)
        lower.append(-math.inf)
        upper.append(math.inf)
    sc = np.asarray(scales)

    def unpack(p: FloatArray) -> tuple[float, float, float]:
        vals = dict(zip(names, p * sc, strict=True))
        return (
            float(vals['forward_speed']),
            float(vals.get('torsional_stiffness', torsional_stiffness)),
            float(vals.get('phase_offset', d0)),
        )

    def residual(p: FloatArray) -> FloatArray:
        u, gj, d = unpack(p)
        pred = wave_at(u, gj).evaluate(theta - d)[:, cols]
        return np.asarray(((pred - meas) * w).ravel(order='F'))

    lo_arr, hi_arr = np.asarray(lower), np.asarray(upper)
    start = np.clip(np.asarray(x0, dtype=np.float64), lo_arr, hi_arr)
    res = _solve(residual, start, lo_arr, hi_arr, diff_step=diff_step, max_nfev=max_nfev)
    u, gj, d = unpack(np.asarray(res.x))
    final = wave_at(u, gj)
    pred = final.evaluate(theta - d)[:, cols]
    rmse = {
        name: float(np.sqrt(np.mean((pred[:, k] - meas[:, k]) ** 2)))
        for k, name in enumerate(channels)
    }
    return _result(
        res,
        names=names,
        scales=sc,
        dof=meas.size - len(names),
        absolute_sigma=False,
        fixed={'torsional_stiffness': torsional_stiffness},
        channel_rmse=rmse,
        model=model,
        lower=lo_arr,
        upper=hi_arr,
        settled_at_optimum=final.settled,
        counters_before=before,
    )


def trim_mean_thrust(
    frequencies: ArrayLike,
    mean_thrust: ArrayLike,
    *,
    simulate: SimulateFn | CachedModel,
    initial_forward_speed: float,
    torsional_stiffness: float,
    fit_stiffness: bool = False,
    sigma: ArrayLike | None = None,
    speed_bounds: tuple[float, float] = DEFAULT_SPEED_BOUNDS,
    stiffness_bounds: tuple[float, float] = DEFAULT_STIFFNESS_BOUNDS,
    scan_speeds: Sequence[float] | None = None,
    diff_step: float = 1e-3,
    max_nfev: int = 60,
) -> TrimResult:
    """Fit U (and optionally GJ) to the measured mean thrust over a frequency sweep (paper Fig. 8).

    Residuals are ``(model_mean_thrust(U, GJ, f_i) − measured_i) / sigma_i``. With ``sigma``
    (the standard error of each measured mean, e.g. the cycle-to-cycle scatter / sqrt(cycles)) the
    uncertainties are absolute; without it all points weigh 1 N⁻¹ and the covariance is scaled by
    the residual variance, which needs more frequencies than fitted parameters.

    Args:
        frequencies: Flapping frequencies [Hz], shape (m,), each > 0.
        mean_thrust: Measured mean thrust per frequency [N], shape (m,).
        simulate: Model ``(U, GJ, f) -> Waveform`` (wrapped in a :class:`CachedModel` if needed).
        initial_forward_speed: Starting U [m/s].
        torsional_stiffness: GJ [N m^2]: fixed value, or the start when ``fit_stiffness``.
        fit_stiffness: Also fit an effective GJ.
        sigma: Standard error of each measured mean [N], shape (m,), > 0; optional.
        speed_bounds: Bounds on U [m/s].
        stiffness_bounds: Bounds on GJ [N m^2].
        scan_speeds: Optional speeds [m/s] scanned first; the best becomes the starting U.
        diff_step: Relative finite-difference step of ``least_squares``.
        max_nfev: Most residual evaluations.

    Returns:
        The fit; ``phase_offset`` is NaN.

    Raises:
        TrimError: On invalid arguments or model output.
    """
    f = np.atleast_1d(np.asarray(frequencies, dtype=np.float64))
    y = np.atleast_1d(np.asarray(mean_thrust, dtype=np.float64))
    if f.ndim != 1 or f.shape != y.shape or f.size == 0:
        msg = f'frequencies and mean_thrust must be 1-D of one length, got {f.shape}, {y.shape}'
        raise TrimError(msg)
    if not (np.all(np.isfinite(f)) and np.all(f > 0.0) and np.all(np.isfinite(y))):
        msg = 'frequencies must be finite and positive [Hz], mean_thrust finite [N]'
        raise TrimError(msg)
    if sigma is None:
        s = np.ones_like(y)
    else:
        s = np.broadcast_to(np.asarray(sigma, dtype=np.float64), y.shape).copy()
        if not (np.all(np.isfinite(s)) and np.all(s > 0.0)):
            msg = 'sigma must be finite and positive [N]'
            raise TrimError(msg)
    _check_range('initial_forward_speed', initial_forward_speed, *speed_bounds)
    if fit_stiffness:
        _check_range('torsional_stiffness', torsional_stiffness, *stiffness_bounds)
    n_par = 2 if fit_stiffness else 1
    model = _as_cached(simulate)
    before = (model.evaluations, model.requests, model.unsettled)

    def predict(u: float, gj: float) -> FloatArray:
        return np.array([w.mean_thrust for w in model.many([(u, gj, float(fi)) for fi in f])])

    u0 = float(initial_forward_speed)
    if scan_speeds:
        for u in scan_speeds:
            _check_range('scan speed', float(u), *speed_bounds)
        # One batch for the whole scan (every speed at every frequency).
        waves = model.many(
            [(float(u), torsional_stiffness, float(fi)) for u in scan_speeds for fi in f]
        )
        costs = []
        for i in range(len(scan_speeds)):
            chunk = waves[i * f.size : (i + 1) * f.size]
            pred = np.array([wv.mean_thrust for wv in chunk])
            ok = all(wv.settled for wv in chunk)
            costs.append(float(np.sum(((pred - y) / s) ** 2)) if ok else math.inf)
        if math.isfinite(min(costs)):
            u0 = float(scan_speeds[int(np.argmin(costs))])
    names, x0, sc, lower, upper = _fit_vector(
        u0, speed_bounds, fit_stiffness, torsional_stiffness, stiffness_bounds
    )
    scales = np.asarray(sc)

    def residual(p: FloatArray) -> FloatArray:
        vals = p * scales
        gj = float(vals[1]) if fit_stiffness else torsional_stiffness
        return (predict(float(vals[0]), gj) - y) / s

    lo_arr, hi_arr = np.asarray(lower), np.asarray(upper)
    start = np.clip(np.asarray(x0, dtype=np.float64), lo_arr, hi_arr)
    res = _solve(residual, start, lo_arr, hi_arr, diff_step=diff_step, max_nfev=max_nfev)
    fitted = np.asarray(res.x) * scales
    gj_fit = float(fitted[1]) if fit_stiffness else torsional_stiffness
    pred = predict(float(fitted[0]), gj_fit)
    finals = model.many([(float(fitted[0]), gj_fit, float(fi)) for fi in f])
    return _result(
        res,
        names=names,
        scales=scales,
        dof=y.size - n_par,
        absolute_sigma=sigma is not None,
        fixed={'torsional_stiffness': torsional_stiffness},
        channel_rmse={'mean_thrust': float(np.sqrt(np.mean((pred - y) ** 2)))},
        model=model,
        lower=lo_arr,
        upper=hi_arr,
        settled_at_optimum=all(w.settled for w in finals),
        counters_before=before,
    )


# --------------------------------------------------------------------------------------------
# Adapter to the model core
# --------------------------------------------------------------------------------------------


class CoreModel:
    """The aeroelastic model core as a trim model: ``(U, GJ, f) -> Waveform`` and a batch form.

    Each call runs :func:`flapwing_sim.core.simulation.run_batch` on ``params`` with
    ``flight.forward_speed``, ``vehicle.torsional_stiffness`` and ``kinematics.frequency``
    replaced, and returns the vehicle thrust and lift of the last cycle over the flap phase.

    Finite differences need outputs that are smooth in the parameters. Stopping at "settled"
    makes the result depend on how many cycles ran, a step change of the order of the settle
    tolerance; hence the default tolerance here is tightened to 1e-5 (derivatives then vary by
    <1 % between neighbouring 1e-3 steps on the reference case, against ~10 % at the model's
    default 1e-3), or pass a fixed ``cycles``.

    Args:
        params: Base parameters.
        cycles: Run exactly this many cycles; None runs to settled (at most
            ``numerics.max_cycles``).
        settle_tolerance: ``numerics.settle_tolerance`` used when ``cycles`` is None; None keeps
            the value in ``params``.
        require_settled: Raise :class:`TrimError` for a case that did not settle (else count it
            in :attr:`unsettled` and use its last cycle).
    """

    def __init__(
        self,
        params: ModelParams,
        *,
        cycles: int | None = None,
        settle_tolerance: float | None = 1e-5,
        require_settled: bool = False,
    ) -> None:
        if cycles is None and settle_tolerance is not None:
            params = params.with_values({'numerics.settle_tolerance': settle_tolerance})
        self.params = params
        self.cycles = cycles
        self.require_settled = require_settled
        self.unsettled = 0

    def _case(self, key: Key) -> ModelParams:
        u, gj, f = key
        return self.params.with_values(
            {
                'flight.forward_speed': u,
                'vehicle.torsional_stiffness': gj,
                'kinematics.frequency': f,
            }
        )

    def batch(self, keys: Sequence[Key]) -> list[Waveform]:
        """Run several cases in one vectorised batch; one waveform per key, in order.

        Raises:
            TrimError: A case diverged, did not settle (with ``require_settled``), or a value
                is outside the model's parameter ranges.
        """
        # Imported here so that the trim maths stay importable (and testable) on their own.
        from flapwing_sim.core.simulation import run_batch
        from flapwing_sim.errors import ParameterError

        try:
            results = run_batch([self._case(k) for k in keys], cycles=self.cycles)
        except ParameterError as err:
            raise TrimError(str(err)) from err
        out = []
        for key, res in zip(keys, results, strict=True):
            if res.error:
                msg = f'model run at (U, GJ, f) = {key} failed: {res.error}'
                raise TrimError(msg)
            if self.cycles is None and not res.settled:
                if self.require_settled:
                    msg = f'model run at (U, GJ, f) = {key} did not settle in {res.cycles_run}'
                    raise TrimError(msg)
                self.unsettled += 1
            wave = res.waveform
            out.append(Waveform(wave.phase, wave.thrust, wave.lift, settled=bool(res.settled)))
        return out

    def __call__(
        self, forward_speed: float, torsional_stiffness: float, frequency: float
    ) -> Waveform:
        """One case (see :meth:`batch`)."""
        return self.batch([(forward_speed, torsional_stiffness, frequency)])[0]


def model_simulator(
    params: ModelParams,
    *,
    cycles: int | None = None,
    settle_tolerance: float | None = 1e-5,
    require_settled: bool = False,
    maxsize: int = 512,
) -> CachedModel:
    """The model core wrapped for trimming: a :class:`CachedModel` over :class:`CoreModel`.

    Args:
        params: Base ``ModelParams`` (geometry, air data, numerics); U, GJ and f are replaced.
        cycles: See :class:`CoreModel`.
        settle_tolerance: See :class:`CoreModel`.
        require_settled: See :class:`CoreModel`.
        maxsize: Cache size.

    Returns:
        A cached model to pass as ``simulate`` to :func:`trim_waveform` or
        :func:`trim_mean_thrust` (sweeps then run all frequencies in one batch).
    """
    core = CoreModel(
        params, cycles=cycles, settle_tolerance=settle_tolerance, require_settled=require_settled
    )
    return CachedModel(core, batch=core.batch, maxsize=maxsize)
