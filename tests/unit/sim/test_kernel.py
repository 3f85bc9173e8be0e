"""The compiled kernel: same arithmetic as the readable strip functions, cached on disk."""

from __future__ import annotations

import os

import numpy as np
import pytest

from flapwing_sim.core import ModelParams, WingSimulation, kernel, run, run_batch, warmup
from flapwing_sim.core.aero import angle_of_attack, relative_wind, wind_speed
from flapwing_sim.core.kinematics import harmonic_flap, normal_inflow
from flapwing_sim.core.loads import (
    aero_section_forces,
    inertial_section_forces,
    twisting_moment,
    wing_loads,
)
from flapwing_sim.core.solver import TorsionSolver

P = ModelParams().with_values({'vehicle.torsional_stiffness': 0.05})
CASES = [
    P,
    P.with_values({'kinematics.frequency': 8.0, 'flight.forward_speed': 0.0}),
    P.with_values({'flight.descent_speed': 0.7, 'vehicle.torsional_stiffness': 0.2,
                   'aero.cl_max': 0.9, 'flight.air_density': 2.0}),
]  # fmt: skip


def _random_states(solver: TorsionSolver, rows: int, seed: int = 3):
    rng = np.random.default_rng(seed)
    c, m = solver.n_cases, solver.modes
    state = rng.normal(scale=0.3, size=(rows, c, 2 * m))
    state[..., m:] *= 40.0  # rates
    force = rng.normal(scale=50.0, size=(rows, c, m))
    phase = rng.uniform(0.0, 20.0, size=(rows, c))
    return state, force, phase


def test_outputs_kernel_equals_the_strip_functions():
    solver = TorsionSolver(CASES)
    solver.advance(3, solver.nominal_step())
    state, force, phase = _random_states(solver, 5)
    outs = solver.outputs(state, force, phase, np.zeros_like(phase), with_aoa=True)
    # the same quantities from the vectorised functions of aero/kinematics/loads
    grid, st = solver.grid, solver.strips
    m = solver.modes
    mo_t = grid.modes_out.T
    phi = state[..., :m] @ mo_t
    rate = state[..., m:] @ mo_t
    omega = np.asarray([[2 * np.pi * p.kinematics.frequency] for p in CASES])
    amp = np.asarray([[p.kinematics.amplitude] for p in CASES])
    mean = np.asarray([[p.kinematics.mean_angle] for p in CASES])
    fwd = np.asarray([[p.flight.forward_speed] for p in CASES])
    desc = np.asarray([[p.flight.descent_speed] for p in CASES])
    flap = harmonic_flap(phase[..., None], omega, amp, mean)
    inflow = normal_inflow(st.y, flap.angle, flap.rate, desc)
    sp, cp = np.sin(phi), np.cos(phi)
    pitch = st.x_cg * rate
    normal, tangential = relative_wind(sp, cp, inflow, fwd, pitch)
    speed = wind_speed(normal, tangential)
    omega2 = solver.stiffness[:, None] * grid.eigenvalues[None, :]
    resolved = (np.sqrt(omega2) * solver.nominal_step() < 2.0) * 1.0
    acc = ((force - omega2 * state[..., :m]) * resolved) @ mo_t
    ta, na = aero_section_forces(sp, cp, normal, tangential, speed, inflow, pitch, fwd, st)
    ti, ni = inertial_section_forces(sp, cp, rate, acc, st.first_moment)
    loads = wing_loads(ta, na, ti, ni, flap.angle[..., 0], flap.rate[..., 0],
                       flap.acceleration[..., 0], st)  # fmt: skip
    np.testing.assert_allclose(outs.twist, phi, rtol=1e-12, atol=1e-14)
    np.testing.assert_allclose(outs.twist_acceleration, acc, rtol=1e-10, atol=1e-9)
    np.testing.assert_allclose(outs.angle_of_attack, angle_of_attack(normal, tangential),
                               rtol=1e-12, atol=1e-14)  # fmt: skip
    for name in ('thrust', 'thrust_inertial', 'lift', 'hinge_moment', 'power'):
        expect = getattr(loads, name)
        got = getattr(outs.loads, name)
        np.testing.assert_allclose(got, expect, rtol=1e-10, atol=1e-12 * np.abs(expect).max())
    # and the modal forcing of the step kernel is the twisting moment projected
    tau = twisting_moment(cp, normal, tangential, speed, st.inertial_drive * flap.acceleration,
                          st.arm_lift, st.arm_drag)  # fmt: skip
    g = np.empty((len(CASES), m))
    kernel.forcing_kernel(
        np.ascontiguousarray(state[0]), np.ascontiguousarray(phase[0]), solver._case_data,
        solver._strip_data, solver._node_data, solver._modes, g,
    )  # fmt: skip
    np.testing.assert_allclose(g, tau[0] @ grid.modes_in.T, rtol=1e-10, atol=1e-12)


def _plan(omega: np.ndarray, h: float, h1: float, h2: float, count: int) -> np.ndarray:
    from flapwing_sim.core.solver import ETD_LIMIT

    cases = omega.shape[0]
    out = np.empty((cases, 5, 2 * omega.shape[1]))
    steps = [np.full(cases, v) for v in (h, h1, h2)]
    kernel.plan_kernel(omega, *steps, count, ETD_LIMIT, out)
    return out


def test_step_coefficients_propagate_a_resolved_mode_exactly():
    """ETD modes: one step equals the exact solution of eta'' + W^2 eta = g(t).

    g(t) is a quadratic through three past values, so the quadratic fit (count 3) reproduces
    it exactly and the step must too; x = W h spans the Taylor branch (< 0.1) and the closed
    forms up to ETD_LIMIT.
    """
    h, h1, h2 = 1.0e-3, 0.8e-3, 1.3e-3
    omega = np.array([[30.0, 500.0, 1900.0]])  # x = 0.03, 0.5, 1.9
    plan = _plan(omega, h, h1, h2, 3)[0]
    m = omega.shape[1]
    a0, a1, a2 = 2.0, -300.0, 4.0e5  # g(s) = a0 + a1 s + a2 s^2, s from the step start [s]
    g = [a0 + a1 * s + a2 * s * s for s in (0.0, -h1, -(h1 + h2))]
    eta, rate = 0.01, -0.7
    for j, w in enumerate(omega[0]):
        # exact: particular solution of a quadratic force plus the free motion
        def particular(s: float, w: float = w) -> tuple[float, float]:
            q2 = a2 / w**2
            q1 = a1 / w**2
            q0 = (a0 - 2.0 * q2) / w**2
            return q0 + q1 * s + q2 * s * s, q1 + 2.0 * q2 * s

        p0, v0 = particular(0.0)
        ph, vh = particular(h)
        x = w * h
        free_eta = (eta - p0) * np.cos(x) + (rate - v0) / w * np.sin(x)
        free_rate = -(eta - p0) * w * np.sin(x) + (rate - v0) * np.cos(x)
        new_eta = (
            plan[0, j] * eta + plan[1, j] * rate + sum(plan[2 + a, j] * g[a] for a in range(3))
        )
        new_rate = (
            plan[0, m + j] * rate
            + plan[1, m + j] * eta
            + sum(plan[2 + a, m + j] * g[a] for a in range(3))
        )
        # tolerance: rounding of O(1) terms and the < 1e-13 Taylor truncation
        assert new_eta == pytest.approx(free_eta + ph, rel=1e-10, abs=1e-14)
        assert new_rate == pytest.approx(free_rate + vh, rel=1e-10, abs=1e-11)


def test_step_coefficients_of_an_unresolved_mode_are_backward_euler():
    """Unresolved modes (x >= ETD_LIMIT) step by backward Euler.

    (1 + x^2) eta+ = eta + h rate + h^2 g(h) and rate+ = (eta+ - eta) / h.
    """
    h = 1.0e-3
    omega = np.array([[5000.0]])  # x = 5
    plan = _plan(omega, h, h, h, 1)[0]  # constant force fit: g(h) = g0
    eta, rate, g0 = 0.02, 1.5, 80.0
    new_eta = plan[0, 0] * eta + plan[1, 0] * rate + plan[2, 0] * g0
    new_rate = plan[0, 1] * rate + plan[1, 1] * eta + plan[2, 1] * g0
    expected = (eta + h * rate + h * h * g0) / (1.0 + 25.0)
    assert new_eta == pytest.approx(expected, rel=1e-12)
    assert new_rate == pytest.approx((expected - eta) / h, rel=1e-9)
    # older force values carry no weight with a constant fit
    assert np.all(plan[3:] == 0.0)


def test_outputs_evaluated_while_stepping_equal_those_of_the_recorded_states():
    """run() evaluates each row's outputs inside the step that reaches it (fused with the force).

    The same states advanced one cycle at a time and evaluated afterwards by outputs_kernel
    must give the same numbers bit for bit, across cycle boundaries and kernel calls (run()
    takes up to 64 cycles per call; 70 cycles span two).
    """
    from flapwing_sim.core.solver import StateRecord, steps_per_cycle

    params = CASES[1].with_values({'flight.descent_speed': 0.4})
    cycles = 70
    result = run(params, cycles=cycles, with_aoa=True)
    solver = TorsionSolver([params])
    spc = steps_per_cycle(params)
    h = solver.nominal_step()
    record = StateRecord(spc * cycles, 1, solver.modes)
    for _ in range(cycles):
        solver.advance(spc, h, record)
    outs = solver.outputs(record.state, record.force, record.phase, record.time, True)
    assert np.array_equal(result.twist, outs.twist[:, 0])
    assert np.array_equal(result.twist_rate, outs.twist_rate[:, 0])
    assert np.array_equal(result.angle_of_attack, outs.angle_of_attack[:, 0])
    assert np.array_equal(result.flap_rate, outs.flap_rate[:, 0])
    for name in ('thrust', 'thrust_inertial', 'lift', 'hinge_moment', 'power'):
        assert np.array_equal(getattr(result, name), getattr(outs.loads, name)[:, 0]), name


def test_batch_equals_single_through_the_kernel():
    batch = run_batch(CASES, cycles=4)
    for case, res in zip(CASES, batch, strict=True):
        single = run(case, cycles=4, with_aoa=False)
        assert res.metrics.mean_thrust == pytest.approx(single.final.mean_thrust, rel=1e-12)
        np.testing.assert_allclose(res.waveform.thrust, single.thrust[single.cycle_rows(-1)],
                                   rtol=1e-12, atol=1e-14)  # fmt: skip


def test_advance_many_equals_repeated_advance():
    dt = 1.0 / (64 * P.kinematics.frequency)
    one, many = WingSimulation(P), WingSimulation(P)
    singles = [one.advance(dt) for _ in range(200)]
    batched = many.advance_many(dt, 50) + many.advance_many(dt, 150)
    assert len(batched) == len(singles)
    for a, b in zip(singles, batched, strict=True):
        assert b.time == pytest.approx(a.time, rel=1e-12)
        assert b.thrust == pytest.approx(a.thrust, rel=1e-9, abs=1e-12)
        np.testing.assert_allclose(b.twist, a.twist, rtol=1e-9, atol=1e-13)
        assert (a.completed_cycle is None) == (b.completed_cycle is None)
    assert [c.mean_thrust for c in one.pop_cycles()] == pytest.approx(
        [c.mean_thrust for c in many.pop_cycles()], rel=1e-9
    )
    with pytest.raises(ValueError, match='count'):
        many.advance_many(dt, 0)


def test_sincos_is_within_two_ulp_of_libm():
    # The strip loop's own sin/cos (kernel._sincos): one Cody-Waite reduction to |r| <= pi/4
    # and Taylor polynomials exact to rounding there, so at most 2 ulp from libm anywhere in
    # the reduced range (measured over 1e6 points: 2.0 ulp worst, ~75 % bit-identical).
    rng = np.random.default_rng(11)
    near = (np.arange(-400, 400) * np.pi / 2)[:, None] + np.array([0.0, 1e-9, -1e-6, 0.3])
    tiny = [0.0, 5e-324, 1e-300]
    xs = np.concatenate([rng.uniform(-1.0, 1.0, 2000), rng.uniform(-60.0, 60.0, 2000),
                         rng.uniform(-1e5, 1e5, 1000), near.ravel(), tiny])  # fmt: skip
    got = np.array([kernel._sincos(float(x)) for x in xs])
    for column, ref in ((0, np.sin(xs)), (1, np.cos(xs))):
        ulps = np.abs(got[:, column] - ref) / np.spacing(np.abs(ref))
        assert ulps.max() <= 2.0, (column, xs[np.argmax(ulps)], ulps.max())
    # beyond 1e5 rad (16,000 turns of twist: a diverging state) and for non-finite values
    # the result is NaN, so the run reports the divergence instead of a number
    for x in (1.5e5, -1e300, np.inf, -np.inf, np.nan):
        assert all(np.isnan(kernel._sincos(x))), x


def test_cache_lives_in_the_user_cache_dir():
    # numba reads NUMBA_CACHE_DIR at import; the kernel module sets it before importing numba.
    assert os.environ['NUMBA_CACHE_DIR'] == str(kernel.CACHE_DIR)
    warmup.warm()
    kernels = (kernel.advance_kernel, kernel.outputs_kernel, kernel.forcing_kernel,
               kernel.cycles_kernel)  # fmt: skip
    for fn in kernels:
        assert fn.stats.cache_hits or fn.stats.cache_misses  # caching is on for each kernel
    cached = list(kernel.CACHE_DIR.rglob('*.nbi'))
    assert cached, f'no numba index files under {kernel.CACHE_DIR}'
