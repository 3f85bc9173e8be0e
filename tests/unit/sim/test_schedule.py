"""Stiffness schedule (core.schedule) against independent model runs; evaluation; tools."""

from __future__ import annotations

import csv
import json
import math
from pathlib import Path

import numpy as np
import pytest

from flapwing_sim.core import find_config, load_params, run, run_batch
from flapwing_sim.core.schedule import (
    SCHEDULE_COLUMNS,
    DeviceLimits,
    Schedule,
    compute_schedule,
    design_space,
    gj_from_kw,
    parse_frequencies,
    rate_limited_step,
)
from flapwing_sim.core.schedule_eval import evaluate_programme
from flapwing_sim.core.sweep import stiffness_parameter
from flapwing_sim.errors import ParameterError

FREQUENCIES = (3.0, 5.0, 7.0)
REFINE = 0.02


@pytest.fixture(scope='module')
def bench():
    """The bench set with the tools' cycle cap (schedule_report.DEFAULT_MAX_CYCLES)."""
    p = load_params(find_config('bench_vehicle.yaml'))
    return p.with_values({'numerics.max_cycles': 60})


@pytest.fixture(scope='module')
def schedule(bench) -> Schedule:
    return compute_schedule(bench, FREQUENCIES, refine_tolerance=REFINE, coarse_points=21)


def fine_argmax(base, f: float) -> float:
    """Argmax of eta_P over a fine GJ grid fixed in advance (1 % steps, 0.005..0.2 N m^2)."""
    g = np.geomspace(0.005, 0.2, 372)
    cases = [base.with_values({'kinematics.frequency': f, 'vehicle.torsional_stiffness': x})
             for x in g]  # fmt: skip
    res = run_batch(cases)
    eta = np.asarray([r.metrics.propulsive_efficiency if r.settled else -np.inf for r in res])
    j = int(np.argmax(eta))
    assert 0 < j < g.size - 1, 'the fine grid must bracket the maximum'
    return float(g[j])


def test_schedule_equals_the_argmax_of_independent_fine_grid_runs(bench, schedule) -> None:
    for i, f in enumerate(FREQUENCIES):
        best = fine_argmax(bench, f)
        # refinement tolerance + half a fine-grid step
        assert schedule.torsional_stiffness[i] == pytest.approx(best, rel=REFINE + 0.006), f
        assert schedule.note[i] == ''
    # The schedule's stiffness rises with frequency (paper: stiffer at higher frequency).
    assert np.all(np.diff(schedule.torsional_stiffness) > 0.0)


def test_schedule_columns_use_the_project_definitions(bench, schedule) -> None:
    for i, f in enumerate(FREQUENCIES):
        p = bench.with_values(
            {
                'kinematics.frequency': f,
                'vehicle.torsional_stiffness': schedule.torsional_stiffness[i],
            }
        )
        assert schedule.stiffness_parameter[i] == pytest.approx(stiffness_parameter(p), rel=1e-12)
        assert gj_from_kw(bench, f, schedule.stiffness_parameter[i]) == pytest.approx(
            schedule.torsional_stiffness[i], rel=1e-12
        )
        direct = run(p, with_aoa=False)
        assert schedule.objective_value[i] == pytest.approx(
            direct.final.propulsive_efficiency, rel=1e-6
        )


def test_device_limits_clip_the_schedule_and_say_so(bench, schedule) -> None:
    cap = 0.8 * float(schedule.torsional_stiffness[-1])
    limited = compute_schedule(
        bench, FREQUENCIES, limits=DeviceLimits(gj_min=0.01, gj_max=cap), coarse_points=11
    )
    assert limited.torsional_stiffness[-1] == pytest.approx(cap)
    assert 'at gj_max' in limited.note[-1]
    assert limited.note[0] == ''
    # Rate limit: at 1 Hz/s and 0.004 N m^2/s the slope is at most 0.004 N m^2 per Hz.
    slow = compute_schedule(
        bench,
        FREQUENCIES,
        limits=DeviceLimits(max_rate=0.004, frequency_rate=1.0),
        coarse_points=11,
    )
    slope = np.diff(slow.torsional_stiffness) / np.diff(slow.frequency)
    assert np.abs(slope).max() <= 0.004 * (1 + 1e-9)
    assert any('rate-limited' in n for n in slow.note)


def test_flat_objective_is_noted(bench) -> None:
    # A very loose resolution (huge settle tolerance) makes every optimum "flat".
    loose = bench.with_values({'numerics.settle_tolerance': 0.2})
    s = compute_schedule(loose, (4.0,), coarse_points=11)
    assert 'flat within resolution' in s.note[0]


def test_evaluation_numbers_equal_direct_model_runs(bench, schedule) -> None:
    f = np.asarray([5.0])  # a frequency of the schedule: GJ* there is the refined optimum
    grid = np.asarray([0.01, 0.03, 0.06])
    ev = evaluate_programme(bench, schedule, f, grid)
    summary = ev.summary()
    row = summary['per_frequency'][0]
    g_sched = float(schedule.lookup(5.0))
    best_gj = summary['best_fixed_stiffness']
    for gj, got in ((g_sched, row['schedule']), (best_gj, row['best_fixed'])):
        direct = run(
            bench.with_values({'kinematics.frequency': 5.0, 'vehicle.torsional_stiffness': gj}),
            with_aoa=False,
        ).final
        assert got['torsional_stiffness'] == pytest.approx(gj)
        assert got['mean_thrust'] == pytest.approx(direct.mean_thrust, rel=1e-6)
        assert got['mean_power'] == pytest.approx(direct.mean_power, rel=1e-6)
        assert got['propulsive_efficiency'] == pytest.approx(
            direct.propulsive_efficiency, rel=1e-6
        )
    # The best fixed GJ is the grid value with the highest efficiency (one frequency).
    etas = [ev.design.column(j).propulsive_efficiency[0] for j in range(grid.size)]
    assert best_gj == grid[int(np.argmax(etas))]
    gain = summary['programme']['gain_percent']
    eta_s, eta_b = (
        row['schedule']['propulsive_efficiency'],
        row['best_fixed']['propulsive_efficiency'],
    )
    assert gain == pytest.approx(100.0 * (eta_s - eta_b) / eta_b)
    assert gain >= -1e-6  # the schedule's optimum is at least as good as any grid value


def test_evaluation_shares_a_design_space(bench, schedule) -> None:
    f = np.asarray(FREQUENCIES)
    design = design_space(bench, f, [0.02, 0.04])
    a = evaluate_programme(bench, schedule, f, design=design).summary()
    b = evaluate_programme(bench, schedule, f, [0.02, 0.04]).summary()
    assert a['programme'] == b['programme']
    with pytest.raises(ParameterError, match='frequencies'):
        evaluate_programme(bench, schedule, f[:2], design=design)


def test_schedule_round_trip_and_lookup(tmp_path: Path, schedule) -> None:
    y, c = schedule.write(tmp_path)
    back = Schedule.load(y)
    np.testing.assert_allclose(back.torsional_stiffness, schedule.torsional_stiffness)
    assert back.note == schedule.note
    with c.open() as fh:
        rows = list(csv.DictReader(fh))
    assert tuple(rows[0]) == SCHEDULE_COLUMNS
    from_csv = Schedule.load(c)
    np.testing.assert_allclose(from_csv.torsional_stiffness, schedule.torsional_stiffness)
    # Lookup: exact at the nodes, log-linear between, held at the ends.
    g = schedule.torsional_stiffness
    assert schedule.lookup(4.0) == pytest.approx(math.sqrt(g[0] * g[1]))
    assert schedule.lookup(1.0) == pytest.approx(g[0])
    assert schedule.lookup(9.0) == pytest.approx(g[-1])


def test_bad_input_names_the_parameter(bench) -> None:
    with pytest.raises(ParameterError, match='frequencies'):
        parse_frequencies('2:8')
    with pytest.raises(ParameterError, match='frequencies'):
        parse_frequencies('8:2:0.5')
    with pytest.raises(ParameterError, match='gj_min'):
        DeviceLimits(gj_min=0.1, gj_max=0.05)
    with pytest.raises(ParameterError, match='max_rate'):
        DeviceLimits(max_rate=0.0)
    with pytest.raises(ParameterError, match='objective'):
        compute_schedule(bench, (3.0,), objective='lift')
    with pytest.raises(ParameterError, match='refine_tolerance'):
        compute_schedule(bench, (3.0,), refine_tolerance=0.0)
    np.testing.assert_allclose(parse_frequencies('2:8:0.5'), np.arange(2.0, 8.01, 0.5))
    np.testing.assert_allclose(parse_frequencies('5,3'), [3.0, 5.0])


def test_rate_limited_step() -> None:
    assert rate_limited_step(0.02, 0.05, 0.01, 1.0) == pytest.approx(0.03)
    assert rate_limited_step(0.05, 0.02, 0.01, 1.0) == pytest.approx(0.04)
    assert rate_limited_step(0.02, 0.025, 0.01, 1.0) == pytest.approx(0.025)
    assert rate_limited_step(0.02, 0.05, 0.01, -1.0) == pytest.approx(0.02)


def test_schedule_tool_writes_schedule_and_report(tmp_path: Path, capsys) -> None:
    from flapwing_sim.tools import schedule as tool
    from flapwing_sim.tools import schedule_eval

    out = tmp_path / 's'
    code = tool.main(['--out', str(out), '--frequencies', '3,5', '--grid-points', '9',
                      '--evaluate', '--no-progress', '--no-plots', '--json'])  # fmt: skip
    assert code == 0
    result = json.loads(capsys.readouterr().out)
    assert [r['frequency_hz'] for r in result['schedule']] == [3.0, 5.0]
    assert (out / 'schedule.yaml').is_file()
    assert (out / 'report.md').read_text().count('Gain of the schedule') == 1
    report = json.loads((out / 'report.json').read_text())
    assert report['programme']['gain_percent'] is not None
    args = ['--schedule', str(out / 'schedule.yaml'), '--out', str(tmp_path / 'e'),
            '--frequencies', '4', '--grid-points', '5', '--no-progress']  # fmt: skip
    code = schedule_eval.main(args)
    assert code == 0
    assert 'gain of the schedule' in capsys.readouterr().out
    assert tool.main(['--out', str(out), '--frequencies', '3:2:1']) == 2
    assert 'frequencies' in capsys.readouterr().err
    assert tool.main(['--out', str(out), '--gj-min', '-1']) == 2
    assert 'gj_min' in capsys.readouterr().err
