"""The automatic step is right for valid wings: the step guard and a grid against 4x steps."""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest

from flapwing_sim.core import ModelParams, SolverError, run, run_batch, stepguard, steps_per_cycle

# docs/validation.md, known issue 1: 32 (104) automatic steps gave 406 deg / -1.45 N, 171 deg /
# -1.19 N and 52.5 deg / -1.44 N where the converged answers are 12.4 deg / +0.31 N,
# 7.73 deg / +0.348 N and 3.03 deg / +0.0210 N.
KNOWN = {
    'cg_0.02': ({'vehicle.cg_fraction': 0.02, 'vehicle.torsional_stiffness': 0.16}, 0.3488),
    'cg_0.15_1Hz': ({'vehicle.cg_fraction': 0.15, 'vehicle.torsional_stiffness': 0.0635,
                     'flight.forward_speed': 8.0, 'kinematics.frequency': 1.0}, 0.02102),
}  # fmt: skip

# Grid over the valid space: c.g. from the leading edge to the trailing edge, soft to stiff,
# low to high frequency, hover to fast flight (the reference vehicle otherwise).
KEYS = ('vehicle.cg_fraction', 'vehicle.torsional_stiffness', 'kinematics.frequency',
        'flight.forward_speed')  # fmt: skip
VALUES = ([0.0, 0.02, 0.15, 0.5, 1.0], [0.0635, 0.16, 2.5], [1.0, 5.0, 8.0], [0.0, 4.0, 8.0])
# Largest relative deviation from the 4x-finer step accepted for a settled case (issue 13's
# target): mean thrust and mean power relative to max(|mean|, amplitude), tip-twist amplitude
# relative to itself. A spurious cycle is off by 30x-3000x this; without the step check the
# discretisation error at the automatic step reached 3.9 % on this grid (21 of 97 cases > 1 %).
GRID_TOLERANCE = 0.01
# The reference settles much tighter than the default 1e-3: with the default it stopped on some
# stiff wings while a mode at ~70 flap harmonics was still ringing (the settle fingerprint sees
# harmonics 0-6 only) and was itself 3.9 % off.
REFERENCE_NUMERICS = {'numerics.settle_tolerance': 1e-5, 'numerics.max_cycles': 200}


def _deviation(a, b) -> float:
    ma, mb = a.metrics, b.metrics
    return max(
        abs(ma.mean_thrust - mb.mean_thrust) / max(abs(mb.mean_thrust), mb.thrust_amplitude),
        abs(ma.mean_power - mb.mean_power) / max(abs(mb.mean_power), mb.power_amplitude),
        abs(ma.tip_twist_amplitude - mb.tip_twist_amplitude) / max(mb.tip_twist_amplitude, 1e-9),
    )


def test_high_band_fraction_separates_step_noise_from_smooth_cycles():
    s = 32
    theta = 2 * math.pi * np.arange(s) / s
    smooth = 0.2 * np.sin(theta + 0.3) + 0.05 * np.sin(3 * theta)
    sawtooth = smooth + 0.5 * (-1.0) ** np.arange(s)
    frac = stepguard.high_band_fraction(np.stack([smooth, sawtooth, np.zeros(s)], axis=1))
    assert frac[0] < 1e-20
    assert frac[1] > stepguard.EARLY_FRACTION
    assert frac[2] == 0.0  # no twist at all is not spurious
    assert stepguard.high_band_fraction(np.full((s, 1), np.nan))[0] == 1.0


@pytest.mark.parametrize('name', list(KNOWN))
def test_forward_cg_known_issue_is_refined(name):
    values, converged_thrust = KNOWN[name]
    p = ModelParams().with_values(values)
    r = run(p, with_aoa=False)
    assert r.settled
    assert r.steps_per_cycle > steps_per_cycle(p)  # the guard refined the automatic step
    assert r.final.mean_thrust == pytest.approx(converged_thrust, rel=0.01)
    (b,) = run_batch([p])
    assert b.steps_per_cycle == r.steps_per_cycle
    assert b.metrics.mean_thrust == r.final.mean_thrust


def test_unrefinable_case_fails_naming_the_parameters(monkeypatch):
    # With refinement disabled, the spurious case of known issue 1 must fail loudly.
    monkeypatch.setattr('flapwing_sim.core.simulation.MAX_REFINE', 0)
    p = ModelParams().with_values(KNOWN['cg_0.02'][0])
    with pytest.raises(SolverError, match=r'vehicle\.cg_fraction=0\.02.*steps_per_cycle'):
        run(p, with_aoa=False)
    (b,) = run_batch([p])
    assert not b.settled
    assert b.error is not None
    assert 'spurious' in b.error


def test_grid_automatic_step_against_four_times_finer():
    base = ModelParams().with_values({'numerics.max_cycles': 100})
    combos = list(itertools.product(*VALUES))
    cases = [base.with_values(dict(zip(KEYS, c, strict=True))) for c in combos]
    coarse = run_batch(cases)
    fine = run_batch([
        c.params.with_values({'numerics.steps_per_cycle': 4 * c.steps_per_cycle,
                              **REFERENCE_NUMERICS})
        for c in coarse
    ])  # fmt: skip
    compared = 0
    worst = (0.0, None)
    for combo, a, b in zip(combos, coarse, fine, strict=True):
        # A case may fail loudly (no settled state exists at x_cg = 0 on a stiff wing, whose
        # torsion modes lose their aerodynamic damping), never silently.
        assert a.error is None or not a.settled, (combo, a.error)
        if a.error is not None:
            assert 'steps_per_cycle' in a.error, a.error  # names the parameter to raise
            assert combo[0] == 0.0, (combo, a.error)
        if not (a.settled and b.settled):
            continue
        compared += 1
        dev = _deviation(a, b)
        worst = max(worst, (dev, combo), key=lambda t: t[0])
    assert compared >= 0.6 * len(cases)  # the check must cover most of the grid
    assert worst[0] <= GRID_TOLERANCE, f'worst deviation {worst[0]:.3g} at {worst[1]}'
    # every forward-c.g. case (<= 0.15) of the grid is covered, none silently wrong
    assert any(combo[0] == 0.0 for combo, a in zip(combos, coarse, strict=True) if a.settled)


# A stiff hovering wing whose error at the automatic 32 steps is 1.4 % of its tip-twist
# amplitude (0.64 % at 64, 0.06 % at 128): the doubled step alone sees 0.80 %, so the 4x
# continuation decides, and the case runs at 64 steps.
STIFF_HOVER = {'vehicle.cg_fraction': 0.5, 'vehicle.torsional_stiffness': 2.5,
               'kinematics.frequency': 5.0, 'flight.forward_speed': 0.0}  # fmt: skip


def test_step_check_refines_a_settled_cycle_off_by_more_than_the_tolerance():
    p = ModelParams().with_values(STIFF_HOVER)
    assert steps_per_cycle(p) == 32
    r = run(p, with_aoa=False)
    assert r.settled
    assert r.steps_per_cycle == 64
    (b,) = run_batch([p])
    assert (b.steps_per_cycle, b.cycles_run) == (r.steps_per_cycle, r.cycles_run)
    assert b.metrics.tip_twist_amplitude == r.final.tip_twist_amplitude
    # a fixed number of cycles is a request for those steps: no check, no refinement
    assert run(p, cycles=6, with_aoa=False).steps_per_cycle == 32


def test_default_case_passes_the_step_check_at_32_steps():
    r = run(ModelParams(), with_aoa=False)
    assert r.settled
    assert r.steps_per_cycle == 32


def test_step_check_failure_at_the_last_level_is_an_error(monkeypatch):
    monkeypatch.setattr('flapwing_sim.core.simulation.MAX_REFINE', 0)
    p = ModelParams().with_values(STIFF_HOVER)
    with pytest.raises(SolverError, match=r'not converged.*vehicle\.torsional_stiffness=2\.5'):
        run(p, with_aoa=False)
    (b,) = run_batch([p])
    assert not b.settled
    assert not b.metrics.settled
    assert b.error is not None
    assert 'step not converged' in b.error


def test_check_quantities_match_the_cycle_metrics():
    (a,) = run_batch([ModelParams()], cycles=4)
    w, m = a.waveform, a.metrics
    q = stepguard.check_quantities(w.thrust[:, None], w.power[:, None], w.tip_twist[:, None])
    expected = [m.mean_thrust, m.thrust_amplitude, m.mean_power, m.power_amplitude,
                m.tip_twist_amplitude]  # fmt: skip
    assert q[0] == pytest.approx(expected, rel=1e-12, abs=1e-15)


def test_step_deviation_is_the_largest_relative_change_and_inf_for_nan():
    b = np.array([[-1.9, 0.5, 2.0, 3.0, 0.2]])
    assert stepguard.step_deviation(b, b)[0] == 0.0
    thrust = b + np.array([[0.019, 0, 0, 0, 0]])
    assert stepguard.step_deviation(thrust, b)[0] == pytest.approx(0.01, rel=1e-12)  # of |mean|
    power = b + np.array([[0, 0, 0.06, 0, 0]])
    assert stepguard.step_deviation(power, b)[0] == pytest.approx(0.02, rel=1e-12)  # of amplitude
    tip = b * np.array([[1, 1, 1, 1, 1.5]])
    assert stepguard.step_deviation(tip, b)[0] == pytest.approx(0.5, rel=1e-12)
    both = b + np.array([[0.019, 0, 0.06, 0, 0]])
    assert stepguard.step_deviation(both, b)[0] == pytest.approx(0.02, rel=1e-12)  # the largest
    nan = b + np.array([[0, 0, math.nan, 0, 0]])
    assert stepguard.step_deviation(nan, b)[0] == math.inf


def test_cycle_without_a_settled_counterpart_at_a_finer_step_is_not_settled():
    # x_cg = 0 on a stiff wing: 32 steps settle in 5 cycles only through the numerical damping
    # of backward-Euler modes (the cycle is 47 % off); with twice the steps the undamped torsion
    # modes ring on and the step guard flags the continuation. Reported: not settled.
    p = ModelParams().with_values({
        'vehicle.cg_fraction': 0.0, 'vehicle.torsional_stiffness': 2.5,
        'kinematics.frequency': 5.0, 'flight.forward_speed': 4.0, 'numerics.max_cycles': 100,
    })  # fmt: skip
    r = run(p, with_aoa=False)
    assert (r.settled, r.final.settled, r.steps_per_cycle) == (False, False, 32)
    (b,) = run_batch([p])
    assert (b.settled, b.metrics.settled, b.error) == (False, False, None)
    assert b.cycles_run == r.cycles_run


def test_an_unsettled_run_is_not_refined_for_broadband_content_below_the_early_bound():
    # A soft wing at 8.1 Hz (41 x 41 sweep cell 1073) never settles: its tip twist is chaotic,
    # with 18 % of its energy above S/4 in the last cycle: far below a spurious oscillation's
    # 99 % (EARLY_FRACTION 0.5 catches those in every cycle), above the 1 % a returned settled
    # cycle must meet. Refining it (up to 8x) ended in a "spurious oscillation persists"
    # error; it is returned not settled at the automatic step, without an error.
    p = ModelParams().with_values({
        'vehicle.torsional_stiffness': 0.004843181005337832,
        'kinematics.frequency': 8.116902097686664,
    })  # fmt: skip
    r = run(p, with_aoa=False)
    assert (r.settled, r.final.settled) == (False, False)
    assert r.cycles_run == p.numerics.max_cycles
    assert r.steps_per_cycle == steps_per_cycle(p)
    band = stepguard.high_band_fraction(r.twist[r.cycle_rows(-1), -1][:, None])[0]
    assert stepguard.FINAL_FRACTION < band < stepguard.EARLY_FRACTION
    (b,) = run_batch([p])
    assert (b.settled, b.error, b.steps_per_cycle) == (False, None, r.steps_per_cycle)
    assert b.cycles_run == r.cycles_run


# A valid case from a random probe of the parameter ranges (issue 13): a small, stiff,
# fast-flapping wing in dense air whose state becomes non-finite in cycle 0 at the automatic
# 40 steps and at 80, and settles at 160 (the 4x-finer step agrees to 6e-6).
DIVERGING = {
    'vehicle.half_span': 0.1538, 'vehicle.root_chord': 4.047, 'vehicle.tip_chord': 0.06525,
    'vehicle.areal_density': 4.957, 'vehicle.torsional_stiffness': 161105.0,
    'kinematics.frequency': 67.2, 'flight.forward_speed': 34.12, 'flight.air_density': 27.51,
    'vehicle.cg_fraction': 0.8201, 'vehicle.ac_fraction': 0.2538, 'aero.cl_max': 4.82,
    'aero.cd_max': 3.427, 'kinematics.stroke_up_deg': 12.88, 'kinematics.stroke_down_deg': -42.89,
    'kinematics.initial_tip_twist_deg': -32.78, 'flight.descent_speed': 23.73,
}  # fmt: skip


def test_a_state_that_diverges_at_the_automatic_step_is_refined():
    p = ModelParams().with_values(DIVERGING)
    auto = steps_per_cycle(p)  # where the state diverges: see the next test
    (b,) = run_batch([p])
    assert b.error is None
    assert b.settled
    assert b.steps_per_cycle >= 2 * auto
    r = run(p, with_aoa=False)
    assert r.steps_per_cycle == b.steps_per_cycle
    assert r.final.mean_thrust == b.metrics.mean_thrust


def test_divergence_at_the_last_level_is_an_error_naming_the_parameters(monkeypatch):
    monkeypatch.setattr('flapwing_sim.core.simulation.MAX_REFINE', 0)
    p = ModelParams().with_values(DIVERGING)
    with pytest.raises(SolverError, match=r'diverged.*steps_per_cycle.*torsional_stiffness='):
        run(p, with_aoa=False)
    (b,) = run_batch([p])
    assert not b.settled
    assert b.error is not None
    assert 'diverged' in b.error
    assert 'kinematics.frequency=67.2' in b.error
