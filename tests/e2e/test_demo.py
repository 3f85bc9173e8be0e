"""`make demo` in its short mode: the whole graph against the virtual rig, a bag and a report.

Checks the content of what the demo produced, not just its exit status: the bag holds the rig,
simulator and estimator topics; the report has one step per programmed frequency with measured
and simulated thrust; the printed summary names the report, figures and bag.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

from flapwing_rig.bags import summarize_bag
from support import REPO


def test_demo_short_mode_end_to_end(tmp_path: Path) -> None:
    out = tmp_path / 'demo'
    proc = subprocess.run(
        [sys.executable, str(REPO / 'scripts' / 'demo.py'), '--short', '--out', str(out)],
        capture_output=True,
        text=True,
        timeout=400,
        env={**os.environ, 'MPLBACKEND': 'Agg'},
        check=False,
    )
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    # The summary table and the paths are printed.
    assert 'thrust meas [N]' in proc.stdout
    assert str(out / 'report' / 'report.md') in proc.stdout
    # The live node ran beside the graph, its addresses printed at the start.
    head = proc.stdout.splitlines()[:3]
    assert any(
        'live view: bench page http://127.0.0.1:' in ln and 'ws://127.0.0.1:' in ln for ln in head
    )
    # The summary ends with the identified forward speed beside the virtual bench's truth.
    last = proc.stdout.strip().splitlines()[-1]
    assert 'forward speed' in last, last
    assert 'virtual bench truth: 2.750 m/s' in last, last
    # ... with its 95 % interval, and the summary says whether the truth lies in it (issue 27:
    # the ± is a claim; on the default bench the truth must be inside).
    assert '95 % interval [' in last, last
    assert 'inside the 95 % interval' in last, last
    assert 'truth inside the 95 % interval for' in proc.stdout
    assert '± 0.000 ' not in proc.stdout  # numbers carry the digits their error supports

    report = json.loads((out / 'report' / 'report.json').read_text())
    steps = report['steps']
    # --short programmes 3 Hz and 5 Hz: one steady step each, within the 3 % settling band
    # that freq_sweep uses.
    freqs = sorted(round(s['frequency']) for s in steps)
    assert freqs == [3, 5]
    for s in steps:
        assert s['cycles'] >= 5
        # The bench vehicle makes net thrust at both frequencies (docs/validation.md); the
        # simulation runs and its thrust correlates with the bench's.
        assert s['simulated_mean_thrust'] > 0
        assert s['thrust_correlation'] > 0.5
        assert s['lift_correlation'] > 0.8
    # Measured thrust rises with frequency (Fig. 8 shape).
    by_f = {round(s['frequency']): s['measured_mean_thrust'] for s in steps}
    assert by_f[5] > by_f[3] > 0
    assert (out / 'report' / 'report.md').stat().st_size > 0
    assert any(p.suffix == '.png' for p in (out / 'report').iterdir())

    summary = summarize_bag(out / 'bag').to_dict()
    counts = {t['name']: t['count'] for t in summary['topics']}
    for name in ('rig/wrench', 'rig/flap_state', 'sim/wrench', 'sim/twist', 'estimator/report'):
        assert counts.get(f'/flapwing/{name}', 0) > 0, (name, counts)
    # The recorder finalised the bag (metadata.yaml is written only on a clean close).
    assert (out / 'bag' / 'metadata.yaml').is_file()
