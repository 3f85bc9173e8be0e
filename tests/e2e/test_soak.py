"""The soak benchmark's 2-minute smoke (CI): the table and the files are produced, nothing lost.

Nothing about timing is asserted (benchmarks/soak.py measures; a loaded CI machine only makes
its figures pessimistic). The run is ``benchmarks/soak.py --minutes 2 --interval 20``.
"""

from __future__ import annotations

import csv
import os
import re
import subprocess
import sys
from pathlib import Path

from support import REPO

LAST_LINE = re.compile(
    r'^soak: 2 min, lost (\d+) of (\d+) samples, device losses (\S+), '
    r'max RSS slope (-?[\d.]+|nan) MB/h \((\S+)\), CPU drift (-?[\d.]+|nan) %$'
)


def test_soak_smoke_produces_the_table_and_files_and_loses_nothing(tmp_path: Path) -> None:
    out = tmp_path / 'soak'
    env = {**os.environ, 'ROS_AUTOMATIC_DISCOVERY_RANGE': 'LOCALHOST'}
    proc = subprocess.run(
        [
            sys.executable,
            str(REPO / 'benchmarks' / 'soak.py'),
            '--minutes',
            '2',
            '--interval',
            '20',
            '--out',
            str(out),
        ],
        env=env,
        capture_output=True,
        text=True,
        timeout=600,
        check=False,
    )
    text = proc.stdout
    assert proc.returncode == 0, (text[-3000:], proc.stderr[-3000:])
    lines = text.strip().splitlines()
    m = LAST_LINE.match(lines[-1])
    assert m, lines[-5:]
    lost, published, losses = int(m[1]), int(m[2]), m[3]
    assert published > 10_000, lines[-1]
    assert lost == 0, text[-3000:]
    assert losses == '0', text[-3000:]
    # the per-sample table: every graph process, at every sample
    for name in ('live', 'virtual_rig', 'rig', 'simulator', 'estimator', 'recorder'):
        assert re.search(rf'^\s+[\d.]+ {name}\s+[\d.]+\s+[\d.]+\s+\d+\s+\d+$', text, re.M), name
    assert 'slopes after' in text
    for f in ('soak_processes.csv', 'soak_graph.csv', 'soak_topics.csv', 'soak.png'):
        assert (out / f).stat().st_size > 0, f
    with (out / 'soak_processes.csv').open() as fh:
        rows = list(csv.DictReader(fh))
    assert {r['name'] for r in rows} >= {'rig', 'simulator', 'recorder', 'live', 'estimator'}
    assert len({r['t_min'] for r in rows}) >= 5  # 2 min at a sample every 20 s
    # the recorder split its files (every 60 s of log time) with zstd
    assert len(list((out / 'bag').glob('bag_*.mcap'))) >= 2
    assert (out / 'bag' / 'metadata.yaml').is_file()
