"""Hostile host input against both rig devices (issue 31): a seeded fuzz campaign over the pty.

For each target (``emulated_mcu``: the firmware ELF on simavr; ``virtual_rig``: the Python
device) and each input kind (``garbage``, ``heartbeats``, ``fuzz``; see
:mod:`flapwing_rig.link_fuzz`) at each input rate, prints: inputs sent, SAMPLE rate, longest
SAMPLE gap, resets, MOTOR/TARE frames answered / accepted by the decoder, spurious motor starts,
watchdog trips, host bytes the firmware dropped, the device clock per real second; then the
watchdog phases (garbage at 50 kB/s and refused MOTOR frames at 20 Hz with no heartbeat: time
from the last frame that feeds the watchdog to the motor stop; garbage at 45 kB/s with a
HEARTBEAT every 20 ms: no trip expected). The emulated chip's rates, gaps and watchdog times
are simulated time at the harness (the chip's real time); the virtual rig's are host wall time.

Targets (issue 31): 0 resets, 0 spurious starts, longest gap < 20 ms, rate within 0.5 % of
2000/s, watchdog <= 200 ms + one control period (4 ms), every MOTOR/TARE answered. The last
line says which were missed. The ratio asked of benchmarks is the SAMPLE rate against the
device's nominal 2000/s, per row.

``--cpu-budget`` instead measures the emulated chip's CPU budget without host input (busy
fraction, SAMPLE rate, skipped ticks and the mean ``tick()`` length with the motor stopped, at
3 V and at 5 Hz; ``--firmware-dir`` runs another build, e.g. an older firmware of protocol v1,
on the same harness: the commands then go out as v1 frames).

Run (after ``make firmware``; about ``--minutes`` in all)::

    .venv/bin/python benchmarks/link_fuzz.py --minutes 3
    .venv/bin/python benchmarks/link_fuzz.py --minutes 1 --targets emulated_mcu --seed 4
    .venv/bin/python benchmarks/link_fuzz.py --cpu-budget
"""

from __future__ import annotations

import argparse
import math
import sys
import tempfile
import time
from pathlib import Path

from tqdm import tqdm

from flapwing_rig.link_fuzz import (
    HEADER,
    INPUT_KINDS,
    Campaign,
    EmulatedTarget,
    PhaseResult,
    _Link,
    started,
)
from flapwing_rig.protocol import GetVersion, Heartbeat, MotorCommand, MotorMode, encode

NOMINAL_HZ = 2000.0
WATCHDOG_LIMIT_MS = 204.0  # 200 ms + one 4 ms control period (firmware/src/config.h)


def _misses(r: PhaseResult) -> list[str]:
    out = []
    if r.resets:
        out.append(f'{r.resets} resets')
    if r.spurious_starts:
        out.append(f'{r.spurious_starts} spurious starts')
    if not r.max_gap_ms < 20.0:
        out.append(f'gap {r.max_gap_ms:.1f} ms')
    if abs(r.sample_rate_hz / NOMINAL_HZ - 1.0) > 0.005:
        out.append(f'rate {r.sample_rate_hz:.1f}/s')
    if math.isfinite(r.watchdog_ms) and r.watchdog_ms > WATCHDOG_LIMIT_MS:
        out.append(f'watchdog {r.watchdog_ms:.1f} ms')
    if (
        r.phase.startswith('watchdog:')
        and r.kind != 'heartbeats+garbage'
        and not math.isfinite(r.watchdog_ms)
    ):
        out.append('watchdog never tripped')
    if r.false_trips:
        out.append(f'{r.false_trips} false watchdog trips')
    if r.kind == 'heartbeats+garbage' and r.trips and not r.false_trips:
        out.append(f'{r.trips} watchdog trips, this host silent {r.host_silent_ms:.0f} ms')
    if r.answered < r.commands:
        out.append(f'{r.commands - r.answered} of {r.commands} MOTOR/TARE unanswered')
    return out


def cpu_budget(firmware_dir: Path | None, version: int) -> None:
    """The chip's busy fraction etc. at rest, motor stopped / 3 V / 5 Hz (heartbeats only)."""
    target = EmulatedTarget(Path(tempfile.mkdtemp(prefix='link_fuzz-')), firmware_dir)
    target.start()
    link = _Link(target.link)
    seq = 0

    def send(frame: object) -> None:
        nonlocal seq
        seq = (seq + 1) & 0xFFFF
        link.write(encode(frame, seq=seq, version=version))  # type: ignore[arg-type]

    def idle(seconds: float) -> None:
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            send(Heartbeat(0))
            time.sleep(0.02)

    try:
        send(GetVersion())
        idle(1.0)
        print('state            busy  SAMPLE/s  ticks skipped  tick() mean [cycles] (of 8000)')
        for label, cmd in (
            ('motor stopped', MotorCommand(MotorMode.STOP)),
            ('VOLTAGE 3 V', MotorCommand(MotorMode.VOLTAGE, 3.0, 100.0)),
            ('FREQUENCY 5 Hz', MotorCommand(MotorMode.FREQUENCY, 5.0, 100.0)),
        ):
            send(cmd)
            idle(0.5)
            a = target.harness_stats()
            idle(3.0)
            b = target.harness_stats()
            assert a is not None
            assert b is not None
            rate = (b['device']['samples'] - a['device']['samples']) / (b['t_s'] - a['t_s'])
            fa, fb = a['firmware'], b['firmware']
            skipped = fb.get('ticks_missed', 0) - fa.get('ticks_missed', 0)
            mean = fb.get('tick_cycles_avg', float('nan'))
            print(f'{label:15s} {b["cpu_busy_window"]:5.3f} {rate:9.1f} {skipped:14d}  {mean}')
        send(MotorCommand(MotorMode.STOP))
        idle(0.3)
    finally:
        link.close()
        target.stop()
    print('busy: the last 0.1 s of each 3 s window (cpu_busy_window); ratio SAMPLE/s / 2000')


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
    p.add_argument('--minutes', type=float, default=3.0, help='about this long in all [min]')
    p.add_argument('--seed', type=int, default=31, help='seed of the inputs')
    p.add_argument('--targets', nargs='+', default=['emulated_mcu', 'virtual_rig'],
                   choices=['emulated_mcu', 'virtual_rig'])  # fmt: skip
    p.add_argument('--rates', type=float, nargs='+', default=[10e3, 20e3, 45e3, 100e3],
                   help='input rates [bytes/s]; 100000 is the 1 Mbaud link full')  # fmt: skip
    p.add_argument('--kinds', nargs='+', default=list(INPUT_KINDS), choices=INPUT_KINDS)
    p.add_argument('--cpu-budget', action='store_true', help='the chip at rest instead')
    p.add_argument('--firmware-dir', type=Path, help='--cpu-budget: another firmware build')
    p.add_argument('--protocol', type=int, default=2, choices=[1, 2],
                   help='--cpu-budget: frames sent as this version (1: v1 firmware)')  # fmt: skip
    args = p.parse_args()
    if args.cpu_budget:
        cpu_budget(args.firmware_dir, args.protocol)
        return 0
    if not args.minutes > 0:
        p.error('--minutes must be > 0')
    phases = len(args.kinds) * len(args.rates) + 3
    # each phase costs its length plus ~1.5 s of settling
    phase_s = max(1.0, args.minutes * 60.0 / len(args.targets) / phases - 1.5)
    print(f'link_fuzz: seed {args.seed}, {phases} phases of {phase_s:.1f} s per target')
    print(HEADER)
    missed: list[str] = []
    bar = tqdm(total=phases * len(args.targets), desc='phases', file=sys.stderr)
    for name in args.targets:
        with started(name) as target:
            camp = Campaign(
                target, seed=args.seed, progress=lambda line: (print(line), bar.update(1))
            )
            try:
                results = camp.run(phase_s, tuple(args.rates), tuple(args.kinds))
            finally:
                camp.close()
        for r in results:
            missed += [f'{r.target} {r.phase}: {m}' for m in _misses(r)]
    bar.close()
    print('ratio = SAMPLE/s / 2000 per row; targets missed:' if missed else 'all targets met')
    for m in missed:
        print('  ' + m)
    return 0


if __name__ == '__main__':
    sys.exit(main())
