"""The simulator node in-process: rate, contents vs the core, parameters, follow_rig, sim time."""

from __future__ import annotations

import itertools
import math
import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import pytest
import rclpy
from flapwing_msgs.msg import CycleMetrics, FlapState, Power, WingTwist
from geometry_msgs.msg import WrenchStamped
from rclpy.parameter import Parameter
from rclpy.qos import QoSProfile, ReliabilityPolicy
from rosgraph_msgs.msg import Clock

from flapwing_sim import conversions as conv
from flapwing_sim.core import WingSimulation, cycle_period, load_params
from flapwing_sim.errors import ParameterError, SolverError
from flapwing_sim.nodes import simulator
from flapwing_sim.nodes.simulator import SamplePacer, SimulatorNode
from flapwing_sim.ros_common import cycle_qos, sample_qos
from support import spin_until

TWO_PI = 2.0 * math.pi
# A stiff wing that settles within ~7 cycles (core run: GJ 0.05 N m^2 at 2-4 Hz).
FAST_SETTLING = {'vehicle.torsional_stiffness': 0.05, 'kinematics.frequency': 4.0}


@dataclass
class Topics:
    """Everything the simulator publishes, with the receive time [ns, node clock]."""

    twist: list[WingTwist] = field(default_factory=list)
    wrench: list[WrenchStamped] = field(default_factory=list)
    power: list[Power] = field(default_factory=list)
    cycle: list[CycleMetrics] = field(default_factory=list)
    received_ns: list[int] = field(default_factory=list)


def listen(node: Any, ns: str) -> Topics:
    """Subscribe to the simulator's topics under ``ns``."""
    got = Topics()
    clock = node.get_clock()

    def on_twist(msg: WingTwist) -> None:
        got.twist.append(msg)
        got.received_ns.append(clock.now().nanoseconds)

    qos = sample_qos(depth=1000)  # like the recorder: a burst after a stall fits
    node.create_subscription(WingTwist, f'{ns}/sim/twist', on_twist, qos)
    node.create_subscription(WrenchStamped, f'{ns}/sim/wrench', got.wrench.append, qos)
    node.create_subscription(Power, f'{ns}/sim/power', got.power.append, qos)
    node.create_subscription(CycleMetrics, f'{ns}/sim/cycle', got.cycle.append, cycle_qos())
    return got


def overrides(values: dict[str, Any]) -> list[Parameter]:
    return [Parameter(k, value=v) for k, v in values.items()]


def start(
    ros_context: Any, executor: Any, ns: str, values: dict[str, Any]
) -> tuple[SimulatorNode, Topics]:
    """A listener (subscribed first, so nothing is missed), then the simulator."""
    probe = rclpy.create_node('probe', namespace=ns, context=ros_context)
    executor.add_node(probe)
    got = listen(probe, ns)
    sim = SimulatorNode(namespace=ns, context=ros_context, parameter_overrides=overrides(values))
    executor.add_node(sim)
    return sim, got


def stamps_ns(msgs: list[Any]) -> np.ndarray:
    return np.asarray([conv.time_to_ns(m.header.stamp) for m in msgs], dtype=np.int64)


def phase_steps(msgs: list[WingTwist]) -> np.ndarray:
    phase = np.asarray([m.flap_phase for m in msgs])
    return np.mod(np.diff(phase), TWO_PI)


# ---------------------------------------------------------------------------------- pacing
def test_pacer_maps_model_time_to_clock() -> None:
    pacer = SamplePacer()
    pacer.start(now_ns=10_000_000_000, t_model=0.0, rate=2.0)
    assert pacer.stamp_ns(1.5) == 11_500_000_000  # stamps carry model time
    assert pacer.due_ns(1.5) == 10_750_000_000  # due at r = 2: half the model time
    pacer.rebase(now_ns=20_000_000_000, t_model=1.5, rate=1.0)
    assert pacer.due_ns(2.5) == 21_000_000_000
    assert pacer.stamp_ns(2.5) == 12_500_000_000  # a rebase keeps the stamps


# ---------------------------------------------------------------------------- rate, count
def test_rate_and_samples_per_cycle_at_real_time(ros_context: Any, executor: Any) -> None:
    spc, f = 32, 10.0
    values = {'kinematics.frequency': f, 'samples_per_cycle': spc}
    _, got = start(ros_context, executor, '/rate', values)
    assert spin_until(executor, lambda: len(got.cycle) >= 13, timeout=8.0)
    # Topics are taken independently: let the twist stream reach the last cycle's end.
    last_end = conv.time_to_ns(got.cycle[-1].header.stamp)
    assert spin_until(executor, lambda: conv.time_to_ns(got.twist[-1].header.stamp) >= last_end)
    # Count per cycle: samples stamped in [end of cycle k-1, end of cycle k) (the cycle's
    # stamp is the time of the first sample of the next cycle).
    stamps = stamps_ns(got.twist)
    ends = stamps_ns(got.cycle)
    counts = [int(np.count_nonzero((stamps >= a) & (stamps < b))) for a, b in pairwise(ends)]
    assert counts == [spc] * len(counts)
    indices = [m.cycle_index for m in got.cycle]
    assert indices == list(range(indices[0], indices[0] + len(indices)))
    # Stamps are model time: spacing exactly one sample period (1 ns from rounding).
    assert np.all(np.abs(np.diff(stamps) - 1e9 / (spc * f)) <= 1.0)
    # Published rate = spc f against the clock: receive time vs stamp has slope 1 and the
    # stamps track the clock (median lag). Bounds for a loaded 2-core CI machine, where this
    # process may get half a core: slope +-25 % and lag < 100 ms (idle: slope 1.00 and ~1 ms;
    # seen at load average 4: 1.037 and 18 ms; in a fresh-clone CI run 1.126, this test's own
    # executor falling behind by ~160 ms over the 1.3 s window). A pacing error (2x, or model
    # time / r) is still far outside; the benchmark measures the rate to 0.5 % over 60 s in a
    # separate process.
    recv = np.asarray(got.received_ns)
    slope = np.polyfit((stamps - stamps[0]) / 1e9, (recv - stamps[0]) / 1e9, 1)[0]
    assert slope == pytest.approx(1.0, abs=0.25)
    assert 0 <= np.median(recv - stamps) < 100_000_000
    assert len(got.wrench) >= len(got.twist) - 3
    assert len(got.power) >= len(got.twist) - 3


def pairwise(values: np.ndarray) -> list[tuple[int, int]]:
    return list(itertools.pairwise(values.tolist()))


def test_faster_than_real_time(ros_context: Any, executor: Any) -> None:
    spc, f, r = 16, 5.0, 4.0
    values = {'kinematics.frequency': f, 'samples_per_cycle': spc, 'real_time_factor': r}
    _, got = start(ros_context, executor, '/fast', values)
    spin_until(executor, lambda: False, timeout=1.5)
    recv = np.asarray(got.received_ns)
    stamps = stamps_ns(got.twist)
    # Model seconds per clock second = r: slope of stamps over receive time, +-10 % (loaded
    # machine, ~1.5 s; see the real-time test).
    slope = np.polyfit((recv - recv[0]) / 1e9, (stamps - stamps[0]) / 1e9, 1)[0]
    assert slope == pytest.approx(r, rel=0.10)
    assert np.all(np.abs(np.diff(stamps) - 1e9 / (spc * f)) <= 1.0)


@pytest.mark.parametrize('interval_ms', [0.0, 20.0])
def test_batched_wake_ups_keep_exact_stamps_and_apply_changes_within_lookahead(
    interval_ms: float, ros_context: Any, executor: Any
) -> None:
    # Paced samples are computed a block ahead (LOOKAHEAD_S) and sent in batches at most every
    # publish_interval_ms: neither may change a stamp, drop a sample, or delay an
    # operating-point change by more than the lookahead.
    spc, f = 32, 10.0
    values = {'kinematics.frequency': f, 'samples_per_cycle': spc,
              'publish_interval_ms': interval_ms}  # fmt: skip
    sim, got = start(ros_context, executor, '/batch', values)
    assert spin_until(executor, lambda: len(got.twist) >= 100, timeout=8.0)
    with sim._lock:  # the publishing thread holds it while it publishes
        (result,) = sim.set_parameters([Parameter('kinematics.frequency', value=8.0)])
        changed_at = sim.pacer.stamp_ns(sim._published_time())
    assert result.successful
    assert spin_until(executor, lambda: got.twist[-1].flap_frequency == 8.0, timeout=5.0)
    stamps = stamps_ns(got.twist)
    freq = np.asarray([m.flap_frequency for m in got.twist])
    first_new = int(np.argmax(freq == 8.0))
    assert set(freq[first_new:]) == {8.0}
    delay_s = (stamps[first_new] - changed_at) / 1e9
    assert 0.0 < delay_s <= simulator.LOOKAHEAD_S + 1.0 / (spc * f) + 1e-9
    # Exact spacing on both sides of the change (1 ns rounding), and nothing missing.
    assert np.all(np.abs(np.diff(stamps[:first_new]) - 1e9 / (spc * f)) <= 1.0)
    assert np.all(np.abs(np.diff(stamps[first_new:]) - 1e9 / (spc * 8.0)) <= 1.0)


# -------------------------------------------------------------------- contents vs the core
CONTENT_CASES = [
    {'kinematics.frequency': 8.0, 'flight.forward_speed': 3.0, 'samples_per_cycle': 64},
    {'kinematics.frequency': 5.0, 'vehicle.planform': 'constant', 'samples_per_cycle': 16},
]


@pytest.mark.parametrize('values', CONTENT_CASES)
def test_messages_equal_core_output(
    values: dict[str, Any], ros_context: Any, executor: Any
) -> None:
    n = 100
    values = {**values, 'real_time_factor': 0.0, 'frame_id': 'wing_body'}
    sim, got = start(ros_context, executor, '/content', values)
    assert spin_until(
        executor, lambda: min(len(got.twist), len(got.wrench), len(got.power)) >= n, 10.0
    )
    model = {k: v for k, v in values.items() if '.' in k}
    core = WingSimulation(load_params(overrides=model))
    dt = cycle_period(core.params) / values['samples_per_cycle']
    stamp0 = sim.pacer.stamp0_ns
    for i in range(n):
        s = core.advance(dt)
        tw, wr, pw = got.twist[i], got.wrench[i].wrench, got.power[i]
        stamp = stamp0 + conv.seconds_to_ns(s.time)
        for msg in (tw, got.wrench[i], pw):
            assert conv.time_to_ns(msg.header.stamp) == stamp
            assert msg.header.frame_id == 'wing_body'
        # Same arithmetic on both sides: equality is exact (float64 carried unchanged).
        assert (tw.flap_angle, tw.flap_rate, tw.flap_phase) == (s.flap_angle, s.flap_rate, s.phase)
        assert tw.flap_frequency == s.frequency
        np.testing.assert_array_equal(np.asarray(tw.twist), s.twist)
        np.testing.assert_array_equal(np.asarray(tw.twist_rate), s.twist_rate)
        np.testing.assert_array_equal(np.asarray(tw.angle_of_attack), s.angle_of_attack)
        np.testing.assert_array_equal(np.asarray(tw.span_stations), s.span_stations)
        assert (wr.force.x, wr.force.z, wr.torque.x) == (s.thrust, s.lift, s.hinge_moment)
        assert pw.mechanical == s.power
        assert math.isnan(pw.electrical)
        if s.completed_cycle is not None:
            (metrics,) = core.pop_cycles()
            msg = next(c for c in got.cycle if c.cycle_index == metrics.cycle_index)
            assert msg.mean_thrust == metrics.mean_thrust
            assert msg.tip_twist_amplitude == metrics.tip_twist_amplitude
            assert conv.time_to_ns(msg.header.stamp) == stamp0 + conv.seconds_to_ns(
                metrics.end_time
            )


# ----------------------------------------------------------------------------- parameters
START_REJECTIONS = [
    ({'kinematics.frequency': 500.0}, r'kinematics\.frequency.*\[0, 200\] Hz'),
    ({'kinematics.frequency': 5}, r'kinematics\.frequency.*float'),  # typed: 5 is an integer
    ({'vehicle.planform': 'elliptic'}, r'vehicle\.planform.*tapered'),
    ({'samples_per_cycle': 2}, r'samples_per_cycle.*\[8, 4096\]'),
    ({'real_time_factor': -1.0}, r'real_time_factor.*\[0, 1000\]'),
    ({'publish_interval_ms': 500.0}, r'publish_interval_ms.*\[0, 100\] ms'),
    ({'kinematics.stroke_up_deg': -40.0}, r'stroke_up_deg.*stroke_down_deg'),
    ({'params_file': '/nonexistent/model.yaml'}, r'params_file.*cannot read'),
]


@pytest.mark.parametrize(('values', 'match'), START_REJECTIONS)
def test_invalid_parameters_refuse_to_start(
    values: dict[str, Any], match: str, ros_context: Any
) -> None:
    with pytest.raises(ParameterError, match=match):
        SimulatorNode(context=ros_context, parameter_overrides=overrides(values))


# docs/validation.md, known issue 1: the automatic 32 steps give a spurious cycle here.
FORWARD_CG = {'vehicle.cg_fraction': 0.02, 'vehicle.torsional_stiffness': 0.16}


def test_forward_cg_runs_at_the_step_of_the_runs_and_reports_it(
    ros_context: Any, executor: Any
) -> None:
    from flapwing_sim.core import ModelParams, run

    sim, got = start(ros_context, executor, '/fwd', {**FORWARD_CG, 'real_time_factor': 20.0})
    expected = run(ModelParams().with_values(FORWARD_CG), with_aoa=False).steps_per_cycle
    assert sim.sim.steps_per_cycle == expected > 32
    assert spin_until(executor, lambda: len(got.twist) >= 64 * 12, timeout=20.0)
    # cycle 10: at the automatic step the spurious oscillation reached 155 deg of tip twist;
    # at the runs' step the (slowly settling) cycle peaks at 11.3 deg, 7.7 deg once settled
    assert max(abs(m.twist[-1]) for m in got.twist[64 * 10 : 64 * 11]) < math.radians(20.0)
    rep = sim._model_report(simulator.StatusReport())
    assert rep.values['steps_per_cycle'] == str(expected)
    assert rep.values['step_refinement'] == str(expected // 32)


def test_no_trustworthy_step_refuses_to_start_and_rejects_live_changes(
    ros_context: Any, executor: Any, monkeypatch: Any
) -> None:
    from flapwing_sim.core import live

    monkeypatch.setattr('flapwing_sim.core.simulation.MAX_REFINE', 0)  # no refinement
    monkeypatch.setattr(live, '_PROBES', {})
    with pytest.raises(SolverError, match=r'live model.*cg_fraction=0\.02'):
        SimulatorNode(context=ros_context, parameter_overrides=overrides(FORWARD_CG))
    soft = {**FORWARD_CG, 'vehicle.torsional_stiffness': 0.0025}
    sim = SimulatorNode(context=ros_context, parameter_overrides=overrides(soft))
    (result,) = sim.set_parameters([Parameter('vehicle.torsional_stiffness', value=0.16)])
    assert not result.successful
    assert 'steps_per_cycle' in result.reason
    assert sim.sim.params.vehicle.torsional_stiffness == 0.0025
    sim.destroy_node()


def test_params_file_gives_defaults_and_ros_parameters_override(
    ros_context: Any, tmp_path: Any
) -> None:
    path = tmp_path / 'model.yaml'
    path.write_text('kinematics:\n  frequency: 7.0\nflight:\n  forward_speed: 2.5\n')
    values = {'params_file': str(path), 'flight.forward_speed': 3.5}
    sim = SimulatorNode(context=ros_context, parameter_overrides=overrides(values))
    assert sim.sim.params.kinematics.frequency == 7.0
    assert sim.sim.params.flight.forward_speed == 3.5
    assert sim.get_parameter('kinematics.frequency').value == 7.0
    sim.destroy_node()


LIVE_REJECTIONS = [
    ('kinematics.frequency', -1.0, 'range'),
    ('flight.forward_speed', 1e6, 'range'),
    ('vehicle.torsional_stiffness', 0.0, 'range'),
    ('vehicle.half_span', 0.4, 'read-only'),
    ('numerics.span_nodes', 17, 'read-only'),
    ('samples_per_cycle', 3, 'range'),
    ('follow_rig', 'yes', 'type'),
]


def test_live_changes_rejected_with_reason_and_node_continues(
    ros_context: Any, executor: Any
) -> None:
    sim, got = start(ros_context, executor, '/live', {'kinematics.frequency': 10.0})
    assert spin_until(executor, lambda: len(got.twist) >= 20)
    before = sim.sim.params
    for name, value, word in LIVE_REJECTIONS:
        (result,) = sim.set_parameters([Parameter(name, value=value)])
        assert not result.successful, name
        assert name in result.reason or word in result.reason.lower(), result.reason
    assert sim.sim.params == before
    assert sim.config.samples_per_cycle == 64
    # A batch with one bad value changes nothing.
    result = sim.set_parameters_atomically(
        [
            Parameter('flight.forward_speed', value=3.0),
            Parameter('kinematics.frequency', value=-2.0),
        ]
    )
    assert not result.successful
    assert sim.sim.params.flight.forward_speed == before.flight.forward_speed
    count = len(got.twist)
    assert spin_until(executor, lambda: len(got.twist) >= count + 20)
    # Valid live changes are applied.
    results = sim.set_parameters(
        [
            Parameter('flight.forward_speed', value=3.0),
            Parameter('vehicle.torsional_stiffness', value=0.004),
            Parameter('frame_id', value='other'),
        ]
    )
    assert all(r.successful for r in results)
    assert sim.sim.params.flight.forward_speed == 3.0
    assert sim.sim.params.vehicle.torsional_stiffness == 0.004
    assert spin_until(executor, lambda: got.twist[-1].header.frame_id == 'other')


def test_live_frequency_change_keeps_flap_angle_continuous_and_resettles(
    ros_context: Any, executor: Any
) -> None:
    spc = 32
    values = {**FAST_SETTLING, 'samples_per_cycle': spc, 'real_time_factor': 0.0}
    sim, got = start(ros_context, executor, '/freq', values)
    assert spin_until(executor, lambda: any(c.settled for c in got.cycle), timeout=10.0)
    spin_until(executor, lambda: False, timeout=0.05)
    (result,) = sim.set_parameters([Parameter('kinematics.frequency', value=2.0)])
    assert result.successful
    switch = len(got.twist)
    cycles_before = len(got.cycle)
    assert spin_until(
        executor, lambda: any(c.settled for c in got.cycle[cycles_before + 1 :]), timeout=15.0
    )
    executor.remove_node(sim)  # stop generating, then collect what is in flight
    assert spin_until(executor, lambda: len(got.twist) == sim.stats.samples)
    twist = got.twist
    # No jump: the phase advances by exactly 2 pi / spc per sample through the change
    # (float rounding of the integrated phase: 1e-9 rad), so gamma = A sin(theta) is continuous.
    np.testing.assert_allclose(phase_steps(twist), TWO_PI / spc, atol=1e-9)
    amplitude = math.radians(30.0)
    assert np.max(np.abs(np.diff([m.flap_angle for m in twist]))) <= amplitude * TWO_PI / spc
    freq = [m.flap_frequency for m in twist]
    assert set(freq[: switch - 2]) == {4.0}
    assert freq[-1] == 2.0
    # Stamp spacing follows the new sample period 1 / (spc f).
    spacing = np.diff(stamps_ns(twist[-20:]))
    assert np.all(np.abs(spacing - 1e9 / (spc * 2.0)) <= 1.0)
    # Settled drops at the first cycle after the change and returns once settled again.
    after = [c for c in got.cycle[cycles_before:] if c.frequency == 2.0]
    assert not after[0].settled
    assert after[-1].settled


# ------------------------------------------------------------------------------ follow_rig
def test_follow_rig_tracks_measured_frequency_and_phase(ros_context: Any, executor: Any) -> None:
    rig_f, offset = 7.0, 2.0
    values = {
        'kinematics.frequency': 10.0,
        'follow_rig': True,
        'follow_phase_time_constant': 0.1,
    }
    sim, got = start(ros_context, executor, '/follow', values)
    rig = rclpy.create_node('fake_rig', namespace='/follow', context=ros_context)
    executor.add_node(rig)
    pub = rig.create_publisher(FlapState, 'rig/flap_state', 10)
    t0 = rig.get_clock().now().nanoseconds

    def rig_phase(stamp_ns: int) -> float:
        return (offset + TWO_PI * rig_f * (stamp_ns - t0) / 1e9) % TWO_PI

    def publish_state() -> None:
        now = rig.get_clock().now().nanoseconds
        msg = FlapState(frequency=rig_f, flap_phase=rig_phase(now))
        conv.ns_to_time(now, msg.header.stamp)
        pub.publish(msg)

    rig.create_timer(0.01, publish_state)
    assert spin_until(executor, lambda: sim.sim.params.kinematics.frequency == rig_f, 3.0)
    spin_until(executor, lambda: False, timeout=1.5)
    last = got.twist[-20:]
    assert {m.flap_frequency for m in last} == {rig_f}
    errors = [
        (rig_phase(conv.time_to_ns(m.header.stamp)) - m.flap_phase + math.pi) % TWO_PI - math.pi
        for m in last
    ]
    # Locked: within the 0.01 rad dead band plus one nudge step (10 % of 2 pi / 64).
    assert max(abs(e) for e in errors) < 0.03
    # The pull never jumps: phase steps stay within +-10 % of 2 pi / spc.
    steps = phase_steps(got.twist)
    assert np.all((steps > 0.89 * TWO_PI / 64) & (steps < 1.11 * TWO_PI / 64))
    # Turning follow_rig off returns to the configured frequency.
    (result,) = sim.set_parameters([Parameter('follow_rig', value=False)])
    assert result.successful
    assert sim.sim.params.kinematics.frequency == 10.0


# --------------------------------------------------------------------- offline generation
def test_generation_waits_for_subscribers_then_runs_ahead_without_loss(
    ros_context: Any, executor: Any
) -> None:
    # 16 samples per second of model time: generation runs far ahead even on a loaded machine.
    spc, f = 16, 1.0
    values = {'kinematics.frequency': f, 'samples_per_cycle': spc, 'real_time_factor': 0.0}
    sim = SimulatorNode(
        namespace='/gen', context=ros_context, parameter_overrides=overrides(values)
    )
    executor.add_node(sim)
    spin_until(executor, lambda: False, timeout=0.3)
    assert sim.stats.samples == 0  # nothing generated for nobody
    probe = rclpy.create_node('probe', namespace='/gen', context=ros_context)
    executor.add_node(probe)
    got = listen(probe, '/gen')
    wall = time.monotonic()
    spin_until(executor, lambda: False, timeout=1.5)
    wall = time.monotonic() - wall
    executor.remove_node(sim)  # stop generating, then collect what is in flight
    assert spin_until(executor, lambda: len(got.power) == sim.stats.samples, timeout=3.0)
    stamps = stamps_ns(got.twist)
    # Every sample arrived, in order, from the first one (model time dt) on.
    assert len(stamps) == sim.stats.samples
    assert stamps[0] - sim.pacer.stamp0_ns == round(1e9 / (spc * f))
    assert np.all(np.abs(np.diff(stamps) - 1e9 / (spc * f)) <= 1.0)
    # Faster than real time: at least 3x (an idle core does ~30x here; half a core ~10x).
    assert (stamps[-1] - stamps[0]) / 1e9 > 3.0 * wall


# -------------------------------------------------------------------------------- sim time
def test_use_sim_time_paces_by_clock_topic(ros_context: Any, executor: Any) -> None:
    spc, f = 64, 10.0
    values = {'kinematics.frequency': f, 'use_sim_time': True}
    sim, got = start(ros_context, executor, '/simtime', values)
    clock_node = rclpy.create_node('clock', context=ros_context)
    executor.add_node(clock_node)
    qos = QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE)
    pub = clock_node.create_publisher(Clock, '/clock', qos)
    start_ns = 1_000 * conv.NS_PER_S
    step_ns = 5_000_000  # /clock at 200 Hz of sim time
    spin_until(executor, lambda: False, timeout=0.2)
    assert sim.stats.samples == 0  # no /clock yet: sim time is 0, nothing is due
    for k in range(101):  # 0.5 s of sim time
        pub.publish(Clock(clock=conv.ns_to_time(start_ns + k * step_ns)))
        spin_until(executor, lambda: False, timeout=0.005)
    spin_until(executor, lambda: False, timeout=0.3)
    stamps = stamps_ns(got.twist)
    assert stamps[0] >= start_ns
    assert stamps[-1] <= start_ns + 100 * step_ns
    # 0.5 s of sim time at 640 samples/s, less the start at the first /clock (<= 2 steps).
    assert len(stamps) == pytest.approx(0.5 * spc * f, abs=0.02 * spc * f)
