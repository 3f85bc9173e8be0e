"""The rig node's ROS-free logic: calibration, device clock, flap/cycle tracking, safety."""

from __future__ import annotations

import math

import numpy as np
import pytest

from flapwing_rig.devices import SensorParams
from flapwing_rig.errors import ConfigError
from flapwing_rig.protocol import MotorMode, NackReason, Status
from flapwing_rig.safety import CommandLimits, MotorSupervisor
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


def test_stamps_ahead_of_arrival_resync_at_once() -> None:
    clock = DeviceClock(resync_threshold_s=0.05)
    clock.map_batch([0], arrival_ns=2_000_000_000)
    clock.map_batch([500], arrival_ns=1_000_000_000)  # host clock stepped back by 1 s
    assert clock.resyncs == 1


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


def test_a_refresh_feeds_the_watchdog_and_sends_nothing() -> None:
    sup = MotorSupervisor(LIMITS, watchdog_timeout_s=0.2)
    d = sup.request(1, 6.0, 5.0, now=0.0)
    assert d.action == 'send'
    assert d.frame is not None
    sup.sent(d.frame, seq=3, now=0.0)
    sup.on_ack(3)
    assert sup.request(1, 6.0, 5.0, now=0.15).action == 'refresh'
    assert sup.check_timeouts(0.3) == ''  # refreshed at 0.15
    assert sup.check_timeouts(0.36) == 'command_timeout'


def test_a_rejected_command_leaves_the_motor_state_unchanged() -> None:
    sup = MotorSupervisor(LIMITS)
    d = sup.request(1, 6.0, 5.0, now=0.0)
    assert d.frame is not None
    sup.sent(d.frame, 1, 0.0)
    before = sup.command
    rej = sup.request(1, 12.0, 5.0, now=0.1)
    assert (rej.action, rej.reason) == ('reject', 'voltage_range')
    assert sup.command == before
    assert sup.rejected['voltage_range'] == 1
    # A rejected command does not feed the watchdog.
    assert sup.check_timeouts(0.25) == 'command_timeout'


def test_after_a_trip_only_stop_or_a_different_command_rearms() -> None:
    sup = MotorSupervisor(LIMITS)
    d = sup.request(2, 5.0, 2.0, now=0.0)
    assert d.frame is not None
    sup.sent(d.frame, 1, 0.0)
    assert sup.trip('device_lost')
    assert not sup.running
    refresh = sup.request(2, 5.0, 2.0, now=0.1)
    assert (refresh.action, refresh.reason) == ('reject', 'tripped')
    assert sup.request(2, 5.5, 2.0, now=0.1).action == 'send'  # different: re-arms
    stop = sup.request(0, 0.0, 0.0, now=0.1)
    assert stop.frame is not None
    assert stop.frame.mode == MotorMode.STOP
    sup.sent(stop.frame, 2, 0.1)
    assert sup.request(2, 5.0, 2.0, now=0.2).action == 'send'  # after STOP: accepted


def test_latched_device_bits_count_only_after_the_ack() -> None:
    sup = MotorSupervisor(LIMITS)
    d = sup.request(1, 6.0, 5.0, now=0.0)
    assert d.frame is not None
    sup.sent(d.frame, 9, 0.0)
    # Samples in flight still show the previous latch: ignored until the ACK.
    assert sup.on_sample(Status.WATCHDOG_TRIPPED, 0.0, 0.0) == ''
    sup.on_ack(9)
    assert sup.on_sample(RUN, 0.0, 0.0) == ''
    assert sup.on_sample(Status.STALL, 0.0, 0.0) == 'device_stall'
    assert sup.on_sample(Status(0), 0.0, 0.0) == 'device_stopped'
    assert sup.on_sample(RUN, 0.0, -5.1) == 'over_force'


def test_a_nack_reverts_to_the_confirmed_command() -> None:
    sup = MotorSupervisor(LIMITS)
    first = sup.request(1, 6.0, 5.0, now=0.0).frame
    assert first is not None
    sup.sent(first, 1, 0.0)
    sup.on_ack(1)
    second = sup.request(1, 7.0, 5.0, now=0.1).frame
    assert second is not None
    sup.sent(second, 2, 0.1)
    assert sup.on_nack(2, NackReason.OUT_OF_RANGE)
    assert sup.command == first
    assert sup.rejected['device_nack'] == 1


def test_an_unacknowledged_command_trips() -> None:
    sup = MotorSupervisor(LIMITS, watchdog_timeout_s=10.0, ack_timeout_s=0.5)
    d = sup.request(1, 6.0, 5.0, now=0.0)
    assert d.frame is not None
    sup.sent(d.frame, 1, 0.0)
    assert sup.check_timeouts(0.4) == ''
    assert sup.check_timeouts(0.6) == 'no_ack'


def test_commands_are_refused_when_the_node_cannot_drive() -> None:
    sup = MotorSupervisor(LIMITS)
    assert sup.request(1, 6.0, 5.0, 0.0, unavailable='inactive').reason == 'inactive'
    assert sup.request(0, 0.0, 0.0, 0.0, unavailable='inactive').action == 'send'  # STOP still
    assert sup.request(2, 5.0, 1.0, 0.0, frequency_mode=False).reason == 'unsupported_mode'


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
