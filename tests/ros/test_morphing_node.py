"""The morphing node in-process with the simulator: following, rate limit, no flap jump."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import rclpy
from flapwing_msgs.msg import StiffnessSetpoint, WingTwist
from rcl_interfaces.msg import ParameterEvent
from rclpy.parameter import Parameter

from flapwing_sim import conversions as conv
from flapwing_sim.core import find_config
from flapwing_sim.core.schedule import Schedule
from flapwing_sim.errors import ParameterError
from flapwing_sim.nodes.morphing import MorphingNode
from flapwing_sim.nodes.simulator import SimulatorNode
from flapwing_sim.ros_common import cycle_qos, sample_qos
from support import spin_until

MAX_RATE = 0.02  # [N m^2/s]
KEY = 'vehicle.torsional_stiffness'


def write_schedule(folder: Path) -> Path:
    """A two-point schedule, 0.02 N m^2 at 2 Hz to 0.08 N m^2 at 8 Hz (log-linear between)."""
    f = np.asarray([2.0, 8.0])
    g = np.asarray([0.02, 0.08])
    nan = np.full(2, math.nan)
    Schedule('propulsive_efficiency', f, g, nan, nan, nan, ('', ''), g).write(folder)
    return folder / 'schedule.yaml'


def test_morphing_follows_a_frequency_change_within_the_rate_limit(
    ros_context: Any, executor: Any, tmp_path: Path
) -> None:
    ns = '/morph_t'
    path = write_schedule(tmp_path)
    schedule = Schedule.load(path)
    probe = rclpy.create_node('probe', namespace=ns, context=ros_context)
    executor.add_node(probe)
    events: list[tuple[int, float]] = []  # (stamp ns, GJ) as the simulator applied them
    twist: list[WingTwist] = []
    setpoints: list[StiffnessSetpoint] = []

    def on_event(msg: ParameterEvent) -> None:
        if msg.node != f'{ns}/simulator':
            return
        stamp = conv.time_to_ns(msg.stamp)
        events.extend(
            (stamp, p.value.double_value) for p in msg.changed_parameters if p.name == KEY
        )

    probe.create_subscription(ParameterEvent, '/parameter_events', on_event, 1000)
    probe.create_subscription(WingTwist, f'{ns}/sim/twist', twist.append, sample_qos(1000))
    probe.create_subscription(
        StiffnessSetpoint, f'{ns}/morphing/stiffness', setpoints.append, cycle_qos()
    )
    sim = SimulatorNode(
        namespace=ns,
        context=ros_context,
        parameter_overrides=[
            Parameter('params_file', value=str(find_config('bench_vehicle.yaml'))),
            Parameter('kinematics.frequency', value=3.0),
            Parameter(KEY, value=0.05),
        ],
    )
    executor.add_node(sim)
    morph = MorphingNode(
        namespace=ns,
        context=ros_context,
        parameter_overrides=[
            Parameter('schedule_file', value=str(path)),
            Parameter('frequency_source', value='sim'),
            Parameter('max_rate', value=MAX_RATE),
        ],
    )
    executor.add_node(morph)

    def gj() -> float:
        return float(sim.get_parameter(KEY).value)

    target3 = float(schedule.lookup(3.0))
    # 0.05 -> 0.0252 N m^2 at 0.02 N m^2/s takes 1.24 s; generous margin for a loaded machine.
    assert spin_until(executor, lambda: abs(gj() - target3) < 1e-6, timeout=20.0), gj()
    n_before = len(twist)
    sim.set_parameters([Parameter('kinematics.frequency', value=6.0)])
    target6 = float(schedule.lookup(6.0))
    assert spin_until(executor, lambda: abs(gj() - target6) < 1e-6, timeout=20.0), gj()
    spin_until(executor, lambda: False, timeout=0.3)

    # The simulator's stiffness went both ways, in many small steps, never faster than the limit.
    assert len(events) >= 10
    t = np.asarray([e[0] for e in events], dtype=float) * 1e-9
    g = np.asarray([e[1] for e in events])
    assert g.min() == pytest.approx(target3, rel=1e-6)
    assert g[-1] == pytest.approx(target6, rel=1e-6)
    rates = np.abs(np.diff(g)) / np.maximum(np.diff(t), 1e-12)
    assert rates.max() <= MAX_RATE * (1.0 + 1e-6), rates.max()
    # ... in small steps (a ramp, not a jump): at most max_rate x 2 update periods each,
    # counting the first step from the initial 0.05 N m^2.
    steps = np.abs(np.diff(np.concatenate([[0.05], g])))
    period = float(morph.get_parameter('update_period').value)
    assert steps.max() <= MAX_RATE * 2.0 * period * (1.0 + 1e-9), steps.max()
    # The 3 -> 6 Hz move therefore took at least (change / rate); it happened within the
    # 20 s timeout above (the upper end depends on the machine's load, so it is not asserted).
    low = int(np.flatnonzero(g <= target3 + 1e-9)[-1])  # last event of the move down
    rise = t[-1] - t[low]
    assert rise >= (target6 - target3) / MAX_RATE * (1.0 - 1e-6)

    # No jump in the flap angle across the stiffness and frequency changes. On a loaded machine
    # the probe may miss samples, so only pairs of consecutive samples (stamps one sample period
    # apart) are compared: their phase advances by exactly 2 pi / samples_per_cycle and their
    # flap angle by at most the harmonic stroke's largest step (A * 2 pi / samples_per_cycle).
    assert len(twist) > n_before + 100
    spc = int(sim.get_parameter('samples_per_cycle').value)
    stamp = np.asarray([conv.time_to_ns(m.header.stamp) for m in twist], dtype=float) * 1e-9
    freq = np.asarray([m.flap_frequency for m in twist])
    gamma = np.asarray([m.flap_angle for m in twist])
    phase = np.asarray([m.flap_phase for m in twist])
    period = 1.0 / (spc * np.minimum(freq[1:], freq[:-1]))
    pair = np.diff(stamp) <= 1.5 * period
    assert pair.mean() > 0.5, pair.mean()
    assert np.any(pair[n_before:])  # pairs after the frequency change are compared too
    step = np.mod(np.diff(phase), 2.0 * math.pi)[pair]
    np.testing.assert_allclose(step, 2.0 * math.pi / spc, atol=1e-6)
    amplitude = 0.5 * math.radians(60.0)
    assert np.abs(np.diff(gamma)[pair]).max() <= 1.05 * amplitude * 2.0 * math.pi / spc

    # The set-points carry the followed frequency and the schedule's value.
    last = setpoints[-1]
    assert last.frequency == pytest.approx(6.0, abs=0.05)
    assert last.scheduled_stiffness == pytest.approx(float(schedule.lookup(last.frequency)))
    assert last.commanded_stiffness == pytest.approx(target6, rel=1e-6)
    assert any(s.rate_limited for s in setpoints)
    assert not last.rate_limited
    assert morph.rejected == 0


def test_morphing_refuses_to_start_without_a_valid_schedule(
    ros_context: Any, tmp_path: Path
) -> None:
    with pytest.raises(ParameterError, match='schedule_file'):
        MorphingNode(context=ros_context)
    bad = tmp_path / 'schedule.yaml'
    bad.write_text('schedule: [{frequency_hz: 3, torsional_stiffness: -1}]\n')
    with pytest.raises(ParameterError, match='torsional_stiffness'):
        MorphingNode(
            context=ros_context, parameter_overrides=[Parameter('schedule_file', value=str(bad))]
        )
    with pytest.raises(ParameterError, match='max_rate'):
        MorphingNode(
            context=ros_context,
            parameter_overrides=[
                Parameter('schedule_file', value=str(write_schedule(tmp_path))),
                Parameter('max_rate', value=-1.0),
            ],
        )
