"""flapwing_sim.conversions: stamps through integer ns, core types <-> messages."""

from __future__ import annotations

import math

import numpy as np
import pytest
from builtin_interfaces.msg import Time
from flapwing_msgs.msg import FlapState

from flapwing_sim import conversions as conv
from flapwing_sim.core import WingSimulation, load_params

NS = [0, 1, 999_999_999, 1_000_000_000, 1_797_117_123_221_142_992, -1, -1_500_000_000]


@pytest.mark.parametrize('ns', NS)
def test_time_round_trip_is_exact_in_ns(ns: int) -> None:
    stamp = conv.ns_to_time(ns)
    assert 0 <= stamp.nanosec < conv.NS_PER_S
    assert conv.time_to_ns(stamp) == ns


@pytest.mark.parametrize(
    ('seconds', 'sec', 'nanosec'),
    [
        (0.0, 0, 0),
        (1.5, 1, 500_000_000),
        (2.0000000004, 2, 0),  # rounds to nearest ns (0.4 ns down)
        (2.0000000006, 2, 1),  # (0.6 ns up)
        (-0.25, -1, 750_000_000),  # negative: sec floors, nanosec stays positive
    ],
)
def test_seconds_to_time_rounds_once(seconds: float, sec: int, nanosec: int) -> None:
    stamp = conv.seconds_to_time(seconds)
    assert (stamp.sec, stamp.nanosec) == (sec, nanosec)


def test_seconds_to_ns_rejects_non_finite() -> None:
    with pytest.raises(ValueError, match='finite'):
        conv.seconds_to_ns(math.nan)


def test_ns_to_time_fills_the_given_message() -> None:
    out = Time()
    assert conv.ns_to_time(3 * conv.NS_PER_S + 7, out) is out
    assert (out.sec, out.nanosec) == (3, 7)


def test_sample_messages_carry_the_core_values_exactly() -> None:
    sim = WingSimulation(load_params(overrides={'kinematics.frequency': 8.0}))
    sample = sim.advance(0.01)
    twist = conv.wing_twist_msg(sample, 5 * conv.NS_PER_S + 3, 'body')
    assert (twist.header.stamp.sec, twist.header.stamp.nanosec) == (5, 3)
    assert twist.header.frame_id == 'body'
    assert (twist.flap_angle, twist.flap_rate) == (sample.flap_angle, sample.flap_rate)
    assert (twist.flap_frequency, twist.flap_phase) == (8.0, sample.phase)
    for field in ('span_stations', 'twist', 'twist_rate', 'angle_of_attack'):
        np.testing.assert_array_equal(np.asarray(getattr(twist, field)), getattr(sample, field))
    wrench = conv.wrench_msg(sample, 0, 'body')
    w = wrench.wrench
    assert (w.force.x, w.force.y, w.force.z) == (sample.thrust, 0.0, sample.lift)
    assert (w.torque.x, w.torque.y, w.torque.z) == (sample.hinge_moment, 0.0, 0.0)
    power = conv.power_msg(sample, 0, 'body')
    assert power.mechanical == sample.power
    assert all(math.isnan(v) for v in (power.electrical, power.voltage, power.current))
    # Reusing a message object refills every field.
    again = conv.wing_twist_msg(sim.advance(0.01), 0, 'other', twist)
    assert again is twist
    assert twist.header.frame_id == 'other'
    assert twist.flap_angle != sample.flap_angle


def test_cycle_metrics_message_matches_core_metrics() -> None:
    sim = WingSimulation(load_params(overrides={'kinematics.frequency': 5.0}))
    while not (done := sim.pop_cycles()):
        sim.advance(0.01)
    core = done[0]
    msg = conv.cycle_metrics_msg(core, 42, 'body')
    assert msg.cycle_index == core.cycle_index
    for name in (
        'frequency', 'mean_thrust', 'mean_lift', 'thrust_amplitude', 'lift_amplitude',
        'mean_power', 'tip_twist_amplitude', 'thrust_coefficient', 'reduced_frequency',
        'stiffness_parameter', 'propulsive_efficiency',
    ):  # fmt: skip
        assert getattr(msg, name) == getattr(core, name), name
    assert msg.settled is core.settled
    assert msg.header.stamp.nanosec == 42


def test_flap_state_reading() -> None:
    msg = FlapState(flap_phase=1.25, frequency=7.5)
    msg.header.stamp.sec = 10
    msg.header.stamp.nanosec = 250_000_000
    stamp_s, phase, frequency = conv.flap_state_reading(msg)
    assert (stamp_s, phase, frequency) == (10.25, 1.25, 7.5)


def test_raw_cdr_readers_match_the_message_conversions() -> None:
    """The estimator's struct readers give the fields rclpy's serializer wrote."""
    from geometry_msgs.msg import WrenchStamped
    from rclpy.serialization import serialize_message

    cv = conv

    for frame in ('', 'base_link', 'a-much-longer-frame-id'):
        w = WrenchStamped()
        w.header.stamp.sec, w.header.stamp.nanosec = 1_700_000_123, 456_789_012
        w.header.frame_id = frame
        w.wrench.force.x, w.wrench.force.y, w.wrench.force.z = 0.25, -9.0, -1.5
        ns, fx, fz = cv.wrench_from_cdr(serialize_message(w))
        assert (ns, fx, fz) == (1_700_000_123_456_789_012, 0.25, -1.5)
        f = FlapState()
        f.header.stamp.sec, f.header.stamp.nanosec = 12, 34
        f.header.frame_id = frame
        f.flap_angle, f.flap_rate, f.flap_phase, f.frequency = 0.1, 2.0, 3.25, 5.5
        ns, phase, freq = cv.flap_state_from_cdr(serialize_message(f))
        assert (ns, phase, freq) == (12_000_000_034, 3.25, 5.5)
    import struct

    with pytest.raises(struct.error):
        cv.wrench_from_cdr(serialize_message(w)[:20])


@pytest.mark.parametrize('frame', ['', 'a', 'body', 'base_link', 'abcdefgh', 'wing_body_frame'])
def test_sample_encoder_bytes_are_the_messages(frame: str) -> None:
    # The simulator publishes SampleEncoder bytes instead of messages: they must deserialise to
    # exactly what the message builders give (every frame-id length shifts the CDR alignment of
    # what follows it), and have the size rclpy's serialisation gives.
    from rclpy.serialization import deserialize_message, serialize_message

    sim = WingSimulation(load_params(overrides={'kinematics.frequency': 8.0}))
    sim.advance_block(1 / 512, 100)
    block = sim.advance_block(1 / 512, 5)
    stamps = [1_797_117_123_221_142_992 + 1_953_125 * i for i in range(3)]
    encoder = conv.SampleEncoder(frame, block.twist.shape[1])
    twist, wrench, power = encoder.encode(block, stamps, start=2)  # rows 2, 3, 4
    samples = block.samples()
    for i, stamp in enumerate(stamps):
        s = samples[2 + i]
        for raw, msg in (
            (twist[i], conv.wing_twist_msg(s, stamp, frame)),
            (wrench[i], conv.wrench_msg(s, stamp, frame)),
            (power[i], conv.power_msg(s, stamp, frame)),
        ):
            assert len(raw) == len(serialize_message(msg))
            back = deserialize_message(raw, type(msg))
            assert repr(back) == repr(msg)  # repr: NaN fields compare equal as text
    with pytest.raises(ValueError, match='span nodes'):
        conv.SampleEncoder(frame, 3).encode(block, stamps)
