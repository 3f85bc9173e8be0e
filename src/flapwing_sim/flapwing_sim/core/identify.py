"""Joint identification of the wing and the bench over all steady steps of a run.

The bench measures ``bench(model(U, GJ))`` (:mod:`flapwing_sim.core.bench`). This module fits the
wing's ``flight.forward_speed`` (and, with steady steps at three or more frequencies,
``vehicle.torsional_stiffness``: the shape of thrust against frequency carries it) together with
the bench terms, from every steady step at once, and checks what the data identify.

Method:

1. Each step is reduced to the least-squares fit of ``mean + slope (t - t_mid) + sum_k (a_k cos
   k theta + b_k sin k theta)`` to its thrust and lift over the recorded flap phase theta (k =
   1..K), with standard errors from the residual scatter. For a steady step this is a sufficient
   summary: a linear regression over irregular samples (samples in cycles touched by a gap are
   simply left out, nothing is interpolated). Before that, cycles that break the step's
   periodicity (a motor starting or stopping inside the step's window: the tachometer's reading
   lags the motion) are found from their residual against a first fit and left out, counted as
   ``transient_cycles`` (:func:`drop_transient_cycles`).
2. The model's settled cycle at each step's frequency is run with a fixed number of steps per
   cycle and a fixed number of cycles (the automatic step count jumps with U and a settle test
   lets the cycle count vary, both of which would make the misfit jump in U and GJ), passed
   through the bench in the harmonic domain, and compared with the step summaries, each residual
   divided by its standard error.
3. A global start: a scan over (U, GJ) with the bench terms fitted at each point (cheap: no model
   runs), then :func:`scipy.optimize.least_squares` from the best point over all free terms.
4. Standard errors from the Jacobian, widened by ``sqrt(reduced chi-square)`` when the misfit is
   larger than the noise explains. Identifiability is checked, not assumed: a parameter at a
   bound, one correlated with another beyond ``max_correlation``, a wing parameter whose model
   runs did not settle, one whose (widened) standard error is larger than the precision its spec
   asks for, and every wing parameter when the residual check fails (the model does not explain
   the data: an effect neither the wing nor the bench model has), is *not identified*, with the
   reason.

numpy/scipy/stdlib only.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field, replace
from typing import Final

import numpy as np
import numpy.typing as npt
from scipy.optimize import least_squares

from flapwing_sim.core.bench import (
    BENCH_SPECS,
    BenchParams,
    BenchSpec,
    backlash_window,
    cycle_harmonics,
    cycle_peak,
    electrical_power,
    load_cell_response,
    synthesise,
)
from flapwing_sim.core.params import ModelParams
from flapwing_sim.errors import ParameterError

__all__ = [
    'DEFAULT_FREE_BENCH',
    'WING_SPECS',
    'Identification',
    'IdentifyError',
    'IdentifyOptions',
    'ParameterEstimate',
    'StepData',
    'StepFit',
    'StepSummary',
    'WingModel',
    'drop_transient_cycles',
    'identify',
    'phase_correction',
    'summarise_step',
]

FloatArray = npt.NDArray[np.float64]
ComplexArray = npt.NDArray[np.complex128]
TWO_PI: Final = 2.0 * math.pi

U_KEY: Final = 'flight.forward_speed'
GJ_KEY: Final = 'vehicle.torsional_stiffness'

# Wing parameters the identification can fit: bounds of the search and required precision.
# U: the paper's Table 1 range is 2-8 m/s; the bounds are wider so that a truth near the range
# ends is not reported "at a bound". GJ: 20x below to 10x above the bench set's 0.05 N m^2.
WING_SPECS: Final[tuple[BenchSpec, ...]] = (
    BenchSpec(U_KEY, 4.0, 'm/s', 'Forward speed U of the model', 0.5, 15.0, 0.05, relative=True),
    BenchSpec(
        GJ_KEY, 0.05, 'N m^2', 'Torsional stiffness GJ of the wing', 5e-4, 0.5, 0.1, relative=True
    ),
)
_SPECS: Final = {s.key: s for s in (*WING_SPECS, *BENCH_SPECS)}

DEFAULT_FREE_BENCH: Final[tuple[str, ...]] = (
    'bench.delay_s',
    'bench.natural_frequency_hz',
    'bench.damping_ratio',
    'bench.gain_x',
    'bench.gain_z',
    'bench.offset_x_n',
    'bench.offset_z_n',
    'bench.drift_x_n_per_s',
    'bench.drift_z_n_per_s',
    'bench.backlash_fraction',
)
"""Bench terms identified by default (efficiency and friction come from the power fit)."""

_POWER_KEYS: Final = ('bench.mechanism_efficiency', 'bench.friction_power_w')


class IdentifyError(ValueError):
    """The data cannot be identified at all (no usable step, model failure at the start)."""


@dataclass(frozen=True, eq=False)
class StepData:
    """One steady step as recorded by the bench.

    Attributes:
        frequency_hz: Flap frequency of the step [Hz] (> 0).
        time_s: Sample times [s], shape (N,), increasing (gaps allowed).
        phase_rad: Recorded flap phase at each sample [rad], (N,) (any wrapping).
        thrust_n: Measured thrust [N], (N,).
        lift_n: Measured lift [N], (N,).
        power_w: Measured electrical power [W], (N,) or None.
        flap_angle_rad: Measured flap angle [rad], (N,) or None. When present, the recorded
            phase is re-referenced to it (:func:`phase_correction`).
        excluded_cycles: Cycles already left out by the caller (touched by a gap).
        label: Name used in reports.
        transient_cycles: Cycles left out as transients (:func:`drop_transient_cycles`).
    """

    frequency_hz: float
    time_s: FloatArray
    phase_rad: FloatArray
    thrust_n: FloatArray
    lift_n: FloatArray
    power_w: FloatArray | None = None
    flap_angle_rad: FloatArray | None = None
    excluded_cycles: int = 0
    label: str = ''
    transient_cycles: int = 0

    def __post_init__(self) -> None:
        if not (math.isfinite(self.frequency_hz) and self.frequency_hz > 0):
            msg = f'StepData.frequency_hz={self.frequency_hz!r} must be > 0 Hz'
            raise ParameterError(msg)
        n = np.asarray(self.time_s).shape
        for name in ('phase_rad', 'thrust_n', 'lift_n'):
            if np.asarray(getattr(self, name)).shape != n:
                msg = f'StepData.{name} has shape {np.shape(getattr(self, name))}, expected {n}'
                raise ParameterError(msg)
        for name in ('power_w', 'flap_angle_rad'):
            value = getattr(self, name)
            if value is not None and np.asarray(value).shape != n:
                msg = f'StepData.{name} has shape {np.shape(value)}, expected {n}'
                raise ParameterError(msg)

    def phase(self) -> FloatArray:
        """The phase the identification uses: recorded phase + :func:`phase_correction` [rad]."""
        return np.asarray(self.phase_rad, dtype=float) + phase_correction(self)


def phase_correction(step: StepData) -> float:
    """Constant offset that puts the recorded phase on the flap-angle sensor's phase [rad].

    A phase interpolated from tachometer pulses lags the crank by the time from the pulse to
    the first sample after it (0 to 1 sample period); at a frequency whose period is a whole
    number of samples that lag is the same in every cycle, a per-step bias of up to 0.5 ms at
    2 kHz. The flap angle ``gamma = A sin(theta) + gamma_0`` (paper Eq. 5) fixes it: the least
    squares fit of ``a + b sin(theta) + c cos(theta)`` gives the offset ``atan2(c, b)``.

    Returns:
        0 without a flap angle or with too few samples.
    """
    if step.flap_angle_rad is None:
        return 0.0
    theta = np.asarray(step.phase_rad, dtype=float)
    gamma = np.asarray(step.flap_angle_rad, dtype=float)
    ok = np.isfinite(theta) & np.isfinite(gamma)
    if np.count_nonzero(ok) < 16:
        return 0.0
    x = np.column_stack([np.ones(np.count_nonzero(ok)), np.sin(theta[ok]), np.cos(theta[ok])])
    coef, *_ = np.linalg.lstsq(x, gamma[ok], rcond=None)
    return float(math.atan2(coef[2], coef[1]))


@dataclass(frozen=True, eq=False)
class StepSummary:
    """Harmonic summary of one step (see the module docstring, step 1).

    Attributes:
        frequency_hz: Step frequency [Hz].
        t_mid: Time the means refer to [s].
        samples: Samples used.
        thrust: Thrust harmonics (K + 1,) [N] (``c_0`` = mean at ``t_mid``).
        lift: Lift harmonics (K + 1,) [N].
        thrust_se: Standard errors of ``(mean, Re c_1, Im c_1, ...)`` [N], (2K + 1,).
        lift_se: Same for lift.
        slopes: Fitted (thrust, lift) slopes [N/s].
        slopes_se: Their standard errors [N/s].
        noise: Residual standard deviation (thrust, lift) [N].
        mean_power_w: Mean electrical power [W] (NaN without power).
        power_se_w: Its standard error [W].
        sample_rate_hz: Median sample rate [Hz] (the load cell is modelled as sampled at it).
    """

    frequency_hz: float
    t_mid: float
    samples: int
    thrust: ComplexArray
    lift: ComplexArray
    thrust_se: FloatArray
    lift_se: FloatArray
    slopes: tuple[float, float]
    slopes_se: tuple[float, float]
    noise: tuple[float, float]
    mean_power_w: float = math.nan
    power_se_w: float = math.nan
    sample_rate_hz: float = math.nan


def _design(theta: FloatArray, dt: FloatArray, k: int) -> FloatArray:
    kk = np.arange(1, k + 1)
    arg = np.multiply.outer(theta, kk)
    cols = np.empty((theta.size, 2 + 2 * k))
    cols[:, 0] = 1.0
    cols[:, 1] = dt
    cols[:, 2::2] = np.cos(arg)
    cols[:, 3::2] = np.sin(arg)
    return cols


def summarise_step(step: StepData, n_harmonics: int) -> StepSummary:
    """Reduce a step to its harmonic summary (least squares over the recorded phase).

    Args:
        step: The step.
        n_harmonics: Harmonics K of the flap frequency kept.

    Returns:
        The summary.

    Raises:
        IdentifyError: Too few finite samples for the fit.
    """
    t = np.asarray(step.time_s, dtype=float)
    theta = step.phase()
    y = np.vstack([np.asarray(step.thrust_n, dtype=float), np.asarray(step.lift_n, dtype=float)])
    ok = np.isfinite(t) & np.isfinite(theta) & np.all(np.isfinite(y), axis=0)
    t, theta, y = t[ok], theta[ok], y[:, ok]
    n_par = 2 + 2 * n_harmonics
    if t.size < 4 * n_par:
        msg = (
            f'step at {step.frequency_hz:g} Hz has {t.size} usable samples; the harmonic fit '
            f'with {n_harmonics} harmonics needs at least {4 * n_par}'
        )
        raise IdentifyError(msg)
    t_mid = 0.5 * (t[0] + t[-1])
    x = _design(theta, t - t_mid, n_harmonics)
    q, r = np.linalg.qr(x)
    coef = np.linalg.solve(r, q.T @ y.T)  # (n_par, 2)
    resid = y.T - x @ coef
    dof = max(t.size - n_par, 1)
    noise = np.sqrt(np.sum(resid**2, axis=0) / dof)
    rinv = np.linalg.inv(r)
    unit_se = np.sqrt(np.sum(rinv**2, axis=1))  # sqrt(diag((X'X)^-1))
    harm = []
    ses = []
    for ch in range(2):
        c = np.empty(n_harmonics + 1, dtype=np.complex128)
        c[0] = coef[0, ch]
        c[1:] = coef[2::2, ch] - 1j * coef[3::2, ch]
        harm.append(c)
        se = np.empty(2 * n_harmonics + 1)
        se[0] = unit_se[0] * noise[ch]
        se[1::2] = unit_se[2::2] * noise[ch]
        se[2::2] = unit_se[3::2] * noise[ch]
        ses.append(se)
    p_mean = p_se = math.nan
    if step.power_w is not None:
        p = np.asarray(step.power_w, dtype=float)[ok]
        p = p[np.isfinite(p)]
        if p.size > 1:
            p_mean = float(np.mean(p))
            p_se = float(np.std(p, ddof=1) / math.sqrt(p.size))
    return StepSummary(
        frequency_hz=float(step.frequency_hz),
        t_mid=float(t_mid),
        samples=int(t.size),
        thrust=harm[0],
        lift=harm[1],
        thrust_se=ses[0],
        lift_se=ses[1],
        slopes=(float(coef[1, 0]), float(coef[1, 1])),
        slopes_se=(float(unit_se[1] * noise[0]), float(unit_se[1] * noise[1])),
        noise=(float(noise[0]), float(noise[1])),
        mean_power_w=p_mean,
        power_se_w=p_se,
        sample_rate_hz=1.0 / float(np.median(np.diff(t))),
    )


# A cycle whose residual RMS against the step's periodic fit is more than this many times the
# median cycle's is a transient and left out. Steady cycles scatter by a few percent around the
# median (noise over 30-1000 samples a cycle); a motor stopping inside the window gives 10-50x.
TRANSIENT_FACTOR: Final = 4.0
# ... but at most this fraction of a step's cycles: a step that unsteady is kept whole, and the
# residual check then judges it.
TRANSIENT_MAX_FRACTION: Final = 0.25


def drop_transient_cycles(step: StepData, n_harmonics: int) -> StepData:
    """The step without the cycles that break its periodicity (see the module docstring).

    One least-squares fit of the step's periodic model (mean, slope, K harmonics; as
    :func:`summarise_step`) to thrust and lift; each channel's residual is scaled by its median
    absolute deviation, and a cycle (``floor(theta / 2 pi)`` of the unwrapped phase) whose RMS
    exceeds :data:`TRANSIENT_FACTOR` times the median cycle's is left out, unless that would
    remove more than :data:`TRANSIENT_MAX_FRACTION` of the cycles or leave fewer than two.

    Args:
        step: The step.
        n_harmonics: Harmonics K of the periodic fit.

    Returns:
        ``step`` itself when nothing is left out, else a copy without those samples and with
        ``transient_cycles`` counting them.
    """
    t = np.asarray(step.time_s, dtype=float)
    theta = step.phase()
    y = np.vstack([np.asarray(step.thrust_n, dtype=float), np.asarray(step.lift_n, dtype=float)])
    ok = np.isfinite(t) & np.isfinite(theta) & np.all(np.isfinite(y), axis=0)
    n_par = 2 + 2 * n_harmonics
    if np.count_nonzero(ok) < 4 * n_par:
        return step  # summarise_step reports it
    t_ok, th_ok, y_ok = t[ok], theta[ok], y[:, ok]
    x = _design(th_ok, t_ok - 0.5 * (t_ok[0] + t_ok[-1]), n_harmonics)
    coef, *_ = np.linalg.lstsq(x, y_ok.T, rcond=None)
    resid = y_ok.T - x @ coef  # (n, 2)
    scale = np.median(np.abs(resid), axis=0)
    if not np.all(scale > 0):
        return step
    z2 = np.sum((resid / scale) ** 2, axis=1)
    cyc = np.floor(np.unwrap(th_ok) / TWO_PI).astype(np.int64)
    ids, inverse, counts = np.unique(cyc, return_inverse=True, return_counts=True)
    rms = np.sqrt(np.bincount(inverse, weights=z2) / counts)
    bad = rms > TRANSIENT_FACTOR * float(np.median(rms))
    n_bad = int(np.count_nonzero(bad))
    if n_bad == 0 or n_bad > TRANSIENT_MAX_FRACTION * ids.size or ids.size - n_bad < 2:
        return step
    drop_ok = bad[inverse]
    keep = np.ones(t.size, dtype=bool)
    keep[np.flatnonzero(ok)[drop_ok]] = False

    def cut(a: FloatArray | None) -> FloatArray | None:
        return None if a is None else np.asarray(a)[keep]

    return replace(
        step,
        time_s=t[keep],
        phase_rad=np.asarray(step.phase_rad)[keep],
        thrust_n=np.asarray(step.thrust_n)[keep],
        lift_n=np.asarray(step.lift_n)[keep],
        power_w=cut(step.power_w),
        flap_angle_rad=cut(step.flap_angle_rad),
        transient_cycles=step.transient_cycles + n_bad,
    )


@dataclass(frozen=True, eq=False)
class _Wave:
    thrust: ComplexArray  # harmonics of the model thrust
    window: ComplexArray  # harmonics of the backlash window
    peak: float  # peak |thrust| of the cycle [N]
    lift: ComplexArray
    mean_power: float
    settled: bool


# Model steps per cycle of the fit. The model's discretisation error must stay below what a
# run's data resolve: against the virtual bench (its physics at 256 steps) the reduced
# chi-square of the fit was 177 at 64 steps, 5.6 at 128, 2.85 at 256 and 2.82 at 512, and GJ
# came out 8.9 standard errors off at 64 steps and 2.1-2.3 at 256 and 512. 512 adding nothing
# shows 256 is converged (not the bench's own discretisation matched). With the compiled kernel
# the fit takes about as long as at 64 (2.3-2.8 s for a 7-step run).
MODEL_STEPS_PER_CYCLE: Final = 256


class WingModel:
    """The model core as the identification's wing: settled cycles per (U, GJ, f), cached.

    Runs :func:`flapwing_sim.core.simulation.run_batch` (public core API) with
    ``numerics.steps_per_cycle`` and the number of cycles fixed (see the module docstring).

    Args:
        params: The model prior (geometry, air data, numerics).
        steps_per_cycle: Fixed steps per cycle.
        cycles: Fixed number of cycles run from rest.
        n_harmonics: Harmonics kept.
    """

    def __init__(
        self, params: ModelParams, *, steps_per_cycle: int = MODEL_STEPS_PER_CYCLE,
        cycles: int = 15, n_harmonics: int = 16,
    ) -> None:  # fmt: skip
        if 2 * n_harmonics + 2 > steps_per_cycle:
            msg = (
                f'n_harmonics={n_harmonics} needs steps_per_cycle >= {2 * n_harmonics + 2}, '
                f'got {steps_per_cycle}'
            )
            raise ParameterError(msg)
        self.params = params.with_values({'numerics.steps_per_cycle': steps_per_cycle})
        self.cycles = cycles
        self.n_harmonics = n_harmonics
        self.runs = 0
        self._cache: dict[tuple[float, float, float], _Wave] = {}

    def waves(self, keys: Sequence[tuple[float, float, float]]) -> list[_Wave]:
        """Settled-cycle summaries for (U, GJ, f) keys; missing ones run as one batch.

        Raises:
            IdentifyError: A model run diverged or a value is outside the model's ranges.
        """
        from flapwing_sim.core.simulation import run_batch

        keys = [(float(u), float(g), float(f)) for u, g, f in keys]
        todo = list(dict.fromkeys(k for k in keys if k not in self._cache))
        if todo:
            cases = [
                self.params.with_values({U_KEY: u, GJ_KEY: g, 'kinematics.frequency': f})
                for u, g, f in todo
            ]
            results = run_batch(cases, cycles=self.cycles)
            self.runs += len(cases)
            for key, res in zip(todo, results, strict=True):
                if res.error:
                    msg = f'model run at (U, GJ, f) = {key} failed: {res.error}'
                    raise IdentifyError(msg)
                w = res.waveform
                k = self.n_harmonics
                self._cache[key] = _Wave(
                    thrust=cycle_harmonics(w.thrust, k),
                    window=cycle_harmonics(backlash_window(w.phase), k),
                    peak=cycle_peak(w.thrust),
                    lift=cycle_harmonics(w.lift, k),
                    mean_power=float(np.mean(w.power)),
                    settled=bool(res.settled),
                )
        return [self._cache[k] for k in keys]


_START_BENCH: Final = BenchParams(natural_frequency_hz=150.0, damping_ratio=0.5)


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
        fit_power: Fit mechanism efficiency and friction power from the mean power per step.
    """

    fit_stiffness: bool | None = None
    free_bench: tuple[str, ...] = DEFAULT_FREE_BENCH
    bench: BenchParams = field(default_factory=lambda: _START_BENCH)
    n_harmonics: int = 20
    steps_per_cycle: int = MODEL_STEPS_PER_CYCLE
    cycles: int = 15
    scan_speeds: tuple[float, ...] = (1.5, 2.5, 4.0, 6.5)
    scan_stiffness: tuple[float, ...] = (0.5, 1.0, 2.0)
    max_correlation: float = 0.95
    max_residual_fraction: float = 0.05
    max_reduced_chi2: float = math.inf
    min_significant_chi2: float = 3.0
    fit_power: bool = True

    def __post_init__(self) -> None:
        valid = {s.key for s in BENCH_SPECS} - set(_POWER_KEYS)
        for key in self.free_bench:
            if key not in valid:
                msg = f'IdentifyOptions.free_bench: {key!r} is not one of {sorted(valid)}'
                raise ParameterError(msg)
        if not 1 <= self.n_harmonics <= 60:
            msg = f'IdentifyOptions.n_harmonics={self.n_harmonics!r} is outside [1, 60]'
            raise ParameterError(msg)
        if not 0 < self.max_correlation <= 1:
            msg = f'IdentifyOptions.max_correlation={self.max_correlation!r} is outside (0, 1]'
            raise ParameterError(msg)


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
        return out


# --------------------------------------------------------------------------------------------
# The problem
# --------------------------------------------------------------------------------------------


class _Problem:
    """Residuals of the joint fit over a parameter vector (wing keys first, then bench keys)."""

    def __init__(
        self,
        summaries: Sequence[StepSummary],
        model: WingModel,
        wing_keys: Sequence[str],
        bench_keys: Sequence[str],
        start: Mapping[str, float],
        fixed_bench: BenchParams,
    ) -> None:
        self.summaries = list(summaries)
        self.model = model
        self.wing_keys = list(wing_keys)
        self.bench_keys = list(bench_keys)
        self.keys = [*self.wing_keys, *self.bench_keys]
        self.start = dict(start)
        self.fixed_bench = fixed_bench
        k = model.n_harmonics
        self.k = k
        self.freqs = np.array([s.frequency_hz for s in self.summaries])
        self.t_mid = np.array([s.t_mid for s in self.summaries])
        rates = [s.sample_rate_hz for s in self.summaries if math.isfinite(s.sample_rate_hz)]
        self.sample_rate: float | None = float(np.median(rates)) if rates else None
        # Measured vectors and their standard errors, per step: [thrust(2K+1), lift(2K+1),
        # slope_x, slope_z].
        meas = []
        se = []
        for s in self.summaries:
            meas.append(
                np.concatenate([_ri(s.thrust), _ri(s.lift), np.asarray(s.slopes, dtype=float)])
            )
            se.append(np.concatenate([s.thrust_se, s.lift_se, np.asarray(s.slopes_se)]))
        self.meas = np.array(meas)
        self.se = np.maximum(np.array(se), 1e-12)
        self._stack_cache: dict[
            tuple[int, ...], tuple[ComplexArray, ComplexArray, ComplexArray]
        ] = {}
        self.lower = np.array([_SPECS[k_].low for k_ in self.keys])
        self.upper = np.array([_SPECS[k_].high for k_ in self.keys])

    def wing_of(self, p: FloatArray) -> tuple[float, float]:
        vals = dict(zip(self.wing_keys, p[: len(self.wing_keys)], strict=True))
        u = float(vals.get(U_KEY, self.start[U_KEY]))
        g = float(vals.get(GJ_KEY, self.start[GJ_KEY]))
        return u, g

    def bench_of(self, p: FloatArray) -> BenchParams:
        vals = dict(zip(self.bench_keys, p[len(self.wing_keys) :], strict=True))
        return replace(self.fixed_bench, **{k.split('.', 1)[1]: float(v) for k, v in vals.items()})

    def waves_for(self, ug: Sequence[tuple[float, float]]) -> list[list[_Wave]]:
        keys = [(u, g, f) for u, g in ug for f in self.freqs]
        flat = self.model.waves(keys)
        n = self.freqs.size
        return [flat[i * n : (i + 1) * n] for i in range(len(ug))]

    def _stack(self, waves: Sequence[_Wave]) -> tuple[ComplexArray, ComplexArray, ComplexArray]:
        """(thrust, window * peak, lift) harmonics of the steps, each (steps, K + 1)."""
        key = tuple(id(w) for w in waves)
        hit = self._stack_cache.get(key)
        if hit is None:
            hit = (
                np.array([w.thrust for w in waves]),
                np.array([w.window * w.peak for w in waves]),
                np.array([w.lift for w in waves]),
            )
            if len(self._stack_cache) > 64:
                self._stack_cache.clear()
            self._stack_cache[key] = hit
        return hit

    def _forward(
        self, waves: Sequence[_Wave], bench: BenchParams, want_jac: bool
    ) -> tuple[FloatArray, dict[str, FloatArray]]:
        """Predicted measurement vectors (steps, 4K + 4) and d/d(bench term) of each."""
        a, win, lift = self._stack(waves)
        fk = self.freqs[:, None] * np.arange(self.k + 1, dtype=float)[None, :]
        fw: FloatArray = fk
        if self.sample_rate is not None:
            fs = self.sample_rate
            fw = (fs / math.pi) * np.tan(math.pi * np.minimum(fk / fs, 0.49))
        r = fw / bench.natural_frequency_hz
        den = 1.0 - r * r + 2j * bench.damping_ratio * r
        h = 1.0 / den
        e = np.exp(-1j * TWO_PI * fk * bench.delay_s)
        he = h * e
        xt = a - bench.backlash_fraction * win
        ct = he * xt * bench.gain_x
        cl = he * lift * bench.gain_z
        n = self.freqs.size
        tm = self.t_mid

        def pack(
            t_c: ComplexArray, l_c: ComplexArray, sx: FloatArray, sz: FloatArray
        ) -> FloatArray:
            return np.concatenate([_ri2(t_c), _ri2(l_c), sx[:, None], sz[:, None]], axis=1)

        zeros = np.zeros(n)
        ct0 = ct.copy()
        cl0 = cl.copy()
        ct0[:, 0] += bench.offset_x_n + bench.drift_x_n_per_s * tm
        cl0[:, 0] += bench.offset_z_n + bench.drift_z_n_per_s * tm
        pred = pack(ct0, cl0, zeros + bench.drift_x_n_per_s, zeros + bench.drift_z_n_per_s)
        jac: dict[str, FloatArray] = {}
        if want_jac:
            zc = np.zeros_like(ct)
            dd = -1j * TWO_PI * fk
            jac['bench.delay_s'] = pack(ct * dd, cl * dd, zeros, zeros)
            # dH/dfn = -H^2 dD/dfn, dD/dfn = (-2 r + 2 i zeta)(-r / fn); dD/dzeta = 2 i r.
            d_fn = -h * ((-2.0 * r + 2j * bench.damping_ratio) * (-r / bench.natural_frequency_hz))
            jac['bench.natural_frequency_hz'] = pack(ct * d_fn, cl * d_fn, zeros, zeros)
            d_z = -h * (2j * r)
            jac['bench.damping_ratio'] = pack(ct * d_z, cl * d_z, zeros, zeros)
            jac['bench.gain_x'] = pack(he * xt, zc, zeros, zeros)
            jac['bench.gain_z'] = pack(zc, he * lift, zeros, zeros)
            jac['bench.backlash_fraction'] = pack(-he * win * bench.gain_x, zc, zeros, zeros)
            one = zc.copy()
            one[:, 0] = 1.0
            tcol = zc.copy()
            tcol[:, 0] = tm
            jac['bench.offset_x_n'] = pack(one, zc, zeros, zeros)
            jac['bench.offset_z_n'] = pack(zc, one, zeros, zeros)
            jac['bench.drift_x_n_per_s'] = pack(tcol, zc, zeros + 1.0, zeros)
            jac['bench.drift_z_n_per_s'] = pack(zc, tcol, zeros, zeros + 1.0)
        return pred, jac

    def predicted(self, waves: Sequence[_Wave], bench: BenchParams) -> FloatArray:
        """Predicted measurement vectors, shape (steps, 4K + 4)."""
        return self._forward(waves, bench, want_jac=False)[0]

    def residual_with(self, waves: Sequence[_Wave], p: FloatArray) -> FloatArray:
        pred = self.predicted(waves, self.bench_of(p))
        return np.asarray(((pred - self.meas) / self.se).ravel())

    def bench_jacobian(self, waves: Sequence[_Wave], p: FloatArray) -> FloatArray:
        """Analytic d(residual)/d(bench terms), shape (residuals, bench keys)."""
        _, jac = self._forward(waves, self.bench_of(p), want_jac=True)
        cols = [(jac[k] / self.se).ravel() for k in self.bench_keys]
        return np.column_stack(cols) if cols else np.zeros((self.meas.size, 0))

    def residual(self, p: FloatArray) -> FloatArray:
        (waves,) = self.waves_for([self.wing_of(p)])
        return self.residual_with(waves, p)

    def jacobian(self, p: FloatArray) -> FloatArray:
        """d(residual)/d(parameters): differences in U, GJ (one batch), analytic in the bench."""
        nw = len(self.wing_keys)
        steps = _diff_steps(self.keys, p, self.lower, self.upper)
        points = [p]
        for i in range(nw):
            q = p.copy()
            q[i] += steps[i]
            points.append(q)
        all_waves = self.waves_for([self.wing_of(q) for q in points])
        base_waves = all_waves[0]
        r0 = self.residual_with(base_waves, p)
        jac = np.empty((r0.size, p.size))
        for i in range(nw):
            q = points[1 + i]
            jac[:, i] = (self.residual_with(all_waves[1 + i], q) - r0) / steps[i]
        jac[:, nw:] = self.bench_jacobian(base_waves, p)
        return jac


def _ri(c: ComplexArray) -> FloatArray:
    """[c_0.real, c_1.real, c_1.imag, ...]."""
    out = np.empty(2 * c.size - 1)
    out[0] = c[0].real
    out[1::2] = c[1:].real
    out[2::2] = c[1:].imag
    return out


def _ri2(c: ComplexArray) -> FloatArray:
    """Row-wise :func:`_ri` of a (steps, K + 1) array."""
    out = np.empty((c.shape[0], 2 * c.shape[1] - 1))
    out[:, 0] = c[:, 0].real
    out[:, 1::2] = c[:, 1:].real
    out[:, 2::2] = c[:, 1:].imag
    return out


def _diff_steps(keys: Sequence[str], p: FloatArray, lo: FloatArray, hi: FloatArray) -> FloatArray:
    steps = np.empty(p.size)
    for i, key in enumerate(keys):
        spec = _SPECS[key]
        h = 1e-3 * abs(p[i]) if spec.relative else 1e-3 * spec.precision
        h = max(h, 1e-9)
        if p[i] + h > hi[i]:
            h = -h
        steps[i] = h
    return steps


# --------------------------------------------------------------------------------------------
# Identification
# --------------------------------------------------------------------------------------------


def identify(
    steps: Sequence[StepData],
    prior: ModelParams,
    options: IdentifyOptions | None = None,
    *,
    progress: Callable[[str], None] | None = None,
) -> Identification:
    """Identify the wing and the bench jointly over steady steps.

    Args:
        steps: The steady steps (a sweep or one frequency).
        prior: The model prior (``bench_vehicle.yaml`` or the reference vehicle): geometry, air
            data, numerics and the starting/fixed U and GJ.
        options: What to fit.
        progress: Called with a line of text at each stage.

    Returns:
        The identification.

    Raises:
        IdentifyError: No steps, or the model fails at every scan point.
    """
    opt = options or IdentifyOptions()
    say = progress or (lambda _text: None)
    if not steps:
        msg = 'identify: no steady steps to identify from'
        raise IdentifyError(msg)
    # Harmonics above 0.45 x the data rate alias (e.g. a decimated wrench stream): keep below.
    k_max = opt.n_harmonics
    for s in steps:
        t = np.asarray(s.time_s, dtype=float)
        if t.size > 2:
            rate = 1.0 / float(np.median(np.diff(t)))
            k_max = min(k_max, max(1, int(0.45 * rate / s.frequency_hz)))
    if k_max < opt.n_harmonics:
        say(f'identify: {k_max} harmonics (the data rate does not carry {opt.n_harmonics})')
        opt = replace(opt, n_harmonics=k_max)
    steps = [drop_transient_cycles(s, opt.n_harmonics) for s in steps]
    summaries = [summarise_step(s, opt.n_harmonics) for s in steps]
    n_freq = len({round(s.frequency_hz, 2) for s in steps})
    fit_gj = opt.fit_stiffness if opt.fit_stiffness is not None else n_freq >= 3
    wing_keys = [U_KEY, *([GJ_KEY] if fit_gj else [])]
    bench_keys = list(opt.free_bench)
    cycles = _cycles_needed(prior, steps, opt)
    if cycles > opt.cycles:
        say(f'identify: the prior needs {cycles} cycles to settle; every model run uses them')
    model = WingModel(
        prior, steps_per_cycle=opt.steps_per_cycle, cycles=cycles, n_harmonics=opt.n_harmonics
    )
    start = {U_KEY: prior.flight.forward_speed, GJ_KEY: prior.vehicle.torsional_stiffness}
    prob = _Problem(summaries, model, wing_keys, bench_keys, start, opt.bench)
    bench0 = np.array([getattr(opt.bench, k.split('.', 1)[1]) for k in bench_keys])

    # 1. Global start: scan (U, GJ), fitting the bench at each point (no model runs).
    speeds = list(opt.scan_speeds)
    stiff = [start[GJ_KEY] * k for k in opt.scan_stiffness] if fit_gj else [start[GJ_KEY]]
    grid = [(u, g) for u in speeds for g in stiff]
    say(f'identify: scanning {len(grid)} (U, GJ) points x {len(summaries)} steps')
    grid_waves = prob.waves_for(grid)
    best: tuple[float, FloatArray] | None = None
    nw = len(wing_keys)
    for (u, g), waves in zip(grid, grid_waves, strict=True):
        wing = np.array([u, g][:nw])
        p_b = _fit_bench(prob, waves, wing, bench0)
        cost = float(np.sum(prob.residual_with(waves, np.concatenate([wing, p_b])) ** 2))
        if best is None or cost < best[0]:
            best = (cost, np.concatenate([wing, p_b]))
    assert best is not None
    p0 = np.clip(best[1], prob.lower, prob.upper)
    scan_best = prob.wing_of(p0)
    # Multi-start of the bench at the best scan point: the load cell's natural frequency,
    # damping and the delay trade against each other and the misfit has local minima in them.
    (waves0,) = prob.waves_for([scan_best])
    wing0 = p0[:nw]
    cost0 = float(np.sum(prob.residual_with(waves0, p0) ** 2))
    for fn in (80.0, 140.0, 250.0, 800.0):
        for zeta in (0.3, 0.8):
            start_b = p0[nw:].copy()
            for key, value in (('bench.natural_frequency_hz', fn), ('bench.damping_ratio', zeta)):
                if key in bench_keys:
                    start_b[bench_keys.index(key)] = value
            p_b = _fit_bench(prob, waves0, wing0, start_b)
            q = np.concatenate([wing0, p_b])
            cost = float(np.sum(prob.residual_with(waves0, q) ** 2))
            if cost < cost0:
                p0, cost0 = q, cost
    say(f'identify: best scan point U = {scan_best[0]:g} m/s, GJ = {scan_best[1]:g} N m^2')

    # 2. Local fit by variable projection: the outer least squares moves the wing parameters
    #    (model runs), the bench terms are re-fitted at every outer point (no model runs).
    state = {'bench': p0[nw:].copy()}

    def inner(wing: FloatArray, waves: Sequence[_Wave]) -> FloatArray:
        p_b = _fit_bench(prob, waves, wing, state['bench'], multistart=False)
        return np.concatenate([wing, p_b])

    def outer_residual(wing: FloatArray) -> FloatArray:
        (waves,) = prob.waves_for([prob.wing_of(np.concatenate([wing, p0[nw:]]))])
        q = inner(wing, waves)
        state['bench'] = q[nw:]
        return prob.residual_with(waves, q)

    def outer_jac(wing: FloatArray) -> FloatArray:
        steps_w = _diff_steps(wing_keys, wing, prob.lower[:nw], prob.upper[:nw])
        points = [wing] + [wing + np.eye(nw)[i] * steps_w[i] for i in range(nw)]
        pads = [prob.wing_of(np.concatenate([w, p0[nw:]])) for w in points]
        all_waves = prob.waves_for(pads)
        base_bench = state['bench'].copy()
        r0 = prob.residual_with(all_waves[0], inner(wing, all_waves[0]))
        jac = np.empty((r0.size, nw))
        for i in range(nw):
            state['bench'] = base_bench
            q = inner(points[1 + i], all_waves[1 + i])
            jac[:, i] = (prob.residual_with(all_waves[1 + i], q) - r0) / steps_w[i]
        state['bench'] = base_bench
        return jac

    fit = least_squares(
        outer_residual, p0[:nw], jac=outer_jac, bounds=(prob.lower[:nw], prob.upper[:nw]),
        x_scale='jac', xtol=1e-6, ftol=1e-8, max_nfev=25,
    )  # fmt: skip
    wing = np.asarray(fit.x)
    (waves,) = prob.waves_for([prob.wing_of(np.concatenate([wing, p0[nw:]]))])
    p = np.concatenate([wing, _fit_bench(prob, waves, wing, state['bench'], multistart=False)])
    say(f'identify: local fit {fit.nfev} evaluations, {model.runs} model runs')
    return _finish(prob, p, steps, summaries, opt, scan_best, say)


def _cycles_needed(prior: ModelParams, steps: Sequence[StepData], opt: IdentifyOptions) -> int:
    """The fixed cycle count of the fit: ``opt.cycles``, or 1.5 x what the prior needs to settle.

    One batch of the prior at the step frequencies runs to its settle test; every later run then
    uses the same count (a count that varied with U and GJ would make the misfit jump).
    """
    from flapwing_sim.core.simulation import run_batch

    freqs = sorted({round(float(s.frequency_hz), 6) for s in steps})
    base = prior.with_values({'numerics.steps_per_cycle': opt.steps_per_cycle})
    try:
        results = run_batch([base.with_values({'kinematics.frequency': f}) for f in freqs])
    except ParameterError as err:
        raise IdentifyError(str(err)) from err
    need = max(r.cycles_run for r in results)
    return int(min(max(opt.cycles, math.ceil(1.5 * need)), prior.numerics.max_cycles))


def _fit_bench(
    prob: _Problem,
    waves: Sequence[_Wave],
    wing: FloatArray,
    p_b0: FloatArray,
    *,
    multistart: bool = True,
) -> FloatArray:
    """Bench terms at fixed wing parameters (model runs given): bounded least squares."""
    nw = wing.size
    lo, hi = prob.lower[nw:], prob.upper[nw:]

    def fun(pb: FloatArray) -> FloatArray:
        return prob.residual_with(waves, np.concatenate([wing, pb]))

    def jac(pb: FloatArray) -> FloatArray:
        return prob.bench_jacobian(waves, np.concatenate([wing, pb]))

    best: FloatArray | None = None
    best_cost = math.inf
    starts = [p_b0]
    if multistart and 'bench.delay_s' in prob.bench_keys:
        i = prob.bench_keys.index('bench.delay_s')
        for d in (0.005, 0.012):
            q = p_b0.copy()
            q[i] = d
            starts.append(q)
    for s in starts:
        r = least_squares(fun, np.clip(s, lo, hi), jac=jac, bounds=(lo, hi), x_scale='jac',
                          max_nfev=100, xtol=1e-10, ftol=1e-12)  # fmt: skip
        if r.cost < best_cost:
            best, best_cost = np.asarray(r.x), float(r.cost)
    assert best is not None
    return best


def _finish(
    prob: _Problem,
    p: FloatArray,
    steps: Sequence[StepData],
    summaries: Sequence[StepSummary],
    opt: IdentifyOptions,
    scan_best: tuple[float, float],
    say: Callable[[str], None],
) -> Identification:
    u, g = prob.wing_of(p)
    (waves,) = prob.waves_for([(u, g)])
    bench = prob.bench_of(p)
    r = prob.residual_with(waves, p)
    jac = prob.jacobian(p)
    dof = max(r.size - p.size, 1)
    chi2 = float(np.sum(r**2) / dof)
    # Covariance in the whitened problem; widened by the misfit.
    jtj = jac.T @ jac
    try:
        cov = np.linalg.pinv(jtj, rcond=1e-12) * max(chi2, 1.0)
    except np.linalg.LinAlgError:
        cov = np.full((p.size, p.size), np.nan)
    se = np.sqrt(np.maximum(np.diag(cov), 0.0))
    denom = np.outer(se, se)
    corr = np.divide(cov, denom, out=np.full_like(cov, np.nan), where=denom > 0)

    # Per-step comparison and the residual check.
    pred = prob.predicted(waves, bench)
    step_fits: list[StepFit] = []
    worst = 0.0
    k = prob.k
    for j, (s, summ, w) in enumerate(zip(steps, summaries, waves, strict=True)):
        n_ch = 2 * k + 1
        frac = []
        for ch in range(2):
            m = prob.meas[j, ch * n_ch : (ch + 1) * n_ch]
            q = pred[j, ch * n_ch : (ch + 1) * n_ch]
            # RMS of the waveform (harmonics 1..K) and of the residual; c_k -> amplitude^2 / 2.
            sig = math.sqrt(0.5 * float(np.sum(m[1:] ** 2)))
            res = math.sqrt(0.5 * float(np.sum((m[1:] - q[1:]) ** 2)))
            frac.append(res / sig if sig > 0 else math.inf)
        worst = max(worst, *frac)
        nrmse = _nrmse(prob, j, s, bench, w)
        p_bench = summ.mean_power_w
        step_fits.append(
            StepFit(
                frequency_hz=summ.frequency_hz,
                bench_mean_thrust=float(summ.thrust[0].real),
                model_mean_thrust=float(pred[j, 0]),
                wing_mean_thrust=float(w.thrust[0].real),
                thrust_nrmse=nrmse[0],
                lift_nrmse=nrmse[1],
                residual_fraction=max(frac),
                samples=summ.samples,
                excluded_cycles=s.excluded_cycles,
                transient_cycles=s.transient_cycles,
                settled=w.settled,
                bench_mean_power_w=p_bench,
            )
        )
    # Failed when the residual is both large against the waveform and well beyond the noise.
    residual_ok = not (
        (worst > opt.max_residual_fraction and chi2 > opt.min_significant_chi2)
        or chi2 > opt.max_reduced_chi2
    )
    if residual_ok:
        note = (
            f'largest per-step residual {100 * worst:.2g} % of the waveform RMS '
            f'(limit {100 * opt.max_residual_fraction:.3g} %), reduced chi-square {chi2:.3g}'
        )
    else:
        note = (
            f'the model does not explain the data: largest per-step residual '
            f'{100 * worst:.2g} % of the waveform RMS (limit {100 * opt.max_residual_fraction:.3g}'
            f' %), reduced chi-square {chi2:.3g}; an effect the wing and bench models lack'
        )
    say(f'identify: {note}')

    # Identifiability checks.
    params: dict[str, ParameterEstimate] = {}
    unsettled = [sf.frequency_hz for sf in step_fits if not sf.settled]
    for i, key in enumerate(prob.keys):
        spec = _SPECS[key]
        reasons: list[str] = []
        span = spec.high - spec.low
        at_low = p[i] <= spec.low + 1e-4 * span
        # No backlash is a valid answer at the bound when the data pin it there.
        zero_backlash = key == 'bench.backlash_fraction' and at_low and se[i] <= spec.precision
        if (at_low or p[i] >= spec.high - 1e-4 * span) and not zero_backlash:
            reasons.append(f'at the bound of [{spec.low:g}, {spec.high:g}] {spec.unit}')
        for j2, other in enumerate(prob.keys):
            if j2 != i and math.isfinite(corr[i, j2]) and abs(corr[i, j2]) > opt.max_correlation:
                reasons.append(f'correlation {corr[i, j2]:+.3f} with {other}')
        need = spec.precision * (abs(p[i]) if spec.relative else 1.0)
        if not math.isfinite(se[i]) or se[i] > need:
            reasons.append(
                f'the data do not constrain it: standard error {se[i]:.3g} {spec.unit} > '
                f'{need:.3g} {spec.unit} required'
            )
        if i < len(prob.wing_keys) and unsettled:
            reasons.append(f'model runs did not settle at f = {unsettled} Hz')
        # Every parameter of the joint fit, bench terms included: when the models do not
        # explain the data, none of its numbers is supported (seen on an emulated-chip bag:
        # backlash 0.379 +- 0.012 against a true 0.3, with the wing terms rejected).
        if not residual_ok:
            reasons.append('residual check failed: ' + note)
        params[key] = ParameterEstimate(
            key, float(p[i]), float(se[i]), not reasons, False,
            '; '.join(reasons) if reasons else None, spec.unit,
        )  # fmt: skip
    _group_delay(prob, p, np.asarray(cov, dtype=float), params,
                 None if residual_ok else 'residual check failed: ' + note)  # fmt: skip
    if GJ_KEY not in prob.wing_keys:
        params[GJ_KEY] = ParameterEstimate(
            GJ_KEY, g, math.nan, False, True, None, _SPECS[GJ_KEY].unit
        )
    for spec in BENCH_SPECS:
        if spec.key not in params and spec.key not in _POWER_KEYS:
            params[spec.key] = ParameterEstimate(
                spec.key, float(getattr(bench, spec.name)), math.nan, False, True, None, spec.unit
            )
    bench, step_fits = _fit_power(bench, waves, summaries, step_fits, params, opt)
    wing = prob.model.params.with_values({U_KEY: u, GJ_KEY: g})
    freqs = prob.freqs
    final_bench = bench

    def predict(j: int, t: FloatArray, phase: FloatArray) -> tuple[FloatArray, FloatArray]:
        return _synth(prob, waves[j], final_bench, float(freqs[j]), t, phase)

    def wing_only(j: int, phase: FloatArray) -> tuple[FloatArray, FloatArray]:
        return synthesise(waves[j].thrust, phase), synthesise(waves[j].lift, phase)

    return Identification(
        parameters=params,
        steps=tuple(step_fits),
        correlation=corr,
        fitted_keys=tuple(prob.keys),
        reduced_chi2=chi2,
        residual_ok=residual_ok,
        residual_note=note,
        model_runs=prob.model.runs,
        scan_best=scan_best,
        bench=bench,
        wing=wing,
        predict=predict,
        wing_only=wing_only,
    )


GROUP_DELAY_KEY: Final = 'bench.group_delay_s'


def _group_delay(
    prob: _Problem,
    p: FloatArray,
    cov: FloatArray,
    params: dict[str, ParameterEstimate],
    failed: str | None = None,
) -> None:
    """Derived: the bench's total lag at low frequency, delay + zeta / (pi f_n) [s].

    At flap harmonics well below the load cell's natural frequency its phase is that of a delay
    ``2 zeta / w_n``; the data then fix the sum of the two lags better than the split (the
    delay, natural frequency and damping correlate), so the sum is reported on its own.
    """
    names = ('bench.delay_s', 'bench.natural_frequency_hz', 'bench.damping_ratio')
    if not all(n in prob.keys for n in names):
        return
    idx = [prob.keys.index(n) for n in names]
    d, fn, zeta = (float(p[i]) for i in idx)
    value = d + zeta / (math.pi * fn)
    grad = np.array([1.0, -zeta / (math.pi * fn * fn), 1.0 / (math.pi * fn)])
    sub = cov[np.ix_(idx, idx)]
    se = float(math.sqrt(max(float(grad @ sub @ grad), 0.0)))
    need = _SPECS['bench.delay_s'].precision
    ok = math.isfinite(se) and se <= need
    reason = (
        None if ok else f'the data do not constrain it: standard error {se:.3g} s > {need:g} s'
    )
    if failed is not None:  # the fit as a whole is not supported (residual check)
        ok, reason = False, failed if reason is None else f'{reason}; {failed}'
    params[GROUP_DELAY_KEY] = ParameterEstimate(GROUP_DELAY_KEY, value, se, ok, False, reason, 's')


def _synth(
    prob: _Problem, w: _Wave, bench: BenchParams, f: float, t: FloatArray, phase: FloatArray
) -> tuple[FloatArray, FloatArray]:
    ks = np.arange(prob.k + 1)
    fk = f * ks
    tr = load_cell_response(fk, bench.natural_frequency_hz, bench.damping_ratio, prob.sample_rate)
    tr = tr * np.exp(-1j * TWO_PI * fk * bench.delay_s)
    ct = (w.thrust - bench.backlash_fraction * w.peak * w.window) * tr * bench.gain_x
    cl = w.lift * tr * bench.gain_z
    thrust = synthesise(ct, phase) + bench.offset_x_n + bench.drift_x_n_per_s * t
    lift = synthesise(cl, phase) + bench.offset_z_n + bench.drift_z_n_per_s * t
    return thrust, lift


def _nrmse(
    prob: _Problem, j: int, s: StepData, bench: BenchParams, w: _Wave
) -> tuple[float, float]:
    t = np.asarray(s.time_s, dtype=float)
    ph = s.phase()
    ok = np.isfinite(t) & np.isfinite(ph)
    thrust, lift = _synth(prob, w, bench, float(prob.freqs[j]), t[ok], ph[ok])
    out = []
    for meas, pred in ((s.thrust_n, thrust), (s.lift_n, lift)):
        m = np.asarray(meas, dtype=float)[ok]
        good = np.isfinite(m)
        scale = float(np.ptp(m[good])) if good.any() else 0.0
        rms = float(np.sqrt(np.mean((m[good] - pred[good]) ** 2)))
        out.append(rms / scale if scale > 0 else math.inf)
    return out[0], out[1]


def _fit_power(
    bench: BenchParams,
    waves: Sequence[_Wave],
    summaries: Sequence[StepSummary],
    step_fits: list[StepFit],
    params: dict[str, ParameterEstimate],
    opt: IdentifyOptions,
) -> tuple[BenchParams, list[StepFit]]:
    """Mechanism efficiency and friction power from the mean electrical power per step.

    ``P_el = P_wing / eta + P_f (1 - exp(-f / f_on))``: linear in ``(1 / eta, P_f)``; needs
    two steps whose wing power differs. Fills ``params`` for both keys and returns the bench
    with them and the step fits with the model power.
    """
    specs = {s.key: s for s in BENCH_SPECS}
    eff_key, fric_key = _POWER_KEYS
    p_el = np.array([s.mean_power_w for s in summaries])
    p_se = np.array([s.power_se_w for s in summaries])
    p_wing = np.array([w.mean_power for w in waves])
    f = np.array([s.frequency_hz for s in summaries])
    have = np.isfinite(p_el)
    reason: str | None = None
    if not opt.fit_power:
        reason = 'power fit disabled'
    elif not have.any():
        reason = 'no electrical power recorded'
    elif np.count_nonzero(have) < 2 or np.ptp(p_wing[have]) < 0.05 * np.max(np.abs(p_wing[have])):
        reason = 'needs steps at two or more frequencies (wing power and friction trade off)'
    if reason is not None:
        for key in _POWER_KEYS:
            params[key] = ParameterEstimate(
                key, float(getattr(bench, specs[key].name)), math.nan, False, True, None,
                specs[key].unit,
            )  # fmt: skip
        return bench, step_fits
    onset = 1.0 - np.exp(-f[have] / bench.friction_onset_hz)
    a = np.column_stack([p_wing[have], onset])
    w_ = 1.0 / np.maximum(p_se[have], 1e-6)
    coef, *_ = np.linalg.lstsq(a * w_[:, None], p_el[have] * w_, rcond=None)
    resid = (a @ coef - p_el[have]) * w_
    dof = max(int(np.count_nonzero(have)) - 2, 1)
    chi2 = float(np.sum(resid**2) / dof)
    cov = np.linalg.pinv((a * w_[:, None]).T @ (a * w_[:, None])) * max(chi2, 1.0)
    misfit = float(np.sqrt(np.mean((a @ coef - p_el[have]) ** 2)) / np.mean(np.abs(p_el[have])))
    inv_eta, fric = float(coef[0]), float(coef[1])
    se_inv, se_fric = (float(x) for x in np.sqrt(np.maximum(np.diag(cov), 0.0)))
    eta = 1.0 / inv_eta if inv_eta > 0 else math.nan
    se_eta = se_inv / inv_eta**2 if inv_eta > 0 else math.nan
    for key, value, se in ((eff_key, eta, se_eta), (fric_key, fric, se_fric)):
        spec = specs[key]
        reasons = []
        if not (math.isfinite(value) and spec.low <= value <= spec.high):
            reasons.append(
                f'estimate {value:.3g} outside [{spec.low:g}, {spec.high:g}] {spec.unit}'
            )
        need = spec.precision * (abs(value) if spec.relative else 1.0)
        if not math.isfinite(se) or se > need:
            reasons.append(f'the data do not constrain it: standard error {se:.3g} > {need:.3g}')
        if int(np.count_nonzero(have)) < 3:
            reasons.append('two steps fit two parameters exactly: no check left')
        elif misfit > 0.02:
            reasons.append(
                f'the power does not follow P_wing / eta + P_friction (RMS misfit '
                f'{100 * misfit:.2g} % of the mean power: a current limit or an unmodelled loss)'
            )
        params[key] = ParameterEstimate(
            key, value, se, not reasons, False, '; '.join(reasons) or None, spec.unit
        )
    if params[eff_key].identified and params[fric_key].identified:
        bench = replace(bench, mechanism_efficiency=eta, friction_power_w=fric)
    model_p = electrical_power(bench, p_wing, f)
    fits = [
        replace(sf, model_mean_power_w=float(mp))
        for sf, mp in zip(step_fits, model_p, strict=True)
    ]
    return bench, fits
