"""The rig node's ROS-free command path: availability, state-change logs, refusal throttle."""

from __future__ import annotations

import dataclasses

import pytest

from flapwing_rig.command_path import (
    DEBUG,
    INFO,
    RejectLogThrottle,
    command_log,
    unavailable_reason,
)
from flapwing_rig.devices import VirtualRig
from flapwing_rig.protocol import MotorCommand, MotorMode

HELLO = VirtualRig().hello()


def test_a_device_with_a_watchdog_on_an_active_node_can_be_driven() -> None:
    assert HELLO.watchdog_ms > 0
    assert unavailable_reason(True, HELLO, True) == ''


@pytest.mark.parametrize(
    ('link_up', 'hello', 'active', 'reason'),
    [
        (False, HELLO, True, 'device_unavailable'),
        (True, None, True, 'device_unavailable'),
        (False, None, False, 'device_unavailable'),  # no device beats inactive
        (True, HELLO, False, 'inactive'),
        (True, dataclasses.replace(HELLO, watchdog_ms=0), True, 'no_device_watchdog'),
        (True, dataclasses.replace(HELLO, watchdog_ms=0), False, 'inactive'),
    ],
)
def test_why_the_node_cannot_drive(
    link_up: bool, hello: object, active: bool, reason: str
) -> None:
    assert unavailable_reason(link_up, hello, active) == reason  # type: ignore[arg-type]


STOP = MotorCommand(MotorMode.STOP)
VOLT = MotorCommand(MotorMode.VOLTAGE, 6.5, 20.0)
FREQ = MotorCommand(MotorMode.FREQUENCY, 4.25, 2.0)


def test_one_info_line_per_state_change() -> None:
    assert command_log(STOP, was_running=False, was_armed=False) == (
        INFO,
        'motor: STOP command: armed (the next command may start the motor)',
    )
    assert command_log(STOP, was_running=True, was_armed=True) == (
        INFO,
        'motor: STOP command: motor stopped',
    )
    assert command_log(STOP, was_running=False, was_armed=True) is None  # nothing changed
    assert command_log(VOLT, was_running=False, was_armed=True) == (
        INFO,
        'motor: started: VOLTAGE 6.5 V, ramp 20 V/s',
    )
    assert command_log(FREQ, was_running=False, was_armed=True) == (
        INFO,
        'motor: started: FREQUENCY 4.25 Hz, ramp 2 Hz/s',
    )


def test_set_point_changes_of_a_running_motor_are_debug() -> None:
    assert command_log(VOLT, was_running=True, was_armed=True) == (
        DEBUG,
        'motor: VOLTAGE 6.5 V, ramp 20 V/s',
    )
    assert command_log(FREQ, was_running=True, was_armed=True) == (
        DEBUG,
        'motor: FREQUENCY 4.25 Hz, ramp 2 Hz/s',
    )


def test_refusals_are_logged_once_per_reason_per_period() -> None:
    throttle = RejectLogThrottle(period_s=1.0)
    assert throttle.period_s == 1.0
    assert throttle.should_log('not_finite', 10.0)
    assert throttle.should_log('ramp_range', 10.01)  # another reason: its own line
    assert throttle.should_log('bad_mode', 10.02)
    assert not throttle.should_log('not_finite', 10.5)
    assert not throttle.should_log('not_finite', 10.999)
    assert throttle.should_log('not_finite', 11.0)  # a period later
    assert not throttle.should_log('ramp_range', 10.9)
    assert throttle.should_log('ramp_range', 11.01)
    assert RejectLogThrottle().should_log('x', 0.0)
    default = RejectLogThrottle()
    assert default.period_s == 1.0
