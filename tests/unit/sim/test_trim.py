"""Trim estimator (flapwing_sim.core.trim) against a synthetic quasi-steady model.

The synthetic model is the rigid quasi-steady strip integral of docs/model.md (Eqs. 2-4, 9-10
with w = 0) plus a prescribed passive feathering twist that grows towards the tip and with
softness, phi = -(y / (b/2)) * G0 / (G0 + GJ) * alpha_geo. It is not the aeroelastic model, but it
depends on U and GJ in the same nonlinear, saturating way (dead band, feathering) and costs
~0.1 ms, so the tests exercise the optimiser, the phase nuisance and the uncertainties quickly.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import pytest

from flapwing_sim.core.compare import LoadSeries
from flapwing_sim.core.trim import (
    CachedModel,
    TrimError,
    Waveform,
    trim_mean_thrust,
    trim_waveform,
)

HALF_SPAN = 0.5  # [m], Table 1
ROOT_CHORD, TIP_CHORD = 0.20, 0.08  # [m], model.md "Strip geometry"
RHO_AIR = 1.225  # [kg/m^3]
STROKE = math.radians(30.0)  # flap amplitude A [rad], model.md "Kinematics"
G0 = 0.0025  # reference GJ [N m^2], Table 1
F = 5.0  # [Hz]


def synthetic(forward_speed: float, gj: float, frequency: float, n_phase: int = 128) -> Waveform:
    theta = 2 * np.pi * np.arange(n_phase) / n_phase
    n_span = 24
    y = (np.arange(n_span) + 0.5) * HALF_SPAN / n_span
    dy = HALF_SPAN / n_span
    chord = ROOT_CHORD + (TIP_CHORD - ROOT_CHORD) * y / HALF_SPAN
    gamma = STROKE * np.sin(theta)[:, None]
    gamma_dot = 2 * np.pi * frequency * STROKE * np.cos(theta)[:, None]
    v_n = -y * gamma_dot
    alpha_geo = np.arctan2(v_n, forward_speed)
    phi = -(y / HALF_SPAN) * G0 / (G0 + gj) * alpha_geo
    n_v = forward_speed * np.sin(phi) + v_n * np.cos(phi)
    t_v = forward_speed * np.cos(phi) - v_n * np.sin(phi)
    alpha = np.arctan2(n_v, t_v)
    q = 0.5 * RHO_AIR * (n_v**2 + t_v**2) * chord
    lift_s = q * 1.2 * np.sin(2 * alpha)
    drag_s = q * 2.0 * (1 - np.cos(2 * alpha)) / 2
    beta = alpha - phi
    fx = lift_s * np.sin(beta) - drag_s * np.cos(beta)
    normal = lift_s * np.cos(beta) + drag_s * np.sin(beta)
    # Vehicle totals: two wings (model.md "Loads and power").
    thrust = 2 * np.sum(fx, axis=1) * dy
    lift = 2 * np.sum(normal * np.cos(gamma), axis=1) * dy
    return Waveform(theta, thrust, lift)


def bench_record(
    u_true: float,
    *,
    gj: float = G0,
    cycles: int = 10,
    noise: float = 0.05,
    phase_lag: float = 0.7,
    seed: int = 0,
) -> LoadSeries:
    """Bench-like samples (64 per cycle, odd start) of the synthetic model with white noise.

    noise: std as a fraction of each channel's std ('5 % noise' of issue 6).
    """
    rng = np.random.default_rng(seed)
    t = 0.0123 + np.arange(cycles * 64) / (64 * F)
    x = synthetic(u_true, gj, F).evaluate(2 * np.pi * F * t - phase_lag)
    x = x + noise * x.std(axis=0) * rng.standard_normal(x.shape)
    return LoadSeries(t, x[:, 0], x[:, 1])


@pytest.mark.parametrize(('u_true', 'u_start'), [(2.0, 4.0), (4.0, 2.5), (6.0, 3.0)])
@pytest.mark.parametrize('seed', [0, 1])
def test_waveform_trim_recovers_speed_at_5_percent_noise(
    u_true: float, u_start: float, seed: int
) -> None:
    # 20 cycles (4 s at 5 Hz): the standard error of U is then 0.2-0.4 % (it grows at low
    # speed, where U changes the loads least), so 2 % is a >= 5 sigma bound. A 10-cycle window
    # gives 0.3-0.6 %, still inside 2 % but with less margin.
    meas = bench_record(u_true, seed=seed, cycles=20)
    res = trim_waveform(
        meas,
        frequency=F,
        simulate=synthetic,
        initial_forward_speed=u_start,
        torsional_stiffness=G0,
    )
    assert res.success, res.message
    # Issue 6 target: within 2 % at 5 % noise.
    assert abs(res.forward_speed - u_true) < 0.02 * u_true
    # And consistent with its own uncertainty (4 sigma; the model is exact here so the
    # white-noise standard error applies).
    assert abs(res.forward_speed - u_true) < 4 * res.forward_speed_stderr
    assert res.forward_speed_stderr < 0.01 * u_true
    # The nuisance phase: bench lag 0.7 rad minus the phase at the first stamp (t_origin).
    lag = 0.7 - 2 * np.pi * F * 0.0123
    assert res.phase_offset == pytest.approx(lag, abs=5 * res.phase_offset_stderr)
    assert math.isnan(res.torsional_stiffness_stderr)
    assert res.torsional_stiffness == G0
    # Residual RMS of the weighted residual equals the injected noise (5 % of each std).
    assert res.residual_rms == pytest.approx(0.05, rel=0.1)
    assert res.dof == 2 * meas.t.size - 2


def test_trim_fits_stiffness_too() -> None:
    meas = bench_record(4.0, gj=0.004, noise=0.02, cycles=20)
    res = trim_waveform(
        meas,
        frequency=F,
        simulate=synthetic,
        initial_forward_speed=3.0,
        torsional_stiffness=0.0025,
        fit_stiffness=True,
    )
    assert res.success, res.message
    assert res.fit_stiffness
    # U and GJ trade off (feathering vs speed both set the angle of attack): the correlation
    # of their estimates is high, so allow 4 standard errors, and check the errors are small.
    assert abs(res.forward_speed - 4.0) < 4 * res.forward_speed_stderr
    assert abs(res.torsional_stiffness - 0.004) < 4 * res.torsional_stiffness_stderr
    assert res.forward_speed_stderr < 0.05 * 4.0
    assert res.torsional_stiffness_stderr < 0.1 * 0.004
    assert -1.0 <= res.speed_stiffness_correlation <= 1.0


def test_trim_without_phase_fit_needs_the_kinematic_origin() -> None:
    meas = bench_record(4.0, phase_lag=0.0, noise=0.05)
    res = trim_waveform(
        meas,
        frequency=F,
        simulate=synthetic,
        initial_forward_speed=2.5,
        torsional_stiffness=G0,
        fit_phase=False,
        t_origin=0.0,  # the record's phase zero
    )
    assert abs(res.forward_speed - 4.0) < 0.02 * 4.0
    assert math.isnan(res.phase_offset)


def test_trim_thrust_only_and_scan() -> None:
    meas = bench_record(5.0, noise=0.05)
    res = trim_waveform(
        meas,
        frequency=F,
        simulate=synthetic,
        initial_forward_speed=1.0,
        torsional_stiffness=G0,
        channels=('thrust',),
        scan_speeds=[1.0, 3.0, 5.0, 7.0, 9.0],
    )
    assert abs(res.forward_speed - 5.0) < 0.02 * 5.0
    assert set(res.channel_rmse) == {'thrust'}


def test_mean_thrust_sweep_trim() -> None:
    freqs = np.array([2.0, 3.0, 4.0, 5.0, 6.0, 7.0, 8.0])
    truth = np.array([synthetic(4.0, G0, f).mean_thrust for f in freqs])
    # Each mean comes from 50 cycles of 64 samples with 5 % noise: the standard error of a
    # mean is 5 % of the signal std / sqrt(3200), i.e. ~0.1 % of the thrust swing.
    swing = np.array([synthetic(4.0, G0, f).thrust.std() for f in freqs])
    sigma = 0.05 * swing / math.sqrt(50 * 64)
    rng = np.random.default_rng(4)
    measured = truth + sigma * rng.standard_normal(freqs.size)
    model = CachedModel(synthetic)
    res = trim_mean_thrust(
        freqs,
        measured,
        simulate=model,
        initial_forward_speed=2.0,
        torsional_stiffness=G0,
        sigma=sigma,
    )
    assert res.success, res.message
    assert abs(res.forward_speed - 4.0) < 0.02 * 4.0
    assert abs(res.forward_speed - 4.0) < 4 * res.forward_speed_stderr
    assert math.isnan(res.phase_offset)
    # Absolute sigmas: chi^2 per degree of freedom ~1 (6 dof: loose bounds).
    chi2 = res.residual_rms**2 * freqs.size / res.dof
    assert 0.1 < chi2 < 3.0
    assert res.evaluations == model.evaluations
    assert res.requests > res.evaluations  # finite differences and the final check hit the cache


def test_cached_model_counts_and_hits() -> None:
    calls: list[tuple[float, float, float]] = []

    def model(u: float, gj: float, f: float) -> Waveform:
        calls.append((u, gj, f))
        return synthetic(u, gj, f)

    cached = CachedModel(model, maxsize=2)
    cached(4.0, G0, F)
    cached(4.0, G0, F)
    cached(5.0, G0, F)
    cached(6.0, G0, F)  # evicts (4.0, ...)
    cached(4.0, G0, F)
    assert cached.requests == 5
    assert cached.evaluations == 4
    assert len(calls) == 4


def test_cached_model_rejects_non_waveforms() -> None:
    cached = CachedModel(lambda u, gj, f: (u, gj, f))  # type: ignore[arg-type, return-value]
    with pytest.raises(TrimError, match='expected Waveform'):
        cached(1.0, 1.0, 1.0)


def test_waveform_mean_and_periodic_evaluation() -> None:
    theta = np.linspace(0, 2 * np.pi, 33)  # closing sample included: dropped
    wave = Waveform(theta, 0.3 + np.sin(2 * theta), np.cos(theta))
    assert wave.phase.size == 32
    # Periodic trapezoid rule is exact for trigonometric polynomials of degree < n.
    assert wave.mean_thrust == pytest.approx(0.3, abs=1e-12)
    assert wave.mean_lift == pytest.approx(0.0, abs=1e-12)
    x = np.array([0.1, 0.1 + 2 * np.pi, 0.1 - 4 * np.pi])
    vals = wave.evaluate(x)
    np.testing.assert_allclose(vals[0], vals[1], atol=1e-12)
    np.testing.assert_allclose(vals[0], vals[2], atol=1e-12)
    # Periodic cubic spline at 32 points per turn: error ~ (h^4 / 384) |x''''| = 3e-5 for
    # sin(2θ) (h = 2π/32, fourth derivative 16).
    assert vals[0, 0] == pytest.approx(0.3 + math.sin(0.2), abs=1e-4)


@pytest.mark.parametrize(
    ('phase', 'thrust', 'match'),
    [
        (np.array([0.0, 1.0, 0.5, 2.0]), np.zeros(4), 'increase'),
        (np.arange(3.0), np.zeros(3), 'at least 4'),
        (np.arange(4.0), np.array([0.0, math.nan, 0.0, 0.0]), 'non-finite'),
        (np.arange(4.0), np.zeros(5), '1-D of one length'),
    ],
)
def test_waveform_validation(phase: np.ndarray, thrust: np.ndarray, match: str) -> None:
    with pytest.raises(TrimError, match=match):
        Waveform(phase, thrust, np.zeros(phase.size))


def test_trim_argument_errors() -> None:
    meas = bench_record(4.0, cycles=2)
    kwargs: dict[str, Any] = {'simulate': synthetic, 'torsional_stiffness': G0}
    with pytest.raises(TrimError, match='initial_forward_speed'):
        trim_waveform(meas, frequency=F, initial_forward_speed=-1.0, **kwargs)
    with pytest.raises(TrimError, match='frequency'):
        trim_waveform(meas, frequency=0.0, initial_forward_speed=1.0, **kwargs)
    with pytest.raises(TrimError, match='channel'):
        trim_waveform(meas, frequency=F, initial_forward_speed=1.0, channels=('power',), **kwargs)
    with pytest.raises(TrimError, match='sigma'):
        trim_mean_thrust([2.0, 3.0], [0.1, 0.2], initial_forward_speed=1.0, sigma=0.0, **kwargs)
    with pytest.raises(TrimError, match='one length'):
        trim_mean_thrust([2.0, 3.0], [0.1], initial_forward_speed=1.0, **kwargs)


def test_counters_are_per_fit_with_a_shared_cache() -> None:
    model = CachedModel(synthetic)
    meas = bench_record(4.0, cycles=10)
    kwargs: dict[str, Any] = {
        'frequency': F,
        'simulate': model,
        'initial_forward_speed': 3.0,
        'torsional_stiffness': G0,
    }
    first = trim_waveform(meas, **kwargs)
    second = trim_waveform(meas, **kwargs)  # same path: every model run is a cache hit
    assert first.evaluations > 0
    assert second.evaluations == 0
    assert second.requests > 0
    assert second.forward_speed == first.forward_speed
    assert model.evaluations == first.evaluations
