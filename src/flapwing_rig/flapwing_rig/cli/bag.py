"""``ros2 bag`` info, play and record on the project's bag tools (rosbag2 layout and flags).

``info`` prints rosbag2's layout from :func:`flapwing_rig.bags.info.summarize_bag`; ``play``
runs the ``player`` node and ``record`` the ``recorder`` node with the flags translated.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path
from typing import Any

from .common import CliError

_INDENT = ' ' * 19  # rosbag2: the longest label ("Topic information: ") plus one space


def file_size_text(n: int) -> str:
    """rosbag2's size format: B without decimals, then KiB/MiB/GiB/TiB with one."""
    size = float(n)
    units = ('B', 'KiB', 'MiB', 'GiB', 'TiB')
    i = 0
    while size >= 1024 and i < 4:
        size /= 1024
        i += 1
    return f'{size:.0f} {units[i]}' if i == 0 else f'{size:.1f} {units[i]}'


def time_point_text(ns: int) -> str:
    """``Dec 25 2026 09:00:00.123456789 (1766653200.123456789)`` in local time, as rosbag2."""
    sec, frac = divmod(ns, 1_000_000_000)
    local = time.localtime(sec)
    day = f'{local.tm_mday:>2d}'  # %e: space-padded day
    return (
        f'{time.strftime("%b", local)} {day} {local.tm_year} '
        f'{time.strftime("%H:%M:%S", local)}.{frac:09d} ({sec}.{frac:09d})'
    )


def format_info(summary: Any, distro: str = 'unknown') -> str:
    """The text of ``ros2 bag info`` (Jazzy) for a :class:`BagSummary`."""
    duration = summary.end_ns - summary.start_ns
    d_sec, d_frac = divmod(duration, 1_000_000_000)
    lines = ['']
    files = [name for name, _ in summary.files]
    lines.append('Files:             ' + (files[0] if files else ''))
    lines += [_INDENT + f for f in files[1:]]
    lines.append('Bag size:          ' + file_size_text(summary.size_bytes))
    lines.append('Storage id:        ' + summary.storage)
    lines.append('ROS Distro:        ' + distro)
    lines.append(f'Duration:          {d_sec}.{d_frac:09d}s')
    lines.append('Start:             ' + time_point_text(summary.start_ns))
    lines.append('End:               ' + time_point_text(summary.end_ns))
    lines.append(f'Messages:          {summary.message_count}')
    topics = [
        f'Topic: {t.name} | Type: {t.msgtype} | Count: {t.count} | Serialization Format: cdr'
        for t in summary.topics
    ]
    lines.append('Topic information: ' + (topics[0] if topics else ''))
    lines += [_INDENT + t for t in topics[1:]]
    lines.append('Service:           0')
    lines.append('Service information: ')
    return '\n'.join(lines)


def cmd_info(args: argparse.Namespace, ros_args: list[str]) -> int:
    """``ros2 bag info BAG``."""
    from flapwing_rig.bags.errors import BagError
    from flapwing_rig.bags.info import summarize_bag
    from flapwing_rig.bags.metadata import load_metadata
    from flapwing_sim.bagio import BagReadError

    bag = Path(args.bag_path)
    if not bag.exists():
        raise CliError(f'Could not read metadata for {bag}: no such bag directory or file')
    try:
        summary = summarize_bag(bag)
        meta = load_metadata(bag) if bag.is_dir() else None
    except (BagError, BagReadError, OSError) as err:
        raise CliError(f'Could not read bag {bag}: {err}') from None
    distro = str((meta or {}).get('ros_distro') or 'unknown')
    if args.topic_name:
        topics = [t for t in summary.topics if t.name == args.topic_name]
        for t in topics:
            print(f'Topic: {t.name} | Type: {t.msgtype} | Count: {t.count} | '
                  'Serialization Format: cdr')  # fmt: skip
        return 0
    print(format_info(summary, distro))
    return 0


def _exe(package: str, name: str) -> str:
    from flapwing_rig.graph import GraphError, resolve_executable

    try:
        return str(resolve_executable(package, name))
    except GraphError as err:
        raise CliError(str(err)) from None


def cmd_play(args: argparse.Namespace, ros_args: list[str]) -> int:
    """``ros2 bag play BAG``: the ``player`` node with the same flags."""
    if not Path(args.bag_path).exists():
        raise CliError(f'Could not read metadata for {args.bag_path}: no such bag')
    argv = [_exe('flapwing_rig', 'player'), args.bag_path, '--rate', str(args.rate)]
    if args.loop:
        argv.append('--loop')
    if args.topics:
        argv += ['--topics', *args.topics]
    if args.clock is not None:
        argv += ['--clock', str(args.clock)]
    if args.start_offset:
        argv += ['--start-offset', str(args.start_offset)]
    if args.delay:
        argv += ['--delay', str(args.delay)]
    remaps: list[str] = []
    for item in args.remap:
        # ROS remapping rules of the player node (its publishers carry the recorded names);
        # rcl takes bare OLD:=NEW tokens as its own arguments, so they go after --ros-args
        if ':=' not in item:
            raise CliError(f"remap '{item}' is not of the form old_topic:=new_topic")
        remaps += ['-r', item]
    if args.read_ahead_queue_size is not None:
        argv += ['--qos-depth', str(args.read_ahead_queue_size)]
    if args.wait_for_subscribers:
        argv += ['--wait-for-subscribers', '10']
    if ros_args or remaps:
        argv += ['--ros-args', *remaps, *ros_args]
    sys.stdout.flush()
    os.execv(argv[0], argv)
    return 0  # pragma: no cover


def cmd_record(args: argparse.Namespace, ros_args: list[str]) -> int:
    """``ros2 bag record``: the ``recorder`` node with the flags as parameters."""
    if not args.all and not args.topics and not args.regex:
        raise CliError('Invalid choice: Must specify topic(s), --all or --regex')
    if args.compression_mode not in ('none', 'file', 'message'):
        raise CliError(f"compression mode '{args.compression_mode}' is not none|file|message")
    if args.compression_mode != 'none' and args.compression_format not in ('zstd', ''):
        raise CliError(
            f"compression format '{args.compression_format}' is not supported (zstd only)"
        )
    if args.compression_mode == 'file':
        raise CliError(
            "--compression-mode file is not implemented by the project's recorder; use "
            'message (zstd-compressed MCAP chunks)'
        )
    params: list[str] = []

    def p(name: str, value: str) -> None:
        params.extend(['-p', f'{name}:={value}'])

    if args.topics:  # the recorder's default is none (then -a or --regex says what)
        p('topics', '[' + ','.join(args.topics) + ']')
    if args.all:
        p('regex', '.*')
    elif args.regex:
        p('regex', args.regex)
    if args.exclude:
        p('exclude_regex', args.exclude)
    if args.output:
        p('output', str(Path(args.output).resolve()))
    p('storage', args.storage)
    p('max_bag_size', str(args.max_bag_size))
    p('max_bag_duration_s', str(float(args.max_bag_duration)))
    p('compression', 'zstd' if args.compression_mode == 'message' else 'none')
    argv = [
        _exe('flapwing_rig', 'recorder'),
        '--ros-args',
        '-r',
        '__node:=rosbag2_recorder',
        *params,
        *ros_args,
    ]
    sys.stdout.flush()
    os.execv(argv[0], argv)
    return 0  # pragma: no cover


def register(sub: Any) -> None:
    """Add ``ros2 bag``."""
    p = sub.add_parser('bag', help='Various rosbag related sub-commands')
    verbs = p.add_subparsers(
        dest='verb', metavar='Call `ros2 bag <command> -h` for more detailed usage.'
    )
    verbs.required = True
    v = verbs.add_parser('info', help='Print information about a bag to the screen')
    v.add_argument('bag_path', help='Bag to open')
    v.add_argument('-s', '--storage', default='', help='storage identifier (detected)')
    v.add_argument(
        '-t', '--topic-name', help='Only display topic names (this implementation: that topic)'
    )
    v.set_defaults(func=cmd_info)

    v = verbs.add_parser('play', help='Play back ROS data from a bag')
    v.add_argument('bag_path', help='Bag to open')
    v.add_argument('-s', '--storage', default='', help='storage identifier (detected)')
    v.add_argument(
        '--read-ahead-queue-size',
        type=int,
        default=None,
        help='size of the message queue (publisher depth here)',
    )
    v.add_argument(
        '-r',
        '--rate',
        type=float,
        default=1.0,
        help='rate at which to play back messages. Valid range > 0.0.',
    )
    v.add_argument('--topics', nargs='+', default=[], help='topics to replay, separated by space')
    v.add_argument(
        '-l', '--loop', action='store_true', help='enables loop playback when playing a bagfile'
    )
    v.add_argument(
        '-m',
        '--remap',
        '--remappings',
        nargs='+',
        default=[],
        help='topics to be remapped, in the form "old_topic1:=new_topic1 old_topic2:=new_topic2"',
    )
    v.add_argument(
        '--clock',
        type=float,
        const=40.0,
        nargs='?',
        default=None,
        help='Publish to /clock at a specific frequency in Hz (default 40 if given without a '
        'value), to act as a ROS Time Source. Defaults to not publishing.',
    )
    v.add_argument(
        '-d',
        '--delay',
        type=float,
        default=0.0,
        help='Sleep duration before play (each loop), in seconds. Negative durations invalid.',
    )
    v.add_argument(
        '--start-offset',
        type=float,
        default=0.0,
        help='Start the playback player this many seconds into the bag file.',
    )
    v.add_argument(
        '--wait-for-all-acked',
        type=int,
        default=-1,
        help='accepted; the player publishes reliably with KEEP_LAST',
    )
    v.add_argument(
        '--wait-for-subscribers',
        action='store_true',
        help='(this implementation) wait up to 10 s until every topic has a subscriber',
    )
    v.set_defaults(func=cmd_play, keep_ros_args=True)

    v = verbs.add_parser('record', help='Record ROS data to a bag')
    v.add_argument('topics', nargs='*', default=[], help='List of topics to record.')
    v.add_argument(
        '-a',
        '--all',
        action='store_true',
        help='Record all topics and services (Exclude hidden topic).',
    )
    v.add_argument(
        '-e',
        '--regex',
        default='',
        help='Record only topics and services containing provided regular expression.',
    )
    v.add_argument(
        '-x',
        '--exclude',
        '--exclude-regex',
        default='',
        help='Exclude topics and services containing provided regular expression.',
    )
    v.add_argument(
        '-o',
        '--output',
        help='Destination of the bagfile to create, defaults to a timestamped folder in the '
        'current directory.',
    )
    v.add_argument(
        '-s',
        '--storage',
        default='mcap',
        choices=['mcap', 'sqlite3'],
        help="Storage identifier to be used, defaults to 'mcap'.",
    )
    v.add_argument(
        '-d',
        '--max-bag-duration',
        type=int,
        default=0,
        help='Maximum duration in seconds before the bagfile will be split. Default: '
        '%(default)d, recording written in single bagfile.',
    )
    v.add_argument(
        '-b',
        '--max-bag-size',
        type=int,
        default=0,
        help='Maximum size in bytes before the bagfile will be split. Default: %(default)d, '
        'recording written in single bagfile.',
    )
    v.add_argument(
        '--compression-mode',
        type=str,
        default='none',
        choices=['none', 'file', 'message'],
        help='Choose mode of compression for the storage. Default: %(default)s.',
    )
    v.add_argument(
        '--compression-format',
        type=str,
        default='',
        choices=['', 'zstd'],
        help='Choose the compression format/algorithm. Has no effect if no compression mode '
        'is chosen. Default: %(default)s.',
    )
    v.set_defaults(func=cmd_record, keep_ros_args=True)
