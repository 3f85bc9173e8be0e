"""``estimator``: compare the live simulation with the bench, window by window, and trim the model.

Run::

    cfg=install/flapwing_sim/share/flapwing_sim/config/estimator.yaml
    ros2 run flapwing_sim estimator --ros-args -r __ns:=/flapwing --params-file $cfg

Topics (relative names, so ``__ns`` and remaps work):

* subscribes ``sim/wrench`` and ``rig/wrench`` (geometry_msgs/WrenchStamped: thrust on force.x,
  lift on force.z, vehicle totals), ``rig/flap_state`` (flapwing_msgs/FlapState: frequency and
  flap phase) and, optionally, ``sim/twist`` (flapwing_msgs/WingTwist: the frequency when the
  rig's is missing). All with :func:`~flapwing_sim.ros_common.sample_qos` (reliable, depth 2048:
  1 s at 2 kHz), taken raw and drained (:func:`~flapwing_sim.ros_common.draining_subscription`:
  one executor wake-up takes the whole backlog), so every sample of a publisher arrives even on
  a loaded machine; samples are aligned by their header stamps, never by arrival order.
* publishes ``estimator/report`` (flapwing_msgs/ValidationReport, reliable depth 50) once per
  window of ``window_cycles`` flapping cycles, and ``/diagnostics``.

Each window (:class:`~flapwing_sim.core.compare.WindowedComparator`): the bench signal is
aligned to the simulation by stamps and then by the time shift estimated by cross-correlation
(``measured(t + time_shift) ≈ simulated(t)``, the paper's time shift of Section 7), and RMSE,
normalised RMSE, correlation and the mean thrusts are computed. A window whose data are unusable
(a gap, no overlap) still produces a report, with NaN metrics and the reason in ``status``.

Trim (``trim_enabled``, default true): after each window the model's forward speed U is
identified jointly with the bench (delay, load-cell dynamics, gains, offsets, drift, backlash) on
the window's bench loads (:func:`flapwing_sim.core.identify.identify` through the shared
pipeline, :func:`flapwing_sim.core.pipeline.step_data` and
:func:`~flapwing_sim.core.pipeline.fit_window`, the same code ``validate`` runs; the recorded
flap phase is the time base and only the cycles a stamp gap touches are left out). Fits take
one to several seconds, so they run in one worker process at a lower priority (nice 5, started
with the node; ``trim_duty_cycle`` can also pause it between fits); callbacks never wait.
While a fit runs, newer windows queue only their latest data. Reports carry the latest finished
fit (``trimmed_forward_speed`` ± ``trimmed_forward_speed_std``, NaN until one is available; the
status says "not identified" with the reason when the data do not identify U). The first fit,
and any after a failure or a frequency change above 5 %, scans the speeds first; later fits start
from the last estimate. With ``push_trim`` (default false) an identified U is sent to the
simulator named by ``simulator_node`` as its ``flight.forward_speed`` parameter, through its
``set_parameters`` service (an asynchronous call; the result is logged and counted in
/diagnostics), and only once the simulator's ``sim/cycle`` reports ``settled``; an estimate that
is not identified is never pushed.

Parameters (``ros2 param describe`` shows description, unit and range) are listed in
:data:`NODE_PARAMS`. Invalid values at start make the node refuse to start (the constructor
raises :class:`~flapwing_sim.errors.ParameterError`; ``main`` prints it and exits 2); invalid
live changes are rejected with the reason and nothing changes. ``params_file`` and
``buffer_samples`` are read-only.
"""

from __future__ import annotations

import concurrent.futures
import math
import multiprocessing
import struct
import sys
import threading
import time
from collections.abc import Sequence
from dataclasses import dataclass, replace
from typing import Any

import numpy as np
import rclpy
from flapwing_msgs.msg import CycleMetrics, FlapState, ValidationReport, WingTwist
from geometry_msgs.msg import WrenchStamped
from rcl_interfaces.msg import Parameter as ParameterMsg
from rcl_interfaces.msg import ParameterType, ParameterValue, SetParametersResult
from rcl_interfaces.srv import SetParameters
from rclpy.client import Client
from rclpy.exceptions import ParameterException
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.task import Future

from flapwing_sim import conversions as conv
from flapwing_sim.core.compare import RingBuffer, WindowComparison, WindowedComparator
from flapwing_sim.core.identify import IdentifyError, IdentifyOptions, StepData
from flapwing_sim.core.params import ModelParams, load_params
from flapwing_sim.core.pipeline import Step, fit_window, fit_worker_init, step_data
from flapwing_sim.core.signals import SignalError
from flapwing_sim.core.trim import (
    TrimResult,
)
from flapwing_sim.errors import ParameterError
from flapwing_sim.ros_common import (
    ERROR,
    OK,
    WARN,
    DiagnosticsPublisher,
    NodeParam,
    StatusReport,
    cycle_qos,
    declare_typed,
    draining_subscription,
    init_ros,
    sample_qos,
    spin_node,
)

__all__ = ['NODE_PARAMS', 'EstimatorConfig', 'EstimatorNode', 'NodeParam', 'main']

NODE_NAME = 'estimator'
TWO_PI = 2.0 * math.pi
#: Poll period of the window timer [s]: a window is reported at most this late.
POLL_PERIOD = 0.05
#: A frequency change above this fraction makes the next trim scan the speeds again.
RESCAN_FREQUENCY_CHANGE = 0.05
#: The rig's frequency counts as present when its last message is at most this old [s].
RIG_FRESH = 1.0
#: Depth of the sample-stream subscriptions [samples]: 1 s at the rig's 2 kHz.
STREAM_QUEUE_DEPTH = 2048


NODE_PARAMS: tuple[NodeParam, ...] = (
    NodeParam('window_cycles', 10, 'Window length in flapping cycles; one report per window',
              'cycles', 1, 1000),
    NodeParam('estimate_shift', True,
              'Estimate the bench time shift per window by cross-correlation (else use '
              'fixed_shift)'),
    NodeParam('fixed_shift', 0.0,
              'Bench delay removed when estimate_shift is false (measured(t + shift) ~ '
              'simulated(t))', 's', -1.0, 1.0),
    NodeParam('frequency_source', 'auto',
              'Flapping frequency that sets the window length: rig (rig/flap_state), sim '
              '(sim/twist) or auto (the rig while it publishes, else the simulator)',
              choices=('auto', 'rig', 'sim')),
    NodeParam('buffer_samples', 32768,
              'Ring-buffer capacity per stream; must hold window_cycles + 2 cycles of the '
              'fastest stream', 'samples', 256, 4_194_304, read_only=True),
    NodeParam('trim_enabled', True,
              'Fit the forward speed to each window in a worker thread (reports carry the '
              'latest fit, NaN until one is available)'),
    NodeParam('trim_max_cycles', 10.0,
              'Cycles of a window (from its middle) used by the trim fit', 'cycles', 1.0, 1000.0),
    NodeParam('trim_duty_cycle', 1.0,
              'Largest fraction of wall time the fits may take (a fit of d seconds is followed '
              'by a pause of d (1 / duty - 1)); keeps a busy bench PC responsive for the rig',
              '-', 0.05, 1.0),
    NodeParam('push_trim', False,
              'Send each successful fit to the simulator as its flight.forward_speed parameter'),
    NodeParam('simulator_node', 'simulator',
              'Simulator node whose parameter push_trim sets (relative names resolve in this '
              "node's namespace)"),
    NodeParam('params_file', '',
              'Model parameter YAML used by the trim fits (empty: the reference vehicle)',
              read_only=True),
    NodeParam('stale_timeout', 2.0,
              'A stream without samples for this long is reported stale in /diagnostics', 's',
              0.1, 3600.0),
    NodeParam('diagnostics_period', 1.0, 'Period of /diagnostics', 's', 0.05, 60.0,
              read_only=True),
)  # fmt: skip
PARAMS_BY_NAME = {p.name: p for p in NODE_PARAMS}


@dataclass(frozen=True)
class EstimatorConfig:
    """Typed node configuration (see :data:`NODE_PARAMS` for meanings, units and ranges)."""

    window_cycles: int = 10
    estimate_shift: bool = True
    fixed_shift: float = 0.0
    frequency_source: str = 'auto'
    buffer_samples: int = 32768
    trim_enabled: bool = True
    trim_max_cycles: float = 10.0
    trim_duty_cycle: float = 1.0
    push_trim: bool = False
    simulator_node: str = 'simulator'
    params_file: str = ''
    stale_timeout: float = 2.0
    diagnostics_period: float = 1.0

    def with_values(self, values: dict[str, Any]) -> EstimatorConfig:
        """A copy with validated ``values`` (ParameterError on an invalid one)."""
        checked = {k: PARAMS_BY_NAME[k].check(v) for k, v in values.items()}
        return replace(self, **checked)


@dataclass(frozen=True, eq=False)
class _TrimJob:
    window: int
    frequency: float
    initial: float
    scan: bool
    step: StepData | None = None


@dataclass
class _TrimState:
    """Shared between the executor thread and the worker (guarded by ``lock``)."""

    lock: threading.Lock
    result: TrimResult | None = None
    result_window: int = -1
    result_frequency: float = math.nan
    last_good: TrimResult | None = None
    error: str = ''
    running: bool = False
    done: int = 0
    failed: int = 0
    pushed_window: int = -1
    next_start: float = 0.0  # monotonic time the next fit may start (trim_duty_cycle) [s]


class _StreamStats:
    def __init__(self) -> None:
        self.count = 0
        self.last_wall = -math.inf

    def seen(self, n: int = 1) -> None:
        self.count += n
        self.last_wall = time.monotonic()

    def age(self) -> float:
        return time.monotonic() - self.last_wall


class EstimatorNode(Node):
    """The ``estimator`` node (see the module docstring).

    Args:
        node_name: Node name.
        **kwargs: Passed to :class:`rclpy.node.Node` (``namespace``, ``context``,
            ``parameter_overrides``, ...).

    Raises:
        ParameterError: A parameter is invalid (the message names it and its range).
    """

    def __init__(self, node_name: str = NODE_NAME, **kwargs: Any) -> None:
        super().__init__(node_name, **kwargs)
        self.config = self._declare_parameters()
        try:
            self.model_params: ModelParams = load_params(self.config.params_file or None)
        except (OSError, ValueError) as err:
            msg = f'parameter params_file = {self.config.params_file!r} is invalid: {err}'
            raise ParameterError(msg) from None
        cap = self.config.buffer_samples
        self._origin_ns: int | None = None
        self.comparator = self._make_comparator()
        self._meas = RingBuffer(cap, 2)  # bench loads for the trim fits
        self._phase = RingBuffer(cap, 2)  # rig flap phase (wrapped) and frequency
        self._stats = {k: _StreamStats() for k in ('sim/wrench', 'rig/wrench', 'flap', 'twist')}
        self.reports = 0
        self.failed_windows = 0
        self.excluded_cycles = 0
        self.last_comparison: WindowComparison | None = None
        self.last_status = 'waiting for data'
        self._last_rig_frequency_wall = -math.inf

        self._trim = _TrimState(threading.Lock())
        # Fits run in a worker process at nice 5 (pipeline.fit_worker_init), started now so
        # that its imports are done before the first window. Not a thread: a fit thread shares
        # the GIL with the executor (the node then lost time on every sample), and a thread at
        # a lower OS priority holding the GIL stalls the executor as well (tried: under the
        # demo's load its fits never finished).
        self._pool: concurrent.futures.ProcessPoolExecutor | None = None
        if self.config.trim_enabled:
            self._fit_pool()
        self._pending_job: _TrimJob | None = None
        self._push_client: Client | None = None
        self._push_futures: list[Future] = []
        self.pushes_ok = 0
        self.pushes_failed = 0

        # Queues sized for the full demo graph: rig/wrench and rig/flap_state arrive at up to
        # 2 kHz and this process also runs the fits; 2048 samples ride out 1 s of executor
        # stall at 2 kHz (the default depth of 256 lost samples under load: 0.13 s).
        qos = sample_qos(STREAM_QUEUE_DEPTH)
        # All four streams are taken raw, read with struct (conversions.*_from_cdr), and
        # drained: one executor wake-up takes the whole backlog (ros_common.draining_subscription)
        # so the node keeps every sample of the full demo graph on a loaded 2-core machine.
        self._bad_raw = 0
        for msg_type, topic, handler in (
            (WrenchStamped, 'sim/wrench', self._on_sim_wrench),
            (WrenchStamped, 'rig/wrench', self._on_rig_wrench),
            (FlapState, 'rig/flap_state', self._on_flap_state),
            (WingTwist, 'sim/twist', self._on_twist),
        ):
            draining_subscription(self, msg_type, topic, handler, qos, raw=True)
        # The simulator's settled flag (per cycle): push_trim waits for it.
        self.sim_settled = False
        self.push_blocked = ''
        # Raw: the flag is decoded here, so a message this process cannot convert is counted
        # and skipped instead of raising inside the executor.
        self._bad_cycle_msgs = 0
        self.create_subscription(
            CycleMetrics, 'sim/cycle', self._on_sim_cycle, cycle_qos(), raw=True
        )
        self._pub = self.create_publisher(ValidationReport, 'estimator/report', cycle_qos())
        self._timer = self.create_timer(POLL_PERIOD, self._on_poll)
        self._diagnostics = DiagnosticsPublisher(self, 'none', self.config.diagnostics_period)
        self._diagnostics.add('comparison', self._diag_comparison)
        self._diagnostics.add('trim', self._diag_trim)
        self.add_on_set_parameters_callback(self._validate_parameters)
        self.add_post_set_parameters_callback(self._apply_parameters)
        self.get_logger().info(
            f'comparing sim/wrench with rig/wrench every {self.config.window_cycles} cycles; '
            f'trim {"on" if self.config.trim_enabled else "off"}'
            f'{", pushing to " + self.config.simulator_node if self.config.push_trim else ""}'
        )

    # ------------------------------------------------------------------- parameters
    def _declare_parameters(self) -> EstimatorConfig:
        values: dict[str, Any] = {}
        for p in NODE_PARAMS:
            try:
                values[p.name] = declare_typed(
                    self,
                    p.name,
                    p.default,
                    p.description,
                    unit=p.unit,
                    min_value=p.min_value,
                    max_value=p.max_value,
                    choices=p.choices,
                    read_only=p.read_only,
                )
            except ParameterException as err:
                msg = f'parameter {p.name} is invalid: expected{p._range()} ({err})'
                raise ParameterError(msg) from None
        return EstimatorConfig().with_values(values)

    def _validate_parameters(self, parameters: Sequence[Parameter]) -> SetParametersResult:
        """On-set callback: accept a batch only if every value is valid (nothing changes)."""
        try:
            self._changes(parameters)
        except ParameterError as err:
            return SetParametersResult(successful=False, reason=str(err))
        return SetParametersResult(successful=True)

    def _changes(self, parameters: Sequence[Parameter]) -> EstimatorConfig:
        values = {}
        for param in parameters:
            spec = PARAMS_BY_NAME.get(param.name)
            if spec is None:
                continue
            if spec.read_only:
                msg = f'parameter {param.name} is read at start only; restart the node'
                raise ParameterError(msg)
            values[param.name] = param.value
        return self.config.with_values(values)

    def _apply_parameters(self, parameters: Sequence[Parameter]) -> None:
        """Post-set callback: use the accepted values."""
        old, new = self.config, self._changes(parameters)
        self.config = new
        if new.window_cycles != old.window_cycles:
            frequency = self.comparator.frequency
            self.comparator = self._make_comparator()
            if frequency is not None:
                self.comparator.set_frequency(frequency)
        self.comparator.estimate_shift = new.estimate_shift
        self.comparator.fixed_shift = new.fixed_shift
        if new.simulator_node != old.simulator_node:
            self._push_client = None

    def _make_comparator(self) -> WindowedComparator:
        c = self.config
        return WindowedComparator(
            window_cycles=c.window_cycles,
            capacity=c.buffer_samples,
            estimate_shift=c.estimate_shift,
            fixed_shift=c.fixed_shift,
        )

    # ------------------------------------------------------------------- inputs
    def _on_sim_wrench(self, data: bytes) -> None:
        try:
            ns, fx, fz = conv.wrench_from_cdr(data)
        except (struct.error, IndexError) as err:
            self._raw_failed('sim/wrench', err)
            return
        self.comparator.add_simulated(self._t_ns(ns), fx, fz)
        self._stats['sim/wrench'].seen()

    def _t_ns(self, ns: int) -> float:
        """Stamp [ns] -> s since this node's first stamp."""
        if self._origin_ns is None:
            self._origin_ns = ns
        return (ns - self._origin_ns) / 1e9

    def _raw_failed(self, topic: str, err: Exception) -> None:
        self._bad_raw += 1
        if self._bad_raw == 1:
            self.get_logger().warning(f'{topic}: malformed message skipped ({err}); counting')

    def _on_rig_wrench(self, data: bytes) -> None:
        try:
            ns, fx, fz = conv.wrench_from_cdr(data)
        except (struct.error, IndexError) as err:
            self._raw_failed('rig/wrench', err)
            return
        t = self._t_ns(ns)
        self.comparator.add_measured(t, fx, fz)
        newer = not len(self._meas) or t > self._meas.last_time
        if newer and math.isfinite(fx) and math.isfinite(fz):
            self._meas.append(t, (fx, fz))
        self._stats['rig/wrench'].seen()

    def _on_flap_state(self, data: bytes) -> None:
        try:
            ns, phase, f = conv.flap_state_from_cdr(data)
        except (struct.error, IndexError) as err:
            self._raw_failed('rig/flap_state', err)
            return
        t = self._t_ns(ns)
        self._stats['flap'].seen()
        newer = not len(self._phase) or t > self._phase.last_time
        if newer and math.isfinite(phase) and math.isfinite(f):
            self._phase.append(t, (float(phase), f))
        if self.config.frequency_source in ('rig', 'auto'):
            self._last_rig_frequency_wall = time.monotonic()
            self.comparator.set_frequency(f)

    def _on_sim_cycle(self, data: bytes) -> None:
        from rclpy.serialization import deserialize_message

        try:
            msg = deserialize_message(data, CycleMetrics)
        except Exception as err:  # malformed: count and skip (never stop the node)
            self._bad_cycle_msgs += 1
            if self._bad_cycle_msgs == 1:
                self.get_logger().warning(f'sim/cycle message not decodable: {err}')
            return
        self.sim_settled = bool(msg.settled)

    def _on_twist(self, data: bytes) -> None:
        try:
            _, f = conv.twist_frequency_from_cdr(data)
        except (struct.error, IndexError) as err:
            self._raw_failed('sim/twist', err)
            return
        self._stats['twist'].seen()
        source = self.config.frequency_source
        rig_fresh = time.monotonic() - self._last_rig_frequency_wall < RIG_FRESH
        if source == 'sim' or (source == 'auto' and not rig_fresh):
            self.comparator.set_frequency(float(f))

    # ------------------------------------------------------------------- windows
    def _on_poll(self) -> None:
        self._collect_pushes()
        for _ in range(100):  # bounded: a stalled stream cannot spin here
            before = self.comparator.window_start
            try:
                res = self.comparator.poll()
            except SignalError as err:
                self._publish_failed(before, str(err))
                continue
            if res is None:
                break
            self._publish(res)
            self._queue_trim(res)
        self._start_trim()

    def _stamp_ns(self, t: float) -> int:
        return (self._origin_ns or 0) + conv.seconds_to_ns(t)

    def _window_frequency(self, start: float, end: float, fallback: float) -> float:
        t, v = self._phase.between(start, end)
        return float(np.mean(v[:, 1])) if t.size else fallback

    def _trim_values(self) -> tuple[float, float, str]:
        if not self.config.trim_enabled:
            return math.nan, math.nan, 'trim off'
        with self._trim.lock:
            res, win, err = self._trim.result, self._trim.result_window, self._trim.error
            running = self._trim.running
        if res is None:
            return math.nan, math.nan, f'trim failed: {err}' if err else 'trim pending'
        note = f'trim from window {win}' + (' (running)' if running else '')
        if not res.success:
            note += f' (not reliable: {res.message})'
        return res.forward_speed, res.forward_speed_stderr, note

    def _publish(self, res: WindowComparison) -> None:
        self.reports += 1
        self.last_comparison = res
        u, u_std, trim_note = self._trim_values()
        parts = ['ok']
        if res.shift_estimate is not None and res.shift_estimate.at_bound:
            parts = ['time shift at the search bound (half a period)']
        if res.excluded_cycles:
            self.excluded_cycles += res.excluded_cycles
            parts.append(f'{res.excluded_cycles} cycle(s) touched by a gap excluded')
        parts.append(trim_note)
        self.last_status = '; '.join(parts)
        msg = conv.validation_report_msg(
            res,
            window_start_ns=self._stamp_ns(res.window_start),
            window_end_ns=self._stamp_ns(res.window_end),
            frequency=self._window_frequency(res.window_start, res.window_end, res.frequency),
            trimmed_forward_speed=u,
            trimmed_forward_speed_std=u_std,
            status=self.last_status,
        )
        self._pub.publish(msg)

    def _publish_failed(self, start: float | None, reason: str) -> None:
        self.reports += 1
        self.failed_windows += 1
        f = self.comparator.frequency or math.nan
        end = self.comparator.window_start
        t0 = start if start is not None else (end if end is not None else 0.0)
        t1 = end if end is not None else t0
        self.last_status = f'window failed: {reason}'
        self.get_logger().warning(self.last_status, throttle_duration_sec=5.0)
        u, u_std, _ = self._trim_values()
        msg = conv.validation_report_msg(
            None,
            window_start_ns=self._stamp_ns(t0),
            window_end_ns=self._stamp_ns(t1),
            frequency=f,
            trimmed_forward_speed=u,
            trimmed_forward_speed_std=u_std,
            status=self.last_status,
        )
        self._pub.publish(msg)

    # ------------------------------------------------------------------- trim
    def _queue_trim(self, res: WindowComparison) -> None:
        if not self.config.trim_enabled:
            return
        f = res.frequency
        half = 0.5 * min(self.config.trim_max_cycles, res.cycles) / f
        mid = 0.5 * (res.window_start + res.window_end) + res.time_shift
        t, v = self._meas.between(mid - half, mid + half)
        if t.size < 16:
            return
        try:
            step = self._step_data(t, v, f)
        except (SignalError, ValueError) as err:  # never let one window stop the node
            with self._trim.lock:
                self._trim.error = f'window {self.reports}: {err}'
            return
        if step is None:
            # Fewer than two whole cycles without a gap: nothing to identify from. The first
            # round's waveform trim is no fallback: it has no bench model, and its speed would be
            # reported as if it were a result.
            with self._trim.lock:
                self._trim.error = f'window {self.reports}: fewer than two gap-free cycles'
            return
        with self._trim.lock:
            last, last_f = self._trim.last_good, self._trim.result_frequency
        close = last is not None and abs(f - last_f) <= RESCAN_FREQUENCY_CHANGE * f
        initial = last.forward_speed if close and last else self.model_params.flight.forward_speed
        self._pending_job = _TrimJob(self.reports, f, initial, scan=not close, step=step)

    def _step_data(self, t: np.ndarray, v: np.ndarray, f: float) -> StepData | None:
        """The window's bench samples for the joint identification (pipeline.step_data)."""
        tp, pv = self._phase.between(t[0] - 1.0 / f, t[-1] + 1.0 / f)
        if tp.size < 4:
            return None
        step = Step(self.reports, float(t[0]), float(t[-1]), f, 0.0)
        return step_data(step, t, v[:, 0], v[:, 1], tp, np.unwrap(pv[:, 0]), max_gap_periods=4.0)

    def _start_trim(self) -> None:
        job = self._pending_job
        if job is None or job.step is None:
            return
        with self._trim.lock:
            if self._trim.running or time.monotonic() < self._trim.next_start:
                return  # the job stays pending; a newer window replaces it
            self._trim.running = True
        self._pending_job = None
        scan = (1.5, 2.5, 4.0, 6.5) if job.scan else (job.initial,)
        opts = IdentifyOptions(fit_stiffness=False, fit_power=False, scan_speeds=scan)
        t0 = time.monotonic()
        try:
            future = self._fit_pool().submit(fit_window, job.step, self.model_params, opts)
        except (RuntimeError, OSError) as err:  # a broken or shut-down pool: start afresh
            self._pool = None
            self._trim_failed(f'fit worker unavailable: {err}', t0)
            return
        future.add_done_callback(lambda fut: self._fit_done(job, t0, fut))

    def _fit_pool(self) -> concurrent.futures.ProcessPoolExecutor:
        """The fit worker process (started, and its initializer run, on first use)."""
        if self._pool is None:
            ctx = multiprocessing.get_context('spawn')  # never fork a process with DDS threads
            self._pool = concurrent.futures.ProcessPoolExecutor(
                1, mp_context=ctx, initializer=fit_worker_init
            )
            self._pool.submit(int)  # start the process now; the initializer runs in it
        return self._pool

    def _trim_failed(self, error: str, t0: float) -> None:
        with self._trim.lock:
            self._trim.error = error
            self._trim.failed += 1
            self._trim.last_good = None
            self._trim.running = False
            self._trim.next_start = self._next_start(t0)

    def _next_start(self, t0: float) -> float:
        """When the next fit may start after one that started at ``t0`` (trim_duty_cycle)."""
        return t0 + (time.monotonic() - t0) / self.config.trim_duty_cycle

    def _fit_done(self, job: _TrimJob, t0: float, future: concurrent.futures.Future) -> None:
        """A fit finished (the pool's thread): its result goes to the shared state."""
        step = job.step
        assert step is not None
        try:
            fit = future.result()
        except (IdentifyError, ValueError) as err:
            self._trim_failed(str(err), t0)
            return
        except Exception as err:  # a crashed or cancelled worker must not go unnoticed
            self._trim_failed(f'{type(err).__name__}: {err}', t0)
            return
        excluded = (
            f'; {step.excluded_cycles} cycle(s) excluded (gaps)' if step.excluded_cycles else ''
        )
        res = TrimResult(
            forward_speed=fit.forward_speed,
            forward_speed_stderr=fit.forward_speed_stderr,
            torsional_stiffness=self.model_params.vehicle.torsional_stiffness,
            torsional_stiffness_stderr=math.nan,
            phase_offset=math.nan,
            phase_offset_stderr=math.nan,
            speed_stiffness_correlation=math.nan,
            fit_stiffness=False,
            residual_rms=math.sqrt(fit.reduced_chi2),
            channel_rmse={},
            dof=0,
            unsettled=fit.unsettled,
            evaluations=fit.model_runs,
            requests=fit.model_runs,
            nfev=0,
            success=fit.identified,
            message=(
                'identified (joint wing + bench)'
                if fit.identified
                else f'not identified: {fit.reason}'
            )
            + excluded,
        )
        with self._trim.lock:
            self._trim.result = res
            self._trim.result_window = job.window
            self._trim.result_frequency = job.frequency
            self._trim.last_good = res if res.success else None
            self._trim.error = '' if res.success else res.message
            self._trim.done += 1
            self._trim.running = False
            self._trim.next_start = self._next_start(t0)

    # ------------------------------------------------------------------- push to simulator
    def _collect_pushes(self) -> None:
        if not self._push_futures and self.config.push_trim:
            self._maybe_push()
        still = []
        for fut in self._push_futures:
            if not fut.done():
                still.append(fut)
                continue
            result = fut.result()
            ok = result is not None and all(r.successful for r in result.results)
            if ok:
                self.pushes_ok += 1
            else:
                self.pushes_failed += 1
                reasons = [r.reason for r in result.results] if result is not None else []
                self.get_logger().warning(f'push_trim rejected by the simulator: {reasons}')
        self._push_futures = still

    def _maybe_push(self) -> None:
        with self._trim.lock:
            res, win = self._trim.result, self._trim.result_window
            if res is None or not res.success or win == self._trim.pushed_window:
                return
        # Never push an estimate the data do not identify (the identification's precision for
        # U, 5 %, flapwing_sim.core.identify.WING_SPECS), nor before the simulator settled.
        blocked = ''
        if not (math.isfinite(res.forward_speed_stderr)
                and res.forward_speed_stderr <= 0.05 * abs(res.forward_speed)):  # fmt: skip
            blocked = f'U not identified (stderr {res.forward_speed_stderr:.3g} m/s)'
        elif res.unsettled:
            blocked = f'{res.unsettled} model run(s) of the fit did not settle'
        elif not self.sim_settled:
            blocked = 'waiting for the simulator to settle (sim/cycle settled flag)'
        if blocked:
            if blocked != self.push_blocked:
                self.get_logger().info(f'push_trim held: {blocked}')
            self.push_blocked = blocked
            return
        self.push_blocked = ''
        if self._push_client is None:
            name = f'{self.config.simulator_node.rstrip("/")}/set_parameters'
            self._push_client = self.create_client(SetParameters, name)
        if not self._push_client.service_is_ready():
            return  # retried at the next poll
        with self._trim.lock:
            self._trim.pushed_window = win
        value = ParameterValue(type=ParameterType.PARAMETER_DOUBLE, double_value=res.forward_speed)
        request = SetParameters.Request(
            parameters=[ParameterMsg(name='flight.forward_speed', value=value)]
        )
        self._push_futures.append(self._push_client.call_async(request))
        self.get_logger().info(
            f'pushing flight.forward_speed = {res.forward_speed:.4g} m/s to '
            f'{self.config.simulator_node}'
        )

    # ------------------------------------------------------------------- diagnostics
    def _diag_comparison(self, rep: StatusReport) -> StatusReport:
        limit = self.config.stale_timeout
        stale = [k for k in ('sim/wrench', 'rig/wrench') if self._stats[k].age() > limit]
        for name, s in self._stats.items():
            rep.add(f'samples_{name.replace("/", "_")}', s.count)
        rep.add('reports', self.reports)
        rep.add('failed_windows', self.failed_windows)
        f = self.comparator.frequency
        rep.add('frequency_hz', f if f is not None else math.nan)
        c = self.last_comparison
        if c is not None:
            rep.add('time_shift_s', c.time_shift)
            rep.add('thrust_rmse_n', c.thrust.rmse)
            rep.add('lift_rmse_n', c.lift.rmse)
            rep.add('thrust_correlation', c.thrust.correlation)
            rep.add('lift_correlation', c.lift.correlation)
        rep.add('status', self.last_status)
        if stale:
            rep.level, rep.message = WARN, f'no samples on {", ".join(stale)}'
        elif f is None:
            rep.level, rep.message = WARN, 'no flapping frequency (rig/flap_state or sim/twist)'
        elif self.last_status.startswith('window failed'):
            rep.level, rep.message = WARN, self.last_status
        else:
            rep.level, rep.message = OK, f'{self.reports} windows compared'
        return rep

    def _diag_trim(self, rep: StatusReport) -> StatusReport:
        if not self.config.trim_enabled:
            rep.level, rep.message = OK, 'trim disabled'
            return rep
        with self._trim.lock:
            res, err, running = self._trim.result, self._trim.error, self._trim.running
            done, failed = self._trim.done, self._trim.failed
        rep.add('fits_done', done)
        rep.add('fits_failed', failed)
        rep.add('running', running)
        rep.add('pushes_ok', self.pushes_ok)
        rep.add('pushes_failed', self.pushes_failed)
        if res is not None:
            rep.add('forward_speed_m_s', res.forward_speed)
            rep.add('forward_speed_std_m_s', res.forward_speed_stderr)
        if err:
            rep.level, rep.message = WARN, f'last fit failed: {err}'
        elif res is None:
            rep.level, rep.message = OK, 'waiting for the first fit'
        else:
            rep.level, rep.message = OK, f'U = {res.forward_speed:.4g} m/s'
        if self.pushes_failed:
            rep.level = max(rep.level, WARN)
        if failed and not done:
            rep.level = ERROR if failed >= 3 else rep.level
        return rep

    def destroy_node(self) -> None:
        """Stop the timers, wait for a running fit, release the node's entities."""
        self._timer.cancel()
        self._diagnostics.destroy()
        if self._pool is not None:
            self._pool.shutdown(wait=True, cancel_futures=True)
        super().destroy_node()


def main(args: Sequence[str] | None = None) -> int:
    """Entry point (``ros2 run flapwing_sim estimator``): run until SIGINT/SIGTERM.

    Args:
        args: Command line (ROS arguments included); None = ``sys.argv``.

    Returns:
        0 after a clean shutdown, 2 if the parameters are invalid.
    """
    init_ros(args=None if args is None else [NODE_NAME, *args])
    try:
        node = EstimatorNode()
    except ParameterError as err:
        print(f'{NODE_NAME}: refusing to start: {err}', file=sys.stderr)
        rclpy.try_shutdown()
        return 2
    return spin_node(node)


if __name__ == '__main__':
    sys.exit(main())
