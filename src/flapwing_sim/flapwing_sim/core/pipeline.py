"""One ROS-free pipeline for a bench run: steady steps -> step data -> identification.

The ``validate`` tool (offline, from a bag) and the estimator node (live, from its windows) both
call it, so segmentation, gap handling and the joint identification are written once:

* :func:`segment_steps` cuts a recorded frequency history into steps of steady frequency.
* :func:`step_data` takes one step's samples (bench loads, flap phase and angle, power), puts the
  flap phase and angle on the load samples' stamps, and leaves out only the cycles a real gap
  touches (counted in ``StepData.excluded_cycles``), never the whole step.
* :func:`identify_run` runs :func:`flapwing_sim.core.identify.identify` over the steps.

numpy/scipy/stdlib only.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from flapwing_sim.core.identify import Identification, IdentifyOptions, StepData, identify
from flapwing_sim.core.params import ModelParams

__all__ = [
    'MIN_FREQUENCY',
    'Step',
    'distinct_frequencies',
    'fit_worker_init',
    'identify_run',
    'segment_steps',
    'step_data',
]

FloatArray = npt.NDArray[np.float64]
TWO_PI = 2.0 * math.pi
MIN_FREQUENCY = 0.2
"""Frequencies below this count as stopped [Hz]."""


@dataclass(frozen=True)
class Step:
    """A span of steady flapping frequency.

    Attributes:
        index: Position in the run (0-based).
        start: First instant used [s] (after the skipped settling cycles).
        end: Last instant [s].
        frequency: Mean recorded frequency over ``[start, end]`` [Hz].
        frequency_std: Its standard deviation [Hz].
    """

    index: int
    start: float
    end: float
    frequency: float
    frequency_std: float

    @property
    def cycles(self) -> float:
        """Cycles in the step [-]."""
        return (self.end - self.start) * self.frequency


def _median_smooth(f: FloatArray, t: FloatArray, span: float) -> FloatArray:
    from scipy.ndimage import median_filter

    rate = 1.0 / float(np.median(np.diff(t))) if t.size > 1 else 1.0
    size = int(min(max(1, round(span * rate)), 501)) | 1
    return np.asarray(median_filter(f, size=size, mode='nearest'))


def segment_steps(
    t: FloatArray,
    frequency: FloatArray,
    *,
    rel_tol: float = 0.02,
    abs_tol: float = 0.05,
    skip_cycles: float = 3.0,
    min_cycles: float = 5.0,
    min_frequency: float = MIN_FREQUENCY,
) -> list[Step]:
    """Split a recorded frequency history into steps of steady frequency.

    The frequency is median-filtered over 0.25 s (tachometer outliers), then cut greedily: a
    step grows while each new value stays within ``max(rel_tol f̄, abs_tol)`` of the step's
    running mean f̄; its ends are then pulled in to the first and last values within a quarter
    of that tolerance of the step's median (so it does not reach into the ramps). Ramps break
    into short pieces that fail the length test. Each step then loses its first
    ``skip_cycles`` cycles (the wing, the simulator and the load cell settle after a change)
    and is kept if ``min_cycles`` remain.

    Args:
        t: Stamps [s], shape (n,), strictly increasing.
        frequency: Recorded flapping frequency [Hz], shape (n,).
        rel_tol: Relative tolerance [-].
        abs_tol: Absolute tolerance floor [Hz].
        skip_cycles: Settling cycles dropped at each step's start [-].
        min_cycles: Fewest cycles kept per step [-].
        min_frequency: Frequencies below this count as stopped [Hz].

    Returns:
        The steps in time order.
    """
    t = np.asarray(t, dtype=np.float64)
    f = np.asarray(frequency, dtype=np.float64)
    if t.size < 2:
        return []
    fs = _median_smooth(f, t, 0.25)
    bounds: list[tuple[int, int]] = []
    i, n = 0, t.size
    while i < n:
        if not fs[i] >= min_frequency:
            i += 1
            continue
        total, j = fs[i], i + 1
        while j < n:
            mean = total / (j - i)
            if abs(fs[j] - mean) > max(rel_tol * mean, abs_tol):
                break
            total += fs[j]
            j += 1
        bounds.append((i, j))
        i = j
    steps: list[Step] = []
    for j0, j1 in bounds:
        # The greedy cut lets a step reach into the ramps around it by up to the tolerance;
        # shrink it to the values within a quarter of the tolerance of the step's median.
        f_med = float(np.median(fs[j0:j1]))
        band = 0.25 * max(rel_tol * f_med, abs_tol)
        inside = np.flatnonzero(np.abs(fs[j0:j1] - f_med) <= band)
        if inside.size == 0:
            continue
        i0, i1 = j0 + int(inside[0]), j0 + int(inside[-1]) + 1
        f_mean = float(np.mean(fs[i0:i1]))
        start = float(t[i0]) + skip_cycles / f_mean
        end = float(t[i1 - 1])
        if (end - start) * f_mean < min_cycles:
            continue
        sel = (t >= start) & (t <= end)
        # Mean and scatter of the raw readings, without dropouts and outliers (the filter
        # removed them from the cut, not from the readings).
        raw = f[sel]
        good = raw[np.abs(raw - f_mean) <= max(rel_tol * f_mean, abs_tol)]
        raw = good if good.size else fs[sel]
        steps.append(
            Step(
                index=len(steps),
                start=start,
                end=end,
                frequency=float(np.mean(raw)),
                frequency_std=float(np.std(raw)),
            )
        )
    return steps


def distinct_frequencies(steps: Sequence[Step], rel_tol: float, abs_tol: float) -> list[float]:
    """Step frequencies [Hz] merged where they agree within the step tolerance, sorted."""
    out: list[float] = []
    for f in sorted(s.frequency for s in steps):
        if not out or f - out[-1] > max(rel_tol * f, abs_tol):
            out.append(f)
    return out


def _gap_cycles(t: FloatArray, theta: FloatArray, max_gap: float) -> set[int]:
    """Cycle numbers (floor(theta / 2 pi)) a gap longer than ``max_gap`` [s] touches."""
    if t.size < 2:
        return set()
    dt = np.diff(t)
    idx = np.flatnonzero(dt > max_gap)
    bad: set[int] = set()
    for i in idx:
        c0 = math.floor(theta[i] / TWO_PI)
        c1 = math.floor(theta[i + 1] / TWO_PI)
        bad.update(range(c0, c1 + 1))
    return bad


def step_data(
    step: Step,
    load_t: FloatArray,
    thrust: FloatArray,
    lift: FloatArray,
    flap_t: FloatArray,
    phase: FloatArray,
    *,
    flap_angle: FloatArray | None = None,
    power_t: FloatArray | None = None,
    power: FloatArray | None = None,
    max_gap_periods: float = 4.0,
) -> StepData | None:
    """The samples of one step, ready for the identification.

    Args:
        step: The step (its ``[start, end]`` window is used).
        load_t: Bench-load stamps [s], (n,), increasing.
        thrust: Bench thrust [N], (n,).
        lift: Bench lift [N], (n,).
        flap_t: Flap-state stamps [s], (m,), increasing.
        phase: Unwrapped flap phase [rad], (m,).
        flap_angle: Flap angle [rad], (m,), or None.
        power_t: Electrical-power stamps [s], or None.
        power: Electrical power [W], or None.
        max_gap_periods: A stamp interval longer than this many median sample periods is a gap;
            the cycles it touches are left out (of either stream) [-].

    Returns:
        The step data, or None when fewer than two cycles remain.
    """
    sel = (load_t >= step.start) & (load_t <= step.end)
    fsel = (flap_t >= step.start - 1.0 / step.frequency) & (
        flap_t <= step.end + 1.0 / step.frequency
    )
    if np.count_nonzero(sel) < 16 or np.count_nonzero(fsel) < 4:
        return None
    t = load_t[sel]
    ft, fph = flap_t[fsel], phase[fsel]
    theta = np.interp(t, ft, fph)
    # Gaps: in the loads and in the flap state (its phase would be interpolated across).
    bad: set[int] = set()
    for stamps, th in ((t, theta), (ft, fph)):
        if stamps.size > 2:
            period = float(np.median(np.diff(stamps)))
            bad |= _gap_cycles(stamps, th, max_gap_periods * period)
    cyc = np.floor(theta / TWO_PI).astype(np.int64)
    keep = ~np.isin(cyc, np.fromiter(bad, dtype=np.int64, count=len(bad)))
    if len(set(cyc[keep].tolist())) < 2:
        return None
    angle = np.interp(t, ft, flap_angle[fsel]) if flap_angle is not None else None
    p = None
    if power_t is not None and power is not None and power_t.size > 1:
        p = np.interp(t, power_t, power, left=np.nan, right=np.nan)
    return StepData(
        frequency_hz=float(step.frequency),
        time_s=t[keep],
        phase_rad=theta[keep],
        thrust_n=np.asarray(thrust[sel])[keep],
        lift_n=np.asarray(lift[sel])[keep],
        power_w=p[keep] if p is not None else None,
        flap_angle_rad=angle[keep] if angle is not None else None,
        excluded_cycles=len(bad & set(cyc.tolist())),
        label=f'step {step.index} ({step.frequency:.3g} Hz)',
    )


def identify_run(
    steps: Sequence[StepData],
    prior: ModelParams,
    options: IdentifyOptions | None = None,
    *,
    progress: Callable[[str], None] | None = None,
) -> Identification:
    """The joint identification over a run's steady steps (see :func:`identify`)."""
    return identify(steps, prior, options, progress=progress)


def fit_worker_init(nice: int = 5) -> None:
    """Initializer of a process that runs fits for a live node (the estimator's fit worker).

    The fits can wait; the rig node and the device bridge on the same PC cannot (their
    watchdogs trip after 200-500 ms without CPU). A process of its own at a lower priority (nice
    ``nice``: under contention about a third of a normal process's share) yields to them, and,
    unlike a thread, never holds the node's GIL.
    Ctrl-C is for the node, which shuts the worker down itself.
    """
    import contextlib
    import os
    import signal

    signal.signal(signal.SIGINT, signal.SIG_IGN)
    with contextlib.suppress(OSError):  # not allowed here: run at the node's priority
        os.nice(nice)
    # Load the compiled model kernel now (from the on-disk cache), not in the first fit.
    from flapwing_sim.core import kernel  # noqa: F401


@dataclass(frozen=True)
class WindowFit:
    """What a live node needs of one window's identification (picklable, for a worker process).

    Attributes:
        forward_speed: Fitted U [m/s].
        forward_speed_stderr: Its standard error [m/s].
        identified: U is identified (see :class:`~flapwing_sim.core.identify.ParameterEstimate`).
        reason: Why not, when not.
        reduced_chi2: Reduced chi-square of the fit [-].
        unsettled: Model runs of the fit that did not settle.
        model_runs: Model runs used.
    """

    forward_speed: float
    forward_speed_stderr: float
    identified: bool
    reason: str
    reduced_chi2: float
    unsettled: int
    model_runs: int


def fit_window(step: StepData, prior: ModelParams, options: IdentifyOptions) -> WindowFit:
    """The identification of one window, reduced to a :class:`WindowFit`.

    Raises:
        IdentifyError: The fit could not be run (see :func:`identify`).
    """
    ident = identify([step], prior, options)
    u = ident.parameters['flight.forward_speed']
    return WindowFit(
        forward_speed=float(u.value),
        forward_speed_stderr=float(u.stderr) if u.stderr is not None else math.nan,
        identified=bool(u.identified),
        reason=u.reason or '',
        reduced_chi2=float(ident.reduced_chi2),
        unsettled=sum(1 for s in ident.steps if not s.settled),
        model_runs=int(ident.model_runs),
    )
