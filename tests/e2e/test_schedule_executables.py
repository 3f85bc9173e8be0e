"""The installed ``schedule``, ``schedule_eval`` and ``morphing`` executables (as ``ros2 run``)."""

from __future__ import annotations

import json
import os
import subprocess
from pathlib import Path

from support import resolve_executable, ros2_run


def _run(exe: str, *args: str) -> subprocess.CompletedProcess[str]:
    path = resolve_executable('flapwing_sim', exe)
    env = {**os.environ, 'MPLBACKEND': 'Agg'}
    return subprocess.run(
        [str(path), *args], capture_output=True, text=True, timeout=120, env=env, check=False
    )


def test_installed_schedule_then_schedule_eval(tmp_path: Path) -> None:
    out = tmp_path / 'sched'
    proc = _run('schedule', '--out', str(out), '--frequencies', '3,6', '--grid-points', '9',
                '--no-progress', '--json')  # fmt: skip
    assert proc.returncode == 0, proc.stderr
    result = json.loads(proc.stdout)
    gj = [row['torsional_stiffness'] for row in result['schedule']]
    assert 0.0 < gj[0] < gj[1]  # stiffer at the higher frequency
    assert (out / 'schedule.csv').read_text().splitlines()[0] == (
        'frequency_hz,torsional_stiffness,stiffness_parameter,reduced_frequency,'
        'objective_value,note'
    )
    proc = _run('schedule_eval', '--schedule', str(out / 'schedule.yaml'), '--out',
                str(tmp_path / 'eval'), '--frequencies', '3,6', '--grid-points', '7',
                '--no-progress')  # fmt: skip
    assert proc.returncode == 0, proc.stderr
    assert 'gain of the schedule' in proc.stdout
    assert (tmp_path / 'eval' / 'schedule_contours.png').stat().st_size > 10_000
    report = json.loads((tmp_path / 'eval' / 'report.json').read_text())
    assert isinstance(report['programme']['gain_percent'], float)


def test_installed_tools_reject_bad_input_with_exit_2(tmp_path: Path) -> None:
    proc = _run('schedule', '--out', str(tmp_path), '--max-rate', '0')
    assert proc.returncode == 2
    assert 'max_rate' in proc.stderr
    proc = _run('schedule_eval', '--schedule', str(tmp_path / 'missing.yaml'), '--out',
                str(tmp_path))  # fmt: skip
    assert proc.returncode == 2
    assert 'missing.yaml' in proc.stderr
    node = ros2_run('flapwing_sim', 'morphing', ros_args=['-p', 'max_rate:=0.01'])
    out, _ = node.communicate(timeout=60)
    assert node.returncode == 2, out
    assert 'schedule_file' in out
