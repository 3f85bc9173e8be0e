"""The ``live`` node's delivery and CPU (issue 12): no client, one Foxglove client, the page.

Issue 12: "One client subscribed to the three ``sim/*`` sample topics at 640 Hz and
``rig/wrench`` at 2 kHz: at least 99 % of the samples delivered, the ``live`` node at most 25 %
of one core; with no client, under 2 %." And the bench page "updates at least 20 times a second".

Processes: a publisher (this file with ``--role publisher``: ``sim/twist``, ``sim/wrench``,
``sim/power`` at 640 Hz and ``rig/wrench`` at 2 kHz, each message numbered in
``header.frame_id``, with the graph's sample QoS), and the ``live`` node started the way
``ros2 run`` starts it (free ports). This process is the client, in three windows of
``--window`` seconds each while the publisher runs:

1. no client connected;
2. one Foxglove protocol client (``websockets``) subscribed to the four sample channels: the
   sequence numbers received between the first and the last of the window must have no gaps;
3. the same client subscribed only to the bench page channel: page batches per second.

CPU is utime + stime of the live process from /proc over each window, in cores. The baseline,
measured in the same run, is the publisher's CPU for the same streams: the printed ratio is what
relaying costs next to producing the messages in Python.

Run (after ``source scripts/env.sh``; a private ROS_DOMAIN_ID)::

    export ROS_DOMAIN_ID=78 && python benchmarks/live_node.py --window 20
"""

from __future__ import annotations

import argparse
import asyncio
import itertools
import json
import os
import re
import struct
import subprocess
import sys
import tempfile
import time
from collections.abc import Sequence
from pathlib import Path

NAMESPACE = '/bench_live'
STREAMS = (
    ('sim/twist', 'flapwing_msgs/msg/WingTwist', 640.0),
    ('sim/wrench', 'geometry_msgs/msg/WrenchStamped', 640.0),
    ('sim/power', 'flapwing_msgs/msg/Power', 640.0),
    ('rig/wrench', 'geometry_msgs/msg/WrenchStamped', 2000.0),
)
N_STATIONS = 10
READY = re.compile(r'Foxglove WebSocket ws://127\.0\.0\.1:(\d+) bench page')
_TICK = os.sysconf('SC_CLK_TCK')


def _proc_cpu_s(pid: int) -> float:
    """CPU time (utime + stime) of a process [s] (fields 14 and 15 of /proc/<pid>/stat)."""
    text = Path(f'/proc/{pid}/stat').read_text()
    fields = text[text.rindex(')') + 2 :].split()
    return (int(fields[11]) + int(fields[12])) / _TICK


def run_publisher(duration_s: float) -> int:
    """Publish the streams for ``duration_s`` (numbered in header.frame_id)."""
    import rclpy

    from flapwing_rig.tools.echo import message_class
    from flapwing_sim.ros_common import sample_qos

    rclpy.init()
    node = rclpy.create_node('bench_publisher', namespace=NAMESPACE)
    pubs, msgs, rates = [], [], []
    for name, msgtype, rate in STREAMS:
        cls = message_class(msgtype)
        pubs.append(node.create_publisher(cls, name, sample_qos()))
        msg = cls()
        if hasattr(msg, 'span_stations'):
            msg.span_stations = [0.05 * i for i in range(N_STATIONS)]
            msg.twist = [0.01 * i for i in range(N_STATIONS)]
            msg.twist_rate = [0.1 * i for i in range(N_STATIONS)]
            msg.angle_of_attack = [0.02 * i for i in range(N_STATIONS)]
        msgs.append(msg)
        rates.append(rate)
    sent = [0] * len(pubs)
    cpu0, t0 = time.process_time(), time.monotonic()
    print(f'START {t0}', flush=True)
    while True:
        elapsed = time.monotonic() - t0
        if elapsed >= duration_s:
            break
        for i, pub in enumerate(pubs):
            due = int(elapsed * rates[i]) + 1
            msg = msgs[i]
            while sent[i] < due:
                msg.header.frame_id = str(sent[i])
                sec, nsec = divmod(int(sent[i] * 1e9 / rates[i]), 1_000_000_000)
                msg.header.stamp.sec, msg.header.stamp.nanosec = sec, nsec
                pub.publish(msg)
                sent[i] += 1
        time.sleep(0.001)
    wall, cpu = time.monotonic() - t0, time.process_time() - cpu0
    print(f'DONE {json.dumps({"sent": sent, "wall_s": wall, "cpu_s": cpu})}', flush=True)
    node.destroy_node()
    rclpy.try_shutdown()
    return 0


def _frame_seq(data: bytes) -> int:
    """Sequence number from header.frame_id straight from the CDR bytes (Header comes first)."""
    n = int.from_bytes(data[12:16], 'little')
    return int(data[16 : 16 + n - 1])


async def _client(port: int, window_s: float, live_pid: int) -> dict[str, object]:
    """Windows 2 and 3 (see the module docstring); returns the measurements."""
    import websockets

    out: dict[str, object] = {}
    uri = f'ws://127.0.0.1:{port}'
    subprotocols = ['foxglove.sdk.v1', 'foxglove.websocket.v1']
    async with websockets.connect(uri, subprotocols=subprotocols, max_size=None) as ws:
        channels: dict[str, int] = {}
        wanted = [f'{NAMESPACE}/{name}' for name, _, _ in STREAMS]
        page = f'{NAMESPACE}/live/page'
        deadline = time.monotonic() + 30.0
        while not {*wanted, page} <= set(channels) and time.monotonic() < deadline:
            try:
                msg = await asyncio.wait_for(ws.recv(), 0.5)
            except TimeoutError:
                continue
            if isinstance(msg, str) and json.loads(msg)['op'] == 'advertise':
                channels.update({c['topic']: c['id'] for c in json.loads(msg)['channels']})
        subs = [{'id': i, 'channelId': channels[t]} for i, t in enumerate(wanted)]
        await ws.send(json.dumps({'op': 'subscribe', 'subscriptions': subs}))
        seqs: list[list[int]] = [[] for _ in wanted]
        settle_end = time.monotonic() + 2.0
        t_end = settle_end + window_s
        cpu0 = wall0 = 0.0
        while True:
            msg = await ws.recv()
            now = time.monotonic()
            if cpu0 == 0.0 and now >= settle_end:
                cpu0, wall0 = _proc_cpu_s(live_pid), now
            if now >= t_end:
                break
            if isinstance(msg, bytes) and msg[0] == 1 and now >= settle_end:
                sub = struct.unpack_from('<I', msg, 1)[0]
                seqs[sub].append(_frame_seq(msg[13:]))
        out['client_cores'] = (_proc_cpu_s(live_pid) - cpu0) / (time.monotonic() - wall0)
        delivered = []
        for name, got in zip(wanted, seqs, strict=True):
            span = max(got) - min(got) + 1 if got else 0
            delivered.append((name, len(set(got)), span))
        out['delivered'] = delivered
        out['window_s'] = time.monotonic() - wall0
        await ws.send(json.dumps({'op': 'unsubscribe', 'subscriptionIds': list(range(len(subs)))}))
        await ws.send(
            json.dumps(
                {'op': 'subscribe', 'subscriptions': [{'id': 99, 'channelId': channels[page]}]}
            )
        )
        batches = 0
        stamps: list[float] = []
        settle_end = time.monotonic() + 2.0
        t_end = settle_end + window_s
        cpu0 = wall0 = 0.0
        while True:
            msg = await ws.recv()
            now = time.monotonic()
            if cpu0 == 0.0 and now >= settle_end:
                cpu0, wall0 = _proc_cpu_s(live_pid), now
            if now >= t_end:
                break
            if (
                isinstance(msg, bytes)
                and msg[0] == 1
                and struct.unpack_from('<I', msg, 1)[0] == 99
            ):
                if now >= settle_end:
                    batches += 1
                stamps.append(float(json.loads(msg[13:])['t']))
        wall = time.monotonic() - wall0
        gaps = [b - a for a, b in itertools.pairwise(stamps)]
        out['page_max_gap_s'] = max(gaps) if gaps else float('nan')
        out['page_cores'] = (_proc_cpu_s(live_pid) - cpu0) / wall
        out['page_batches_per_s'] = batches / wall
    return out


def run(window_s: float, work: Path) -> int:
    """Orchestrate the publisher, the live node and the three windows; print the results."""
    total = 3 * window_s + 20.0
    env = {**os.environ, 'PYTHONUNBUFFERED': '1'}
    if env.get('ROS_AUTOMATIC_DISCOVERY_RANGE') != 'LOCALHOST':
        print('refusing to run without ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST', file=sys.stderr)
        return 2
    from ament_index_python.packages import get_package_prefix

    exe = Path(get_package_prefix('flapwing_rig')) / 'lib' / 'flapwing_rig' / 'live'
    live_log = (work / 'live.log').open('w')
    live = subprocess.Popen(
        [
            str(exe),
            '--ros-args',
            '-r',
            f'__ns:={NAMESPACE}',
            '-p',
            'port:=0',
            '-p',
            'http_port:=0',
        ],
        env=env,
        stdout=live_log,
        stderr=subprocess.STDOUT,
        text=True,
    )
    pub = subprocess.Popen(
        [sys.executable, __file__, '--role', 'publisher', '--duration', str(total)],
        env=env,
        stdout=subprocess.PIPE,
        text=True,
    )
    try:
        port = 0
        deadline = time.monotonic() + 60.0
        while not port and time.monotonic() < deadline:
            m = READY.search((work / 'live.log').read_text())
            port = int(m[1]) if m else 0
            time.sleep(0.1)
        assert pub.stdout is not None
        assert pub.stdout.readline().startswith('START')
        time.sleep(5.0)  # discovery: the node advertises the publisher's topics
        cpu0, wall0 = _proc_cpu_s(live.pid), time.monotonic()
        time.sleep(window_s)
        idle = (_proc_cpu_s(live.pid) - cpu0) / (time.monotonic() - wall0)
        res = asyncio.run(_client(port, window_s, live.pid))
        line = pub.stdout.readline()
        pub.wait(timeout=total + 60)
        report = json.loads(line.split(' ', 1)[1]) if line.startswith('DONE') else {}
    finally:
        for proc in (pub, live):
            if proc.poll() is None:
                proc.terminate()
                proc.wait(timeout=20)
        live_log.close()
    pub_cores = report['cpu_s'] / report['wall_s'] if report else float('nan')
    print(f'live node benchmark: windows of {window_s:g} s, namespace {NAMESPACE}')
    if report:
        rates = [n / report['wall_s'] for n in report['sent']]
        print(
            'published rates [Hz]: '
            + ', '.join(f'{name} {r:.0f}' for (name, _, _), r in zip(STREAMS, rates, strict=True))
        )
    worst = 1.0
    for name, got, span in res['delivered']:  # type: ignore[attr-defined]
        frac = got / span if span else 0.0
        worst = min(worst, frac)
        print(f'  {name:<24} delivered {got}/{span} ({frac:.2%}) in the client window')
    print(f'delivered >= 99 %: {worst >= 0.99} (worst {worst:.2%})')
    client = float(res['client_cores'])  # type: ignore[arg-type]
    page = float(res['page_cores'])  # type: ignore[arg-type]
    print(f'live CPU, no client:          {idle:.3f} cores (target < 0.02: {idle < 0.02})')
    print(f'live CPU, one client, 4 topics: {client:.3f} cores (target <= 0.25: {client <= 0.25})')
    print(f'live CPU, bench page channel: {page:.3f} cores')
    batches = float(res['page_batches_per_s'])  # type: ignore[arg-type]
    print(
        f'page batches: {batches:.1f} /s (target >= 20: {batches >= 20}), longest gap '
        f'{float(res["page_max_gap_s"]) * 1e3:.0f} ms'
    )  # type: ignore[arg-type]
    print(f'baseline, publisher CPU for the same streams: {pub_cores:.3f} cores')
    print(f'ratio live (one client) / publisher = {client / pub_cores:.2f}')
    warnings = [
        ln for ln in (work / 'live.log').read_text().splitlines() if 'WARN' in ln or 'ERROR' in ln
    ]
    print(f'live node warnings/errors: {len(warnings)}')
    for ln in warnings[:10]:
        print('  ' + ln)
    return 0 if worst >= 0.99 else 1


def main(argv: Sequence[str] | None = None) -> int:
    """Command-line interface."""
    p = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
    p.add_argument('--window', type=float, default=20.0, help='length of each window [s]')
    p.add_argument(
        '--role', choices=('bench', 'publisher'), default='bench', help=argparse.SUPPRESS
    )
    p.add_argument('--duration', type=float, default=60.0, help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    if args.role == 'publisher':
        return run_publisher(args.duration)
    with tempfile.TemporaryDirectory(prefix='live_bench_') as tmp:
        return run(args.window, Path(tmp))


if __name__ == '__main__':
    sys.exit(main())
