"""``schedule``: the optimal stiffness schedule GJ*(f) from the design space (paper Section 9).

For the vehicle and forward speed of ``--params`` (default: bench_vehicle.yaml) the tool runs
the model over the programme frequencies x a log-spaced fixed-GJ grid, refines the maximum of
the objective between grid points with further model runs, only among settled cases, clips it
to the device limits and writes ``DIR/schedule.yaml`` and ``DIR/schedule.csv`` (columns
frequency_hz, torsional_stiffness [N m^2], stiffness_parameter, reduced_frequency,
objective_value, note). The maths is :mod:`flapwing_sim.core.schedule`. ``--evaluate`` also
evaluates the schedule against every fixed GJ of the grid (as ``schedule_eval`` does) from the
same runs and writes report.md/json and the figure. Runs without ROS.

Examples::

    schedule --out out/schedule                              # bench set, 2-8 Hz, eta_P
    schedule --out out/sched --objective thrust_coefficient --frequencies 2:8:0.25
    schedule --out out/sched --gj-min 0.01 --gj-max 0.06 --max-rate 0.02 --evaluate
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from flapwing_sim.core.schedule import (
    COARSE_POINTS,
    OBJECTIVES,
    Schedule,
    compute_schedule,
    default_fixed_grid,
    design_space,
    parse_frequencies,
)
from flapwing_sim.core.schedule_eval import evaluate_programme
from flapwing_sim.errors import ParameterError
from flapwing_sim.tools.schedule_report import (
    Bars,
    add_common_arguments,
    base_params,
    check_workers,
    device_limits,
    format_evaluation,
    write_report,
)


def build_parser() -> argparse.ArgumentParser:
    """Command-line interface of ``schedule``."""
    parser = argparse.ArgumentParser(
        prog='schedule',
        description=(
            'Optimal wing stiffness GJ*(f) = k_W* m f^2 S^1.5 over a frequency programme for '
            'the vehicle and forward speed of --params: the maximum of the objective over GJ, '
            'refined between grid points with the model, among settled cases only, clipped to '
            'the device limits. Writes DIR/schedule.yaml and DIR/schedule.csv.'
        ),
    )
    parser.add_argument('--params', metavar='FILE',
                        help='model YAML (default: bench_vehicle.yaml)')  # fmt: skip
    parser.add_argument('--out', required=True, metavar='DIR', help='output folder')
    parser.add_argument('--objective', default=OBJECTIVES[0], choices=OBJECTIVES,
                        help='quantity maximised (default %(default)s)')  # fmt: skip
    parser.add_argument(
        '--frequencies',
        default='2:8:0.5',
        metavar='START:STOP:STEP|F1,F2,..',
        help='programme frequencies [Hz] (default %(default)s)',
    )
    parser.add_argument('--grid-points', type=int, default=COARSE_POINTS, metavar='N',
                        help='log-spaced fixed GJ values of the design space (default '
                        '%(default)s)')  # fmt: skip
    parser.add_argument(
        '--refine-tolerance',
        type=float,
        default=0.02,
        metavar='FRACTION',
        help='refine until GJ* is bracketed within +- this fraction (0.001..0.5, default '
        '%(default)s)',
    )
    parser.add_argument('--evaluate', action='store_true',
                        help='also evaluate the schedule against every fixed GJ of the grid '
                        '(report.md/json, figure)')  # fmt: skip
    add_common_arguments(parser)
    return parser


def format_schedule(schedule: Schedule) -> str:
    """Terminal table of a schedule."""
    lines = [
        (
            f'schedule ({schedule.objective}, U = {schedule.forward_speed:g} m/s, '
            f'{schedule.model_runs} model runs):'
        ),
        f'{"f [Hz]":>7} {"GJ* [N m^2]":>12} {"k_W*":>8} {"f_R":>6} {"objective":>10}  note',
    ]
    for r in schedule.rows():
        v = r['objective_value']
        lines.append(
            f'{r["frequency_hz"]:7.2f} {r["torsional_stiffness"]:12.5g} '
            f'{r["stiffness_parameter"]:8.4g} {r["reduced_frequency"]:6.3f} '
            f'{"-" if v is None else format(v, ".5g"):>10}  {r["note"]}'
        )
    return '\n'.join(lines)


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point; 0 on success, 2 on bad arguments or parameters, 130 if interrupted."""
    args = build_parser().parse_args(argv)
    try:
        check_workers(args.workers)
        base = base_params(args.params, args.overrides, args.max_cycles)
        freqs = parse_frequencies(args.frequencies)
        limits = device_limits(args)
        grid = default_fixed_grid(base, freqs, args.grid_points, limits)
    except (ParameterError, OSError) as err:
        print(f'schedule: {err}', file=sys.stderr)
        return 2
    out = Path(args.out)
    bars = Bars(not args.no_progress)
    t0 = time.perf_counter()
    try:
        design = design_space(
            base, freqs, grid, workers=args.workers, progress=bars.cases('design space')
        )
        schedule = compute_schedule(
            base,
            freqs,
            objective=args.objective,
            limits=limits,
            refine_tolerance=args.refine_tolerance,
            workers=args.workers,
            design=design,
            progress=bars.stages(),
        )
        t_schedule = time.perf_counter() - t0
        evaluation = (
            evaluate_programme(base, schedule, freqs, design=design, workers=args.workers)
            if args.evaluate
            else None
        )
    except KeyboardInterrupt:
        print('\nschedule: interrupted; nothing written', file=sys.stderr)
        return 130
    except ParameterError as err:
        print(f'schedule: {err}', file=sys.stderr)
        return 2
    finally:
        bars.close()
    elapsed = time.perf_counter() - t0
    y_path, c_path = schedule.write(out)
    result: dict[str, Any] = {
        'schedule': schedule.to_dict()['schedule'],
        'elapsed_s': {'schedule': t_schedule, 'total': elapsed},
        'files': {'yaml': str(y_path), 'csv': str(c_path)},
    }
    text = [format_schedule(schedule)]
    if evaluation is not None:
        summary, files = write_report(evaluation, out, plots=not args.no_plots)
        result['evaluation'] = summary['programme']
        result['files'].update(files)
        text.append(format_evaluation(summary))
    text.append(f'{len(freqs)} frequencies x {grid.size} fixed GJ in {elapsed:.1f} s; wrote: '
                + ', '.join(result['files'].values()))  # fmt: skip
    print(json.dumps(result, indent=2) if args.json else '\n'.join(text))
    return 0


if __name__ == '__main__':
    sys.exit(main())
