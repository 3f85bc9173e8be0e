"""Stiffness schedule + evaluation (issue 14): speed on a 41 x 41 design space, and accuracy.

In one process, on the bench set (bench_vehicle.yaml) with the tools' cycle cap
(``schedule --max-cycles``, default 60):

1. Speed: the design space 41 frequencies (2..8 Hz, 0.15 Hz steps) x 41 fixed GJ (log), the
   schedule refined from it and the evaluation of the schedule against every fixed GJ -- what
   ``schedule --evaluate --frequencies 2:8:0.15`` does -- on ``--workers`` processes. Baseline,
   in the same process: the single-case solver :func:`run` looped over a seeded random subset of
   the same cases (before and after; the faster pass counts), extrapolated per case to the
   number of cases the schedule + evaluation ran. Target: < 30 s on this 2-core machine.
2. Accuracy: the efficiency-optimal schedule over the default programme (2..8 Hz, 0.5 Hz steps)
   against the argmax of direct model runs over a fine GJ grid fixed in advance (1 % steps,
   0.005..0.2 N m^2) at every frequency. Target: within 10 % everywhere.

Run: ``PYTHONPATH=src/flapwing_sim .venv/bin/python benchmarks/schedule_speed.py``
"""

from __future__ import annotations

import argparse
import os
import time

import numpy as np

from flapwing_sim.core import find_config, load_params, run, run_batch
from flapwing_sim.core.schedule import (
    compute_schedule,
    default_fixed_grid,
    design_space,
    parse_frequencies,
)
from flapwing_sim.core.schedule_eval import evaluate_programme

TARGET_WALL_S = 30.0
TARGET_ERROR = 0.10


def loop(cases, subset) -> float:
    """Wall time of run() over the subset [s]."""
    t0 = time.perf_counter()
    for i in subset:
        run(cases[i], with_aoa=False)
    return time.perf_counter() - t0


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split('\n', 1)[0])
    parser.add_argument('--subset', type=int, default=30, help='cases in the run() loop')
    parser.add_argument('--seed', type=int, default=14)
    parser.add_argument('--workers', type=int, default=os.cpu_count() or 1)
    parser.add_argument('--max-cycles', type=int, default=60)
    parser.add_argument('--skip-accuracy', action='store_true')
    args = parser.parse_args()

    base = load_params(find_config('bench_vehicle.yaml'))
    base = base.with_values({'numerics.max_cycles': args.max_cycles})
    freqs = parse_frequencies('2:8:0.15')
    grid = default_fixed_grid(base, freqs, 41)
    print(f'design space {freqs.size} x {grid.size}, {args.workers} workers, '
          f'max_cycles {args.max_cycles}, load {os.getloadavg()[0]:.1f}')  # fmt: skip
    ff, gg = np.meshgrid(freqs, grid, indexing='ij')
    cases = [
        base.with_values(
            {'kinematics.frequency': float(f), 'vehicle.torsional_stiffness': float(g)}
        )
        for f, g in zip(ff.ravel(), gg.ravel(), strict=True)
    ]
    rng = np.random.default_rng(args.seed)
    subset = rng.choice(len(cases), size=min(args.subset, len(cases)), replace=False)
    first = loop(cases, subset)

    t0 = time.perf_counter()
    design = design_space(base, freqs, grid, workers=args.workers)
    t_design = time.perf_counter() - t0
    schedule = compute_schedule(base, freqs, design=design, workers=args.workers)
    t_schedule = time.perf_counter() - t0
    ev = evaluate_programme(base, schedule, freqs, design=design, workers=args.workers)
    t_total = time.perf_counter() - t0
    runs = schedule.model_runs + freqs.size  # + the evaluation's scheduled cases

    second = loop(cases, subset)
    per_case = min(first, second) / subset.size
    baseline = per_case * runs
    print(f'schedule + evaluation: {t_total:.1f} s wall (design space {t_design:.1f} s, '
          f'refinement {t_schedule - t_design:.1f} s, evaluation {t_total - t_schedule:.1f} s), '
          f'{runs} model runs')  # fmt: skip
    print(f'baseline run() loop: {per_case * 1e3:.1f} ms/case over {subset.size} cases '
          f'(passes {first:.1f} s, {second:.1f} s) -> {baseline:.1f} s for {runs} '
          'cases')  # fmt: skip
    print(f'ratio baseline / schedule+evaluation: {baseline / t_total:.1f}x')
    verdict = 'met' if t_total < TARGET_WALL_S else 'NOT met'
    print(f'target < {TARGET_WALL_S:.0f} s: {verdict} ({t_total:.1f} s)')
    gain = ev.summary()['programme']['gain_percent']
    print(f'gain of the schedule over the best fixed GJ (41 frequencies): {gain:+.2f} %')

    if args.skip_accuracy:
        return
    programme = parse_frequencies('2:8:0.5')
    t0 = time.perf_counter()
    sched = compute_schedule(base, programme, workers=args.workers)
    t_sched = time.perf_counter() - t0
    fine = np.geomspace(0.005, 0.2, 372)
    worst = 0.0
    print(f'accuracy (schedule in {t_sched:.1f} s): f, GJ* schedule, GJ argmax fine grid, error')
    for i, f in enumerate(programme):
        res = run_batch([base.with_values({'kinematics.frequency': float(f),
                                           'vehicle.torsional_stiffness': float(g)})
                         for g in fine])  # fmt: skip
        eta = np.asarray([r.metrics.propulsive_efficiency if r.settled else -np.inf for r in res])
        j = int(np.argmax(eta))
        bracketed = 0 < j < fine.size - 1
        err = abs(sched.torsional_stiffness[i] / fine[j] - 1.0)
        worst = max(worst, err)
        end = '' if bracketed else ' (fine grid end!)'
        print(f'  {f:4.1f} Hz  {sched.torsional_stiffness[i]:.5f}  {fine[j]:.5f}  '
              f'{100 * err:5.2f} %{end}  {sched.note[i]}')  # fmt: skip
    verdict = 'met' if worst <= TARGET_ERROR else 'NOT met'
    print(f'largest error {100 * worst:.2f} % (target <= {100 * TARGET_ERROR:.0f} %): {verdict}')


if __name__ == '__main__':
    main()
