"""Run-time guard against spurious step-scale oscillations of the explicit strip terms.

The automatic step count (:func:`flapwing_sim.core.solver.steps_per_cycle`) is an a-priori
estimate. Where it is too long (docs/validation.md, known issue 1: forward centres of
gravity, whose aerodynamic pitch damping x_cg phi_t vanishes), the scheme does not blow up but
falls into a bounded oscillation near the step frequency: 406 deg tip twist instead of 12 deg.
Such an oscillation is unmistakable in the sampled tip twist of a cycle: nearly all of its
energy lies in harmonics >= S/4 of the flap frequency (S = steps per cycle), where a resolved
solution has next to none (measured: fraction 0.99 for the spurious cycles of known issue 1,
<= 3e-5 for converged ones at 32 steps, 1e-13 at 128).

The guard evaluates that fraction for every case after every cycle and marks a case
*spurious* when it is above :data:`EARLY_FRACTION` from cycle :data:`FIRST_CYCLE` on, or above
:data:`FINAL_FRACTION` in a cycle returned as settled (or as the last of a fixed number of
cycles). A run that ends unsettled at ``numerics.max_cycles`` is held to EARLY_FRACTION only:
it returns no settled cycle, and its broadband content is physical, not step-scale (until
issue 13's ninth session it was refined as well: on the 41 x 41 default sweep that was 90
chaotic soft-wing cases run again at up to 8x, 2.8 M of 5.9 M case-steps, for 5 that then
settled at 64 or 128 steps, and 2 "spurious oscillation persists" errors at 256 steps for
cases with 5.8 and 17.7 % of their energy above S/4 at 32, not a spurious oscillation's
99 %). The runner (:mod:`flapwing_sim.core.simulation`) then runs a spurious case again
with twice the steps per cycle, up to :data:`MAX_REFINE` doublings, and otherwise stops with
an error naming the parameters; a spurious cycle is never returned as settled.

A settled case also passes the *step check* (issue 13: no settled result more than 1 % from
a 4x finer step): the run continues from its settled state with twice the steps per cycle
until it settles again (the scheme's force history allows a change of step) and
:func:`step_deviation` compares the two settled cycles. Measured on the tests' grid, the
deviation from a 4x finer step was 1.0-2.0x this doubled-step one (the step count switches
modes between exact and backward-Euler propagation, so the error is not yet asymptotic at 32
steps), so: at most half of :data:`STEP_TOLERANCE` passes; more than all of it fails; in
between, a further continuation with four times the steps decides. A case that fails runs
again from t = 0 with twice the steps (same ladder, same :data:`MAX_REFINE`); at the last level
it is returned unsettled with :func:`unconverged_message` as its error. A case whose
continuation does not settle within :data:`CHECK_MAX_CYCLES` is returned not settled: with a
finer step there is no settled cycle near the one found.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from flapwing_sim.core.metrics import _interp_extremes
from flapwing_sim.core.params import ModelParams

__all__ = [
    'EARLY_FRACTION',
    'FINAL_FRACTION',
    'FIRST_CYCLE',
    'MAX_REFINE',
    'STEP_TOLERANCE',
    'check_quantities',
    'diverged_message',
    'high_band_fraction',
    'spurious_message',
    'step_deviation',
    'unconverged_message',
]

FloatArray = NDArray[np.float64]

# High-band energy fraction above which a cycle in the transient is spurious (cycle index
# >= FIRST_CYCLE): 0.99 measured for the spurious cycles, so 0.5 leaves a wide margin, and
# resolved transients (ringing of resolved modes) stay far below it.
EARLY_FRACTION = 0.5
# High-band fraction above which the returned cycle is rejected: 300x the largest value of
# a converged cycle at 32 steps seen in the calibration (3e-5).
FINAL_FRACTION = 1e-2
# First cycle (0-based) checked against EARLY_FRACTION: cycle 0 holds the start transient.
FIRST_CYCLE = 1
# Largest number of step doublings (8x the automatic step count).
MAX_REFINE = 3
# Largest deviation of a settled cycle from the 4x finer step (step_deviation; issue 13's
# target). The reference vehicle's own deviation at 32 steps is 0.97 % of its tip-twist
# amplitude (0.99 % against 512 steps), so the default numerics sit just inside it.
STEP_TOLERANCE = 0.01
# Cycles a continuation of the step check may take to settle again: it starts on the settled
# cycle, so it normally needs settle_cycles + 1; a case whose continuation has not settled
# after them is reported not settled.
CHECK_MAX_CYCLES = 40
# Tip-twist amplitude [rad] below which the fraction is not meaningful (regularises 0/0).
_AMPLITUDE_FLOOR = 1e-6


def high_band_fraction(tip_twist: FloatArray) -> FloatArray:
    """Fraction of a cycle's tip-twist energy (mean removed) in harmonics >= S/4.

    Args:
        tip_twist: Tip twist over one cycle at the S step samples [rad], shape (S, cases).

    Returns:
        Fraction in [0, 1] per case, shape (cases,); non-finite input gives 1.
    """
    s = tip_twist.shape[0]
    spec = np.fft.rfft(tip_twist, axis=0)
    energy = spec.real[1:] ** 2 + spec.imag[1:] ** 2
    floor = (_AMPLITUDE_FLOOR * s) ** 2
    high = energy[max(s // 4 - 1, 0) :].sum(axis=0)
    frac = high / (energy.sum(axis=0) + floor)
    return np.asarray(np.where(np.isfinite(frac), frac, 1.0))


def _case_values(params: ModelParams) -> str:
    keys = (
        'vehicle.cg_fraction',
        'vehicle.torsional_stiffness',
        'vehicle.areal_density',
        'kinematics.frequency',
        'flight.forward_speed',
        'flight.air_density',
        'numerics.steps_per_cycle',
    )
    return ', '.join(f'{k}={params.get(k)!r}' for k in keys)


def spurious_message(params: ModelParams, steps: int) -> str:
    """Error text for a case whose step cannot be made right by refinement."""
    return (
        f'spurious step-scale oscillation persists at {steps} steps per cycle '
        f'({2**MAX_REFINE}x the automatic count); raise numerics.steps_per_cycle (8 to '
        f'1000000) for this case: {_case_values(params)}'
    )


def diverged_message(params: ModelParams, steps: int, cycle: int) -> str:
    """Error text for a case whose state became non-finite at every step tried.

    A divergence at the automatic step is usually the explicit strip terms' step limit (a case
    of the probe of issue 13 diverged in cycle 0 at 40 and 80 steps per cycle and settled at
    160), so the runner refines first; this text is for the last level, where the cause may
    also be physical (torsional divergence: the aerodynamic moment outgrows GJ).
    """
    return (
        f'state diverged (non-finite) in cycle {cycle} at {steps} steps per cycle '
        f'({2**MAX_REFINE}x the automatic count); if the wing is torsionally stable at these '
        f'values, raise numerics.steps_per_cycle (8 to 1000000): {_case_values(params)}'
    )


def check_quantities(thrust: FloatArray, power: FloatArray, tip_twist: FloatArray) -> FloatArray:
    """What the step check compares, per case, from uniformly sampled cycles.

    Args:
        thrust: F_X over one cycle at S equal phase steps [N], shape (S, cases).
        power: P at the same samples [W], (S, cases).
        tip_twist: Tip twist at the same samples [rad], (S, cases).

    Returns:
        ``[mean thrust, thrust amplitude, mean power, power amplitude, tip-twist amplitude]``
        per case, shape (cases, 5); amplitudes are (max - min) / 2 of the trigonometric
        interpolant, as in :class:`~flapwing_sim.core.metrics.CycleMetrics`.
    """
    stack = np.stack([thrust.T, power.T, tip_twist.T], axis=1)  # (cases, 3, S)
    s = stack.shape[-1]
    spec = np.fft.rfft(stack, axis=-1) / s
    hi, lo = _interp_extremes(spec, s)
    hi = np.maximum(hi, stack.max(axis=-1))
    lo = np.minimum(lo, stack.min(axis=-1))
    amp = 0.5 * (hi - lo)
    mean = spec[..., 0].real
    return np.stack([mean[:, 0], amp[:, 0], mean[:, 1], amp[:, 1], amp[:, 2]], axis=1)


def step_deviation(a: FloatArray, b: FloatArray) -> FloatArray:
    """Largest relative difference between two cycles of each case (the step check's measure).

    Args:
        a: :func:`check_quantities` of the cycles to judge, shape (cases, 5).
        b: Those of the finer-step cycles, (cases, 5).

    Returns:
        Per case (cases,): the largest of |mean thrust change| / max(|mean|, amplitude),
        the same for power (both of ``b``), and the relative tip-twist amplitude change
        (amplitude floored at 1e-9 rad); inf where any of them is not finite.
    """
    tiny = 1e-300
    d_thrust = np.abs(a[:, 0] - b[:, 0]) / np.maximum(np.maximum(np.abs(b[:, 0]), b[:, 1]), tiny)
    d_power = np.abs(a[:, 2] - b[:, 2]) / np.maximum(np.maximum(np.abs(b[:, 2]), b[:, 3]), tiny)
    d_tip = np.abs(a[:, 4] - b[:, 4]) / np.maximum(b[:, 4], 1e-9)
    dev = np.maximum(np.maximum(d_thrust, d_power), d_tip)
    return np.asarray(np.where(np.isfinite(dev), dev, np.inf))


def unconverged_message(params: ModelParams, steps: int, deviation: float) -> str:
    """Error text for a settled case whose step check fails at the last level."""
    return (
        f'step not converged: the settled cycle at {steps} steps per cycle '
        f'({2**MAX_REFINE}x the automatic count) changes by {deviation:.3g} (relative) with '
        f'a finer step, more than {STEP_TOLERANCE:g}; raise numerics.steps_per_cycle (8 to '
        f'1000000) for this case: {_case_values(params)}'
    )
