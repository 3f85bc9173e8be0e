"""``ros2 topic``: list, info, echo, hz, bw, pub (the ros2cli Jazzy flags and output layout).

Subscriptions drain their queue in one callback (``take_message`` until empty), so a Python
``echo --csv`` keeps up with the rig's 2 kHz ``rig/wrench`` (benchmarks/cli_echo.py).
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from typing import Any

import yaml

import flapwing_rig.cli.msgfmt as msgfmt

from .common import CliError, CliNode, add_common_arguments, cli_node, closest, is_hidden

#: How long a command waits for a topic it names to appear in the graph [s].
TOPIC_WAIT_S = 5.0
DEFAULT_HZ_WINDOW = 10000
DEFAULT_BW_WINDOW = 100
# ros2cli subscribes with the sensor_data profile (depth 5). A Python subscriber descheduled
# for a few ms then loses 2 kHz samples from its reader cache, so when --qos-depth is not given
# this implementation keeps 2 s of the rig's stream (documented in the README).
DEFAULT_SUB_DEPTH = 4000


def add_qos_arguments(parser: argparse.ArgumentParser, default_profile: str) -> None:
    """ros2cli's --qos-* options."""
    from rclpy.qos import (
        QoSDurabilityPolicy,
        QoSHistoryPolicy,
        QoSLivelinessPolicy,
        QoSPresetProfiles,
        QoSReliabilityPolicy,
    )

    parser.add_argument(
        '--qos-profile',
        choices=QoSPresetProfiles.short_keys(),
        default=default_profile,
        help=f'Quality of service preset profile (default: {default_profile})',
    )
    parser.add_argument('--qos-depth', metavar='N', type=int, help='Queue size setting')
    parser.add_argument(
        '--qos-history', choices=QoSHistoryPolicy.short_keys(), help='History of samples'
    )
    parser.add_argument(
        '--qos-reliability',
        choices=QoSReliabilityPolicy.short_keys(),
        help='Quality of service reliability setting',
    )
    parser.add_argument(
        '--qos-durability',
        choices=QoSDurabilityPolicy.short_keys(),
        help='Quality of service durability setting',
    )
    parser.add_argument(
        '--qos-liveliness', choices=QoSLivelinessPolicy.short_keys(), help='Liveliness setting'
    )
    parser.add_argument(
        '--qos-liveliness-lease-duration-seconds',
        type=float,
        help='Liveliness lease duration [s]',
    )


_QOS_KEYS = (
    'qos_depth',
    'qos_history',
    'qos_reliability',
    'qos_durability',
    'qos_liveliness',
    'qos_liveliness_lease_duration_seconds',
)


def _copy_qos(p: Any) -> Any:
    from rclpy.qos import QoSProfile

    return QoSProfile(
        history=p.history,
        depth=p.depth,
        reliability=p.reliability,
        durability=p.durability,
        lifespan=p.lifespan,
        deadline=p.deadline,
        liveliness=p.liveliness,
        liveliness_lease_duration=p.liveliness_lease_duration,
    )


def choose_qos(node: CliNode, topic: str, args: argparse.Namespace, publishing: bool) -> Any:
    """The profile: the preset with overrides, matched to the publishers as ros2cli does."""
    from rclpy.duration import Duration
    from rclpy.qos import (
        QoSDurabilityPolicy,
        QoSHistoryPolicy,
        QoSLivelinessPolicy,
        QoSPresetProfiles,
        QoSReliabilityPolicy,
    )

    defaults = dict.fromkeys(_QOS_KEYS)
    args = argparse.Namespace(**{**defaults, **vars(args)})
    preset = getattr(args, 'qos_profile', None) or 'sensor_data'
    profile = _copy_qos(QoSPresetProfiles.get_from_short_key(preset))
    explicit = args.qos_reliability is not None or args.qos_durability is not None
    if not publishing and not explicit:
        infos = node.node.get_publishers_info_by_topic(topic)
        if infos:
            rel = all(i.qos_profile.reliability == QoSReliabilityPolicy.RELIABLE for i in infos)
            profile.reliability = (
                QoSReliabilityPolicy.RELIABLE if rel else QoSReliabilityPolicy.BEST_EFFORT
            )
            tl = all(
                i.qos_profile.durability == QoSDurabilityPolicy.TRANSIENT_LOCAL for i in infos
            )
            profile.durability = (
                QoSDurabilityPolicy.TRANSIENT_LOCAL if tl else QoSDurabilityPolicy.VOLATILE
            )
    if args.qos_reliability is not None:
        profile.reliability = QoSReliabilityPolicy.get_from_short_key(args.qos_reliability)
    if args.qos_durability is not None:
        profile.durability = QoSDurabilityPolicy.get_from_short_key(args.qos_durability)
    if args.qos_history is not None:
        profile.history = QoSHistoryPolicy.get_from_short_key(args.qos_history)
    if args.qos_liveliness is not None:
        profile.liveliness = QoSLivelinessPolicy.get_from_short_key(args.qos_liveliness)
    if args.qos_liveliness_lease_duration_seconds is not None:
        profile.liveliness_lease_duration = Duration(
            seconds=args.qos_liveliness_lease_duration_seconds
        )
    if args.qos_depth is not None:
        profile.depth = args.qos_depth
    elif not publishing:
        profile.depth = max(profile.depth, DEFAULT_SUB_DEPTH)
    return profile


def topic_types(node: CliNode, include_hidden: bool = True) -> dict[str, list[str]]:
    """Topic name -> types in the graph."""
    return {
        name: list(types)
        for name, types in node.node.get_topic_names_and_types()
        if include_hidden or not is_hidden(name)
    }


def resolve_topic(
    node: CliNode, topic: str, type_name: str | None, wait_s: float = TOPIC_WAIT_S
) -> Any:
    """The message class of ``topic``: from ``type_name`` or from the graph.

    Raises:
        CliError: the topic is not in the graph and no type was given (names the closest).
    """
    if type_name:
        return msgfmt_class(type_name)
    known: dict[str, list[str]] = {}

    def found() -> bool:
        nonlocal known
        known = topic_types(node)
        return topic in known

    if not node.wait_for(found, wait_s):
        names = [t for t in known if not is_hidden(t)]
        raise CliError(
            f"Could not determine the type for the passed topic: '{topic}' is not published"
            + closest(topic, names)
        )
    return msgfmt_class(known[topic][0])


def msgfmt_class(type_name: str) -> Any:
    """Message class of ``pkg/msg/Name``."""
    from .common import interface_class

    return interface_class(type_name, 'msg')


def _draining_subscription(
    node: CliNode, cls: Any, topic: str, qos: Any, on_msg: Any, raw: bool = False
) -> Any:
    """A subscription whose callback also takes every message already queued."""
    holder: dict[str, Any] = {}

    def callback(msg: Any) -> None:
        on_msg(msg)
        sub = holder['sub']
        handle = sub.handle
        while node.context.ok():
            try:
                with handle:
                    taken = handle.take_message(cls, raw)
            except Exception:  # shut down by Ctrl-C between two takes
                return
            if taken is None:
                return
            on_msg(taken[0])

    holder['sub'] = node.node.create_subscription(cls, topic, callback, qos, raw=raw)
    return holder['sub']


# -- verbs --------------------------------------------------------------------------------------
def cmd_list(args: argparse.Namespace, ros_args: list[str]) -> int:
    """``ros2 topic list``."""
    with cli_node(ros_args) as node:
        items = sorted(topic_types(node, args.include_hidden_topics).items())
        if args.count_topics:
            print(len(items))
            return 0
        if args.verbose:
            for title, count in (('Published topics:', True), ('Subscribed topics:', False)):
                print(title)
                for name, types in items:
                    n = (
                        node.node.count_publishers(name)
                        if count
                        else node.node.count_subscribers(name)
                    )
                    if n:
                        what = 'publisher' if count else 'subscriber'
                        plural = 's' if n > 1 else ''
                        print(f' * {name} [{", ".join(types)}] {n} {what}{plural}')
                print()
            return 0
        for name, types in items:
            print(f'{name} [{", ".join(types)}]' if args.show_types else name)
    return 0


def cmd_info(args: argparse.Namespace, ros_args: list[str]) -> int:
    """``ros2 topic info``."""
    with cli_node(ros_args) as node:
        known: dict[str, list[str]] = {}

        def found() -> bool:
            nonlocal known
            known = topic_types(node)
            return args.topic_name in known

        # Without a daemon the graph is what this process discovered: a busy node's endpoints
        # can arrive after the quiet period, so a named topic is waited for (as nodes are).
        if not node.wait_for(found, TOPIC_WAIT_S):
            raise CliError(
                f"Unknown topic '{args.topic_name}'"
                + closest(args.topic_name, [t for t in known if not is_hidden(t)])
            )
        types = known[args.topic_name]
        end = '\n\n' if args.verbose else '\n'
        print(f'Type: {types[0] if len(types) == 1 else types}', end=end)
        print(f'Publisher count: {node.node.count_publishers(args.topic_name)}', end=end)
        if args.verbose:
            for info in node.node.get_publishers_info_by_topic(args.topic_name):
                print(info, end=end)
        print(f'Subscription count: {node.node.count_subscribers(args.topic_name)}', end=end)
        if args.verbose:
            for info in node.node.get_subscriptions_info_by_topic(args.topic_name):
                print(info, end=end)
    return 0


def cmd_echo(args: argparse.Namespace, ros_args: list[str]) -> int:
    """``ros2 topic echo``."""
    field = None
    if args.field is not None:
        field = args.field
        if not [p for p in field.split('.') if p]:
            raise CliError(f"Invalid field value '{args.field}'")
    trunc = None if args.full_length else args.truncate_length
    filt = _filter(args.filter_expr)
    out = sys.stdout
    with cli_node(ros_args) as node:
        cls = resolve_topic(node, args.topic_name, args.message_type)
        qos = choose_qos(node, args.topic_name, args, publishing=False)
        state = {'done': False, 'n': 0}
        lines: list[str] = []

        def on_msg(msg: Any) -> None:
            if state['done']:
                return
            sub = msg
            if field is not None:
                try:
                    sub = msgfmt.select_field(msg, field)
                except msgfmt.FieldError as err:
                    raise CliError(str(err)) from None
            if filt is not None and not filt(sub):
                return
            if args.csv:
                lines.append(msgfmt.to_csv(sub, truncate_length=trunc, no_arr=args.no_arr,
                                           no_str=args.no_str) + '\n')  # fmt: skip
            else:
                lines.append(
                    msgfmt.to_yaml(
                        sub,
                        truncate_length=trunc,
                        no_arr=args.no_arr,
                        no_str=args.no_str,
                        flow_style=args.flow_style,
                    )
                    + '---\n'
                )
            state['n'] += 1
            if args.once:
                state['done'] = True

        _draining_subscription(node, cls, args.topic_name, qos, on_msg)
        deadline = None if args.timeout is None else time.monotonic() + args.timeout
        try:
            while not state['done'] and node.context.ok():
                node.executor.spin_once(timeout_sec=0.1)
                if lines:
                    out.write(''.join(lines))
                    out.flush()
                    lines.clear()
                if deadline is not None and time.monotonic() > deadline:
                    break
        except BrokenPipeError:
            return 0
    return 0


def _filter(expr: str | None) -> Any:
    if not expr:
        return None
    code = compile(expr, '<filter>', 'eval')

    def fn(m: Any) -> bool:
        return bool(eval(code, {'__builtins__': __builtins__}, {'m': m}))

    return fn


class _Intervals:
    """Receive-time intervals over a window (ros2cli's ROSTopicHz statistics)."""

    def __init__(self, window: int) -> None:
        self.window = window
        self.times: list[int] = []
        self.last = -1
        self.last_printed = 0

    def add(self, now_ns: int) -> None:
        if now_ns == 0:
            if self.times:
                print('time has reset, resetting counters')
                self.times = []
            return
        if self.last < 0 or self.last > now_ns:
            self.times = []
        else:
            self.times.append(now_ns - self.last)
            if len(self.times) > self.window:
                del self.times[0 : len(self.times) - self.window]
        self.last = now_ns

    def report(self) -> str | None:
        if not self.times:
            return None
        if self.last_printed == 0:
            self.last_printed = self.last
            return None
        if self.last < self.last_printed + 1_000_000_000:
            return None
        n = len(self.times)
        mean = sum(self.times) / n
        rate = 1e9 / mean if mean > 0 else 0.0
        std = math.sqrt(sum((x - mean) ** 2 for x in self.times) / n)
        self.last_printed = self.last
        return (
            f'average rate: {rate:.3f}\n\tmin: {min(self.times) * 1e-9:.3f}s max: '
            f'{max(self.times) * 1e-9:.3f}s std dev: {std * 1e-9:.5f}s window: {n}'
        )


def cmd_hz(args: argparse.Namespace, ros_args: list[str]) -> int:
    """``ros2 topic hz``: receive times on the node's clock (ROS time), as ros2cli."""
    from rclpy.clock import Clock, ClockType

    filt = _filter(args.filter_expr)
    with cli_node(ros_args) as node:
        cls = resolve_topic(node, args.topic_name, None)
        stats = _Intervals(args.window_size)
        clock = (
            Clock(clock_type=ClockType.SYSTEM_TIME) if args.use_wtime else node.node.get_clock()
        )
        qos = choose_qos(node, args.topic_name, args, publishing=False)

        def on_msg(msg: Any) -> None:
            if filt is not None and not filt(msg):
                return
            stats.add(clock.now().nanoseconds)

        _draining_subscription(node, cls, args.topic_name, qos, on_msg)
        end = None if args.duration is None else time.monotonic() + args.duration
        while node.context.ok() and (end is None or time.monotonic() < end):
            node.executor.spin_once(timeout_sec=0.1)
            text = stats.report()
            if text:
                print(text, flush=True)
    return 0


def _size_text(num: float, per: float) -> str:
    if per < 1000:
        return f'{num:.0f} B'
    if per < 1_000_000:
        return f'{num / 1000:.2f} KB'
    return f'{num / 1000 / 1000:.2f} MB'


def cmd_bw(args: argparse.Namespace, ros_args: list[str]) -> int:
    """``ros2 topic bw``: serialized sizes over the last WINDOW messages, printed every second."""
    with cli_node(ros_args) as node:
        cls = resolve_topic(node, args.topic_name, None)
        times: list[int] = []
        sizes: list[int] = []
        clock = node.node.get_clock()

        def on_msg(raw: Any) -> None:
            times.append(clock.now().nanoseconds)
            sizes.append(len(raw))
            if len(times) > args.window:
                del times[0], sizes[0]

        qos = choose_qos(node, args.topic_name, args, publishing=False)
        _draining_subscription(node, cls, args.topic_name, qos, on_msg, raw=True)
        print(f'Subscribed to [{args.topic_name}]', flush=True)
        next_print = time.monotonic() + 1.0
        end = None if args.duration is None else time.monotonic() + args.duration
        while node.context.ok() and (end is None or time.monotonic() < end):
            node.executor.spin_once(timeout_sec=0.1)
            if time.monotonic() < next_print:
                continue
            next_print += 1.0
            if len(times) < 2:
                continue
            span = (clock.now().nanoseconds - times[0]) * 1e-9
            total = sum(sizes)
            per = total / span if span > 0 else 0.0
            n = len(sizes)
            vals = [_size_text(v, per) for v in (per, total / n, min(sizes), max(sizes))]
            print(
                f'{vals[0]}/s from {n} messages\n\tMessage size mean: {vals[1]} '
                f'min: {vals[2]} max: {vals[3]}',
                flush=True,
            )
    return 0


def cmd_pub(args: argparse.Namespace, ros_args: list[str]) -> int:
    """``ros2 topic pub``."""
    cls = msgfmt_class(args.message_type)
    text = sys.stdin.read() if args.stdin else args.values
    try:
        values = yaml.safe_load(text)
    except yaml.YAMLError as err:
        raise CliError(f'the values are not valid YAML: {str(err).splitlines()[0]}') from None
    try:
        msg = msgfmt.fill_message(cls(), values)
    except msgfmt.FieldError as err:
        raise CliError(f'Failed to populate field: {err}') from None
    times = 1 if args.once else args.times
    wait = args.wait_matching_subscriptions
    if wait is None:
        wait = 1 if times else 0
    with cli_node(ros_args, discover=False) as node:
        qos = choose_qos(node, args.topic_name, args, publishing=True)
        pub = node.node.create_publisher(cls, args.topic_name, qos)
        if wait:
            limit = args.max_wait_time_secs
            print(f'Waiting for at least {wait} matching subscription(s)...')
            ok = node.wait_for(
                lambda: pub.get_subscription_count() >= wait, limit if limit else 1e9
            )
            if not ok:
                raise CliError(
                    f'Timed out waiting for subscribers: {pub.get_subscription_count()} '
                    f'of {wait} matching subscription(s) after {limit} s'
                )
        print('publisher: beginning loop')
        count = 0
        period = 1.0 / args.rate
        next_t = time.monotonic()
        while node.context.ok():
            count += 1
            pub.publish(msg)
            if args.print and count % args.print == 0:
                print(f'publishing #{count}: {msg!r}\n', flush=True)
            if times and count >= times:
                node.spin_for(args.keep_alive)
                break
            next_t += period
            node.spin_for(max(0.0, next_t - time.monotonic()))
    return 0


def register(sub: Any) -> None:
    """Add ``ros2 topic`` and its verbs to the command parser."""
    p = sub.add_parser('topic', help='Various topic related sub-commands')
    verbs = p.add_subparsers(
        dest='verb', metavar='Call `ros2 topic <command> -h` for more detailed usage.'
    )
    verbs.required = True

    v = verbs.add_parser('list', help='Output a list of available topics')
    add_common_arguments(v)
    v.add_argument(
        '-t', '--show-types', action='store_true', help='Additionally show the topic type'
    )
    v.add_argument(
        '-c',
        '--count-topics',
        action='store_true',
        help='Only display the number of topics discovered',
    )
    v.add_argument(
        '--include-hidden-topics', action='store_true', help='Consider hidden topics as well'
    )
    v.add_argument(
        '-v', '--verbose', action='store_true', help='List full details about each topic'
    )
    v.set_defaults(func=cmd_list)

    v = verbs.add_parser('info', help='Print information about a topic')
    add_common_arguments(v)
    v.add_argument('topic_name', help="Name of the ROS topic to get info (e.g. '/chatter')")
    v.add_argument(
        '--verbose',
        '-v',
        action='store_true',
        help='Prints detailed information like the node name, node namespace, topic type, '
        'topic type hash, GUID, and QoS Profile of the publishers and subscribers',
    )
    v.set_defaults(func=cmd_info)

    v = verbs.add_parser('echo', help='Output messages from a topic')
    add_common_arguments(v)
    v.add_argument('topic_name', help="Name of the ROS topic to listen to (e.g. '/chatter')")
    v.add_argument(
        'message_type', nargs='?', help="Type of the ROS message (e.g. 'std_msgs/msg/String')"
    )
    add_qos_arguments(v, 'sensor_data')
    v.add_argument(
        '--csv',
        action='store_true',
        help='Output all recursive fields separated by commas (e.g. for plotting)',
    )
    v.add_argument(
        '--field',
        type=str,
        default=None,
        help="Echo a selected field of a message. Use '.' to select sub-fields.",
    )
    v.add_argument(
        '--full-length',
        '-f',
        action='store_true',
        help='Output all elements for arrays, bytes, and string',
    )
    v.add_argument(
        '--truncate-length',
        '-l',
        type=int,
        default=msgfmt.DEFAULT_TRUNCATE_LENGTH,
        help='The length to truncate arrays, bytes, and string to (default: %(default)s)',
    )
    v.add_argument('--no-arr', action='store_true', help="Don't print array fields of messages")
    v.add_argument('--no-str', action='store_true', help="Don't print string fields of messages")
    v.add_argument(
        '--flow-style',
        action='store_true',
        help='Print collections in the block style (not available with csv format)',
    )
    v.add_argument(
        '--no-lost-messages', action='store_true', help="Don't report when a message is lost"
    )
    v.add_argument(
        '--filter',
        dest='filter_expr',
        help='Python expression to filter messages that are printed (m is the message)',
    )
    v.add_argument(
        '--once', action='store_true', help='Print the first message received and then exit.'
    )
    v.add_argument(
        '--timeout',
        metavar='N',
        type=float,
        default=None,
        help='Set a timeout in seconds for waiting',
    )
    v.set_defaults(func=cmd_echo)

    v = verbs.add_parser('hz', help='Print the average publishing rate to screen')
    add_common_arguments(v)
    v.add_argument('topic_name', help="Name of the ROS topic to listen to (e.g. '/chatter')")
    v.add_argument(
        '--window',
        '-w',
        dest='window_size',
        type=int,
        default=DEFAULT_HZ_WINDOW,
        metavar='WINDOW',
        help=f'window size, in # of messages, for calculating rate (default: {DEFAULT_HZ_WINDOW})',
    )
    v.add_argument(
        '--filter',
        dest='filter_expr',
        default=None,
        metavar='EXPR',
        help='only measure messages matching the specified Python expression',
    )
    v.add_argument(
        '--wall-time',
        dest='use_wtime',
        action='store_true',
        help='calculates rate using wall time',
    )
    v.add_argument(
        '--duration',
        type=float,
        default=None,
        metavar='S',
        help='(this implementation) exit after S seconds',
    )
    v.set_defaults(func=cmd_hz)

    v = verbs.add_parser('bw', help='Display bandwidth used by topic')
    add_common_arguments(v)
    v.add_argument('topic_name', help="Name of the ROS topic to listen to (e.g. '/chatter')")
    v.add_argument(
        '--window',
        '-w',
        type=int,
        default=DEFAULT_BW_WINDOW,
        metavar='WINDOW',
        help='maximum window size, in # of messages, for calculating rate (default: %(default)s)',
    )
    v.add_argument(
        '--duration',
        type=float,
        default=None,
        metavar='S',
        help='(this implementation) exit after S seconds',
    )
    v.set_defaults(func=cmd_bw)

    v = verbs.add_parser('pub', help='Publish a message to a topic')
    v.add_argument('topic_name', help="Name of the ROS topic to publish to (e.g. '/chatter')")
    v.add_argument('message_type', help="Type of the ROS message (e.g. 'std_msgs/String')")
    g = v.add_mutually_exclusive_group()
    g.add_argument(
        'values',
        nargs='?',
        default='{}',
        help="Values to fill the message with in YAML format (e.g. 'data: Hello World')",
    )
    g.add_argument('--stdin', action='store_true', help='Read values from standard input')
    v.add_argument(
        '-r',
        '--rate',
        metavar='N',
        type=float,
        default=1.0,
        help='Publishing rate in Hz (default: 1)',
    )
    v.add_argument(
        '-p',
        '--print',
        metavar='N',
        type=int,
        default=1,
        help='Only print every N-th published message (default: 1)',
    )
    g2 = v.add_mutually_exclusive_group()
    g2.add_argument('-1', '--once', action='store_true', help='Publish one message and exit')
    g2.add_argument(
        '-t', '--times', type=int, default=0, help='Publish this number of times and then exit'
    )
    v.add_argument(
        '-w',
        '--wait-matching-subscriptions',
        type=int,
        default=None,
        help='Wait until finding the specified number of matching subscriptions. Defaults to 1 '
        'when using "-1"/"--once"/"--times", otherwise defaults to 0.',
    )
    v.add_argument(
        '--max-wait-time-secs',
        type=float,
        default=None,
        help='Maximum time in seconds to wait for matching subscriptions (default: forever)',
    )
    v.add_argument(
        '--keep-alive',
        metavar='N',
        type=float,
        default=0.1,
        help='Keep publishing node alive for N seconds after the last msg (default: 0.1)',
    )
    v.add_argument('-n', '--node-name', help='Name of the created publishing node')
    add_qos_arguments(v, 'default')
    add_common_arguments(v)
    v.set_defaults(func=cmd_pub)
