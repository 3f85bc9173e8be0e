"""The virtual rig's load table built from the flapwing_sim model core."""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np
import pytest

from flapwing_rig.devices import TableLoadModel, VirtualRig, VirtualRigConfig
from flapwing_rig.devices.load_model import table_from_core
from flapwing_rig.devices.virtual_device import make_load_model
from flapwing_rig.errors import ConfigError

# Low frequencies settle within a few cycles on the printed parameter set.
GRID = (0.0, 1.0, 2.0, 3.0)


@pytest.fixture(scope='module')
def table() -> TableLoadModel:
    return table_from_core(frequencies_hz=GRID, n_phase=64, max_cycles=30)


def test_core_table_has_the_grid_and_a_zero_row_at_rest(table: TableLoadModel) -> None:
    assert table.frequencies_hz.tolist() == list(GRID)
    assert table.thrust_n.shape == (4, 64)
    assert 'settled' in table.source
    assert 'NOT settled' not in table.source
    for t in (table.thrust_n, table.lift_n, table.power_w):
        assert np.all(t[0] == 0.0)  # a static stand has no airflow without flapping
        assert np.all(np.abs(t[1:]).max(axis=1) > 0)


def test_core_table_keeps_the_symmetric_stroke_facts(table: TableLoadModel) -> None:
    # model.md, hard facts for gamma_0 = 0, w = 0: mean lift zero, lift odd harmonics only,
    # thrust and power even harmonics only. Tolerance: settling to 1e-3 of the amplitude plus
    # resampling onto 64 phases.
    for row in range(1, len(GRID)):
        lift = table.lift_n[row]
        thrust = table.thrust_n[row]
        assert abs(lift.mean()) < 5e-3 * np.ptp(lift)
        spectrum_l = np.abs(np.fft.rfft(lift))
        spectrum_t = np.abs(np.fft.rfft(thrust))
        assert spectrum_l[2] < 2e-2 * spectrum_l[1]
        assert spectrum_t[1] < 2e-2 * spectrum_t[2]


def test_core_table_is_cached_by_its_inputs(tmp_path: Path, table: TableLoadModel) -> None:
    cache = tmp_path / 'core.npz'
    first = table_from_core(frequencies_hz=GRID, n_phase=64, max_cycles=30, cache=cache)
    t0 = time.perf_counter()
    again = table_from_core(frequencies_hz=GRID, n_phase=64, max_cycles=30, cache=cache)
    assert time.perf_counter() - t0 < 0.5
    np.testing.assert_array_equal(again.thrust_n, first.thrust_n)
    np.testing.assert_array_equal(first.lift_n, table.lift_n)
    other = table_from_core(
        frequencies_hz=GRID, n_phase=64, max_cycles=30, cache=cache,
        overrides={'flight.forward_speed': 3.0},
    )  # fmt: skip
    assert other.source != first.source
    assert not np.array_equal(other.thrust_n, first.thrust_n)


def test_the_virtual_rig_runs_on_the_core_table(table: TableLoadModel) -> None:
    rig = VirtualRig(VirtualRigConfig(noise_scale=0.0), table)
    data = rig.generate(0.5)
    assert len(data) > 0.45 * 2000 * 36


@pytest.mark.parametrize('spec', ['sine', 'core:/nonexistent.yaml', '/tmp/missing.npz'])
def test_unknown_load_models_are_config_errors(spec: str) -> None:
    with pytest.raises(ConfigError, match='load_model'):
        make_load_model(spec)
