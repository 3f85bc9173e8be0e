"""The hard facts of docs/model.md that a settled, converged solution must show.

Symmetry tests run 30 cycles: the symmetry-breaking start-up transient decays by about
e^-1.8 per cycle on these wings, reaching round-off (~1e-16 of the signal) within ~20 cycles.
"""

from __future__ import annotations

import math
import warnings

import numpy as np
import pytest

from flapwing_sim.core import ModelParams, run

SYMMETRIC_CASES: dict[str, dict[str, object]] = {
    'cruise': {'vehicle.torsional_stiffness': 0.05},
    'hover': {'vehicle.torsional_stiffness': 0.05, 'flight.forward_speed': 0.0},
    'fast_stiff': {'vehicle.torsional_stiffness': 0.2, 'kinematics.frequency': 8.0},
    'soft_uniform_grid': {
        'vehicle.torsional_stiffness': 0.02,
        'numerics.span_scheme': 'uniform',
        'numerics.span_nodes': 11,
    },
}
# "To solver precision": relative to the signal's own amplitude. Observed ~1e-15; 1e-10
# leaves room for platform differences while any physical asymmetry would be >= 1e-3.
PRECISION = 1e-10


@pytest.fixture(scope='module', params=list(SYMMETRIC_CASES))
def symmetric_run(request):
    p = ModelParams().with_values(SYMMETRIC_CASES[request.param])
    assert p.kinematics.mean_angle == 0.0
    assert p.flight.descent_speed == 0.0
    return run(p, cycles=30)


def test_symmetric_stroke_zero_mean_lift(symmetric_run):
    m = symmetric_run.final
    assert abs(m.mean_lift) <= PRECISION * m.lift_amplitude


def test_symmetric_stroke_harmonic_parity(symmetric_run):
    m = symmetric_run.final
    lift = np.asarray(m.lift_harmonics)
    thrust = np.asarray(m.thrust_harmonics)
    power = np.asarray(m.power_harmonics)
    tip = np.asarray(m.tip_twist_harmonics)
    # Lift and twist: odd harmonics only; thrust and power (and |twist|): even only.
    assert np.all(lift[0::2] <= PRECISION * m.lift_amplitude)
    assert np.all(tip[0::2] <= PRECISION * m.tip_twist_amplitude)
    assert np.all(thrust[1::2] <= PRECISION * m.thrust_amplitude)
    assert np.all(power[1::2] <= PRECISION * m.power_amplitude)
    # ... and the allowed ones are really there (the test can fail).
    assert lift[1] > 0.1 * m.lift_amplitude
    assert thrust[2] > 0.1 * m.thrust_amplitude


def test_symmetric_stroke_half_period_antisymmetry(symmetric_run):
    r = symmetric_run
    rows = r.cycle_rows(-1)
    twist = r.twist[rows]
    half = twist.shape[0] // 2
    # phi(t + T/2) = -phi(t) node by node; thrust(t + T/2) = thrust(t).
    np.testing.assert_allclose(twist[half:], -twist[:half], rtol=0,
                               atol=PRECISION * np.abs(twist).max())  # fmt: skip
    thrust = r.thrust[rows]
    np.testing.assert_allclose(thrust[half:], thrust[:half], rtol=0,
                               atol=PRECISION * np.ptp(thrust))  # fmt: skip


def test_asymmetric_stroke_breaks_the_symmetry():
    # Counter-check of the parity tests: a stroke offset gives mean lift and even lift harmonics.
    p = ModelParams().with_values(
        {'vehicle.torsional_stiffness': 0.05, 'kinematics.stroke_up_deg': 40.0,
         'kinematics.stroke_down_deg': -20.0}
    )  # fmt: skip
    m = run(p, cycles=20).final
    assert abs(m.mean_lift) > 1e-3 * m.lift_amplitude
    assert m.lift_harmonics[2] > 1e-3 * m.lift_amplitude


@pytest.mark.parametrize(('steps', 'bound'), [(32, 1e-3), (64, 5e-5)])
def test_inertial_thrust_has_zero_mean(steps, bound):
    # -m' x_cg d/dt(phi_t sin phi) is an exact time derivative. Observed mean/amplitude:
    # 2e-4 at 32 steps per cycle, 7e-6 at 64 (time-discretisation residue, converging fast).
    p = ModelParams().with_values(
        {'vehicle.torsional_stiffness': 0.05, 'numerics.steps_per_cycle': steps}
    )
    r = run(p, cycles=20)
    rows = r.cycle_rows(-1)
    amplitude = np.ptp(r.thrust_inertial[rows]) / 2
    assert amplitude > 0.1  # a real inertial thrust, ~0.4 N here
    assert abs(r.final.mean_thrust_inertial) <= bound * amplitude
    aero_mean = np.mean(r.thrust[rows] - r.thrust_inertial[rows])
    assert r.final.mean_thrust == pytest.approx(aero_mean, abs=bound * amplitude)


@pytest.mark.parametrize('speed', [0.0, 4.0])
def test_no_flapping_no_loads(speed):
    # f = 0: no flapping; in still air nothing moves, and in a steady stream the untwisted
    # flat plate sits at zero incidence, where Eq. 4 gives C_L = C_D = 0.
    p = ModelParams().with_values({'kinematics.frequency': 0.0, 'flight.forward_speed': speed})
    with warnings.catch_warnings():
        warnings.simplefilter('error')
        r = run(p, cycles=5)  # settling needs settle_cycles = 3 comparisons after cycle 0
    for series in (r.thrust, r.lift, r.power, r.hinge_moment, r.twist, r.twist_rate):
        assert np.all(series == 0.0)
    assert r.settled
    assert math.isnan(r.final.stiffness_parameter)  # k_W has f^2 in the denominator
    assert 'stiffness_parameter' in r.final.undefined_groups


def test_hover_is_finite_settled_and_groups_undefined():
    p = ModelParams().with_values(
        {'flight.forward_speed': 0.0, 'vehicle.torsional_stiffness': 0.05}
    )
    with warnings.catch_warnings():
        warnings.simplefilter('error')  # no division by zero anywhere
        r = run(p)
    m = r.final
    assert r.settled
    assert r.cycles_run < p.numerics.max_cycles
    assert np.all(np.isfinite(r.twist))
    assert np.all(np.isfinite(r.thrust))
    assert m.mean_thrust > 0.0
    assert m.mean_power > 0.0
    for name in ('thrust_coefficient', 'propulsive_efficiency', 'reduced_frequency'):
        assert math.isnan(getattr(m, name)), name
        assert name in m.undefined_groups
    assert math.isfinite(m.stiffness_parameter)
    data = m.to_dict()
    assert data['thrust_coefficient'] is None
    assert data['reduced_frequency'] is None
    assert not any(isinstance(v, float) and math.isinf(v) for v in data.values())
