"""Batched runs use the single-case solver and give the single-case results."""

from __future__ import annotations

import numpy as np
import pytest

from flapwing_sim.core import ModelParams, ParameterError, run, run_batch

BASE = ModelParams().with_values({'vehicle.torsional_stiffness': 0.05})
CASES = [
    BASE,
    BASE.with_values({'kinematics.frequency': 3.0}),
    BASE.with_values({'kinematics.frequency': 8.0, 'vehicle.torsional_stiffness': 0.2}),
    BASE.with_values({'flight.forward_speed': 2.0, 'vehicle.torsional_stiffness': 0.02}),
    BASE.with_values({'flight.forward_speed': 0.0}),
    BASE.with_values({'flight.air_density': 1.0, 'aero.cl_max': 1.0, 'aero.cd_max': 1.8}),
    BASE.with_values({'kinematics.stroke_up_deg': 35.0, 'flight.descent_speed': 0.3}),
    # other groups: a different geometry, resolution and step count
    BASE.with_values({'vehicle.tip_chord': 0.12}),
    BASE.with_values({'numerics.span_nodes': 7, 'numerics.steps_per_cycle': 48}),
    # a case that needs more steps than the default (fast flight, low frequency)
    BASE.with_values({'flight.forward_speed': 12.0, 'kinematics.frequency': 1.5}),
]
FIELDS = ('mean_thrust', 'mean_lift', 'mean_power', 'thrust_amplitude', 'lift_amplitude',
          'tip_twist_max', 'tip_twist_min', 'mid_twist_max', 'twist_phase')  # fmt: skip


@pytest.fixture(scope='module')
def batch():
    return run_batch(CASES)


def test_batched_equals_single(batch):
    assert [r.params for r in batch] == CASES
    for case, res in zip(CASES, batch, strict=True):
        single = run(case, with_aoa=False)
        assert res.error is None
        assert res.cycles_run == single.cycles_run
        assert res.settled == single.settled
        assert res.steps_per_cycle == single.steps_per_cycle
        for key in FIELDS:
            # Same arithmetic; only BLAS blocking may differ between batch sizes (~1e-15).
            assert getattr(res.metrics, key) == pytest.approx(
                getattr(single.final, key), rel=1e-10, abs=1e-12
            ), key
        rows = single.cycle_rows(-1)
        np.testing.assert_allclose(
            res.waveform.thrust, single.thrust[rows], rtol=1e-10, atol=1e-12
        )
        np.testing.assert_allclose(res.waveform.tip_twist, single.twist[rows, -1], rtol=1e-10,
                                   atol=1e-12)  # fmt: skip


def test_mapping_form_and_progress():
    seen = []
    with pytest.raises(ParameterError, match='different lengths'):
        run_batch({'kinematics.frequency': [3.0, 5.0], 'flight.forward_speed': [1.0, 2.0, 3.0]})
    res = run_batch(
        {'kinematics.frequency': [3.0, 5.0, 8.0], 'vehicle.torsional_stiffness': [0.05] * 3},
        progress=lambda done, total: seen.append((done, total)),
    )  # fmt: skip
    assert [r.params.kinematics.frequency for r in res] == [3.0, 5.0, 8.0]
    assert seen
    assert seen[-1] == (3, 3)
    listed = run_batch([BASE.with_values({'kinematics.frequency': f}) for f in (3.0, 5.0, 8.0)])
    for a, b in zip(res, listed, strict=True):
        assert a.metrics.mean_thrust == b.metrics.mean_thrust


def test_fixed_cycles_and_waveform_layout():
    res = run_batch(CASES[:3], cycles=4)
    for r in res:
        assert r.cycles_run == 4
        assert r.metrics.cycle_index == 3
        s = r.steps_per_cycle
        np.testing.assert_allclose(r.waveform.phase, 2 * np.pi * np.arange(s) / s)
        amp = r.params.kinematics.amplitude
        np.testing.assert_allclose(r.waveform.flap_angle, amp * np.sin(r.waveform.phase),
                                   atol=1e-12)  # fmt: skip


def test_invalid_case_is_reported_by_key():
    with pytest.raises(ParameterError, match=r'kinematics\.frequency'):
        run_batch({'kinematics.frequency': [5.0, -1.0]})
