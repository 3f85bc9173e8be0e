"""Flap kinematics driven by an integrated phase (paper Eqs. 5-6, corrected).

The flap angle is a function of the flap phase theta, not of time:

    gamma = A sin(theta) + gamma_0,    theta_dot = omega = 2 pi f,

so that gamma_dot = A omega cos(theta) and gamma_ddot = -A omega^2 sin(theta) (the true second
derivative; the printed Eq. 6 is half of it, see docs/model.md "Kinematics"). Integrating theta
instead of evaluating sin(2 pi f t) keeps the flap angle continuous when the frequency changes
while running, and lets the simulator follow a measured rig phase.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
from numpy.typing import ArrayLike, NDArray

__all__ = ['FlapState', 'harmonic_flap', 'normal_inflow']

FloatArray = NDArray[np.float64]


class FlapState(NamedTuple):
    """Flap angle and its derivatives, arrays broadcast from the inputs.

    Attributes:
        angle: gamma [rad], positive wing-up.
        rate: gamma_dot [rad/s].
        acceleration: gamma_ddot [rad/s^2] at constant frequency.
    """

    angle: FloatArray
    rate: FloatArray
    acceleration: FloatArray


def harmonic_flap(
    phase: ArrayLike, omega: ArrayLike, amplitude: ArrayLike, mean_angle: ArrayLike
) -> FlapState:
    """Harmonic flap kinematics (Eq. 5 in phase form, true derivatives).

    Args:
        phase: Flap phase theta [rad] (any shape; broadcast with the others).
        omega: Angular flapping frequency 2 pi f [rad/s].
        amplitude: A = (gamma_up - gamma_down)/2 [rad].
        mean_angle: gamma_0 = (gamma_up + gamma_down)/2 [rad].

    Returns:
        gamma, gamma_dot, gamma_ddot (frequency changes are treated as steps: no d(omega)/dt).
    """
    s = np.sin(phase)
    a = np.asarray(amplitude, dtype=float)
    w = np.asarray(omega, dtype=float)
    return FlapState(
        angle=np.asarray(a * s + mean_angle, dtype=float),
        rate=np.asarray((a * w) * np.cos(phase), dtype=float),
        acceleration=np.asarray(-(a * w * w) * s, dtype=float),
    )


def normal_inflow(
    y: ArrayLike, angle: ArrayLike, rate: ArrayLike, descent_speed: ArrayLike
) -> FloatArray:
    """Wind component normal to the flapped wing plane (model.md "Relative wind").

    v_n = w cos(gamma) - y gamma_dot: descent w (positive down) blows up through the wing; an
    up-moving strip sees wind from above.

    Args:
        y: Span stations [m].
        angle: Flap angle gamma [rad].
        rate: Flap rate gamma_dot [rad/s].
        descent_speed: w [m/s], positive down.

    Returns:
        v_n [m/s], broadcast shape of the inputs.
    """
    return np.asarray(
        np.asarray(descent_speed) * np.cos(angle) - np.asarray(y) * np.asarray(rate), dtype=float
    )
