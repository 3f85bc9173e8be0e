"""Every flapwing_msgs type publishes and arrives intact within one process."""

from __future__ import annotations

import math
from typing import Any

import pytest

from support import spin_until

MSG_TYPES = ['WingTwist', 'Power', 'FlapState', 'CycleMetrics', 'MotorCommand', 'ValidationReport']


def _filled(cls: Any) -> Any:
    """An instance with every numeric field set to a distinctive non-default value."""
    msg = cls()
    for i, (name, kind) in enumerate(msg.get_fields_and_field_types().items()):
        if kind == 'double':
            setattr(msg, name, 0.5 + i)
        elif kind.startswith('sequence<double'):
            setattr(msg, name, [0.25 * i, -1.0, 3.5])
        elif kind in {'uint8', 'uint32', 'uint64'}:
            setattr(msg, name, 1 + (i % 2))
        elif kind == 'boolean':
            setattr(msg, name, True)
        elif kind == 'string':
            setattr(msg, name, f'field {name}')
    if hasattr(msg, 'header'):
        msg.header.frame_id = 'base_link'
        msg.header.stamp.sec = 12
        msg.header.stamp.nanosec = 345
    return msg


@pytest.mark.parametrize('type_name', MSG_TYPES)
def test_custom_message_round_trip(type_name: str, ros_context: Any, executor: Any) -> None:
    import flapwing_msgs.msg
    import rclpy

    cls = getattr(flapwing_msgs.msg, type_name)
    node = rclpy.create_node('msg_probe', context=ros_context)
    executor.add_node(node)
    got: list[Any] = []
    node.create_subscription(cls, 'probe', got.append, 10)
    pub = node.create_publisher(cls, 'probe', 10)
    sent = _filled(cls)

    def published() -> bool:
        if not got:
            pub.publish(sent)
        return bool(got)

    assert spin_until(executor, published, timeout=5.0)
    assert got[0] == sent


def test_motor_command_constants() -> None:
    from flapwing_msgs.msg import MotorCommand

    assert (MotorCommand.STOP, MotorCommand.VOLTAGE, MotorCommand.FREQUENCY) == (0, 1, 2)


def test_power_fields_accept_nan() -> None:
    from flapwing_msgs.msg import Power

    msg = Power(electrical=math.nan)
    assert math.isnan(msg.electrical)
