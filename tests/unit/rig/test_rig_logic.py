"""The rig node's ROS-free logic: calibration, device clock, flap/cycle tracking, safety."""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import pytest

from flapwing_rig.devices import SensorParams
from flapwing_rig.errors import ConfigError
from flapwing_rig.protocol import MotorMode, NackReason, Status
from flapwing_rig.safety import CommandLimits, MotorSupervisor, hello_is_restart
from flapwing_rig.signal_chain import (
    Calibration,
    CycleTracker,
    DeviceClock,
    FlapTracker,
    HostTare,
)

RUN = Status.MOTOR_ENABLED


# ------------------------------------------------------------------ calibration
def test_default_calibration_inverts_the_virtual_sensor_model() -> None:
    sensor = SensorParams()
    cal = Calibration()
    true = np.array([0.3, -1.2])  # thrust, lift [N]
    counts = np.array([sensor.offset_x_counts, sensor.offset_z_counts]) + np.array(
        [sensor.counts_per_newton_x, sensor.counts_per_newton_z]
    ) * (sensor.crosstalk_matrix @ true)
    got = cal.loads(float(counts[0]), float(counts[1]), device_tared=False)
    # Exact inverse up to float rounding of the YAML constants (16 digits).
    np.testing.assert_allclose(got, true, rtol=0, atol=1e-12)


def test_a_device_tare_means_the_offsets_are_not_subtracted() -> None:
    cal = Calibration(crosstalk_matrix=(1.0, 0.0, 0.0, 1.0))
    assert cal.loads(200_000, 0, device_tared=True) == pytest.approx((1.0, 0.0))
    assert cal.loads(212_000, -8_500, device_tared=False) == pytest.approx((1.0, 0.0))


@pytest.mark.parametrize(
    ('period_us', 'ppc', 'expected_hz'),
    [(200_000, 1, 5.0), (100_000, 2, 5.0), (0, 1, 0.0)],
)
def test_frequency_from_the_tachometer_period(
    period_us: int, ppc: int, expected_hz: float
) -> None:
    assert Calibration(tach_pulses_per_cycle=ppc).frequency(period_us) == expected_hz


@pytest.mark.parametrize(
    ('kwargs', 'match'),
    [
        ({'load_scale_n_per_count': (0.0, 1.0)}, 'load_scale_n_per_count'),
        ({'load_offset_counts': (1.0,)}, r'load_offset_counts.*list of 2'),
        ({'crosstalk_matrix': (1.0, 1.0, 1.0, 1.0)}, 'singular'),
        ({'tach_pulses_per_cycle': 0}, r'tach_pulses_per_cycle.*\[1, 255\]'),
        ({'flap_offset_counts': math.nan}, 'flap_offset_counts'),
    ],
)
def test_invalid_calibration_names_the_key(kwargs: dict[str, object], match: str) -> None:
    with pytest.raises(ConfigError, match=match):
        Calibration(**kwargs)  # type: ignore[arg-type]


# ------------------------------------------------------------------ device clock
def test_the_clock_unwraps_device_time_and_keeps_the_spacing() -> None:
    clock = DeviceClock()
    start = (1 << 32) - 1500  # wraps after 3 samples at 500 us
    times = [(start + 500 * k) % (1 << 32) for k in range(8)]
    stamps = clock.map_batch(times, arrival_ns=10_000_000_000)
    assert np.all(np.diff(stamps) == 500_000)
    assert stamps[-1] == 10_000_000_000  # offset from the newest sample's arrival


def test_a_new_connection_never_maps_stamps_backwards() -> None:
    clock = DeviceClock()
    first = clock.map_batch([0, 500, 1000], arrival_ns=5_000_000_000)
    clock.reset()
    # The device restarted its clock and the new arrival estimate is earlier: clamp.
    second = clock.map_batch([0, 500], arrival_ns=4_000_000_000)
    assert second[0] == first[-1] + 1
    assert second[1] - second[0] == 500_000


def test_late_batches_do_not_move_the_offset_but_slow_drift_does() -> None:
    clock = DeviceClock(resync_threshold_s=0.05, window_s=1.0)
    base = 1_000_000_000
    clock.map_batch([0], arrival_ns=base)
    # A host stall: one batch arrives 200 ms late; min lateness over the window stays ~0.
    for k in range(1, 400):
        t_us = 5000 * k
        late = 200_000_000 if k == 100 else 1_000_000
        stamps = clock.map_batch([t_us], arrival_ns=base + t_us * 1000 + late)
    assert clock.resyncs == 0
    assert stamps[-1] == base + 5000 * 399 * 1000
    # The device clock runs 10 % slow: lateness grows past the threshold, the offset follows.
    before = clock.offset_ns
    for k in range(400, 1200):
        t_us = 5000 * k
        clock.map_batch([t_us], arrival_ns=base + round(t_us * 1000 * 1.1))
    assert clock.resyncs >= 1
    assert clock.offset_ns is not None
    assert before is not None
    assert clock.offset_ns > before


def _draining_link(clock: DeviceClock, lag_ns: int = 150_000_000) -> list[int]:
    """A host working off a backlog at start: 10 ms polls, catching up at 4x real time."""
    base = 7_000_000_000
    out: list[int] = []
    k0 = 0
    behind = lag_ns
    for _ in range(150):
        n = 80 if behind > 0 else 20  # samples per poll (2 kHz): 4x real time while behind
        times = [(k0 + j) * 500 for j in range(n)]
        k0 += n
        behind = max(0, behind - (n - 20) * 500_000)
        arrival = base + times[-1] * 1000 + behind + 1_000_000  # + 1 ms transport
        out += clock.map_batch(times, arrival)
    return out


def test_a_link_that_starts_behind_settles_on_the_least_late_batch() -> None:
    settle = DeviceClock(resync_threshold_s=0.05, settle_s=0.25)
    out = _draining_link(settle)
    assert settle.resyncs == 0
    assert settle.offset_ns == 7_000_000_000 + 1_000_000  # the least-late batch: transport only
    assert np.all(np.diff(out) == 500_000)
    assert len(out) < 150 * 20  # the settling samples were held back
    settle.reset()
    assert settle.map_batch([0], arrival_ns=1) == []  # a new link settles again
    # Without settling, the first batch's offset is 150 ms late, and stays so (it cannot be
    # lowered without squeezing a stamp step): the stamps run ahead of their arrival.
    naive = DeviceClock(resync_threshold_s=0.05)
    out = _draining_link(naive)
    assert np.all(np.diff(out) == 500_000)
    assert naive.resyncs == 0
    assert naive.offset_ns is not None
    assert naive.offset_ns - 7_001_000_000 > 100_000_000


def test_stamps_ahead_of_arrival_lower_the_offset_only_across_a_gap() -> None:
    clock = DeviceClock(resync_threshold_s=0.05)
    clock.map_batch([0, 500], arrival_ns=2_000_000_000)
    # The host clock stepped back 1 s: contiguous samples cannot be stamped earlier without
    # breaking the spacing, so the offset stays (no squeezed step, no resync counted) ...
    stamps = clock.map_batch([1000, 1500], arrival_ns=1_000_000_000)
    assert clock.resyncs == 0
    assert stamps[0] - 2_000_000_000 == 500_000
    # ... but after a gap in device time (2 s without samples) it drops at once.
    before = clock.offset_ns
    stamps = clock.map_batch([2_001_500, 2_002_000], arrival_ns=2_900_000_000)
    assert clock.resyncs == 1
    assert clock.offset_ns is not None
    assert before is not None
    assert clock.offset_ns < before - 50_000_000
    assert stamps[1] - stamps[0] == 500_000


# ------------------------------------------------------------------ flap and cycles
def test_cycles_start_every_ppc_pulses_and_the_phase_interpolates() -> None:
    tracker = FlapTracker(Calibration(tach_pulses_per_cycle=2, flap_offset_counts=0.0))
    starts = []
    phases = []
    count = 0
    for k in range(400):  # 5 kHz-like steps of 100 us; a pulse every 50 samples (5 ms)
        if k % 50 == 10:
            count += 1
        est = tracker.update(100 * k, 0, count, 5000)
        starts.append(est.cycle_start)
        phases.append(est.phase_rad)
    idx = [k for k, s in enumerate(starts) if s]
    assert idx == [10, 110, 210, 310]  # first pulse, then every second pulse
    # Half-way between the cycle start and the next pulse: a quarter cycle.
    assert phases[35] == pytest.approx(2 * math.pi * (25 / 50) / 2)
    assert math.isnan(phases[5])  # no pulse yet: phase unknown


def test_flap_rate_is_a_difference_over_the_window() -> None:
    cal = Calibration(flap_scale_rad_per_count=0.001, flap_offset_counts=0.0)
    tracker = FlapTracker(cal, rate_window=4)
    rates = [tracker.update(500 * k, 10 * k, 0, 0).rate_rad_s for k in range(10)]
    assert all(math.isnan(r) for r in rates[:4])
    # 10 counts * 1 mrad per 500 us = 20 rad/s.
    np.testing.assert_allclose(rates[4:], 20.0, rtol=1e-12)


def _run_cycles(tracker: CycleTracker, thrusts: list[float], ramping: bool = False) -> list:
    out = []
    n = 100
    t = 0
    for thrust in thrusts:
        for j in range(n):
            phase = 2 * math.pi * j / n
            r = tracker.update(
                t, j == 0, thrust + 0.5 * math.sin(phase), math.cos(phase), 5.0, 1.0, 3.0, ramping
            )
            t += 1000
            if r is not None:
                out.append(r)
    return out


def test_cycle_means_amplitudes_and_settling() -> None:
    tracker = CycleTracker(settle_rel_tol=0.02, settle_abs_tol_n=0.005)
    results = _run_cycles(tracker, [0.1, 0.3, 0.3, 0.3, 0.3])
    assert [r.cycle_index for r in results] == [0, 1, 2, 3]  # the last cycle is still open
    r = results[2]
    assert r.mean_thrust_n == pytest.approx(0.3, abs=1e-12)
    assert r.mean_lift_n == pytest.approx(0.0, abs=1e-12)
    assert r.thrust_amplitude_n == pytest.approx(0.5, rel=1e-3)  # sampled sine peak
    assert r.lift_amplitude_n == pytest.approx(1.0, rel=1e-3)
    assert r.mean_electrical_power_w == pytest.approx(3.0)
    # Cycle 0 has no predecessor, cycle 1 jumped by 0.2 N; then settled.
    assert [r.settled for r in results] == [False, False, True, True]


def test_cycles_cut_to_one_sample_settle_where_the_amplitude_dwarfs_the_mean() -> None:
    # 8 Hz at 2 kHz on the bench vehicle: thrust ~0 N mean, 7 N inertial amplitude. A speed
    # loop that wobbles by one sample gives cycles of 249-251 samples, whose means move by up to
    # 7 N / 250 = 28 mN: the one-sample term of the tolerance lets them settle ...
    tracker = CycleTracker(settle_rel_tol=0.02, settle_abs_tol_n=0.005)
    period = 250.0
    t, k, out = 0, 0, []
    for lengths in [250, 249, 251, 250, 251, 249, 250]:
        for j in range(lengths):
            x = 0.01 + 7.0 * math.sin(2 * math.pi * (k / period) + 0.3)
            r = tracker.update(t, j == 0, x, 0.0, 8.0, 1.0, 3.0, False)
            t, k = t + 500_000, k + 1
            if r is not None:
                out.append(r)
    assert max(abs(r.mean_thrust_n - 0.01) for r in out) > 0.005  # the cut moves the means
    assert all(r.settled for r in out[1:])
    # ... while a change of the mean larger than that one-sample resolution is not settled.
    jumped = _run_cycles(CycleTracker(settle_rel_tol=0.02, settle_abs_tol_n=0.005),
                         [0.3, 0.3, 0.3 + 0.005 + 0.006 + 2 * 0.5 / 100 + 0.001, 0.3])  # fmt: skip
    assert [r.settled for r in jumped] == [False, True, False]


def test_a_ramping_set_point_is_never_settled() -> None:
    results = _run_cycles(CycleTracker(), [0.3] * 4, ramping=True)
    assert not any(r.settled for r in results)


def test_host_tare_zeroes_the_mean() -> None:
    tare = HostTare(samples=4)
    tare.start()
    for v in (1.0, 1.2, 0.8, 1.0):
        tare.apply(v, -v)
    assert not tare.active
    assert tare.apply(1.0, -1.0) == pytest.approx((0.0, 0.0))


# ------------------------------------------------------------------ safety
LIMITS = CommandLimits(
    voltage_max_v=9.0,
    frequency_max_hz=10.0,
    ramp_rate_max_v_per_s=20.0,
    ramp_rate_max_hz_per_s=10.0,
    default_ramp_v_per_s=5.0,
    default_ramp_hz_per_s=2.0,
    over_force_n=5.0,
)


@pytest.mark.parametrize(
    ('mode', 'value', 'ramp', 'reason'),
    [
        (1, 6.0, 5.0, ''),
        (1, 9.0, 20.0, ''),
        (1, 9.01, 5.0, 'voltage_range'),
        (1, -0.1, 5.0, 'voltage_range'),
        (1, 6.0, 20.5, 'ramp_range'),
        (1, 6.0, -1.0, 'ramp_range'),
        (2, 10.0, 10.0, ''),
        (2, 10.5, 1.0, 'frequency_range'),
        (2, 5.0, 11.0, 'ramp_range'),
        (1, math.nan, 1.0, 'not_finite'),
        (7, 1.0, 1.0, 'bad_mode'),
        (0, 99.0, -5.0, ''),  # STOP ignores value and ramp
    ],
)
def test_command_limits(mode: int, value: float, ramp: float, reason: str) -> None:
    _, got, detail = LIMITS.validate(mode, value, ramp)
    assert got == reason
    assert bool(detail) == bool(reason)


def test_ramp_zero_selects_the_default_ramp() -> None:
    cmd, reason, _ = LIMITS.validate(2, 4.0, 0.0)
    assert reason == ''
    assert cmd.ramp_rate == LIMITS.default_ramp_hz_per_s


def _armed(**kwargs: float) -> MotorSupervisor:
    """A supervisor that has seen a STOP command (armed)."""
    sup = MotorSupervisor(LIMITS, **kwargs)  # type: ignore[arg-type]
    stop = sup.request(0, 0.0, 0.0, now=0.0)
    assert stop.frame is not None
    sup.sent(stop.frame, seq=0, now=0.0)
    assert sup.armed
    return sup


def _send(sup: MotorSupervisor, mode: int, value: float, ramp: float, seq: int, now: float) -> Any:
    d = sup.request(mode, value, ramp, now=now)
    assert d.action == 'send', d
    assert d.frame is not None
    sup.sent(d.frame, seq, now)
    return d.frame


def test_a_new_supervisor_is_disarmed_until_a_stop_command() -> None:
    sup = MotorSupervisor(LIMITS)
    assert not sup.armed
    assert sup.disarm_reason == 'node_start'
    d = sup.request(1, 6.0, 5.0, now=0.0)
    assert (d.action, d.reason) == ('reject', 'disarmed')
    assert 'STOP' in d.detail
    assert 'started' in d.detail
    # Any number of refreshes, or different set-points, stay refused.
    for k in range(5):
        assert sup.request(1, 6.0 + 0.1 * k, 5.0, now=0.01 * k).reason == 'disarmed'
    assert sup.rejected['disarmed'] == 6
    assert not sup.running
    stop = sup.request(0, 0.0, 0.0, now=0.1)
    assert stop.action == 'send'
    assert stop.frame is not None
    assert not sup.armed  # not before the STOP was written
    sup.sent(stop.frame, 1, 0.1)
    assert sup.armed
    assert sup.disarm_reason == ''
    assert sup.request(1, 6.0, 5.0, now=0.2).action == 'send'


def test_a_refresh_feeds_the_watchdog_and_sends_nothing() -> None:
    sup = _armed(watchdog_timeout_s=0.2)
    _send(sup, 1, 6.0, 5.0, seq=3, now=0.0)
    sup.on_ack(3)
    assert sup.request(1, 6.0, 5.0, now=0.15).action == 'refresh'
    assert sup.refreshes == 1
    assert sup.check_timeouts(0.3) == ''  # refreshed at 0.15
    assert sup.check_timeouts(0.36) == 'command_timeout'


def test_a_rejected_command_leaves_the_motor_state_unchanged() -> None:
    sup = _armed()
    _send(sup, 1, 6.0, 5.0, 1, 0.0)
    before = sup.command
    rej = sup.request(1, 12.0, 5.0, now=0.1)
    assert (rej.action, rej.reason) == ('reject', 'voltage_range')
    assert sup.command == before
    assert sup.armed
    assert sup.rejected['voltage_range'] == 1
    # A rejected command does not feed the watchdog.
    assert sup.check_timeouts(0.25) == 'command_timeout'


@pytest.mark.parametrize(
    'reason', ['command_timeout', 'device_lost', 'device_reset', 'stop_service', 'over_force']
)
def test_after_a_trip_only_a_stop_command_rearms(reason: str) -> None:
    sup = _armed()
    _send(sup, 2, 5.0, 2.0, 1, 0.0)
    assert sup.trip(reason)
    assert sup.trips[reason] == 1
    assert sup.trip_reason == reason
    assert not sup.running
    assert not sup.armed
    assert sup.disarm_reason == reason
    refresh = sup.request(2, 5.0, 2.0, now=0.1)
    assert (refresh.action, refresh.reason) == ('reject', 'disarmed')
    different = sup.request(2, 5.5, 2.0, now=0.1)  # a different command does not re-arm
    assert (different.action, different.reason) == ('reject', 'disarmed')
    stop = sup.request(0, 0.0, 0.0, now=0.1)
    assert stop.frame is not None
    assert stop.frame.mode == MotorMode.STOP
    sup.sent(stop.frame, 2, 0.1)
    assert sup.trip_reason == ''
    assert sup.request(2, 5.0, 2.0, now=0.2).action == 'send'  # after STOP: accepted


def test_a_trip_while_stopped_disarms_but_is_not_counted() -> None:
    sup = _armed()
    assert not sup.trip('device_lost')
    assert sup.trips['device_lost'] == 0
    assert not sup.armed
    assert sup.request(1, 6.0, 5.0, now=0.0).reason == 'disarmed'


def test_latched_device_bits_count_only_after_the_ack() -> None:
    sup = _armed()
    # The latch of an earlier stop, seen before any command: it disarms at once.
    assert sup.on_sample(Status.WATCHDOG_TRIPPED, 0.0, 0.0) == 'device_watchdog'
    sup.trip('device_watchdog')
    stop = sup.request(0, 0.0, 0.0, now=0.0).frame
    assert stop is not None
    sup.sent(stop, 8, 0.0)
    # STOP keeps the device's latch: an old latch does not disarm again.
    assert sup.on_sample(Status.WATCHDOG_TRIPPED, 0.0, 0.0) == ''
    assert sup.armed
    _send(sup, 1, 6.0, 5.0, 9, 0.0)
    # Samples in flight still show the previous latch: ignored until the ACK.
    assert sup.on_sample(Status.WATCHDOG_TRIPPED, 0.0, 0.0) == ''
    sup.on_ack(9)
    assert sup.on_sample(RUN, 0.0, 0.0) == ''
    assert sup.on_sample(RUN | Status.STALL, 0.0, 0.0) == 'device_stall'
    assert sup.on_sample(Status(0), 0.0, 0.0) == 'device_stopped'
    assert sup.on_sample(RUN, 0.0, -5.1) == 'over_force'


@pytest.mark.parametrize(
    ('bit', 'reason'),
    [
        (Status.WATCHDOG_TRIPPED, 'device_watchdog'),
        (Status.STALL, 'device_stall'),
        (Status.OVER_FORCE, 'device_over_force'),
        (Status.OVER_CURRENT, 'device_over_current'),
    ],
)
def test_a_newly_latched_device_bit_trips_even_while_awaiting_the_ack(
    bit: Status, reason: str
) -> None:
    sup = _armed()
    assert sup.on_sample(RUN, 0.0, 0.0) == ''
    _send(sup, 1, 6.0, 5.0, 4, 0.0)
    assert sup.awaiting_ack
    assert sup.on_sample(RUN, 0.0, 0.0) == ''
    assert sup.on_sample(bit, 0.0, 0.0) == reason  # the device stopped the motor itself


@pytest.mark.parametrize(('thrust', 'lift'), [(5.1, 0.0), (-5.1, 0.0), (0.0, 5.1), (0.0, -5.1)])
def test_over_force_on_either_axis_trips(thrust: float, lift: float) -> None:
    sup = _armed()
    _send(sup, 1, 6.0, 5.0, 1, 0.0)
    sup.on_ack(1)
    assert sup.on_sample(RUN, 4.99, -4.99) == ''  # at the limit: fine
    assert sup.on_sample(RUN, thrust, lift) == 'over_force'


def test_over_force_is_not_checked_while_stopped() -> None:
    sup = _armed()
    assert sup.on_sample(Status(0), 9.0, 9.0) == ''


def test_a_nack_reverts_to_the_confirmed_command() -> None:
    sup = _armed()
    first = _send(sup, 1, 6.0, 5.0, 1, 0.0)
    sup.on_ack(1)
    _send(sup, 1, 7.0, 5.0, 2, 0.1)
    assert sup.on_nack(2, NackReason.OUT_OF_RANGE)
    assert sup.command == first
    assert sup.rejected['device_nack'] == 1
    assert sup.on_nack(2, NackReason.OUT_OF_RANGE) == ''  # not pending any more


def test_an_unacknowledged_command_is_resent_then_trips() -> None:
    sup = _armed(watchdog_timeout_s=10.0, ack_timeout_s=0.4)
    assert sup.retry_interval_s == pytest.approx(0.1)
    cmd = _send(sup, 1, 6.0, 5.0, 1, 0.0)
    assert sup.resend_due(0.09) is None
    for k, t in enumerate((0.1, 0.201, 0.302)):
        assert sup.resend_due(t) is cmd
        sup.resent(cmd, 10 + k, t)
        assert sup.resend_due(t + 0.05) is None
    assert sup.resends == 3
    assert sup.resend_due(0.39) is None  # retries used up
    assert sup.check_timeouts(0.39) == ''
    assert sup.check_timeouts(0.41) == 'no_ack'  # measured from the first send


def test_the_ack_of_a_resend_settles_the_command() -> None:
    sup = _armed(watchdog_timeout_s=10.0, ack_timeout_s=0.4)
    cmd = _send(sup, 1, 6.0, 5.0, 1, 0.0)
    sup.resent(cmd, 2, 0.1)
    sup.on_ack(2)
    assert not sup.awaiting_ack
    assert sup.resend_due(0.3) is None
    assert sup.check_timeouts(1.0) == ''
    sup.on_ack(1)  # a late ACK of the first copy changes nothing
    assert sup.command is cmd


def test_the_ack_of_a_later_command_settles_earlier_ones() -> None:
    sup = _armed(watchdog_timeout_s=10.0, ack_timeout_s=0.4)
    _send(sup, 1, 6.0, 5.0, 1, 0.0)  # its ACK is lost
    second = _send(sup, 1, 6.5, 5.0, 2, 0.05)
    third = _send(sup, 1, 7.0, 5.0, 3, 0.1)
    sup.on_ack(2)
    assert sup.awaiting_ack  # the third is still pending
    assert sup.check_timeouts(0.45) == ''  # the first no longer counts
    assert sup.check_timeouts(0.55) == 'no_ack'  # the third does
    sup.on_ack(3)
    assert not sup.awaiting_ack
    assert sup.command is third
    del second


def test_no_retries_when_disabled() -> None:
    sup = _armed(watchdog_timeout_s=10.0, ack_timeout_s=0.4, ack_retries=0)
    _send(sup, 1, 6.0, 5.0, 1, 0.0)
    assert sup.resend_due(0.39) is None
    assert sup.check_timeouts(0.41) == 'no_ack'


@pytest.mark.parametrize('bad', [-1, 21, 1.5, True])
def test_ack_retries_out_of_range_is_refused(bad: object) -> None:
    with pytest.raises(ConfigError, match='ack_retries'):
        MotorSupervisor(LIMITS, ack_retries=bad)  # type: ignore[arg-type]


def test_retries_survive_a_lossy_ack_channel_over_1000_set_point_changes() -> None:
    """1 % of ACK frames lost (the rate of frames hit by 1 % corruption): no no_ack trip."""
    rng = np.random.default_rng(15)
    sup = _armed(watchdog_timeout_s=10.0, ack_timeout_s=0.5)
    t, seq, lost = 0.0, 1, 0
    latency = 0.01  # ACK round trip [s]
    in_flight: list[tuple[float, int]] = []
    for k in range(1000):
        d = sup.request(1, 1.0 + (k % 50) * 0.1, 5.0, now=t)
        if d.action == 'send':
            assert d.frame is not None
            sup.sent(d.frame, seq, t)
            in_flight.append((t + latency, seq))
            seq += 1
        for _ in range(25):  # 0.25 s until the next set-point, in 10 ms steps
            t += 0.01
            for due, s in [x for x in in_flight if x[0] <= t]:
                in_flight.remove((due, s))
                if rng.random() < 0.01:
                    lost += 1
                else:
                    sup.on_ack(s)
            assert sup.check_timeouts(t) == ''
            frame = sup.resend_due(t)
            if frame is not None:
                sup.resent(frame, seq, t)
                in_flight.append((t + latency, seq))
                seq += 1
            sup.request(1, 1.0 + (k % 50) * 0.1, 5.0, now=t)  # the controller's refresh
    assert lost > 3  # the channel did lose ACKs ...
    assert sup.resends >= lost - 1  # ... and each lost one of the command in force was re-sent
    assert sup.trips['no_ack'] == 0


def test_commands_are_refused_when_the_node_cannot_drive() -> None:
    sup = _armed()
    assert sup.request(1, 6.0, 5.0, 0.0, unavailable='inactive').reason == 'inactive'
    assert sup.request(0, 0.0, 0.0, 0.0, unavailable='inactive').action == 'send'  # STOP still
    assert sup.request(2, 5.0, 1.0, 0.0, frequency_mode=False).reason == 'unsupported_mode'
    stop = sup.request(0, 0.0, 0.0, 0.0, unavailable='device_unavailable')
    assert (stop.action, stop.reason) == ('reject', 'device_unavailable')


@pytest.mark.parametrize(
    ('prev', 'seq', 'restart'),
    [
        (-1, 0, False),  # the handshake's HELLO
        (-1, 500, False),
        (41, 42, False),  # the answer to a GET_VERSION: the stream continues
        (41, 41 + 256, False),  # frames lost in between
        (41, 41 + 257, True),
        (65535, 1, False),  # wraps
        (65530, 0, True),  # a rebooted device opens with seq 0
        (9000, 3, True),  # numbering restarted
        (9000, 9000, True),  # not forward
    ],
)
def test_a_hello_is_a_restart_only_when_its_sequence_does_not_continue(
    prev: int, seq: int, restart: bool
) -> None:
    assert hello_is_restart(prev, seq) is restart


def test_the_node_logic_modules_do_not_load_ros() -> None:
    import json
    import subprocess
    import sys

    code = (
        'import json, sys\n'
        'import flapwing_rig.signal_chain, flapwing_rig.safety\n'
        "print(json.dumps(sorted(m for m in sys.modules if m.split('.')[0] in "
        "{'rclpy', 'flapwing_msgs', 'geometry_msgs', 'std_msgs'})))\n"
    )
    out = subprocess.run(
        [sys.executable, '-c', code], capture_output=True, text=True, check=True, timeout=60
    )
    assert json.loads(out.stdout.strip().splitlines()[-1]) == []
