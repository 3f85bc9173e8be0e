"""Sweeps (issue 8): batched = single-case, dimensional collapse, trends, resume, Dask.

What the model does on the printed reference vehicle (measured with this code; see also the
sweep summary): over f_R = 0.5..3 and k_W = 0.1..30

* every f_R row has an interior C_F maximum over k_W (neither soft nor rigid wings are best);
* the optimal k_W* *falls* with f_R (4.4 -> 0.97), while the physical optimum
  GJ* = k_W* m f^2 S^1.5 *rises* with frequency (0.023 -> 0.18 N m^2), and for a given wing
  (fixed GJ) the thrust-optimal frequency rises with GJ -- the paper's "optimum shifts upward"
  holds for the physical stiffness, not for k_W;
* the peak efficiency over k_W falls with f_R (0.36 -> 0.11), as the paper reports.

The tests assert exactly these directions.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from flapwing_sim.core import ModelParams, run
from flapwing_sim.core import cases as cases_mod
from flapwing_sim.core.groups import GroupConstants, dimensionless_groups
from flapwing_sim.core.sweep import (
    METRIC_COLUMNS,
    Axis,
    SweepGrid,
    SweepResult,
    load_table_npz,
    optimum_curve,
    plan_chunks,
    plan_sweep,
    run_sweep,
    save_table_npz,
    trend_checks,
)
from flapwing_sim.core.sweep import runner as sweep_runner
from flapwing_sim.errors import ParameterError
from flapwing_sim.tools import sweep as sweep_tool

REF = ModelParams()


def ax(key: str, values, log: bool = False) -> Axis:
    return Axis(key, np.asarray(values, dtype=float), log)


def _scaled(scale: float, density_scale: float) -> ModelParams:
    """The reference vehicle with span and chords times ``scale``, areal density times ..."""
    v = REF.vehicle
    return REF.with_values({
        'vehicle.half_span': v.half_span * scale,
        'vehicle.root_chord': v.root_chord * scale,
        'vehicle.tip_chord': v.tip_chord * scale,
        'vehicle.areal_density': v.areal_density * density_scale,
    })  # fmt: skip


# ------------------------------------------------------------------------------- grid/axes
@pytest.mark.parametrize(
    ('text', 'key', 'values', 'log'),
    [
        ('f_R:0.5:3:6', 'f_R', [0.5, 1.0, 1.5, 2.0, 2.5, 3.0], False),
        ('k_W:0.01:100:5:log', 'k_W', [0.01, 0.1, 1.0, 10.0, 100.0], True),
        ('flight.forward_speed:2:8:4', 'flight.forward_speed', [2.0, 4.0, 6.0, 8.0], False),
        ('kinematics.frequency:5:5:1', 'kinematics.frequency', [5.0], False),
    ],
)
def test_axis_parse(text, key, values, log):
    axis = Axis.parse(text)
    assert axis.key == key
    assert axis.log is log
    np.testing.assert_allclose(axis.values, values, rtol=1e-12)  # logspace rounding only


@pytest.mark.parametrize(
    'text',
    [
        'f_R:0.5:3',  # no count
        'f_R:a:3:4',  # not a number
        'f_R:0:3:4',  # f_R must be > 0
        'k_W:-1:3:4:log',  # log axis needs > 0
        'vehicle.planform:0:1:2',  # string parameter
        'vehicle.nope:0:1:2',  # unknown key
        'kinematics.frequency:1:500:3',  # outside [0, 200] Hz
        'f_R:1:2:0',  # no points
        'numerics.span_nodes:5:10:3',  # 7.5 nodes
    ],
)
def test_axis_parse_rejects(text):
    with pytest.raises(ParameterError):
        Axis.parse(text)


@pytest.mark.parametrize(
    ('x', 'y'),
    [('f_R', 'kinematics.frequency'), ('k_W', 'vehicle.torsional_stiffness'), ('f_R', 'f_R')],
)
def test_grid_rejects_conflicting_axes(x, y):
    with pytest.raises(ParameterError):
        SweepGrid(ax(x, [1.0]), ax(y, [2.0]))


def test_f_r_undefined_without_forward_speed():
    grid = SweepGrid(
        ax('f_R', [1.0]), ax('k_W', [1.0]), REF.with_values({'flight.forward_speed': 0})
    )
    with pytest.raises(ParameterError, match='forward_speed'):
        grid.cases()


def test_dimensionless_axes_map_to_physical_inputs():
    base = _scaled(1.3, 0.7).with_values(
        {'flight.forward_speed': 5.0, 'kinematics.stroke_up_deg': 40}
    )
    grid = SweepGrid(ax('f_R', [0.8, 2.1]), ax('k_W', [0.05, 3.0], log=True), base)
    v, k = base.vehicle, base.kinematics
    for i, p in enumerate(grid.cases()):
        f_r, k_w = grid.requested()['f_R'][i], grid.requested()['k_W'][i]
        f = f_r * 5.0 / (2 * v.half_span * math.radians(70.0))  # Gamma = 40 - (-30) deg
        gj = k_w * v.areal_density * v.wing_area * f**2 * v.wing_area**1.5
        assert p.kinematics.frequency == pytest.approx(f, rel=1e-14)
        assert p.vehicle.torsional_stiffness == pytest.approx(gj, rel=1e-14)
        assert k.course == pytest.approx(math.radians(70.0))
        # The core's own Table 3 groups (groups.py) give the requested values back.
        g = dimensionless_groups(1.0, 1.0, p.kinematics.frequency, GroupConstants.from_params(p))
        assert float(g.reduced_frequency) == pytest.approx(f_r, rel=1e-13)
        assert float(g.stiffness_parameter) == pytest.approx(k_w, rel=1e-13)


def test_plan_chunks_keeps_solver_batches_together():
    grid = SweepGrid(ax('f_R', [0.3, 1.0, 2.0]), ax('k_W', np.geomspace(0.1, 10, 7), log=True))
    cases = grid.cases()
    chunks = plan_chunks(cases, 4)
    assert sorted(i for c in chunks for i in c) == list(range(grid.size))
    for c in chunks:
        assert len(c) <= 4
        assert len({cases_mod.batch_key(cases[i]) for i in c}) == 1
    # A preferred order is kept inside each batch group.
    backwards = plan_chunks(cases, 100, reversed(range(grid.size)))
    assert all(c == sorted(c, reverse=True) for c in backwards)


# ---------------------------------------------------------------------- batched == single
# Regular (periodic) region: f_R 1-2, k_W 0.5-20. The batched solver differs from the single
# case only through BLAS rounding of the batched matrix products (measured: <= 1.3e-14
# relative after 3 cycles, ~1e-13 after settling), so 1e-9 is roundoff with a wide margin
# while any physics difference (>= 1e-4 between resolutions) fails it.
BATCH_RTOL = 1e-9


def test_batched_sweep_equals_single_case_runs():
    grid = SweepGrid(ax('f_R', [1.0, 2.0]), ax('k_W', [0.5, 2.0, 20.0], log=True))
    result = run_sweep(grid, workers=1)
    for i, p in enumerate(grid.cases()):
        single = run(p, with_aoa=False)
        m = single.final
        assert single.settled
        assert bool(result.table['settled'][i])
        assert single.cycles_run == result.table['cycles_run'][i]
        for name in ('mean_thrust', 'mean_power', 'thrust_coefficient', 'propulsive_efficiency',
                     'tip_twist_amplitude', 'lift_amplitude', 'thrust_harmonics'):  # fmt: skip
            got = result.table[f'{name}_2' if name.endswith('_harmonics') else name][i]
            want = getattr(m, name)
            want = want[2] if name.endswith('_harmonics') else want
            np.testing.assert_allclose(got, want, rtol=BATCH_RTOL, err_msg=f'{name} case {i}')


def test_batched_equals_single_for_fixed_cycles_everywhere():
    # Includes the soft, chaotic corner (k_W = 0.01 at f_R = 2.5), where settled results are
    # roundoff-sensitive (batched and single drift apart over ~100 cycles); over 3 cycles the
    # two agree to roundoff there too (measured 1.2e-14).
    grid = SweepGrid(ax('f_R', [0.5, 2.5]), ax('k_W', [0.01, 1.0, 100.0], log=True))
    result = run_sweep(grid, workers=1, cycles=3)
    for i, p in enumerate(grid.cases()):
        m = run(p, cycles=3, with_aoa=False).final
        for name in ('mean_thrust', 'mean_power', 'tip_twist_max'):
            np.testing.assert_allclose(result.table[name][i], getattr(m, name), rtol=1e-10)


# ------------------------------------------------------------------- dimensional collapse
COLLAPSE_GRID = (ax('f_R', [0.75, 1.5, 2.5]), ax('k_W', [0.3, 1.0, 3.0, 10.0], log=True))


def _cf(base: ModelParams) -> np.ndarray:
    result = run_sweep(SweepGrid(*COLLAPSE_GRID, base), workers=1)
    assert result.table['settled'].all()
    return result.grid_values('thrust_coefficient')


@pytest.mark.parametrize(
    'vehicle',
    [
        pytest.param(_scaled(2.0, 2.0), id='twice the size, areal density x2'),
        pytest.param(_scaled(0.5, 0.5), id='half the size, areal density x0.5'),
        pytest.param(REF.with_values({'flight.forward_speed': 6.0}), id='U 6 instead of 4 m/s'),
    ],
)
def test_dimensional_collapse_for_similar_vehicles(vehicle):
    # Non-dimensionalising Eq. 8 leaves f_R, k_W, the planform shape, Gamma, x_cg/c, x_ac/c,
    # CL/CD and the mass ratio rho_w/(rho_air c). Scaling the size with the areal density (or
    # changing U alone) keeps all of them, so C_F must collapse to roundoff: measured
    # max relative difference 2.5e-13 (size) and 3.7e-15 (speed); 1e-9 allows BLAS rounding.
    np.testing.assert_allclose(_cf(vehicle), _cf(REF), rtol=1e-9, atol=0)


def test_collapse_breaks_when_the_mass_ratio_changes():
    # Same areal density at twice the size halves rho_w/(rho_air c): f_R and k_W no longer
    # capture the physics (the paper's "other parameters have small effects" does not hold for
    # this group). Measured: C_F differs by up to 0.29 absolute, 83 % relative, on this grid.
    diff = np.abs(_cf(_scaled(2.0, 1.0)) - _cf(REF))
    assert diff.max() > 0.1


# ------------------------------------------------------------------------------ trends
@pytest.fixture(scope='module')
def trend_result() -> SweepResult:
    grid = SweepGrid(Axis.span('f_R', 0.5, 3.0, 6), Axis.span('k_W', 0.1, 30.0, 13, log=True))
    return run_sweep(grid, workers=1)


def test_thrust_optimum_is_interior_and_grows_with_frequency(trend_result):
    curve = optimum_curve(trend_result, 'thrust_coefficient')
    assert curve.interior.all()
    assert np.all(curve.value_opt > 0)
    assert np.all(np.diff(curve.value_opt) > 0)  # more thrust coefficient at higher f_R


def test_optimal_stiffness_trend(trend_result):
    curve = optimum_curve(trend_result, 'thrust_coefficient')
    f = trend_result.grid_values('kinematics.frequency')[:, 0]
    gj = curve.y_opt * REF.vehicle.wing_mass * f**2 * REF.vehicle.wing_area**1.5
    # Physical optimal stiffness rises with frequency (the paper's statement) ...
    assert np.all(np.diff(gj) > 0)
    # ... while k_W* itself falls (the model's behaviour on the printed parameters).
    assert np.all(np.diff(curve.y_opt) < 0)
    checks = {c.name: c for c in trend_checks(trend_result)}
    assert checks['thrust_optimum_GJ_vs_x'].agrees
    assert checks['thrust_optimum_vs_x'].observed == 'falls'
    assert checks['thrust_interior_maximum'].agrees


def test_efficiency_falls_with_frequency(trend_result):
    curve = optimum_curve(trend_result, 'propulsive_efficiency')
    assert np.all(np.isfinite(curve.value_opt))
    assert np.all(np.diff(curve.value_opt) < 0)
    checks = {c.name: c for c in trend_checks(trend_result)}
    assert checks['efficiency_peak_vs_x'].agrees
    assert checks['efficiency_peak_vs_x'].statistic == pytest.approx(-1.0)


def test_optimum_frequency_of_a_given_wing_rises_with_stiffness():
    # Physical plane: for fixed GJ the thrust-optimal frequency; measured 3.5, 5.8, 9.6 Hz
    # for GJ = 0.02, 0.04, 0.08 N m^2 (softer wings peak below 2 Hz).
    grid = SweepGrid(
        ax('vehicle.torsional_stiffness', [0.02, 0.04, 0.08], log=True),
        Axis.span('kinematics.frequency', 2.0, 14.0, 13),
    )
    curve = optimum_curve(run_sweep(grid, workers=2), 'thrust_coefficient')
    assert curve.interior.all()
    assert np.all(np.diff(curve.y_opt) > 0)


def test_optimum_refinement_recovers_a_parabola_vertex():
    y = Axis.span('k_W', 0.01, 100.0, 9, log=True)
    grid = SweepGrid(ax('f_R', [1.0, 2.0, 3.0]), y)
    vertex = np.array([0.37, -1.2, 2.0])  # log10 k_W; the last is beyond the axis end
    u = np.log10(y.values)
    values = 1.0 - (u[None, :] - vertex[:, None]) ** 2
    table = {
        'thrust_coefficient': values.reshape(-1),
        'settled': np.ones(values.size, dtype=bool),
    }
    result = SweepResult(grid, table, 1, 1, 0, 0.0, 'serial')
    curve = optimum_curve(result)
    # A parabola in log10 k_W is fitted exactly by the 3-point refinement (roundoff only).
    np.testing.assert_allclose(np.log10(curve.y_opt[:2]), vertex[:2], rtol=1e-12)
    np.testing.assert_allclose(curve.value_opt[:2], 1.0, rtol=1e-12)
    assert curve.interior.tolist() == [True, True, False]
    assert curve.y_opt[2] == 100.0
    assert curve.index[2] == 8


# ------------------------------------------------------------------ resume and backends
SMALL = (ax('f_R', [1.0, 2.0]), ax('k_W', [0.5, 2.0, 20.0], log=True))


def _assert_tables_equal(a: dict, b: dict) -> None:
    assert list(a) == list(b)
    for name in a:
        np.testing.assert_array_equal(a[name], b[name], err_msg=name)


def test_resume_skips_finished_chunks(tmp_path, monkeypatch):
    grid = SweepGrid(*SMALL)
    first = run_sweep(grid, workers=1, chunk_size=2, cache_dir=tmp_path)
    files = sorted(tmp_path.glob('*.npz'))
    # Two f_R rows (different steps per cycle) of 3 cases, at most 2 per chunk: 2 + 1 each.
    assert (first.chunks_total, first.chunks_run, first.chunks_cached) == (4, 4, 0)
    assert len(files) == 4

    def boom(*args, **kwargs):
        raise AssertionError('a cached chunk was recomputed')

    monkeypatch.setattr(sweep_runner, 'run_chunk', boom)
    again = run_sweep(grid, workers=1, chunk_size=2, cache_dir=tmp_path)
    assert (again.chunks_run, again.chunks_cached) == (0, 4)
    _assert_tables_equal(first.table, again.table)
    monkeypatch.undo()

    # An interrupted sweep: one chunk missing, one truncated -> exactly those two rerun.
    files[0].unlink()
    files[1].write_bytes(files[1].read_bytes()[:100])
    done = []
    resumed = run_sweep(grid, workers=1, chunk_size=2, cache_dir=tmp_path,
                        progress=lambda n, total: done.append(n))  # fmt: skip
    assert (resumed.chunks_run, resumed.chunks_cached) == (2, 2)
    chunks, keys = plan_sweep(grid, 2)
    size = {key: len(c) for c, key in zip(chunks, keys, strict=True)}
    lost = size[files[0].stem] + size[files[1].stem]
    assert done[0] == grid.size - lost  # cached chunks count at the start
    assert done[-1] == grid.size
    _assert_tables_equal(first.table, resumed.table)
    fresh = run_sweep(grid, workers=1, chunk_size=2, cache_dir=tmp_path, resume=False)
    assert fresh.chunks_run == 4


def test_local_pool_and_dask_give_identical_results():
    distributed = pytest.importorskip('distributed')
    grid = SweepGrid(*SMALL)
    serial = run_sweep(grid, workers=1, chunk_size=2)
    pooled = run_sweep(grid, workers=2, chunk_size=2)
    assert pooled.backend == 'processes:2'
    _assert_tables_equal(serial.table, pooled.table)
    with (
        distributed.LocalCluster(
            n_workers=1, threads_per_worker=1, processes=False, dashboard_address=None
        ) as cluster,
        distributed.Client(cluster) as client,
    ):
        on_dask = run_sweep(grid, chunk_size=2, dask=client)
    assert on_dask.backend.startswith('dask:')
    _assert_tables_equal(serial.table, on_dask.table)


def test_table_columns_and_npz_roundtrip(tmp_path):
    grid = SweepGrid(*SMALL)
    result = run_sweep(grid, workers=1)
    table = result.table
    for name in ('ix', 'iy', 'f_R', 'k_W', 'kinematics.frequency',
                 'vehicle.torsional_stiffness', 'flight.forward_speed', *METRIC_COLUMNS,
                 'settled', 'cycles_run', 'error'):  # fmt: skip
        assert table[name].shape == (grid.size,), name
    np.testing.assert_array_equal(result.grid_values('k_W')[1], SMALL[1].values)
    save_table_npz(result, tmp_path / 't.npz')
    loaded, meta = load_table_npz(tmp_path / 't.npz')
    _assert_tables_equal(table, loaded)
    assert meta['shape'] == [2, 3]


# ---------------------------------------------------------------------------------- CLI
def test_cli_writes_outputs_and_resumes(tmp_path: Path, capsys):
    out = tmp_path / 'out'
    argv = ['--x', 'f_R:1:2:2', '--y', 'k_W:0.5:20:3:log', '--out', str(out), '--workers', '1',
            '--no-progress']  # fmt: skip
    assert sweep_tool.main(argv) == 0
    text = capsys.readouterr().out
    assert 'settled 6/6' in text
    for name in ('sweep.csv', 'sweep.npz', 'summary.json', 'thrust_curves.png',
                 'efficiency_contours.png', 'optimum_stiffness.png'):  # fmt: skip
        assert (out / name).is_file(), name
    header = (out / 'sweep.csv').read_text().splitlines()[0].split(',')
    assert {'f_R', 'k_W', 'thrust_coefficient', 'propulsive_efficiency', 'settled'} <= set(header)
    assert len((out / 'sweep.csv').read_text().splitlines()) == 7
    assert sweep_tool.main([*argv, '--json', '--no-plots']) == 0
    import json

    summary = json.loads(capsys.readouterr().out)
    assert summary['chunks']['cached'] == summary['chunks']['total']
    assert summary['definitions']['axis k_W'].startswith('vehicle.torsional_stiffness GJ')
    assert len(summary['optimum']['thrust_coefficient']['y_opt']) == 2


@pytest.mark.parametrize(
    'argv',
    [['--x', 'f_R:1:2'], ['--set', 'vehicle.nope=1'], ['--workers', '0'],
     ['--x', 'f_R:1:2:2', '--y', 'k_W:1e-6:1e-5:2', '--set', 'kinematics.stroke_up_deg=-30']],
)  # fmt: skip
def test_cli_rejects_bad_arguments(argv, tmp_path, capsys):
    assert sweep_tool.main([*argv, '--out', str(tmp_path), '--no-progress']) == 2
    assert 'sweep:' in capsys.readouterr().err


def test_results_do_not_depend_on_the_chunking():
    # The chaotic soft-wing corner, where a rounding difference would change the trajectory:
    # every case advances on its own in the compiled kernel, so batches of 1 and of 4 agree
    # bit for bit (the numpy engine's batched products did not; docs/validation.md issue 2).
    grid = SweepGrid(ax('f_R', [2.5, 3.0]), ax('k_W', [0.01, 0.03], log=True))
    alone = run_sweep(grid, workers=1, chunk_size=1)
    together = run_sweep(grid, workers=1, chunk_size=4)
    assert alone.chunks_total == 4 > together.chunks_total
    assert not alone.table['settled'].all()  # the corner is in the grid
    _assert_tables_equal(alone.table, together.table)
