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

__all__ = [
    'CACHE_DIR',
    'CASE_FIELDS',
    'NODE_FIELDS',
    'STRIP_FIELDS',
    'advance_kernel',
    'forcing_kernel',
    'main',
    'outputs_kernel',
    'warm',
]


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


# Packed layouts of the kernel inputs (fewer arguments: numba's dispatch cost is per argument).
# case_data (C, 5): omega = 2 pi f [rad/s], flap amplitude A [rad], mean flap angle [rad],
#   forward speed U [m/s], descent speed w [m/s].
# strip_data (4, C, N): rho c CL_max, rho c CD_max / 2 [kg/m^2], and both times x_ac [kg/m].
# node_data (6, N): m' x_cg y [kg], m' x_cg [kg], m' y [kg], quadrature weights [m],
#   x_cg [m], y [m].
# modes (2, m, N): modes_out (phi = eta @ modes_out) and modes_in (g = modes_in @ tau).
CASE_FIELDS = ('omega', 'amplitude', 'mean_angle', 'forward', 'descent')
STRIP_FIELDS = ('lift_factor', 'drag_factor', 'arm_lift', 'arm_drag')
NODE_FIELDS = ('inertial_drive', 'first_moment', 'span_mass_moment', 'weights', 'x_cg', 'y')


@_compiled(inline='always')
def _modal_force(
    c: int,
    theta: float,
    phi: FloatArray,
    rate: FloatArray,
    case_data: FloatArray,
    strip_data: FloatArray,
    node_data: FloatArray,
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
    omega = case_data[c, 0]
    a = case_data[c, 1]
    u = case_data[c, 3]
    aw = a * omega
    st = math.sin(theta)
    angle = a * st + case_data[c, 2]
    flap_rate = aw * math.cos(theta)
    flap_acc = -(aw * omega) * st
    wc = case_data[c, 4] * math.cos(angle)
    for p in range(n):
        sp = math.sin(phi[p])
        cp = math.cos(phi[p])
        inflow = wc - node_data[5, p] * flap_rate
        normal = u * sp + inflow * cp + node_data[4, p] * rate[p]
        tangential = u * cp - inflow * sp
        speed = math.sqrt(normal * normal + tangential * tangential + _FLOOR_SQUARED)
        aero = normal * (strip_data[2, c, p] * (tangential * tangential)
                         + strip_data[3, c, p] * (normal * normal))  # fmt: skip
        tau[p] = node_data[0, p] * flap_acc * cp - aero / speed
    for j in range(m):
        acc = 0.0
        for p in range(n):
            acc += modes_in[j, p] * tau[p]
        out[j] = acc


@_compiled()
def forcing_kernel(
    state: FloatArray,
    theta: FloatArray,
    case_data: FloatArray,
    strip_data: FloatArray,
    node_data: FloatArray,
    modes: FloatArray,
    out: FloatArray,
) -> None:
    """Modal force of every case at its state (C, 2m) and phase theta (C,) into out (C, m).

    Layouts of ``case_data``, ``strip_data``, ``node_data`` and ``modes``: see the comment
    above :data:`CASE_FIELDS`.
    """
    cases = state.shape[0]
    m = modes.shape[1]
    n = modes.shape[2]
    phi = np.empty(n)
    rate = np.empty(n)
    tau = np.empty(n)
    for c in range(cases):
        for p in range(n):
            acc_phi = 0.0
            acc_rate = 0.0
            for j in range(m):
                acc_phi += state[c, j] * modes[0, j, p]
                acc_rate += state[c, m + j] * modes[0, j, p]
            phi[p] = acc_phi
            rate[p] = acc_rate
        _modal_force(c, theta[c], phi, rate, case_data, strip_data, node_data, modes[1], tau,
                     out[c])  # fmt: skip


@_compiled()
def advance_kernel(
    steps: int,
    newest: int,
    state: FloatArray,
    slots: FloatArray,
    coef: FloatArray,
    theta0: FloatArray,
    dtheta: FloatArray,
    case_data: FloatArray,
    strip_data: FloatArray,
    node_data: FloatArray,
    modes: FloatArray,
    rec_state: FloatArray,
    rec_force: FloatArray,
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
        case_data: Per-case data (C, 5) (layout: comment above :data:`CASE_FIELDS`).
        strip_data: Per-case strip factors (4, C, N).
        node_data: Per-node data (6, N).
        modes: modes_out and modes_in, (2, m, N).
        rec_state: Output (steps, C, 2m): the state before each step, or an empty array for
            no record.
        rec_force: Output (steps, C, m): the newest force before each step (or empty).
    """
    cases = state.shape[0]
    m = modes.shape[1]
    n = modes.shape[2]
    record = rec_state.shape[0] > 0
    modes_out = modes[0]
    modes_in = modes[1]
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
            _modal_force(c, theta, phi, rate, case_data, strip_data, node_data, modes_in, tau,
                         slots[c, slot])  # fmt: skip
        last = slot
    return last


@_compiled()
def outputs_kernel(
    state: FloatArray,
    force: FloatArray,
    phase: FloatArray,
    case: NDArray[np.intp],
    case_data: FloatArray,
    strip_data: FloatArray,
    node_data: FloatArray,
    modes: FloatArray,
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
        case_data: Per-case data (C, 5) (layout: comment above :data:`CASE_FIELDS`).
        strip_data: Per-case strip factors (4, C, N).
        node_data: Per-node data (6, N).
        modes: modes_out and modes_in, (2, m, N).
        modal_omega2: Omega^2 per case and mode, (C, m).
        resolved: 1 for modes the step resolves, else 0, (C, m).
        with_aoa: Also fill the angle of attack.
        flap: Output (R, 3): gamma, gamma_dot, gamma_ddot.
        fields: Output (R, 4, N): phi, phi_t, phi_tt, alpha.
        loads: Output (R, 5): thrust, thrust_inertial, lift, hinge_moment, power.
    """
    rows = state.shape[0]
    m = modes.shape[1]
    n = modes.shape[2]
    modes_out = modes[0]
    mass_moment = 0.0
    mass_inertia = 0.0
    for p in range(n):
        mass_moment += _WINGS * node_data[3, p] * node_data[2, p]
        mass_inertia += _WINGS * node_data[3, p] * node_data[5, p] * node_data[2, p]
    modal = np.empty(m)
    for r in range(rows):
        c = case[r]
        for j in range(m):
            modal[j] = (force[r, j] - modal_omega2[c, j] * state[r, j]) * resolved[c, j]
        theta = phase[r]
        st = math.sin(theta)
        omega = case_data[c, 0]
        a = case_data[c, 1]
        angle = a * st + case_data[c, 2]
        flap_rate = (a * omega) * math.cos(theta)
        flap_acc = -(a * omega * omega) * st
        flap[r, 0] = angle
        flap[r, 1] = flap_rate
        flap[r, 2] = flap_acc
        u = case_data[c, 3]
        wc = case_data[c, 4] * math.cos(angle)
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
            pitch = node_data[4, p] * rate
            inflow = wc - node_data[5, p] * flap_rate
            normal = u * sp + inflow * cp + pitch
            tangential = u * cp - inflow * sp
            speed = math.sqrt(normal * normal + tangential * tangential + _FLOOR_SQUARED)
            lift = strip_data[0, c, p] * (normal * tangential)
            drag = strip_data[1, c, p] * (normal * normal)
            s_b = inflow + pitch * cp
            c_b = u + pitch * sp
            ta = (lift * s_b - drag * c_b) / speed
            na = (lift * c_b + drag * s_b) / speed
            rate2 = rate * rate
            ti = -node_data[1, p] * (acc * sp + rate2 * cp)
            ni = node_data[1, p] * (acc * cp - rate2 * sp)
            wp = _WINGS * node_data[3, p]
            thrust_aero += ta * wp
            thrust_inertial += ti * wp
            normal_sum += (na + ni) * wp
            hinge_sum += (na + ni) * (wp * node_data[5, p])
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
