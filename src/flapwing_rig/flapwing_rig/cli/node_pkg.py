"""``ros2 run``, ``ros2 pkg`` and ``ros2 node`` (ros2cli Jazzy flags and output layout)."""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path
from typing import Any

from .common import CliError, add_common_arguments, cli_node, closest, is_hidden


def _packages() -> dict[str, str]:
    from ament_index_python.packages import get_packages_with_prefixes

    return dict(get_packages_with_prefixes())


def _prefix(package: str) -> str:
    packages = _packages()
    if package not in packages:
        raise CliError(f"Package '{package}' not found" + closest(package, packages))
    return packages[package]


def executables(package: str) -> list[str]:
    """Executables of a package: the files in ``<prefix>/lib/<package>`` that may be run."""
    folder = Path(_prefix(package)) / 'lib' / package
    if not folder.is_dir():
        return []
    return sorted(p.name for p in folder.iterdir() if p.is_file() and os.access(p, os.X_OK))


def cmd_run(args: argparse.Namespace, ros_args: list[str]) -> int:
    """``ros2 run PKG EXE [ARGS]``: exec ``<prefix>/lib/PKG/EXE`` (the process is replaced)."""
    exes = executables(args.package_name)
    if args.executable_name not in exes:
        raise CliError(
            f"No executable found: '{args.executable_name}' in package '{args.package_name}'"
            + closest(args.executable_name, exes)
        )
    path = Path(_prefix(args.package_name)) / 'lib' / args.package_name / args.executable_name
    argv = [str(path), *args.argv]
    if args.prefix:
        import shlex

        argv = [*shlex.split(args.prefix), *argv]
    sys.stdout.flush()
    os.execvp(argv[0], argv)
    return 0  # pragma: no cover


def cmd_pkg_list(args: argparse.Namespace, ros_args: list[str]) -> int:
    """``ros2 pkg list``."""
    print('\n'.join(sorted(_packages())))
    return 0


def cmd_pkg_executables(args: argparse.Namespace, ros_args: list[str]) -> int:
    """``ros2 pkg executables [PKG]``."""
    packages = [args.package_name] if args.package_name else sorted(_packages())
    for pkg in packages:
        for exe in executables(pkg):
            if args.full_path:
                print(Path(_prefix(pkg)) / 'lib' / pkg / exe)
            else:
                print(pkg, exe)
    return 0


def cmd_pkg_prefix(args: argparse.Namespace, ros_args: list[str]) -> int:
    """``ros2 pkg prefix PKG``."""
    prefix = _prefix(args.package_name)
    print(Path(prefix) / 'share' / args.package_name if args.share else prefix)
    return 0


def cmd_node_list(args: argparse.Namespace, ros_args: list[str]) -> int:
    """``ros2 node list``."""
    with cli_node(ros_args) as node:
        names = node.node_names(args.all)
    if args.count_nodes:
        print(len(names))
    elif names:
        print(*names, sep='\n')
    return 0


def _print_names_and_types(items: list[tuple[str, list[str]]]) -> None:
    # ros2cli prints the (possibly empty) list joined by newlines: an empty one is a blank line
    print(*[f'    {n}: {", ".join(t)}' for n, t in items], sep='\n')


def cmd_node_info(args: argparse.Namespace, ros_args: list[str]) -> int:
    """``ros2 node info NODE``."""
    with cli_node(ros_args) as node:
        full = node.require_node(args.node_name)
        ns, _, name = full.rpartition('/')
        ns = ns or '/'
        n = node.node

        def keep(items: Any) -> list[tuple[str, list[str]]]:
            return sorted(
                (t, list(ty)) for t, ty in items if args.include_hidden or not is_hidden(t)
            )

        subs = keep(n.get_subscriber_names_and_types_by_node(name, ns))
        pubs = keep(n.get_publisher_names_and_types_by_node(name, ns))
        srvs_all = list(n.get_service_names_and_types_by_node(name, ns))
        clis_all = list(n.get_client_names_and_types_by_node(name, ns))
        # actions: their hidden send_goal services (type .../action/X_SendGoal)
        action_srv = [
            (s.removesuffix('/_action/send_goal'), [t.removesuffix('_SendGoal') for t in ty])
            for s, ty in srvs_all
            if s.endswith('/_action/send_goal')
        ]
        action_cli = [
            (s.removesuffix('/_action/send_goal'), [t.removesuffix('_SendGoal') for t in ty])
            for s, ty in clis_all
            if s.endswith('/_action/send_goal')
        ]
        print(full)
        print('  Subscribers:')
        _print_names_and_types(subs)
        print('  Publishers:')
        _print_names_and_types(pubs)
        print('  Service Servers:')
        _print_names_and_types(keep(srvs_all))
        print('  Service Clients:')
        _print_names_and_types(keep(clis_all))
        print('  Action Servers:')
        _print_names_and_types(sorted(action_srv))
        print('  Action Clients:')
        _print_names_and_types(sorted(action_cli))
    return 0


def register(sub: Any) -> None:
    """Add ``ros2 run``, ``ros2 pkg`` and ``ros2 node``."""
    p = sub.add_parser('run', help='Run a package specific executable')
    p.add_argument('--prefix', help='Prefix command, which should go before the executable.')
    p.add_argument('package_name', help='Name of the ROS package')
    p.add_argument('executable_name', help='Name of the executable')
    p.add_argument(
        'argv', nargs=argparse.REMAINDER, help='Pass arbitrary arguments to the executable'
    )
    p.set_defaults(func=cmd_run, verb='run', keep_ros_args=True)

    p = sub.add_parser('pkg', help='Various package related sub-commands')
    verbs = p.add_subparsers(
        dest='verb', metavar='Call `ros2 pkg <command> -h` for more detailed usage.'
    )
    verbs.required = True
    v = verbs.add_parser('list', help='Output a list of available packages')
    v.set_defaults(func=cmd_pkg_list)
    v = verbs.add_parser('executables', help='Output a list of package specific executables')
    v.add_argument('package_name', nargs='?', help='Name of the ROS package')
    v.add_argument(
        '--full-path', action='store_true', help='Output the full path of the executables'
    )
    v.set_defaults(func=cmd_pkg_executables)
    v = verbs.add_parser('prefix', help='Output the prefix path of a package')
    v.add_argument('package_name', help='The package name')
    v.add_argument('--share', action='store_true', help='Show share directory for the package')
    v.set_defaults(func=cmd_pkg_prefix)

    p = sub.add_parser('node', help='Various node related sub-commands')
    verbs = p.add_subparsers(
        dest='verb', metavar='Call `ros2 node <command> -h` for more detailed usage.'
    )
    verbs.required = True
    v = verbs.add_parser('list', help='Output a list of available nodes')
    add_common_arguments(v)
    v.add_argument('-a', '--all', action='store_true', help='Display all nodes even hidden ones')
    v.add_argument(
        '-c',
        '--count-nodes',
        action='store_true',
        help='Only display the number of nodes discovered',
    )
    v.set_defaults(func=cmd_node_list)
    v = verbs.add_parser('info', help='Output information about a node')
    add_common_arguments(v)
    v.add_argument('node_name', help='Node name to request information')
    v.add_argument(
        '--include-hidden',
        action='store_true',
        help='Display hidden topics, services, and actions as well',
    )
    v.set_defaults(func=cmd_node_info)
