"""The bench as a layer of its own: measured = bench(model loads) (architecture.md, Second round).

A static test stand does not measure the wing's loads; it measures them through a mechanism, a
load cell on a mount and an amplifier. This module holds the bench model that the virtual rig
uses to *generate* a bench and the identification (:mod:`flapwing_sim.core.identify`) uses to
*identify* one. It is written for a steady step (constant flap frequency ``f``), where the model's
settled cycle is periodic in the flap phase ``theta`` and every linear bench term acts harmonic by
harmonic:

``measured_x(t) = g_x [H * (B(thrust) + c_xz lift)](theta(t) - 2 pi f d) + o_x + r_x t``
``measured_z(t) = g_z [H * (lift + c_zx B(thrust))](theta(t) - 2 pi f d) + o_z + r_z t``

* ``B``: downstroke backlash, a gap of ``backlash_fraction`` times the cycle's peak thrust taken
  off the thrust over the downstroke (:func:`backlash_window`; paper Sec. 7, Fig. 17: every
  other thrust cycle, the downstroke one, falls short).
* ``H``: the load cell on its mount, second order ``wn^2 / (s^2 + 2 zeta wn s + wn^2)`` (unit DC
  gain), ``wn = 2 pi natural_frequency_hz``.
* ``d``: a pure time shift (amplifier, filters, transport) [s]; positive: the bench lags.
* ``g``: a gain per axis (calibration error) [-]; ``o``: offset [N]; ``r``: linear drift [N/s].
* ``c_xz``, ``c_zx``: the cross-talk the calibration leaves (lift on the thrust channel, thrust
  on the lift channel) [-]: ``diag(g) [[1, c_xz], [c_zx, 1]]`` is, to first order, the
  calibration's decoupling matrix times the bench's true sensitivity and cross-talk.

Electrical power (paper Sec. 6), sample by sample: ``P_el(t) = clip(P_wing(theta(t)) /
mechanism_efficiency + P_friction (1 - exp(-f / friction_onset_hz)), +-V I_max)`` with the
supply's current limit ``I_max`` at the motor voltage ``V`` (:func:`electrical_power`).

numpy/scipy/stdlib only.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields
from typing import Final

import numpy as np
import numpy.typing as npt

from flapwing_sim.errors import ParameterError

__all__ = [
    'BENCH_SPECS',
    'BenchParams',
    'BenchSpec',
    'backlash_window',
    'biquad_lowpass',
    'cycle_harmonics',
    'cycle_peak',
    'electrical_power',
    'load_cell_response',
    'measured_cycle',
    'synthesise',
]

FloatArray = npt.NDArray[np.float64]
ComplexArray = npt.NDArray[np.complex128]
TWO_PI: Final = 2.0 * math.pi


@dataclass(frozen=True)
class BenchSpec:
    """One bench parameter: dotted key, default, unit, description, valid range.

    Attributes:
        key: ``bench.<name>``.
        default: Default value (a bench with no error: unit gains, no delay, no backlash).
        unit: SI unit.
        description: What the parameter is.
        low: Smallest valid value.
        high: Largest valid value.
        precision: The resolution an identification must reach to call it identified (an
            absolute value, or relative to the value where ``relative``).
        relative: ``precision`` is relative to the value.
    """

    key: str
    default: float
    unit: str
    description: str
    low: float
    high: float
    precision: float
    relative: bool = False

    @property
    def name(self) -> str:
        """The attribute name (key without ``bench.``)."""
        return self.key.split('.', 1)[1]


# fmt: off
BENCH_SPECS: Final[tuple[BenchSpec, ...]] = (
    BenchSpec('bench.delay_s', 0.0, 's',
              'Time shift of the load channels behind the flap phase (amplifier, transport)',
              -0.05, 0.05, 5e-4),
    BenchSpec('bench.natural_frequency_hz', 1000.0, 'Hz',
              'Natural frequency of the load cell on its mount (second order, unit DC gain)',
              10.0, 5000.0, 0.25, relative=True),
    BenchSpec('bench.damping_ratio', 0.7, '-',
              'Damping ratio of the load cell on its mount', 0.02, 3.0, 0.5, relative=True),
    BenchSpec('bench.gain_x', 1.0, '-',
              'Gain of the thrust channel after calibration (true / nominal sensitivity)',
              0.2, 5.0, 0.02, relative=True),
    BenchSpec('bench.gain_z', 1.0, '-',
              'Gain of the lift channel after calibration (true / nominal sensitivity)',
              0.2, 5.0, 0.02, relative=True),
    BenchSpec('bench.offset_x_n', 0.0, 'N', 'Thrust offset left after the tare at t = 0',
              -5.0, 5.0, 0.005),
    BenchSpec('bench.offset_z_n', 0.0, 'N', 'Lift offset left after the tare at t = 0',
              -5.0, 5.0, 0.005),
    BenchSpec('bench.drift_x_n_per_s', 0.0, 'N/s', 'Linear drift of the thrust channel',
              -0.1, 0.1, 2e-4),
    BenchSpec('bench.drift_z_n_per_s', 0.0, 'N/s', 'Linear drift of the lift channel',
              -0.1, 0.1, 2e-4),
    BenchSpec('bench.backlash_fraction', 0.0, '-',
              'Downstroke thrust gap as a fraction of the cycle peak thrust (paper Fig. 17)',
              0.0, 0.9, 0.03),
    BenchSpec('bench.residual_crosstalk_xz', 0.0, '-',
              'Lift on the thrust channel left after the calibration decouples the cell',
              -0.5, 0.5, 0.005),
    BenchSpec('bench.residual_crosstalk_zx', 0.0, '-',
              'Thrust on the lift channel left after the calibration decouples the cell',
              -0.5, 0.5, 0.005),
    BenchSpec('bench.mechanism_efficiency', 1.0, '-',
              'Wing power / shaft power of gearbox and four-bar (paper Sec. 6)',
              0.05, 1.0, 0.05, relative=True),
    BenchSpec('bench.friction_power_w', 0.0, 'W',
              'Frictional power of the mechanism while flapping (paper Sec. 6: 4.8 W)',
              0.0, 100.0, 0.5),
    BenchSpec('bench.friction_onset_hz', 0.5, 'Hz',
              'Frequency scale over which the friction power builds up from 0', 1e-3, 100.0,
              0.5, relative=True),
)
# fmt: on
SPECS_BY_KEY: Final = {s.key: s for s in BENCH_SPECS}


@dataclass(frozen=True)
class BenchParams:
    """The bench model's parameters (see the module docstring; units as in :data:`BENCH_SPECS`).

    Attributes:
        delay_s: Time shift of the load channels [s].
        natural_frequency_hz: Load-cell natural frequency [Hz].
        damping_ratio: Load-cell damping ratio [-].
        gain_x: Thrust-channel gain [-].
        gain_z: Lift-channel gain [-].
        offset_x_n: Thrust offset [N].
        offset_z_n: Lift offset [N].
        drift_x_n_per_s: Thrust drift [N/s].
        drift_z_n_per_s: Lift drift [N/s].
        backlash_fraction: Downstroke gap / peak thrust [-].
        residual_crosstalk_xz: Residual lift on the thrust channel [-].
        residual_crosstalk_zx: Residual thrust on the lift channel [-].
        mechanism_efficiency: Wing power / shaft power [-].
        friction_power_w: Friction power [W].
        friction_onset_hz: Friction onset frequency scale [Hz].
    """

    delay_s: float = 0.0
    natural_frequency_hz: float = 1000.0
    damping_ratio: float = 0.7
    gain_x: float = 1.0
    gain_z: float = 1.0
    offset_x_n: float = 0.0
    offset_z_n: float = 0.0
    drift_x_n_per_s: float = 0.0
    drift_z_n_per_s: float = 0.0
    backlash_fraction: float = 0.0
    residual_crosstalk_xz: float = 0.0
    residual_crosstalk_zx: float = 0.0
    mechanism_efficiency: float = 1.0
    friction_power_w: float = 0.0
    friction_onset_hz: float = 0.5

    def __post_init__(self) -> None:
        for spec in BENCH_SPECS:
            value = getattr(self, spec.name)
            if isinstance(value, bool) or not isinstance(value, int | float):
                msg = f'{spec.key}={value!r} must be a number [{spec.unit}]'
                raise ParameterError(msg)
            if not (math.isfinite(value) and spec.low <= value <= spec.high):
                msg = (
                    f'{spec.key}={value!r} is outside [{spec.low}, {spec.high}] {spec.unit} '
                    f'({spec.description})'
                )
                raise ParameterError(msg)
            object.__setattr__(self, spec.name, float(value))

    def to_flat(self) -> dict[str, float]:
        """``{'bench.<name>': value}`` for every parameter."""
        return {f'bench.{f.name}': float(getattr(self, f.name)) for f in fields(self)}

    @classmethod
    def from_flat(cls, values: dict[str, object]) -> BenchParams:
        """Build from ``{'bench.<name>': value}`` (or bare names); unknown keys raise.

        Raises:
            ParameterError: An unknown key or an invalid value.
        """
        known = {f.name for f in fields(cls)}
        kwargs: dict[str, float] = {}
        for key, value in values.items():
            name = key[len('bench.') :] if key.startswith('bench.') else key
            if name not in known:
                valid = ', '.join(sorted(known))
                msg = f'unknown bench parameter {key!r}; valid: {valid}'
                raise ParameterError(msg)
            kwargs[name] = value  # type: ignore[assignment]
        return cls(**kwargs)


def backlash_window(phase_rad: npt.ArrayLike) -> FloatArray:
    """Where the downstroke backlash acts: 1 over most of the downstroke, 0 on the upstroke.

    Smoothed over ``cos(theta)`` in [-0.2, 0.2] (the stroke reversals), with theta the flap phase
    of ``gamma = A sin(theta) + gamma_0`` (the downstroke is ``cos(theta) < 0``).

    Args:
        phase_rad: Flap phase [rad], any shape.

    Returns:
        Window values in [0, 1], same shape.
    """
    return np.asarray(np.clip((0.2 - np.cos(np.asarray(phase_rad, dtype=float))) / 0.4, 0.0, 1.0))


def biquad_lowpass(fn_hz: float, zeta: float, dt: float) -> tuple[list[float], list[float]]:
    """Bilinear-transform coefficients ``(b, a)`` of the load cell's second-order low-pass.

    Args:
        fn_hz: Natural frequency [Hz].
        zeta: Damping ratio [-].
        dt: Sample period [s].

    Returns:
        ``b``, ``a`` for :func:`scipy.signal.lfilter` (unit DC gain).
    """
    wn = TWO_PI * fn_hz
    k = 2.0 / dt
    a0 = k * k + 2.0 * zeta * wn * k + wn * wn
    b = [wn * wn / a0, 2.0 * wn * wn / a0, wn * wn / a0]
    a = [1.0, (2.0 * wn * wn - 2.0 * k * k) / a0, (k * k - 2.0 * zeta * wn * k + wn * wn) / a0]
    return b, a


def load_cell_response(
    frequency_hz: npt.ArrayLike, fn_hz: float, zeta: float, sample_rate_hz: float | None = None
) -> ComplexArray:
    """Frequency response of the load cell (second order, unit DC gain).

    With ``sample_rate_hz`` the response is that of the sampled cell as :func:`biquad_lowpass`
    discretises it (bilinear transform: the analog response at the warped frequency
    ``(fs / pi) tan(pi f / fs)``), the equivalent filter the virtual rig applies; without it,
    the continuous ``H(j w)``. The two differ by under 1 % in natural frequency below fs / 10.

    Args:
        frequency_hz: Frequencies [Hz], any shape.
        fn_hz: Natural frequency [Hz].
        zeta: Damping ratio [-].
        sample_rate_hz: Sample rate of the discretised cell [Hz], or None.

    Returns:
        Complex response, same shape.
    """
    f = np.asarray(frequency_hz, dtype=float)
    if sample_rate_hz is not None:
        f = (sample_rate_hz / math.pi) * np.tan(math.pi * np.minimum(f / sample_rate_hz, 0.49))
    r = f / fn_hz
    return np.asarray(1.0 / (1.0 - r * r + 2j * zeta * r), dtype=np.complex128)


def cycle_harmonics(values: npt.ArrayLike, n_harmonics: int) -> ComplexArray:
    """Fourier coefficients of one cycle sampled uniformly in phase from 0.

    ``x(theta) = Re sum_k c_k exp(i k theta)`` for k = 0..K (c_0 real: the mean; c_k for k >= 1
    carries both the positive and the negative frequency).

    Args:
        values: Samples over one cycle, shape (S,) or (..., S).
        n_harmonics: K (<= S / 2 - 1).

    Returns:
        Shape (..., K + 1).
    """
    x = np.asarray(values, dtype=float)
    s = x.shape[-1]
    spec = np.fft.rfft(x, axis=-1) / s
    spec[..., 1:] *= 2.0
    return np.asarray(spec[..., : n_harmonics + 1], dtype=np.complex128)


# Points of the interpolated cycle :func:`cycle_peak` searches (>= the samples themselves).
PEAK_GRID: Final = 1024


def cycle_peak(values: npt.ArrayLike) -> float:
    """Peak ``|x|`` of one periodic cycle, between its samples too.

    The backlash gap scales with the cycle's peak thrust, so the peak must not depend on where
    the samples happen to fall: a sharp 8 Hz thrust peak sampled 64 times a cycle reads 0.6 %
    low (0.04 N of 6.6 N on the bench vehicle), which moves the mean measured thrust by 6 mN
    at a backlash of 0.3. The samples' trigonometric (band-limited) interpolant is evaluated on
    :data:`PEAK_GRID` points instead, so grids of 64, 128 or 256 samples agree to ~0.1 %.

    Args:
        values: Samples over one cycle, uniform in phase, shape (S,), S >= 2.

    Returns:
        The peak magnitude [same unit as ``values``].
    """
    x = np.asarray(values, dtype=float)
    s = x.size
    n = max(PEAK_GRID, s)
    spec = np.fft.rfft(x)
    if s % 2 == 0:
        spec[-1] *= 0.5  # the Nyquist term of an even grid splits between +/- S/2 when refined
    fine = np.fft.irfft(spec, n) * (n / s)
    return float(max(np.max(np.abs(fine)), np.max(np.abs(x))))


def synthesise(coefficients: ComplexArray, phase_rad: npt.ArrayLike) -> FloatArray:
    """Evaluate ``Re sum_k c_k exp(i k theta)`` at phases ``theta`` [rad] (shape (N,))."""
    theta = np.asarray(phase_rad, dtype=float)
    k = np.arange(coefficients.shape[-1])
    # Recurrence-free but vectorised: (N, K+1) complex exponentials.
    basis = np.exp(1j * np.multiply.outer(theta, k))
    return np.asarray((basis @ coefficients).real, dtype=float)


def measured_cycle(
    bench: BenchParams,
    phase_rad: npt.ArrayLike,
    thrust_n: npt.ArrayLike,
    lift_n: npt.ArrayLike,
    frequency_hz: float,
    n_harmonics: int = 24,
) -> tuple[ComplexArray, ComplexArray]:
    """The bench applied to one settled model cycle: harmonics of measured thrust and lift.

    Backlash, cross-talk, load-cell dynamics, delay and gain; not the offset and drift (they
    depend on time, see :func:`synthesise` and add ``offset + drift t``).

    Args:
        bench: Bench parameters.
        phase_rad: Model flap phase of the cycle samples [rad], uniform from 0, shape (S,).
        thrust_n: Model thrust over the cycle [N], (S,).
        lift_n: Model lift over the cycle [N], (S,).
        frequency_hz: Flap frequency of the step [Hz] (> 0).
        n_harmonics: Harmonics kept (<= S / 2 - 1).

    Returns:
        ``(thrust_coefficients, lift_coefficients)``, each shape (K + 1,) as
        :func:`cycle_harmonics`, as seen at the bench's flap phase.
    """
    if not frequency_hz > 0:
        msg = f'frequency_hz={frequency_hz!r} must be > 0 Hz for a steady step'
        raise ParameterError(msg)
    thrust = np.asarray(thrust_n, dtype=float)
    gap = bench.backlash_fraction * cycle_peak(thrust)
    thrust = thrust - gap * backlash_window(phase_rad)
    ct = cycle_harmonics(thrust, n_harmonics)
    cl = cycle_harmonics(np.asarray(lift_n, dtype=float), n_harmonics)
    fk = frequency_hz * np.arange(n_harmonics + 1)
    transfer = load_cell_response(fk, bench.natural_frequency_hz, bench.damping_ratio) * np.exp(
        -1j * TWO_PI * fk * bench.delay_s
    )
    x = ct + bench.residual_crosstalk_xz * cl
    z = cl + bench.residual_crosstalk_zx * ct
    return x * transfer * bench.gain_x, z * transfer * bench.gain_z


def electrical_power(
    bench: BenchParams,
    wing_power_w: npt.ArrayLike,
    frequency_hz: npt.ArrayLike,
    power_limit_w: npt.ArrayLike | None = None,
) -> FloatArray:
    """Electrical power drawn by the motor [W] for a mechanical wing power [W] at ``f`` [Hz].

    The same chain as the virtual rig's motor (flapwing_rig.devices.virtual_rig): shaft power
    ``P_wing / eta + P_friction (1 - exp(-f / f_on))``, then the supply's current limit, here as
    the power it allows, ``power_limit_w = V I_max`` (None: no limit).

    Args:
        bench: Bench parameters (efficiency, friction power and onset).
        wing_power_w: Instantaneous or mean mechanical wing power [W], any shape.
        frequency_hz: Flap frequency [Hz], broadcastable.
        power_limit_w: ``V I_max`` [W], broadcastable, or None.

    Returns:
        Electrical power [W], the broadcast shape.
    """
    f = np.maximum(np.asarray(frequency_hz, dtype=float), 0.0)
    friction = bench.friction_power_w * (1.0 - np.exp(-f / bench.friction_onset_hz))
    shaft = np.asarray(wing_power_w, dtype=float) / bench.mechanism_efficiency + friction
    if power_limit_w is not None:
        lim = np.asarray(power_limit_w, dtype=float)
        shaft = np.clip(shaft, -lim, lim)
    return np.asarray(shaft)
