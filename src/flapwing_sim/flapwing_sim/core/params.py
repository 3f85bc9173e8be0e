"""Model parameters: one table of specifications drives defaults, validation, YAML and ROS.

Every parameter has a dotted key ``group.name`` (e.g. ``kinematics.frequency``). The table
:data:`PARAM_SPECS` is the single source of truth: the group dataclasses take their defaults
from it, :meth:`ParamSpec.validate` checks every value against it, :func:`load_params` parses
YAML and ``KEY=VALUE`` overrides with it, and the simulator node declares its ROS parameters
from it (same dotted names, descriptions, units and ranges).

Defaults are the paper's reference vehicle (Pourtakdoust & Aliabadi 2012, Tables 1-2; see
``config/reference_vehicle.yaml`` and docs/model.md). Inside the code everything is SI; the
only degree-valued keys end in ``_deg``.
"""

from __future__ import annotations

import dataclasses
import difflib
import math
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal, TypeAlias

from flapwing_sim.errors import ParameterError

__all__ = [
    'PARAM_SPECS',
    'SPECS_BY_KEY',
    'AeroParams',
    'FlightParams',
    'KinematicsParams',
    'ModelParams',
    'NumericsParams',
    'ParamSpec',
    'VehicleParams',
    'find_config',
    'load_params',
    'parse_override',
]

Value: TypeAlias = float | int | str


@dataclass(frozen=True)
class ParamSpec:
    """Specification of one model parameter.

    Attributes:
        key: Dotted key ``group.name``.
        type: Python type of the value: ``float``, ``int`` or ``str``.
        default: Default value (the paper's reference vehicle).
        unit: SI unit (``'-'`` when dimensionless; ``'deg'`` only for ``*_deg`` keys).
        description: One-line description with its source.
        min: Inclusive lower bound for numbers, or None.
        max: Inclusive upper bound for numbers, or None.
        choices: Allowed values for strings, or None.
    """

    key: str
    type: type
    default: Value
    unit: str
    description: str
    min: float | None = None
    max: float | None = None
    choices: tuple[str, ...] | None = None

    @property
    def group(self) -> str:
        """Group name (the part before the dot)."""
        return self.key.split('.', 1)[0]

    @property
    def name(self) -> str:
        """Field name inside the group (the part after the dot)."""
        return self.key.split('.', 1)[1]

    def range_text(self) -> str:
        """Human-readable valid range or choices, e.g. ``[0, 200] Hz``."""
        if self.choices is not None:
            return 'one of ' + ', '.join(repr(c) for c in self.choices)
        unit = '' if self.unit == '-' else f' {self.unit}'
        return f'{self.type.__name__} in [{_fmt(self.min)}, {_fmt(self.max)}]{unit}'

    def validate(self, value: object) -> Value:
        """Check a typed value and return it coerced to :attr:`type`.

        Args:
            value: Candidate value (ints are accepted for float parameters).

        Returns:
            The value as ``float``, ``int`` or ``str``.

        Raises:
            ParameterError: Wrong type, not finite, out of range or not a valid choice.
        """
        if self.type is str:
            if not isinstance(value, str) or (
                self.choices is not None and value not in self.choices
            ):
                raise ParameterError(self._message(value))
            return value
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise ParameterError(self._message(value))
        if self.type is int:
            if isinstance(value, float):
                if not value.is_integer():
                    raise ParameterError(self._message(value))
                value = int(value)
            number: float | int = int(value)
        else:
            number = float(value)
            if not math.isfinite(number):
                raise ParameterError(self._message(value))
        if (self.min is not None and number < self.min) or (
            self.max is not None and number > self.max
        ):
            raise ParameterError(self._message(value))
        return number

    def parse(self, text: str) -> Value:
        """Parse a string (``--set`` value, ROS string, quoted YAML) and validate it.

        Args:
            text: Value as text, e.g. ``'6'`` or ``'tapered'``.

        Returns:
            The validated, typed value.

        Raises:
            ParameterError: The text does not parse or the value is invalid.
        """
        text = text.strip()
        if self.type is str:
            return self.validate(text)
        try:
            number = float(text)
        except ValueError:
            raise ParameterError(self._message(text)) from None
        if self.type is int and number.is_integer():
            return self.validate(int(number))
        return self.validate(number)

    def _message(self, value: object) -> str:
        return f'parameter {self.key} = {value!r} is invalid: expected {self.range_text()}'


def _fmt(bound: float | None) -> str:
    if bound is None:
        return '-inf'
    return f'{bound:g}'


# The table. Sources: paper Tables 1-2 and docs/model.md (section named per entry).
PARAM_SPECS: tuple[ParamSpec, ...] = (
    # --- vehicle (Tables 1-2; model.md "Strip geometry and mass") ---
    ParamSpec('vehicle.half_span', float, 0.5, 'm',
              'Wing half span b/2 (Table 2: 50 cm)', 1e-3, 10.0),
    ParamSpec('vehicle.root_chord', float, 0.20, 'm',
              'Root chord (Table 2: 20 cm)', 1e-4, 10.0),
    ParamSpec('vehicle.tip_chord', float, 0.08, 'm',
              'Tip chord of the linear taper (mean chord 14 cm, Tables 1-2)', 1e-4, 10.0),
    ParamSpec('vehicle.planform', str, 'tapered', '-',
              'Chord distribution: tapered (root->tip linear) or constant (root chord)',
              choices=('tapered', 'constant')),
    ParamSpec('vehicle.areal_density', float, 0.2, 'kg/m^2',
              'Wing areal density rho_w; m\' = rho_w c, I_Y = rho_w c^3/3 (Table 1)', 1e-6, 1e3),
    ParamSpec('vehicle.torsional_stiffness', float, 0.0025, 'N m^2',
              'Torsional stiffness GJ of the wing about the leading edge (Table 1: 25 N cm^2)',
              1e-9, 1e6),
    ParamSpec('vehicle.cg_fraction', float, 0.5, '-',
              'Section centre of gravity aft of the leading edge, x_cg/c (Table 1)', 0.0, 1.0),
    ParamSpec('vehicle.ac_fraction', float, 0.25, '-',
              'Aerodynamic centre aft of the leading edge, x_ac/c (Eq. 8)', 0.0, 1.0),
    ParamSpec('vehicle.friction_power', float, 0.0, 'W',
              'Constant frictional power of the mechanism, for the input-power estimate '
              '(paper Section 6: 4.8 W on its vehicle)', 0.0, 1e4),
    ParamSpec('vehicle.mechanism_efficiency', float, 1.0, '-',
              'Mechanism efficiency for the input-power estimate (Section 4)', 1e-3, 1.0),
    # --- aero (Eq. 4) ---
    ParamSpec('aero.cl_max', float, 1.2, '-',
              'CL_max of C_L = CL_max sin(2 alpha) (Eq. 4, Table 1)', 0.0, 10.0),
    ParamSpec('aero.cd_max', float, 2.0, '-',
              'CD_max of C_D = CD_max (1 - cos 2 alpha)/2 (Eq. 4, Table 1)', 0.0, 10.0),
    # --- kinematics (Eqs. 5-6) ---
    ParamSpec('kinematics.profile', str, 'harmonic', '-',
              'Flap-angle profile: harmonic (Eq. 5, integrated phase)', choices=('harmonic',)),
    ParamSpec('kinematics.frequency', float, 5.0, 'Hz',
              'Flapping frequency f (Table 2: 5 Hz)', 0.0, 200.0),
    ParamSpec('kinematics.stroke_up_deg', float, 30.0, 'deg',
              'Highest upstroke angle gamma_up (Table 1: 30 deg)', -90.0, 90.0),
    ParamSpec('kinematics.stroke_down_deg', float, -30.0, 'deg',
              'Lowest downstroke angle gamma_down, signed (Table 1: 30 deg below)', -90.0, 90.0),
    ParamSpec('kinematics.initial_tip_twist_deg', float, 0.0, 'deg',
              'phi_max of the initial twist phi(y, 0) = (2y/b) phi_max (Eq. 15)', -90.0, 90.0),
    # --- flight ---
    ParamSpec('flight.forward_speed', float, 4.0, 'm/s',
              'Forward speed U (Table 1: 2-8 m/s; the bench value was tuned, Section 7)',
              0.0, 200.0),
    ParamSpec('flight.descent_speed', float, 0.0, 'm/s',
              'Vehicle descent speed w, positive down (Eq. 2)', -100.0, 100.0),
    ParamSpec('flight.air_density', float, 1.2, 'kg/m^3',
              'Air density rho_air (Table 1)', 0.0, 100.0),
    # --- numerics (model.md "Torsion PDE"; defaults chosen by the convergence study) ---
    ParamSpec('numerics.span_nodes', int, 9, '-',
              'Spanwise nodes including root and tip', 3, 129),
    ParamSpec('numerics.span_scheme', str, 'gll', '-',
              'Spanwise discretisation: gll (spectral Gauss-Lobatto-Legendre) or uniform '
              '(second-order finite differences)', choices=('gll', 'uniform')),
    ParamSpec('numerics.steps_per_cycle', int, 32, '-',
              'Time steps per flapping cycle (raised automatically where the explicit '
              'aerodynamic terms need it)', 8, 1_000_000),
    ParamSpec('numerics.max_cycles', int, 200, '-',
              'Cycles after which a run stops even if not settled', 1, 1_000_000),
    ParamSpec('numerics.min_cycles', int, 3, '-',
              'Cycles always run before settling is accepted', 1, 1_000_000),
    ParamSpec('numerics.settle_tolerance', float, 1e-3, '-',
              'Settled when cycle-to-cycle changes of mean thrust, mean power and tip-twist '
              'amplitude are below tol*(|value| + amplitude of the signal)', 1e-12, 1.0),
    ParamSpec('numerics.settle_cycles', int, 3, '-',
              'Consecutive cycle-to-cycle comparisons that must meet settle_tolerance',
              1, 1000),
    ParamSpec('numerics.still_period', float, 1.0, 's',
              'Cycle length used for stepping and metrics when the frequency is 0', 1e-3, 1e3),
)  # fmt: skip

SPECS_BY_KEY: dict[str, ParamSpec] = {spec.key: spec for spec in PARAM_SPECS}


def _default(key: str) -> Any:
    return field(default=SPECS_BY_KEY[key].default)


class _Group:
    """Mixin validating every field of a frozen group dataclass against PARAM_SPECS."""

    _GROUP = ''

    def __post_init__(self) -> None:
        for f in dataclasses.fields(self):  # type: ignore[arg-type]
            spec = SPECS_BY_KEY[f'{self._GROUP}.{f.name}']
            object.__setattr__(self, f.name, spec.validate(getattr(self, f.name)))


@dataclass(frozen=True)
class VehicleParams(_Group):
    """Wing geometry, mass and stiffness (SI). See :data:`PARAM_SPECS` for units and ranges."""

    _GROUP = 'vehicle'
    half_span: float = _default('vehicle.half_span')
    root_chord: float = _default('vehicle.root_chord')
    tip_chord: float = _default('vehicle.tip_chord')
    planform: Literal['tapered', 'constant'] = _default('vehicle.planform')
    areal_density: float = _default('vehicle.areal_density')
    torsional_stiffness: float = _default('vehicle.torsional_stiffness')
    cg_fraction: float = _default('vehicle.cg_fraction')
    ac_fraction: float = _default('vehicle.ac_fraction')
    friction_power: float = _default('vehicle.friction_power')
    mechanism_efficiency: float = _default('vehicle.mechanism_efficiency')

    @property
    def tip_chord_effective(self) -> float:
        """Tip chord actually used [m]: the root chord for a constant planform."""
        return self.root_chord if self.planform == 'constant' else self.tip_chord

    @property
    def wing_area(self) -> float:
        """Area of both wings S [m^2] (Table 3 convention: S = 0.14 m^2 for the reference)."""
        return self.half_span * (self.root_chord + self.tip_chord_effective)

    @property
    def wing_mass(self) -> float:
        """Mass of both wings m = rho_w S [kg] (Table 1: 28 g)."""
        return self.areal_density * self.wing_area

    @property
    def span(self) -> float:
        """Full span b [m]."""
        return 2.0 * self.half_span


@dataclass(frozen=True)
class AeroParams(_Group):
    """Quasi-steady flat-plate coefficients of paper Eq. 4."""

    _GROUP = 'aero'
    cl_max: float = _default('aero.cl_max')
    cd_max: float = _default('aero.cd_max')


@dataclass(frozen=True)
class KinematicsParams(_Group):
    """Flap kinematics (Eqs. 5-6). Angles in degrees at this edge only."""

    _GROUP = 'kinematics'
    profile: Literal['harmonic'] = _default('kinematics.profile')
    frequency: float = _default('kinematics.frequency')
    stroke_up_deg: float = _default('kinematics.stroke_up_deg')
    stroke_down_deg: float = _default('kinematics.stroke_down_deg')
    initial_tip_twist_deg: float = _default('kinematics.initial_tip_twist_deg')

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.stroke_up_deg < self.stroke_down_deg:
            msg = (
                f'parameter kinematics.stroke_up_deg = {self.stroke_up_deg!r} is invalid: '
                f'expected >= kinematics.stroke_down_deg = {self.stroke_down_deg!r}'
            )
            raise ParameterError(msg)

    @property
    def amplitude(self) -> float:
        """Flap amplitude A = (gamma_up - gamma_down)/2 [rad] (Eq. 5)."""
        return math.radians(self.stroke_up_deg - self.stroke_down_deg) / 2.0

    @property
    def mean_angle(self) -> float:
        """Mean flap angle gamma_0 = (gamma_up + gamma_down)/2 [rad] (Eq. 5)."""
        return math.radians(self.stroke_up_deg + self.stroke_down_deg) / 2.0

    @property
    def course(self) -> float:
        """Overall flapping course Gamma = gamma_up - gamma_down [rad] (Table 3)."""
        return math.radians(self.stroke_up_deg - self.stroke_down_deg)


@dataclass(frozen=True)
class FlightParams(_Group):
    """Flight condition (SI)."""

    _GROUP = 'flight'
    forward_speed: float = _default('flight.forward_speed')
    descent_speed: float = _default('flight.descent_speed')
    air_density: float = _default('flight.air_density')


@dataclass(frozen=True)
class NumericsParams(_Group):
    """Discretisation and run control."""

    _GROUP = 'numerics'
    span_nodes: int = _default('numerics.span_nodes')
    span_scheme: Literal['gll', 'uniform'] = _default('numerics.span_scheme')
    steps_per_cycle: int = _default('numerics.steps_per_cycle')
    max_cycles: int = _default('numerics.max_cycles')
    min_cycles: int = _default('numerics.min_cycles')
    settle_tolerance: float = _default('numerics.settle_tolerance')
    settle_cycles: int = _default('numerics.settle_cycles')
    still_period: float = _default('numerics.still_period')


_GROUP_TYPES: dict[str, type] = {
    'vehicle': VehicleParams,
    'aero': AeroParams,
    'kinematics': KinematicsParams,
    'flight': FlightParams,
    'numerics': NumericsParams,
}


@dataclass(frozen=True)
class ModelParams:
    """All parameters of one model case: five validated, frozen groups.

    Build with :func:`load_params`, :meth:`from_flat` or the group constructors; derive
    variants with :meth:`with_values`.
    """

    vehicle: VehicleParams = field(default_factory=VehicleParams)
    aero: AeroParams = field(default_factory=AeroParams)
    kinematics: KinematicsParams = field(default_factory=KinematicsParams)
    flight: FlightParams = field(default_factory=FlightParams)
    numerics: NumericsParams = field(default_factory=NumericsParams)

    def get(self, key: str) -> Value:
        """Value of a dotted key.

        Raises:
            ParameterError: Unknown key.
        """
        spec = _spec(key)
        value: Value = getattr(getattr(self, spec.group), spec.name)
        return value

    def to_flat(self) -> dict[str, Value]:
        """All parameters as ``{dotted key: value}`` in table order."""
        return {spec.key: self.get(spec.key) for spec in PARAM_SPECS}

    def to_nested(self) -> dict[str, dict[str, Value]]:
        """All parameters as ``{group: {name: value}}`` (the YAML layout)."""
        nested: dict[str, dict[str, Value]] = {}
        for spec in PARAM_SPECS:
            nested.setdefault(spec.group, {})[spec.name] = self.get(spec.key)
        return nested

    @classmethod
    def from_flat(cls, values: Mapping[str, object]) -> ModelParams:
        """Build from dotted keys; missing keys take their defaults.

        Values may be typed or strings (parsed with :meth:`ParamSpec.parse`).

        Raises:
            ParameterError: Unknown key or invalid value.
        """
        return cls().with_values(values)

    def with_values(self, values: Mapping[str, object]) -> ModelParams:
        """Return a new validated object with some dotted keys replaced.

        Args:
            values: ``{dotted key: value}``; values may be typed or strings.

        Returns:
            A new :class:`ModelParams` (this one is unchanged).

        Raises:
            ParameterError: Unknown key or invalid value.
        """
        per_group: dict[str, dict[str, Value]] = {}
        for key, raw in values.items():
            spec = _spec(key)
            value = spec.parse(raw) if isinstance(raw, str) and spec.type is not str else raw
            per_group.setdefault(spec.group, {})[spec.name] = spec.validate(value)
        groups = {
            name: dataclasses.replace(getattr(self, name), **changes)
            for name, changes in per_group.items()
        }
        return dataclasses.replace(self, **groups)


def _spec(key: str) -> ParamSpec:
    try:
        return SPECS_BY_KEY[key]
    except KeyError:
        close = difflib.get_close_matches(key, SPECS_BY_KEY, n=3)
        hint = f'; did you mean {", ".join(close)}?' if close else ''
        msg = f'unknown parameter {key!r}{hint} (valid keys: {", ".join(SPECS_BY_KEY)})'
        raise ParameterError(msg) from None


def parse_override(text: str) -> tuple[str, Value]:
    """Parse one ``KEY=VALUE`` override (``--set`` syntax).

    Args:
        text: e.g. ``'kinematics.frequency=6'``.

    Returns:
        ``(key, typed value)``.

    Raises:
        ParameterError: Missing ``=``, unknown key or invalid value.
    """
    key, sep, value = text.partition('=')
    if not sep:
        msg = f'override {text!r} is invalid: expected KEY=VALUE, e.g. kinematics.frequency=6'
        raise ParameterError(msg)
    spec = _spec(key.strip())
    return spec.key, spec.parse(value)


def _flatten_yaml(data: object, source: str) -> dict[str, object]:
    if data is None:
        return {}
    if not isinstance(data, Mapping):
        msg = f'{source}: expected a mapping of parameter groups, got {type(data).__name__}'
        raise ParameterError(msg)
    flat: dict[str, object] = {}
    for top, inner in data.items():
        if isinstance(inner, Mapping):
            for name, value in inner.items():
                flat[f'{top}.{name}'] = value
        else:
            flat[str(top)] = inner
    return flat


def load_params(
    path: str | Path | None = None,
    overrides: Mapping[str, object] | Iterable[str] | None = None,
) -> ModelParams:
    """Load parameters from YAML (nested groups) and apply dotted overrides.

    Args:
        path: YAML file with groups ``vehicle``, ``aero``, ``kinematics``, ``flight``,
            ``numerics`` (dotted top-level keys are accepted too). None: built-in defaults,
            which equal ``config/reference_vehicle.yaml``.
        overrides: ``{key: value}`` (typed or string values) or ``['key=value', ...]``.

    Returns:
        The validated parameters.

    Raises:
        ParameterError: Unknown key, invalid value, or malformed file.
        OSError: The file cannot be read.
    """
    values: dict[str, object] = {}
    if path is not None:
        import yaml  # PyYAML; imported lazily so the core imports without it

        text = Path(path).read_text(encoding='utf-8')
        try:
            data = yaml.safe_load(text)
        except yaml.YAMLError as err:
            msg = f'{path}: not valid YAML: {err}'
            raise ParameterError(msg) from None
        values.update(_flatten_yaml(data, str(path)))
    if overrides is not None:
        if isinstance(overrides, Mapping):
            values.update(overrides)
        else:
            values.update(parse_override(item) for item in overrides)
    return ModelParams.from_flat(values)


def find_config(name: str = 'reference_vehicle.yaml') -> Path:
    """Locate a shipped config file (source tree or ``share/flapwing_sim/config``).

    Args:
        name: File name inside the package's ``config`` folder.

    Returns:
        Path of the first existing candidate.

    Raises:
        FileNotFoundError: Not found in the source tree or any parent ``share`` folder.
    """
    here = Path(__file__).resolve()
    candidates = [here.parents[2] / 'config' / name]  # source tree: src/flapwing_sim/config
    candidates += [p / 'share' / 'flapwing_sim' / 'config' / name for p in here.parents]
    for candidate in candidates:
        if candidate.is_file():
            return candidate
    msg = f'config file {name!r} not found (looked in {candidates[0].parent} and share/)'
    raise FileNotFoundError(msg)
