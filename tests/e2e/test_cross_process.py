"""Custom messages cross a process boundary; the subscriber is started the way `ros2 run` does."""

from __future__ import annotations

import json
import time
from typing import Any

from support import resolve_executable, ros2_run, stop


def test_resolve_matches_ament_index_layout() -> None:
    path = resolve_executable('flapwing_rig', 'echo')
    assert path.parts[-3:] == ('lib', 'flapwing_rig', 'echo')


def test_wing_twist_reaches_another_process(ros_context: Any) -> None:
    import rclpy
    from flapwing_msgs.msg import WingTwist

    echo = ros2_run(
        'flapwing_rig',
        'echo',
        '/fw_e2e/twist',
        '--type',
        'flapwing_msgs/msg/WingTwist',
        '--count',
        '1',
        '--json',
        '--timeout',
        '20',
    )
    node = rclpy.create_node('e2e_pub', context=ros_context)
    pub = node.create_publisher(WingTwist, '/fw_e2e/twist', 10)
    sent = WingTwist(flap_angle=0.25, flap_frequency=5.0, twist=[0.0, 0.1, 0.2])
    sent.header.frame_id = 'base_link'
    try:
        deadline = time.monotonic() + 20.0
        while echo.poll() is None and time.monotonic() < deadline:
            pub.publish(sent)
            time.sleep(0.05)
        out = stop(echo, timeout=5.0)
    finally:
        node.destroy_node()
    assert echo.returncode == 0, out
    line = next(ln for ln in out.splitlines() if ln.startswith('{'))
    got = json.loads(line)
    assert got['flap_angle'] == 0.25
    assert got['twist'] == [0.0, 0.1, 0.2]
    assert got['header']['frame_id'] == 'base_link'
