"""The identification's standard errors hold for correlated noise (flapwing_sim.core.identify).

Monte-Carlo checks on synthetic steps whose noise is known: AR(1) noise correlated over a few
percent of a cycle (a filtered, vibrating sensor), and an offset random walk across steps. A
reported standard error is a claim about the spread of the estimate over repeated runs; these
tests measure that spread and compare.
"""

from __future__ import annotations

import math

import numpy as np
from scipy.signal import lfilter

from flapwing_sim.core.identify import StepData, estimate_walk, summarise_step
from flapwing_sim.core.identify.problem import walk_covariance

FS = 2000.0  # [Hz] the virtual bench's sample rate
F = 5.0  # [Hz]
CYCLES = 20
K = 6


def _step(rng: np.random.Generator, noise: np.ndarray, t0: float = 0.0) -> StepData:
    t = t0 + np.arange(int(CYCLES * FS / F)) / FS
    theta = 2 * math.pi * F * (t - t0)
    thrust = 0.3 * (1 - np.cos(2 * theta)) + 0.05 * np.sin(3 * theta) + noise[0]
    lift = -0.8 * np.cos(theta) + 0.1 * np.sin(2 * theta) + noise[1]
    return StepData(F, t, theta, thrust, lift)


def _ar1(rng: np.random.Generator, n: int, rho: float, sigma: float) -> np.ndarray:
    """AR(1) noise of marginal standard deviation ``sigma``, (2, n)."""
    e = rng.standard_normal((2, n)) * sigma * math.sqrt(1 - rho * rho)
    return np.asarray(lfilter([1.0], [1.0, -rho], e, axis=1))


def test_ar1_noise_standard_errors_match_the_monte_carlo_spread() -> None:
    # rho = 0.98 at 2 kHz: correlation time 25 ms, an eighth of a 5 Hz cycle. The white-noise
    # formula then understates the errors about 10-fold; the cluster sandwich must not.
    rng = np.random.default_rng(11)
    n = int(CYCLES * FS / F)
    runs = 300
    est = np.empty((runs, 4))
    rep = np.empty((runs, 4))
    for i in range(runs):
        s = summarise_step(_step(rng, _ar1(rng, n, 0.98, 0.004)), K)
        # thrust mean, thrust Re c_2 (a loaded harmonic), lift Re c_1, lift Im c_5
        est[i] = [s.thrust[0].real, s.thrust[2].real, s.lift[1].real, s.lift[5].imag]
        rep[i] = [s.thrust_se[0], s.thrust_se[3], s.lift_se[1], s.lift_se[10]]
    spread = est.std(axis=0, ddof=1)
    reported = np.median(rep, axis=0)
    # Within 30 % of the Monte-Carlo spread (the tolerance; 300 runs give the spread
    # itself to about 4 %).
    np.testing.assert_allclose(reported, spread, rtol=0.30)
    # ... where the white-noise errors (the sandwich's floor) would be far off: the test can
    # fail. Design columns of the four: mean 0, cos 2 theta 4, cos theta 2, sin 5 theta 11.
    s = summarise_step(_step(rng, _ar1(rng, n, 0.98, 0.004)), K)
    cols = ((0, 0), (0, 4), (1, 2), (1, 11))
    white = [rep[-1, j] / math.sqrt(s.correlation_factor[ch][c]) for j, (ch, c) in enumerate(cols)]
    assert np.all(np.array(white) < 0.5 * spread)


def test_white_noise_standard_errors_stay_white() -> None:
    rng = np.random.default_rng(12)
    n = int(CYCLES * FS / F)
    runs = 300
    est = np.empty((runs, 2))
    rep = np.empty((runs, 2))
    for i in range(runs):
        s = summarise_step(_step(rng, 0.002 * rng.standard_normal((2, n))), K)
        est[i] = [s.thrust[2].real, s.lift[1].imag]
        rep[i] = [s.thrust_se[3], s.lift_se[2]]
    np.testing.assert_allclose(np.median(rep, axis=0), est.std(axis=0, ddof=1), rtol=0.2)


def _walk(rng: np.random.Generator, t: np.ndarray, q: float) -> np.ndarray:
    dt = np.diff(t, prepend=0.0)
    return np.cumsum(math.sqrt(q) * np.sqrt(dt) * rng.standard_normal((2, t.size)), axis=1)


def test_random_walk_rate_is_estimated_from_the_steps() -> None:
    q = (1.5e-4) ** 2  # the virtual bench's default walk [N^2/s]
    rng = np.random.default_rng(5)
    per_step = []
    pooled = []
    for _ in range(60):
        summaries = []
        for j in range(5):
            t0 = 8.0 * j + 2.0
            t = t0 + np.arange(int(CYCLES * FS / F)) / FS
            noise = 0.002 * rng.standard_normal((2, t.size)) + _walk(rng, t, q)
            summaries.append(summarise_step(_step(rng, noise, t0), K))
        per_step += [s.walk_moments[0][0] for s in summaries]
        pooled.append(estimate_walk(summaries)[0])
    # Each step's estimate is unbiased: the mean of 300 within 30 % (its standard error is
    # about 10 %; one step's estimate scatters by about 170 %).
    assert abs(float(np.mean(per_step)) / q - 1.0) < 0.3
    # A run's pooled estimate is never negative, and of the right size on average (clipped
    # at 0, so its mean lies a little above the per-step mean).
    assert min(pooled) >= 0.0
    assert 0.6 < float(np.mean(pooled)) / q < 1.6


def test_walk_covariance_matches_simulated_step_means_and_slopes() -> None:
    spans = [(1.0, 4.0), (6.0, 9.0)]
    q = 1.0
    cov = walk_covariance(spans, q, 0.0)
    rng = np.random.default_rng(3)
    t = np.linspace(0.0, 9.0, 9001)
    vals = []
    for _ in range(3000):
        w = np.cumsum(np.sqrt(np.diff(t, prepend=0.0)) * rng.standard_normal(t.size))
        row = []
        for a, b in spans:
            sel = (t >= a) & (t <= b)
            row.append(np.polyfit(t[sel] - 0.5 * (a + b), w[sel], 1)[::-1])
        vals.append([row[0][0], row[1][0], row[0][1], row[1][1]])
    mc = np.cov(np.array(vals).T)
    np.testing.assert_allclose(np.diag(cov), np.diag(mc), rtol=0.1)
    assert abs(cov[0, 1] - mc[0, 1]) < 0.1 * mc[0, 1]
