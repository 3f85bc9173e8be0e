"""The joint fit's residuals: step summaries against the wing model through the bench model.

Each step's measurement vector is ``[thrust (2K + 1), lift (2K + 1), slope_x, slope_z]`` (the
mean and the Re/Im parts of harmonics 1..K, then the within-step slopes). Harmonic components
are divided by their standard errors (:func:`~.data.summarise_step`). The means and slopes of
all steps, per channel, are whitened together by the Cholesky factor of their covariance: white
errors plus the offset random walk's (:func:`walk_covariance`), so a walk that moves every
step's offset is an error the fit knows about, not a misfit the offsets and drifts absorb.

numpy/scipy/stdlib only.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import replace
from typing import Final

import numpy as np
import numpy.typing as npt
from scipy.linalg import solve_triangular

from flapwing_sim.core.bench import BenchParams
from flapwing_sim.core.identify.data import StepSummary
from flapwing_sim.core.identify.specs import GJ_KEY, SPECS, U_KEY
from flapwing_sim.core.identify.wing import Wave, WingModel

__all__ = ['Problem', 'diff_steps', 'walk_covariance']

FloatArray = npt.NDArray[np.float64]
ComplexArray = npt.NDArray[np.complex128]
TWO_PI: Final = 2.0 * math.pi
# Points per step of the quadrature of the walk's covariance (walk_covariance).
_WALK_GRID: Final = 48


def walk_covariance(spans: Sequence[tuple[float, float]], q: float, origin: float) -> FloatArray:
    """Covariance of the steps' (means, slopes) from a random walk ``Var W(t) = q (t - origin)``.

    The step mean is the walk's average over the step's span, the slope its least-squares slope
    there; both are linear functionals of ``W``, so ``Cov = q w' min(t_i, t_j) w`` on a
    quadrature grid of :data:`_WALK_GRID` points per step.

    Args:
        spans: ``(t_first, t_last)`` of each step [s].
        q: Variance rate [N^2/s].
        origin: Where the walk starts (the tare) [s]; clipped to the earliest span.

    Returns:
        ``(2 n, 2 n)``: rows/columns ``[mean_0..mean_{n-1}, slope_0..slope_{n-1}]``.
    """
    n = len(spans)
    m = _WALK_GRID
    t0 = min(origin, min(a for a, _ in spans))
    grid = np.concatenate([np.linspace(a, b, m) for a, b in spans]) - t0
    w = np.zeros((n * m, 2 * n))
    for j, (a, b) in enumerate(spans):
        tt = np.linspace(a, b, m)
        c = tt - 0.5 * (a + b)
        w[j * m : (j + 1) * m, j] = 1.0 / m
        ss = float(np.sum(c * c))
        if ss > 0:
            w[j * m : (j + 1) * m, n + j] = c / ss
    k = np.minimum.outer(grid, grid)
    return np.asarray(q * (w.T @ k @ w))


class Problem:
    """Residuals of the joint fit over a parameter vector (wing keys first, then bench keys).

    Args:
        summaries: The step summaries.
        model: The wing model (its ``extra_keys`` are the wing keys beyond U and GJ).
        wing_keys: Fitted wing keys (a subset of U, GJ and the model's extra keys).
        bench_keys: Fitted bench keys.
        start: Values of the wing keys that are not fitted.
        fixed_bench: Values of the bench terms that are not fitted.
        walk_q: Random-walk variance rates (thrust, lift) [N^2/s] (0: white errors).
        walk_origin: Where the walk starts [s].
    """

    def __init__(
        self,
        summaries: Sequence[StepSummary],
        model: WingModel,
        wing_keys: Sequence[str],
        bench_keys: Sequence[str],
        start: Mapping[str, float],
        fixed_bench: BenchParams,
        walk_q: tuple[float, float] = (0.0, 0.0),
        walk_origin: float = 0.0,
    ) -> None:
        self.summaries = list(summaries)
        self.model = model
        self.wing_keys = list(wing_keys)
        self.bench_keys = list(bench_keys)
        self.keys = [*self.wing_keys, *self.bench_keys]
        self.all_wing = (U_KEY, GJ_KEY, *model.extra_keys)
        self.start = dict(start)
        self.fixed_bench = fixed_bench
        k = model.n_harmonics
        self.k = k
        self.freqs = np.array([s.frequency_hz for s in self.summaries])
        self.t_mid = np.array([s.t_mid for s in self.summaries])
        rates = [s.sample_rate_hz for s in self.summaries if math.isfinite(s.sample_rate_hz)]
        self.sample_rate: float | None = float(np.median(rates)) if rates else None
        meas = []
        se = []
        for s in self.summaries:
            meas.append(
                np.concatenate([_ri(s.thrust), _ri(s.lift), np.asarray(s.slopes, dtype=float)])
            )
            se.append(np.concatenate([s.thrust_se, s.lift_se, np.asarray(s.slopes_se)]))
        self.meas = np.array(meas)
        self.se = np.maximum(np.array(se), 1e-12)
        n_ch = 2 * k + 1
        # Columns of the DC components per channel: (mean, slope).
        self.dc_cols = ((0, 2 * n_ch), (n_ch, 2 * n_ch + 1))
        self.walk_q = walk_q
        self._dc_chol: list[FloatArray | None] = []
        spans = [s.t_span for s in self.summaries]
        self.have_spans = all(math.isfinite(a) and math.isfinite(b) and b > a for a, b in spans)
        # The walk's covariance per unit q (the same for both channels).
        self.walk_unit: FloatArray | None = (
            walk_covariance(spans, 1.0, walk_origin) if self.have_spans else None
        )
        for ch in range(2):
            self._dc_chol.append(self._chol(ch, walk_q[ch]))
        self._dc_winv = [_inv_lower(c) for c in self._dc_chol]
        self._stack_cache: dict[
            tuple[int, ...], tuple[ComplexArray, ComplexArray, ComplexArray]
        ] = {}
        self.lower = np.array([SPECS[k_].low for k_ in self.keys])
        self.upper = np.array([SPECS[k_].high for k_ in self.keys])

    def dc_white(self, ch: int) -> FloatArray:
        """White variances of channel ``ch``'s (means, slopes), (2 n,)."""
        m_col, s_col = self.dc_cols[ch]
        return np.asarray(np.concatenate([self.se[:, m_col], self.se[:, s_col]]) ** 2)

    def _chol(self, ch: int, q: float) -> FloatArray | None:
        if q <= 0 or self.walk_unit is None:
            return None
        cov = q * self.walk_unit
        cov[np.diag_indices_from(cov)] += self.dc_white(ch)
        return np.asarray(np.linalg.cholesky(cov))

    def dc_diff(self, diff: FloatArray, ch: int) -> FloatArray:
        """Channel ``ch``'s (means, slopes) of a (steps, 4K + 4) difference, (2 n,)."""
        m_col, s_col = self.dc_cols[ch]
        return np.asarray(np.concatenate([diff[:, m_col], diff[:, s_col]]))

    def set_walk(self, walk_q: tuple[float, float]) -> None:
        """Use other random-walk variance rates (thrust, lift) [N^2/s] from now on."""
        self.walk_q = walk_q
        self._dc_chol = [self._chol(ch, walk_q[ch]) for ch in range(2)]
        self._dc_winv = [_inv_lower(c) for c in self._dc_chol]

    # -- parameter vector -> wing point and bench --------------------------------------------

    def wing_of(self, p: FloatArray) -> tuple[float, ...]:
        """The wing point ``(U, GJ, *extra)`` of a parameter vector."""
        vals = dict(zip(self.wing_keys, p[: len(self.wing_keys)], strict=True))
        return tuple(float(vals.get(key, self.start[key])) for key in self.all_wing)

    def bench_of(self, p: FloatArray) -> BenchParams:
        """The bench of a parameter vector (fixed terms from ``fixed_bench``)."""
        vals = dict(zip(self.bench_keys, p[len(self.wing_keys) :], strict=True))
        return replace(self.fixed_bench, **{k.split('.', 1)[1]: float(v) for k, v in vals.items()})

    def waves_for(self, points: Sequence[tuple[float, ...]]) -> list[list[Wave]]:
        """The model cycles of each wing point at every step's frequency (one batch)."""
        keys = [(*w, f) for w in points for f in self.freqs]
        flat = self.model.waves(keys)
        n = self.freqs.size
        return [flat[i * n : (i + 1) * n] for i in range(len(points))]

    # -- forward model -----------------------------------------------------------------------

    def _stack(self, waves: Sequence[Wave]) -> tuple[ComplexArray, ComplexArray, ComplexArray]:
        """(thrust, window * peak, lift) harmonics of the steps, each (steps, K + 1)."""
        key = tuple(id(w) for w in waves)
        hit = self._stack_cache.get(key)
        if hit is None:
            hit = (
                np.array([w.thrust for w in waves]),
                np.array([w.window * w.peak for w in waves]),
                np.array([w.lift for w in waves]),
            )
            if len(self._stack_cache) > 64:
                self._stack_cache.clear()
            self._stack_cache[key] = hit
        return hit

    def forward(
        self, waves: Sequence[Wave], bench: BenchParams, want_jac: bool
    ) -> tuple[FloatArray, dict[str, FloatArray]]:
        """Predicted measurement vectors (steps, 4K + 4) and d/d(bench term) of each."""
        a, win, lift = self._stack(waves)
        fk = self.freqs[:, None] * np.arange(self.k + 1, dtype=float)[None, :]
        fw: FloatArray = fk
        if self.sample_rate is not None:
            fs = self.sample_rate
            fw = (fs / math.pi) * np.tan(math.pi * np.minimum(fk / fs, 0.49))
        r = fw / bench.natural_frequency_hz
        den = 1.0 - r * r + 2j * bench.damping_ratio * r
        h = 1.0 / den
        e = np.exp(-1j * TWO_PI * fk * bench.delay_s)
        he = h * e
        xt = a - bench.backlash_fraction * win
        cxz, czx = bench.residual_crosstalk_xz, bench.residual_crosstalk_zx
        ux = xt + cxz * lift  # the thrust channel's load before the cell
        uz = lift + czx * xt
        ct = he * ux * bench.gain_x
        cl = he * uz * bench.gain_z
        n = self.freqs.size
        tm = self.t_mid

        def pack(
            t_c: ComplexArray, l_c: ComplexArray, sx: FloatArray, sz: FloatArray
        ) -> FloatArray:
            return np.concatenate([_ri2(t_c), _ri2(l_c), sx[:, None], sz[:, None]], axis=1)

        zeros = np.zeros(n)
        ct0 = ct.copy()
        cl0 = cl.copy()
        ct0[:, 0] += bench.offset_x_n + bench.drift_x_n_per_s * tm
        cl0[:, 0] += bench.offset_z_n + bench.drift_z_n_per_s * tm
        pred = pack(ct0, cl0, zeros + bench.drift_x_n_per_s, zeros + bench.drift_z_n_per_s)
        jac: dict[str, FloatArray] = {}
        if want_jac:
            zc = np.zeros_like(ct)
            dd = -1j * TWO_PI * fk
            jac['bench.delay_s'] = pack(ct * dd, cl * dd, zeros, zeros)
            # dH/dfn = -H^2 dD/dfn, dD/dfn = (-2 r + 2 i zeta)(-r / fn); dD/dzeta = 2 i r.
            d_fn = -h * ((-2.0 * r + 2j * bench.damping_ratio) * (-r / bench.natural_frequency_hz))
            jac['bench.natural_frequency_hz'] = pack(ct * d_fn, cl * d_fn, zeros, zeros)
            d_z = -h * (2j * r)
            jac['bench.damping_ratio'] = pack(ct * d_z, cl * d_z, zeros, zeros)
            jac['bench.gain_x'] = pack(he * ux, zc, zeros, zeros)
            jac['bench.gain_z'] = pack(zc, he * uz, zeros, zeros)
            jac['bench.backlash_fraction'] = pack(
                -he * win * bench.gain_x, -he * win * (czx * bench.gain_z), zeros, zeros
            )
            jac['bench.residual_crosstalk_xz'] = pack(he * lift * bench.gain_x, zc, zeros, zeros)
            jac['bench.residual_crosstalk_zx'] = pack(zc, he * xt * bench.gain_z, zeros, zeros)
            one = zc.copy()
            one[:, 0] = 1.0
            tcol = zc.copy()
            tcol[:, 0] = tm
            jac['bench.offset_x_n'] = pack(one, zc, zeros, zeros)
            jac['bench.offset_z_n'] = pack(zc, one, zeros, zeros)
            jac['bench.drift_x_n_per_s'] = pack(tcol, zc, zeros + 1.0, zeros)
            jac['bench.drift_z_n_per_s'] = pack(zc, tcol, zeros, zeros + 1.0)
        return pred, jac

    def predicted(self, waves: Sequence[Wave], bench: BenchParams) -> FloatArray:
        """Predicted measurement vectors, shape (steps, 4K + 4)."""
        return self.forward(waves, bench, want_jac=False)[0]

    # -- whitening ---------------------------------------------------------------------------

    def whiten(self, diff: FloatArray) -> FloatArray:
        """Whitened residual (or Jacobian column) of a (steps, 4K + 4) difference, flattened."""
        return self.whiten_many(diff[None])[0]

    def whiten_many(self, diffs: FloatArray) -> FloatArray:
        """:meth:`whiten` of a stack (m, steps, 4K + 4) -> (m, steps * (4K + 4))."""
        out = diffs / self.se
        n = self.freqs.size
        for ch, winv in enumerate(self._dc_winv):
            if winv is None:
                continue
            m_col, s_col = self.dc_cols[ch]
            v = np.concatenate([diffs[:, :, m_col], diffs[:, :, s_col]], axis=1)  # (m, 2n)
            z = v @ winv.T
            out[:, :, m_col] = z[:, :n]
            out[:, :, s_col] = z[:, n:]
        return np.asarray(out.reshape(diffs.shape[0], -1))

    def residual_with(self, waves: Sequence[Wave], p: FloatArray) -> FloatArray:
        """Whitened residual at ``p`` with the model cycles given (no model runs)."""
        pred = self.predicted(waves, self.bench_of(p))
        return self.whiten(pred - self.meas)

    def bench_jacobian(self, waves: Sequence[Wave], p: FloatArray) -> FloatArray:
        """Analytic d(residual)/d(bench terms), shape (residuals, bench keys)."""
        if not self.bench_keys:
            return np.zeros((self.meas.size, 0))
        _, jac = self.forward(waves, self.bench_of(p), want_jac=True)
        return np.asarray(self.whiten_many(np.stack([jac[k] for k in self.bench_keys])).T)

    def residual(self, p: FloatArray) -> FloatArray:
        """Whitened residual at ``p`` (runs the model as needed)."""
        (waves,) = self.waves_for([self.wing_of(p)])
        return self.residual_with(waves, p)

    def jacobian(self, p: FloatArray) -> FloatArray:
        """d(residual)/d(parameters): wing by differences (one batch), bench analytic."""
        nw = len(self.wing_keys)
        steps = diff_steps(self.keys, p, self.lower, self.upper)
        points = [p]
        for i in range(nw):
            q = p.copy()
            q[i] += steps[i]
            points.append(q)
        all_waves = self.waves_for([self.wing_of(q) for q in points])
        base_waves = all_waves[0]
        r0 = self.residual_with(base_waves, p)
        jac = np.empty((r0.size, p.size))
        for i in range(nw):
            q = points[1 + i]
            jac[:, i] = (self.residual_with(all_waves[1 + i], q) - r0) / steps[i]
        jac[:, nw:] = self.bench_jacobian(base_waves, p)
        return jac


def _inv_lower(chol: FloatArray | None) -> FloatArray | None:
    """Inverse of a lower Cholesky factor (small: two entries per step)."""
    if chol is None:
        return None
    return np.asarray(solve_triangular(chol, np.eye(chol.shape[0]), lower=True))


def _ri(c: ComplexArray) -> FloatArray:
    """[c_0.real, c_1.real, c_1.imag, ...]."""
    out = np.empty(2 * c.size - 1)
    out[0] = c[0].real
    out[1::2] = c[1:].real
    out[2::2] = c[1:].imag
    return out


def _ri2(c: ComplexArray) -> FloatArray:
    """Row-wise :func:`_ri` of a (steps, K + 1) array."""
    out = np.empty((c.shape[0], 2 * c.shape[1] - 1))
    out[:, 0] = c[:, 0].real
    out[:, 1::2] = c[:, 1:].real
    out[:, 2::2] = c[:, 1:].imag
    return out


def diff_steps(keys: Sequence[str], p: FloatArray, lo: FloatArray, hi: FloatArray) -> FloatArray:
    """Finite-difference steps of the wing keys (relative or from the spec's precision)."""
    steps = np.empty(p.size)
    for i, key in enumerate(keys):
        spec = SPECS[key]
        h = 1e-3 * abs(p[i]) if spec.relative else 1e-3 * spec.precision
        h = max(h, 1e-9)
        if p[i] + h > hi[i]:
            h = -h
        steps[i] = h
    return steps
