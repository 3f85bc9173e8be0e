"""``virtual_rig``: an emulated flapwing rig behind a pseudo-terminal, for hosts without hardware.

Serve mode (default) starts the rig in real time behind a pty and prints the device path as the
first line of stdout; point the rig node at it with ``device.backend: serial`` and
``device.port: <path>`` (or ``--link PATH`` for a stable symlink that survives reconnects). It
runs until SIGINT/SIGTERM or ``--duration``.

Record mode (``--record FILE``) simulates offline (faster than real time) with the motor at
``--voltage`` and writes the device's byte stream to FILE, plus ``FILE.json`` with the rig
configuration and its counters (faults injected), for replay tests and the ``replay`` backend.

Examples::

    virtual_rig                                # prints e.g. /dev/pts/3
    virtual_rig --corrupt-rate 0.01 --seed 7 --link /tmp/flapwing-rig
    virtual_rig --disconnect-at 10 --reconnect-after 2 --link /tmp/flapwing-rig
    virtual_rig --record stream.bin --duration 2 --voltage 6 --corrupt-rate 0.01
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import signal
import sys
import threading
import time
from collections.abc import Sequence
from pathlib import Path
from types import FrameType
from typing import Any

from flapwing_rig.devices.config import DeviceConfig, nest_mapping
from flapwing_rig.devices.pty_bridge import RigBridge
from flapwing_rig.devices.virtual_device import make_load_model
from flapwing_rig.devices.virtual_rig import VirtualRig, VirtualRigConfig
from flapwing_rig.errors import ConfigError, DeviceError
from flapwing_rig.protocol import MotorCommand, MotorMode

__all__ = ['build_parser', 'main']

# CLI option -> (section, field) of VirtualRigConfig.
_RIG_OPTIONS = {
    'rate': ('firmware', 'sample_rate_hz'),
    'watchdog': ('firmware', 'watchdog_s'),
    'corrupt_rate': ('faults', 'corrupt_rate'),
    'truncate_rate': ('faults', 'truncate_rate'),
    'drop_rate': ('faults', 'drop_byte_rate'),
    'garbage_rate': ('faults', 'garbage_rate'),
    'disconnect_at': ('faults', 'disconnect_at_s'),
    'reconnect_after': ('faults', 'reconnect_after_s'),
    'saturate_at': ('faults', 'saturate_at_s'),
    'saturate_for': ('faults', 'saturate_for_s'),
    'saturate_axis': ('faults', 'saturate_axis'),
    'stall_at': ('faults', 'stall_at_s'),
    'stall_for': ('faults', 'stall_for_s'),
}


def build_parser() -> argparse.ArgumentParser:
    """The command-line interface."""
    p = argparse.ArgumentParser(
        prog='virtual_rig',
        description=__doc__.split('\n\n')[0] if __doc__ else None,
        epilog='Times are device time in seconds since start; rates are probabilities.',
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument(
        '--config',
        type=Path,
        help='rig.yaml (ROS parameter file); its device.virtual section sets the defaults',
    )
    g = p.add_argument_group('rig')
    g.add_argument('--rate', type=int, help='SAMPLE rate [Hz] (default 2000)')
    g.add_argument('--seed', type=int, help='random seed; -1 for fresh entropy (default 0)')
    g.add_argument('--noise-scale', type=float, help='scale every noise/drift term (0: none)')
    g.add_argument('--watchdog', type=float, help='device watchdog [s] (default 0.2)')
    g.add_argument(
        '--load-model', help="'harmonic' (default), 'core' (flapwing_sim model) or a .npz table"
    )
    g.add_argument(
        '--load-file',
        type=Path,
        help='known static loads: poll this JSON file ({"force_x_n", "force_z_n", "flap_deg"}, '
        'written by `calibrate --load-file`) and hang its load on the load cell',
    )
    g.add_argument(
        '--bench',
        type=Path,
        help='virtual bench truth (config/virtual_bench.yaml layout; keys left out take the '
        "shipped default's values): the wing (model core table) and the bench terms; "
        'overrides --load-model and the sensor/mechanism/motor defaults',
    )
    f = p.add_argument_group('faults')
    f.add_argument('--corrupt-rate', type=float, help='per frame: flip one bit')
    f.add_argument('--truncate-rate', type=float, help='per frame: cut it short')
    f.add_argument('--drop-rate', type=float, help='per byte: drop it')
    f.add_argument('--garbage-rate', type=float, help='per frame: random bytes before it')
    f.add_argument('--disconnect-at', type=float, help='close the pty at this time [s]')
    f.add_argument('--reconnect-after', type=float, help='new pty this long after [s]')
    f.add_argument('--saturate-at', type=float, help='load channel(s) at the ADC rail from [s]')
    f.add_argument('--saturate-for', type=float, help='... for this long [s]')
    f.add_argument('--saturate-axis', choices=['x', 'z', 'both'], help='which channel')
    f.add_argument('--stall-at', type=float, help='jam the mechanism at this time [s]')
    f.add_argument('--stall-for', type=float, help='... for this long [s]')
    s = p.add_argument_group('serve mode')
    s.add_argument('--link', type=Path, help='keep a symlink at PATH to the current pty')
    s.add_argument('--duration', type=float, help='stop after this long [s] (serve: forever)')
    s.add_argument('--stats-every', type=float, help='print JSON counters to stderr every S s')
    r = p.add_argument_group('record mode')
    r.add_argument('--record', type=Path, help='write the byte stream offline to FILE')
    r.add_argument('--voltage', type=float, default=6.0, help='motor voltage [V] (default 6)')
    r.add_argument('--record-from', type=float, default=0.0, help='skip the first S s')
    return p


def _rig_config(args: argparse.Namespace) -> tuple[VirtualRigConfig, str]:
    """VirtualRigConfig and load-model name from --config and the CLI overrides."""
    virtual: dict[str, Any] = {}
    if args.config is not None:
        virtual = _virtual_section(args.config)
    for option, (section, name) in _RIG_OPTIONS.items():
        value = getattr(args, option)
        if value is not None:
            virtual.setdefault(section, {})[name] = value
    if args.seed is not None:
        virtual['seed'] = args.seed
    if args.noise_scale is not None:
        virtual['noise_scale'] = args.noise_scale
    if args.load_model is not None:
        virtual['load_model'] = args.load_model
    if args.load_file is not None:
        virtual['load_file'] = str(args.load_file)
    config = DeviceConfig.from_mapping({'virtual': virtual})
    return config.virtual.rig, config.virtual.load_model


def _virtual_section(path: Path) -> dict[str, Any]:
    import yaml

    try:
        data = yaml.safe_load(path.read_text())
    except (OSError, yaml.YAMLError) as err:
        msg = f'--config {path}: {err}'
        raise ConfigError(msg) from err
    if not isinstance(data, dict):
        msg = f'--config {path}: not a mapping'
        raise ConfigError(msg)
    for value in data.values():  # ROS parameter file: <node or /**>: ros__parameters: ...
        if isinstance(value, dict) and 'ros__parameters' in value:
            data = value['ros__parameters']
            break
    device = nest_mapping(data).get('device', {})
    virtual = device.get('virtual', {}) if isinstance(device, dict) else {}
    return dict(virtual)


def _record(args: argparse.Namespace, rig: VirtualRig) -> int:
    duration = args.duration if args.duration is not None else 2.0
    if not 0.0 <= args.record_from < duration:
        msg = f'--record-from {args.record_from} must be in [0, --duration {duration})'
        raise ConfigError(msg)
    command = [(0.0, MotorCommand(MotorMode.VOLTAGE, args.voltage, ramp_rate=20.0))]
    if args.record_from > 0:
        rig.generate(args.record_from, command)  # warm-up, not recorded
        command = []
    before = dataclasses.asdict(rig.stats)
    data = rig.generate(duration - args.record_from, command)
    window = {k: v - before[k] for k, v in dataclasses.asdict(rig.stats).items()}
    args.record.write_bytes(data)
    summary = {
        'file': args.record.name,
        'bytes': len(data),
        'duration_s': duration,
        'record_from_s': args.record_from,
        'voltage_v': args.voltage,
        'rig_stats': window,
        'rig_config': _jsonable(dataclasses.asdict(rig.config)),
        'command': 'virtual_rig ' + ' '.join(sys.argv[1:]),
    }
    sidecar = args.record.with_name(args.record.name + '.json')
    sidecar.write_text(json.dumps(summary, indent=2) + '\n')
    print(json.dumps({k: summary[k] for k in ('file', 'bytes', 'rig_stats')}))
    return 0


def _jsonable(obj: Any) -> Any:
    if isinstance(obj, float) and not math.isfinite(obj):
        return str(obj)
    if isinstance(obj, dict):
        return {k: _jsonable(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [_jsonable(v) for v in obj]
    return obj


def _serve(args: argparse.Namespace, rig: VirtualRig) -> int:
    stop = threading.Event()

    def _on_signal(signum: int, frame: FrameType | None) -> None:
        del signum, frame
        stop.set()

    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, _on_signal)
    bridge = RigBridge(rig, transport='pty', link_path=args.link)
    path = bridge.start()
    print(path, flush=True)
    t0 = time.monotonic()
    deadline = t0 + args.duration if args.duration is not None else math.inf
    next_stats = t0 + args.stats_every if args.stats_every else math.inf
    try:
        while not stop.is_set() and time.monotonic() < deadline:
            stop.wait(min(0.1, max(0.0, deadline - time.monotonic())))
            if bridge.error is not None:
                print(f'virtual_rig: bridge failed: {bridge.error!r}', file=sys.stderr)
                return 1
            if time.monotonic() >= next_stats:
                next_stats += args.stats_every
                _print_stats(bridge, rig)
    finally:
        bridge.stop()
        if args.link is not None:
            args.link.unlink(missing_ok=True)
    _print_stats(bridge, rig)
    return 0


def _print_stats(bridge: RigBridge, rig: VirtualRig) -> None:
    state = rig.state
    line = {
        'time_s': round(state.time_s, 3),
        'frequency_hz': round(state.frequency_hz, 4),
        'voltage_v': round(state.voltage_v, 3),
        'status': int(state.status),
        'link_up': state.link_up,
        'rig': dataclasses.asdict(rig.stats),
        'bridge': dataclasses.asdict(bridge.stats),
    }
    print(json.dumps(line), file=sys.stderr, flush=True)


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of ``virtual_rig``; returns the exit status (2: bad options)."""
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        rig_config, load_model = _rig_config(args)
        if args.bench is not None:
            from flapwing_rig.devices.virtual_bench import load_virtual_bench

            bench = load_virtual_bench(args.bench)
            rig_config = bench.rig_config(
                seed=rig_config.seed, noise_scale=rig_config.noise_scale, base=rig_config
            )
            print(f'virtual_rig: bench {bench.source}: {bench.truth()}', file=sys.stderr)
            rig = VirtualRig(rig_config, bench.load_model())
        else:
            rig = VirtualRig(rig_config, make_load_model(load_model))
        if args.record is not None:
            return _record(args, rig)
        return _serve(args, rig)
    except (ConfigError, DeviceError, OSError) as err:
        print(f'virtual_rig: {err}', file=sys.stderr)
        return 2


if __name__ == '__main__':
    sys.exit(main())
