"""The estimator node in-process: reports with the shift recovered, parameters, steps, trim, push.

A probe node publishes synthetic ``sim/wrench``, ``rig/wrench`` and ``rig/flap_state`` streams
with epoch stamps (the bench delayed by a known shift), a few dozen samples at a time, spinning
in between so the reliable queues (depth 256) never overflow, and ``rig/motor_command``
set-points whose changes end the estimator's steps.
"""

from __future__ import annotations

import itertools
import math
import time
from collections.abc import Callable
from typing import Any

import numpy as np
import pytest
import rclpy
from diagnostic_msgs.msg import DiagnosticArray
from flapwing_msgs.msg import FlapState, MotorCommand, ValidationReport
from geometry_msgs.msg import WrenchStamped
from rclpy.parameter import Parameter

from flapwing_sim import conversions as conv
from flapwing_sim.core.params import ModelParams
from flapwing_sim.core.trim import model_simulator
from flapwing_sim.errors import ParameterError
from flapwing_sim.nodes.estimator import EstimatorNode
from flapwing_sim.ros_common import cycle_qos, sample_qos
from support import spin_until

NS = '/est_test'
F = 5.0  # flapping frequency [Hz]
SPC = 64  # samples per cycle
DT = 1.0 / (F * SPC)  # sample period [s]
T0_NS = 1_700_000_000 * 1_000_000_000  # epoch stamps: float seconds would lose ~0.2 µs
GJ = 0.0025  # reference GJ [N m^2], Table 1

Loads = Callable[[np.ndarray], tuple[np.ndarray, np.ndarray]]


def analytic(theta: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Thrust dominated by 2f and lift by f, like the model's (paper Figs. 16-17) [N]."""
    return 0.4 + 0.5 * np.sin(2 * theta + 0.3), 2.0 * np.sin(theta) + 0.3 * np.sin(3 * theta)


def offset_by(offset: float) -> Loads:
    def loads(theta: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        thrust, lift = analytic(theta)
        return thrust + offset, lift + offset

    return loads


class Bench:
    """Publishes simulated and delayed measured loads plus the flap state, chunk by chunk."""

    def __init__(self, ctx: Any, executor: Any, *, delay: float, sim: Loads, rig: Loads) -> None:
        self.node = rclpy.create_node('bench_probe', namespace=NS, context=ctx)
        executor.add_node(self.node)
        qos = sample_qos()
        self.pub_sim = self.node.create_publisher(WrenchStamped, 'sim/wrench', qos)
        self.pub_rig = self.node.create_publisher(WrenchStamped, 'rig/wrench', qos)
        self.pub_flap = self.node.create_publisher(FlapState, 'rig/flap_state', qos)
        self.pub_cmd = self.node.create_publisher(MotorCommand, 'rig/motor_command', cycle_qos())
        self.reports: list[ValidationReport] = []
        self.diagnostics: list[DiagnosticArray] = []
        self.node.create_subscription(
            ValidationReport, 'estimator/report', self.reports.append, cycle_qos()
        )
        self.node.create_subscription(DiagnosticArray, '/diagnostics', self.diagnostics.append, 10)
        self.executor = executor
        self.delay = delay
        self.sim, self.rig = sim, rig
        self.k = 0
        self.theta = 0.0  # flap phase of sample k [rad]
        self.frequency: Callable[[float], float] = lambda _t: F
        self.commands = 0

    def command(self, mode: int, value: float) -> None:
        """A set-point stamped at the next sample's time (re-sent twice, like a refresh)."""
        m = MotorCommand(mode=mode, value=float(value))
        conv.ns_to_time(T0_NS + round(self.k * DT * 1e9), m.header.stamp)
        for _ in range(2):
            self.pub_cmd.publish(m)
        self.commands += 1

    def wrench(self, t_ns: int, thrust: float, lift: float) -> WrenchStamped:
        m = WrenchStamped()
        conv.ns_to_time(t_ns, m.header.stamp)
        m.header.frame_id = 'base_link'
        m.wrench.force.x, m.wrench.force.z = float(thrust), float(lift)
        return m

    def publish(self, n: int, estimator: EstimatorNode) -> None:
        """Publish the next ``n`` samples of each stream and spin until the estimator has them."""
        k = self.k + np.arange(n)
        t = k * DT
        f = np.array([self.frequency(float(ti)) for ti in t])
        theta = self.theta + 2 * np.pi * np.concatenate([[0.0], np.cumsum(f[:-1] * DT)])
        self.theta = float(theta[-1] + 2 * np.pi * f[-1] * DT)
        sim_x, sim_z = self.sim(theta)
        rig_x, rig_z = self.rig(theta - 2 * np.pi * f * self.delay)
        for i in range(n):
            t_ns = T0_NS + round(t[i] * 1e9)
            self.pub_sim.publish(self.wrench(t_ns, sim_x[i], sim_z[i]))
            self.pub_rig.publish(self.wrench(t_ns, rig_x[i], rig_z[i]))
            fs = FlapState()
            conv.ns_to_time(t_ns, fs.header.stamp)
            fs.flap_phase = float(theta[i] % (2 * np.pi))
            fs.frequency = float(f[i])
            fs.flap_angle = 0.5 * math.sin(theta[i])
            self.pub_flap.publish(fs)
        self.k += n
        want = self.k
        got = spin_until(
            self.executor,
            lambda: (
                estimator._stats['rig/wrench'].count >= want
                and estimator._stats['sim/wrench'].count >= want
            ),
            timeout=10.0,
        )
        assert got, 'estimator did not receive the published samples'


def make_estimator(ctx: Any, executor: Any, **values: Any) -> EstimatorNode:
    node = EstimatorNode(
        namespace=NS,
        context=ctx,
        parameter_overrides=[Parameter(k, value=v) for k, v in values.items()],
    )
    executor.add_node(node)
    return node


def test_reports_recover_the_shift(ros_context: Any, executor: Any) -> None:
    delay = 1.7 * DT
    est = make_estimator(
        ros_context, executor, window_cycles=2, trim_enabled=False, diagnostics_period=0.2
    )
    bench = Bench(
        ros_context,
        executor,
        delay=delay,
        sim=analytic,
        rig=offset_by(0.05),  # bench offset 0.05 N on both channels
    )
    for _ in range(12):  # 12 x 48 samples = 9 cycles: at least 3 windows of 2 cycles
        bench.publish(48, est)
    assert spin_until(executor, lambda: len(bench.reports) >= 3, timeout=5.0)
    for r in bench.reports:
        assert r.status == 'trim off', r.status
        # Issue 6 target: the shift within 1 % of a sample period (64 samples/cycle).
        assert r.time_shift == pytest.approx(delay, abs=0.01 * DT)
        assert r.cycles == 2
        assert r.frequency == pytest.approx(F)
        # Offset 0.05 N on both channels; linear-interpolation error adds < 2 mN (core tests).
        assert r.thrust_rmse == pytest.approx(0.05, abs=2e-3)
        assert r.lift_rmse == pytest.approx(0.05, abs=2e-3)
        assert r.mean_thrust_measured - r.mean_thrust_simulated == pytest.approx(0.05, abs=1e-3)
        assert r.thrust_correlation > 0.999
        assert math.isnan(r.trimmed_forward_speed)  # trim off
        span = conv.time_to_ns(r.window_end) - conv.time_to_ns(r.window_start)
        assert span * 1e-9 == pytest.approx(2 / F, abs=DT)
        assert conv.time_to_ns(r.header.stamp) == conv.time_to_ns(r.window_end)
    starts = [conv.time_to_ns(r.window_start) for r in bench.reports]
    assert all(b > a for a, b in itertools.pairwise(starts))
    assert spin_until(
        executor,
        lambda: any(
            s.name.endswith('estimator: comparison') for d in bench.diagnostics for s in d.status
        ),
        timeout=3.0,
    )


@pytest.mark.parametrize(
    ('name', 'value', 'match'),
    [
        ('window_cycles', 0, 'window_cycles'),
        ('frequency_source', 'tachometer', 'frequency_source'),
        ('fixed_shift', 5.0, 'fixed_shift'),
        ('params_file', '/nonexistent/model.yaml', 'params_file'),
    ],
)
def test_invalid_parameters_refuse_to_start(
    ros_context: Any, name: str, value: Any, match: str
) -> None:
    with pytest.raises(ParameterError, match=match):
        EstimatorNode(
            namespace=NS, context=ros_context, parameter_overrides=[Parameter(name, value=value)]
        )


def test_live_parameter_changes_are_validated(ros_context: Any, executor: Any) -> None:
    est = make_estimator(ros_context, executor, trim_enabled=False)
    (bad,) = est.set_parameters([Parameter('window_cycles', value=-3)])
    assert not bad.successful
    (ro,) = est.set_parameters([Parameter('buffer_samples', value=1024)])
    assert not ro.successful
    assert est.config.window_cycles == 10
    (ok,) = est.set_parameters([Parameter('window_cycles', value=4)])
    assert ok.successful
    assert est.config.window_cycles == 4
    assert est.comparator.window_cycles == 4


FREQUENCY_MODE, STOP_MODE = 2, 0  # flapwing_msgs/MotorCommand


@pytest.mark.slow  # a few s: one joint identification in the worker process
def test_steps_cut_at_setpoint_changes_and_status_words(ros_context: Any, executor: Any) -> None:
    """4 Hz, a 0.5 s ramp, 5 Hz, STOP: two settled steps without the ramp; status words."""
    est = make_estimator(ros_context, executor, window_cycles=2)
    bench = Bench(ros_context, executor, delay=DT, sim=analytic, rig=analytic)
    bench.frequency = lambda t: 4.0 if t < 3.0 else (4.0 + 2.0 * (t - 3.0) if t < 3.5 else 5.0)
    per_chunk = 48
    chunks = int(3.0 / DT) // per_chunk
    for _ in range(chunks):  # no set-point yet: no step can end
        bench.publish(per_chunk, est)
    assert spin_until(executor, lambda: len(bench.reports) >= 2, timeout=5.0)
    assert all(r.status.startswith('pending: no rig/motor_command') for r in bench.reports)
    assert all(math.isnan(r.trimmed_forward_speed) for r in bench.reports)
    # Replay the first step with its set-point: a fresh estimator, the same stamps.
    est.reset('test: start over')
    assert est.resets == 1
    assert not est.steps
    bench.k, bench.theta = 0, 0.0
    bench.command(FREQUENCY_MODE, 4.0)
    assert spin_until(executor, lambda: est._stats['command'].count >= 1, timeout=5.0)
    n_before = len(bench.reports)
    for _ in range(chunks):
        bench.publish(per_chunk, est)

    # Reports published before the command was taken may still be in flight (on a loaded
    # machine the first several): wait for one that knows of the set-point; from it on, every
    # one waits for the step to end.
    def knows_setpoint() -> bool:
        return any(
            r.status.startswith('pending: no settled step yet') for r in bench.reports[n_before:]
        )

    assert spin_until(executor, knows_setpoint, timeout=10.0), [
        r.status for r in bench.reports[n_before:]
    ]
    words = [r.status for r in bench.reports[n_before:]]
    first = next(i for i, w in enumerate(words) if w.startswith('pending: no settled step yet'))
    assert all(w.startswith('pending: no settled step yet') for w in words[first:]), words
    bench.command(FREQUENCY_MODE, 5.0)  # the 4 Hz step ends at t = 3 s; the ramp starts
    for _ in range(chunks):
        bench.publish(per_chunk, est)
    bench.command(STOP_MODE, 0.0)  # the 5 Hz step ends at t = 6 s
    bench.publish(per_chunk, est)
    assert spin_until(executor, lambda: len(est.steps) == 2, timeout=5.0), est.step_notes
    s4, s5 = est.steps
    assert s4.frequency_hz == pytest.approx(4.0, abs=1e-9)
    assert s5.frequency_hz == pytest.approx(5.0, abs=1e-9)
    t4, t5 = s4.time_s - s4.time_s[0], s5.time_s
    # validate's cut: the steady part minus 3 settling cycles, never the ramp (3.0-3.5 s).
    t_origin = (T0_NS - (est._origin_ns or 0)) / 1e9
    assert s4.time_s[0] - t_origin == pytest.approx(3 / 4.0, abs=2 * DT)
    assert s4.time_s[-1] - t_origin <= 3.0 + 1e-9
    assert t5[0] - t_origin == pytest.approx(3.5 + 3 / 5.0, abs=0.05)
    assert t5[-1] - t_origin <= 6.0 + 1e-9
    assert t4[-1] > 2.0  # the whole steady part, not a 10-cycle window

    # The fit over both steps (analytic loads, not the model): its outcome, in words.
    def fitted() -> bool:
        return est._trim.done + est._trim.failed >= 1

    deadline = time.monotonic() + 240.0  # a fit at nice 5 waits for CPU on a loaded machine
    while time.monotonic() < deadline and not fitted():
        spin_until(executor, lambda: False, timeout=0.1)
    assert fitted()
    n_before = len(bench.reports)
    for _ in range(6):
        bench.publish(per_chunk, est)
    assert spin_until(executor, lambda: len(bench.reports) > n_before, timeout=5.0)
    last = bench.reports[-1]
    # Loads that are not the model's: the joint fit cannot explain them.
    assert last.status.startswith('not identified: '), last.status
    assert math.isnan(last.trimmed_forward_speed)
    assert not last.status.startswith('ok')


@pytest.mark.slow  # ~6 s: one scan and fit of the model core in the worker thread
def test_trim_in_worker_and_push_to_simulator(ros_context: Any, executor: Any) -> None:
    """Bench data from the model at U = 4 m/s: the fit finds it and sets the simulator's U."""
    model = model_simulator(ModelParams())
    truth, wrong = model(4.0, GJ, F), model(3.0, GJ, F)
    fake_sim = rclpy.create_node('fake_sim', namespace=NS, context=ros_context)
    fake_sim.declare_parameter('flight.forward_speed', 3.0)
    executor.add_node(fake_sim)
    est = make_estimator(
        ros_context, executor, window_cycles=4, push_trim=True, simulator_node='fake_sim'
    )

    def wave(w: Any) -> Loads:
        def loads(theta: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
            x = w.evaluate(theta)
            return x[:, 0], x[:, 1]

        return loads

    bench = Bench(ros_context, executor, delay=2.3 * DT, sim=wave(wrong), rig=wave(truth))
    bench.command(FREQUENCY_MODE, F)
    for _ in range(30):  # 960 samples, 15 cycles: the step's steady part keeps 12
        bench.publish(32, est)
    bench.command(FREQUENCY_MODE, F + 1.0)  # a set-point change ends the step

    def pushed() -> float:
        return float(fake_sim.get_parameter('flight.forward_speed').value)

    def trimmed_report() -> bool:
        return bool(bench.reports) and math.isfinite(bench.reports[-1].trimmed_forward_speed)

    # push_trim waits for the simulator's settled flag (sim/cycle): none yet, so nothing moves.
    deadline = time.monotonic() + 200.0  # fits at nice 5 wait for CPU on a loaded machine
    while time.monotonic() < deadline and not trimmed_report():
        bench.publish(32, est)  # 0.1 s of data: a window every 8 chunks
        spin_until(executor, lambda: False, timeout=0.01)
    for _ in range(20):
        bench.publish(32, est)
        spin_until(executor, lambda: False, timeout=0.01)
    assert trimmed_report()
    assert pushed() == 3.0
    assert 'settle' in est.push_blocked, bench.reports[-1].status
    from flapwing_msgs.msg import CycleMetrics

    cycle_pub = fake_sim.create_publisher(CycleMetrics, 'sim/cycle', 50)
    while time.monotonic() < deadline and pushed() == 3.0:
        cycle_pub.publish(CycleMetrics(settled=True))
        bench.publish(32, est)
        spin_until(executor, lambda: False, timeout=0.01)
    # Noise-free data at the model's own U: the 2 % target of issue 6 holds with margin.
    assert pushed() == pytest.approx(4.0, rel=0.02)
    # The service reply is collected at the estimator's next poll (50 ms timer).
    assert spin_until(executor, lambda: est.pushes_ok >= 1, timeout=2.0)
    assert math.isnan(bench.reports[0].trimmed_forward_speed)  # reports never wait for a fit
    last = bench.reports[-1]
    assert last.trimmed_forward_speed == pytest.approx(4.0, rel=0.02)
    assert last.trimmed_forward_speed_std < 0.05
    assert last.status.startswith('identified: U = '), last.status
    assert len(est.steps) == 1
