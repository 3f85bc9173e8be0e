"""ROS-free calibration maths of the bench: plans, settling, and the fits (numpy only).

The rig node applies (docs/rig-protocol.md section 6, signal_chain.Calibration)::

    [F_x, F_z] = M @ [s_x (c_x - o_x), s_z (c_z - o_z)]

The load cell's counts are modelled as ``c = o + d t + K F + noise`` per channel, with ``K`` the
2x2 sensitivity matrix [counts/N] (rows = channels x, z; columns = force axes x, z), ``o`` the
zero-load reading, ``d`` a linear drift [counts/s] and ``t`` the device time. :func:`fit_loads`
estimates ``o``, ``K`` (and ``d`` when the plan returns to zero often enough to separate it from
the loads) by ordinary least squares over every measured point, one channel at a time, and turns
``K`` into the rig's parameters: ``s = 1 / diag(K)`` and ``M = inv(diag(s) K)``. Standard errors
come from the residual scatter (``sigma^2 = RSS / dof``, never below the points' own averaging
noise) and are propagated to ``s`` and ``M`` by the delta method.

Also here: the plan file (:func:`load_plan`), the settling criterion of a step
(:class:`SettleDetector`), the zero step (:func:`fit_zero`), the flap-angle scale from the two
stroke stops (:func:`fit_flap`) and the motor's feed-forward map from steady frequencies at a few
voltages (:func:`fit_motor`).
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Final

import numpy as np
import numpy.typing as npt

from flapwing_rig.errors import CalibrationError

__all__ = [
    'CALIBRATION_KEYS',
    'IDENTITY_KEYS',
    'STANDARD_GRAVITY',
    'CalibrationFile',
    'FlapFit',
    'FlapStep',
    'LoadFit',
    'LoadStep',
    'MotorFit',
    'MotorStep',
    'Plan',
    'Point',
    'SettleDetector',
    'ZeroFit',
    'check_design',
    'fit_flap',
    'fit_loads',
    'fit_motor',
    'fit_zero',
    'forces_from_counts',
    'load_plan',
    'parse_plan',
    'read_calibration_file',
]

STANDARD_GRAVITY: Final = 9.80665
"""Standard acceleration of gravity [m/s^2] (3rd CGPM, 1901); use the local value for masses."""
OUTLIER_T: Final = 5.0
"""Externally studentized residual above which a point is flagged as an outlier [-]."""
_AXES: Final = {
    'x': (1.0, 0.0),
    '+x': (1.0, 0.0),
    '-x': (-1.0, 0.0),
    'z': (0.0, 1.0),
    '+z': (0.0, 1.0),
    '-z': (0.0, -1.0),
}
_UNITS: Final = ('g', 'kg', 'N')
_MAX_COND: Final = 1e8


# ---------------------------------------------------------------------------------------------
# Plan
# ---------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class LoadStep:
    """One static load of a plan.

    Attributes:
        force_n: Applied force ``(F_x, F_z)`` [N] (``(0, 0)``: unloaded, a return to zero).
        dwell_s: Averaging time once the counts have settled [s].
        label: What the operator is told to hang (e.g. ``'20 g on +x'``).
        entry: The plan entry as written.
    """

    force_n: tuple[float, float]
    dwell_s: float
    label: str
    entry: dict[str, Any] = field(default_factory=dict)


@dataclass(frozen=True)
class FlapStep:
    """The optional flap-angle step: the wing held at its two stroke stops.

    Attributes:
        up_deg: Flap angle at the upper stop [deg] (paper Table 1: +30).
        down_deg: Flap angle at the lower stop [deg] (paper Table 1: -30).
        dwell_s: Averaging time at each stop [s].
    """

    up_deg: float = 30.0
    down_deg: float = -30.0
    dwell_s: float = 1.0


@dataclass(frozen=True)
class MotorStep:
    """The optional motor step: steady frequency at a few voltages (the motor runs).

    Attributes:
        voltages_v: Voltage set-points [V] (at least 2 above the dead band).
        settle_s: Time allowed after each change before averaging [s].
        dwell_s: Averaging time of the frequency at each voltage [s].
    """

    voltages_v: tuple[float, ...] = (3.0, 6.0, 9.0)
    settle_s: float = 3.0
    dwell_s: float = 2.0


@dataclass(frozen=True)
class Plan:
    """A calibration plan (``--plan FILE``; config/calibration_plan.yaml).

    Attributes:
        loads: The load steps, in order (the zero step is separate).
        zero_dwell_s: Length of the zero-load record [s].
        local_g_m_s2: Local gravity used for masses [m/s^2].
        flap: Flap step (None: skipped).
        motor: Motor step (None: skipped).
        source: Where it was read from.
    """

    loads: tuple[LoadStep, ...]
    zero_dwell_s: float = 3.0
    local_g_m_s2: float = STANDARD_GRAVITY
    flap: FlapStep | None = None
    motor: MotorStep | None = None
    source: str = ''

    def full_scale_n(self) -> tuple[float, float]:
        """Largest applied ``|F_x|``, ``|F_z|`` of the plan [N] (the calibrated span)."""
        f = np.array([s.force_n for s in self.loads] or [(0.0, 0.0)])
        return float(np.max(np.abs(f[:, 0]))), float(np.max(np.abs(f[:, 1])))

    def to_mapping(self) -> dict[str, Any]:
        """The plan as written into the calibration file."""
        out: dict[str, Any] = {
            'source': self.source,
            'zero_dwell_s': self.zero_dwell_s,
            'local_g_m_s2': self.local_g_m_s2,
            'points': [
                {
                    **s.entry,
                    'dwell_s': s.dwell_s,
                    'force_n': [float(s.force_n[0]), float(s.force_n[1])],
                }
                for s in self.loads
            ],
        }
        if self.flap is not None:
            out['flap'] = {
                'up_deg': self.flap.up_deg,
                'down_deg': self.flap.down_deg,
                'dwell_s': self.flap.dwell_s,
            }
        if self.motor is not None:
            out['motor'] = {
                'voltages_v': list(self.motor.voltages_v),
                'settle_s': self.motor.settle_s,
                'dwell_s': self.motor.dwell_s,
            }
        return out


def _number(where: str, value: Any, *, lo: float = -math.inf, positive: bool = False) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value):
        msg = f'{where}={value!r} must be a finite number'
        raise CalibrationError(msg)
    if positive and value <= 0:
        msg = f'{where}={value!r} must be positive'
        raise CalibrationError(msg)
    if value < lo:
        msg = f'{where}={value!r} must be >= {lo:g}'
        raise CalibrationError(msg)
    return float(value)


def _load_step(i: int, entry: Any, g: float, default_dwell: float, src: str) -> LoadStep:
    where = f'{src}: points[{i}]'
    if not isinstance(entry, Mapping):
        msg = f'{where}={entry!r} must be a mapping with axis or force, value, unit, dwell_s'
        raise CalibrationError(msg)
    known = {'axis', 'force', 'value', 'unit', 'dwell_s', 'label'}
    unknown = sorted(set(map(str, entry)) - known)
    if unknown:
        msg = f'{where}: unknown key(s) {unknown}; valid: {sorted(known)}'
        raise CalibrationError(msg)
    dwell = _number(f'{where}.dwell_s', entry.get('dwell_s', default_dwell), positive=True)
    if 'axis' in entry and 'force' in entry:
        msg = f'{where}: give either axis (with value) or force (a vector), not both'
        raise CalibrationError(msg)
    axis = entry.get('axis')
    if axis in ('zero', 'none', 0):
        return LoadStep((0.0, 0.0), dwell, 'no load (unload everything)', dict(entry))
    unit = entry.get('unit')
    if unit not in _UNITS:
        msg = f'{where}.unit={unit!r} is not one of {list(_UNITS)} (g and kg use the local g)'
        raise CalibrationError(msg)
    per_unit = {'g': 1e-3 * g, 'kg': g, 'N': 1.0}[unit]
    if 'force' in entry:
        vec = entry['force']
        if not isinstance(vec, Sequence) or isinstance(vec, str) or len(vec) != 2:
            msg = f'{where}.force={vec!r} must be a list [x, z] in {unit}'
            raise CalibrationError(msg)
        fx = _number(f'{where}.force[0]', vec[0])
        fz = _number(f'{where}.force[1]', vec[1])
        if fx == 0.0 and fz == 0.0:
            msg = f'{where}.force=[0, 0]: use axis: zero for an unloaded point'
            raise CalibrationError(msg)
        label = f'[{fx:g}, {fz:g}] {unit} on (x, z)'
        return LoadStep(
            (fx * per_unit, fz * per_unit), dwell, entry.get('label', label), dict(entry)
        )
    if axis not in _AXES:
        msg = f"{where}.axis={axis!r} is not one of {sorted(_AXES)} or 'zero'"
        raise CalibrationError(msg)
    value = entry.get('value')
    what = 'mass' if unit in ('g', 'kg') else 'force'
    value = _number(f'{where}.value', value)
    if value <= 0.0:
        msg = (
            f'{where}.value={value!r}: a {what} must be positive (the direction is the '
            "axis' sign, e.g. axis: -x)"
        )
        raise CalibrationError(msg)
    ux, uz = _AXES[str(axis)]
    label = f'{value:g} {unit} on {axis if str(axis)[0] in "+-" else "+" + str(axis)}'
    return LoadStep(
        (ux * value * per_unit, uz * value * per_unit),
        dwell,
        str(entry.get('label', label)),
        dict(entry),
    )


def parse_plan(data: Any, source: str = 'plan') -> Plan:
    """Validate a plan: a list of load points, or a mapping with ``points:`` and options.

    Mapping keys: ``points`` (list), ``zero_dwell_s``, ``local_g_m_s2``, ``dwell_s`` (default
    per point), ``flap: {up_deg, down_deg, dwell_s}``, ``motor: {voltages_v, settle_s,
    dwell_s}``. A point is ``{axis: x|+x|-x|z|+z|-z, value, unit: g|kg|N, dwell_s}``,
    ``{force: [x, z], unit, dwell_s}`` or ``{axis: zero, dwell_s}`` (unloaded).

    Raises:
        CalibrationError: Unknown key, axis or unit; a non-positive mass; a plan that cannot
            determine the matrix (see :func:`check_design`).
    """
    options: Mapping[str, Any]
    points: Any
    if isinstance(data, list):
        points, options = data, {}
    elif isinstance(data, Mapping):
        known = {'points', 'zero_dwell_s', 'local_g_m_s2', 'dwell_s', 'flap', 'motor'}
        unknown = sorted(set(map(str, data)) - known)
        if unknown:
            msg = f'{source}: unknown key(s) {unknown}; valid: {sorted(known)}'
            raise CalibrationError(msg)
        points, options = data.get('points'), data
        if not isinstance(points, list):
            msg = f'{source}: points must be a list of load points'
            raise CalibrationError(msg)
    else:
        msg = f'{source}: a plan is a list of load points or a mapping with points:'
        raise CalibrationError(msg)
    g = _number(
        f'{source}: local_g_m_s2', options.get('local_g_m_s2', STANDARD_GRAVITY), positive=True
    )
    if not 9.7 <= g <= 9.9:
        msg = f'{source}: local_g_m_s2={g!r} is outside [9.7, 9.9] m/s^2 (Earth)'
        raise CalibrationError(msg)
    dwell = _number(f'{source}: dwell_s', options.get('dwell_s', 2.0), positive=True)
    zero = _number(f'{source}: zero_dwell_s', options.get('zero_dwell_s', 3.0), positive=True)
    loads = tuple(_load_step(i, e, g, dwell, source) for i, e in enumerate(points))
    flap = None
    if options.get('flap') is not None:
        f = options['flap']
        if not isinstance(f, Mapping) or set(map(str, f)) - {'up_deg', 'down_deg', 'dwell_s'}:
            msg = f'{source}: flap must be a mapping with up_deg, down_deg, dwell_s'
            raise CalibrationError(msg)
        flap = FlapStep(
            _number(f'{source}: flap.up_deg', f.get('up_deg', 30.0)),
            _number(f'{source}: flap.down_deg', f.get('down_deg', -30.0)),
            _number(f'{source}: flap.dwell_s', f.get('dwell_s', 1.0), positive=True),
        )
        if flap.up_deg <= flap.down_deg:
            msg = (
                f'{source}: flap.up_deg={flap.up_deg} must be above flap.down_deg={flap.down_deg}'
            )
            raise CalibrationError(msg)
    motor = None
    if options.get('motor') is not None:
        m = options['motor']
        if not isinstance(m, Mapping) or set(map(str, m)) - {'voltages_v', 'settle_s', 'dwell_s'}:
            msg = f'{source}: motor must be a mapping with voltages_v, settle_s, dwell_s'
            raise CalibrationError(msg)
        volts = m.get('voltages_v', [3.0, 6.0, 9.0])
        if not isinstance(volts, list) or len(volts) < 2:
            msg = f'{source}: motor.voltages_v={volts!r} must list at least 2 voltages'
            raise CalibrationError(msg)
        motor = MotorStep(
            tuple(
                _number(f'{source}: motor.voltages_v[{i}]', v, positive=True)
                for i, v in enumerate(volts)
            ),
            _number(f'{source}: motor.settle_s', m.get('settle_s', 3.0), positive=True),
            _number(f'{source}: motor.dwell_s', m.get('dwell_s', 2.0), positive=True),
        )
    plan = Plan(loads, zero, g, flap, motor, source)
    check_design(np.array([(0.0, 0.0), *[s.force_n for s in loads]]), source)
    return plan


def load_plan(path: str | Path) -> Plan:
    """Read and validate a plan file (YAML). Raises CalibrationError naming the file."""
    import yaml

    p = Path(path)
    try:
        data = yaml.safe_load(p.read_text())
    except (OSError, yaml.YAMLError) as err:
        msg = f'plan file {str(p)!r}: {err}'
        raise CalibrationError(msg) from err
    return parse_plan(data, f'plan file {str(p)!r}')


def check_design(forces_n: npt.ArrayLike, source: str = 'plan') -> None:
    """Refuse a set of applied forces that cannot determine the 2x2 matrix and the offsets.

    Every channel is fitted as ``c = o + K_x F_x + K_z F_z``: the columns ``1, F_x, F_z`` over
    the points must be linearly independent (well conditioned).

    Args:
        forces_n: Applied forces, shape (n, 2) [N] (the zero step included).
        source: What the forces came from (for the message).

    Raises:
        CalibrationError: No load varies on an axis, or the loads are all along one direction.
    """
    f = np.asarray(forces_n, dtype=float).reshape(-1, 2)
    for k, name in enumerate('xz'):
        if f.shape[0] == 0 or np.ptp(f[:, k]) == 0.0:
            msg = (
                f'{source} cannot determine the cross-talk matrix: no load on the {name} axis '
                f'(every point has F_{name} = {f[0, k] if f.size else 0:g} N); add loads on {name}'
            )
            raise CalibrationError(msg)
    x = np.column_stack([np.ones(len(f)), f])
    s = np.linalg.svd(x / np.maximum(np.abs(x).max(axis=0), 1e-300), compute_uv=False)
    if len(f) < 3 or s[-1] <= s[0] / _MAX_COND:
        msg = (
            f'{source} cannot determine the cross-talk matrix: the loads on x and z are '
            'proportional (all points along one direction through the origin); load x and z '
            'separately'
        )
        raise CalibrationError(msg)


# ---------------------------------------------------------------------------------------------
# Measurements and settling
# ---------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Point:
    """One averaged static point.

    Attributes:
        force_n: Applied ``(F_x, F_z)`` [N].
        counts: Mean raw counts ``(c_x, c_z)`` [counts].
        std_counts: Sample standard deviation per channel [counts].
        samples: Samples averaged.
        time_s: Mean device time of the averaged samples [s].
        label: The step's label.
    """

    force_n: tuple[float, float]
    counts: tuple[float, float]
    std_counts: tuple[float, float]
    samples: int
    time_s: float
    label: str = ''

    @classmethod
    def from_samples(
        cls,
        force_n: tuple[float, float],
        counts: npt.ArrayLike,
        times_s: npt.ArrayLike,
        label: str = '',
    ) -> Point:
        """Average samples of shape (n, 2) (and their device times, shape (n,))."""
        c = np.asarray(counts, dtype=float).reshape(-1, 2)
        t = np.asarray(times_s, dtype=float)
        if len(c) < 2:
            msg = f'point {label!r}: {len(c)} samples; at least 2 are needed'
            raise CalibrationError(msg)
        mean = c.mean(axis=0)
        std = c.std(axis=0, ddof=1)
        return cls(
            (float(force_n[0]), float(force_n[1])),
            (float(mean[0]), float(mean[1])),
            (float(std[0]), float(std[1])),
            len(c),
            float(t.mean()),
            label,
        )

    def to_mapping(self) -> dict[str, Any]:
        """For the calibration file."""
        return {
            'label': self.label,
            'force_n': list(self.force_n),
            'counts': list(self.counts),
            'std_counts': list(self.std_counts),
            'samples': self.samples,
            'device_time_s': self.time_s,
        }


class SettleDetector:
    """Whether the counts of a static step have settled (the documented criterion).

    After a load change the mount rings (120 Hz, damping 0.4 on the virtual bench) and a real
    load swings on its hanger. The counts are taken in consecutive windows of ``window_s``; a
    step is settled once at least ``min_wait_s`` have passed and the means of the last two
    windows differ, on both channels, by less than ``k`` standard errors of that difference
    (computed from the windows' own scatter) plus ``abs_tol_counts`` (which absorbs the slow
    drift over one window). Averaging starts then.

    Args:
        window_s: Window length [s].
        min_wait_s: Shortest wait after the change [s].
        k: Tolerance in standard errors [-].
        abs_tol_counts: Absolute tolerance per channel [counts].
    """

    def __init__(
        self,
        window_s: float = 0.2,
        min_wait_s: float = 0.3,
        k: float = 4.0,
        abs_tol_counts: tuple[float, float] = (40.0, 40.0),
    ) -> None:
        self.window_s = window_s
        self.min_wait_s = min_wait_s
        self.k = k
        self.abs_tol = np.asarray(abs_tol_counts, dtype=float)
        self._windows: list[tuple[npt.NDArray[np.float64], npt.NDArray[np.float64], int]] = []
        self._buf: list[tuple[float, ...]] = []
        self._t0: float | None = None
        self._wstart: float | None = None
        self.settled = False

    @property
    def last_window(
        self,
    ) -> tuple[npt.NDArray[np.float64], npt.NDArray[np.float64], int] | None:
        """``(mean, std, samples)`` of the newest complete window (None before the first)."""
        return self._windows[-1] if self._windows else None

    def update(self, times_s: Sequence[float], counts: Sequence[tuple[float, ...]]) -> bool:
        """Feed samples (device times [s], counts); returns whether the step has settled."""
        for t, c in zip(times_s, counts, strict=True):
            if self._t0 is None:
                self._t0 = self._wstart = t
            assert self._wstart is not None
            self._buf.append(c)
            if t - self._wstart >= self.window_s:
                a = np.asarray(self._buf, dtype=float)
                self._windows.append((a.mean(axis=0), a.std(axis=0, ddof=1), len(a)))
                self._windows = self._windows[-2:]
                self._buf = []
                self._wstart = t
                if len(self._windows) == 2 and t - self._t0 >= self.min_wait_s:
                    (m1, s1, n1), (m2, s2, n2) = self._windows
                    se = np.sqrt(s1**2 / n1 + s2**2 / n2)
                    if np.all(np.abs(m2 - m1) <= self.k * se + self.abs_tol):
                        self.settled = True
        return self.settled


# ---------------------------------------------------------------------------------------------
# Fits
# ---------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class ZeroFit:
    """The zero step: per-channel offsets and noise.

    Attributes:
        offset_counts: Mean reading (x, z) [counts].
        offset_se_counts: Standard error of the mean (x, z) [counts] (white-noise estimate).
        noise_counts: Standard deviation (x, z) [counts].
        samples: Samples averaged.
        time_s: Mean device time [s].
    """

    offset_counts: tuple[float, float]
    offset_se_counts: tuple[float, float]
    noise_counts: tuple[float, float]
    samples: int
    time_s: float


def fit_zero(counts: npt.ArrayLike, times_s: npt.ArrayLike) -> ZeroFit:
    """Offsets and noise from an unloaded record, counts of shape (n, 2)."""
    p = Point.from_samples((0.0, 0.0), counts, times_s, 'zero')
    n = p.samples
    se = tuple(float(s / math.sqrt(n)) for s in p.std_counts)
    return ZeroFit(p.counts, (se[0], se[1]), p.std_counts, n, p.time_s)


@dataclass(frozen=True)
class LoadFit:
    """Result of :func:`fit_loads` (the rig's parameter names where they apply).

    Attributes:
        sensitivity: ``K`` [counts/N], shape (2, 2), rows channels (x, z), columns axes (x, z).
        sensitivity_se: Standard errors of ``K``, shape (2, 2).
        load_scale_n_per_count: ``s = 1 / diag(K)`` (x, z) [N/count].
        load_scale_se: Standard errors of ``s``.
        crosstalk_matrix: ``M = inv(diag(s) K)`` row-major (xx, xz, zx, zz) [-].
        crosstalk_matrix_se: Standard errors of ``M``.
        crosstalk_terms: ``C = diag(s) K`` off-diagonals ``(c_xz, c_zx)``: the fraction of the z
            load on channel x and of the x load on channel z [-].
        crosstalk_terms_se: Their standard errors.
        offset_counts: Zero-load reading at ``offset_time_s`` (x, z) [counts].
        offset_se_counts: Its standard errors.
        offset_time_s: Device time the offsets refer to (the last point) [s].
        offset_t0_counts: Zero-load reading extrapolated to device time 0 [counts].
        offset_t0_se_counts: Its standard errors.
        drift_counts_per_s: Fitted linear drift (x, z) [counts/s] (None: not fitted).
        drift_se: Its standard errors (None: not fitted).
        sigma_counts: Residual standard deviation per channel [counts].
        dof: Residual degrees of freedom per channel.
        full_scale_n: Largest applied ``|F|`` per axis [N] (percentages refer to it).
        residual_n: Per point, calibrated minus applied force, shape (n, 2) [N].
        residual_pct_fs: The same in % of the axis' full scale.
        nonlinearity_pct_fs: Largest ``|residual|`` per axis [% FS].
        hysteresis_pct_fs: Largest spread of the calibrated force among repeats of the same
            load, per axis [% FS] (None: the plan repeats no load).
        outliers: ``(point index, channel, studentized residual)`` above :data:`OUTLIER_T`.
        warnings: Plain-language warnings (outliers, no combined load, no dof, ...).
    """

    sensitivity: npt.NDArray[np.float64]
    sensitivity_se: npt.NDArray[np.float64]
    load_scale_n_per_count: tuple[float, float]
    load_scale_se: tuple[float, float]
    crosstalk_matrix: tuple[float, float, float, float]
    crosstalk_matrix_se: tuple[float, float, float, float]
    crosstalk_terms: tuple[float, float]
    crosstalk_terms_se: tuple[float, float]
    offset_counts: tuple[float, float]
    offset_se_counts: tuple[float, float]
    offset_time_s: float
    offset_t0_counts: tuple[float, float]
    offset_t0_se_counts: tuple[float, float]
    drift_counts_per_s: tuple[float, float] | None
    drift_se: tuple[float, float] | None
    sigma_counts: tuple[float, float]
    dof: int
    full_scale_n: tuple[float, float]
    residual_n: npt.NDArray[np.float64]
    residual_pct_fs: npt.NDArray[np.float64]
    nonlinearity_pct_fs: tuple[float, float]
    hysteresis_pct_fs: tuple[float, float] | None
    outliers: tuple[tuple[int, str, float], ...]
    warnings: tuple[str, ...]


def _pair(a: npt.ArrayLike) -> tuple[float, float]:
    v = np.asarray(a, dtype=float).ravel()
    return float(v[0]), float(v[1])


def _derived(k: npt.NDArray[np.float64]) -> npt.NDArray[np.float64]:
    """``[s_x, s_z, M (4), c_xz, c_zx]`` from ``K`` (flattened row-major, 4)."""
    kk = np.asarray(k, dtype=float).reshape(2, 2)
    s = 1.0 / np.diag(kk)
    c = np.diag(s) @ kk
    m = np.linalg.inv(c)
    return np.concatenate([s, m.ravel(), [c[0, 1], c[1, 0]]])


def forces_from_counts(
    counts: npt.ArrayLike,
    scale: npt.ArrayLike,
    offset: npt.ArrayLike,
    matrix: npt.ArrayLike,
) -> npt.NDArray[np.float64]:
    """The rig's calibration applied to counts of shape (n, 2): forces (n, 2) [N]."""
    c = np.asarray(counts, dtype=float).reshape(-1, 2)
    u = (c - np.asarray(offset, dtype=float)) * np.asarray(scale, dtype=float)
    return u @ np.asarray(matrix, dtype=float).reshape(2, 2).T


def fit_loads(
    points: Sequence[Point], *, drift: bool | None = None, zero_noise: ZeroFit | None = None
) -> LoadFit:
    """Least-squares calibration of the load channels over every point (zero points included).

    Args:
        points: Averaged points (at least 4, loads on both axes; unloaded points count too).
        drift: Fit a linear drift per channel (None: when the plan returns to zero at least
            twice, so that drift and loads are separable).
        zero_noise: The zero step; used for the standard errors when no residual degree of
            freedom is left (then the errors cover white noise only: a warning says so).

    Raises:
        CalibrationError: The points cannot determine the matrix (:func:`check_design`).
    """
    f = np.array([p.force_n for p in points], dtype=float).reshape(-1, 2)
    c = np.array([p.counts for p in points], dtype=float).reshape(-1, 2)
    t = np.array([p.time_s for p in points], dtype=float)
    check_design(f, 'the measured points')
    warnings: list[str] = []
    zeros = int(np.sum(np.all(f == 0.0, axis=1)))
    if drift is None:
        drift = zeros >= 2 and len(points) >= 6
    t_ref = float(t[-1])
    cols = [np.ones(len(f)), f[:, 0], f[:, 1]]
    if drift:
        cols.append(t - t_ref)
    x = np.column_stack(cols)
    if np.linalg.matrix_rank(x) < x.shape[1]:
        warnings.append('drift not fitted: the load sequence cannot separate it from the loads')
        x = x[:, :3]
        drift = False
    p = x.shape[1]
    dof = len(f) - p
    xtx_inv = np.linalg.inv(x.T @ x)
    beta = np.empty((2, p))
    sigma = np.empty(2)
    resid_c = np.empty_like(c)
    for ch in range(2):
        b, *_ = np.linalg.lstsq(x, c[:, ch], rcond=None)
        beta[ch] = b
        resid_c[:, ch] = c[:, ch] - x @ b
        # The points' own averaging noise (white noise over each dwell) is a floor: with few
        # residual degrees of freedom RSS/dof can fall below it by chance (3 dof: a third of
        # the time by half or more), which would make the errors too small.
        ns = np.array([pt.std_counts[ch] / math.sqrt(pt.samples) for pt in points])
        if zero_noise is not None:
            ns = np.append(ns, zero_noise.offset_se_counts[ch])
        floor = float(np.sqrt(np.mean(ns**2)))
        if dof > 0:
            sigma[ch] = max(math.sqrt(float(resid_c[:, ch] @ resid_c[:, ch]) / dof), floor)
        else:
            sigma[ch] = floor
    if dof <= 0:
        warnings.append(
            'no residual degree of freedom: standard errors from the sample noise only '
            '(drift and hanging errors not covered); add points'
        )
    cov = [sigma[ch] ** 2 * xtx_inv for ch in range(2)]
    k = beta[:, 1:3]
    k_se = np.array([np.sqrt(np.diag(cov[ch])[1:3]) for ch in range(2)])
    # Delta method: Jacobian of the derived values w.r.t. K (channels independent).
    cov_k = np.zeros((4, 4))
    cov_k[0:2, 0:2] = cov[0][1:3, 1:3]
    cov_k[2:4, 2:4] = cov[1][1:3, 1:3]
    base = _derived(k.ravel())
    jac = np.empty((base.size, 4))
    for j in range(4):
        h = 1e-7 * max(abs(k.ravel()[j]), 1.0)
        kp = k.ravel().copy()
        kp[j] += h
        km = k.ravel().copy()
        km[j] -= h
        jac[:, j] = (_derived(kp) - _derived(km)) / (2.0 * h)
    der_se = np.sqrt(np.maximum(np.diag(jac @ cov_k @ jac.T), 0.0))
    scale, matrix, terms = base[0:2], base[2:6], base[6:8]

    # Offsets at the last point and at device time 0.
    def at(time_s: float) -> tuple[tuple[float, float], tuple[float, float]]:
        row = np.zeros(p)
        row[0] = 1.0
        if drift:
            row[3] = time_s - t_ref
        val = [float(beta[ch] @ row) for ch in range(2)]
        se = [math.sqrt(float(row @ cov[ch] @ row)) for ch in range(2)]
        return (val[0], val[1]), (se[0], se[1])

    off, off_se = at(t_ref)
    off0, off0_se = at(0.0)
    d = d_se = None
    if drift:
        d = _pair(beta[:, 3])
        d_se = (math.sqrt(cov[0][3, 3]), math.sqrt(cov[1][3, 3]))
    # Residuals in force: the calibration applied to each point (the offset at its own time).
    offs = np.column_stack([np.full(len(f), beta[ch, 0]) for ch in range(2)])
    if drift:
        offs = offs + np.outer(t - t_ref, beta[:, 3])
    f_cal = forces_from_counts(c - offs, scale, (0.0, 0.0), matrix)
    resid = f_cal - f
    fs = np.max(np.abs(f), axis=0)
    resid_pct = 100.0 * resid / fs
    nonlin = _pair(np.max(np.abs(resid_pct), axis=0))
    hyst = None
    groups: dict[tuple[float, float], list[int]] = {}
    for i, fi in enumerate(f):
        if np.any(fi != 0.0):
            groups.setdefault((round(fi[0], 9), round(fi[1], 9)), []).append(i)
    repeats = [g for g in groups.values() if len(g) > 1]
    if repeats:
        spread = np.max([np.ptp(f_cal[g], axis=0) for g in repeats], axis=0)
        hyst = _pair(100.0 * spread / fs)
    outliers: list[tuple[int, str, float]] = []
    if dof >= 2:
        lev = np.einsum('ij,jk,ik->i', x, xtx_inv, x)
        for ch, name in enumerate('xz'):
            r = resid_c[:, ch]
            rss = float(r @ r)
            for i in range(len(r)):
                one = 1.0 - lev[i]
                if one <= 1e-9:
                    continue
                s_i2 = (rss - r[i] ** 2 / one) / (dof - 1)
                if s_i2 <= 0:
                    continue
                ti = r[i] / math.sqrt(s_i2 * one)
                if abs(ti) > OUTLIER_T:
                    outliers.append((i, name, float(ti)))
                    warnings.append(
                        f'point {i} ({points[i].label}): channel {name} lies {abs(ti):.1f} '
                        f'standard deviations off the fit ({resid_pct[i, "xz".index(name)]:+.3f} '
                        '% FS): an outlier? (a load touching, a swinging hanger, a wrong mass)'
                    )
    if not np.any(np.all(f != 0.0, axis=1)):
        warnings.append('no combined load (x and z together): superposition not checked')
    return LoadFit(
        sensitivity=k,
        sensitivity_se=k_se,
        load_scale_n_per_count=_pair(scale),
        load_scale_se=_pair(der_se[0:2]),
        crosstalk_matrix=(float(matrix[0]), float(matrix[1]), float(matrix[2]), float(matrix[3])),
        crosstalk_matrix_se=(
            float(der_se[2]),
            float(der_se[3]),
            float(der_se[4]),
            float(der_se[5]),
        ),
        crosstalk_terms=_pair(terms),
        crosstalk_terms_se=_pair(der_se[6:8]),
        offset_counts=off,
        offset_se_counts=off_se,
        offset_time_s=t_ref,
        offset_t0_counts=off0,
        offset_t0_se_counts=off0_se,
        drift_counts_per_s=d,
        drift_se=d_se,
        sigma_counts=_pair(sigma),
        dof=int(dof),
        full_scale_n=_pair(fs),
        residual_n=resid,
        residual_pct_fs=resid_pct,
        nonlinearity_pct_fs=nonlin,
        hysteresis_pct_fs=hyst,
        outliers=tuple(outliers),
        warnings=tuple(warnings),
    )


@dataclass(frozen=True)
class FlapFit:
    """Flap sensor calibration from the two stroke stops.

    Attributes:
        flap_scale_rad_per_count: Scale [rad/count].
        flap_scale_se: Its standard error.
        flap_offset_counts: Reading at gamma = 0 [counts].
        flap_offset_se: Its standard error.
    """

    flap_scale_rad_per_count: float
    flap_scale_se: float
    flap_offset_counts: float
    flap_offset_se: float


def fit_flap(
    up_counts: float,
    down_counts: float,
    up_deg: float,
    down_deg: float,
    up_se: float = 0.0,
    down_se: float = 0.0,
) -> FlapFit:
    """Scale and offset from the mean counts at the upper and lower stop.

    Raises:
        CalibrationError: The two stops read the same (sensor not turning with the wing).
    """
    dc = up_counts - down_counts
    if abs(dc) < 1.0:
        msg = (
            f'flap step: the stops read {up_counts:.1f} and {down_counts:.1f} counts: the '
            'sensor does not follow the wing'
        )
        raise CalibrationError(msg)
    dg = math.radians(up_deg - down_deg)
    scale = dg / dc
    offset = down_counts - math.radians(down_deg) / scale
    scale_se = abs(scale) * math.hypot(up_se, down_se) / abs(dc)
    # offset = down + g_down * dc / dg: d/d_up = g_down/dg, d/d_down = 1 - g_down/dg.
    a = math.radians(down_deg) / dg
    offset_se = math.hypot(a * up_se, (1.0 - a) * down_se)
    return FlapFit(scale, scale_se, offset, offset_se)


@dataclass(frozen=True)
class MotorFit:
    """The motor's feed-forward map ``f = hz_per_v * (V - deadband_v)``.

    The firmware's frequency loop uses it as ``MOTOR_HZ_PER_V`` and ``MOTOR_DEADBAND_V``.

    Attributes:
        motor_hz_per_v: Slope [Hz/V].
        motor_hz_per_v_se: Its standard error (NaN with 2 points).
        motor_deadband_v: Voltage where the line reaches 0 Hz [V].
        motor_deadband_se: Its standard error (NaN with 2 points).
        residual_hz: Per point, measured minus fitted [Hz].
    """

    motor_hz_per_v: float
    motor_hz_per_v_se: float
    motor_deadband_v: float
    motor_deadband_se: float
    residual_hz: tuple[float, ...]


def fit_motor(voltages_v: Sequence[float], frequencies_hz: Sequence[float]) -> MotorFit:
    """Straight line through the steady (voltage, frequency) points above the dead band.

    Raises:
        CalibrationError: Fewer than 2 points with the crank turning, or equal voltages.
    """
    v = np.asarray(voltages_v, dtype=float)
    f = np.asarray(frequencies_hz, dtype=float)
    use = f > 0.05
    if np.count_nonzero(use) < 2 or np.ptp(v[use]) == 0.0:
        msg = (
            f'motor step: {int(np.count_nonzero(use))} voltage(s) turned the crank; at least 2 '
            'different ones above the dead band are needed'
        )
        raise CalibrationError(msg)
    vv, ff = v[use], f[use]
    x = np.column_stack([np.ones(vv.size), vv])
    beta, *_ = np.linalg.lstsq(x, ff, rcond=None)
    a, k = float(beta[0]), float(beta[1])
    resid = ff - x @ beta
    dof = vv.size - 2
    if dof > 0:
        cov = float(resid @ resid) / dof * np.linalg.inv(x.T @ x)
        k_se = math.sqrt(cov[1, 1])
        # deadband = -a / k
        g = np.array([-1.0 / k, a / k**2])
        d_se = math.sqrt(float(g @ cov @ g))
    else:
        k_se = d_se = math.nan
    full = np.full(v.size, math.nan)
    full[use] = resid
    return MotorFit(k, k_se, -a / k, d_se, tuple(float(r) for r in full))


# ---------------------------------------------------------------------------------------------
# The calibration file
# ---------------------------------------------------------------------------------------------
CALIBRATION_KEYS: Final = {
    'load_scale_n_per_count': 2,
    'load_offset_counts': 2,
    'crosstalk_matrix': 4,
    'flap_scale_rad_per_count': 0,
    'flap_offset_counts': 0,
    'tach_pulses_per_cycle': 0,
    'motor_hz_per_v': 0,
    'motor_deadband_v': 0,
}
"""Keys of the file's ``calibration:`` mapping and their list length (0: a scalar). All but the
motor's are the rig node's ``calibration.*`` parameters; ``motor_*`` are the firmware's
feed-forward constants."""
IDENTITY_KEYS: Final = ('model', 'firmware', 'device_id')


@dataclass(frozen=True)
class CalibrationFile:
    """What the rig node takes from a ``calibration.yaml``.

    Attributes:
        path: The file.
        values: Validated ``calibration:`` values by key (a subset of :data:`CALIBRATION_KEYS`).
        identity: The device it was measured on (``model``, ``firmware`` 'a.b.c', ``device_id``).
        created: The file's date and time (ISO 8601), '' if absent.
    """

    path: str
    values: dict[str, Any]
    identity: dict[str, Any]
    created: str = ''

    def identity_mismatch(self, model: str, firmware: str, device_id: int) -> list[str]:
        """Differences from a device's HELLO identity (empty: the same device)."""
        now = {'model': model, 'firmware': firmware, 'device_id': device_id}
        return [
            f'{k} {self.identity.get(k)!r} in the file, {now[k]!r} on the device'
            for k in IDENTITY_KEYS
            if k in self.identity and str(self.identity[k]) != str(now[k])
        ]


def read_calibration_file(path: str | Path) -> CalibrationFile:
    """Read and validate a calibration file written by ``calibrate``.

    Raises:
        CalibrationError: Missing or unreadable file, no ``calibration:`` mapping, an unknown
            key or a malformed value; the message names the file and the key.
    """
    import yaml

    p = Path(path)
    where = f'calibration file {str(p)!r}'
    if not p.is_file():
        msg = f'{where} does not exist'
        raise CalibrationError(msg)
    try:
        data = yaml.safe_load(p.read_text())
    except (OSError, yaml.YAMLError) as err:
        msg = f'{where}: {err}'
        raise CalibrationError(msg) from err
    if not isinstance(data, Mapping) or not isinstance(data.get('calibration'), Mapping):
        msg = f'{where}: key calibration: missing or not a mapping'
        raise CalibrationError(msg)
    values: dict[str, Any] = {}
    for key, value in data['calibration'].items():
        if key not in CALIBRATION_KEYS:
            msg = f'{where}: key calibration.{key} is unknown; valid: {sorted(CALIBRATION_KEYS)}'
            raise CalibrationError(msg)
        size = CALIBRATION_KEYS[key]
        if size:
            if not isinstance(value, list) or len(value) != size:
                msg = f'{where}: key calibration.{key}={value!r} must be a list of {size} numbers'
                raise CalibrationError(msg)
            values[key] = tuple(
                _number(f'{where}: key calibration.{key}[{i}]', v) for i, v in enumerate(value)
            )
        elif key == 'tach_pulses_per_cycle':
            if isinstance(value, bool) or not isinstance(value, int):
                msg = f'{where}: key calibration.{key}={value!r} must be an integer'
                raise CalibrationError(msg)
            values[key] = value
        else:
            values[key] = _number(f'{where}: key calibration.{key}', value)
    device = data.get('device') or {}
    if not isinstance(device, Mapping):
        msg = f'{where}: key device: must be a mapping'
        raise CalibrationError(msg)
    identity = {k: device[k] for k in IDENTITY_KEYS if k in device}
    return CalibrationFile(str(p), values, identity, str(data.get('created', '')))
