"""The ``rig`` node: lifecycle bridge between ROS and the bench (load cell, motor, tachometer).

``ros2 run flapwing_rig rig --ros-args --params-file config/rig.yaml -p autostart:=true``

Lifecycle (docs/rig-node.md has the full reference):

* unconfigured: parameters read and validated (invalid values refuse to start); no device I/O.
* ``configure``: build the device (``device.backend`` serial | virtual | replay), open it, run
  the handshake (HELLO, protocol version check), start polling (``poll_rate_hz``) and
  heartbeats (``heartbeat_period_s``); create publishers, the ``rig/motor_command`` subscription
  and the ``rig/tare`` / ``rig/stop`` services.
* inactive: connected and reading (stamps, cycles, diagnostics), nothing published, motor
  commands rejected (STOP excepted).
* ``activate``: publish ``rig/wrench``, ``rig/flap_state``, ``rig/power``, ``rig/cycle``; accept
  motor commands.
* ``deactivate``: stop the motor. ``cleanup`` / ``shutdown``: stop the motor, close the device.
  ``on_error``: stop the motor, close the device, back to unconfigured.

Safety (flapwing_rig.safety): commands outside ``limits.*`` are rejected with a reason (logged,
counted on /diagnostics, motor state unchanged); the node-side watchdog stops the motor when
motor commands stop arriving for ``watchdog_timeout_s`` (controllers re-send their command at
least every ``watchdog_timeout_s``, e.g. at 20 Hz for the default 0.2 s); over-force stops it; a
lost device is reopened with exponential back-off without restarting the node. The node starts
disarmed and every stop it did not get a STOP command for disarms it: only a STOP command arms
it, so the motor is never resumed from a command stream (docs/rig-node.md "Arming"). Unacked
motor commands are re-sent (``ack_retries``) before ``no_ack`` trips; the link start discards
the backlog before the handshake's HELLO (devices/base.py) and settles the clock offset first.
Parameters: :mod:`flapwing_rig.nodes.rig_params`; command path: :mod:`flapwing_rig.command_path`.

Nothing blocks in a callback except the configure transition (open + handshake, bounded by
``device.handshake_timeout_s``); reconnect handshakes run in a worker thread.
"""

from __future__ import annotations

import collections
import contextlib
import enum
import math
import sys
import threading
import time
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, Final

import rclpy
from flapwing_msgs.msg import CycleMetrics, FlapState, MotorCommand, Power
from geometry_msgs.msg import WrenchStamped
from rclpy.callback_groups import MutuallyExclusiveCallbackGroup
from rclpy.lifecycle import Node as LifecycleNode
from rclpy.lifecycle import State, TransitionCallbackReturn
from rclpy.task import Future
from std_msgs.msg import Float64MultiArray
from std_srvs.srv import Trigger

from flapwing_rig.command_path import INFO, RejectLogThrottle, command_log, unavailable_reason
from flapwing_rig.conversions import (
    cycle_metrics,
    fill_flap_state,
    fill_power,
    fill_wrench,
    motor_command_fields,
    raw_message,
)
from flapwing_rig.devices import StreamingDevice, make_device
from flapwing_rig.errors import CalibrationError, ConfigError, DeviceError, DeviceLostError
from flapwing_rig.nodes.rig_params import (
    RigNodeConfig,
    apply_calibration_file,
    declare_rig_parameters,
)
from flapwing_rig.protocol import (
    Ack,
    Capability,
    FrameType,
    Heartbeat,
    Hello,
    MotorMode,
    Nack,
    RejectReason,
    Sample,
    Status,
    Tare,
)
from flapwing_rig.protocol import MotorCommand as DeviceMotorCommand
from flapwing_rig.safety import MotorSupervisor, hello_is_restart, reset_reason_text
from flapwing_rig.signal_chain import CycleTracker, DeviceClock, FlapTracker, HostTare
from flapwing_sim.ros_common import (
    ERROR,
    OK,
    WARN,
    DiagnosticsPublisher,
    StatusReport,
    cycle_qos,
    init_ros,
    sample_qos,
    spin_node,
)

__all__ = ['LinkState', 'RigNode', 'RigNodeConfig', 'main']

_NS: Final = 1_000_000_000
# Frames taken from the device per step of a poll (the time budget is checked between steps).
POLL_CHUNK: Final = 16
_SATURATION: Final = int(Status.SATURATION_X | Status.SATURATION_Z)
_TARED: Final = int(Status.TARED)
_RAMPING: Final = int(Status.RAMPING)
_TARE_ACTIVE: Final = int(Status.TARE_ACTIVE)
CLOCK_SETTLE_S: Final = 0.25
"""Device time over which the first clock offset of a link is taken (its samples are held
back; the motor is stopped and disarmed at link start anyway) [s]."""


class LinkState(enum.StrEnum):
    """Connection state of the node's device."""

    CLOSED = 'closed'
    UP = 'up'
    RECONNECTING = 'reconnecting'
    ENDED = 'ended'  # replay finished: no reconnect


# ---------------------------------------------------------------------------------------------
# The node
# ---------------------------------------------------------------------------------------------
@dataclass
class _TareJob:
    """A running tare (device or host)."""

    mode: str
    deadline: float
    future: Future
    seq: int = -1
    acked: bool = False
    seen_active: bool = False
    samples_after_ack: int = 0


class RigNode(LifecycleNode):
    """The rig lifecycle node (see the module docstring and docs/rig-node.md).

    Args:
        node_name: Node name (default ``rig``).
        **kwargs: Passed to ``rclpy.lifecycle.Node`` (``context``, ``namespace``,
            ``parameter_overrides``, ...).

    Raises:
        ConfigError: A parameter is invalid (the node refuses to start).
    """

    def __init__(self, node_name: str = 'rig', **kwargs: Any) -> None:
        super().__init__(node_name, **kwargs)
        try:
            cfg = self.config = self._base_config = declare_rig_parameters(self)
        except ConfigError:
            LifecycleNode.destroy_node(self)  # release the half-built node's handles
            raise
        self.device: StreamingDevice | None = None
        self.hello: Hello | None = None
        self.link = LinkState.CLOSED
        self.supervisor = MotorSupervisor(
            cfg.limits, cfg.watchdog_timeout_s, cfg.ack_timeout_s, cfg.ack_retries
        )
        self.clock_map = DeviceClock(cfg.clock_resync_threshold_s, settle_s=CLOCK_SETTLE_S)
        self.flap = FlapTracker(cfg.calibration, cfg.flap_phase_offset_rad, cfg.flap_rate_window)
        self.cycles = CycleTracker(cfg.settle_rel_tol, cfg.settle_abs_tol_n)
        self.host_tare = HostTare(cfg.tare_samples)
        self.active = False
        self.reconnects = 0
        self.device_resets = 0  # HELLOs that said the device restarted on a running link
        self.reconnect_attempts = 0
        self.last_lost_reason = ''
        # The node's own event times (time.monotonic(); -inf: never), for latency checks.
        self.last_trip_monotonic = -math.inf
        self.last_lost_monotonic = -math.inf
        self.reconnect_attempt_times: collections.deque[float] = collections.deque(maxlen=64)
        self._last_status_int = 0
        self.samples_processed = 0
        self.samples_settling = 0
        self.saturated_samples = 0
        self._last_rx = -math.inf
        self._samples_this_link = 0
        self._heartbeats = 0
        # Longest interval between two heartbeats written [s] (diagnostics): the host side of a
        # device-watchdog trip (a stalled executor or a starved process shows up here).
        self._heartbeat_last: float | None = None
        self.heartbeat_max_gap_s = 0.0
        self._tare: _TareJob | None = None
        self._closing = False
        self._reject_log = RejectLogThrottle(1.0)
        self._last_device_seq = -1
        self._max_frames = 64
        self._poll_budget_s = 0.01
        self._reconnect_thread: threading.Thread | None = None
        self._reconnect_stop = threading.Event()
        self._reconnect_result: Hello | None = None
        self._reconnect_error = ''
        self._reconnect_lock = threading.Lock()
        self._rig_pubs: dict[str, Any] = {}
        self._rig_entities: list[Any] = []
        self._rig_timers: list[Any] = []
        self._msg_wrench = WrenchStamped()
        self._msg_wrench.header.frame_id = cfg.frame_id
        self._msg_flap = FlapState()
        self._msg_flap.header.frame_id = cfg.frame_id
        self._msg_power = Power()
        self._msg_power.header.frame_id = cfg.frame_id
        self._wblock: list[Any] = [0, 0.0, 0.0, 0]  # stamp sum, fx, fz, n
        self._sblock: list[Any] = [0, 0.0, 0.0, 0.0, 0.0, 0]  # stamp sum, V, I, P_el, P_mech, n
        self._diag_prev: dict[str, float] = {}
        self._diag = DiagnosticsPublisher(
            self, hardware_id=self._hardware_id(), period_s=cfg.diagnostics_period_s
        )
        self._diag.add('device', self._diag_device)
        self._diag.add('motor', self._diag_motor)
        self._autostart_timer = None
        if cfg.autostart:
            self._autostart_timer = self.create_timer(0.01, self._autostart)

    # ------------------------------------------------------------------ lifecycle
    def _autostart(self) -> None:
        if self._autostart_timer is not None:
            self.destroy_timer(self._autostart_timer)
            self._autostart_timer = None
        if self.trigger_configure() != TransitionCallbackReturn.SUCCESS:
            self.get_logger().error('autostart: configure failed; the node stays unconfigured')
            return
        if self.trigger_activate() != TransitionCallbackReturn.SUCCESS:
            self.get_logger().error('autostart: activate failed; the node stays inactive')

    def on_configure(self, state: State) -> TransitionCallbackReturn:
        """Open the device, run the handshake, check the protocol; start polling."""
        log = self.get_logger()
        self._closing = False
        try:  # calibration_file: its values over calibration.* (read at every configure)
            self.config, cal_file = apply_calibration_file(self._base_config)
        except CalibrationError as err:
            log.error(f'configure: {err}')
            return TransitionCallbackReturn.FAILURE
        cfg = self.config
        self.flap = FlapTracker(cfg.calibration, cfg.flap_phase_offset_rad, cfg.flap_rate_window)
        try:
            device = make_device(cfg.device)
        except (ConfigError, DeviceError, OSError) as err:
            log.error(f'configure: cannot create the {cfg.device.backend} device: {err}')
            return TransitionCallbackReturn.FAILURE
        try:
            device.open()
            hello = device.handshake(cfg.device.handshake_timeout_s)
        except DeviceError as err:
            device.close()
            log.error(f'configure: {err}')
            return TransitionCallbackReturn.FAILURE
        problem = self._check_hello(hello)
        if problem:
            device.close()
            log.error(f'configure: {problem}')
            return TransitionCallbackReturn.FAILURE
        if cal_file is not None:
            firmware = '.'.join(map(str, hello.firmware))
            diff = cal_file.identity_mismatch(hello.model, firmware, hello.device_id)
            if diff:
                log.warning(
                    f'calibration file {cal_file.path!r} was measured on another device '
                    f'({"; ".join(diff)}): loaded anyway, recalibrate this device'
                )
            log.info(
                f'calibration from {cal_file.path!r} ({cal_file.created or "undated"}): '
                f'{", ".join(sorted(cal_file.values))}'
            )
        self.device = device
        self._create_interfaces()
        self._connected(hello)
        log.info(
            f'configured: {device.backend} device {device.port!r}: {hello.model} firmware '
            f'{".".join(map(str, hello.firmware))}, protocol v{hello.protocol_version}, '
            f'{hello.sample_rate_hz} Hz, device watchdog {hello.watchdog_ms} ms'
        )
        return super().on_configure(state)

    def on_activate(self, state: State) -> TransitionCallbackReturn:
        """Start publishing and accepting motor commands (disarmed until a STOP command)."""
        self.cycles.restart_index()
        self._clear_blocks()
        self.supervisor.trip('activated')
        self.active = True
        ret = super().on_activate(state)
        self.get_logger().info(
            'activated: publishing rig/*, accepting rig/motor_command; disarmed until a STOP '
            'command'
        )
        return ret

    def on_deactivate(self, state: State) -> TransitionCallbackReturn:
        """Stop the motor; stop publishing."""
        self._trip('deactivated')
        self._send_stop()
        self.active = False
        self.get_logger().info('deactivated: motor stopped')
        return super().on_deactivate(state)

    def on_cleanup(self, state: State) -> TransitionCallbackReturn:
        """Stop the motor and close the device."""
        self.shutdown_device('cleanup')
        return super().on_cleanup(state)

    def on_shutdown(self, state: State) -> TransitionCallbackReturn:
        """Stop the motor and close the device (from any state)."""
        self.shutdown_device('shutdown')
        return super().on_shutdown(state)

    def on_error(self, state: State) -> TransitionCallbackReturn:
        """Stop the motor, close the device; back to unconfigured."""
        self.get_logger().error('error processing: stopping the motor and closing the device')
        self.shutdown_device('error')
        return TransitionCallbackReturn.SUCCESS

    def shutdown_device(self, why: str) -> None:
        """Stop the motor, stop the reconnect worker, destroy the interfaces, close the device.

        Safe to call in any state and more than once (also used on SIGINT).
        """
        self._closing = True  # a failing STOP must not start a reconnect now
        self.supervisor.trip('deactivated')
        self._send_stop()
        self.active = False
        self._stop_reconnect()
        self._fail_tare('the device was closed')
        with contextlib.suppress(Exception):  # the ROS context may already be shut down
            self._destroy_interfaces()
        if self.device is not None:
            self.device.close()
            text = f'{why}: motor stopped, device closed'
            if self.context.ok():
                self.get_logger().info(text)
            else:  # after SIGINT the context is gone, and with it /rosout
                print(f'[rig] {text}', file=sys.stderr, flush=True)
        self.device = None
        self.link = LinkState.CLOSED

    def destroy_node(self) -> None:
        """Close the device before the node goes (idempotent)."""
        with contextlib.suppress(Exception):
            self.shutdown_device('destroy')
        self._diag.destroy()
        super().destroy_node()

    # ------------------------------------------------------------------ set-up
    def _hardware_id(self) -> str:
        d = self.config.device
        if d.backend == 'virtual':
            return 'virtual'
        return f'{d.backend}:{d.port}'

    def _check_hello(self, hello: Hello) -> str:
        wd = hello.watchdog_ms / 1000.0
        if wd > 0 and self.config.heartbeat_period_s > wd / 2.0:
            return (
                f'parameter heartbeat_period_s={self.config.heartbeat_period_s} cannot keep the '
                f"device's {hello.watchdog_ms} ms watchdog fed (use <= {wd / 4.0:g} s)"
            )
        if wd > 0 and self.config.heartbeat_period_s > wd / 4.0:
            self.get_logger().warning(
                f'heartbeat_period_s={self.config.heartbeat_period_s} is longer than a quarter '
                f'of the device watchdog ({hello.watchdog_ms} ms)'
            )
        if hello.watchdog_ms == 0:
            self.get_logger().warning(
                'the device announces no watchdog (watchdog_ms 0): motor commands will be refused'
            )
        return ''

    def _create_interfaces(self) -> None:
        cfg = self.config
        sq = sample_qos(cfg.sample_queue_depth)
        self._rig_pubs = {
            'wrench': self.create_lifecycle_publisher(WrenchStamped, 'rig/wrench', sq),
            'flap_state': self.create_lifecycle_publisher(FlapState, 'rig/flap_state', sq),
            'power': self.create_lifecycle_publisher(Power, 'rig/power', sq),
            'cycle': self.create_lifecycle_publisher(CycleMetrics, 'rig/cycle', cycle_qos()),
            # Raw SAMPLE fields per poll batch (calibration); built only while subscribed.
            'raw': self.create_lifecycle_publisher(Float64MultiArray, 'rig/raw', sq),
        }
        tare_group = MutuallyExclusiveCallbackGroup()  # the tare coroutine waits on the poll timer
        self._rig_entities = [
            self.create_subscription(
                MotorCommand, 'rig/motor_command', self._on_motor_command, cycle_qos()
            ),
            self.create_service(Trigger, 'rig/stop', self._on_stop),
            self.create_service(Trigger, 'rig/tare', self._on_tare, callback_group=tare_group),
        ]
        self._rig_timers = [
            self.create_timer(1.0 / cfg.poll_rate_hz, self._on_poll),
            self.create_timer(cfg.heartbeat_period_s, self._on_heartbeat),
        ]

    def _destroy_interfaces(self) -> None:
        for timer in self._rig_timers:
            self.destroy_timer(timer)
        self._rig_timers = []
        for entity in self._rig_entities:
            if hasattr(entity, 'srv_type'):
                self.destroy_service(entity)
            else:
                self.destroy_subscription(entity)
        self._rig_entities = []
        for pub in self._rig_pubs.values():
            self.destroy_lifecycle_publisher(pub)
        self._rig_pubs = {}

    def _connected(self, hello: Hello) -> None:
        """A (re)connection completed its handshake: restart the per-link state."""
        self.hello = hello
        self.link = LinkState.UP
        # 4x the nominal frames per poll: a backlog drains at 4x real time.
        self._max_frames = max(64, round(4 * hello.sample_rate_hz / self.config.poll_rate_hz))
        # ... and at most one poll period (a quarter of the heartbeat period if shorter).
        self._poll_budget_s = min(1.0 / self.config.poll_rate_hz,
                                  0.25 * self.config.heartbeat_period_s)  # fmt: skip
        self.clock_map.reset()
        self.flap.reset()
        self.cycles.reset()
        self._clear_blocks()
        self._samples_this_link = 0
        self._last_device_seq = -1
        self._last_rx = time.monotonic()
        self.supervisor.new_link()
        # A device this node did not start may still run an old command (a previous node
        # process was killed within the device watchdog period): stop it. STOP keeps the
        # device's latched bits, and the node stays disarmed.
        self._send_stop()

    def _clear_blocks(self) -> None:
        self._wblock[:] = [0, 0.0, 0.0, 0]
        self._sblock[:] = [0, 0.0, 0.0, 0.0, 0.0, 0]

    # ------------------------------------------------------------------ device I/O
    def _on_heartbeat(self) -> None:
        if self.link is not LinkState.UP or self.device is None:
            self._heartbeat_last = None  # a link gap is not a stall
            return
        self._heartbeats = (self._heartbeats + 1) & 0xFFFFFFFF
        try:
            self.device.send(Heartbeat(self._heartbeats))
        except DeviceError as err:
            self._lost(f'heartbeat: {err}')
            return
        now = time.monotonic()
        last, self._heartbeat_last = self._heartbeat_last, now
        if last is not None and now - last > self.heartbeat_max_gap_s:
            self.heartbeat_max_gap_s = now - last
            wd = self.hello.watchdog_ms / 1000.0 if self.hello is not None else 0.0
            if wd > 0.0 and now - last > 0.5 * wd:
                self.get_logger().warning(
                    f'heartbeat {1e3 * (now - last):.0f} ms after the previous one (device '
                    f'watchdog {1e3 * wd:.0f} ms): this process or its executor was stalled'
                )

    def _send_stop(self) -> None:
        if self.link is not LinkState.UP or self.device is None:
            return
        # The node's own STOP does not re-arm the supervisor (only a STOP command does).
        try:
            self.device.send(DeviceMotorCommand(MotorMode.STOP))
        except DeviceError as err:
            self._lost(f'STOP: {err}')

    def _trip(self, reason: str) -> None:
        was_armed = self.supervisor.armed
        if self.supervisor.running:
            self.last_trip_monotonic = time.monotonic()
        if self.supervisor.trip(reason):
            self.get_logger().warning(f'motor stopped: {reason}; disarmed until a STOP command')
        elif was_armed and reason not in ('activated', 'deactivated'):
            self.get_logger().info(f'disarmed ({reason}): the next command must be STOP')
        self._send_stop()

    def _on_poll(self) -> None:
        now = time.monotonic()
        if self.link is LinkState.RECONNECTING:
            self._check_reconnect()
            return
        device = self.device
        if self.link is not LinkState.UP or device is None:
            return
        # Bounded in frames and in time: after a stall the backlog is worked off over several
        # polls, so the heartbeat timer (same executor) keeps its period. Heartbeats
        # deliberately stay on the executor: a hung executor must stop feeding the device's
        # watchdog. The time bound matters on a loaded machine, where publishing a frame's
        # messages to several subscribers took ~1 ms: 80 frames in one poll held the
        # heartbeat 240-280 ms (seen with the emulated chip beside the whole demo graph).
        # The first batch of a link is drained whole: the clock offset comes from its newest
        # sample and the arrival of the newest bytes, which only match when nothing is left
        # behind (a partial first batch would make every later batch look early).
        deadline = now + self._poll_budget_s
        taken = 0
        read_all = True  # False when the poll stopped at its bound with frames left unread
        while True:
            limit = min(POLL_CHUNK, self._max_frames - taken) if self.clock_map.synced else None
            try:
                frames = device.poll(limit)
            except DeviceLostError as err:
                self._lost(str(err))
                return
            if not frames:
                break
            taken += len(frames)
            self._last_rx = now
            self._process(device, frames)
            if self.link is not LinkState.UP or self.device is not device:
                return
            if limit is None or len(frames) < limit:
                break
            if taken >= self._max_frames or time.monotonic() >= deadline:
                read_all = False
                break
        if not taken and now - self._last_rx > self.config.link_timeout_s:
            self._lost(f'no data for {self.config.link_timeout_s:g} s')
            return
        # An ACK may still wait in an unread backlog: no_ack then allows more time.
        reason = self.supervisor.check_timeouts(now, input_read=read_all)
        if reason:
            self._trip(reason)
        else:
            self._resend(now)
        tare = self._tare
        if tare is not None and now > tare.deadline:
            self._fail_tare(f'not finished within tare.timeout_s={self.config.tare_timeout_s:g}')

    def _resend(self, now: float) -> None:
        """Re-send the motor command in force when its ACK is overdue (bounded retries)."""
        frame = self.supervisor.resend_due(now)
        if frame is None or self.device is None:
            return
        try:
            seq = self.device.send(frame)
        except DeviceError as err:
            self._lost(f'motor command re-send: {err}')
            return
        self.supervisor.resent(frame, seq, now)
        self.get_logger().debug(f'motor command re-sent as seq {seq}: no ACK yet for {frame}')

    def _process(self, device: StreamingDevice, frames: list[Any]) -> None:
        times = [f.device_time_us for f in frames if type(f) is Sample]
        stamps: list[int] = []
        if times:
            # Arrival of the newest sample: the reader thread's receive time of the newest
            # bytes, not the (later) poll time, so a busy or backlogged node does not look late.
            ros_now = self.get_clock().now().nanoseconds
            rx = device.last_rx_monotonic
            age = max(0.0, time.monotonic() - rx) if math.isfinite(rx) else 0.0
            stamps = self.clock_map.map_batch(times, ros_now - round(age * 1e9))
            if not stamps:  # the clock of a new link is settling: hold these samples back
                self.samples_settling += len(times)
        k = 0
        raw_pub = self._rig_pubs.get('raw') if stamps and self.active else None
        raw: list[tuple[float, ...]] | None = None
        if raw_pub is not None and raw_pub.get_subscription_count() > 0:
            raw = []
        for frame in frames:
            if type(frame) is Sample:
                if not stamps:
                    self._last_device_seq = frame.seq
                    continue
                if raw is not None:
                    raw.append(
                        (frame.device_time_us, frame.load_x_counts, frame.load_z_counts,
                         frame.flap_counts, frame.tach_count, frame.tach_period_us,
                         frame.motor_voltage_mv, frame.motor_current_ma, int(frame.status),
                         stamps[k] * 1e-9)
                    )  # fmt: skip
                self._sample(frame, stamps[k])
                k += 1
                if self.link is not LinkState.UP:
                    return
            elif type(frame) is Ack:
                self._ack(frame)
            elif type(frame) is Nack:
                self._nack(frame)
            elif type(frame) is Hello:
                self._hello_frame(frame, self._last_device_seq)
            self._last_device_seq = frame.seq
        if raw and raw_pub is not None and self.active:
            raw_pub.publish(raw_message(raw))

    def _sample(self, s: Sample, stamp_ns: int) -> None:
        # Hot path (2 kHz): plain ints for the status bits (IntFlag arithmetic is slow).
        cfg = self.config
        status = int(s.status)
        self._last_status_int = status
        self.samples_processed += 1
        self._samples_this_link += 1
        if status & _SATURATION:
            self.saturated_samples += 1
        fx, fz = cfg.calibration.loads(
            s.load_x_counts, s.load_z_counts, device_tared=bool(status & _TARED)
        )
        if self.host_tare.active or self.host_tare.offset_n != (0.0, 0.0):
            fx, fz = self.host_tare.apply(fx, fz)
        flap = self.flap.update(stamp_ns // 1000, s.flap_counts, s.tach_count, s.tach_period_us)
        volts = s.motor_voltage_mv * 1e-3
        amps = s.motor_current_ma * 1e-3
        p_el = volts * amps
        p_mech = math.nan
        if cfg.estimate_mechanical_power:
            p_mech = (
                cfg.mechanism_efficiency * max(p_el - cfg.friction_power_w, 0.0)
                if flap.frequency_hz > 0
                else 0.0
            )
        trip = self.supervisor.on_sample(status, fx, fz)
        if trip:
            self._trip(trip)
        cycle = self.cycles.update(
            stamp_ns, flap.cycle_start, fx, fz, flap.frequency_hz, p_mech, p_el,
            bool(status & _RAMPING),
        )  # fmt: skip
        if self._tare is not None:
            self._tare_sample(status)
        if not self.active:
            return
        pubs = self._rig_pubs
        # rig/wrench: block means over publish_decimation samples, stamped at the block's mean
        # time (integer ns: a float sum of ns stamps would lose ~256 ns).
        nw = cfg.publish_decimation
        if nw == 1:
            fill_wrench(self._msg_wrench, stamp_ns, fx, fz)
            pubs['wrench'].publish(self._msg_wrench)
        else:
            w = self._wblock
            w[0] += stamp_ns
            w[1] += fx
            w[2] += fz
            w[3] += 1
            if w[3] >= nw:
                fill_wrench(self._msg_wrench, w[0] // nw, w[1] / nw, w[2] / nw)
                pubs['wrench'].publish(self._msg_wrench)
                w[:] = [0, 0.0, 0.0, 0]
        # rig/power (block means) and rig/flap_state (the block's last sample) every
        # state_decimation samples.
        ns = cfg.state_decimation
        b = self._sblock
        b[0] += stamp_ns
        b[1] += volts
        b[2] += amps
        b[3] += p_el
        b[4] += p_mech
        b[5] += 1
        if b[5] >= ns:
            fill_power(self._msg_power, b[0] // ns, b[1] / ns, b[2] / ns, b[3] / ns, b[4] / ns)
            fill_flap_state(
                self._msg_flap,
                stamp_ns,
                flap.angle_rad,
                flap.rate_rad_s,
                flap.phase_rad,
                flap.frequency_hz,
                volts,
                self.cycles.completed,
            )
            pubs['power'].publish(self._msg_power)
            pubs['flap_state'].publish(self._msg_flap)
            b[:] = [0, 0.0, 0.0, 0.0, 0.0, 0]
        if cycle is not None:
            pubs['cycle'].publish(cycle_metrics(cycle, cfg.frame_id))

    @property
    def last_status(self) -> Status:
        """Status word of the last sample processed."""
        return Status(self._last_status_int)

    def _ack(self, frame: Ack) -> None:
        if frame.acked_type == FrameType.MOTOR:
            self.supervisor.on_ack(frame.acked_seq)
        elif (
            frame.acked_type == FrameType.TARE
            and self._tare is not None
            and self._tare.seq == frame.acked_seq
        ):
            self._tare.acked = True

    def _nack(self, frame: Nack) -> None:
        if frame.nacked_type == FrameType.MOTOR:
            detail = self.supervisor.on_nack(frame.nacked_seq, frame.reason)
            if detail:
                self.get_logger().warning(f'motor command rejected by the device: {detail}')
        elif (
            frame.nacked_type == FrameType.TARE
            and self._tare is not None
            and self._tare.seq == frame.nacked_seq
        ):
            self._fail_tare(f'the device refused the tare ({frame.reason.name})')

    def _hello_frame(self, hello: Hello, prev_seq: int) -> None:
        if self._samples_this_link == 0 or not hello_is_restart(prev_seq, hello.seq):
            # The handshake HELLO, or the answer to a repeated GET_VERSION: its sequence
            # number continues the device's stream, so the device did not restart.
            return
        self.device_resets += 1
        reason = reset_reason_text(hello.reset_reason)
        # any restart is a stop the node did not command (it disarms); the chip's own hang
        # guard (watchdog) or a brown-out is a fault worth an error
        log = (
            self.get_logger().warning
            if reason in ('power_on', 'external')
            else self.get_logger().error
        )
        log(
            f'the device announced itself again ({hello.model}) with sequence number '
            f'{hello.seq} after {prev_seq}: it restarted (reset reason: {reason}); motor '
            'stopped, disarmed until a STOP command'
        )
        self._trip('device_reset')
        self.hello = hello
        self.clock_map.reset()
        self.flap.reset()
        self.cycles.reset()
        self._samples_this_link = 0

    # ------------------------------------------------------------------ loss and reconnect
    def _lost(self, reason: str) -> None:
        if self.link is not LinkState.UP:
            return
        if self._closing:
            self.link = LinkState.CLOSED
            return
        self.last_lost_reason = reason
        self.last_lost_monotonic = time.monotonic()
        if self.supervisor.running:
            self.last_trip_monotonic = self.last_lost_monotonic
        was_running = self.supervisor.trip('device_lost')
        self._fail_tare('the device was lost')
        log = self.get_logger()
        motor = ' (the device stops the motor on link loss)' if was_running else ''
        if self.config.device.backend == 'replay':
            self.link = LinkState.ENDED
            log.warning(f'replay ended: {reason}')
            return
        log.error(f'device lost: {reason}; motor stopped{motor}; reconnecting')
        self.link = LinkState.RECONNECTING
        self._start_reconnect()

    def _start_reconnect(self) -> None:
        device = self.device
        assert device is not None
        self._reconnect_stop.clear()
        with self._reconnect_lock:
            self._reconnect_result = None
        self._reconnect_thread = threading.Thread(
            target=self._reconnect_worker, args=(device,), name='rig-reconnect', daemon=True
        )
        self._reconnect_thread.start()

    def _reconnect_worker(self, device: StreamingDevice) -> None:
        cfg = self.config
        delay = cfg.reconnect_backoff_initial_s
        device.close()
        while not self._reconnect_stop.wait(delay):
            with self._reconnect_lock:
                self.reconnect_attempts += 1
                self.reconnect_attempt_times.append(time.monotonic())
            try:
                device.open()
                hello = device.handshake(cfg.device.handshake_timeout_s)
            except DeviceError as err:
                device.close()
                with self._reconnect_lock:
                    self._reconnect_error = str(err)
                delay = min(max(2.0 * delay, 0.01), cfg.reconnect_backoff_max_s)
                continue
            with self._reconnect_lock:
                self._reconnect_result = hello
            return

    def _check_reconnect(self) -> None:
        with self._reconnect_lock:
            hello = self._reconnect_result
            self._reconnect_result = None
        if hello is None:
            return
        problem = self._check_hello(hello)
        if problem:
            self.get_logger().error(f'reconnect: {problem}')
        self.reconnects += 1
        self._connected(hello)
        assert self.device is not None
        self.get_logger().info(
            f'reconnected to {self.device.port!r} ({hello.model}); the motor stays stopped: '
            'disarmed until a STOP command'
        )

    def _stop_reconnect(self) -> None:
        self._reconnect_stop.set()
        thread = self._reconnect_thread
        if thread is not None and thread is not threading.current_thread():
            thread.join(self.config.device.handshake_timeout_s + 1.0)
        self._reconnect_thread = None

    # ------------------------------------------------------------------ commands and services
    def _on_motor_command(self, msg: MotorCommand) -> None:
        mode, value, ramp = motor_command_fields(msg)
        now = time.monotonic()
        hello = self.hello
        link_up = self.link is LinkState.UP and self.device is not None
        unavailable = unavailable_reason(link_up, hello, self.active)
        frequency_mode = hello is not None and bool(hello.capabilities & Capability.FREQUENCY_MODE)
        decision = self.supervisor.request(
            mode, value, ramp, now, unavailable=unavailable, frequency_mode=frequency_mode
        )
        if decision.action == 'reject':
            # Once per reason per second (own throttle: rclpy's inspects the caller's frame
            # and stats files on every call).
            reason = decision.reason
            if self._reject_log.should_log(reason, now):
                self.get_logger().warning(
                    f'motor command rejected ({reason}): {decision.detail} '
                    f'({self.supervisor.rejected.get(reason, 0)} {reason} so far)'
                )
            return
        if decision.action == 'refresh' or decision.frame is None or self.device is None:
            return
        was_running, was_armed = self.supervisor.running, self.supervisor.armed
        try:
            seq = self.device.send(decision.frame)
        except DeviceError as err:
            self._lost(f'motor command: {err}')
            return
        self.supervisor.sent(decision.frame, seq, now)
        # INFO on state changes only (armed, started, stopped); set-point changes at DEBUG.
        line = command_log(decision.frame, was_running, was_armed)
        if line is not None:
            level, text = line
            log = self.get_logger()
            (log.info if level == INFO else log.debug)(text)

    def _on_stop(self, request: Trigger.Request, response: Trigger.Response) -> Trigger.Response:
        del request
        if self.supervisor.running:
            self.last_trip_monotonic = time.monotonic()
        was_running = self.supervisor.trip('stop_service')
        self._send_stop()
        response.success = True
        if self.link is LinkState.UP:
            response.message = 'motor stopped' if was_running else 'motor was not running'
        else:
            response.message = 'device not connected (the device stops the motor on link loss)'
        self.get_logger().info(f'rig/stop: {response.message}')
        return response

    async def _on_tare(
        self, request: Trigger.Request, response: Trigger.Response
    ) -> Trigger.Response:
        del request
        problem = ''
        if self.link is not LinkState.UP or self.device is None or self.hello is None:
            problem = 'no device connected'
        elif self._tare is not None:
            problem = 'a tare is already running'
        elif self.supervisor.running:
            problem = 'the motor is running: stop it before taring'
        if problem:
            response.success = False
            response.message = problem
            return response
        assert self.hello is not None
        assert self.device is not None
        mode = self.config.tare_mode
        can_device = bool(self.hello.capabilities & Capability.DEVICE_TARE)
        if mode == 'auto':
            mode = 'device' if can_device else 'host'
        if mode == 'device' and not can_device:
            response.success = False
            response.message = 'tare.mode is device but the device has no tare capability'
            return response
        n = self.config.tare_samples
        job = _TareJob(mode, time.monotonic() + self.config.tare_timeout_s, Future())
        if mode == 'device':
            try:
                job.seq = self.device.send(Tare(n))
            except DeviceError as err:
                self._lost(f'tare: {err}')
                response.success = False
                response.message = f'device lost: {err}'
                return response
        else:
            self.host_tare.start()
        self._tare = job
        result = await job.future
        ok, message = result if isinstance(result, tuple) else (False, 'tare cancelled')
        response.success = bool(ok)
        response.message = str(message)
        self.get_logger().info(f'rig/tare: {response.message}')
        return response

    def _tare_sample(self, status: int) -> None:
        job = self._tare
        assert job is not None
        if job.mode == 'host':
            if not self.host_tare.active:
                ox, oz = self.host_tare.offset_n
                self._finish_tare(
                    True,
                    f'host tare over {self.host_tare.samples} samples: offsets '
                    f'thrust {ox:.6g} N, lift {oz:.6g} N',
                )
            return
        if not job.acked:
            return
        job.samples_after_ack += 1
        if status & _TARE_ACTIVE:
            job.seen_active = True
            return
        if (job.seen_active or job.samples_after_ack > self.config.tare_samples) and (
            status & _TARED
        ):
            self.host_tare.clear()  # the device now subtracts its own offset
            self._finish_tare(True, f'device tare over {self.config.tare_samples} samples')

    def _finish_tare(self, ok: bool, message: str) -> None:
        job = self._tare
        self._tare = None
        if job is not None and not job.future.done():
            job.future.set_result((ok, message))

    def _fail_tare(self, message: str) -> None:
        if self._tare is not None:
            if self._tare.mode == 'host':
                self.host_tare.cancel()
            self._finish_tare(False, message)

    # ------------------------------------------------------------------ diagnostics
    def _diag_device(self, rep: StatusReport) -> StatusReport:
        device = self.device
        rep.add('backend', self.config.device.backend)
        rep.add('link', self.link.value)
        if device is None:
            rep.message = 'unconfigured (no device open)'
            return rep
        st = device.stats()
        now = time.monotonic()
        prev = self._diag_prev
        dt = now - prev.get('t', now)
        rate = (st.samples_received - prev.get('samples', 0)) / dt if dt > 0 else math.nan
        dec = st.decoder
        rep.add('port', device.port)
        hello = self.hello
        if hello is not None:
            rep.add('model', hello.model)
            rep.add('firmware', '.'.join(map(str, hello.firmware)))
            rep.add('device_id', hello.device_id)
            rep.add('protocol_version', hello.protocol_version)
            rep.add('sample_rate_hz', hello.sample_rate_hz)
            rep.add('device_watchdog_ms', hello.watchdog_ms)
            rep.add('reset_reason', reset_reason_text(hello.reset_reason))
        rep.add('device_resets', self.device_resets)
        rep.add('frame_rate_hz', rate)
        rep.add('samples_received', st.samples_received)
        rep.add('frames_received', st.frames_received)
        rep.add('frames_lost', dec.frames_lost)
        rep.add('seq_gaps', dec.seq_gaps)
        rep.add('rejected_total', dec.rejected)
        for reason in RejectReason:
            rep.add(f'rejected.{reason.value}', getattr(dec, reason.value))
        rep.add('bytes_skipped', dec.bytes_skipped)
        rep.add('queue_dropped', st.frames_dropped)
        rep.add('opens', st.opens)
        rep.add('losses', st.losses)
        rep.add('reconnects', self.reconnects)
        with self._reconnect_lock:
            rep.add('reconnect_attempts', self.reconnect_attempts)
            rep.add('reconnect_error', self._reconnect_error)
        rep.add('last_lost_reason', self.last_lost_reason)
        rep.add('status_word', f'0x{int(self.last_status):04x}')
        rep.add('status_flags', '|'.join(f.name or '' for f in Status if self.last_status & f))
        rep.add('saturated_samples', self.saturated_samples)
        rep.add('samples_processed', self.samples_processed)
        rep.add('samples_settling', self.samples_settling)
        offset = self.clock_map.offset_ns
        rep.add('clock_offset_s', math.nan if offset is None else offset / _NS)
        rep.add('clock_resyncs', self.clock_map.resyncs)
        rep.add('clock_resyncs_early', self.clock_map.resyncs_early)
        rep.add('frames_discarded', st.frames_discarded)
        rep.add('heartbeats_sent', self._heartbeats)
        rep.add('heartbeat_max_gap_s', self.heartbeat_max_gap_s)
        worse = (
            dec.frames_lost > prev.get('lost', 0)
            or dec.rejected > prev.get('rejected', 0)
            or st.frames_dropped > prev.get('dropped', 0)
        )
        self._diag_prev = {
            't': now,
            'samples': st.samples_received,
            'lost': dec.frames_lost,
            'rejected': dec.rejected,
            'dropped': st.frames_dropped,
        }
        if self.link is not LinkState.UP:
            rep.level = ERROR
            rep.message = f'device {self.link.value}: {self.last_lost_reason}'
        elif self.last_status & (Status.SATURATION_X | Status.SATURATION_Z):
            rep.level = WARN
            rep.message = 'load channel saturated'
        elif worse:
            rep.level = WARN
            rep.message = 'frames lost or rejected since the last report'
        else:
            rep.level = OK
            rep.message = f'streaming {rate:.0f} Hz'
        return rep

    def _diag_motor(self, rep: StatusReport) -> StatusReport:
        sup = self.supervisor
        cmd = sup.command
        rep.add('running', sup.running)
        rep.add('mode', MotorMode(cmd.mode).name if cmd is not None else 'STOP')
        rep.add('value', cmd.value if cmd is not None else 0.0)
        rep.add('ramp_rate', cmd.ramp_rate if cmd is not None else 0.0)
        rep.add('armed', sup.armed)
        rep.add('disarm_reason', sup.disarm_reason)
        rep.add('trip_reason', sup.trip_reason)
        rep.add('last_reject', sup.last_reject)
        rep.add('accepted', sup.accepted)
        rep.add('refreshes', sup.refreshes)
        rep.add('ack_resends', sup.resends)
        rep.add('rejected_total', sum(sup.rejected.values()))
        for reason, count in sup.rejected.items():
            rep.add(f'rejected.{reason}', count)
        for reason, count in sup.trips.items():
            rep.add(f'trips.{reason}', count)
        rep.add('watchdog_timeout_s', self.config.watchdog_timeout_s)
        age = time.monotonic() - sup.last_command_monotonic
        rep.add('command_age_s', age if math.isfinite(age) else math.nan)
        rep.add('device_motor_enabled', bool(self.last_status & Status.MOTOR_ENABLED))
        if sup.trip_reason:
            rep.level = WARN
            rep.message = f'stopped by {sup.trip_reason}'
        else:
            rep.level = OK
            rep.message = 'running' if sup.running else 'stopped'
        return rep


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of ``ros2 run flapwing_rig rig``; returns the exit status (2: bad parameter)."""
    args = list(sys.argv if argv is None else ['rig', *argv])
    init_ros(args=args)
    try:
        node = RigNode()
    except ConfigError as err:
        print(f'rig: refusing to start: {err}', file=sys.stderr, flush=True)
        rclpy.try_shutdown()
        return 2
    # Stop the motor first, through the device (the ROS context may already be shut down).
    return spin_node(node, before_destroy=lambda: node.shutdown_device('shutdown (signal)'))


if __name__ == '__main__':
    sys.exit(main())
