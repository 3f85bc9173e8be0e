"""ROS-free motor safety logic of the rig node: command limits, the watchdog and trip latching.

:class:`MotorSupervisor` decides, for every motor command the node receives, whether it is sent
to the device, only refreshes the watchdog, or is rejected (with a reason; the motor state is then
unchanged). It also decides when the node must stop the motor by itself (a *trip*):

=================== ======================================================================
trip reason         cause
=================== ======================================================================
command_timeout     no motor command for ``watchdog_timeout_s`` while the motor runs
no_ack              the device did not acknowledge a command within ``ack_timeout_s``
over_force          abs(thrust) or abs(lift) above ``limits.over_force_n``, motor running
device_watchdog     the device reports WATCHDOG_TRIPPED (its own watchdog or a link loss)
device_stall        the device reports STALL
device_over_force   the device reports OVER_FORCE
device_over_current the device reports OVER_CURRENT
device_stopped      the device reports the driver disabled without a latched reason
device_lost         the device went away (the firmware stops the motor on link loss)
device_reset        the device announced itself again (rebooted) while the motor ran
stop_service        ``rig/stop`` was called
deactivated         the node left the active state
=================== ======================================================================

Arming (MotorCommand.msg, docs/rig-node.md): the supervisor starts **disarmed** (a new node
process, or a node that was just activated, never drives the motor from a command stream it
did not see start), and every stop the rig did not get a STOP command for (any trip above,
including ``rig/stop``, a lost or reset device and deactivation) disarms it again. While
disarmed, every non-STOP command is rejected with reason ``disarmed``; a STOP command on
``rig/motor_command`` arms it. So a controller that keeps streaming its last set-point across a
watchdog trip, a reconnect or a node restart cannot start the motor: it has to send STOP first.
A device that reports a newly latched WATCHDOG_TRIPPED/STALL/OVER_FORCE/OVER_CURRENT bit has
stopped the motor by itself, which counts the same way.

ACK retries: a MOTOR command that is not acknowledged within ``ack_timeout_s / (ack_retries +
1)`` is re-sent (the same command under a new sequence number; the device treats a repeat of the
command in force as a no-op) at most ``ack_retries`` times; only when no ACK arrived within
``ack_timeout_s`` of the first send does ``no_ack`` trip. An ACK of a later command also settles
the earlier ones (the device executes commands in order). While the node still has unread
device frames (a backlog after a stall of this process), the ACK may be among them, so
``no_ack`` then waits up to ``BACKLOG_ACK_FACTOR`` x ``ack_timeout_s``.

The supervisor never does I/O: the node sends the frames it returns and reports back
(:meth:`MotorSupervisor.sent`, :meth:`~MotorSupervisor.on_ack`, ...). Times are
``time.monotonic()`` seconds.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Final

from flapwing_rig.errors import ConfigError
from flapwing_rig.protocol import MotorCommand, MotorMode, NackReason, ResetReason, Status

__all__ = [
    'BACKLOG_ACK_FACTOR',
    'REJECT_REASONS',
    'TRIP_REASONS',
    'CommandLimits',
    'Decision',
    'MotorSupervisor',
    'hello_is_restart',
    'reset_reason_text',
]

REJECT_REASONS: Final = (
    'inactive',
    'device_unavailable',
    'bad_mode',
    'not_finite',
    'voltage_range',
    'frequency_range',
    'ramp_range',
    'unsupported_mode',
    'no_device_watchdog',
    'disarmed',
    'device_nack',
)
"""Reasons a motor command can be rejected (diagnostics count each)."""

TRIP_REASONS: Final = (
    'command_timeout',
    'no_ack',
    'over_force',
    'device_watchdog',
    'device_stall',
    'device_over_force',
    'device_over_current',
    'device_stopped',
    'device_lost',
    'device_reset',
    'stop_service',
    'deactivated',
)
"""Reasons the node stops the motor by itself (diagnostics count each)."""

_LATCH_BITS: Final = (
    (Status.WATCHDOG_TRIPPED, 'device_watchdog'),
    (Status.STALL, 'device_stall'),
    (Status.OVER_FORCE, 'device_over_force'),
    (Status.OVER_CURRENT, 'device_over_current'),
)
_LATCH_MASK: Final = int(
    Status.WATCHDOG_TRIPPED | Status.STALL | Status.OVER_FORCE | Status.OVER_CURRENT
)
_ENABLED: Final = int(Status.MOTOR_ENABLED)
BACKLOG_ACK_FACTOR: Final = 2.0
"""``no_ack`` waits this many ``ack_timeout_s`` while unread device frames remain: the node
reads a backlog at up to 4x real time (nodes/rig.py), so the backlog of a stall of up to
1.5 ``ack_timeout_s`` is read within the extra time."""


def _check_range(name: str, value: float, lo: float, hi: float) -> None:
    if isinstance(value, bool) or not isinstance(value, int | float) or not lo <= value <= hi:
        msg = f'{name}={value!r} is outside [{lo:g}, {hi:g}]'
        raise ConfigError(msg)


@dataclass(frozen=True)
class CommandLimits:
    """Host-side motor limits (config/rig.yaml ``limits.*``), stricter than the device's.

    Attributes:
        voltage_max_v: Largest voltage set-point [V].
        frequency_max_hz: Largest frequency set-point [Hz].
        ramp_rate_max_v_per_s: Largest voltage ramp [V/s].
        ramp_rate_max_hz_per_s: Largest frequency ramp [Hz/s].
        default_ramp_v_per_s: Ramp used when a VOLTAGE command has ramp_rate 0 [V/s].
        default_ramp_hz_per_s: Ramp used when a FREQUENCY command has ramp_rate 0 [Hz/s].
        over_force_n: |thrust| or |lift| above this stops the motor [N].
    """

    voltage_max_v: float = 9.0
    frequency_max_hz: float = 10.0
    ramp_rate_max_v_per_s: float = 20.0
    ramp_rate_max_hz_per_s: float = 10.0
    default_ramp_v_per_s: float = 5.0
    default_ramp_hz_per_s: float = 2.0
    over_force_n: float = 5.0

    def __post_init__(self) -> None:
        p = 'limits'
        _check_range(f'{p}.voltage_max_v', self.voltage_max_v, 0.0, 48.0)
        _check_range(f'{p}.frequency_max_hz', self.frequency_max_hz, 0.0, 100.0)
        _check_range(f'{p}.ramp_rate_max_v_per_s', self.ramp_rate_max_v_per_s, 1e-3, 1e4)
        _check_range(f'{p}.ramp_rate_max_hz_per_s', self.ramp_rate_max_hz_per_s, 1e-3, 1e4)
        _check_range(
            f'{p}.default_ramp_v_per_s',
            self.default_ramp_v_per_s,
            1e-3,
            self.ramp_rate_max_v_per_s,
        )
        _check_range(
            f'{p}.default_ramp_hz_per_s',
            self.default_ramp_hz_per_s,
            1e-3,
            self.ramp_rate_max_hz_per_s,
        )
        _check_range(f'{p}.over_force_n', self.over_force_n, 1e-3, 1e4)

    def validate(self, mode: int, value: float, ramp_rate: float) -> tuple[MotorCommand, str, str]:
        """Check a command against the limits.

        Args:
            mode: MotorMode value (0 STOP, 1 VOLTAGE, 2 FREQUENCY).
            value: Set-point [V] or [Hz].
            ramp_rate: Ramp [V/s] or [Hz/s]; 0 selects the default ramp.

        Returns:
            ``(command, reason, detail)``: the command to send (ramp resolved) and empty strings
            when valid; otherwise a STOP placeholder, a reason from :data:`REJECT_REASONS` and a
            human-readable detail naming the limit.
        """
        stop = MotorCommand(MotorMode.STOP)
        if mode not in (MotorMode.STOP, MotorMode.VOLTAGE, MotorMode.FREQUENCY):
            return stop, 'bad_mode', f'mode {mode} is not STOP (0), VOLTAGE (1) or FREQUENCY (2)'
        if mode == MotorMode.STOP:
            return stop, '', ''
        if not (math.isfinite(value) and math.isfinite(ramp_rate)):
            return stop, 'not_finite', f'value {value} / ramp_rate {ramp_rate} must be finite'
        if mode == MotorMode.VOLTAGE:
            vmax, rmax, rdef = (
                self.voltage_max_v,
                self.ramp_rate_max_v_per_s,
                self.default_ramp_v_per_s,
            )
            what, unit, vkey, rkey = 'voltage', 'V', 'voltage_max_v', 'ramp_rate_max_v_per_s'
            vreason = 'voltage_range'
        else:
            vmax, rmax, rdef = (
                self.frequency_max_hz,
                self.ramp_rate_max_hz_per_s,
                self.default_ramp_hz_per_s,
            )
            what, unit, vkey, rkey = (
                'frequency',
                'Hz',
                'frequency_max_hz',
                'ramp_rate_max_hz_per_s',
            )
            vreason = 'frequency_range'
        if not 0.0 <= value <= vmax:
            detail = f'{what} {value:g} {unit} is outside [0, {vmax:g}] {unit} (limits.{vkey})'
            return stop, vreason, detail
        ramp = rdef if ramp_rate == 0.0 else ramp_rate
        if not 0.0 < ramp <= rmax:
            detail = (
                f'ramp_rate {ramp_rate:g} {unit}/s is outside (0, {rmax:g}] {unit}/s '
                f'(limits.{rkey}; 0 selects the default)'
            )
            return stop, 'ramp_range', detail
        return MotorCommand(MotorMode(mode), float(value), float(ramp)), '', ''


@dataclass(frozen=True)
class Decision:
    """What to do with one motor command.

    Attributes:
        action: ``'send'`` (write ``frame`` to the device, then call ``sent``), ``'refresh'``
            (same command as in force: watchdog refreshed, nothing sent) or ``'reject'``.
        frame: The device frame to send (``'send'`` only).
        reason: Rejection reason (``'reject'`` only), one of :data:`REJECT_REASONS`.
        detail: Human-readable explanation of a rejection.
    """

    action: str
    frame: MotorCommand | None = None
    reason: str = ''
    detail: str = ''


def _key(cmd: MotorCommand) -> tuple[int, float, float]:
    return int(cmd.mode), cmd.value, cmd.ramp_rate


@dataclass
class _Pending:
    """A sent MOTOR command awaiting its ACK (one entry per sequence number used)."""

    command: MotorCommand
    first_sent: float  # when the command was first sent (resends keep it) [s, monotonic]


class MotorSupervisor:
    """Motor state as the node sees it, the node-side watchdog, arming and ACK retries.

    Args:
        limits: Command limits.
        watchdog_timeout_s: A running motor is stopped when no command (new or refresh) arrived
            for this long [s].
        ack_timeout_s: A command the device does not ACK within this long trips ``no_ack`` [s].
        ack_retries: Re-sends of an unacknowledged MOTOR command within ``ack_timeout_s``
            (evenly spaced, every ``ack_timeout_s / (ack_retries + 1)``); 0 disables them.
    """

    def __init__(
        self,
        limits: CommandLimits,
        watchdog_timeout_s: float = 0.2,
        ack_timeout_s: float = 0.5,
        ack_retries: int = 3,
    ) -> None:
        if isinstance(ack_retries, bool) or not isinstance(ack_retries, int):
            msg = f'ack_retries={ack_retries!r} must be an integer in [0, 20]'
            raise ConfigError(msg)
        _check_range('ack_retries', ack_retries, 0, 20)
        self.limits = limits
        self.watchdog_timeout_s = watchdog_timeout_s
        self.ack_timeout_s = ack_timeout_s
        self.ack_retries = ack_retries
        self.retry_interval_s = ack_timeout_s / (ack_retries + 1)
        self._command: MotorCommand | None = None  # non-STOP command in force (sent)
        self._confirmed: MotorCommand | None = None  # last command the device ACKed
        self._pending: dict[int, _Pending] = {}
        self._last_send_t = -math.inf  # last (re)send of the command in force
        self._resends_left = 0
        self._armed = False
        self._prev_latch = 0
        self._last_command_t = -math.inf
        self.disarm_reason = 'node_start'
        self.trip_reason = ''
        self.last_reject = ''
        self.accepted = 0
        self.refreshes = 0
        self.resends = 0
        self.rejected: dict[str, int] = dict.fromkeys(REJECT_REASONS, 0)
        self.trips: dict[str, int] = dict.fromkeys(TRIP_REASONS, 0)

    # ------------------------------------------------------------------ state
    @property
    def running(self) -> bool:
        """Whether the node has a non-STOP command in force (the motor is driven)."""
        return self._command is not None

    @property
    def armed(self) -> bool:
        """Whether a non-STOP command would be accepted (STOP seen since the last stop)."""
        return self._armed

    @property
    def command(self) -> MotorCommand | None:
        """The non-STOP command in force, or None when stopped."""
        return self._command

    @property
    def awaiting_ack(self) -> bool:
        """Whether a sent non-STOP command has not been acknowledged yet."""
        return bool(self._pending)

    @property
    def last_command_monotonic(self) -> float:
        """When the last accepted command (new or refresh) arrived (-inf: never)."""
        return self._last_command_t

    # ------------------------------------------------------------------ commands
    def request(
        self,
        mode: int,
        value: float,
        ramp_rate: float,
        now: float,
        *,
        unavailable: str = '',
        frequency_mode: bool = True,
    ) -> Decision:
        """Decide about one incoming motor command.

        Args:
            mode: MotorMode value.
            value: Set-point [V] or [Hz].
            ramp_rate: Ramp [V/s] or [Hz/s]; 0 selects the default.
            now: ``time.monotonic()``.
            unavailable: Non-empty reason (``'inactive'``, ``'device_unavailable'``,
                ``'no_device_watchdog'``) when the node cannot drive the motor now; STOP is
                still sent when possible (``'device_unavailable'`` rejects it too).
            frequency_mode: The device supports FREQUENCY commands.

        Returns:
            The decision; rejections are counted and leave the motor state unchanged.
        """
        cmd, reason, detail = self.limits.validate(mode, value, ramp_rate)
        if reason:
            return self._reject(reason, detail)
        if cmd.mode == MotorMode.STOP:
            if unavailable == 'device_unavailable':
                return self._reject(unavailable, 'no device connected (it stops on link loss)')
            return Decision('send', cmd)
        if unavailable:
            return self._reject(unavailable, _UNAVAILABLE.get(unavailable, unavailable))
        if cmd.mode == MotorMode.FREQUENCY and not frequency_mode:
            return self._reject('unsupported_mode', 'the device has no FREQUENCY mode')
        if not self._armed:
            why = _DISARM_TEXT.get(self.disarm_reason, f'stopped by {self.disarm_reason}')
            detail = f'the rig is disarmed ({why}); send a STOP command to arm it'
            return self._reject('disarmed', detail)
        if self._command is not None and _key(cmd) == _key(self._command):
            self._last_command_t = now
            self.refreshes += 1
            return Decision('refresh')
        return Decision('send', cmd)

    def sent(self, frame: MotorCommand, seq: int, now: float) -> None:
        """The node wrote ``frame`` (from a ``'send'`` decision) with sequence number ``seq``.

        A STOP command arms the supervisor; a non-STOP one becomes the command in force and
        waits for its ACK.
        """
        self._last_command_t = now
        if frame.mode == MotorMode.STOP:
            self._stopped()
            self._armed = True
            self.disarm_reason = ''
            self.trip_reason = ''
            return
        self._pending[seq] = _Pending(frame, now)
        self._command = frame
        self._last_send_t = now
        self._resends_left = self.ack_retries
        self.trip_reason = ''
        self.accepted += 1

    def resend_due(self, now: float) -> MotorCommand | None:
        """The command in force, when its ACK is overdue and a retry is left (else None).

        The caller writes it and reports the new sequence number with :meth:`resent`.
        """
        cmd = self._command
        if (
            cmd is None
            or self._resends_left <= 0
            or now - self._last_send_t < self.retry_interval_s
        ):
            return None
        if not any(p.command is cmd for p in self._pending.values()):
            return None  # acknowledged
        return cmd

    def resent(self, frame: MotorCommand, seq: int, now: float) -> None:
        """The node re-sent the command in force (from :meth:`resend_due`) as ``seq``."""
        first = min(
            (p.first_sent for p in self._pending.values() if p.command is frame), default=now
        )
        self._pending[seq] = _Pending(frame, first)
        self._last_send_t = now
        self._resends_left -= 1
        self.resends += 1

    def on_ack(self, seq: int) -> None:
        """The device acknowledged the MOTOR command with sequence number ``seq``.

        Earlier pending commands and the other copies (resends) of this one are settled too:
        the device executes commands in order.
        """
        entry = self._pending.get(seq)
        if entry is None:
            return
        before = True  # dict order is send order
        for key in list(self._pending):
            if key == seq:
                before = False
            if before or key == seq or self._pending[key].command is entry.command:
                del self._pending[key]
        self._confirmed = entry.command

    def on_nack(self, seq: int, reason: NackReason) -> str:
        """The device refused a MOTOR command: revert to the last confirmed command.

        Returns:
            A detail string for logs ('' if ``seq`` was not a pending command).
        """
        entry = self._pending.pop(seq, None)
        if entry is None:
            return ''
        self.rejected['device_nack'] += 1
        detail = f'device refused {entry.command} ({reason.name})'
        self.last_reject = f'device_nack: {detail}'
        # The firmware leaves the motor state unchanged on a NACK.
        if self._command is entry.command:
            for key in [k for k, p in self._pending.items() if p.command is entry.command]:
                del self._pending[key]
            self._command = self._confirmed
        return detail

    # ------------------------------------------------------------------ trips
    def on_sample(self, status: int, thrust_n: float, lift_n: float) -> str:
        """Check one sample; returns a trip reason ('' when all is well).

        Args:
            status: The sample's status word (``Status`` or its int value).
            thrust_n: Calibrated thrust [N].
            lift_n: Calibrated lift [N].

        A latched device bit that *appears* (was clear in the previous sample) is a stop the
        device made by itself: it is returned at once, running or not (a stopped, armed rig
        is disarmed by it). A latch that was already set, and a disabled driver, count only
        while the motor runs and once the newest command has been acknowledged: samples
        already in flight when it was sent still show the old state.
        """
        latched = status & _LATCH_MASK
        rising = latched & ~self._prev_latch
        self._prev_latch = latched
        if rising:
            for bit, reason in _LATCH_BITS:
                if rising & bit:
                    return reason
        if self._command is None:
            return ''
        limit = self.limits.over_force_n
        if abs(thrust_n) > limit or abs(lift_n) > limit:
            return 'over_force'
        if self._pending:
            return ''
        if latched:
            for bit, reason in _LATCH_BITS:
                if latched & bit:
                    return reason
        if not status & _ENABLED:
            return 'device_stopped'
        return ''

    def check_timeouts(self, now: float, input_read: bool = True) -> str:
        """Node-side watchdog and ACK timeout; returns a trip reason ('' when all is well).

        Args:
            now: Monotonic time [s].
            input_read: Whether the node has read everything the device sent so far. After a
                stall the node works a backlog of frames off over several polls, and an ACK
                the device sent in time may still wait in it; until the backlog is read,
                ``no_ack`` waits up to :data:`BACKLOG_ACK_FACTOR` x ``ack_timeout_s``, so a
                node that never catches up still stops the motor.
        """
        if self._command is None:
            return ''
        if now - self._last_command_t > self.watchdog_timeout_s:
            return 'command_timeout'
        limit = self.ack_timeout_s * (1.0 if input_read else BACKLOG_ACK_FACTOR)
        for p in self._pending.values():
            if now - p.first_sent > limit:
                return 'no_ack'
        return ''

    def trip(self, reason: str) -> bool:
        """Stop the motor and disarm (a stop the rig got no STOP command for).

        Args:
            reason: One of :data:`TRIP_REASONS` (or ``'activated'`` / ``'node_start'``).

        Returns:
            Whether the motor was running (the trip is counted only then).
        """
        was_running = self._command is not None
        if was_running:
            self.trip_reason = reason
            self.trips[reason] = self.trips.get(reason, 0) + 1
        self._armed = False
        self.disarm_reason = reason
        self._stopped()
        return was_running

    def new_link(self) -> None:
        """A (re)connection: forget the previous link's status bits."""
        self._prev_latch = 0

    def _stopped(self) -> None:
        self._command = None
        self._confirmed = None
        self._pending.clear()
        self._resends_left = 0

    def _reject(self, reason: str, detail: str) -> Decision:
        self.rejected[reason] = self.rejected.get(reason, 0) + 1
        self.last_reject = f'{reason}: {detail}'
        return Decision('reject', reason=reason, detail=detail)


_DISARM_TEXT: Final = {
    'node_start': 'the rig node started',
    'activated': 'the rig node was activated',
    'deactivated': 'the rig node was deactivated',
    'command_timeout': 'its watchdog stopped the motor: no command for watchdog_timeout_s',
    'stop_service': 'rig/stop was called',
    'device_lost': 'the device was lost',
    'device_reset': 'the device restarted',
}

SEQ_CONTINUATION_MAX: Final = 256
"""Largest forward step of the device's sequence number that still continues its stream
(frames lost to corruption or a full queue in between) [frames]."""


def hello_is_restart(prev_seq: int, hello_seq: int, max_gap: int = SEQ_CONTINUATION_MAX) -> bool:
    """Whether a HELLO in mid-stream means the device restarted (judged by sequence number).

    A restarted device counts its frames from 0 again and opens with a HELLO of sequence
    number 0 (docs/rig-protocol.md section 2). A HELLO whose number continues the stream
    (1 to ``max_gap`` after the previous frame, modulo 2^16) answers a GET_VERSION of this
    host, or is a link-up HELLO queued behind older frames: not a restart.

    Args:
        prev_seq: Sequence number of the frame received before the HELLO (-1: none on this
            link, so this is the handshake's HELLO).
        hello_seq: The HELLO's sequence number.
        max_gap: Largest forward step that still continues the stream [frames].
    """
    if prev_seq < 0:
        return False
    if hello_seq == 0:
        return True
    return not 1 <= (hello_seq - prev_seq) % 65536 <= max_gap


_UNAVAILABLE: Final = {
    'inactive': 'the rig node is not active (lifecycle)',
    'device_unavailable': 'no device connected (reconnecting)',
    'no_device_watchdog': 'the device announced no watchdog (watchdog_ms 0): refusing to drive',
}


def reset_reason_text(reason: int) -> str:
    """The HELLO ``reset_reason`` (protocol v2, the AVR's MCUSR bits) for logs and diagnostics.

    Args:
        reason: :class:`~flapwing_rig.protocol.ResetReason` bits.

    Returns:
        E.g. ``'power_on'``, ``'watchdog'`` (the firmware's hang guard reset the chip),
        ``'brown_out|external'``; ``'unknown'`` for 0 (a v1 device, or a bootloader that cleared
        MCUSR).
    """
    names = [flag.name.lower() for flag in ResetReason if flag.name and reason & flag]
    return '|'.join(names) if names else 'unknown'
