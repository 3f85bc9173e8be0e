"""flapwing_sim.ros_common: the Fast DDS writer profile every flapwing executable loads."""

from __future__ import annotations

import os
import subprocess
import sys
import xml.etree.ElementTree as ET

from flapwing_sim.ros_common import PROFILE_ENV, use_writer_profile, writer_profile_path

NS = '{http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles}'


def test_writer_profile_sets_only_a_10_ms_nack_suppression() -> None:
    root = ET.parse(writer_profile_path()).getroot()
    writers = root.findall(f'{NS}profiles/{NS}data_writer')
    assert len(writers) == 1
    writer = writers[0]
    assert writer.get('is_default_profile') == 'true'
    # the profile changes nothing but the NACK suppression (the file says why)
    assert [child.tag for child in writer] == [f'{NS}times']
    times = writer.find(f'{NS}times')
    assert times is not None
    assert [child.tag for child in times] == [f'{NS}nackSupressionDuration']
    sec = times.findtext(f'{NS}nackSupressionDuration/{NS}sec')
    nanosec = times.findtext(f'{NS}nackSupressionDuration/{NS}nanosec')
    assert (int(sec or -1), int(nanosec or -1)) == (0, 10_000_000)


def test_use_writer_profile_names_ours_when_none_is_set() -> None:
    env: dict[str, str] = {'PATH': '/usr/bin'}
    path = use_writer_profile(env)
    assert path is not None
    assert path.is_file()
    assert env[PROFILE_ENV[0]] == str(path)


def test_use_writer_profile_keeps_the_users_profile_file() -> None:
    for name in PROFILE_ENV:
        env = {name: '/home/bench/my_profiles.xml'}
        assert use_writer_profile(env) is None
        assert env == {name: '/home/bench/my_profiles.xml'}


def test_fast_dds_loads_the_profile_without_complaint() -> None:
    """A participant and a reliable writer start with the profile, and Fast DDS reports no error.

    Fast DDS logs XML parse errors to stderr and then ignores the file, so stderr is checked.
    """
    code = (
        'from flapwing_sim.ros_common import use_writer_profile, sample_qos\n'
        'assert use_writer_profile() is not None\n'
        'import rclpy\n'
        'from std_msgs.msg import Float64\n'
        'rclpy.init()\n'
        "node = rclpy.create_node('profile_check')\n"
        "pub = node.create_publisher(Float64, 'profile_check', sample_qos())\n"
        'pub.publish(Float64(data=1.0))\n'
        'node.destroy_node()\n'
        'rclpy.shutdown()\n'
        "print('ok')\n"
    )
    env = {k: v for k, v in os.environ.items() if k not in PROFILE_ENV}
    env['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'LOCALHOST'
    proc = subprocess.run(
        [sys.executable, '-c', code], env=env, capture_output=True, text=True, timeout=60
    )
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.strip() == 'ok'
    assert 'XML' not in proc.stderr, proc.stderr
    assert 'rror' not in proc.stderr, proc.stderr
