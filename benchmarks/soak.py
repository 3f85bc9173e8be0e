"""Soak: the demo's graph for N minutes, sampled once a minute (issue 32, item 1).

The graph is ``launch/bench.launch.yaml`` as ``make demo`` runs it (scripts/demo.py): the live
node, the virtual rig (``--mcu``: the rig firmware on the emulated chip) behind a pty, the rig
node, the simulator following the rig, the estimator, the recorder, and the ``freq_sweep``
programme stepping the frequency through 3-6 Hz and back for the whole run. For the soak the
recorder splits its files every ``--split`` seconds of log time (``max_bag_duration_s``) with
zstd chunk compression, and this process keeps one Foxglove client connected to the live node
(subscribed to the bench page channel, as the page is).

Every ``--interval`` seconds (60) it samples, per process (psutil): RSS [MB], CPU [% of one core]
over the interval, open file descriptors, threads; and from the graph: the rig's frames lost,
link losses and heartbeat max gap (its /diagnostics), and the p99 latency of ``sim/wrench``
(arrival in this process minus header stamp; this process takes its messages every 10 ms, which
adds up to 10 ms). At the end it reads the bag back and compares it with what this process
received, per topic, in 1-s bins of header stamp over the common window (the first and last
``EDGE_S`` excluded): a sample received here but not in the bag is *lost*. The receiver here is
an independent reliable subscriber, so "published" means "delivered to a second subscriber";
the count of samples the bag holds that this process missed is printed too.

Printed: a table per sample, then the least-squares slopes over the run after ``--warmup``
(RSS [MB/h], fds and threads [per h]), CPU of the first and the last third, and the last line::

    soak: <minutes> min, lost <n> of <published> samples, device losses <n>,
          max RSS slope <x> MB/h (<process>), CPU drift <y> %      (one line)

(CPU drift: the whole graph's CPU in the last third against the first third.) Files in
``--out``: ``soak_processes.csv`` (one row per sample and process), ``soak_graph.csv`` (one row
per sample), ``soak_topics.csv`` (received, recorded, lost per topic), ``soak.png`` (RSS and CPU
over time per process), ``graph.log`` (the processes' output) and the bag.

Run (machine idle, or the figures are pessimistic: CPU shares and latency grow with the load)::

    source scripts/env.sh && export ROS_DOMAIN_ID=83
    python benchmarks/soak.py --minutes 30
    python benchmarks/soak.py --minutes 480 --out /data/soak-8h   # 8 h: ~20 GB of bag with
                                                                  # zstd; put it on a big disk

An 8-hour run needs nothing else: the programme is generated for the whole run, the recorder
splits every ``--split`` s, and the bag check at the end reads the bag once (about 1 min per
10 M messages here). ``--minutes 2 --interval 10`` is the CI smoke (tests/e2e/test_soak.py).
"""

from __future__ import annotations

import argparse
import asyncio
import collections
import csv
import json
import math
import os
import statistics
import sys
import threading
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import psutil

REPO = Path(__file__).resolve().parents[1]
NS = '/flapwing'
# Topics compared between this process's receiver and the bag: every sample and cycle stream
# (unique header stamps). Relative to the namespace.
SAMPLE_TOPICS = (
    ('sim/wrench', 'geometry_msgs/msg/WrenchStamped'),
    ('sim/twist', 'flapwing_msgs/msg/WingTwist'),
    ('sim/power', 'flapwing_msgs/msg/Power'),
    ('sim/cycle', 'flapwing_msgs/msg/CycleMetrics'),
    ('rig/wrench', 'geometry_msgs/msg/WrenchStamped'),
    ('rig/flap_state', 'flapwing_msgs/msg/FlapState'),
    ('rig/power', 'flapwing_msgs/msg/Power'),
    ('rig/cycle', 'flapwing_msgs/msg/CycleMetrics'),
)
LATENCY_TOPIC = 'sim/wrench'
# KEEP_LAST depth of this process's subscriptions: 2 s at 2 kHz, as the recorder's.
RECEIVER_DEPTH = 4000
# Seconds of header stamp excluded at both ends of the comparison (start-up and shutdown of
# the two receivers do not coincide).
EDGE_S = 5
POLL_S = 0.01
# The programme: up and down through these [Hz], a dwell of DWELL_CYCLES settled cycles each.
PROGRAMME_HZ = (3.0, 4.0, 5.0, 6.0, 5.0, 4.0)
DWELL_CYCLES = 12
# A step takes at least the ramp (2 Hz/s) and the dwell; generate more steps than can run.
MIN_STEP_S = 2.5


def build_parser() -> argparse.ArgumentParser:
    """Command line."""
    p = argparse.ArgumentParser(description=__doc__.split('\n\n', 1)[0])
    p.add_argument('--minutes', type=float, default=30.0, help='length of the run [min] (30)')
    p.add_argument(
        '--interval', type=float, default=60.0, help='sampling period [s] (60: once a minute)'
    )
    p.add_argument(
        '--warmup',
        type=float,
        default=None,
        help='excluded from the slopes [min] (10 %% of the run, at least one sample)',
    )
    p.add_argument('--split', type=float, default=60.0, help='recorder file split [s] (60)')
    p.add_argument('--mcu', action='store_true', help='the rig firmware on the emulated chip')
    p.add_argument('--out', type=Path, default=None, help='output folder (out/soak-<time>)')
    p.add_argument('--no-plot', action='store_true', help='skip soak.png')
    return p


# ------------------------------------------------------------------------------ the graph
def graph_specs(args: argparse.Namespace, out: Path) -> list[Any]:
    """The demo's launch file with a programme for the whole run and a splitting recorder."""
    import dataclasses

    from ament_index_python.packages import get_package_share_directory

    from flapwing_rig.launch_file import read_launch

    share = Path(get_package_share_directory('flapwing_rig'))
    steps = math.ceil(args.minutes * 60.0 / MIN_STEP_S) + len(PROGRAMME_HZ)
    freqs = ','.join(f'{PROGRAMME_HZ[i % len(PROGRAMME_HZ)]:g}' for i in range(steps))
    values = {
        'namespace': NS,
        'rig_source': f'--bench {share / "config" / "virtual_bench.yaml"}',
        'tty': str(out / 'rig.tty'),
        'bag': str(out / 'bag'),
        'compression': 'zstd',
        'watchdog_s': '0.5',
        'live_port': '0',
        'live_http_port': '0',
        'programme': 'true',
        'frequencies': freqs,
        'dwell_cycles': str(DWELL_CYCLES),
        'sweep_json': str(out / 'sweep.json'),
        'use_mcu': 'true' if args.mcu else 'false',
        # A crashed simulator, estimator, recorder or live node is restarted (as ROS 2 launch's
        # respawn, bounded): the soak goes on and counts it (the summary lists every restart).
        'respawn': 'true',
    }
    if args.mcu:  # as scripts/demo.py --mcu
        values |= {
            'mcu_events': str(out / 'emulated_mcu.jsonl'),
            'mcu_realtime_priority': '20',
            'mcu_nice': '-10',
            'rig_nice': '-5',
            'sample_queue_depth': '4096',
        }
    specs = read_launch(share / 'launch' / 'bench.launch.yaml', values).specs
    out_specs = []
    for spec in specs:
        if spec.name == 'recorder':
            spec = dataclasses.replace(
                spec, parameters={**spec.parameters, 'max_bag_duration_s': float(args.split)}
            )
        out_specs.append(spec)
    return out_specs


# ------------------------------------------------------------------------------ receiver
@dataclass
class TopicCount:
    """What this process received of one topic, binned by header stamp (1 s)."""

    name: str
    received: int = 0
    bins: collections.Counter[int] = field(default_factory=collections.Counter)


class Receiver:
    """Raw subscriptions taken every POLL_S in a thread; the /diagnostics of the rig node."""

    def __init__(self, ctx: Any) -> None:
        import rclpy
        from diagnostic_msgs.msg import DiagnosticArray
        from rclpy.executors import SingleThreadedExecutor

        from flapwing_rig.tools.echo import message_class
        from flapwing_sim.ros_common import make_taker, sample_qos

        self.node = rclpy.create_node('soak_receiver', namespace=NS, context=ctx)
        self._raw = rclpy.create_node(
            'soak_raw', namespace=NS, context=ctx, start_parameter_services=False
        )
        self.counts = {rel: TopicCount(f'{NS}/{rel}') for rel, _ in SAMPLE_TOPICS}
        self._takers = []
        for rel, msgtype in SAMPLE_TOPICS:
            sub = self._raw.create_subscription(
                message_class(msgtype), rel, lambda _m: None, sample_qos(RECEIVER_DEPTH), raw=True
            )
            take = make_taker(sub)
            assert take is not None, 'this rclpy cannot take messages: soak needs take_message'
            self._takers.append((rel, take))
        self.lock = threading.Lock()
        self.latency_ms: list[float] = []
        self.rig_diag: dict[str, str] = {}
        self.motor_diag: dict[str, str] = {}
        rig_prefix = f'{NS}/rig: '

        def on_diag(msg: Any) -> None:
            for st in msg.status:
                if st.name == rig_prefix + 'device':
                    self.rig_diag = {kv.key: kv.value for kv in st.values}
                elif st.name == rig_prefix + 'motor':
                    self.motor_diag = {kv.key: kv.value for kv in st.values}

        self.node.create_subscription(DiagnosticArray, '/diagnostics', on_diag, 50)
        self._executor = SingleThreadedExecutor(context=ctx)
        self._executor.add_node(self.node)
        self._stop = threading.Event()
        self._threads = [
            threading.Thread(target=self._poll, name='soak-take', daemon=True),
            threading.Thread(target=self._spin, name='soak-spin', daemon=True),
        ]
        for t in self._threads:
            t.start()

    def _poll(self) -> None:
        from flapwing_rig.live_relay import header_stamp_s

        while not self._stop.wait(POLL_S):
            for rel, take in self._takers:
                c = self.counts[rel]
                lat = rel == LATENCY_TOPIC
                while True:
                    data = take()
                    if data is None:
                        break
                    stamp = header_stamp_s(data)
                    c.received += 1
                    c.bins[int(stamp)] += 1
                    if lat:
                        ms = (time.time() - stamp) * 1e3
                        with self.lock:
                            self.latency_ms.append(ms)

    def _spin(self) -> None:
        while not self._stop.is_set():
            self._executor.spin_once(timeout_sec=0.1)

    def take_latencies(self) -> list[float]:
        """The sim/wrench latencies [ms] since the last call."""
        with self.lock:
            out, self.latency_ms = self.latency_ms, []
        return out

    def close(self) -> None:
        """Stop the threads and destroy the nodes."""
        self._stop.set()
        for t in self._threads:
            t.join(timeout=5.0)
        self._executor.remove_node(self.node)
        self.node.destroy_node()
        self._raw.destroy_node()
        self._executor.shutdown(timeout_sec=1.0)


class LiveClient:
    """One Foxglove WebSocket client of the live node, subscribed to the bench page channel."""

    def __init__(self, port: int) -> None:
        self.port = port
        self.batches = 0
        self.error = ''
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name='soak-live', daemon=True)
        self._thread.start()

    def _run(self) -> None:
        try:
            asyncio.run(self._session())
        except Exception as err:  # reported in the summary, not fatal
            self.error = f'{type(err).__name__}: {err}'

    async def _session(self) -> None:
        import websockets

        uri = f'ws://127.0.0.1:{self.port}'
        protocols = ['foxglove.sdk.v1', 'foxglove.websocket.v1']
        async with websockets.connect(uri, subprotocols=protocols, max_size=None) as ws:
            page = None
            while not self._stop.is_set():
                try:
                    msg = await asyncio.wait_for(ws.recv(), 0.5)
                except TimeoutError:
                    continue
                if isinstance(msg, str):
                    j = json.loads(msg)
                    if j.get('op') == 'advertise' and page is None:
                        for ch in j['channels']:
                            if ch['topic'] == f'{NS}/live/page':
                                page = ch['id']
                                subs = [{'id': 1, 'channelId': page}]
                                sub = {'op': 'subscribe', 'subscriptions': subs}
                                await ws.send(json.dumps(sub))
                    elif 'Unknown channel ID' in msg and page is not None:
                        await asyncio.sleep(0.2)  # the SDK's advertise race (docs/live.md)
                        await ws.send(json.dumps(sub))
                elif msg[0] == 1:
                    self.batches += 1

    def close(self) -> None:
        """Disconnect."""
        self._stop.set()
        self._thread.join(timeout=5.0)


# ------------------------------------------------------------------------------ sampling
@dataclass
class ProcSample:
    """One process at one sample."""

    t_min: float
    name: str
    rss_mb: float
    cpu_pct: float
    fds: int
    threads: int


def _tree(pid: int) -> list[psutil.Process]:
    try:
        p = psutil.Process(pid)
        # With its children (simavr under the emulated chip); not for this process, whose
        # children are the graph.
        return [p] if pid == os.getpid() else [p, *p.children(recursive=True)]
    except psutil.Error:
        return []


def sample_processes(
    pids: dict[str, int], last: dict[tuple[str, int], tuple[float, float]], t_min: float
) -> list[ProcSample]:
    """RSS, CPU over the last interval, fds and threads of every process (with children)."""
    out = []
    now = time.monotonic()
    for name, pid in pids.items():
        procs = _tree(pid)
        rss = cpu = 0.0
        fds = threads = 0
        for p in procs:
            try:
                with p.oneshot():
                    rss += p.memory_info().rss
                    ct = p.cpu_times()
                    cpu += ct.user + ct.system
                    fds += p.num_fds()
                    threads += p.num_threads()
            except psutil.Error:
                continue
        t0, c0 = last.get((name, pid), (now, cpu))  # a restarted process starts again
        pct = 100.0 * (cpu - c0) / (now - t0) if now > t0 else math.nan
        last[(name, pid)] = (now, cpu)
        out.append(ProcSample(t_min, name, rss / 1e6, pct, fds, threads))
    return out


def trips_text(motor: dict[str, str]) -> str:
    """The rig's non-zero trip counters (its motor status), e.g. 'no_ack=2'."""
    trips = [f'{k[6:]}={v}' for k, v in sorted(motor.items()) if k.startswith('trips.')]
    return ' '.join(t for t in trips if not t.endswith('=0')) or 'none'


def slope_per_hour(t_min: Sequence[float], y: Sequence[float]) -> float:
    """Least-squares slope of y against time, per hour (nan with fewer than 2 points)."""
    if len(t_min) < 2 or max(t_min) == min(t_min):
        return math.nan
    return float(np.polyfit(np.asarray(t_min) / 60.0, np.asarray(y, dtype=float), 1)[0])


# ------------------------------------------------------------------------------ bag check
def bag_bins(bag: Path) -> dict[str, collections.Counter[int]]:
    """Header-stamp bins (1 s) of the compared topics in the bag."""
    from flapwing_rig.live_relay import header_stamp_s
    from flapwing_sim.bagio import open_reader

    wanted = {f'{NS}/{rel}' for rel, _ in SAMPLE_TOPICS}
    bins: dict[str, collections.Counter[int]] = {n: collections.Counter() for n in wanted}
    with open_reader(bag) as reader:
        conns = [c for c in reader.connections if c.topic in wanted]
        for conn, _t, raw in reader.messages(connections=conns):
            bins[conn.topic][int(header_stamp_s(bytes(raw)))] += 1
    return bins


def compare(
    counts: dict[str, TopicCount], bag: dict[str, collections.Counter[int]], t_stop: float
) -> list[dict[str, Any]]:
    """Per topic: received here, recorded, lost (received, not in the bag), over the window."""
    rows = []
    for tc in counts.values():
        recorded = bag.get(tc.name, collections.Counter())
        both = [k for k in tc.bins if k in recorded]
        if not both:
            rows.append({'topic': tc.name, 'received': 0, 'recorded': 0, 'lost': 0,
                         'extra_in_bag': 0, 'window_s': 0})  # fmt: skip
            continue
        lo, hi = min(both) + EDGE_S, min(max(both), int(t_stop)) - EDGE_S
        keys = [k for k in set(tc.bins) | set(recorded) if lo <= k <= hi]
        rec = sum(recorded[k] for k in keys)
        got = sum(tc.bins[k] for k in keys)
        lost = sum(max(0, tc.bins[k] - recorded[k]) for k in keys)
        extra = sum(max(0, recorded[k] - tc.bins[k]) for k in keys)
        rows.append({'topic': tc.name, 'received': got, 'recorded': rec, 'lost': lost,
                     'extra_in_bag': extra, 'window_s': max(0, hi - lo + 1)})  # fmt: skip
    return rows


# ------------------------------------------------------------------------------ output
def write_csv(path: Path, rows: list[dict[str, Any]]) -> None:
    """Rows of dicts (same keys) as CSV."""
    if not rows:
        path.write_text('')
        return
    with path.open('w', newline='') as f:
        w = csv.DictWriter(f, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)


def plot(path: Path, samples: list[ProcSample]) -> None:
    """RSS and CPU over time, one line per process."""
    import matplotlib

    matplotlib.use('Agg')
    import matplotlib.pyplot as plt

    fig, (ax1, ax2) = plt.subplots(2, 1, figsize=(9, 7), sharex=True)
    for name in sorted({s.name for s in samples}):
        pts = [s for s in samples if s.name == name]
        ax1.plot([s.t_min for s in pts], [s.rss_mb for s in pts], label=name, marker='.')
        ax2.plot([s.t_min for s in pts], [s.cpu_pct for s in pts], label=name, marker='.')
    ax1.set_ylabel('RSS [MB]')
    ax2.set_ylabel('CPU [% of a core]')
    ax2.set_xlabel('time [min]')
    ax1.legend(fontsize=7, ncol=3)
    ax1.grid(alpha=0.3)
    ax2.grid(alpha=0.3)
    fig.suptitle('flapwing soak: per-process RSS and CPU')
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _row_text(s: ProcSample) -> str:
    return (f'{s.t_min:7.1f} {s.name:<13} {s.rss_mb:8.1f} {s.cpu_pct:7.1f} '
            f'{s.fds:5d} {s.threads:5d}')  # fmt: skip


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point; exit status 0 when the graph ran for the whole time."""
    args = build_parser().parse_args(argv)
    if os.environ.get('ROS_AUTOMATIC_DISCOVERY_RANGE') != 'LOCALHOST':
        print('soak: set ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST (source scripts/env.sh)',
              file=sys.stderr)  # fmt: skip
        return 2
    if not (args.minutes > 0 and args.interval > 0 and args.split >= 1):
        print('soak: --minutes and --interval must be > 0, --split >= 1 s', file=sys.stderr)
        return 2
    import re

    import rclpy

    from flapwing_rig.graph import GraphError, GraphRunner

    out = args.out or REPO / 'out' / time.strftime('soak-%Y%m%d-%H%M%S')
    out.mkdir(parents=True, exist_ok=False)
    warmup = args.warmup if args.warmup is not None else max(args.interval / 60, args.minutes / 10)
    ctx = rclpy.Context()
    rclpy.init(context=ctx)
    receiver = Receiver(ctx)
    live_port: list[int] = []
    port_re = re.compile(r'Foxglove WebSocket ws://[\d.]+:(\d+)')

    def on_line(name: str, line: str) -> None:
        if name == 'live' and not live_port:
            m = port_re.search(line)
            if m:
                live_port.append(int(m[1]))

    samples: list[ProcSample] = []
    graph_rows: list[dict[str, Any]] = []
    client: LiveClient | None = None
    state = 'not started'
    t_stop = time.time()
    with (out / 'graph.log').open('w') as log:
        runner = GraphRunner(graph_specs(args, out), namespace=NS, log=log, on_line=on_line)
        try:
            runner.start()
            t0 = time.monotonic()
            deadline = t0 + 30.0
            while not live_port and time.monotonic() < deadline:
                time.sleep(0.1)
            if live_port:
                client = LiveClient(live_port[0])
            pids = runner.pids()
            pids['soak'] = os.getpid()
            last: dict[tuple[str, int], tuple[float, float]] = {}
            sample_processes(pids, last, 0.0)  # CPU baseline
            receiver.take_latencies()
            print(f'soak: {args.minutes:g} min, a sample every {args.interval:g} s; out {out}')
            print(f'{"min":>7} {"process":<13} {"RSS MB":>8} {"CPU %":>7} {"fds":>5} {"thr":>5}')
            end = t0 + args.minutes * 60.0
            k = 0
            state = None
            while state is None:
                k += 1
                target = min(t0 + k * args.interval, end)
                while state is None and time.monotonic() < target:
                    state = runner.poll()
                    time.sleep(0.2)
                t_min = (time.monotonic() - t0) / 60.0
                pids = {**runner.pids(), 'soak': os.getpid()}  # new pids after a restart
                rows = sample_processes(pids, last, t_min)
                samples.extend(rows)
                for s in rows:
                    print(_row_text(s))
                lat = receiver.take_latencies()
                rig, motor = dict(receiver.rig_diag), dict(receiver.motor_diag)
                g = {
                    't_min': round(t_min, 3),
                    'sim_wrench_p99_ms': float(np.percentile(lat, 99)) if lat else math.nan,
                    'sim_wrench_samples': len(lat),
                    'rig_frames_lost': rig.get('frames_lost', ''),
                    'rig_losses': rig.get('losses', ''),
                    'heartbeat_max_gap_s': rig.get('heartbeat_max_gap_s', ''),
                    'trips': trips_text(motor),
                    'trip_reason': motor.get('trip_reason', ''),
                    'live_batches': client.batches if client else 0,
                    **{
                        f'received.{rel}': receiver.counts[rel].received
                        for rel, _ in SAMPLE_TOPICS
                    },
                }
                graph_rows.append(g)
                print(f'{t_min:7.1f} graph: sim/wrench p99 {g["sim_wrench_p99_ms"]:.1f} ms, '
                      f'rig frames lost {g["rig_frames_lost"]}, losses {g["rig_losses"]}, '
                      f'heartbeat max gap {g["heartbeat_max_gap_s"]} s, '
                      f'live batches {g["live_batches"]}', flush=True)  # fmt: skip
                if time.monotonic() >= end and state is None:
                    state = 'done'
        except GraphError as err:
            state = f'the graph did not start: {err}'
        finally:
            t_stop = time.time()
            if client is not None:
                client.close()
            codes = runner.stop(timeout_s=20.0)
            receiver.close()
            rclpy.try_shutdown(context=ctx)
    print(
        f'graph stopped ({state}); exit status: ' + ', '.join(f'{k}={v}' for k, v in codes.items())
    )
    restarts = [
        (time.strftime('%H:%M:%S', time.localtime(t)), name, rc) for t, name, rc in runner.respawns
    ]
    print(f'restarts: {restarts or "none"}')
    return finish(args, out, samples, graph_rows, receiver, client, state, t_stop, warmup)


def finish(
    args: argparse.Namespace,
    out: Path,
    samples: list[ProcSample],
    graph_rows: list[dict[str, Any]],
    receiver: Receiver,
    client: LiveClient | None,
    state: str | None,
    t_stop: float,
    warmup: float,
) -> int:
    """Read the bag back, print slopes and the summary line, write the files."""
    bag = out / 'bag'
    try:
        topics = compare(receiver.counts, bag_bins(bag), t_stop)
    except Exception as err:  # a broken bag is a result, reported
        print(f'soak: cannot read the bag {bag}: {err}', file=sys.stderr)
        topics = [{'topic': c.name, 'received': c.received, 'recorded': 0,
                   'lost': c.received, 'extra_in_bag': 0, 'window_s': 0}
                  for c in receiver.counts.values()]  # fmt: skip
    write_csv(out / 'soak_processes.csv', [s.__dict__ for s in samples])
    write_csv(out / 'soak_graph.csv', graph_rows)
    write_csv(out / 'soak_topics.csv', topics)
    if not args.no_plot and samples:
        plot(out / 'soak.png', samples)
    print('\nper topic (header-stamp window, received here vs recorded):')
    for r in topics:
        print(f'  {r["topic"]:<26} received {r["received"]:>9} recorded {r["recorded"]:>9} '
              f'lost {r["lost"]:>6} (in the bag, missed here: {r["extra_in_bag"]}) '
              f'over {r["window_s"]} s')  # fmt: skip
    names = sorted({s.name for s in samples})
    print(f'\nslopes after {warmup:.1f} min of warm-up (least squares):')
    print(f'  {"process":<13} {"RSS MB/h":>9} {"fds/h":>7} {"thr/h":>7} {"CPU % 1st/3":>11} '
          f'{"last/3":>7} {"mean CPU %":>10}')  # fmt: skip
    worst = ('-', -math.inf)
    thirds_first = thirds_last = 0.0
    total_t = max((s.t_min for s in samples), default=0.0)
    for name in names:
        pts = [s for s in samples if s.name == name and s.t_min > 0]
        late = [s for s in pts if s.t_min >= warmup] or pts
        rss_slope = slope_per_hour([s.t_min for s in late], [s.rss_mb for s in late])
        fd_slope = slope_per_hour([s.t_min for s in late], [s.fds for s in late])
        th_slope = slope_per_hour([s.t_min for s in late], [s.threads for s in late])
        first = [s.cpu_pct for s in pts if s.t_min <= total_t / 3] or [math.nan]
        last3 = [s.cpu_pct for s in pts if s.t_min >= 2 * total_t / 3] or [math.nan]
        mean_cpu = statistics.fmean(s.cpu_pct for s in pts) if pts else math.nan
        if name != 'soak':
            thirds_first += statistics.fmean(first)
            thirds_last += statistics.fmean(last3)
            if math.isfinite(rss_slope) and rss_slope > worst[1]:
                worst = (name, rss_slope)
        print(
            f'  {name:<13} {rss_slope:9.2f} {fd_slope:7.1f} {th_slope:7.1f} '
            f'{statistics.fmean(first):11.1f} {statistics.fmean(last3):7.1f} {mean_cpu:10.1f}'
        )
    drift = 100.0 * (thirds_last - thirds_first) / thirds_first if thirds_first else math.nan
    print(f'  whole graph (without this process): CPU {thirds_first:.1f} % -> {thirds_last:.1f} % '
          f'of a core (first -> last third)')  # fmt: skip
    if client is not None:
        print(
            f'live client: {client.batches} page batches'
            + (f' ({client.error})' if client.error else '')
        )
    lost = sum(int(r['lost']) for r in topics)
    published = sum(int(r['received']) for r in topics)
    last_graph = graph_rows[-1] if graph_rows else {}
    losses = last_graph.get('rig_losses', '') or '?'
    print(f'run state: {state}; rig frames lost {last_graph.get("rig_frames_lost", "?")}, '
          f'heartbeat max gap {last_graph.get("heartbeat_max_gap_s", "?")} s, '
          f'trips {last_graph.get("trips", "?")}')  # fmt: skip
    print(
        f'files: {out}/soak_processes.csv soak_graph.csv soak_topics.csv'
        + ('' if args.no_plot else ' soak.png')
    )
    print(
        f'soak: {args.minutes:g} min, lost {lost} of {published} samples, device losses '
        f'{losses}, max RSS slope {worst[1]:.2f} MB/h ({worst[0]}), CPU drift {drift:.1f} %'
    )
    return 0 if state == 'done' else 1


if __name__ == '__main__':
    sys.exit(main())
