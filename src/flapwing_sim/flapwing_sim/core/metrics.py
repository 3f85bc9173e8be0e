"""Per-cycle metrics, harmonic content, twist phase and settled-state detection.

A cycle is one period of the flap phase: cycle k holds the samples with
2 pi k <= theta < 2 pi (k + 1). The same vectorised maths (:func:`cycle_arrays`) serves
batch runs (arrays over cases) and the streaming :class:`CycleAnalyzer` of the live nodes.

Conventions (stated in every output that carries them):

* Means are phase averages (periodic trapezoid in theta; the plain mean for uniform samples).
* ``*_harmonics[k]``, k = 0..6: magnitude of harmonic k of f, i.e. |mean| for k = 0 and the
  one-sided amplitude 2 |X_k| for k >= 1, X_k = (1/2pi) int x e^{-i k theta} d theta.
* Amplitudes are (max - min)/2; max/min of uniformly sampled cycles are taken on the
  band-limited (trigonometric) interpolant of the samples, 8x oversampled.
* ``twist_phase``: phase of the fundamental of the tip twist minus that of the flap angle,
  wrapped to (-180, 180] deg. Positive = the twist leads the flap angle. An aerodynamically
  dominated (feathering) wing twists nose-up on the upstroke, phi ~ +gamma_dot, i.e.
  +90 deg; a purely inertial response (phi ~ -gamma_ddot ~ +gamma) gives 0 deg. The paper's
  "twist lags the flapping by about 90 deg" describes the same feathering with the opposite
  sign convention for the twist.
* Settled: the waveforms of thrust, power and tip twist repeat: none of their harmonics 0..6
  changed from the previous cycle by more than tol times the sum of that signal's harmonic
  magnitudes (+ 1e-9 in SI units), for ``numerics.settle_cycles`` consecutive cycles, after at
  least ``numerics.min_cycles`` (:class:`SettleTracker`).
"""

from __future__ import annotations

import functools
import itertools
import math
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from flapwing_sim.core.groups import (
    GROUP_DEFINITIONS,
    GroupConstants,
    GroupValues,
    dimensionless_groups,
)
from flapwing_sim.core.params import ModelParams

__all__ = [
    'HARMONICS',
    'CycleAnalyzer',
    'CycleMetrics',
    'SettleTracker',
    'cycle_arrays',
    'metrics_from_arrays',
    'metrics_from_columns',
    'settle_quantities',
]

FloatArray = NDArray[np.float64]

HARMONICS = 6  # issue 3: harmonics 0..6 of f
_OVERSAMPLE = 8
_ABS_TOL = 1e-9  # absolute floor of the settle test, SI units (N, W, rad)
TWO_PI = 2.0 * math.pi


@dataclass(frozen=True)
class CycleMetrics:
    """Metrics of one completed flapping cycle; loads are vehicle totals (both wings), SI.

    Attributes:
        cycle_index: Cycle number k (theta in [2 pi k, 2 pi (k + 1))).
        start_time: Time of the first sample [s].
        end_time: Time of the first sample of the next cycle (estimated) [s].
        frequency: Flapping frequency f [Hz].
        samples: Number of samples in the cycle.
        mean_thrust: Mean F_X [N].
        mean_thrust_inertial: Mean of the inertial part of F_X [N] (zero in a periodic state).
        mean_lift: Mean F_Z [N].
        mean_power: Mean mechanical power into both wings [W].
        mean_input_power: (mean_power + vehicle.friction_power) / vehicle.mechanism_efficiency
            [W], the estimate of the mechanism's input (paper Section 4).
        mean_hinge_moment: Mean hinge moment [N m].
        thrust_amplitude: (max - min)/2 of F_X [N].
        lift_amplitude: (max - min)/2 of F_Z [N].
        power_amplitude: (max - min)/2 of P [W].
        hinge_moment_amplitude: (max - min)/2 of the hinge moment [N m].
        thrust_harmonics: Magnitudes of harmonics 0..6 of F_X [N].
        lift_harmonics: Magnitudes of harmonics 0..6 of F_Z [N].
        power_harmonics: Magnitudes of harmonics 0..6 of P [W].
        tip_twist_harmonics: Magnitudes of harmonics 0..6 of the tip twist [rad].
        tip_twist_max: Max tip twist [rad].
        tip_twist_min: Min tip twist [rad].
        mid_twist_max: Max twist at y = b/4 [rad].
        mid_twist_min: Min twist at y = b/4 [rad].
        tip_twist_amplitude: (max - min)/2 of the tip twist [rad].
        twist_phase: Tip-twist fundamental phase minus flap-angle fundamental phase [rad],
            positive = twist leads; NaN without flapping.
        thrust_coefficient: C_F (NaN if undefined).
        propulsive_efficiency: eta_P (NaN if undefined).
        reduced_frequency: f_R (NaN if undefined).
        stiffness_parameter: k_W (NaN if undefined).
        undefined_groups: Names of the groups that are undefined (e.g. U_ref = 0).
        settled: True when the settle test passed at this cycle.
    """

    cycle_index: int
    start_time: float
    end_time: float
    frequency: float
    samples: int
    mean_thrust: float
    mean_thrust_inertial: float
    mean_lift: float
    mean_power: float
    mean_input_power: float
    mean_hinge_moment: float
    thrust_amplitude: float
    lift_amplitude: float
    power_amplitude: float
    hinge_moment_amplitude: float
    thrust_harmonics: tuple[float, ...]
    lift_harmonics: tuple[float, ...]
    power_harmonics: tuple[float, ...]
    tip_twist_harmonics: tuple[float, ...]
    tip_twist_max: float
    tip_twist_min: float
    mid_twist_max: float
    mid_twist_min: float
    tip_twist_amplitude: float
    twist_phase: float
    thrust_coefficient: float
    propulsive_efficiency: float
    reduced_frequency: float
    stiffness_parameter: float
    undefined_groups: tuple[str, ...] = field(default=())
    settled: bool = False

    @property
    def tip_twist_max_deg(self) -> float:
        """Max tip twist [deg]."""
        return math.degrees(self.tip_twist_max)

    @property
    def tip_twist_min_deg(self) -> float:
        """Min tip twist [deg]."""
        return math.degrees(self.tip_twist_min)

    @property
    def mid_twist_max_deg(self) -> float:
        """Max mid-span twist [deg]."""
        return math.degrees(self.mid_twist_max)

    @property
    def mid_twist_min_deg(self) -> float:
        """Min mid-span twist [deg]."""
        return math.degrees(self.mid_twist_min)

    @property
    def twist_phase_deg(self) -> float:
        """Twist phase against the flap angle [deg], positive = twist leads."""
        return math.degrees(self.twist_phase)

    def to_dict(self, nan_as_none: bool = True) -> dict[str, Any]:
        """Plain-Python dict (JSON-ready) of all fields plus the ``*_deg`` views.

        Args:
            nan_as_none: Replace NaN by None (JSON has no NaN).

        Returns:
            Field name -> value, harmonics as lists, plus ``group_definitions``.
        """
        data: dict[str, Any] = asdict(self)
        for name in ('tip_twist_max', 'tip_twist_min', 'mid_twist_max', 'mid_twist_min',
                     'twist_phase'):  # fmt: skip
            data[f'{name}_deg'] = math.degrees(getattr(self, name))
        for key, value in data.items():
            if isinstance(value, tuple):
                data[key] = list(value)
        if nan_as_none:
            for key, value in data.items():
                if isinstance(value, float) and not math.isfinite(value):
                    data[key] = None
                elif isinstance(value, list):
                    data[key] = [
                        None if isinstance(v, float) and not math.isfinite(v) else v for v in value
                    ]
        data['group_definitions'] = dict(GROUP_DEFINITIONS)
        return data


def _weights(phase: FloatArray) -> FloatArray:
    """Periodic trapezoid weights in phase, normalised to sum 1; shape (cases, S)."""
    ahead = np.concatenate([phase[:, 1:], phase[:, :1] + TWO_PI], axis=1)
    behind = np.concatenate([phase[:, -1:] - TWO_PI, phase[:, :-1]], axis=1)
    w = (ahead - behind) / 2.0
    total = w.sum(axis=1, keepdims=True)
    degenerate = ~(total > 1e-12)
    w = np.where(degenerate, 1.0, w)
    return np.asarray(w / w.sum(axis=1, keepdims=True))


def _is_uniform(phase: FloatArray) -> bool:
    """True when the samples are S equal phase steps spanning exactly one cycle."""
    if phase.shape[1] < 4:
        return False
    d = np.diff(phase, axis=1)
    step = TWO_PI / phase.shape[1]
    return bool(np.all(np.abs(d - step) < 1e-9 * step))


def _interp_extremes(spec: NDArray[np.complex128], s: int) -> tuple[FloatArray, FloatArray]:
    """(max, min) of the 8x-oversampled trigonometric interpolant.

    Args:
        spec: ``rfft(x) / s`` of the samples, shape (..., s // 2 + 1).
        s: Number of samples.
    """
    spec = spec.copy()
    if s % 2 == 0:
        # The Nyquist bin of an even-length signal stands for both +/- frequencies: halve it
        # so that the zero-padded inverse interpolates instead of doubling it.
        spec[..., -1] /= 2.0
    fine = np.fft.irfft(spec, n=_OVERSAMPLE * s, axis=-1) * (_OVERSAMPLE * s)
    return fine.max(axis=-1), fine.min(axis=-1)


def cycle_arrays(
    phase: FloatArray,
    flap_angle: FloatArray,
    thrust: FloatArray,
    thrust_inertial: FloatArray,
    lift: FloatArray,
    power: FloatArray,
    hinge_moment: FloatArray,
    tip_twist: FloatArray,
    mid_twist: FloatArray,
    uniform: bool | None = None,
) -> dict[str, FloatArray]:
    """Cycle statistics of many cases at once.

    Uniform phase sampling (the batch runs) uses one real FFT for means, harmonics and the
    interpolated extremes; irregular sampling (live analyzers) uses phase-weighted sums.

    Args:
        phase: Flap phase of each sample [rad], shape (cases, S), ascending within a cycle.
        flap_angle: gamma [rad], (cases, S).
        thrust: F_X [N], (cases, S).
        thrust_inertial: Inertial part of F_X [N], (cases, S).
        lift: F_Z [N], (cases, S).
        power: P [W], (cases, S).
        hinge_moment: Hinge moment [N m], (cases, S).
        tip_twist: Tip twist [rad], (cases, S).
        mid_twist: Twist at b/4 [rad], (cases, S).
        uniform: The samples are S equal phase steps over one cycle (None: check).

    Returns:
        Arrays over cases: ``mean_*``, ``*_max``, ``*_min``, ``*_harmonics`` (cases, 7) and
        ``twist_phase`` (names: flap, thrust, thrust_inertial, lift, power, hinge, tip, mid).
    """
    names = ('flap', 'thrust', 'thrust_inertial', 'lift', 'power', 'hinge', 'tip', 'mid')
    stack = np.stack(
        [flap_angle, thrust, thrust_inertial, lift, power, hinge_moment, tip_twist, mid_twist],
        axis=1,
    )  # (cases, 8, S)
    s = stack.shape[-1]
    if uniform is None:
        uniform = _is_uniform(phase)
    if uniform and s >= 2 * HARMONICS + 2:
        spec = np.fft.rfft(stack, axis=-1) / s
        # Samples start at phase[:, 0], not 0: rotate to theta-referenced coefficients.
        k = np.arange(HARMONICS + 1, dtype=float)
        coef = spec[..., : HARMONICS + 1] * np.exp(-1j * phase[:, :1, None] * k)
        hi, lo = _interp_extremes(spec, s)
        hi = np.maximum(hi, stack.max(axis=-1))
        lo = np.minimum(lo, stack.min(axis=-1))
    else:
        w = _weights(phase)
        k = np.arange(HARMONICS + 1, dtype=float)
        basis = np.exp(-1j * phase[:, :, None] * k[None, None, :])  # (cases, S, 7)
        coef = (stack * w[:, None, :]) @ basis  # (cases, 8, 7): X_k
        hi, lo = stack.max(axis=-1), stack.min(axis=-1)
    mags = np.abs(coef)
    mags[..., 1:] *= 2.0
    means = coef[..., 0].real
    out: dict[str, FloatArray] = {}
    for i, name in enumerate(names):
        out[f'mean_{name}'] = means[:, i]
        out[f'{name}_max'] = hi[:, i]
        out[f'{name}_min'] = lo[:, i]
        out[f'{name}_harmonics'] = mags[:, i, :]
    flap1 = coef[:, 0, 1]
    tip1 = coef[:, 6, 1]
    scale = np.maximum(np.abs(flap_angle).max(axis=1), 1e-300)
    valid = (np.abs(flap1) > 1e-9 * scale) & (np.abs(tip1) > 0.0)
    dphi = np.angle(tip1) - np.angle(flap1)
    wrapped = math.pi - (math.pi - dphi) % TWO_PI  # (-pi, pi]
    out['twist_phase'] = np.where(valid, wrapped, np.nan)
    return out


def _build_metrics(
    val: Callable[[str], float],
    harm: Callable[[str], tuple[float, ...]],
    groups: tuple[float, ...],
    params: ModelParams,
    *,
    cycle_index: int,
    start_time: float,
    end_time: float,
    frequency: float,
    samples: int,
    settled: bool,
) -> CycleMetrics:
    """One :class:`CycleMetrics` from a row's scalar and harmonic accessors and its four groups."""
    mean_thrust = val('mean_thrust')
    mean_power = val('mean_power')
    v = params.vehicle
    return CycleMetrics(
        cycle_index=cycle_index,
        start_time=start_time,
        end_time=end_time,
        frequency=frequency,
        samples=samples,
        mean_thrust=mean_thrust,
        mean_thrust_inertial=val('mean_thrust_inertial'),
        mean_lift=val('mean_lift'),
        mean_power=mean_power,
        mean_input_power=(mean_power + v.friction_power) / v.mechanism_efficiency,
        mean_hinge_moment=val('mean_hinge'),
        thrust_amplitude=(val('thrust_max') - val('thrust_min')) / 2.0,
        lift_amplitude=(val('lift_max') - val('lift_min')) / 2.0,
        power_amplitude=(val('power_max') - val('power_min')) / 2.0,
        hinge_moment_amplitude=(val('hinge_max') - val('hinge_min')) / 2.0,
        thrust_harmonics=harm('thrust'),
        lift_harmonics=harm('lift'),
        power_harmonics=harm('power'),
        tip_twist_harmonics=harm('tip'),
        tip_twist_max=val('tip_max'),
        tip_twist_min=val('tip_min'),
        mid_twist_max=val('mid_max'),
        mid_twist_min=val('mid_min'),
        tip_twist_amplitude=(val('tip_max') - val('tip_min')) / 2.0,
        twist_phase=val('twist_phase'),
        thrust_coefficient=groups[0],
        propulsive_efficiency=groups[1],
        reduced_frequency=groups[2],
        stiffness_parameter=groups[3],
        undefined_groups=tuple(
            name
            for name, value in zip(GroupValues._fields, groups, strict=True)
            if not math.isfinite(value)
        ),
        settled=settled,
    )


def metrics_from_arrays(
    arrays: dict[str, FloatArray],
    index: int,
    *,
    cycle_index: int,
    start_time: float,
    end_time: float,
    frequency: float,
    samples: int,
    params: ModelParams,
    settled: bool,
) -> CycleMetrics:
    """Build the :class:`CycleMetrics` of case ``index`` from :func:`cycle_arrays` output.

    Args:
        arrays: Output of :func:`cycle_arrays`.
        index: Case index into the arrays.
        cycle_index: Cycle number.
        start_time: Time of the first sample [s].
        end_time: End of the cycle [s].
        frequency: f [Hz] for the groups.
        samples: Number of samples.
        params: Case parameters (groups, input-power estimate).
        settled: Settle flag.

    Returns:
        The metrics.
    """

    def val(name: str) -> float:
        return float(arrays[name][index])

    def harm(name: str) -> tuple[float, ...]:
        return tuple(float(v) for v in arrays[f'{name}_harmonics'][index])

    groups: GroupValues = dimensionless_groups(
        val('mean_thrust'), val('mean_power'), frequency, GroupConstants.for_case(params)
    )
    return _build_metrics(
        val, harm, tuple(float(g) for g in groups), params,
        cycle_index=cycle_index, start_time=start_time, end_time=end_time,
        frequency=frequency, samples=samples, settled=settled,
    )  # fmt: skip


def metrics_from_columns(
    arrays: dict[str, FloatArray],
    *,
    cycle_index: Sequence[int],
    start_time: Sequence[float],
    end_time: Sequence[float],
    samples: int,
    params: Sequence[ModelParams],
    settled: Sequence[bool],
) -> list[CycleMetrics]:
    """:func:`metrics_from_arrays` for every case row of ``arrays`` at once (same values).

    The arrays are converted to Python floats once, and the group constants are computed once
    per distinct parameter object, so many cycles of one run cost little Python time.

    Args:
        arrays: Output of :func:`cycle_arrays` with rows j = 0..J-1.
        cycle_index: Cycle number per row.
        start_time: Time of the first sample per row [s].
        end_time: End of the cycle per row [s].
        samples: Number of samples per cycle.
        params: Case parameters per row (frequency, groups, input-power estimate).
        settled: Settle flag per row.

    Returns:
        One :class:`CycleMetrics` per row.
    """
    lists = {name: values.tolist() for name, values in arrays.items()}
    # Groups vectorised over the rows of each parameter object (same arithmetic per row).
    members: dict[int, list[int]] = {}
    for j, p in enumerate(params):
        members.setdefault(id(p), []).append(j)
    group_rows: list[tuple[float, ...]] = [()] * len(params)
    for rows in members.values():
        p = params[rows[0]]
        if len(rows) == 1:
            # one cycle of this case (a batch's final cycles): the plain-float path, 20x
            # cheaper than numpy on 1-element arrays
            j = rows[0]
            one = dimensionless_groups(
                lists['mean_thrust'][j],
                lists['mean_power'][j],
                p.kinematics.frequency,
                GroupConstants.for_case(p),
            )
            group_rows[j] = tuple(float(v) for v in one)
            continue
        values = dimensionless_groups(
            np.asarray([lists['mean_thrust'][j] for j in rows], dtype=float),
            np.asarray([lists['mean_power'][j] for j in rows], dtype=float),
            np.full(len(rows), p.kinematics.frequency, dtype=float),
            GroupConstants.for_case(p),
        )
        columns = [np.asarray(v, dtype=float).reshape(-1).tolist() for v in values]
        for i, j in enumerate(rows):
            group_rows[j] = tuple(c[i] for c in columns)
    out = []
    for j, p in enumerate(params):
        row = {name: values[j] for name, values in lists.items()}

        def val(name: str, row: dict[str, Any] = row) -> float:
            return float(row[name])

        def harm(name: str, row: dict[str, Any] = row) -> tuple[float, ...]:
            return tuple(row[f'{name}_harmonics'])

        out.append(
            _build_metrics(
                val,
                harm,
                group_rows[j],
                p,
                cycle_index=int(cycle_index[j]),
                start_time=float(start_time[j]),
                end_time=float(end_time[j]),
                frequency=p.kinematics.frequency,
                samples=samples,
                settled=bool(settled[j]),
            )
        )
    return out


@functools.lru_cache(maxsize=32)
def _uniform_basis(s: int) -> NDArray[np.complex128]:
    """exp(-i k theta_j) / S for S uniform phases from 0, k = 0..HARMONICS; shape (S, 7)."""
    k = np.arange(HARMONICS + 1, dtype=float)
    basis = np.exp(-1j * (TWO_PI * np.arange(s) / s)[:, None] * k) / s
    basis.setflags(write=False)
    return basis


def settle_quantities(
    phase: FloatArray | None, thrust: FloatArray, power: FloatArray, tip_twist: FloatArray
) -> NDArray[np.complex128]:
    """Waveform fingerprint of one cycle for the settle test: harmonics 0..6 of three signals.

    Args:
        phase: Sample phases (cases, S), or None for S uniform samples from a cycle start.
        thrust: F_X samples [N], (cases, S).
        power: P samples [W], (cases, S).
        tip_twist: Tip twist samples [rad], (cases, S).

    Returns:
        Complex coefficients (cases, 3, 7): X_0 and 2 X_k (k = 1..6) of thrust, power and tip
        twist, referenced to the flap phase (so they repeat when the waveform repeats).
    """
    stack = np.stack([thrust, power, tip_twist], axis=1)  # (cases, 3, S)
    if phase is None:
        coef = stack @ _uniform_basis(stack.shape[-1])
    else:
        k = np.arange(HARMONICS + 1, dtype=float)
        w = _weights(phase)
        basis = np.exp(-1j * phase[:, :, None] * k) * w[:, :, None]  # (cases, S, 7)
        coef = stack @ basis
    coef[..., 1:] *= 2.0
    return np.asarray(coef)


class SettleTracker:
    """Cycle-to-cycle settle test for many cases (see the module docstring).

    A case is settled when, for thrust, power and tip twist, no harmonic 0..6 changed from the
    previous cycle by more than ``tolerance`` times the sum of that signal's harmonic
    magnitudes (+ 1e-9 SI), for ``settle_cycles`` consecutive cycles. Comparing the waveform's
    harmonics, not only its mean, avoids declaring a long chaotic transient settled during a
    pause in the drift of the mean.

    Args:
        cases: Number of cases.
        tolerance: Relative tolerance (``numerics.settle_tolerance``).
        settle_cycles: Consecutive passing comparisons required.
        min_cycles: Cycles that must be completed before a case may be settled.
    """

    def __init__(self, cases: int, tolerance: float, settle_cycles: int, min_cycles: int) -> None:
        self.tolerance = tolerance
        self.settle_cycles = settle_cycles
        self.min_cycles = min_cycles
        self._prev = np.full((cases, 3, HARMONICS + 1), np.nan + 0j)
        self.streak = np.zeros(cases, dtype=int)
        self.cycles = np.zeros(cases, dtype=int)

    def update(self, fingerprint: NDArray[np.complex128]) -> NDArray[np.bool_]:
        """Feed one completed cycle of every case (output of :func:`settle_quantities`).

        Returns:
            Settled flags, shape (cases,).
        """
        scale = np.abs(fingerprint).sum(axis=2)  # (cases, 3)
        change = np.abs(fingerprint - self._prev).max(axis=2)
        with np.errstate(invalid='ignore'):
            ok = np.all(change <= self.tolerance * scale + _ABS_TOL, axis=1)
        self.streak = np.where(ok, self.streak + 1, 0)
        self._prev = fingerprint
        self.cycles = self.cycles + 1
        return np.asarray((self.streak >= self.settle_cycles) & (self.cycles >= self.min_cycles))

    def restart(self) -> None:
        """Forget the history (after an operating-point change)."""
        self._prev[:] = np.nan
        self.streak[:] = 0
        self.cycles[:] = 0

    def keep(self, mask: NDArray[np.bool_]) -> None:
        """Drop cases (batch compaction)."""
        self._prev = self._prev[mask]
        self.streak = self.streak[mask]
        self.cycles = self.cycles[mask]


class CycleAnalyzer:
    """Streaming cycle metrics for one case: samples in, :class:`CycleMetrics` out per cycle.

    A cycle closes when a sample arrives whose phase lies in a later cycle; the metrics use
    the samples of the closed cycle (phase-weighted, so irregular sampling is handled).

    Args:
        params: Case parameters (groups, settle test, friction/efficiency).
        min_samples: Cycles with fewer samples are skipped (no metrics).
    """

    _FIELDS = ('flap_angle', 'thrust', 'thrust_inertial', 'lift', 'power', 'hinge_moment',
               'tip_twist', 'mid_twist')  # fmt: skip

    def __init__(self, params: ModelParams, min_samples: int = 8) -> None:
        self.params = params
        self.min_samples = min_samples
        n = params.numerics
        self._tracker = SettleTracker(1, n.settle_tolerance, n.settle_cycles, n.min_cycles)
        self._cycle: int | None = None
        self._rows: list[tuple[float, ...]] = []
        self.last: CycleMetrics | None = None
        # Whole cycles and seconds taken out of the phases and times it is fed (:meth:`rebase`)
        # and added back to the metrics' cycle index and times.
        self.cycle_offset = 0
        self.time_offset = 0

    def rebase(self, cycles: int, seconds: int) -> None:
        """The caller subtracts ``cycles`` x 2 pi from the phase and ``seconds`` from the time.

        A long-running caller (the live model) keeps its phase and time small this way, so they
        stay exact; the pending samples are moved likewise and the metrics keep counting cycles
        and time from the start (:attr:`cycle_offset`, :attr:`time_offset`).
        """
        if not cycles and not seconds:
            return
        shift = cycles * TWO_PI
        self._rows = [(r[0] - seconds, r[1] - shift, *r[2:]) for r in self._rows]
        if self._cycle is not None:
            self._cycle -= cycles
        self.cycle_offset += cycles
        self.time_offset += seconds

    def update_params(self, params: ModelParams) -> None:
        """Use new parameters (operating point) from now on; the settle test restarts."""
        self.params = params
        n = params.numerics
        self._tracker = SettleTracker(1, n.settle_tolerance, n.settle_cycles, n.min_cycles)

    def add(
        self,
        time: float,
        phase: float,
        flap_angle: float,
        thrust: float,
        thrust_inertial: float,
        lift: float,
        power: float,
        hinge_moment: float,
        tip_twist: float,
        mid_twist: float,
    ) -> CycleMetrics | None:
        """Add one sample (vehicle totals, SI); return metrics when a cycle completed.

        Args:
            time: t [s].
            phase: Unwrapped flap phase theta [rad].
            flap_angle: gamma [rad].
            thrust: F_X [N].
            thrust_inertial: Inertial part of F_X [N].
            lift: F_Z [N].
            power: P [W].
            hinge_moment: Hinge moment [N m].
            tip_twist: Tip twist [rad].
            mid_twist: Twist at b/4 [rad].

        Returns:
            The metrics of the cycle that this sample closed, or None.
        """
        index = math.floor(phase / TWO_PI + 1e-9)
        row = (time, phase, flap_angle, thrust, thrust_inertial, lift, power, hinge_moment,
               tip_twist, mid_twist)  # fmt: skip
        result = None
        if self._cycle is None or index < self._cycle:
            self._rows = [row]
            self._cycle = index
            return None
        if index > self._cycle:
            if len(self._rows) >= self.min_samples and index == self._cycle + 1:
                result = self._close(end_time=time)
            self._rows = [row]
            self._cycle = index
            return result
        self._rows.append(row)
        return None

    def add_many(self, *columns: FloatArray) -> list[tuple[int, CycleMetrics]]:
        """Add consecutive samples at once; the same result as :meth:`add` row by row.

        Args:
            columns: The ten arguments of :meth:`add` as arrays, each of shape (R,).

        Returns:
            ``(row, metrics)`` for every cycle closed, ``row`` being the sample that closed it.
        """
        phase = np.asarray(columns[1], dtype=float)
        index = np.floor(phase / TWO_PI + 1e-9).astype(np.int64)
        rows = list(zip(*(np.asarray(c, dtype=float).tolist() for c in columns), strict=True))
        # Runs of equal cycle index: only the first row of a run can open or close a cycle.
        starts = [0, *(np.flatnonzero(np.diff(index)) + 1).tolist(), len(rows)]
        closed: list[tuple[int, CycleMetrics]] = []
        for a, b in itertools.pairwise(starts):
            if a == b:
                continue
            k = int(index[a])
            if self._cycle is None or k != self._cycle:
                if (self._cycle is not None and k == self._cycle + 1
                        and len(self._rows) >= self.min_samples):  # fmt: skip
                    closed.append((a, self._close(end_time=rows[a][0])))
                self._rows = rows[a:b]
                self._cycle = k
            else:
                self._rows.extend(rows[a:b])
        return closed

    def _close(self, end_time: float) -> CycleMetrics:
        data = np.asarray(self._rows, dtype=float).T  # (10, S)
        cols = [data[i][None, :] for i in range(2, 10)]
        phase = data[1][None, :]
        arrays = cycle_arrays(phase, *cols)
        settled = bool(
            self._tracker.update(settle_quantities(phase, cols[1], cols[4], cols[6]))[0]
        )
        assert self._cycle is not None
        metrics = metrics_from_arrays(
            arrays,
            0,
            cycle_index=self._cycle + self.cycle_offset,
            start_time=float(data[0][0]) + self.time_offset,
            end_time=end_time + self.time_offset,
            frequency=self.params.kinematics.frequency,
            samples=data.shape[1],
            params=self.params,
            settled=settled,
        )
        self.last = metrics
        return metrics
