"""``schedule_eval``: a stiffness schedule against the best fixed wing, along a programme.

Runs the model along a frequency programme (default 2-8 Hz in 0.5 Hz steps, at the forward
speed of the parameters: the schedule's own, else bench_vehicle.yaml) with the scheduled
stiffness (looked up in ``--schedule``) and with every fixed GJ of a log-spaced grid; reports per
frequency and over the programme the mean thrust, mean power and propulsive efficiency of the
schedule and of the best fixed GJ (best over the whole programme, by the schedule's objective),
and the gain in percent. Writes report.md, report.json and schedule_contours.png (Figs. 18-19
style, the schedule drawn over the contours). Runs without ROS.

Example::

    schedule --out out/sched && schedule_eval --schedule out/sched/schedule.yaml --out out/eval
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from collections.abc import Sequence
from pathlib import Path

from flapwing_sim.core.schedule import (
    COARSE_POINTS,
    Schedule,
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
    """Command-line interface of ``schedule_eval``."""
    parser = argparse.ArgumentParser(
        prog='schedule_eval',
        description=(
            'Evaluate a stiffness schedule along a frequency programme against every fixed GJ '
            'of a grid: mean thrust, mean power, propulsive efficiency per frequency and over '
            'the programme, the best fixed GJ and the gain in percent; writes report.md, '
            'report.json and a Figs. 18-19 style figure to --out.'
        ),
    )
    parser.add_argument('--schedule', required=True, metavar='FILE',
                        help='schedule.yaml (or .csv) written by `schedule`')  # fmt: skip
    parser.add_argument('--out', required=True, metavar='DIR', help='output folder')
    parser.add_argument(
        '--params',
        metavar='FILE',
        help="model YAML (default: the schedule's parameters, else bench_vehicle.yaml)",
    )
    parser.add_argument('--frequencies', default='2:8:0.5', metavar='START:STOP:STEP|F1,..',
                        help='programme frequencies [Hz] (default %(default)s)')  # fmt: skip
    parser.add_argument('--grid-points', type=int, default=COARSE_POINTS, metavar='N',
                        help='fixed GJ values compared (default %(default)s)')  # fmt: skip
    add_common_arguments(parser)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point; 0 on success, 2 on bad arguments or parameters, 130 if interrupted."""
    args = build_parser().parse_args(argv)
    try:
        check_workers(args.workers)
        schedule = Schedule.load(args.schedule)
        base = base_params(args.params, args.overrides, args.max_cycles, schedule.params)
        freqs = parse_frequencies(args.frequencies)
        limits = device_limits(args)
        if limits.gj_min is None and limits.gj_max is None:
            limits = schedule.limits
        grid = default_fixed_grid(base, freqs, args.grid_points, limits)
    except (ParameterError, OSError) as err:
        print(f'schedule_eval: {err}', file=sys.stderr)
        return 2
    bars = Bars(not args.no_progress)
    t0 = time.perf_counter()
    try:
        design = design_space(
            base, freqs, grid, workers=args.workers, progress=bars.cases('fixed GJ grid')
        )
        evaluation = evaluate_programme(base, schedule, freqs, design=design, workers=args.workers)
    except KeyboardInterrupt:
        print('\nschedule_eval: interrupted; nothing written', file=sys.stderr)
        return 130
    except ParameterError as err:
        print(f'schedule_eval: {err}', file=sys.stderr)
        return 2
    finally:
        bars.close()
    elapsed = time.perf_counter() - t0
    summary, files = write_report(evaluation, Path(args.out), plots=not args.no_plots)
    if args.json:
        print(json.dumps(summary, indent=2))
    else:
        print(format_evaluation(summary))
        print(f'{freqs.size} frequencies x {grid.size} fixed GJ in {elapsed:.1f} s; wrote: '
              + ', '.join(files.values()))  # fmt: skip
    return 0


if __name__ == '__main__':
    sys.exit(main())
