"""Compatibility: bags from BagWriter read back field for field by rosbags and mcap-ros2-support.

Both readers rebuild the types from the definitions embedded in the bag (no typestore, no ROS),
which is what makes a bag self-describing (docs/architecture.md, "Time, rates and data
integrity").
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from mcap_ros2.reader import read_ros2_messages
from rosbags.highlevel import AnyReader

from flapwing_rig.bags.qos import make_qos
from flapwing_rig.bags.synth import message_differences, random_message
from flapwing_rig.bags.typestore import FLAPWING_MSG_NAMES, flapwing_typestore
from flapwing_rig.bags.writer import BagWriter, BagWriterOptions

REPO = Path(__file__).resolve().parents[3]
TS = flapwing_typestore(REPO / 'src' / 'flapwing_msgs' / 'msg')
TYPES = [f'flapwing_msgs/msg/{n}' for n in FLAPWING_MSG_NAMES] + [
    'geometry_msgs/msg/WrenchStamped',
    'diagnostic_msgs/msg/DiagnosticArray',  # nested message sequences and strings
]
PER_TYPE = 25
T0 = 1_760_000_000_000_000_000


def topic_of(msgtype: str) -> str:
    return '/flapwing/' + msgtype.rsplit('/', 1)[1].lower()


def write_bag(path: Path, storage: str) -> dict[str, list[object]]:
    """Write PER_TYPE random messages of each type, interleaved, split into several files."""
    rng = np.random.default_rng(20250131)
    sent: dict[str, list[object]] = {t: [] for t in TYPES}
    opts = BagWriterOptions(storage=storage, max_bag_size=16 * 1024)
    with BagWriter(path, options=opts, typestore=TS) as writer:
        for t in TYPES:
            writer.add_topic(topic_of(t), t, qos=[make_qos(depth=50)])
        for i in range(PER_TYPE):
            for k, t in enumerate(TYPES):
                msg = random_message(TS, t, rng)
                sent[t].append(msg)
                writer.write(
                    topic_of(t), T0 + (i * len(TYPES) + k) * 1000, TS.serialize_cdr(msg, t)
                )
    return sent


@pytest.mark.parametrize('storage', ['mcap', 'sqlite3'])
def test_rosbags_reads_every_field_back(tmp_path: Path, storage: str) -> None:
    bag = tmp_path / f'compat_{storage}'
    sent = write_bag(bag, storage)
    assert len(list(bag.glob('compat_*_*.*'))) > 1  # the split path is exercised too
    got: dict[str, list[object]] = {t: [] for t in TYPES}
    with AnyReader([bag]) as reader:  # no default typestore: definitions come from the bag
        for conn, _, raw in reader.messages():
            got[conn.msgtype].append(reader.deserialize(raw, conn.msgtype))
    for t in TYPES:
        assert len(got[t]) == PER_TYPE, t
        for i, (exp, act) in enumerate(zip(sent[t], got[t], strict=True)):
            assert message_differences(exp, act, TS, t) == [], (t, i)


def test_mcap_ros2_reads_every_field_back(tmp_path: Path) -> None:
    bag = tmp_path / 'compat'
    sent = write_bag(bag, 'mcap')
    got: dict[str, list[object]] = {t: [] for t in TYPES}
    log_times: list[int] = []
    files = sorted(bag.glob('compat_*.mcap'), key=lambda p: int(p.stem.rsplit('_', 1)[1]))
    for f in files:
        for m in read_ros2_messages(str(f)):
            got[m.schema.name].append(m.ros_msg)
            log_times.append(m.log_time_ns)
            assert m.channel.topic == topic_of(m.schema.name)
    assert log_times == sorted(log_times)
    for t in TYPES:
        assert len(got[t]) == PER_TYPE, t
        for i, (exp, act) in enumerate(zip(sent[t], got[t], strict=True)):
            assert message_differences(exp, act, TS, t) == [], (t, i)


def test_differences_are_detected() -> None:
    # The comparison used above must be able to fail, field by field.
    rng = np.random.default_rng(3)
    msg = random_message(TS, 'flapwing_msgs/msg/WingTwist', rng)
    raw = TS.serialize_cdr(msg, 'flapwing_msgs/msg/WingTwist')
    other = TS.deserialize_cdr(raw, 'flapwing_msgs/msg/WingTwist')
    assert message_differences(msg, other, TS, 'flapwing_msgs/msg/WingTwist') == []
    other.twist = other.twist.copy()  # type: ignore[attr-defined]
    if other.twist.size == 0:  # type: ignore[attr-defined]
        other.twist = np.array([1.0])  # type: ignore[attr-defined]
    else:
        other.twist[0] = np.nextafter(other.twist[0], np.inf)  # type: ignore[attr-defined]
    other.header.frame_id += 'x'  # type: ignore[attr-defined]
    diffs = message_differences(msg, other, TS, 'flapwing_msgs/msg/WingTwist')
    assert any(d.startswith('twist') for d in diffs)
    assert any(d.startswith('header.frame_id') for d in diffs)
