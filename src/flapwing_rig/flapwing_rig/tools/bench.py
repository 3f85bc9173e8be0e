"""``bench``: start a flapwing graph from a YAML file, watch it, stop it cleanly.

Every process is started as ``ros2 run`` would start it; output lines are prefixed with the
process name. If any required process dies, the whole graph is stopped, the motor owner (the
rig node, ``stop_first``) first. Ctrl-C stops the graph the same way.

Example::

    ros2 run flapwing_rig bench my_graph.yaml   (the format flapwing_rig.graph.load_graph reads)
"""

from __future__ import annotations

import argparse
import signal
import sys
from collections.abc import Sequence
from pathlib import Path
from types import FrameType

from flapwing_rig.graph import GraphError, GraphRunner, ProcessSpec, load_graph


def build_parser() -> argparse.ArgumentParser:
    """Command-line interface."""
    p = argparse.ArgumentParser(
        prog='bench',
        description=__doc__.split('\n\n')[1] if __doc__ else None,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument(
        'graph', type=Path, help='graph YAML file (see flapwing_rig.graph) or *.launch.yaml'
    )
    p.add_argument('launch_arguments', nargs='*', help='launch file arguments NAME:=VALUE')
    p.add_argument('--namespace', help='override the namespace of the graph file')
    p.add_argument(
        '--duration',
        type=float,
        default=None,
        help='stop after S seconds (default: until done)',
    )
    return p


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point: 0 when the graph ends cleanly, 1 when a process failed, 2 on bad input."""
    from flapwing_rig.launch_file import parse_launch_arguments

    args = build_parser().parse_args(argv)
    try:
        values = parse_launch_arguments(args.launch_arguments)
        namespace, specs = load_graph(args.graph, values)
    except GraphError as err:
        print(f'bench: {err}', file=sys.stderr)
        return 2
    return run(
        specs,
        namespace=args.namespace or namespace,
        base_dir=args.graph.parent,
        duration=args.duration,
    )


def run(
    specs: Sequence[ProcessSpec],
    *,
    namespace: str | None,
    base_dir: Path | None,
    duration: float | None = None,
    prog: str = 'bench',
) -> int:
    """Start the graph, watch it until done, a failure, Ctrl-C/SIGTERM or ``duration``; stop it.

    Returns 0 when it ended cleanly (done, stopped, duration elapsed), 1 when a process failed.
    """
    runner = GraphRunner(specs, namespace=namespace, base_dir=base_dir)
    stopping = False

    def on_signal(signum: int, frame: FrameType | None) -> None:
        nonlocal stopping
        stopping = True

    signal.signal(signal.SIGINT, on_signal)
    signal.signal(signal.SIGTERM, on_signal)
    try:
        runner.start()
    except GraphError as err:
        print(f'{prog}: {err}', file=sys.stderr)
        return 1
    state = 'stopped'
    left = duration
    while not stopping:
        state = runner.wait(timeout_s=0.2)
        if state != 'timeout':
            break
        if left is not None:
            left -= 0.2
            if left <= 0:
                state = 'duration elapsed'
                break
    else:
        state = 'stopped'
    codes = runner.stop()
    print(f'{prog}: {state}; exit status ' + ', '.join(f'{k}={v}' for k, v in codes.items()))
    return 0 if state in {'done', 'stopped', 'duration elapsed'} else 1


if __name__ == '__main__':
    sys.exit(main())
