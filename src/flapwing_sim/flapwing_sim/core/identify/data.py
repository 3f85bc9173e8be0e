"""Steps as recorded and their harmonic summaries (the identification's data).

* :class:`StepData`: one steady step's samples; :func:`phase_correction` re-references its phase.
* :func:`summarise_step`: the least-squares fit of ``mean + slope (t - t_mid) + sum_k (a_k cos
  k theta + b_k sin k theta)`` to thrust and lift over the recorded flap phase, with standard
  errors that hold for noise correlated within a cycle (a cluster sandwich over cycles, see
  :func:`summarise_step`), and the statistics from which :func:`estimate_walk` estimates the
  offset random walk.
* :func:`drop_transient_cycles`: cycles that break a step's periodicity are left out.

numpy/scipy/stdlib only.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, replace
from typing import Final

import numpy as np
import numpy.typing as npt

from flapwing_sim.core.identify.specs import IdentifyError
from flapwing_sim.errors import ParameterError

__all__ = [
    'TRANSIENT_FACTOR',
    'TRANSIENT_MAX_FRACTION',
    'WALK_BLOCK_S',
    'StepData',
    'StepSummary',
    'drop_transient_cycles',
    'estimate_walk',
    'phase_correction',
    'summarise_step',
]

FloatArray = npt.NDArray[np.float64]
ComplexArray = npt.NDArray[np.complex128]
TWO_PI: Final = 2.0 * math.pi


@dataclass(frozen=True, eq=False)
class StepData:
    """One steady step as recorded by the bench.

    Attributes:
        frequency_hz: Flap frequency of the step [Hz] (> 0).
        time_s: Sample times [s], shape (N,), increasing (gaps allowed).
        phase_rad: Recorded flap phase at each sample [rad], (N,) (any wrapping).
        thrust_n: Measured thrust [N], (N,).
        lift_n: Measured lift [N], (N,).
        power_w: Measured electrical power [W], (N,) or None.
        flap_angle_rad: Measured flap angle [rad], (N,) or None. When present, the recorded
            phase is re-referenced to it (:func:`phase_correction`).
        excluded_cycles: Cycles already left out by the caller (touched by a gap).
        label: Name used in reports.
        transient_cycles: Cycles left out as transients (:func:`drop_transient_cycles`).
    """

    frequency_hz: float
    time_s: FloatArray
    phase_rad: FloatArray
    thrust_n: FloatArray
    lift_n: FloatArray
    power_w: FloatArray | None = None
    flap_angle_rad: FloatArray | None = None
    excluded_cycles: int = 0
    label: str = ''
    transient_cycles: int = 0

    def __post_init__(self) -> None:
        if not (math.isfinite(self.frequency_hz) and self.frequency_hz > 0):
            msg = f'StepData.frequency_hz={self.frequency_hz!r} must be > 0 Hz'
            raise ParameterError(msg)
        n = np.asarray(self.time_s).shape
        for name in ('phase_rad', 'thrust_n', 'lift_n'):
            if np.asarray(getattr(self, name)).shape != n:
                msg = f'StepData.{name} has shape {np.shape(getattr(self, name))}, expected {n}'
                raise ParameterError(msg)
        for name in ('power_w', 'flap_angle_rad'):
            value = getattr(self, name)
            if value is not None and np.asarray(value).shape != n:
                msg = f'StepData.{name} has shape {np.shape(value)}, expected {n}'
                raise ParameterError(msg)

    def phase(self) -> FloatArray:
        """The phase the identification uses: recorded phase + :func:`phase_correction` [rad]."""
        return np.asarray(self.phase_rad, dtype=float) + phase_correction(self)


def phase_correction(step: StepData) -> float:
    """Constant offset that puts the recorded phase on the flap-angle sensor's phase [rad].

    A phase interpolated from tachometer pulses lags the crank by the time from the pulse to
    the first sample after it (0 to 1 sample period); at a frequency whose period is a whole
    number of samples that lag is the same in every cycle, a per-step bias of up to 0.5 ms at
    2 kHz. The flap angle ``gamma = A sin(theta) + gamma_0`` (paper Eq. 5) fixes it: the least
    squares fit of ``a + b sin(theta) + c cos(theta)`` gives the offset ``atan2(c, b)``.

    Returns:
        0 without a flap angle or with too few samples.
    """
    if step.flap_angle_rad is None:
        return 0.0
    theta = np.asarray(step.phase_rad, dtype=float)
    gamma = np.asarray(step.flap_angle_rad, dtype=float)
    ok = np.isfinite(theta) & np.isfinite(gamma)
    if np.count_nonzero(ok) < 16:
        return 0.0
    x = np.column_stack([np.ones(np.count_nonzero(ok)), np.sin(theta[ok]), np.cos(theta[ok])])
    coef, *_ = np.linalg.lstsq(x, gamma[ok], rcond=None)
    return float(math.atan2(coef[2], coef[1]))


@dataclass(frozen=True, eq=False)
class StepSummary:
    """Harmonic summary of one step (see :func:`summarise_step`).

    Attributes:
        frequency_hz: Step frequency [Hz].
        t_mid: Time the means refer to [s].
        samples: Samples used.
        thrust: Thrust harmonics (K + 1,) [N] (``c_0`` = mean at ``t_mid``).
        lift: Lift harmonics (K + 1,) [N].
        thrust_se: Standard errors of ``(mean, Re c_1, Im c_1, ...)`` [N], (2K + 1,).
        lift_se: Same for lift.
        slopes: Fitted (thrust, lift) slopes [N/s].
        slopes_se: Their standard errors [N/s].
        noise: Residual standard deviation (thrust, lift) [N].
        mean_power_w: Mean electrical power [W] (NaN without power).
        power_se_w: Its standard error [W].
        sample_rate_hz: Median sample rate [Hz] (the load cell is modelled as sampled at it).
        t_span: First and last sample time [s].
        cycles: Whole cycles (clusters of the sandwich) in the step.
        correlation_factor: Per channel, the variance of the coefficients from the cluster
            sandwich over the sensor's white-noise one (smoothed, >= 1) [-], (2,) of (2K + 2,).
        walk_moments: Per channel ``(q, weight, block length)`` of the step's random-walk
            estimate (:func:`estimate_walk`).
    """

    frequency_hz: float
    t_mid: float
    samples: int
    thrust: ComplexArray
    lift: ComplexArray
    thrust_se: FloatArray
    lift_se: FloatArray
    slopes: tuple[float, float]
    slopes_se: tuple[float, float]
    noise: tuple[float, float]
    mean_power_w: float = math.nan
    power_se_w: float = math.nan
    sample_rate_hz: float = math.nan
    t_span: tuple[float, float] = (math.nan, math.nan)
    cycles: int = 0
    correlation_factor: tuple[FloatArray, ...] = ()
    walk_moments: tuple[tuple[float, float, float], ...] = ()


def _design(theta: FloatArray, dt: FloatArray, k: int) -> FloatArray:
    kk = np.arange(1, k + 1)
    arg = np.multiply.outer(theta, kk)
    cols = np.empty((theta.size, 2 + 2 * k))
    cols[:, 0] = 1.0
    cols[:, 1] = dt
    cols[:, 2::2] = np.cos(arg)
    cols[:, 3::2] = np.sin(arg)
    return cols


# Blocks of whole cycles at least this long carry the random-walk estimate (estimate_walk): long
# enough that the walk's share of a block-mean difference is not buried in the white noise.
WALK_BLOCK_S: Final = 0.25


def _smoothed_ratio(ratio: FloatArray) -> FloatArray:
    """Cluster/white variance ratio per design column, smoothed, floored at 1.

    Mean and slope (the columns near zero frequency) share one value; each harmonic column
    takes the median of itself and its two neighbours (a Re/Im pair stays together; one
    coefficient's scatter does not). The floor: a ratio below 1 is read as the scatter of the
    estimate, not as anti-correlated noise (the white-noise error is the conservative choice).
    """
    out = np.empty_like(ratio)
    out[:2] = np.mean(ratio[:2])
    h = ratio[2:]
    if h.size >= 3:
        pad = np.concatenate([h[:1], h, h[-1:]])
        out[2:] = np.median(np.stack([pad[:-2], pad[1:-1], pad[2:]]), axis=0)
    else:
        out[2:] = h
    return np.asarray(np.maximum(out, 1.0))


def summarise_step(step: StepData, n_harmonics: int) -> StepSummary:
    """Reduce a step to its harmonic summary (least squares over the recorded phase).

    Standard errors: the cluster-robust (sandwich) variance with the step's whole cycles as
    clusters, ``(X'X)^-1 [G / (G - 1) sum_c s_c s_c'] (X'X)^-1`` with ``s_c = X_c' e_c``,
    smoothed over neighbouring coefficients (:func:`_smoothed_ratio`) and never below the
    white-noise variance ``sigma^2 diag((X'X)^-1)`` of the sensor noise ``sigma`` (from the
    sample-to-sample differences of the residual). Noise correlated over less than a cycle (a
    filtered or vibrating sensor, an AR(1) process) widens them as it should; the offset random
    walk, correlated across cycles and steps, is modelled separately (:func:`estimate_walk`).

    Args:
        step: The step.
        n_harmonics: Harmonics K of the flap frequency kept.

    Returns:
        The summary.

    Raises:
        IdentifyError: Too few finite samples for the fit.
    """
    t = np.asarray(step.time_s, dtype=float)
    theta = step.phase()
    y = np.vstack([np.asarray(step.thrust_n, dtype=float), np.asarray(step.lift_n, dtype=float)])
    ok = np.isfinite(t) & np.isfinite(theta) & np.all(np.isfinite(y), axis=0)
    t, theta, y = t[ok], theta[ok], y[:, ok]
    n_par = 2 + 2 * n_harmonics
    if t.size < 4 * n_par:
        msg = (
            f'step at {step.frequency_hz:g} Hz has {t.size} usable samples; the harmonic fit '
            f'with {n_harmonics} harmonics needs at least {4 * n_par}'
        )
        raise IdentifyError(msg)
    t_mid = 0.5 * (t[0] + t[-1])
    x = _design(theta, t - t_mid, n_harmonics)
    q, r = np.linalg.qr(x)
    coef = np.linalg.solve(r, q.T @ y.T)  # (n_par, 2)
    resid = y.T - x @ coef
    dof = max(t.size - n_par, 1)
    noise = np.sqrt(np.sum(resid**2, axis=0) / dof)
    rinv = np.linalg.inv(r)
    xtx_inv = rinv @ rinv.T
    unit_var = np.diag(xtx_inv)
    # The white floor: the sensor noise from sample-to-sample differences (what is smooth over
    # a few samples, a cycle-to-cycle phase jitter or the walk, is left to the sandwich).
    d = np.diff(resid, axis=0)
    floor = 1.4826 * np.median(np.abs(d - np.median(d, axis=0)), axis=0) / math.sqrt(2.0)
    floor = np.maximum(floor, 1e-12 * np.maximum(noise, 1e-300))
    # Cluster sandwich over whole cycles (samples are in time order, so a cycle is contiguous).
    cyc = np.floor(np.unwrap(theta) / TWO_PI).astype(np.int64)
    starts = np.flatnonzero(np.r_[True, np.diff(cyc) != 0])
    g = starts.size
    factors: list[FloatArray] = []
    for ch in range(2):
        white = unit_var * floor[ch] ** 2
        if g >= 3:
            scores = np.add.reduceat(x * resid[:, ch : ch + 1], starts, axis=0)  # (G, n_par)
            meat = (g / (g - 1)) * (scores.T @ scores)
            var_cl = np.einsum('ij,jk,ik->i', xtx_inv, meat, xtx_inv)
            factors.append(_smoothed_ratio(var_cl / np.maximum(white, 1e-300)))
        else:  # too few cycles for a sandwich: the residual scatter as if white
            factors.append(np.maximum(np.full(n_par, (noise[ch] / floor[ch]) ** 2), 1.0))
    harm = []
    ses = []
    for ch in range(2):
        c = np.empty(n_harmonics + 1, dtype=np.complex128)
        c[0] = coef[0, ch]
        c[1:] = coef[2::2, ch] - 1j * coef[3::2, ch]
        harm.append(c)
        sd = np.sqrt(unit_var * factors[ch]) * floor[ch]
        se = np.empty(2 * n_harmonics + 1)
        se[0] = sd[0]
        se[1::2] = sd[2::2]
        se[2::2] = sd[3::2]
        ses.append(se)
    slope_se = tuple(float(math.sqrt(unit_var[1] * factors[ch][1]) * floor[ch]) for ch in range(2))
    walk = _walk_moments(t, starts, resid, step.frequency_hz)
    p_mean = p_se = math.nan
    if step.power_w is not None:
        p = np.asarray(step.power_w, dtype=float)[ok]
        p = p[np.isfinite(p)]
        if p.size > 1:
            p_mean = float(np.mean(p))
            p_se = float(np.std(p, ddof=1) / math.sqrt(p.size))
    return StepSummary(
        frequency_hz=float(step.frequency_hz),
        t_mid=float(t_mid),
        samples=int(t.size),
        thrust=harm[0],
        lift=harm[1],
        thrust_se=ses[0],
        lift_se=ses[1],
        slopes=(float(coef[1, 0]), float(coef[1, 1])),
        slopes_se=(slope_se[0], slope_se[1]),
        noise=(float(noise[0]), float(noise[1])),
        mean_power_w=p_mean,
        power_se_w=p_se,
        sample_rate_hz=1.0 / float(np.median(np.diff(t))),
        t_span=(float(t[0]), float(t[-1])),
        cycles=int(g),
        correlation_factor=tuple(factors),
        walk_moments=walk,
    )


def _walk_moments(
    t: FloatArray,
    starts: npt.NDArray[np.intp],
    resid: FloatArray,
    frequency_hz: float,
) -> tuple[tuple[float, float, float], ...]:
    """Per channel ``(q estimate, weight, block length)`` (see :func:`estimate_walk`)."""
    per_block = max(1, math.ceil(WALK_BLOCK_S * frequency_hz))
    bstarts = starts[::per_block]
    ends = np.r_[bstarts[1:], t.size]
    n_b = ends - bstarts
    # The last block may be a partial one: dropped when shorter than 90 % of the median.
    keep = n_b >= 0.9 * np.median(n_b)
    if not keep[-1]:
        bstarts, ends, n_b = bstarts[:-1], ends[:-1], n_b[:-1]
    if bstarts.size < 5:
        return ()
    dur = float(np.median(t[ends - 1] - t[bstarts])) + float(np.median(np.diff(t)))
    unit = _lag_gain(n_b.size) * dur
    if not unit > 0:
        return ()
    out = []
    for ch in range(2):
        means = np.add.reduceat(resid[:, ch], bstarts)[: n_b.size] / n_b
        d1 = np.diff(means)
        d2 = means[2:] - means[:-2]
        v1 = float(np.var(d1, ddof=1))
        v2 = float(np.var(d2, ddof=1))
        q = (v2 - v1) / unit
        # Weight: more differences and a larger walk share per block make a steadier estimate
        # (not 1 / v1^2: a weight from the same data would bias the average).
        out.append((q, d2.size * unit * unit, dur))
    return tuple(out)


def _lag_gain(nb: int, points: int = 8) -> float:
    """``E[Var d_2 - Var d_1]`` of a unit random walk over ``nb`` unit blocks, detrended.

    Without the step's own mean and slope fitted out it would be 1 (``5/3 - 2/3``); with them
    (the residual of the step's fit is what the blocks average) it is smaller, by how much this
    computes: the walk's covariance ``min(t_i, t_j)`` on ``points`` points per block, projected
    off ``[1, t]``, averaged per block, and the two centred difference variances' expectations.
    """
    tg = (np.arange(nb * points) + 0.5) / points
    k = np.minimum.outer(tg, tg)
    x = np.column_stack([np.ones_like(tg), tg])
    proj = np.eye(tg.size) - x @ np.linalg.pinv(x)
    avg = np.kron(np.eye(nb), np.ones((1, points)) / points)
    c = avg @ proj @ k @ proj.T @ avg.T

    def expected(lag: int) -> float:
        d = np.eye(nb)[lag:] - np.eye(nb)[:-lag]
        n = d.shape[0]
        centre = np.eye(n) - np.ones((n, n)) / n
        return float(np.trace(d.T @ centre @ d @ c)) / (n - 1)

    return expected(2) - expected(1)


def estimate_walk(summaries: Sequence[StepSummary]) -> tuple[float, float]:
    """Variance rate ``q`` [N^2/s] of the offset random walk, (thrust, lift) channels.

    For a random walk ``W`` (Brownian, ``Var W(t) = q t``) the means of blocks of length ``T``
    differ, one block apart, by ``q 2T / 3``, two blocks apart by ``q 5T / 3``; noise
    independent from block to block (white noise, cycle-to-cycle scatter) adds the same to
    both. So ``q = (Var d_2 - Var d_1) / (g T)`` over each step's residual (the periodic part of
    the loads fitted out first, so the wing does not enter; differences centred, so a linear
    drift does not either; ``g`` is what the step's own fitted mean and slope leave of the
    walk's share, :func:`_lag_gain`), blocks of whole cycles at least :data:`WALK_BLOCK_S`
    long, averaged over the steps with weights ``n (g T)^2``. The estimate scatters (a
    few steps of a few blocks); the fit raises it when the steps' means need more
    (:func:`flapwing_sim.core.identify.fit._calibrate_walk`).

    Returns:
        ``(q_x, q_z)``, each >= 0 (0 when no step has five blocks).
    """
    out = []
    for ch in range(2):
        moms = [s.walk_moments[ch] for s in summaries if len(s.walk_moments) == 2]
        wsum = sum(m[1] for m in moms)
        if not moms or wsum <= 0:
            out.append(0.0)
            continue
        out.append(max(sum(m[0] * m[1] for m in moms) / wsum, 0.0))
    return out[0], out[1]


# A cycle whose residual RMS against the step's periodic fit is more than this many times the
# median cycle's is a transient and left out. Steady cycles scatter by a few percent around the
# median (noise over 30-1000 samples a cycle); a motor stopping inside the window gives 10-50x.
TRANSIENT_FACTOR: Final = 4.0
# ... but at most this fraction of a step's cycles: a step that unsteady is kept whole, and the
# residual check then judges it.
TRANSIENT_MAX_FRACTION: Final = 0.25


def drop_transient_cycles(step: StepData, n_harmonics: int) -> StepData:
    """The step without the cycles that break its periodicity (see the module docstring).

    One least-squares fit of the step's periodic model (mean, slope, K harmonics; as
    :func:`summarise_step`) to thrust and lift; each channel's residual is scaled by its median
    absolute deviation, and a cycle (``floor(theta / 2 pi)`` of the unwrapped phase) whose RMS
    exceeds :data:`TRANSIENT_FACTOR` times the median cycle's is left out, unless that would
    remove more than :data:`TRANSIENT_MAX_FRACTION` of the cycles or leave fewer than two.

    Args:
        step: The step.
        n_harmonics: Harmonics K of the periodic fit.

    Returns:
        ``step`` itself when nothing is left out, else a copy without those samples and with
        ``transient_cycles`` counting them.
    """
    t = np.asarray(step.time_s, dtype=float)
    theta = step.phase()
    y = np.vstack([np.asarray(step.thrust_n, dtype=float), np.asarray(step.lift_n, dtype=float)])
    ok = np.isfinite(t) & np.isfinite(theta) & np.all(np.isfinite(y), axis=0)
    n_par = 2 + 2 * n_harmonics
    if np.count_nonzero(ok) < 4 * n_par:
        return step  # summarise_step reports it
    t_ok, th_ok, y_ok = t[ok], theta[ok], y[:, ok]
    x = _design(th_ok, t_ok - 0.5 * (t_ok[0] + t_ok[-1]), n_harmonics)
    coef, *_ = np.linalg.lstsq(x, y_ok.T, rcond=None)
    resid = y_ok.T - x @ coef  # (n, 2)
    scale = np.median(np.abs(resid), axis=0)
    if not np.all(scale > 0):
        return step
    z2 = np.sum((resid / scale) ** 2, axis=1)
    cyc = np.floor(np.unwrap(th_ok) / TWO_PI).astype(np.int64)
    ids, inverse, counts = np.unique(cyc, return_inverse=True, return_counts=True)
    rms = np.sqrt(np.bincount(inverse, weights=z2) / counts)
    bad = rms > TRANSIENT_FACTOR * float(np.median(rms))
    n_bad = int(np.count_nonzero(bad))
    if n_bad == 0 or n_bad > TRANSIENT_MAX_FRACTION * ids.size or ids.size - n_bad < 2:
        return step
    drop_ok = bad[inverse]
    keep = np.ones(t.size, dtype=bool)
    keep[np.flatnonzero(ok)[drop_ok]] = False

    def cut(a: FloatArray | None) -> FloatArray | None:
        return None if a is None else np.asarray(a)[keep]

    return replace(
        step,
        time_s=t[keep],
        phase_rad=np.asarray(step.phase_rad)[keep],
        thrust_n=np.asarray(step.thrust_n)[keep],
        lift_n=np.asarray(step.lift_n)[keep],
        power_w=cut(step.power_w),
        flap_angle_rad=cut(step.flap_angle_rad),
        transient_cycles=step.transient_cycles + n_bad,
    )
