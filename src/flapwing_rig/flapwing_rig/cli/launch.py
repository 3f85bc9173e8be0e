"""``ros2 launch PKG FILE [name:=value ...]``: a launch file run by the project's graph runner.

The file is read by :mod:`flapwing_rig.launch_file` (the YAML frontend subset the project uses;
anything else is refused with a message naming it) and run by :func:`flapwing_rig.tools.bench.run`:
the same supervision as ``bench`` (readiness, the rig stopped first, prefixed output, respawn).
"""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

from .common import CliError, closest


def find_launch_file(package: str | None, name: str) -> Path:
    """``<share>/<package>/launch/<name>`` (or ``name`` as a path when no package is given)."""
    if package is None:
        path = Path(name)
        if not path.is_file():
            raise CliError(f"file '{name}' not found")
        return path
    from ament_index_python.packages import PackageNotFoundError, get_package_share_directory

    try:
        share = Path(get_package_share_directory(package))
    except PackageNotFoundError:
        from .node_pkg import _packages

        raise CliError(f"Package '{package}' not found" + closest(package, _packages())) from None
    found = sorted(p for p in share.rglob(name) if p.is_file())
    if not found:
        files = [p.name for p in share.rglob('*.launch.*')]
        raise CliError(
            f"file '{name}' was not found in the share directory of package '{package}' "
            f"which is at '{share}'" + closest(name, files)
        )
    return found[0]


def cmd_launch(args: argparse.Namespace, ros_args: list[str]) -> int:
    """Run the launch file until Ctrl-C, a failure, or the programme's end."""
    from flapwing_rig.launch_file import LaunchError, parse_launch_arguments, read_launch
    from flapwing_rig.tools.bench import run

    rest = list(args.launch_arguments)
    # `ros2 launch FILE args` (no package): the second positional is then an argument
    if args.launch_file_name is not None and ':=' in args.launch_file_name:
        rest.insert(0, args.launch_file_name)
        args.launch_file_name = None
    if args.launch_file_name is None:
        path = find_launch_file(None, args.package_name)
    else:
        path = find_launch_file(args.package_name, args.launch_file_name)
    try:
        values = parse_launch_arguments(rest)
        graph = read_launch(path, values)
    except LaunchError as err:
        raise CliError(str(err)) from None
    if args.show_args:
        if not graph.arguments:
            print('No arguments.')
        print("Arguments (pass arguments as '<name>:=<value>'):")
        for a in graph.arguments:
            print(f"\n    '{a.name}':")
            print(f'        {a.description or "no description given"}')
            if a.choices:
                print(f'        Valid choices are: {list(a.choices)}')
            print(f"        (default: '{a.default}')" if a.default is not None else '')
        return 0
    if args.print_description:
        for s in graph.specs:
            print(s.name, s.package, s.executable, ' '.join(s.args))
        return 0
    return run(
        graph.specs, namespace=None, base_dir=path.parent, duration=args.duration, prog='launch'
    )


def register(sub: Any) -> None:
    """Add ``ros2 launch``."""
    p = sub.add_parser('launch', help='Run a launch file')
    p.add_argument(
        '-s',
        '--show-args',
        '--show-arguments',
        action='store_true',
        help='Show arguments that may be given to the launch file.',
    )
    p.add_argument(
        '-p',
        '--print',
        '--print-description',
        dest='print_description',
        action='store_true',
        help='Print the launch description to the console without launching it.',
    )
    p.add_argument(
        '-d', '--debug', action='store_true', help='accepted (the runner has no debug output)'
    )
    p.add_argument(
        '--duration',
        type=float,
        default=None,
        metavar='S',
        help='(this implementation) stop after S seconds',
    )
    p.add_argument('package_name', help='Name of the ROS package which contains the launch file')
    p.add_argument('launch_file_name', nargs='?', help='Name of the launch file')
    p.add_argument(
        'launch_arguments',
        nargs='*',
        help="Arguments to the launch file; '<name>:=<value>' (for duplicates, last one wins)",
    )
    p.set_defaults(func=cmd_launch, verb='launch')
