"""The simulator node at 10 Hz x 64 samples/cycle for 60 s: missed samples, rate, jitter, CPU.

Targets: issue 4 (zero missed samples, mean rate within 0.5 % of nominal, stamp jitter p99
under 2 ms with one wake-up per sample) and issue 13 (the node's CPU use at most 10 % of one
core). ``--publish-interval-ms`` sets the node's batching of wake-ups (default: the node's own
default, 20 ms; 0 = one wake-up per sample, the setting the jitter target is for); with
batching, a sample may arrive up to one interval late on purpose (its stamp stays exact), so
the latency check is p99 below interval + one sample period + 2 ms instead.

Two processes: the ``simulator`` (started as ``ros2 run`` starts it, namespace /bench) and this
script, whose node subscribes the three sample topics raw (the header stamp is read straight
from the CDR bytes, so the counting costs little) and /diagnostics. After a warm-up the window
of ``--duration`` seconds is measured:

* missed: per topic, samples expected from the stamps (first to last stamp in the window, one
  per sample period) minus samples received; duplicates and out-of-order stamps are counted too;
* rate: samples received / receive-time span, against samples_per_cycle x f;
* jitter: latency = receive time - stamp (both on the system clock); p99 of latency - median
  latency ("stamp jitter"), plus p99 of |inter-arrival - period|;
* CPU: utime + stime of the simulator process over the window (/proc/PID/stat) / wall time;
* baseline (same run, afterwards, in this process): CPU of the core alone computing one sample
  per call (``WingSimulation.advance`` per sample period, the node's path before it computed
  blocks ahead), paced at the same rate with absolute deadlines, and back to back. The ratio
  node / paced core below 1 means the whole node (model in blocks, CDR encoding, three raw
  publishes per sample, thread, executor, DDS) costs less than the per-sample model alone.
  (On this VM a paced loop costs about twice a back-to-back one: timer wake-ups and cold
  caches.)
* scheduling floor (same run, afterwards): wake-up lateness of a bare Python loop sleeping to
  absolute deadlines at the same rate; on a loaded machine this alone exceeds the jitter
  target, and no node can do better than it.

Run (after ``source scripts/env.sh``; LOCALHOST discovery, a private ROS_DOMAIN_ID is picked
when none is set)::

    python benchmarks/simulator_rate.py                # 60 s
    python benchmarks/simulator_rate.py --duration 10
    python benchmarks/simulator_rate.py --publish-interval-ms 0   # one wake-up per sample
    python benchmarks/simulator_rate.py --dds-profile none        # Fast DDS's writer defaults

``--dds-profile none`` runs the node without flapwing's Fast DDS writer profile
(``flapwing_sim/config/fastdds_writers.xml``: NACK suppression 10 ms instead of 0); run it and
the default back to back to see what the profile saves (nine interleaved pairs of 10-15 s runs
on the 2-core VM: 8.2-10.3 % with it, 7.6-14.2 % without; lower in eight pairs of nine).
"""

from __future__ import annotations

import argparse
import json
import os
import random
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any, Literal

import numpy as np

TICK = os.sysconf('SC_CLK_TCK')
TOPICS = ('twist', 'wrench', 'power')
NS = '/bench'
EMPTY_PROFILE = (
    '<?xml version="1.0" encoding="UTF-8" ?>\n'
    '<dds xmlns="http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles"><profiles/></dds>\n'
)


def executable(package: str, name: str) -> str:
    from ament_index_python.packages import get_package_prefix

    return str(Path(get_package_prefix(package)) / 'lib' / package / name)


def cpu_seconds(pid: int) -> float:
    """CPU time (utime + stime) of a process [s] (/proc/PID/stat fields 14 and 15)."""
    fields = Path(f'/proc/{pid}/stat').read_text().rsplit(')', 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / TICK


def cdr_stamp_ns(data: bytes) -> int:
    """Header stamp [ns] of a serialized message whose first field is std_msgs/Header.

    CDR: 4-byte encapsulation (byte 1: 0 = big, 1 = little endian), then int32 sec and uint32
    nanosec.
    """
    order: Literal['little', 'big'] = 'little' if data[1] & 1 else 'big'
    sec = int.from_bytes(data[4:8], order, signed=True)
    return sec * 1_000_000_000 + int.from_bytes(data[8:12], order)


class Counter:
    """Receive time and stamp of every sample message, per topic (preallocated arrays)."""

    def __init__(self, capacity: int) -> None:
        self.recv = {t: np.zeros(capacity, dtype=np.int64) for t in TOPICS}
        self.stamp = {t: np.zeros(capacity, dtype=np.int64) for t in TOPICS}
        self.count = dict.fromkeys(TOPICS, 0)
        self.overflow = 0

    def callback(self, topic: str) -> Any:
        """Raw-message callback recording receive time and stamp for ``topic``."""
        recv, stamp = self.recv[topic], self.stamp[topic]

        def on_message(data: bytes) -> None:
            now = time.time_ns()  # the node's ROS clock is the system clock
            i = self.count[topic]
            if i < recv.size:
                recv[i] = now
                stamp[i] = cdr_stamp_ns(data)
                self.count[topic] = i + 1
            else:
                self.overflow += 1

        return on_message


def baseline_core_cpu(frequency: float, spc: int, seconds: float) -> tuple[float, float]:
    """CPU of the core alone at the node's sample rate: (paced, tight) [fraction of a core].

    Paced: ``WingSimulation.advance`` once per sample period, sleeping to absolute monotonic
    deadlines like the node's thread, for ``seconds`` (same sleep/wake costs and cold caches
    as the node, without ROS). Tight: the same number of samples back to back.
    """
    from flapwing_sim.core import WingSimulation, cycle_period, load_params

    sim = WingSimulation(load_params(overrides={'kinematics.frequency': frequency}))
    dt = cycle_period(sim.params) / spc
    samples = int(seconds * frequency * spc)
    period = 1.0 / (frequency * spc)
    cpu0, deadline = time.process_time(), time.monotonic()
    for _ in range(samples):
        deadline += period
        delay = deadline - time.monotonic()
        if delay > 0:
            time.sleep(delay)
        sim.advance(dt)
    paced = (time.process_time() - cpu0) / seconds
    cpu0 = time.process_time()
    for _ in range(samples):
        sim.advance(dt)
    tight = (time.process_time() - cpu0) * frequency * spc / samples
    return paced, tight


def sleeper_lateness(rate_hz: float, seconds: float) -> tuple[float, float, float]:
    """Wake-up lateness of a bare Python loop sleeping to absolute deadlines at ``rate_hz``.

    The scheduling floor of this machine at this moment (no model, no ROS): the node's
    latency cannot be better. Returns (p50, p99, max) [ms].
    """
    period = 1.0 / rate_hz
    late = np.empty(int(seconds * rate_hz))
    deadline = time.monotonic()
    for i in range(late.size):
        deadline += period
        delay = deadline - time.monotonic()
        if delay > 0:
            time.sleep(delay)
        late[i] = time.monotonic() - deadline
    late *= 1e3
    return float(np.percentile(late, 50)), float(np.percentile(late, 99)), float(late.max())


def analyse(recv: np.ndarray, stamp: np.ndarray, period_ns: float) -> dict[str, float]:
    order_ok = bool(np.all(np.diff(stamp) > 0))
    span = stamp[-1] - stamp[0]
    expected = round(span / period_ns) + 1
    unique = np.unique(stamp).size
    latency = (recv - stamp) / 1e6  # [ms]
    median = float(np.median(latency))
    arrivals = np.diff(recv) / 1e6
    rate = (recv.size - 1) / ((recv[-1] - recv[0]) / 1e9)
    return {
        'received': float(recv.size),
        'expected': float(expected),
        'missed': float(expected - unique),
        'duplicates': float(recv.size - unique),
        'in_order': float(order_ok),
        'rate_hz': rate,
        'latency_p50_ms': median,
        'latency_p99_ms': float(np.percentile(latency, 99)),
        'latency_max_ms': float(latency.max()),
        'jitter_p99_ms': float(np.percentile(latency - median, 99)),
        'arrival_jitter_p99_ms': float(np.percentile(np.abs(arrivals - period_ns / 1e6), 99)),
    }


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0] if __doc__ else None)
    p.add_argument('--duration', type=float, default=60.0, help='measured window [s] (60)')
    p.add_argument('--frequency', type=float, default=10.0, help='flapping frequency [Hz] (10)')
    p.add_argument('--samples-per-cycle', type=int, default=64, help='samples per cycle (64)')
    p.add_argument('--warmup', type=float, default=3.0, help='discarded start [s] (3)')
    p.add_argument('--baseline', type=float, default=20.0, help='paced baseline run [s] (20)')
    p.add_argument(
        '--publish-interval-ms',
        type=float,
        default=None,
        help="the node's publish_interval_ms (default: the node's own default)",
    )
    p.add_argument(
        '--dds-profile',
        choices=('flapwing', 'none'),
        default='flapwing',
        help="the node's Fast DDS profile: flapwing's writer profile (the node's default) or "
        "none (an empty profile file, i.e. Fast DDS's defaults) to measure what it saves",
    )
    p.add_argument(
        '--realtime-priority',
        type=int,
        default=0,
        help="SCHED_FIFO priority of the node's threads and of this receiver (0: off)",
    )
    args = p.parse_args()
    if os.environ.get('ROS_AUTOMATIC_DISCOVERY_RANGE') != 'LOCALHOST':
        msg = 'set ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST (source scripts/env.sh)'
        print(msg, file=sys.stderr)
        return 2
    if os.environ.get('ROS_DOMAIN_ID', '0') in {'', '0'}:
        os.environ['ROS_DOMAIN_ID'] = str(random.randint(50, 99))
    import rclpy
    from diagnostic_msgs.msg import DiagnosticArray
    from flapwing_msgs.msg import Power, WingTwist
    from geometry_msgs.msg import WrenchStamped
    from rclpy.executors import SingleThreadedExecutor

    from flapwing_sim.ros_common import PROFILE_ENV, sample_qos

    f, spc = args.frequency, args.samples_per_cycle
    nominal = f * spc
    period_ns = 1e9 / nominal
    if args.realtime_priority:
        # The receiver too (before rclpy starts its DDS threads, which inherit the policy), so
        # that its own latency does not dominate the measured jitter.
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(args.realtime_priority))
    rclpy.init()
    node = rclpy.create_node('simulator_rate_probe')
    counter = Counter(int(nominal * (args.duration + args.warmup + 10)))
    qos = sample_qos(depth=1000)
    for topic, cls in zip(TOPICS, (WingTwist, WrenchStamped, Power), strict=True):
        node.create_subscription(cls, f'{NS}/sim/{topic}', counter.callback(topic), qos, raw=True)
    diagnostics: dict[str, str] = {}

    def on_diagnostics(msg: Any) -> None:
        for status in msg.status:
            if status.name.endswith('simulator: timing'):
                diagnostics.clear()
                diagnostics.update({kv.key: kv.value for kv in status.values})

    node.create_subscription(DiagnosticArray, '/diagnostics', on_diagnostics, 10)
    executor = SingleThreadedExecutor()
    executor.add_node(node)
    cmd = [
        executable('flapwing_sim', 'simulator'),
        '--ros-args', '-r', f'__ns:={NS}',
        '-p', f'kinematics.frequency:={f}', '-p', f'samples_per_cycle:={spc}',
        '-p', f'realtime_priority:={args.realtime_priority}',
    ]  # fmt: skip
    if args.publish_interval_ms is not None:
        cmd += ['-p', f'publish_interval_ms:={float(args.publish_interval_ms)}']
    interval = 'default' if args.publish_interval_ms is None else f'{args.publish_interval_ms:g}'

    env = {k: v for k, v in os.environ.items() if k not in PROFILE_ENV}
    if args.dds_profile == 'none':
        # An empty profile file: the node keeps a profile the user names (so it does not load
        # flapwing's), and Fast DDS runs on its defaults.
        empty = Path(tempfile.mkdtemp(prefix='flapwing_bench_')) / 'empty_profile.xml'
        empty.write_text(EMPTY_PROFILE)
        env[PROFILE_ENV[0]] = str(empty)
    sim = subprocess.Popen(
        cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=env
    )
    try:
        t_end_warm = time.monotonic() + args.warmup
        while time.monotonic() < t_end_warm or counter.count['twist'] == 0:
            executor.spin_once(timeout_sec=0.05)
            if sim.poll() is not None:
                print(sim.communicate()[0], file=sys.stderr)
                return 1
        start_ns = time.time_ns()
        cpu0, wall0 = cpu_seconds(sim.pid), time.monotonic()
        diag0 = dict(diagnostics)
        while time.monotonic() - wall0 < args.duration:
            executor.spin_once(timeout_sec=0.05)
        cpu1, wall1 = cpu_seconds(sim.pid), time.monotonic()
        end_ns = time.time_ns()
        # Let in-flight messages of the window arrive, then stop the simulator.
        t_drain = time.monotonic() + 0.5
        while time.monotonic() < t_drain:
            executor.spin_once(timeout_sec=0.02)
        diag1 = dict(diagnostics)
    finally:
        if sim.poll() is None:
            sim.send_signal(signal.SIGINT)
        log = sim.communicate(timeout=10)[0]
        node.destroy_node()
        rclpy.try_shutdown()
    if sim.returncode != 0:
        print(log, file=sys.stderr)
    results: dict[str, dict[str, float]] = {}
    for topic in TOPICS:
        n = counter.count[topic]
        recv, stamp = counter.recv[topic][:n], counter.stamp[topic][:n]
        # The window: samples stamped inside it (stamps = model time = clock at r = 1).
        sel = (stamp >= start_ns) & (stamp < end_ns)
        results[topic] = analyse(recv[sel], stamp[sel], period_ns)
    node_cpu = (cpu1 - cpu0) / (wall1 - wall0)
    core_cpu, core_tight = baseline_core_cpu(f, spc, min(args.duration, args.baseline))
    floor = sleeper_lateness(nominal, 5.0)

    print(
        f'simulator at f = {f:g} Hz x {spc} samples/cycle = {nominal:g} Hz per topic, '
        f'{args.duration:g} s window (after {args.warmup:g} s warm-up), '
        f'ROS_DOMAIN_ID {os.environ["ROS_DOMAIN_ID"]}, load average {os.getloadavg()[0]:.2f}, '
        f'realtime_priority {args.realtime_priority}, publish_interval_ms {interval}, '
        f'DDS profile {args.dds_profile}'
    )
    head = (f'{"topic":8} {"received":>9} {"expected":>9} {"missed":>7} {"dup":>4} '
            f'{"rate Hz":>9} {"rate err":>9} {"lat p50":>8} {"lat p99":>8} {"lat max":>8} '
            f'{"jit p99":>8} {"arr p99":>8}')  # fmt: skip
    print(head)
    for topic, r in results.items():
        err = (r['rate_hz'] - nominal) / nominal * 100
        print(f'{topic:8} {r["received"]:9.0f} {r["expected"]:9.0f} {r["missed"]:7.0f} '
              f'{r["duplicates"]:4.0f} {r["rate_hz"]:9.3f} {err:+8.3f}% '
              f'{r["latency_p50_ms"]:7.3f}m {r["latency_p99_ms"]:7.3f}m '
              f'{r["latency_max_ms"]:7.2f}m {r["jitter_p99_ms"]:7.3f}m '
              f'{r["arrival_jitter_p99_ms"]:7.3f}m')  # fmt: skip
    overruns = int(diag1.get('overruns', 0)) - int(diag0.get('overruns', 0))
    print(
        f'node diagnostics: overruns in window {overruns}, max lateness since start '
        f'{diag1.get("max_lateness_ms", "?")} ms, rate {diag1.get("rate_achieved_hz", "?")} Hz'
    )
    print(
        f'node CPU {node_cpu * 100:.1f} % of one core; baseline, core alone in this process '
        f'at the same {nominal:g} samples/s: paced {core_cpu * 100:.1f} %, back to back '
        f'{core_tight * 100:.1f} %; ratio node / paced core {node_cpu / core_cpu:.2f}, '
        f'node / back-to-back core {node_cpu / core_tight:.2f}'
    )
    print(
        f'scheduling floor (bare Python sleeper at {nominal:g} Hz, this process, 5 s): '
        f'lateness p50 {floor[0]:.3f} ms, p99 {floor[1]:.3f} ms, max {floor[2]:.2f} ms'
    )
    missed = sum(r['missed'] for r in results.values())
    rate_err = max(abs(r['rate_hz'] - nominal) / nominal for r in results.values())
    jitter = max(r['jitter_p99_ms'] for r in results.values())
    latency = max(r['latency_p99_ms'] for r in results.values())
    checks = {
        'zero missed samples': missed == 0 and counter.overflow == 0,
        'mean rate within 0.5 %': rate_err <= 0.005,
        'node CPU <= 10 % of one core (issue 13)': node_cpu <= 0.10,
    }
    if args.publish_interval_ms == 0.0:
        checks['stamp jitter p99 < 2 ms (issue 4, one wake-up per sample)'] = jitter < 2.0
    else:
        # Batched wake-ups delay a sample by up to the interval on purpose (stamps stay exact).
        wait = 20.0 if args.publish_interval_ms is None else args.publish_interval_ms
        bound = wait + period_ns / 1e6 + 2.0
        checks[f'latency p99 < interval + sample period + 2 ms ({bound:.2f} ms)'] = latency < bound
    for name, ok in checks.items():
        print(f'  {"PASS" if ok else "FAIL"}  {name}')
    summary = {
        'node_cpu': node_cpu,
        'core_cpu_paced': core_cpu,
        'core_cpu_tight': core_tight,
        'sleeper_lateness_ms': floor,
    }
    print(json.dumps({**summary, 'results': results}))
    return 0 if all(checks.values()) else 1


if __name__ == '__main__':
    sys.exit(main())
