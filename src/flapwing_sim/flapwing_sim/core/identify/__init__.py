"""Joint identification of the wing and the bench over all steady steps of a run.

The bench measures ``bench(model(U, GJ))`` (:mod:`flapwing_sim.core.bench`). This package fits
the wing's ``flight.forward_speed`` (and, with steady steps at three or more frequencies,
``vehicle.torsional_stiffness``: the shape of thrust against frequency carries it) together with
the bench terms, from every steady step at once, and checks what the data identify.

Method (docs/validation.md, "Joint identification" and "Standard errors"):

1. :mod:`~.data`: each step is reduced to the least-squares fit of ``mean + slope (t - t_mid) +
   sum_k (a_k cos k theta + b_k sin k theta)`` to its thrust and lift over the recorded flap
   phase (samples in cycles touched by a gap are left out, nothing is interpolated; cycles that
   break the step's periodicity are left out as transients). Standard errors: a cluster
   sandwich over the step's cycles (noise correlated within a cycle). The offset random walk's
   variance rate is estimated from the differences of the residual's block means.
2. :mod:`~.wing`: the model's settled cycle at each step's frequency, with a fixed number of
   steps per cycle and cycles.
3. :mod:`~.problem`: the model through the bench in the harmonic domain (backlash, residual
   cross-talk, load cell, delay, gains, offsets, drifts) against the summaries; the harmonic
   residuals divided by their errors, the step means and slopes whitened together by their
   covariance with the random walk.
4. :mod:`~.fit`: a scan over (U, GJ), then variable projection (outer least squares in the wing
   keys, the bench re-fitted inside). Standard errors from the Jacobian, widened by
   ``sqrt(reduced chi-square)`` when above 1. A parameter at a bound, correlated beyond
   ``max_correlation``, with an error above its spec's precision, with unsettled model runs,
   and every one when the residual check fails, is *not identified*, with the reason.
5. :mod:`~.power`: efficiency and friction power from the electrical power, sample by sample,
   samples at the supply's current limit left out and counted.
6. :mod:`~.diagnosis`: when the residual check fails, each candidate key freed in turn, chosen
   by BIC (or AIC).

numpy/scipy/stdlib only.
"""

from __future__ import annotations

from flapwing_sim.core.identify.data import (
    TRANSIENT_FACTOR,
    TRANSIENT_MAX_FRACTION,
    StepData,
    StepSummary,
    drop_transient_cycles,
    estimate_walk,
    phase_correction,
    summarise_step,
)
from flapwing_sim.core.identify.diagnosis import candidate_keys, diagnose
from flapwing_sim.core.identify.fit import identify, information_criterion
from flapwing_sim.core.identify.format import format_interval, format_value
from flapwing_sim.core.identify.power import PowerFit, fit_power
from flapwing_sim.core.identify.results import (
    Diagnosis,
    Identification,
    IdentifyOptions,
    ParameterEstimate,
    StepFit,
)
from flapwing_sim.core.identify.specs import (
    CANDIDATE_WING_KEYS,
    DEFAULT_FREE_BENCH,
    GJ_KEY,
    GROUP_DELAY_KEY,
    POWER_KEYS,
    STROKE_KEY,
    U_KEY,
    WING_SPECS,
    IdentifyError,
    valid_free_keys,
)
from flapwing_sim.core.identify.wing import MODEL_STEPS_PER_CYCLE, Wave, WingModel

__all__ = [
    'CANDIDATE_WING_KEYS',
    'DEFAULT_FREE_BENCH',
    'GJ_KEY',
    'GROUP_DELAY_KEY',
    'MODEL_STEPS_PER_CYCLE',
    'POWER_KEYS',
    'STROKE_KEY',
    'TRANSIENT_FACTOR',
    'TRANSIENT_MAX_FRACTION',
    'U_KEY',
    'WING_SPECS',
    'Diagnosis',
    'Identification',
    'IdentifyError',
    'IdentifyOptions',
    'ParameterEstimate',
    'PowerFit',
    'StepData',
    'StepFit',
    'StepSummary',
    'Wave',
    'WingModel',
    'candidate_keys',
    'diagnose',
    'drop_transient_cycles',
    'estimate_walk',
    'fit_power',
    'format_interval',
    'format_value',
    'identify',
    'information_criterion',
    'phase_correction',
    'summarise_step',
    'valid_free_keys',
]
