"""Compiled inner loops of the torsion solver: the time step and the strip loads (numba).

One implementation of the scheme of :mod:`flapwing_sim.core.solver` (its docstring has the
maths): :func:`advance_kernel` performs whole chunks of time steps for a batch of cases, and
:func:`outputs_kernel` evaluates the strip loads and their span integrals at recorded states.
The arithmetic is that of :mod:`flapwing_sim.core.aero`, :mod:`flapwing_sim.core.kinematics`
and :mod:`flapwing_sim.core.loads` (which stay the readable, vectorised reference used by the
method of lines, :mod:`flapwing_sim.core.reference`), written as scalar loops so that compiled
code does ~50 ns of work per node and step instead of numpy's ~1 us per call on 9-element
arrays. The sin and cos of the strip loop are the kernel's own (:func:`_sincos`, within 2 ulp
of libm): glibc's ``sincos`` was a third of the stepping time.

Compiled code is cached on disk (``cache=True``). The cache lives in
``$FLAPWING_NUMBA_CACHE``, else ``$XDG_CACHE_HOME/flapwing/numba`` (default
``~/.cache/flapwing/numba``), set as ``NUMBA_CACHE_DIR`` unless the caller already chose one;
``scripts/bootstrap.sh`` warms it (:func:`flapwing_sim.core.warmup.warm`), so a node or ``model``
call compiles nothing.
Entries are keyed by the resolved file path (:mod:`flapwing_sim.core.kernel_cache`), so the
install and the source tree share them.

Every kernel lives in this one module on purpose (it is past the usual size for one concern):
numba invalidates a cached kernel by its own file's timestamp only, so a kernel that inlined a
helper from another module would keep running the old helper after that module changed.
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
    'CYCLE_FCTRL',
    'CYCLE_ICTRL',
    'NODE_FIELDS',
    'STRIP_FIELDS',
    'advance_kernel',
    'cycles_kernel',
    'forcing_kernel',
    'outputs_kernel',
    'plan_kernel',
]


def _cache_dir() -> Path:
    explicit = os.environ.get('FLAPWING_NUMBA_CACHE')
    if explicit:
        return Path(explicit)
    base = os.environ.get('XDG_CACHE_HOME') or str(Path.home() / '.cache')
    return Path(base) / 'flapwing' / 'numba'


CACHE_DIR = Path(os.environ.setdefault('NUMBA_CACHE_DIR', str(_cache_dir())))

import numba  # noqa: E402  (after NUMBA_CACHE_DIR: numba reads it at import)

from flapwing_sim.core.kernel_cache import install as _share_cache  # noqa: E402

_share_cache()  # one cache entry whether imported from the install or the source tree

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


def _pio2_parts() -> tuple[float, float, float]:
    """pi/2 as hi + mid + lo (Cody-Waite reduction).

    hi and mid carry 33 significant bits each, so q * hi and q * mid are exact for
    |q| < 2**20 and x - q pi/2 keeps full precision.
    """
    from fractions import Fraction

    # pi to 60 digits; the three parts take the first ~119 bits of pi/2.
    half_pi = Fraction('3.14159265358979323846264338327950288419716939937510582097494') / 2
    parts = []
    rest = half_pi
    for bits in (33, 33):
        value = float(rest)
        exponent = math.frexp(value)[1]
        scale = 2.0 ** (bits - exponent)
        part = math.floor(value * scale) / scale
        parts.append(part)
        rest -= Fraction(part)
    parts.append(float(rest))
    return parts[0], parts[1], parts[2]


_PIO2_HI, _PIO2_MID, _PIO2_LO = _pio2_parts()
_TWO_OVER_PI = 2.0 / math.pi
# Largest |x| reduced here (|q| < 2**17, well inside the exact range of the reduction).
_REDUCE_LIMIT = 1e5
# Taylor coefficients of sin and cos on |r| <= pi/4 (terms to r^17 and r^18: the next term
# is below 1e-19 relative there, so the polynomials are exact to rounding).
_S3, _S5, _S7, _S9 = -1.0 / 6.0, 1.0 / 120.0, -1.0 / 5040.0, 1.0 / 362880.0
_S11, _S13, _S15, _S17 = (-1.0 / 39916800.0, 1.0 / 6227020800.0, -1.0 / 1307674368000.0,
                          1.0 / 355687428096000.0)  # fmt: skip
_C4, _C6, _C8, _C10 = 1.0 / 24.0, -1.0 / 720.0, 1.0 / 40320.0, -1.0 / 3628800.0
_C12, _C14, _C16, _C18 = (1.0 / 479001600.0, -1.0 / 87178291200.0, 1.0 / 20922789888000.0,
                          -1.0 / 6402373705728000.0)  # fmt: skip


@_compiled(inline='always')
def _sincos(x: float) -> tuple[float, float]:
    """(sin x, cos x) of a twist or flap angle [rad], within 2 ulp of libm (test_kernel).

    Why not math.sin and math.cos: LLVM merges them into one glibc ``sincos`` call, about a
    third of the stepping time with the strip loop calling it for every node and step; the
    inlined polynomials cost less. No libm fallback on purpose: LLVM hoists a libm call out of
    a rarely taken branch and pays for it on every call. |x| beyond :data:`_REDUCE_LIMIT` (a
    twist of 16,000 turns: a diverging state) and non-finite x give NaN, so the run reports
    the divergence. The flap phase, which grows without bound, keeps libm.
    """
    if not abs(x) <= _REDUCE_LIMIT:
        return math.nan, math.nan
    q = math.floor(x * _TWO_OVER_PI + 0.5)
    r = ((x - q * _PIO2_HI) - q * _PIO2_MID) - q * _PIO2_LO
    z = r * r
    ps = _S9 + z * (_S11 + z * (_S13 + z * (_S15 + z * _S17)))
    s = r + (r * z) * (_S3 + z * (_S5 + z * (_S7 + z * ps)))
    pc = _C10 + z * (_C12 + z * (_C14 + z * (_C16 + z * _C18)))
    c = (1.0 - 0.5 * z) + (z * z) * (_C4 + z * (_C6 + z * (_C8 + z * pc)))
    n = int(q) & 3
    sin_x = c if n & 1 else s
    cos_x = s if n & 1 else c
    if n == 1 or n == 2:
        cos_x = -cos_x
    if n >= 2:
        sin_x = -sin_x
    return sin_x, cos_x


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


# Rows of the per-strip scratch ``work`` (8, N) shared by the force and the outputs.
_SIN, _COS, _INFLOW, _NORMAL, _TANGENTIAL, _SPEED, _TAU, _ACCEL = range(8)
_WORK_ROWS = 8


@_compiled(inline='always')
def _nodal_twist(
    eta: FloatArray, modes_out: FloatArray, phi: FloatArray, rate: FloatArray
) -> None:
    """Nodal twist and rate (N,) of a modal state [eta, eta'] (2m,): phi = eta @ modes_out.

    Mode-outer, node-inner: the inner loop runs along a contiguous row of ``modes_out`` and
    vectorises; each node still sums its modes in order 0..m-1, so the numbers are those of
    the node-outer dot products bit for bit (measured: every column of the 41 x 41 sweep).
    """
    m = modes_out.shape[0]
    n = modes_out.shape[1]
    for p in range(n):
        phi[p] = 0.0
        rate[p] = 0.0
    for j in range(m):
        e = eta[j]
        v = eta[m + j]
        for p in range(n):
            phi[p] += e * modes_out[j, p]
            rate[p] += v * modes_out[j, p]


@_compiled(inline='always')
def _strip_wind(
    c: int,
    theta: float,
    phi: FloatArray,
    rate: FloatArray,
    case_data: FloatArray,
    node_data: FloatArray,
    work: FloatArray,
) -> tuple[float, float, float]:
    """Flap kinematics of case c at phase theta and the relative wind of every strip.

    The kinematics of :func:`flapwing_sim.core.kinematics.harmonic_flap` and the wind of
    :func:`flapwing_sim.core.aero.relative_wind` at nodal twist ``phi`` and rate ``rate`` (N,):
    fills rows ``_SIN`` .. ``_SPEED`` of ``work`` (8, N). The force of a step and the outputs
    of the same state share them, so both see the same numbers.

    Returns:
        (gamma [rad], gamma_dot [rad/s], gamma_ddot [rad/s^2]).
    """
    n = phi.shape[0]
    omega = case_data[c, 0]
    a = case_data[c, 1]
    u = case_data[c, 3]
    aw = a * omega
    st = math.sin(theta)
    angle = a * st + case_data[c, 2]
    flap_rate = aw * math.cos(theta)
    flap_acc = -(aw * omega) * st
    wc = case_data[c, 4] * _sincos(angle)[1]
    for p in range(n):
        sp, cp = _sincos(phi[p])
        inflow = wc - node_data[5, p] * flap_rate
        normal = u * sp + inflow * cp + node_data[4, p] * rate[p]
        tangential = u * cp - inflow * sp
        work[_SIN, p] = sp
        work[_COS, p] = cp
        work[_INFLOW, p] = inflow
        work[_NORMAL, p] = normal
        work[_TANGENTIAL, p] = tangential
        work[_SPEED, p] = math.sqrt(normal * normal + tangential * tangential + _FLOOR_SQUARED)
    return angle, flap_rate, flap_acc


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
    work: FloatArray,
    out: FloatArray,
) -> tuple[float, float, float]:
    """Modal force g = modes_in @ tau of case c at nodal twist/rate and flap phase theta.

    tau is the twisting moment per span (:func:`flapwing_sim.core.loads.twisting_moment`) with
    the flap kinematics and relative wind of :func:`_strip_wind` (left in ``work`` (8, N),
    tau in its row ``_TAU``). Returns the flap kinematics.
    """
    n = phi.shape[0]
    m = modes_in.shape[0]
    angle, flap_rate, flap_acc = _strip_wind(c, theta, phi, rate, case_data, node_data, work)
    tau = work[_TAU]
    for p in range(n):
        normal = work[_NORMAL, p]
        tangential = work[_TANGENTIAL, p]
        aero = normal * (strip_data[2, c, p] * (tangential * tangential)
                         + strip_data[3, c, p] * (normal * normal))  # fmt: skip
        tau[p] = node_data[0, p] * flap_acc * work[_COS, p] - aero / work[_SPEED, p]
    for j in range(m):
        acc = 0.0
        for p in range(n):
            acc += modes_in[j, p] * tau[p]
        out[j] = acc
    return angle, flap_rate, flap_acc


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
    n = modes.shape[2]
    phi = np.empty(n)
    rate = np.empty(n)
    work = np.empty((_WORK_ROWS, n))
    for c in range(cases):
        _nodal_twist(state[c], modes[0], phi, rate)
        _modal_force(c, theta[c], phi, rate, case_data, strip_data, node_data, modes[1], work,
                     out[c])  # fmt: skip


@_compiled()
def plan_kernel(
    omega: FloatArray,
    h: FloatArray,
    h1: FloatArray,
    h2: FloatArray,
    count: int,
    etd_limit: float,
    out: FloatArray,
) -> None:
    """Coefficients of one step for every case and mode (the scheme of the solver docstring).

    Over a step h, with the modal force extrapolated as g(s) = a0 + a1 s + a2 s^2 through its
    last ``count`` values at s = 0, -h1, -(h1 + h2) (a_k = sum_j A[k][j] g_j, Lagrange),
    ``eta+ = c1 eta + c2_eta eta' + sum_k e_k a_k`` and
    ``eta'+ = c1 eta' + c2_rate eta + sum_k v_k a_k``. Modes with x = Omega h < ``etd_limit``
    are propagated exactly (ETD: e_k, v_k are the moments of the force against the free
    motion); the others by backward Euler with the force at the end of the step.

    Args:
        omega: Modal frequencies Omega, (C, m) [rad/s].
        h: Step per case, (C,) [s].
        h1: Previous step per case, (C,) [s].
        h2: The step before that, (C,) [s].
        count: Number of valid past force values, 1..3 (constant, linear, quadratic fit).
        etd_limit: Largest x propagated exactly (solver.ETD_LIMIT).
        out: Output (C, 5, 2m): ``[c1, c2, d_newest, d_previous, d_oldest]``, eta columns
            first, then eta' columns; d_j = sum_k A[k][j] (e_k | v_k).
    """
    cases = omega.shape[0]
    m = omega.shape[1]
    fit = np.zeros((3, 3))
    for c in range(cases):
        hc = h[c]
        fit[:, :] = 0.0
        fit[0, 0] = 1.0
        if count == 2:
            fit[1, 0] = 1.0 / h1[c]
            fit[1, 1] = -1.0 / h1[c]
        elif count >= 3:
            s1 = -h1[c]
            s2 = -(h1[c] + h2[c])
            den0 = s1 * s2
            den1 = s1 * (s1 - s2)
            den2 = s2 * (s2 - s1)
            fit[1, 0] = -(s1 + s2) / den0
            fit[1, 1] = -s2 / den1
            fit[1, 2] = -s1 / den2
            fit[2, 0] = 1.0 / den0
            fit[2, 1] = 1.0 / den1
            fit[2, 2] = 1.0 / den2
        hh = hc * hc
        for j in range(m):
            w = omega[c, j]
            x = w * hc
            x2 = x * x
            if x < etd_limit:
                sx = math.sin(x)
                cx = math.cos(x)
                if x < 0.1:
                    # Taylor series where the closed forms cancel (truncation < 1e-13).
                    x4 = x2 * x2
                    x6 = x4 * x2
                    sinc = 1.0 - x2 / 6.0 + x4 / 120.0
                    p1 = hh * (0.5 - x2 / 24.0 + x4 / 720.0 - x6 / 40320.0)
                    p2 = hh * hc * (1.0 / 6.0 - x2 / 120.0 + x4 / 5040.0 - x6 / 362880.0)
                    p3 = hh * hh * (1.0 / 12.0 - x2 / 360.0 + x4 / 20160.0 - x6 / 1814400.0)
                else:
                    sinc = sx / x
                    p1 = hh * ((1.0 - cx) / (x * x))
                    p2 = hh * hc * ((x - sx) / (x * x * x))
                    p3 = hh * hh * ((x2 - 2.0 * (1.0 - cx)) / (x2 * x2))
                c1 = cx
                c2e = hc * sinc
                c2v = -w * sx
                e0, e1, e2 = p1, p2, p3
                v0, v1, v2 = hc * sinc, p1, 2.0 * p2
            else:
                inv = 1.0 / (1.0 + x2)
                c1 = inv
                c2e = hc * inv
                c2v = -hc * w * w * inv
                eg = hh * inv
                vg = hc * inv
                e0, e1, e2 = eg, eg * hc, eg * hh
                v0, v1, v2 = vg, vg * hc, vg * hh
            out[c, 0, j] = c1
            out[c, 0, m + j] = c1
            out[c, 1, j] = c2e
            out[c, 1, m + j] = c2v
            for a in range(3):
                out[c, 2 + a, j] = e0 * fit[0, a] + e1 * fit[1, a] + e2 * fit[2, a]
                out[c, 2 + a, m + j] = v0 * fit[0, a] + v1 * fit[1, a] + v2 * fit[2, a]


@_compiled(inline='always')
def _advance_case(
    c: int,
    steps: int,
    slot: int,
    state: FloatArray,
    slots: FloatArray,
    coef: FloatArray,
    theta0: float,
    dtheta: float,
    case_data: FloatArray,
    strip_data: FloatArray,
    node_data: FloatArray,
    modes: FloatArray,
    record: bool,
    r0: int,
    rec_state: FloatArray,
    rec_force: FloatArray,
    phi: FloatArray,
    rate: FloatArray,
    work: FloatArray,
    new: FloatArray,
    out_end: int,
    modal_omega2: FloatArray,
    resolved: FloatArray,
    with_aoa: bool,
    mass_moment: float,
    mass_inertia: float,
    modal: FloatArray,
    flap: FloatArray,
    fields: FloatArray,
    loads: FloatArray,
) -> int:
    """Advance case c by ``steps`` steps (see :func:`advance_kernel`); returns its newest slot.

    Records (when ``record``) go to rows ``r0 .. r0 + steps - 1`` of ``rec_state`` and
    ``rec_force``; ``phi``, ``rate`` (N,), ``work`` (8, N) and ``new`` (2m,) are scratch.
    Rows ``r0 + 1 .. out_end - 1`` of the outputs ``flap``, ``fields`` and ``loads`` (the
    states after steps, that is before the next ones; layouts of :func:`cycles_kernel`) are
    evaluated on the way, from the strip wind the step's force already computed
    (:func:`_row_loads`, the same numbers as :func:`_output_row`); ``out_end`` <= ``r0 + 1``
    evaluates none (the output arguments are then not touched).
    """
    m = modes.shape[1]
    modes_out = modes[0]
    modes_in = modes[1]
    for i in range(steps):
        if record:
            for j in range(2 * m):
                rec_state[r0 + i, c, j] = state[c, j]
            for j in range(m):
                rec_force[r0 + i, c, j] = slots[c, slot, j]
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
        _nodal_twist(new, modes_out, phi, rate)
        theta = theta0 + (i + 1) * dtheta
        slot = slot + 1 if slot < 2 else 0
        force = slots[c, slot]
        angle, flap_rate, flap_acc = _modal_force(c, theta, phi, rate, case_data, strip_data,
                                                  node_data, modes_in, work, force)  # fmt: skip
        r = r0 + i + 1
        if r < out_end:
            _row_loads(c, case_data, new, force, angle, flap_rate, flap_acc, phi, rate, work,
                       strip_data, node_data, modes_out, modal_omega2, resolved, with_aoa,
                       mass_moment, mass_inertia, modal, flap[r, c], fields[r, c],
                       loads[r, c])  # fmt: skip
    return slot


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
    phi = np.empty(n)
    rate = np.empty(n)
    work = np.empty((_WORK_ROWS, n))
    new = np.empty(2 * m)
    unused2 = np.empty((0, 0))
    unused3 = np.empty((0, 0, 0))
    unused4 = np.empty((0, 0, 0, 0))
    last = newest
    for c in range(cases):
        last = _advance_case(c, steps, newest, state, slots, coef, theta0[c], dtheta[c],
                             case_data, strip_data, node_data, modes, record, 0, rec_state,
                             rec_force, phi, rate, work, new, 0, unused2, unused2, False, 0.0,
                             0.0, new, unused3, unused4, unused3)  # fmt: skip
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
    mass_moment, mass_inertia = _mass_moments(node_data)
    n = modes.shape[2]
    modal = np.empty(m)
    phi = np.empty(n)
    rate = np.empty(n)
    work = np.empty((_WORK_ROWS, n))
    for r in range(rows):
        _output_row(state[r], force[r], phase[r], case[r], case_data, strip_data, node_data,
                    modes[0], modal_omega2, resolved, with_aoa, mass_moment, mass_inertia, modal,
                    phi, rate, work, flap[r], fields[r], loads[r])  # fmt: skip


@_compiled(inline='always')
def _mass_moments(node_data: FloatArray) -> tuple[float, float]:
    """Span integrals of m' y and m' y^2 over both wings [kg], [kg m] (flap inertia terms)."""
    mass_moment = 0.0
    mass_inertia = 0.0
    for p in range(node_data.shape[1]):
        mass_moment += _WINGS * node_data[3, p] * node_data[2, p]
        mass_inertia += _WINGS * node_data[3, p] * node_data[5, p] * node_data[2, p]
    return mass_moment, mass_inertia


@_compiled(inline='always')
def _row_loads(
    c: int,
    case_data: FloatArray,
    state: FloatArray,
    force: FloatArray,
    angle: float,
    flap_rate: float,
    flap_acc: float,
    phi: FloatArray,
    rate: FloatArray,
    work: FloatArray,
    strip_data: FloatArray,
    node_data: FloatArray,
    modes_out: FloatArray,
    modal_omega2: FloatArray,
    resolved: FloatArray,
    with_aoa: bool,
    mass_moment: float,
    mass_inertia: float,
    modal: FloatArray,
    flap: FloatArray,
    fields: FloatArray,
    loads: FloatArray,
) -> None:
    """Outputs of case c at a state (2m,) with force (m,), from its strip wind in ``work``.

    ``phi``, ``rate`` (N,) are the nodal twist and rate of the state and ``work`` (8, N) its
    wind (:func:`_strip_wind` at the same phase). Writes flap (3,), fields (4, N) and loads
    (5,) as :func:`outputs_kernel` describes; ``modal`` (m,) and the row ``_ACCEL`` of ``work``
    are scratch space.
    """
    m = modes_out.shape[0]
    n = modes_out.shape[1]
    u = case_data[c, 3]
    for j in range(m):
        modal[j] = (force[j] - modal_omega2[c, j] * state[j]) * resolved[c, j]
    # nodal twist acceleration phi_tt = modal @ modes_out, mode-outer (see _nodal_twist)
    accel = work[_ACCEL]
    for p in range(n):
        accel[p] = 0.0
    for j in range(m):
        a = modal[j]
        for p in range(n):
            accel[p] += a * modes_out[j, p]
    flap[0] = angle
    flap[1] = flap_rate
    flap[2] = flap_acc
    thrust_aero = 0.0
    thrust_inertial = 0.0
    normal_sum = 0.0
    hinge_sum = 0.0
    for p in range(n):
        acc = accel[p]
        fields[0, p] = phi[p]
        fields[1, p] = rate[p]
        fields[2, p] = acc
        sp = work[_SIN, p]
        cp = work[_COS, p]
        normal = work[_NORMAL, p]
        tangential = work[_TANGENTIAL, p]
        speed = work[_SPEED, p]
        pitch = node_data[4, p] * rate[p]
        lift = strip_data[0, c, p] * (normal * tangential)
        drag = strip_data[1, c, p] * (normal * normal)
        s_b = work[_INFLOW, p] + pitch * cp
        c_b = u + pitch * sp
        ta = (lift * s_b - drag * c_b) / speed
        na = (lift * c_b + drag * s_b) / speed
        rate2 = rate[p] * rate[p]
        ti = -node_data[1, p] * (acc * sp + rate2 * cp)
        ni = node_data[1, p] * (acc * cp - rate2 * sp)
        wp = _WINGS * node_data[3, p]
        thrust_aero += ta * wp
        thrust_inertial += ti * wp
        normal_sum += (na + ni) * wp
        hinge_sum += (na + ni) * (wp * node_data[5, p])
        if with_aoa:
            fields[3, p] = math.atan2(normal, tangential)
    f_normal = normal_sum - mass_moment * flap_acc
    hinge = hinge_sum - mass_inertia * flap_acc
    loads[0] = thrust_aero + thrust_inertial
    loads[1] = thrust_inertial
    sin_angle, cos_angle = _sincos(angle)
    loads[2] = (mass_moment * flap_rate * flap_rate) * sin_angle + f_normal * cos_angle
    loads[3] = hinge
    loads[4] = -flap_rate * hinge


@_compiled(inline='always')
def _output_row(
    state: FloatArray,
    force: FloatArray,
    theta: float,
    c: int,
    case_data: FloatArray,
    strip_data: FloatArray,
    node_data: FloatArray,
    modes_out: FloatArray,
    modal_omega2: FloatArray,
    resolved: FloatArray,
    with_aoa: bool,
    mass_moment: float,
    mass_inertia: float,
    modal: FloatArray,
    phi: FloatArray,
    rate: FloatArray,
    work: FloatArray,
    flap: FloatArray,
    fields: FloatArray,
    loads: FloatArray,
) -> None:
    """Outputs of one state (2m,) with force (m,) of case c (see :func:`outputs_kernel`).

    Writes flap (3,), fields (4, N) and loads (5,); ``modal`` (m,), ``phi``, ``rate`` (N,)
    and ``work`` (8, N) are scratch space.
    """
    _nodal_twist(state, modes_out, phi, rate)
    angle, flap_rate, flap_acc = _strip_wind(c, theta, phi, rate, case_data, node_data, work)
    _row_loads(c, case_data, state, force, angle, flap_rate, flap_acc, phi, rate, work, strip_data,
               node_data, modes_out, modal_omega2, resolved, with_aoa, mass_moment, mass_inertia,
               modal, flap, fields, loads)  # fmt: skip


@_compiled(inline='always')
def _fingerprint(
    signal: FloatArray, s: int, basis: NDArray[np.complex128], fp: NDArray[np.complex128]
) -> bool:
    """Settle fingerprint of signal row s (Q,) into fp[s] (harmonics 0..6); False if not finite.

    :func:`flapwing_sim.core.metrics.settle_quantities`: the DFT of the settle rows against
    ``basis`` (Q, 7), one-sided (harmonics >= 1 doubled).
    """
    finite = True
    for k in range(basis.shape[1]):
        acc = 0j
        for qi in range(signal.shape[1]):
            acc += signal[s, qi] * basis[qi, k]
        fp[s, k] = acc if k == 0 else 2.0 * acc
        if not (math.isfinite(fp[s, k].real) and math.isfinite(fp[s, k].imag)):
            finite = False
    return finite


@_compiled(inline='always')
def _matches(
    fp: NDArray[np.complex128],
    prev: NDArray[np.complex128],
    c: int,
    s: int,
    tolerance: float,
    abs_tol: float,
) -> bool:
    """Whether fingerprint fp[s] matches prev[c, s] (NaN never matches).

    The test of :class:`~flapwing_sim.core.metrics.SettleTracker`: every harmonic within
    tolerance times the sum of the |harmonics| of fp[s], plus abs_tol.
    """
    scale = 0.0
    for k in range(fp.shape[1]):
        scale += abs(fp[s, k])
    bound = tolerance * scale + abs_tol
    ok = True
    for k in range(fp.shape[1]):
        if not (abs(fp[s, k] - prev[c, s, k]) <= bound):
            ok = False
    return ok


@_compiled(inline='always')
def _saved_loads_fingerprint(
    c: int,
    saved_state: FloatArray,
    saved_force: FloatArray,
    saved_phase: FloatArray,
    case_data: FloatArray,
    strip_data: FloatArray,
    node_data: FloatArray,
    modes_out: FloatArray,
    modal_omega2: FloatArray,
    resolved: FloatArray,
    mass_moment: float,
    mass_inertia: float,
    modal: FloatArray,
    phi: FloatArray,
    rate: FloatArray,
    work: FloatArray,
    sub_flap: FloatArray,
    sub_fields: FloatArray,
    sub_loads: FloatArray,
    signal: FloatArray,
    basis: NDArray[np.complex128],
    fp: NDArray[np.complex128],
    prev: NDArray[np.complex128],
) -> None:
    """Thrust and power fingerprints of the saved settle rows into prev[c, 0:2] (cycles_kernel).

    The rows (states (Q, 2m), forces (Q, m), phases (Q,)) of a cycle whose loads the settle
    test skipped; rows 0 and 1 of ``signal`` and ``fp`` are overwritten.
    """
    for qi in range(saved_phase.shape[0]):
        _output_row(saved_state[qi], saved_force[qi], saved_phase[qi], c, case_data, strip_data,
                    node_data, modes_out, modal_omega2, resolved, False, mass_moment,
                    mass_inertia, modal, phi, rate, work, sub_flap, sub_fields,
                    sub_loads)  # fmt: skip
        signal[0, qi] = sub_loads[0]
        signal[1, qi] = sub_loads[4]
    for s in range(2):
        _fingerprint(signal, s, basis, fp)
        for k in range(fp.shape[1]):
            prev[c, s, k] = fp[s, k]


# Run control of cycles_kernel, integer part (ictrl) and float part (fctrl).
CYCLE_ICTRL = ('fixed_cycles', 'max_cycles', 'min_cycles', 'settle_cycles', 'first_cycle',
               'final_level', 'first_high_harmonic')  # fmt: skip
CYCLE_FCTRL = ('tolerance', 'abs_tol', 'early_fraction', 'final_fraction', 'amplitude_floor')
# Status codes of cycles_kernel per case.
RUNNING, DONE, SPURIOUS, FAILED, DIVERGED = 0, 1, 2, 3, 4


@_compiled()
def cycles_kernel(
    limit: int,
    spc: int,
    ictrl: NDArray[np.int64],
    fctrl: FloatArray,
    count: NDArray[np.int64],
    streak: NDArray[np.int64],
    prev: NDArray[np.complex128],
    status: NDArray[np.int64],
    slot: NDArray[np.int64],
    state: FloatArray,
    slots: FloatArray,
    coef_first: FloatArray,
    coef_steady: FloatArray,
    theta0: FloatArray,
    time0: FloatArray,
    dtheta: FloatArray,
    h: FloatArray,
    case_data: FloatArray,
    strip_data: FloatArray,
    node_data: FloatArray,
    modes: FloatArray,
    modal_omega2: FloatArray,
    resolved: FloatArray,
    sub_rows: NDArray[np.int64],
    basis: NDArray[np.complex128],
    band_cos: FloatArray,
    band_sin: FloatArray,
    keep_all: bool,
    full: bool,
    with_aoa: bool,
    rec_state: FloatArray,
    rec_force: FloatArray,
    rec_phase: FloatArray,
    rec_time: FloatArray,
    flap: FloatArray,
    fields: FloatArray,
    loads: FloatArray,
    flags: NDArray[np.bool_],
) -> None:
    """Whole cycles of every case with the settle test and the step guard, in place.

    Each case runs up to ``limit`` cycles of ``spc`` steps or until it finishes, one case
    after the other; per cycle it does what :func:`flapwing_sim.core.simulation._simulate_group`
    describes: the steps (:func:`_advance_case`), the settle fingerprint (harmonics 0..6 of
    thrust, power and tip twist at ``sub_rows``, :func:`flapwing_sim.core.metrics.
    settle_quantities` and :class:`~flapwing_sim.core.metrics.SettleTracker`), the finiteness
    check and the high-band tip-twist fraction of :mod:`flapwing_sim.core.stepguard`.
    Without ``full``, thrust and power of the settle rows are evaluated only in cycles whose
    tip twist matched (a cycle settles only when all three match), which saves 16 % of a
    serial 41 x 41 sweep and decides identically (test_cycleloop).

    Shapes: C cases, m modes, N nodes, S = spc, R = S * limit if ``keep_all`` else S.

    Args:
        limit: Largest number of cycles in this call.
        spc: Steps per cycle S.
        ictrl: Integer run control (names: :data:`CYCLE_ICTRL`; ``fixed_cycles`` 0 runs
            until settled; ``final_level`` 1 turns spurious cycles into failures).
        fctrl: Float run control (names: :data:`CYCLE_FCTRL`).
        count: Cycles completed per case, (C,), updated.
        streak: Settle streak per case, (C,), updated.
        prev: Previous fingerprint per case, (C, 3, 7), updated (NaN before the first).
        status: Per case (C,): :data:`RUNNING` (limit reached), :data:`DONE`,
            :data:`SPURIOUS`, :data:`FAILED` or :data:`DIVERGED`; only RUNNING cases run.
        slot: Newest force slot per case, (C,), updated.
        state: Solver state (C, 2m), updated.
        slots: Force history (C, 3, m), updated.
        coef_first: Step coefficients of the first cycle of a case (count 0), (3, C, 5, 2m).
        coef_steady: Step coefficients of later cycles, (3, C, 5, 2m).
        theta0: Phase at the start of the next cycle [rad], (C,), updated.
        time0: Time at the start of the next cycle [s], (C,), updated.
        dtheta: Phase advance per step [rad], (C,).
        h: Step per case [s], (C,).
        case_data: As in :func:`outputs_kernel`.
        strip_data: As in :func:`outputs_kernel`.
        node_data: As in :func:`outputs_kernel`.
        modes: As in :func:`outputs_kernel`.
        modal_omega2: As in :func:`outputs_kernel`.
        resolved: As in :func:`outputs_kernel`.
        sub_rows: Rows of a cycle used by the settle test, (Q,).
        basis: Settle basis exp(-i k theta_q) / Q, (Q, 7).
        band_cos: cos(2 pi k j / S) for harmonics k = 1..S/2 and rows j, (S/2, S).
        band_sin: sin(2 pi k j / S), (S/2, S).
        keep_all: Record every cycle of this call (rows k S ..), else only the last one.
        full: Evaluate the outputs of every recorded row into ``flap``, ``fields``, ``loads``.
        with_aoa: With ``full``: also the angle of attack.
        rec_state: Record (R, C, 2m) of the state before each step.
        rec_force: Record (R, C, m) of the newest force before each step.
        rec_phase: Record (R, C) of the phase [rad] before each step.
        rec_time: Record (R, C) of the time [s] before each step.
        flap: Outputs (R, C, 3) (with ``full``; layout of :func:`outputs_kernel`).
        fields: Outputs (R, C, 4, N) (with ``full``).
        loads: Outputs (R, C, 5) (with ``full``).
        flags: Settle flag of each cycle of this call, (limit, C) (``keep_all``), else of
            the last cycle, (1, C).
    """
    cases = state.shape[0]
    m = modes.shape[1]
    n = modes.shape[2]
    q_rows = sub_rows.shape[0]
    harmonics = basis.shape[1]
    fixed = ictrl[0]
    max_cycles = ictrl[1]
    min_cycles = ictrl[2]
    settle_cycles = ictrl[3]
    first_cycle = ictrl[4]
    final_level = ictrl[5] != 0
    first_high = ictrl[6]
    tolerance = fctrl[0]
    abs_tol = fctrl[1]
    early = fctrl[2]
    final_fraction = fctrl[3]
    floor = (fctrl[4] * spc) * (fctrl[4] * spc)
    mass_moment, mass_inertia = _mass_moments(node_data)
    modes_out = modes[0]
    phi = np.empty(n)
    rate = np.empty(n)
    work = np.empty((_WORK_ROWS, n))
    new = np.empty(2 * m)
    modal = np.empty(m)
    sub_flap = np.empty(3)
    sub_fields = np.empty((4, n))
    sub_loads = np.empty(5)
    signal = np.empty((3, q_rows))
    fp = np.empty((3, harmonics), dtype=np.complex128)
    tip = np.empty(spc)
    saved_state = np.empty((q_rows, 2 * m))
    saved_force = np.empty((q_rows, m))
    saved_phase = np.empty(q_rows)
    for c in range(cases):
        known = True  # prev[c] holds all three fingerprints of the case's last cycle
        for local in range(limit):
            if status[c] != RUNNING:
                break
            r0 = local * spc if keep_all else 0
            coef = coef_first if count[c] == 0 else coef_steady
            t0 = theta0[c]
            for i in range(spc):
                rec_phase[r0 + i, c] = t0 + i * dtheta[c]
                rec_time[r0 + i, c] = time0[c] + (i + 1) * h[c] - h[c]
            # Outputs of every recorded row (full): a step evaluates those of the state it
            # reaches (the next row), with the strip wind of its force; the first row of a
            # call comes from the record. With keep_all the last step fills the next cycle's
            # first row.
            out_end = 0
            if full:
                out_end = r0 + spc + 1 if keep_all and local + 1 < limit else r0 + spc
            slot[c] = _advance_case(c, spc, slot[c], state, slots, coef, t0, dtheta[c],
                                    case_data, strip_data, node_data, modes, True, r0,
                                    rec_state, rec_force, phi, rate, work, new, out_end,
                                    modal_omega2, resolved, with_aoa, mass_moment, mass_inertia,
                                    modal, flap, fields, loads)  # fmt: skip
            theta0[c] = t0 + spc * dtheta[c]
            time0[c] = time0[c] + spc * h[c]
            # tip twist of every step of the cycle, for the settle test and the step guard
            # (the sums of _nodal_twist, in the same order)
            for i in range(spc):
                acc_tip = 0.0
                for j in range(m):
                    acc_tip += rec_state[r0 + i, c, j] * modes_out[j, n - 1]
                tip[i] = acc_tip
            # The settle test: fingerprints of thrust, power and tip twist at the settle rows.
            # A cycle matches when all three match the previous cycle's, so the tip twist
            # (from the record) is compared first, and thrust and power (a strip evaluation
            # per row, once a third of the stepping time) are evaluated only when it matched:
            # the decisions are those of evaluating all three every cycle. A cycle whose
            # loads were skipped keeps its settle rows, for the next cycle to compare with.
            if full:
                if local == 0 or not keep_all:
                    _output_row(rec_state[r0, c], rec_force[r0, c], rec_phase[r0, c], c,
                                case_data, strip_data, node_data, modes_out, modal_omega2,
                                resolved, with_aoa, mass_moment, mass_inertia, modal, phi, rate,
                                work, flap[r0, c], fields[r0, c], loads[r0, c])  # fmt: skip
                for qi in range(q_rows):
                    r = r0 + sub_rows[qi]
                    signal[0, qi] = loads[r, c, 0]
                    signal[1, qi] = loads[r, c, 4]
                    signal[2, qi] = fields[r, c, 0, n - 1]
            else:
                for qi in range(q_rows):
                    signal[2, qi] = tip[sub_rows[qi]]
            finite = _fingerprint(signal, 2, basis, fp)
            tip_ok = _matches(fp, prev, c, 2, tolerance, abs_tol)
            have_loads = full or tip_ok
            if have_loads and not full:
                if not known:
                    _saved_loads_fingerprint(c, saved_state, saved_force, saved_phase,
                                             case_data, strip_data, node_data, modes_out,
                                             modal_omega2, resolved, mass_moment, mass_inertia,
                                             modal, phi, rate, work, sub_flap, sub_fields,
                                             sub_loads, signal, basis, fp, prev)  # fmt: skip
                for qi in range(q_rows):
                    r = r0 + sub_rows[qi]
                    _output_row(rec_state[r, c], rec_force[r, c], rec_phase[r, c], c,
                                case_data, strip_data, node_data, modes_out, modal_omega2,
                                resolved, False, mass_moment, mass_inertia, modal, phi, rate,
                                work, sub_flap, sub_fields, sub_loads)  # fmt: skip
                    signal[0, qi] = sub_loads[0]
                    signal[1, qi] = sub_loads[4]
            ok = tip_ok
            if have_loads:
                for sig in range(2):
                    if not _fingerprint(signal, sig, basis, fp):
                        finite = False
                    if not _matches(fp, prev, c, sig, tolerance, abs_tol):
                        ok = False
                    for k in range(harmonics):
                        prev[c, sig, k] = fp[sig, k]
            else:
                for qi in range(q_rows):
                    r = r0 + sub_rows[qi]
                    for j in range(2 * m):
                        saved_state[qi, j] = rec_state[r, c, j]
                    for j in range(m):
                        saved_force[qi, j] = rec_force[r, c, j]
                    saved_phase[qi] = rec_phase[r, c]
            for k in range(harmonics):
                prev[c, 2, k] = fp[2, k]
            known = have_loads
            streak[c] = streak[c] + 1 if ok else 0
            count[c] += 1
            done_cycles = count[c]
            settled = streak[c] >= settle_cycles and done_cycles >= min_cycles
            for j in range(2 * m):
                if not math.isfinite(state[c, j]):
                    finite = False
            for a in range(3):
                for j in range(m):
                    if not math.isfinite(slots[c, a, j]):
                        finite = False
            done = (done_cycles >= fixed) if fixed > 0 else (settled or done_cycles >= max_cycles)
            # step guard: high-band fraction of the tip twist over the cycle (``tip``, above)
            # Energy of harmonics 1..S/2 by Parseval (O(S)) less that of the low harmonics
            # 1..first_high-1 by direct sums: a quarter of the O(S^2) DFT of every harmonic.
            mean = 0.0
            for i in range(spc):
                mean += tip[i]
            mean /= spc
            squares = 0.0
            nyquist = 0.0
            for i in range(spc):
                d = tip[i] - mean
                squares += d * d
                nyquist += d if i % 2 == 0 else -d
            if spc % 2 == 0:
                total = 0.5 * (spc * squares + nyquist * nyquist)
            else:
                total = 0.5 * spc * squares
            low = 0.0
            for k in range(min(first_high - 1, band_cos.shape[0])):
                re = 0.0
                im = 0.0
                for i in range(spc):
                    re += tip[i] * band_cos[k, i]
                    im -= tip[i] * band_sin[k, i]
                low += re * re + im * im
            high = max(total - low, 0.0)
            band = high / (total + floor)
            if not math.isfinite(band):
                band = 1.0
            # A returned cycle must be clean (final_fraction) when it is returned as settled
            # or as the last of a fixed count. A run that ends unsettled at max_cycles returns
            # no settled cycle: only the transient bound (early) applies to it, as to every
            # cycle (stepguard: what refining such runs bought, and what it cost).
            spurious = finite and (
                (done_cycles - 1 >= first_cycle and band > early)
                or (done and (settled or fixed > 0) and band > final_fraction)
            )
            failed = False
            if final_level:
                failed = spurious
                done = done or failed
                settled = settled and not failed
                spurious = False
            flags[local if keep_all else 0, c] = settled
            if spurious:
                status[c] = SPURIOUS
            elif not finite:
                status[c] = DIVERGED
            elif failed:
                status[c] = FAILED
            elif done:
                status[c] = DONE
        if not known:
            # leave prev complete for a later call on the same loop
            _saved_loads_fingerprint(c, saved_state, saved_force, saved_phase, case_data,
                                     strip_data, node_data, modes_out, modal_omega2, resolved,
                                     mass_moment, mass_inertia, modal, phi, rate, work,
                                     sub_flap, sub_fields, sub_loads, signal, basis, fp,
                                     prev)  # fmt: skip
