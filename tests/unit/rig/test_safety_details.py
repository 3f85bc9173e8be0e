"""Details of the safety core that the behaviour tests do not pin.

Limits' ranges and defaults, the exact refusal messages, and the supervisor's initial state
(mutation testing found them unchecked; scripts/mutation.sh).
"""

from __future__ import annotations

import math

import pytest

from flapwing_rig.errors import ConfigError
from flapwing_rig.protocol import MotorMode
from flapwing_rig.safety import (
    REJECT_REASONS,
    TRIP_REASONS,
    CommandLimits,
    MotorSupervisor,
)


def test_limit_defaults() -> None:
    lim = CommandLimits()
    assert (lim.voltage_max_v, lim.frequency_max_hz) == (9.0, 10.0)
    assert (lim.ramp_rate_max_v_per_s, lim.ramp_rate_max_hz_per_s) == (20.0, 10.0)
    assert (lim.default_ramp_v_per_s, lim.default_ramp_hz_per_s) == (5.0, 2.0)
    assert lim.over_force_n == 5.0


RANGES = [
    ('voltage_max_v', 0.0, 48.0),
    ('frequency_max_hz', 0.0, 100.0),
    ('ramp_rate_max_v_per_s', 1e-3, 1e4),
    ('ramp_rate_max_hz_per_s', 1e-3, 1e4),
    ('over_force_n', 1e-3, 1e4),
]


@pytest.mark.parametrize(('field', 'lo', 'hi'), RANGES)
def test_each_limit_accepts_its_range_and_names_it_when_outside(
    field: str, lo: float, hi: float
) -> None:
    # (the default ramp must stay within a ramp maximum at the bottom of its range)
    extra = (
        {field.replace('ramp_rate_max_', 'default_ramp_'): lo}
        if field.startswith('ramp_rate_max')
        else {}
    )
    CommandLimits(**{field: lo}, **extra)  # type: ignore[arg-type]
    CommandLimits(**{field: hi})  # type: ignore[arg-type]
    for bad in (lo - abs(lo) * 0.5 - 1e-4, hi * 1.01):
        with pytest.raises(ConfigError) as info:
            CommandLimits(**{field: bad}, **extra)  # type: ignore[arg-type]
        assert str(info.value) == f'limits.{field}={bad!r} is outside [{lo:g}, {hi:g}]'


@pytest.mark.parametrize(
    ('field', 'top'),
    [
        ('default_ramp_v_per_s', 'ramp_rate_max_v_per_s'),
        ('default_ramp_hz_per_s', 'ramp_rate_max_hz_per_s'),
    ],
)
def test_default_ramps_lie_within_their_maximum(field: str, top: str) -> None:
    CommandLimits(**{field: 1e-3})
    CommandLimits(**{top: 3.0, field: 3.0})
    with pytest.raises(ConfigError) as info:
        CommandLimits(**{top: 3.0, field: 3.5})
    assert str(info.value) == f'limits.{field}=3.5 is outside [0.001, 3]'
    with pytest.raises(ConfigError, match=rf'^limits\.{field}=0\.0005 is outside'):
        CommandLimits(**{field: 5e-4})


@pytest.mark.parametrize('bad', [True, '5', None])
def test_a_limit_of_the_wrong_type_is_refused(bad: object) -> None:
    with pytest.raises(ConfigError, match=r'^limits\.over_force_n='):
        CommandLimits(over_force_n=bad)  # type: ignore[arg-type]


LIM = CommandLimits()


@pytest.mark.parametrize(
    ('mode', 'value', 'ramp', 'detail'),
    [
        (1, 9.5, 5.0, 'voltage 9.5 V is outside [0, 9] V (limits.voltage_max_v)'),
        (2, 10.5, 1.0, 'frequency 10.5 Hz is outside [0, 10] Hz (limits.frequency_max_hz)'),
        (
            1,
            6.0,
            21.0,
            (
                'ramp_rate 21 V/s is outside (0, 20] V/s (limits.ramp_rate_max_v_per_s; 0 '
                'selects the default)'
            ),
        ),
        (
            2,
            5.0,
            -1.0,
            (
                'ramp_rate -1 Hz/s is outside (0, 10] Hz/s (limits.ramp_rate_max_hz_per_s; 0 '
                'selects the default)'
            ),
        ),
        (3, 1.0, 1.0, 'mode 3 is not STOP (0), VOLTAGE (1) or FREQUENCY (2)'),
        (1, math.inf, 1.0, 'value inf / ramp_rate 1.0 must be finite'),
        (2, 1.0, math.nan, 'value 1.0 / ramp_rate nan must be finite'),
    ],
)
def test_refusal_details_name_the_limit(mode: int, value: float, ramp: float, detail: str) -> None:
    cmd, reason, got = LIM.validate(mode, value, ramp)
    assert got == detail
    assert reason
    assert cmd.mode == MotorMode.STOP


@pytest.mark.parametrize(('mode', 'top'), [(1, 9.0), (2, 10.0)])
def test_the_range_ends_are_valid(mode: int, top: float) -> None:
    for value in (0.0, top):
        cmd, reason, detail = LIM.validate(mode, value, 1.0)
        assert (reason, detail) == ('', '')
        assert (cmd.mode, cmd.value, cmd.ramp_rate) == (mode, value, 1.0)
    rmax = 20.0 if mode == 1 else 10.0
    assert LIM.validate(mode, 1.0, rmax)[1] == ''
    assert LIM.validate(mode, 1.0, rmax * 1.001)[1] == 'ramp_range'
    assert LIM.validate(mode, -1e-9, 1.0)[1] == (
        'voltage_range' if mode == 1 else 'frequency_range'
    )
    assert LIM.validate(mode, 1.0, 0.0)[0].ramp_rate == (5.0 if mode == 1 else 2.0)


def test_a_new_supervisor_state() -> None:
    sup = MotorSupervisor(LIM)
    assert (sup.watchdog_timeout_s, sup.ack_timeout_s, sup.ack_retries) == (0.2, 0.5, 3)
    assert sup.retry_interval_s == 0.125
    assert sup.limits is LIM
    assert sup.armed is False
    assert sup.running is False
    assert sup.command is None
    assert sup.awaiting_ack is False
    assert sup.last_command_monotonic == -math.inf
    assert (sup.trip_reason, sup.last_reject, sup.disarm_reason) == ('', '', 'node_start')
    assert (sup.accepted, sup.refreshes, sup.resends) == (0, 0, 0)
    assert sup.rejected == dict.fromkeys(REJECT_REASONS, 0)
    assert sup.trips == dict.fromkeys(TRIP_REASONS, 0)
    assert sup.resend_due(1e9) is None
    assert sup.check_timeouts(1e9) == ''
    assert sup.on_sample(0, 0.0, 0.0) == ''
    with pytest.raises(ConfigError) as info:
        MotorSupervisor(LIM, ack_retries=21)
    assert str(info.value) == 'ack_retries=21 is outside [0, 20]'
    with pytest.raises(ConfigError) as info:
        MotorSupervisor(LIM, ack_retries=2.0)  # type: ignore[arg-type]
    assert str(info.value) == 'ack_retries=2.0 must be an integer in [0, 20]'
    MotorSupervisor(LIM, ack_retries=20)
    MotorSupervisor(LIM, ack_retries=0)


def _armed(watchdog_s: float = 0.2) -> MotorSupervisor:
    sup = MotorSupervisor(LIM, watchdog_timeout_s=watchdog_s)
    stop = sup.request(0, 0.0, 0.0, 0.0).frame
    assert stop is not None
    sup.sent(stop, 0, 0.0)
    return sup


@pytest.mark.parametrize(
    ('unavailable', 'detail'),
    [
        ('inactive', 'the rig node is not active (lifecycle)'),
        ('device_unavailable', 'no device connected (reconnecting)'),
        (
            'no_device_watchdog',
            'the device announced no watchdog (watchdog_ms 0): refusing to drive',
        ),
        ('other', 'other'),
    ],
)
def test_unavailable_details(unavailable: str, detail: str) -> None:
    sup = _armed()
    d = sup.request(1, 6.0, 5.0, 0.0, unavailable=unavailable)
    assert (d.action, d.reason, d.detail) == ('reject', unavailable, detail)
    assert sup.last_reject == f'{unavailable}: {detail}'
    assert sup.rejected[unavailable] == 1


def test_stop_while_the_device_is_gone_is_refused_with_its_reason() -> None:
    sup = _armed()
    d = sup.request(0, 0.0, 0.0, 0.0, unavailable='device_unavailable')
    assert d.detail == 'no device connected (it stops on link loss)'
    assert sup.last_reject == 'device_unavailable: no device connected (it stops on link loss)'


@pytest.mark.parametrize(
    ('reason', 'why'),
    [
        ('node_start', 'the rig node started'),
        ('activated', 'the rig node was activated'),
        ('deactivated', 'the rig node was deactivated'),
        ('command_timeout', 'its watchdog stopped the motor: no command for watchdog_timeout_s'),
        ('stop_service', 'rig/stop was called'),
        ('device_lost', 'the device was lost'),
        ('device_reset', 'the device restarted'),
        ('over_force', 'stopped by over_force'),
    ],
)
def test_the_disarmed_detail_says_why(reason: str, why: str) -> None:
    sup = _armed()
    sup.trip(reason)
    d = sup.request(1, 6.0, 5.0, 0.0)
    assert d.detail == f'the rig is disarmed ({why}); send a STOP command to arm it'
    assert sup.last_reject == f'disarmed: {d.detail}'


def test_sending_counts_and_state() -> None:
    sup = _armed(watchdog_s=0.6)
    assert sup.last_command_monotonic == 0.0
    d = sup.request(1, 6.0, 5.0, 1.0)
    assert d.frame is not None
    assert (d.reason, d.detail) == ('', '')
    sup.sent(d.frame, 5, 1.5)
    assert sup.last_command_monotonic == 1.5
    assert sup.accepted == 1
    assert sup.running
    assert sup.awaiting_ack
    assert sup.resend_due(1.5 + 0.124) is None
    assert sup.resend_due(1.5 + 0.126) is d.frame
    sup.resent(d.frame, 6, 1.7)
    assert sup.resends == 1
    assert sup.resend_due(1.7 + 0.124) is None
    assert sup.check_timeouts(1.5 + 0.49) == ''
    assert sup.check_timeouts(1.5 + 0.51) == 'no_ack'  # from the first send, not the resend
    sup.on_ack(6)
    assert not sup.awaiting_ack
    assert sup.check_timeouts(1.5 + 0.59) == ''
    assert sup.check_timeouts(1.5 + 0.61) == 'command_timeout'  # the 0.6 s watchdog
    assert sup.trip('command_timeout')
    assert sup.trips['command_timeout'] == 1
    assert not sup.trip('command_timeout')  # already stopped: not counted again
    assert sup.trips['command_timeout'] == 1
    assert sup.trip_reason == 'command_timeout'
