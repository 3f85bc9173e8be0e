"""``echo``: print messages of a topic, for machines without ros2cli (``ros2 topic echo``).

Example::

    ros2 run flapwing_rig echo /flapwing/sim/cycle --count 3 --json
"""

from __future__ import annotations

import argparse
import importlib
import json
import math
import sys
import time
from collections.abc import Sequence
from typing import Any


def message_class(type_name: str) -> Any:
    """Import a message class from ``pkg/msg/Name`` (or ``pkg/Name``).

    Raises:
        ValueError: the name is not of that form or the type cannot be imported.
    """
    parts = type_name.split('/')
    if len(parts) == 2:
        parts = [parts[0], 'msg', parts[1]]
    if len(parts) != 3:
        msg = f'message type {type_name!r} is not of the form pkg/msg/Name'
        raise ValueError(msg)
    try:
        return getattr(importlib.import_module(f'{parts[0]}.{parts[1]}'), parts[2])
    except (ImportError, AttributeError) as err:
        msg = f'cannot import message type {type_name!r}: {err}'
        raise ValueError(msg) from None


def to_plain(msg: Any) -> Any:
    """Convert a generated message (recursively) into dicts, lists and numbers for printing."""
    if hasattr(msg, 'get_fields_and_field_types'):
        return {name: to_plain(getattr(msg, name)) for name in msg.get_fields_and_field_types()}
    if isinstance(msg, list | tuple) or type(msg).__name__ in {'array', 'ndarray'}:
        return [to_plain(x) for x in msg]
    if isinstance(msg, float) and not math.isfinite(msg):
        return None if math.isnan(msg) else str(msg)
    if isinstance(msg, bytes):
        return list(msg)
    return msg


def build_parser() -> argparse.ArgumentParser:
    """Command-line interface."""
    p = argparse.ArgumentParser(prog='echo', description=__doc__.splitlines()[0])
    p.add_argument('topic', help='topic name (absolute, or relative to the node namespace)')
    p.add_argument('--type', help='message type pkg/msg/Name (default: discovered from the graph)')
    p.add_argument('--count', type=int, default=0, help='exit after N messages (0: until Ctrl-C)')
    p.add_argument('--timeout', type=float, default=0.0, help='exit 1 if nothing in S seconds')
    p.add_argument('--json', action='store_true', help='one JSON object per line')
    p.add_argument('--depth', type=int, default=100, help='queue depth (reliable QoS)')
    return p


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point."""
    import rclpy
    from rclpy.executors import ExternalShutdownException

    args_in = list(sys.argv[1:] if argv is None else argv)
    ros_args = rclpy.utilities.remove_ros_args(['echo', *args_in])[1:]
    args = build_parser().parse_args(ros_args)
    from flapwing_sim.ros_common import init_ros

    init_ros(args=['echo', *args_in])
    node = rclpy.create_node('echo', start_parameter_services=False)
    try:
        topic = node.resolve_topic_name(args.topic)
        type_name = args.type
        deadline = time.monotonic() + (args.timeout or 10.0)
        while type_name is None and time.monotonic() < deadline:
            types = dict(node.get_topic_names_and_types())
            if topic in types:
                type_name = types[topic][0]
                break
            rclpy.spin_once(node, timeout_sec=0.1)
        if type_name is None:
            print(f'echo: topic {topic} not found; pass --type', file=sys.stderr)
            return 1
        cls = message_class(type_name)
        received = 0
        done = False

        def on_msg(msg: Any) -> None:
            nonlocal received, done
            received += 1
            data = to_plain(msg)
            print(json.dumps(data) if args.json else f'{data}\n---', flush=True)
            if args.count and received >= args.count:
                done = True

        node.create_subscription(cls, topic, on_msg, args.depth)
        start = time.monotonic()
        while not done:
            rclpy.spin_once(node, timeout_sec=0.1)
            if args.timeout and received == 0 and time.monotonic() - start > args.timeout:
                print(f'echo: no message on {topic} within {args.timeout} s', file=sys.stderr)
                return 1
        return 0
    except (KeyboardInterrupt, ExternalShutdownException):
        return 0
    finally:
        node.destroy_node()
        rclpy.try_shutdown()


if __name__ == '__main__':
    sys.exit(main())
