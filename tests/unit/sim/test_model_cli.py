"""The ``model`` command line (flapwing_sim.tools.model_cli), called in-process."""

from __future__ import annotations

import csv
import json
import math
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from flapwing_sim.core import PARAM_SPECS, load_params, run
from flapwing_sim.core.solver import grid_for
from flapwing_sim.tools import model_cli

# A stiff, fast-settling case (the effective bench wing of docs/validation.md): ~8 cycles.
BENCH = ['--set', 'vehicle.torsional_stiffness=0.05', '--set', 'flight.forward_speed=2.75']

REQUIRED_FLOATS = (
    'mean_thrust',
    'mean_lift',
    'mean_power',
    'thrust_amplitude',
    'lift_amplitude',
    'tip_twist_max_deg',
    'tip_twist_min_deg',
    'mid_twist_max_deg',
    'twist_phase_deg',
)
GROUPS = ('propulsive_efficiency', 'thrust_coefficient', 'reduced_frequency',
          'stiffness_parameter')  # fmt: skip


def _no_constants(name: str) -> Any:
    msg = f'JSON contains {name}: not valid JSON'
    raise AssertionError(msg)


def _run_json(capsys: pytest.CaptureFixture[str], *argv: str) -> dict[str, Any]:
    rc = model_cli.main(['--json', *argv])
    out = capsys.readouterr().out
    assert rc == 0, out
    data: dict[str, Any] = json.loads(out, parse_constant=_no_constants)
    return data


def test_json_has_the_required_keys_and_types(capsys: pytest.CaptureFixture[str]) -> None:
    data = _run_json(capsys, *BENCH)
    for key in REQUIRED_FLOATS:
        assert isinstance(data[key], float), key
    for key in ('thrust_harmonics', 'lift_harmonics'):
        assert isinstance(data[key], list)
        assert len(data[key]) == 7  # harmonics 0..6 of f
        assert all(isinstance(v, float) and v >= 0.0 for v in data[key])
    for key in GROUPS:
        assert isinstance(data[key], float), key
    assert data['settled'] is True
    assert isinstance(data['cycles_run'], int)
    assert data['cycles_run'] >= 1
    assert data['units']['mean_thrust'] == 'N'
    assert data['units']['tip_twist_max_deg'] == 'deg'
    assert set(GROUPS) <= set(data['definitions'])
    assert data['parameters']['vehicle.torsional_stiffness'] == 0.05
    assert data['parameters']['flight.forward_speed'] == 2.75


def test_json_matches_the_core_run(capsys: pytest.CaptureFixture[str]) -> None:
    data = _run_json(capsys, *BENCH)
    result = run(load_params(None, [BENCH[1], BENCH[3]]))
    final = result.final
    # Same arithmetic on the same inputs: equal to rounding (JSON floats are repr-exact).
    np.testing.assert_allclose(data['mean_thrust'], final.mean_thrust, rtol=1e-12)
    np.testing.assert_allclose(data['mean_power'], final.mean_power, rtol=1e-12)
    np.testing.assert_allclose(data['tip_twist_max_deg'], math.degrees(final.tip_twist_max),
                               rtol=1e-12)  # fmt: skip
    np.testing.assert_allclose(data['thrust_harmonics'], final.thrust_harmonics, rtol=1e-12)
    assert data['cycles_run'] == result.cycles_run
    # Half-period symmetry of the symmetric stroke (model.md hard facts): the mean thrust is
    # harmonic 0, and lift has no mean. 1e-4 of the lift amplitude covers the settle
    # tolerance (1e-3 relative change per cycle) with margin.
    assert data['thrust_harmonics'][0] == pytest.approx(abs(data['mean_thrust']), rel=1e-12)
    assert abs(data['mean_lift']) < 1e-4 * data['lift_amplitude']


def test_cycles_runs_exactly_n(capsys: pytest.CaptureFixture[str]) -> None:
    data = _run_json(capsys, *BENCH, '--cycles', '3')
    assert data['cycles_run'] == 3
    assert data['cycle_index'] == 2


def test_hover_gives_null_groups(capsys: pytest.CaptureFixture[str]) -> None:
    # U = 0 with flapping is a legal, finite, settling case; groups using U_ref are undefined.
    data = _run_json(capsys, *BENCH, '--set', 'flight.forward_speed=0')
    assert data['settled'] is True
    for key in ('thrust_coefficient', 'propulsive_efficiency', 'reduced_frequency'):
        assert data[key] is None, key
        assert key in data['undefined_groups']
    assert isinstance(data['stiffness_parameter'], float)
    assert math.isfinite(data['mean_thrust'])
    assert math.isfinite(data['mean_power'])


def test_text_summary_says_undefined(capsys: pytest.CaptureFixture[str]) -> None:
    rc = model_cli.main([*BENCH, '--set', 'flight.forward_speed=0'])
    out = capsys.readouterr().out
    assert rc == 0
    assert 'mean thrust' in out
    assert 'settled' in out
    assert 'undefined' in out
    assert 'inf' not in out.lower().replace('info', '')
    assert 'nan' not in out.lower()


@pytest.mark.parametrize(
    ('override', 'named'),
    [
        ('kinematics.frequency=-1', 'kinematics.frequency'),
        ('vehicle.torsional_stiffness=0', 'vehicle.torsional_stiffness'),
        ('numerics.span_nodes=abc', 'numerics.span_nodes'),
        ('vehicle.planform=round', 'vehicle.planform'),
        ('vehicle.torsional_stiffnes=1', 'vehicle.torsional_stiffnes'),  # unknown key
        ('kinematics.frequency', 'kinematics.frequency'),  # no '='
    ],
)
def test_bad_set_exits_2_naming_the_key(
    capsys: pytest.CaptureFixture[str], override: str, named: str
) -> None:
    rc = model_cli.main(['--json', '--set', override])
    captured = capsys.readouterr()
    assert rc == 2
    assert named in captured.err
    assert captured.out == ''


def test_missing_params_file_exits_2(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    rc = model_cli.main(['--params', str(tmp_path / 'nope.yaml')])
    assert rc == 2
    assert 'nope.yaml' in capsys.readouterr().err


def test_bad_cycles_is_an_argument_error(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as exc:
        model_cli.main(['--cycles', '0'])
    assert exc.value.code == 2
    assert '--cycles' in capsys.readouterr().err


def test_help_lists_every_key_with_unit_and_range(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as exc:
        model_cli.main(['--help'])
    assert exc.value.code == 0
    text = capsys.readouterr().out
    for spec in PARAM_SPECS:
        assert spec.key in text
        assert spec.range_text() in text
    assert '[N m^2]' in text  # GJ unit
    assert 'k_W = GJ/(m f^2 S^1.5)' in text


def test_station_aoa_reproduces_the_solver_outputs() -> None:
    params = load_params(None, [BENCH[1], BENCH[3]])
    result = run(params, cycles=3)
    half = params.vehicle.half_span
    twist, aoa = model_cli.station_aoa(result, np.asarray([half / 2.0, half]))
    mid = result.twist @ grid_for(params).mid_row
    # Interpolation of the same nodal values / the same wind formula: rounding only.
    np.testing.assert_allclose(twist[:, 0], mid, rtol=0.0, atol=1e-12)
    np.testing.assert_allclose(twist[:, 1], result.twist[:, -1], rtol=0.0, atol=1e-12)
    np.testing.assert_allclose(aoa[:, 1], result.angle_of_attack[:, -1], rtol=0.0, atol=1e-12)


def test_out_writes_series_csv_figures_and_summary(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / 'run'
    data = _run_json(capsys, *BENCH, '--cycles', '4', '--out', str(out))
    with (out / 'series.csv').open(newline='', encoding='utf-8') as fh:
        rows = list(csv.reader(fh))
    assert rows[0] == list(model_cli.SERIES_COLUMNS)
    body = np.asarray(rows[1:], dtype=float)
    assert body.shape == (4 * data['steps_per_cycle'], len(model_cli.SERIES_COLUMNS))
    assert np.all(np.isfinite(body))
    col = {name: body[:, i] for i, name in enumerate(model_cli.SERIES_COLUMNS)}
    assert np.all(np.diff(col['t_s']) > 0.0)
    # The flap angle column is the +-30 deg harmonic stroke; 32 steps per cycle sample
    # theta = pi/2 exactly, so the peak is 30 deg to the CSV's 9 significant digits.
    np.testing.assert_allclose(np.max(np.abs(col['gamma_rad'])), math.radians(30.0), rtol=1e-8)
    # The last cycle's mean thrust in the CSV is the reported one (uniform samples).
    last = slice(-data['steps_per_cycle'], None)
    np.testing.assert_allclose(np.mean(col['thrust_N'][last]), data['mean_thrust'],
                               rtol=1e-6)  # fmt: skip  # %.9g in the CSV
    for name in model_cli.FIGURES:
        png = out / name
        assert png.read_bytes()[:8] == b'\x89PNG\r\n\x1a\n', name
        assert png.stat().st_size > 5_000, name  # a drawn figure, not an empty canvas
    written = json.loads((out / 'summary.json').read_text(encoding='utf-8'))
    assert written == data
