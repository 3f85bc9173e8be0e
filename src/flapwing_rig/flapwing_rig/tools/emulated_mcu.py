"""``emulated_mcu``: the rig firmware's real ELF on an emulated ATmega2560, behind a pty.

Starts the simavr harness (``firmware/build/flapwing_simavr``, C against libsimavr) on the
firmware ELF (``firmware/build/mega2560/flapwing.elf``) and serves the bench physics to it
from the virtual rig's Python models (:mod:`flapwing_rig.devices.mcu_physics`). The chip's UART
is a pseudo-terminal with a symlink at ``--link``; point the rig node at it with
``device.backend: serial`` and ``device.port: PATH``, exactly as at the board on /dev/ttyACM0.
Runs at real time until SIGINT/SIGTERM or ``--duration``.

Both binaries are built by ``make firmware`` (and by the set-up); they are looked up in
``--firmware-dir``, then ``$FLAPWING_FIRMWARE_DIR``, then ``firmware/`` of the source tree.
The harness's events (JSON lines: pty, ready, motor_on/motor_off with the time since the last
host byte, stats with the firmware's decoder counters read from RAM, exit) are logged to stderr
and, with ``--events FILE``, written to FILE. The first line on stdout is the port path.
SIGUSR2 resets the chip as its reset pin would (MCUSR: external reset), to see the firmware
announce the restart and the host treat it as a stop. SIGUSR1 pins load channel x at the ADC
rail (again: releases it), e.g. to see the firmware's
over-force trip and saturation bits.

Examples::

    emulated_mcu --link /tmp/flapwing-mcu
    emulated_mcu --link /tmp/flapwing-mcu --motor-hz-per-volt 1.0 --events out/mcu.jsonl
    emulated_mcu --link /tmp/flapwing-mcu --saturate-at 5 --saturate-axis x
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import json
import math
import os
import shutil
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Sequence
from pathlib import Path
from types import FrameType
from typing import IO, Any

from flapwing_rig.devices.config import DeviceConfig
from flapwing_rig.devices.mcu_physics import OUT_MSG, McuBench, McuBenchConfig, PwmBatch
from flapwing_rig.devices.virtual_device import make_load_model
from flapwing_rig.errors import ConfigError, DeviceError
from flapwing_sim.realtime import set_fifo

__all__ = ['FirmwarePaths', 'build_parser', 'find_firmware', 'main']

_ENV_DIR = 'FLAPWING_FIRMWARE_DIR'
_ELF = Path('build/mega2560/flapwing.elf')
_HARNESS = Path('build/flapwing_simavr')
_LEAD_BATCHES = 4  # inputs run 4 batches (80 ms at 2 kHz) ahead of the chip


class FirmwarePaths:
    """Where the ELF and the harness binary are.

    Attributes:
        root: The firmware directory.
        elf: Firmware ELF for the ATmega2560.
        harness: The simavr harness executable.
    """

    def __init__(self, root: Path) -> None:
        self.root = root
        self.elf = root / _ELF
        self.harness = root / _HARNESS


def _candidates(explicit: Path | None) -> list[Path]:
    out: list[Path] = []
    if explicit is not None:
        return [explicit]
    env = os.environ.get(_ENV_DIR)
    if env:
        return [Path(env)]
    for start in (Path.cwd(), Path(__file__).resolve()):
        for parent in (start, *start.parents):
            if (parent / 'firmware' / 'Makefile').is_file():
                out.append(parent / 'firmware')
                break
    return out


def find_firmware(explicit: Path | None = None) -> FirmwarePaths:
    """Locate the built firmware ELF and harness.

    Args:
        explicit: ``--firmware-dir`` if given.

    Raises:
        ConfigError: Not found or not built, naming where it looked and how to build.
    """
    looked = _candidates(explicit)
    for root in looked:
        paths = FirmwarePaths(root)
        if paths.elf.is_file() and paths.harness.is_file():
            return paths
    where = ', '.join(str(p) for p in looked) or '(no firmware/ directory above the cwd)'
    msg = (
        f'firmware not built: need {_ELF} and {_HARNESS} under --firmware-dir / ${_ENV_DIR} /'
        f' the source tree (looked in {where}); run `make firmware` in the repository'
    )
    raise ConfigError(msg)


def build_parser() -> argparse.ArgumentParser:
    """The command-line interface."""
    p = argparse.ArgumentParser(
        prog='emulated_mcu',
        description=__doc__.split('\n\n')[0] if __doc__ else None,
        epilog='Times are device time in seconds since start.',
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument('--link', type=Path, required=True, help='symlink to the chip UART pty')
    p.add_argument('--firmware-dir', type=Path, help=f'firmware/ directory (or ${_ENV_DIR})')
    p.add_argument('--duration', type=float, help='stop after this long [s] (default: forever)')
    p.add_argument('--events', type=Path, help='write the harness events (JSON lines) to FILE')
    p.add_argument('--stats-every', type=float, default=1.0, help='stats event period [s]')
    p.add_argument(
        '--realtime-priority',
        type=int,
        default=0,
        metavar='N',
        help='SCHED_FIFO priority 1-99 for the harness and the physics side, 0 for normal '
        'scheduling (default). The emulated chip stands in for a microcontroller with a core '
        'of its own: on a loaded PC a normal-priority harness waits in the run queue and falls '
        'behind real time. Needs CAP_SYS_NICE; without it a warning, then normal scheduling',
    )
    g = p.add_argument_group('bench (the virtual rig models around the chip)')
    g.add_argument('--seed', type=int, default=0, help='random seed; -1 fresh entropy')
    g.add_argument('--noise-scale', type=float, help='scale every noise/drift term (0: none)')
    g.add_argument('--load-model', default='harmonic', help="'harmonic', 'core' or a .npz")
    g.add_argument(
        '--bench',
        type=Path,
        help='virtual bench truth (config/virtual_bench.yaml layout), as virtual_rig --bench: '
        'the wing and the bench terms around the chip (replaces --load-model)',
    )
    g.add_argument('--supply-v', type=float, default=15.0, help='motor supply [V] (1-32)')
    g.add_argument(
        '--load-file',
        type=Path,
        help='known static loads: poll this JSON file (written by `calibrate --load-file`) and '
        "hang its load on the plant's load cell",
    )
    g.add_argument(
        '--motor-hz-per-volt',
        type=float,
        help='plant motor slope [Hz/V] (default 1.25, the firmware nominal; change it to see'
        ' the frequency loop correct the feed-forward)',
    )
    g.add_argument('--saturate-at', type=float, help='load channel(s) at the ADC rail from [s]')
    g.add_argument('--saturate-for', type=float, help='... for this long [s]')
    g.add_argument('--saturate-axis', choices=['x', 'z', 'both'], help='which channel')
    g.add_argument('--stall-at', type=float, help='jam the mechanism at this time [s]')
    g.add_argument('--stall-for', type=float, help='... for this long [s]')
    g.add_argument(
        '--fixed-inputs',
        metavar='X,Z,FLAP,SUPPLY_MV,MOTOR_MV,CURRENT_MA',
        help='constant sensor inputs instead of the bench physics: load counts x and z, flap '
        'counts, supply / motor voltage [mV] and motor current [mA] (tests of the front end)',
    )
    return p


def _fixed_inputs(text: str | None) -> tuple[int, int, int, int, int, int] | None:
    if text is None:
        return None
    try:
        values = tuple(int(v) for v in text.split(','))
    except ValueError:
        values = ()
    if len(values) != 6:
        msg = f'--fixed-inputs {text!r}: six integers X,Z,FLAP,SUPPLY_MV,MOTOR_MV,CURRENT_MA'
        raise ConfigError(msg)
    x, z, flap, supply, motor, current = values
    return x, z, flap, supply, motor, current


def _bench_config(args: argparse.Namespace) -> tuple[McuBenchConfig, str]:
    virtual: dict[str, Any] = {'seed': args.seed, 'load_model': args.load_model}
    if args.noise_scale is not None:
        virtual['noise_scale'] = args.noise_scale
    if args.load_file is not None:
        virtual['load_file'] = str(args.load_file)
    if args.motor_hz_per_volt is not None:
        virtual['motor'] = {'hz_per_volt': args.motor_hz_per_volt}
    faults = {
        'saturate_at_s': args.saturate_at,
        'saturate_for_s': args.saturate_for,
        'saturate_axis': args.saturate_axis,
        'stall_at_s': args.stall_at,
        'stall_for_s': args.stall_for,
    }
    faults = {k: v for k, v in faults.items() if v is not None}
    if faults:
        virtual['faults'] = faults
    config = DeviceConfig.from_mapping({'virtual': virtual})
    bench = McuBenchConfig(
        rig=config.virtual.rig,
        supply_v=args.supply_v,
        fixed_inputs=_fixed_inputs(args.fixed_inputs),
    )
    return bench, args.load_model


def _set_fifo(pid: int, priority: int) -> str | None:
    """SCHED_FIFO at ``priority`` for every thread of process ``pid``; the problem, if any."""
    err = set_fifo(pid, priority)
    if err is None:
        return None
    return f'--realtime-priority {priority}: cannot set SCHED_FIFO ({err}); normal scheduling'


def _diag_address(elf: Path) -> int:
    """SRAM address of the firmware's ``fw_diag`` (0: unknown, no stats from RAM)."""
    nm = shutil.which('avr-nm')
    if nm is None:
        return 0
    out = subprocess.run([nm, str(elf)], capture_output=True, text=True, check=False).stdout
    for line in out.splitlines():
        parts = line.split()
        if len(parts) == 3 and parts[2] == 'fw_diag':
            return int(parts[0], 16)
    return 0


class _EventPump(threading.Thread):
    """Reads the harness's JSON lines: logs them, keeps the last of each kind, writes a file."""

    def __init__(self, stream: IO[str], sink: IO[str] | None) -> None:
        super().__init__(name='emulated_mcu-events', daemon=True)
        self.stream, self.sink = stream, sink
        self.last: dict[str, dict[str, Any]] = {}
        self.ready = threading.Event()

    def run(self) -> None:
        for line in self.stream:
            text = line.strip()
            if not text:
                continue
            try:
                event = json.loads(text)
            except json.JSONDecodeError:
                event = {'event': 'text', 'text': text}
            kind = str(event.get('event', ''))
            self.last[kind] = event
            if self.sink is not None:
                self.sink.write(json.dumps(event) + '\n')
                self.sink.flush()
            if kind == 'pty':
                print(f'emulated_mcu: chip UART at {event["link"]} -> {event["path"]}',
                      file=sys.stderr, flush=True)  # fmt: skip
                print(event['link'] or event['path'], flush=True)  # first stdout line: the port
            elif kind in ('motor_on', 'motor_off', 'late', 'exit'):
                print(f'emulated_mcu: {text}', file=sys.stderr, flush=True)
            if kind == 'ready':
                self.ready.set()


def _serve(args: argparse.Namespace, paths: FirmwarePaths, bench: McuBench) -> int:
    stop = threading.Event()

    def _on_signal(signum: int, frame: FrameType | None) -> None:
        del signum, frame
        stop.set()

    def _on_usr1(signum: int, frame: FrameType | None) -> None:
        del signum, frame
        bench.toggle_saturation()

    harness: list[subprocess.Popen[str]] = []

    def _on_usr2(signum: int, frame: FrameType | None) -> None:
        del signum, frame
        if harness:
            harness[0].send_signal(signal.SIGUSR2)  # the harness resets the chip

    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, _on_signal)
    signal.signal(signal.SIGUSR1, _on_usr1)
    signal.signal(signal.SIGUSR2, _on_usr2)
    ours, theirs = socket.socketpair(socket.AF_UNIX, socket.SOCK_STREAM)
    cmd = [
        str(paths.harness),
        '--elf', str(paths.elf),
        '--link', str(args.link),
        '--phys-fd', str(theirs.fileno()),
        '--batch', str(bench.config.batch),
        '--lead', str(_LEAD_BATCHES),
        '--sample-rate', str(bench.sample_rate_hz),
        '--diag-addr', hex(_diag_address(paths.elf)),
        '--stats-period-s', str(args.stats_every),
    ]  # fmt: skip
    sink = args.events.open('w') if args.events is not None else None
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, text=True, pass_fds=(theirs.fileno(),))
    harness.append(proc)
    theirs.close()
    assert proc.stdout is not None
    pump = _EventPump(proc.stdout, sink)
    pump.start()
    if args.realtime_priority:
        # the harness and this process (the physics it waits for), every thread of both
        for pid in (proc.pid, os.getpid()):
            problem = _set_fifo(pid, args.realtime_priority)
            if problem is not None:
                print(f'emulated_mcu: {problem}', file=sys.stderr, flush=True)
                break
    t0 = time.monotonic()
    deadline = t0 + args.duration if args.duration is not None else math.inf
    status = 0
    try:
        for _ in range(_LEAD_BATCHES):
            ours.sendall(bench.step(0.0))
        ours.settimeout(0.5)
        buf = b''
        while not stop.is_set() and time.monotonic() < deadline:
            try:
                chunk = ours.recv(OUT_MSG.size - len(buf))
            except TimeoutError:
                if proc.poll() is not None:
                    break
                continue
            if not chunk:
                break
            buf += chunk
            if len(buf) < OUT_MSG.size:
                continue
            pwm = PwmBatch.unpack(buf)
            buf = b''
            ours.sendall(bench.step(bench.applied_voltage(pwm)))
    except OSError as err:
        if proc.poll() is None:
            print(f'emulated_mcu: physics link failed: {err}', file=sys.stderr)
            status = 1
    finally:
        ours.close()  # the harness ends when the physics side closes
        with contextlib.suppress(subprocess.TimeoutExpired):
            proc.wait(timeout=3.0)
        if proc.poll() is None:
            proc.terminate()
            proc.wait(timeout=3.0)
        pump.join(timeout=2.0)
        if sink is not None:
            sink.close()
    rc = proc.returncode
    if rc not in (0, -signal.SIGTERM) and status == 0:
        print(f'emulated_mcu: harness exited with {rc}', file=sys.stderr)
        status = 1
    return status


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of ``emulated_mcu``; returns the exit status (2: bad options / not built)."""
    parser = build_parser()
    args = parser.parse_args(argv)
    if not 0 <= args.realtime_priority <= 99:
        parser.error(f'--realtime-priority must be in [0, 99] (got {args.realtime_priority})')
    try:
        paths = find_firmware(args.firmware_dir)
        config, load_model = _bench_config(args)
        if args.bench is not None:
            from flapwing_rig.devices.virtual_bench import load_virtual_bench

            truth = load_virtual_bench(args.bench)
            rig = truth.rig_config(
                seed=config.rig.seed, noise_scale=config.rig.noise_scale, base=config.rig
            )
            print(f'emulated_mcu: bench {truth.source}: {truth.truth()}', file=sys.stderr)
            bench = McuBench(dataclasses.replace(config, rig=rig), truth.load_model())
        else:
            bench = McuBench(config, make_load_model(load_model))
        return _serve(args, paths, bench)
    except (ConfigError, DeviceError, OSError) as err:
        print(f'emulated_mcu: {err}', file=sys.stderr)
        return 2


if __name__ == '__main__':
    sys.exit(main())
