"""``simulator``: the aeroelastic wing model live on the ROS graph, at the flapping rate.

Run::

    cfg=install/flapwing_sim/share/flapwing_sim/config/simulator.yaml
    ros2 run flapwing_sim simulator --ros-args -r __ns:=/flapwing --params-file $cfg

Topics (relative names, so ``__ns`` and remaps work):

* ``sim/twist`` (flapwing_msgs/WingTwist), ``sim/wrench`` (geometry_msgs/WrenchStamped: thrust
  on force.x, lift on force.z, hinge moment on torque.x, vehicle totals), ``sim/power``
  (flapwing_msgs/Power, electrical side NaN): ``samples_per_cycle`` samples per flapping cycle,
  i.e. ``samples_per_cycle * f`` samples per model second on each topic.
* ``sim/cycle`` (flapwing_msgs/CycleMetrics): once per completed cycle, stamped at its end;
  ``settled`` turns true once the cycle-to-cycle changes are below the settle tolerance, and
  false again after an operating-point change until the new state has settled.
* ``/diagnostics``: achieved sample rate, overruns, lateness, settled, real-time factor, and
  the model's internal ``steps_per_cycle``, ``step_refinement``, ``live_refinements`` and the
  last cycle's ``high_band_fraction``.
* subscribes ``rig/flap_state`` (flapwing_msgs/FlapState) while ``follow_rig`` is true.

Parameters (``ros2 param describe`` shows description, unit and range of each):

* Every model key of :data:`flapwing_sim.core.PARAM_SPECS` under its dotted name
  (``vehicle.*``, ``aero.*``, ``kinematics.*``, ``flight.*``, ``numerics.*``), with the same
  description, unit and range. Defaults come from ``params_file`` (a model YAML in the core
  layout) if given, else the reference vehicle; ``--params-file``/``-p`` values override both.
  Live-changeable: ``kinematics.frequency``, ``flight.forward_speed``,
  ``vehicle.torsional_stiffness``, ``flight.descent_speed``, ``flight.air_density`` (the model
  moves to the new operating point with its state kept, so the flap angle stays continuous).
  All other model keys are read-only (they change the grid or the run control: restart).
  The model steps at the step an offline run of the same case settles on (the step guard of
  :mod:`flapwing_sim.core.stepguard`, :func:`flapwing_sim.core.live_steps_per_cycle`): a
  parameter set for which no step up to 8x the automatic count is trustworthy refuses to
  start, and a live change to one is rejected, with the guard's message. A followed rig
  frequency is not probed; every completed cycle is checked instead, and the steps double
  after one with step-scale content (:mod:`flapwing_sim.core.live`; counted in
  diagnostics as ``live_refinements``).
* ``samples_per_cycle`` (64), ``real_time_factor`` (1.0; 0 = offline generation, see below),
  ``frame_id`` ('base_link'), ``publish_interval_ms`` (20 ms, see Timing), ``follow_rig``
  (false), ``follow_phase_time_constant`` (0.5 s),
  ``follow_frequency_tolerance`` (0.01 Hz): all live-changeable; ``params_file`` and
  ``realtime_priority`` (0 = normal scheduling; 1-99 = SCHED_FIFO for the node's threads, for a
  bench PC under load; needs CAP_SYS_NICE) are read at start only.

Invalid values: at start the node refuses to start (the constructor raises
:class:`~flapwing_sim.errors.ParameterError` naming the parameter and its range, or
:class:`~flapwing_sim.errors.SolverError` when no trustworthy step exists; ``main`` prints it
and exits 2). Live, ``set_parameters`` returns ``successful=False`` with the reason and the
node keeps running on the old values (validation in the on-set callback, the state update in
the post-set callback).

Time base and stamps: when publishing starts the node anchors the current model time to the
node clock ``t0``; every sample and cycle is stamped ``t0 + t_model`` (integer ns, built once
through :mod:`flapwing_sim.conversions`). With ``real_time_factor`` r > 0 sample k is due on
the node clock at ``anchor + (t_k - t_anchor) / r`` (re-anchored when r changes), so at r = 1
stamps equal the publish time and at r != 1 the stamps still carry model time (a consumer
computing the frequency from stamps gets f). The node clock is the ROS clock, so with
``use_sim_time`` the model is paced by ``/clock`` (nothing is published before the first
``/clock``; a coarse ``/clock`` makes batches, and each batch beyond one sample counts as an
overrun). A backward clock jump, or a forward one more than 5 s beyond the planned wake-up,
re-anchors the stamps (a jump is not lateness, so it is not caught up).

Timing (r > 0): a dedicated publishing thread with absolute deadlines on the node clock. At
each wake-up it publishes ALL samples due up to now, oldest first (a late wake-up catches up,
never skips, so the rate is exactly ``samples_per_cycle * f * r`` on average), then sleeps
until the due time of the next sample, but at least ``publish_interval_ms`` (default 20 ms) and,
above 1 kHz of samples per clock second, at least 1 ms: samples falling due in between go out
together at the next wake-up, each stamped with its own model time, so a sample arrives up to
one interval late and its stamp is still exact. Why 20 ms: each wake-up costs CPU, less per
sample the longer the interval (benchmarks/README.md, "simulator CPU vs publish interval"),
while 50 batches a second are finer than any display refresh or analysis window here.
``publish_interval_ms`` = 0 wakes once per sample (lowest latency, the most CPU). A wake-up
counts as an overrun when it comes more than one sample period (at least 1 ms) after its planned
time; overruns, the worst lateness and the achieved rate go to /diagnostics. At most 32 samples per
wake-up are published under the lock before the callbacks get a turn.

The samples are computed ahead in blocks of :data:`LOOKAHEAD_S` (50 ms) of model time: one
kernel call (``WingSimulation.advance_block``) and one serialisation of the whole block straight
to CDR bytes (``conversions.SampleEncoder``, published raw) instead of a model call and three
message objects per sample. An operating-point change therefore applies from the first sample
not yet computed, at most 50 ms of model time after it was set; offline generation computes
one sample at a time and applies changes at once (``follow_rig``: see below).

Why a thread and not an executor timer: a bare 640 Hz executor timer alone costs a large
share of a core (rclpy's wait-set handling; benchmarks/README.md, "simulator: executor timer vs
thread"), and its ticks wait behind every other callback; the thread sleeps in
``Event.wait``. The executor keeps the parameter services, ``rig/flap_state``, diagnostics and
offline generation; one lock guards the model between the two threads.

Offline generation (``real_time_factor`` = 0): nothing is generated until a subscription to
``sim/twist``, ``sim/wrench`` or ``sim/power`` is matched (and generation pauses while none is);
then one sample per tick of an always-ready executor timer, so the executor gets a turn
between samples (in-process subscribers drain at the same pace). Every 32 samples the node
waits (at most 20 ms per tick, then retries) until every matched subscriber has acknowledged
what was sent, so the DDS queue (depth below) never overflows for a subscriber that keeps up
with processing; acknowledged means received into the reader's queue, so a KEEP_LAST reader
must still take messages at the rate it is offered them (a KEEP_ALL reader pushes back).

QoS (:func:`flapwing_sim.ros_common.sample_qos` with depth 2048): sample streams RELIABLE,
KEEP_LAST 2048, VOLATILE. Reliable so that a subscriber and the recorder that keep up receive
every sample (best effort drops under load, and a reliable reader such as the recorder would
not match a best-effort writer); KEEP_LAST 2048 (32 cycles at 64 samples/cycle, 3.2 s at
10 Hz) so a subscriber process may stall for seconds without loss (a reliable KEEP_LAST writer
gives up a sample once ``depth`` newer ones are sent; the shared depth 256 lost a sample in the
benchmark after a 0.4 s stall of the receiver, benchmarks/README.md), while a reader that
cannot keep up at all does not stall the simulator (KEEP_LAST never blocks the writer). Subscribers
should use a depth of the same order (the recorder uses >= 1000). Fast DDS: like every flapwing
executable, the node loads ``config/fastdds_writers.xml``
(:func:`flapwing_sim.ros_common.use_writer_profile`; a profile file named in
``FASTRTPS_DEFAULT_PROFILES_FILE`` is kept instead), which sets the writers' NACK suppression
to 10 ms: Fast DDS's 0 wakes its event thread once per sample (benchmarks/README.md, "simulator:
Fast DDS NACK suppression"). ``sim/cycle`` uses :func:`~flapwing_sim.ros_common.cycle_qos`
(reliable, depth 50). ``rig/flap_state`` is subscribed BEST_EFFORT depth 10: only the newest
measurement matters for following, and a best-effort reader matches both reliable and best-effort
rig publishers.

follow_rig: the model frequency is set to ``FlapState.frequency`` whenever it differs by more
than ``follow_frequency_tolerance`` (an operating-point change: settled restarts); the phase is
pulled toward the measured ``flap_phase`` (extrapolated to the stamp of the last sample
published at the measured frequency) by a first-order loop with time constant
``follow_phase_time_constant``: each computed block advances its phase by an extra amount per
sample, at most 10 % of the phase advance per sample (so the flap angle never jumps) and at
most the error over the block, while the flap rates keep the model frequency. Errors below
0.01 rad are left alone, and measurements older than 1 s are ignored (the model keeps its last
frequency). Blocks are as long as when not following (50 ms of model time; within one, a
frequency within the 0.01 Hz tolerance drifts the phase by at most 3e-3 rad), and the force
history of the scheme runs on (a phase jump would restart it). Meant for ``real_time_factor``
= 1, where stamps and the rig's clock agree.
"""

from __future__ import annotations

import math
import os
import signal
import sys
import threading
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, replace
from typing import Any

import rclpy
from rcl_interfaces.msg import SetParametersResult
from rclpy.clock import ROSClock
from rclpy.duration import Duration
from rclpy.exceptions import ParameterException
from rclpy.executors import ExternalShutdownException
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy
from rclpy.subscription import Subscription

from flapwing_sim import conversions as conv
from flapwing_sim.conversions import CycleMetricsMsg, FlapState, Power, WingTwist, WrenchStamped
from flapwing_sim.core import (
    PARAM_SPECS,
    SPECS_BY_KEY,
    ModelParams,
    ParamSpec,
    SampleBlock,
    WingSimulation,
    cycle_period,
    load_params,
)
from flapwing_sim.core.live import LIVE_KEYS
from flapwing_sim.errors import ParameterError, SolverError
from flapwing_sim.realtime import set_fifo
from flapwing_sim.ros_common import (
    ERROR,
    OK,
    WARN,
    DiagnosticsPublisher,
    StatusReport,
    cycle_qos,
    declare_typed,
    init_ros,
    sample_qos,
    spin_node,
)

__all__ = ['NODE_PARAMS', 'SamplePacer', 'SimulatorConfig', 'SimulatorNode', 'main']

NODE_NAME = 'simulator'
TWO_PI = 2.0 * math.pi
NS_PER_S = conv.NS_PER_S

# Model keys that may change while running -> WingSimulation.set_operating_point keyword.
LIVE_MODEL_KEYS: dict[str, str] = {key: kw for kw, key in LIVE_KEYS.items()}

# Writer queue of the sample topics [samples]: 3.2 s at 640 Hz (10 Hz x 64). A reliable
# KEEP_LAST writer drops a sample a reader has not acknowledged once this many newer ones are
# sent, so this is the longest stall of a subscriber process that loses nothing. The shared
# default (ros_common.SAMPLE_QUEUE_DEPTH = 256, 0.4 s) lost samples when the receiving process
# stalled (benchmarks/README.md, "simulator: sample queue depth").
SAMPLE_DEPTH = 2048
# Shortest wake-up period [ns]: above 1 kHz of (clock) samples a wake-up publishes a batch;
# sleeping less than ~1 ms is not reliable in Python (timer slack plus a wake-up of ~50 us CPU).
MIN_TICK_NS = 1_000_000
# Samples published per wake-up/tick at most before releasing the lock (catch-up continues at
# once), so in-process subscribers (one message per executor turn) drain between batches and
# callbacks wait at most ~10 ms for the lock.
MAX_BATCH = 32
# Paced publishing computes the samples of this much model time ahead in one block [s]: one
# kernel call and one CDR encoding (conversions.SampleEncoder) per block instead of per sample
# (about half the CPU: benchmarks/README.md, "simulator: block computation"). An
# operating-point change applies from the first sample not yet computed: at most this much model
# time after it was set.
LOOKAHEAD_S = 0.05
# Largest block [samples]: bounds the time the model holds the lock at very high sample rates.
MAX_BLOCK = 256
# A clock step this much beyond the scheduled wake-up is a clock jump (re-anchor), not lateness.
JUMP_NS = 5 * NS_PER_S
# Offline generation: acknowledgement window [samples] (well inside the queue depth) and the
# longest wait for acknowledgements inside one tick [s].
FLOW_WINDOW = 32
ACK_WAIT_S = 0.02
# Offline generation without subscribers: poll period for a match [ns].
WAIT_FOR_MATCH_NS = 50_000_000
# Paced thread: sleep when idle (generation mode, failed) [s], until woken by a parameter
# change; clock poll period under use_sim_time [s] (the thread cannot sleep on /clock).
IDLE_S = 0.1
SIM_POLL_S = 0.001
# follow_rig: largest phase nudge per sample as a fraction of the phase advance per sample,
# phase errors left alone [rad], and the age beyond which a measurement is ignored [s].
FOLLOW_MAX_NUDGE = 0.1
FOLLOW_DEADBAND = 0.01
FOLLOW_TIMEOUT_S = 1.0


# ------------------------------------------------------------------------- configuration
# Node (non-model) parameters, validated with the same ParamSpec rules as the model keys.
NODE_PARAMS: tuple[ParamSpec, ...] = (
    ParamSpec('samples_per_cycle', int, 64, '-',
              'Samples per flapping cycle on sim/twist, sim/wrench and sim/power', 8, 4096),
    ParamSpec('real_time_factor', float, 1.0, '-',
              'Model seconds per clock second; 0 = as fast as the subscribers keep up '
              '(offline generation)', 0.0, 1000.0),
    ParamSpec('frame_id', str, 'base_link', '-', 'Body frame of the published messages'),
    ParamSpec('publish_interval_ms', float, 20.0, 'ms',
              'Shortest time between two publishing wake-ups (real_time_factor > 0): samples '
              'falling due in between go out together, each stamped with its own model time. '
              '0 = one wake-up per sample (lowest latency, most CPU)', 0.0, 100.0),
    ParamSpec('follow_phase_time_constant', float, 0.5, 's',
              'follow_rig: time constant of the phase pull toward the measured flap phase',
              0.01, 60.0),
    ParamSpec('follow_frequency_tolerance', float, 0.01, 'Hz',
              'follow_rig: measured frequency changes below this do not reset the operating '
              'point', 0.0, 10.0),
    ParamSpec('realtime_priority', int, 0, '-',
              'SCHED_FIFO priority of the node threads (1-99; needs CAP_SYS_NICE or an '
              'rtprio limit); 0 = normal scheduling. Read at start', 0, 99),
)  # fmt: skip
NODE_SPECS: dict[str, ParamSpec] = {spec.key: spec for spec in NODE_PARAMS}
START_ONLY = frozenset({'realtime_priority'})
FOLLOW_RIG_DESCRIPTION = (
    'Track the measured frequency and phase from rig/flap_state instead of kinematics.frequency'
)
PARAMS_FILE_DESCRIPTION = (
    'Model parameter YAML (core layout: vehicle/aero/kinematics/flight/numerics groups) whose '
    'values become the defaults of the model parameters; empty = reference vehicle'
)


@dataclass(frozen=True)
class SimulatorConfig:
    """Node settings (validated; see the module docstring for their meaning).

    Attributes:
        samples_per_cycle: Samples per flapping cycle.
        real_time_factor: Model seconds per clock second; 0 = offline generation.
        frame_id: Body frame name.
        publish_interval_ms: Shortest time between publishing wake-ups [ms].
        follow_rig: Follow ``rig/flap_state``.
        follow_phase_time_constant: Phase-loop time constant [s].
        follow_frequency_tolerance: Frequency dead band [Hz].
        realtime_priority: SCHED_FIFO priority of the node's threads (0 = normal).
        params_file: Model YAML the defaults came from ('' = none).
    """

    samples_per_cycle: int = 64
    real_time_factor: float = 1.0
    frame_id: str = 'base_link'
    publish_interval_ms: float = 20.0
    follow_rig: bool = False
    follow_phase_time_constant: float = 0.5
    follow_frequency_tolerance: float = 0.01
    realtime_priority: int = 0
    params_file: str = ''

    def with_values(self, values: Mapping[str, Any]) -> SimulatorConfig:
        """Return a validated copy with some fields replaced.

        Raises:
            ParameterError: A value of the wrong type or outside its range.
        """
        changes: dict[str, Any] = {}
        for name, value in values.items():
            if name == 'follow_rig':
                if not isinstance(value, bool):
                    msg = f'parameter follow_rig = {value!r} is invalid: expected a bool'
                    raise ParameterError(msg)
                changes[name] = value
            elif name in NODE_SPECS:
                changes[name] = NODE_SPECS[name].validate(value)
            elif name == 'params_file':
                changes[name] = str(value)
            else:
                msg = f'unknown node parameter {name!r}'
                raise ParameterError(msg)
        return replace(self, **changes)


# ------------------------------------------------------------------------------- pacing
class SamplePacer:
    """Maps model time onto the node clock: stamps and due times (pure arithmetic, no ROS).

    Stamps are ``stamp0 + t_model`` [ns]. Due times are ``anchor + (t_model - t_anchor) / r``
    for a real-time factor r > 0; :meth:`rebase` moves the anchor (r changed, clock jumped).
    """

    def __init__(self) -> None:
        self.started = False
        self.stamp0_ns = 0
        self.anchor_ns = 0
        self.anchor_model_s = 0.0
        self.rate = 1.0
        self.epoch = 0  # counts stamp re-anchorings (stamps computed before one are stale)

    def start(self, now_ns: int, t_model: float, rate: float) -> None:
        """Anchor model time ``t_model`` at clock time ``now_ns`` for stamps and due times."""
        self.stamp0_ns = now_ns - conv.seconds_to_ns(t_model)
        self.epoch += 1
        self.rebase(now_ns, t_model, rate)
        self.started = True

    def rebase(self, now_ns: int, t_model: float, rate: float) -> None:
        """Re-anchor due times (stamps unchanged): ``t_model`` is due at ``now_ns``."""
        self.anchor_ns = now_ns
        self.anchor_model_s = t_model
        self.rate = rate

    def restamp(self, now_ns: int, t_model: float) -> None:
        """Re-anchor stamps and due times after a clock jump (``t_model`` stamped ``now_ns``)."""
        self.start(now_ns, t_model, self.rate)

    def stamp_ns(self, t_model: float) -> int:
        """Header stamp [ns] of model time ``t_model`` [s]."""
        return self.stamp0_ns + conv.seconds_to_ns(t_model)

    def due_ns(self, t_model: float) -> int:
        """Clock time [ns] at which model time ``t_model`` is due (r > 0 only)."""
        return self.anchor_ns + conv.seconds_to_ns((t_model - self.anchor_model_s) / self.rate)


@dataclass
class TimingStats:
    """Counters of the publishing loop (reported in /diagnostics)."""

    samples: int = 0
    cycles: int = 0
    ticks: int = 0
    overruns: int = 0
    max_lateness_ns: int = 0
    clock_jumps: int = 0
    ack_waits: int = 0


@dataclass
class _Ahead:
    """Samples computed ahead of their due time, and their serialised messages."""

    block: SampleBlock
    start_time: float  # model time before the first sample of the block [s]
    next: int = 0  # first row not yet published
    next_cycle: int = 0  # first of block.cycles not yet published
    encoded: tuple[list[bytes], list[bytes], list[bytes]] = ([], [], [])
    encoded_from: int = 0  # block row of encoded[*][0]
    key: tuple[int, str] = (-1, '')  # (pacer epoch, frame id) the bytes were made for


# --------------------------------------------------------------------------------- node
class SimulatorNode(Node):
    """The ``simulator`` node (see the module docstring).

    Args:
        node_name: Node name.
        **kwargs: Passed to :class:`rclpy.node.Node` (``namespace``, ``context``,
            ``parameter_overrides``, ...).

    Raises:
        ParameterError: A parameter is invalid (the message names it and its range).
        SolverError: No step up to 8x the automatic count is trustworthy for the parameters.
    """

    def __init__(self, node_name: str = NODE_NAME, **kwargs: Any) -> None:
        super().__init__(node_name, **kwargs)
        self.config, params = self._declare_parameters()
        started = time.perf_counter()
        self.sim = WingSimulation(params)  # runs the case offline once for its step
        probe_s = time.perf_counter() - started
        self._configured_frequency = params.kinematics.frequency
        self.pacer = SamplePacer()
        self.stats = TimingStats()
        self.error: str | None = None
        self._dt = self._sample_period()
        # The publishing thread and the executor's callbacks (parameters, rig/flap_state,
        # diagnostics, generation timer) share the model, the pacer and the counters.
        self._lock = threading.RLock()
        self._stop = threading.Event()
        self._wake = threading.Event()
        clock = self.get_clock()
        self._ros_clock = clock if isinstance(clock, ROSClock) else None
        self._last_seen_ns = 0  # paced mode: clock at the end of the previous step
        self._expected_wake_ns = 0  # paced mode: clock time the thread meant to wake at
        self._unacked = 0
        self._rig: conv.FlapStateReading | None = None
        self._rig_sub: Subscription | None = None
        self._window = (0, 0, 0.0)  # (clock ns, samples, model time) at the last diagnostics
        self._ahead: _Ahead | None = None  # computed, not yet published samples
        self._encoder: conv.SampleEncoder | None = None

        qos = sample_qos(SAMPLE_DEPTH)
        self._pub_twist = self.create_publisher(WingTwist, 'sim/twist', qos)
        self._pub_wrench = self.create_publisher(WrenchStamped, 'sim/wrench', qos)
        self._pub_power = self.create_publisher(Power, 'sim/power', qos)
        self._pub_cycle = self.create_publisher(CycleMetricsMsg, 'sim/cycle', cycle_qos())
        self._sample_pubs = (self._pub_twist, self._pub_wrench, self._pub_power)

        # Offline generation runs on an executor timer, paced publishing on its own thread.
        self._gen_timer = self.create_timer(
            1e-3, self._on_generate, autostart=self.config.real_time_factor == 0.0
        )
        self._diagnostics = DiagnosticsPublisher(self, 'none', 1.0)
        self._diagnostics.add('timing', self._diag_timing)
        self._diagnostics.add('model', self._diag_model)
        if self.config.follow_rig:
            self._subscribe_rig()
        self.add_on_set_parameters_callback(self._validate_parameters)
        self.add_post_set_parameters_callback(self._apply_parameters)
        p = self.sim.params
        if self.sim.refinement > 1 or probe_s > 1.0:
            self.get_logger().info(
                f'step guard: {self.sim.steps_per_cycle} steps per cycle, '
                f'{self.sim.refinement}x the automatic count (the step of an offline run of '
                f'these parameters, {probe_s:.2g} s)'
            )
        follow = ', following the rig' if self.config.follow_rig else ''
        self.get_logger().info(
            f'simulating at f = {p.kinematics.frequency:g} Hz, U = {p.flight.forward_speed:g} '
            f'm/s, {self.config.samples_per_cycle} samples/cycle, real_time_factor '
            f'{self.config.real_time_factor:g}{follow}'
        )
        self._thread = threading.Thread(target=self._run_paced, name='sim-publisher', daemon=True)
        self._thread.start()

    # ------------------------------------------------------------------- parameters
    def _declare_parameters(self) -> tuple[SimulatorConfig, ModelParams]:
        params_file = self._declare('params_file', '', PARAMS_FILE_DESCRIPTION, read_only=True)
        try:
            base = load_params(params_file or None)
        except OSError as err:
            msg = f'parameter params_file = {params_file!r} is invalid: cannot read it ({err})'
            raise ParameterError(msg) from None
        model: dict[str, Any] = {}
        for spec in PARAM_SPECS:
            model[spec.key] = self._declare_spec(
                spec, base.get(spec.key), read_only=spec.key not in LIVE_MODEL_KEYS
            )
        node: dict[str, Any] = {'params_file': params_file}
        for spec in NODE_PARAMS:
            read_only = spec.key in START_ONLY
            node[spec.key] = self._declare_spec(spec, spec.default, read_only=read_only)
        node['follow_rig'] = self._declare('follow_rig', False, FOLLOW_RIG_DESCRIPTION)
        config = SimulatorConfig().with_values(node)
        # Cross-parameter rules (e.g. stroke_up_deg >= stroke_down_deg) are checked here.
        return config, base.with_values(model)

    def _declare_spec(self, spec: ParamSpec, default: Any, *, read_only: bool = False) -> Any:
        value = self._declare(
            spec.key,
            spec.type(default),
            spec.description,
            unit='' if spec.unit == '-' else spec.unit,
            min_value=spec.min,
            max_value=spec.max,
            choices=spec.choices or (),
            read_only=read_only,
        )
        return spec.validate(value)

    def _declare(self, name: str, default: Any, description: str, **kwargs: Any) -> Any:
        try:
            return declare_typed(self, name, default, description, **kwargs)
        except ParameterException as err:
            spec = SPECS_BY_KEY.get(name) or NODE_SPECS.get(name)
            expected = spec.range_text() if spec is not None else type(default).__name__
            msg = f'parameter {name} is invalid: expected {expected} ({err})'
            raise ParameterError(msg) from None

    def _validate_parameters(self, parameters: Sequence[Parameter]) -> SetParametersResult:
        """On-set callback: accept a batch only if every value is valid (nothing changes)."""
        try:
            with self._lock:
                self._split_changes(parameters)
        except (ParameterError, SolverError) as err:
            return SetParametersResult(successful=False, reason=str(err))
        return SetParametersResult(successful=True)

    def _split_changes(
        self, parameters: Sequence[Parameter]
    ) -> tuple[dict[str, Any], SimulatorConfig]:
        model: dict[str, Any] = {}
        node: dict[str, Any] = {}
        for param in parameters:
            name = param.name
            if name in SPECS_BY_KEY:
                if name not in LIVE_MODEL_KEYS:
                    live = ', '.join(LIVE_MODEL_KEYS)
                    msg = (
                        f'parameter {name} cannot change while running (it changes the grid '
                        f'or the run control); restart the node. Live: {live}'
                    )
                    raise ParameterError(msg)
                model[name] = SPECS_BY_KEY[name].validate(param.value)
            elif name in NODE_SPECS or name == 'follow_rig':
                node[name] = param.value
            elif name == 'params_file':
                msg = 'parameter params_file is read at start only; restart the node'
                raise ParameterError(msg)
        config = self.config.with_values(node)
        # cross-parameter rules, and the step probe at the point the model will move to
        applied = self._applied(model, config)
        self.sim.check_operating_point(**{LIVE_MODEL_KEYS[k]: v for k, v in applied.items()})
        return model, config

    def _applied(self, model: dict[str, Any], config: SimulatorConfig) -> dict[str, Any]:
        """The model changes a parameter batch makes: not f while the rig's frequency rules."""
        if 'kinematics.frequency' in model and config.follow_rig and self._rig is not None:
            return {k: v for k, v in model.items() if k != 'kinematics.frequency'}
        return model

    def _apply_parameters(self, parameters: Sequence[Parameter]) -> None:
        """Post-set callback: move to the accepted values (validated by the on-set callback)."""
        with self._lock:
            self._apply_locked(parameters)
        self._wake.set()

    def _apply_locked(self, parameters: Sequence[Parameter]) -> None:
        model, config = self._split_changes(parameters)
        old = self.config
        self.config = config
        if 'kinematics.frequency' in model:
            self._configured_frequency = float(model['kinematics.frequency'])
        model = self._applied(model, config)  # the rig's frequency rules while following
        if model:
            try:
                self.sim.set_operating_point(**{LIVE_MODEL_KEYS[k]: v for k, v in model.items()})
            except SolverError as err:
                # validated at the rig's frequency of that moment; it has moved since
                self.get_logger().error(f'operating point not changed: {err}')
            else:
                self.get_logger().info(
                    'operating point: ' + ', '.join(f'{k} = {v:g}' for k, v in model.items())
                )
        if config.follow_rig != old.follow_rig:
            if config.follow_rig:
                self._subscribe_rig()
            else:
                self._unsubscribe_rig()
        if config.real_time_factor != old.real_time_factor:
            if config.real_time_factor > 0.0:
                self._gen_timer.cancel()
                if self.pacer.started:
                    self.pacer.rebase(
                        self._now_ns(), self._published_time(), config.real_time_factor
                    )
                self._last_seen_ns = 0
            else:
                self._arm(0)
        self._dt = self._sample_period()

    # ------------------------------------------------------------------- publishing
    def _sample_period(self) -> float:
        """Model time between samples [s]: one cycle / samples_per_cycle."""
        return cycle_period(self.sim.params) / self.config.samples_per_cycle

    def _now_ns(self) -> int:
        """Node clock [ns].

        Without sim time the ROS clock is the system clock, read directly: ``Clock.now()``
        builds two Python objects, ~20 us per call on a cold cache, twice per wake-up.
        """
        clock = self._ros_clock
        if clock is not None and not clock.ros_time_is_active:
            return time.time_ns()
        return int(self.get_clock().now().nanoseconds)

    def _arm(self, delay_ns: int) -> None:
        """Re-arm the generation timer to fire ``delay_ns`` from now."""
        self._gen_timer.timer_period_ns = max(0, int(delay_ns))
        self._gen_timer.reset()

    def _fail(self, message: str) -> None:
        self.error = message
        self.get_logger().error(message)
        self._gen_timer.cancel()

    # Paced publishing (real_time_factor > 0): a dedicated thread with absolute deadlines on
    # the node clock (see the module docstring for why not an executor timer).
    def _run_paced(self) -> None:
        """Publishing thread: publish every due sample, then sleep until the next one."""
        if self.config.realtime_priority > 0:
            self._set_realtime(self.config.realtime_priority)
        while not self._stop.is_set():
            delay: float | None
            try:
                with self._lock:
                    delay = self._paced_step()
            except SolverError as err:
                with self._lock:
                    self._fail(f'model diverged: {err}; change the parameters and restart')
                delay = None
            except Exception as err:  # the thread must not die silently
                if self._stop.is_set() or not self.context.ok():
                    return  # shutting down: the publishers are gone
                with self._lock:
                    self._fail(f'publishing failed: {err!r}')
                delay = None
            self._wake.wait(IDLE_S if delay is None else delay)
            self._wake.clear()

    def _set_realtime(self, priority: int) -> None:
        """SCHED_FIFO for every thread of this process (:func:`flapwing_sim.realtime.set_fifo`)."""
        err = set_fifo(os.getpid(), priority)
        if err is not None:
            self.get_logger().warn(
                f'realtime_priority {priority}: cannot set SCHED_FIFO ({err}); '
                'running at normal priority'
            )

    def _paced_step(self) -> float | None:
        """Publish all samples due now; return the time to sleep [s] (None: nothing to do)."""
        rate = self.config.real_time_factor
        if self.error is not None or rate == 0.0:
            return None
        now = self._now_ns()
        pacer = self.pacer
        if not pacer.started:
            if now <= 0:  # use_sim_time before the first /clock message
                return SIM_POLL_S
            pacer.start(now, self._published_time(), rate)
        elif self._last_seen_ns and (
            now < self._last_seen_ns - MIN_TICK_NS or now > self._expected_wake_ns + JUMP_NS
        ):
            self.stats.clock_jumps += 1
            self.get_logger().warn(
                f'clock jumped by {(now - self._expected_wake_ns) / 1e9:+.3f} s; '
                're-anchoring stamps'
            )
            pacer.restamp(now, self._published_time())
        else:
            # Woke more than one sample period (one tick) after the planned time: beyond the
            # planned batching delay, more than one further sample fell due. (Measured from
            # the oldest due sample instead, the batching delay itself plus an ordinary
            # wake-up delay of a fraction of a sample period counted as an overrun.)
            slip = now - self._expected_wake_ns
            if self._last_seen_ns and slip > max(self._dt / pacer.rate * 1e9, MIN_TICK_NS):
                self.stats.overruns += 1
        self.stats.ticks += 1
        due = pacer.due_ns(self._upcoming_time(0))
        wall_period = self._dt / pacer.rate * 1e9
        interval = round(self.config.publish_interval_ms * 1e6)
        if due <= now:
            self.stats.max_lateness_ns = max(self.stats.max_lateness_ns, now - due)
        published = 0
        while due <= now and published < MAX_BATCH:
            published += 1
            due = pacer.due_ns(self._upcoming_time(published))
        if published:
            self._publish_samples(published)
            due = pacer.due_ns(self._upcoming_time(0))
        now = self._now_ns()
        if published == MAX_BATCH:
            delay = 0  # still behind: yield the lock, then continue catching up
        else:
            delay = max(due - now, interval, MIN_TICK_NS if wall_period < MIN_TICK_NS else 0)
        self._last_seen_ns = now
        self._expected_wake_ns = now + delay
        if self._ros_clock is not None and self._ros_clock.ros_time_is_active:
            return min(delay / 1e9, SIM_POLL_S)  # sim time: poll the clock, it is not ours
        return delay / 1e9

    # Offline generation (real_time_factor = 0): one sample per executor turn (see the module
    # docstring), so in-process subscribers drain at the same pace.
    def _on_generate(self) -> None:
        with self._lock:
            if self.error is not None or self.config.real_time_factor > 0.0:
                self._gen_timer.cancel()
                return
            try:
                self._generate_step()
            except SolverError as err:
                self._fail(f'model diverged: {err}; change the parameters and restart')

    def _generate_step(self) -> None:
        if self._unacked >= FLOW_WINDOW or self._unacked == 0:
            if not self._matched():
                self._arm(WAIT_FOR_MATCH_NS)
                return
            if self._unacked:
                wait = Duration(nanoseconds=int(ACK_WAIT_S * 1e9))
                for pub in self._sample_pubs:
                    if pub.get_subscription_count() and not pub.wait_for_all_acked(wait):
                        self.stats.ack_waits += 1
                        self._arm(MIN_TICK_NS)
                        return
                self._unacked = 0
        if not self.pacer.started:
            now = self._now_ns()
            if now <= 0:
                self._arm(WAIT_FOR_MATCH_NS)
                return
            self.pacer.start(now, self._published_time(), 1.0)
        self.stats.ticks += 1
        self._publish_sample()
        self._unacked += 1
        self._arm(0)

    def _matched(self) -> bool:
        return any(pub.get_subscription_count() > 0 for pub in self._sample_pubs)

    def _publish_sample(self) -> None:
        """Publish the next sample (and the cycles it closes)."""
        self._publish_samples(1)

    def _published_time(self) -> float:
        """Model time of the last published sample [s] (the model itself may be ahead)."""
        ahead = self._ahead
        if ahead is None:
            return self.sim.time
        return float(ahead.block.time[ahead.next - 1]) if ahead.next else ahead.start_time

    def _upcoming_time(self, k: int) -> float:
        """Model time of the k-th sample from now (k = 0: the next one to publish) [s]."""
        ahead = self._ahead
        left = 0
        if ahead is not None:
            left = len(ahead.block) - ahead.next
            if k < left:
                return float(ahead.block.time[ahead.next + k])
        return self.sim.time + (k - left + 1) * self._dt

    def _publish_samples(self, count: int) -> None:
        """Publish the next ``count`` samples, computing blocks of them as needed."""
        while count > 0:
            ahead = self._ahead
            if ahead is None or ahead.next >= len(ahead.block):
                ahead = self._ahead = self._compute(count)
            take = min(count, len(ahead.block) - ahead.next)
            self._emit(ahead, take)
            count -= take

    def _compute(self, count: int) -> _Ahead:
        """Advance the model by the next block of samples (one kernel call).

        Paced, the block reaches :data:`LOOKAHEAD_S` ahead. Offline it holds only the samples
        asked for. While following the rig, the block's phase advances by the pull toward
        the measured phase (:meth:`_phase_skew`) on top of 2 pi f dt per sample.
        """
        size = count
        if self.config.real_time_factor > 0.0:
            size = max(count, min(MAX_BLOCK, int(LOOKAHEAD_S / self._dt)))
        skew = self._phase_skew(size) if self.config.follow_rig else 0.0
        start = self.sim.time
        block = self.sim.advance_block(self._dt, size, phase_skew=skew)
        self.sim.pop_cycles()  # the block carries its cycles
        return _Ahead(block, start)

    def _emit(self, ahead: _Ahead, take: int) -> None:
        """Publish ``take`` rows of a block: three sample messages each, then its cycles."""
        frame = self.config.frame_id
        key = (self.pacer.epoch, frame)
        block = ahead.block
        if ahead.key != key or ahead.next < ahead.encoded_from:
            encoder = self._encoder
            if (
                encoder is None
                or encoder.frame_id != frame
                or encoder.nodes != block.twist.shape[1]
            ):
                encoder = self._encoder = conv.SampleEncoder(frame, block.twist.shape[1])
            stamps = [self.pacer.stamp_ns(t) for t in block.time[ahead.next :].tolist()]
            ahead.encoded = encoder.encode(block, stamps, ahead.next)
            ahead.encoded_from, ahead.key = ahead.next, key
        twist, wrench, power = ahead.encoded
        for row in range(ahead.next, ahead.next + take):
            i = row - ahead.encoded_from
            self._pub_twist.publish(twist[i])
            self._pub_wrench.publish(wrench[i])
            self._pub_power.publish(power[i])
            self.stats.samples += 1
            while (
                ahead.next_cycle < len(block.cycles) and block.cycle_rows[ahead.next_cycle] <= row
            ):
                metrics = block.cycles[ahead.next_cycle]
                ahead.next_cycle += 1
                end = self.pacer.stamp_ns(metrics.end_time)
                self._pub_cycle.publish(conv.cycle_metrics_msg(metrics, end, frame))
                self.stats.cycles += 1
        ahead.next += take

    # -------------------------------------------------------------------- follow_rig
    def _subscribe_rig(self) -> None:
        if self._rig_sub is None:
            qos = QoSProfile(
                history=HistoryPolicy.KEEP_LAST,
                depth=10,
                reliability=ReliabilityPolicy.BEST_EFFORT,
            )
            self._rig_sub = self.create_subscription(
                FlapState, 'rig/flap_state', self._on_flap_state, qos
            )

    def _unsubscribe_rig(self) -> None:
        if self._rig_sub is not None:
            self.destroy_subscription(self._rig_sub)
            self._rig_sub = None
        self._rig = None
        if self.sim.params.kinematics.frequency != self._configured_frequency:
            self.sim.set_operating_point(frequency=self._configured_frequency, probe_step=False)
            self._dt = self._sample_period()

    def _on_flap_state(self, msg: FlapState) -> None:
        reading = conv.flap_state_reading(msg)
        spec = SPECS_BY_KEY['kinematics.frequency']
        try:
            frequency = float(spec.validate(reading.frequency))
        except ParameterError as err:
            self.get_logger().warn(f'ignoring rig/flap_state: {err}', throttle_duration_sec=5.0)
            return
        with self._lock:
            self._rig = reading
            current = self.sim.params.kinematics.frequency
            if abs(frequency - current) > self.config.follow_frequency_tolerance:
                # no step probe for a followed frequency (the live cycle check guards it)
                self.sim.set_operating_point(frequency=frequency, probe_step=False)
                self._dt = self._sample_period()

    def _phase_skew(self, samples: int) -> float:
        """Extra phase per sample [rad] pulling the model toward the measured flap phase.

        A first-order loop (time constant ``follow_phase_time_constant``) on the error at the
        start of a block of ``samples``, never more than the error over the block and never
        more than :data:`FOLLOW_MAX_NUDGE` of the phase advance per sample, so the flap angle
        never jumps; 0 inside the :data:`FOLLOW_DEADBAND` or without a recent measurement.
        """
        rig = self._rig
        f = self.sim.params.kinematics.frequency
        if rig is None or f <= 0.0:
            return 0.0
        now_s = self.pacer.stamp_ns(self._published_time()) / 1e9
        age = now_s - rig.stamp_s
        if not (-FOLLOW_TIMEOUT_S <= age <= FOLLOW_TIMEOUT_S):
            return 0.0
        predicted = rig.phase + TWO_PI * rig.frequency * age
        error = (predicted - self.sim.phase + math.pi) % TWO_PI - math.pi
        if abs(error) < FOLLOW_DEADBAND:
            return 0.0
        limit = FOLLOW_MAX_NUDGE * TWO_PI * f * self._dt
        step = error * min(1.0 / samples, self._dt / self.config.follow_phase_time_constant)
        return max(-limit, min(limit, step))

    # ------------------------------------------------------------------- diagnostics
    def _diag_timing(self, rep: StatusReport) -> StatusReport:
        with self._lock:
            return self._timing_report(rep)

    def _timing_report(self, rep: StatusReport) -> StatusReport:
        now = self._now_ns()
        then, samples, model_then = self._window
        model_now = self._published_time()
        self._window = (now, self.stats.samples, model_now)
        rate = self.config.real_time_factor
        nominal = self.config.samples_per_cycle / cycle_period(self.sim.params) * rate
        elapsed = (now - then) / 1e9 if then else 0.0
        achieved = (self.stats.samples - samples) / elapsed if elapsed > 0 else math.nan
        rtf = (model_now - model_then) / elapsed if elapsed > 0 else math.nan
        rep.add('rate_achieved_hz', achieved)
        rep.add('rate_nominal_hz', nominal if rate > 0 else math.nan)
        rep.add('real_time_factor_requested', rate)
        rep.add('real_time_factor_achieved', rtf)
        rep.add('samples', self.stats.samples)
        rep.add('cycles', self.stats.cycles)
        rep.add('overruns', self.stats.overruns)
        rep.add('max_lateness_ms', self.stats.max_lateness_ns / 1e6)
        rep.add('clock_jumps', self.stats.clock_jumps)
        rep.add('ack_waits', self.stats.ack_waits)
        rep.level, rep.message = OK, 'ok'
        if self.error is not None:
            rep.level, rep.message = ERROR, self.error
        elif not self.pacer.started:
            rep.message = 'waiting for the clock' if rate > 0 else 'waiting for subscribers'
        elif rate > 0 and math.isfinite(achieved) and abs(achieved - nominal) > 0.05 * nominal:
            rep.level, rep.message = WARN, 'sample rate off nominal by more than 5 %'
        return rep

    def _diag_model(self, rep: StatusReport) -> StatusReport:
        with self._lock:
            return self._model_report(rep)

    def _model_report(self, rep: StatusReport) -> StatusReport:
        p = self.sim.params
        last = self.sim.analyzer.last
        settled = bool(last is not None and last.settled)
        rep.add('frequency_hz', p.kinematics.frequency)
        rep.add('forward_speed_m_s', p.flight.forward_speed)
        rep.add('torsional_stiffness_n_m2', p.vehicle.torsional_stiffness)
        rep.add('model_time_s', self._published_time())
        rep.add('settled', settled)
        rep.add('steps_per_cycle', self.sim.steps_per_cycle)
        rep.add('step_refinement', self.sim.refinement)
        rep.add('live_refinements', self.sim.live_refinements)
        rep.add('high_band_fraction', self.sim.last_high_band_fraction)
        rep.add('follow_rig', self.config.follow_rig)
        rep.level = ERROR if self.error is not None else OK
        rep.message = self.error or ('settled' if settled else 'not settled')
        return rep

    def destroy_node(self) -> None:
        """Stop publishing (the thread is joined first) and release the node's entities."""
        self._stop.set()
        self._wake.set()
        if self._thread.is_alive() and self._thread is not threading.current_thread():
            self._thread.join(timeout=2.0)
        self._gen_timer.cancel()
        self._diagnostics.destroy()
        super().destroy_node()


def main(args: Sequence[str] | None = None) -> int:
    """Entry point (``ros2 run flapwing_sim simulator``): run until SIGINT or SIGTERM.

    Args:
        args: Command line (ROS arguments included); None = ``sys.argv``.

    Returns:
        0 after a clean shutdown, 2 if the parameters are invalid.
    """
    # rclpy's handler shuts the context down on SIGTERM and then chains to the previous handler;
    # a Python no-op there (instead of the default action, terminate) lets the executor return
    # and the node shut down cleanly, as on SIGINT.
    signal.signal(signal.SIGTERM, lambda signum, frame: None)
    init_ros(args=None if args is None else [NODE_NAME, *args])
    try:
        node = SimulatorNode()
    except (ParameterError, SolverError) as err:
        print(f'{NODE_NAME}: refusing to start: {err}', file=sys.stderr)
        rclpy.try_shutdown()
        return 2
    except (KeyboardInterrupt, ExternalShutdownException, RuntimeError):
        if rclpy.ok():
            raise
        return 0  # SIGINT/SIGTERM while starting (the context is already shut down)
    return spin_node(node)


if __name__ == '__main__':
    sys.exit(main())
