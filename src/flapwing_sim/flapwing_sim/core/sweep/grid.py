"""Sweep grids: axes over a base case and the mapping of f_R and k_W to physical inputs."""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any, cast

import numpy as np
from numpy.typing import NDArray

from flapwing_sim.core.params import SPECS_BY_KEY, ModelParams
from flapwing_sim.errors import ParameterError

FloatArray = NDArray[np.float64]
Table = dict[str, NDArray[Any]]

DIMENSIONLESS_KEYS = ('f_R', 'k_W')

# Paper Table 3 inverted for the physical inputs (docs/model.md "Dimensionless groups").
MAPPING_DEFINITIONS: Mapping[str, str] = {
    'f_R': 'kinematics.frequency f = f_R U / (b Gamma); U = flight.forward_speed, '
    'b = 2 vehicle.half_span (full span), Gamma = stroke_up - stroke_down [rad]',
    'k_W': 'vehicle.torsional_stiffness GJ = k_W m f^2 S^1.5; m = rho_w S (both wings), '
    'S = area of both wings, f = the case frequency',
}

# Physical inputs always written to the table (dotted keys), besides any swept key.
INPUT_KEYS = (
    'kinematics.frequency',
    'vehicle.torsional_stiffness',
    'flight.forward_speed',
    'flight.air_density',
    'vehicle.half_span',
    'vehicle.root_chord',
    'vehicle.tip_chord',
    'vehicle.areal_density',
    'kinematics.stroke_up_deg',
    'kinematics.stroke_down_deg',
)


# ----------------------------------------------------------------------------------- grid
@dataclass(frozen=True, eq=False)
class Axis:
    """One axis of a sweep grid.

    Attributes:
        key: ``'f_R'``, ``'k_W'`` or a dotted numeric key of PARAM_SPECS.
        values: Axis values in the key's unit (dimensionless for f_R, k_W), shape (n,).
        log: Values are logarithmically spaced (optimum refinement and plots use log axes).
    """

    key: str
    values: FloatArray
    log: bool = False

    def __post_init__(self) -> None:
        values = np.asarray(self.values, dtype=float).reshape(-1)
        object.__setattr__(self, 'values', values)
        if values.size < 1 or not np.all(np.isfinite(values)):
            msg = f'sweep axis {self.key}: expected at least one finite value, got {values!r}'
            raise ParameterError(msg)
        if self.key in DIMENSIONLESS_KEYS:
            if np.any(values <= 0.0):
                msg = f'sweep axis {self.key}: values must be > 0, got min {values.min():g}'
                raise ParameterError(msg)
        else:
            spec = SPECS_BY_KEY.get(self.key)
            if spec is None or spec.type is str:
                valid = ', '.join(
                    [
                        *DIMENSIONLESS_KEYS,
                        *(s for s, v in SPECS_BY_KEY.items() if v.type is not str),
                    ]
                )
                msg = f'sweep axis {self.key!r} is invalid: expected one of {valid}'
                raise ParameterError(msg)
            if spec.type is int and not np.all(values == np.round(values)):
                msg = f'sweep axis {self.key}: integer parameter, got values {values.tolist()}'
                raise ParameterError(msg)
            for v in (values.min(), values.max()):
                spec.validate(int(v) if spec.type is int else float(v))
        if self.log and np.any(values <= 0.0):
            msg = f'sweep axis {self.key}: a log axis needs values > 0'
            raise ParameterError(msg)

    @classmethod
    def span(cls, key: str, start: float, stop: float, n: int, log: bool = False) -> Axis:
        """Evenly spaced axis (linear, or logarithmic with ``log``).

        Args:
            key: Axis key (see :class:`Axis`).
            start: First value.
            stop: Last value (included).
            n: Number of values, >= 1.
            log: Space the values evenly in log10.

        Raises:
            ParameterError: Invalid key, count or values.
        """
        if n < 1:
            msg = f'sweep axis {key}: number of points n = {n} is invalid: expected >= 1'
            raise ParameterError(msg)
        if log:
            if start <= 0.0 or stop <= 0.0:
                msg = f'sweep axis {key}: log spacing needs start, stop > 0, got {start}, {stop}'
                raise ParameterError(msg)
            values = np.logspace(math.log10(start), math.log10(stop), n)
            values[0], values[-1] = start, stop  # exact end points (logspace rounds)
        else:
            values = np.linspace(start, stop, n)
        return cls(key, values, log)

    @classmethod
    def parse(cls, text: str) -> Axis:
        """Parse ``KEY:start:stop:n[:log]`` (the ``--x``/``--y`` syntax).

        Args:
            text: e.g. ``'f_R:0.5:3:41'`` or ``'k_W:0.01:100:41:log'``.

        Raises:
            ParameterError: Malformed text or invalid values.
        """
        parts = [p.strip() for p in text.split(':')]
        if len(parts) not in (4, 5) or (len(parts) == 5 and parts[4] not in ('log', 'lin')):
            msg = f'sweep axis {text!r} is invalid: expected KEY:start:stop:n[:log]'
            raise ParameterError(msg)
        try:
            start, stop = float(parts[1]), float(parts[2])
            n = int(parts[3])
        except ValueError:
            msg = f'sweep axis {text!r} is invalid: start, stop must be numbers and n an integer'
            raise ParameterError(msg) from None
        return cls.span(parts[0], start, stop, n, log=len(parts) == 5 and parts[4] == 'log')

    @property
    def size(self) -> int:
        """Number of values."""
        return int(self.values.size)

    @property
    def unit(self) -> str:
        """Unit of the values (``'-'`` for dimensionless)."""
        return '-' if self.key in DIMENSIONLESS_KEYS else SPECS_BY_KEY[self.key].unit

    @property
    def label(self) -> str:
        """Plot label, e.g. ``'f_R [-]'``."""
        return f'{self.key} [{self.unit}]'

    def describe(self) -> dict[str, Any]:
        """JSON-ready description."""
        return {
            'key': self.key,
            'start': float(self.values[0]),
            'stop': float(self.values[-1]),
            'n': self.size,
            'log': self.log,
            'unit': self.unit,
            'values': self.values.tolist(),
        }


def default_axes() -> tuple[Axis, Axis]:
    """Default plane of paper Figs. 18-19: f_R 0.5..3 (41, linear) x k_W 0.01..100 (41, log).

    For the reference vehicle (U = 4 m/s, b = 1 m, Gamma = 60 deg) f_R 0.5..3 is f = 1.9..11.5
    Hz, covering the bench range 2-8 Hz of Fig. 8 and Table 1's 0-10 Hz; k_W 0.01..100 goes
    from a membrane-soft wing (over-feathering) to a practically rigid one (reference:
    k_W = 0.068 at 5 Hz).
    """
    return Axis.span('f_R', 0.5, 3.0, 41), Axis.span('k_W', 0.01, 100.0, 41, log=True)


@dataclass(frozen=True, eq=False)
class SweepGrid:
    """Two axes over a base case; case (ix, iy) has flat index ``ix * ny + iy``.

    Attributes:
        x: First axis (rows of the grid; one optimum per x value).
        y: Second axis (the optimum is searched along it).
        base: Parameters every case starts from.

    Raises:
        ParameterError: Same key twice, or f_R together with kinematics.frequency, or k_W
            together with vehicle.torsional_stiffness.
    """

    x: Axis
    y: Axis
    base: ModelParams = field(default_factory=ModelParams)

    def __post_init__(self) -> None:
        keys = {self.x.key, self.y.key}
        if len(keys) < 2:
            msg = f'sweep axes must differ, got {self.x.key} twice'
            raise ParameterError(msg)
        for dimless, physical in (
            ('f_R', 'kinematics.frequency'),
            ('k_W', 'vehicle.torsional_stiffness'),
        ):
            if {dimless, physical} <= keys:
                msg = f'sweep axes {dimless} and {physical} set the same input; choose one'
                raise ParameterError(msg)

    @property
    def shape(self) -> tuple[int, int]:
        """(nx, ny)."""
        return self.x.size, self.y.size

    @property
    def size(self) -> int:
        """Number of cases."""
        return self.x.size * self.y.size

    @property
    def axes(self) -> tuple[Axis, Axis]:
        """(x, y)."""
        return self.x, self.y

    def requested(self) -> dict[str, FloatArray]:
        """Requested axis values per case, ``{axis key: (size,)}`` in flat order."""
        xs, ys = np.meshgrid(self.x.values, self.y.values, indexing='ij')
        return {self.x.key: xs.reshape(-1), self.y.key: ys.reshape(-1)}

    def case(self, index: int) -> ModelParams:
        """Parameters of the case with flat index ``index``.

        Raises:
            ParameterError: A mapped input is undefined (f_R with U = 0 or Gamma = 0, k_W with
                f = 0) or out of its valid range.
        """
        ix, iy = divmod(index, self.y.size)
        values = {self.x.key: float(self.x.values[ix]), self.y.key: float(self.y.values[iy])}
        return _case_from(self.base, values)

    def cases(self) -> list[ModelParams]:
        """Parameters of every case in flat order."""
        return [self.case(i) for i in range(self.size)]

    def describe(self) -> dict[str, Any]:
        """JSON-ready description (axes and the base parameters)."""
        return {
            'x': self.x.describe(),
            'y': self.y.describe(),
            'shape': list(self.shape),
            'base': self.base.to_flat(),
        }


def _case_from(base: ModelParams, values: Mapping[str, float]) -> ModelParams:
    """Apply dotted keys, then f_R, then k_W (module docstring) to ``base``."""
    dotted: dict[str, object] = {}
    for key, value in values.items():
        if key not in DIMENSIONLESS_KEYS:
            spec = SPECS_BY_KEY[key]
            dotted[key] = round(value) if spec.type is int else value  # Axis checked: integral
    p = base.with_values(dotted) if dotted else base
    # f and GJ are applied in one with_values (a sweep builds every case); f is validated
    # first, so an invalid f gives the error it gave when applied on its own.
    mapped: dict[str, object] = {}
    if 'f_R' in values:
        u = p.flight.forward_speed
        course = p.kinematics.course
        if u <= 0.0 or course <= 0.0:
            msg = (
                f'sweep axis f_R = {values["f_R"]:g} is undefined for flight.forward_speed = '
                f'{u:g} m/s and stroke course {math.degrees(course):g} deg: both must be > 0'
            )
            raise ParameterError(msg)
        f = values['f_R'] * u / (p.vehicle.span * course)
        f = float(SPECS_BY_KEY['kinematics.frequency'].validate(f))
        mapped['kinematics.frequency'] = f
    if 'k_W' in values:
        f = cast('float', mapped.get('kinematics.frequency', p.kinematics.frequency))
        if f <= 0.0:
            msg = f'sweep axis k_W = {values["k_W"]:g} is undefined for kinematics.frequency = 0'
            raise ParameterError(msg)
        v = p.vehicle
        gj = values['k_W'] * v.wing_mass * f * f * v.wing_area**1.5
        mapped['vehicle.torsional_stiffness'] = gj
    return p.with_values(mapped) if mapped else p


def reduced_frequency(p: ModelParams) -> float:
    """f_R = f b Gamma / U of a case (NaN for U = 0), paper Table 3."""
    u = p.flight.forward_speed
    if u <= 0.0:
        return math.nan
    return p.kinematics.frequency * p.vehicle.span * p.kinematics.course / u


def stiffness_parameter(p: ModelParams) -> float:
    """k_W = GJ / (m f^2 S^1.5) of a case (NaN for f = 0), paper Table 3."""
    f = p.kinematics.frequency
    if f <= 0.0:
        return math.nan
    v = p.vehicle
    return v.torsional_stiffness / (v.wing_mass * f * f * v.wing_area**1.5)
