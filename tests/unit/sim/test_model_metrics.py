"""Cycle metrics, harmonics, twist phase convention, dimensionless groups and settling."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from flapwing_sim.core import GROUP_DEFINITIONS, CycleAnalyzer, ModelParams, run
from flapwing_sim.core.groups import GroupConstants, dimensionless_groups
from flapwing_sim.core.metrics import SettleTracker, cycle_arrays, settle_quantities

S = 32


def _arrays(phase, x, tip=None, flap=None):
    flap = np.sin(phase) if flap is None else flap
    tip = x if tip is None else tip
    return cycle_arrays(phase, flap, x, x, x, x, x, tip, x)


@pytest.mark.parametrize('uniform', [True, False])
def test_harmonic_magnitudes(uniform):
    rng = np.random.default_rng(3)
    # Irregular sampling (live analyzer) uses the periodic trapezoid in phase.
    irregular = np.sort(rng.uniform(0, 2 * np.pi, 400))
    theta = 2 * np.pi * np.arange(S) / S if uniform else irregular
    x = 1.0 + 2.0 * np.sin(theta) + 0.5 * np.cos(3 * theta + 0.3) - 0.25 * np.sin(6 * theta)
    out = _arrays(theta[None], x[None])
    # Uniform: exact (DFT of a band-limited signal); irregular 400 points: trapezoid ~1e-3.
    tol = 1e-12 if uniform else 2e-3
    np.testing.assert_allclose(out['thrust_harmonics'][0], [1.0, 2.0, 0, 0.5, 0, 0, 0.25],
                               atol=tol)  # fmt: skip
    assert out['mean_thrust'][0] == pytest.approx(1.0, abs=tol)


def test_extremes_use_the_trigonometric_interpolant():
    theta = 2 * np.pi * (np.arange(S) + 0.5) / S  # peaks fall between samples
    x = np.sin(theta)
    out = cycle_arrays(theta[None], x[None], x[None], x[None], x[None], x[None], x[None],
                       x[None], x[None], uniform=True)  # fmt: skip
    assert x.max() < 1 - 1e-3  # raw samples miss the peak by (pi/32)^2/2 ~ 0.5 %
    assert out['thrust_max'][0] == pytest.approx(1.0, abs=1e-12)
    assert out['thrust_min'][0] == pytest.approx(-1.0, abs=1e-12)


@pytest.mark.parametrize(
    ('tip', 'expected_deg'),
    [
        (lambda t: np.cos(t), 90.0),  # phi ~ +gamma_dot: feathering, twist leads
        (lambda t: -np.sin(t), 180.0),  # phi ~ gamma_ddot: inertia below resonance
        (lambda t: np.sin(t), 0.0),
        (lambda t: np.sin(t - 0.5), -math.degrees(0.5)),  # lags
    ],
)
def test_twist_phase_convention(tip, expected_deg):
    theta = 2 * np.pi * np.arange(S) / S + 2 * np.pi * 7  # any cycle
    out = _arrays(
        theta[None], np.zeros((1, S)), tip=tip(theta)[None], flap=0.5 * np.sin(theta)[None]
    )
    assert math.degrees(out['twist_phase'][0]) == pytest.approx(expected_deg, abs=1e-9)


def test_twist_phase_undefined_without_flapping():
    theta = 2 * np.pi * np.arange(S) / S
    out = _arrays(theta[None], np.zeros((1, S)), tip=np.cos(theta)[None], flap=np.zeros((1, S)))
    assert math.isnan(out['twist_phase'][0])


def test_groups_by_hand_for_the_reference_vehicle():
    p = ModelParams()
    g = dimensionless_groups(0.5, 10.0, 5.0, GroupConstants.from_params(p))
    s, m, b, gam, u = 0.14, 0.028, 1.0, math.pi / 3, 4.0  # Table 1; Gamma = 60 deg in rad
    assert float(g.thrust_coefficient) == pytest.approx(0.5 / (1.2 * u**2 * s))
    assert float(g.propulsive_efficiency) == pytest.approx(0.5 * u / 10.0)
    assert float(g.reduced_frequency) == pytest.approx(5.0 * b * gam / u)
    assert float(g.stiffness_parameter) == pytest.approx(0.0025 / (m * 25.0 * s**1.5))
    # Vectorised and scalar paths agree; zero denominators give NaN, never inf.
    many = GroupConstants.from_params([p, p.with_values({'flight.forward_speed': 0.0})])
    gv = dimensionless_groups(np.array([0.5, 0.5]), np.array([10.0, -1.0]), 5.0, many)
    assert gv.thrust_coefficient[0] == pytest.approx(float(g.thrust_coefficient))
    assert np.isnan(gv.thrust_coefficient[1])
    assert np.isnan(gv.propulsive_efficiency[1])
    assert set(GROUP_DEFINITIONS) == set(type(g)._fields)


def test_settle_tracker():
    theta = 2 * np.pi * np.arange(S) / S
    wave = np.sin(2 * theta)[None]
    tracker = SettleTracker(1, tolerance=1e-3, settle_cycles=3, min_cycles=3)
    flags = [bool(tracker.update(settle_quantities(None, wave, wave, wave))[0]) for _ in range(5)]
    # cycle 0 has no predecessor; comparisons pass at cycles 1, 2, 3 -> settled from cycle 3.
    assert flags == [False, False, False, True, True]
    # A phase shift of the waveform (same mean and range!) is a change.
    shifted = np.sin(2 * theta + 0.1)[None]
    assert not tracker.update(settle_quantities(None, shifted, wave, wave))[0]
    tracker.restart()
    assert tracker.streak[0] == 0


def test_cycle_metrics_json_and_issue_keys():
    p = ModelParams().with_values({'vehicle.torsional_stiffness': 0.05})
    r = run(p)
    data = r.final.to_dict()
    text = json.dumps(data, allow_nan=False)  # NaN would be invalid JSON
    assert 'group_definitions' in json.loads(text)
    issue_keys = (
        'mean_thrust', 'mean_lift', 'mean_power', 'thrust_amplitude', 'lift_amplitude',
        'tip_twist_max_deg', 'tip_twist_min_deg', 'mid_twist_max_deg', 'twist_phase_deg',
        'thrust_harmonics', 'lift_harmonics', 'propulsive_efficiency', 'thrust_coefficient',
        'reduced_frequency', 'stiffness_parameter', 'settled',
    )  # fmt: skip
    for key in issue_keys:
        assert key in data, key
    assert len(data['thrust_harmonics']) == 7
    # Mid-span twist smaller than tip twist (model.md, reported by the paper).
    assert 0 < r.final.mid_twist_max < r.final.tip_twist_max


def test_analyzer_on_irregular_samples():
    p = ModelParams()
    an = CycleAnalyzer(p, min_samples=8)
    rng = np.random.default_rng(1)
    theta = np.sort(rng.uniform(0.0, 2 * np.pi * 4.5, 500))
    out = []
    for th in theta:
        thrust = 0.3 + np.cos(2 * th)
        m = an.add(th / 31.4, th, np.sin(th), thrust, 0.0, np.sin(th), 1.0, 0.0, np.cos(th), 0.0)
        if m is not None:
            out.append(m)
    assert [m.cycle_index for m in out] == [0, 1, 2, 3]
    for m in out:
        assert m.mean_thrust == pytest.approx(0.3, abs=5e-3)  # ~110 random samples per cycle
        assert m.twist_phase_deg == pytest.approx(90.0, abs=1.0)
    # Random sampling changes the quadrature from cycle to cycle by ~1e-3 of the signal, which is
    # the settle tolerance: settling is for regularly sampled streams (see test_model_live).


def test_analyzer_add_many_equals_add_row_by_row():
    # Chunks of any size, including a backward phase jump (restart) and a skipped cycle (no
    # metrics for it), give exactly the cycles of feeding the rows one at a time.
    p = ModelParams()
    theta = np.concatenate([
        np.linspace(0.0, 2 * np.pi * 3.2, 200, endpoint=False),
        np.linspace(2 * np.pi * 1.1, 2 * np.pi * 2.9, 60),  # jumps back
        np.linspace(2 * np.pi * 4.0, 2 * np.pi * 6.5, 150),  # skips cycle 3
    ])  # fmt: skip
    zero = 0 * theta
    cols = [theta / 31.4, theta, np.sin(theta), 0.3 + np.cos(2 * theta), zero, np.sin(theta),
            1.0 + zero, zero, np.cos(theta), 0.5 * np.cos(theta)]  # fmt: skip
    one = CycleAnalyzer(p, min_samples=8)
    expected = []
    for i, row in enumerate(zip(*cols, strict=True)):
        m = one.add(*row)
        if m is not None:
            expected.append((i, m))
    assert len(expected) >= 4
    for chunk in (1, 7, 64, len(theta)):
        many = CycleAnalyzer(p, min_samples=8)
        got = []
        for a in range(0, len(theta), chunk):
            closed = many.add_many(*(c[a : a + chunk] for c in cols))
            got += [(a + row, m) for row, m in closed]
        assert [i for i, _ in got] == [i for i, _ in expected]
        for (_, a_m), (_, b_m) in zip(got, expected, strict=True):
            assert a_m.to_dict() == b_m.to_dict()
