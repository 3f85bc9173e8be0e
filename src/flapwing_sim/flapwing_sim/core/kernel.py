"""Compiled inner loops of the torsion solver: the time step and the strip loads (numba).

One implementation of the scheme of :mod:`flapwing_sim.core.solver` (its docstring has the
maths): :func:`advance_kernel` performs whole chunks of time steps for a batch of cases, and
:func:`outputs_kernel` evaluates the strip loads and their span integrals at recorded states.
The arithmetic is that of :mod:`flapwing_sim.core.aero`, :mod:`flapwing_sim.core.kinematics`
and :mod:`flapwing_sim.core.loads` (which stay the readable, vectorised reference used by the
method of lines, :mod:`flapwing_sim.core.reference`), written as scalar loops so that compiled
code does ~50 ns of work per node and step instead of numpy's ~1 us per call on 9-element
arrays.

Compiled code is cached on disk (``cache=True``). The cache lives in
``$FLAPWING_NUMBA_CACHE``, else ``$XDG_CACHE_HOME/flapwing/numba`` (default
``~/.cache/flapwing/numba``), set as ``NUMBA_CACHE_DIR`` unless the caller already chose one;
``scripts/bootstrap.sh`` warms it (:func:`warm`), so a node or ``model`` call compiles nothing.
"""

from __future__ import annotations

import math
import os
from collections.abc import Callable
from pathlib import Path
from typing import Any, cast

import numpy as np
from numpy.typing import NDArray

__all__ = ['CACHE_DIR', 'advance_kernel', 'forcing_kernel', 'main', 'outputs_kernel', 'warm']


def _cache_dir() -> Path:
    explicit = os.environ.get('FLAPWING_NUMBA_CACHE')
    if explicit:
        return Path(explicit)
    base = os.environ.get('XDG_CACHE_HOME') or str(Path.home() / '.cache')
    return Path(base) / 'flapwing' / 'numba'


CACHE_DIR = Path(os.environ.setdefault('NUMBA_CACHE_DIR', str(_cache_dir())))

import numba  # noqa: E402  (after NUMBA_CACHE_DIR: numba reads it at import)

FloatArray = NDArray[np.float64]


def _compiled(**options: Any) -> Callable[[Callable[..., Any]], Any]:
    """numba.njit with the options of every kernel here (cached on disk, no GIL, IEEE errors)."""
    return cast(
        'Callable[[Callable[..., Any]], Any]',
        numba.njit(cache=True, nogil=True, error_model='numpy', **options),
    )


# Same floor as flapwing_sim.core.aero.SPEED_FLOOR (squared): V > 0 without a branch.
_FLOOR_SQUARED = 1e-150 * 1e-150
# Number of vehicle wings (flapwing_sim.core.loads.WINGS; model.md: two mirror-image wings).
_WINGS = 2.0


@_compiled(inline='always')
def _modal_force(
    c: int,
    theta: float,
    phi: FloatArray,
    rate: FloatArray,
    omega: FloatArray,
    amplitude: FloatArray,
    mean_angle: FloatArray,
    forward: FloatArray,
    descent: FloatArray,
    arm_lift: FloatArray,
    arm_drag: FloatArray,
    inertial_drive: FloatArray,
    x_cg: FloatArray,
    y: FloatArray,
    modes_in: FloatArray,
    tau: FloatArray,
    out: FloatArray,
) -> None:
    """Modal force g = modes_in @ tau of case c at nodal twist/rate and flap phase theta.

    tau is the twisting moment per span (:func:`flapwing_sim.core.loads.twisting_moment`) with
    the flap kinematics of :func:`flapwing_sim.core.kinematics.harmonic_flap` and the relative
    wind of :func:`flapwing_sim.core.aero.relative_wind`; ``tau`` (N,) is scratch space.
    """
    n = phi.shape[0]
    m = modes_in.shape[0]
    u = forward[c]
    a = amplitude[c]
    aw = a * omega[c]
    st = math.sin(theta)
    angle = a * st + mean_angle[c]
    flap_rate = aw * math.cos(theta)
    flap_acc = -(aw * omega[c]) * st
    wc = descent[c] * math.cos(angle)
    for p in range(n):
        sp = math.sin(phi[p])
        cp = math.cos(phi[p])
        inflow = wc - y[p] * flap_rate
        normal = u * sp + inflow * cp + x_cg[p] * rate[p]
        tangential = u * cp - inflow * sp
        speed = math.sqrt(normal * normal + tangential * tangential + _FLOOR_SQUARED)
        aero = normal * (arm_lift[c, p] * (tangential * tangential)
                         + arm_drag[c, p] * (normal * normal))  # fmt: skip
        tau[p] = inertial_drive[p] * flap_acc * cp - aero / speed
    for j in range(m):
        acc = 0.0
        for p in range(n):
            acc += modes_in[j, p] * tau[p]
        out[j] = acc


@_compiled()
def forcing_kernel(
    state: FloatArray,
    theta: FloatArray,
    omega: FloatArray,
    amplitude: FloatArray,
    mean_angle: FloatArray,
    forward: FloatArray,
    descent: FloatArray,
    arm_lift: FloatArray,
    arm_drag: FloatArray,
    inertial_drive: FloatArray,
    x_cg: FloatArray,
    y: FloatArray,
    modes_out: FloatArray,
    modes_in: FloatArray,
    out: FloatArray,
) -> None:
    """Modal force of every case at its state (C, 2m) and phase theta (C,) into out (C, m)."""
    cases = state.shape[0]
    m = modes_out.shape[0]
    n = modes_out.shape[1]
    phi = np.empty(n)
    rate = np.empty(n)
    tau = np.empty(n)
    for c in range(cases):
        for p in range(n):
            acc_phi = 0.0
            acc_rate = 0.0
            for j in range(m):
                acc_phi += state[c, j] * modes_out[j, p]
                acc_rate += state[c, m + j] * modes_out[j, p]
            phi[p] = acc_phi
            rate[p] = acc_rate
        _modal_force(
            c, theta[c], phi, rate, omega, amplitude, mean_angle, forward, descent, arm_lift,
            arm_drag, inertial_drive, x_cg, y, modes_in, tau, out[c],
        )  # fmt: skip


@_compiled()
def advance_kernel(
    steps: int,
    newest: int,
    state: FloatArray,
    slots: FloatArray,
    coef: FloatArray,
    theta0: FloatArray,
    dtheta: FloatArray,
    omega: FloatArray,
    amplitude: FloatArray,
    mean_angle: FloatArray,
    forward: FloatArray,
    descent: FloatArray,
    arm_lift: FloatArray,
    arm_drag: FloatArray,
    inertial_drive: FloatArray,
    x_cg: FloatArray,
    y: FloatArray,
    modes_out: FloatArray,
    modes_in: FloatArray,
    rec_state: FloatArray,
    rec_force: FloatArray,
    record: bool,
) -> int:
    """Advance every case by ``steps`` steps, in place; returns the new newest-slot index.

    Shapes: C cases, m modes, N = m + 1 nodes.

    Args:
        steps: Number of steps.
        newest: Slot of ``slots`` holding the newest modal force.
        state: Modal state [eta, eta'] per case, (C, 2m), updated in place.
        slots: Modal force history, three slots, (C, 3, m), updated in place.
        coef: Step coefficients (3, C, 5, 2m): for the first, second and later steps of the
            chunk, ``[c1, c2, d_newest, d_previous, d_oldest]`` with
            ``[eta, eta']+ = c1 [eta, eta'] + c2 [eta', eta] + sum_a d_a [g_a, g_a]``.
        theta0: Flap phase at the start per case [rad], (C,).
        dtheta: Phase advance per step, omega h [rad], (C,).
        omega: 2 pi f [rad/s], (C,).
        amplitude: Flap amplitude A [rad], (C,).
        mean_angle: Mean flap angle [rad], (C,).
        forward: U [m/s], (C,).
        descent: w [m/s], (C,).
        arm_lift: x_ac rho c CL_max [kg/m], (C, N).
        arm_drag: x_ac rho c CD_max / 2 [kg/m], (C, N).
        inertial_drive: m' x_cg y [kg], (N,).
        x_cg: Chordwise c.g. offset [m], (N,).
        y: Span stations [m], (N,).
        modes_out: Modal to nodal map, (m, N): phi = eta @ modes_out.
        modes_in: Nodal moment to modal force, (m, N): g = modes_in @ tau.
        rec_state: Output (>= steps, C, 2m): the state before each step (if ``record``).
        rec_force: Output (>= steps, C, m): the newest force before each step.
        record: Write ``rec_state``/``rec_force``.
    """
    cases = state.shape[0]
    m = modes_out.shape[0]
    n = modes_out.shape[1]
    phi = np.empty(n)
    rate = np.empty(n)
    tau = np.empty(n)
    new = np.empty(2 * m)
    last = newest
    for c in range(cases):
        slot = newest
        for i in range(steps):
            if record:
                for j in range(2 * m):
                    rec_state[i, c, j] = state[c, j]
                for j in range(m):
                    rec_force[i, c, j] = slots[c, slot, j]
            k = 0 if i == 0 else (1 if i == 1 else 2)
            s1 = slot - 1 if slot > 0 else 2
            s2 = s1 - 1 if s1 > 0 else 2
            for j in range(m):
                g0 = slots[c, slot, j]
                g1 = slots[c, s1, j]
                g2 = slots[c, s2, j]
                e = state[c, j]
                v = state[c, m + j]
                q = m + j
                new[j] = (coef[k, c, 0, j] * e + coef[k, c, 1, j] * v + coef[k, c, 2, j] * g0
                          + coef[k, c, 3, j] * g1 + coef[k, c, 4, j] * g2)  # fmt: skip
                new[q] = (coef[k, c, 0, q] * v + coef[k, c, 1, q] * e + coef[k, c, 2, q] * g0
                          + coef[k, c, 3, q] * g1 + coef[k, c, 4, q] * g2)  # fmt: skip
            for j in range(2 * m):
                state[c, j] = new[j]
            for p in range(n):
                acc_phi = 0.0
                acc_rate = 0.0
                for j in range(m):
                    acc_phi += new[j] * modes_out[j, p]
                    acc_rate += new[m + j] * modes_out[j, p]
                phi[p] = acc_phi
                rate[p] = acc_rate
            theta = theta0[c] + (i + 1) * dtheta[c]
            slot = slot + 1 if slot < 2 else 0
            _modal_force(
                c, theta, phi, rate, omega, amplitude, mean_angle, forward, descent, arm_lift,
                arm_drag, inertial_drive, x_cg, y, modes_in, tau, slots[c, slot],
            )  # fmt: skip
        last = slot
    return last


@_compiled()
def outputs_kernel(
    state: FloatArray,
    force: FloatArray,
    phase: FloatArray,
    case: NDArray[np.intp],
    omega: FloatArray,
    amplitude: FloatArray,
    mean_angle: FloatArray,
    forward: FloatArray,
    descent: FloatArray,
    lift_factor: FloatArray,
    drag_factor: FloatArray,
    arm_lift: FloatArray,
    arm_drag: FloatArray,
    inertial_drive: FloatArray,
    first_moment: FloatArray,
    span_mass_moment: FloatArray,
    weights: FloatArray,
    x_cg: FloatArray,
    y: FloatArray,
    modes_out: FloatArray,
    modal_omega2: FloatArray,
    resolved: FloatArray,
    with_aoa: bool,
    flap: FloatArray,
    fields: FloatArray,
    loads: FloatArray,
) -> None:
    """Outputs at R stacked states (flattened leading axes), written into preallocated arrays.

    Strip aerodynamics and inertia as :func:`flapwing_sim.core.loads.aero_section_forces`,
    :func:`~flapwing_sim.core.loads.inertial_section_forces` and
    :func:`~flapwing_sim.core.loads.wing_loads` (vehicle totals, both wings).

    Args:
        state: Modal states (R, 2m).
        force: Modal forces (R, m).
        phase: Flap phases [rad], (R,).
        case: Case row of each state into the per-case arrays, (R,).
        omega: 2 pi f [rad/s], per case (C,).
        amplitude: Flap amplitude A [rad], (C,).
        mean_angle: Mean flap angle [rad], (C,).
        forward: U [m/s], (C,).
        descent: w [m/s], (C,).
        lift_factor: rho c CL_max [kg/m^2], (C, N).
        drag_factor: rho c CD_max / 2 [kg/m^2], (C, N).
        arm_lift: x_ac lift_factor [kg/m], (C, N).
        arm_drag: x_ac drag_factor [kg/m], (C, N).
        inertial_drive: m' x_cg y [kg], (N,).
        first_moment: m' x_cg [kg], (N,).
        span_mass_moment: m' y [kg], (N,).
        weights: Span quadrature weights [m], (N,).
        x_cg: Chordwise c.g. offset [m], (N,).
        y: Span stations [m], (N,).
        modes_out: (m, N).
        modal_omega2: Omega^2 per case and mode, (C, m).
        resolved: 1 for modes the step resolves, else 0, (C, m).
        with_aoa: Also fill the angle of attack.
        flap: Output (R, 3): gamma, gamma_dot, gamma_ddot.
        fields: Output (R, 4, N): phi, phi_t, phi_tt, alpha.
        loads: Output (R, 5): thrust, thrust_inertial, lift, hinge_moment, power.
    """
    rows = state.shape[0]
    m = modes_out.shape[0]
    n = modes_out.shape[1]
    mass_moment = 0.0
    mass_inertia = 0.0
    for p in range(n):
        mass_moment += _WINGS * weights[p] * span_mass_moment[p]
        mass_inertia += _WINGS * weights[p] * y[p] * span_mass_moment[p]
    modal = np.empty(m)
    for r in range(rows):
        c = case[r]
        for j in range(m):
            modal[j] = (force[r, j] - modal_omega2[c, j] * state[r, j]) * resolved[c, j]
        theta = phase[r]
        st = math.sin(theta)
        a = amplitude[c]
        angle = a * st + mean_angle[c]
        flap_rate = (a * omega[c]) * math.cos(theta)
        flap_acc = -(a * omega[c] * omega[c]) * st
        flap[r, 0] = angle
        flap[r, 1] = flap_rate
        flap[r, 2] = flap_acc
        u = forward[c]
        wc = descent[c] * math.cos(angle)
        thrust_aero = 0.0
        thrust_inertial = 0.0
        normal_sum = 0.0
        hinge_sum = 0.0
        for p in range(n):
            phi = 0.0
            rate = 0.0
            acc = 0.0
            for j in range(m):
                mo = modes_out[j, p]
                phi += state[r, j] * mo
                rate += state[r, m + j] * mo
                acc += modal[j] * mo
            fields[r, 0, p] = phi
            fields[r, 1, p] = rate
            fields[r, 2, p] = acc
            sp = math.sin(phi)
            cp = math.cos(phi)
            pitch = x_cg[p] * rate
            inflow = wc - y[p] * flap_rate
            normal = u * sp + inflow * cp + pitch
            tangential = u * cp - inflow * sp
            speed = math.sqrt(normal * normal + tangential * tangential + _FLOOR_SQUARED)
            lift = lift_factor[c, p] * (normal * tangential)
            drag = drag_factor[c, p] * (normal * normal)
            s_b = inflow + pitch * cp
            c_b = u + pitch * sp
            ta = (lift * s_b - drag * c_b) / speed
            na = (lift * c_b + drag * s_b) / speed
            rate2 = rate * rate
            ti = -first_moment[p] * (acc * sp + rate2 * cp)
            ni = first_moment[p] * (acc * cp - rate2 * sp)
            wp = _WINGS * weights[p]
            thrust_aero += ta * wp
            thrust_inertial += ti * wp
            normal_sum += (na + ni) * wp
            hinge_sum += (na + ni) * (wp * y[p])
            if with_aoa:
                fields[r, 3, p] = math.atan2(normal, tangential)
        f_normal = normal_sum - mass_moment * flap_acc
        hinge = hinge_sum - mass_inertia * flap_acc
        loads[r, 0] = thrust_aero + thrust_inertial
        loads[r, 1] = thrust_inertial
        loads[r, 2] = (mass_moment * flap_rate * flap_rate) * math.sin(angle) + f_normal * (
            math.cos(angle)
        )
        loads[r, 3] = hinge
        loads[r, 4] = -flap_rate * hinge


def warm() -> Path:
    """Compile (or load from the cache) both kernels with a tiny run; returns the cache dir."""
    from flapwing_sim.core.params import ModelParams
    from flapwing_sim.core.simulation import run

    run(ModelParams(), cycles=1, with_aoa=True)
    return CACHE_DIR


def main() -> None:
    """Warm the cache and say how long it took (called by scripts/bootstrap.sh)."""
    import time

    t0 = time.perf_counter()
    where = warm()
    print(f'flapwing model kernels ready in {time.perf_counter() - t0:.1f} s (cache: {where})')
