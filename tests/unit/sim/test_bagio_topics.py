"""read_topics: column arrays per field, header stamps, subsets, windows, errors, speed."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from flapwing_rig.bags.typestore import flapwing_typestore
from flapwing_rig.bags.writer import BagWriter
from flapwing_sim.bagio import BagReadError, read_topics

REPO = Path(__file__).resolve().parents[3]
TS = flapwing_typestore(REPO / 'src' / 'flapwing_msgs' / 'msg')
T: dict[str, Any] = dict(TS.types)
T0 = 1_750_000_000_000_000_000
RATE_HZ = 640.0  # the simulator's sample rate at 5 Hz x 128 samples per cycle
STATIONS = np.linspace(0.0, 0.15, 9)  # [m] span stations


def header(t_ns: int, frame: str = 'body') -> object:
    return T['std_msgs/msg/Header'](
        T['builtin_interfaces/msg/Time'](t_ns // 10**9, t_ns % 10**9), frame
    )


def wrench(i: int, t_ns: int) -> object:
    v3 = T['geometry_msgs/msg/Vector3']
    w = T['geometry_msgs/msg/Wrench'](v3(np.sin(i / 10), 0.0, 2.0 + i), v3(-float(i), 0.0, 0.0))
    return T['geometry_msgs/msg/WrenchStamped'](header(t_ns), w)


def twist(i: int, t_ns: int, n_stations: int = len(STATIONS)) -> object:
    y = STATIONS[:n_stations]
    return T['flapwing_msgs/msg/WingTwist'](
        header(t_ns), 0.1 * i, 0.2, 5.0, 0.3, y, i * y, -y, y + 1.0
    )


def write_bag(path: Path, n: int, *, ragged: bool = False) -> None:
    dt = round(1e9 / RATE_HZ)
    with BagWriter(path, typestore=TS) as w:
        w.add_topic('/w', 'geometry_msgs/msg/WrenchStamped')
        w.add_topic('/t', 'flapwing_msgs/msg/WingTwist')
        w.add_topic('/p', 'flapwing_msgs/msg/Power')
        w.add_topic('/m', 'flapwing_msgs/msg/MotorCommand')
        w.add_topic('/none', 'flapwing_msgs/msg/Power')
        for i in range(n):
            stamp = T0 + i * dt
            log = stamp + 2_000_000  # received 2 ms after the stamp
            w.write(
                '/w', log, TS.serialize_cdr(wrench(i, stamp), 'geometry_msgs/msg/WrenchStamped')
            )
            k = (i % 3 + 7) if ragged else len(STATIONS)
            w.write(
                '/t', log + 1, TS.serialize_cdr(twist(i, stamp, k), 'flapwing_msgs/msg/WingTwist')
            )
            if i % 10 == 0:
                p = T['flapwing_msgs/msg/Power'](header(stamp), float(i), float('nan'), 12.0, 0.5)
                w.write('/p', log + 2, TS.serialize_cdr(p, 'flapwing_msgs/msg/Power'))
        cmd = T['flapwing_msgs/msg/MotorCommand'](header(T0), 2, 5.0, 0.0)
        w.write('/m', T0, TS.serialize_cdr(cmd, 'flapwing_msgs/msg/MotorCommand'))


def test_columns_stamps_and_dtypes(tmp_path: Path) -> None:
    bag = tmp_path / 'r'
    n = 200
    write_bag(bag, n)
    data = read_topics(bag)
    assert set(data) == {'/w', '/t', '/p', '/m', '/none'}
    dt = round(1e9 / RATE_HZ)
    w = data['/w']
    assert len(w) == n
    assert w.msgtype == 'geometry_msgs/msg/WrenchStamped'
    assert w.frame_id == 'body'
    np.testing.assert_array_equal(w.stamp_ns, T0 + dt * np.arange(n))
    np.testing.assert_array_equal(w.log_time_ns, w.stamp_ns + 2_000_000)
    # float64 seconds near 1.75e9 s resolve ~0.24 us (2^-22 s): the tolerance for stamp.
    np.testing.assert_allclose(w.stamp, w.stamp_ns / 1e9, rtol=0, atol=5e-7)
    np.testing.assert_array_equal(w['wrench.force.x'], np.sin(np.arange(n) / 10))
    np.testing.assert_array_equal(w['wrench.force.z'], 2.0 + np.arange(n))
    np.testing.assert_array_equal(w['wrench.torque.x'], -np.arange(n, dtype=float))
    assert w['wrench.force.x'].dtype == np.float64
    assert 'header.frame_id' not in w.fields
    t = data['/t']
    assert t['twist'].shape == (n, len(STATIONS))
    np.testing.assert_array_equal(t['twist'], np.arange(n)[:, None] * STATIONS[None, :])
    np.testing.assert_array_equal(t['flap_angle'], 0.1 * np.arange(n))
    p = data['/p']
    assert len(p) == n // 10
    assert np.all(np.isnan(p['electrical']))
    m = data['/m']
    assert m['mode'].dtype == np.uint8
    assert m['mode'][0] == 2  # MotorCommand.FREQUENCY
    empty = data['/none']
    assert len(empty) == 0
    assert empty['mechanical'].shape == (0,)
    assert empty.stamp.shape == (0,)


def test_subsets_windows_and_ragged_sequences(tmp_path: Path) -> None:
    bag = tmp_path / 'r'
    write_bag(bag, 30, ragged=True)
    dt = round(1e9 / RATE_HZ)
    start = T0 + 10 * dt + 2_000_000  # log time of message 10
    data = read_topics(
        bag, ['/t'], fields={'/t': ['twist']}, start_ns=start, stop_ns=start + 5 * dt
    )
    t = data['/t']
    assert list(data) == ['/t']
    assert list(t.fields) == ['twist']
    assert len(t) == 5
    assert t['twist'].dtype == object  # lengths 7, 8, 9 vary: one 1-D array per message
    assert [a.size for a in t['twist']] == [(i % 3) + 7 for i in range(10, 15)]
    with pytest.raises(KeyError, match='twist_rate'):
        t['twist_rate']


def test_errors_name_the_problem(tmp_path: Path) -> None:
    bag = tmp_path / 'r'
    write_bag(bag, 3)
    with pytest.raises(BagReadError, match='/nope'):
        read_topics(bag, ['/w', '/nope'])
    with pytest.raises(BagReadError, match='bogus'):
        read_topics(bag, ['/w'], fields={'/w': ['bogus']})
    with pytest.raises(BagReadError, match='cannot read bag'):
        read_topics(tmp_path / 'missing')


def test_a_validation_sized_bag_reads_whole(tmp_path: Path) -> None:
    # 10 s of the validation workload (2 topics at 640 Hz + power). How fast it reads is
    # measured by benchmarks/validate_speed.py (its 'read' lap), not here (rule 4: no timed tests).
    bag = tmp_path / 'big'
    n = int(10 * RATE_HZ)
    write_bag(bag, n)
    data = read_topics(bag, ['/w', '/t', '/p'])
    assert len(data['/w']) == len(data['/t']) == n
    assert np.all(np.diff(data['/w'].stamp_ns) > 0)


def test_bag_layer_imports_no_ros() -> None:
    # The offline tools must run on a machine without ROS: importing the bag layer and its
    # tools must not pull in rclpy (checked in a fresh interpreter).
    code = (
        'import sys, flapwing_rig.bags, flapwing_rig.tools.bag_info, flapwing_rig.tools.recover; '
        "print(sorted(m for m in sys.modules if m.split('.')[0] in {'rclpy', 'rosidl_parser'}))"
    )
    out = subprocess.run([sys.executable, '-c', code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == '[]'
