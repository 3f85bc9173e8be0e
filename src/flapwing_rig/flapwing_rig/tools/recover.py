"""``recover``: rebuild a readable bag from what a killed recorder left on disk.

Keeps intact files, salvages the complete records of a truncated MCAP file into a valid file
(the original is kept as ``<file>.truncated`` unless ``--delete-originals``), rolls back an
unfinished sqlite3 transaction, writes metadata.yaml, and reports counts per topic::

    recover bags/rosbag2_2025_01_31-14_05_09
    recover BAG --json
"""

from __future__ import annotations

import argparse
import json
import sys
from typing import TYPE_CHECKING

from flapwing_rig.bags.errors import BagError
from flapwing_rig.bags.recover import recover_bag
from flapwing_sim.bagio import BagReadError

if TYPE_CHECKING:
    from collections.abc import Sequence


def build_parser() -> argparse.ArgumentParser:
    """Command-line interface of ``recover``."""
    parser = argparse.ArgumentParser(
        prog='recover',
        description=(
            'Rebuild a rosbag2 bag left by a killed recorder (no metadata.yaml, last MCAP '
            'file without footer): salvage every complete record, rewrite valid files, write '
            'metadata.yaml, and report messages per topic. A complete bag is left unchanged.'
        ),
    )
    parser.add_argument('bag', help='bag directory')
    parser.add_argument(
        '--force', action='store_true', help='rebuild metadata.yaml even if the bag is complete'
    )
    parser.add_argument(
        '--delete-originals',
        action='store_true',
        help='delete truncated originals after rewriting them (default: keep *.truncated)',
    )
    parser.add_argument(
        '--no-fsync', action='store_true', help='do not force the rewritten files to disk'
    )
    parser.add_argument('--json', action='store_true', help='print the report as JSON')
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point; returns 0 on success, 1 if nothing could be recovered."""
    args = build_parser().parse_args(argv)
    try:
        report = recover_bag(
            args.bag,
            force=args.force,
            keep_originals=not args.delete_originals,
            fsync=not args.no_fsync,
        )
    except (BagError, BagReadError) as err:
        print(f'recover: {err}', file=sys.stderr)
        return 1
    print(json.dumps(report.to_dict(), indent=2) if args.json else report.format())
    if report.message_count == 0 and not report.was_complete:
        print('recover: no complete message could be salvaged', file=sys.stderr)
        return 1
    return 0


if __name__ == '__main__':
    sys.exit(main())
