"""``ros2 service`` (list, call) and ``ros2 lifecycle`` (nodes, get, list, set)."""

from __future__ import annotations

import argparse
import sys
import time
from typing import Any

import yaml

import flapwing_rig.cli.msgfmt as msgfmt

from .common import (
    CliError,
    CliNode,
    add_common_arguments,
    cli_node,
    closest,
    interface_class,
    is_hidden,
)

CALL_TIMEOUT_S = 10.0
WAIT_SERVICE_S = 5.0  # for a named service after discovery (the graph may still be filling)


def service_types(node: CliNode, include_hidden: bool = True) -> dict[str, list[str]]:
    """Service name -> types in the graph."""
    return {
        n: list(t)
        for n, t in node.node.get_service_names_and_types()
        if include_hidden or not is_hidden(n)
    }


def cmd_list(args: argparse.Namespace, ros_args: list[str]) -> int:
    """``ros2 service list``."""
    with cli_node(ros_args) as node:
        items = sorted(service_types(node, args.include_hidden_services).items())
    if args.count_services:
        print(len(items))
        return 0
    for name, types in items:
        print(f'{name} [{", ".join(types)}]' if args.show_types else name)
    return 0


def cmd_call(args: argparse.Namespace, ros_args: list[str]) -> int:
    """``ros2 service call SERVICE TYPE [VALUES]``."""
    if args.rate is not None and args.rate <= 0:
        raise CliError('rate must be greater than zero')
    srv = interface_class(args.service_type, 'srv')
    text = sys.stdin.read() if args.stdin else args.values
    try:
        values = yaml.safe_load(text)
    except yaml.YAMLError as err:
        raise CliError(f'the values are not valid YAML: {str(err).splitlines()[0]}') from None
    request = srv.Request()
    try:
        msgfmt.fill_message(request, values)
    except msgfmt.FieldError as err:
        raise CliError(f'Failed to populate field: {err}') from None
    with cli_node(ros_args) as node:
        known: dict[str, list[str]] = {}

        def found() -> bool:
            nonlocal known
            known = service_types(node)
            return args.service_name in known

        if not node.wait_for(found, WAIT_SERVICE_S):
            raise CliError(
                f"Service not available: '{args.service_name}'"
                + closest(args.service_name, [s for s in known if not is_hidden(s)])
            )
        wanted = args.service_type if args.service_type.count('/') == 2 else None
        if wanted and wanted not in known[args.service_name]:
            raise CliError(
                f"Service '{args.service_name}' is of type {', '.join(known[args.service_name])},"
                f' not {wanted}'
            )
        client = node.node.create_client(srv, args.service_name)
        if not client.service_is_ready():
            print('waiting for service to become available...')
            if not node.wait_for(client.service_is_ready, CALL_TIMEOUT_S):
                raise CliError(f"Service '{args.service_name}' did not become available")
        period = 1.0 / args.rate if args.rate else None
        while True:
            print(f'requester: making request: {request!r}\n')
            last = time.monotonic()
            future = client.call_async(request)
            if not node.spin_until(future, CALL_TIMEOUT_S) or future.result() is None:
                raise CliError(f'Exception while calling service: {future.exception()!r}')
            print(f'response:\n{future.result()!r}\n', flush=True)
            if period is None or not node.context.ok():
                break
            node.spin_for(max(0.0, last + period - time.monotonic()))
    return 0


# -- lifecycle ----------------------------------------------------------------------------------
def lifecycle_nodes(node: CliNode, include_hidden: bool = False) -> list[str]:
    """Nodes that offer ``<node>/get_state`` of type lifecycle_msgs/srv/GetState."""
    out = [
        name.removesuffix('/get_state')
        for name, types in node.node.get_service_names_and_types()
        if name.endswith('/get_state') and 'lifecycle_msgs/srv/GetState' in types
    ]
    return sorted(n for n in set(out) if include_hidden or not is_hidden(n))


def _require_lifecycle(node: CliNode, name: str) -> str:
    full = node.require_node(name)
    nodes = lifecycle_nodes(node, include_hidden=True)
    if full not in nodes:
        raise CliError(f"Node '{full}' is not a lifecycle node" + closest(full, nodes))
    return full


def _lc_call(node: CliNode, service: str, srv: Any, request: Any) -> Any:
    client = node.node.create_client(srv, service)
    if not node.wait_for(client.service_is_ready, CALL_TIMEOUT_S):
        raise CliError(f"Exception while calling service of node '{service}': not available")
    future = client.call_async(request)
    if not node.spin_until(future, CALL_TIMEOUT_S) or future.result() is None:
        raise CliError(f"Exception while calling service '{service}': {future.exception()}")
    return future.result()


def cmd_lc_nodes(args: argparse.Namespace, ros_args: list[str]) -> int:
    """``ros2 lifecycle nodes``."""
    with cli_node(ros_args) as node:
        names = lifecycle_nodes(node, args.all)
    if args.count_nodes:
        print(len(names))
    elif names:
        print(*names, sep='\n')
    return 0


def cmd_lc_get(args: argparse.Namespace, ros_args: list[str]) -> int:
    """``ros2 lifecycle get [NODE]``."""
    from lifecycle_msgs.srv import GetState

    with cli_node(ros_args) as node:
        names = (
            [_require_lifecycle(node, args.node_name)]
            if args.node_name
            else lifecycle_nodes(node, args.include_hidden_nodes)
        )
        for name in names:
            state = _lc_call(node, f'{name}/get_state', GetState, GetState.Request()).current_state
            prefix = '' if args.node_name else f'{name}: '
            print(f'{prefix}{state.label} [{state.id}]')
    return 0


def cmd_lc_list(args: argparse.Namespace, ros_args: list[str]) -> int:
    """``ros2 lifecycle list NODE``: the transitions available now (``-a``: all)."""
    from lifecycle_msgs.srv import GetAvailableTransitions

    with cli_node(ros_args) as node:
        name = _require_lifecycle(node, args.node_name)
        service = 'get_transition_graph' if args.all else 'get_available_transitions'
        resp = _lc_call(
            node, f'{name}/{service}', GetAvailableTransitions, GetAvailableTransitions.Request()
        )
        for t in resp.available_transitions:
            print(
                f'- {t.transition.label} [{t.transition.id}]\n'
                f'\tStart: {t.start_state.label}\n'
                f'\tGoal: {t.goal_state.label}'
            )
    return 0


def cmd_lc_set(args: argparse.Namespace, ros_args: list[str]) -> int:
    """``ros2 lifecycle set NODE TRANSITION`` (label or id)."""
    from lifecycle_msgs.srv import ChangeState, GetAvailableTransitions

    with cli_node(ros_args) as node:
        name = _require_lifecycle(node, args.node_name)
        resp = _lc_call(
            node,
            f'{name}/get_available_transitions',
            GetAvailableTransitions,
            GetAvailableTransitions.Request(),
        )
        available = [t.transition for t in resp.available_transitions]
        chosen = next((t for t in available if t.label == args.transition), None) or next(
            (t for t in available if str(t.id) == args.transition), None
        )
        if chosen is None:
            listing = ', '.join(f'{t.label} [{t.id}]' for t in available)
            raise CliError(
                f"Unknown transition requested: '{args.transition}'"
                + closest(args.transition, [t.label for t in available])
                + f'; available ones are: {listing}'
            )
        request = ChangeState.Request()
        request.transition.id = chosen.id
        request.transition.label = chosen.label
        result = _lc_call(node, f'{name}/change_state', ChangeState, request)
        if not result.success:
            print('Transitioning failed', file=sys.stderr)
            return 1
        print('Transitioning successful')
    return 0


def register(sub: Any) -> None:
    """Add ``ros2 service`` and ``ros2 lifecycle``."""
    p = sub.add_parser('service', help='Various service related sub-commands')
    verbs = p.add_subparsers(
        dest='verb', metavar='Call `ros2 service <command> -h` for more detailed usage.'
    )
    verbs.required = True
    v = verbs.add_parser('list', help='Output a list of available services')
    add_common_arguments(v)
    v.add_argument(
        '-t', '--show-types', action='store_true', help='Additionally show the service type'
    )
    v.add_argument(
        '-c',
        '--count-services',
        action='store_true',
        help='Only display the number of services discovered',
    )
    v.add_argument(
        '--include-hidden-services', action='store_true', help='Consider hidden services as well'
    )
    v.set_defaults(func=cmd_list)
    v = verbs.add_parser('call', help='Call a service')
    v.add_argument(
        'service_name', help="Name of the ROS service to call to (e.g. '/add_two_ints')"
    )
    v.add_argument('service_type', help="Type of the ROS service (e.g. 'std_srvs/srv/Empty')")
    g = v.add_mutually_exclusive_group()
    g.add_argument(
        'values',
        nargs='?',
        default='{}',
        help="Values to fill the service request with in YAML format (e.g. '{a: 1, b: 2}'), "
        'otherwise the service request will be published with default values',
    )
    g.add_argument('--stdin', action='store_true', help='Read values from standard input')
    v.add_argument(
        '-r', '--rate', metavar='N', type=float, help='Repeat the call at a specific rate in Hz'
    )
    v.set_defaults(func=cmd_call)

    p = sub.add_parser('lifecycle', help='Various lifecycle related sub-commands')
    verbs = p.add_subparsers(
        dest='verb', metavar='Call `ros2 lifecycle <command> -h` for more detailed usage.'
    )
    verbs.required = True
    v = verbs.add_parser('nodes', help='Output a list of nodes with lifecycle')
    add_common_arguments(v)
    v.add_argument('-a', '--all', action='store_true', help='Display all nodes even hidden ones')
    v.add_argument(
        '-c',
        '--count-nodes',
        action='store_true',
        help='Only display the number of nodes discovered',
    )
    v.set_defaults(func=cmd_lc_nodes)
    v = verbs.add_parser('get', help='Get lifecycle state for one or more nodes')
    add_common_arguments(v)
    v.add_argument('node_name', nargs='?', help='Name of the ROS node')
    v.add_argument(
        '--include-hidden-nodes', action='store_true', help='Consider hidden nodes as well'
    )
    v.set_defaults(func=cmd_lc_get)
    v = verbs.add_parser('list', help='Output a list of available transitions')
    add_common_arguments(v)
    v.add_argument('node_name', help='Name of the ROS node')
    v.add_argument(
        '--include-hidden-nodes', action='store_true', help='Consider hidden nodes as well'
    )
    v.add_argument('-a', '--all', action='store_true', help='Display all existing transitions')
    v.set_defaults(func=cmd_lc_list)
    v = verbs.add_parser('set', help='Trigger lifecycle state transition')
    add_common_arguments(v)
    v.add_argument('node_name', help='Name of the ROS node')
    v.add_argument(
        '--include-hidden-nodes', action='store_true', help='Consider hidden nodes as well'
    )
    v.add_argument('transition', help='The lifecycle transition')
    v.set_defaults(func=cmd_lc_set)
