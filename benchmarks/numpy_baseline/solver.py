"""Batched time integration of the torsion PDE: one implementation for one or many cases.

State arrays have shape ``(cases, ...)``; every case has its own flap phase, time step,
frequency, forward speed, stiffness and air data, and all cases share one span grid
(:class:`flapwing_sim.core.span.SpanGrid`). A single live wing is a batch of one.

Scheme (docs/model.md allows any convergent scheme). The semi-discrete system

    M phi'' + GJ K0 phi = W tau(phi, phi', gamma, gamma', gamma'')

is split into its linear elastic part, integrated in the modal basis of (K0, M), and the
nonlinear strip moment tau (aerodynamic and inertial,
:func:`~flapwing_sim.core.loads.twisting_moment`),
which is treated explicitly: the modal force g(t) is extrapolated over each step by the
quadratic through its last three values (variable-step Adams-Bashforth type, self-starting
with constant and linear fits). Per mode with x = Omega h:

* resolved modes (x < :data:`ETD_LIMIT`) are propagated exactly for the polynomial force
  (exponential time differencing, third order);
* stiff, unresolved modes use backward Euler with the force at the end of the step: L-stable,
  so their free oscillation (which the step cannot represent) is damped out while their
  quasi-static response g/Omega^2, the only part that matters at these frequencies, is kept.
  Exponential propagation of such modes with an explicit aerodynamic damping force is
  unstable for x > ~2.6 (scalar stability analysis of the scheme), and the trapezoidal rule
  leaves them ringing (its damping of a mode scales as 1/(Omega h)^2), which showed up as a
  slowly decaying symmetry-breaking residue of ~1e-7 in the loads.

Both keep GJ out of any stability limit, so stiff wings cost the same as soft ones and GJ can
change while running (the modal basis does not depend on GJ). The explicit terms are limited
by the aerodynamic and inertial rates of the strips; :func:`steps_per_cycle` raises the
number of steps per cycle where those rates need it.

Cost per step: two or three small matrix products and 20-30 ufunc calls on (cases, N)
arrays; flap kinematics are evaluated for a whole chunk of steps at once, and outputs (loads)
are evaluated afterwards for recorded states, vectorised over steps
(:meth:`TorsionSolver.outputs`).
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence
from typing import NamedTuple

import numpy as np
from numpy.typing import NDArray

from flapwing_sim.core.aero import angle_of_attack, relative_wind, wind_speed
from flapwing_sim.core.kinematics import harmonic_flap, normal_inflow
from flapwing_sim.core.loads import (
    StripConstants,
    WingLoads,
    aero_section_forces,
    inertial_section_forces,
    strip_constants,
    twisting_moment,
    wing_loads,
)
from flapwing_sim.core.params import ModelParams
from flapwing_sim.core.span import SpanGrid, build_span
from flapwing_sim.errors import ParameterError

__all__ = [
    'ETD_LIMIT',
    'EXPLICIT_RATE_LIMIT',
    'FUSED_MAX_CASES',
    'SolverOutputs',
    'StateRecord',
    'TorsionSolver',
    'cycle_period',
    'grid_for',
    'steps_per_cycle',
]

FloatArray = NDArray[np.float64]

# Modes with Omega h below this are propagated exactly (ETD); above, by backward Euler. The
# scalar stability analysis of ETD with an explicit damping force loses stability at x ~ 2.6.
ETD_LIMIT = 2.0
# Upper bound on explicit_rate * h. Calibrated against the smallest stable step found by
# bisection on a set of extreme cases (fast flight at low frequency, hover at 20 Hz, light,
# large, dense-air and far-aft-CG wings, small tip chord): the ratio rate*T/steps at the
# stability limit was >= 1.84 in all of them, so 1.2 keeps a 1.5x margin.
# (tests/unit/sim/test_model_convergence.py::test_stability_extremes keeps this honest.)
EXPLICIT_RATE_LIMIT = 1.2
# Up to this many cases the linear update is one fused matrix product (fewest calls); above,
# elementwise per mode (fewest flops). Both apply the same coefficients; results agree to
# rounding.
FUSED_MAX_CASES = 8


def cycle_period(params: ModelParams) -> float:
    """Cycle length T [s]: 1/f, or ``numerics.still_period`` when f = 0."""
    f = params.kinematics.frequency
    return 1.0 / f if f > 0.0 else params.numerics.still_period


def explicit_rate(params: ModelParams) -> float:
    """Estimate of the fastest rate of the explicitly treated strip terms [1/s].

    Root-sum-square of three rates per unit torsional inertia, each at the largest strip speed
    V_max = U + |w| + (b/2) A omega: the aerodynamic damping of the x_cg phi_dot term (chord
    cancels), the aerodynamic stiffness of the U sin(phi) term (scales with 1/sqrt(c) at the
    smallest chord), and the parametric inertial term m' x_cg y gamma_ddot sin(phi).
    """
    v, a, k, fl = params.vehicle, params.aero, params.kinematics, params.flight
    omega = 2.0 * math.pi * k.frequency
    v_max = fl.forward_speed + abs(fl.descent_speed) + v.half_span * k.amplitude * omega
    c_min = min(v.root_chord, v.tip_chord_effective)
    coef = fl.air_density * (2.0 * a.cl_max + 1.5 * a.cd_max) / v.areal_density
    damping = 1.5 * v.ac_fraction * v.cg_fraction * coef * v_max
    stiffness = math.sqrt(1.5 * v.ac_fraction * coef * v_max * v_max / c_min)
    inertial = math.sqrt(3.0 * v.cg_fraction * v.half_span * k.amplitude / c_min) * omega
    return math.sqrt(damping * damping + stiffness * stiffness + inertial * inertial)


def steps_per_cycle(params: ModelParams) -> int:
    """Steps per cycle used: ``numerics.steps_per_cycle``, or more where stability needs it.

    When the explicit strip terms need more steps, the count goes up a ladder (x1.25 per rung,
    multiples of 8) rather than to the bare minimum, so that cases of a sweep fall into few
    groups that a batch can advance together (cases with different step counts cannot share
    cycle boundaries).
    """
    base = params.numerics.steps_per_cycle
    need = math.ceil(cycle_period(params) * explicit_rate(params) / EXPLICIT_RATE_LIMIT)
    steps = base
    rung = float(base)
    while steps < need:
        rung *= 1.25
        steps = 8 * math.ceil(rung / 8.0)
    return steps


def grid_for(params: ModelParams) -> SpanGrid:
    """Span grid of a case (cached per geometry and resolution)."""
    return build_span(params.vehicle, params.numerics.span_nodes, params.numerics.span_scheme)


class _Coefficients(NamedTuple):
    c1: FloatArray
    c2: FloatArray
    d0: FloatArray
    d1: FloatArray
    d2: FloatArray


class _Kinematics(NamedTuple):
    angle: FloatArray  # (..., cases, 1)
    rate: FloatArray
    acc: FloatArray
    inflow: FloatArray  # (..., cases, N)
    drive: FloatArray  # (..., cases, N)


def _moments(omega: FloatArray, h: FloatArray) -> tuple[FloatArray, ...]:
    """Per-mode propagation data for step h: free-motion terms and force moments.

    Args:
        omega: Modal frequencies, shape (cases, modes) [rad/s].
        h: Step per case, (cases, 1) [s].

    Returns ``(c1_eta, c2_eta, c1_rate, c2_rate, e0, e1, e2, v0, v1, v2)`` where over one step
    ``eta+ = c1_eta eta + c2_eta eta' + sum_k e_k a_k`` and
    ``eta'+ = c1_rate eta' + c2_rate eta + sum_k v_k a_k`` for the force g(s) = a0 + a1 s + a2 s^2.
    """
    x = omega * h
    small = x < 0.1
    x2 = x * x
    safe = np.where(small, 1.0, x)
    sx = np.sin(x)
    cx = np.cos(x)
    h2 = h * h
    # Taylor series where the closed forms cancel (truncation error < 1e-13 for x < 0.1).
    sinc = np.where(small, 1.0 - x2 / 6.0 + x2 * x2 / 120.0, sx / safe)
    p1 = h2 * np.where(small, 0.5 - x2 / 24.0 + x2 * x2 / 720.0 - x2**3 / 40320.0,
                       (1.0 - cx) / (safe * safe))  # fmt: skip
    p2 = h2 * h * np.where(small, 1.0 / 6.0 - x2 / 120.0 + x2 * x2 / 5040.0 - x2**3 / 362880.0,
                           (safe - sx) / safe**3)  # fmt: skip
    p3 = h2 * h2 * np.where(small, 1.0 / 12.0 - x2 / 360.0 + x2 * x2 / 20160.0
                            - x2**3 / 1814400.0,
                            (x2 - 2.0 * (1.0 - cx)) / safe**4)  # fmt: skip
    # Backward Euler, force at the end of the step, for unresolved modes: L-stable, so their
    # free oscillation is damped out while the quasi-static response g/Omega^2 is kept.
    inv = 1.0 / (1.0 + x2)
    etd = x < ETD_LIMIT
    c1 = np.where(etd, cx, inv)
    c2_eta = np.where(etd, h * sinc, h * inv)
    c2_rate = np.where(etd, -omega * sx, -h * omega * omega * inv)
    eg = h2 * inv
    vg = h * inv
    e0 = np.where(etd, p1, eg)
    e1 = np.where(etd, p2, eg * h)
    e2 = np.where(etd, p3, eg * h2)
    v0 = np.where(etd, h * sinc, vg)
    v1 = np.where(etd, p1, vg * h)
    v2 = np.where(etd, 2.0 * p2, vg * h2)
    return c1, c2_eta, c1, c2_rate, e0, e1, e2, v0, v1, v2


def _fit_weights(h1: FloatArray, h2: FloatArray, count: int) -> list[list[FloatArray | float]]:
    """Polynomial coefficients a_k = sum_j A[k][j] g_j of the force through past values.

    Nodes s_0 = 0, s_1 = -h1, s_2 = -(h1 + h2); ``count`` = number of valid values (1..3).
    """
    zero: float = 0.0
    if count <= 1:
        return [[1.0, zero, zero], [zero, zero, zero], [zero, zero, zero]]
    if count == 2:
        return [[1.0, zero, zero], [1.0 / h1, -1.0 / h1, zero], [zero, zero, zero]]
    s1 = -h1
    s2 = -(h1 + h2)
    # Lagrange basis l_j(s) = prod_{m != j}(s - s_m) / prod_{m != j}(s_j - s_m).
    den0 = s1 * s2  # (0 - s1)(0 - s2)
    den1 = s1 * (s1 - s2)
    den2 = s2 * (s2 - s1)
    return [
        [1.0, zero, zero],
        [-(s1 + s2) / den0, -s2 / den1, -s1 / den2],
        [1.0 / den0, 1.0 / den1, 1.0 / den2],
    ]


def _coefficients(
    omega: FloatArray,
    h: FloatArray,
    h1: FloatArray,
    h2: FloatArray,
    count: int,
) -> _Coefficients:
    c1e, c2e, c1v, c2v, e0, e1, e2, v0, v1, v2 = _moments(omega, h)
    fit = _fit_weights(h1, h2, count)
    e = (e0, e1, e2)
    v = (v0, v1, v2)
    d = [
        np.concatenate(
            [sum(e[k] * fit[k][j] for k in range(3)), sum(v[k] * fit[k][j] for k in range(3))],
            axis=-1,
        )
        for j in range(3)
    ]
    return _Coefficients(
        c1=np.concatenate([c1e, c1v], axis=-1),
        c2=np.concatenate([c2e, c2v], axis=-1),
        d0=np.asarray(d[0]),
        d1=np.asarray(d[1]),
        d2=np.asarray(d[2]),
    )


_ALL = slice(None)


def _column(values: Sequence[float]) -> FloatArray:
    return np.asarray(values, dtype=float).reshape(-1, 1)


class SolverOutputs(NamedTuple):
    """Model outputs at one or more states; arrays lead with ``(..., cases)``.

    Attributes:
        time: t [s], shape (..., cases).
        phase: Unwrapped flap phase theta [rad], (..., cases).
        flap_angle: gamma [rad], (..., cases).
        flap_rate: gamma_dot [rad/s], (..., cases).
        flap_acceleration: gamma_ddot [rad/s^2], (..., cases).
        twist: phi [rad], (..., cases, N).
        twist_rate: phi_t [rad/s], (..., cases, N).
        twist_acceleration: phi_tt [rad/s^2], (..., cases, N).
        angle_of_attack: alpha [rad], (..., cases, N) (empty when not requested).
        loads: Vehicle totals (both wings), each (..., cases).
    """

    time: FloatArray
    phase: FloatArray
    flap_angle: FloatArray
    flap_rate: FloatArray
    flap_acceleration: FloatArray
    twist: FloatArray
    twist_rate: FloatArray
    twist_acceleration: FloatArray
    angle_of_attack: FloatArray
    loads: WingLoads


class StateRecord:
    """Preallocated record of solver states for deferred, vectorised output evaluation.

    Args:
        capacity: Number of states (rows).
        cases: Number of cases.
        modes: Number of modes (nodes - 1).
    """

    def __init__(self, capacity: int, cases: int, modes: int) -> None:
        self.state = np.zeros((capacity, cases, 2 * modes))
        self.force = np.zeros((capacity, cases, modes))
        self.phase = np.zeros((capacity, cases))
        self.time = np.zeros((capacity, cases))
        self.size = 0

    def clear(self) -> None:
        """Forget all rows (keeps the memory)."""
        self.size = 0


class TorsionSolver:
    """Twist state of a batch of wings and its time integration.

    All cases must share geometry and spatial resolution (one :class:`SpanGrid`); everything
    else (frequency, stroke, speeds, air data, CL/CD, GJ) is per case.

    Internally one row per case holds, contiguously, the nodal fields the forcing needs
    (phi, phi + pi/2, x_cg phi_t, phi_t), the modal state [eta, eta'] and its swap
    [eta', eta], three slots of modal force history and a constant 1. The linear update of a
    step applies precomputed per-case, per-mode coefficients to that row and maps the new modal
    state back to the nodal fields -- as one elementwise product and one matrix product for a
    few cases (:data:`FUSED_MAX_CASES`), elementwise per mode plus a thin matrix product for
    many. Then the strip forcing of :mod:`flapwing_sim.core.aero` and
    :mod:`flapwing_sim.core.loads` is projected into the next history slot.

    Args:
        cases: Parameters of each case (at least one).

    Raises:
        ParameterError: No case, or cases with different geometry or span resolution.
    """

    def __init__(self, cases: Sequence[ModelParams]) -> None:
        if not cases:
            msg = 'TorsionSolver needs at least one case'
            raise ParameterError(msg)
        grid = grid_for(cases[0])
        for p in cases[1:]:
            if grid_for(p) is not grid:
                msg = 'all cases of one TorsionSolver must share geometry and span resolution'
                raise ParameterError(msg)
        self.grid = grid
        n = grid.nodes
        m = n - 1
        self._n = n
        self._m = m
        self._build_layout()
        self._cases = list(cases)
        self._set_case_arrays()
        self.reset()

    # ------------------------------------------------------------------ setup and state
    def _build_layout(self) -> None:
        n, m = self._n, self._m
        mo_t = self.grid.modes_out.T  # (m, N)
        front = 4 * n + 4 * m
        self._e0 = 4 * n  # start of [eta, eta']
        self._g0 = 4 * n + 4 * m  # start of the three force slots
        self._one = self._g0 + 6 * m  # a constant 1 (carries the pi/2 offset in the fused path)
        self._width = self._one + 1
        self._front = front
        bout = np.zeros((2 * m, front))
        bout[:m, :n] = mo_t
        bout[:m, n : 2 * n] = mo_t
        bout[m:, 2 * n : 3 * n] = mo_t * self.grid.x_cg[None, :]
        bout[m:, 3 * n : 4 * n] = mo_t
        bout[:, 4 * n : 4 * n + 2 * m] = np.eye(2 * m)
        bout[m:, 4 * n + 2 * m : 4 * n + 3 * m] = np.eye(m)
        bout[:m, 4 * n + 3 * m : 4 * n + 4 * m] = np.eye(m)
        offset = np.zeros((1, front))
        offset[0, n : 2 * n] = math.pi / 2.0  # sin(phi + pi/2) = cos(phi)
        self._bout = bout
        self._offset = offset
        self._bout_ext = np.ascontiguousarray(np.vstack([bout, offset]))
        # Fused path: [eta, eta' | swap | g0 | g1 | g2 | 1] * coefficients, summed and mapped
        # to the nodal fields by one product.
        self._wout = np.ascontiguousarray(np.vstack([bout] * 5 + [offset]))
        self._pin = np.ascontiguousarray(
            np.concatenate([self.grid.modes_in.T, self.grid.modes_in.T], axis=1)
        )
        self._mo_t = np.ascontiguousarray(mo_t)

    def _set_case_arrays(self) -> None:
        cases = self._cases
        kin = [p.kinematics for p in cases]
        self.frequency = np.asarray([k.frequency for k in kin], dtype=float)
        self._omega = _column([2.0 * math.pi * k.frequency for k in kin])
        self._amplitude = _column([k.amplitude for k in kin])
        self._mean_angle = _column([k.mean_angle for k in kin])
        self._forward = _column([p.flight.forward_speed for p in cases])
        # Full (cases, N) copy for the inner loop: same-shape ufuncs skip broadcasting overhead.
        self._forward_full = np.ascontiguousarray(
            np.broadcast_to(self._forward, (len(cases), self._n))
        )
        self._descent = _column([p.flight.descent_speed for p in cases])
        self.stiffness = np.asarray([p.vehicle.torsional_stiffness for p in cases], dtype=float)
        self.strips: StripConstants = strip_constants(
            self.grid,
            _column([p.flight.air_density for p in cases]),
            _column([p.aero.cl_max for p in cases]),
            _column([p.aero.cd_max for p in cases]),
        )
        self._modal_omega = np.sqrt(self.stiffness[:, None] * self.grid.eigenvalues[None, :])
        self._modal_omega2 = self._modal_omega**2
        self._nominal = _column([cycle_period(p) / steps_per_cycle(p) for p in cases])
        self._set_resolved(self._nominal)
        self._cache: dict[tuple[bytes, bytes, bytes, int], list[tuple[FloatArray, ...]]] = {}

    def _set_resolved(self, h: FloatArray) -> None:
        """Mask of the modes the step h resolves (ETD); the others are quasi-static (BE)."""
        self._resolved = (self._modal_omega * h < ETD_LIMIT).astype(float)

    @property
    def cases(self) -> tuple[ModelParams, ...]:
        """Current parameters of each case (operating-point changes included)."""
        return tuple(self._cases)

    @property
    def n_cases(self) -> int:
        """Number of cases in the batch."""
        return len(self._cases)

    @property
    def modes(self) -> int:
        """Number of torsion modes (nodes - 1)."""
        return self._m

    def nominal_step(self) -> FloatArray:
        """Nominal time step of each case, T / steps_per_cycle [s], shape (cases, 1)."""
        return self._nominal

    def reset(self) -> None:
        """Set t = 0, theta = 0 and the initial twist phi(y, 0) = (2y/b) phi_max, phi_t = 0."""
        c, m = self.n_cases, self._m
        tip = np.asarray([math.radians(p.kinematics.initial_tip_twist_deg) for p in self._cases])
        phi0 = tip[:, None] * (self.grid.y / self.grid.half_span)[None, :]
        self._buf = np.zeros((c, self._width))
        self._buf[:, self._one] = 1.0
        self._buf[:, self._e0 : self._e0 + m] = phi0 @ self.grid.modes_project.T
        self._alloc_work(c)
        self.time = np.zeros(c)
        self.phase = np.zeros(c)
        self._h1 = np.ones((c, 1))
        self._h2 = np.ones((c, 1))
        self._refresh()

    def _alloc_work(self, cases: int) -> None:
        self._ext = np.zeros((cases, 2 * self._m + 1))
        self._ext[:, -1] = 1.0
        self._tmp = np.zeros((cases, 2 * self._m))
        self._prod = np.zeros((cases, self._width - self._e0))

    def _views(self) -> None:
        b = self._buf
        m = self._m
        self._state_view = b[:, self._e0 : self._e0 + 2 * m]
        self._slots = [b[:, self._g0 + 2 * m * j : self._g0 + 2 * m * (j + 1)] for j in range(3)]

    def _refresh(self) -> None:
        """Recompute nodal fields and restart the force history at the current state."""
        self._views()
        b = self._buf
        b[:, : self._front] = self._state_view @ self._bout + self._offset
        for slot in self._slots:
            slot[...] = 0.0
        self._slot = 0
        self._count = 0
        kin = self._kinematics(self.phase.reshape(-1, 1))
        self._slots[0][...] = self._forcing(kin.inflow, kin.drive) @ self._pin
        self._count = 1

    def _kinematics(self, theta: FloatArray, idx: NDArray[np.intp] | slice = _ALL) -> _Kinematics:
        """Flap kinematics and per-strip drives at phases theta, shape (..., cases, 1)."""
        flap = harmonic_flap(theta, self._omega[idx], self._amplitude[idx], self._mean_angle[idx])
        inflow = normal_inflow(self.strips.y, flap.angle, flap.rate, self._descent[idx])
        drive = self.strips.inertial_drive * flap.acceleration
        return _Kinematics(flap.angle, flap.rate, flap.acceleration, inflow, drive)

    def _forcing(self, inflow: FloatArray, drive: FloatArray) -> FloatArray:
        """Twisting moment per span at the current nodal fields, shape (cases, N)."""
        n = self._n
        b = self._buf
        trig = np.sin(b[:, : 2 * n])
        sp = trig[:, :n]
        cp = trig[:, n:]
        normal, tangential = relative_wind(sp, cp, inflow, self._forward, b[:, 2 * n : 3 * n])
        speed = wind_speed(normal, tangential)
        return twisting_moment(
            cp, normal, tangential, speed, drive, self.strips.arm_lift, self.strips.arm_drag
        )

    # ------------------------------------------------------------------------ stepping
    def _plan(
        self, h: FloatArray, h1: FloatArray, h2: FloatArray, count: int
    ) -> list[tuple[FloatArray, ...]]:
        """Coefficients for one step, per position of the newest force slot.

        Each entry is ``(c1, c2, d_slot0, d_slot1, d_slot2, row)``: arrays (cases, 2 modes) with
        ``[eta, eta']+ = c1 [eta, eta'] + c2 [eta', eta] + sum_j d_slotj g_slotj``, and the same
        coefficients as one row per case aligned with the state buffer for the fused path.
        """
        key = (h.tobytes(), h1.tobytes(), h2.tobytes(), count)
        cached = self._cache.get(key)
        if cached is not None:
            return cached
        if len(self._cache) > 12:
            self._cache.clear()
        co = _coefficients(self._modal_omega, h, h1, h2, count)
        plan: list[tuple[FloatArray, ...]] = []
        for newest in range(3):
            by_age = [co.d0, co.d1, co.d2]  # newest, previous, oldest
            by_slot = [by_age[(newest - j) % 3] for j in range(3)]
            arrays = (co.c1, co.c2, *by_slot)
            row = np.concatenate([*arrays, np.ones((self.n_cases, 1))], axis=1)
            plan.append(tuple(np.ascontiguousarray(a, dtype=float) for a in (*arrays, row)))
        self._cache[key] = plan
        return plan

    def advance(self, steps: int, h: FloatArray, record: StateRecord | None = None) -> None:
        """Advance every case by ``steps`` steps of its own size.

        Args:
            steps: Number of steps (>= 0).
            h: Step size per case [s], shape (cases, 1) (or (cases,)).
            record: If given, the state before each step is appended to it.
        """
        if steps <= 0:
            return
        n, m = self._n, self._m
        h = np.ascontiguousarray(np.asarray(h, dtype=float).reshape(-1, 1))
        k = np.arange(1, steps + 1, dtype=float).reshape(-1, 1, 1)
        theta0 = self.phase.reshape(-1, 1)
        thetas = theta0 + k * (self._omega * h)  # after each step, (steps, cases, 1)
        kin = self._kinematics(thetas)
        inflow, drive = kin.inflow, kin.drive
        count = self._count
        self._set_resolved(h)
        plans = [
            self._plan(h, self._h1, self._h2, count),
            self._plan(h, h, self._h1, min(count + 1, 3)),
            self._plan(h, h, h, min(count + 2, 3)),
        ]
        if record is not None:
            r0 = record.size
            record.phase[r0] = self.phase
            record.phase[r0 + 1 : r0 + steps] = thetas[:-1, :, 0]
            record.time[r0 : r0 + steps] = self.time[None, :] + k[:, :, 0] * h[:, 0] - h[:, 0]
            rec_state = record.state[r0 : r0 + steps]
            rec_force = record.force[r0 : r0 + steps]
            record.size = r0 + steps
        buf = self._buf
        front = buf[:, : self._front]
        angles = buf[:, : 2 * n]
        pitch = buf[:, 2 * n : 3 * n]
        state = self._state_view
        swapped = buf[:, self._e0 + 2 * m : self._e0 + 4 * m]
        slots = self._slots
        g0, g1, g2 = slots
        pin = self._pin
        bout = self._bout_ext
        ext = self._ext  # [new eta, eta' | 1]
        new = ext[:, : 2 * m]
        tmp = self._tmp
        fused = self.n_cases <= FUSED_MAX_CASES
        packed = buf[:, self._e0 :]
        prod = self._prod
        wout = self._wout
        forward = self._forward_full
        arm_lift = self.strips.arm_lift
        arm_drag = self.strips.arm_drag
        newest = self._slot
        for i in range(steps):
            if record is not None:
                rec_state[i] = state
                rec_force[i] = slots[newest][:, :m]
            c1, c2, d0, d1, d2, row = plans[i if i < 2 else 2][newest]
            if fused:
                # Few cases: one product and one matrix product do the whole linear update.
                np.multiply(row, packed, out=prod)
                np.matmul(prod, wout, out=front)
            else:
                # Many cases: elementwise per mode (the fused product would cost ~5x the flops).
                np.multiply(c1, state, out=new)
                np.multiply(c2, swapped, out=tmp)
                np.add(new, tmp, out=new)
                np.multiply(d0, g0, out=tmp)
                np.add(new, tmp, out=new)
                np.multiply(d1, g1, out=tmp)
                np.add(new, tmp, out=new)
                np.multiply(d2, g2, out=tmp)
                np.add(new, tmp, out=new)
                # Nodal fields, the new state and its swap in one product (the 1 adds pi/2).
                np.matmul(ext, bout, out=front)
            trig = np.sin(angles)
            sp = trig[:, :n]
            cp = trig[:, n:]
            normal, tangential = relative_wind(sp, cp, inflow[i], forward, pitch)
            speed = wind_speed(normal, tangential)
            tau = twisting_moment(cp, normal, tangential, speed, drive[i], arm_lift, arm_drag)
            newest = newest + 1 if newest < 2 else 0
            np.matmul(tau, pin, out=slots[newest])
        self._slot = newest
        self._count = min(count + steps, 3)
        self.phase = thetas[-1, :, 0].copy()
        self.time = self.time + steps * h[:, 0]
        if steps >= 2:
            self._h1 = h
            self._h2 = h
        else:
            self._h2 = self._h1
            self._h1 = h

    # ------------------------------------------------------------------------- outputs
    def outputs(
        self,
        state: FloatArray,
        force: FloatArray,
        phase: FloatArray,
        time: FloatArray,
        with_aoa: bool = True,
        cases: NDArray[np.intp] | None = None,
    ) -> SolverOutputs:
        """Evaluate all outputs for stacked states, vectorised over leading axes.

        Args:
            state: Modal states [eta, eta'], shape (..., cases, 2 modes).
            force: Modal forces g at those states, shape (..., cases, modes).
            phase: Flap phases, shape (..., cases).
            time: Times [s], shape (..., cases).
            with_aoa: Also compute the angle of attack (one atan2 per strip).
            cases: Indices of the cases the case axis holds (default: all, in order).

        Returns:
            The outputs (loads are vehicle totals).
        """
        n, m = self._n, self._m
        idx: NDArray[np.intp] | slice = _ALL if cases is None else cases
        forward = self._forward[idx]
        st = self.strips
        if cases is not None:
            st = dataclasses.replace(
                st,
                lift_factor=st.lift_factor[idx],
                drag_factor=st.drag_factor[idx],
                arm_lift=st.arm_lift[idx],
                arm_drag=st.arm_drag[idx],
            )
        x = state @ self._bout + self._offset
        trig = np.sin(x[..., : 2 * n])
        sp = trig[..., :n]
        cp = trig[..., n:]
        pitch = x[..., 2 * n : 3 * n]
        rate = x[..., 3 * n : 4 * n]
        kin = self._kinematics(phase[..., None], idx)
        normal, tangential = relative_wind(sp, cp, kin.inflow, forward, pitch)
        speed = wind_speed(normal, tangential)
        # Unresolved modes follow their quasi-static response g/Omega^2: their acceleration is
        # ~(omega/Omega)^2 smaller than the rest, while g - Omega^2 eta would only amplify the
        # backward-Euler lag by Omega^2 (an O(h) error). So only resolved modes contribute.
        modal = (force - self._modal_omega2[idx] * state[..., :m]) * self._resolved[idx]
        acc = modal @ self._mo_t
        ta, na = aero_section_forces(
            sp, cp, normal, tangential, speed, kin.inflow, pitch, forward, st
        )
        ti, ni = inertial_section_forces(sp, cp, rate, acc, st.first_moment)
        angle, flap_rate, flap_acc = kin.angle[..., 0], kin.rate[..., 0], kin.acc[..., 0]
        loads = wing_loads(ta, na, ti, ni, angle, flap_rate, flap_acc, st)
        aoa = angle_of_attack(normal, tangential) if with_aoa else np.empty((0,))
        return SolverOutputs(
            time=np.array(time, dtype=float),
            phase=np.array(phase, dtype=float),
            flap_angle=angle,
            flap_rate=flap_rate,
            flap_acceleration=flap_acc,
            twist=x[..., :n],
            twist_rate=rate,
            twist_acceleration=acc,
            angle_of_attack=aoa,
            loads=loads,
        )

    def current_state(self) -> tuple[FloatArray, FloatArray]:
        """Copies of the modal state (cases, 2 modes) and modal force (cases, modes)."""
        return self._state_view.copy(), self._slots[self._slot][:, : self._m].copy()

    def sample(self, with_aoa: bool = True) -> SolverOutputs:
        """Outputs of all cases at the current state, arrays lead with (cases,)."""
        state, force = self.current_state()
        return self.outputs(state, force, self.phase.copy(), self.time.copy(), with_aoa)

    def finite(self) -> NDArray[np.bool_]:
        """Per-case flag: state finite (False means the case diverged)."""
        return np.asarray(np.isfinite(self._buf).all(axis=1))

    # --------------------------------------------------------------- live modifications
    def set_cases(self, cases: Sequence[ModelParams]) -> None:
        """Replace the parameters of every case keeping the state (operating-point change).

        Geometry and resolution must not change. The flap phase is kept, so the flap angle is
        continuous; the force history restarts at the current state.

        Raises:
            ParameterError: Wrong number of cases, or a geometry/resolution change.
        """
        if len(cases) != self.n_cases:
            msg = f'expected {self.n_cases} cases, got {len(cases)}'
            raise ParameterError(msg)
        for p in cases:
            if grid_for(p) is not self.grid:
                msg = 'geometry and span resolution cannot change while running'
                raise ParameterError(msg)
        self._cases = list(cases)
        self._set_case_arrays()
        self._refresh()

    def set_phase(self, phase: FloatArray) -> None:
        """Move the flap phase of each case (e.g. to follow a measured rig phase).

        Args:
            phase: New unwrapped phase per case [rad], shape (cases,).
        """
        self.phase = np.asarray(phase, dtype=float).reshape(-1).copy()
        self._refresh()

    def keep(self, mask: NDArray[np.bool_]) -> None:
        """Drop the cases where ``mask`` is False (batch compaction); the rest continue exactly."""
        idx = np.flatnonzero(mask)
        self._cases = [self._cases[i] for i in idx]
        self._buf = np.ascontiguousarray(self._buf[idx])
        self._alloc_work(idx.size)
        self.time = self.time[idx]
        self.phase = self.phase[idx]
        self._h1 = self._h1[idx]
        self._h2 = self._h2[idx]
        self._set_case_arrays()
        self._views()
