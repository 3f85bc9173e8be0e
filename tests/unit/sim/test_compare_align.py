"""Alignment by stamps and time-shift estimation (flapwing_sim.core.signals)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from flapwing_sim.core.signals import (
    SignalError,
    as_stamped,
    estimate_time_shift,
    resample_common,
    wrap_phase,
)

F = 5.0  # flapping frequency [Hz]
SPC = 64  # samples per cycle of the simulation (the target rate)
DT = 1.0 / (SPC * F)  # simulation sample period [s]


def loads(t: np.ndarray, f: float = F) -> np.ndarray:
    """Thrust-like (2f, 4f) and lift-like (f, 3f) columns, shape (n, 2)."""
    th = 2.0 * np.pi * f * t
    thrust = 0.3 + 0.5 * np.sin(2 * th + 0.4) + 0.1 * np.sin(4 * th - 1.0)
    lift = np.sin(th + 0.2) + 0.2 * np.sin(3 * th + 1.0)
    return np.column_stack([thrust, lift])


def bench(
    shift: float,
    *,
    cycles: float,
    noise: float,
    seed: int,
    rate_ratio: float = 1.37,
    jitter: float = 0.1,
    f: float = F,
) -> tuple[np.ndarray, np.ndarray]:
    """Bench-like copy of `loads`: delayed, another rate, jittered stamps, gain, offset, noise.

    noise is the white-noise std as a fraction of each channel's std.
    """
    rng = np.random.default_rng(seed)
    step = 1.0 / (SPC * f * rate_ratio)
    t = 0.0013 + step * np.arange(math.floor(cycles / f / step))
    t = t + rng.uniform(-jitter, jitter, t.size) * step  # stamps stay increasing (|jitter| < 0.5)
    x = 1.1 * loads(t - shift, f) + np.array([0.2, -0.1])
    x += noise * x.std(axis=0) * rng.standard_normal(x.shape)
    return t, x


def sim(cycles: float, f: float = F) -> tuple[np.ndarray, np.ndarray]:
    t = np.arange(math.floor(cycles * SPC)) / (SPC * f)
    return t, loads(t, f)


@pytest.mark.parametrize('shift_samples', [0.0, 0.37, 3.71, -10.29, 0.45 * SPC])
def test_shift_noise_free_sub_sample(shift_samples: float) -> None:
    """Different rates (1.37x), jittered stamps, gain 1.1 and offsets, no noise."""
    shift = shift_samples * DT
    t_s, x_s = sim(20)
    t_m, x_m = bench(shift, cycles=20, noise=0.0, seed=1)
    est = estimate_time_shift(t_s, x_s, t_m, x_m, max_shift=0.5 / F)
    # Target of issue 6 is 1 % of a sample period; noise-free, only the cubic-spline error of
    # the reference (~1e-5 samples at 64 samples/cycle) remains, so ask for 100x better.
    assert abs(est.shift - shift) < 1e-4 * DT
    assert not est.at_bound
    assert est.correlation > 0.999999
    # The coarse FFT + parabola step alone is within a tenth of a sample.
    assert abs(est.coarse_shift - shift) < 0.1 * DT


@pytest.mark.parametrize(
    ('noise', 'cycles', 'f'),
    [
        # 1 % noise, 30 cycles: predicted std ~0.0017 samples (Gauss-Newton, checked by the
        # calibration test below), so the 1 % target holds with a ~6 sigma margin.
        (0.01, 30, 5.0),
        # 5 % noise over a 60 s, 640 Hz recording at 10 Hz (600 cycles at 64 samples/cycle):
        # predicted std ~0.0011 samples, ~9 sigma margin.
        (0.05, 600, 10.0),
    ],
)
def test_shift_with_noise_within_one_percent_of_a_sample(
    noise: float, cycles: int, f: float
) -> None:
    dt = 1.0 / (SPC * f)
    shift = 3.71 * dt
    t_s, x_s = sim(cycles, f)
    t_m, x_m = bench(shift, cycles=cycles, noise=noise, seed=7, rate_ratio=1.0, f=f)
    est = estimate_time_shift(t_s, x_s, t_m, x_m, max_shift=0.5 / f)
    assert abs(est.shift - shift) < 0.01 * dt  # issue 6 target: 1 % of a sample period
    assert est.stderr < 0.0025 * dt  # the estimator's own uncertainty agrees


def test_shift_stderr_is_calibrated() -> None:
    """Monte Carlo: empirical scatter of the estimate matches its reported standard error."""
    shift = 3.71 * DT
    t_s, x_s = sim(20)
    errors, stderrs = [], []
    for seed in range(40):
        t_m, x_m = bench(shift, cycles=20, noise=0.05, seed=seed)
        est = estimate_time_shift(t_s, x_s, t_m, x_m, max_shift=0.5 / F)
        errors.append(est.shift - shift)
        stderrs.append(est.stderr)
    err = np.asarray(errors)
    # Unbiased: the mean error over 40 draws is within 3 standard errors of the mean.
    assert abs(err.mean()) < 3.0 * np.mean(stderrs) / math.sqrt(err.size)
    # Calibrated within the sampling error of a 40-draw std (~11 %) plus the Gauss-Newton
    # approximation (it measured ~1.0-1.2 here): accept a ratio in [0.7, 1.5].
    ratio = err.std(ddof=1) / np.mean(stderrs)
    assert 0.7 < ratio < 1.5


def test_shift_beyond_half_period_is_ambiguous_and_reported_modulo_period() -> None:
    """A delay of 0.8 T is found as -0.2 T: periodic signals cannot tell them apart."""
    period = 1.0 / F
    t_s, x_s = sim(20)
    t_m, x_m = bench(0.8 * period, cycles=20, noise=0.0, seed=2)
    est = estimate_time_shift(t_s, x_s, t_m, x_m, max_shift=0.5 * period)
    np.testing.assert_allclose(est.shift, -0.2 * period, atol=1e-4 * DT)


def test_shift_outside_a_tight_bound_is_flagged() -> None:
    t_s, x_s = sim(20)
    t_m, x_m = bench(10.0 * DT, cycles=20, noise=0.0, seed=3)
    est = estimate_time_shift(t_s, x_s, t_m, x_m, max_shift=4.0 * DT)
    assert est.at_bound
    assert abs(est.shift) <= 4.0 * DT + 1e-12


def test_single_channel_lift_works() -> None:
    t_s, x_s = sim(10)
    t_m, x_m = bench(-2.2 * DT, cycles=10, noise=0.0, seed=4)
    est = estimate_time_shift(t_s, x_s[:, 1], t_m, x_m[:, 1], max_shift=0.5 / F)
    assert abs(est.shift + 2.2 * DT) < 1e-4 * DT
    # The grid runs at the faster (bench) rate, 1.37x the simulation's.
    assert est.sample_period == pytest.approx(DT / 1.37, rel=0.01)  # jittered median
    assert est.shift_samples == pytest.approx(-2.2 * DT / est.sample_period, abs=1e-4)


def test_constant_channel_is_ignored() -> None:
    t_s, x_s = sim(10)
    t_m, x_m = bench(1.5 * DT, cycles=10, noise=0.0, seed=5)
    x_s[:, 0] = 1.0
    x_m[:, 0] = 2.0
    est = estimate_time_shift(t_s, x_s, t_m, x_m, max_shift=0.5 / F)
    assert abs(est.shift - 1.5 * DT) < 1e-4 * DT


@pytest.mark.parametrize(
    ('t_m', 'x_m', 'match'),
    [
        (np.arange(10.0, 11.0, DT), None, 'overlap'),  # disjoint in time
        (np.arange(0.0, 1.0, DT), 'const', 'constant'),
    ],
)
def test_shift_errors(t_m: np.ndarray, x_m: object, match: str) -> None:
    t_s, x_s = sim(5)
    xm = np.ones((t_m.size, 2)) if x_m == 'const' else loads(t_m)
    with pytest.raises(SignalError, match=match):
        estimate_time_shift(t_s, x_s, t_m, xm, max_shift=0.5 / F)


def test_shift_rejects_bad_bound_and_channel_mismatch() -> None:
    t_s, x_s = sim(5)
    with pytest.raises(SignalError, match='max_shift'):
        estimate_time_shift(t_s, x_s, t_s, x_s, max_shift=0.0)
    with pytest.raises(SignalError, match='channels'):
        estimate_time_shift(t_s, x_s, t_s, x_s[:, 0], max_shift=0.1)


@pytest.mark.parametrize(
    ('t', 'x', 'match'),
    [
        ([0.0, 1.0, 1.0], [1.0, 2.0, 3.0], 'strictly increasing'),
        ([0.0, 1.0, 2.0], [1.0, math.nan, 3.0], 'not finite'),
        ([0.0, math.inf], [1.0, 2.0], 'not finite'),
        ([0.0, 1.0], [1.0, 2.0, 3.0], 'shape'),
        ([0.0], [1.0], 'at least 2'),
    ],
)
def test_as_stamped_rejects(t: list[float], x: list[float], match: str) -> None:
    with pytest.raises(SignalError, match=match):
        as_stamped(t, x)


def test_resample_common_is_exact_on_linear_signals_and_stays_in_overlap() -> None:
    t_a = np.linspace(0.0, 1.0, 101)
    t_b = np.linspace(0.25, 2.0, 37)
    grid = resample_common(t_a, 3.0 * t_a + 1.0, t_b, -2.0 * t_b, dt=0.01, shift_b=0.05)
    assert grid.t[0] >= 0.25 - 0.05 - 1e-12
    assert grid.t[-1] <= 1.0 + 1e-12
    # Linear interpolation reproduces linear signals to rounding.
    np.testing.assert_allclose(grid.a, 3.0 * grid.t + 1.0, rtol=1e-12)
    np.testing.assert_allclose(grid.b, -2.0 * (grid.t + 0.05), rtol=1e-12)
    np.testing.assert_allclose(np.diff(grid.t), 0.01, rtol=1e-9)


def test_resample_common_needs_overlap() -> None:
    with pytest.raises(SignalError, match='overlap'):
        resample_common([0.0, 1.0], [0.0, 1.0], [2.0, 3.0], [0.0, 1.0])


@pytest.mark.parametrize(
    ('phase', 'wrapped'),
    [(0.0, 0.0), (math.pi, math.pi), (-math.pi, math.pi), (3.0 * math.pi / 2, -math.pi / 2)],
)
def test_wrap_phase(phase: float, wrapped: float) -> None:
    assert wrap_phase(phase) == pytest.approx(wrapped, abs=1e-15)
