"""The identification coverage benchmark's 2-bench smoke (CI): it runs and prints its table.

Nothing about the coverage is asserted (two benches say nothing about a 95 % rate; the full
run, ``benchmarks/identify_coverage.py`` with its default 20 benches, measures it and its table
is in docs/validation.md). The run is ``--benches 2 --workers 1 --step-s 1.5``.
"""

from __future__ import annotations

import os
import re
import subprocess
import sys

from support import REPO


def test_identify_coverage_smoke_prints_the_table() -> None:
    proc = subprocess.run(
        [
            sys.executable, str(REPO / 'benchmarks' / 'identify_coverage.py'),
            '--benches', '2', '--workers', '1', '--step-s', '1.5', '--seed', '3',
        ],
        env={**os.environ, 'ROS_AUTOMATIC_DISCOVERY_RANGE': 'LOCALHOST'},
        capture_output=True,
        text=True,
        timeout=900,
        check=False,
    )  # fmt: skip
    text = proc.stdout
    assert proc.returncode == 0, (text[-3000:], proc.stderr[-3000:])
    assert re.search(r'^parameter\s+identified\s+<1 SE\s+<2 SE\s+<3 SE\s+median\|z\|$', text, re.M)
    # One row per parameter with a truth, the wing's two included, and the total.
    for key in ('flight.forward_speed', 'vehicle.torsional_stiffness', 'bench.gain_x', 'total'):
        assert re.search(rf'^{re.escape(key)}\s+\d+/\d+', text, re.M), key
    assert re.search(r'^\[2/2\] bench \d: [\d.]+ s wall', text, re.M)  # per-bench time
    assert re.search(r'^time: \d+ s total, per bench', text, re.M)
    assert '2 benches; identification failed on' in text
