"""Speed of the design-space sweep (issue 8): 41 x 41 f_R x k_W grid against a run() loop.

In one process, on the default grid of ``sweep`` (reference vehicle, f_R 0.5..3 x k_W
0.01..100 log, every case to settled state or ``numerics.max_cycles``):

1. the sweep on all local cores (:func:`run_sweep`, process pool over chunks of run_batch);
2. the same sweep in one process (vectorisation alone);
3. the baseline: the single-case solver :func:`run` (``with_aoa=False``, the cheaper option)
   looped over a random subset of grid points (seeded), timed before and after the sweeps
   (the faster pass counts), and extrapolated to the whole grid two ways: (a) mean wall time
   per case times the number of cases; (b) wall time per time step times the total time
   steps the grid needs (cycles_run x steps_per_cycle from the sweep table). The run time of
   a case is proportional to its steps (the per-step cost spread is printed) and a few chaotic
   soft-wing cases run 200 cycles, so (b) has the smaller sampling error and is the verdict;
   (a) is printed as a cross-check.

Targets: the grid in < 60 s on this 2-core machine, and >= 20x faster than the loop (issue 8);
the grid in <= 1 s on the 2 cores, pool start-up included (issue 13). Since the compiled kernel
(issue 13) the run() loop steps with the same kernel, so the issue-8 ratio now measures only
the per-case set-up that batching saves, not vectorisation, and stays far below 20x.
Run: ``PYTHONPATH=src/flapwing_sim .venv/bin/python benchmarks/sweep_speed.py [--subset N]``
"""

from __future__ import annotations

import argparse
import os
import resource
import time

import numpy as np

from flapwing_sim.core import run
from flapwing_sim.core.sweep import SweepGrid, default_axes, run_sweep

TARGET_WALL_S = 60.0
TARGET_RATIO = 20.0
# Issue 13: the grid in <= 1 s wall on the 2 cores, pool start-up included.
TARGET_WALL_13_S = 1.0


def loop(cases, subset) -> tuple[float, float, int, list[float], list[float]]:
    """run() over the subset: (wall s, CPU s, time steps, C_F per case, us/step per case)."""
    wall = cpu = 0.0
    steps = 0
    cf = []
    per_step = []
    for i in subset:
        t0, c0 = time.perf_counter(), time.process_time()
        single = run(cases[i], with_aoa=False)
        dt = time.perf_counter() - t0
        wall += dt
        cpu += time.process_time() - c0
        n = single.cycles_run * single.steps_per_cycle
        steps += n
        cf.append(single.final.thrust_coefficient)
        per_step.append(dt / n * 1e6)
    return wall, cpu, steps, cf, per_step


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split('\n', 1)[0])
    parser.add_argument('--subset', type=int, default=40, help='cases in the run() loop')
    parser.add_argument('--seed', type=int, default=8)
    parser.add_argument('--workers', type=int, default=os.cpu_count() or 1)
    args = parser.parse_args()

    grid = SweepGrid(*default_axes())
    cases = grid.cases()
    print(f'grid {grid.shape[0]} x {grid.shape[1]} = {grid.size} cases, {args.workers} workers')
    rng = np.random.default_rng(args.seed)
    subset = np.sort(rng.choice(grid.size, size=min(args.subset, grid.size), replace=False))

    # Baseline before and after the sweeps; the faster pass is used (conservative ratio, and
    # robust to other load on the machine during one of the passes).
    load_start = os.getloadavg()[0]
    first = loop(cases, subset)
    t0, c0 = time.perf_counter(), time.process_time()
    k0 = resource.getrusage(resource.RUSAGE_CHILDREN)
    par = run_sweep(grid, workers=args.workers)
    t_par = time.perf_counter() - t0
    k1 = resource.getrusage(resource.RUSAGE_CHILDREN)  # pool workers have exited: counted
    c_par = time.process_time() - c0 + (k1.ru_utime + k1.ru_stime) - (k0.ru_utime + k0.ru_stime)
    t0, c0 = time.perf_counter(), time.process_time()
    ser = run_sweep(grid, workers=1)
    t_ser, c_ser = time.perf_counter() - t0, time.process_time() - c0
    second = loop(cases, subset)
    wall, cpu, steps_loop, cf, per_step = min(first, second)

    table = par.table
    steps_grid = int(np.sum(table['cycles_run'] * table['steps_per_cycle']))
    print(
        f'sweep, {par.backend:<13} {t_par:7.2f} s wall, {c_par:.2f} s CPU of all processes '
        f'({par.chunks_total} chunks)'
    )
    print(f'sweep, serial        {t_ser:7.2f} s wall, {c_ser:.2f} s CPU')
    print(
        f'  settled {int(table["settled"].sum())}/{grid.size}, '
        f'{int(table["cycles_run"].sum())} cycles, {steps_grid} time steps in total'
    )
    same = all(
        np.array_equal(par.table[k], ser.table[k], equal_nan=par.table[k].dtype.kind == 'f')
        for k in par.table
    )
    print(f'  parallel == serial bit for bit: {same}')
    print(
        f'run() loop on {subset.size} random cases (best of 2 passes: {first[0]:.2f}, '
        f'{second[0]:.2f} s): {wall * 1e3 / subset.size:.1f} ms/case, '
        f'{wall / steps_loop * 1e6:.1f} us/step, {cpu / steps_loop * 1e6:.1f} us/step CPU'
    )
    p10, p90 = np.percentile(per_step, [10, 90])
    print(f'  per-step cost over the subset: 10-90 % range {p10:.1f}-{p90:.1f} us/step')
    est_cases = wall / subset.size * grid.size
    est_steps = wall / steps_loop * steps_grid
    print(f'  extrapolated to the grid: (a) per case {est_cases:6.1f} s, '
          f'(b) per step {est_steps:6.1f} s')  # fmt: skip
    dev = np.abs(table['thrust_coefficient'][subset] - cf) / np.maximum(np.abs(cf), 1e-12)
    print(
        f'  C_F of the loop vs the sweep on the subset: median rel. diff {np.median(dev):.1e}, '
        f'{int(np.sum(dev > 1e-9))} above 1e-9 (roundoff-sensitive chaotic soft-wing cases)'
    )
    # (b) is the estimate: the grid's total steps are known exactly from the sweep and the
    # per-step cost of run() varies little between cases (printed above); (a) is shown as a
    # cross-check, its error is dominated by how many 200-cycle cases the sample happens to hold.
    baseline = est_steps
    ratio = baseline / t_par
    cpu_ratio = cpu / steps_loop * steps_grid / c_ser
    print(
        f'speed-up vs loop (estimate b): {ratio:.0f}x wall (estimate a: '
        f'{est_cases / t_par:.0f}x); vectorisation '
        f'alone {baseline / t_ser:.0f}x wall, {cpu_ratio:.0f}x CPU; parallel {t_ser / t_par:.2f}x'
    )
    print(
        f'machine load (1-min average, other processes included): {load_start:.2f} at the '
        f'start, {os.getloadavg()[0]:.2f} at the end, on {os.cpu_count()} cores'
    )
    ok_wall = t_par < TARGET_WALL_S
    ok_ratio = ratio >= TARGET_RATIO
    print(
        f'targets: wall {t_par:.1f} s < {TARGET_WALL_S:.0f} s: {"met" if ok_wall else "MISSED"}; '
        f'speed-up {ratio:.0f}x >= {TARGET_RATIO:.0f}x: {"met" if ok_ratio else "MISSED"}'
    )
    ok_13 = t_par <= TARGET_WALL_13_S
    print(
        f'issue 13: wall {t_par:.2f} s <= {TARGET_WALL_13_S:.0f} s on {args.workers} workers, '
        f'pool start-up included: {"met" if ok_13 else "MISSED"}'
    )


if __name__ == '__main__':
    main()
