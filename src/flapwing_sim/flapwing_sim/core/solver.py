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

Cost: the step coefficients are computed once per chunk of steps (compiled, cached); the steps
themselves and the outputs (loads) at recorded states run in compiled loops
(:mod:`flapwing_sim.core.kernel`; cost in benchmarks/README.md, "kernel step cost"). The
previous numpy implementation of the same scheme is kept only as the benchmark baseline
(``benchmarks/numpy_baseline``).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import TYPE_CHECKING, NamedTuple

import numpy as np
from numpy.typing import NDArray

from flapwing_sim.core.kernel import (
    NODE_FIELDS,
    STRIP_FIELDS,
    advance_kernel,
    cycles_kernel,
    forcing_kernel,
    outputs_kernel,
    plan_kernel,
)
from flapwing_sim.core.loads import StripConstants, WingLoads, strip_constants
from flapwing_sim.core.params import ModelParams
from flapwing_sim.core.span import SpanGrid, build_span

if TYPE_CHECKING:
    from flapwing_sim.core.cycleloop import CycleLoop
from flapwing_sim.errors import ParameterError

__all__ = [
    'ETD_LIMIT',
    'EXPLICIT_RATE_LIMIT',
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


_EMPTY3 = np.zeros((0, 0, 0))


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

    The state is the modal [eta, eta'] per case and three slots of modal force history. Step
    coefficients (per case and mode, :func:`~flapwing_sim.core.kernel.plan_kernel`) are
    computed once per chunk of steps; the steps themselves, nodal fields and the strip forcing of
    :mod:`flapwing_sim.core.aero` and :mod:`flapwing_sim.core.loads` run in the compiled
    kernel (:func:`flapwing_sim.core.kernel.advance_kernel`), one case after the other, so a
    case computes the same numbers alone and inside a batch.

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
        # (2, m, N): modes_out.T (phi = eta @ [0]) and modes_in (g = [1] @ tau)
        self._modes = np.ascontiguousarray(np.stack([grid.modes_out.T, grid.modes_in]))
        self._cases = list(cases)
        self._set_case_arrays()
        self.reset()

    # ------------------------------------------------------------------ setup and state
    def _set_case_arrays(self) -> None:
        cases = self._cases
        kin = [p.kinematics for p in cases]
        self.frequency = np.asarray([k.frequency for k in kin], dtype=float)
        self._omega = _column([2.0 * math.pi * k.frequency for k in kin])
        self._amplitude = _column([k.amplitude for k in kin])
        self._mean_angle = _column([k.mean_angle for k in kin])
        self._forward = _column([p.flight.forward_speed for p in cases])
        self._descent = _column([p.flight.descent_speed for p in cases])
        self.stiffness = np.asarray([p.vehicle.torsional_stiffness for p in cases], dtype=float)
        self.strips: StripConstants = strip_constants(
            self.grid,
            _column([p.flight.air_density for p in cases]),
            _column([p.aero.cl_max for p in cases]),
            _column([p.aero.cd_max for p in cases]),
        )
        st = self.strips
        # Packed, contiguous inputs of the kernels (layouts: flapwing_sim.core.kernel).
        self._case_data = np.ascontiguousarray(
            np.hstack([self._omega, self._amplitude, self._mean_angle, self._forward,
                       self._descent])
        )  # fmt: skip
        self._strip_data = np.ascontiguousarray(
            np.stack([np.broadcast_to(getattr(st, f), (len(cases), self._n))
                      for f in STRIP_FIELDS])
        )  # fmt: skip
        self._node_data = np.ascontiguousarray(
            np.stack([np.asarray(getattr(st, f), dtype=float) for f in NODE_FIELDS])
        )
        self._modal_omega = np.sqrt(self.stiffness[:, None] * self.grid.eigenvalues[None, :])
        self._modal_omega2 = np.ascontiguousarray(self._modal_omega**2)
        self._nominal = _column([cycle_period(p) / steps_per_cycle(p) for p in cases])
        self._resolved_h = b''
        self._set_resolved(self._nominal)
        self._cache: dict[tuple[bytes, bytes, bytes, int], FloatArray] = {}
        self._chunk_cache: dict[tuple[bytes, bytes, bytes, int], tuple[FloatArray, ...]] = {}

    def _set_resolved(self, h: FloatArray) -> None:
        """Mask of the modes the step h resolves (ETD); the others are quasi-static (BE)."""
        key = h.tobytes()
        if key != self._resolved_h:
            self._resolved = np.ascontiguousarray((self._modal_omega * h < ETD_LIMIT) * 1.0)
            self._resolved_h = key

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
        self._state = np.zeros((c, 2 * m))
        self._state[:, :m] = phi0 @ self.grid.modes_project.T
        self._slots = np.zeros((c, 3, m))
        self.time = np.zeros(c)
        self.phase = np.zeros(c)
        self._h1 = np.ones((c, 1))
        self._h2 = np.ones((c, 1))
        self._refresh()

    def _refresh(self) -> None:
        """Restart the force history at the current state and phase."""
        self._slots[...] = 0.0
        self._slot = 0
        forcing_kernel(
            self._state,
            np.ascontiguousarray(self.phase, dtype=float),
            self._case_data,
            self._strip_data,
            self._node_data,
            self._modes,
            self._slots[:, 0, :],
        )
        self._count = 1

    # ------------------------------------------------------------------------ stepping
    def _plan(self, h: FloatArray, h1: FloatArray, h2: FloatArray, count: int) -> FloatArray:
        """Coefficients for one step, shape (cases, 5, 2 modes).

        ``[c1, c2, d_newest, d_previous, d_oldest]`` with
        ``[eta, eta']+ = c1 [eta, eta'] + c2 [eta', eta] + sum_a d_a [g_a, g_a]``.
        """
        key = (h.tobytes(), h1.tobytes(), h2.tobytes(), count)
        cached = self._cache.get(key)
        if cached is not None:
            return cached
        if len(self._cache) > 12:
            self._cache.clear()
        plan = np.empty((self.n_cases, 5, 2 * self._m))
        plan_kernel(self._modal_omega, h[:, 0], h1[:, 0], h2[:, 0], count, ETD_LIMIT, plan)
        self._cache[key] = plan
        return plan

    def _chunk_coefficients(self, h: FloatArray) -> tuple[FloatArray, FloatArray]:
        """Coefficients (3, cases, 5, 2 modes) of a chunk of steps h from now, and omega h."""
        count = self._count
        self._set_resolved(h)
        key = (h.tobytes(), self._h1.tobytes(), self._h2.tobytes(), count)
        cached = self._chunk_cache.get(key)
        if cached is not None:
            return cached[0], cached[1]
        dtheta = np.ascontiguousarray((self._omega * h)[:, 0])
        coef = np.ascontiguousarray(
            np.stack([
                self._plan(h, self._h1, self._h2, count),
                self._plan(h, h, self._h1, min(count + 1, 3)),
                self._plan(h, h, h, min(count + 2, 3)),
            ])
        )  # fmt: skip
        self._chunk_cache = {key: (coef, dtheta)}
        return coef, dtheta

    def advance_cycles(self, spc: int, h: FloatArray, loop: CycleLoop, limit: int) -> None:
        """Advance every case by up to ``limit`` whole cycles of ``spc`` steps, compiled.

        Each cycle is followed by the settle test and the step guard in the kernel
        (:func:`flapwing_sim.core.kernel.cycles_kernel`); a case stops when ``loop`` says it
        is finished. The same steps as :meth:`advance` per cycle (the same numbers).
        Afterwards the cases may be at different times (each has its own ``time``/``phase``).

        Args:
            spc: Steps per cycle.
            h: Step size per case [s], shape (cases, 1).
            loop: Run control, progress and records (updated in place).
            limit: Largest number of cycles.
        """
        h = np.ascontiguousarray(np.asarray(h, dtype=float).reshape(-1, 1))
        first, dtheta = self._chunk_coefficients(h)
        steady = self._plan(h, h, h, 3)
        steady3 = np.ascontiguousarray(np.stack([steady, steady, steady]))
        slot = np.full(self.n_cases, self._slot, dtype=np.int64)
        theta0 = np.array(self.phase, dtype=float)
        time0 = np.array(self.time, dtype=float)
        cycles_kernel(
            limit, spc, loop.ictrl, loop.fctrl, loop.count, loop.streak, loop.prev, loop.status,
            slot, self._state, self._slots, first, steady3, theta0, time0, dtheta,
            np.ascontiguousarray(h[:, 0]), self._case_data, self._strip_data, self._node_data,
            self._modes, self._modal_omega2, self._resolved, loop.sub_rows, loop.basis,
            loop.band_cos, loop.band_sin, loop.keep_all, loop.full, loop.with_aoa,
            loop.rec_state, loop.rec_force, loop.rec_phase, loop.rec_time, loop.flap,
            loop.fields, loop.loads, loop.flags,
        )  # fmt: skip
        if np.any(slot != slot[0]):
            # one newest slot for all cases: rotate each ring (cyclic order kept), slot[c] to 0
            ring = (np.arange(3)[None, :] + slot[:, None]) % 3
            self._slots = np.ascontiguousarray(
                np.take_along_axis(self._slots, ring[:, :, None], axis=1)
            )
            slot[:] = 0
        self._slot = int(slot[0])
        if np.any(loop.count > 0):
            self._count = 3 if spc >= 2 else min(self._count + spc, 3)
            self._h1 = h
            self._h2 = h
        self.phase = theta0
        self.time = time0

    def advance(
        self,
        steps: int,
        h: FloatArray,
        record: StateRecord | None = None,
        phase_skew: float = 0.0,
    ) -> None:
        """Advance every case by ``steps`` steps of its own size.

        Args:
            steps: Number of steps (>= 0).
            h: Step size per case [s], shape (cases, 1) (or (cases,)).
            record: If given, the state before each step is appended to it.
            phase_skew: Extra flap phase per step [rad]: the phase advances by omega h +
                phase_skew while the flap rates keep omega (a measured phase followed without
                jumps, and without restarting the force history as :meth:`set_phase` does).
        """
        if steps <= 0:
            return
        h = np.ascontiguousarray(np.asarray(h, dtype=float).reshape(-1, 1))
        theta0 = self.phase
        count = self._count
        coef, dtheta = self._chunk_coefficients(h)
        if phase_skew:
            dtheta = dtheta + phase_skew
        if record is not None:
            r0 = record.size
            k = np.arange(1, steps + 1, dtype=float).reshape(-1, 1)
            record.phase[r0] = theta0
            record.phase[r0 + 1 : r0 + steps] = theta0[None, :] + k[:-1] * dtheta[None, :]
            record.time[r0 : r0 + steps] = self.time[None, :] + k * h[:, 0] - h[:, 0]
            rec_state = record.state[r0 : r0 + steps]
            rec_force = record.force[r0 : r0 + steps]
            record.size = r0 + steps
        else:
            rec_state = _EMPTY3
            rec_force = _EMPTY3
        self._slot = advance_kernel(
            steps,
            self._slot,
            self._state,
            self._slots,
            coef,
            theta0,
            dtheta,
            self._case_data,
            self._strip_data,
            self._node_data,
            self._modes,
            rec_state,
            rec_force,
        )
        self._count = min(count + steps, 3)
        self.phase = theta0 + steps * dtheta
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
        """Evaluate all outputs for stacked states (compiled, :func:`outputs_kernel`).

        Unresolved modes follow their quasi-static response g/Omega^2: their acceleration is
        ~(omega/Omega)^2 smaller than the rest, while g - Omega^2 eta would only amplify the
        backward-Euler lag by Omega^2 (an O(h) error). So only resolved modes contribute to
        the twist acceleration.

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
        state = np.asarray(state, dtype=float)
        lead = state.shape[:-1]
        count = lead[-1] if lead else 1
        rows = math.prod(lead)
        if cases is None:
            if count != self.n_cases:
                msg = f'outputs: {count} cases in the state arrays, expected {self.n_cases}'
                raise ParameterError(msg)
            row_case = np.arange(rows) % count if count > 1 else np.zeros(rows, dtype=np.intp)
        else:
            idx = np.asarray(cases, dtype=np.intp)
            if idx.size != count:
                msg = f'outputs: {count} cases in the state arrays, {idx.size} case indices'
                raise ParameterError(msg)
            row_case = np.tile(idx, rows // max(count, 1))
        flap = np.empty((rows, 3))
        fields = np.empty((rows, 4, n))
        loads = np.empty((rows, 5))
        outputs_kernel(
            np.ascontiguousarray(state.reshape(rows, 2 * m)),
            np.ascontiguousarray(np.asarray(force, dtype=float).reshape(rows, m)),
            np.ascontiguousarray(np.asarray(phase, dtype=float).reshape(rows)),
            row_case,
            self._case_data,
            self._strip_data,
            self._node_data,
            self._modes,
            self._modal_omega2,
            self._resolved,
            with_aoa,
            flap,
            fields,
            loads,
        )
        field = fields.reshape(*lead, 4, n)
        fl = flap.reshape(*lead, 3)
        ld = loads.reshape(*lead, 5)
        return SolverOutputs(
            time=np.array(time, dtype=float),
            phase=np.array(phase, dtype=float),
            flap_angle=fl[..., 0],
            flap_rate=fl[..., 1],
            flap_acceleration=fl[..., 2],
            twist=field[..., 0, :],
            twist_rate=field[..., 1, :],
            twist_acceleration=field[..., 2, :],
            angle_of_attack=field[..., 3, :] if with_aoa else np.empty((0,)),
            loads=WingLoads(*(ld[..., i] for i in range(5))),
        )

    def current_state(self) -> tuple[FloatArray, FloatArray]:
        """Copies of the modal state (cases, 2 modes) and modal force (cases, modes)."""
        return self._state.copy(), self._slots[:, self._slot, :].copy()

    def sample(self, with_aoa: bool = True) -> SolverOutputs:
        """Outputs of all cases at the current state, arrays lead with (cases,)."""
        state, force = self.current_state()
        return self.outputs(state, force, self.phase.copy(), self.time.copy(), with_aoa)

    def finite(self) -> NDArray[np.bool_]:
        """Per-case flag: state finite (False means the case diverged)."""
        return np.asarray(
            np.isfinite(self._state).all(axis=1) & np.isfinite(self._slots).all(axis=(1, 2))
        )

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
        self._state = np.ascontiguousarray(self._state[idx])
        self._slots = np.ascontiguousarray(self._slots[idx])
        self.time = self.time[idx]
        self.phase = self.phase[idx]
        self._h1 = self._h1[idx]
        self._h2 = self._h2[idx]
        self._set_case_arrays()
