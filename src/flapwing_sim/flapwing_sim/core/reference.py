"""Straightforward reference solver: method of lines with scipy ``solve_ivp``, one case at a time.

The same semi-discrete equations as :mod:`flapwing_sim.core.solver` (any span grid of
:mod:`flapwing_sim.core.span`, by default uniform finite differences), the same physics
functions (:mod:`~flapwing_sim.core.kinematics`, :mod:`~flapwing_sim.core.aero`,
:mod:`~flapwing_sim.core.loads`) and the same cycle metrics, integrated in nodal coordinates
with an explicit Runge-Kutta method (RK45 by default). It is the baseline of
``benchmarks/model_speed.py`` and an independent check of the fast solver's time integration
in the tests. Time is physical time; the flap phase is 2 pi f t.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from flapwing_sim.core.aero import relative_wind, wind_speed
from flapwing_sim.core.kinematics import harmonic_flap, normal_inflow
from flapwing_sim.core.loads import (
    WingLoads,
    aero_section_forces,
    inertial_section_forces,
    strip_constants,
    twisting_moment,
    wing_loads,
)
from flapwing_sim.core.metrics import (
    CycleMetrics,
    SettleTracker,
    cycle_arrays,
    metrics_from_arrays,
    settle_quantities,
)
from flapwing_sim.core.params import ModelParams
from flapwing_sim.core.solver import cycle_period
from flapwing_sim.core.span import SpanGrid, build_span
from flapwing_sim.errors import SolverError

__all__ = ['MolResult', 'MolSystem', 'solve_mol']

FloatArray = NDArray[np.float64]


class MolSystem:
    """Nodal first-order system y = [phi_1..phi_{N-1}, phi_t 1..N-1] of one case.

    Args:
        params: Case parameters.
        grid: Span grid (default: uniform grid with ``numerics.span_nodes`` nodes).
    """

    def __init__(self, params: ModelParams, grid: SpanGrid | None = None) -> None:
        self.params = params
        self.grid = grid or build_span(params.vehicle, params.numerics.span_nodes, 'uniform')
        g = self.grid
        self.strips = strip_constants(g, params.flight.air_density, params.aero.cl_max,
                                      params.aero.cd_max)  # fmt: skip
        self.n = g.nodes
        self.mass = g.weights[1:] * g.inertia_per_span[1:]
        self.stiffness = params.vehicle.torsional_stiffness * g.stiffness_unit
        k = params.kinematics
        self.omega = 2.0 * math.pi * k.frequency
        self.amplitude = k.amplitude
        self.mean_angle = k.mean_angle
        self.forward = params.flight.forward_speed
        self.descent = params.flight.descent_speed
        self.nfev = 0

    def initial_state(self) -> FloatArray:
        """phi(y, 0) = (2y/b) phi_max, phi_t = 0."""
        tip = math.radians(self.params.kinematics.initial_tip_twist_deg)
        phi = tip * self.grid.y[1:] / self.grid.half_span
        return np.concatenate([phi, np.zeros_like(phi)])

    def _strip_state(self, t: FloatArray | float, y: FloatArray) -> tuple[FloatArray, ...]:
        """Strip quantities at times t (shape (...)) and states y (shape (..., 2(N-1)))."""
        n = self.n
        lead = y.shape[:-1]
        phi = np.zeros((*lead, n))
        rate = np.zeros((*lead, n))
        phi[..., 1:] = y[..., : n - 1]
        rate[..., 1:] = y[..., n - 1 :]
        theta = np.asarray(self.omega * np.asarray(t, dtype=float))[..., None]
        flap = harmonic_flap(theta, self.omega, self.amplitude, self.mean_angle)
        sp = np.sin(phi)
        cp = np.cos(phi)
        inflow = normal_inflow(self.grid.y, flap.angle, flap.rate, self.descent)
        pitch = self.grid.x_cg * rate
        normal, tangential = relative_wind(sp, cp, inflow, self.forward, pitch)
        speed = wind_speed(normal, tangential)
        drive = self.strips.inertial_drive * flap.acceleration
        tau = twisting_moment(
            cp, normal, tangential, speed, drive, self.strips.arm_lift, self.strips.arm_drag
        )
        acc = np.zeros((*lead, n))
        acc[..., 1:] = (
            self.grid.weights[1:] * tau[..., 1:] - phi[..., 1:] @ self.stiffness.T
        ) / self.mass
        return (phi, rate, acc, sp, cp, inflow, pitch, normal, tangential, speed,
                flap.angle[..., 0], flap.rate[..., 0], flap.acceleration[..., 0])  # fmt: skip

    def rhs(self, t: float, y: FloatArray) -> FloatArray:
        """d/dt of the nodal state (the method-of-lines right-hand side)."""
        self.nfev += 1
        _, rate, acc, *_ = self._strip_state(t, y)
        return np.concatenate([rate[1:], acc[1:]])

    def loads(self, t: FloatArray, y: FloatArray) -> tuple[WingLoads, FloatArray]:
        """Vehicle-total loads and nodal twist at times t (S,) and states y (S, 2(N-1))."""
        phi, rate, acc, sp, cp, inflow, pitch, normal, tangential, speed, ga, gr, gacc = (
            self._strip_state(t, y)
        )
        ta, na = aero_section_forces(
            sp, cp, normal, tangential, speed, inflow, pitch, self.forward, self.strips
        )
        ti, ni = inertial_section_forces(sp, cp, rate, acc, self.strips.first_moment)
        return wing_loads(ta, na, ti, ni, ga, gr, gacc, self.strips), phi


@dataclass(frozen=True, eq=False)
class MolResult:
    """Result of :func:`solve_mol`.

    Attributes:
        cycles: Metrics of each cycle.
        settled: Settle test passed at the last cycle.
        nfev: Right-hand-side evaluations.
    """

    cycles: tuple[CycleMetrics, ...]
    settled: bool
    nfev: int

    @property
    def final(self) -> CycleMetrics:
        """Metrics of the last cycle."""
        return self.cycles[-1]


def solve_mol(
    params: ModelParams,
    *,
    cycles: int | None = None,
    grid: SpanGrid | None = None,
    method: str = 'RK45',
    rtol: float = 1e-3,
    atol: float = 1e-6,
    samples_per_cycle: int = 32,
    on_cycle: Callable[[CycleMetrics], None] | None = None,
) -> MolResult:
    """Integrate one case cycle by cycle with ``solve_ivp`` until settled (or ``cycles``).

    Args:
        params: Case parameters (run control from ``numerics``).
        cycles: Fixed number of cycles, or None to stop when settled / at max_cycles.
        grid: Span grid (default: uniform, ``numerics.span_nodes`` nodes).
        method: solve_ivp method.
        rtol: Relative tolerance.
        atol: Absolute tolerance [rad, rad/s].
        samples_per_cycle: Output samples per cycle for the metrics.
        on_cycle: Called with each cycle's metrics.

    Returns:
        Per-cycle metrics and integrator statistics.

    Raises:
        SolverError: solve_ivp failed.
    """
    from scipy.integrate import solve_ivp  # lazy: only the reference solver needs scipy

    system = MolSystem(params, grid)
    mid_row = system.grid.mid_row
    period = cycle_period(params)
    num = params.numerics
    tracker = SettleTracker(1, num.settle_tolerance, num.settle_cycles, num.min_cycles)
    s = samples_per_cycle
    y = system.initial_state()
    out: list[CycleMetrics] = []
    settled = False
    k = 0
    while True:
        t0 = k * period
        t_eval = t0 + period * np.arange(s + 1) / s
        sol = solve_ivp(system.rhs, (t0, t0 + period), y, method=method, t_eval=t_eval,
                        rtol=rtol, atol=atol)  # fmt: skip
        if not sol.success:
            msg = f'solve_ivp failed in cycle {k}: {sol.message}'
            raise SolverError(msg)
        loads, twist = system.loads(sol.t[:s], sol.y[:, :s].T)
        flap = harmonic_flap(system.omega * sol.t[:s], system.omega, system.amplitude,
                             system.mean_angle)  # fmt: skip
        phase = (2.0 * math.pi * (k + np.arange(s) / s))[None, :]
        arrays = cycle_arrays(
            phase,
            np.asarray(flap.angle, dtype=float)[None, :],
            loads.thrust[None, :],
            loads.thrust_inertial[None, :],
            loads.lift[None, :],
            loads.power[None, :],
            loads.hinge_moment[None, :],
            twist[None, :, -1],
            (twist @ mid_row)[None, :],
            uniform=True,
        )
        fingerprint = settle_quantities(
            None, loads.thrust[None, :], loads.power[None, :], twist[None, :, -1]
        )
        settled = bool(tracker.update(fingerprint)[0])
        metrics = metrics_from_arrays(
            arrays,
            0,
            cycle_index=k,
            start_time=t0,
            end_time=t0 + period,
            frequency=params.kinematics.frequency,
            samples=s,
            params=params,
            settled=settled,
        )
        out.append(metrics)
        if on_cycle is not None:
            on_cycle(metrics)
        y = sol.y[:, -1]
        k += 1
        if cycles is not None:
            if k >= cycles:
                break
        elif settled or k >= num.max_cycles:
            break
    return MolResult(cycles=tuple(out), settled=settled, nfev=system.nfev)
