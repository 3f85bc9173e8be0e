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

Trim (``trim_enabled``, default true): the node runs the joint identification of ``validate``
(:func:`flapwing_sim.core.online.fit_steps`: :func:`~flapwing_sim.core.pipeline.identify_run` with
the default options, wing and bench together) over the settled steps it has seen so far. A step is
the time between two changes of the motor set-point on ``rig/motor_command`` (mode or value; the
controller's refreshes of the same command are not changes); when one ends, its steady part is cut
from the measured frequency with ``validate``'s segmentation and options (``step_*`` parameters,
:func:`~flapwing_sim.core.online.settled_step`: ramps and the settling cycles are left out) and its
samples (``rig/wrench``, ``rig/flap_state`` with the flap angle, ``rig/power``) are taken as
``validate`` takes them from a bag (:func:`~flapwing_sim.core.pipeline.step_data`). Each fit covers
every step so far and runs in one worker process at a lower priority (nice 5, started with the
node); callbacks never wait. A step that ends while a fit runs queues the next fit (over all
steps). A fit after a reliable one starts from it (one scan point instead of validate's 12; the
same model, cost and local fit: about half the CPU), the first and any after an unreliable one scan
as validate does. Reports carry the latest fit's ``trimmed_forward_speed`` ±
``trimmed_forward_speed_std`` only when it is reliable
(:func:`~flapwing_sim.core.online.trim_status`: U identified, residual check passed, standard error
at most 5 % of U), NaN otherwise, and their ``status`` starts with what happened: ``identified: U =
... over N step(s)``, ``pending: <why>`` (no settled step yet, or the first fit running) or ``not
identified: <reason>``; comparison notes follow after ``; ``. With ``push_trim`` (default false) a
reliable U, and only such a U, is sent to the simulator named by ``simulator_node`` as its
``flight.forward_speed`` parameter, through its ``set_parameters`` service (an asynchronous call;
the result is logged and counted in /diagnostics), once per fit and only once the simulator's
``sim/cycle`` reports ``settled``.

Time: stamps, never arrival times, place samples and set-point changes (a command's header
stamp; the node clock when it has none), so a bag replayed with ``player --clock`` and
``use_sim_time`` gives the live run's steps and fits. Stamps that go backwards by more than
:data:`BACKWARD_JUMP_S` (a replayed bag that loops or restarts, a restarted rig) reset the
estimator: buffers, steps, pending fits and the trim are dropped, with a warning in the log and
a count in /diagnostics; a fit still running for the old data is discarded when it ends.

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
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np
import rclpy
from flapwing_msgs.msg import (
    CycleMetrics,
    FlapState,
    MotorCommand,
    Power,
    ValidationReport,
    WingTwist,
)
from geometry_msgs.msg import WrenchStamped
from rcl_interfaces.msg import Parameter as ParameterMsg
from rcl_interfaces.msg import ParameterType, ParameterValue, SetParametersResult
from rcl_interfaces.srv import SetParameters
from rclpy.client import Client
from rclpy.clock import Clock, ClockType
from rclpy.exceptions import ParameterException
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.task import Future

from flapwing_sim import conversions as conv
from flapwing_sim.core.compare import RingBuffer, WindowComparison, WindowedComparator
from flapwing_sim.core.identify import IdentifyError, StepData
from flapwing_sim.core.online import RunFit, StepOptions, fit_steps, settled_step, trim_status
from flapwing_sim.core.params import ModelParams, load_params
from flapwing_sim.core.pipeline import fit_worker_init, step_data
from flapwing_sim.core.signals import SignalError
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
#: Stamps this much older than the newest of their stream are a backwards time jump [s] (a
#: replayed bag looping); smaller steps back are reordering and only drop the sample.
BACKWARD_JUMP_S = 0.5
#: A step's end waits for its samples up to its end; when the bench streams have been quiet this
#: long [s] (wall: the rig stopped publishing, a replay ended) it is cut with what came.
STEP_DATA_WAIT_S = 2.0
#: MotorCommand.STOP (flapwing_msgs/MotorCommand): the motor stopped, not a step.
STOP_MODE = 0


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
              'Identify the wing and the bench over the settled steps so far (a fit at the end '
              'of each step, in a worker process); reports carry the latest reliable U'),
    NodeParam('step_buffer_samples', 262144,
              'Samples kept per bench stream for the step being measured (a longer step is fitted '
              'on its last this-many samples)', 'samples', 1024, 16_777_216, read_only=True),
    NodeParam('step_rel_tol', 0.02,
              "A step's steady part keeps its frequency within max(step_rel_tol f, "
              "step_abs_tol) of its mean (validate's default)", '-', 0.001, 0.5),
    NodeParam('step_abs_tol', 0.05, 'Absolute floor of that tolerance', 'Hz', 0.0, 10.0),
    NodeParam('step_skip_cycles', 3.0,
              "Settling cycles dropped at the start of a step's steady part", 'cycles', 0.0,
              1000.0),
    NodeParam('step_min_cycles', 5.0,
              "Fewest cycles a step's steady part keeps to be fitted", 'cycles', 1.0, 1e6),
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
    step_buffer_samples: int = 262144
    step_rel_tol: float = 0.02
    step_abs_tol: float = 0.05
    step_skip_cycles: float = 3.0
    step_min_cycles: float = 5.0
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

    @property
    def step_options(self) -> StepOptions:
        """How a step's steady part is cut (validate's ValidationOptions fields)."""
        return StepOptions(
            self.step_rel_tol, self.step_abs_tol, self.step_skip_cycles, self.step_min_cycles
        )


@dataclass(frozen=True, eq=False)
class _TrimJob:
    generation: int
    steps: tuple[StepData, ...]


@dataclass
class _TrimState:
    """Shared between the executor thread and the pool's thread (guarded by ``lock``)."""

    lock: threading.Lock
    result: RunFit | None = None
    reliable: bool = False
    status: str = ''
    error: str = ''
    running: int = 0  # steps of the running fit (0: none)
    done: int = 0
    failed: int = 0
    fit_id: int = 0  # increases with every finished fit
    pushed_id: int = 0
    next_start: float = 0.0  # monotonic time the next fit may start (trim_duty_cycle) [s]
    cpu_s: list[float] = field(default_factory=list)  # CPU per finished fit [s]
    wall_s: list[float] = field(default_factory=list)  # submit to result, per fit [s]


def _append_newer(buf: RingBuffer, rows: np.ndarray) -> None:
    """Append the ``rows`` ((m, 1 + width): stamp, values) newer than all before them.

    Newer than the buffer's last stamp and than every earlier row: a stream's stamps only
    grow, so repeats and stragglers are dropped.
    """
    if not rows.size:
        return
    t = rows[:, 0]
    last = buf.last_time if len(buf) else -math.inf
    before = np.maximum.accumulate(np.concatenate([[last], t[:-1]]))
    keep = t > before
    if np.any(keep):
        buf.append(t[keep], rows[keep, 1:])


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
        self._origin_ns: int | None = None
        self.comparator = self._make_comparator()
        step_cap = self.config.step_buffer_samples
        # The step being measured, for the trim fits: bench loads; flap phase (wrapped),
        # frequency and angle; electrical power.
        self._meas = RingBuffer(step_cap, 2)
        self._phase = RingBuffer(step_cap, 3)
        self._power = RingBuffer(step_cap, 1)
        self._stats = {
            k: _StreamStats()
            for k in ('sim/wrench', 'rig/wrench', 'flap', 'twist', 'power', 'command')
        }
        # Steps: the set-point in force and when it began; ends waiting for their samples;
        # the settled steps so far (what every fit covers).
        self._setpoint: tuple[int, float] | None = None
        self._step_begin: float | None = None
        self._cuts: list[tuple[float, float]] = []  # (start, end) [s]
        self.steps: list[StepData] = []
        self.steps_skipped = 0
        self.step_notes: list[str] = []
        self.resets = 0
        self._generation = 0
        # Newest stamp per bench stream, and after a reset the streams whose samples of the old
        # time base may still be queued (their newest stamp then) [s].
        self._last_stamp: dict[str, float] = {}
        self._stale_before_jump: dict[str, float] = {}
        # Samples decoded since the last poll, (t, values...) per stream (see _flush).
        self._batch_sim: list[tuple[float, float, float]] = []
        self._batch_meas: list[tuple[float, float, float]] = []
        self._batch_phase: list[tuple[float, float, float, float]] = []
        self._batch_power: list[tuple[float, float]] = []
        self.reports = 0
        self.failed_windows = 0
        self.excluded_cycles = 0
        self.last_comparison: WindowComparison | None = None
        self.last_status = 'waiting for data'
        self.window_failed = ''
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
        self._job_wall0 = 0.0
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
            (Power, 'rig/power', self._on_power),
            # Set-point changes cut the steps. The controller re-sends its command at >= 5 Hz
            # (20 Hz from freq_sweep, 80 Hz in a replay at --rate 4): a queue of the streams'
            # depth, drained like them, so no change is lost behind the sample streams (with
            # the rig's depth of 50 and one message per wake-up, half were lost at --rate 4).
            (MotorCommand, 'rig/motor_command', self._on_motor_command),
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
        # On the steady clock, not the ROS clock: with use_sim_time a paused or finished replay
        # stops /clock, and the fits queued meanwhile must still start and be collected.
        self._timer = self.create_timer(
            POLL_PERIOD, self._on_poll, clock=Clock(clock_type=ClockType.STEADY_TIME)
        )
        self._diagnostics = DiagnosticsPublisher(self, 'none', self.config.diagnostics_period)
        self._diagnostics.add('comparison', self._diag_comparison)
        self._diagnostics.add('trim', self._diag_trim)
        self.add_on_set_parameters_callback(self._validate_parameters)
        self.add_post_set_parameters_callback(self._apply_parameters)
        trim = (
            'on (a fit over the settled steps at each rig/motor_command set-point change)'
            if self.config.trim_enabled
            else 'off'
        )
        push = f', pushing to {self.config.simulator_node}' if self.config.push_trim else ''
        self.get_logger().info(
            f'comparing sim/wrench with rig/wrench every {self.config.window_cycles} cycles; '
            f'trim {trim}{push}'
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
        self._batch_sim.append((self._t_ns(ns), fx, fz))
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
        if not self._accept('rig/wrench', t):
            return
        self._batch_meas.append((t, fx, fz))
        self._stats['rig/wrench'].seen()

    def _flush(self) -> None:
        """Move the samples taken since the last poll into the buffers, one append per stream.

        The handlers only decode and queue (a per-sample numpy append cost ~10-30 us, the
        largest share of the node's CPU in a replay at --rate 4).
        """
        if self._batch_sim:
            a = np.array(self._batch_sim, dtype=np.float64)
            self._batch_sim = []
            self.comparator.add_simulated(a[:, 0], a[:, 1], a[:, 2])
        if self._batch_meas:
            a = np.array(self._batch_meas, dtype=np.float64)
            self._batch_meas = []
            self.comparator.add_measured(a[:, 0], a[:, 1], a[:, 2])
            _append_newer(self._meas, a[np.all(np.isfinite(a), axis=1)])
        if self._batch_phase:
            a = np.array(self._batch_phase, dtype=np.float64)
            self._batch_phase = []
            _append_newer(self._phase, a)
        if self._batch_power:
            a = np.array(self._batch_power, dtype=np.float64)
            self._batch_power = []
            _append_newer(self._power, a)

    def _accept(self, topic: str, t: float) -> bool:
        """Check a bench stream's stamp ``t`` [s]: False for a sample of the old time base.

        A stamp more than :data:`BACKWARD_JUMP_S` older than the stream's newest starts a new
        time base (a bag looping or restarting): everything is reset. The other streams may
        still have samples of the old time base queued; each of them is dropped until that
        stream's own stamps go back too.
        """
        floor = self._stale_before_jump.get(topic)
        if floor is not None:
            if t >= floor - BACKWARD_JUMP_S:
                return False
            del self._stale_before_jump[topic]  # this stream has jumped as well
        else:
            last = self._last_stamp.get(topic)
            if last is not None and t < last - BACKWARD_JUMP_S:
                self.reset(f'{topic} stamps went back by {last - t:.3f} s', topic)
        self._last_stamp[topic] = max(t, self._last_stamp.get(topic, -math.inf))
        return True

    def reset(self, reason: str, topic: str = '') -> None:
        """Forget the samples, the steps, queued fits and the trim (a new time base).

        A fit still running is left to finish; its result is discarded (generation count).

        Args:
            reason: What happened (logged).
            topic: The stream whose stamps jumped back ('' for none): the other streams' samples
                of the old time base are dropped until their stamps go back too.
        """
        self.resets += 1
        self._stale_before_jump = {k: v for k, v in self._last_stamp.items() if k != topic}
        self._last_stamp = {}
        self.get_logger().warning(
            f'{reason} (a replayed bag looping or restarting?): estimator reset; '
            f'{len(self.steps)} settled step(s) and the trim forgotten'
        )
        self._generation += 1
        self._batch_sim, self._batch_meas, self._batch_phase, self._batch_power = [], [], [], []
        for buf in (self._meas, self._phase, self._power):
            buf.clear()
        self.comparator.reset()
        self._setpoint = None
        self._step_begin = None
        self._cuts.clear()
        self.steps = []
        self.step_notes = []
        self._pending_job = None
        with self._trim.lock:
            self._trim.result = None
            self._trim.reliable = False
            self._trim.status = ''
            self._trim.error = ''

    def _on_flap_state(self, data: bytes) -> None:
        try:
            ns, phase, f, angle = conv.flap_state_with_angle_from_cdr(data)
        except (struct.error, IndexError) as err:
            self._raw_failed('rig/flap_state', err)
            return
        t = self._t_ns(ns)
        if not self._accept('rig/flap_state', t):
            return
        self._stats['flap'].seen()
        if math.isfinite(phase) and math.isfinite(f):
            self._batch_phase.append((t, phase, f, angle if math.isfinite(angle) else math.nan))
        if self.config.frequency_source in ('rig', 'auto'):
            self._last_rig_frequency_wall = time.monotonic()
            self.comparator.set_frequency(f)

    def _on_power(self, data: bytes) -> None:
        try:
            ns, electrical = conv.power_electrical_from_cdr(data)
        except (struct.error, IndexError) as err:
            self._raw_failed('rig/power', err)
            return
        t = self._t_ns(ns)
        if not self._accept('rig/power', t):
            return
        self._stats['power'].seen()
        if math.isfinite(electrical):
            self._batch_power.append((t, electrical))

    def _on_motor_command(self, data: bytes) -> None:
        """A set-point change ends the step in progress (refreshes of the same one do not)."""
        try:
            ns, mode, value = conv.motor_command_from_cdr(data)
        except (struct.error, IndexError) as err:
            self._raw_failed('rig/motor_command', err)
            return
        self._stats['command'].seen()
        if ns <= 0:  # unstamped: the node clock (the ROS clock: /clock with use_sim_time)
            ns = int(self.get_clock().now().nanoseconds)
            if ns <= 0:
                return  # use_sim_time before the first /clock
        t = self._t_ns(ns)
        if not self._accept('rig/motor_command', t):
            return
        key = (mode, value if mode != STOP_MODE else 0.0)
        if key == self._setpoint:
            return
        if self._setpoint is not None and self._setpoint[0] != STOP_MODE:
            assert self._step_begin is not None
            self._cuts.append((self._step_begin, t))
        self._setpoint = key
        self._step_begin = t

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
        self._flush()
        self._cut_steps()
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
        self._start_trim()

    def _stamp_ns(self, t: float) -> int:
        return (self._origin_ns or 0) + conv.seconds_to_ns(t)

    def _window_frequency(self, start: float, end: float, fallback: float) -> float:
        t, v = self._phase.between(start, end)
        return float(np.mean(v[:, 1])) if t.size else fallback

    def _trim_values(self) -> tuple[float, float, str]:
        """(U, its stderr, status words) for a report: U NaN unless the latest fit is reliable."""
        if not self.config.trim_enabled:
            return math.nan, math.nan, 'trim off'
        with self._trim.lock:
            res, reliable, status = self._trim.result, self._trim.reliable, self._trim.status
            running, err = self._trim.running, self._trim.error
        if res is None:
            if err:
                return math.nan, math.nan, f'not identified: {err}'
            if running:
                return math.nan, math.nan, f'pending: fitting {running} settled step(s)'
            if self._stats['command'].count == 0:
                why = 'no rig/motor_command yet (steps end at its set-point changes)'
            elif self.steps_skipped and not self.steps:
                why = f'no settled step yet ({self.step_notes[-1]})'
            else:
                why = 'no settled step yet (a step ends at a rig/motor_command set-point change)'
            return math.nan, math.nan, f'pending: {why}'
        note = status
        if reliable:
            note = (
                f'identified: U = {res.forward_speed:.5g} ± {res.forward_speed_stderr:.2g} m/s '
                f'over {res.steps} step(s)'
            )
        if running:
            note += f' (fitting {running} steps)'
        if not reliable:
            return math.nan, math.nan, note
        return res.forward_speed, res.forward_speed_stderr, note

    def _publish(self, res: WindowComparison) -> None:
        self.reports += 1
        self.last_comparison = res
        u, u_std, trim_note = self._trim_values()
        parts = [trim_note]
        if res.shift_estimate is not None and res.shift_estimate.at_bound:
            parts.append('time shift at the search bound (half a period)')
        if res.excluded_cycles:
            self.excluded_cycles += res.excluded_cycles
            parts.append(f'{res.excluded_cycles} cycle(s) touched by a gap excluded')
        self.last_status = '; '.join(parts)
        self.window_failed = ''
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
        u, u_std, trim_note = self._trim_values()
        self.window_failed = f'window failed: {reason}'
        self.last_status = f'{trim_note}; {self.window_failed}'
        self.get_logger().warning(self.window_failed, throttle_duration_sec=5.0)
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

    # ------------------------------------------------------------------- steps and fits
    def _cut_steps(self) -> None:
        """Cut the ended steps whose samples have arrived (or waited long enough)."""
        while self._cuts:
            start, end = self._cuts[0]
            arrived = (
                len(self._meas) > 0
                and len(self._phase) > 0
                and self._meas.last_time >= end
                and self._phase.last_time >= end
            )
            # Wait for the samples up to the step's end (the node may lag behind a fast
            # replay or a loaded machine by seconds), unless the streams went quiet.
            quiet = min(self._stats['rig/wrench'].age(), self._stats['flap'].age())
            if not arrived and quiet < STEP_DATA_WAIT_S:
                return
            self._cuts.pop(0)
            self._cut_step(start, end)

    def _cut_step(self, start: float, end: float) -> None:
        tf, vf = self._phase.between(start, end)
        step = settled_step(tf, vf[:, 1], len(self.steps), self.config.step_options)
        if step is None:
            self.steps_skipped += 1
            f = float(np.median(vf[:, 1])) if tf.size else math.nan
            note = (
                f'the step of {end - start:.3g} s at {f:.3g} Hz has no steady part of '
                f'{self.config.step_min_cycles:g} cycles after {self.config.step_skip_cycles:g} '
                'settling cycles'
            )
            self.step_notes.append(note)
            self.get_logger().info(f'{note}; not fitted')
            return
        margin = 1.0 / step.frequency
        tp, vp = self._phase.between(step.start - margin, step.end + margin)
        tm, vm = self._meas.between(step.start, step.end)
        tw, vw = self._power.between(step.start - margin, step.end + margin)
        angle = vp[:, 2]
        use_angle = (
            bool(np.all(np.isfinite(angle)) and np.ptp(angle) > 0.0) if angle.size else False
        )
        try:
            data = step_data(
                step, tm, vm[:, 0], vm[:, 1], tp, np.unwrap(vp[:, 0]),
                flap_angle=angle if use_angle else None,
                power_t=tw if tw.size > 1 else None,
                power=vw[:, 0] if tw.size > 1 else None,
            )  # fmt: skip
        except (SignalError, ValueError) as err:  # never let one step stop the node
            data = None
            self.get_logger().warning(f'step at {step.frequency:.3g} Hz not usable: {err}')
        if data is None:
            self.steps_skipped += 1
            self.step_notes.append(f'the step at {step.frequency:.3g} Hz has < 2 gap-free cycles')
            return
        self.steps.append(data)
        self.get_logger().info(
            f'settled step {len(self.steps)}: {step.frequency:.4g} Hz, {step.cycles:.1f} cycles '
            f'[{step.start:.2f}, {step.end:.2f}] s'
            + (
                f', {data.excluded_cycles} cycle(s) excluded (gaps)'
                if data.excluded_cycles
                else ''
            )
        )
        if self.config.trim_enabled:
            self._pending_job = _TrimJob(self._generation, tuple(self.steps))

    def _start_trim(self) -> None:
        job = self._pending_job
        if job is None:
            return
        with self._trim.lock:
            if self._trim.running or time.monotonic() < self._trim.next_start:
                return  # the job stays pending; a newer step replaces it
            self._trim.running = len(job.steps)
            res, reliable = self._trim.result, self._trim.reliable
        # Warm start from the latest reliable fit (over fewer of these steps), chosen now: a
        # fit that finished since the job was queued counts.
        warm = (res.forward_speed, res.torsional_stiffness) if res and reliable else None
        self._pending_job = None
        t0 = time.monotonic()
        try:
            future = self._fit_pool().submit(
                fit_steps, job.steps, self.model_params, None, start=warm
            )
        except (RuntimeError, OSError) as err:  # a broken or shut-down pool: start afresh
            self._pool = None
            self._trim_failed(job, f'fit worker unavailable: {err}', t0)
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

    def _trim_failed(self, job: _TrimJob, error: str, t0: float) -> None:
        with self._trim.lock:
            self._trim.running = 0
            self._trim.next_start = self._next_start(t0)
            if job.generation != self._generation:
                return
            self._trim.error = error
            self._trim.failed += 1
            self._trim.result = None
            self._trim.reliable = False

    def _next_start(self, t0: float) -> float:
        """When the next fit may start after one that started at ``t0`` (trim_duty_cycle)."""
        return t0 + (time.monotonic() - t0) / self.config.trim_duty_cycle

    def _fit_done(self, job: _TrimJob, t0: float, future: concurrent.futures.Future) -> None:
        """A fit finished (the pool's thread): its result goes to the shared state."""
        try:
            fit: RunFit = future.result()
        except (IdentifyError, ValueError) as err:
            self._trim_failed(job, str(err), t0)
            return
        except Exception as err:  # a crashed or cancelled worker must not go unnoticed
            self._trim_failed(job, f'{type(err).__name__}: {err}', t0)
            return
        reliable, status = trim_status(fit)
        wall = time.monotonic() - t0
        freqs = ', '.join(f'{f:.3g}' for f in fit.frequencies)
        with self._trim.lock:
            self._trim.running = 0
            self._trim.next_start = self._next_start(t0)
            if job.generation != self._generation:
                return  # data from before a reset
            self._trim.result = fit
            self._trim.reliable = reliable
            self._trim.status = status
            self._trim.error = ''
            self._trim.done += 1
            self._trim.fit_id += 1
            self._trim.cpu_s.append(fit.cpu_s)
            self._trim.wall_s.append(wall)
        self.get_logger().info(
            f'fit over {fit.steps} settled step(s) ({freqs} Hz): '
            f'U = {fit.forward_speed:.6g} ± {fit.forward_speed_stderr:.2g} m/s, {status}; '
            f'{fit.cpu_s:.2f} s CPU in the worker, {wall:.2f} s from submit to result'
        )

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
            res, reliable, fit_id = self._trim.result, self._trim.reliable, self._trim.fit_id
            if res is None or fit_id == self._trim.pushed_id:
                return
        # Only a reliable U is ever pushed (core.online.trim_status: identified, residual check
        # passed, standard error <= 5 % of U), and not before the simulator settled.
        blocked = ''
        if not reliable:
            blocked = f'U not reliable ({self._trim.status})'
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
            self._trim.pushed_id = fit_id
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
        elif self.window_failed:
            rep.level, rep.message = WARN, self.window_failed
        else:
            rep.level, rep.message = OK, f'{self.reports} windows compared'
        return rep

    def _diag_trim(self, rep: StatusReport) -> StatusReport:
        if not self.config.trim_enabled:
            rep.level, rep.message = OK, 'trim disabled'
            return rep
        with self._trim.lock:
            res, err, running = self._trim.result, self._trim.error, self._trim.running
            done, failed, reliable = self._trim.done, self._trim.failed, self._trim.reliable
            status = self._trim.status
            cpu = list(self._trim.cpu_s)
        rep.add('settled_steps', len(self.steps))
        rep.add('steps_not_fitted', self.steps_skipped)
        rep.add('resets', self.resets)
        rep.add('fits_done', done)
        rep.add('fits_failed', failed)
        rep.add('running', running)
        rep.add('last_fit_cpu_s', cpu[-1] if cpu else math.nan)
        rep.add('max_fit_cpu_s', max(cpu) if cpu else math.nan)
        rep.add('pushes_ok', self.pushes_ok)
        rep.add('pushes_failed', self.pushes_failed)
        if res is not None:
            rep.add('forward_speed_m_s', res.forward_speed)
            rep.add('forward_speed_std_m_s', res.forward_speed_stderr)
            rep.add('reliable', reliable)
        if err:
            rep.level, rep.message = WARN, f'last fit failed: {err}'
        elif res is None:
            rep.level, rep.message = OK, self._trim_values()[2]
        elif reliable:
            rep.level, rep.message = (
                OK,
                f'U = {res.forward_speed:.5g} m/s over {res.steps} step(s)',
            )
        else:
            rep.level, rep.message = WARN, status
        if self.pushes_failed:
            rep.level = max(rep.level, WARN)
        if failed and not done:
            rep.level = ERROR if failed >= 3 else rep.level
        return rep

    def destroy_node(self) -> None:
        """Stop the timers and the fit worker (a running fit is dropped), release the entities."""
        self._timer.cancel()
        self._diagnostics.destroy()
        if self._pool is not None:
            # A running fit is not waited for (seconds of CPU at nice 5 on a loaded machine:
            # a supervisor's SIGINT-then-SIGKILL would kill the node first): end the worker.
            for proc in list(getattr(self._pool, '_processes', {}).values()):
                proc.terminate()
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
