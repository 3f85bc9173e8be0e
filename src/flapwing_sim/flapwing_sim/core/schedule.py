"""Stiffness schedules from the design space: the paper's conclusion made usable (Section 9).

The paper ends on: "by proper adjustment of the wing stiffness parameter, as a function of
reduced frequency, the FMAV will attain its optimum propulsive efficiency". This module turns
that into numbers for one vehicle and forward speed:

* :func:`compute_schedule` -- for each frequency f of a programme, the stiffness GJ*(f) that
  maximises an objective (``propulsive_efficiency`` or ``thrust_coefficient``) among *settled*
  model cases. A design space -- every programme frequency x one log-spaced fixed-GJ grid
  (:func:`default_fixed_grid`: the ``sweep`` design space's k_W range 0.01..100, mapped at the
  lowest and the highest frequency so it covers that range at every f; or the device range
  ``gj_min..gj_max``) -- brackets the maximum; refinement rounds of batched model runs
  (4 log-spaced points inside the bracket, the bracket shrinking to the neighbours of the best
  point) narrow it to ``refine_tolerance`` in GJ, and a parabola in log GJ through the best
  point and its neighbours gives GJ*. The result is then clipped to the device: its range
  [gj_min, gj_max] and its maximum rate of change ``max_rate`` [N m^2/s], which, for a
  programme whose frequency changes at most at ``frequency_rate`` [Hz/s], limits the slope
  |dGJ/df| <= max_rate / frequency_rate. The model is run once more at the final GJ*(f), so
  the objective value written is the model's at the scheduled stiffness.
* :class:`Schedule` -- the table (frequency, GJ*, k_W*, f_R, objective value, note), its
  lookup GJ(f) (linear in log GJ between the frequencies, held at the ends), and YAML/CSV I/O.
* :mod:`flapwing_sim.core.schedule_eval` -- the evaluation of a schedule against every fixed
  stiffness of a grid along a frequency programme (separate module).

Definitions (the project's, :mod:`flapwing_sim.core.groups`): k_W = GJ / (m f^2 S^1.5),
f_R = f b Gamma / U, eta_P = mean(F_X) U / mean(P), C_F = mean(F_X) / (rho U^2 S); GJ and k_W
are converted with :func:`flapwing_sim.core.sweep.stiffness_parameter` (the sweep's own
function), never a re-derivation. Programme means weight every frequency of the programme
equally (the same dwell time at each step): eta_P(programme) = mean_f(F_X) U / mean_f(P).

Notes per frequency (``note`` column, ';'-separated, empty when none applies):
``at gj_min`` / ``at gj_max`` (the optimum is on a device limit), ``at the lower/upper end of
the searched range`` (no device limit there: the maximum is not bracketed), ``flat within
resolution ...`` (the objective stays within its resolution -- ``numerics.settle_tolerance``
times |objective| -- over a GJ range wider than ``flat_ratio``; GJ* is then not identified
better than that range), ``rate-limited (optimum ...)``, ``next to unsettled cases``,
``no settled case`` (GJ* interpolated from the neighbouring frequencies),
``not settled at GJ*``.
"""

from __future__ import annotations

import csv
import math
from collections.abc import Callable
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from flapwing_sim.core.cases import settled_cases
from flapwing_sim.core.params import ModelParams
from flapwing_sim.core.sweep import reduced_frequency, stiffness_parameter
from flapwing_sim.core.sweep.trends import parabola_vertex
from flapwing_sim.errors import ParameterError

__all__ = [
    'OBJECTIVES',
    'SCHEDULE_COLUMNS',
    'CaseMetrics',
    'DesignSpace',
    'DeviceLimits',
    'Schedule',
    'compute_schedule',
    'default_fixed_grid',
    'design_space',
    'evaluate_cases',
    'gj_from_kw',
    'parse_frequencies',
    'rate_limited_step',
]

FloatArray = NDArray[np.float64]

OBJECTIVES = ('propulsive_efficiency', 'thrust_coefficient')
SCHEDULE_COLUMNS = (
    'frequency_hz',
    'torsional_stiffness',
    'stiffness_parameter',
    'reduced_frequency',
    'objective_value',
    'note',
)
# k_W range searched when the device gives no limit: the sweep's default axis (0.01..100,
# membrane-soft to practically rigid; core.sweep.default_axes).
KW_RANGE = (0.01, 100.0)
# Points of the coarse GJ grid per frequency (the sweep's default 41 per axis).
COARSE_POINTS = 41
# New points per refinement round inside the bracket (the bracket shrinks by 2/5 per round).
ROUND_POINTS = 4
SCHEDULE_FORMAT = 1


# ---------------------------------------------------------------------------------- inputs
def parse_frequencies(text: str) -> FloatArray:
    """Parse a frequency programme ``start:stop:step`` [Hz] or a list ``f1,f2,...`` [Hz].

    Args:
        text: e.g. ``'2:8:0.5'`` (2, 2.5, ..., 8; stop included when on the step) or ``'3,5'``.

    Returns:
        Frequencies [Hz], sorted, unique, shape (n,).

    Raises:
        ParameterError: Malformed text, a step <= 0, or a frequency <= 0.
    """
    try:
        if ':' in text:
            parts = [float(p) for p in text.split(':')]
            if len(parts) != 3:
                raise ValueError
            start, stop, step = parts
            if step <= 0.0 or stop < start:
                msg = (f'frequencies {text!r} are invalid: expected start:stop:step with '
                       'step > 0 and stop >= start [Hz]')  # fmt: skip
                raise ParameterError(msg)
            n = math.floor((stop - start) / step + 1e-9) + 1
            values = start + step * np.arange(n)
        else:
            values = np.asarray([float(p) for p in text.split(',') if p.strip()])
    except ValueError:
        msg = f'frequencies {text!r} are invalid: expected start:stop:step or f1,f2,... [Hz]'
        raise ParameterError(msg) from None
    values = np.unique(np.round(values, 12)).astype(np.float64)
    if values.size == 0 or not np.all(np.isfinite(values)) or np.any(values <= 0.0):
        msg = f'frequencies {text!r} are invalid: expected at least one frequency > 0 Hz'
        raise ParameterError(msg)
    return np.asarray(values, dtype=np.float64)


@dataclass(frozen=True)
class DeviceLimits:
    """What the variable-stiffness device (morphing actuator) can do.

    Attributes:
        gj_min: Lowest stiffness GJ [N m^2] (None: no limit; the search starts at k_W = 0.01).
        gj_max: Highest stiffness GJ [N m^2] (None: no limit; the search ends at k_W = 100).
        max_rate: Largest rate of change of GJ [N m^2/s] (inf: no limit).
        frequency_rate: Fastest frequency change the schedule must follow [Hz/s]; turns
            ``max_rate`` into the slope limit |dGJ/df| <= max_rate / frequency_rate [N m^2/Hz].
    """

    gj_min: float | None = None
    gj_max: float | None = None
    max_rate: float = math.inf
    frequency_rate: float = 1.0

    def __post_init__(self) -> None:
        for name in ('gj_min', 'gj_max'):
            v = getattr(self, name)
            if v is not None and not (math.isfinite(v) and 1e-9 <= v <= 1e6):
                msg = f'{name} = {v} N m^2 is invalid: expected 1e-9 .. 1e6 N m^2'
                raise ParameterError(msg)
        if self.gj_min is not None and self.gj_max is not None and self.gj_min >= self.gj_max:
            msg = f'gj_min = {self.gj_min} must be < gj_max = {self.gj_max} N m^2'
            raise ParameterError(msg)
        if not self.max_rate > 0.0:
            msg = f'max_rate = {self.max_rate} N m^2/s is invalid: expected > 0 (inf: no limit)'
            raise ParameterError(msg)
        if not (math.isfinite(self.frequency_rate) and self.frequency_rate > 0.0):
            msg = f'frequency_rate = {self.frequency_rate} Hz/s is invalid: expected > 0'
            raise ParameterError(msg)

    @property
    def slope_limit(self) -> float:
        """Largest |dGJ/df| [N m^2/Hz] (inf without a rate limit)."""
        return self.max_rate / self.frequency_rate

    def to_dict(self) -> dict[str, float | None]:
        """YAML/JSON-ready (inf as None)."""
        return {
            'gj_min': self.gj_min,
            'gj_max': self.gj_max,
            'max_rate': self.max_rate if math.isfinite(self.max_rate) else None,
            'frequency_rate': self.frequency_rate,
        }


def gj_from_kw(params: ModelParams, frequency: float, kw: float) -> float:
    """GJ [N m^2] of stiffness parameter ``kw`` at ``frequency`` [Hz] for the vehicle in params.

    Inverts k_W = GJ / (m f^2 S^1.5) through :func:`~flapwing_sim.core.sweep.stiffness_parameter`
    (k_W is linear in GJ), so the definition stays the project's one.
    """
    p = params.with_values({'kinematics.frequency': frequency, 'vehicle.torsional_stiffness': 1.0})
    return kw / stiffness_parameter(p)


def rate_limited_step(current: float, target: float, max_rate: float, elapsed: float) -> float:
    """Move ``current`` toward ``target`` by at most ``max_rate * elapsed``.

    Args:
        current: Present value [N m^2].
        target: Wanted value [N m^2].
        max_rate: Largest rate [N m^2/s], > 0.
        elapsed: Time available [s], >= 0.

    Returns:
        The new value [N m^2].
    """
    step = max_rate * max(0.0, elapsed)
    return min(max(target, current - step), current + step)


# ------------------------------------------------------------------------------ model runs
@dataclass(frozen=True, eq=False)
class CaseMetrics:
    """Cycle-mean results of model cases (last cycle of each run), shape (n,) each.

    Attributes:
        frequency: f [Hz].
        torsional_stiffness: GJ [N m^2].
        mean_thrust: Mean F_X [N] (both wings).
        mean_power: Mean mechanical power [W] (both wings).
        propulsive_efficiency: eta_P [-].
        thrust_coefficient: C_F [-].
        reduced_frequency: f_R [-].
        stiffness_parameter: k_W [-].
        settled: The run settled.
    """

    frequency: FloatArray
    torsional_stiffness: FloatArray
    mean_thrust: FloatArray
    mean_power: FloatArray
    propulsive_efficiency: FloatArray
    thrust_coefficient: FloatArray
    reduced_frequency: FloatArray
    stiffness_parameter: FloatArray
    settled: NDArray[np.bool_]

    def objective(self, name: str) -> FloatArray:
        """Values of an objective column (see :data:`OBJECTIVES`)."""
        return np.asarray(getattr(self, name), dtype=float)

    def take(self, index: ArrayLike) -> CaseMetrics:
        """The cases at ``index`` (integer array or slice positions), same columns."""
        idx = np.asarray(index, dtype=np.intp)
        return CaseMetrics(
            **{f.name: np.asarray(getattr(self, f.name))[idx] for f in fields(self)}
        )


def evaluate_cases(
    base: ModelParams,
    frequency: ArrayLike,
    stiffness: ArrayLike,
    *,
    workers: int = 1,
    progress: Callable[[int, int], None] | None = None,
) -> CaseMetrics:
    """Run the model to settled state for each (f, GJ) pair and return the cycle means.

    Args:
        base: Vehicle, flight and numerics parameters.
        frequency: f [Hz], shape (n,).
        stiffness: GJ [N m^2], shape (n,).
        workers: Processes; > 1 runs the cases in a local process pool, in chunks of the
            sweep's policy (:func:`flapwing_sim.core.cases.settled_cases`), sorted by GJ so that
            cases that settle alike travel together.
        progress: Called as ``progress(cases_done, cases_total)`` after each finished batch.

    Returns:
        Metrics of the last cycle of each case, in input order.

    Raises:
        ParameterError: A value is out of its valid range.
    """
    f = np.asarray(frequency, dtype=float).reshape(-1)
    g = np.asarray(stiffness, dtype=float).reshape(-1)
    cases = [
        base.with_values(
            {'kinematics.frequency': float(fi), 'vehicle.torsional_stiffness': float(gi)}
        )
        for fi, gi in zip(f, g, strict=True)
    ]
    done = settled_cases(
        cases, workers=workers, order=np.argsort(g, kind='stable'), progress=progress
    )
    m = [r.metrics for r in done]
    return CaseMetrics(
        frequency=f,
        torsional_stiffness=g,
        mean_thrust=np.asarray([x.mean_thrust for x in m]),
        mean_power=np.asarray([x.mean_power for x in m]),
        propulsive_efficiency=np.asarray([x.propulsive_efficiency for x in m]),
        thrust_coefficient=np.asarray([x.thrust_coefficient for x in m]),
        reduced_frequency=np.asarray([x.reduced_frequency for x in m]),
        stiffness_parameter=np.asarray([x.stiffness_parameter for x in m]),
        settled=np.asarray([r.settled and r.error is None for r in done], dtype=bool),
    )


# -------------------------------------------------------------------------------- schedule
@dataclass(frozen=True, eq=False)
class Schedule:
    """A stiffness schedule GJ*(f) for one vehicle and forward speed.

    Attributes:
        objective: Objective maximised (one of :data:`OBJECTIVES`).
        frequency: f [Hz], increasing, shape (n,).
        torsional_stiffness: Scheduled GJ* [N m^2] (after device limits), (n,).
        stiffness_parameter: k_W* = GJ*/(m f^2 S^1.5) [-], (n,).
        reduced_frequency: f_R = f b Gamma / U [-], (n,).
        objective_value: Objective of the model run at GJ* (NaN if it did not settle), (n,).
        note: Per-frequency notes (module docstring), (n,).
        optimum: Refined optimum GJ [N m^2] before the device limits are applied, (n,).
        limits: The device limits applied.
        forward_speed: U [m/s] the schedule is for.
        refine_tolerance: Relative bracket half-width in GJ at which refinement stopped [-].
        params: The base parameters (flat dotted keys) the schedule was computed for.
        model_runs: Model cases run to compute it.
    """

    objective: str
    frequency: FloatArray
    torsional_stiffness: FloatArray
    stiffness_parameter: FloatArray
    reduced_frequency: FloatArray
    objective_value: FloatArray
    note: tuple[str, ...]
    optimum: FloatArray
    limits: DeviceLimits = field(default_factory=DeviceLimits)
    forward_speed: float = math.nan
    refine_tolerance: float = math.nan
    params: dict[str, Any] = field(default_factory=dict)
    model_runs: int = 0

    def __post_init__(self) -> None:
        f = np.asarray(self.frequency, dtype=float).reshape(-1)
        g = np.asarray(self.torsional_stiffness, dtype=float).reshape(-1)
        if f.size < 1 or g.shape != f.shape:
            msg = 'schedule: expected equal, non-empty frequency and torsional_stiffness columns'
            raise ParameterError(msg)
        if np.any(np.diff(f) <= 0.0) or not np.all(np.isfinite(f)):
            msg = 'schedule: frequency_hz must be finite and strictly increasing'
            raise ParameterError(msg)
        if not np.all(np.isfinite(g)) or np.any(g <= 0.0):
            msg = 'schedule: torsional_stiffness must be finite and > 0 N m^2 at every frequency'
            raise ParameterError(msg)

    def lookup(self, frequency: ArrayLike) -> FloatArray:
        """Scheduled GJ [N m^2] at ``frequency`` [Hz]: linear in log GJ, held at the ends."""
        f = np.asarray(frequency, dtype=float)
        logg = np.interp(f, self.frequency, np.log(self.torsional_stiffness))
        return np.asarray(np.exp(logg))

    def rows(self) -> list[dict[str, Any]]:
        """One dict per frequency with the :data:`SCHEDULE_COLUMNS`."""
        return [
            {
                'frequency_hz': float(self.frequency[i]),
                'torsional_stiffness': float(self.torsional_stiffness[i]),
                'stiffness_parameter': float(self.stiffness_parameter[i]),
                'reduced_frequency': float(self.reduced_frequency[i]),
                'objective_value': num_or_none(self.objective_value[i]),
                'note': self.note[i],
            }
            for i in range(self.frequency.size)
        ]

    def to_dict(self) -> dict[str, Any]:
        """YAML/JSON-ready description (NaN as None)."""
        return {
            'format': SCHEDULE_FORMAT,
            'tool': 'flapwing_sim schedule',
            'objective': self.objective,
            'forward_speed': self.forward_speed,
            'units': {
                'frequency_hz': 'Hz',
                'torsional_stiffness': 'N m^2',
                'stiffness_parameter': '-',
                'reduced_frequency': '-',
                'objective_value': '-',
            },
            'limits': self.limits.to_dict(),
            'refine_tolerance': self.refine_tolerance,
            'model_runs': self.model_runs,
            'schedule': self.rows(),
            'optimum_before_rate_limit': [float(v) for v in self.optimum],
            'params': self.params,
        }

    def write(self, out: str | Path) -> tuple[Path, Path]:
        """Write ``out/schedule.yaml`` and ``out/schedule.csv``; return their paths."""
        import yaml  # PyYAML; lazily, as core.params does

        folder = Path(out)
        folder.mkdir(parents=True, exist_ok=True)
        y_path, c_path = folder / 'schedule.yaml', folder / 'schedule.csv'
        y_path.write_text(yaml.safe_dump(self.to_dict(), sort_keys=False), encoding='utf-8')
        with c_path.open('w', newline='', encoding='utf-8') as fh:
            writer = csv.DictWriter(fh, fieldnames=list(SCHEDULE_COLUMNS))
            writer.writeheader()
            for row in self.rows():
                writer.writerow({k: ('nan' if v is None else v) for k, v in row.items()})
        return y_path, c_path

    @classmethod
    def from_dict(cls, data: dict[str, Any], source: str = 'schedule') -> Schedule:
        """Build from :meth:`to_dict` output (or a hand-written table with the same keys).

        Raises:
            ParameterError: Missing or invalid columns.
        """
        rows = data.get('schedule') if isinstance(data, dict) else None
        if not isinstance(rows, list) or not rows:
            msg = f'{source}: expected a non-empty "schedule" list of rows'
            raise ParameterError(msg)
        try:
            f = np.asarray([float(r['frequency_hz']) for r in rows])
            g = np.asarray([float(r['torsional_stiffness']) for r in rows])
        except (KeyError, TypeError, ValueError) as err:
            msg = f'{source}: every row needs numeric frequency_hz and torsional_stiffness ({err})'
            raise ParameterError(msg) from None

        def col(name: str) -> FloatArray:
            return np.asarray([_float(r.get(name)) for r in rows])

        lim = data.get('limits') or {}
        limits = DeviceLimits(
            gj_min=lim.get('gj_min'),
            gj_max=lim.get('gj_max'),
            max_rate=math.inf if lim.get('max_rate') is None else float(lim['max_rate']),
            frequency_rate=float(lim.get('frequency_rate', 1.0)),
        )
        optimum = data.get('optimum_before_rate_limit')
        return cls(
            objective=str(data.get('objective', 'propulsive_efficiency')),
            frequency=f,
            torsional_stiffness=g,
            stiffness_parameter=col('stiffness_parameter'),
            reduced_frequency=col('reduced_frequency'),
            objective_value=col('objective_value'),
            note=tuple(str(r.get('note') or '') for r in rows),
            optimum=np.asarray(optimum, dtype=float) if optimum else g.copy(),
            limits=limits,
            forward_speed=_float(data.get('forward_speed')),
            refine_tolerance=_float(data.get('refine_tolerance')),
            params=dict(data.get('params') or {}),
            model_runs=int(data.get('model_runs', 0)),
        )

    @classmethod
    def load(cls, path: str | Path) -> Schedule:
        """Read ``schedule.yaml`` (or a schedule.csv with the :data:`SCHEDULE_COLUMNS`).

        Raises:
            ParameterError: Unreadable file or invalid content (message names the file).
        """
        p = Path(path)
        try:
            text = p.read_text(encoding='utf-8')
        except OSError as err:
            msg = f'schedule file {p}: cannot read ({err.strerror or err})'
            raise ParameterError(msg) from None
        if p.suffix == '.csv':
            return cls.from_dict({'schedule': list(csv.DictReader(text.splitlines()))}, str(p))
        import yaml

        try:
            data = yaml.safe_load(text)
        except yaml.YAMLError as err:
            msg = f'schedule file {p}: not valid YAML ({err})'
            raise ParameterError(msg) from None
        return cls.from_dict(data if isinstance(data, dict) else {}, str(p))


def num_or_none(v: float) -> float | None:
    """``float(v)``, or None where it is not finite (JSON has no NaN)."""
    return float(v) if math.isfinite(v) else None


def _float(v: object) -> float:
    if v is None or v == '' or v == 'nan':
        return math.nan
    try:
        return float(v)  # type: ignore[arg-type]
    except (TypeError, ValueError):
        return math.nan


@dataclass
class _Points:
    """All evaluated points of one frequency (log GJ, value, valid), kept sorted."""

    u: list[float] = field(default_factory=list)
    v: list[float] = field(default_factory=list)
    ok: list[bool] = field(default_factory=list)

    def add(self, u: float, v: float, ok: bool) -> None:
        k = int(np.searchsorted(self.u, u))
        self.u.insert(k, u)
        self.v.insert(k, v)
        self.ok.insert(k, ok)

    def best(self) -> int:
        """Index of the best valid point, -1 if none."""
        vals = [
            v if ok and math.isfinite(v) else -math.inf
            for v, ok in zip(self.v, self.ok, strict=True)
        ]
        k = int(np.argmax(vals))
        return k if math.isfinite(vals[k]) else -1


@dataclass(frozen=True, eq=False)
class DesignSpace:
    """The model over a frequency x fixed-GJ grid (the plane of paper Figs. 18-19 in f, GJ).

    Attributes:
        frequency: f [Hz], (nf,).
        stiffness: GJ [N m^2], (ng,), increasing.
        metrics: Results, flat index ``i * ng + j`` (frequency i, GJ j).
    """

    frequency: FloatArray
    stiffness: FloatArray
    metrics: CaseMetrics

    def grid(self, column: str) -> NDArray[Any]:
        """A column as (nf, ng)."""
        values = np.asarray(getattr(self.metrics, column))
        return values.reshape(self.frequency.size, self.stiffness.size)

    def column(self, j: int) -> CaseMetrics:
        """Metrics of fixed GJ index ``j`` along the frequencies, (nf,) each."""
        return self.metrics.take(np.arange(self.frequency.size) * self.stiffness.size + j)


def design_space(
    base: ModelParams,
    frequencies: ArrayLike,
    stiffness: ArrayLike,
    *,
    workers: int = 1,
    progress: Callable[[int, int], None] | None = None,
) -> DesignSpace:
    """Run every (f, GJ) pair of a grid to settled state (see :class:`DesignSpace`).

    Raises:
        ParameterError: Empty axes or values out of range.
    """
    f = np.asarray(frequencies, dtype=float).reshape(-1)
    g = np.sort(np.asarray(stiffness, dtype=float).reshape(-1))
    if f.size == 0 or g.size == 0:
        msg = 'design space needs at least one frequency and one stiffness'
        raise ParameterError(msg)
    ff, gg = np.meshgrid(f, g, indexing='ij')
    metrics = evaluate_cases(
        base, ff.reshape(-1), gg.reshape(-1), workers=workers, progress=progress
    )
    return DesignSpace(f, g, metrics)


def compute_schedule(
    base: ModelParams,
    frequencies: ArrayLike,
    *,
    objective: str = 'propulsive_efficiency',
    limits: DeviceLimits | None = None,
    refine_tolerance: float = 0.02,
    coarse_points: int = COARSE_POINTS,
    flat_ratio: float = 1.2,
    workers: int = 1,
    design: DesignSpace | None = None,
    progress: Callable[[str, int, int], None] | None = None,
) -> Schedule:
    """Optimal stiffness GJ*(f) of ``objective`` for the vehicle and forward speed of ``base``.

    Args:
        base: Vehicle, flight (forward speed U) and numerics; frequency and GJ are replaced.
        frequencies: Programme frequencies f [Hz], shape (n,), > 0.
        objective: ``'propulsive_efficiency'`` (default) or ``'thrust_coefficient'``.
        limits: Device limits (range and rate); default none.
        refine_tolerance: Stop refining when the bracket is within +- this fraction of GJ [-],
            0.001 .. 0.5.
        coarse_points: Points of the coarse log GJ grid (:func:`default_fixed_grid`), 5 .. 401.
        flat_ratio: Note a frequency as flat when the objective is within its resolution over
            a GJ range wider than this ratio (hi/lo) [-], > 1.
        workers: Processes for the model runs (>= 1).
        design: A design space already run over these frequencies (:func:`design_space`); its
            GJ grid is then the coarse grid (``coarse_points`` unused), so a schedule and its
            evaluation share one batch.
        progress: Called as ``progress(stage, done, total)`` after each batch.

    Returns:
        The schedule (see :class:`Schedule` and the module docstring).

    Raises:
        ParameterError: Invalid argument (message names it and its valid range).
    """
    if objective not in OBJECTIVES:
        msg = f'objective {objective!r} is invalid: expected one of {", ".join(OBJECTIVES)}'
        raise ParameterError(msg)
    if not 0.001 <= refine_tolerance <= 0.5:
        msg = f'refine_tolerance = {refine_tolerance} is invalid: expected 0.001 .. 0.5'
        raise ParameterError(msg)
    if not 5 <= coarse_points <= 401:
        msg = f'coarse_points = {coarse_points} is invalid: expected 5 .. 401'
        raise ParameterError(msg)
    if not flat_ratio > 1.0:
        msg = f'flat_ratio = {flat_ratio} is invalid: expected > 1'
        raise ParameterError(msg)
    if workers < 1:
        msg = f'workers = {workers} is invalid: expected >= 1'
        raise ParameterError(msg)
    lim = limits or DeviceLimits()
    freqs = np.unique(np.asarray(frequencies, dtype=float).reshape(-1))
    if freqs.size == 0 or np.any(freqs <= 0.0) or not np.all(np.isfinite(freqs)):
        msg = 'frequencies are invalid: expected at least one finite frequency > 0 Hz'
        raise ParameterError(msg)
    n = freqs.size
    runs = 0

    def report(stage: str, done: int, total: int) -> None:
        if progress is not None:
            progress(stage, done, total)

    if design is None:
        design = design_space(
            base, freqs, default_fixed_grid(base, freqs, coarse_points, lim), workers=workers
        )
        report('coarse', 1, 1)
    elif not np.array_equal(design.frequency, freqs):
        msg = 'design space: its frequencies differ from the schedule frequencies'
        raise ParameterError(msg)
    lo = np.full(n, float(design.stiffness.min()))
    hi = np.full(n, float(design.stiffness.max()))
    runs += design.metrics.frequency.size
    points = [_Points() for _ in range(n)]
    coarse = design.grid(objective)
    settled = design.grid('settled').astype(bool)
    for i in range(n):
        for j, gj_j in enumerate(design.stiffness):
            points[i].add(math.log(gj_j), float(coarse[i, j]), bool(settled[i, j]))

    def run_points(us: list[tuple[int, float]]) -> None:
        nonlocal runs
        if not us:
            return
        idx = np.asarray([i for i, _ in us])
        res = evaluate_cases(base, freqs[idx], np.exp([u for _, u in us]), workers=workers)
        vals = res.objective(objective)
        for k, (i, u) in enumerate(us):
            points[i].add(u, float(vals[k]), bool(res.settled[k]))
        runs += len(us)

    half_target = math.log1p(refine_tolerance)
    rounds = 0
    max_rounds = 12
    while rounds < max_rounds:
        new: list[tuple[int, float]] = []
        for i in range(n):
            p = points[i]
            k = p.best()
            if k <= 0 or k >= len(p.u) - 1:
                continue  # none valid, or at the end of the range: nothing to bracket
            a, b = p.u[k - 1], p.u[k + 1]
            if max(b - p.u[k], p.u[k] - a) <= half_target:
                continue
            new.extend((i, float(u)) for u in np.linspace(a, b, ROUND_POINTS + 2)[1:-1])
        rounds += 1
        report('refine', rounds, max_rounds)
        if not new:
            break
        run_points(new)

    optimum = np.full(n, np.nan)
    notes: list[list[str]] = [[] for _ in range(n)]
    tol = base.numerics.settle_tolerance
    for i in range(n):
        p = points[i]
        k = p.best()
        if k < 0:
            notes[i].append('no settled case')
            continue
        u = np.asarray(p.u)
        v = np.asarray(p.v)
        if k == 0 or k == len(u) - 1:
            optimum[i] = math.exp(u[k])
            end = 'gj_min' if k == 0 else 'gj_max'
            given = lim.gj_min if k == 0 else lim.gj_max
            if given is not None:
                notes[i].append(f'at {end}')
            else:
                side = 'lower' if k == 0 else 'upper'
                notes[i].append(
                    f'at the {side} end of the searched range (GJ = {math.exp(u[k]):.4g} N m^2)'
                )
        else:
            if p.ok[k - 1] and p.ok[k + 1]:
                us = parabola_vertex(u[k - 1 : k + 2], v[k - 1 : k + 2])[0]
                optimum[i] = math.exp(min(max(us, u[k - 1]), u[k + 1]))
            else:
                optimum[i] = math.exp(u[k])
                notes[i].append('next to unsettled cases')
        # Flat: contiguous valid points around the best within the objective's resolution.
        resolution = tol * abs(v[k])
        j0 = j1 = k
        while j0 > 0 and p.ok[j0 - 1] and v[j0 - 1] >= v[k] - resolution:
            j0 -= 1
        while j1 < len(u) - 1 and p.ok[j1 + 1] and v[j1 + 1] >= v[k] - resolution:
            j1 += 1
        if math.exp(u[j1] - u[j0]) > flat_ratio:
            notes[i].append(
                f'flat within resolution {resolution:.2g} over GJ '
                f'{math.exp(u[j0]):.4g}..{math.exp(u[j1]):.4g} N m^2'
            )
    # Frequencies without a settled case: interpolate in log GJ from the others.
    have = np.isfinite(optimum)
    if not have.any():
        msg = f'no settled model case at any frequency for objective {objective}: no schedule'
        raise ParameterError(msg)
    optimum[~have] = np.exp(np.interp(freqs[~have], freqs[have], np.log(optimum[have])))

    if lim.gj_min is not None:
        lo = np.maximum(lo, lim.gj_min)
    if lim.gj_max is not None:
        hi = np.minimum(hi, lim.gj_max)
    gj = np.clip(optimum, lo, hi)
    slope = lim.slope_limit
    if math.isfinite(slope) and n > 1:
        for i in range(1, n):  # forward, then backward: every step within the slope limit
            step = slope * (freqs[i] - freqs[i - 1])
            gj[i] = min(max(gj[i], gj[i - 1] - step), gj[i - 1] + step)
        for i in range(n - 2, -1, -1):
            step = slope * (freqs[i + 1] - freqs[i])
            gj[i] = min(max(gj[i], gj[i + 1] - step), gj[i + 1] + step)
        gj = np.clip(gj, lo, hi)
        for i in range(n):
            if abs(gj[i] - optimum[i]) > 1e-9 * optimum[i]:
                notes[i].append(f'rate-limited (optimum {optimum[i]:.4g} N m^2)')
    report('final', 0, 1)
    final = evaluate_cases(base, freqs, gj, workers=workers)
    runs += n
    value = np.where(final.settled, final.objective(objective), np.nan)
    for i in range(n):
        if not final.settled[i]:
            notes[i].append('not settled at GJ*')
    report('final', 1, 1)
    return Schedule(
        objective=objective,
        frequency=freqs,
        torsional_stiffness=gj,
        stiffness_parameter=final.stiffness_parameter,
        reduced_frequency=np.asarray(
            [
                reduced_frequency(base.with_values({'kinematics.frequency': float(f)}))
                for f in freqs
            ]
        ),
        objective_value=value,
        note=tuple('; '.join(x) for x in notes),
        optimum=optimum,
        limits=lim,
        forward_speed=base.flight.forward_speed,
        refine_tolerance=refine_tolerance,
        params=base.to_flat(),
        model_runs=runs,
    )


def default_fixed_grid(base: ModelParams, frequencies: ArrayLike, n: int = 41,
                       limits: DeviceLimits | None = None) -> FloatArray:  # fmt: skip
    """Log-spaced fixed GJ grid [N m^2] covering the schedule's search range over the programme.

    From the lowest to the highest GJ searched at any programme frequency (device limits where
    given, else k_W 0.01..100 mapped at the lowest and highest frequency), ``n`` points.
    """
    lim = limits or DeviceLimits()
    f = np.asarray(frequencies, dtype=float)
    lo = lim.gj_min if lim.gj_min is not None else gj_from_kw(base, float(f.min()), KW_RANGE[0])
    hi = lim.gj_max if lim.gj_max is not None else gj_from_kw(base, float(f.max()), KW_RANGE[1])
    if n < 2:
        msg = f'fixed grid points = {n} is invalid: expected >= 2'
        raise ParameterError(msg)
    return np.asarray(np.logspace(math.log10(lo), math.log10(hi), n))
