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

Re-arming: after a trip, a command identical (mode, value, ramp rate) to the one in force at
the trip is rejected with reason ``tripped``, so a controller that keeps refreshing its last
set-point cannot restart the motor after a watchdog trip, an over-force trip or a reconnect. A
STOP command, or any *different* command, re-arms. This mirrors the device, which latches
WATCHDOG_TRIPPED/STALL/OVER_FORCE until a new non-STOP MOTOR command.

The supervisor never does I/O: the node sends the frames it returns and reports back
(:meth:`MotorSupervisor.sent`, :meth:`~MotorSupervisor.on_ack`, ...). Times are
``time.monotonic()`` seconds.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Final

from flapwing_rig.errors import ConfigError
from flapwing_rig.protocol import MotorCommand, MotorMode, NackReason, Status

__all__ = [
    'REJECT_REASONS',
    'TRIP_REASONS',
    'CommandLimits',
    'Decision',
    'MotorSupervisor',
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
    'tripped',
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


class MotorSupervisor:
    """Motor state as the node sees it, the node-side watchdog and trip latching.

    Args:
        limits: Command limits.
        watchdog_timeout_s: A running motor is stopped when no command (new or refresh) arrived
            for this long [s].
        ack_timeout_s: A command the device does not ACK within this long trips ``no_ack`` [s].
    """

    def __init__(
        self, limits: CommandLimits, watchdog_timeout_s: float = 0.2, ack_timeout_s: float = 0.5
    ) -> None:
        self.limits = limits
        self.watchdog_timeout_s = watchdog_timeout_s
        self.ack_timeout_s = ack_timeout_s
        self._command: MotorCommand | None = None  # non-STOP command in force (sent)
        self._confirmed: MotorCommand | None = None  # last command the device ACKed
        self._pending: dict[int, tuple[MotorCommand, float]] = {}
        self._latched: tuple[int, float, float] | None = None
        self._last_command_t = -math.inf
        self.trip_reason = ''
        self.last_reject = ''
        self.accepted = 0
        self.refreshes = 0
        self.rejected: dict[str, int] = dict.fromkeys(REJECT_REASONS, 0)
        self.trips: dict[str, int] = dict.fromkeys(TRIP_REASONS, 0)

    # ------------------------------------------------------------------ state
    @property
    def running(self) -> bool:
        """Whether the node has a non-STOP command in force (the motor is driven)."""
        return self._command is not None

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
        key = _key(cmd)
        if self._latched is not None and key == self._latched:
            detail = (
                f'motor stopped by {self.trip_reason or "a trip"}; send STOP or a different '
                'command to re-arm'
            )
            return self._reject('tripped', detail)
        if self._command is not None and key == _key(self._command):
            self._last_command_t = now
            self.refreshes += 1
            return Decision('refresh')
        return Decision('send', cmd)

    def sent(self, frame: MotorCommand, seq: int, now: float) -> None:
        """The node wrote ``frame`` (from a ``'send'`` decision) with sequence number ``seq``."""
        self._last_command_t = now
        if frame.mode == MotorMode.STOP:
            self._stopped()
            self._latched = None
            self.trip_reason = ''
            return
        self._pending[seq] = (frame, now)
        self._command = frame
        self._latched = None
        self.trip_reason = ''
        self.accepted += 1

    def on_ack(self, seq: int) -> None:
        """The device acknowledged the MOTOR command with sequence number ``seq``."""
        entry = self._pending.pop(seq, None)
        if entry is not None:
            self._confirmed = entry[0]

    def on_nack(self, seq: int, reason: NackReason) -> str:
        """The device refused a MOTOR command: revert to the last confirmed command.

        Returns:
            A detail string for logs ('' if ``seq`` was not a pending command).
        """
        entry = self._pending.pop(seq, None)
        if entry is None:
            return ''
        self.rejected['device_nack'] += 1
        detail = f'device refused {entry[0]} ({reason.name})'
        self.last_reject = f'device_nack: {detail}'
        # The firmware leaves the motor state unchanged on a NACK.
        if self._command is entry[0]:
            self._command = self._confirmed
        return detail

    # ------------------------------------------------------------------ trips
    def on_sample(self, status: int, thrust_n: float, lift_n: float) -> str:
        """Check one sample; returns a trip reason ('' when all is well).

        Args:
            status: The sample's status word (``Status`` or its int value).
            thrust_n: Calibrated thrust [N].
            lift_n: Calibrated lift [N].

        Latched device bits and a disabled driver count only once the newest command has been
        acknowledged: samples already in flight when it was sent still show the old state.
        """
        if self._command is None:
            return ''
        limit = self.limits.over_force_n
        if abs(thrust_n) > limit or abs(lift_n) > limit:
            return 'over_force'
        if self._pending:
            return ''
        if status & _LATCH_MASK:
            for bit, reason in _LATCH_BITS:
                if status & bit:
                    return reason
        if not status & _ENABLED:
            return 'device_stopped'
        return ''

    def check_timeouts(self, now: float) -> str:
        """Node-side watchdog and ACK timeout; returns a trip reason ('' when all is well)."""
        if self._command is None:
            return ''
        if now - self._last_command_t > self.watchdog_timeout_s:
            return 'command_timeout'
        for _, sent_at in self._pending.values():
            if now - sent_at > self.ack_timeout_s:
                return 'no_ack'
        return ''

    def trip(self, reason: str) -> bool:
        """Stop: forget the command in force and latch it against refreshes.

        Args:
            reason: One of :data:`TRIP_REASONS`.

        Returns:
            Whether the motor was running (the trip is counted only then).
        """
        was_running = self._command is not None
        if was_running:
            assert self._command is not None
            self._latched = _key(self._command)
            self.trip_reason = reason
            self.trips[reason] = self.trips.get(reason, 0) + 1
        self._stopped()
        return was_running

    def _stopped(self) -> None:
        self._command = None
        self._confirmed = None
        self._pending.clear()

    def _reject(self, reason: str, detail: str) -> Decision:
        self.rejected[reason] = self.rejected.get(reason, 0) + 1
        self.last_reject = f'{reason}: {detail}'
        return Decision('reject', reason=reason, detail=detail)


_UNAVAILABLE: Final = {
    'inactive': 'the rig node is not active (lifecycle)',
    'device_unavailable': 'no device connected (reconnecting)',
    'no_device_watchdog': 'the device announced no watchdog (watchdog_ms 0): refusing to drive',
}
