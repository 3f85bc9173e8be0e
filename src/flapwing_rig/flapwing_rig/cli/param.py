"""``ros2 param``: list, get, set, describe, dump, load (ros2cli Jazzy output layout)."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

import yaml

from .common import CliError, CliNode, add_common_arguments, cli_node, closest

SERVICE_TIMEOUT_S = 5.0

TYPE_NAMES = {
    1: 'boolean',
    2: 'integer',
    3: 'double',
    4: 'string',
    5: 'byte array',
    6: 'boolean array',
    7: 'integer array',
    8: 'double array',
    9: 'string array',
    0: 'not set',
}
LABELS = {
    1: ('Boolean value is:', 'bool_value'),
    2: ('Integer value is:', 'integer_value'),
    3: ('Double value is:', 'double_value'),
    4: ('String value is:', 'string_value'),
    5: ('Byte values are:', 'byte_array_value'),
    6: ('Boolean values are:', 'bool_array_value'),
    7: ('Integer values are:', 'integer_array_value'),
    8: ('Double values are:', 'double_array_value'),
    9: ('String values are:', 'string_array_value'),
}


def _client(node: CliNode, node_name: str) -> Any:
    from rclpy.parameter_client import AsyncParameterClient

    client = AsyncParameterClient(node.node, node_name)
    if not client.wait_for_services(timeout_sec=SERVICE_TIMEOUT_S):
        raise CliError(
            f'Wait for service timed out waiting for parameter services for node {node_name}'
        )
    return client


def _call(node: CliNode, future: Any, what: str, node_name: str) -> Any:
    if not node.spin_until(future, SERVICE_TIMEOUT_S) or future.result() is None:
        raise CliError(f"Exception while calling {what} service of node '{node_name}'")
    return future.result()


def _names(node: CliNode, client: Any, node_name: str) -> list[str]:
    return sorted(_call(node, client.list_parameters(), 'list_parameters', node_name).result.names)


def _plain(value: Any) -> Any:
    if hasattr(value, 'tolist'):
        return value.tolist()
    if isinstance(value, bytes | list | tuple):
        return list(value)
    return value


def _require_param(node: CliNode, client: Any, node_name: str, name: str) -> None:
    names = _names(node, client, node_name)
    if name not in names:
        raise CliError(f"Parameter not set: '{name}' on {node_name}" + closest(name, names))


def cmd_list(args: argparse.Namespace, ros_args: list[str]) -> int:
    """``ros2 param list [NODE]``."""
    import re

    with cli_node(ros_args) as node:
        if args.node_name:
            nodes = [node.require_node(args.node_name)]
        else:
            nodes = node.node_names(args.include_hidden_nodes)
        pattern = re.compile(args.filter) if args.filter else None
        for name in nodes:
            try:
                client = _client(node, name)
            except CliError:
                print(f'Wait for service timed out waiting for parameter services for node {name}')
                continue
            fut = client.list_parameters(prefixes=args.param_prefixes or None)
            names = sorted(_call(node, fut, 'list_parameters', name).result.names)
            if pattern is not None:
                names = [n for n in names if pattern.match(n)]
            if not args.node_name and names:
                print(f'{name}:')
            types: dict[str, str] = {}
            if args.param_type and names:
                resp = _call(node, client.describe_parameters(names), 'describe', name)
                types = {d.name: TYPE_NAMES.get(d.type, '?') for d in resp.descriptors}
            for n in names:
                print(f'  {n} (type: {types[n]})' if args.param_type else f'  {n}')
    return 0


def cmd_get(args: argparse.Namespace, ros_args: list[str]) -> int:
    """``ros2 param get NODE NAME``."""
    with cli_node(ros_args) as node:
        full = node.require_node(args.node_name)
        client = _client(node, full)
        resp = _call(node, client.get_parameters([args.parameter_name]), 'get', full)
        if not resp.values or resp.values[0].type == 0:
            _require_param(node, client, full, args.parameter_name)
            raise CliError('Parameter not set')
        pv = resp.values[0]
        label, attr = LABELS.get(pv.type, (f'Unknown parameter type {pv.type}', 'bool_value'))
        value = _plain(getattr(pv, attr))
        print(value if args.hide_type else f'{label} {value}')
    return 0


def cmd_set(args: argparse.Namespace, ros_args: list[str]) -> int:
    """``ros2 param set NODE NAME VALUE`` (the value is YAML, as in ros2cli)."""
    from rcl_interfaces.msg import Parameter
    from rclpy.parameter import get_parameter_value

    with cli_node(ros_args) as node:
        full = node.require_node(args.node_name)
        client = _client(node, full)
        _require_param(node, client, full, args.parameter_name)
        param = Parameter()
        param.name = args.parameter_name
        param.value = get_parameter_value(string_value=args.value)
        resp = _call(node, client.set_parameters([param]), 'set_parameters', full)
        result = resp.results[0]
        if result.successful:
            print('Set parameter successful' + (f': {result.reason}' if result.reason else ''))
            return 0
        # ros2cli prints this and exits 0; a refused value is an error for scripts here
        raise CliError(
            'Setting parameter failed' + (f': {result.reason}' if result.reason else '')
        )


def cmd_describe(args: argparse.Namespace, ros_args: list[str]) -> int:
    """``ros2 param describe NODE NAME...``."""
    with cli_node(ros_args) as node:
        full = node.require_node(args.node_name)
        client = _client(node, full)
        names = _names(node, client, full)
        for name in args.parameter_names:
            if name not in names:
                raise CliError(f"Parameter not set: '{name}' on {full}" + closest(name, names))
        resp = _call(node, client.describe_parameters(args.parameter_names), 'describe', full)
        for d in resp.descriptors:
            print('Parameter name:', d.name)
            print('  Type:', TYPE_NAMES.get(d.type, '?'))
            if d.description:
                print('  Description:', d.description)
            print('  Constraints:')
            if d.read_only:
                print('    Read only: true')
            ranges = list(d.floating_point_range) + list(d.integer_range)
            if ranges:
                r = ranges[0]
                print('    Min value:', r.from_value)
                print('    Max value:', r.to_value)
                if r.step:
                    print('    Step:', r.step)
            if d.additional_constraints:
                print('    Additional constraints:', d.additional_constraints)
    return 0


def _nest(target: dict[str, Any], dotted: str, value: Any) -> None:
    head, dot, rest = dotted.partition('.')
    if dot:
        _nest(target.setdefault(head, {}), rest, value)
    else:
        target[head] = value


def cmd_dump(args: argparse.Namespace, ros_args: list[str]) -> int:
    """``ros2 param dump NODE``: the node's parameters as a parameter YAML file."""
    from rclpy.parameter import parameter_value_to_python

    with cli_node(ros_args) as node:
        full = node.require_node(args.node_name)
        client = _client(node, full)
        names = _names(node, client, full)
        resp = _call(node, client.get_parameters(names), 'get_parameters', full)
        params: dict[str, Any] = {}
        for name, pv in zip(names, resp.values, strict=True):
            _nest(params, name, _plain(parameter_value_to_python(pv)))
        print(yaml.dump({full: {'ros__parameters': params}}, default_flow_style=False))
    return 0


def cmd_load(args: argparse.Namespace, ros_args: list[str]) -> int:
    """``ros2 param load NODE FILE``."""
    from rclpy.parameter import parameter_dict_from_yaml_file

    path = Path(args.parameter_file)
    if not path.is_file():
        raise CliError(f"Parameter file '{path}' does not exist")
    with cli_node(ros_args) as node:
        full = node.require_node(args.node_name)
        try:
            wanted = parameter_dict_from_yaml_file(
                str(path), not args.no_use_wildcard, target_nodes=[full]
            )
        except (RuntimeError, yaml.YAMLError, TypeError, ValueError) as err:
            raise CliError(f'{path}: {str(err).splitlines()[0]}') from None
        client = _client(node, full)
        names = _names(node, client, full)
        unknown = [n for n in wanted if n not in names]
        if unknown:
            raise CliError(
                f"{path}: parameter '{unknown[0]}' is not declared by {full}"
                + closest(unknown[0], names)
            )
        params = list(wanted.values())
        resp = _call(node, client.set_parameters(params), 'set_parameters', full)
        failed = False
        for param, result in zip(params, resp.results, strict=True):
            if result.successful:
                print(f'Set parameter {param.name} successful' + (
                    f': {result.reason}' if result.reason else ''))  # fmt: skip
            else:
                failed = True
                print(
                    f'Set parameter {param.name} failed'
                    + (f': {result.reason}' if result.reason else ''),
                    file=sys.stderr,
                )
    return 1 if failed else 0


def _node_verb(verbs: Any, name: str, help_: str) -> Any:
    """A ``ros2 param`` verb on one node: the common options, ``node_name``, hidden nodes."""
    v = verbs.add_parser(name, help=help_)
    add_common_arguments(v)
    v.add_argument('node_name', help='Name of the ROS node')
    v.add_argument(
        '--include-hidden-nodes', action='store_true', help='Consider hidden nodes as well'
    )
    return v


def _add_timeout(v: Any, func: Any) -> None:
    """The verb's ``--timeout`` (last, as in ros2cli) and its handler."""
    v.add_argument(
        '--timeout',
        metavar='N',
        type=int,
        default=1,
        help='Wait for N seconds until node becomes available (default %(default)s sec)',
    )
    v.set_defaults(func=func)


def register(sub: Any) -> None:
    """Add ``ros2 param`` and its verbs."""
    p = sub.add_parser('param', help='Various param related sub-commands')
    verbs = p.add_subparsers(
        dest='verb', metavar='Call `ros2 param <command> -h` for more detailed usage.'
    )
    verbs.required = True

    v = verbs.add_parser('list', help='Output a list of available parameters')
    add_common_arguments(v)
    v.add_argument('node_name', nargs='?', help='Name of the ROS node')
    v.add_argument('--filter', help='Filter parameters with regular expression')
    v.add_argument(
        '--include-hidden-nodes', action='store_true', help='Consider hidden nodes as well'
    )
    v.add_argument(
        '--param-prefixes',
        nargs='+',
        default=[],
        help='Only list parameters with the provided prefixes',
    )
    v.add_argument(
        '--param-type', action='store_true', help='Print parameter types with parameter names'
    )
    v.set_defaults(func=cmd_list)

    v = _node_verb(verbs, 'get', 'Get parameter')
    v.add_argument('parameter_name', help='Name of the parameter')
    v.add_argument('--hide-type', action='store_true', help='Hide the type information')
    _add_timeout(v, cmd_get)

    v = _node_verb(verbs, 'set', 'Set parameter')
    v.add_argument('parameter_name', help='Name of the parameter')
    v.add_argument('value', help='Value of the parameter')
    _add_timeout(v, cmd_set)

    v = _node_verb(verbs, 'describe', 'Show descriptive information about declared parameters')
    v.add_argument('parameter_names', nargs='+', help='Names of the parameters')
    _add_timeout(v, cmd_describe)

    v = _node_verb(verbs, 'dump', 'Show all of the parameters of a node in a YAML file format')
    _add_timeout(v, cmd_dump)

    v = _node_verb(verbs, 'load', 'Load parameter file for a node')
    v.add_argument('parameter_file', help='Parameter file')
    v.add_argument(
        '--no-use-wildcard',
        action='store_true',
        help="Do not load parameters in the '/**' namespace into the node",
    )
    _add_timeout(v, cmd_load)
