"""Virtual rig physics and firmware, offline (no threads): time advances sample by sample."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from flapwing_rig.devices import (
    FaultConfig,
    FirmwareParams,
    HarmonicLoadModel,
    MechanismParams,
    MotorParams,
    SensorParams,
    TableLoadModel,
    VirtualRig,
    VirtualRigConfig,
)
from flapwing_rig.errors import ConfigError
from flapwing_rig.protocol import (
    Ack,
    FrameType,
    Heartbeat,
    MotorCommand,
    MotorMode,
    Nack,
    NackReason,
    Sample,
    Status,
    StreamDecoder,
    Tare,
    decode_all,
    encode,
)

FS = 2000  # default sample rate [Hz]
QUIET = VirtualRigConfig(noise_scale=0.0)


def rig_with(**changes: object) -> VirtualRig:
    """A noiseless rig with some config groups replaced."""
    return VirtualRig(dataclasses.replace(QUIET, **changes))  # type: ignore[arg-type]


class Host:
    """Drives a VirtualRig like a host: commands in, decoded frames out."""

    def __init__(self, rig: VirtualRig) -> None:
        self.rig = rig
        self.decoder = StreamDecoder()
        self.seq = 0
        self.frames: list[object] = []
        rig.link_up()
        self.send(Heartbeat())  # first host frame: streaming starts

    def send(self, frame: object) -> int:
        self.seq += 1
        self.sent_at = self.rig.time_s
        self.rig.receive(encode(frame, seq=self.seq))  # type: ignore[arg-type]
        return self.seq

    def run(self, seconds: float, heartbeat_s: float | None = 0.05) -> list[Sample]:
        """Advance, sending heartbeats; returns the samples of this period."""
        out: list[Sample] = []
        step = round((heartbeat_s or 0.01) * FS)
        for _ in range(round(seconds * FS / step)):
            if heartbeat_s:
                self.send(Heartbeat())
            frames = self.decoder.feed(self.rig.advance(step))
            self.frames += frames
            out += [f for f in frames if isinstance(f, Sample)]
        return out


def forces(samples: list[Sample], sensor: SensorParams) -> np.ndarray:
    """Counts -> (thrust, lift) [N], shape (2, n), inverting the sensor model exactly."""
    counts = np.array([[s.load_x_counts for s in samples], [s.load_z_counts for s in samples]])
    offset = np.array([[sensor.offset_x_counts], [sensor.offset_z_counts]])
    gain = np.array([[sensor.counts_per_newton_x], [sensor.counts_per_newton_z]])
    return np.linalg.solve(sensor.crosstalk_matrix, (counts - offset) / gain)


def flap_angle(samples: list[Sample], sensor: SensorParams) -> np.ndarray:
    """Flap sensor counts -> flap angle [rad]."""
    flap = np.array([s.flap_counts for s in samples], dtype=float)
    return (flap - sensor.flap_offset_counts) / sensor.flap_counts_per_rad


def test_motor_settles_on_the_voltage_to_frequency_map() -> None:
    rig = rig_with()
    host = Host(rig)
    host.send(MotorCommand(MotorMode.VOLTAGE, 6.0, ramp_rate=50.0))
    samples = host.run(3.0)  # 12 time constants
    expected = rig.config.motor.steady_frequency_hz(6.0)
    assert expected == pytest.approx(6.25)  # 1.25 Hz/V * (6 V - 1 V dead band)
    # First-order lag settled to exp(-12) ~ 6e-6 of the step.
    assert rig.state.frequency_hz == pytest.approx(expected, rel=1e-4)
    # Tachometer: the period is interpolated between samples, so it is exact to rounding (1 us).
    period_s = samples[-1].tach_period_us * 1e-6
    assert 1.0 / period_s == pytest.approx(expected, rel=1e-4)
    # Pulse count = revolutions = integral of f; one pulse per revolution.
    assert samples[-1].tach_count == math.floor(rig.state.phase_rad / (2 * math.pi)) % 65536


def test_speed_follows_a_first_order_lag() -> None:
    fw = FirmwareParams(max_ramp_v_per_s=1e4)  # a practically instant voltage step
    rig = rig_with(firmware=fw)
    host = Host(rig)
    host.send(MotorCommand(MotorMode.VOLTAGE, 9.0, ramp_rate=1e4))
    tau = rig.config.motor.time_constant_s
    host.run(tau, heartbeat_s=0.025)
    f_ss = rig.config.motor.steady_frequency_hz(9.0)
    # 1 - 1/e after one time constant; the 1 ms ramp and 1 sample of lag shift it by < 0.5 %.
    assert rig.state.frequency_hz / f_ss == pytest.approx(1.0 - math.exp(-1.0), rel=5e-3)


def test_frequency_mode_reaches_the_set_point_through_the_ramp() -> None:
    rig = rig_with()
    host = Host(rig)
    host.send(MotorCommand(MotorMode.FREQUENCY, 5.0, ramp_rate=10.0))
    samples = host.run(0.25)
    assert samples[-1].status & Status.RAMPING  # 0.5 s of ramp to 5 Hz
    host.run(2.5)
    assert rig.state.frequency_hz == pytest.approx(5.0, rel=1e-3)
    assert not host.run(0.05)[-1].status & Status.RAMPING


def test_flap_angle_is_the_harmonic_profile_of_the_crank_phase() -> None:
    rig = rig_with()
    host = Host(rig)
    host.send(MotorCommand(MotorMode.VOLTAGE, 6.0, ramp_rate=50.0))
    host.run(2.0)
    samples = host.run(1.0)
    sensor = rig.config.sensor
    gamma = flap_angle(samples, sensor)
    # +-30 deg stroke (paper Table 1), quantised to 1 count = 0.022 deg.
    np.testing.assert_allclose(
        gamma.max(), math.radians(30.0), atol=2 / sensor.flap_counts_per_rad
    )
    np.testing.assert_allclose(
        gamma.min(), math.radians(-30.0), atol=2 / sensor.flap_counts_per_rad
    )


def _half_stroke_thrust(backlash: float) -> tuple[float, float, float]:
    mech = MechanismParams(backlash_fraction=backlash)
    rig = rig_with(mechanism=mech)
    host = Host(rig)
    host.send(MotorCommand(MotorMode.VOLTAGE, 6.0, ramp_rate=50.0))
    host.run(2.0)
    samples = host.run(2.0)
    thrust = forces(samples, rig.config.sensor)[0]
    gamma = flap_angle(samples, rig.config.sensor)
    rate = np.gradient(gamma)
    up = thrust[rate > 0].mean()
    down = thrust[rate < 0].mean()
    peak = HarmonicLoadModel().mean_thrust(rig.state.frequency_hz) * 2.0  # (1 - cos) peaks at 2x
    return float(up), float(down), float(peak)


def test_downstroke_backlash_reduces_only_the_downstroke_thrust() -> None:
    up0, down0, _ = _half_stroke_thrust(0.0)
    # The stand-in model is symmetric; sampling over whole cycles leaves < 1 % imbalance.
    assert down0 == pytest.approx(up0, rel=1e-2)
    up, down, peak = _half_stroke_thrust(0.3)
    assert up == pytest.approx(up0, rel=2e-2)  # window edges reach slightly into the upstroke
    # Gap 0.3 * peak over the downstroke; the smoothed window averages ~0.9 over the half cycle.
    assert down0 - down == pytest.approx(0.3 * peak * 0.9, rel=0.1)


def test_electrical_power_is_wing_power_over_efficiency_plus_friction() -> None:
    rig = rig_with()
    host = Host(rig)
    host.send(MotorCommand(MotorMode.VOLTAGE, 7.0, ramp_rate=50.0))
    host.run(2.5)
    samples = host.run(2.0)
    v = np.array([s.motor_voltage_mv for s in samples]) * 1e-3
    i = np.array([s.motor_current_ma for s in samples]) * 1e-3
    motor = rig.config.motor
    f = rig.state.frequency_hz
    phase = np.linspace(0, 2 * np.pi, 512, endpoint=False)
    wing = float(np.mean(HarmonicLoadModel().loads(phase, f)[2]))
    friction = motor.friction_power_w * (1 - math.exp(-f / motor.friction_onset_hz))
    assert friction == pytest.approx(4.8, rel=1e-3)  # paper Sec. 6 at flapping speeds
    # 2 s = 15 whole cycles at 7.5 Hz; mV/mA rounding is < 0.1 %.
    assert np.mean(v * i) == pytest.approx(wing / motor.mechanism_efficiency + friction, rel=5e-3)


def test_noise_drift_and_crosstalk_are_present_and_seeded() -> None:
    def stream(seed: int) -> bytes:
        return VirtualRig(VirtualRigConfig(seed=seed)).generate(1.0)

    assert stream(3) == stream(3)
    assert stream(3) != stream(4)
    rig = VirtualRig(VirtualRigConfig(seed=5))
    host = Host(rig)
    samples = host.run(4.0)
    sensor = rig.config.sensor
    f = forces(samples, sensor)
    # Motor off: white noise of 2 mN per axis dominates the 1-sample scatter.
    assert np.std(np.diff(f[0])) / math.sqrt(2) == pytest.approx(sensor.noise_x_n, rel=0.1)
    # Drift: 20 counts/s linear (+ random walk of 30 counts/sqrt(s)) on channel x over 4 s.
    counts_drift = (f[0, -2000:].mean() - f[0, :2000].mean()) * sensor.counts_per_newton_x
    assert counts_drift == pytest.approx(sensor.drift_x_counts_per_s * 3.0, abs=4 * 30 * 3**0.5)


def test_crosstalk_puts_lift_on_the_thrust_channel() -> None:
    sensor = SensorParams(crosstalk_xz=0.1, crosstalk_zx=0.0)
    rig = rig_with(sensor=sensor)
    host = Host(rig)
    host.send(MotorCommand(MotorMode.VOLTAGE, 6.0, ramp_rate=50.0))
    host.run(2.0)
    samples = host.run(1.0)
    counts = np.array([s.load_x_counts for s in samples], dtype=float)
    raw_x = (counts - sensor.offset_x_counts) / sensor.counts_per_newton_x
    true = forces(samples, sensor)
    np.testing.assert_allclose(raw_x, true[0] + 0.1 * true[1], atol=2 / 200_000)  # 2 counts


def test_watchdog_stops_the_motor_when_commands_stop() -> None:
    rig = rig_with()
    host = Host(rig)
    host.send(MotorCommand(MotorMode.VOLTAGE, 6.0, ramp_rate=50.0))
    host.run(1.0)
    last_alive = host.sent_at
    samples = host.run(0.5, heartbeat_s=None)
    enabled = [s for s in samples if s.status & Status.MOTOR_ENABLED]
    watchdog = rig.config.firmware.watchdog_s
    # Motor enabled until the watchdog period has passed, then off (to one sample).
    t_off = enabled[-1].device_time_us * 1e-6 - last_alive
    assert t_off == pytest.approx(watchdog, abs=1.5 / FS)
    assert samples[-1].status & Status.WATCHDOG_TRIPPED
    # Heartbeats alone never restart it; a new MOTOR command does and clears the latch.
    after = host.run(0.3)
    assert not any(s.status & Status.MOTOR_ENABLED for s in after)
    host.send(MotorCommand(MotorMode.VOLTAGE, 6.0, ramp_rate=50.0))
    resumed = host.run(0.1)
    assert resumed[-1].status & Status.MOTOR_ENABLED
    assert not resumed[-1].status & Status.WATCHDOG_TRIPPED


def test_link_loss_stops_the_motor_at_once() -> None:
    rig = rig_with()
    host = Host(rig)
    host.send(MotorCommand(MotorMode.VOLTAGE, 6.0, ramp_rate=50.0))
    host.run(0.5)
    rig.link_down()
    assert not rig.state.motor_enabled
    assert rig.state.voltage_v == pytest.approx(6.0)  # until the next sample step
    assert rig.advance(10) == b''  # nothing is sent without a link
    assert rig.state.voltage_v == 0.0
    assert rig.stats.watchdog_trips == 1


def test_stalled_mechanism_trips_stall_protection() -> None:
    rig = rig_with()
    host = Host(rig)
    host.send(MotorCommand(MotorMode.VOLTAGE, 6.0, ramp_rate=50.0))
    host.run(1.5)
    rig.set_stall(True)
    stalled = host.run(0.2)
    motor = rig.config.motor
    # Jammed: speed -> 0 within a few stall time constants; current -> V / R (locked rotor).
    assert rig.state.frequency_hz < 0.01
    assert stalled[-1].motor_current_ma * 1e-3 == pytest.approx(
        6.0 / motor.winding_resistance_ohm, abs=0.01
    )
    samples = host.run(2.0)
    tripped = [s for s in samples if s.status & Status.STALL]
    assert tripped
    assert not tripped[0].status & Status.MOTOR_ENABLED
    fw = rig.config.firmware
    # Trip after stall_detect + 2 tau + 2 expected periods without a pulse (docs, firmware).
    limit = fw.stall_detect_s + 2 * motor.time_constant_s + 2 / 6.25
    assert tripped[0].device_time_us * 1e-6 - 1.5 < limit + 0.2
    assert rig.stats.stall_trips == 1
    assert samples[-1].motor_current_ma == 0


@pytest.mark.parametrize(
    ('axis', 'flags'),
    [
        ('x', Status.SATURATION_X),
        ('z', Status.SATURATION_Z),
        ('both', Status.SATURATION_X | Status.SATURATION_Z),
    ],
)
def test_saturation_fault_pins_the_channel_to_the_rail(axis: str, flags: Status) -> None:
    rig = rig_with(faults=FaultConfig(saturate_at_s=0.2, saturate_for_s=0.2, saturate_axis=axis))
    host = Host(rig)
    samples = host.run(0.6)
    t = np.array([s.device_time_us for s in samples]) * 1e-6
    sat = np.array([(s.status & flags) == flags for s in samples])
    inside = (t >= 0.21) & (t < 0.39)  # batch granularity: 50 ms heartbeat steps here
    assert sat[inside].all()
    assert not sat[(t < 0.19) | (t > 0.41)].any()
    rail = rig.config.sensor.adc_full_scale_counts
    pinned = [
        s.load_x_counts if axis != 'z' else s.load_z_counts
        for s, i in zip(samples, inside, strict=True)
        if i
    ]
    assert set(pinned) == {rail}


def test_out_of_range_commands_are_nacked_and_leave_the_motor_alone() -> None:
    rig = rig_with()
    host = Host(rig)
    ok = host.send(MotorCommand(MotorMode.VOLTAGE, 5.0, ramp_rate=50.0))
    host.run(1.0)
    state = rig.state
    bad = [
        host.send(MotorCommand(MotorMode.VOLTAGE, 13.0, ramp_rate=5.0)),  # > 12 V
        host.send(MotorCommand(MotorMode.VOLTAGE, 5.0, ramp_rate=0.0)),  # ramp must be > 0
        host.send(MotorCommand(MotorMode.FREQUENCY, 20.0, ramp_rate=1.0)),  # > 12 Hz
    ]
    host.run(0.2)
    acks = [f for f in host.frames if isinstance(f, Ack)]
    nacks = [f for f in host.frames if isinstance(f, Nack)]
    assert [(a.acked_type, a.acked_seq) for a in acks] == [(FrameType.MOTOR, ok)]
    assert [(n.nacked_seq, n.reason) for n in nacks] == [(s, NackReason.OUT_OF_RANGE) for s in bad]
    assert rig.state.voltage_v == state.voltage_v == 5.0
    assert rig.state.motor_enabled


def test_device_tare_zeroes_the_mean_load_within_the_noise() -> None:
    rig = VirtualRig(VirtualRigConfig(seed=11))
    host = Host(rig)
    host.run(0.5)
    host.send(Tare(samples=1000))
    during = host.run(0.5)
    assert during[0].status & Status.TARE_ACTIVE
    after = host.run(0.5)
    assert after[-1].status & Status.TARED
    counts = np.array([[s.load_x_counts for s in after], [s.load_z_counts for s in after]])
    sensor = rig.config.sensor
    sigma = np.array([sensor.noise_x_n * sensor.counts_per_newton_x,
                      sensor.noise_z_n * sensor.counts_per_newton_z])  # fmt: skip
    # Mean within 4 standard errors of the tare average (1000 samples) plus drift over 0.75 s.
    tolerance = 4 * sigma / math.sqrt(1000) + 4 * 30 * math.sqrt(0.75) + 20 * 0.75
    assert np.all(np.abs(counts.mean(axis=1)) < tolerance)
    first = host.send(Tare(samples=4000))
    second = host.send(Tare(samples=10))
    host.run(0.1)
    assert [(f.nacked_seq, f.reason) for f in host.frames if isinstance(f, Nack)] == [
        (second, NackReason.BUSY)
    ]
    assert first in [f.acked_seq for f in host.frames if isinstance(f, Ack)]


def test_over_force_limit_trips_a_stop() -> None:
    fw = FirmwareParams(over_force_counts=50_000)  # 0.25 N on channel x
    rig = rig_with(firmware=fw)
    host = Host(rig)
    host.send(Tare(samples=100))
    host.run(0.2)
    host.send(MotorCommand(MotorMode.VOLTAGE, 9.0, ramp_rate=50.0))
    samples = host.run(3.0)
    tripped = [s for s in samples if s.status & Status.OVER_FORCE]
    assert tripped
    assert not tripped[0].status & Status.MOTOR_ENABLED
    assert rig.stats.over_force_trips == 1


@pytest.mark.parametrize(
    'faults',
    [
        FaultConfig(corrupt_rate=0.02),
        FaultConfig(truncate_rate=0.02),
        FaultConfig(corrupt_rate=0.01, truncate_rate=0.01, garbage_rate=0.02),
    ],
)
def test_injected_byte_faults_are_exactly_the_frames_the_decoder_loses(
    faults: FaultConfig,
) -> None:
    rig = VirtualRig(VirtualRigConfig(seed=2, faults=faults))
    data = rig.generate(2.0)
    frames, stats = decode_all(data)
    rs = rig.stats
    assert rs.damaged > 20  # 2 % of 4000 frames
    # The seeded stream ends with an intact frame, so every loss shows up as a sequence gap.
    assert frames[-1].seq == rs.frames_sent - 1
    # Every damaged frame is lost and nothing else is: no false decodes, no resync losses.
    assert stats.frames_lost == rs.damaged
    assert len(frames) + rs.damaged == rs.frames_sent
    # Damage that hits a sync byte removes the candidate altogether; the rest are rejected.
    assert rs.damaged * 0.8 <= stats.rejected <= rs.damaged
    if faults.corrupt_rate == 0:  # cut-short frames are told apart from corrupted ones
        assert stats.truncated == stats.rejected
    if faults.truncate_rate == 0:
        assert stats.truncated == 0


def test_dropped_bytes_lose_frames_but_never_stall_the_decoder() -> None:
    rig = VirtualRig(VirtualRigConfig(seed=9, faults=FaultConfig(drop_byte_rate=1e-3)))
    frames, stats = decode_all(rig.generate(2.0))
    dropped = rig.stats.dropped_bytes
    assert dropped > 50  # 1e-3 of ~144 kB
    # A dropped byte damages at most the frame it belongs to (and, if it hit a length or sync
    # byte, the candidate after it is still found by resync).
    assert stats.frames_lost <= dropped
    assert len(frames) >= rig.stats.frames_sent - dropped


def test_table_model_reproduces_the_function_it_tabulates() -> None:
    model = HarmonicLoadModel()
    table = TableLoadModel.from_function(
        lambda ph, f: model.loads(ph, f), np.linspace(0.0, 10.0, 41), n_phase=256
    )
    rng = np.random.default_rng(0)
    phase = rng.uniform(-10, 10, 2000)
    freq = rng.uniform(0, 10, 2000)
    # Linear interpolation error ~ h^2/8 * max|d2/dphase2|: (2pi/256)^2/8 * 4 * amplitude ~ 3e-4.
    for got, want in zip(table.loads(phase, freq), model.loads(phase, freq), strict=True):
        np.testing.assert_allclose(got, want, atol=2e-3 * np.max(np.abs(want)) + 1e-12)


def test_table_model_round_trips_through_a_file(tmp_path) -> None:
    model = HarmonicLoadModel()
    table = TableLoadModel.from_function(
        lambda ph, f: model.loads(ph, f), [1.0, 5.0, 9.0], n_phase=16, source='stand-in'
    )
    table.save(tmp_path / 't.npz')
    back = TableLoadModel.load(tmp_path / 't.npz')
    assert back.source == 'stand-in'
    for a, b in zip(table.loads(1.0, 3.0), back.loads(1.0, 3.0), strict=True):
        np.testing.assert_array_equal(a, b)
    # Below the first grid frequency the loads fade to zero (no flapping, no loads).
    assert all(np.all(x == 0) for x in table.loads(np.arange(4.0), 0.0))


@pytest.mark.parametrize(
    ('factory', 'match'),
    [
        (lambda: MotorParams(time_constant_s=0.0), 'time_constant_s'),
        (lambda: MechanismParams(backlash_fraction=2.0), 'backlash_fraction'),
        (lambda: SensorParams(crosstalk_xz=0.9), 'crosstalk_xz'),
        (lambda: FirmwareParams(sample_rate_hz=0), 'sample_rate_hz'),
        (lambda: FaultConfig(corrupt_rate=1.5), 'corrupt_rate'),
        (lambda: FaultConfig(saturate_axis='y'), 'saturate_axis'),
        (lambda: VirtualRigConfig(noise_scale=-1.0), 'noise_scale'),
    ],
)
def test_invalid_parameters_name_the_parameter(factory, match: str) -> None:
    with pytest.raises(ConfigError, match=match):
        factory()


def test_the_watchdog_latch_survives_stop_and_a_new_host_sees_it() -> None:
    """rig-protocol.md section 5 (issue 15): latched bits clear only on a non-STOP command."""
    rig = rig_with()
    host = Host(rig)
    host.send(MotorCommand(MotorMode.VOLTAGE, 6.0, ramp_rate=50.0))
    assert rig.stats.motor_starts == 1
    host.run(0.2)
    host.run(0.5, heartbeat_s=None)  # the host is gone: the device watchdog stops the motor
    assert rig.stats.watchdog_trips == 1
    # A new host on the same link (the device did not see it go): STOP, heartbeats.
    new = Host(rig)
    new.send(MotorCommand(MotorMode.STOP))
    samples = new.run(0.2)
    assert all(s.status & Status.WATCHDOG_TRIPPED for s in samples)
    assert not any(s.status & Status.MOTOR_ENABLED for s in samples)
    assert rig.stats.motor_starts == 1  # heartbeats and STOP never start it
    # Frame numbering continued across the host change (no reboot): no restart at 0.
    seqs = [f.seq for f in new.frames if hasattr(f, 'seq')]
    assert min(seqs) > 0
    new.send(MotorCommand(MotorMode.VOLTAGE, 3.0, ramp_rate=50.0))
    samples = new.run(0.1)
    assert not samples[-1].status & Status.WATCHDOG_TRIPPED
    assert rig.stats.motor_starts == 2


# ------------------------------------------------------------------ protocol v2 (issue 31)
def _raw_motor(mode: int, value: float, ramp: float, seq: int) -> bytes:
    """A CRC-valid MOTOR frame with any field values (the encoder refuses invalid ones)."""
    import struct

    from flapwing_rig.link_fuzz import raw_frame

    return raw_frame(int(FrameType.MOTOR), struct.pack('<Bff', mode, value, ramp), seq)


def test_stop_acts_whatever_its_ignored_fields_hold() -> None:
    rig = rig_with()
    host = Host(rig)
    host.send(MotorCommand(MotorMode.VOLTAGE, 5.0, ramp_rate=50.0))
    host.run(0.5)
    assert rig.state.motor_enabled
    rig.receive(_raw_motor(0, math.nan, math.inf, seq=900))
    host.run(0.05)
    assert not rig.state.motor_enabled
    acks = [a.acked_seq for a in host.frames if isinstance(a, Ack)]
    assert acks[-1] == 900


@pytest.mark.parametrize(
    ('mode', 'value', 'ramp', 'reason'),
    [
        (3, 5.0, 5.0, NackReason.BAD_MODE),
        (255, 5.0, 5.0, NackReason.BAD_MODE),
        (1, math.nan, 5.0, NackReason.BAD_VALUE),
        (2, 5.0, -math.inf, NackReason.BAD_VALUE),
        (1, 12.5, 5.0, NackReason.OUT_OF_RANGE),
    ],
)
def test_every_refused_motor_frame_is_answered_and_does_not_feed_the_watchdog(
    mode: int, value: float, ramp: float, reason: NackReason
) -> None:
    rig = rig_with()
    host = Host(rig)
    host.send(MotorCommand(MotorMode.VOLTAGE, 5.0, ramp_rate=50.0))
    host.run(0.5)
    last_alive = host.sent_at
    # the refused frame every 50 ms and no heartbeat: the watchdog still trips on time
    samples: list[Sample] = []
    for k in range(10):
        rig.receive(_raw_motor(mode, value, ramp, seq=1000 + k))
        samples += host.run(0.05, heartbeat_s=None)
    nacks = [(n.nacked_seq, n.reason) for n in host.frames if isinstance(n, Nack)]
    assert nacks == [(1000 + k, reason) for k in range(10)]
    enabled = [s for s in samples if s.status & Status.MOTOR_ENABLED]
    t_off = enabled[-1].device_time_us * 1e-6 - last_alive
    assert t_off == pytest.approx(rig.config.firmware.watchdog_s, abs=1.5 / FS)
    assert samples[-1].status & Status.WATCHDOG_TRIPPED


def test_tare_of_zero_samples_is_nacked_out_of_range() -> None:
    import struct

    from flapwing_rig.link_fuzz import raw_frame

    rig = rig_with()
    host = Host(rig)
    rig.receive(raw_frame(int(FrameType.TARE), struct.pack('<H', 0), 77))
    host.run(0.05)
    assert [(n.nacked_seq, n.reason) for n in host.frames if isinstance(n, Nack)] == [
        (77, NackReason.OUT_OF_RANGE)
    ]
    assert not rig.state.tare_offset_counts[0]


def test_heartbeats_get_through_garbage() -> None:
    # 45 kB/s of random bytes with a HEARTBEAT every 20 ms, motor at 3 V: no watchdog trip, and
    # the heartbeats are the frames decoded (issue 31, item 3).
    rig = rig_with()
    host = Host(rig)
    host.send(MotorCommand(MotorMode.VOLTAGE, 3.0, ramp_rate=100.0))
    rng = np.random.default_rng(31)
    samples: list[Sample] = []
    for k in range(500):  # 1 s in 2 ms steps: 90 bytes of garbage each
        rig.receive(rng.integers(0, 256, 90, dtype=np.uint8).tobytes())
        if k % 10 == 0:
            host.send(Heartbeat())
        frames = host.decoder.feed(rig.advance(4))
        samples += [f for f in frames if isinstance(f, Sample)]
    assert len(samples) == 2000
    assert all(s.status & Status.MOTOR_ENABLED for s in samples[10:])
    assert not any(s.status & Status.WATCHDOG_TRIPPED for s in samples)
    assert rig.stats.watchdog_trips == 0
