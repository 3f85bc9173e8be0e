"""The live estimator's ROS-free logic: steps cut at set-point changes, fits over the steps so far.

The estimator node (:mod:`flapwing_sim.nodes.estimator`) feeds values in; nothing here knows
ROS. The offline ``validate`` tool and the live node share the analysis:

* A *step* is the time between two changes of the motor set-point (``rig/motor_command``'s
  mode or value; a re-sent identical command only refreshes the rig's watchdog). When a step
  ends, :func:`settled_step` cuts its steady part out of the recorded frequency with the same
  :func:`~flapwing_sim.core.pipeline.segment_steps` and the same options as ``validate``
  (:class:`StepOptions`), so a ramp is never fitted, and
  :func:`~flapwing_sim.core.pipeline.step_data` takes its samples exactly as ``validate`` does
  for a bag (bench loads, flap phase and angle, electrical power).
* :func:`fit_steps` runs the joint identification of ``validate``
  (:func:`~flapwing_sim.core.pipeline.identify_run` with the default
  :class:`~flapwing_sim.core.identify.IdentifyOptions` less the diagnosis) over every settled
  step so far, in a worker process, and returns a picklable :class:`RunFit` with the CPU
  time it took.
* :func:`trim_status` says whether a fit's forward speed is reliable, in the words the
  node's reports use: ``identified``, or ``not identified: <reason>``.

numpy/scipy/stdlib only.
"""

from __future__ import annotations

import math
import time
from collections.abc import Sequence
from dataclasses import dataclass, replace

import numpy as np
import numpy.typing as npt

from flapwing_sim.core.identify import IdentifyOptions, StepData
from flapwing_sim.core.params import ModelParams
from flapwing_sim.core.pipeline import Step, identify_run, segment_steps

__all__ = [
    'MAX_RELATIVE_STDERR',
    'RunFit',
    'StepOptions',
    'fit_steps',
    'settled_step',
    'trim_status',
]

FloatArray = npt.NDArray[np.float64]
U_KEY = 'flight.forward_speed'
GJ_KEY = 'vehicle.torsional_stiffness'
#: A forward speed whose standard error exceeds this fraction of it is not reported as reliable
#: (the precision flapwing_sim.core.identify.WING_SPECS asks of U: 5 %).
MAX_RELATIVE_STDERR = 0.05


@dataclass(frozen=True)
class StepOptions:
    """How a step's steady part is cut: ``validate``'s defaults (``ValidationOptions``).

    Attributes:
        rel_tol: The frequency stays within ``max(rel_tol f, abs_tol)`` of its mean [-].
        abs_tol: Absolute floor of that tolerance [Hz].
        skip_cycles: Settling cycles dropped at the start of the steady part [-].
        min_cycles: Fewest cycles the steady part must keep [-].
    """

    rel_tol: float = 0.02
    abs_tol: float = 0.05
    skip_cycles: float = 3.0
    min_cycles: float = 5.0


def settled_step(
    t: FloatArray,
    frequency: FloatArray,
    index: int,
    options: StepOptions | None = None,
) -> Step | None:
    """The steady part of one set-point step, cut as ``validate`` cuts a bag.

    Args:
        t: Frequency stamps between the two set-point changes [s], shape (n,), increasing.
        frequency: Measured flapping frequency [Hz], shape (n,).
        index: Index the step gets (its place among the run's settled steps).
        options: Segmentation options (default: ``validate``'s).

    Returns:
        The longest steady piece (a set-point step holds one frequency; shorter pieces are
        ramps or dropouts), or None when no piece keeps ``min_cycles`` after ``skip_cycles``.
    """
    o = options or StepOptions()
    pieces = segment_steps(
        np.asarray(t, dtype=np.float64),
        np.asarray(frequency, dtype=np.float64),
        rel_tol=o.rel_tol,
        abs_tol=o.abs_tol,
        skip_cycles=o.skip_cycles,
        min_cycles=o.min_cycles,
    )
    if not pieces:
        return None
    best = max(pieces, key=lambda s: s.cycles)
    return Step(index, best.start, best.end, best.frequency, best.frequency_std)


@dataclass(frozen=True)
class RunFit:
    """What the live node keeps of one joint identification (picklable, for a worker process).

    Attributes:
        steps: Settled steps fitted.
        frequencies: Their frequencies [Hz], shape (steps,).
        forward_speed: Fitted U [m/s].
        forward_speed_stderr: Its standard error [m/s] (NaN: unknown).
        identified: The identification says U is identified.
        reason: Why not, when not ('' when identified).
        torsional_stiffness: GJ [N m^2] (fitted with three or more frequencies, else the prior).
        torsional_stiffness_stderr: Its standard error [N m^2] (NaN: fixed or unknown).
        stiffness_identified: GJ was fitted and is identified.
        residual_ok: The identification's residual check passed.
        residual_note: What the residual check found.
        reduced_chi2: Reduced chi-square of the fit [-].
        unsettled: Steps whose model runs did not settle.
        model_runs: Model runs used.
        cpu_s: CPU time of the fit in the worker process [s] (``time.process_time``).
        wall_s: Wall time of the fit in the worker [s].
    """

    steps: int
    frequencies: tuple[float, ...]
    forward_speed: float
    forward_speed_stderr: float
    identified: bool
    reason: str
    torsional_stiffness: float
    torsional_stiffness_stderr: float
    stiffness_identified: bool
    residual_ok: bool
    residual_note: str
    reduced_chi2: float
    unsettled: int
    model_runs: int
    cpu_s: float
    wall_s: float


def fit_steps(
    steps: Sequence[StepData],
    prior: ModelParams,
    options: IdentifyOptions | None = None,
    *,
    start: tuple[float, float] | None = None,
) -> RunFit:
    """The joint identification of ``validate`` over ``steps``, reduced to a :class:`RunFit`.

    Args:
        steps: The settled steps so far, in time order.
        prior: Model prior (the node's ``params_file``).
        options: Identification options (default: ``validate``'s without the diagnosis,
            ``IdentifyOptions(diagnose=False)``: a live fit that fails its residual check is
            reported not identified at once; the diagnosis's refits, each a whole fit, are
            left to ``validate`` on the bag).
        start: ``(U [m/s], GJ [N m^2])`` of a previous fit over fewer of these steps: the global
            scan is replaced by that one point (the same model, cost and local fit; the scan
            only finds the basin, and 12 scan points cost most of a fit). GJ still starts from
            the prior's value when the previous fit held it fixed. None: the full scan.

    Raises:
        IdentifyError: The identification could not be run.
    """
    cpu0, wall0 = time.process_time(), time.perf_counter()
    opt = options or IdentifyOptions(diagnose=False)
    if start is not None:
        gj0 = prior.vehicle.torsional_stiffness
        factor = start[1] / gj0 if math.isfinite(start[1]) and gj0 > 0 else 1.0
        opt = replace(opt, scan_speeds=(float(start[0]),), scan_stiffness=(float(factor),))
    ident = identify_run(steps, prior, opt)
    u = ident.parameters[U_KEY]
    gj = ident.parameters.get(GJ_KEY)
    return RunFit(
        steps=len(steps),
        frequencies=tuple(float(s.frequency_hz) for s in steps),
        forward_speed=float(u.value),
        forward_speed_stderr=float(u.stderr) if u.stderr is not None else math.nan,
        identified=bool(u.identified),
        reason=u.reason or ('' if u.identified else 'not identified'),
        torsional_stiffness=float(gj.value) if gj is not None else math.nan,
        torsional_stiffness_stderr=(
            float(gj.stderr) if gj is not None and gj.stderr is not None else math.nan
        ),
        stiffness_identified=bool(gj is not None and gj.identified),
        residual_ok=bool(ident.residual_ok),
        residual_note=str(ident.residual_note),
        reduced_chi2=float(ident.reduced_chi2),
        unsettled=sum(1 for s in ident.steps if not s.settled),
        model_runs=int(ident.model_runs),
        cpu_s=time.process_time() - cpu0,
        wall_s=time.perf_counter() - wall0,
    )


def trim_status(fit: RunFit) -> tuple[bool, str]:
    """Whether a fit's U may be reported (and pushed to the simulator), and the status words.

    Reliable means: the identification identifies U (its residual check passed, U is not at a
    bound nor correlated beyond the limit with another term, its model runs settled), and the
    standard error is finite and at most :data:`MAX_RELATIVE_STDERR` of U.

    Returns:
        ``(True, 'identified')`` or ``(False, 'not identified: <reason>')``.
    """
    err = fit.forward_speed_stderr
    reasons: list[str] = []
    if not fit.identified:
        reasons.append(fit.reason or 'not identified')
    elif not fit.residual_ok:
        reasons.append(f'residual check failed: {fit.residual_note}')
    elif fit.unsettled:
        reasons.append(f'the model runs of {fit.unsettled} step(s) did not settle')
    elif not (math.isfinite(err) and err <= MAX_RELATIVE_STDERR * abs(fit.forward_speed)):
        reasons.append(
            f'standard error {err:.3g} m/s above {MAX_RELATIVE_STDERR:.0%} of U '
            f'({fit.forward_speed:.4g} m/s)'
        )
    if reasons:
        return False, 'not identified: ' + '; '.join(reasons)
    return True, 'identified'
