"""Design-space sweeps over two parameters: the paper's generalised curves (Section 8).

A :class:`SweepGrid` spans two :class:`Axis` objects over a base case. An axis is either a
dotted key of :data:`~flapwing_sim.core.params.PARAM_SPECS` (e.g. ``flight.forward_speed``) or
one of the two dimensionless design variables of paper Table 3, mapped back to physical inputs
case by case (:data:`MAPPING_DEFINITIONS`):

* ``f_R`` (reduced frequency)  ->  f  = f_R U / (b Gamma)
* ``k_W`` (stiffness parameter) ->  GJ = k_W m f^2 S^1.5

with U the forward speed, b the full span, Gamma the stroke course [rad], m and S the mass and
area of both wings (definitions of :mod:`flapwing_sim.core.groups`). Dotted keys are applied
first, then f_R (using the case's U, b, Gamma), then k_W (using the case's f, m, S), so the
default grid f_R x k_W is exactly the paper's Figs. 18-19 plane for the base vehicle.

:func:`run_sweep` builds every case, sorts the cases into chunks that share one batch of the
solver (same span grid and steps per cycle; y-major, so that cases of similar stiffness, which
settle after similar numbers of cycles, travel together), and runs each chunk with
:func:`~flapwing_sim.core.simulation.run_batch` -- the one implementation of the physics,
in one compiled call over the cases of the chunk -- to settled state (or
``numerics.max_cycles``).
Chunks run in a local process pool (default: one worker per core), or on an existing Dask
distributed cluster; the result is bit-identical either way (same chunks, same arithmetic; a
remote cluster with a different numpy/BLAS build may differ by rounding). With a cache
directory, each finished chunk is saved under a hash of its cases and of the model source, so
an interrupted sweep resumes where it stopped, and a changed model never reuses stale chunks.

The outcome is a tidy table (one row per case, grid order: index = ix * ny + iy) with the
requested axis values, f_R and k_W, the physical inputs, every per-cycle metric of the last
cycle, the settled flag and the cycle count. :func:`optimum_curve` extracts the optimal
stiffness curve (argmax over the y axis per x value, refined by a parabola in log y for log
axes) and :func:`trend_checks` compares the map with the trends the paper reports.
"""

from __future__ import annotations

import concurrent.futures
import csv
import hashlib
import json
import math
import os
import time
import zipfile
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any, cast

import numpy as np
from numpy.typing import NDArray

from flapwing_sim.core.groups import GROUP_DEFINITIONS
from flapwing_sim.core.metrics import HARMONICS, CycleMetrics
from flapwing_sim.core.params import SPECS_BY_KEY, ModelParams
from flapwing_sim.core.simulation import CaseResult, run_batch
from flapwing_sim.core.solver import steps_per_cycle
from flapwing_sim.errors import ParameterError

__all__ = [
    'DIMENSIONLESS_KEYS',
    'INPUT_KEYS',
    'MAPPING_DEFINITIONS',
    'METRIC_COLUMNS',
    'RUN_COLUMNS',
    'Axis',
    'OptimumCurve',
    'SweepGrid',
    'SweepResult',
    'TrendCheck',
    'chunk_key',
    'default_axes',
    'default_chunk_size',
    'definitions',
    'load_table_npz',
    'model_fingerprint',
    'optimum_curve',
    'plan_chunks',
    'plan_sweep',
    'reduced_frequency',
    'run_chunk',
    'run_sweep',
    'save_table_npz',
    'spearman',
    'stiffness_parameter',
    'trend_checks',
    'write_table_csv',
]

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

# Bump when the chunk file layout or the metric columns change (invalidates cached chunks).
SWEEP_FORMAT = 1

# Metric fields not copied to the table: run bookkeeping, and the groups f_R and k_W, which the
# table carries as input columns (same definitions, computed from the same parameters).
_SKIPPED_METRICS = frozenset(
    {
        'cycle_index',
        'start_time',
        'end_time',
        'frequency',
        'samples',
        'undefined_groups',
        'settled',
        'reduced_frequency',
        'stiffness_parameter',
    }
)

# |Spearman rank correlation| at or above which a trend counts as clear.
TREND_THRESHOLD = 0.5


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


# --------------------------------------------------------------------------------- chunks
def _batch_key(p: ModelParams) -> tuple[object, ...]:
    """Cases with equal keys advance in one batch of the solver (see run_batch grouping)."""
    v, n = p.vehicle, p.numerics
    return (
        v.half_span,
        v.root_chord,
        v.tip_chord_effective,
        v.planform,
        n.span_nodes,
        n.span_scheme,
        steps_per_cycle(p),
        n.max_cycles,
        n.min_cycles,
        n.settle_tolerance,
        n.settle_cycles,
    )


def plan_chunks(
    cases: Sequence[ModelParams], chunk_size: int, order: Iterable[int] | None = None
) -> list[list[int]]:
    """Split case indices into chunks whose cases share one solver batch where possible.

    Cases are grouped by their batch key (geometry, resolution, steps per cycle, run control),
    keeping ``order`` within each group, then cut into consecutive, nearly equal pieces of at
    most ``chunk_size``; a piece never spans two keys, so each chunk is one vectorised batch.

    Args:
        cases: All cases.
        chunk_size: Maximum cases per chunk, >= 1.
        order: Case indices in the preferred order (default 0, 1, ...). :func:`run_sweep`
            passes the y-major order (see :func:`default_chunk_size`).

    Returns:
        Lists of case indices (deterministic for given cases, chunk size and order).
    """
    if chunk_size < 1:
        msg = f'chunk_size = {chunk_size} is invalid: expected >= 1'
        raise ParameterError(msg)
    by_key: dict[tuple[object, ...], list[int]] = {}
    for i in range(len(cases)) if order is None else order:
        by_key.setdefault(_batch_key(cases[i]), []).append(int(i))
    chunks: list[list[int]] = []
    for members in by_key.values():
        # Equal pieces rather than full chunks plus a small remainder.
        pieces = math.ceil(len(members) / chunk_size)
        size = math.ceil(len(members) / pieces)
        chunks.extend(members[k : k + size] for k in range(0, len(members), size))
    return chunks


def default_chunk_size(cases: int) -> int:
    """Default cases per chunk: an eighth of the grid, 32..128.

    Results do not depend on the chunking (the compiled kernel advances every case on its
    own), so the size is for progress reports and load balance; it depends on the grid only,
    so every way of running a sweep forms the same chunks and cache keys.

    The y-major order (:func:`run_sweep`) puts the cases that never settle (the chaotic
    soft-wing corner, 13 % of the default grid but 75 % of its cycles), neighbours in k_W,
    into a few long chunks; with the compiled kernel it changes which chunks are long, not
    the total work. On the default 41 x 41 grid with 2 workers, chunks of 128, 64, 48 and 32
    took 0.87-0.91, 0.84-0.92, 0.84-1.03 and 0.97-1.06 s (best and median of 4 interleaved
    runs, one process, kernels loaded), so the size stays.
    """
    return int(min(128, max(32, math.ceil(cases / 8))))


_FINGERPRINT: str | None = None


def model_fingerprint() -> str:
    """Hash of the model source (core modules except this one) for cache invalidation."""
    global _FINGERPRINT
    if _FINGERPRINT is None:
        digest = hashlib.sha256()
        here = Path(__file__).resolve().parent
        for path in sorted(here.glob('*.py')):
            if path.name != 'sweep.py':
                digest.update(path.name.encode())
                digest.update(path.read_bytes())
        _FINGERPRINT = digest.hexdigest()
    return _FINGERPRINT


def chunk_key(cases: Sequence[ModelParams], cycles: int | None = None) -> str:
    """Content hash of a chunk: its cases (all parameters), run length and model source.

    Args:
        cases: The chunk's cases.
        cycles: Fixed cycle count, or None (run to settled).

    Returns:
        24 hex digits; equal keys mean equal results.
    """
    payload = json.dumps(
        {
            'format': SWEEP_FORMAT,
            'model': model_fingerprint(),
            'cycles': cycles,
            'cases': [p.to_flat() for p in cases],
        },
        sort_keys=True,
    )
    return hashlib.sha256(payload.encode()).hexdigest()[:24]


def _metric_names() -> list[str]:
    names: list[str] = []
    for f in fields(CycleMetrics):
        if f.name in _SKIPPED_METRICS:
            continue
        if f.name.endswith('_harmonics'):
            names.extend(f'{f.name}_{k}' for k in range(HARMONICS + 1))
        else:
            names.append(f.name)
    return names


METRIC_COLUMNS: tuple[str, ...] = tuple(_metric_names())
RUN_COLUMNS = ('settled', 'cycles_run', 'steps_per_cycle', 'error')


# (metric field, is a harmonics tuple) in METRIC_COLUMNS order
_METRIC_FIELDS = tuple(
    (f.name, f.name.endswith('_harmonics'))
    for f in fields(CycleMetrics)
    if f.name not in _SKIPPED_METRICS
)


def _columns_from(results: Sequence[CaseResult]) -> Table:
    table: Table = {}
    for name, harmonics in _METRIC_FIELDS:
        values = np.asarray([getattr(r.metrics, name) for r in results], dtype=float)
        if harmonics:
            values = values.reshape(len(results), HARMONICS + 1)
            for k in range(HARMONICS + 1):
                table[f'{name}_{k}'] = np.ascontiguousarray(values[:, k])
        else:
            table[name] = values
    table['settled'] = np.asarray([r.settled for r in results], dtype=bool)
    table['cycles_run'] = np.asarray([r.cycles_run for r in results], dtype=np.int64)
    table['steps_per_cycle'] = np.asarray([r.steps_per_cycle for r in results], dtype=np.int64)
    table['error'] = np.asarray([r.error or '' for r in results], dtype=str)
    return table


def run_chunk(cases: Sequence[ModelParams], cycles: int | None = None) -> Table:
    """Run one chunk with :func:`run_batch` and return its metric columns.

    Module-level (picklable) so process pools and Dask workers can call it.

    Args:
        cases: The chunk's cases.
        cycles: Fixed cycle count, or None (each case to settled or max cycles).

    Returns:
        ``{column: (len(cases),)}``: :data:`METRIC_COLUMNS` (float), ``settled`` (bool),
        ``cycles_run`` and ``steps_per_cycle`` (int) and ``error`` (str, '' if none).
    """
    return _columns_from(run_batch(list(cases), cycles=cycles))


def _save_chunk(path: Path, table: Table) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f'.{path.stem}.{os.getpid()}.tmp.npz')
    np.savez(tmp, **cast(dict[str, Any], table))
    os.replace(tmp, path)  # atomic: an interrupted write never leaves a half chunk


def _load_chunk(path: Path, expected: int) -> Table | None:
    try:
        with np.load(path, allow_pickle=False) as data:
            table = {name: data[name] for name in data.files}
    except (OSError, ValueError, KeyError, EOFError, zipfile.BadZipFile):
        return None  # unreadable or truncated: recompute
    names = {*METRIC_COLUMNS, *RUN_COLUMNS}
    if set(table) != names or any(col.shape != (expected,) for col in table.values()):
        return None
    return table


# ---------------------------------------------------------------------------------- runs
@dataclass(frozen=True, eq=False)
class SweepResult:
    """A finished sweep.

    Attributes:
        grid: The grid.
        table: Tidy table, ``{column: (size,)}`` in flat grid order (index = ix * ny + iy):
            ``ix``, ``iy``, ``f_R``, ``k_W``, the axis keys, the physical inputs
            (:data:`INPUT_KEYS`), ``wing_area`` [m^2], ``wing_mass`` [kg], the metrics
            (:data:`METRIC_COLUMNS`, SI, vehicle totals) and :data:`RUN_COLUMNS`.
        chunks_total: Number of chunks.
        chunks_run: Chunks computed in this call.
        chunks_cached: Chunks loaded from the cache.
        elapsed: Wall time of the call [s].
        backend: ``'serial'``, ``'processes:N'``, ``'dask:<scheduler address>'``, or
            ``'cache'`` when every chunk came from the cache.
    """

    grid: SweepGrid
    table: Table
    chunks_total: int
    chunks_run: int
    chunks_cached: int
    elapsed: float
    backend: str

    def grid_values(self, column: str) -> NDArray[Any]:
        """A column reshaped to the grid, (nx, ny)."""
        return self.table[column].reshape(self.grid.shape)

    def columns(self) -> list[str]:
        """Column names in table order."""
        return list(self.table)


def _input_columns(grid: SweepGrid, cases: Sequence[ModelParams]) -> Table:
    nx, ny = grid.shape
    ix, iy = np.meshgrid(np.arange(nx), np.arange(ny), indexing='ij')
    table: Table = {'ix': ix.reshape(-1), 'iy': iy.reshape(-1)}
    requested = grid.requested()
    # f_R, k_W: the requested values on their axes (exact), else computed from the inputs.
    table['f_R'] = requested.get('f_R', np.asarray([reduced_frequency(p) for p in cases]))
    table['k_W'] = requested.get('k_W', np.asarray([stiffness_parameter(p) for p in cases]))
    keys = [k for k in (grid.x.key, grid.y.key) if k not in DIMENSIONLESS_KEYS]
    keys += [k for k in INPUT_KEYS if k not in keys]
    for key in keys:
        table[key] = np.asarray([p.get(key) for p in cases], dtype=float)
    table['wing_area'] = np.asarray([p.vehicle.wing_area for p in cases])
    table['wing_mass'] = np.asarray([p.vehicle.wing_mass for p in cases])
    return table


def plan_sweep(
    grid: SweepGrid,
    chunk_size: int | None = None,
    cycles: int | None = None,
    cases: Sequence[ModelParams] | None = None,
) -> tuple[list[list[int]], list[str]]:
    """The chunks :func:`run_sweep` forms, and their cache keys.

    Args:
        grid: The grid.
        chunk_size: Cases per chunk (default :func:`default_chunk_size`).
        cycles: Fixed cycle count, or None (part of the cache key).
        cases: ``grid.cases()`` if already built.

    Returns:
        ``(chunks, keys)``: flat case indices per chunk (y-major within each solver batch
        group) and the :func:`chunk_key` of each; a finished chunk is ``<key>.npz``.
    """
    if cases is None:
        cases = grid.cases()
    chunks = _sweep_chunks(grid, chunk_size, cases)
    keys = [chunk_key([cases[i] for i in c], cycles) for c in chunks]
    return chunks, keys


def _sweep_chunks(
    grid: SweepGrid, chunk_size: int | None, cases: Sequence[ModelParams]
) -> list[list[int]]:
    """The chunks of :func:`plan_sweep` without their keys (y-major within each batch group)."""
    size = chunk_size if chunk_size is not None else default_chunk_size(len(cases))
    nx, ny = grid.shape
    y_major = np.arange(grid.size).reshape(nx, ny).T.reshape(-1)
    return plan_chunks(cases, size, y_major.tolist())


def _backend_client(dask: object, workers: int) -> tuple[Any, list[Any]]:
    """Client for ``dask`` ('local', a scheduler address, or a Client) and what to close."""
    if not isinstance(dask, str):
        return dask, []
    from distributed import Client, LocalCluster  # lazily: only this code path needs Dask

    if dask == 'local':
        # One single-threaded process per worker (the solver is numpy-bound and holds the
        # GIL); no dashboard, so nothing listens beyond the scheduler on localhost.
        cluster = LocalCluster(
            n_workers=workers, threads_per_worker=1, processes=True, dashboard_address=None
        )
        client = Client(cluster)
        return client, [client, cluster]
    client = Client(dask)
    return client, [client]


def run_sweep(
    grid: SweepGrid,
    *,
    workers: int | None = None,
    chunk_size: int | None = None,
    cache_dir: str | Path | None = None,
    resume: bool = True,
    dask: object = None,
    cycles: int | None = None,
    progress: Callable[[int, int], None] | None = None,
) -> SweepResult:
    """Run every case of a grid to settled state, in chunks, in parallel.

    Args:
        grid: The grid.
        workers: Local worker processes (default ``os.cpu_count()``); 1 runs in this process.
            With ``dask='local'`` the number of Dask workers.
        chunk_size: Cases per chunk (default :func:`default_chunk_size`). Results depend
            neither on it nor on ``workers`` or ``dask`` (each case advances on its own).
        cache_dir: Folder for finished chunks (``<chunk_key>.npz``); None disables caching.
        resume: Load chunks already in ``cache_dir`` instead of recomputing them.
        dask: None (local processes), ``'local'`` (start a Dask LocalCluster), a scheduler
            address such as ``'tcp://host:8786'``, or an existing ``distributed.Client``.
            Workers must be able to import flapwing_sim. Results are identical to the local
            pool: each chunk is the same :func:`run_chunk` call.
        cycles: Run every case exactly this many cycles instead of to settled state.
        progress: Called as ``progress(cases_done, cases_total)`` after loading the cache and
            after each finished chunk.

    Returns:
        The table and run statistics.

    Raises:
        ParameterError: A case is invalid (e.g. a mapped GJ or f out of range).
    """
    start = time.perf_counter()
    cases = grid.cases()
    n_workers = max(1, workers if workers is not None else (os.cpu_count() or 1))
    cache = Path(cache_dir) if cache_dir is not None else None
    if cache is not None or dask is not None:
        chunks, keys = plan_sweep(grid, chunk_size, cycles, cases)
    else:
        # the keys only name cache files and Dask tasks (hashing every case costs ~0.1 s)
        chunks, keys = _sweep_chunks(grid, chunk_size, cases), []
    done: dict[int, Table] = {}
    if cache is not None and resume:
        for k, (members, key) in enumerate(zip(chunks, keys, strict=True)):
            path = cache / f'{key}.npz'
            if path.is_file():
                table = _load_chunk(path, len(members))
                if table is not None:
                    done[k] = table
    cached = len(done)
    total = len(cases)
    count = sum(len(chunks[k]) for k in done)
    if progress is not None:
        progress(count, total)

    def finish(k: int, table: Table) -> None:
        nonlocal count
        done[k] = table
        if cache is not None:
            _save_chunk(cache / f'{keys[k]}.npz', table)
        count += len(chunks[k])
        if progress is not None:
            progress(count, total)

    pending = [k for k in range(len(chunks)) if k not in done]
    payloads = {k: [cases[i] for i in chunks[k]] for k in pending}
    if not pending:
        backend = 'cache'
    elif dask is not None:
        backend = _run_dask(dask, n_workers, pending, payloads, keys, cycles, finish)
    elif n_workers > 1 and len(pending) > 1:
        backend = _run_pool(min(n_workers, len(pending)), pending, payloads, cycles, finish)
    else:
        backend = 'serial'
        for k in pending:
            finish(k, run_chunk(payloads[k], cycles))

    table = _input_columns(grid, cases)
    order = np.concatenate([np.asarray(c, dtype=np.intp) for c in chunks])
    for name in (*METRIC_COLUMNS, *RUN_COLUMNS):
        merged = np.concatenate([done[k][name] for k in range(len(chunks))])
        column = np.empty_like(merged)
        column[order] = merged
        table[name] = column
    return SweepResult(
        grid=grid,
        table=table,
        chunks_total=len(chunks),
        chunks_run=len(chunks) - cached,
        chunks_cached=cached,
        elapsed=time.perf_counter() - start,
        backend=backend,
    )


def _run_pool(
    workers: int,
    pending: list[int],
    payloads: Mapping[int, list[ModelParams]],
    cycles: int | None,
    finish: Callable[[int, Table], None],
) -> str:
    """Run pending chunks in a local process pool, feeding ``finish`` as they complete."""
    pool = concurrent.futures.ProcessPoolExecutor(workers)
    try:
        futures = {pool.submit(run_chunk, payloads[k], cycles): k for k in pending}
        for fut in concurrent.futures.as_completed(futures):
            finish(futures[fut], fut.result())
    except BaseException:
        # Interrupted (Ctrl-C) or a failed chunk: do not wait for queued chunks; the finished
        # ones are already in the cache, so a rerun resumes from there.
        pool.shutdown(wait=False, cancel_futures=True)
        raise
    pool.shutdown()
    return f'processes:{workers}'


def _run_dask(
    dask: object,
    workers: int,
    pending: list[int],
    payloads: Mapping[int, list[ModelParams]],
    keys: Sequence[str],
    cycles: int | None,
    finish: Callable[[int, Table], None],
) -> str:
    """Run pending chunks with ``client.map`` and feed them to ``finish`` as they complete."""
    client, owned = _backend_client(dask, workers)
    try:
        from distributed import as_completed

        address = getattr(getattr(client, 'scheduler', None), 'address', None) or str(dask)
        futures = client.map(
            run_chunk,
            [payloads[k] for k in pending],
            [cycles] * len(pending),
            key=[f'flapwing-sweep-{keys[k]}' for k in pending],
        )
        index = {f.key: k for f, k in zip(futures, pending, strict=True)}
        for fut in as_completed(futures):
            finish(index[fut.key], fut.result())
            fut.release()
        return f'dask:{address}'
    finally:
        for item in owned:
            item.close()


# ------------------------------------------------------------------------------- optimum
@dataclass(frozen=True, eq=False)
class OptimumCurve:
    """Location of the maximum of a metric along the y axis, for every x value.

    Attributes:
        metric: Table column maximised, e.g. ``'thrust_coefficient'``.
        x_key: Key of the x axis.
        y_key: Key of the y axis (searched).
        x: x values, shape (nx,).
        y_opt: Refined y at the maximum, (nx,); NaN where no valid point.
        value_opt: Refined maximum value, (nx,); NaN where no valid point.
        index: Grid index iy of the best sample, (nx,); -1 where no valid point.
        interior: The best sample is not at an end of the y axis (so the maximum is bracketed
            and refined), (nx,).
    """

    metric: str
    x_key: str
    y_key: str
    x: FloatArray
    y_opt: FloatArray
    value_opt: FloatArray
    index: NDArray[np.intp]
    interior: NDArray[np.bool_]

    def to_json(self) -> dict[str, Any]:
        """JSON-ready dict (NaN as null)."""
        return {
            'metric': self.metric,
            'x_key': self.x_key,
            'y_key': self.y_key,
            'x': _json_list(self.x),
            'y_opt': _json_list(self.y_opt),
            'value_opt': _json_list(self.value_opt),
            'index': self.index.tolist(),
            'interior': self.interior.tolist(),
        }


def _json_list(values: NDArray[Any]) -> list[float | None]:
    return [float(v) if math.isfinite(v) else None for v in values]


def _parabola_vertex(u: FloatArray, v: FloatArray) -> tuple[float, float]:
    """Vertex of the parabola through three points (u non-uniform allowed)."""
    d0, d2 = u[1] - u[0], u[1] - u[2]
    den = d0 * (v[1] - v[2]) - d2 * (v[1] - v[0])
    if den == 0.0:
        return float(u[1]), float(v[1])
    us = u[1] - 0.5 * (d0 * d0 * (v[1] - v[2]) - d2 * d2 * (v[1] - v[0])) / den
    # Value of the Lagrange interpolant at the vertex.
    l0 = (us - u[1]) * (us - u[2]) / ((u[0] - u[1]) * (u[0] - u[2]))
    l1 = (us - u[0]) * (us - u[2]) / ((u[1] - u[0]) * (u[1] - u[2]))
    l2 = (us - u[0]) * (us - u[1]) / ((u[2] - u[0]) * (u[2] - u[1]))
    return float(us), float(l0 * v[0] + l1 * v[1] + l2 * v[2])


def optimum_curve(
    result: SweepResult, metric: str = 'thrust_coefficient', *, settled_only: bool = True
) -> OptimumCurve:
    """Optimal y per x value: argmax of ``metric`` along y with parabolic refinement.

    For the default grid this is the optimal-stiffness curve k_W*(f_R). The parabola through
    the best sample and its two neighbours is fitted in log10(y) for a log axis (linear
    otherwise); a maximum at an end of the axis is reported unrefined with ``interior`` False.

    Args:
        result: A sweep.
        metric: Column to maximise (e.g. ``'thrust_coefficient'``, ``'propulsive_efficiency'``).
        settled_only: Ignore cases that did not settle (their last cycle is not periodic).

    Returns:
        The curve.

    Raises:
        KeyError: Unknown column.
    """
    grid = result.grid
    values = result.grid_values(metric).astype(float)
    valid = np.isfinite(values)
    if settled_only:
        valid &= result.grid_values('settled').astype(bool)
    y = grid.y.values
    u = np.log10(y) if grid.y.log else y
    nx, ny = grid.shape
    y_opt = np.full(nx, np.nan)
    v_opt = np.full(nx, np.nan)
    index = np.full(nx, -1, dtype=np.intp)
    interior = np.zeros(nx, dtype=bool)
    for i in range(nx):
        if not valid[i].any():
            continue
        row = np.where(valid[i], values[i], -np.inf)
        j = int(np.argmax(row))
        index[i] = j
        y_opt[i], v_opt[i] = y[j], values[i, j]
        if 0 < j < ny - 1 and valid[i, j - 1] and valid[i, j + 1]:
            interior[i] = True
            us, vs = _parabola_vertex(u[j - 1 : j + 2], values[i, j - 1 : j + 2])
            y_opt[i] = 10.0**us if grid.y.log else us
            v_opt[i] = vs
    return OptimumCurve(metric, grid.x.key, grid.y.key, grid.x.values, y_opt, v_opt, index,
                        interior)  # fmt: skip


# -------------------------------------------------------------------------------- trends
@dataclass(frozen=True)
class TrendCheck:
    """One trend of the map compared with what the paper reports.

    Attributes:
        name: Identifier, e.g. ``'efficiency_peak_vs_frequency'``.
        description: What is correlated with what.
        paper: What the paper reports (Section 8 / Figs. 18-19).
        expected: Sign the paper implies (+1 rises, -1 falls).
        statistic: Spearman rank correlation (NaN with fewer than 3 points).
        points: Number of points used.
        observed: ``'rises'``, ``'falls'`` or ``'no clear trend'`` (|rho| < 0.5).
        agrees: The observed direction is the paper's.
    """

    name: str
    description: str
    paper: str
    expected: int
    statistic: float
    points: int
    observed: str
    agrees: bool

    def to_json(self) -> dict[str, Any]:
        """JSON-ready dict."""
        out: dict[str, Any] = dict(self.__dict__)
        out['statistic'] = self.statistic if math.isfinite(self.statistic) else None
        return out


def spearman(a: Iterable[float], b: Iterable[float]) -> float:
    """Spearman rank correlation of two equal-length sequences (NaN for < 3 points)."""
    x = np.asarray(list(a), dtype=float)
    y = np.asarray(list(b), dtype=float)
    if x.size < 3:
        return math.nan
    from scipy.stats import rankdata

    rx, ry = rankdata(x), rankdata(y)
    sx, sy = rx.std(), ry.std()
    if sx == 0.0 or sy == 0.0:
        return 0.0
    return float(np.mean((rx - rx.mean()) * (ry - ry.mean())) / (sx * sy))


def _trend(
    name: str, description: str, paper: str, expected: int, a: FloatArray, b: FloatArray
) -> TrendCheck:
    ok = np.isfinite(a) & np.isfinite(b)
    rho = spearman(a[ok], b[ok])
    if not math.isfinite(rho) or abs(rho) < TREND_THRESHOLD:
        observed = 'no clear trend'
    else:
        observed = 'rises' if rho > 0 else 'falls'
    agrees = math.isfinite(rho) and expected * rho >= TREND_THRESHOLD
    return TrendCheck(name, description, paper, expected, rho, int(ok.sum()), observed, agrees)


def trend_checks(result: SweepResult, *, settled_only: bool = True) -> tuple[TrendCheck, ...]:
    """The paper's Section 8 trends, measured on the map (rank correlations).

    Rows are x values (f_R on the default grid), columns y values (k_W). Checks:

    * ``thrust_optimum_vs_x``: y at the C_F maximum (interior, C_F > 0) against x.
    * ``thrust_optimum_GJ_vs_x`` (y = k_W only): the physical stiffness GJ* = k_W* m f^2 S^1.5
      at that maximum against x.
    * ``efficiency_optimum_vs_x``: y at the eta_P maximum against x.
    * ``efficiency_peak_vs_x``: the maximum of eta_P over y against x.
    * ``peak_efficiency_vs_y``: the maximum of eta_P over x against y.
    * ``thrust_interior_maximum``: fraction of rows with positive thrust whose C_F maximum
      is interior (statistic = fraction, agrees if >= 0.9).

    Args:
        result: A sweep.
        settled_only: Ignore unsettled cases.

    Returns:
        The checks (see :class:`TrendCheck`).
    """
    grid = result.grid
    xk, yk = grid.x.key, grid.y.key
    x = grid.x.values
    ylog = np.log10 if grid.y.log else np.asarray
    thrust = optimum_curve(result, 'thrust_coefficient', settled_only=settled_only)
    eff = optimum_curve(result, 'propulsive_efficiency', settled_only=settled_only)
    good = thrust.interior & (thrust.value_opt > 0.0)
    checks = [
        _trend(
            'thrust_optimum_vs_x',
            f'{yk} at the thrust-coefficient maximum against {xk}',
            'optimal stiffness rises with frequency ("increasing frequency will result in more '
            'thrust coefficient, which corresponds to wing higher torsional stiffness")',
            +1,
            x[good],
            ylog(thrust.y_opt[good]),
        )
    ]
    if yk == 'k_W':
        f = result.grid_values('kinematics.frequency')[:, 0]
        m = result.grid_values('wing_mass')[:, 0]
        s = result.grid_values('wing_area')[:, 0]
        gj = thrust.y_opt * m * f * f * s**1.5
        checks.append(
            _trend(
                'thrust_optimum_GJ_vs_x',
                f'physical GJ* = k_W* m f^2 S^1.5 at the thrust maximum against {xk}',
                'the optimum frequency of a given wing rises as it gets stiffer',
                +1,
                x[good],
                np.log10(gj[good]),
            )
        )
    eff_ok = np.isfinite(eff.value_opt) & (eff.value_opt > 0.0)
    checks += [
        _trend(
            'efficiency_optimum_vs_x',
            f'{yk} at the propulsive-efficiency maximum against {xk}',
            'stiffness must change with frequency to stay efficient (direction implied: '
            'stiffer at higher frequency)',
            +1,
            x[eff.interior & eff_ok],
            ylog(eff.y_opt[eff.interior & eff_ok]),
        ),
        _trend(
            'efficiency_peak_vs_x',
            f'maximum over {yk} of the propulsive efficiency against {xk}',
            'efficiency decreases when frequency gets higher (Fig. 19)',
            -1,
            x[eff_ok],
            eff.value_opt[eff_ok],
        ),
    ]
    eta = result.grid_values('propulsive_efficiency').astype(float)
    if settled_only:
        eta = np.where(result.grid_values('settled').astype(bool), eta, np.nan)
    with np.errstate(all='ignore'):
        finite_cols = np.isfinite(eta).any(axis=0)
        col_peak = np.full(grid.y.size, np.nan)
        col_peak[finite_cols] = np.nanmax(eta[:, finite_cols], axis=0)
    ok_cols = np.isfinite(col_peak) & (col_peak > 0.0)
    checks.append(
        _trend(
            'peak_efficiency_vs_y',
            f'maximum over {xk} of the propulsive efficiency against {yk}',
            'peak propulsive efficiency rises with stiffness (Section 8, Conclusion)',
            +1,
            ylog(grid.y.values[ok_cols]),
            col_peak[ok_cols],
        )
    )
    rows = np.isfinite(thrust.value_opt) & (thrust.value_opt > 0.0)
    frac = float(np.mean(thrust.interior[rows])) if rows.any() else math.nan
    checks.append(
        TrendCheck(
            'thrust_interior_maximum',
            f'fraction of {xk} rows with positive thrust whose C_F maximum over {yk} is interior',
            'neither a membrane-soft nor a rigid wing gives useful thrust (interior optimum)',
            +1,
            frac,
            int(rows.sum()),
            'interior' if math.isfinite(frac) and frac >= 0.9 else 'not always interior',
            math.isfinite(frac) and frac >= 0.9,
        )
    )
    return tuple(checks)


# ----------------------------------------------------------------------------------- I/O
def write_table_csv(table: Mapping[str, NDArray[Any]], path: str | Path) -> None:
    """Write a tidy table as CSV (header = column names; floats with repr precision).

    Args:
        table: ``{column: (rows,)}``.
        path: Output file.
    """
    names = list(table)
    rows = len(next(iter(table.values()))) if names else 0
    with Path(path).open('w', newline='', encoding='utf-8') as fh:
        writer = csv.writer(fh)
        writer.writerow(names)
        cols = [table[n].tolist() for n in names]
        for r in range(rows):
            writer.writerow([_csv_cell(col[r]) for col in cols])


def _csv_cell(value: object) -> object:
    if isinstance(value, bool):
        return int(value)
    if isinstance(value, float) and not math.isfinite(value):
        return 'nan' if math.isnan(value) else ('inf' if value > 0 else '-inf')
    return value


def save_table_npz(result: SweepResult, path: str | Path) -> None:
    """Save the table (one array per column) plus ``__grid__`` (JSON of the grid)."""
    columns = cast(dict[str, Any], result.table)
    np.savez_compressed(path, __grid__=np.asarray(json.dumps(result.grid.describe())), **columns)


def load_table_npz(path: str | Path) -> tuple[Table, dict[str, Any]]:
    """Load a table written by :func:`save_table_npz`.

    Returns:
        ``(table, grid description)``.
    """
    with np.load(path, allow_pickle=False) as data:
        table = {name: data[name] for name in data.files if name != '__grid__'}
        grid = json.loads(str(data['__grid__'])) if '__grid__' in data.files else {}
    return table, grid


def definitions() -> dict[str, str]:
    """All definitions an output should quote: the groups and the axis mappings."""
    return {**GROUP_DEFINITIONS, **{f'axis {k}': v for k, v in MAPPING_DEFINITIONS.items()}}
