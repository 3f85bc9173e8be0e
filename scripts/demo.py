"""The main job (``make demo``): the whole bench graph against the virtual rig, a bag, a report.

1. Starts, as separate processes started the way ``ros2 run`` starts them (through
   :class:`flapwing_rig.graph.GraphRunner`): the virtual rig behind a pseudo-terminal, the rig
   node on that serial device, the simulator following the rig, the estimator, the recorder.
2. Drives the motor programme with ``freq_sweep``: spin-up, a frequency ramp 2 to 8 Hz with a
   dwell of settled cycles at each step, stop. A progress bar follows its steps.
3. Stops the graph (the rig, which owns the motor, first), runs the offline ``validate`` tool on
   the fresh bag, and prints a summary table with the paths of the report, figures and bag.

``--short`` runs a two-step programme (for the e2e test). ``--morphing`` first computes the bench
set's efficiency-optimal stiffness schedule (``schedule --evaluate``, into ``out/schedule``) and
adds the ``morphing`` node, which sets the simulator's stiffness from it as the frequency steps;
the summary then shows the scheduled and the reached GJ per step. Exit status 0 only if every stage
succeeded and the report was written.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import re
import shlex
import socket
import subprocess
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from ament_index_python.packages import get_package_share_directory

from flapwing_rig.graph import GraphError, GraphRunner, ProcessSpec, resolve_executable

REPO = Path(__file__).resolve().parents[1]
# Reference forward speed (Table 1 range 2-8 m/s; reference_vehicle.yaml): the simulator's and the
# offline fit's starting guess. The virtual rig's "true" bench runs at bench_vehicle.yaml's speed.
PRIOR_FORWARD_SPEED = 4.0
STEP_LINE = re.compile(r'step (\d+)/(\d+) f=([\d.]+) Hz(.*)')
REACHED_LINE = re.compile(r'stiffness steady: GJ = ([\d.eE+-]+) N m\^2 at f = ([\d.]+) Hz')
# --mcu: scheduling of the emulated chip (SCHED_FIFO priority, and niceness where that is not
# permitted) and the niceness of the rig node (see graph()).
MCU_REALTIME_PRIORITY = 20
MCU_NICE = -10
MCU_RIG_NICE = -5
MCU_RIG_SAMPLE_DEPTH = 4096
LIVE_PORTS = (8765, 8766)  # the live node's defaults: Foxglove WebSocket, bench page (HTTP)


def build_parser() -> argparse.ArgumentParser:
    """Command-line interface."""
    p = argparse.ArgumentParser(prog='demo', description=__doc__.split('\n\n')[0])
    p.add_argument('--out', type=Path, help='output directory (default out/demo-<time>)')
    p.add_argument('--short', action='store_true', help='two frequencies, short dwell (tests)')
    p.add_argument('--frequencies', default='2,3,4,5,6,7,8', help='programme [Hz] (2..8)')
    p.add_argument('--dwell-cycles', type=int, default=12, help='settled cycles per step')
    p.add_argument('--namespace', default='/flapwing', help='ROS namespace of the graph')
    p.add_argument(
        '--rig-load-model',
        help="virtual rig's wing loads: 'core:FILE.yaml', 'harmonic' (default: the bench vehicle)",
    )
    p.add_argument(
        '--bench',
        type=Path,
        help='virtual bench truth file (layout of flapwing_rig config/virtual_bench.yaml; keys '
        'left out take its values); default: that file. Read only by the virtual rig.',
    )
    p.add_argument(
        '--rig-decimation',
        type=int,
        default=1,
        help='rig/wrench publishes block means of N samples (1: all 2 kHz; 4 for small bags)',
    )
    p.add_argument(
        '--compress', action='store_true', help='zstd-compress the bag chunks (reference bags)'
    )
    p.add_argument('--verbose', action='store_true', help='echo every node log line')
    p.add_argument(
        '--mcu',
        action='store_true',
        help='the rig firmware on an emulated ATmega2560 (emulated_mcu) instead of virtual_rig',
    )
    p.add_argument(
        '--morphing',
        action='store_true',
        help="morphing wing: compute the bench set's efficiency-optimal stiffness schedule "
        "(`schedule`), and run the morphing node, which sets the simulator's stiffness from it",
    )
    p.add_argument(
        '--morphing-rate',
        type=float,
        default=0.02,
        help='morphing actuator rate limit [N m^2/s] (default %(default)s)',
    )
    p.add_argument(
        '--live-ports',
        default=','.join(map(str, LIVE_PORTS)),
        help='live node WebSocket,HTTP ports on 127.0.0.1 (a busy one is replaced by a free one)',
    )
    p.add_argument(
        '--calibrate',
        action='store_true',
        help='first calibrate the virtual bench with config/calibration_plan.yaml '
        '(<out>/calibration.yaml; scripts/demo_calibrate.py), then run with it loaded',
    )
    return p


def loopback_port(port: int) -> int:
    """``port`` if it is free on 127.0.0.1, else a free port chosen by the kernel."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as sock:
        try:
            sock.bind(('127.0.0.1', port))
        except OSError:
            sock.bind(('127.0.0.1', 0))
        return int(sock.getsockname()[1])


def bench_vehicle() -> Path:
    """The effective parameter set that plays the real bench (docs/validation.md)."""
    return Path(get_package_share_directory('flapwing_sim')) / 'config' / 'bench_vehicle.yaml'


def bench_file(args: argparse.Namespace) -> Path:
    """The virtual bench's truth file (--bench, or the shipped default)."""
    if args.bench is not None:
        return Path(args.bench).resolve()
    return Path(get_package_share_directory('flapwing_rig')) / 'config' / 'virtual_bench.yaml'


def identification_summary(report: dict[str, Any], truth: dict[str, float] | None) -> list[str]:
    """Identified parameters with their 95 % intervals and the virtual bench's truth; last: U.

    Values are printed with the digits their standard error supports; ``in 95 %`` says whether
    the truth lies in ``value +- 1.96 stderr`` (the claim the ± makes).
    """
    from flapwing_sim.core.identify.format import format_interval, format_value

    ident = report.get('identification') or {}
    if 'error' in ident:
        return [f'identification: not available ({ident["error"]})']
    lines = [
        (
            f'{"parameter":30s} {"identified":>24s} {"95 % interval":>26s} {"truth":>11s} '
            f'{"in 95 %":>7s}  status'
        )
    ]
    inside_count = total = 0
    for key, p in ident.items():
        if not isinstance(p, dict) or 'identified' not in p or p.get('fixed'):
            continue
        value, stderr = p.get('value'), p.get('stderr')
        tru = truth.get(key) if truth else None
        interval, inside = '-', '-'
        if p['identified'] and value is not None and stderr:
            val = format_value(value, stderr)
            interval, lo, hi = format_interval(value, stderr)
            if tru is not None and math.isfinite(lo):
                ok = lo <= tru <= hi
                inside = 'yes' if ok else 'NO'
                inside_count += ok
                total += 1
        else:
            val = 'not identified'
        tru_s = _fmt(tru, '.5g') if tru is not None else '-'
        status = 'identified' if p['identified'] else str(p.get('reason'))
        lines.append(f'{key:30s} {val:>24s} {interval:>26s} {tru_s:>11s} {inside:>7s}  {status}')
    if total:
        lines.append(
            f'truth inside the 95 % interval for {inside_count} of {total} identified terms'
        )
    diag = ident.get('diagnosis')
    if diag:
        from flapwing_sim.tools.validate_report import diagnosis_sentence

        lines.append(f'diagnosis ({diag.get("criterion")}): {diagnosis_sentence(diag)}')
    u = ident.get('flight.forward_speed', {})
    truth_u = f'{truth["flight.forward_speed"]:.3f} m/s' if truth else 'unknown'
    if u.get('identified') and u.get('stderr'):
        value = format_value(u['value'], u['stderr'])
        interval, lo, hi = format_interval(u['value'], u['stderr'])
        where = ''
        if truth:
            tu = truth['flight.forward_speed']
            where = (
                ', inside the 95 % interval' if lo <= tu <= hi else ', OUTSIDE the 95 % interval'
            )
        last = (f'identified forward speed: {value} m/s, 95 % interval {interval} m/s '
                f'(virtual bench truth: {truth_u}{where})')  # fmt: skip
    else:
        last = (f'forward speed NOT identified ({u.get("reason")}) '
                f'(virtual bench truth: {truth_u})')  # fmt: skip
    return [*lines, last]


def graph(args: argparse.Namespace, out: Path) -> list[ProcessSpec]:
    """The demo graph, read from flapwing_rig's ``launch/bench.launch.yaml`` (one definition).

    Live view, virtual rig (or the emulated chip with ``--mcu``), rig, simulator, estimator,
    recorder, the morphing node with ``--morphing``, and the programme, whose end ends the run.
    """
    from flapwing_rig.launch_file import read_launch

    rig_share = Path(get_package_share_directory('flapwing_rig'))
    # The virtual rig plays the bench the truth file describes (--rig-load-model: the first
    # round's wing-only rig, without the bench terms of the file).
    rig_source = (
        f'--load-model {shlex.quote(args.rig_load_model)}'
        if args.rig_load_model
        else f'--bench {shlex.quote(str(bench_file(args)))}'
    )
    values = {
        'namespace': args.namespace,
        'rig_source': rig_source,
        'tty': str(out / 'rig.tty'),
        'bag': str(out / 'bag'),
        'compression': 'zstd' if args.compress else 'none',
        # The node-side command watchdog is 0.2 s on the bench; on a shared 2-core VM running
        # six processes, a Python process can be descheduled for longer: the demo allows 0.5 s
        # (and the virtual rig's device-side watchdog likewise).
        'watchdog_s': '0.5',
        'rig_decimation': str(args.rig_decimation),
        # The bench vehicle's effective parameters, but the forward (induced) speed is not
        # known in advance: start from the reference 4 m/s and let the estimator trim it.
        'vehicle_file': str(bench_vehicle()),
        'forward_speed': str(PRIOR_FORWARD_SPEED),
        'live_port': str(args.live_ws_port),
        'live_http_port': str(args.live_http_port),
        'morphing': 'true' if args.morphing else 'false',
        'schedule_file': str(out / 'schedule' / 'schedule.yaml'),
        'morphing_rate': str(args.morphing_rate),
        'programme': 'true',
        'frequencies': args.frequencies,
        'dwell_cycles': str(args.dwell_cycles),
        'sweep_json': str(out / 'sweep.json'),
        'use_mcu': 'true' if args.mcu else 'false',
    }
    if args.mcu:  # the firmware's real ELF in simavr, with the same bench physics around it
        # The emulated chip stands in for a microcontroller with a core of its own; here it
        # shares 2 cores with the graph. At equal priority it fell to 0.78x real time; at nice
        # -10 it still spent 40-68 % of the wall time runnable but waiting in the run queue
        # (/proc/PID/schedstat) and ran at 0.77-0.99x real time; with SCHED_FIFO it waits 0 %
        # and keeps real time. The rig node that feeds its watchdog runs at nice -5.
        # Writers that keep 2 s of samples (default 1024, 0.5 s): beside the emulator, a
        # descheduled recorder lost 4,762-7,895 rig/wrench samples of a run with 1024, none with
        # 4096 (3 runs). Not the default: a fresh-clone CI run with 4096 in the plain demo
        # tripped the rig on no_ack, and the writer's history work grows with its depth.
        values |= {
            'mcu_events': str(out / 'emulated_mcu.jsonl'),
            'mcu_realtime_priority': str(MCU_REALTIME_PRIORITY),
            'mcu_nice': str(MCU_NICE),
            'rig_nice': str(MCU_RIG_NICE),
            'sample_queue_depth': str(MCU_RIG_SAMPLE_DEPTH),
        }
    return read_launch(rig_share / 'launch' / 'bench.launch.yaml', values).specs


class Progress:
    """A one-line terminal progress display fed by the programme's ``step I/N`` lines."""

    def __init__(self, total: int, stream: Any = sys.stderr) -> None:
        self.total = total
        self.done = 0
        self.text = 'starting the graph'
        self.start = time.monotonic()
        self.stream = stream
        self.reached: list[tuple[float, float]] = []  # morphing: (f [Hz], GJ [N m^2]) reached

    def on_line(self, name: str, line: str) -> None:
        """Update from one log line of the graph."""
        if name == 'morphing':
            hit = REACHED_LINE.search(line)
            if hit:
                self.reached.append((float(hit[2]), float(hit[1])))
            return
        if name != 'programme':
            return
        m = STEP_LINE.search(line)
        if not m:
            return
        step, total, freq, rest = int(m[1]), int(m[2]), float(m[3]), m[4].strip()
        self.total = total
        self.done = step - 1 + (1 if rest.startswith('done') else 0)
        self.text = f'{freq:.1f} Hz {rest[:48]}'
        self.draw()

    def draw(self) -> None:
        """Redraw the line."""
        width = 24
        filled = int(width * self.done / max(self.total, 1))
        bar = '#' * filled + '-' * (width - filled)
        elapsed = time.monotonic() - self.start
        self.stream.write(
            f'\r[{bar}] {self.done}/{self.total} steps  {elapsed:5.0f} s  {self.text:<60}'
        )
        self.stream.flush()

    def close(self) -> None:
        """End the line."""
        self.stream.write('\n')
        self.stream.flush()


def run_validate(bag: Path, out: Path) -> dict[str, Any]:
    """Run the installed ``validate`` tool on the bag and return its report.json."""
    exe = resolve_executable('flapwing_sim', 'validate')
    report_dir = out / 'report'
    proc = subprocess.run(
        [
            str(exe),
            str(bag),
            '--out',
            str(report_dir),
            '--params',
            str(bench_vehicle()),
            '--set',
            f'flight.forward_speed={PRIOR_FORWARD_SPEED}',
            '-q',
        ],
        text=True,
        capture_output=True,
        check=False,
        timeout=300,
    )
    (out / 'validate.log').write_text(proc.stdout + proc.stderr)
    if proc.returncode != 0:
        msg = f'validate failed with status {proc.returncode}:\n{proc.stderr[-2000:]}'
        raise RuntimeError(msg)
    return dict(json.loads((report_dir / 'report.json').read_text()))


def make_schedule(out: Path) -> Any:
    """Run the installed ``schedule`` tool for the bench set (2-8 Hz) and load the result."""
    from flapwing_sim.core.schedule import Schedule

    exe = resolve_executable('flapwing_sim', 'schedule')
    print('computing the stiffness schedule of the bench set (schedule --evaluate) ...')
    proc = subprocess.run(
        [
            str(exe),
            '--params',
            str(bench_vehicle()),
            '--out',
            str(out),
            '--evaluate',
            '--no-progress',
        ],
        text=True,
        capture_output=True,
        check=False,
        timeout=600,
    )
    out.mkdir(parents=True, exist_ok=True)
    (out / 'schedule.log').write_text(proc.stdout + proc.stderr)
    if proc.returncode != 0:
        msg = f'schedule failed with status {proc.returncode}:\n{proc.stderr[-2000:]}'
        raise RuntimeError(msg)
    print(proc.stdout.strip())
    return Schedule.load(out / 'schedule.yaml')


def _fmt(x: Any, spec: str) -> str:
    try:
        v = float(x)
    except (TypeError, ValueError):
        return '-'
    return '-' if math.isnan(v) else format(v, spec)


def summary_table(report: dict[str, Any], morphing: Any = None) -> str:
    """Per-frequency table: bench vs prior-model mean thrust, errors, identified model thrust.

    With ``morphing`` ``(schedule, reached)`` two columns more: the scheduled GJ at the step's
    frequency and the GJ the morphing node reached there (last one within 0.25 Hz).
    """
    header = (
        f'{"f [Hz]":>7} {"thrust meas [N]":>15} {"thrust sim [N]":>14} {"rmse [N]":>9} '
        f'{"nrmse":>6} {"corr":>6} {"shift [ms]":>10} {"identified [N]":>14}'
    )
    if morphing is not None:
        header += f' {"GJ sched [N m^2]":>16} {"GJ reached":>10}'
    rows = [header]
    ident_steps = (report.get('identification') or {}).get('steps', [])
    for s in report.get('steps', []):
        shift = s.get('time_shift')
        f = s.get('frequency')
        near = [st for st in ident_steps if f is not None and abs(st['frequency_hz'] - f) < 1e-6]
        rows.append(
            f'{_fmt(s.get("frequency"), ".2f"):>7} '
            f'{_fmt(s.get("measured_mean_thrust"), ".4f"):>15} '
            f'{_fmt(s.get("simulated_mean_thrust"), ".4f"):>14} '
            f'{_fmt(s.get("thrust_rmse"), ".4f"):>9} '
            f'{_fmt(s.get("thrust_nrmse"), ".3f"):>6} '
            f'{_fmt(s.get("thrust_correlation"), ".3f"):>6} '
            f'{_fmt(None if shift is None else 1e3 * float(shift), ".2f"):>10} '
            f'{_fmt(near[0]["model_mean_thrust"] if near else None, ".4f"):>14}'
        )
        if morphing is not None:
            schedule, reached = morphing
            fm = float(s.get('frequency') or math.nan)
            gj_near = [g for fr, g in reached if abs(fr - fm) < 0.25]
            sched = float(schedule.lookup(fm)) if math.isfinite(fm) else math.nan
            last = gj_near[-1] if gj_near else None
            rows[-1] += f' {_fmt(sched, ".5f"):>16} {_fmt(last, ".5f"):>10}'
    return '\n'.join(rows)


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point."""
    args = build_parser().parse_args(argv)
    if args.bench is not None and not Path(args.bench).is_file():
        print(f'demo: --bench {args.bench}: no such file', file=sys.stderr)
        return 2
    if args.short:
        # 14 cycles: validate needs >= 5 whole compared cycles per step after settling margins.
        args.frequencies, args.dwell_cycles = '3,5', 14
    os.environ.setdefault('ROS_AUTOMATIC_DISCOVERY_RANGE', 'LOCALHOST')
    if os.environ['ROS_AUTOMATIC_DISCOVERY_RANGE'] != 'LOCALHOST':
        print('demo: refusing to run with discovery beyond LOCALHOST', file=sys.stderr)
        return 2
    try:
        ws_port, http_port = (int(x) for x in args.live_ports.split(','))
    except ValueError:
        print(
            f'demo: --live-ports {args.live_ports!r} is not WS,HTTP (e.g. 8765,8766)',
            file=sys.stderr,
        )
        return 2
    out = args.out or REPO / 'out' / time.strftime('demo-%Y%m%d-%H%M%S')
    out.mkdir(parents=True, exist_ok=False)
    log_path = out / 'graph.log'
    t0 = time.monotonic()
    print(f'flapwing demo: output in {out}')
    args.live_ws_port, args.live_http_port = loopback_port(ws_port), loopback_port(http_port)
    print(
        f'live view: bench page http://127.0.0.1:{args.live_http_port}/  '
        f'Foxglove WebSocket ws://127.0.0.1:{args.live_ws_port}  (STOP: not an emergency stop)'
    )
    steps = len(args.frequencies.split(','))
    schedule = None
    if args.morphing:
        try:
            schedule = make_schedule(out / 'schedule')
        except (RuntimeError, OSError, subprocess.TimeoutExpired) as err:
            print(f'demo: {err}', file=sys.stderr)
            return 1
    cal_file = None
    if args.calibrate:  # scripts/demo_calibrate.py: calibrate, then the programme with the file
        import demo_calibrate

        source = (('--load-model', args.rig_load_model) if args.rig_load_model
                  else ('--bench', str(bench_file(args))))  # fmt: skip
        cal_file = demo_calibrate.run_calibration(args, out, source, out / 'calibration.log')
        if cal_file is None:
            return 1
    specs = graph(args, out)
    if cal_file is not None:
        specs = demo_calibrate.with_calibration(specs, cal_file)
    progress = Progress(steps)
    with log_path.open('w') as log:
        runner = GraphRunner(
            specs,
            namespace=args.namespace,
            log=sys.stdout if args.verbose else log,
            on_line=(lambda n, ln: (log.write(f'[{n}] {ln}\n'), progress.on_line(n, ln)))
            if args.verbose
            else progress.on_line,
        )
        try:
            runner.start()
            progress.draw()
            state = runner.wait(timeout_s=600.0)
        except GraphError as err:
            progress.close()
            print(f'demo: the graph did not start: {err}\nlog: {log_path}', file=sys.stderr)
            return 1
        finally:
            codes = runner.stop()
        progress.close()
    print(
        f'graph stopped ({state}); exit status: ' + ', '.join(f'{k}={v}' for k, v in codes.items())
    )
    if state != 'done':
        print(f'demo: the programme did not complete ({state}); log: {log_path}', file=sys.stderr)
        return 1
    bag = out / 'bag'
    print('validating the bag offline ...')
    try:
        report = run_validate(bag, out)
    except (RuntimeError, OSError, subprocess.TimeoutExpired) as err:
        print(f'demo: {err}', file=sys.stderr)
        return 1
    print()
    print(summary_table(report, None if schedule is None else (schedule, progress.reached)))
    print(
        f'\nbag:     {bag}\nreport:  {out / "report" / "report.md"}\n'
        f'figures: {out / "report"}\nlog:     {log_path}\n'
        + (f'schedule: {out / "schedule"} (schedule.yaml, report.md)\n' if schedule else '')
        + f'total time {time.monotonic() - t0:.0f} s'
    )
    truth = None
    if not args.rig_load_model:
        from flapwing_rig.devices.virtual_bench import load_virtual_bench

        truth = load_virtual_bench(bench_file(args)).truth()
    print(f'\nidentification (simulator and estimator started from U = '
          f'{PRIOR_FORWARD_SPEED:.2f} m/s; the truth is the virtual bench file):')  # fmt: skip
    print('\n'.join(identification_summary(report, truth)))
    if cal_file is not None:
        print(f'\ncalibration loaded by the rig node ({cal_file}), beside the virtual bench:')
        bench = None if args.rig_load_model else bench_file(args)
        print('\n'.join(demo_calibrate.calibration_summary(cal_file, bench)))
    return 0


if __name__ == '__main__':
    sys.exit(main())
