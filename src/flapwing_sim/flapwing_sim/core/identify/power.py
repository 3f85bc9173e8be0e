"""Mechanism efficiency and friction power from the electrical power, sample by sample.

The bench's power chain (the same as the virtual rig's motor, :func:`~flapwing_sim.core.bench.
electrical_power`): ``P_el(t) = clip(P_wing(theta(t)) / eta + P_f (1 - exp(-f / f_on)),
+-V I_max)``. Below the supply's current limit it is linear in ``(1 / eta, P_f)``; samples at
the limit carry nothing about either and are left out and counted:

1. Per step, ``P_el = alpha P_wing + beta`` is fitted over the samples where the wing power is
   below its median (a current limit cuts the peaks, not the troughs); samples that then lie
   more than 4 noise standard deviations below that line are at the limit, whose level is
   their median ``P_lim``.
2. One fit of ``(1 / eta, P_f)`` over every step's samples whose prediction stays below
   ``P_lim`` by 4 noise deviations, widened by the samples a block-averaged power stream
   smears over (the rig publishes 4-sample means); repeated with the new prediction.
3. Standard errors from the cluster sandwich over cycles of all steps (the misfit of a cycle
   is one draw), widened by sqrt(reduced chi-square) when above 1.

``f_on`` is fitted too (a profile over a log grid, then a golden-section search): its error
propagates into the other two, and when every step is well above it (0.5 Hz against 2-8 Hz,
``1 - exp(-f / f_on)`` is 1 to 0.02 %) the data cannot tell it from ``P_f`` and it is reported
not identified.

numpy/scipy/stdlib only.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, replace
from typing import Final

import numpy as np
import numpy.typing as npt

from flapwing_sim.core.bench import SPECS_BY_KEY, BenchParams, synthesise
from flapwing_sim.core.identify.data import StepData
from flapwing_sim.core.identify.results import ParameterEstimate
from flapwing_sim.core.identify.specs import POWER_KEYS
from flapwing_sim.core.identify.wing import Wave

__all__ = ['PowerFit', 'fit_power']

FloatArray = npt.NDArray[np.float64]
TWO_PI: Final = 2.0 * math.pi
# Power harmonics of the wing model compared (the power stream may be block-averaged, which
# low-passes the high harmonics: 4 samples at 2 kHz take 17 % off the 20th of 8 Hz).
POWER_HARMONICS: Final = 10
_LIMIT_SIGMAS: Final = 4.0
# The largest misfit of a step's mean power (over the samples fitted, against the step's mean
# power) the model may leave [-].
MAX_POWER_MISFIT: Final = 0.02


@dataclass(frozen=True)
class PowerFit:
    """Result of :func:`fit_power`.

    Attributes:
        params: Estimates of ``bench.mechanism_efficiency`` and ``bench.friction_power_w``.
        bench: The bench with them when both are identified.
        model_mean_power_w: Per step, the model's mean electrical power [W] (NaN: no power).
        limited_samples: Samples left out at the current limit.
        used_samples: Samples fitted.
        note: One line on what was done.
    """

    params: dict[str, ParameterEstimate]
    bench: BenchParams
    model_mean_power_w: tuple[float, ...]
    limited_samples: int
    used_samples: int
    note: str


def _fixed(bench: BenchParams, reason: str, n_steps: int) -> PowerFit:
    params = {}
    for key in POWER_KEYS:
        spec = SPECS_BY_KEY[key]
        value = float(getattr(bench, spec.name))
        params[key] = ParameterEstimate(key, value, math.nan, False, True, None, spec.unit)
    return PowerFit(params, bench, (math.nan,) * n_steps, 0, 0, reason)


def _onset(f: float, f_on: float) -> float:
    return 1.0 - math.exp(-f / f_on)


Kept = list[tuple[FloatArray, float, FloatArray, float]]
# (wing power / sigma, f, measured / sigma, 1 / sigma) per step


def _design(kept: Kept, f_on: float, fric: float) -> tuple[FloatArray, FloatArray]:
    """Whitened design (samples, 3): d/d(1 / eta), d/d P_f, d/d f_on; and the data."""
    cols = []
    for pw, f, _, w in kept:
        on = _onset(f, f_on)
        d_on = -math.exp(-f / f_on) * f / (f_on * f_on) * fric
        cols.append(np.column_stack([pw, np.full(pw.size, on * w), np.full(pw.size, d_on * w)]))
    return np.concatenate(cols), np.concatenate([k[2] for k in kept])


def _profile_onset(kept: Kept) -> tuple[FloatArray, float]:
    """``(1 / eta, P_f)`` and ``f_on`` minimising the misfit (log grid, then golden search)."""

    def solve(f_on: float) -> tuple[float, FloatArray]:
        a, y = _design(kept, f_on, 0.0)
        c, *_ = np.linalg.lstsq(a[:, :2], y, rcond=None)
        return float(np.sum((y - a[:, :2] @ c) ** 2)), np.asarray(c, dtype=float)

    spec = SPECS_BY_KEY['bench.friction_onset_hz']
    grid = np.geomspace(max(spec.low, 0.01), min(spec.high, 20.0), 25)
    costs = [solve(float(g))[0] for g in grid]
    i = int(np.argmin(costs))
    lo, hi = math.log(grid[max(i - 1, 0)]), math.log(grid[min(i + 1, grid.size - 1)])
    gr = (math.sqrt(5.0) - 1.0) / 2.0
    for _ in range(30):
        m1, m2 = hi - gr * (hi - lo), lo + gr * (hi - lo)
        if solve(math.exp(m1))[0] < solve(math.exp(m2))[0]:
            hi = m2
        else:
            lo = m1
    f_on = math.exp(0.5 * (lo + hi))
    return solve(f_on)[1], f_on


def robust_inverse(a: FloatArray, rcond: float = 1e-10) -> FloatArray:
    """Inverse of a symmetric normal matrix; unconstrained directions give infinite variance.

    The matrix is scaled to unit diagonal first; an eigenvalue below ``rcond`` times the
    largest is a direction the data do not constrain, and every parameter that loads on it
    (|component| > 1e-3) gets an infinite variance (a pseudo-inverse would report 0).
    """
    d = np.sqrt(np.maximum(np.diag(a), 0.0))
    zero = d <= 0
    d[zero] = 1.0
    w, v = np.linalg.eigh(a / np.outer(d, d))
    good = w > rcond * max(float(w.max()), 1e-300)
    inv = (v[:, good] / w[good]) @ v[:, good].T / np.outer(d, d)
    loose = zero | np.any(np.abs(v[:, ~good]) > 1e-3, axis=1)
    inv[loose, :] = np.nan
    inv[:, loose] = np.nan
    inv[loose, loose] = np.inf
    return np.asarray(inv)


def _noise(p: FloatArray) -> float:
    d = np.diff(p)
    mad = float(np.median(np.abs(d - np.median(d))))
    return max(1.4826 * mad / math.sqrt(2.0), 1e-6)


def fit_power(
    steps: Sequence[StepData],
    waves: Sequence[Wave],
    bench: BenchParams,
    *,
    enabled: bool = True,
    residual_failed: str | None = None,
) -> PowerFit:
    """Fit ``(eta, P_f)`` (see the module docstring); never raises on bad data.

    Args:
        steps: The steps (their ``power_w``; None: no power recorded).
        waves: The identified wing's cycle at each step (its power harmonics).
        bench: The identified bench (its power terms are the start).
        enabled: False: both terms are reported fixed.
        residual_failed: The load fit's residual-check note when it failed (then the wing power
            is not supported either, and neither term is identified).
    """
    n_steps = len(steps)
    if not enabled:
        return _fixed(bench, 'power fit disabled', n_steps)
    rows = []
    for j, (s, w) in enumerate(zip(steps, waves, strict=True)):
        if s.power_w is None:
            continue
        p = np.asarray(s.power_w, dtype=float)
        theta = s.phase()
        ok = np.isfinite(p) & np.isfinite(theta)
        if np.count_nonzero(ok) < 32:
            continue
        harm = w.power[: POWER_HARMONICS + 1]
        pw = synthesise(harm, theta[ok])
        cyc = np.floor(np.unwrap(theta[ok]) / TWO_PI).astype(np.int64)
        t = np.asarray(s.time_s, dtype=float)[ok]
        rows.append((j, p[ok], pw, float(s.frequency_hz), _noise(p[ok]), cyc, t))
    if not rows:
        return _fixed(bench, 'no electrical power recorded', n_steps)
    if len(rows) < 2 or np.ptp([float(np.mean(r[2])) for r in rows]) < 0.05 * max(
        abs(float(np.mean(r[2]))) for r in rows
    ):
        return _fixed(
            bench, 'needs steps at two or more frequencies (wing power and friction trade off)',
            n_steps,
        )  # fmt: skip
    # 1. The current limit per step.
    caps = []
    for _, p, pw, _, sig, _, t in rows:
        low = pw <= np.median(pw)
        a = np.column_stack([pw[low], np.ones(np.count_nonzero(low))])
        c, *_ = np.linalg.lstsq(a, p[low], rcond=None)
        below = (c[0] * pw + c[1]) - p > _LIMIT_SIGMAS * sig
        cap = float(np.median(p[below])) if np.count_nonzero(below) >= 3 else math.inf
        # A block-averaged stream smears the limit's edges over about 2 ms each side.
        caps.append((cap, max(1, math.ceil(0.002 / max(float(np.median(np.diff(t))), 1e-6)))))
    # 2. The joint fit over the samples below the limit: linear in (1 / eta, P_f) at each
    #    friction onset f_on, profiled over a log grid of f_on and refined.
    coef = np.array([1.0 / bench.mechanism_efficiency, bench.friction_power_w])
    f_on = bench.friction_onset_hz
    masks: list[npt.NDArray[np.bool_]] = []
    for _ in range(3):
        masks = []
        for (_, p, pw, f, sig, _, _), (cap, spread) in zip(rows, caps, strict=True):
            pred = coef[0] * pw + coef[1] * _onset(f, f_on)
            if math.isfinite(cap):
                hit = pred >= cap - _LIMIT_SIGMAS * sig
                if spread > 0 and hit.any():
                    hit = np.convolve(hit.astype(float), np.ones(2 * spread + 1), 'same') > 0
                masks.append(~hit)
            else:
                masks.append(np.ones(p.size, dtype=bool))
        kept = [
            (r[2][m] / r[4], r[3], r[1][m] / r[4], 1.0 / r[4])
            for r, m in zip(rows, masks, strict=True)
        ]
        if sum(k[0].size for k in kept) < 8:
            return _fixed(bench, 'every power sample is at the current limit', n_steps)
        coef, f_on = _profile_onset(kept)
    limited = int(sum(np.count_nonzero(~m) for m in masks))
    # 3. Cluster sandwich over (step, cycle), three terms (1 / eta, P_f, f_on).
    a_all, y_all = _design(kept, f_on, coef[1])
    used = int(y_all.size)
    resid = y_all - a_all[:, :2] @ coef
    cl = np.concatenate(
        [r[5][m] + 1_000_000 * i for i, (r, m) in enumerate(zip(rows, masks, strict=True))]
    )
    order = np.argsort(cl, kind='stable')
    starts = np.flatnonzero(np.r_[True, np.diff(cl[order]) != 0])
    scores = np.add.reduceat(a_all[order] * resid[order, None], starts, axis=0)
    g = starts.size
    bread = robust_inverse(a_all.T @ a_all)
    meat = (g / max(g - 1, 1)) * (scores.T @ scores)
    chi2 = float(np.sum(resid**2) / max(used - 3, 1))
    # The larger of the sandwich and the white-noise error (widened by the misfit), per term.
    var = np.maximum(np.diag(bread @ meat @ bread), np.diag(bread) * max(chi2, 1.0))
    se_inv, se_fric, se_on = (float(x) for x in np.sqrt(np.maximum(var, 0.0)))
    inv_eta, fric = float(coef[0]), float(coef[1])
    eta = 1.0 / inv_eta if inv_eta > 0 else math.nan
    se_eta = se_inv / inv_eta**2 if inv_eta > 0 else math.nan
    # Misfit of each step's mean power (over the samples used).
    worst = 0.0
    for r, m in zip(rows, masks, strict=True):
        if np.count_nonzero(m) == 0:
            continue
        pred = inv_eta * r[2][m] + fric * _onset(r[3], f_on)
        # Against the step's mean power over all its samples (the samples kept below a current
        # limit may average near zero).
        scale = max(abs(float(np.mean(r[1]))), 1e-9)
        worst = max(worst, abs(float(np.mean(pred - r[1][m]))) / scale)
    params: dict[str, ParameterEstimate] = {}
    for key, value, se in (
        ('bench.mechanism_efficiency', eta, se_eta),
        ('bench.friction_power_w', fric, se_fric),
        ('bench.friction_onset_hz', f_on, se_on),
    ):
        spec = SPECS_BY_KEY[key]
        reasons = []
        if not (math.isfinite(value) and spec.low <= value <= spec.high):
            reasons.append(
                f'estimate {value:.3g} outside [{spec.low:g}, {spec.high:g}] {spec.unit}'
            )
        need = spec.precision * (abs(value) if spec.relative else 1.0)
        if not math.isfinite(se) or se > need:
            reasons.append(f'the data do not constrain it: standard error {se:.3g} > {need:.3g}')
        if worst > MAX_POWER_MISFIT:
            reasons.append(
                f'the power does not follow P_wing / eta + P_friction below the current limit '
                f'(a step mean off by {100 * worst:.2g} %: an unmodelled loss)'
            )
        if residual_failed is not None:
            reasons.append('residual check failed: ' + residual_failed)
        params[key] = ParameterEstimate(
            key, value, se, not reasons, False, '; '.join(reasons) or None, spec.unit
        )
    out_bench = bench
    if all(params[k].identified for k in POWER_KEYS):
        out_bench = replace(
            bench, mechanism_efficiency=eta, friction_power_w=fric,
            friction_onset_hz=f_on if params['bench.friction_onset_hz'].identified
            else bench.friction_onset_hz,
        )  # fmt: skip
    means = [math.nan] * n_steps
    for (j, _, pw, f, *_), (cap, _) in zip(rows, caps, strict=True):
        pred = np.minimum(inv_eta * pw + fric * _onset(f, f_on), cap)
        means[j] = float(np.mean(pred))
    note = (
        f'{used} power samples fitted, {limited} left out at the current limit '
        f'(steps limited: {sum(1 for c, _ in caps if math.isfinite(c))}); reduced chi-square '
        f'{chi2:.3g}, largest step-mean misfit {100 * worst:.2g} %'
    )
    return PowerFit(params, out_bench, tuple(means), limited, used, note)
