"""The installed ``model`` executable, started the way ``ros2 run flapwing_sim model`` does."""

from __future__ import annotations

import json
import os
import subprocess

from support import resolve_executable


def _model(*args: str) -> subprocess.CompletedProcess[str]:
    exe = resolve_executable('flapwing_sim', 'model')
    env = {**os.environ, 'MPLBACKEND': 'Agg'}
    return subprocess.run(
        [str(exe), *args], capture_output=True, text=True, timeout=60, env=env, check=False
    )


def test_installed_model_prints_one_json_object() -> None:
    proc = _model(
        '--json',
        '--set',
        'vehicle.torsional_stiffness=0.05',
        '--set',
        'flight.forward_speed=2.75',
        '--set',
        'kinematics.frequency=6',
    )
    assert proc.returncode == 0, proc.stderr
    data = json.loads(proc.stdout)  # exactly one object: json.loads rejects trailing text
    assert data['settled'] is True
    assert data['frequency'] == 6.0
    assert data['mean_thrust'] > 0.0  # the bench wing makes thrust at 6 Hz (validation.md)
    assert len(data['thrust_harmonics']) == 7
    assert data['parameters']['flight.forward_speed'] == 2.75


def test_installed_model_rejects_a_bad_value_with_exit_2() -> None:
    proc = _model('--json', '--set', 'aero.cl_max=-2')
    assert proc.returncode == 2
    assert 'aero.cl_max' in proc.stderr
    assert proc.stdout == ''
