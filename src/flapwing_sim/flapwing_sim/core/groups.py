"""Dimensionless groups of paper Table 3, with the definitions this project uses.

Stated once here and quoted by every output that carries them (docs/model.md "Dimensionless
groups"):

* C_F   = mean(F_X) / (rho_air U_ref^2 S)       thrust coefficient
* eta_P = mean(F_X) U_ref / mean(P)             propulsive efficiency
* f_R   = f b Gamma / U_ref                     reduced frequency (Gamma in rad, as Table 3)
* k_W   = GJ / (m f^2 S^(3/2))                  wing stiffness (aeroelastic) parameter

S and m are for both wings (S = 0.14 m^2 and m = rho_w S = 28 g for the reference vehicle),
b is the full span, U_ref is the forward speed U, F_X and P are vehicle totals.

A group whose denominator vanishes is undefined, not infinite: it is NaN and its name is listed
in ``undefined`` (U_ref = 0 undefines C_F, eta_P and f_R; f = 0 undefines k_W; a mean power
<= 0, i.e. a mechanism doing no net work, undefines eta_P).
"""

from __future__ import annotations

import functools
import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np
from numpy.typing import ArrayLike, NDArray

from flapwing_sim.core.params import ModelParams

__all__ = [
    'GROUP_DEFINITIONS',
    'GroupConstants',
    'GroupValues',
    'dimensionless_groups',
    'undefined_groups',
]

FloatArray = NDArray[np.float64]

GROUP_DEFINITIONS: Mapping[str, str] = {
    'thrust_coefficient': 'C_F = mean(F_X)/(rho_air U_ref^2 S); S = area of both wings, '
    'U_ref = forward speed',
    'propulsive_efficiency': 'eta_P = mean(F_X) U_ref / mean(P); P = mechanical power into '
    'both wings',
    'reduced_frequency': 'f_R = f b Gamma / U_ref; b = full span, Gamma = stroke course [rad]',
    'stiffness_parameter': 'k_W = GJ/(m f^2 S^1.5); m = mass of both wings, S = their area',
}


@dataclass(frozen=True)
class GroupConstants:
    """Case data the groups need (scalars or arrays over cases).

    Attributes:
        air_density: rho_air [kg/m^3].
        reference_speed: U_ref = forward speed [m/s].
        wing_area: S, both wings [m^2].
        wing_mass: m, both wings [kg].
        span: b, full span [m].
        course: Gamma, stroke course [rad].
        stiffness: GJ [N m^2].
    """

    air_density: FloatArray
    reference_speed: FloatArray
    wing_area: FloatArray
    wing_mass: FloatArray
    span: FloatArray
    course: FloatArray
    stiffness: FloatArray

    @classmethod
    @functools.lru_cache(maxsize=256)
    def for_case(cls, params: ModelParams) -> GroupConstants:
        """Constants of one case as 0-d arrays (cached: parameters are immutable)."""
        return cls.from_params(params)

    @classmethod
    def from_params(cls, cases: ModelParams | list[ModelParams]) -> GroupConstants:
        """Constants of one case (scalars as 0-d arrays) or of a list of cases (arrays)."""
        many = isinstance(cases, list)
        items = cases if isinstance(cases, list) else [cases]

        def arr(values: list[float]) -> FloatArray:
            a = np.asarray(values, dtype=float)
            return a if many else a.reshape(())

        return cls(
            air_density=arr([p.flight.air_density for p in items]),
            reference_speed=arr([p.flight.forward_speed for p in items]),
            wing_area=arr([p.vehicle.wing_area for p in items]),
            wing_mass=arr([p.vehicle.wing_mass for p in items]),
            span=arr([p.vehicle.span for p in items]),
            course=arr([p.kinematics.course for p in items]),
            stiffness=arr([p.vehicle.torsional_stiffness for p in items]),
        )


class GroupValues(NamedTuple):
    """Values of the four groups (NaN where undefined)."""

    thrust_coefficient: FloatArray
    propulsive_efficiency: FloatArray
    reduced_frequency: FloatArray
    stiffness_parameter: FloatArray


def _ratio(num: ArrayLike, den: ArrayLike, ok: ArrayLike) -> FloatArray:
    num_a, den_a, ok_a = np.broadcast_arrays(
        np.asarray(num, dtype=float), np.asarray(den, dtype=float), np.asarray(ok, dtype=bool)
    )
    out = np.full(num_a.shape, np.nan)
    np.divide(num_a, den_a, out=out, where=ok_a)
    return out


def dimensionless_groups(
    mean_thrust: ArrayLike, mean_power: ArrayLike, frequency: ArrayLike, consts: GroupConstants
) -> GroupValues:
    """Table 3 groups from cycle means.

    Args:
        mean_thrust: Cycle-mean thrust of both wings [N].
        mean_power: Cycle-mean mechanical power into both wings [W].
        frequency: Flapping frequency f [Hz].
        consts: Case constants.

    Returns:
        The four groups; NaN where a denominator vanishes (see :func:`undefined_groups`).
    """
    if np.ndim(mean_thrust) == 0 and np.ndim(consts.reference_speed) == 0:
        return _scalar_groups(
            float(np.asarray(mean_thrust)),
            float(np.asarray(mean_power)),
            float(np.asarray(frequency)),
            consts,
        )
    u = consts.reference_speed
    f = np.asarray(frequency, dtype=float)
    p = np.asarray(mean_power, dtype=float)
    fx = np.asarray(mean_thrust, dtype=float)
    q = consts.air_density * u * u * consts.wing_area
    return GroupValues(
        thrust_coefficient=_ratio(fx, q, q > 0.0),
        propulsive_efficiency=_ratio(fx * u, p, (u > 0.0) & (p > 0.0)),
        reduced_frequency=_ratio(f * consts.span * consts.course, u, u > 0.0),
        stiffness_parameter=_ratio(
            consts.stiffness, consts.wing_mass * f * f * consts.wing_area**1.5, f > 0.0
        ),
    )


def _scalar_groups(fx: float, p: float, f: float, c: GroupConstants) -> GroupValues:
    """Same as :func:`dimensionless_groups` for one case, in plain floats."""
    u = float(c.reference_speed)
    q = float(c.air_density) * u * u * float(c.wing_area)
    nan = math.nan
    k_den = float(c.wing_mass) * f * f * float(c.wing_area) ** 1.5
    return GroupValues(
        thrust_coefficient=np.asarray(fx / q if q > 0.0 else nan),
        propulsive_efficiency=np.asarray(fx * u / p if u > 0.0 and p > 0.0 else nan),
        reduced_frequency=np.asarray(f * float(c.span) * float(c.course) / u if u > 0.0 else nan),
        stiffness_parameter=np.asarray(float(c.stiffness) / k_den if f > 0.0 else nan),
    )


def undefined_groups(values: GroupValues) -> tuple[str, ...]:
    """Names of the groups that are undefined (NaN) for a single case."""
    return tuple(
        name
        for name, value in zip(GroupValues._fields, values, strict=True)
        if not np.isfinite(value)
    )
