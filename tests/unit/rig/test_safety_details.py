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
    BACKLOG_ACK_FACTOR,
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


# --- found by the mutation run of this round (scripts/mutation.sh 'flapwing_rig.safety*') ---


def _running(sup: MotorSupervisor, seq: int, now: float) -> object:
    """Arm ``sup`` with a STOP and start a 6 V command (``seq``); returns the command frame."""
    stop = sup.request(0, 0.0, 0.0, now).frame
    assert stop is not None
    sup.sent(stop, seq, now)
    frame = sup.request(1, 6.0, 5.0, now).frame
    assert frame is not None
    sup.sent(frame, seq + 1, now)
    return frame


def test_trips_of_one_reason_add_up_and_any_reason_counts() -> None:
    sup = MotorSupervisor(LIM)
    for k in (1, 2):
        _running(sup, 10 * k, float(k))
        assert sup.trip('over_force')
        assert sup.trips['over_force'] == k
    _running(sup, 30, 3.0)
    assert sup.trip('activated')  # not in TRIP_REASONS: counted from zero
    assert sup.trips['activated'] == 1
    assert not sup.trip('activated')  # not running: not counted again
    assert sup.trips['activated'] == 1


def test_limit_refusals_carry_their_detail() -> None:
    sup = _armed()
    d = sup.request(1, 99.0, 1.0, 0.0)
    _, reason, detail = LIM.validate(1, 99.0, 1.0)
    assert (d.reason, d.detail) == (reason, detail)
    assert sup.last_reject == f'{reason}: {detail}'
    d = sup.request(2, 5.0, 1.0, 0.0, frequency_mode=False)
    assert (d.reason, d.detail) == ('unsupported_mode', 'the device has no FREQUENCY mode')


def test_refreshes_and_device_nacks_are_counted() -> None:
    from flapwing_rig.protocol import NackReason

    sup = _armed(watchdog_s=1.0)
    d = sup.request(1, 6.0, 5.0, 0.0)
    assert d.frame is not None
    sup.sent(d.frame, 1, 0.0)
    sup.on_ack(1)
    for k in (1, 2):
        assert sup.request(1, 6.0, 5.0, 0.1 * k).action == 'refresh'
        assert sup.refreshes == k
    confirmed = sup.command
    for k, volts in ((1, 7.0), (2, 8.0)):
        d = sup.request(1, volts, 5.0, 0.5)
        assert d.frame is not None
        sup.sent(d.frame, 10 + k, 0.5)
        sup.resent(d.frame, 20 + k, 0.6)  # a second copy of the same command
        detail = sup.on_nack(10 + k, NackReason.OUT_OF_RANGE)
        assert sup.rejected['device_nack'] == k
        assert sup.last_reject == f'device_nack: {detail}'
        assert 'OUT_OF_RANGE' in detail
        assert sup.command is confirmed  # back to the last ACKed command
        assert not sup.awaiting_ack  # the resent copy went with it


def test_an_unrelated_pending_command_survives_a_nack() -> None:
    from flapwing_rig.protocol import NackReason

    sup = _armed(watchdog_s=1.0)
    first = sup.request(1, 6.0, 5.0, 0.0).frame
    assert first is not None
    sup.sent(first, 1, 0.0)
    second = sup.request(1, 7.0, 5.0, 0.1).frame
    assert second is not None
    sup.sent(second, 2, 0.1)
    sup.on_nack(1, NackReason.OUT_OF_RANGE)  # the older command is refused ...
    assert sup.command is second  # ... the newer one stays in force and awaited
    assert sup.awaiting_ack
    sup.on_ack(2)
    assert not sup.awaiting_ack


def test_no_ack_waits_longer_while_device_frames_are_unread() -> None:
    # After a stall the node reads its backlog over several polls; an ACK the device sent in
    # time may be in it. Until the node has read everything, no_ack allows 2 x ack_timeout_s.
    sup = _armed(watchdog_s=10.0)
    d = sup.request(1, 6.0, 5.0, 0.0)
    assert d.frame is not None
    sup.sent(d.frame, 1, 0.0)
    assert BACKLOG_ACK_FACTOR == 2.0
    assert sup.check_timeouts(0.75, input_read=False) == ''  # backlog: not yet
    assert sup.check_timeouts(0.75, input_read=True) == 'no_ack'  # all read, no ACK: trip
    assert sup.check_timeouts(1.0, input_read=False) == ''
    # a node that never catches up still stops the motor, one ack_timeout_s later
    assert sup.check_timeouts(1.0 + 2**-20, input_read=False) == 'no_ack'
    sup.on_ack(1)  # the ACK found in the backlog settles it
    assert sup.check_timeouts(1.5, input_read=False) == ''


def test_limits_are_strict_inequalities() -> None:
    sup = _armed(watchdog_s=10.0)
    d = sup.request(1, 6.0, 5.0, 0.0)
    assert d.frame is not None
    sup.sent(d.frame, 1, 0.0)
    limit = LIM.over_force_n
    assert sup.on_sample(0, limit, 0.0) in ('', 'device_stopped')  # at the limit: no trip
    assert sup.on_sample(0, 0.0, limit) in ('', 'device_stopped')
    assert sup.on_sample(0, limit * 1.0001, 0.0) == 'over_force'
    assert sup.on_sample(0, 0.0, -limit * 1.0001) == 'over_force'
    # Exactly at the timeouts: not yet (binary fractions, so the differences are exact).
    assert sup.check_timeouts(0.5) == ''  # ack_timeout_s 0.5, first send at 0
    assert sup.check_timeouts(0.5 + 2**-20) == 'no_ack'
    wd = _armed(watchdog_s=0.25)
    d = wd.request(1, 6.0, 5.0, 0.0)
    assert d.frame is not None
    wd.sent(d.frame, 1, 0.0)
    wd.on_ack(1)
    assert wd.check_timeouts(0.25) == ''  # watchdog_timeout_s 0.25
    assert wd.check_timeouts(0.25 + 2**-20) == 'command_timeout'


def test_only_a_rising_latched_bit_trips_a_stopped_rig() -> None:
    from flapwing_rig.protocol import Status

    sup = _armed()
    latch = int(Status.WATCHDOG_TRIPPED)
    assert sup.on_sample(0, 0.0, 0.0) == ''  # no latch, stopped: nothing
    assert sup.on_sample(latch, 0.0, 0.0) != ''  # it appears: reported at once
    assert sup.on_sample(latch, 0.0, 0.0) == ''  # still set, stopped: not again
    sup.new_link()  # a new link forgets the old bits: the same latch is new again
    assert sup.on_sample(latch, 0.0, 0.0) != ''


def test_retries_are_exactly_ack_retries() -> None:
    sup = MotorSupervisor(LIM, watchdog_timeout_s=10.0, ack_timeout_s=0.4, ack_retries=2)
    frame = _running(sup, 0, 0.0)
    t, sent = 0.0, 0
    while sent < 5:
        t += 0.2  # past retry_interval_s (0.4 / 3) each time
        again = sup.resend_due(t)
        if again is None:
            break
        assert again is frame
        sup.resent(frame, 10 + sent, t)
        sent += 1
    assert sent == 2
    assert sup.resends == 2
    assert sup.check_timeouts(0.4 + 2**-20) == 'no_ack'  # counted from the first send


def test_a_hello_after_frame_zero_is_judged_by_its_step() -> None:
    from flapwing_rig.safety import hello_is_restart

    assert not hello_is_restart(0, 1)  # frame 0 then the HELLO as frame 1: continues
    assert hello_is_restart(0, 0)
    assert not hello_is_restart(65535, 100)  # wraps modulo 2^16: a step of 101
    assert hello_is_restart(65535, 65535 - 1)  # a step back: restart
    assert not hello_is_restart(65300, 20)  # a step of exactly 256 (mod 2^16) continues


def test_an_already_latched_bit_of_a_running_rig_names_itself() -> None:
    from flapwing_rig.protocol import Status

    sup = _armed(watchdog_s=10.0)
    stall = int(Status.STALL)
    assert sup.on_sample(stall, 0.0, 0.0) == 'device_stall'  # rising, while stopped
    d = sup.request(1, 6.0, 5.0, 0.0)
    assert d.frame is not None
    sup.sent(d.frame, 1, 0.0)
    sup.on_ack(1)
    enabled = int(Status.MOTOR_ENABLED)
    # Still latched (not rising), running and acknowledged: the stall bit, not the first one.
    assert sup.on_sample(stall | enabled, 0.0, 0.0) == 'device_stall'


def test_an_ack_settles_the_resent_copies_too() -> None:
    sup = _armed(watchdog_s=10.0)
    d = sup.request(1, 6.0, 5.0, 0.0)
    assert d.frame is not None
    sup.sent(d.frame, 1, 0.0)
    sup.resent(d.frame, 2, 0.2)
    sup.on_ack(1)  # the original arrived after all: its copy is settled with it
    assert not sup.awaiting_ack
    assert sup.check_timeouts(0.9) == ''


def test_a_nacked_first_command_leaves_the_rig_stopped() -> None:
    from flapwing_rig.protocol import NackReason

    for stopped_before in (False, True):
        sup = _armed(watchdog_s=10.0)
        if stopped_before:  # a command, a trip and a new STOP: nothing is confirmed any more
            _running(sup, 50, 0.0)
            sup.on_ack(51)
            assert sup.trip('over_force')
            assert sup.armed is False
            stop = sup.request(0, 0.0, 0.0, 0.1).frame
            assert stop is not None
            sup.sent(stop, 60, 0.1)
            assert (sup.armed, sup.trip_reason, sup.disarm_reason) == (True, '', '')
        d = sup.request(1, 6.0, 5.0, 0.2)
        assert d.frame is not None
        sup.sent(d.frame, 70, 0.2)
        assert sup.trip_reason == ''
        sup.on_nack(70, NackReason.OUT_OF_RANGE)
        assert sup.command is None
        assert not sup.running


def test_every_accepted_command_is_counted() -> None:
    sup = _armed(watchdog_s=10.0)
    for k, volts in enumerate((5.0, 6.0, 7.0), start=1):
        d = sup.request(1, volts, 5.0, 0.1 * k)
        assert d.frame is not None
        sup.sent(d.frame, k, 0.1 * k)
        assert sup.accepted == k
