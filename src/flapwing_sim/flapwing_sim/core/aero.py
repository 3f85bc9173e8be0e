"""Quasi-steady strip aerodynamics (paper Eqs. 2-4, corrected as in docs/model.md).

For a strip twisted by phi (nose-up) on a wing flapped by gamma, with v_n the inflow normal
to the wing plane (:func:`flapwing_sim.core.kinematics.normal_inflow`), the relative wind in
the strip's chord frame is

    N = U sin(phi) + v_n cos(phi) + x_cg phi_dot      (normal, positive from below)
    T = U cos(phi) - v_n sin(phi)                      (tangential, positive from ahead)
    alpha = atan2(N, T),  V^2 = N^2 + T^2.

The flat-plate coefficients of Eq. 4, C_L = CL_max sin(2 alpha) and
C_D = CD_max (1 - cos 2 alpha)/2, are evaluated without trigonometric calls: with
sin(alpha) = N/V and cos(alpha) = T/V (exact for all quadrants of atan2),

    L' = (1/2) rho c V^2 C_L = rho c CL_max N T,
    D' = (1/2) rho c V^2 C_D = (1/2) rho c CD_max N^2.

These identities are what make the inner loop cheap; :func:`force_coefficients` keeps the
literal Eq. 4 for checks and plots. In the flapped (body) frame the same wind has components
V cos(beta) = U + x_cg phi_dot sin(phi) and V sin(beta) = v_n + x_cg phi_dot cos(phi), with
beta = alpha - phi (used by :mod:`flapwing_sim.core.loads`).
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

__all__ = [
    'SPEED_FLOOR',
    'angle_of_attack',
    'force_coefficients',
    'relative_wind',
    'section_lift_drag',
    'wind_speed',
]

FloatArray = NDArray[np.float64]

# Floor of the wind speed (see wind_speed): far below any physical speed, and its square is a
# normal double so it survives the addition under the square root.
SPEED_FLOOR = 1e-150
# A 0-d array: numpy adds it as fast as an array (a Python float takes a slower path).
_FLOOR_SQUARED = np.array(SPEED_FLOOR * SPEED_FLOOR)


def relative_wind(
    sin_phi: FloatArray,
    cos_phi: FloatArray,
    inflow: FloatArray,
    forward_speed: FloatArray | float,
    pitch_speed: FloatArray | float,
) -> tuple[FloatArray, FloatArray]:
    """Normal and tangential relative-wind components in the strip frame (Eqs. 2-3 corrected).

    N = U sin(phi) + v_n cos(phi) + x_cg phi_dot,  T = U cos(phi) - v_n sin(phi).
    Arguments broadcast against each other (typically (cases, N) with per-case columns).

    Args:
        sin_phi: sin(phi) of the twist phi [-].
        cos_phi: cos(phi) [-].
        inflow: v_n, wind normal to the wing plane [m/s].
        forward_speed: U [m/s].
        pitch_speed: x_cg phi_dot [m/s], the pitching velocity of the centre of gravity (the
            paper's pitch-rate term, Eq. 2).

    Returns:
        ``(N, T)`` [m/s].
    """
    normal = forward_speed * sin_phi + inflow * cos_phi + pitch_speed
    tangential = forward_speed * cos_phi - inflow * sin_phi
    return normal, tangential


def wind_speed(normal: FloatArray, tangential: FloatArray) -> FloatArray:
    """Relative wind speed V = sqrt(N^2 + T^2 + SPEED_FLOOR^2) [m/s].

    The floor (:data:`SPEED_FLOOR`, 1e-150 m/s) makes V > 0 everywhere, so loads divide by V
    without a branch:
    they are O(V^2), hence exactly 0 at a strip in still air (e.g. the root in hover).
    """
    return np.sqrt(normal * normal + tangential * tangential + _FLOOR_SQUARED)


def angle_of_attack(normal: ArrayLike, tangential: ArrayLike) -> FloatArray:
    """Effective angle of attack alpha = atan2(N, T) [rad], in (-pi, pi]."""
    return np.arctan2(normal, tangential)


def force_coefficients(
    alpha: ArrayLike, cl_max: ArrayLike, cd_max: ArrayLike
) -> tuple[FloatArray, FloatArray]:
    """Flat-plate section coefficients of paper Eq. 4.

    Args:
        alpha: Angle of attack [rad].
        cl_max: CL_max [-].
        cd_max: CD_max [-].

    Returns:
        ``(C_L, C_D)`` with C_L = CL_max sin(2 alpha), C_D = CD_max (1 - cos(2 alpha)) / 2.
    """
    a2 = 2.0 * np.asarray(alpha, dtype=float)
    return np.asarray(cl_max) * np.sin(a2), np.asarray(cd_max) * (1.0 - np.cos(a2)) / 2.0


def section_lift_drag(
    normal: FloatArray,
    tangential: FloatArray,
    lift_factor: FloatArray | float,
    drag_factor: FloatArray | float,
) -> tuple[FloatArray, FloatArray]:
    """Lift and drag per unit span from the wind components (Eq. 4 without trig).

    Args:
        normal: N [m/s].
        tangential: T [m/s].
        lift_factor: rho_air c CL_max [kg/m^2] (:class:`flapwing_sim.core.loads.StripConstants`).
        drag_factor: rho_air c CD_max / 2 [kg/m^2].

    Returns:
        ``(L', D')`` [N/m]: L' = (1/2) rho V^2 c C_L, D' = (1/2) rho V^2 c C_D.
    """
    return lift_factor * (normal * tangential), drag_factor * (normal * normal)
