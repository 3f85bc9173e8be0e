"""The live stepping object used by the simulator node and the virtual rig."""

from __future__ import annotations

import math

import numpy as np
import pytest

from flapwing_sim.core import (
    ModelParams,
    ParameterError,
    SolverError,
    WingSimulation,
    run,
    run_batch,
    stepguard,
    steps_per_cycle,
)

P = ModelParams().with_values({'vehicle.torsional_stiffness': 0.05})
F = P.kinematics.frequency
AMP = P.kinematics.amplitude
DT = 1.0 / (64 * F)  # the simulator's default 64 samples per cycle


def test_advance_follows_the_integrated_phase():
    sim = WingSimulation(P)
    s0 = sim.sample()
    assert s0.time == 0.0
    assert s0.phase == 0.0
    assert s0.flap_angle == 0.0
    for _ in range(100):
        s = sim.advance(DT)
    assert s.time == pytest.approx(100 * DT)
    assert s.phase == pytest.approx((2 * math.pi * F * s.time) % (2 * math.pi))
    assert s.flap_angle == pytest.approx(AMP * math.sin(s.phase), abs=1e-12)
    assert s.span_stations.shape == s.twist.shape == s.angle_of_attack.shape == (9,)
    assert s.twist[0] == 0.0  # clamped root
    with pytest.raises(ValueError, match='duration'):
        sim.advance(-1.0)


def test_frequency_change_is_phase_continuous():
    sim = WingSimulation(P)
    for _ in range(21):
        sim.advance(DT)
    before = sim.sample()
    sim.set_operating_point(frequency=8.0)
    after = sim.sample()
    assert after.flap_angle == before.flap_angle  # no jump: the phase is the state
    assert after.phase == before.phase
    assert after.flap_rate == pytest.approx(before.flap_rate * 8.0 / F)
    nxt = sim.advance(DT)
    # Taylor bound at the new frequency: |rate| dt + A omega^2 dt^2 / 2.
    omega = 2 * math.pi * 8.0
    assert abs(nxt.flap_angle - after.flap_angle) <= (
        abs(after.flap_rate) * DT + AMP * omega**2 * DT**2 / 2
    )
    assert sim.params.kinematics.frequency == 8.0


def test_invalid_operating_point_keeps_running():
    sim = WingSimulation(P)
    sim.advance(0.05)
    with pytest.raises(ParameterError, match=r'kinematics\.frequency'):
        sim.set_operating_point(frequency=-3.0)
    assert sim.params == P
    assert np.isfinite(sim.advance(DT).thrust)


def test_set_phase_follows_a_measured_phase():
    sim = WingSimulation(P)
    for _ in range(100):
        sim.advance(DT)
    cycles = sim.sample().cycle_index
    sim.set_phase(1.0)
    s = sim.sample()
    assert s.phase == pytest.approx(1.0)
    assert s.flap_angle == pytest.approx(AMP * math.sin(1.0))
    assert abs(s.cycle_index - cycles) <= 1  # nearest unwrapped phase: the count continues
    assert np.isfinite(sim.advance(DT).thrust)


def test_phase_skew_advances_the_phase_smoothly_without_a_restart():
    plain, skewed = WingSimulation(P), WingSimulation(P)
    plain.advance_block(DT, 100)
    skewed.advance_block(DT, 100)
    skew = 0.1 * 2 * math.pi * F * DT  # the simulator's largest pull per sample
    a = plain.advance_block(DT, 20)
    b = skewed.advance_block(DT, 20, phase_skew=skew)
    # The phase gains exactly the skew per sample; time and the flap rates are unchanged.
    gained = (b.phase - a.phase + math.pi) % (2 * math.pi) - math.pi
    assert np.allclose(gained, skew * np.arange(1, 21), atol=1e-12)
    assert np.array_equal(a.time, b.time)
    assert skewed.params.kinematics.frequency == F
    # Smooth: the loads move by a small fraction of their range, sample by sample (a jump of
    # the phase with set_phase restarts the force history instead).
    dthrust = np.abs(np.diff(b.thrust) - np.diff(a.thrust))
    assert dthrust.max() < 0.05 * np.ptp(a.thrust)
    zero = WingSimulation(P)
    zero.advance_block(DT, 100)
    c = zero.advance_block(DT, 20, phase_skew=0.0)
    assert np.array_equal(c.thrust, a.thrust)  # 0: the same arithmetic as no skew
    with pytest.raises(ValueError, match='phase_skew'):
        zero.advance_block(DT, 2, phase_skew=math.nan)


def test_live_cycles_match_run_and_resettle_after_a_change():
    sim = WingSimulation(P)
    done = []
    for _ in range(64 * 12):
        s = sim.advance(DT)
        if s.completed_cycle is not None:
            done.append(s.completed_cycle)
    assert len(done) >= 11
    assert done[-1].settled
    ref = run(P).final
    # Live steps are T/64 vs T/32 in run(): both within ~5e-4 of converged (3rd order).
    assert done[-1].mean_thrust == pytest.approx(ref.mean_thrust, rel=2e-3)
    assert done[-1].tip_twist_max == pytest.approx(ref.tip_twist_max, rel=2e-3)
    assert done[-1].samples == 64
    # A live stiffness change: not settled right after, settles on the new state.
    sim.set_operating_point(torsional_stiffness=0.1)
    after = []
    for _ in range(64 * 12):
        s = sim.advance(DT)
        if s.completed_cycle is not None:
            after.append(s.completed_cycle)
    assert not after[0].settled
    assert after[-1].settled
    new_ref = run(P.with_values({'vehicle.torsional_stiffness': 0.1})).final
    assert after[-1].mean_thrust == pytest.approx(new_ref.mean_thrust, rel=2e-3)


def test_long_advance_reports_every_cycle():
    sim = WingSimulation(P)
    sim.advance(3.5 / F)  # one call spanning several cycles
    cycles = sim.pop_cycles()
    assert [c.cycle_index for c in cycles] == [0, 1, 2]
    assert sim.pop_cycles() == []
    assert sim.time == pytest.approx(3.5 / F)


# docs/validation.md, known issue 1: at x_cg = 0.02 c the automatic 32 steps fall into a spurious
# oscillation (155 deg of tip twist, -1.6 N, measured live before the live step took the runs'
# step); run() settles at 128 steps on 7.7 deg and +0.349 N.
FORWARD_CG = ModelParams().with_values(
    {'vehicle.cg_fraction': 0.02, 'vehicle.torsional_stiffness': 0.16}
)


@pytest.mark.parametrize('samples', [16, 32, 64])
def test_live_step_is_the_step_of_the_runs_at_a_forward_cg(samples):
    ref = run(FORWARD_CG, with_aoa=False)
    sim = WingSimulation(FORWARD_CG)
    assert sim.steps_per_cycle == ref.steps_per_cycle > 32
    assert sim.refinement == ref.steps_per_cycle // 32
    block = sim.advance_block(1.0 / (samples * F), samples * 50)
    last = block.cycles[-1]
    # Live and run() take the same steps; the cycle metrics differ only by the sampling of
    # the live cycle (samples per cycle) and its later cycle index (both settled).
    assert last.mean_thrust == pytest.approx(ref.final.mean_thrust, rel=0.01)
    tip = np.abs(block.twist[-samples:, -1]).max()
    assert tip == pytest.approx(ref.final.tip_twist_max, rel=0.05)
    assert tip < math.radians(10.0)  # the spurious cycle reached 155 deg (after 50 cycles)


def test_live_operating_point_change_probes_the_step_again():
    sim = WingSimulation(FORWARD_CG.with_values({'vehicle.torsional_stiffness': 0.0025}))
    soft = sim.steps_per_cycle
    sim.set_operating_point(torsional_stiffness=0.16)
    assert sim.steps_per_cycle == run(FORWARD_CG, with_aoa=False).steps_per_cycle
    assert sim.steps_per_cycle != soft
    # A frequency change is probed too, unless it is a followed one (probe_step=False).
    (other,) = run_batch([FORWARD_CG.with_values({'kinematics.frequency': 6.0})])
    sim.set_operating_point(frequency=6.0)
    assert sim.steps_per_cycle == other.steps_per_cycle
    before = sim.refinement
    sim.set_operating_point(frequency=6.3, probe_step=False)
    assert sim.refinement == before


# x_cg = 0, GJ = 0.16 N m^2: run_batch needs 2x the automatic steps at 4.95 Hz but 8x at 4.6 Hz
# (the refinement jumps with f in this pitch-undamped corner). Followed there without a probe,
# the model at 2x falls into a step-scale cycle (measured with the live check disabled:
# high-band fraction 0.735, 17.6 deg of tip twist); the live check must refine it away.
UNDAMPED = ModelParams().with_values(
    {'vehicle.cg_fraction': 0.0, 'vehicle.torsional_stiffness': 0.16, 'kinematics.frequency': 4.95}
)


def test_live_cycle_check_refines_a_followed_frequency():
    (probed,) = run_batch([UNDAMPED])
    sim = WingSimulation(UNDAMPED)
    assert sim.refinement == probed.steps_per_cycle // steps_per_cycle(UNDAMPED) == 2
    sim.set_operating_point(frequency=4.6, probe_step=False)
    assert sim.refinement == 2
    spc = 32
    for _ in range(60):  # blocks of one cycle, as the node computes them (50 ms ahead)
        block = sim.advance_block(1.0 / (spc * 4.6), spc)
    assert sim.live_refinements >= 1
    assert sim.refinement > 2
    assert sim.last_high_band_fraction < stepguard.FINAL_FRACTION
    assert np.abs(block.twist[:, -1]).max() < math.radians(12.0)  # 9.6 deg measured


def test_live_model_without_a_trustworthy_step_refuses(monkeypatch):
    from flapwing_sim.core import live

    monkeypatch.setattr('flapwing_sim.core.simulation.MAX_REFINE', 0)
    monkeypatch.setattr(live, '_PROBES', {})
    with pytest.raises(SolverError, match=r'live model.*cg_fraction=0\.02.*steps_per_cycle'):
        WingSimulation(FORWARD_CG)
    sim = WingSimulation(FORWARD_CG.with_values({'vehicle.torsional_stiffness': 0.0025}))
    before = sim.params
    with pytest.raises(SolverError, match='live model'):
        sim.set_operating_point(torsional_stiffness=0.16)
    assert sim.params == before  # nothing changed
    with pytest.raises(SolverError, match='live model'):  # the failure is cached
        sim.check_operating_point(torsional_stiffness=0.16)
    monkeypatch.setattr('flapwing_sim.core.simulation.MAX_REFINE', 3)
    live._PROBES.clear()
    sim.set_operating_point(torsional_stiffness=0.16)
    assert sim.params.vehicle.torsional_stiffness == 0.16
