"""``make demo ARGS=--calibrate``: calibrate the virtual bench first, then run with the result.

:func:`run_calibration` starts a small graph (the virtual rig behind a pty with a load file, the
rig node on it, and ``calibrate --plan config/calibration_plan.yaml --yes --load-file``) and
writes ``<out>/calibration.yaml``; :func:`with_calibration` gives the demo graph's rig node that
file (``calibration_file``); :func:`calibration_summary` prints the fitted values beside the
virtual bench's truth (its sensor: nominal counts/N times ``bench.gain_*``, ``bench.crosstalk_*``,
offsets shifted by ``bench.offset_*_n``). Kept apart from demo.py's graph and summary.
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import re
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import yaml
from ament_index_python.packages import get_package_share_directory

from flapwing_rig.graph import GraphError, GraphRunner, ProcessSpec

__all__ = ['calibration_summary', 'run_calibration', 'with_calibration']


def _rig_share() -> Path:
    return Path(get_package_share_directory('flapwing_rig'))


def calibration_graph(
    args: argparse.Namespace, out: Path, rig_source: Sequence[str]
) -> list[ProcessSpec]:
    """Virtual rig (with a load file), rig node, and the calibration tool (ends the graph)."""
    share = _rig_share()
    tty = out / 'calibration_rig.tty'
    load_file = out / 'applied_load.json'
    return [
        ProcessSpec(
            name='virtual_rig',
            package='flapwing_rig',
            executable='virtual_rig',
            args=(
                '--link',
                str(tty),
                *rig_source,
                '--seed',
                '7',
                '--watchdog',
                '0.5',
                '--load-file',
                str(load_file),
            ),
            ready=re.escape(str(tty)) + '|/dev/pts/',
            # --bench tabulates the wing with the model core first (compiled kernels: seconds
            # from the cache, a minute or more after an edit of the kernel invalidated it)
            ready_timeout_s=240.0,
            is_node=False,
        ),
        ProcessSpec(
            name='rig',
            package='flapwing_rig',
            executable='rig',
            params_file=str(share / 'config' / 'rig.yaml'),
            parameters={
                'autostart': True,
                'device.backend': 'serial',
                'device.port': str(tty),
                'watchdog_timeout_s': 0.5,
            },
            ready='activated',
            stop_first=True,
        ),
        ProcessSpec(
            name='calibrate',
            package='flapwing_rig',
            executable='calibrate',
            args=(
                '--plan',
                str(share / 'config' / 'calibration_plan.yaml'),
                '--yes',
                '--load-file',
                str(load_file),
                '--out',
                str(out / 'calibration.yaml'),
            ),
            ends_graph=True,
        ),
    ]


def run_calibration(
    args: argparse.Namespace, out: Path, rig_source: Sequence[str], log_path: Path
) -> Path | None:
    """Run the calibration graph; the calibration file, or None (the reason printed)."""
    print('calibrating the virtual bench (config/calibration_plan.yaml) ...', flush=True)
    t0 = time.monotonic()
    steps = re.compile(r'^(step \d+/\d+ .*|fit .*|flap: .*|motor: .*|calibrate: wrote .*)$')

    def on_line(name: str, line: str) -> None:
        if name == 'calibrate' and steps.match(line.strip()):
            print(f'  calibrate: {line.strip()}', flush=True)

    with log_path.open('w') as log:
        runner = GraphRunner(
            calibration_graph(args, out, rig_source),
            namespace=args.namespace,
            log=log,
            on_line=on_line,
        )
        try:
            runner.start()
            state = runner.wait(timeout_s=300.0)
        except GraphError as err:
            print(
                f'demo: the calibration graph did not start: {err}\nlog: {log_path}',
                file=sys.stderr,
            )
            return None
        finally:
            runner.stop()
    path = out / 'calibration.yaml'
    if state != 'done' or not path.is_file():
        print(
            f'demo: the calibration did not complete ({state}); log: {log_path}', file=sys.stderr
        )
        return None
    print(f'calibration written: {path} ({time.monotonic() - t0:.0f} s)', flush=True)
    return path


def with_calibration(specs: list[ProcessSpec], calibration_file: Path) -> list[ProcessSpec]:
    """The demo graph with ``calibration_file`` given to its rig node."""
    out = []
    for spec in specs:
        if spec.package == 'flapwing_rig' and spec.executable == 'rig':
            params = {**spec.parameters, 'calibration_file': str(calibration_file)}
            spec = dataclasses.replace(spec, parameters=params)
        out.append(spec)
    return out


def _truth(bench_path: Path | None) -> dict[str, Any] | None:
    if bench_path is None:
        return None
    from flapwing_rig.devices.virtual_bench import load_virtual_bench

    rig = load_virtual_bench(bench_path).rig_config()
    s, m = rig.sensor, rig.motor
    return {
        'load_scale_n_per_count': [1.0 / s.counts_per_newton_x, 1.0 / s.counts_per_newton_z],
        'crosstalk_xz': s.crosstalk_xz,
        'crosstalk_zx': s.crosstalk_zx,
        'offset_t0_counts': [s.offset_x_counts, s.offset_z_counts],
        'flap_scale_rad_per_count': 1.0 / s.flap_counts_per_rad,
        'flap_offset_counts': s.flap_offset_counts,
        'motor_hz_per_v': m.hz_per_volt,
        'motor_deadband_v': m.deadband_v,
    }


def calibration_summary(path: Path, bench_path: Path | None) -> list[str]:
    """Fitted values (± SE) beside the virtual bench's truth."""
    doc = yaml.safe_load(path.read_text())
    cal, unc, fit = doc['calibration'], doc['uncertainty'], doc['fit']
    truth = _truth(bench_path) or {}
    rows: list[tuple[str, float, float, Any]] = []
    for i, axis in enumerate('xz'):
        rows.append(
            (
                f'load_scale_n_per_count.{axis}',
                cal['load_scale_n_per_count'][i],
                unc['load_scale_n_per_count'][i],
                truth.get('load_scale_n_per_count', [None, None])[i],
            )
        )
    se = fit['crosstalk_terms_se']
    rows.append(('crosstalk_xz', fit['crosstalk_xz'], se[0], truth.get('crosstalk_xz')))
    rows.append(('crosstalk_zx', fit['crosstalk_zx'], se[1], truth.get('crosstalk_zx')))
    for i, axis in enumerate('xz'):
        rows.append(
            (
                f'offset at t=0 [counts].{axis}',
                fit['offset_t0_counts'][i],
                fit['offset_t0_se_counts'][i],
                truth.get('offset_t0_counts', [None, None])[i],
            )
        )
    keys = ('flap_scale_rad_per_count', 'flap_offset_counts', 'motor_hz_per_v', 'motor_deadband_v')
    rows.extend(
        (key, cal[key], unc.get(key) or math.nan, truth.get(key)) for key in keys if key in cal
    )
    lines = [f'{"calibration":32s} {"fitted":>26s} {"truth":>13s}  error']
    for name, value, err, true in rows:
        if true is None:
            tail = f'{"-":>13s}'
        else:
            rel = (value - true) / abs(true) * 100 if 'scale' in name or 'motor' in name else None
            diff = f'{rel:+.3f} %' if rel is not None else f'{value - true:+.4g}'
            tail = f'{true:13.6g}  {diff}'
        lines.append(f'{name:32s} {value:14.6g} ± {err:9.2g} {tail}')
    lines.append(
        f'residuals: nonlinearity x {fit["nonlinearity_pct_fs"][0]:.3f} % FS, '
        f'z {fit["nonlinearity_pct_fs"][1]:.3f} % FS; '
        f'{len(fit["warnings"])} warning(s)'
    )
    lines.extend(f'  warning: {w}' for w in fit['warnings'])
    lines.append(
        "(offsets at device time 0: the bench's offset random walk before the first "
        'point is not observed, so their ± covers noise and linear drift only)'
    )
    return lines
