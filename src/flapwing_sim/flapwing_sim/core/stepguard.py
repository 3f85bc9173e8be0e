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
:data:`FINAL_FRACTION` in the cycle that would be returned (settled, or the last one). The
runner (:mod:`flapwing_sim.core.simulation`) then runs the case again with twice the steps per
cycle, up to :data:`MAX_REFINE` doublings, and otherwise stops with an error naming the
parameters; a spurious cycle is never returned as settled.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from flapwing_sim.core.params import ModelParams

__all__ = [
    'EARLY_FRACTION',
    'FINAL_FRACTION',
    'FIRST_CYCLE',
    'MAX_REFINE',
    'high_band_fraction',
    'spurious_message',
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


def spurious_message(params: ModelParams, steps: int) -> str:
    """Error text for a case whose step cannot be made right by refinement."""
    keys = (
        'vehicle.cg_fraction',
        'vehicle.torsional_stiffness',
        'vehicle.areal_density',
        'kinematics.frequency',
        'flight.forward_speed',
        'flight.air_density',
        'numerics.steps_per_cycle',
    )
    values = ', '.join(f'{k}={params.get(k)!r}' for k in keys)
    return (
        f'spurious step-scale oscillation persists at {steps} steps per cycle '
        f'({2**MAX_REFINE}x the automatic count); raise numerics.steps_per_cycle (8 to '
        f'1000000) for this case: {values}'
    )
