"""The rig node streaming 2 kHz frames through a pty for 30 s: frames lost, rate and CPU.

Issue 5's target: "through the pseudo-terminal, the node streams 2 kHz frames for 30 s without
losing one (sequence numbers)". Three processes, started as ``ros2 run`` starts them:
``virtual_rig --link`` (the emulated rig behind a pty), the ``rig`` node on it with the *serial*
backend (publishing every sample: rig/wrench, rig/flap_state, rig/power at 2 kHz), and this
script, which subscribes rig/wrench and /diagnostics.

Printed:

* frames lost / sequence gaps / rejected frames, from the node's own decoder (/diagnostics);
* samples processed by the node and its mean rate over the window;
* wrench messages received here and stamp gaps (a stamp step other than 500 us);
* CPU time of the rig node process over the window (utime + stime from /proc), and the ratio
  to a baseline measured in this process: decoding the same number of SAMPLE frames offline
  with the same codec (``StreamDecoder`` over a ``VirtualRig.generate`` recording). The ratio
  says how much the node costs on top of bare frame decoding (calibration, tracking,
  publishing three topics).

Run (after ``source scripts/env.sh``; private ``ROS_DOMAIN_ID`` and LOCALHOST discovery)::

    python benchmarks/rig_stream.py              # 30 s
    python benchmarks/rig_stream.py --duration 5 --decimation 4
"""

from __future__ import annotations

import argparse
import itertools
import json
import os
import random
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

REPO = Path(__file__).resolve().parents[1]
RIG_YAML = REPO / 'src' / 'flapwing_rig' / 'config' / 'rig.yaml'
TICK = os.sysconf('SC_CLK_TCK')


def executable(name: str) -> str:
    from ament_index_python.packages import get_package_prefix

    return str(Path(get_package_prefix('flapwing_rig')) / 'lib' / 'flapwing_rig' / name)


def cpu_seconds(pid: int) -> float:
    """CPU time (utime + stime) of a process [s] (/proc/PID/stat fields 14 and 15)."""
    fields = Path(f'/proc/{pid}/stat').read_text().rsplit(')', 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / TICK


def baseline_decode_cpu(n_samples: int) -> float:
    """CPU time [s] to decode ``n_samples`` SAMPLE frames offline with the same codec."""
    from flapwing_rig.devices import VirtualRig, VirtualRigConfig
    from flapwing_rig.protocol import MotorCommand, MotorMode, StreamDecoder

    rig = VirtualRig(VirtualRigConfig(seed=0))
    data = rig.generate(
        n_samples / rig.sample_rate_hz, [(0.0, MotorCommand(MotorMode.VOLTAGE, 6.0, 20.0))]
    )
    decoder = StreamDecoder()
    chunk = 36 * 8  # the reader thread sees ~8 frames per read (4 ms batches at 2 kHz)
    t0 = time.process_time()
    for i in range(0, len(data), chunk):
        decoder.feed(data[i : i + chunk])
    return time.process_time() - t0


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0] if __doc__ else None)
    p.add_argument('--duration', type=float, default=30.0, help='measured window [s] (30)')
    p.add_argument('--decimation', type=int, default=1, help='rig publish_decimation (1)')
    p.add_argument('--voltage', type=float, default=6.0, help='motor voltage while streaming')
    args = p.parse_args()
    if os.environ.get('ROS_AUTOMATIC_DISCOVERY_RANGE') != 'LOCALHOST':
        print(
            'set ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST (source scripts/env.sh)', file=sys.stderr
        )
        return 2
    os.environ.setdefault('ROS_DOMAIN_ID', str(random.randint(50, 99)))

    import rclpy
    from diagnostic_msgs.msg import DiagnosticArray
    from flapwing_msgs.msg import MotorCommand
    from geometry_msgs.msg import WrenchStamped
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.qos import QoSProfile, ReliabilityPolicy

    tmp = Path(tempfile.mkdtemp(prefix='rig_stream_'))
    link = tmp / 'rig'
    ns = f'/bench_{os.getpid()}'
    env = {**os.environ, 'PYTHONUNBUFFERED': '1'}
    vr = subprocess.Popen(
        [executable('virtual_rig'), '--link', str(link)],
        stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True, env=env,
    )  # fmt: skip
    assert vr.stdout is not None
    vr.stdout.readline()
    log = (tmp / 'rig.log').open('w')
    rig = subprocess.Popen(
        [executable('rig'), '--ros-args', '--params-file', str(RIG_YAML), '-r', f'__ns:={ns}',
         '-p', 'device.backend:=serial', '-p', f'device.port:={link}', '-p', 'autostart:=true',
         '-p', f'publish_decimation:={args.decimation}', '-p', 'diagnostics_period_s:=0.5'],
        stdout=log, stderr=subprocess.STDOUT, env=env,
    )  # fmt: skip
    rclpy.init()
    node = rclpy.create_node('rig_stream_bench', namespace=ns)
    ex = SingleThreadedExecutor()
    ex.add_node(node)
    stamps: list[int] = []
    status: dict[str, str] = {}
    reports: list[tuple[float, dict[str, str]]] = []  # (monotonic arrival, device values)

    def on_wrench(msg: Any) -> None:
        stamps.append(msg.header.stamp.sec * 1_000_000_000 + msg.header.stamp.nanosec)

    def on_diag(arr: Any) -> None:
        for st in arr.status:
            if st.name.endswith(': device'):
                status.clear()
                status.update({kv.key: kv.value for kv in st.values})
                stamp = arr.header.stamp.sec + arr.header.stamp.nanosec * 1e-9
                reports.append((stamp, dict(status)))

    qos = QoSProfile(depth=4000, reliability=ReliabilityPolicy.RELIABLE)
    node.create_subscription(WrenchStamped, 'rig/wrench', on_wrench, qos)
    node.create_subscription(DiagnosticArray, '/diagnostics', on_diag, 10)
    cmd = node.create_publisher(MotorCommand, 'rig/motor_command', 10)
    result: dict[str, Any] = {}
    try:
        deadline = time.monotonic() + 30.0
        while not (stamps and status.get('link') == 'up') and time.monotonic() < deadline:
            ex.spin_once(timeout_sec=0.05)
        if not stamps:
            print('rig node did not stream; log:\n' + (tmp / 'rig.log').read_text())
            return 1

        def spin(seconds: float) -> None:
            end = time.monotonic() + seconds
            next_cmd = 0.0
            while time.monotonic() < end:
                if time.monotonic() >= next_cmd:
                    cmd.publish(MotorCommand(mode=1, value=args.voltage, ramp_rate=20.0))
                    next_cmd = time.monotonic() + 0.05
                ex.spin_once(timeout_sec=0.005)

        cmd.publish(MotorCommand(mode=0))  # arm the rig (it starts disarmed)
        spin(1.0)  # motor up, queues warm
        start = dict(status)
        stamps.clear()
        reports.clear()
        cpu0, t0 = cpu_seconds(rig.pid), time.monotonic()
        spin(args.duration)
        cpu1, t1 = cpu_seconds(rig.pid), time.monotonic()
        spin(0.6)  # one more diagnostics report
        end = dict(status)
        # Rate between the first and the last report inside the window (stamped by the node).
        inside = reports[: max(2, len(reports) - 1)]
        (s0, r0), (s1, r1) = inside[0], inside[-1]
        processed = int(r1['samples_processed']) - int(r0['samples_processed'])
        rate = processed / (s1 - s0)
        node_cpu = cpu1 - cpu0
        decoded = round(rate * (t1 - t0))
        base = baseline_decode_cpu(decoded)
        steps = [b - a for a, b in itertools.pairwise(stamps)]
        gaps = sum(1 for d in steps if d != 500_000)
        del start
        result = {
            'window_s': round(t1 - t0, 3),
            'frames_lost': int(end['frames_lost']),
            'seq_gaps': int(end['seq_gaps']),
            'rejected': int(end['rejected_total']),
            'queue_dropped': int(end['queue_dropped']),
            'rate_hz': round(rate, 1),
            'samples_in_window': decoded,
            'wrench_received': len(stamps),
            'wrench_stamp_gaps': gaps if args.decimation == 1 else None,
            'largest_stamp_step_ms': round(max(steps, default=0) / 1e6, 3),
            'clock_resyncs': int(end['clock_resyncs']),
            'rig_cpu_s': round(node_cpu, 3),
            'rig_cpu_percent_of_one_core': round(100 * node_cpu / (t1 - t0), 1),
            'baseline_decode_cpu_s': round(base, 3),
            'baseline_decode_us_per_frame': round(1e6 * base / decoded, 2),
            'rig_cpu_us_per_sample': round(1e6 * node_cpu / decoded, 1),
            'ratio_node_to_decode': round(node_cpu / base, 2) if base > 0 else None,
            'decimation': args.decimation,
        }
        print(json.dumps(result, indent=2))
    finally:
        node.destroy_node()
        rclpy.try_shutdown()
        for proc in (rig, vr):
            proc.send_signal(2)
            try:
                proc.wait(10)
            except subprocess.TimeoutExpired:
                proc.kill()
    ok = result.get('frames_lost') == 0 and result.get('seq_gaps') == 0
    return 0 if ok else 1


if __name__ == '__main__':
    sys.exit(main())
