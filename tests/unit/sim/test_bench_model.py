"""Bench model (flapwing_sim.core.bench): harmonic form against the virtual rig's time domain."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.signal import lfilter

from flapwing_sim.core.bench import (
    BenchParams,
    backlash_window,
    biquad_lowpass,
    cycle_harmonics,
    cycle_peak,
    electrical_power,
    measured_cycle,
    synthesise,
)
from flapwing_sim.errors import ParameterError

FS = 2000.0  # [Hz] the virtual rig's sample rate


def _cycle(n: int = 256) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A thrust/lift cycle with the harmonic structure of the model (even / odd harmonics)."""
    phase = np.arange(n) * (2 * math.pi / n)
    thrust = 0.3 * (1 - np.cos(2 * phase)) + 0.05 * np.cos(4 * phase + 0.3)
    lift = -0.8 * np.cos(phase) + 0.1 * np.sin(3 * phase)
    return phase, thrust, lift


def test_harmonic_bench_equals_time_domain_filtering_of_a_steady_cycle() -> None:
    """Delay + sampled load cell + gain in the harmonic domain = lfilter on a long record."""
    bench = BenchParams(delay_s=0.004, natural_frequency_hz=90.0, damping_ratio=0.3,
                        gain_x=1.05, gain_z=0.97, backlash_fraction=0.2)  # fmt: skip
    phase, thrust, lift = _cycle()
    f = 6.0
    ct, cl = measured_cycle(bench, phase, thrust, lift, f, n_harmonics=24)
    # Time domain: the rig's order (backlash at the delayed phase, then the biquad).
    t = np.arange(int(3.0 * FS)) / FS
    theta = 2 * math.pi * f * t
    th_d = theta - 2 * math.pi * f * bench.delay_s
    gap = bench.backlash_fraction * np.max(np.abs(thrust))
    x = np.interp(np.mod(th_d, 2 * math.pi), phase, thrust, period=2 * math.pi)
    x = x - gap * backlash_window(th_d)
    z = np.interp(np.mod(th_d, 2 * math.pi), phase, lift, period=2 * math.pi)
    b, a = biquad_lowpass(bench.natural_frequency_hz, bench.damping_ratio, 1 / FS)
    xm = bench.gain_x * lfilter(b, a, x)
    zm = bench.gain_z * lfilter(b, a, z)
    tail = t > 1.0  # transient of the filter gone
    from flapwing_sim.core.bench import load_cell_response

    fk = f * np.arange(25)
    tr_d = load_cell_response(fk, bench.natural_frequency_hz, bench.damping_ratio, FS)
    tr_c = load_cell_response(fk, bench.natural_frequency_hz, bench.damping_ratio)
    ratio = tr_d / tr_c
    xs = synthesise(ct * ratio, theta[tail])
    zs = synthesise(cl * ratio, theta[tail])
    scale = np.ptp(xm[tail])
    assert np.max(np.abs(xs - xm[tail])) < 0.01 * scale
    assert np.max(np.abs(zs - zm[tail])) < 0.01 * np.ptp(zm[tail])
    # Without the delay the signals would be far apart (the test can fail).
    no_delay = BenchParams(
        natural_frequency_hz=90.0, damping_ratio=0.3, gain_x=1.05, backlash_fraction=0.2
    )
    ct0, _ = measured_cycle(no_delay, phase, thrust, lift, f)
    assert (
        np.max(np.abs(synthesise(ct0 * ratio[: ct0.size], theta[tail]) - xm[tail])) > 0.05 * scale
    )


def test_backlash_takes_the_gap_off_the_downstroke_only() -> None:
    phase, thrust, lift = _cycle()
    ct, _ = measured_cycle(BenchParams(backlash_fraction=0.3), phase, thrust, lift, 5.0)
    ct0, _ = measured_cycle(BenchParams(), phase, thrust, lift, 5.0)
    diff = synthesise(ct0 - ct, phase)
    gap = 0.3 * np.max(np.abs(thrust))
    up = np.cos(phase) > 0.3
    down = np.cos(phase) < -0.3
    assert np.max(np.abs(diff[up])) < 0.05 * gap
    assert np.min(diff[down]) > 0.9 * gap


def test_cycle_peak_does_not_depend_on_where_the_samples_fall() -> None:
    # A sharp peak (like the 8 Hz thrust) centred between two of 64 samples.
    def cycle(n: int) -> np.ndarray:
        theta = np.arange(n) * (2 * math.pi / n) - math.pi / 64
        return np.exp(8.0 * np.cos(theta))

    true_peak = math.exp(8.0)
    sampled = float(np.max(cycle(64)))
    assert sampled < 0.995 * true_peak  # the plain sample maximum reads low here (-1.0 %) ...
    for n in (64, 128, 256):
        # ... the interpolated one within 0.1 % at any of these grids.
        assert cycle_peak(cycle(n)) == pytest.approx(true_peak, rel=1e-3), n
    assert cycle_peak(-cycle(64)) == pytest.approx(true_peak, rel=1e-3)  # magnitude


def test_harmonics_round_trip_and_power_model() -> None:
    phase, thrust, _ = _cycle(128)
    c = cycle_harmonics(thrust, 20)
    assert np.allclose(synthesise(c, phase), thrust, atol=1e-12)
    bench = BenchParams(mechanism_efficiency=0.8, friction_power_w=4.8, friction_onset_hz=0.5)
    p = electrical_power(bench, np.array([8.0]), np.array([5.0]))
    assert p[0] == pytest.approx(8.0 / 0.8 + 4.8 * (1 - math.exp(-10.0)))


@pytest.mark.parametrize(
    ('kwargs', 'match'),
    [
        ({'delay_s': 0.2}, r'bench\.delay_s=0\.2 is outside \[-0\.05, 0\.05\] s'),
        ({'damping_ratio': 0.0}, r'bench\.damping_ratio'),
        ({'gain_x': float('nan')}, r'bench\.gain_x'),
        ({'backlash_fraction': 'x'}, r'bench\.backlash_fraction=.x. must be a number'),
    ],
)
def test_invalid_bench_values_name_the_parameter_and_range(kwargs: dict, match: str) -> None:
    with pytest.raises(ParameterError, match=match):
        BenchParams(**kwargs)
    with pytest.raises(ParameterError, match='unknown bench parameter'):
        BenchParams.from_flat({'bench.nope': 1.0})
