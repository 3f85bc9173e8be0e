"""Recorder throughput and loss (issue 7 target): 3 topics at 2 kHz + WingTwist at 640 Hz.

Two processes besides this one: a publisher (this file with ``--role publisher``) publishing
``WrenchStamped``, ``FlapState`` and ``Power`` at 2 kHz each and ``WingTwist`` (10 span
stations) at 640 Hz, every message carrying its sequence number in ``header.frame_id``, with
the graph's sample QoS (``flapwing_sim.ros_common.sample_qos``: reliable, depth 256); and the
``recorder`` started the way ``ros2 run`` does, with its defaults (MCAP, flush every 1 s with
fsync, queue depth 1000). After the publishing window the recorder gets SIGINT, the bag is read
back and the sequence numbers are checked: every published number must be in the bag.

Printed: published / recorded / lost / duplicated per topic, throughput, the recorder's CPU
(utime + stime from /proc/<pid>/stat over the publishing window, in cores) and, as baselines
measured in the same run, the publisher's CPU and the CPU per message of a bare
``BagWriter`` writing the same serialized messages in this process (so the ratio is the cost of
the ROS side of recording over the cost of writing).

Run (about duration + 15 s)::

    source scripts/env.sh && export ROS_DOMAIN_ID=77
    python benchmarks/recorder_throughput.py --duration 60

After a SIGKILL, ``recover`` returns every message older than the flush interval; that bound is
tested in tests/e2e/test_record_play.py (recorder process) and
tests/unit/rig/test_bag_recover.py (writer), and documented in docs/bags.md.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import subprocess
import sys
import tempfile
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

NAMESPACE = '/bench_rec'
# (topic, type, rate [Hz]) as in the target.
STREAMS = (
    ('wrench', 'geometry_msgs/msg/WrenchStamped', 2000.0),
    ('flap_state', 'flapwing_msgs/msg/FlapState', 2000.0),
    ('power', 'flapwing_msgs/msg/Power', 2000.0),
    ('twist', 'flapwing_msgs/msg/WingTwist', 640.0),
)
N_STATIONS = 10  # span stations of WingTwist (the simulator's default resolution)
_TICK = os.sysconf('SC_CLK_TCK')


def _proc_cpu_s(pid: int) -> float:
    """CPU time (utime + stime) of a process [s] (fields 14 and 15 of /proc/<pid>/stat)."""
    text = Path(f'/proc/{pid}/stat').read_text()
    fields = text[text.rindex(')') + 2 :].split()
    return (int(fields[11]) + int(fields[12])) / _TICK


# -- publisher role --------------------------------------------------------------------------


def run_publisher(duration_s: float, depth: int) -> int:
    """Publish the streams for ``duration_s`` once the recorder has subscribed to all of them."""
    import rclpy

    from flapwing_rig.tools.echo import message_class
    from flapwing_sim.ros_common import sample_qos

    rclpy.init()
    node = rclpy.create_node('bench_publisher', namespace=NAMESPACE)
    qos = sample_qos(depth)
    pubs, msgs, rates = [], [], []
    for name, msgtype, rate in STREAMS:
        cls = message_class(msgtype)
        pubs.append(node.create_publisher(cls, name, qos))
        msg = cls()
        if hasattr(msg, 'span_stations'):
            msg.span_stations = [0.05 * i for i in range(N_STATIONS)]
            msg.twist = [0.01 * i for i in range(N_STATIONS)]
            msg.twist_rate = [0.1 * i for i in range(N_STATIONS)]
            msg.angle_of_attack = [0.02 * i for i in range(N_STATIONS)]
        msgs.append(msg)
        rates.append(rate)
    deadline = time.monotonic() + 60.0
    while not all(p.get_subscription_count() for p in pubs):
        if time.monotonic() > deadline:
            print('ERROR recorder did not subscribe within 60 s', flush=True)
            return 1
        time.sleep(0.05)
    time.sleep(1.0)  # both sides matched
    sent = [0] * len(pubs)
    cpu0, t0 = time.process_time(), time.monotonic()
    print(f'START {t0}', flush=True)
    while True:
        elapsed = time.monotonic() - t0
        if elapsed >= duration_s:
            break
        for i, pub in enumerate(pubs):
            due = min(int(elapsed * rates[i]) + 1, int(duration_s * rates[i]))
            msg = msgs[i]
            while sent[i] < due:
                msg.header.frame_id = str(sent[i])
                sec, nsec = divmod(int(sent[i] * 1e9 / rates[i]), 1_000_000_000)
                msg.header.stamp.sec, msg.header.stamp.nanosec = sec, nsec
                pub.publish(msg)
                sent[i] += 1
        time.sleep(0.001)
    wall, cpu = time.monotonic() - t0, time.process_time() - cpu0
    report = {'sent': sent, 'wall_s': wall, 'cpu_s': cpu}
    print(f'DONE {json.dumps(report)}', flush=True)
    for pub in pubs:  # reliable: let the recorder acknowledge the tail
        pub.wait_for_all_acked(rclpy.duration.Duration(seconds=5.0))
    node.destroy_node()
    rclpy.try_shutdown()
    return 0


# -- analysis --------------------------------------------------------------------------------


def _frame_seq(data: bytes) -> int:
    """Sequence number from header.frame_id straight from the CDR bytes (Header comes first)."""
    n = int.from_bytes(data[12:16], 'little')
    return int(data[16 : 16 + n - 1])


def read_bag(bag: Path) -> tuple[dict[str, list[int]], list[tuple[str, str, int, bytes]], int]:
    """Sequence numbers per topic, all messages (for the baseline) and payload bytes."""
    from flapwing_rig.bags import open_reader

    seqs: dict[str, list[int]] = {}
    rows: list[tuple[str, str, int, bytes]] = []
    payload = 0
    with open_reader(bag) as reader:
        for conn, t_ns, raw in reader.messages():
            data = bytes(raw)
            seqs.setdefault(conn.topic, []).append(_frame_seq(data))
            rows.append((conn.topic, conn.msgtype, t_ns, data))
            payload += len(data)
    return seqs, rows, payload


def baseline_writer(rows: list[tuple[str, str, int, bytes]], out: Path) -> tuple[float, float]:
    """Write the same messages with a bare BagWriter (recorder defaults); (wall, cpu) [s]."""
    from flapwing_rig.bags import BagWriter, BagWriterOptions, make_qos

    topics = {topic: msgtype for topic, msgtype, _, _ in rows}
    cpu0, t0 = time.process_time(), time.perf_counter()
    with BagWriter(out, options=BagWriterOptions()) as bag:
        for topic, msgtype in topics.items():
            bag.add_topic(topic, msgtype, qos=[make_qos()])
        for topic, _, t_ns, data in rows:
            bag.write(topic, t_ns, data)
    return time.perf_counter() - t0, time.process_time() - cpu0


# -- orchestration ---------------------------------------------------------------------------


def run(duration_s: float, storage: str, depth: int, work: Path) -> int:
    """Start recorder and publisher, measure, analyse, print; 0 if nothing was lost."""
    from flapwing_rig.graph import resolve_executable

    if os.environ.get('ROS_AUTOMATIC_DISCOVERY_RANGE') != 'LOCALHOST':
        print('refusing to run: source scripts/env.sh (LOCALHOST discovery)', file=sys.stderr)
        return 2
    bag = work / 'bench_bag'
    topics = ','.join(f'{NAMESPACE}/{name}' for name, _, _ in STREAMS)
    rec_log = (work / 'recorder.log').open('w')
    rec = subprocess.Popen(
        [
            str(resolve_executable('flapwing_rig', 'recorder')),
            '--ros-args',
            '-p',
            f'topics:=[{topics}]',
            '-p',
            f'output:={bag}',
            '-p',
            f'storage:={storage}',
        ],
        stdout=rec_log,
        stderr=subprocess.STDOUT,
        env={**os.environ, 'PYTHONUNBUFFERED': '1'},
    )
    pub = subprocess.Popen(
        [
            sys.executable,
            __file__,
            *('--role', 'publisher', '--duration', str(duration_s), '--depth', str(depth)),
        ],
        stdout=subprocess.PIPE,
        text=True,
    )
    report: dict[str, Any] = {}
    rec_cpu0 = rec_wall0 = 0.0
    rec_cpu1 = rec_wall1 = 0.0
    assert pub.stdout is not None
    for line in pub.stdout:
        if line.startswith('START'):
            rec_cpu0, rec_wall0 = _proc_cpu_s(rec.pid), time.monotonic()
        elif line.startswith('DONE'):
            rec_cpu1, rec_wall1 = _proc_cpu_s(rec.pid), time.monotonic()
            report = json.loads(line.split(' ', 1)[1])
        elif line.startswith('ERROR'):
            print(line.strip(), file=sys.stderr)
    pub.wait()
    time.sleep(1.0)  # let the recorder take the tail
    rec_cpu_total = _proc_cpu_s(rec.pid)
    rec.send_signal(signal.SIGINT)
    rc = rec.wait(60)
    rec_log.close()
    if not report or rc != 0:
        print(f'run failed: publisher rc={pub.returncode}, recorder rc={rc}', file=sys.stderr)
        print((work / 'recorder.log').read_text(), file=sys.stderr)
        return 1

    t_read = time.perf_counter()
    seqs, rows, payload = read_bag(bag)
    t_read = time.perf_counter() - t_read
    base_wall, base_cpu = baseline_writer(rows, work / 'baseline_bag')

    sent = report['sent']
    wall = report['wall_s']
    print(f'recorder throughput: {duration_s:g} s, storage {storage}, publisher depth {depth}')
    print(
        f'{"topic":<26} {"rate Hz":>8} {"published":>10} {"recorded":>10} {"lost":>6} {"dup":>5}'
    )
    total_lost = total_rec = 0
    for (name, _, rate), n_sent in zip(STREAMS, sent, strict=True):
        got = seqs.get(f'{NAMESPACE}/{name}', [])
        unique = set(got)
        lost = len(set(range(n_sent)) - unique)
        dup = len(got) - len(unique)
        total_lost += lost
        total_rec += len(got)
        print(
            f'{NAMESPACE + "/" + name:<26} {rate:>8g} {n_sent:>10} {len(got):>10} '
            f'{lost:>6} {dup:>5}'
        )
    n_sent = sum(sent)
    rec_cores = (rec_cpu1 - rec_cpu0) / (rec_wall1 - rec_wall0)
    pub_cores = report['cpu_s'] / wall
    files = sorted(p.name for p in bag.iterdir())
    size = sum(p.stat().st_size for p in bag.iterdir())
    print(f'lost = 0: {total_lost == 0}  (lost {total_lost} of {n_sent})')
    print(
        f'throughput: {n_sent / wall:.0f} msg/s published, {total_rec / wall:.0f} msg/s recorded, '
        f'{payload / wall / 1e6:.2f} MB/s payload; bag {size / 1e6:.1f} MB in {files}'
    )
    print(
        f'recorder CPU: {rec_cores:.3f} cores over the publishing window '
        f'({rec_cpu1 - rec_cpu0:.1f} s CPU in {rec_wall1 - rec_wall0:.1f} s; '
        f'{rec_cpu_total:.1f} s CPU over its whole life incl. start-up)'
    )
    print(f'publisher CPU: {pub_cores:.3f} cores')
    rec_us = (rec_cpu1 - rec_cpu0) / max(total_rec, 1) * 1e6
    base_us = base_cpu / max(len(rows), 1) * 1e6
    print(
        f'baseline BagWriter (same {len(rows)} messages, this process): '
        f'{len(rows) / base_wall:.0f} msg/s, {base_us:.1f} us CPU/msg'
    )
    print(
        f'recorder CPU/msg: {rec_us:.1f} us -> '
        f'ratio recorder / bare writer = {rec_us / base_us:.2f}'
    )
    print(f'ratio recorder CPU / publisher CPU = {rec_cores / pub_cores:.2f}')
    print(f'(bag read back in {t_read:.1f} s)')
    print('recorder summary:')
    for line in (work / 'recorder.log').read_text().splitlines():
        if ']: bag ' in line or line.startswith('  /'):
            print('  ' + line.strip())
    return 0 if total_lost == 0 else 1


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point."""
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0] if __doc__ else None)
    p.add_argument('--duration', type=float, default=60.0, help='publishing time [s]')
    p.add_argument('--storage', choices=('mcap', 'sqlite3'), default='mcap')
    p.add_argument('--depth', type=int, default=256, help='publisher KEEP_LAST depth')
    p.add_argument('--keep', type=Path, help='keep the bags in this (new) directory')
    p.add_argument('--role', choices=('orchestrator', 'publisher'), default='orchestrator')
    args = p.parse_args(argv)
    if args.role == 'publisher':
        return run_publisher(args.duration, args.depth)
    if args.keep is not None:
        args.keep.mkdir(parents=True)
        return run(args.duration, args.storage, args.depth, args.keep)
    with tempfile.TemporaryDirectory(prefix='recorder_bench_') as tmp:
        return run(args.duration, args.storage, args.depth, Path(tmp))


if __name__ == '__main__':
    sys.exit(main())
