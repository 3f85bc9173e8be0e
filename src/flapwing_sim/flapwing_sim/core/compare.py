"""Compare measured and simulated loads: alignment, per-window and per-cycle metrics, streaming.

ROS-free (numpy/scipy only). The estimator node feeds :class:`WindowedComparator` sample by
sample; the offline ``validate`` tool calls :func:`compare_window` and :func:`compare_cycles`.
Conventions (time shift sign, harmonic phase) are those of :mod:`flapwing_sim.core.signals`:

- ``time_shift`` [s]: the bench lags the simulation by it:
  ``measured(t + time_shift) ≈ simulated(t)``.
  Every metric is computed after removing it (pass ``time_shift=0.0`` for stamps-only alignment),
  so the reported phase differences are what remains after the paper's time shift (Section 7).
- Phases: sine convention ``x ≈ a_0 + Σ M_k sin(k θ + φ_k)``, ``θ = 2π f (t − t_origin)``;
  differences are measured minus simulated, wrapped to (−π, π]; a positive difference means the
  measured harmonic leads.
- Normalised RMSE is RMSE divided by the peak-to-peak range (max − min) of the *measured* signal
  over the same samples (NaN when that range is zero).
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Sequence
from dataclasses import dataclass, replace
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from flapwing_sim.core.signals import (
    DEFAULT_HARMONICS,
    FloatArray,
    Harmonics,
    SignalError,
    TimeShift,
    as_stamped,
    estimate_time_shift,
    fit_harmonics_multi,
    median_sample_period,
    resample_common,
    wrap_phase,
)

#: Default gap tolerance: a stamp spacing above this many median spacings is a dropout, not jitter.
DEFAULT_MAX_GAP_PERIODS = 5.0

CHANNELS = ('thrust', 'lift')

#: Any real floating array is accepted on input; it is stored as float64.
InputArray = NDArray[np.floating[Any]]


@dataclass(frozen=True, eq=False)
class LoadSeries:
    """Stamped vehicle-total loads (both wings), as published on ``*/wrench``.

    Attributes:
        t: Stamps [s], shape (n,), strictly increasing.
        thrust: Thrust F_X [N] (+ forward, ``force.x``), shape (n,).
        lift: Lift F_Z [N] (+ up, ``force.z``), shape (n,).
    """

    t: InputArray
    thrust: InputArray
    lift: InputArray

    def __post_init__(self) -> None:
        t, x = as_stamped(self.t, np.column_stack(_pair(self.thrust, self.lift)), name='loads')
        object.__setattr__(self, 't', t)
        object.__setattr__(self, 'thrust', np.ascontiguousarray(x[:, 0]))
        object.__setattr__(self, 'lift', np.ascontiguousarray(x[:, 1]))

    @property
    def values(self) -> FloatArray:
        """Thrust and lift as columns [N], shape (n, 2)."""
        return np.column_stack([self.thrust, self.lift])

    def __len__(self) -> int:
        return int(self.t.size)

    def between(self, start: float, end: float) -> LoadSeries:
        """The samples with ``start <= t <= end`` [s].

        Raises:
            SignalError: If fewer than 2 samples remain.
        """
        sel = (self.t >= start) & (self.t <= end)
        return LoadSeries(self.t[sel], self.thrust[sel], self.lift[sel])


def _pair(a: ArrayLike, b: ArrayLike) -> tuple[FloatArray, FloatArray]:
    a_arr = np.asarray(a, dtype=np.float64)
    b_arr = np.asarray(b, dtype=np.float64)
    if a_arr.shape != b_arr.shape or a_arr.ndim != 1:
        msg = f'thrust and lift must be 1-D arrays of one length, got {a_arr.shape}, {b_arr.shape}'
        raise SignalError(msg)
    return a_arr, b_arr


@dataclass(frozen=True)
class ChannelComparison:
    """Measured versus simulated metrics of one load channel over one window or cycle.

    Attributes:
        name: ``'thrust'`` or ``'lift'``.
        rmse: Root-mean-square of measured − simulated [N].
        nrmse: ``rmse`` / peak-to-peak range of the measured signal [-] (NaN if the range is 0).
        correlation: Pearson correlation of measured and simulated [-] (NaN if one is constant).
        mean_measured: Fitted mean a_0 of the measured signal [N] (least squares with the
            harmonics, so a fractional cycle does not bias it).
        mean_simulated: Fitted mean a_0 of the simulated signal [N].
        range_measured: Peak-to-peak range of the measured samples [N].
        range_simulated: Peak-to-peak range of the simulated samples [N].
        phase_f_measured: Phase φ_1 of the measured fundamental (f) [rad].
        phase_f_simulated: Phase φ_1 of the simulated fundamental [rad].
        phase_f_difference: ``phase_f_measured − phase_f_simulated`` wrapped to (−π, π] [rad].
        phase_2f_measured: Phase φ_2 of the measured 2f component [rad].
        phase_2f_simulated: Phase φ_2 of the simulated 2f component [rad].
        phase_2f_difference: ``phase_2f_measured − phase_2f_simulated`` wrapped [rad].
        harmonics_measured: Magnitudes M_0..M_K of the measured signal [N] (M_0 = |mean|,
            M_k the amplitude of harmonic k of f).
        harmonics_simulated: Magnitudes M_0..M_K of the simulated signal [N].
    """

    name: str
    rmse: float
    nrmse: float
    correlation: float
    mean_measured: float
    mean_simulated: float
    range_measured: float
    range_simulated: float
    phase_f_measured: float
    phase_f_simulated: float
    phase_f_difference: float
    phase_2f_measured: float
    phase_2f_simulated: float
    phase_2f_difference: float
    harmonics_measured: tuple[float, ...]
    harmonics_simulated: tuple[float, ...]

    @property
    def mean_difference(self) -> float:
        """``mean_measured − mean_simulated`` [N]."""
        return self.mean_measured - self.mean_simulated


@dataclass(frozen=True)
class WindowComparison:
    """Measured versus simulated loads over one window (several cycles) or one cycle.

    Attributes:
        window_start: First compared instant [s], simulation clock.
        window_end: Last compared instant [s], simulation clock.
        samples: Points of the common grid compared.
        sample_period: Spacing of the common grid [s].
        frequency: Flapping frequency used for the harmonics [Hz].
        cycles: ``(window_end − window_start) · frequency`` [-].
        t_origin: Phase-zero time of the reported phases [s], simulation clock.
        time_shift: Delay of the measurement removed before comparing [s]
            (``measured(t + time_shift)`` is compared with ``simulated(t)``).
        shift_estimate: The cross-correlation estimate when the shift was estimated, else None.
        thrust: Thrust metrics.
        lift: Lift metrics.
        excluded_cycles: Whole cycles of the window left out because a gap in either stream
            touched them (:class:`WindowedComparator`; the window is compared on its longest
            gap-free run of whole cycles).
    """

    window_start: float
    window_end: float
    samples: int
    sample_period: float
    frequency: float
    cycles: float
    t_origin: float
    time_shift: float
    shift_estimate: TimeShift | None
    thrust: ChannelComparison
    lift: ChannelComparison
    excluded_cycles: int = 0


def gap_free_span(
    start: float,
    end: float,
    frequency: float,
    stamps: Sequence[InputArray],
    max_gap_periods: float,
) -> tuple[float, float, int]:
    """The longest run of whole cycles in ``[start, end]`` that no stamp gap touches.

    Returns:
        ``(start, end, excluded)``: the run and how many of the window's cycles are left out
        (0 and the window itself when nothing is gapped; excluded = all when no cycle is free).
    """
    n = max(1, round((end - start) * frequency))
    period = (end - start) / n
    bad = np.zeros(n, dtype=bool)
    for t in stamps:
        if t.size < 3:
            continue
        steps = np.diff(t)
        limit = max_gap_periods * float(np.median(steps))
        for i in np.flatnonzero(steps > limit):
            k0 = math.floor((float(t[i]) - start) / period)
            k1 = math.floor((float(t[i + 1]) - start) / period)
            bad[max(k0, 0) : min(k1, n - 1) + 1] = True
    if not bad.any():
        return start, end, 0
    best, best_k, run, run_k = 0, 0, 0, 0
    for k in range(n):
        if bad[k]:
            run = 0
            continue
        if run == 0:
            run_k = k
        run += 1
        if run > best:
            best, best_k = run, run_k
    if best == 0:
        return start, end, n
    return start + best_k * period, start + (best_k + best) * period, n - best


def _check_gaps(name: str, t: InputArray, max_gap_periods: float) -> None:
    if t.size < 3:
        return
    steps = np.diff(t)
    period = float(np.median(steps))
    worst = float(np.max(steps))
    if worst > max_gap_periods * period:
        at = float(t[int(np.argmax(steps))])
        msg = (
            f'{name} has a gap of {worst!r} s after t = {at!r} s, more than '
            f'{max_gap_periods!r} median sample periods ({period!r} s)'
        )
        raise SignalError(msg)


def _channel(
    name: str,
    measured: FloatArray,
    simulated: FloatArray,
    fit_meas: Harmonics,
    fit_sim: Harmonics,
) -> ChannelComparison:
    err = measured - simulated
    rng_meas = float(np.ptp(measured))
    rmse = float(np.sqrt(np.mean(err**2)))
    if np.std(measured) > 0.0 and np.std(simulated) > 0.0:
        corr = float(np.corrcoef(measured, simulated)[0, 1])
    else:
        corr = math.nan
    has_2f = fit_meas.n_harmonics >= 2
    p2m = fit_meas.phases[2] if has_2f else math.nan
    p2s = fit_sim.phases[2] if has_2f else math.nan
    return ChannelComparison(
        name=name,
        rmse=rmse,
        nrmse=rmse / rng_meas if rng_meas > 0.0 else math.nan,
        correlation=corr,
        mean_measured=fit_meas.mean,
        mean_simulated=fit_sim.mean,
        range_measured=rng_meas,
        range_simulated=float(np.ptp(simulated)),
        phase_f_measured=fit_meas.phases[1],
        phase_f_simulated=fit_sim.phases[1],
        phase_f_difference=wrap_phase(fit_meas.phases[1] - fit_sim.phases[1]),
        phase_2f_measured=p2m,
        phase_2f_simulated=p2s,
        phase_2f_difference=wrap_phase(p2m - p2s) if has_2f else math.nan,
        harmonics_measured=fit_meas.magnitudes,
        harmonics_simulated=fit_sim.magnitudes,
    )


def _compare_on_grid(
    t: FloatArray,
    meas: FloatArray,
    sim: FloatArray,
    *,
    frequency: float,
    t_origin: float,
    n_harmonics: int,
    time_shift: float,
    shift_estimate: TimeShift | None,
) -> WindowComparison:
    fits_m = fit_harmonics_multi(t, meas, frequency, n_harmonics=n_harmonics, t_origin=t_origin)
    fits_s = fit_harmonics_multi(t, sim, frequency, n_harmonics=n_harmonics, t_origin=t_origin)
    chans = [
        _channel(name, meas[:, j], sim[:, j], fits_m[j], fits_s[j])
        for j, name in enumerate(CHANNELS)
    ]
    return WindowComparison(
        window_start=float(t[0]),
        window_end=float(t[-1]),
        samples=int(t.size),
        sample_period=float(t[1] - t[0]),
        frequency=float(frequency),
        cycles=float((t[-1] - t[0]) * frequency),
        t_origin=float(t_origin),
        time_shift=float(time_shift),
        shift_estimate=shift_estimate,
        thrust=chans[0],
        lift=chans[1],
    )


def _check_frequency(frequency: float) -> None:
    if not (math.isfinite(frequency) and frequency > 0.0):
        msg = f'frequency must be a finite positive flapping frequency in Hz, got {frequency!r}'
        raise SignalError(msg)


def align(
    measured: LoadSeries,
    simulated: LoadSeries,
    *,
    frequency: float,
    time_shift: float | None = None,
    max_shift: float | None = None,
    dt: float | None = None,
    start: float | None = None,
    end: float | None = None,
) -> tuple[FloatArray, FloatArray, FloatArray, float, TimeShift | None]:
    """Align the measurement to the simulation: by stamps, then by a (possibly estimated) shift.

    Args:
        measured: Bench loads.
        simulated: Model loads.
        frequency: Flapping frequency [Hz] (bounds the shift search to half a period).
        time_shift: Known delay of the measurement [s]; None estimates it from thrust and lift
            together (:func:`~flapwing_sim.core.signals.estimate_time_shift`).
        max_shift: Search bound [s]; default half a flapping period, ``0.5 / frequency``.
        dt: Common grid spacing [s]; default the smaller median stamp spacing.
        start: Optional first grid time [s], simulation clock.
        end: Optional last grid time [s], simulation clock.

    Returns:
        ``(t, measured_values, simulated_values, time_shift, estimate)``: grid times [s] (shape
        (n,)), measured and simulated thrust/lift columns [N] (shape (n, 2)), the shift removed
        [s] and the estimate (None when ``time_shift`` was given).

    Raises:
        SignalError: If the frequency is invalid or the signals do not overlap.
    """
    _check_frequency(frequency)
    estimate = None
    if time_shift is None:
        bound = 0.5 / frequency if max_shift is None else max_shift
        estimate = estimate_time_shift(
            simulated.t, simulated.values, measured.t, measured.values, max_shift=bound, dt=dt
        )
        time_shift = estimate.shift
    grid = resample_common(
        simulated.t,
        simulated.values,
        measured.t,
        measured.values,
        dt=dt,
        shift_b=time_shift,
        start=start,
        end=end,
    )
    return grid.t, grid.b, grid.a, float(time_shift), estimate


def compare_window(
    measured: LoadSeries,
    simulated: LoadSeries,
    *,
    frequency: float,
    time_shift: float | None = None,
    max_shift: float | None = None,
    dt: float | None = None,
    start: float | None = None,
    end: float | None = None,
    t_origin: float | None = None,
    n_harmonics: int = DEFAULT_HARMONICS,
    max_gap_periods: float = DEFAULT_MAX_GAP_PERIODS,
) -> WindowComparison:
    """Compare measured and simulated thrust and lift over one window.

    The measurement is aligned to the simulation by stamps and then by ``time_shift`` (estimated
    by cross-correlation when None), both are resampled onto a common grid over their overlap
    (clipped to ``[start, end]``), and every metric of :class:`ChannelComparison` is computed
    there.

    Args:
        measured: Bench loads (vehicle totals).
        simulated: Model loads (vehicle totals).
        frequency: Flapping frequency [Hz], > 0.
        time_shift: Known measurement delay [s]; None estimates it (see :func:`align`).
        max_shift: Bound of the shift search [s]; default half a flapping period.
        dt: Common grid spacing [s]; default the smaller median stamp spacing.
        start: First compared instant [s], simulation clock (default: start of the overlap).
        end: Last compared instant [s], simulation clock (default: end of the overlap).
        t_origin: Phase-zero time of the reported phases [s]; default the first grid time.
        n_harmonics: Highest harmonic of f fitted, >= 2 for the 2f phase.
        max_gap_periods: A stamp spacing above this many median spacings in either input raises.

    Returns:
        The window comparison.

    Raises:
        SignalError: On invalid, non-overlapping or gapped inputs.
    """
    _check_frequency(frequency)
    _check_gaps('measured', measured.t, max_gap_periods)
    _check_gaps('simulated', simulated.t, max_gap_periods)
    t, meas, sim, shift, estimate = align(
        measured,
        simulated,
        frequency=frequency,
        time_shift=time_shift,
        max_shift=max_shift,
        dt=dt,
        start=start,
        end=end,
    )
    return _compare_on_grid(
        t,
        meas,
        sim,
        frequency=frequency,
        t_origin=float(t[0]) if t_origin is None else t_origin,
        n_harmonics=n_harmonics,
        time_shift=shift,
        shift_estimate=estimate,
    )


def compare_cycles(
    measured: LoadSeries,
    simulated: LoadSeries,
    *,
    edges: ArrayLike,
    time_shift: float,
    dt: float | None = None,
    n_harmonics: int = DEFAULT_HARMONICS,
    min_samples: int | None = None,
) -> list[WindowComparison]:
    """Per-cycle comparison between consecutive cycle boundaries.

    Each cycle ``[edges[i], edges[i+1])`` is compared with its own frequency
    ``1 / (edges[i+1] − edges[i])`` (so a frequency sweep is handled cycle by cycle) and phases
    relative to its start ``edges[i]``. Cycles that the aligned overlap does not cover completely
    are skipped. Build ``edges`` with :mod:`flapwing_sim.core.signals` (``cycle_edges_from_*``),
    on the simulation clock.

    Args:
        measured: Bench loads.
        simulated: Model loads.
        edges: Cycle boundaries [s], shape (m,), increasing, simulation clock.
        time_shift: Measurement delay to remove [s] (e.g. from :func:`compare_window`).
        dt: Common grid spacing [s]; default the smaller median stamp spacing.
        n_harmonics: Highest harmonic fitted per cycle.
        min_samples: Fewest grid samples a cycle must have; default ``2 n_harmonics + 4``.

    Returns:
        One comparison per covered cycle, in time order.

    Raises:
        SignalError: If the signals do not overlap or the edges are not increasing.
    """
    e = np.asarray(edges, dtype=np.float64)
    if e.ndim != 1 or (e.size > 1 and np.any(np.diff(e) <= 0.0)):
        msg = f'edges must be a 1-D increasing array of times in s, got shape {e.shape}'
        raise SignalError(msg)
    if e.size < 2:
        return []
    step = dt
    if step is None:
        step = min(median_sample_period(measured.t), median_sample_period(simulated.t))
    grid = resample_common(
        simulated.t, simulated.values, measured.t, measured.values, dt=step, shift_b=time_shift
    )
    need = 2 * n_harmonics + 4 if min_samples is None else min_samples
    out = []
    for t0, t1 in itertools.pairwise(e):
        # A cycle counts only when the aligned overlap covers it up to one grid step.
        if t0 < grid.t[0] - 1e-9 * step or t1 > grid.t[-1] + step:
            continue
        i0 = int(np.searchsorted(grid.t, t0 - 1e-9 * step, side='left'))
        i1 = int(np.searchsorted(grid.t, t1 - 1e-9 * step, side='left'))
        if i1 - i0 < need:
            continue
        sl = slice(i0, i1)
        out.append(
            _compare_on_grid(
                grid.t[sl],
                grid.b[sl],
                grid.a[sl],
                frequency=1.0 / (t1 - t0),
                t_origin=float(t0),
                n_harmonics=n_harmonics,
                time_shift=time_shift,
                shift_estimate=None,
            )
        )
    return out


# --------------------------------------------------------------------------------------------
# Streaming
# --------------------------------------------------------------------------------------------


class RingBuffer:
    """Fixed-capacity ring buffer of stamped samples (numpy, no per-sample allocation).

    When full, the oldest samples are overwritten. Stamps must arrive in increasing order.

    Args:
        capacity: Maximum samples held, >= 2.
        width: Values per sample (columns), >= 1.
    """

    def __init__(self, capacity: int, width: int) -> None:
        if capacity < 2 or width < 1:
            msg = f'RingBuffer needs capacity >= 2 and width >= 1, got {capacity!r}, {width!r}'
            raise ValueError(msg)
        self._t = np.empty(capacity)
        self._v = np.empty((capacity, width))
        self._start = 0
        self._size = 0

    @property
    def capacity(self) -> int:
        """Maximum number of samples."""
        return int(self._t.size)

    def __len__(self) -> int:
        return self._size

    def clear(self) -> None:
        """Drop every sample."""
        self._start = 0
        self._size = 0

    @property
    def first_time(self) -> float:
        """Oldest stamp [s] (NaN when empty)."""
        return float(self._t[self._start]) if self._size else math.nan

    @property
    def last_time(self) -> float:
        """Newest stamp [s] (NaN when empty)."""
        if not self._size:
            return math.nan
        return float(self._t[(self._start + self._size - 1) % self.capacity])

    def append(self, t: ArrayLike, values: ArrayLike) -> None:
        """Append samples.

        Args:
            t: Stamps [s], scalar or shape (m,), increasing.
            values: Shape (width,) for one sample or (m, width).
        """
        t_arr = np.atleast_1d(np.asarray(t, dtype=np.float64))
        v_arr = np.asarray(values, dtype=np.float64).reshape(t_arr.size, self._v.shape[1])
        cap = self.capacity
        if t_arr.size >= cap:
            t_arr, v_arr = t_arr[-cap:], v_arr[-cap:]
            self._start, self._size = 0, 0
        m = t_arr.size
        pos = (self._start + self._size + np.arange(m)) % cap
        self._t[pos] = t_arr
        self._v[pos] = v_arr
        overflow = max(self._size + m - cap, 0)
        self._start = (self._start + overflow) % cap
        self._size = min(self._size + m, cap)

    def data(self) -> tuple[FloatArray, FloatArray]:
        """Copies of all samples in time order: stamps (n,) [s] and values (n, width)."""
        idx = (self._start + np.arange(self._size)) % self.capacity
        return self._t[idx], self._v[idx]

    def between(self, start: float, end: float) -> tuple[FloatArray, FloatArray]:
        """Copies of the samples with ``start <= t <= end`` [s], in time order."""
        t, v = self.data()
        i0, i1 = np.searchsorted(t, start, side='left'), np.searchsorted(t, end, side='right')
        return t[i0:i1], v[i0:i1]

    def drop_before(self, t0: float) -> None:
        """Forget samples with stamps below ``t0`` [s]."""
        t, _ = self.data()
        n_old = int(np.searchsorted(t, t0, side='left'))
        self._start = (self._start + n_old) % self.capacity
        self._size -= n_old


class WindowedComparator:
    """Streaming comparison: feed samples as they arrive, get a result every ``window_cycles``.

    Windows are consecutive and non-overlapping on the simulation clock, ``window_cycles / f``
    long, with f the frequency set last (:meth:`set_frequency`, e.g. from ``rig/flap_state``).
    A window is computed once the simulation covers its end (plus 5 % of a cycle, so that the
    common grid spans the window exactly) and the measurement covers its end plus the
    shift-search bound (half a period), so a lagging measurement is not truncated. The first
    window starts half a period after the first measured sample. When the ring buffers
    overflowed past the pending window (nobody polled), the next window is re-anchored on the
    retained data.
    Stamps going backwards (a replayed bag, a restarted simulator) reset the stream.

    Args:
        window_cycles: Window length in flapping cycles, >= 1.
        capacity: Ring-buffer capacity per stream [samples]; size it above
            ``(window_cycles + 2) · samples_per_cycle``.
        estimate_shift: Estimate the time shift per window (else use ``fixed_shift``).
        fixed_shift: Delay removed when ``estimate_shift`` is False [s].
        n_harmonics: Highest harmonic of f fitted.
        max_gap_periods: Gap tolerance passed to :func:`compare_window`.
    """

    def __init__(
        self,
        *,
        window_cycles: int = 10,
        capacity: int = 1 << 15,
        estimate_shift: bool = True,
        fixed_shift: float = 0.0,
        n_harmonics: int = DEFAULT_HARMONICS,
        max_gap_periods: float = DEFAULT_MAX_GAP_PERIODS,
    ) -> None:
        if window_cycles < 1:
            msg = f'window_cycles must be >= 1, got {window_cycles!r}'
            raise ValueError(msg)
        self.window_cycles = int(window_cycles)
        self.estimate_shift = estimate_shift
        self.fixed_shift = float(fixed_shift)
        self.n_harmonics = n_harmonics
        self.max_gap_periods = max_gap_periods
        self._meas = RingBuffer(capacity, 2)
        self._sim = RingBuffer(capacity, 2)
        self._frequency: float | None = None
        self._start: float | None = None
        self.windows_done = 0

    @property
    def frequency(self) -> float | None:
        """The flapping frequency in use [Hz] (None until set)."""
        return self._frequency

    @property
    def window_start(self) -> float | None:
        """Start of the pending window [s], simulation clock (None until data and f are known)."""
        return self._start

    def set_frequency(self, frequency: float) -> None:
        """Set the flapping frequency [Hz]; non-positive or non-finite values pause windowing.

        After a pause the next window is anchored afresh on the buffered data.
        """
        ok = math.isfinite(frequency) and frequency > 0.0
        self._frequency = float(frequency) if ok else None
        if not ok:
            self._start = None

    def reset(self) -> None:
        """Forget all buffered samples and the pending window."""
        self._meas.clear()
        self._sim.clear()
        self._start = None

    def _add(self, buf: RingBuffer, t: ArrayLike, thrust: ArrayLike, lift: ArrayLike) -> None:
        t_arr = np.atleast_1d(np.asarray(t, dtype=np.float64))
        vals = np.column_stack(
            [np.atleast_1d(np.asarray(thrust, float)), np.atleast_1d(np.asarray(lift, float))]
        )
        keep = np.isfinite(t_arr) & np.all(np.isfinite(vals), axis=1)
        t_arr, vals = t_arr[keep], vals[keep]
        if t_arr.size == 0:
            return
        if len(buf) and t_arr[0] < buf.last_time:
            # Clock went backwards: a new run. Start over rather than mix two time bases.
            self.reset()
        elif len(buf) and t_arr[0] == buf.last_time:
            t_arr, vals = t_arr[1:], vals[1:]
        if t_arr.size > 1 and np.any(np.diff(t_arr) <= 0.0):
            # Within one batch keep only samples newer than everything before them.
            newer = t_arr[1:] > np.maximum.accumulate(t_arr)[:-1]
            sel = np.concatenate([[True], newer])
            t_arr, vals = t_arr[sel], vals[sel]
        buf.append(t_arr, vals)

    def add_measured(self, t: ArrayLike, thrust: ArrayLike, lift: ArrayLike) -> None:
        """Append bench samples: stamps [s] and vehicle thrust/lift [N], scalars or shape (m,)."""
        self._add(self._meas, t, thrust, lift)

    def add_simulated(self, t: ArrayLike, thrust: ArrayLike, lift: ArrayLike) -> None:
        """Append model samples: stamps [s] and vehicle thrust/lift [N], scalars or shape (m,)."""
        self._add(self._sim, t, thrust, lift)

    def poll(self) -> WindowComparison | None:
        """Compute the pending window if both streams cover it, else return None.

        The window is consumed even when its comparison fails, so a bad window cannot stall
        the stream.

        Raises:
            SignalError: If the window's data are unusable (gap, no overlap); the next window
                starts after it.
        """
        f = self._frequency
        if f is None or len(self._meas) < 2 or len(self._sim) < 2:
            return None
        bound = 0.5 / f
        margin = 0.05 / f
        anchor = max(self._sim.first_time + margin, self._meas.first_time + bound)
        # (Re-)anchor at the start, and when the buffers overflowed past the pending window
        # (the data before `anchor` are gone; comparing a truncated window would only fail).
        if self._start is None or self._start < anchor - margin - bound:
            self._start = anchor
        start = self._start
        end = start + self.window_cycles / f
        if self._sim.last_time < end + margin or self._meas.last_time < end + bound:
            return None
        # A margin of simulated samples around the window lets the common grid span it exactly.
        t_s, v_s = self._sim.between(start - margin, end + margin)
        t_m, v_m = self._meas.between(start - bound, end + bound)
        self._start = end
        self._sim.drop_before(end - margin)
        self._meas.drop_before(end - bound)
        self.windows_done += 1
        if t_s.size < 2 or t_m.size < 2:
            msg = f'window [{start!r}, {end!r}] s holds {t_s.size} simulated, {t_m.size} measured'
            raise SignalError(msg)
        # A gap excludes the cycles it touches, never the whole window: compare the longest
        # gap-free run of whole cycles (and say how many were left out).
        c_start, c_end, excluded = gap_free_span(start, end, f, (t_m, t_s), self.max_gap_periods)
        if excluded:
            if c_end - c_start < 1.0 / f - 1e-9:
                msg = f'window [{start!r}, {end!r}] s: gaps touch every cycle'
                raise SignalError(msg)
            keep_s = (t_s >= c_start - margin) & (t_s <= c_end + margin)
            keep_m = (t_m >= c_start - bound) & (t_m <= c_end + bound)
            t_s, v_s, t_m, v_m = t_s[keep_s], v_s[keep_s], t_m[keep_m], v_m[keep_m]
            res = compare_window(
                LoadSeries(t_m, v_m[:, 0], v_m[:, 1]),
                LoadSeries(t_s, v_s[:, 0], v_s[:, 1]),
                frequency=f,
                time_shift=None if self.estimate_shift else self.fixed_shift,
                max_shift=bound,
                start=c_start,
                end=c_end,
                n_harmonics=self.n_harmonics,
                max_gap_periods=math.inf,
            )
            return replace(res, excluded_cycles=excluded)
        return compare_window(
            LoadSeries(t_m, v_m[:, 0], v_m[:, 1]),
            LoadSeries(t_s, v_s[:, 0], v_s[:, 1]),
            frequency=f,
            time_shift=None if self.estimate_shift else self.fixed_shift,
            max_shift=bound,
            start=start,
            end=end,
            n_harmonics=self.n_harmonics,
            max_gap_periods=self.max_gap_periods,
        )

    def poll_all(self) -> list[WindowComparison]:
        """Every window that is ready now (windows that fail are skipped)."""
        out: list[WindowComparison] = []
        while True:
            before = self._start
            try:
                res = self.poll()
            except SignalError:
                continue
            if res is None:
                if self._start == before:
                    return out
                continue
            out.append(res)


def summarise_cycles(cycles: Sequence[WindowComparison]) -> dict[str, float]:
    """Medians over cycles of the headline metrics (for reports).

    Args:
        cycles: Per-cycle comparisons (:func:`compare_cycles`).

    Returns:
        Keys ``thrust_rmse``, ``thrust_nrmse``, ``thrust_correlation``, ``lift_rmse``,
        ``lift_nrmse``, ``lift_correlation`` (units as in :class:`ChannelComparison`) and
        ``cycles`` (count); NaN when empty.
    """
    out: dict[str, float] = {'cycles': float(len(cycles))}
    for name in CHANNELS:
        for metric in ('rmse', 'nrmse', 'correlation'):
            vals = [getattr(getattr(c, name), metric) for c in cycles]
            out[f'{name}_{metric}'] = float(np.nanmedian(vals)) if vals else math.nan
    return out
