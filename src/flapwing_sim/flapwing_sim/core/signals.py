"""Stamped-signal maths for comparing a simulation with the bench (ROS-free: numpy/scipy only).

Conventions shared by :mod:`flapwing_sim.core.compare` and :mod:`flapwing_sim.core.trim`:

- Times are float seconds on one clock (header stamps, converted once in ``conversions.py``).
- Time shift: ``shift`` [s] is the delay of a signal relative to a reference,
  ``sig(t + shift) ≈ ref(t)``; positive means the signal lags. The paper (Section 7, Figs. 16-17)
  shifted its bench data in time to match the model's phase, i.e. it plotted ``bench(t + shift)``.
- Harmonic phase uses the sine convention of the flap angle (paper Eq. 5, model.md "Kinematics"):
  ``x(t) ≈ a_0 + Σ_k M_k sin(k θ + φ_k)`` with ``θ = 2π f (t − t_origin)``. With ``t_origin`` at a
  kinematic phase zero (flap angle crossing its mean upwards) ``φ_1`` of the flap angle is 0.
- Phase differences are wrapped to (−π, π].
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy import signal as sp_signal
from scipy.interpolate import CubicSpline
from scipy.optimize import minimize_scalar

FloatArray = NDArray[np.float64]

#: Harmonics 0..6 of the flapping frequency, as the model core reports them (issue 3, ``--json``).
DEFAULT_HARMONICS = 6


class SignalError(ValueError):
    """Raised when a stamped signal is unusable (bad stamps, too short, no overlap, gaps)."""


def as_stamped(
    t: ArrayLike, x: ArrayLike, *, name: str = 'signal'
) -> tuple[FloatArray, FloatArray]:
    """Validate a stamped signal and return it as float arrays.

    Args:
        t: Stamps [s], shape (n,), finite and strictly increasing, n >= 2.
        x: Samples, shape (n,) or (n, k), finite.
        name: Name used in error messages.

    Returns:
        ``(t, x)`` as float64 arrays; ``x`` keeps its shape.

    Raises:
        SignalError: If the shapes disagree, a value is not finite or the stamps do not increase.
    """
    t_arr = np.asarray(t, dtype=np.float64)
    x_arr = np.asarray(x, dtype=np.float64)
    if t_arr.ndim != 1 or t_arr.size < 2:
        msg = f'{name}: stamps must be a 1-D array of at least 2 values, got shape {t_arr.shape}'
        raise SignalError(msg)
    if x_arr.ndim not in (1, 2) or x_arr.shape[0] != t_arr.size:
        n = t_arr.size
        msg = f'{name}: samples must have shape ({n},) or ({n}, k), got {x_arr.shape}'
        raise SignalError(msg)
    if not np.all(np.isfinite(t_arr)):
        msg = f'{name}: {int(np.sum(~np.isfinite(t_arr)))} stamps are not finite'
        raise SignalError(msg)
    if not np.all(np.isfinite(x_arr)):
        bad = int(np.sum(~np.isfinite(x_arr)))
        msg = f'{name}: {bad} samples are not finite (drop them before comparing)'
        raise SignalError(msg)
    steps = np.diff(t_arr)
    if np.any(steps <= 0.0):
        bad = int(np.argmax(steps <= 0.0))
        msg = (
            f'{name}: stamps must be strictly increasing; t[{bad + 1}] = {t_arr[bad + 1]!r} s '
            f'<= t[{bad}] = {t_arr[bad]!r} s'
        )
        raise SignalError(msg)
    return t_arr, x_arr


def median_sample_period(t: ArrayLike) -> float:
    """Median stamp spacing [s] of increasing stamps ``t`` (shape (n,), n >= 2)."""
    return float(np.median(np.diff(np.asarray(t, dtype=np.float64))))


def wrap_phase(phase: float) -> float:
    """Wrap an angle [rad] to (−π, π]."""
    wrapped = math.remainder(phase, 2.0 * math.pi)
    return math.pi if wrapped == -math.pi else wrapped


def max_gap(t: ArrayLike) -> float:
    """Largest stamp spacing [s] of increasing stamps ``t`` (shape (n,))."""
    t_arr = np.asarray(t, dtype=np.float64)
    return float(np.max(np.diff(t_arr))) if t_arr.size > 1 else math.inf


# --------------------------------------------------------------------------------------------
# Resampling onto a common grid
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class CommonGrid:
    """Two signals on one uniform grid over the overlap of their stamps.

    Attributes:
        t: Grid times [s] on the clock of signal ``a``, shape (n,), uniform spacing ``dt``.
        a: Signal ``a`` linearly interpolated at ``t``, shape (n,) or (n, k).
        b: Signal ``b`` linearly interpolated at ``t + shift_b``, shape (n,) or (n, k).
        dt: Grid spacing [s].
        shift_b: Delay of ``b`` that was removed [s] (``b`` was read at ``t + shift_b``).
    """

    t: FloatArray
    a: FloatArray
    b: FloatArray
    dt: float
    shift_b: float


def _interp(t_new: FloatArray, t: FloatArray, x: FloatArray) -> FloatArray:
    if x.ndim == 1:
        return np.interp(t_new, t, x)
    return np.column_stack([np.interp(t_new, t, x[:, j]) for j in range(x.shape[1])])


def resample_common(
    t_a: ArrayLike,
    x_a: ArrayLike,
    t_b: ArrayLike,
    x_b: ArrayLike,
    *,
    dt: float | None = None,
    shift_b: float = 0.0,
    start: float | None = None,
    end: float | None = None,
) -> CommonGrid:
    """Resample two stamped signals onto one uniform grid over their overlap (linearly).

    Args:
        t_a: Stamps of signal ``a`` [s], shape (n_a,), strictly increasing.
        x_a: Samples of ``a``, shape (n_a,) or (n_a, k).
        t_b: Stamps of signal ``b`` [s], shape (n_b,), strictly increasing.
        x_b: Samples of ``b``, shape (n_b,) or (n_b, k).
        dt: Grid spacing [s]; default the smaller of the two median stamp spacings.
        shift_b: Delay of ``b`` to remove [s]: ``b`` is read at ``t + shift_b`` (see module doc).
        start: Optional earliest grid time [s] (clipped to the overlap).
        end: Optional latest grid time [s] (clipped to the overlap).

    Returns:
        The common grid; grid times lie on ``a``'s clock.

    Raises:
        SignalError: If a signal is invalid or the overlap holds fewer than 2 grid points.
    """
    ta, xa = as_stamped(t_a, x_a, name='signal a')
    tb, xb = as_stamped(t_b, x_b, name='signal b')
    if dt is None:
        dt = min(median_sample_period(ta), median_sample_period(tb))
    if not (math.isfinite(dt) and dt > 0.0):
        msg = f'dt must be a finite positive time step in s, got {dt!r}'
        raise SignalError(msg)
    lo = max(ta[0], tb[0] - shift_b)
    hi = min(ta[-1], tb[-1] - shift_b)
    if start is not None:
        lo = max(lo, start)
    if end is not None:
        hi = min(hi, end)
    # The 1e-9 guard keeps a grid point that falls on `hi` up to rounding.
    n = math.floor((hi - lo) / dt + 1e-9) + 1 if hi >= lo else 0
    if n < 2:
        msg = (
            f'signals overlap on [{lo!r}, {hi!r}] s (shift_b = {shift_b!r} s), '
            f'fewer than 2 grid points at dt = {dt!r} s'
        )
        raise SignalError(msg)
    grid = lo + dt * np.arange(n)
    return CommonGrid(
        t=grid, a=_interp(grid, ta, xa), b=_interp(grid + shift_b, tb, xb), dt=dt, shift_b=shift_b
    )


# --------------------------------------------------------------------------------------------
# Time shift by cross-correlation
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class TimeShift:
    """Estimated delay of a signal relative to a reference.

    Attributes:
        shift: Delay [s]: ``sig(t + shift) ≈ ref(t)``; positive when the signal lags the reference.
        stderr: Standard error of ``shift`` [s] from the residual of
            ``sig(t) ≈ g ref(t − shift) + c`` and the slope of the reference (Gauss-Newton;
            assumes white noise on the signal and a noise-free reference; correlated model error
            makes it optimistic). 0 if the fit is exact.
        correlation: Pearson correlation at ``shift``, averaged over channels [-].
        coarse_shift: FFT cross-correlation peak with parabolic interpolation [s].
        sample_period: Spacing of the common grid used for the coarse search [s].
        max_shift: Search bound [s]: ``|shift| <= max_shift``.
        at_bound: True when the correlation peak sits on the search bound (no interior maximum;
            the estimate is then only a bound).
        samples: Signal samples used in the refinement.
    """

    shift: float
    stderr: float
    correlation: float
    coarse_shift: float
    sample_period: float
    max_shift: float
    at_bound: bool
    samples: int

    @property
    def shift_samples(self) -> float:
        """The shift in units of the grid sample period [-]."""
        return self.shift / self.sample_period


def _as_2d(x: FloatArray) -> FloatArray:
    return x[:, np.newaxis] if x.ndim == 1 else x


def _standardise(x: FloatArray) -> tuple[FloatArray, NDArray[np.bool_]]:
    """Columns with mean removed and unit std; second value marks columns with nonzero spread."""
    centred = x - x.mean(axis=0)
    std = centred.std(axis=0)
    usable = std > 1e-12 * np.maximum(np.max(np.abs(x), axis=0), 1e-300)
    out = np.zeros_like(centred)
    out[:, usable] = centred[:, usable] / std[usable]
    return out, usable


def estimate_time_shift(
    t_ref: ArrayLike,
    x_ref: ArrayLike,
    t_sig: ArrayLike,
    x_sig: ArrayLike,
    *,
    max_shift: float,
    dt: float | None = None,
    xatol: float | None = None,
) -> TimeShift:
    """Estimate the delay of ``sig`` relative to ``ref`` with sub-sample accuracy.

    Both signals are resampled by stamps onto a common uniform grid over their overlap; each
    channel is standardised (which removes offsets and gains), the channel cross-correlations
    (FFT) are summed and normalised by the overlap length, and the peak within ``±max_shift`` is
    located with parabolic interpolation. The estimate is then refined by maximising, with bounded
    Brent search (``scipy.optimize.minimize_scalar``), the Pearson correlation between the
    signal's raw samples and a cubic spline through the reference read at the shifted stamps.
    Cubic splines make the objective smooth in the shift (linear interpolation would make it
    piecewise linear, with its maximum pinned to a sample). Give the cleaner signal (the
    simulation) as the reference: its spline is read between samples, the other's noise is not.

    Periodic signals repeat their correlation every period, so bound the search to half a
    flapping period (``max_shift = 0.5 / f``) and pass several channels (thrust and lift together):
    thrust alone is dominated by 2f and is ambiguous beyond a quarter period.

    Args:
        t_ref: Reference stamps [s], shape (n,), strictly increasing (e.g. the simulation).
        x_ref: Reference samples, shape (n,) or (n, k).
        t_sig: Signal stamps [s], shape (m,), strictly increasing (e.g. the bench).
        x_sig: Signal samples, shape (m,) or (m, k), same channels as ``x_ref``.
        max_shift: Search bound [s], > 0.
        dt: Coarse grid spacing [s]; default the smaller median stamp spacing.
        xatol: Absolute tolerance of the refinement [s]; default 1e-4 of the grid spacing.

    Returns:
        The estimate.

    Raises:
        SignalError: If the inputs are invalid, too short, or constant in every channel.
    """
    tr, xr = as_stamped(t_ref, x_ref, name='reference')
    ts, xs = as_stamped(t_sig, x_sig, name='signal')
    # Work relative to the first reference stamp: splines and grids over epoch stamps (~1e9 s)
    # would otherwise lose digits in every difference. The shift is origin-free.
    t_zero = float(tr[0])
    tr, ts = tr - t_zero, ts - t_zero
    xr2, xs2 = _as_2d(xr), _as_2d(xs)
    if xr2.shape[1] != xs2.shape[1]:
        msg = f'reference has {xr2.shape[1]} channels, signal has {xs2.shape[1]}'
        raise SignalError(msg)
    if not (math.isfinite(max_shift) and max_shift > 0.0):
        msg = f'max_shift must be a finite positive time in s, got {max_shift!r}'
        raise SignalError(msg)
    grid = resample_common(tr, xr2, ts, xs2, dt=dt)
    n = grid.t.size
    if n < 8:
        msg = f'signals overlap on only {n} grid points; need at least 8 for a time shift'
        raise SignalError(msg)
    step = grid.dt
    a, usable_a = _standardise(grid.a)
    b, usable_b = _standardise(grid.b)
    usable = usable_a & usable_b
    if not np.any(usable):
        msg = 'every channel is constant on the overlap: the time shift is undefined'
        raise SignalError(msg)

    # Coarse: overlap-normalised (unbiased) cross-correlation summed over usable channels.
    lags = sp_signal.correlation_lags(n, n, mode='full')
    corr = np.zeros(lags.size)
    for j in np.flatnonzero(usable):
        corr += sp_signal.correlate(b[:, j], a[:, j], mode='full', method='fft')
    max_lag = min(math.floor(max_shift / step + 1e-9), n - 4)
    sel = np.abs(lags) <= max_lag
    lag_sel = lags[sel]
    c = corr[sel] / (n - np.abs(lag_sel))
    i = int(np.argmax(c))
    at_bound = i in (0, c.size - 1)
    frac = 0.0
    if not at_bound:
        denom = c[i - 1] - 2.0 * c[i] + c[i + 1]
        if denom < 0.0:
            frac = float(np.clip(0.5 * (c[i - 1] - c[i + 1]) / denom, -0.5, 0.5))
    coarse = float((lag_sel[i] + frac) * step)

    # Fine: maximise the Pearson correlation between the signal's raw samples and a cubic spline
    # of the reference read at the continuously shifted stamps t_i - tau. Interpolating the
    # reference (the clean simulation), not the noisy signal, matters: interpolated noise has
    # less variance mid-way between samples, which would bias a normalised objective towards
    # half-sample shifts. Normalising (rather than maximising a bare covariance) removes the
    # bias from the reference's energy changing at the window edges with the shift.
    cols = np.flatnonzero(usable)
    ref_spline = CubicSpline(tr, xr2[:, cols], axis=0)
    tol = 1e-4 * step if xatol is None else xatol
    lo, hi = max(coarse - step, -max_shift), min(coarse + step, max_shift)
    best = coarse
    for _ in range(4):
        mask = (ts - hi >= tr[0]) & (ts - lo <= tr[-1])
        t_use = ts[mask]
        if t_use.size < 8:
            msg = f'only {t_use.size} signal samples overlap the reference for every trial shift'
            raise SignalError(msg)
        sig_std, ok = _standardise(xs2[mask][:, cols])
        if not np.any(ok):
            msg = 'the signal is constant where it overlaps the reference'
            raise SignalError(msg)

        def neg_corr(
            tau: float, t_use: FloatArray = t_use, sig_std: FloatArray = sig_std
        ) -> float:
            ref_std, _ = _standardise(ref_spline(t_use - tau))
            return -float(np.mean(np.sum(sig_std * ref_std, axis=0))) / t_use.size

        res = minimize_scalar(neg_corr, bounds=(lo, hi), method='bounded', options={'xatol': tol})
        best = float(res.x)
        # Recentre when Brent stops on a bracket edge that is not the search bound.
        near_lo = best - lo < 4.0 * tol and lo > -max_shift
        near_hi = hi - best < 4.0 * tol and hi < max_shift
        if not (near_lo or near_hi):
            break
        lo, hi = max(best - step, -max_shift), min(best + step, max_shift)
    at_bound = at_bound or abs(best) >= max_shift - 4.0 * tol

    # Standard error: sig(t_i) = g ref(t_i - tau) + c + e_i with white e; the Gauss-Newton
    # information for tau is sum (g ref'(t_i - tau))^2 / var(e), summed over channels.
    model = ref_spline(t_use - best)
    dmodel = ref_spline.derivative()(t_use - best)
    y = xs2[mask][:, cols]
    info = 0.0
    corr_vals = []
    exact = False
    for col in range(cols.size):
        design = np.column_stack([model[:, col], np.ones(t_use.size)])
        coef, *_ = np.linalg.lstsq(design, y[:, col], rcond=None)
        resid = y[:, col] - design @ coef
        sigma2 = float(resid @ resid) / max(t_use.size - 3, 1)
        slope2 = float(np.sum((coef[0] * dmodel[:, col]) ** 2))
        if sigma2 <= 1e-24 * max(float(np.var(y[:, col])), 1e-300):
            exact = True
        elif slope2 > 0.0:
            info += slope2 / sigma2
        corr_vals.append(float(np.corrcoef(model[:, col], y[:, col])[0, 1]))
    stderr = 0.0 if exact else (1.0 / math.sqrt(info) if info > 0.0 else math.inf)
    return TimeShift(
        shift=best,
        stderr=stderr,
        correlation=float(np.mean(corr_vals)),
        coarse_shift=coarse,
        sample_period=step,
        max_shift=float(max_shift),
        at_bound=bool(at_bound),
        samples=int(t_use.size),
    )


# --------------------------------------------------------------------------------------------
# Harmonics at a known frequency
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Harmonics:
    """Least-squares harmonic fit of one signal at a known fundamental frequency.

    ``x(t) ≈ mean + Σ_{k=1..K} magnitudes[k] sin(k θ + phases[k])``, ``θ = 2π f (t − t_origin)``.

    Attributes:
        frequency: Fundamental frequency f [Hz].
        t_origin: Time of phase zero [s].
        mean: Fitted constant term a_0 [signal units] (robust to a non-integer number of cycles).
        magnitudes: Amplitudes M_0..M_K [signal units]; ``M_0 = |a_0|``, ``M_k`` (k >= 1) is the
            amplitude (half peak-to-peak) of the k-th harmonic.
        phases: Phases φ_0..φ_K [rad] in (−π, π], sine convention; φ_0 is 0 (π if the mean < 0).
        residual_rms: RMS of the fit residual [signal units].
        samples: Samples fitted.
    """

    frequency: float
    t_origin: float
    mean: float
    magnitudes: tuple[float, ...]
    phases: tuple[float, ...]
    residual_rms: float
    samples: int

    @property
    def n_harmonics(self) -> int:
        """Highest harmonic order K fitted."""
        return len(self.magnitudes) - 1

    def evaluate(self, t: ArrayLike) -> FloatArray:
        """The fitted series at times ``t`` [s] (any shape)."""
        t_arr = np.asarray(t, dtype=np.float64)
        theta = 2.0 * np.pi * self.frequency * (t_arr - self.t_origin)
        out = np.full(t_arr.shape, self.mean)
        for k in range(1, len(self.magnitudes)):
            out += self.magnitudes[k] * np.sin(k * theta + self.phases[k])
        return out


def _harmonic_design(theta: FloatArray, n_harmonics: int) -> FloatArray:
    cols = [np.ones_like(theta)]
    for k in range(1, n_harmonics + 1):
        cols += [np.sin(k * theta), np.cos(k * theta)]
    return np.column_stack(cols)


def fit_harmonics_multi(
    t: ArrayLike,
    x: ArrayLike,
    frequency: float,
    *,
    n_harmonics: int = DEFAULT_HARMONICS,
    t_origin: float = 0.0,
) -> list[Harmonics]:
    """Least-squares harmonic fit of several channels sampled at the same stamps.

    Args:
        t: Stamps [s], shape (n,), strictly increasing.
        x: Samples, shape (n,) or (n, k).
        frequency: Fundamental frequency [Hz], > 0.
        n_harmonics: Highest harmonic K >= 0.
        t_origin: Time of phase zero [s]. Keep it near the data: θ loses precision for large
            ``t − t_origin`` (epoch stamps).

    Returns:
        One fit per channel.

    Raises:
        SignalError: If the frequency is invalid, there are fewer than 2K + 2 samples, the
            K-th harmonic is above the Nyquist frequency of the median stamp spacing, or the fit
            is rank deficient (e.g. the data span too little of a cycle).
    """
    ts, xs = as_stamped(t, x, name='harmonic fit')
    if not (math.isfinite(frequency) and frequency > 0.0):
        msg = f'frequency must be a finite positive value in Hz, got {frequency!r}'
        raise SignalError(msg)
    if n_harmonics < 0:
        msg = f'n_harmonics must be >= 0, got {n_harmonics!r}'
        raise SignalError(msg)
    ncoef = 2 * n_harmonics + 1
    if ts.size < ncoef + 1:
        msg = f'{ts.size} samples cannot fit {n_harmonics} harmonics (need >= {ncoef + 1})'
        raise SignalError(msg)
    nyquist = 0.5 / median_sample_period(ts)
    if n_harmonics * frequency >= nyquist:
        msg = (
            f'harmonic {n_harmonics} of {frequency!r} Hz is at or above the Nyquist frequency '
            f'{nyquist!r} Hz of the samples'
        )
        raise SignalError(msg)
    theta = 2.0 * np.pi * frequency * (ts - t_origin)
    design = _harmonic_design(theta, n_harmonics)
    x2 = _as_2d(xs)
    coef, _, rank, _ = np.linalg.lstsq(design, x2, rcond=None)
    if rank < ncoef:
        msg = (
            f'harmonic fit is rank deficient ({rank} < {ncoef}); the data span '
            f'{(ts[-1] - ts[0]) * frequency:.3g} cycles'
        )
        raise SignalError(msg)
    resid = x2 - design @ coef
    fits = []
    for j in range(x2.shape[1]):
        a0 = float(coef[0, j])
        mags = [abs(a0)]
        phases = [0.0 if a0 >= 0.0 else math.pi]
        for k in range(1, n_harmonics + 1):
            s_k, c_k = float(coef[2 * k - 1, j]), float(coef[2 * k, j])
            mags.append(math.hypot(s_k, c_k))
            # sin(kθ + φ) = sin kθ cos φ + cos kθ sin φ
            phases.append(wrap_phase(math.atan2(c_k, s_k)))
        fits.append(
            Harmonics(
                frequency=float(frequency),
                t_origin=float(t_origin),
                mean=a0,
                magnitudes=tuple(mags),
                phases=tuple(phases),
                residual_rms=float(np.sqrt(np.mean(resid[:, j] ** 2))),
                samples=int(ts.size),
            )
        )
    return fits


def fit_harmonics(
    t: ArrayLike,
    x: ArrayLike,
    frequency: float,
    *,
    n_harmonics: int = DEFAULT_HARMONICS,
    t_origin: float = 0.0,
) -> Harmonics:
    """Least-squares harmonic fit of one signal at a known frequency.

    See :func:`fit_harmonics_multi`.

    Args:
        t: Stamps [s], shape (n,), strictly increasing (any spacing).
        x: Samples, shape (n,).
        frequency: Fundamental frequency [Hz], > 0.
        n_harmonics: Highest harmonic K >= 0.
        t_origin: Time of phase zero [s].

    Returns:
        The fit.

    Raises:
        SignalError: See :func:`fit_harmonics_multi`; also if ``x`` is not 1-D.
    """
    if np.ndim(x) != 1:
        msg = f'fit_harmonics takes one channel, got samples of shape {np.shape(x)}'
        raise SignalError(msg)
    return fit_harmonics_multi(t, x, frequency, n_harmonics=n_harmonics, t_origin=t_origin)[0]


# --------------------------------------------------------------------------------------------
# Cycle segmentation
# --------------------------------------------------------------------------------------------


def cycle_edges_from_frequency(
    t_start: float, t_end: float, frequency: float, *, t_origin: float = 0.0
) -> FloatArray:
    """Cycle boundaries ``t_origin + n / f`` that lie in ``[t_start, t_end]``.

    Args:
        t_start: Start of the span [s].
        t_end: End of the span [s].
        frequency: Flapping frequency [Hz], > 0.
        t_origin: Time of one phase zero [s].

    Returns:
        Boundary times [s], shape (m,), increasing; consecutive pairs delimit complete cycles.

    Raises:
        SignalError: If the frequency is not finite and positive.
    """
    if not (math.isfinite(frequency) and frequency > 0.0):
        msg = f'frequency must be a finite positive value in Hz, got {frequency!r}'
        raise SignalError(msg)
    first = math.ceil((t_start - t_origin) * frequency - 1e-9)
    last = math.floor((t_end - t_origin) * frequency + 1e-9)
    return t_origin + np.arange(first, last + 1, dtype=np.float64) / frequency


def cycle_edges_from_phase(t: ArrayLike, phase: ArrayLike) -> FloatArray:
    """Times at which a flapping phase signal passes a multiple of 2π (linear interpolation).

    Args:
        t: Stamps [s], shape (n,), strictly increasing.
        phase: Kinematic phase θ [rad], shape (n,), wrapped or unwrapped, increasing on average
            (steps below π, i.e. more than 2 samples per cycle).

    Returns:
        Boundary times [s], shape (m,).
    """
    ts, ph = as_stamped(t, phase, name='phase')
    turns = np.unwrap(ph) / (2.0 * np.pi)
    cycle = np.floor(turns)
    idx = np.flatnonzero(np.diff(cycle) > 0)
    target = cycle[idx + 1]
    frac = (target - turns[idx]) / (turns[idx + 1] - turns[idx])
    return ts[idx] + frac * (ts[idx + 1] - ts[idx])


def cycle_edges_from_flap_angle(
    t: ArrayLike, flap_angle: ArrayLike, *, hysteresis: float = 0.1
) -> FloatArray:
    """Cycle boundaries at the upward crossings of the flap angle through its mid-stroke value.

    For ``γ = A sin θ + γ_0`` (paper Eq. 5) the crossing of ``γ_0`` upwards is ``θ = 0``. A Schmitt
    trigger (the angle must fall below ``mid − hysteresis·half_range`` between crossings) keeps
    sensor noise from producing extra edges; the crossing time is interpolated linearly.

    Args:
        t: Stamps [s], shape (n,), strictly increasing.
        flap_angle: Flap angle [rad], shape (n,).
        hysteresis: Re-arm threshold as a fraction of the half range, in [0, 1).

    Returns:
        Boundary times [s], shape (m,).

    Raises:
        SignalError: If the inputs are invalid or ``hysteresis`` is out of range.
    """
    ts, g = as_stamped(t, flap_angle, name='flap angle')
    if not 0.0 <= hysteresis < 1.0:
        msg = f'hysteresis must be in [0, 1), got {hysteresis!r}'
        raise SignalError(msg)
    mid = 0.5 * (float(np.max(g)) + float(np.min(g)))
    half = 0.5 * (float(np.max(g)) - float(np.min(g)))
    y = g - mid
    if half <= 0.0:
        return np.empty(0)
    low = -hysteresis * half
    up = np.flatnonzero((y[:-1] < 0.0) & (y[1:] >= 0.0))
    below = np.flatnonzero(y < low)
    edges = []
    last_armed = -1
    for i in up:
        # Armed if the angle was below the low threshold since the previous accepted edge.
        j = int(np.searchsorted(below, i, side='right')) - 1
        if j >= 0 and below[j] > last_armed:
            frac = -y[i] / (y[i + 1] - y[i])
            edges.append(ts[i] + frac * (ts[i + 1] - ts[i]))
            last_armed = int(i)
    return np.asarray(edges, dtype=np.float64)


def cycle_edges_from_index(t: ArrayLike, cycle_index: ArrayLike) -> FloatArray:
    """Times of the first sample of each new cycle index (e.g. ``FlapState.cycle_index``).

    Args:
        t: Stamps [s], shape (n,), strictly increasing.
        cycle_index: Cycle counter, shape (n,), non-decreasing.

    Returns:
        Boundary times [s], shape (m,); resolution is one sample.
    """
    ts, idx = as_stamped(t, cycle_index, name='cycle index')
    return ts[1:][np.diff(idx) > 0]
