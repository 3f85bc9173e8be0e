"""``ros2`` verbs' message text and YAML arguments (rosidl_runtime_py's conventions)."""

from __future__ import annotations

import pytest
import yaml

from flapwing_rig.cli import msgfmt
from flapwing_rig.cli.bag import file_size_text, format_info
from flapwing_rig.cli.common import closest, split_ros_args


def _wrench() -> object:
    from geometry_msgs.msg import WrenchStamped

    m = WrenchStamped()
    m.header.stamp.sec, m.header.stamp.nanosec = 12, 500
    m.header.frame_id = 'base_link'
    m.wrench.force.x, m.wrench.force.z = 0.25, -1.0
    return m


def test_yaml_and_csv_text_of_a_message() -> None:
    m = _wrench()
    assert msgfmt.to_yaml(m) == (
        'header:\n  stamp:\n    sec: 12\n    nanosec: 500\n  frame_id: base_link\n'
        'wrench:\n  force:\n    x: 0.25\n    y: 0.0\n    z: -1.0\n'
        '  torque:\n    x: 0.0\n    y: 0.0\n    z: 0.0\n'
    )
    assert msgfmt.to_csv(m) == '12,500,base_link,0.25,0.0,-1.0,0.0,0.0,0.0'
    assert msgfmt.to_yaml(msgfmt.select_field(m, 'wrench.force')) == 'x: 0.25\ny: 0.0\nz: -1.0\n'
    assert msgfmt.to_yaml(msgfmt.select_field(m, 'wrench.force.z')) == '-1.0\n...\n'


def test_no_arr_and_truncation() -> None:
    from std_msgs.msg import Float64MultiArray

    m = Float64MultiArray()
    m.data = [1.0, 2.0, 3.0]
    text = msgfmt.to_yaml(m, no_arr=True)
    assert "dim: '<sequence type: std_msgs/msg/MultiArrayDimension, length: 0>'" in text
    assert "data: '<sequence type: double, length: 3>'" in text
    assert msgfmt.to_csv(m, no_arr=True).endswith(',<sequence type: double, length: 3>')
    assert msgfmt.to_csv(m, truncate_length=2).endswith('1.0,2.0,...')


def test_fill_message_from_yaml_values() -> None:
    from flapwing_msgs.msg import MotorCommand
    from geometry_msgs.msg import WrenchStamped

    m = msgfmt.fill_message(
        WrenchStamped(), yaml.safe_load('{header: {frame_id: x}, wrench: {force: {x: 1}}}')
    )
    assert m.header.frame_id == 'x'
    assert m.wrench.force.x == 1.0
    cmd = msgfmt.fill_message(MotorCommand(), yaml.safe_load('{mode: 2, value: 5}'))
    assert cmd.mode == 2
    assert cmd.value == 5.0


@pytest.mark.parametrize(
    ('values', 'match'),
    [
        (
            '{mod: 1}',
            (
                r"'mod' is not a field of flapwing_msgs/msg/MotorCommand; fields: header, "
                r'mode, value, ramp_rate \(closest: mode\)'
            ),
        ),
        ('{mode: abc}', r"field 'mode' \(uint8\): cannot take 'abc': expected an integer"),
        ('{value: true}', r"field 'value' \(double\): cannot take True: expected a number"),
        ('{header: 3}', r'header: expected a mapping of fields \(stamp, frame_id\)'),
        ('{mode: 300}', r"field 'mode' \(uint8\): cannot take 300: out of the uint8 range 0..255"),
        ('[1, 2]', r'expected a mapping of fields'),
    ],
)
def test_values_that_do_not_fit_are_refused_naming_the_field(values: str, match: str) -> None:
    from flapwing_msgs.msg import MotorCommand

    with pytest.raises(msgfmt.FieldError, match=match):
        msgfmt.fill_message(MotorCommand(), yaml.safe_load(values))


def test_select_field_names_the_valid_fields() -> None:
    with pytest.raises(msgfmt.FieldError, match='fields: force, torque'):
        msgfmt.select_field(_wrench(), 'wrench.forc')


def test_ros_args_split_and_closest_names() -> None:
    assert split_ros_args(['topic', 'hz', '/a', '--ros-args', '-p', 'use_sim_time:=true']) == (
        ['topic', 'hz', '/a'],
        ['-p', 'use_sim_time:=true'],
    )
    assert split_ros_args(['a', '--ros-args', '-r', 'x:=y', '--', 'b']) == (
        ['a', 'b'],
        ['-r', 'x:=y'],
    )
    assert closest('/flapwing/rig/tar', ['/flapwing/rig/tare', '/x/y']) == (
        ' (closest: /flapwing/rig/tare)'
    )
    assert closest('rig', ['/flapwing/rig', '/flapwing/simulator']) == ' (closest: /flapwing/rig)'
    assert closest('zzz', ['/a']) == ''


def test_rosbag2_info_layout() -> None:
    from pathlib import Path

    from flapwing_rig.bags.info import BagSummary, TopicSummary

    assert [file_size_text(n) for n in (0, 1023, 1024, 1536 * 1024)] == [
        '0 B', '1023 B', '1.0 KiB', '1.5 MiB',
    ]  # fmt: skip
    t = TopicSummary('/a', 'std_msgs/msg/String', 3, 1.0, 1, 2, 0.5, 0.5, 1, 0)
    s = BagSummary(
        Path('b'), 'mcap', (('b_0.mcap', 2048), ('b_1.mcap', 10)), 2100, 5,
        1_586_406_456_763_032_325, 1_586_406_456_914_169_506, 3.0, (t, t),
    )  # fmt: skip
    lines = format_info(s, 'jazzy').split('\n')
    assert lines[0] == ''
    assert lines[1:5] == [
        'Files:             b_0.mcap',
        '                   b_1.mcap',
        'Bag size:          2.1 KiB',
        'Storage id:        mcap',
    ]
    assert lines[5] == 'ROS Distro:        jazzy'
    assert lines[6] == 'Duration:          0.151137181s'  # rosbag2's own end-to-end test value
    assert lines[7].startswith('Start:             ')
    assert lines[7].endswith(':36.763032325 (1586406456.763032325)')
    assert lines[9] == 'Messages:          5'
    row = 'Topic: /a | Type: std_msgs/msg/String | Count: 3 | Serialization Format: cdr'
    assert lines[10:12] == ['Topic information: ' + row, ' ' * 19 + row]
    assert lines[12:] == ['Service:           0', 'Service information: ']
