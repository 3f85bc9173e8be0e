"""Physics functions against the literal equations of docs/model.md, and the rigid limit.

The core evaluates Eq. 4 without trigonometric calls and integrates loads with factored flap
terms; these tests re-derive every quantity the literal way (atan2, beta = alpha - phi,
explicit sin/cos) with independent code.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from flapwing_sim.core import ModelParams, run
from flapwing_sim.core.aero import (
    angle_of_attack,
    force_coefficients,
    relative_wind,
    section_lift_drag,
    wind_speed,
)
from flapwing_sim.core.kinematics import harmonic_flap
from flapwing_sim.core.loads import (
    aero_section_forces,
    inertial_section_forces,
    section_loads,
    strip_constants,
    twisting_moment,
    wing_loads,
)
from flapwing_sim.core.span import build_span, gll_nodes

RNG = np.random.default_rng(20120314)


def test_harmonic_flap_has_the_true_second_derivative():
    omega, amp, mean = 2 * math.pi * 5.0, math.radians(30), math.radians(5)
    t = np.linspace(0.0, 0.2, 2001)
    fl = harmonic_flap(omega * t, omega, amp, mean)
    dt = t[1] - t[0]
    # Central differences: O(dt^2) ~ 1e-6 relative error at this spacing.
    np.testing.assert_allclose(np.gradient(fl.angle, dt)[1:-1], fl.rate[1:-1], rtol=0, atol=1e-3)
    np.testing.assert_allclose(np.gradient(fl.rate, dt)[1:-1], fl.acceleration[1:-1],
                               rtol=0, atol=0.1)  # fmt: skip
    # Not the printed Eq. 6, which has half the amplitude (model.md "Kinematics").
    assert np.max(np.abs(fl.acceleration)) == pytest.approx(omega**2 * amp, rel=1e-6)


def _random_strip_state(shape):
    phi = RNG.uniform(-2.5, 2.5, shape)
    rate = RNG.uniform(-30.0, 30.0, shape)
    inflow = RNG.uniform(-10.0, 10.0, shape)
    u = RNG.uniform(0.0, 8.0, shape)
    x_cg = RNG.uniform(0.0, 0.1, shape)
    return phi, rate, inflow, u, x_cg


def test_relative_wind_and_coefficients_match_literal_equations():
    phi, rate, inflow, u, x_cg = _random_strip_state(2000)
    n, t = relative_wind(np.sin(phi), np.cos(phi), inflow, u, x_cg * rate)
    # model.md: N = U sin phi + v_n cos phi + x_cg phi_dot, T = U cos phi - v_n sin phi.
    np.testing.assert_allclose(n, u * np.sin(phi) + inflow * np.cos(phi) + x_cg * rate, atol=1e-12)
    np.testing.assert_allclose(t, u * np.cos(phi) - inflow * np.sin(phi), atol=1e-12)
    alpha = angle_of_attack(n, t)
    assert np.all(np.abs(alpha) <= math.pi)
    assert np.any(np.abs(alpha) > math.pi / 2)  # atan2 covers +-180 deg (model.md)
    rho_c_cl, rho_c_cd2 = 1.2 * 0.14 * 1.2, 1.2 * 0.14 * 2.0 / 2
    lift, drag = section_lift_drag(n, t, rho_c_cl, rho_c_cd2)
    cl, cd = force_coefficients(alpha, 1.2, 2.0)
    q = 0.5 * 1.2 * (n * n + t * t) * 0.14
    # Trig-free identities vs Eq. 4: exact up to rounding.
    np.testing.assert_allclose(lift, q * cl, rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(drag, q * cd, rtol=1e-10, atol=1e-12)


def test_twisting_moment_and_section_loads_match_literal_equations():
    shape = (500, 7)
    phi, rate, inflow, u, _ = _random_strip_state(shape)
    grid = build_span(ModelParams().vehicle, 7, 'gll')
    st = strip_constants(grid, 1.2, 1.2, 2.0)
    acc = RNG.uniform(-500.0, 500.0, shape)
    gamma = RNG.uniform(-0.5, 0.5, (500, 1))
    gdot = RNG.uniform(-20.0, 20.0, (500, 1))
    gdd = RNG.uniform(-600.0, 600.0, (500, 1))
    sp, cp = np.sin(phi), np.cos(phi)
    pitch = grid.x_cg * rate
    n, t = relative_wind(sp, cp, inflow, u, pitch)
    v = wind_speed(n, t)
    tau = twisting_moment(cp, n, t, v, st.inertial_drive * gdd, st.arm_lift, st.arm_drag)
    # Literal model.md formulas with atan2 and beta = alpha - phi.
    alpha = np.arctan2(n, t)
    beta = alpha - phi
    c = grid.chord
    m = 0.2 * c
    q = 0.5 * 1.2 * (n * n + t * t)
    cl, cd = 1.2 * np.sin(2 * alpha), 2.0 * (1 - np.cos(2 * alpha)) / 2
    cn = cl * np.cos(alpha) + cd * np.sin(alpha)
    tau_ref = m * grid.x_cg * (grid.y * gdd) * cp - grid.x_ac * q * c * cn
    np.testing.assert_allclose(tau, tau_ref, rtol=1e-9, atol=1e-9)
    ta, na = aero_section_forces(sp, cp, n, t, v, inflow, pitch, u, st)
    ti, ni = inertial_section_forces(sp, cp, rate, acc, st.first_moment)
    sec = section_loads(ta, na, ti, ni, gamma, gdot, gdd, st)
    lp, dp = q * c * cl, q * c * cd
    fx_ref = lp * np.sin(beta) - dp * np.cos(beta) - m * grid.x_cg * (acc * sp + rate**2 * cp)
    n_ref = (lp * np.cos(beta) + dp * np.sin(beta) - m * grid.y * gdd
             + m * grid.x_cg * (acc * cp - rate**2 * sp))  # fmt: skip
    fz_ref = m * grid.y * gdot**2 * np.sin(gamma) + n_ref * np.cos(gamma)
    np.testing.assert_allclose(sec.thrust, fx_ref, rtol=1e-9, atol=1e-9)
    np.testing.assert_allclose(sec.normal, n_ref, rtol=1e-9, atol=1e-9)
    np.testing.assert_allclose(sec.lift, fz_ref, rtol=1e-9, atol=1e-9)
    # Totals: two wings, quadrature on the grid, P = -gamma_dot int n' y dy.
    tot = wing_loads(ta, na, ti, ni, gamma[:, 0], gdot[:, 0], gdd[:, 0], st)
    w = grid.weights
    np.testing.assert_allclose(tot.thrust, 2 * fx_ref @ w, rtol=1e-9, atol=1e-9)
    np.testing.assert_allclose(tot.lift, 2 * fz_ref @ w, rtol=1e-9, atol=1e-9)
    hinge = 2 * (n_ref * grid.y) @ w
    np.testing.assert_allclose(tot.hinge_moment, hinge, rtol=1e-9, atol=1e-9)
    np.testing.assert_allclose(tot.power, -gdot[:, 0] * hinge, rtol=1e-9, atol=1e-9)


def test_still_strip_gives_zero_loads_without_nan():
    z = np.zeros((1, 5))
    n, t = relative_wind(z, z + 1.0, z, 0.0, z)
    v = wind_speed(n, t)
    grid = build_span(ModelParams().vehicle, 5, 'gll')
    st = strip_constants(grid, 1.2, 1.2, 2.0)
    tau = twisting_moment(z + 1.0, n, t, v, z, st.arm_lift, st.arm_drag)
    ta, na = aero_section_forces(z, z + 1.0, n, t, v, z, z, 0.0, st)
    assert np.all(tau == 0.0)
    assert np.all(ta == 0.0)
    assert np.all(na == 0.0)


def test_gll_quadrature_and_span_grid():
    x, w, d = gll_nodes(8)
    # GLL with p + 1 nodes integrates degree 2p - 1 exactly; D differentiates degree p exactly.
    for k in range(16):
        exact = (1 - (-1) ** (k + 1)) / (k + 1)
        assert w @ x**k == pytest.approx(exact, abs=1e-13)
    np.testing.assert_allclose(d @ x**8, 8 * x**7, atol=1e-11)
    grid = build_span(ModelParams().vehicle, 9, 'gll')
    assert grid.y[0] == 0.0
    assert grid.y[-1] == pytest.approx(0.5)
    # Both wings: S = 2 int c dy = 0.14 m^2 (Table 1), exact for the linear chord.
    assert 2 * grid.weights @ grid.chord == pytest.approx(0.14, rel=1e-13)
    assert grid.mid_row @ grid.y == pytest.approx(0.25, rel=1e-13)
    # Modal maps invert each other on fields clamped at the root.
    np.testing.assert_allclose(grid.modes_project @ grid.modes_out, np.eye(8), atol=1e-10)


def _rigid_quadrature(p: ModelParams, theta: np.ndarray, n_y: int = 48) -> dict[str, np.ndarray]:
    """Independent rigid-wing strip integral: phi = 0, alpha = beta = -atan(y gamma_dot / U).

    Returns thrust, lift and power (both wings) at the flap phases theta.
    """
    b2 = p.vehicle.half_span
    xg, wg = np.polynomial.legendre.leggauss(n_y)
    y = (xg + 1) * b2 / 2
    wy = wg * b2 / 2
    c = p.vehicle.root_chord + (p.vehicle.tip_chord - p.vehicle.root_chord) * y / b2
    m = p.vehicle.areal_density * c
    a_fl = p.kinematics.amplitude
    om = 2 * math.pi * p.kinematics.frequency
    gam = a_fl * np.sin(theta)[:, None]
    gd = a_fl * om * np.cos(theta)[:, None]
    gdd = -a_fl * om**2 * np.sin(theta)[:, None]
    u = p.flight.forward_speed
    alpha = -np.arctan(y * gd / u)
    q = 0.5 * p.flight.air_density * (u**2 + (y * gd) ** 2) * c
    cl = p.aero.cl_max * np.sin(2 * alpha)
    cd = p.aero.cd_max * (1 - np.cos(2 * alpha)) / 2
    fx = q * (cl * np.sin(alpha) - cd * np.cos(alpha))
    n = q * (cl * np.cos(alpha) + cd * np.sin(alpha)) - m * y * gdd
    fz = m * y * gd**2 * np.sin(gam) + n * np.cos(gam)
    return {
        'thrust': 2 * fx @ wy,
        'lift': 2 * fz @ wy,
        'power': -gd[:, 0] * (2 * (n * y) @ wy),
    }


@pytest.mark.parametrize('speed', [2.0, 4.0, 8.0])
def test_rigid_limit_matches_independent_quadrature(speed):
    p = ModelParams().with_values(
        {'vehicle.torsional_stiffness': 1e5, 'flight.forward_speed': speed}
    )
    r = run(p, cycles=4)
    rows = r.cycle_rows(-1)
    # Twist ~ moment L^2 / GJ ~ 1e-7 rad at GJ = 1e5 N m^2, so the loads are rigid to ~1e-6;
    # the span quadratures (9 GLL nodes vs 48 Gauss points) agree to ~1e-6 for these integrands.
    assert max(abs(r.final.tip_twist_max), abs(r.final.tip_twist_min)) < 1e-5
    ref = _rigid_quadrature(p, r.phase[rows])
    for key in ('thrust', 'lift', 'power'):
        series = getattr(r, key)[rows]
        scale = np.ptp(ref[key])
        np.testing.assert_allclose(series, ref[key], rtol=0, atol=2e-5 * scale, err_msg=key)
    # Cycle means against a 16x finer time quadrature: the 32-sample periodic rectangle rule
    # is spectrally accurate for these analytic signals (1e-5 covers U = 2 m/s, the sharpest).
    fine = _rigid_quadrature(p, 2 * math.pi * np.arange(512) / 512)
    assert r.final.mean_thrust == pytest.approx(fine['thrust'].mean(), rel=1e-5)
    assert r.final.mean_power == pytest.approx(fine['power'].mean(), rel=1e-5)
