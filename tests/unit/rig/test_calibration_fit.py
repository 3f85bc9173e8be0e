"""The calibration fit (flapwing_rig.calibration): exact recovery, standard errors, bad plans."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from flapwing_rig.calibration import (
    STANDARD_GRAVITY,
    Point,
    SettleDetector,
    check_design,
    fit_flap,
    fit_loads,
    fit_motor,
    fit_zero,
    forces_from_counts,
    load_plan,
    parse_plan,
)
from flapwing_rig.errors import CalibrationError
from flapwing_rig.signal_chain import Calibration

PLAN_FILE = Path(__file__).resolve().parents[3] / 'src/flapwing_rig/config/calibration_plan.yaml'
# A bench away from the defaults: gains 1.04 / 0.97, cross-talk 0.05 / -0.035, offsets shifted.
S_TRUE = np.array([200_000.0 * 1.04, 180_000.0 * 0.97])
C_TRUE = np.array([[1.0, 0.05], [-0.035, 1.0]])
K_TRUE = np.diag(S_TRUE) @ C_TRUE
O_TRUE = np.array([12_000.0 + 0.01 * S_TRUE[0], -8_500.0 - 0.02 * S_TRUE[1]])
D_TRUE = np.array([20.0, -15.0])  # drift [counts/s]


def _points(
    sigma_n: float = 0.0, rng: np.random.Generator | None = None, *, drift: bool = True
) -> list[Point]:
    plan = load_plan(PLAN_FILE)
    forces = [(0.0, 0.0), *[s.force_n for s in plan.loads]]
    out = []
    for i, f in enumerate(forces):
        t = 5.0 + 2.5 * i
        c = O_TRUE + K_TRUE @ np.asarray(f) + (D_TRUE * t if drift else 0.0)
        if rng is not None:
            c = c + S_TRUE * sigma_n * rng.standard_normal(2)
        out.append(Point(f, (c[0], c[1]), (1.0, 1.0), 1000, t, f'p{i}'))
    return out


def test_noiseless_points_recover_the_truth_exactly() -> None:
    fit = fit_loads(_points())
    assert fit.drift_counts_per_s is not None
    np.testing.assert_allclose(fit.sensitivity, K_TRUE, rtol=1e-10)
    np.testing.assert_allclose(fit.load_scale_n_per_count, 1.0 / S_TRUE, rtol=1e-10)
    np.testing.assert_allclose(fit.crosstalk_terms, [0.05, -0.035], atol=1e-12)
    np.testing.assert_allclose(
        np.reshape(fit.crosstalk_matrix, (2, 2)), np.linalg.inv(C_TRUE), rtol=1e-10
    )
    np.testing.assert_allclose(fit.offset_t0_counts, O_TRUE, rtol=1e-10)
    np.testing.assert_allclose(fit.drift_counts_per_s, D_TRUE, rtol=1e-8)
    assert np.max(np.abs(fit.residual_pct_fs)) < 1e-9
    assert fit.outliers == ()
    # The fitted values, applied by the rig node's own calibration, give the applied loads.
    cal = Calibration(fit.load_scale_n_per_count, fit.offset_counts, fit.crosstalk_matrix)
    f = np.array([0.3, -1.5])
    c = np.asarray(fit.offset_counts) + K_TRUE @ f
    np.testing.assert_allclose(cal.loads(c[0], c[1], device_tared=False), f, atol=1e-9)
    np.testing.assert_allclose(
        forces_from_counts(c, fit.load_scale_n_per_count, fit.offset_counts, fit.crosstalk_matrix)[
            0
        ],
        f,
        atol=1e-9,
    )


def test_virtual_rig_default_sensor_gives_rig_yaml_defaults() -> None:
    """The manual procedure's claim: the fit of the default sensor model is rig.yaml's."""
    from flapwing_rig.devices.virtual_rig import SensorParams

    s = SensorParams()
    k = np.diag([s.counts_per_newton_x, s.counts_per_newton_z]) @ s.crosstalk_matrix
    o = np.array([s.offset_x_counts, s.offset_z_counts])
    pts = [
        Point(f, tuple(o + k @ np.asarray(f)), (1.0, 1.0), 100, float(i), str(i))
        for i, f in enumerate([(0.0, 0.0), (0.5, 0.0), (0.0, 5.0), (0.5, 5.0)])
    ]
    fit = fit_loads(pts)
    d = Calibration()
    np.testing.assert_allclose(fit.load_scale_n_per_count, d.load_scale_n_per_count, rtol=1e-10)
    np.testing.assert_allclose(fit.crosstalk_matrix, d.crosstalk_matrix, rtol=1e-10)
    np.testing.assert_allclose(fit.offset_counts, d.load_offset_counts, rtol=1e-10)


def test_standard_errors_match_a_monte_carlo_spread() -> None:
    rng = np.random.default_rng(3)
    sigma_n = 0.0005  # [N] per point (a scatter larger than the averaging noise: walk, hanging)
    fits = [fit_loads(_points(sigma_n, rng)) for _ in range(400)]
    for name in ('load_scale_n_per_count', 'crosstalk_terms', 'offset_t0_counts'):
        values = np.array([getattr(f, name) for f in fits])
        se_name = {
            'load_scale_n_per_count': 'load_scale_se',
            'crosstalk_terms': 'crosstalk_terms_se',
            'offset_t0_counts': 'offset_t0_se_counts',
        }[name]
        se = np.array([getattr(f, se_name) for f in fits])
        spread = values.std(axis=0, ddof=1)
        mean_se = np.sqrt(np.mean(se**2, axis=0))
        # 400 runs: the spread itself is known to ~3.5 %; the delta method is first order.
        np.testing.assert_allclose(mean_se, spread, rtol=0.15, err_msg=name)
    # Coverage: the truth lies within 2 SE in about 95 % of the runs.
    scale = np.array([f.load_scale_n_per_count for f in fits])
    se = np.array([f.load_scale_se for f in fits])
    inside = np.mean(np.abs(scale - 1.0 / S_TRUE) <= 2.0 * se, axis=0)
    assert np.all((inside > 0.9) & (inside < 0.99)), inside


def test_rank_deficient_plans_are_refused() -> None:
    with pytest.raises(CalibrationError, match='no load on the z axis'):
        parse_plan(
            [{'axis': 'x', 'value': 10, 'unit': 'g'}, {'axis': 'x', 'value': 20, 'unit': 'g'}]
        )
    with pytest.raises(CalibrationError, match='no load on the x axis'):
        check_design([(0, 0), (0, 1.0), (0, 2.0)])
    with pytest.raises(CalibrationError, match='proportional'):
        parse_plan([{'force': [1, 2], 'unit': 'N'}, {'force': [2, 4], 'unit': 'N'}])
    # and the fit refuses such points too
    pts = [Point((0.0, float(z)), (0.0, z * 1e5), (1.0, 1.0), 10, float(z)) for z in range(4)]
    with pytest.raises(CalibrationError, match='no load on the x axis'):
        fit_loads(pts)


@pytest.mark.parametrize(
    ('plan', 'match'),
    [
        ([{'axis': 'y', 'value': 1, 'unit': 'g'}], 'axis'),
        ([{'axis': 'x', 'value': 1, 'unit': 'lb'}], 'unit'),
        ([{'axis': 'x', 'value': -5, 'unit': 'g'}], 'must be positive'),
        ([{'axis': 'x', 'value': 0, 'unit': 'g'}], 'must be positive'),
        ([{'axis': 'x', 'value': 1, 'unit': 'g', 'dwell_s': 0}], 'dwell_s'),
        ([{'axis': 'x', 'value': 1, 'unit': 'g', 'colour': 'red'}], 'unknown key'),
        ({'points': [], 'local_g_m_s2': 3.7}, 'local_g'),
    ],
)
def test_bad_plan_entries_name_the_problem(plan: object, match: str) -> None:
    with pytest.raises(CalibrationError, match=match):
        parse_plan(plan)


def test_masses_use_the_local_gravity_and_the_axis_sign() -> None:
    plan = parse_plan(
        {
            'local_g_m_s2': 9.81,
            'points': [
                {'axis': '-x', 'value': 100, 'unit': 'g'},
                {'axis': 'z', 'value': 2, 'unit': 'N'},
                {'force': [10, 50], 'unit': 'g'},
                {'axis': 'zero'},
            ],
        }
    )
    assert plan.loads[0].force_n == pytest.approx((-0.981, 0.0))
    assert plan.loads[1].force_n == (0.0, 2.0)
    assert plan.loads[2].force_n == pytest.approx((0.0981, 0.4905))
    assert plan.loads[3].force_n == (0.0, 0.0)
    assert load_plan(PLAN_FILE).local_g_m_s2 == pytest.approx(STANDARD_GRAVITY)


def test_outlier_is_flagged_and_hysteresis_measured() -> None:
    pts = _points(1e-5, np.random.default_rng(1))
    bad = pts[5]
    shifted = (bad.counts[0] + 0.01 * S_TRUE[0], bad.counts[1])  # 10 mN on x
    pts[5] = Point(bad.force_n, shifted, bad.std_counts, bad.samples, bad.time_s, 'bad')
    fit = fit_loads(pts)
    assert any(i == 5 and ch == 'x' for i, ch, _ in fit.outliers), fit.outliers
    assert any('point 5 (bad)' in w for w in fit.warnings)
    assert fit.hysteresis_pct_fs is not None  # the default plan repeats loads descending
    assert fit.nonlinearity_pct_fs[0] > 0.5


def test_zero_flap_and_motor_fits() -> None:
    rng = np.random.default_rng(0)
    counts = np.array([100.0, -50.0]) + rng.standard_normal((4000, 2)) * [3.0, 5.0]
    z = fit_zero(counts, np.linspace(0, 2, 4000))
    np.testing.assert_allclose(z.offset_counts, [100.0, -50.0], atol=4 * 5.0 / math.sqrt(4000))
    np.testing.assert_allclose(z.noise_counts, [3.0, 5.0], rtol=0.05)
    scale = 2 * math.pi / 16384
    up, down = 40 + math.radians(30) / scale, 40 + math.radians(-30) / scale
    flap = fit_flap(up, down, 30.0, -30.0, 0.1, 0.1)
    assert flap.flap_scale_rad_per_count == pytest.approx(scale, rel=1e-12)
    assert flap.flap_offset_counts == pytest.approx(40.0, abs=1e-9)
    with pytest.raises(CalibrationError, match='does not follow'):
        fit_flap(10.0, 10.0, 30.0, -30.0)
    v = [3.0, 6.0, 9.0]
    m = fit_motor(v, [1.25 * (x - 1.0) for x in v])
    assert m.motor_hz_per_v == pytest.approx(1.25)
    assert m.motor_deadband_v == pytest.approx(1.0)
    with pytest.raises(CalibrationError, match='at least 2'):
        fit_motor([0.5, 9.0], [0.0, 10.0])


def test_settle_detector_waits_for_a_ringing_step() -> None:
    fs = 2000.0
    t = np.arange(0, 2.0, 1 / fs)
    rng = np.random.default_rng(0)
    # a creeping hanger (exponential approach) plus the mount's ringing and white noise
    creep = -3000.0 * np.exp(-t / 0.2)
    ring = 4000.0 * np.exp(-t / 0.15) * np.cos(2 * np.pi * 120 * t)
    x = 1e5 + creep + ring + 400 * rng.standard_normal(t.size)
    det = SettleDetector()
    settled_at = None
    for i in range(0, t.size, 20):
        if det.update(list(t[i : i + 20]), list(zip(x[i : i + 20], x[i : i + 20], strict=True))):
            settled_at = t[i]
            break
    assert settled_at is not None
    assert 0.5 <= settled_at < 1.2
    # the creep left when it settled is within the tolerance (4 SE + 40 counts ~ 150 counts)
    assert 3000.0 * math.exp(-settled_at / 0.2) < 200.0
