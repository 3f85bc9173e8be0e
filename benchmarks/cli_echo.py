"""``ros2 topic echo --csv`` into a pipe on the rig's 2 kHz ``rig/wrench``: losses and CPU.

Starts the rig node on its in-process virtual device (2 kHz samples, one message each), then
for ``--seconds`` runs, one after the other:

* the project's ``ros2 topic echo TOPIC --csv`` (flapwing_rig.cli) into a pipe read by this
  process;
* the baseline: the older ``flapwing_rig echo TOPIC --json`` tool, the same way.

For each it counts the lines, the gaps in the header stamps (a stamp step above 1.5 sample
periods is a lost sample) and the CPU time of the echo process (utime + stime from /proc).
Last line: ``cli_echo: ros2 topic echo --csv <n> msgs, lost <k>, <x> % of a core; baseline
echo --json <y> % (ratio <r>)``.

    source scripts/env.sh; python benchmarks/cli_echo.py --seconds 10
"""

from __future__ import annotations

import argparse
import itertools
import json
import os
import subprocess
import sys
import threading
import time
from pathlib import Path

from flapwing_rig.graph import GraphRunner, ProcessSpec

RATE_HZ = 2000.0
TOPIC = '/fwbench/rig/wrench'


def _cpu_s(pid: int) -> float:
    fields = Path(f'/proc/{pid}/stat').read_text().rsplit(')', 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf('SC_CLK_TCK')


def _stamp(line: str, csv: bool) -> float:
    if csv:
        sec, nsec = line.split(',', 2)[:2]
        return int(sec) + int(nsec) * 1e-9
    stamp = json.loads(line)['header']['stamp']
    return float(stamp['sec']) + float(stamp['nanosec']) * 1e-9


def run_one(cmd: list[str], seconds: float, csv: bool) -> tuple[int, int, float]:
    """(messages, lost, CPU fraction of one core) of one echo command over ``seconds``."""
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, text=True, bufsize=1 << 16)
    assert proc.stdout is not None
    stamps: list[float] = []
    started = threading.Event()

    def reader() -> None:
        assert proc.stdout is not None
        for line in proc.stdout:
            if (line.strip() and line[0].isdigit()) or line.startswith('{'):
                stamps.append(_stamp(line, csv))
                started.set()

    thread = threading.Thread(target=reader, daemon=True)
    thread.start()
    if not started.wait(60.0):
        proc.kill()
        sys.exit(f'cli_echo: no output from {cmd[:4]}')
    cpu0, t0, n0 = _cpu_s(proc.pid), time.monotonic(), len(stamps)
    time.sleep(seconds)
    cpu1, t1, n1 = _cpu_s(proc.pid), time.monotonic(), len(stamps)
    proc.terminate()
    proc.wait(10)
    window = stamps[n0:n1]
    period = 1.0 / RATE_HZ
    lost = sum(max(0, round((b - a) / period) - 1) for a, b in itertools.pairwise(window))
    return len(window), lost, (cpu1 - cpu0) / (t1 - t0)


def main() -> int:
    """Run both and print the figures."""
    p = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
    p.add_argument('--seconds', type=float, default=10.0, help='measured window per command')
    args = p.parse_args()
    os.environ.setdefault('ROS_AUTOMATIC_DISCOVERY_RANGE', 'LOCALHOST')
    rig = ProcessSpec(
        name='rig',
        package='flapwing_rig',
        executable='rig',
        parameters={'autostart': True, 'device.backend': 'virtual'},
        ready='activated',
        stop_first=True,
    )
    runner = GraphRunner([rig], namespace='/fwbench', log=None)
    runner.start()
    try:
        py = sys.executable
        cli = [py, '-m', 'flapwing_rig.cli', 'topic', 'echo', TOPIC, '--csv']
        base = [py, '-m', 'flapwing_rig.tools.echo', TOPIC, '--json']
        n, lost, cpu = run_one(cli, args.seconds, csv=True)
        print(f'ros2 topic echo --csv: {n} messages in {args.seconds:g} s, lost {lost}, '
              f'CPU {100 * cpu:.1f} % of a core')  # fmt: skip
        bn, blost, bcpu = run_one(base, args.seconds, csv=False)
        print(f'baseline echo --json:  {bn} messages, lost {blost}, CPU {100 * bcpu:.1f} %')
    finally:
        runner.stop()
    ratio = cpu / bcpu if bcpu else float('nan')
    print(
        f'cli_echo: ros2 topic echo --csv {n} msgs, lost {lost}, {100 * cpu:.1f} % of a core; '
        f'baseline echo --json {100 * bcpu:.1f} % (ratio {ratio:.2f})'
    )
    return 0


if __name__ == '__main__':
    sys.exit(main())
