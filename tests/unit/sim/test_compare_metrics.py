"""Harmonics, cycle segmentation and window/cycle metrics on analytic signals."""

from __future__ import annotations

import math

import numpy as np
import pytest

from flapwing_sim.core.compare import LoadSeries, compare_cycles, compare_window, summarise_cycles
from flapwing_sim.core.signals import (
    SignalError,
    cycle_edges_from_flap_angle,
    cycle_edges_from_frequency,
    cycle_edges_from_index,
    cycle_edges_from_phase,
    fit_harmonics,
)

F = 5.0
SPC = 64
DT = 1.0 / (SPC * F)
# Exact analytic identities evaluated in float64: rounding only.
EXACT = 1e-9


def sine_sum(theta: np.ndarray, mean: float, terms: dict[int, tuple[float, float]]) -> np.ndarray:
    """Return mean + sum_k M_k sin(k theta + phi_k) for terms {k: (M_k, phi_k)}."""
    out = np.full_like(theta, mean)
    for k, (mag, ph) in terms.items():
        out += mag * np.sin(k * theta + ph)
    return out


TERMS = {1: (1.2, 0.4), 2: (0.5, -1.1), 5: (0.1, 2.0)}


@pytest.mark.parametrize(
    ('cycles', 'irregular'),
    [(3.0, False), (3.37, False), (2.61, True)],  # integer, fractional, jittered + fractional
)
def test_harmonics_exact_on_sinusoids(cycles: float, irregular: bool) -> None:
    rng = np.random.default_rng(0)
    t = np.arange(int(cycles * SPC)) * DT + 0.3
    if irregular:
        t = t + rng.uniform(-0.3, 0.3, t.size) * DT
    t_origin = 0.3
    x = sine_sum(2 * np.pi * F * (t - t_origin), 0.3, TERMS)
    fit = fit_harmonics(t, x, F, n_harmonics=6, t_origin=t_origin)
    expected = [0.3, 1.2, 0.5, 0.0, 0.0, 0.1, 0.0]
    # Least squares on an exactly representable signal: exact to rounding, whatever the
    # (non-integer) number of cycles or the stamp spacing.
    np.testing.assert_allclose(fit.magnitudes, expected, atol=EXACT)
    for k, (_, ph) in TERMS.items():
        assert fit.phases[k] == pytest.approx(ph, abs=EXACT)
    assert fit.mean == pytest.approx(0.3, abs=EXACT)
    assert fit.residual_rms < EXACT
    np.testing.assert_allclose(fit.evaluate(t), x, atol=EXACT)


def test_flap_angle_has_zero_phase_and_mean_sign_sets_phase0() -> None:
    t = np.arange(200) * DT
    theta = 2 * np.pi * F * t
    fit = fit_harmonics(t, -0.2 + math.radians(30) * np.sin(theta), F)
    assert fit.phases[1] == pytest.approx(0.0, abs=EXACT)
    assert fit.magnitudes[1] == pytest.approx(math.radians(30), abs=EXACT)
    assert fit.phases[0] == pytest.approx(math.pi)
    assert fit.magnitudes[0] == pytest.approx(0.2, abs=EXACT)


def test_harmonics_errors() -> None:
    t = np.arange(200) * DT
    with pytest.raises(SignalError, match='Nyquist'):
        fit_harmonics(t, np.sin(t), 40.0, n_harmonics=6)  # 240 Hz > 160 Hz Nyquist
    with pytest.raises(SignalError, match='samples cannot fit'):
        fit_harmonics(t[:10], np.sin(t[:10]), F)
    with pytest.raises(SignalError, match='frequency'):
        fit_harmonics(t, np.sin(t), 0.0)
    with pytest.raises(SignalError, match='one channel'):
        fit_harmonics(t, np.ones((200, 2)), F)


# --------------------------------------------------------------------------------------------
# Cycle segmentation
# --------------------------------------------------------------------------------------------


def test_edges_from_frequency() -> None:
    edges = cycle_edges_from_frequency(0.05, 1.01, F, t_origin=0.01)
    np.testing.assert_allclose(edges, 0.01 + np.arange(1, 6) / F, atol=1e-12)


def test_edges_from_phase_wrapped_and_unwrapped_agree() -> None:
    t = np.arange(5 * SPC) * DT + 0.0123
    theta = 2 * np.pi * F * t - 0.5
    expected = (np.arange(0, 6) * 2 * np.pi + 0.5) / (2 * np.pi * F)
    expected = expected[(expected > t[0]) & (expected < t[-1])]
    for phase in (theta, np.mod(theta, 2 * np.pi), np.angle(np.exp(1j * theta))):
        # The phase is linear in t, so linear interpolation of the crossing is exact.
        np.testing.assert_allclose(cycle_edges_from_phase(t, phase), expected, atol=1e-9)


def test_edges_from_noisy_flap_angle() -> None:
    rng = np.random.default_rng(3)
    t = np.arange(8 * SPC) * DT
    gamma = 0.1 + math.radians(30) * np.sin(2 * np.pi * F * t)
    noisy = gamma + 0.02 * rng.standard_normal(t.size)  # ~4 % of the amplitude
    edges = cycle_edges_from_flap_angle(t, noisy)
    # Hysteresis keeps exactly one edge per cycle (t = 0 is not a crossing from below).
    assert edges.size == 7
    # Noise of 0.02 rad on a slope of A*2*pi*f = 16.4 rad/s shifts a crossing by ~1.2 ms
    # (std); the bound below is 3 sigma plus the mid-range estimate's error.
    np.testing.assert_allclose(edges, np.arange(1, 8) / F, atol=4e-3)
    clean = cycle_edges_from_flap_angle(t, gamma)
    # The chord between samples deviates from the sine by O(dt^2 curvature) ~ 1e-6 s at the
    # crossing, where the curvature is small.
    np.testing.assert_allclose(clean, np.arange(1, 8) / F, atol=1e-6)


def test_edges_from_index() -> None:
    t = np.arange(10, dtype=float)
    idx = np.array([0, 0, 1, 1, 1, 2, 2, 3, 3, 3])
    np.testing.assert_allclose(cycle_edges_from_index(t, idx), [2.0, 5.0, 7.0])


# --------------------------------------------------------------------------------------------
# Window and cycle metrics
# --------------------------------------------------------------------------------------------

THRUST_SIM = (0.6, {2: (0.5, 0.3), 4: (0.1, -0.5)})
LIFT_SIM = (0.0, {1: (3.0, 0.2), 3: (0.4, 1.0)})


def make_series(
    t: np.ndarray, t_delay: float, thrust_phase: float, lift_gain: float
) -> LoadSeries:
    theta = 2 * np.pi * F * (t - t_delay)
    mean_t, terms_t = THRUST_SIM
    thrust = sine_sum(theta, mean_t + 0.1, {2: (0.5, 0.3 + thrust_phase), 4: terms_t[4]})
    mean_l, terms_l = LIFT_SIM
    lift = sine_sum(theta, mean_l, {k: (lift_gain * m, p) for k, (m, p) in terms_l.items()})
    return LoadSeries(t, thrust, lift)


def simulated(t: np.ndarray) -> LoadSeries:
    theta = 2 * np.pi * F * t
    return LoadSeries(t, sine_sum(theta, *THRUST_SIM), sine_sum(theta, *LIFT_SIM))


def test_window_metrics_exact_on_analytic_signals() -> None:
    """Stamps-only alignment; differences chosen so every metric has a closed form."""
    t = np.arange(12 * SPC) * DT
    dphi = 0.25  # measured 2f thrust leads by 0.25 rad
    gain = 1.2  # measured lift 20 % larger
    meas = make_series(t, 0.0, dphi, gain)
    # Exactly 10 cycles (640 samples) so that the discrete means of sin products vanish.
    res = compare_window(meas, simulated(t), frequency=F, time_shift=0.0, end=10 / F - DT / 2)
    assert res.samples == 640
    assert res.cycles == pytest.approx(10 - 1 / SPC)
    th, li = res.thrust, res.lift
    # Thrust: offset 0.1 N plus a 2f component 0.5 sin(2θ + 0.3 + dphi) vs 0.5 sin(2θ + 0.3):
    # the error is 0.1 + 2·0.5·sin(dphi/2) cos(2θ + 0.3 + dphi/2), so
    # RMSE² = 0.1² + (2·0.5·sin(dphi/2))² / 2.
    rmse_t = math.sqrt(0.01 + (2 * 0.5 * math.sin(dphi / 2)) ** 2 / 2)
    assert th.rmse == pytest.approx(rmse_t, rel=EXACT)
    var_s = (0.5**2 + 0.1**2) / 2
    corr_t = (0.5**2 * math.cos(dphi) + 0.1**2) / 2 / var_s
    assert th.correlation == pytest.approx(corr_t, rel=EXACT)
    assert th.mean_measured == pytest.approx(0.7, abs=EXACT)
    assert th.mean_simulated == pytest.approx(0.6, abs=EXACT)
    assert th.mean_difference == pytest.approx(0.1, abs=EXACT)
    assert th.phase_2f_difference == pytest.approx(dphi, abs=EXACT)
    assert th.phase_2f_simulated == pytest.approx(0.3, abs=EXACT)
    assert th.nrmse == pytest.approx(th.rmse / th.range_measured, rel=EXACT)
    np.testing.assert_allclose(th.harmonics_simulated, [0.6, 0, 0.5, 0, 0.1, 0, 0], atol=EXACT)
    # Lift: error (gain - 1)·lift, so RMSE = 0.2·sqrt((3² + 0.4²)/2), correlation 1.
    assert li.rmse == pytest.approx(0.2 * math.sqrt((9 + 0.16) / 2), rel=EXACT)
    assert li.correlation == pytest.approx(1.0, abs=EXACT)
    assert li.phase_f_difference == pytest.approx(0.0, abs=EXACT)
    assert li.phase_f_measured == pytest.approx(0.2, abs=EXACT)
    np.testing.assert_allclose(li.harmonics_measured, [0, 3.6, 0, 0.48, 0, 0, 0], atol=EXACT)
    assert res.shift_estimate is None


def test_window_estimates_shift_and_then_matches() -> None:
    """A delayed, offset copy: the shift is found and, once removed, RMSE is the offset."""
    t_s = np.arange(12 * SPC) * DT
    delay = 2.3 * DT
    t_m = np.arange(0.0007, 12 / F, DT / 1.5)
    meas = make_series(t_m, delay, 0.0, 1.0)
    res = compare_window(meas, simulated(t_s), frequency=F)
    assert res.shift_estimate is not None
    # Noise-free: spline error only (see test_compare_align).
    assert res.time_shift == pytest.approx(delay, abs=1e-4 * DT)
    # The measurement is linearly interpolated at 96 samples/cycle: the 4f error of that
    # interpolation is ~(2π·4/96)²/8 · 0.1 N ≈ 1e-3 N, the lift's ~(2π·3/96)²/8 · 0.4 ≈ 2e-3 N.
    assert res.thrust.rmse == pytest.approx(0.1, abs=2e-3)
    assert res.lift.rmse < 4e-3
    assert res.thrust.correlation > 0.9999
    assert res.thrust.phase_2f_difference == pytest.approx(0.0, abs=1e-3)


def test_phase_difference_without_alignment_is_the_delay() -> None:
    t = np.arange(12 * SPC) * DT
    delay = 3.0 * DT
    res = compare_window(
        make_series(t, delay, 0.0, 1.0), simulated(t), frequency=F, time_shift=0.0
    )
    # A pure delay lags harmonic k by k·2πf·delay.
    assert res.lift.phase_f_difference == pytest.approx(-2 * np.pi * F * delay, abs=EXACT)
    assert res.thrust.phase_2f_difference == pytest.approx(-4 * np.pi * F * delay, abs=EXACT)


def test_cycles_exact_and_phase_relative_to_cycle_start() -> None:
    t = np.arange(8 * SPC) * DT + 0.0
    meas = make_series(t, 0.0, 0.25, 1.2)
    edges = cycle_edges_from_frequency(t[0], t[-1], F)
    cycles = compare_cycles(meas, simulated(t), edges=edges, time_shift=0.0)
    # 8 cycles of samples cover 7 complete [edge, edge) intervals; the 8th lacks its last sample.
    assert len(cycles) == 7
    window = compare_window(meas, simulated(t), frequency=F, time_shift=0.0, end=7 / F - DT / 2)
    for i, c in enumerate(cycles):
        assert c.samples == SPC
        assert c.window_start == pytest.approx(i / F)
        assert c.frequency == pytest.approx(F)
        # Every cycle is the same periodic signal: same metrics as the whole window.
        assert c.thrust.rmse == pytest.approx(window.thrust.rmse, rel=EXACT)
        assert c.lift.correlation == pytest.approx(1.0, abs=EXACT)
        assert c.thrust.phase_2f_simulated == pytest.approx(0.3, abs=EXACT)
    summary = summarise_cycles(cycles)
    assert summary['cycles'] == 7
    assert summary['thrust_rmse'] == pytest.approx(window.thrust.rmse, rel=EXACT)


def test_cycles_follow_a_varying_frequency() -> None:
    """Chirp: per-cycle frequency from the edges keeps per-cycle harmonics exact-ish."""
    t = np.arange(4000) * 1e-3
    f0, rate = 4.0, 0.5  # f(t) = f0 + rate t  [Hz]
    phase = 2 * np.pi * (f0 * t + 0.5 * rate * t**2)
    sim = LoadSeries(t, 0.5 + 0.3 * np.sin(2 * phase), np.sin(phase))
    edges = cycle_edges_from_phase(t, phase)
    cycles = compare_cycles(sim, sim, edges=edges, time_shift=0.0)
    assert len(cycles) == edges.size - 1
    for c in cycles:
        assert c.thrust.rmse == 0.0
        # Within one cycle the frequency drifts by ~rate/f² ≈ 2-3 %; the fitted constant-f
        # harmonics then see ~1e-2 leakage.
        assert c.lift.harmonics_measured[1] == pytest.approx(1.0, rel=0.03)
        assert c.thrust.mean_measured == pytest.approx(0.5, abs=0.02)


def test_gap_is_rejected() -> None:
    t = np.arange(6 * SPC) * DT
    keep = (t < 0.3) | (t > 0.4)
    with pytest.raises(SignalError, match='gap'):
        compare_window(
            LoadSeries(t[keep], np.sin(t[keep]), np.cos(t[keep])),
            simulated(t),
            frequency=F,
            time_shift=0.0,
        )


def test_load_series_validation() -> None:
    with pytest.raises(SignalError):
        LoadSeries(np.arange(3.0), np.zeros(3), np.zeros(4))
    with pytest.raises(SignalError, match='increasing'):
        LoadSeries(np.array([0.0, 2.0, 1.0]), np.zeros(3), np.zeros(3))
