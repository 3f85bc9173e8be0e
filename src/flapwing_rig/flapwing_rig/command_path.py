"""The rig node's motor-command path, ROS-free: availability, state-change logs, log throttle.

The node (:mod:`flapwing_rig.nodes.rig`) receives ``rig/motor_command``, asks
:func:`unavailable_reason` whether it can drive the motor now, lets
:class:`~flapwing_rig.safety.MotorSupervisor` decide, writes the frame and logs through
:func:`command_log` (one INFO line per state change: armed, started, stopped; set-point changes
of a running motor at DEBUG) and :class:`RejectLogThrottle` (a refused command is logged once per
reason per period; every refusal is still counted on /diagnostics). Kept apart from the node so
that the unit tests, and the mutation tests (``scripts/mutation.sh``), cover it without ROS.
"""

from __future__ import annotations

import math
from typing import Final

from flapwing_rig.protocol import Hello, MotorCommand, MotorMode

__all__ = ['DEBUG', 'INFO', 'RejectLogThrottle', 'command_log', 'unavailable_reason']

INFO: Final = 'info'
DEBUG: Final = 'debug'


def unavailable_reason(link_up: bool, hello: Hello | None, active: bool) -> str:
    """Why the node cannot drive the motor now ('' if it can).

    Args:
        link_up: The device link is up (not reconnecting, ended or closed).
        hello: The device's HELLO on this link (None: no handshake).
        active: The lifecycle node is active.

    Returns:
        ``'device_unavailable'`` (no link or no HELLO; STOP is refused too), ``'inactive'``
        (STOP is still sent), ``'no_device_watchdog'`` (the device announced ``watchdog_ms``
        0), or ''.
    """
    if not link_up or hello is None:
        return 'device_unavailable'
    if not active:
        return 'inactive'
    if hello.watchdog_ms == 0:
        return 'no_device_watchdog'
    return ''


def command_log(frame: MotorCommand, was_running: bool, was_armed: bool) -> tuple[str, str] | None:
    """The log line for a command the node sent: ``(level, text)``, or None for no line.

    Args:
        frame: The command written to the device.
        was_running: A non-STOP command was in force before it.
        was_armed: The supervisor was armed before it.
    """
    if frame.mode == MotorMode.STOP:
        if was_running:
            return INFO, 'motor: STOP command: motor stopped'
        if not was_armed:
            return INFO, 'motor: STOP command: armed (the next command may start the motor)'
        return None
    unit = 'V' if frame.mode == MotorMode.VOLTAGE else 'Hz'
    name = MotorMode(frame.mode).name
    text = f'{name} {frame.value:g} {unit}, ramp {frame.ramp_rate:g} {unit}/s'
    if was_running:
        return DEBUG, f'motor: {text}'
    return INFO, f'motor: started: {text}'


class RejectLogThrottle:
    """Log a refused command at most once per reason per ``period_s``.

    Args:
        period_s: Smallest interval between two log lines of one reason [s].
    """

    def __init__(self, period_s: float = 1.0) -> None:
        self.period_s = period_s
        self._last: dict[str, float] = {}

    def should_log(self, reason: str, now: float) -> bool:
        """Whether to log a refusal for ``reason`` at ``now`` (``time.monotonic()`` [s])."""
        if now - self._last.get(reason, -math.inf) < self.period_s:
            return False
        self._last[reason] = now
        return True
