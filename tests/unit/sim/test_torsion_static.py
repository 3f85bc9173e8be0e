"""The torsion operator against the closed-form twist of a uniform-torque cantilever.

A clamped-free beam of torsional stiffness GJ under a uniform twisting moment tau per unit span
twists as ``phi(y) = tau (L y - y^2 / 2) / GJ`` (GJ phi'' = -tau, phi(0) = 0, phi'(L) = 0), tip
twist ``tau L^2 / (2 GJ)``. A wing flapped far below its first torsion mode follows that static
shape at every instant. Both checks pin the stiffness operator's scale (a doubled K0 halves the
twist), which the convergence tests only compare against itself.
"""

from __future__ import annotations

import numpy as np
import pytest

from flapwing_sim.core.params import VehicleParams
from flapwing_sim.core.span import build_span

GJ = 2.0e-3  # [N m^2] a flexible wing (any positive value; the operator is for unit GJ)
TAU = 1.0e-3  # [N m / m] uniform twisting moment per unit span


def _static(y: np.ndarray, length: float) -> np.ndarray:
    return TAU * (length * y - 0.5 * y**2) / GJ


@pytest.mark.parametrize(('scheme', 'nodes'), [('gll', 12), ('uniform', 40)])
def test_static_twist_of_a_uniform_torque_beam(scheme: str, nodes: int) -> None:
    grid = build_span(VehicleParams(), nodes, scheme)
    length = float(grid.y[-1])
    phi = np.zeros_like(grid.y)
    # GJ K0 phi = W tau over the unknown nodes (the root is clamped).
    phi[1:] = np.linalg.solve(GJ * grid.stiffness_unit, grid.weights[1:] * TAU)
    exact = _static(grid.y, length)
    # The exact twist is a quadratic: both weak forms reproduce it to rounding.
    np.testing.assert_allclose(phi, exact, rtol=0, atol=1e-9 * exact[-1])
    assert phi[-1] == pytest.approx(TAU * length**2 / (2 * GJ), rel=1e-9)


def test_a_slowly_flapping_wing_twists_like_the_static_beam() -> None:
    """Steady-state modal response to a uniform moment oscillating 60x below the first mode."""
    grid = build_span(VehicleParams(), 12, 'gll')
    length = float(grid.y[-1])
    omega = np.sqrt(GJ * grid.eigenvalues)  # modal frequencies [rad/s]
    w_drive = omega[0] / 60.0  # flap frequency [rad/s]
    zeta = 0.05  # modal damping ratio
    g = grid.modes_in @ np.full(grid.y.shape, TAU)  # modal load of the uniform moment
    # eta'' + 2 zeta omega eta' + omega^2 eta = g cos(w t): steady amplitude g H / omega^2.
    gain = omega**2 / (omega**2 - w_drive**2 + 2j * zeta * omega * w_drive)
    eta = g * gain / omega**2  # complex amplitude at the load's peak (phase 0)
    phi = grid.modes_out @ eta.real
    lag = grid.modes_out @ eta.imag
    exact = _static(grid.y, length)
    # Quasi-static: amplification 1 + (1/60)^2, lag ~ 2 zeta / 60 of the static twist.
    np.testing.assert_allclose(phi[1:], exact[1:], rtol=1e-3)
    assert phi[-1] == pytest.approx(TAU * length**2 / (2 * GJ), rel=1e-3)
    assert np.max(np.abs(lag)) < 2.5 * zeta / 60 * exact[-1]
