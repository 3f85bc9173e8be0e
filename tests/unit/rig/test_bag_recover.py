"""Crash safety: SIGKILL a writing process, recover, and check what the stated bound promises.

Bound (docs/bags.md): a message whose write() returned at time t is on disk by
t + flush_interval_s + T_flush. So after a kill at T_kill every message written before
T_kill - flush_interval_s - T_flush is recovered, intact; nothing else (no garbage) appears.
"""

from __future__ import annotations

import itertools
import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from rosbags.highlevel import AnyReader
from rosbags.typesys import Stores, get_typestore

import flapwing_rig
from flapwing_rig.bags.errors import BagError
from flapwing_rig.bags.recover import BACKUP_SUFFIX, recover_bag
from flapwing_rig.bags.synth import message_differences, random_message
from flapwing_rig.bags.typestore import flapwing_typestore
from flapwing_rig.bags.writer import BagWriter, BagWriterOptions
from flapwing_rig.tools import recover as recover_tool

REPO = Path(__file__).resolve().parents[3]
MSG_DIR = REPO / 'src' / 'flapwing_msgs' / 'msg'
WING = 'flapwing_msgs/msg/WingTwist'
FLUSH_S = 0.2
# delta + T_flush allowance: handing a flush to the OS takes a few ms (a split's file close
# ~12 ms); the rest is headroom for a loaded 2-core CI machine scheduling the flusher late.
T_FLUSH_ALLOWANCE_S = 0.1

CHILD = """
import sys, time
import numpy as np
from flapwing_rig.bags.synth import random_message
from flapwing_rig.bags.typestore import flapwing_typestore
from flapwing_rig.bags.writer import BagWriter, BagWriterOptions
out, storage, flush, msg_dir = sys.argv[1], sys.argv[2], float(sys.argv[3]), sys.argv[4]
fsync = sys.argv[5] == 'fsync'
ts = flapwing_typestore(msg_dir)
opts = BagWriterOptions(storage=storage, flush_interval_s=flush, max_bag_duration_s=0.45,
                        fsync=fsync)
writer = BagWriter(out, options=opts, typestore=ts).open()
writer.add_topic('/wing', '{wing}')
# Every flush notes (wall time, newest log time whose write() had returned): the test checks
# the recovery against what was flushed, and measures how late the flusher was scheduled.
flog = open(out + '.flushes', 'w', buffering=1)
newest = [0]
orig_flush = writer._flush_locked
def flush_locked():
    orig_flush()
    flog.write(f'{time.time_ns()} {newest[0]}\\n')
writer._flush_locked = flush_locked
raws = [ts.serialize_cdr(random_message(ts, '{wing}', np.random.default_rng(i)), '{wing}')
        for i in range(4000)]
print('ready', flush=True)
period, t_next = 1e-3, time.monotonic()
for i, raw in enumerate(raws):
    t = time.time_ns()
    writer.write('/wing', t, raw)   # log time = when write() was called
    newest[0] = t
    t_next += period
    time.sleep(max(0.0, t_next - time.monotonic()))
print('ran out of messages', flush=True)
""".replace('{wing}', WING)


def _child_env() -> dict[str, str]:
    pkg_root = str(Path(flapwing_rig.__file__).resolve().parents[1])
    path = os.pathsep.join([pkg_root, os.environ.get('PYTHONPATH', '')])
    return {**os.environ, 'PYTHONPATH': path}


@pytest.mark.parametrize(
    ('storage', 'fsync', 'kill_after_s'),
    [
        # Different phases of the flush and split periods. MCAP fsyncs outside the writer's
        # lock, so its kill bound does not depend on the disk. A sqlite3 commit fsyncs inside
        # (up to ~50 ms on this VM's disk); fsync only matters for a power loss, which a test
        # cannot produce, so the sqlite3 case runs without it to time the kill bound alone.
        ('mcap', 'fsync', 1.13),
        ('sqlite3', 'nofsync', 0.87),
    ],
)
def test_sigkill_loses_at_most_the_flush_interval(
    tmp_path: Path, storage: str, fsync: str, kill_after_s: float
) -> None:
    bag = tmp_path / 'killed'
    child = subprocess.Popen(
        [sys.executable, '-c', CHILD, str(bag), storage, str(FLUSH_S), str(MSG_DIR), fsync],
        stdout=subprocess.PIPE,
        env=_child_env(),
    )
    try:
        assert child.stdout is not None
        assert child.stdout.readline().strip() == b'ready'
        time.sleep(kill_after_s)
        t_kill = time.time_ns()
        os.kill(child.pid, signal.SIGKILL)
    finally:
        child.kill()
        child.wait()
    assert not (bag / 'metadata.yaml').exists()  # what a killed rosbags writer leaves

    report = recover_bag(bag)
    ts = flapwing_typestore(MSG_DIR)
    with AnyReader([bag]) as reader:
        got = [(t, reader.deserialize(d, c.msgtype)) for c, t, d in reader.messages()]
    assert report.message_count == len(got) == report.topic_counts['/wing']
    # Every recovered message is intact and they are exactly messages 0..n-1 in order.
    for i, (_, msg) in enumerate(got):
        expected = random_message(ts, WING, np.random.default_rng(i))
        assert message_differences(expected, msg, ts, WING) == [], i
    times = np.array([t for t, _ in got])
    assert np.all(np.diff(times) > 0)
    # What was flushed is there: every message whose write() returned before the last flush
    # that completed before the kill (a condition, whatever the machine's load).
    flushes = [
        tuple(int(v) for v in line.split())
        for line in Path(f'{bag}.flushes').read_text().splitlines()
        if len(line.split()) == 2
    ]
    done = [(t, n) for t, n in flushes if t < t_kill]
    assert done, flushes
    assert times[-1] >= done[-1][1], (done[-1][1] - times[-1]) / 1e9
    # The bound: everything written before T_kill - flush - delta - T_flush is there, delta
    # being how late the flusher was scheduled (measured here from the flush times: on a loaded
    # 2-core machine it can exceed any fixed allowance).
    # (the last gap: from the last flush to the kill, when the next one was due but not run)
    gaps = [b[0] - a[0] for a, b in itertools.pairwise(done)] + [t_kill - done[-1][0]]
    late_s = max(0.0, (max(gaps, default=0) / 1e9) - FLUSH_S)
    oldest_allowed_loss = t_kill - round((FLUSH_S + late_s + T_FLUSH_ALLOWANCE_S) * 1e9)
    assert times[-1] >= oldest_allowed_loss, ((t_kill - times[-1]) / 1e9, late_s)
    assert times[-1] < t_kill
    assert len(report.files) >= 2  # closed file(s) plus the one that was open at the kill


def _bag_with_flush_points(tmp_path: Path) -> tuple[Path, list[tuple[int, int]], list[bytes]]:
    """A closed single-file MCAP bag, the (file size, messages) after each flush, the payloads."""
    ts = get_typestore(Stores.ROS2_JAZZY)
    bag = tmp_path / 'src_bag'
    raws = [
        bytes(ts.serialize_cdr(ts.types['std_msgs/msg/UInt64'](i), 'std_msgs/msg/UInt64'))
        for i in range(400)
    ]
    points: list[tuple[int, int]] = []
    opts = BagWriterOptions(flush_interval_s=3600.0)
    with BagWriter(bag, options=opts, typestore=ts) as writer:
        writer.add_topic('/s', 'std_msgs/msg/UInt64')
        for i, raw in enumerate(raws):
            writer.write('/s', 1_000_000 + i, raw)
            if i % 50 == 49:
                writer.flush()
                points.append(((bag / 'src_bag_0.mcap').stat().st_size, i + 1))
    return bag / 'src_bag_0.mcap', points, raws


@pytest.mark.parametrize('fraction', [0.0, 0.003, 0.11, 0.27, 0.5, 0.62, 0.86, 0.97, 0.999, 1.0])
def test_truncated_file_salvages_a_clean_prefix(tmp_path: Path, fraction: float) -> None:
    source, points, raws = _bag_with_flush_points(tmp_path)
    data = source.read_bytes()
    cut = int(len(data) * fraction)
    bag = tmp_path / 'cut'
    bag.mkdir()
    (bag / 'cut_0.mcap').write_bytes(data[:cut])
    report = recover_bag(bag, keep_originals=False)
    with AnyReader([bag]) as reader:
        got = [bytes(d) for _, _, d in reader.messages()]
    assert got == raws[: len(got)]  # a prefix, byte for byte: nothing invented, nothing torn
    flushed_before_cut = max((n for size, n in points if size <= cut), default=0)
    next_flush = min((n for size, n in points if size > cut), default=len(raws))
    assert flushed_before_cut <= len(got) <= next_flush
    assert report.message_count == len(got)
    # The original goes once rewritten; with nothing salvageable it is kept as evidence.
    assert bool(list(bag.glob(f'*{BACKUP_SUFFIX}'))) == (len(got) == 0)


def test_sqlite_abort_rolls_back_to_the_last_flush(tmp_path: Path) -> None:
    ts = get_typestore(Stores.ROS2_JAZZY)
    bag = tmp_path / 'sq'
    writer = BagWriter(
        bag, options=BagWriterOptions(storage='sqlite3', flush_interval_s=3600.0), typestore=ts
    ).open()
    writer.add_topic('/s', 'std_msgs/msg/UInt64')
    for i in range(30):
        writer.write(
            '/s',
            1000 + i,
            ts.serialize_cdr(ts.types['std_msgs/msg/UInt64'](i), 'std_msgs/msg/UInt64'),
        )
        if i == 19:
            writer.flush()
    writer.abort()  # uncommitted rows 20..29 roll back, the file stays in its staging directory
    assert (bag / 'sq_0' / 'sq_0.db3').is_file()
    report = recover_bag(bag)
    assert [f.path for f in report.files] == ['sq_0.db3']
    assert report.topic_counts == {'/s': 20}
    assert sorted(p.name for p in bag.iterdir()) == ['metadata.yaml', 'sq_0.db3']


def test_complete_bag_is_left_unchanged(tmp_path: Path) -> None:
    source, _, raws = _bag_with_flush_points(tmp_path)
    bag = source.parent
    before = {p.name: p.stat().st_mtime_ns for p in bag.iterdir()}
    report = recover_bag(bag)
    assert report.was_complete
    assert report.message_count == len(raws)
    assert {p.name: p.stat().st_mtime_ns for p in bag.iterdir()} == before


def test_recover_cli(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    source, _, raws = _bag_with_flush_points(tmp_path)
    bag = tmp_path / 'cli'
    bag.mkdir()
    shutil.copy(source, bag / 'cli_0.mcap')
    with source.open('rb') as f:  # drop the summary and footer as a kill would
        (bag / 'cli_0.mcap').write_bytes(f.read(source.stat().st_size * 3 // 4))
    assert recover_tool.main([str(bag), '--json']) == 0
    out = json.loads(capsys.readouterr().out)
    assert out['files'][0]['status'] == 'salvaged'
    assert 0 < out['topic_counts']['/s'] < len(raws)
    assert (bag / f'cli_0.mcap{BACKUP_SUFFIX}').is_file()
    assert recover_tool.main([str(bag)]) == 0
    assert 'already complete' in capsys.readouterr().out
    assert recover_tool.main([str(tmp_path / 'missing')]) == 1
    (tmp_path / 'empty').mkdir()
    with pytest.raises(BagError, match=r'no \.mcap or \.db3'):
        recover_bag(tmp_path / 'empty')
    with pytest.raises(SystemExit) as exc:
        recover_tool.main(['--help'])
    assert exc.value.code == 0
    assert 'metadata.yaml' in capsys.readouterr().out
