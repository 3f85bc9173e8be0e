"""``bag_info``: summarise a rosbag2 bag (topics, types, counts, rates, gaps), no ROS needed.

Examples::

    bag_info bags/steady_5hz
    bag_info bags/steady_5hz --json --gap-factor 2.5
"""

from __future__ import annotations

import argparse
import sys
from typing import TYPE_CHECKING

from flapwing_rig.bags.errors import BagConfigError, BagError
from flapwing_rig.bags.info import DEFAULT_GAP_FACTOR, summarize_bag
from flapwing_sim.bagio import BagReadError

if TYPE_CHECKING:
    from collections.abc import Sequence


def build_parser() -> argparse.ArgumentParser:
    """Command-line interface of ``bag_info``."""
    parser = argparse.ArgumentParser(
        prog='bag_info',
        description=(
            'Summarise a rosbag2 bag (MCAP or sqlite3) with rosbags only: per topic the type, '
            'message count, mean rate, largest inter-message gap and the number of gaps longer '
            'than K median periods (log/receive times).'
        ),
    )
    parser.add_argument('bag', help='bag directory (or a single .mcap/.db3 file)')
    parser.add_argument('--json', action='store_true', help='print JSON instead of a table')
    parser.add_argument(
        '--gap-factor',
        type=float,
        default=DEFAULT_GAP_FACTOR,
        metavar='K',
        help=f'count intervals > K x median period as gaps (default {DEFAULT_GAP_FACTOR})',
    )
    parser.add_argument(
        '--topic', action='append', dest='topics', metavar='NAME', help='only this topic (repeat)'
    )
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point; returns 0 on success, 1 if the bag cannot be read, 2 on bad arguments."""
    args = build_parser().parse_args(argv)
    try:
        summary = summarize_bag(args.bag, gap_factor=args.gap_factor, topics=args.topics)
    except BagConfigError as err:
        print(f'bag_info: {err}', file=sys.stderr)
        return 2
    except (BagError, BagReadError) as err:
        print(f'bag_info: {err}', file=sys.stderr)
        return 1
    print(summary.to_json() if args.json else summary.format())
    return 0


if __name__ == '__main__':
    sys.exit(main())
