"""``ros2`` for the wheel-only install: the ros2cli commands bench engineers type, on rclpy.

ros2cli, rosbag2_py and launch are not on PyPI. ``scripts/env.sh`` makes the shell function
``ros2`` run this module **only where no ``ros2`` executable exists** (on a PC with ROS 2 from
apt the real ros2cli is used). The subset (``ros2 -h`` lists it): ``run``, ``pkg``, ``node``,
``topic``, ``param``, ``service``, ``lifecycle``, ``bag``, ``launch``, with ros2cli's (Jazzy)
argument names, defaults and output layout. Any other command or verb answers with the list of
what is available and exit status 2. A failing verb prints one line on stderr (with the closest
valid names where there are some) and exits 1, as ros2cli does for a verb's error message.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence

from .common import CliError, split_ros_args


def build_parser() -> argparse.ArgumentParser:
    """The ``ros2`` command parser with every implemented command and verb."""
    from . import bag, launch, node_pkg, param, service, topic

    parser = argparse.ArgumentParser(
        prog='ros2',
        description='ros2 is an extensible command-line tool for ROS 2. (flapwing: the '
        'subset implemented for the wheel-only install, see README "Working interactively")',
    )
    sub = parser.add_subparsers(
        dest='command', metavar='Call `ros2 <command> -h` for more detailed usage.'
    )
    sub.required = True
    for module in (bag, launch, service, node_pkg, param, topic):
        module.register(sub)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point: 0 on success, 1 when a verb fails, 2 on a usage error."""
    args_in = list(sys.argv[1:] if argv is None else argv)
    # `ros2 run` and `ros2 launch` pass everything after the executable/file through.
    first = next((a for a in args_in if not a.startswith('-')), None)
    if first in ('run', 'launch'):
        user, ros_args = args_in, list[str]()
    else:
        user, ros_args = split_ros_args(args_in)
    parser = build_parser()
    args = parser.parse_args(user)
    if getattr(args, 'spin_time', None) is not None:
        from . import common

        common.SPIN_TIME_S = args.spin_time
    if getattr(args, 'use_sim_time', False):
        ros_args = [*ros_args, '-p', 'use_sim_time:=true']
    try:
        return int(args.func(args, ros_args) or 0)
    except CliError as err:
        print(str(err), file=sys.stderr)
        return err.code
    except KeyboardInterrupt:
        return 0
    except Exception as err:
        # rclpy raises from a callback or a take when Ctrl-C shut the context down
        if type(err).__name__ in ('ExternalShutdownException', 'RCLError', 'InvalidHandle'):
            return 0
        raise
    except BrokenPipeError:
        return 0


if __name__ == '__main__':
    sys.exit(main())
