"""What to fit (:class:`IdentifyOptions`) and what came out (:class:`Identification`).

numpy/scipy/stdlib only.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import numpy.typing as npt

from flapwing_sim.core.bench import BenchParams
from flapwing_sim.core.identify.specs import (
    CANDIDATE_WING_KEYS,
    DEFAULT_FREE_BENCH,
    LOAD_BENCH_KEYS,
)
from flapwing_sim.core.params import ModelParams
from flapwing_sim.errors import ParameterError

__all__ = [
    'Diagnosis',
    'Identification',
    'IdentifyOptions',
    'ParameterEstimate',
    'StepFit',
]

FloatArray = npt.NDArray[np.float64]

_START_BENCH = BenchParams(natural_frequency_hz=150.0, damping_ratio=0.5)


@dataclass(frozen=True)
class IdentifyOptions:
    """What to fit and how.

    Attributes:
        fit_stiffness: Fit GJ too; None: whenever the run has steady steps at three or more
            distinct frequencies.
        free_bench: Bench keys identified (the rest are fixed at ``bench``'s values).
        bench: Fixed values and start of the bench terms (a calibration or configuration).
        n_harmonics: Harmonics K of the flap frequency compared.
        steps_per_cycle: Fixed model steps per cycle.
        cycles: Fixed model cycles from rest.
        scan_speeds: U grid of the global start [m/s].
        scan_stiffness: GJ grid of the global start as factors of the prior's GJ [-] (used
            when GJ is fitted).
        max_correlation: |r| beyond which both parameters are not identified.
        max_residual_fraction: Residual check: the largest per-step RMS of the harmonic
            residual relative to the RMS of the measured waveform (thrust and lift), beyond
            which the model is said not to explain the data [-].
        max_reduced_chi2: Residual check: reduced chi-square beyond which the model is said not
            to explain the data even when the residual fraction is small [-].
        min_significant_chi2: A residual fraction beyond ``max_residual_fraction`` fails the
            check only when the reduced chi-square exceeds this (else it is noise) [-].
        fit_power: Fit mechanism efficiency and friction power from the electrical power.
        free_wing: Wing keys fitted beside U and GJ (:data:`~.specs.CANDIDATE_WING_KEYS`;
            ``validate --free``).
        model_walk: Model the bench's offset random walk in the covariance of the step means
            and slopes (:func:`~.data.estimate_walk`); False: white errors only.
        walk_origin_s: Time at which the walk starts, the tare [s] of the data's time base.
        diagnose: When the residual check fails, refit with each candidate key freed in turn
            (:mod:`~.diagnosis`).
        criterion: Information criterion of the diagnosis, ``'BIC'`` or ``'AIC'``.
    """

    fit_stiffness: bool | None = None
    free_bench: tuple[str, ...] = DEFAULT_FREE_BENCH
    bench: BenchParams = field(default_factory=lambda: _START_BENCH)
    n_harmonics: int = 20
    steps_per_cycle: int = 256
    cycles: int = 15
    scan_speeds: tuple[float, ...] = (1.5, 2.5, 4.0, 6.5)
    scan_stiffness: tuple[float, ...] = (0.5, 1.0, 2.0)
    max_correlation: float = 0.95
    max_residual_fraction: float = 0.05
    max_reduced_chi2: float = math.inf
    min_significant_chi2: float = 3.0
    fit_power: bool = True
    free_wing: tuple[str, ...] = ()
    model_walk: bool = True
    walk_origin_s: float = 0.0
    diagnose: bool = True
    criterion: str = 'BIC'

    def __post_init__(self) -> None:
        valid = set(LOAD_BENCH_KEYS)
        for key in self.free_bench:
            if key not in valid:
                msg = f'IdentifyOptions.free_bench: {key!r} is not one of {sorted(valid)}'
                raise ParameterError(msg)
        for key in self.free_wing:
            if key not in CANDIDATE_WING_KEYS:
                msg = (
                    f'IdentifyOptions.free_wing: {key!r} is not one of {list(CANDIDATE_WING_KEYS)}'
                )
                raise ParameterError(msg)
        if not 1 <= self.n_harmonics <= 60:
            msg = f'IdentifyOptions.n_harmonics={self.n_harmonics!r} is outside [1, 60]'
            raise ParameterError(msg)
        if not 0 < self.max_correlation <= 1:
            msg = f'IdentifyOptions.max_correlation={self.max_correlation!r} is outside (0, 1]'
            raise ParameterError(msg)
        if self.criterion not in ('BIC', 'AIC'):
            msg = f"IdentifyOptions.criterion={self.criterion!r} is not 'BIC' or 'AIC'"
            raise ParameterError(msg)


@dataclass(frozen=True)
class Diagnosis:
    """Which freed key, if any, explains data the fixed model does not (:mod:`~.diagnosis`).

    Attributes:
        criterion: ``'BIC'`` or ``'AIC'``.
        baseline: The criterion of the fixed model.
        candidates: Per key: ``criterion`` (its value), ``delta`` (against the fixed model),
            ``residual_check`` (bool), ``value``, ``stderr`` (None when the refit failed),
            ``note``.
        chosen: The key chosen, or None (no candidate both passes the residual check and
            lowers the criterion).
        value: Its fitted value (NaN when none is chosen).
        stderr: Its standard error.
    """

    criterion: str
    baseline: float
    candidates: dict[str, dict[str, Any]]
    chosen: str | None
    value: float = math.nan
    stderr: float = math.nan

    def to_dict(self) -> dict[str, Any]:
        """The report's ``identification.diagnosis`` (JSON-ready)."""
        return {
            'criterion': self.criterion,
            'baseline': _num(self.baseline),
            'candidates': {
                k: {kk: (_num(v) if isinstance(v, float) else v) for kk, v in c.items()}
                for k, c in self.candidates.items()
            },
            'chosen': self.chosen,
            'value': _num(self.value),
            'stderr': _num(self.stderr),
        }

    def sentence(self) -> str:
        """One line for a summary, e.g. ``freeing vehicle.cg_fraction explains the data...``."""
        from flapwing_sim.core.identify.format import format_value

        if self.chosen is None:
            return (
                f'no candidate key explains the data ({self.criterion}; tried '
                f'{", ".join(self.candidates)})'
            )
        c = self.candidates[self.chosen]
        others = [k for k in self.candidates if k != self.chosen]
        return (
            f'freeing {self.chosen} explains the data: {format_value(self.value, self.stderr)} '
            f'(Δ{self.criterion} {c["delta"]:.3g}); the others do not'
            + (f' ({", ".join(others)})' if others else '')
        )


@dataclass(frozen=True)
class ParameterEstimate:
    """One parameter of the identification.

    Attributes:
        key: Dotted key (``flight.forward_speed``, ``bench.delay_s``, ...).
        value: Estimate (or the fixed value) in ``unit``.
        stderr: Standard error (widened by the misfit; NaN when fixed or unknown).
        identified: The data identify it (never True for a fixed parameter).
        fixed: Held at a configured value, not fitted.
        reason: Why it is not identified (None when identified or fixed).
        unit: SI unit.
    """

    key: str
    value: float
    stderr: float
    identified: bool
    fixed: bool
    reason: str | None
    unit: str

    def to_dict(self) -> dict[str, object]:
        """JSON-ready mapping (NaN -> None)."""
        return {
            'value': _num(self.value),
            'stderr': _num(self.stderr),
            'identified': self.identified,
            'fixed': self.fixed,
            'reason': self.reason,
            'unit': self.unit,
        }


def _num(x: float) -> float | None:
    return float(x) if math.isfinite(x) else None


@dataclass(frozen=True)
class StepFit:
    """The identified model beside the bench at one step.

    Attributes:
        frequency_hz: Step frequency [Hz].
        bench_mean_thrust: Measured mean thrust [N] (at the step's mid time).
        model_mean_thrust: Identified model through the identified bench [N].
        wing_mean_thrust: Identified model's own mean thrust (no bench) [N].
        thrust_nrmse: RMS(measured - predicted) / peak-to-peak of measured, thrust [-]
            (the convention of :mod:`flapwing_sim.core.compare`).
        lift_nrmse: Same for lift [-].
        residual_fraction: RMS of the harmonic residual / RMS of the measured waveform [-].
        samples: Samples used.
        excluded_cycles: Cycles left out (gaps).
        settled: The model runs of this step settled.
        transient_cycles: Cycles left out as transients (:func:`drop_transient_cycles`).
        bench_mean_power_w: Measured mean electrical power [W] (NaN: none).
        model_mean_power_w: Identified model's electrical power [W] (NaN: none).
    """

    frequency_hz: float
    bench_mean_thrust: float
    model_mean_thrust: float
    wing_mean_thrust: float
    thrust_nrmse: float
    lift_nrmse: float
    residual_fraction: float
    samples: int
    excluded_cycles: int
    settled: bool
    bench_mean_power_w: float = math.nan
    model_mean_power_w: float = math.nan
    transient_cycles: int = 0


@dataclass(frozen=True, eq=False)
class Identification:
    """Result of :func:`identify`.

    Attributes:
        parameters: Every fitted or fixed parameter, by dotted key.
        steps: Per-step comparison of the identified model with the bench.
        correlation: Correlation matrix of the fitted parameters, (P, P).
        fitted_keys: Keys of the rows/columns of ``correlation``.
        reduced_chi2: Misfit per degree of freedom (1: the noise explains it).
        residual_ok: The residual check passed.
        residual_note: What the residual check found.
        model_runs: Model-core cases run.
        scan_best: The (U, GJ) of the best scan point.
        bench: The identified bench (fixed values where not fitted).
        wing: The identified model parameters.
        predict: ``predict(step_index, t, phase) -> (thrust, lift)`` of the identified model
            through the identified bench, for figures.
        wing_only: ``wing_only(step_index, phase) -> (thrust, lift)``: the identified wing
            without the bench.
        diagnosis: The diagnosis when the residual check failed (None: not run).
        chi2: Sum of the squared whitened residuals [-].
        residuals: Their number.
        random_walk_n_per_sqrt_s: Estimated offset random walk (thrust, lift) [N/sqrt(s)].
        power_note: What the power fit did (samples at the current limit left out, misfit).
        power_limited_samples: Power samples left out at the supply's current limit.
        criterion: The fit's information criterion (``IdentifyOptions.criterion``).
    """

    parameters: dict[str, ParameterEstimate]
    steps: tuple[StepFit, ...]
    correlation: FloatArray
    fitted_keys: tuple[str, ...]
    reduced_chi2: float
    residual_ok: bool
    residual_note: str
    model_runs: int
    scan_best: tuple[float, float]
    bench: BenchParams
    wing: ModelParams
    predict: Callable[[int, FloatArray, FloatArray], tuple[FloatArray, FloatArray]]
    wing_only: Callable[[int, FloatArray], tuple[FloatArray, FloatArray]]
    diagnosis: Diagnosis | None = None
    chi2: float = math.nan
    residuals: int = 0
    random_walk_n_per_sqrt_s: tuple[float, float] = (math.nan, math.nan)
    power_note: str = ''
    power_limited_samples: int = 0
    criterion: float = math.nan

    def value(self, key: str) -> float | None:
        """The value of an identified parameter, None when it is not identified."""
        p = self.parameters.get(key)
        return p.value if p is not None and p.identified else None

    @property
    def not_identified(self) -> dict[str, str]:
        """``{key: reason}`` for the fitted parameters that are not identified."""
        return {
            k: p.reason or 'not identified'
            for k, p in self.parameters.items()
            if not p.fixed and not p.identified
        }

    def to_dict(self) -> dict[str, object]:
        """The report's ``identification`` object (JSON-ready)."""
        out: dict[str, object] = {k: p.to_dict() for k, p in self.parameters.items()}
        out['steps'] = [
            {
                'frequency_hz': s.frequency_hz,
                'bench_mean_thrust': s.bench_mean_thrust,
                'model_mean_thrust': s.model_mean_thrust,
                'wing_mean_thrust': s.wing_mean_thrust,
                'thrust_nrmse': s.thrust_nrmse,
                'lift_nrmse': s.lift_nrmse,
                'residual_fraction': s.residual_fraction,
                'samples': s.samples,
                'excluded_cycles': s.excluded_cycles,
                'transient_cycles': s.transient_cycles,
                'settled': s.settled,
                'bench_mean_power_w': _num(s.bench_mean_power_w),
                'model_mean_power_w': _num(s.model_mean_power_w),
            }
            for s in self.steps
        ]
        out['correlation'] = {
            'keys': list(self.fitted_keys),
            'matrix': [[_num(float(v)) for v in row] for row in self.correlation],
        }
        out['reduced_chi2'] = _num(self.reduced_chi2)
        out['residual_check'] = {'ok': self.residual_ok, 'note': self.residual_note}
        out['model_runs'] = self.model_runs
        out['random_walk_n_per_sqrt_s'] = [_num(v) for v in self.random_walk_n_per_sqrt_s]
        out['power'] = {'note': self.power_note, 'limited_samples': self.power_limited_samples}
        out['stderr_method'] = (
            'cluster sandwich over cycles per step, random walk modelled in the covariance of '
            'the step means and slopes, widened by sqrt(reduced chi-square) when above 1 '
            '(docs/validation.md)'
        )
        if self.diagnosis is not None:
            out['diagnosis'] = self.diagnosis.to_dict()
        return out
