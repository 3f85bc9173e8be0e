"""Wing loads for the virtual rig: a small protocol and two implementations.

The virtual rig asks a :class:`LoadModel` for the vehicle-total wing loads at a flap phase and a
flap frequency, many samples at a time. :class:`TableLoadModel` precomputes settled cycles on a
frequency grid (from the model core of flapwing_sim, see :meth:`TableLoadModel.from_core`) and
interpolates; :class:`HarmonicLoadModel` is an analytic stand-in with the right harmonic structure
for tests and for running without the core.

Phase convention (model.md, Kinematics): flap angle gamma = A sin(phase) + gamma_0. The wing passes
its mean angle moving up at phase 0 (mid-upstroke), reaches the top at pi/2, and the downstroke
runs over phase in (pi/2, 3 pi/2).
"""

from __future__ import annotations

import hashlib
import json
import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol, runtime_checkable

import numpy as np
import numpy.typing as npt

from flapwing_rig.errors import ConfigError

__all__ = [
    'DEFAULT_FREQUENCIES_HZ',
    'HarmonicLoadModel',
    'LoadModel',
    'TableLoadModel',
    'table_from_core',
]

FloatArray = npt.NDArray[np.float64]
TWO_PI = 2.0 * math.pi


@runtime_checkable
class LoadModel(Protocol):
    """Vehicle-total wing loads as a function of flap phase and flap frequency."""

    def loads(
        self, phase_rad: npt.ArrayLike, frequency_hz: npt.ArrayLike
    ) -> tuple[FloatArray, FloatArray, FloatArray]:
        """Loads at each (phase, frequency) pair (arguments broadcast together).

        Args:
            phase_rad: Flap phase [rad], any real value (periodic in 2 pi).
            frequency_hz: Flap frequency [Hz], >= 0.

        Returns:
            ``(thrust_N, lift_N, power_W)``: thrust (body x, + forward) [N], lift (body z, + up)
            [N] and mechanical power into both wings [W], arrays of the broadcast shape.
        """
        ...


@dataclass(frozen=True)
class HarmonicLoadModel:
    """Analytic stand-in for the model core: a plausible settled cycle, not a physical model.

    Shapes follow model.md's hard facts for a symmetric stroke: thrust and power contain only even
    harmonics of f (here the 0th and 2nd), lift only odd ones (the 1st), mean lift zero. The
    magnitudes are invented bench-plausible values for the paper's 230 g vehicle; the mean thrust
    curve imitates the paper's Fig. 8 (dead band below ~2 Hz, quasi-linear to ~7 Hz, then
    saturating).

    Attributes:
        thrust_slope_n_per_hz: Slope of mean thrust above the dead band [N/Hz] (invented).
        dead_band_hz: Frequency below which little thrust is produced [Hz] (paper Fig. 8: ~2 Hz).
        thrust_saturation_n: Mean thrust the curve saturates towards [N] (invented).
        lift_amplitude_5hz_n: Lift amplitude at 5 Hz [N], scales with f^2 (invented).
        power_mean_5hz_w: Mean mechanical power at 5 Hz [W], scales with f^3 (invented).
    """

    thrust_slope_n_per_hz: float = 0.06
    dead_band_hz: float = 2.0
    thrust_saturation_n: float = 0.40
    lift_amplitude_5hz_n: float = 0.60
    power_mean_5hz_w: float = 1.5

    def mean_thrust(self, frequency_hz: npt.ArrayLike) -> FloatArray:
        """Mean thrust over a cycle [N] at ``frequency_hz`` [Hz]."""
        f = np.maximum(np.asarray(frequency_hz, dtype=float), 0.0)
        # softplus smooths the dead-band corner (width 0.3 Hz); tanh gives the saturation.
        ramp = 0.3 * np.logaddexp(0.0, (f - self.dead_band_hz) / 0.3)
        linear = self.thrust_slope_n_per_hz * (ramp + 0.05 * f)
        sat = self.thrust_saturation_n
        return np.asarray(sat * np.tanh(linear / sat), dtype=float)

    def loads(
        self, phase_rad: npt.ArrayLike, frequency_hz: npt.ArrayLike
    ) -> tuple[FloatArray, FloatArray, FloatArray]:
        """See :meth:`LoadModel.loads`."""
        phase, f = np.broadcast_arrays(
            np.asarray(phase_rad, dtype=float), np.asarray(frequency_hz, dtype=float)
        )
        f = np.maximum(f, 0.0)
        scale = (f / 5.0) ** 2
        thrust = self.mean_thrust(f) * (1.0 - np.cos(2.0 * phase))
        # Lift peaks mid-downstroke (phase pi): the wing moving down pushes air down.
        lift = -self.lift_amplitude_5hz_n * scale * np.cos(phase)
        power = self.power_mean_5hz_w * scale * (f / 5.0) * (1.0 - np.cos(2.0 * phase))
        return np.asarray(thrust), np.asarray(lift), np.asarray(power)


@dataclass(frozen=True, eq=False)
class TableLoadModel:
    """Loads tabulated over (frequency, phase) and interpolated (linear in both; periodic phase).

    Attributes:
        frequencies_hz: Increasing frequency grid [Hz], shape (nf,). Outside it the nearest row
            is used, except that the loads scale to zero between 0 Hz and the first grid point
            when the grid does not contain 0 Hz (no flapping, no loads).
        thrust_n: Thrust table [N], shape (nf, nphase), phase grid 2 pi k / nphase.
        lift_n: Lift table [N], shape (nf, nphase).
        power_w: Mechanical power table [W], shape (nf, nphase).
        source: Free text saying where the table came from (kept in saved files).
    """

    frequencies_hz: FloatArray
    thrust_n: FloatArray
    lift_n: FloatArray
    power_w: FloatArray
    source: str = ''
    _stack: FloatArray = field(init=False, repr=False)

    def __post_init__(self) -> None:
        f = np.asarray(self.frequencies_hz, dtype=float)
        if f.ndim != 1 or f.size < 1 or np.any(np.diff(f) <= 0) or f[0] < 0:
            msg = f'TableLoadModel.frequencies_hz={f!r} must be a non-empty increasing grid >= 0'
            raise ConfigError(msg)
        for name in ('thrust_n', 'lift_n', 'power_w'):
            table = np.asarray(getattr(self, name), dtype=float)
            if table.ndim != 2 or table.shape[0] != f.size or table.shape[1] < 4:
                msg = (
                    f'TableLoadModel.{name} has shape {table.shape}; expected ({f.size}, nphase)'
                    ' with nphase >= 4'
                )
                raise ConfigError(msg)
            if not np.all(np.isfinite(table)):
                msg = f'TableLoadModel.{name} contains non-finite values'
                raise ConfigError(msg)
            object.__setattr__(self, name, table)
        object.__setattr__(self, 'frequencies_hz', f)
        # One stacked table (3, nf, nphase + 1) with the first phase column repeated at the end,
        # so the periodic interpolation needs no modulo on the upper index.
        stacked = np.stack([self.thrust_n, self.lift_n, self.power_w])
        object.__setattr__(self, '_stack', np.concatenate([stacked, stacked[:, :, :1]], axis=2))

    @property
    def n_phase(self) -> int:
        """Number of phase samples per cycle."""
        return int(self.thrust_n.shape[1])

    def loads(
        self, phase_rad: npt.ArrayLike, frequency_hz: npt.ArrayLike
    ) -> tuple[FloatArray, FloatArray, FloatArray]:
        """See :meth:`LoadModel.loads`."""
        phase, f = np.broadcast_arrays(
            np.asarray(phase_rad, dtype=float), np.asarray(frequency_hz, dtype=float)
        )
        grid = self.frequencies_hz
        stack = self._stack
        n_phase = self.n_phase
        u = np.mod(phase, TWO_PI) * (n_phase / TWO_PI)
        j = np.minimum(u.astype(np.intp), n_phase - 1)
        wu = u - j
        fc = np.clip(f, grid[0], grid[-1])
        i = np.clip(np.searchsorted(grid, fc, side='right') - 1, 0, grid.size - 1)
        i1 = np.minimum(i + 1, grid.size - 1)
        span = grid[i1] - grid[i]
        wf = np.divide(fc - grid[i], span, out=np.zeros_like(fc), where=span > 0)
        a = stack[:, i, j] * (1.0 - wu) + stack[:, i, j + 1] * wu
        b = stack[:, i1, j] * (1.0 - wu) + stack[:, i1, j + 1] * wu
        out = a * (1.0 - wf) + b * wf
        if grid[0] > 0:
            out = out * np.clip(np.maximum(f, 0.0) / grid[0], 0.0, 1.0)
        return out[0], out[1], out[2]

    @classmethod
    def from_function(
        cls,
        fn: Callable[[FloatArray, float], tuple[FloatArray, FloatArray, FloatArray]],
        frequencies_hz: Sequence[float] | FloatArray,
        n_phase: int = 128,
        source: str = '',
    ) -> TableLoadModel:
        """Tabulate ``fn(phase_grid, f)`` on a frequency grid.

        Args:
            fn: Returns (thrust_N, lift_N, power_W) arrays of shape (n_phase,) for one frequency.
            frequencies_hz: Increasing frequency grid [Hz].
            n_phase: Phase samples per cycle.
            source: Provenance text.

        Returns:
            The table model.
        """
        phase: FloatArray = np.arange(n_phase, dtype=np.float64) * (TWO_PI / n_phase)
        rows = [fn(phase, float(f)) for f in frequencies_hz]
        return cls(
            np.asarray(frequencies_hz, dtype=float),
            np.array([r[0] for r in rows], dtype=float),
            np.array([r[1] for r in rows], dtype=float),
            np.array([r[2] for r in rows], dtype=float),
            source,
        )

    def save(self, path: str | Path) -> None:
        """Write the table to an ``.npz`` file (a cache for :meth:`from_core`)."""
        np.savez(
            Path(path),
            frequencies_hz=self.frequencies_hz,
            thrust_n=self.thrust_n,
            lift_n=self.lift_n,
            power_w=self.power_w,
            source=np.array(self.source),
        )

    @classmethod
    def load(cls, path: str | Path) -> TableLoadModel:
        """Read a table written by :meth:`save`."""
        with np.load(Path(path), allow_pickle=False) as data:
            return cls(
                data['frequencies_hz'],
                data['thrust_n'],
                data['lift_n'],
                data['power_w'],
                str(data['source']),
            )

    @classmethod
    def from_core(cls, *args: Any, **kwargs: Any) -> TableLoadModel:
        """Tabulate settled cycles of the flapwing_sim model core (:func:`table_from_core`)."""
        return table_from_core(*args, **kwargs)


DEFAULT_FREQUENCIES_HZ: tuple[float, ...] = tuple(float(f) for f in np.arange(0.0, 12.01, 0.5))
"""0-12 Hz in 0.5 Hz steps: the paper's Table 1 range (0-10 Hz) plus the virtual motor's limit."""


def table_from_core(
    params: Any = None,
    *,
    overrides: Mapping[str, object] | None = None,
    frequencies_hz: Sequence[float] = DEFAULT_FREQUENCIES_HZ,
    n_phase: int = 128,
    settle_tol: float = 1e-3,
    max_cycles: int = 40,
    cache: str | Path | None = None,
) -> TableLoadModel:
    """Tabulate settled cycles of the model core on a frequency grid.

    The rows come from the core's settled-cycle table (``flapwing_sim.core.tables.load_table``:
    one :func:`~flapwing_sim.core.simulation.run_batch` over the flapping frequencies, with the
    core's settle test and step guard, every row at the largest steps per cycle any row needs),
    evaluated on ``n_phase`` equally spaced flap phases through each cycle's band-limited
    interpolant. The 0 Hz row is zero: a static stand has no airflow without flapping, whatever
    the model's forward speed (the paper's bench speed was an induced-flow tuning parameter,
    Sec. 7).

    Args:
        params: ``flapwing_sim.core.params.ModelParams`` (None: the core's defaults, which equal
            its ``config/reference_vehicle.yaml``).
        overrides: Dotted parameter overrides (e.g. ``{'flight.forward_speed': 3.0}``).
        frequencies_hz: Increasing frequency grid [Hz], >= 0.
        n_phase: Phase samples per cycle in the table.
        settle_tol: The core's settle tolerance (``numerics.settle_tolerance``).
        max_cycles: Cycles after which a row stops unsettled (``numerics.max_cycles``; its last
            cycle is used anyway and the table's ``source`` says so).
        cache: Optional ``.npz`` path: reused when it was made from the same inputs.

    Returns:
        The table (``source`` names the inputs and the cycles needed).

    Raises:
        ConfigError: A bad grid or parameter, or a case whose run failed (e.g. diverged).
    """
    from flapwing_sim.core.params import ModelParams, load_params
    from flapwing_sim.core.tables import TableLoads, load_table
    from flapwing_sim.errors import ParameterError

    base: ModelParams = params if params is not None else load_params()
    try:
        base = base.with_values(
            {
                **(overrides or {}),
                'numerics.settle_tolerance': float(settle_tol),
                'numerics.max_cycles': int(max_cycles),
                'numerics.min_cycles': min(base.numerics.min_cycles, int(max_cycles)),
            }
        )
    except ParameterError as err:
        raise ConfigError(str(err)) from err
    grid = np.asarray(frequencies_hz, dtype=float)
    if grid.ndim != 1 or grid.size < 1 or np.any(np.diff(grid) <= 0) or grid[0] < 0:
        msg = f'frequencies_hz={frequencies_hz!r} must be an increasing grid >= 0'
        raise ConfigError(msg)
    key = _cache_key(base.to_flat(), grid, n_phase)
    if cache is not None and Path(cache).is_file():
        cached = TableLoadModel.load(cache)
        if cached.source.startswith(key):
            return cached

    rows = np.flatnonzero(grid > 0)
    thrust = np.zeros((grid.size, n_phase))
    lift = np.zeros((grid.size, n_phase))
    power = np.zeros((grid.size, n_phase))
    note = 'no flapping frequencies'
    if rows.size:
        core = load_table(base, grid[rows].tolist())
        failed = [(float(f), e) for f, e in zip(core.frequencies, core.errors, strict=True) if e]
        if failed:
            msg = f'model core failed at f = {[f for f, _ in failed]} Hz: {failed[0][1]}'
            raise ConfigError(msg)
        # Each row's band-limited interpolant, sum_k Re(c_k e^{i k theta}), at the table phases
        # (load_table's rows are the ascending flapping frequencies, as grid[rows]).
        phase = np.arange(n_phase) * (TWO_PI / n_phase)
        basis = np.exp(1j * np.outer(np.arange(core.coefficients.shape[-1]), phase))  # (K, P)
        signals = {name: i for i, name in enumerate(TableLoads._fields)}
        for dest, name in ((thrust, 'thrust'), (lift, 'lift'), (power, 'power')):
            dest[rows] = np.real(core.coefficients[signals[name]] @ basis)
        steps = core.params.numerics.steps_per_cycle
        settled = 'settled' if bool(np.all(core.settled)) else 'NOT settled'
        note = f'{settled} after {int(core.cycles_run.max())} cycles, {steps} steps/cycle'
    source = f'{key} flapwing_sim core, {note}'
    table = TableLoadModel(grid, thrust, lift, power, source)
    if cache is not None:
        table.save(cache)
    return table


def _cache_key(flat: Mapping[str, object], grid: FloatArray, n_phase: int) -> str:
    inputs = {
        'params': {k: str(v) for k, v in flat.items()},
        'grid': grid.tolist(),
        'n': n_phase,
        'table': 2,  # the rows' generator: 2 = core.tables.load_table (run_batch)
    }
    text = json.dumps(inputs, sort_keys=True)
    return 'core:' + hashlib.sha256(text.encode()).hexdigest()[:16]
