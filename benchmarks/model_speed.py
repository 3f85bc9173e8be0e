"""Speed of the model core vs the straightforward method-of-lines baseline (issue 3, item 5).

Both solve the same equations with the same physics functions (flapwing_sim.core.aero/loads)
and the same cycle metrics, each until settled, on one core:

* fast: :func:`flapwing_sim.core.run` at the default numerics (spectral GLL grid, modal
  ETD/backward-Euler stepping, ``numerics.steps_per_cycle`` steps per cycle);
* numpy: the previous numpy implementation of the same scheme (``benchmarks/numpy_baseline``,
  a copy kept only for this comparison): results must agree to rounding, speed is compared;
* baseline: :func:`flapwing_sim.core.solve_mol` -- uniform finite-difference grid, nodal
  state, scipy ``solve_ivp`` RK45, one case at a time. Its grid is the coarsest of a list
  whose mean thrust is within the accuracy target, so the comparison is at matched accuracy.

Accuracy is judged on settled runs against a fine-resolution run of the fast solver (twice
the nodes, eight times the steps). Speed is then timed with interleaved fixed-length runs of
both solvers from t = 0 (best of ``--repeats`` each, so load bursts on a shared machine hit
both alike). Printed: real-time factor (simulated s per wall s) of the fast solver and the
speed-up ratio (baseline wall time per simulated second over the fast one), measured in this
process.

Usage: ``python benchmarks/model_speed.py [--set KEY=VALUE ...] [--target 0.005] [--json]``
(about 15 s).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

# One core: keep BLAS from spreading the small matrix products over threads (set before numpy).
for _var in ('OPENBLAS_NUM_THREADS', 'OMP_NUM_THREADS', 'MKL_NUM_THREADS'):
    os.environ.setdefault(_var, '1')

_SRC = Path(__file__).resolve().parents[1] / 'src' / 'flapwing_sim'
if _SRC.is_dir() and str(_SRC) not in sys.path:
    sys.path.insert(0, str(_SRC))

from flapwing_sim.core import load_params, run, solve_mol  # noqa: E402
from flapwing_sim.core.solver import StateRecord, TorsionSolver, steps_per_cycle  # noqa: E402

# The previous numpy implementation of the same scheme (issue 13 baseline, benchmarks only).
sys.path.insert(0, str(Path(__file__).resolve().parent / 'numpy_baseline'))
import simulation as numpy_baseline  # noqa: E402


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument(
        '--set',
        action='append',
        default=[],
        metavar='KEY=VALUE',
        help='override a model parameter (repeatable)',
    )
    parser.add_argument(
        '--target',
        type=float,
        default=0.005,
        help='relative mean-thrust accuracy target (default 0.5 %%)',
    )
    parser.add_argument(
        '--baseline-nodes',
        type=int,
        nargs='+',
        default=[9, 13, 17, 21, 25, 33],
        help='uniform-grid sizes tried for the baseline, coarsest first',
    )
    parser.add_argument('--rtol', type=float, default=1e-3, help='baseline RK45 rtol')
    parser.add_argument(
        '--repeats', type=int, default=5, help='interleaved timing repeats (best one kept)'
    )
    parser.add_argument(
        '--timing-cycles', type=int, default=10, help='cycles per timing run of each solver'
    )
    parser.add_argument('--json', action='store_true', help='print one JSON object')
    args = parser.parse_args(argv)

    params = load_params(None, args.set).with_values({'numerics.max_cycles': 400})
    f = params.kinematics.frequency
    n = params.numerics
    fine = params.with_values(
        {
            'numerics.span_nodes': 2 * n.span_nodes - 1,
            'numerics.steps_per_cycle': 8 * n.steps_per_cycle,
        }
    )
    ref = run(fine, with_aoa=False)
    ref_thrust = ref.final.mean_thrust

    # Accuracy: the fast solver at its defaults, run until settled.
    t0 = time.perf_counter()
    fast = run(params, with_aoa=False)
    fast_wall = time.perf_counter() - t0
    fast_sim = fast.cycles_run / f
    fast_err = abs(fast.final.mean_thrust / ref_thrust - 1.0)

    # Baseline: coarsest uniform grid that meets the target.
    attempts = []
    chosen = None
    for nodes in args.baseline_nodes:
        case = params.with_values({'numerics.span_nodes': nodes})
        t0 = time.perf_counter()
        mol = solve_mol(case, rtol=args.rtol, samples_per_cycle=n.steps_per_cycle)
        wall = time.perf_counter() - t0
        sim = len(mol.cycles) / f
        err = abs(mol.final.mean_thrust / ref_thrust - 1.0)
        attempt = {
            'nodes': nodes,
            'cycles': len(mol.cycles),
            'settled': mol.settled,
            'nfev': mol.nfev,
            'wall_s': wall,
            'wall_per_sim_s': wall / sim,
            'mean_thrust': mol.final.mean_thrust,
            'error': err,
            'meets_target': err <= args.target,
        }
        attempts.append(attempt)
        if err <= args.target:
            chosen = attempt
            break

    # Speed: interleaved fixed-length runs of both from t = 0, best of `repeats` each, so that
    # load bursts on a shared machine hit both alike and are filtered out.
    fast_rate = float('inf')
    base_rate = float('inf')
    numpy_rate = float('inf')
    k = args.timing_cycles
    check = run(params, cycles=k, with_aoa=False)
    old = numpy_baseline.run(params, cycles=k, with_aoa=False)
    numpy_diff = float(
        max(
            abs(check.thrust - old.thrust).max() / abs(old.thrust).max(),
            abs(check.power - old.power).max() / abs(old.power).max(),
            abs(check.twist - old.twist).max() / abs(old.twist).max(),
        )
    )
    kernel_rate = float('inf')
    settle_rate = float('inf')
    spc = steps_per_cycle(params)
    for _ in range(args.repeats):
        t0 = time.perf_counter()
        run(params, cycles=k, with_aoa=False)
        fast_rate = min(fast_rate, (time.perf_counter() - t0) / (k / f))
        # The single case as a user runs it: from rest until settled (issue 13's target).
        t0 = time.perf_counter()
        whole = run(params, with_aoa=False)
        settle_rate = min(settle_rate, (time.perf_counter() - t0) / (whole.cycles_run / f))
        # The kernel alone: every step advanced and its loads evaluated, no cycle metrics.
        t0 = time.perf_counter()
        solver = TorsionSolver([params])
        record = StateRecord(spc, 1, solver.modes)
        h = solver.nominal_step()
        for _ in range(k):
            record.clear()
            solver.advance(spc, h, record)
            solver.outputs(record.state, record.force, record.phase, record.time, False)
        kernel_rate = min(kernel_rate, (time.perf_counter() - t0) / (k / f))
        t0 = time.perf_counter()
        numpy_baseline.run(params, cycles=k, with_aoa=False)
        numpy_rate = min(numpy_rate, (time.perf_counter() - t0) / (k / f))
        if chosen is not None:
            case = params.with_values({'numerics.span_nodes': chosen['nodes']})
            t0 = time.perf_counter()
            solve_mol(case, cycles=k, rtol=args.rtol, samples_per_cycle=n.steps_per_cycle)
            base_rate = min(base_rate, (time.perf_counter() - t0) / (k / f))
    if chosen is not None:
        chosen['timed_wall_per_sim_s'] = base_rate

    result = {
        'case': {
            k: params.get(k)
            for k in (
                'kinematics.frequency',
                'flight.forward_speed',
                'vehicle.torsional_stiffness',
            )
        },
        'one_core': os.environ.get('OPENBLAS_NUM_THREADS') == '1',
        'reference': {
            'span_nodes': fine.numerics.span_nodes,
            'steps_per_cycle': fine.numerics.steps_per_cycle,
            'cycles': ref.cycles_run,
            'settled': ref.settled,
            'mean_thrust': ref_thrust,
        },
        'fast': {
            'span_nodes': n.span_nodes,
            'steps_per_cycle': fast.steps_per_cycle,
            'cycles': fast.cycles_run,
            'settled': fast.settled,
            'wall_s': fast_wall,
            'simulated_s': fast_sim,
            'timed_wall_per_sim_s': fast_rate,
            'real_time_factor': 1.0 / fast_rate,
            'settle_run_wall_per_sim_s': settle_rate,
            'settle_run_real_time_factor': 1.0 / settle_rate,
            'mean_thrust': fast.final.mean_thrust,
            'error': fast_err,
        },
        'kernel_only': {
            'timed_wall_per_sim_s': kernel_rate,
            'real_time_factor': 1 / kernel_rate,
            'run_over_kernel': fast_rate / kernel_rate,
        },
        'numpy': {
            'timed_wall_per_sim_s': numpy_rate,
            'speedup': numpy_rate / fast_rate,
            'max_relative_difference': numpy_diff,
        },
        'baseline': {'method': 'RK45', 'rtol': args.rtol, 'grid': 'uniform', 'attempts': attempts},
        'speedup': (base_rate / fast_rate) if chosen else None,
        'target': args.target,
    }
    if args.json:
        print(json.dumps(result, indent=2))
        return 0
    fr = result['fast']
    threads = os.environ.get('OPENBLAS_NUM_THREADS')
    print(f'flapwing model speed benchmark (one core: OPENBLAS_NUM_THREADS={threads})')
    print(
        f'case: f = {f:g} Hz, U = {params.flight.forward_speed:g} m/s, '
        f'GJ = {params.vehicle.torsional_stiffness:g} N m^2 (rest: reference vehicle)'
    )
    print(
        f'fine reference: {fine.numerics.span_nodes} nodes, {fine.numerics.steps_per_cycle} '
        f'steps/cycle: mean thrust {ref_thrust:.6f} N after {ref.cycles_run} cycles '
        f'(settled={ref.settled})'
    )
    print(
        f'fast ({n.span_nodes} {n.span_scheme} nodes, {fr["steps_per_cycle"]} steps/cycle): '
        f'settled after {fr["cycles"]} cycles ({fast_sim:.2f} s simulated, '
        f'{fast_wall * 1e3:.1f} ms); mean thrust {fr["mean_thrust"]:.6f} N '
        f'(error {100 * fast_err:.3f} %)'
    )
    print(f'baseline (method of lines, uniform grid, solve_ivp RK45, rtol {args.rtol:g}):')
    for a in attempts:
        print(
            f'  {a["nodes"]:3d} nodes: {a["cycles"]} cycles, {a["nfev"]} rhs evals, '
            f'{a["wall_per_sim_s"] * 1e3:.1f} ms per simulated s, mean thrust '
            f'{a["mean_thrust"]:.6f} N, error {100 * a["error"]:.3f} % '
            f'({"meets" if a["meets_target"] else "misses"} {100 * args.target:g} %)'
        )
    print(
        f'timing ({args.repeats} interleaved runs of {k} cycles each, best kept): fast '
        f'{fast_rate * 1e3:.2f} ms per simulated second -> real-time factor '
        f'{1.0 / fast_rate:.0f}x'
    )
    print(
        f'single case from rest until settled ({fr["cycles"]} cycles, best of {args.repeats}): '
        f'{settle_rate * 1e3:.2f} ms per simulated second -> real-time factor '
        f'{1.0 / settle_rate:.0f}x (target 3000x; the {k}-cycle runs above pay the solver '
        f'set-up over fewer cycles)'
    )
    print(
        f'stepping kernel alone (advance + loads of every step, no cycle metrics): '
        f'{kernel_rate * 1e3:.3f} ms per simulated second -> real-time factor '
        f'{1.0 / kernel_rate:.0f}x (one Python call per cycle); run() takes '
        f'{fast_rate / kernel_rate:.2f}x this time (cycles, settle test and step guard in one '
        f'compiled call, then solver set-up and the full metrics of every cycle)'
    )
    print(
        f'previous numpy implementation: {numpy_rate * 1e3:.2f} ms per simulated second -> '
        f'compiled kernel {numpy_rate / fast_rate:.1f}x faster; results differ by '
        f'{numpy_diff:.2g} (relative, thrust/power/twist series of {k} cycles)'
    )
    if chosen:
        print(
            f'speed-up at matched accuracy: {result["speedup"]:.1f}x '
            f'(baseline, {chosen["nodes"]} nodes: {base_rate * 1e3:.1f} ms per simulated second)'
        )
    else:
        print('speed-up: no baseline grid met the accuracy target')
    return 0


if __name__ == '__main__':
    sys.exit(main())
