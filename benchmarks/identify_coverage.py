"""Coverage of the identification's standard errors on seeded virtual benches.

A ± is a claim: ``value ± stderr`` says the truth is within 2 standard errors about 95 % of the
time. This benchmark checks the claim. Each of ``--benches`` virtual benches draws its truth from
the ranges below (:data:`RANGES`: every key of ``virtual_bench.yaml``'s wing and ``bench:``
sections), runs in this machine's processes through the in-process virtual rig
(:func:`flapwing_rig.devices.virtual_bench.record_steps`: the wire protocol, the rig node's
calibration and flap tracker) and the pipeline ``validate`` runs
(:func:`flapwing_sim.core.pipeline.identify_run` with the default options, from the model prior
``bench_vehicle.yaml``), and compares every identified value with its truth. Printed: per
parameter and in total, how many were identified, how many of those lie within 1, 2 and 3
standard errors of the truth, the median |z|; and the time per bench.

The truths of the terms the rig's calibration transforms (gains, offsets, drifts, residual
cross-talk) are those the identification sees (``VirtualBench.calibrated_truth``); the group
delay's is ``delay + zeta / (pi f_n)``.

Run (after ``source scripts/env.sh``)::

    python benchmarks/identify_coverage.py                 # 20 benches, seed 1, 2 processes
    python benchmarks/identify_coverage.py --benches 40 --seed 7 --workers 2
"""

from __future__ import annotations

import argparse
import math
import os
import statistics
import sys
import time
from collections.abc import Mapping, Sequence
from concurrent.futures import ProcessPoolExecutor, as_completed
from typing import Any

import numpy as np

# The truth ranges: (low, high, scale) with scale 'lin' or 'log'. Wing keys: the two the
# virtual_bench.yaml wing sections set (numerics.steps_per_cycle, the emulation's resolution, is
# held at the file's 256). Bench keys: all of the bench: section. The cross-talk ranges are
# around the calibration's (config/rig.yaml: 0.03, -0.02), so the residual cross-talk spans
# +-0.03.
RANGES: dict[str, tuple[float, float, str]] = {
    'flight.forward_speed': (2.0, 5.0, 'lin'),
    'vehicle.torsional_stiffness': (0.03, 0.1, 'log'),
    'bench.delay_s': (0.0, 0.01, 'lin'),
    'bench.backlash_fraction': (0.0, 0.3, 'lin'),
    'bench.natural_frequency_hz': (80.0, 200.0, 'lin'),
    'bench.damping_ratio': (0.2, 0.7, 'lin'),
    'bench.gain_x': (0.9, 1.1, 'lin'),
    'bench.gain_z': (0.9, 1.1, 'lin'),
    'bench.offset_x_n': (-0.05, 0.05, 'lin'),
    'bench.offset_z_n': (-0.05, 0.05, 'lin'),
    'bench.drift_x_n_per_s': (-2e-4, 2e-4, 'lin'),
    'bench.drift_z_n_per_s': (-2e-4, 2e-4, 'lin'),
    'bench.random_walk_n_per_sqrt_s': (0.0, 3e-4, 'lin'),
    'bench.noise_x_n': (0.001, 0.006, 'lin'),
    'bench.noise_z_n': (0.001, 0.006, 'lin'),
    'bench.crosstalk_xz': (0.0, 0.06, 'lin'),
    'bench.crosstalk_zx': (-0.05, 0.01, 'lin'),
    'bench.mechanism_efficiency': (0.6, 0.95, 'lin'),
    'bench.friction_power_w': (2.0, 8.0, 'lin'),
    'bench.friction_onset_hz': (0.2, 1.0, 'lin'),
}
FREQUENCIES = (2.0, 3.5, 5.0, 6.5, 8.0)


def draw(rng: np.random.Generator) -> dict[str, float]:
    """One truth from :data:`RANGES`."""
    out = {}
    for key, (lo, hi, scale) in RANGES.items():
        if scale == 'log':
            out[key] = float(math.exp(rng.uniform(math.log(lo), math.log(hi))))
        else:
            out[key] = float(rng.uniform(lo, hi))
    return out


def run_bench(
    index: int, overrides: Mapping[str, float], seed: int, step_s: float
) -> dict[str, Any]:
    """Record one virtual bench and identify it; returns z-scores and timings (picklable)."""
    from flapwing_rig.devices.virtual_bench import load_virtual_bench, record_steps
    from flapwing_sim.core.identify import IdentifyError, IdentifyOptions
    from flapwing_sim.core.params import find_config, load_params
    from flapwing_sim.core.pipeline import identify_run

    t0 = time.perf_counter()
    c0 = time.process_time()
    bench = load_virtual_bench(overrides=dict(overrides))
    steps = record_steps(bench, FREQUENCIES, settle_s=2.0, step_s=step_s, seed=seed)
    t_rec = time.perf_counter() - t0
    prior = load_params(find_config('bench_vehicle.yaml'))
    truth = bench.truth()
    truth['bench.group_delay_s'] = truth['bench.delay_s'] + truth['bench.damping_ratio'] / (
        math.pi * truth['bench.natural_frequency_hz']
    )
    rows: dict[str, dict[str, Any]] = {}
    error = None
    try:
        ident = identify_run(steps, prior, IdentifyOptions())
    except IdentifyError as err:
        error = str(err)
        ident = None
    if ident is not None:
        for key, p in ident.parameters.items():
            if p.fixed or key not in truth:
                continue
            z = (p.value - truth[key]) / p.stderr if p.stderr > 0 else math.inf
            rows[key] = {'identified': p.identified, 'z': float(z), 'reason': p.reason}
    return {
        'index': index,
        'rows': rows,
        'error': error,
        'residual_ok': None if ident is None else ident.residual_ok,
        'record_s': t_rec,
        'wall_s': time.perf_counter() - t0,
        'cpu_s': time.process_time() - c0,
    }


def table(results: Sequence[Mapping[str, Any]], n_benches: int) -> str:
    """The coverage table (see the module docstring)."""
    keys: list[str] = []
    for r in results:
        keys += [k for k in r['rows'] if k not in keys]
    head = (
        f'{"parameter":32s} {"identified":>10s} {"<1 SE":>8s} {"<2 SE":>8s} {"<3 SE":>8s} '
        f'{"median|z|":>9s}'
    )
    lines = [head, '-' * len(head)]
    all_z: list[float] = []
    n_fit = 0

    def row(name: str, zs: list[float], fitted: int) -> str:
        n = len(zs)
        if n == 0:
            return f'{name:32s} {n:>4d}/{fitted:<5d} {"-":>8s} {"-":>8s} {"-":>8s} {"-":>9s}'
        within = [sum(1 for z in zs if abs(z) < k) for k in (1, 2, 3)]
        cells = ' '.join(f'{100 * w / n:7.0f}%' for w in within)
        med = statistics.median(abs(z) for z in zs)
        return f'{name:32s} {n:>4d}/{fitted:<5d} {cells} {med:9.2f}'

    for key in keys:
        entries = [r['rows'][key] for r in results if key in r['rows']]
        zs = [e['z'] for e in entries if e['identified']]
        all_z += zs
        n_fit += len(entries)
        lines.append(row(key, zs, len(entries)))
    lines.append('-' * len(head))
    lines.append(row('total', all_z, n_fit))
    failed = sum(1 for r in results if r['error'])
    refused = sum(1 for r in results if r['residual_ok'] is False)
    lines.append(
        f'{n_benches} benches; identification failed on {failed}, residual check failed on '
        f'{refused}'
    )
    return '\n'.join(lines)


def main(argv: Sequence[str] | None = None) -> int:
    """Run the benchmark; returns the exit status."""
    p = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
    p.add_argument('--benches', type=int, default=20, help='virtual benches (default 20)')
    p.add_argument('--seed', type=int, default=1, help='seed of the truths and noise (default 1)')
    p.add_argument(
        '--workers', type=int, default=min(2, os.cpu_count() or 1),
        help='processes (default: 2, or the CPU count when lower)',
    )  # fmt: skip
    p.add_argument(
        '--step-s', type=float, default=4.0, help='recorded seconds per step (default 4)'
    )
    p.add_argument('--verbose', action='store_true', help='print every z beyond 3 with reasons')
    args = p.parse_args(argv)
    if args.benches < 1 or args.workers < 1 or not args.step_s > 0:
        p.error('--benches and --workers must be >= 1, --step-s > 0')
    rng = np.random.default_rng(args.seed)
    truths = [draw(rng) for _ in range(args.benches)]
    seeds = [int(s) for s in rng.integers(0, 2**31 - 1, size=args.benches)]
    print(
        f'identify_coverage: {args.benches} benches, seed {args.seed}, {args.workers} '
        f'process(es), steps {", ".join(f"{f:g}" for f in FREQUENCIES)} Hz x {args.step_s:g} s',
        flush=True,
    )
    t0 = time.perf_counter()
    results = []
    with ProcessPoolExecutor(max_workers=args.workers) as pool:
        futures = [
            pool.submit(run_bench, i, truths[i], seeds[i], args.step_s)
            for i in range(args.benches)
        ]
        for done, fut in enumerate(as_completed(futures), 1):
            r = fut.result()
            results.append(r)
            ident = r['rows']
            u = ident.get('flight.forward_speed', {})
            print(
                f'[{done}/{args.benches}] bench {r["index"]}: {r["wall_s"]:.1f} s wall '
                f'({r["record_s"]:.1f} s recording), {r["cpu_s"]:.1f} s CPU; '
                f'U z = {u.get("z", math.nan):+.2f}'
                + ('' if u.get('identified') else ' (U not identified)')
                + (f'; error: {r["error"]}' if r['error'] else ''),
                flush=True,
            )
    total = time.perf_counter() - t0
    results.sort(key=lambda r: r['index'])
    print()
    print(table(results, args.benches))
    walls = [r['wall_s'] for r in results]
    print(
        f'time: {total:.0f} s total, per bench {statistics.median(walls):.1f} s median '
        f'({min(walls):.1f}-{max(walls):.1f} s wall in a process)'
    )
    if args.verbose:
        for r in results:
            for key, e in r['rows'].items():
                if e['identified'] and abs(e['z']) >= 3:
                    print(f'bench {r["index"]} {key}: z = {e["z"]:+.2f}')
                if not e['identified'] and key in ('flight.forward_speed', GJ):
                    print(f'bench {r["index"]} {key} not identified: {e["reason"]}')
    return 0


GJ = 'vehicle.torsional_stiffness'

if __name__ == '__main__':
    sys.exit(main())
