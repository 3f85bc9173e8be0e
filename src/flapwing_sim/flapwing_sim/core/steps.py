"""One recorded run, step by step: comparison with the model and the first round's trim.

The ROS-free half of ``validate`` that is not bag reading or report writing: the recorded
series of a run (:class:`BagData`), the per-step window and cycle comparison
(:func:`compare_step`), the shift averaged over steps (:func:`weighted_shift`), the per-step
waveform trim kept behind ``--per-step-trim`` (:func:`trim_step`), and a step's samples for the
joint identification (:func:`bag_step_data`, :func:`flapwing_sim.core.pipeline.step_data`).
Segmentation and identification are in :mod:`flapwing_sim.core.pipeline`.

numpy/scipy/stdlib only.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from flapwing_sim.core.compare import (
    DEFAULT_MAX_GAP_PERIODS,
    LoadSeries,
    WindowComparison,
    compare_cycles,
    compare_window,
    gap_free_span,
)
from flapwing_sim.core.identify import StepData
from flapwing_sim.core.params import ModelParams
from flapwing_sim.core.pipeline import Step, step_data
from flapwing_sim.core.signals import (
    SignalError,
    cycle_edges_from_frequency,
    cycle_edges_from_phase,
)
from flapwing_sim.core.trim import (
    SCAN_SPEEDS_TABLE1,
    CachedModel,
    TrimResult,
    Waveform,
    trim_waveform,
)

__all__ = [
    'BagData',
    'PhaseTrack',
    'StepResult',
    'bag_step_data',
    'compare_step',
    'model_series',
    'phase_time_series',
    'step_edges',
    'trim_step',
    'weighted_shift',
]

FloatArray = NDArray[np.float64]
TWO_PI = 2.0 * math.pi


@dataclass(frozen=True, eq=False)
class PhaseTrack:
    """A recorded flapping frequency and unwrapped phase.

    Attributes:
        t: Stamps [s] (bag origin), shape (n,), strictly increasing.
        frequency: Flapping frequency [Hz], shape (n,).
        phase: Unwrapped flap phase θ [rad], shape (n,) (integrated from the frequency when
            the recorded phase carries no information).
        topic: Source topic.
        angle: Flap angle [rad], shape (n,), when recorded.
    """

    t: FloatArray
    frequency: FloatArray
    phase: FloatArray
    topic: str
    angle: FloatArray | None = None

    def phase_at(self, t: FloatArray) -> FloatArray:
        """Unwrapped phase [rad] at times ``t`` [s] (linear interpolation)."""
        return np.asarray(np.interp(t, self.t, self.phase))


@dataclass(frozen=True, eq=False)
class BagData:
    """What the validation reads from a bag (stamps relative to ``origin_ns``).

    Attributes:
        path: The bag.
        measured: Bench loads from ``rig/wrench``.
        simulated: Model loads from ``sim/wrench`` (None when not recorded).
        rig_phase: Frequency and phase from ``rig/flap_state`` (None when not recorded).
        sim_phase: Frequency and phase from ``sim/twist`` (None when not recorded).
        topics: Role -> topic name of what was read.
        origin_ns: Time origin of all stamps [ns since the epoch].
        messages: Messages read.
        power: Electrical power ``(t [s], P [W])`` from ``rig/power`` (None when not recorded).
    """

    path: Path
    measured: LoadSeries
    simulated: LoadSeries | None
    rig_phase: PhaseTrack | None
    sim_phase: PhaseTrack | None
    topics: Mapping[str, str]
    origin_ns: int
    messages: int
    power: tuple[FloatArray, FloatArray] | None = None

    @property
    def frequency_track(self) -> PhaseTrack:
        """The bench's frequency and phase; the simulator's when the rig's was not recorded."""
        track = self.rig_phase or self.sim_phase
        if track is None:  # validate's load_bag refuses such bags; kept for the type checker
            msg = f'{self.path}: no rig/flap_state or sim/twist: the flapping frequency is unknown'
            raise SignalError(msg)
        return track


@dataclass(frozen=True, eq=False)
class StepResult:
    """Comparison (and trim) of one step.

    Attributes:
        step: The step.
        comparison: Window metrics over the step (None when the comparison failed).
        cycles: Per-cycle metrics.
        measured: Bench loads of the step (with a margin of half a period).
        simulated: Model loads of the step (recorded, or the model read at the bench phase).
        trim: Waveform trim of the step (None when not trimmed or failed).
        status: ``'ok'`` or why the step could not be compared or trimmed.
    """

    step: Step
    comparison: WindowComparison | None
    cycles: tuple[WindowComparison, ...]
    measured: LoadSeries | None
    simulated: LoadSeries | None
    trim: TrimResult | None = None
    status: str = 'ok'

    def mean_thrust_scatter(self) -> float:
        """Cycle-to-cycle standard deviation of the measured mean thrust [N] (NaN < 2 cycles)."""
        vals = [c.thrust.mean_measured for c in self.cycles]
        return float(np.std(vals, ddof=1)) if len(vals) > 1 else math.nan


def model_series(wave: Waveform, track: PhaseTrack, start: float, end: float) -> LoadSeries:
    """The model's settled cycle read at the recorded phase over ``[start, end]`` [s]."""
    sel = (track.t >= start) & (track.t <= end)
    t = track.t[sel]
    vals = wave.evaluate(track.phase[sel])
    return LoadSeries(t, vals[:, 0], vals[:, 1])


def step_edges(data: BagData, step: Step, track_sim: PhaseTrack | None) -> FloatArray:
    """Cycle boundaries inside a step on the simulation clock (flap phase crossings)."""
    track = track_sim or data.frequency_track
    sel = (track.t >= step.start - 0.5 / step.frequency) & (track.t <= step.end)
    if np.count_nonzero(sel) >= 3:
        edges = cycle_edges_from_phase(track.t[sel], track.phase[sel])
        edges = edges[(edges >= step.start) & (edges <= step.end)]
        if edges.size >= 2:
            return edges
    return cycle_edges_from_frequency(step.start, step.end, step.frequency, t_origin=step.start)


def phase_time_series(
    measured: LoadSeries, track: PhaseTrack, frequency: float
) -> LoadSeries | None:
    """Bench loads on "phase time" ``θ(t) / (2π f)``, so a trim reads the model at the bench phase.

    :func:`~flapwing_sim.core.trim.trim_waveform` maps time to phase with one frequency; over
    tens of cycles a small frequency error would drift the phase. Feeding it the recorded phase
    (as time) removes the drift; the fitted phase offset then absorbs the load-cell delay.
    """
    inside = (measured.t >= track.t[0]) & (measured.t <= track.t[-1])
    if np.count_nonzero(inside) < 16:
        return None
    tau = track.phase_at(measured.t[inside]) / (TWO_PI * frequency)
    keep = np.concatenate([[True], np.diff(tau) > 0.0])
    if np.count_nonzero(keep) < 16:
        return None
    return LoadSeries(tau[keep], measured.thrust[inside][keep], measured.lift[inside][keep])


def trim_step(
    res: StepResult,
    data: BagData,
    model: CachedModel,
    params: ModelParams,
    trim_max_cycles: float,
) -> TrimResult:
    """The first round's waveform trim of one step over at most ``trim_max_cycles`` cycles."""
    step = res.step
    assert res.measured is not None
    half = 0.5 * min(trim_max_cycles, step.cycles) / step.frequency
    mid = 0.5 * (step.start + step.end)
    part = res.measured.between(mid - half, mid + half)
    series = phase_time_series(part, data.frequency_track, step.frequency) or part
    return trim_waveform(
        series,
        frequency=step.frequency,
        simulate=model,
        initial_forward_speed=params.flight.forward_speed,
        torsional_stiffness=params.vehicle.torsional_stiffness,
        scan_speeds=SCAN_SPEEDS_TABLE1,
    )


def compare_step(step: Step, data: BagData, sim_wave: Waveform | None) -> StepResult:
    """Window and per-cycle comparison of one step (gap cycles left out; a failure -> status)."""
    bound = 0.5 / step.frequency
    margin = 0.05 / step.frequency
    excluded = 0
    try:
        measured = data.measured.between(step.start - bound, step.end + bound)
        if sim_wave is not None:
            simulated = model_series(
                sim_wave, data.frequency_track, step.start - margin, step.end + margin
            )
        else:
            assert data.simulated is not None
            simulated = data.simulated.between(step.start - margin, step.end + margin)
        # A gap (lost samples) excludes the cycles it touches, not the step: compare the
        # longest gap-free run of whole cycles.
        c_start, c_end, excluded = gap_free_span(
            step.start, step.end, step.frequency, (measured.t, simulated.t),
            DEFAULT_MAX_GAP_PERIODS,
        )  # fmt: skip
        if excluded and c_end - c_start < 2.0 / step.frequency:
            msg = f'gaps leave fewer than 2 whole cycles ({excluded} cycles excluded)'
            raise SignalError(msg)
        if excluded:
            measured = measured.between(c_start - bound, c_end + bound)
            simulated = simulated.between(c_start - margin, c_end + margin)
        comp = compare_window(
            measured,
            simulated,
            frequency=step.frequency,
            max_shift=bound,
            start=c_start,
            end=c_end,
            t_origin=step.start,
            max_gap_periods=math.inf if excluded else DEFAULT_MAX_GAP_PERIODS,
        )
        cycles = compare_cycles(
            measured,
            simulated,
            edges=step_edges(data, step, data.sim_phase if sim_wave is None else None),
            time_shift=comp.time_shift,
        )
    except SignalError as err:
        return StepResult(step, None, (), None, None, status=f'comparison failed: {err}')
    status = 'ok'
    if comp.shift_estimate is not None and comp.shift_estimate.at_bound:
        status = 'time shift at the search bound (half a period): phase match is doubtful'
    if excluded:
        status = f'{status}; {excluded} cycle(s) touched by a gap excluded'
    return StepResult(step, comp, tuple(cycles), measured, simulated, status=status)


def weighted_shift(results: Sequence[StepResult]) -> tuple[float, float, float]:
    """Inverse-variance mean of the step shifts [s], its standard error [s], and their spread."""
    shifts, errs = [], []
    for r in results:
        if r.comparison is not None and r.comparison.shift_estimate is not None:
            shifts.append(r.comparison.time_shift)
            errs.append(r.comparison.shift_estimate.stderr)
    if not shifts:
        return math.nan, math.nan, math.nan
    s, e = np.asarray(shifts), np.asarray(errs)
    spread = float(np.std(s, ddof=1)) if s.size > 1 else math.nan
    if np.all(np.isfinite(e)) and np.all(e > 0.0):
        w = 1.0 / e**2
        return float(np.sum(w * s) / np.sum(w)), float(1.0 / math.sqrt(np.sum(w))), spread
    return float(np.mean(s)), math.nan, spread


def bag_step_data(data: BagData, step: Step) -> StepData | None:
    """One step's samples for the identification (pipeline.step_data on the bag's arrays)."""
    track = data.frequency_track
    m = data.measured
    p_t, p_w = data.power if data.power is not None else (None, None)
    return step_data(
        step, np.asarray(m.t, dtype=float), np.asarray(m.thrust, dtype=float),
        np.asarray(m.lift, dtype=float), track.t, track.phase, flap_angle=track.angle,
        power_t=p_t, power=p_w,
    )  # fmt: skip
