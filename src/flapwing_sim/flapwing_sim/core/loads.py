"""Strip loads: the twisting moment that drives the torsion PDE, and hinge loads and power.

Paper Eqs. 8-13 as corrected in docs/model.md "Torsion PDE" and "Loads and power per wing".
With L' = rho c CL_max N T and D' = (rho c CD_max / 2) N^2 (:mod:`flapwing_sim.core.aero`),
beta = alpha - phi, and the body-frame wind V cos(beta) = U + x_cg phi_t sin(phi),
V sin(beta) = v_n + x_cg phi_t cos(phi):

    tau     = m' x_cg y gamma_ddot cos(phi) - x_ac (L' T + D' N)/V          (PDE forcing)
    dF_X/dy = L' sin(beta) - D' cos(beta) - m' x_cg (phi_tt sin(phi) + phi_t^2 cos(phi))
    n'      = L' cos(beta) + D' sin(beta) - m' y gamma_ddot
              + m' x_cg (phi_tt cos(phi) - phi_t^2 sin(phi))
    dF_Z/dy = m' y gamma_dot^2 sin(gamma) + n' cos(gamma)
    M_hinge = int n' y dy,    P = -gamma_dot M_hinge.

(L' T + D' N)/V = (1/2) rho V^2 c C_N is the normal force per span. Vehicle totals are
:data:`WINGS` = 2 wings: thrust, lift, hinge moment and power double (lateral forces cancel).
All functions broadcast over leading axes (e.g. (samples, cases, N)).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

import numpy as np
from numpy.typing import NDArray

from flapwing_sim.core.aero import section_lift_drag
from flapwing_sim.core.span import SpanGrid

__all__ = [
    'WINGS',
    'SectionLoads',
    'StripConstants',
    'WingLoads',
    'aero_section_forces',
    'inertial_section_forces',
    'section_loads',
    'strip_constants',
    'twisting_moment',
    'wing_loads',
]

FloatArray = NDArray[np.float64]

WINGS = 2  # model.md: vehicle totals are two mirror-image wings


@dataclass(frozen=True, eq=False)
class StripConstants:
    """Per-strip factors that do not change while stepping.

    Per-case factors have shape (cases, N); geometric ones (N,).

    Attributes:
        lift_factor: rho_air c CL_max [kg/m^2]: L' = lift_factor N T.
        drag_factor: rho_air c CD_max / 2 [kg/m^2]: D' = drag_factor N^2.
        arm_lift: x_ac lift_factor [kg/m].
        arm_drag: x_ac drag_factor [kg/m].
        inertial_drive: m' x_cg y [kg]: times gamma_ddot gives the inertial twisting moment per
            span [N].
        first_moment: m' x_cg [kg]: chordwise static moment per span.
        span_mass_moment: m' y [kg]: flap-inertia factor per span.
        x_cg: x_cg [m].
        y: Span stations [m].
        weights: Quadrature weights of the grid [m].
    """

    lift_factor: FloatArray
    drag_factor: FloatArray
    arm_lift: FloatArray
    arm_drag: FloatArray
    inertial_drive: FloatArray
    first_moment: FloatArray
    span_mass_moment: FloatArray
    x_cg: FloatArray
    y: FloatArray
    weights: FloatArray


def strip_constants(
    grid: SpanGrid,
    air_density: FloatArray | float,
    cl_max: FloatArray | float,
    cd_max: FloatArray | float,
) -> StripConstants:
    """Strip factors for one grid and per-case aerodynamic data.

    Args:
        grid: Span discretisation.
        air_density: rho_air [kg/m^3], scalar or shape (cases, 1).
        cl_max: CL_max [-], scalar or shape (cases, 1).
        cd_max: CD_max [-], scalar or shape (cases, 1).

    Returns:
        The constants (per-case arrays of shape (cases, N), or (N,) for scalar inputs).
    """
    rho_c = np.asarray(air_density, dtype=float) * grid.chord
    lift = rho_c * np.asarray(cl_max, dtype=float)
    drag = rho_c * (np.asarray(cd_max, dtype=float) / 2.0)
    m = grid.mass_per_span
    return StripConstants(
        lift_factor=lift,
        drag_factor=drag,
        arm_lift=grid.x_ac * lift,
        arm_drag=grid.x_ac * drag,
        inertial_drive=m * grid.x_cg * grid.y,
        first_moment=m * grid.x_cg,
        span_mass_moment=m * grid.y,
        x_cg=np.asarray(grid.x_cg),
        y=np.asarray(grid.y),
        weights=np.asarray(grid.weights),
    )


def twisting_moment(
    cos_phi: FloatArray,
    normal: FloatArray,
    tangential: FloatArray,
    speed: FloatArray,
    drive: FloatArray,
    arm_lift: FloatArray,
    arm_drag: FloatArray,
) -> FloatArray:
    """Applied twisting moment per unit span about the leading edge (Eq. 8, weight neglected).

    tau = m' x_cg y gamma_ddot cos(phi) - x_ac (1/2) rho V^2 c C_N, with
    (1/2) rho V^2 c C_N = N (rho c CL_max T^2 + (rho c CD_max/2) N^2) / V.

    Args:
        cos_phi: cos(phi).
        normal: N [m/s].
        tangential: T [m/s].
        speed: V [m/s] (floored, :func:`~flapwing_sim.core.aero.wind_speed`).
        drive: m' x_cg y gamma_ddot [N], i.e. ``StripConstants.inertial_drive * gamma_ddot``.
        arm_lift: ``StripConstants.arm_lift``.
        arm_drag: ``StripConstants.arm_drag``.

    Returns:
        tau [N m / m].
    """
    aero = normal * (arm_lift * (tangential * tangential) + arm_drag * (normal * normal))
    return drive * cos_phi - aero / speed


def aero_section_forces(
    sin_phi: FloatArray,
    cos_phi: FloatArray,
    normal: FloatArray,
    tangential: FloatArray,
    speed: FloatArray,
    inflow: FloatArray,
    pitch_speed: FloatArray,
    forward_speed: FloatArray | float,
    strips: StripConstants,
) -> tuple[FloatArray, FloatArray]:
    """Aerodynamic force per span along the body axis and normal to the wing plane.

    Args:
        sin_phi: sin(phi).
        cos_phi: cos(phi).
        normal: N [m/s].
        tangential: T [m/s].
        speed: V [m/s] (floored).
        inflow: v_n [m/s].
        pitch_speed: x_cg phi_t [m/s].
        forward_speed: U [m/s].
        strips: Strip constants.

    Returns:
        ``(L' sin(beta) - D' cos(beta), L' cos(beta) + D' sin(beta))`` [N/m].
    """
    lift, drag = section_lift_drag(normal, tangential, strips.lift_factor, strips.drag_factor)
    s_b = inflow + pitch_speed * cos_phi  # V sin(beta)
    c_b = forward_speed + pitch_speed * sin_phi  # V cos(beta)
    return (lift * s_b - drag * c_b) / speed, (lift * c_b + drag * s_b) / speed


def inertial_section_forces(
    sin_phi: FloatArray,
    cos_phi: FloatArray,
    phi_rate: FloatArray,
    phi_acc: FloatArray,
    first_moment: FloatArray,
) -> tuple[FloatArray, FloatArray]:
    """Inertial forces per span of the chordwise mass offset (twist motion only).

    Args:
        sin_phi: sin(phi).
        cos_phi: cos(phi).
        phi_rate: phi_t [rad/s].
        phi_acc: phi_tt [rad/s^2].
        first_moment: m' x_cg [kg].

    Returns:
        ``(thrust, normal)`` [N/m]: the thrust part -m' x_cg (phi_tt sin phi + phi_t^2 cos phi)
        (an exact time derivative, zero cycle mean) and the twist part of n',
        m' x_cg (phi_tt cos phi - phi_t^2 sin phi).
    """
    rate2 = phi_rate * phi_rate
    thrust = -first_moment * (phi_acc * sin_phi + rate2 * cos_phi)
    normal = first_moment * (phi_acc * cos_phi - rate2 * sin_phi)
    return thrust, normal


class WingLoads(NamedTuple):
    """Vehicle-total loads (both wings).

    Attributes:
        thrust: F_X [N], positive forward.
        thrust_inertial: Inertial part of F_X [N] (zero cycle mean).
        lift: F_Z [N], positive up.
        hinge_moment: Sum over both wings of int n' y dy [N m]: the moment the mechanism
            balances, so it delivers P = -gamma_dot hinge_moment.
        power: Mechanical power delivered by the mechanism to both wings [W].
    """

    thrust: FloatArray
    thrust_inertial: FloatArray
    lift: FloatArray
    hinge_moment: FloatArray
    power: FloatArray


def wing_loads(
    thrust_aero: FloatArray,
    normal_aero: FloatArray,
    thrust_inertial: FloatArray,
    normal_inertial: FloatArray,
    flap_angle: FloatArray,
    flap_rate: FloatArray,
    flap_acc: FloatArray,
    strips: StripConstants,
) -> WingLoads:
    """Integrate strip loads over the span and double for two wings (Eqs. 11-13 corrected).

    The flap-inertia terms of n' (-m' y gamma_ddot) and dF_Z (m' y gamma_dot^2 sin gamma) are
    integrated with the same quadrature, factored out of the sum.

    Args:
        thrust_aero: Aerodynamic dF_X/dy [N/m], shape (..., N).
        normal_aero: Aerodynamic part of n' [N/m], (..., N).
        thrust_inertial: Inertial dF_X/dy [N/m], (..., N).
        normal_inertial: Twist-inertia part of n' [N/m], (..., N).
        flap_angle: gamma [rad], shape (...).
        flap_rate: gamma_dot [rad/s], (...).
        flap_acc: gamma_ddot [rad/s^2], (...).
        strips: Strip constants.

    Returns:
        Vehicle totals, each of shape (...).
    """
    w = WINGS * strips.weights
    wy = w * strips.y
    mass_moment = float(w @ strips.span_mass_moment)  # 2 int m' y dy
    mass_inertia = float(wy @ strips.span_mass_moment)  # 2 int m' y^2 dy
    normal = normal_aero + normal_inertial
    f_normal = normal @ w - mass_moment * flap_acc
    hinge = normal @ wy - mass_inertia * flap_acc
    inertial = thrust_inertial @ w
    return WingLoads(
        thrust=thrust_aero @ w + inertial,
        thrust_inertial=inertial,
        lift=(mass_moment * flap_rate * flap_rate) * np.sin(flap_angle)
        + f_normal * np.cos(flap_angle),
        hinge_moment=hinge,
        power=-flap_rate * hinge,
    )


class SectionLoads(NamedTuple):
    """Loads per unit span of one wing (for spanwise plots and checks).

    Attributes:
        thrust: dF_X/dy [N/m].
        thrust_inertial: Inertial part of dF_X/dy [N/m].
        normal: n' [N/m].
        lift: dF_Z/dy [N/m].
    """

    thrust: FloatArray
    thrust_inertial: FloatArray
    normal: FloatArray
    lift: FloatArray


def section_loads(
    thrust_aero: FloatArray,
    normal_aero: FloatArray,
    thrust_inertial: FloatArray,
    normal_inertial: FloatArray,
    flap_angle: FloatArray,
    flap_rate: FloatArray,
    flap_acc: FloatArray,
    strips: StripConstants,
) -> SectionLoads:
    """Assemble the per-span loads of Eqs. 9-10 (corrected) of one wing.

    Args:
        thrust_aero: From :func:`aero_section_forces`, shape (..., N).
        normal_aero: From :func:`aero_section_forces`.
        thrust_inertial: From :func:`inertial_section_forces`.
        normal_inertial: From :func:`inertial_section_forces`.
        flap_angle: gamma [rad], shape (..., 1) to broadcast over the span.
        flap_rate: gamma_dot [rad/s], (..., 1).
        flap_acc: gamma_ddot [rad/s^2], (..., 1).
        strips: Strip constants.

    Returns:
        Section loads, shape (..., N).
    """
    normal = normal_aero + normal_inertial - strips.span_mass_moment * flap_acc
    lift = strips.span_mass_moment * (
        flap_rate * flap_rate * np.sin(flap_angle)
    ) + normal * np.cos(flap_angle)
    return SectionLoads(thrust_aero + thrust_inertial, thrust_inertial, normal, lift)
