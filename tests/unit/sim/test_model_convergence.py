"""Convergence in space and time, agreement with an independent integrator, and stability.

Observed orders use three resolutions h, h/2, h/4 (no reference solution needed):
p = log2(|m(h) - m(h/2)| / |m(h/2) - m(h/4)|).
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from flapwing_sim.core import ModelParams, run, solve_mol, steps_per_cycle

# A well-damped case (settles in ~6 cycles) so that 15 cycles are periodic to ~1e-9.
BASE = ModelParams().with_values({'vehicle.torsional_stiffness': 0.05})
CYCLES = 15


def _metrics(p: ModelParams) -> np.ndarray:
    m = run(p, cycles=CYCLES, with_aoa=False).final
    # Tip-twist fundamental rather than (max - min)/2: spectral, so its discretisation error is
    # the solver's, not the peak finder's.
    return np.array([m.mean_thrust, m.mean_power, m.tip_twist_harmonics[1]])


def _observed_order(values: list[np.ndarray], ratio: float = 2.0) -> np.ndarray:
    d1 = np.abs(values[0] - values[1])
    d2 = np.abs(values[1] - values[2])
    return np.log(d1 / d2) / math.log(ratio)


def test_time_convergence_order():
    vals = [_metrics(BASE.with_values({'numerics.steps_per_cycle': s})) for s in (64, 128, 256)]
    order = _observed_order(vals)
    print('observed time order (thrust, power, tip fundamental):', order)
    # Scheme: third order for resolved modes (ETD with a quadratic force fit); observed
    # 2.9-3.2. Stiff modes (backward Euler) are quasi-static and do not spoil it.
    assert np.all(order > 2.5)
    # The default (32 steps per cycle) is within 0.5 % of the finest here.
    default = _metrics(BASE)
    np.testing.assert_allclose(default, vals[-1], rtol=5e-3)


def test_space_convergence_order_uniform_grid():
    vals = [
        _metrics(
            BASE.with_values(
                {
                    'numerics.span_scheme': 'uniform',
                    'numerics.span_nodes': n,
                    'numerics.steps_per_cycle': 128,
                }
            )
        )
        for n in (9, 17, 33)  # 8, 16, 32 intervals
    ]
    order = _observed_order(vals)
    print('observed space order, uniform grid:', order)
    # Second-order finite differences with a ghost-node tip and trapezoid load quadrature.
    assert np.all(order > 1.8)


def test_space_convergence_gll_is_spectral():
    p = BASE.with_values({'numerics.steps_per_cycle': 128})
    ref = _metrics(p.with_values({'numerics.span_nodes': 15}))
    err = {n: np.abs(_metrics(p.with_values({'numerics.span_nodes': n})) / ref - 1)
           for n in (5, 7, 9)}  # fmt: skip
    print('GLL relative errors vs 15 nodes:', err)
    # Exponential convergence: each +2 nodes gains more than an order of magnitude, far beyond
    # what a second-order scheme would (a factor 1.8-1.6 per +2 nodes here).
    assert np.all(err[7] < err[5] / 10)
    assert np.all(err[9] < err[7] / 10)
    assert np.all(err[9] < 1e-5)  # the default grid's spatial error


def test_default_numerics_meet_half_percent_on_the_reference_vehicle():
    # The issue's accuracy target for the default case (printed parameters, 5 Hz, U = 4):
    # mean thrust within 0.5 % of a resolution with twice the nodes and four times the steps.
    # The printed set has a long chaotic transient before it settles on its (symmetric)
    # periodic orbit: ~50 cycles at the default resolution, ~120 at the fine one.
    p = ModelParams()
    fine = p.with_values({'numerics.span_nodes': 17, 'numerics.steps_per_cycle': 128,
                          'numerics.max_cycles': 400})  # fmt: skip
    coarse = run(p)
    ref = run(fine)
    assert coarse.settled
    assert ref.settled
    assert coarse.final.mean_thrust == pytest.approx(ref.final.mean_thrust, rel=5e-3)


def test_matches_method_of_lines_reference():
    # Same semi-discrete system (uniform grid) integrated by an unrelated method: scipy's RK45
    # at tight tolerance in nodal coordinates vs the modal ETD/backward-Euler stepper.
    p = BASE.with_values({'numerics.span_scheme': 'uniform', 'numerics.span_nodes': 9,
                          'numerics.steps_per_cycle': 256})  # fmt: skip
    fast = run(p, cycles=8, with_aoa=False).final
    mol = solve_mol(p, cycles=8, rtol=1e-7, atol=1e-10, samples_per_cycle=256).final
    # Both time errors are ~1e-6 relative here (fast: 256 steps per cycle, third order).
    for key in ('mean_thrust', 'mean_power', 'tip_twist_amplitude', 'lift_amplitude'):
        assert getattr(fast, key) == pytest.approx(getattr(mol, key), rel=2e-5), key


EXTREMES = {
    'fast_flight_low_frequency': {'flight.forward_speed': 20.0, 'kinematics.frequency': 1.0,
                                  'vehicle.torsional_stiffness': 0.1},
    'hover_20hz': {'flight.forward_speed': 0.0, 'kinematics.frequency': 20.0,
                   'vehicle.torsional_stiffness': 1.0},
    'light_wing': {'vehicle.areal_density': 0.02, 'vehicle.torsional_stiffness': 0.01},
    'far_aft_cg': {'vehicle.cg_fraction': 0.9, 'vehicle.torsional_stiffness': 0.05},
    'dense_air': {'flight.air_density': 5.0, 'vehicle.torsional_stiffness': 0.05},
    'large_stroke': {'kinematics.stroke_up_deg': 80.0, 'kinematics.stroke_down_deg': -80.0,
                     'vehicle.torsional_stiffness': 0.05},
    'very_stiff': {'vehicle.torsional_stiffness': 1e6},
    'very_soft': {'vehicle.torsional_stiffness': 2e-4, 'kinematics.frequency': 2.0},
}  # fmt: skip


@pytest.mark.parametrize('name', list(EXTREMES))
def test_stability_extremes(name):
    # The automatic step rule (solver.steps_per_cycle / EXPLICIT_RATE_LIMIT) must keep the
    # explicit strip terms stable far from the reference vehicle.
    p = ModelParams().with_values({**EXTREMES[name], 'numerics.max_cycles': 40})
    r = run(p, with_aoa=False)
    assert np.all(np.isfinite(r.twist))
    assert np.all(np.isfinite(r.thrust))
    assert np.abs(r.twist).max() < 2 * math.pi  # bounded, no numerical blow-up
    assert r.settled, f'{name}: not settled in {r.cycles_run} cycles'
    assert r.steps_per_cycle == steps_per_cycle(p) >= p.numerics.steps_per_cycle
