"""The virtual rig: firmware and physics of the bench, emulated, speaking the wire protocol.

:class:`VirtualRig` is the device side of the protocol without any I/O or threads: bytes from the
host go in through :meth:`VirtualRig.receive`, simulated time advances sample by sample through
:meth:`VirtualRig.advance`, which returns the bytes the device would send. A bridge
(:mod:`flapwing_rig.devices.pty_bridge`) paces it in real time behind a pseudo-terminal.

What it emulates (all constants are invented bench-plausible values unless a source is cited):

* DC motor with first-order speed dynamics and a voltage-to-frequency map
  ``f_ss = hz_per_volt * max(V - deadband_v, 0)`` (flap frequency at the crank, Hz).
* The four-bar mechanism as the harmonic flap profile ``gamma = A sin(phase) + gamma_0``
  (paper Eq. 5, model.md Kinematics; +-30 deg, Table 1), crank phase integrated from frequency.
* Wing loads from a :class:`~flapwing_rig.devices.load_model.LoadModel` (the model core's settled
  cycles through a table, or an analytic stand-in).
* Downstroke backlash: thrust reduced by a roughly constant gap over the downstroke, as on the
  paper's bench (Sec. 7, Fig. 17: every other thrust cycle, the downstroke one, falls short).
* Electrical power = wing power / mechanism efficiency + frictional power (4.8 W on the paper's
  vehicle, Sec. 6), current = power / voltage; stall current ``V / R`` limited.
* Two-axis load cell: second-order dynamics, 2x2 cross-talk, white noise, offset drift (linear
  plus random walk), 24-bit ADC with saturation at full scale.
* Tachometer pulses (count and period), flap-angle sensor counts, voltage and current sense.
* Firmware: MOTOR (stop / voltage / frequency with ramp), TARE, HEARTBEAT, GET_VERSION, ACK/NACK,
  the device-side watchdog, stall detection, optional over-force trip (docs/rig-protocol.md).
* Fault injection: corrupted, truncated and garbage-prefixed frames, dropped bytes, sensor
  saturation, stalled motor, and (through the bridge) disconnection.

Randomness comes from one seedable ``numpy.random.Generator``.
"""

from __future__ import annotations

import math
import threading
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from typing import Final

import numpy as np
import numpy.typing as npt
from scipy.signal import lfilter

from flapwing_rig.devices.applied_load import AppliedLoadFile
from flapwing_rig.devices.load_model import HarmonicLoadModel, LoadModel
from flapwing_rig.errors import ConfigError
from flapwing_rig.protocol import (
    PROTOCOL_VERSION,
    Ack,
    Capability,
    Frame,
    GetVersion,
    Heartbeat,
    Hello,
    MotorCommand,
    MotorMode,
    Nack,
    NackReason,
    ResetReason,
    Sample,
    Status,
    StreamDecoder,
    Tare,
    encode,
)
from flapwing_sim.core.bench import backlash_window, biquad_lowpass, cycle_peak

__all__ = [
    'FaultConfig',
    'FirmwareParams',
    'MechanismParams',
    'MotorParams',
    'RigState',
    'RigStats',
    'SensorParams',
    'VirtualRig',
    'VirtualRigConfig',
]

TWO_PI: Final = 2.0 * math.pi
_INT16: Final = (-0x8000, 0x7FFF)
_NO_STATUS: Final = Status(0)


def _check(cls: str, name: str, value: float, lo: float, hi: float) -> None:
    if not (isinstance(value, int | float) and lo <= value <= hi):
        msg = f'{cls}.{name}={value!r} is outside [{lo}, {hi}]'
        raise ConfigError(msg)


@dataclass(frozen=True)
class MotorParams:
    """DC motor, gearbox and mechanism losses (invented bench-plausible values).

    Attributes:
        deadband_v: Voltage below which static friction holds the crank [V].
        hz_per_volt: Slope of the steady flap frequency above the dead band [Hz/V]; with the
            defaults 9 V gives 10 Hz, the top of the paper's Table 1 range (f 0-10 Hz).
        time_constant_s: First-order lag of the flap frequency [s].
        max_frequency_hz: Mechanical frequency limit [Hz].
        winding_resistance_ohm: Armature resistance; stall current is V / R [ohm].
        current_limit_a: Driver current limit [A].
        mechanism_efficiency: Wing power / shaft power of the gearbox and four-bar [-].
        friction_power_w: Frictional power while flapping [W] (paper Sec. 6: 4.8 W).
        friction_onset_hz: Frequency scale over which friction power builds up from 0 [Hz].
        stall_time_constant_s: How fast a jammed mechanism stops [s].
    """

    deadband_v: float = 1.0
    hz_per_volt: float = 1.25
    time_constant_s: float = 0.25
    max_frequency_hz: float = 12.0
    winding_resistance_ohm: float = 1.2
    current_limit_a: float = 5.0
    mechanism_efficiency: float = 0.8
    friction_power_w: float = 4.8
    friction_onset_hz: float = 0.5
    stall_time_constant_s: float = 0.02

    def __post_init__(self) -> None:
        c = 'MotorParams'
        _check(c, 'deadband_v', self.deadband_v, 0.0, 24.0)
        _check(c, 'hz_per_volt', self.hz_per_volt, 1e-3, 100.0)
        _check(c, 'time_constant_s', self.time_constant_s, 1e-4, 100.0)
        _check(c, 'max_frequency_hz', self.max_frequency_hz, 0.1, 200.0)
        _check(c, 'winding_resistance_ohm', self.winding_resistance_ohm, 1e-3, 1e3)
        _check(c, 'current_limit_a', self.current_limit_a, 0.01, 32.0)
        _check(c, 'mechanism_efficiency', self.mechanism_efficiency, 0.01, 1.0)
        _check(c, 'friction_power_w', self.friction_power_w, 0.0, 1e3)
        _check(c, 'friction_onset_hz', self.friction_onset_hz, 1e-3, 100.0)
        _check(c, 'stall_time_constant_s', self.stall_time_constant_s, 1e-4, 10.0)

    def steady_frequency_hz(self, voltage_v: float) -> float:
        """Steady flap frequency at a motor voltage [Hz]."""
        f = self.hz_per_volt * max(voltage_v - self.deadband_v, 0.0)
        return min(f, self.max_frequency_hz)

    def voltage_for_frequency(self, frequency_hz: float) -> float:
        """Inverse of :meth:`steady_frequency_hz` for f > 0 (0 V for f <= 0) [V]."""
        if frequency_hz <= 0.0:
            return 0.0
        return self.deadband_v + frequency_hz / self.hz_per_volt


@dataclass(frozen=True)
class MechanismParams:
    """Flapping mechanism.

    Attributes:
        stroke_up_deg: Highest flap angle [deg] (paper Table 1: 30).
        stroke_down_deg: Lowest flap angle [deg] (paper Table 1: 30 below the horizontal).
        backlash_fraction: Thrust gap on the downstroke as a fraction of the cycle's peak thrust
            (paper Fig. 17 shows a roughly constant gap on the downstroke cycles; size invented).
    """

    stroke_up_deg: float = 30.0
    stroke_down_deg: float = -30.0
    backlash_fraction: float = 0.3

    def __post_init__(self) -> None:
        c = 'MechanismParams'
        _check(c, 'stroke_up_deg', self.stroke_up_deg, -90.0, 90.0)
        _check(c, 'stroke_down_deg', self.stroke_down_deg, -90.0, self.stroke_up_deg)
        _check(c, 'backlash_fraction', self.backlash_fraction, 0.0, 1.0)

    @property
    def amplitude_rad(self) -> float:
        """Flap amplitude A = (gamma_up - gamma_down) / 2 [rad] (paper Eq. 5)."""
        return math.radians(self.stroke_up_deg - self.stroke_down_deg) / 2.0

    @property
    def mean_angle_rad(self) -> float:
        """Mean flap angle gamma_0 = (gamma_up + gamma_down) / 2 [rad] (paper Eq. 5)."""
        return math.radians(self.stroke_up_deg + self.stroke_down_deg) / 2.0


@dataclass(frozen=True)
class SensorParams:
    """Load cell, flap-angle sensor and electrical sensing (invented bench-plausible values).

    The load channels read ``counts = offset + drift + S (C y) + S n`` with ``y`` the load-cell
    response to the wing loads, ``C = [[1, crosstalk_xz], [crosstalk_zx, 1]]``, ``S`` the
    per-axis sensitivity and ``n`` white noise in newtons. config/rig.yaml holds the matching
    calibration (its decoupling matrix is ``C^-1``).

    Attributes:
        counts_per_newton_x: Sensitivity of channel x (thrust) [counts/N].
        counts_per_newton_z: Sensitivity of channel z (lift) [counts/N].
        offset_x_counts: Zero-load reading of channel x at start [counts].
        offset_z_counts: Zero-load reading of channel z at start [counts].
        crosstalk_xz: Fraction of the z load that appears on channel x [-].
        crosstalk_zx: Fraction of the x load that appears on channel z [-].
        natural_frequency_hz: Load-cell/mount natural frequency [Hz].
        damping_ratio: Load-cell/mount damping ratio [-].
        delay_s: Time shift of the load channels behind the crank phase [s] (amplifier,
            transport; the bench model's ``bench.delay_s``, flapwing_sim.core.bench).
        noise_x_n: White-noise standard deviation on channel x [N].
        noise_z_n: White-noise standard deviation on channel z [N].
        drift_x_counts_per_s: Linear offset drift of channel x [counts/s].
        drift_z_counts_per_s: Linear offset drift of channel z [counts/s].
        random_walk_counts_per_sqrt_s: Offset random walk intensity [counts/sqrt(s)].
        adc_full_scale_counts: ADC rail (24-bit signed: 2^23 - 1) [counts].
        flap_counts_per_rad: Flap sensor resolution [counts/rad] (14-bit absolute encoder).
        flap_offset_counts: Flap sensor reading at gamma = 0 [counts].
        flap_noise_counts: Flap sensor noise standard deviation [counts].
        voltage_noise_v: Motor-voltage sense noise [V].
        current_noise_a: Motor-current sense noise [A].
    """

    counts_per_newton_x: float = 200_000.0
    counts_per_newton_z: float = 180_000.0
    offset_x_counts: float = 12_000.0
    offset_z_counts: float = -8_500.0
    crosstalk_xz: float = 0.03
    crosstalk_zx: float = -0.02
    natural_frequency_hz: float = 120.0
    damping_ratio: float = 0.4
    delay_s: float = 0.0
    noise_x_n: float = 0.002
    noise_z_n: float = 0.002
    drift_x_counts_per_s: float = 20.0
    drift_z_counts_per_s: float = -15.0
    random_walk_counts_per_sqrt_s: float = 30.0
    adc_full_scale_counts: int = 8_388_607
    flap_counts_per_rad: float = 16384.0 / TWO_PI
    flap_offset_counts: float = 40.0
    flap_noise_counts: float = 0.7
    voltage_noise_v: float = 0.01
    current_noise_a: float = 0.02

    def __post_init__(self) -> None:
        c = 'SensorParams'
        for name in ('counts_per_newton_x', 'counts_per_newton_z', 'flap_counts_per_rad'):
            _check(c, name, getattr(self, name), 1e-3, 1e9)
        for name in ('crosstalk_xz', 'crosstalk_zx'):
            _check(c, name, getattr(self, name), -0.5, 0.5)
        _check(c, 'natural_frequency_hz', self.natural_frequency_hz, 1.0, 1e4)
        _check(c, 'damping_ratio', self.damping_ratio, 0.01, 10.0)
        _check(c, 'delay_s', self.delay_s, 0.0, 0.1)
        _check(c, 'adc_full_scale_counts', self.adc_full_scale_counts, 1, 0x7FFFFFFF)
        for name in (
            'noise_x_n',
            'noise_z_n',
            'random_walk_counts_per_sqrt_s',
            'flap_noise_counts',
            'voltage_noise_v',
            'current_noise_a',
        ):
            _check(c, name, getattr(self, name), 0.0, 1e9)

    @property
    def crosstalk_matrix(self) -> npt.NDArray[np.float64]:
        """``C``: measured = C @ true, shape (2, 2), rows/columns (x, z)."""
        return np.array([[1.0, self.crosstalk_xz], [self.crosstalk_zx, 1.0]])


@dataclass(frozen=True)
class FirmwareParams:
    """Device firmware limits and identity.

    Attributes:
        sample_rate_hz: SAMPLE frame rate [Hz].
        watchdog_s: Device-side watchdog: motor stops when no MOTOR/HEARTBEAT arrives for this
            long [s] (docs/rig-protocol.md, firmware contract).
        max_voltage_v: Largest accepted voltage set-point [V].
        max_frequency_hz: Largest accepted frequency set-point [Hz].
        max_ramp_v_per_s: Largest accepted voltage ramp [V/s].
        max_ramp_hz_per_s: Largest accepted frequency ramp [Hz/s].
        stall_detect_s: Extra time without tachometer pulses before a stall trips [s].
        over_force_counts: Device-side over-force trip on |tared counts| (0 disables) [counts].
        tach_pulses_per_rev: Tachometer pulses per crank revolution.
        tach_timeout_s: No pulse for this long reports a period of 0 (stopped) [s].
        device_id: Serial number reported in HELLO.
        model: Model name reported in HELLO.
        firmware: Firmware version reported in HELLO.
    """

    sample_rate_hz: int = 2000
    watchdog_s: float = 0.2
    max_voltage_v: float = 12.0
    max_frequency_hz: float = 12.0
    max_ramp_v_per_s: float = 100.0
    max_ramp_hz_per_s: float = 100.0
    stall_detect_s: float = 0.3
    over_force_counts: int = 0
    tach_pulses_per_rev: int = 1
    tach_timeout_s: float = 2.0
    device_id: int = 1
    model: str = 'flapwing-virtual'
    firmware: tuple[int, int, int] = (1, 0, 0)

    def __post_init__(self) -> None:
        c = 'FirmwareParams'
        _check(c, 'sample_rate_hz', self.sample_rate_hz, 1, 10_000)
        _check(c, 'watchdog_s', self.watchdog_s, 0.0, 60.0)
        _check(c, 'max_voltage_v', self.max_voltage_v, 0.0, 32.0)
        _check(c, 'max_frequency_hz', self.max_frequency_hz, 0.0, 200.0)
        _check(c, 'max_ramp_v_per_s', self.max_ramp_v_per_s, 1e-3, 1e4)
        _check(c, 'max_ramp_hz_per_s', self.max_ramp_hz_per_s, 1e-3, 1e4)
        _check(c, 'stall_detect_s', self.stall_detect_s, 0.0, 60.0)
        _check(c, 'over_force_counts', self.over_force_counts, 0, 0x7FFFFFFF)
        _check(c, 'tach_pulses_per_rev', self.tach_pulses_per_rev, 1, 255)
        _check(c, 'tach_timeout_s', self.tach_timeout_s, 0.01, 4000.0)
        _check(c, 'device_id', self.device_id, 0, 0xFFFFFFFF)
        object.__setattr__(self, 'firmware', tuple(self.firmware))


@dataclass(frozen=True)
class FaultConfig:
    """Fault injection. Rates are probabilities; times are device time since start [s].

    Attributes:
        corrupt_rate: Per frame: flip one random bit anywhere in the frame.
        truncate_rate: Per frame: send only a random prefix of the frame.
        drop_byte_rate: Per byte: drop it.
        garbage_rate: Per frame: send 1-8 random bytes before it.
        disconnect_at_s: Close the link at this time (the bridge does it; inf: never).
        reconnect_after_s: The bridge offers a new link this long after a disconnect (inf: never;
            used by the standalone ``virtual_rig`` tool).
        saturate_at_s: Force load channel(s) to the ADC rail from this time (inf: never).
        saturate_for_s: ... for this long.
        saturate_axis: ``'x'``, ``'z'`` or ``'both'``.
        stall_at_s: Jam the mechanism from this time (inf: never).
        stall_for_s: ... for this long.
    """

    corrupt_rate: float = 0.0
    truncate_rate: float = 0.0
    drop_byte_rate: float = 0.0
    garbage_rate: float = 0.0
    disconnect_at_s: float = math.inf
    reconnect_after_s: float = math.inf
    saturate_at_s: float = math.inf
    saturate_for_s: float = math.inf
    saturate_axis: str = 'x'
    stall_at_s: float = math.inf
    stall_for_s: float = math.inf

    def __post_init__(self) -> None:
        c = 'FaultConfig'
        for name in ('corrupt_rate', 'truncate_rate', 'drop_byte_rate', 'garbage_rate'):
            _check(c, name, getattr(self, name), 0.0, 1.0)
        for name in (
            'disconnect_at_s',
            'reconnect_after_s',
            'saturate_at_s',
            'saturate_for_s',
            'stall_at_s',
            'stall_for_s',
        ):
            _check(c, name, getattr(self, name), 0.0, math.inf)
        if self.saturate_axis not in ('x', 'z', 'both'):
            valid = "'x', 'z', 'both'"
            msg = f'FaultConfig.saturate_axis={self.saturate_axis!r} is not one of {valid}'
            raise ConfigError(msg)

    @property
    def byte_faults(self) -> bool:
        """Whether any byte-level fault is enabled."""
        return (
            self.corrupt_rate > 0
            or self.truncate_rate > 0
            or self.drop_byte_rate > 0
            or self.garbage_rate > 0
        )


@dataclass(frozen=True)
class VirtualRigConfig:
    """Everything that defines a virtual rig.

    Attributes:
        motor: Motor parameters.
        mechanism: Mechanism parameters.
        sensor: Sensor parameters.
        firmware: Firmware parameters.
        faults: Fault injection.
        seed: Seed of the random generator (None: fresh entropy).
        noise_scale: Multiplies every noise and drift term (0: noiseless, deterministic physics).
        load_file: Known static load file polled every 20 ms of device time (calibration;
            flapwing_rig.devices.applied_load; '' none).
    """

    motor: MotorParams = field(default_factory=MotorParams)
    mechanism: MechanismParams = field(default_factory=MechanismParams)
    sensor: SensorParams = field(default_factory=SensorParams)
    firmware: FirmwareParams = field(default_factory=FirmwareParams)
    faults: FaultConfig = field(default_factory=FaultConfig)
    seed: int | None = 0
    noise_scale: float = 1.0
    load_file: str = ''

    def __post_init__(self) -> None:
        _check('VirtualRigConfig', 'noise_scale', self.noise_scale, 0.0, 1e3)


@dataclass(frozen=True)
class RigState:
    """A snapshot of the emulated rig (ground truth for tests).

    Attributes:
        time_s: Device time [s].
        samples: Samples simulated so far.
        frequency_hz: Flap frequency [Hz].
        phase_rad: Crank/flap phase, unwrapped [rad].
        voltage_v: Applied motor voltage [V].
        motor_enabled: Driver enabled.
        status: Status word of the last sample.
        link_up: Link to the host is up.
        streaming: SAMPLE frames are being sent (after the first host frame on this link).
        stalled: The mechanism is jammed (fault).
        tare_offset_counts: Device-side tare offset (x, z) [counts].
    """

    time_s: float
    samples: int
    frequency_hz: float
    phase_rad: float
    voltage_v: float
    motor_enabled: bool
    status: Status
    link_up: bool
    streaming: bool
    stalled: bool
    tare_offset_counts: tuple[float, float]


@dataclass(frozen=True)
class RigStats:
    """Counters of the emulated device (what it did, including the faults it injected).

    Attributes:
        samples: Samples simulated.
        frames_sent: Frames encoded for the host (before faults).
        bytes_sent: Bytes handed to the link (after faults).
        commands: Valid host frames received.
        acks: ACKs sent.
        nacks: NACKs sent.
        watchdog_trips: Times the watchdog (or a link loss) stopped a running motor.
        stall_trips: Times stall detection stopped the motor.
        over_force_trips: Times the over-force limit stopped the motor.
        corrupted: Frames with a flipped bit.
        truncated: Frames cut short.
        damaged: Frames corrupted and/or truncated (each counted once).
        garbage: Frames preceded by random bytes.
        dropped_bytes: Bytes dropped.
        overruns: Frames dropped because the link did not take them (set by the bridge).
        rx_rejected: Host frames the firmware's decoder rejected.
        motor_starts: Times an accepted MOTOR command enabled a stopped driver.
    """

    samples: int = 0
    frames_sent: int = 0
    bytes_sent: int = 0
    commands: int = 0
    acks: int = 0
    nacks: int = 0
    watchdog_trips: int = 0
    stall_trips: int = 0
    over_force_trips: int = 0
    corrupted: int = 0
    truncated: int = 0
    damaged: int = 0
    garbage: int = 0
    dropped_bytes: int = 0
    overruns: int = 0
    rx_rejected: int = 0
    motor_starts: int = 0


class VirtualRig:
    """Emulated rig device (firmware + physics), driven by explicit time steps; thread-safe.

    Args:
        config: Rig configuration.
        load_model: Wing-load model; default :class:`HarmonicLoadModel`.
    """

    def __init__(
        self, config: VirtualRigConfig | None = None, load_model: LoadModel | None = None
    ) -> None:
        self.config = cfg = config or VirtualRigConfig()
        self.load_model: LoadModel = load_model or HarmonicLoadModel()
        self._lock = threading.RLock()
        self._rng = np.random.default_rng(cfg.seed)
        fw = cfg.firmware
        self._dt = 1.0 / fw.sample_rate_hz
        self._b, self._a = biquad_lowpass(
            cfg.sensor.natural_frequency_hz, cfg.sensor.damping_ratio, self._dt
        )
        self._zi = np.zeros((2, 2))
        self._decoder = StreamDecoder()
        self._peak_thrust_cache: dict[int, float] = {}
        # Sample clock and physics state.
        self._k = 0
        self._f = 0.0
        self._phase = 0.0
        self._v = 0.0
        self._drift = np.array([0.0, 0.0])
        # Firmware state.
        self._mode = MotorMode.STOP
        self._enabled = False
        self._v_target = 0.0
        self._f_set = 0.0
        self._f_target = 0.0
        self._ramp = 0.0
        self._last_alive = -math.inf
        self._latched = Status(0)
        self._tach_count = 0
        self._last_pulse = -math.inf
        self._prev_pulse = -math.inf
        self._expect_since = 0.0
        self._tare_offset = np.array([0.0, 0.0])
        self._tared = False
        self._tare_left = 0
        self._tare_sum = np.array([0.0, 0.0])
        self._tare_n = 0
        self._tx_overrun = False
        self._status = Status(0)
        # Link state.
        self._link_up = False
        self._streaming = False
        self._tx_seq = 0
        self._tx_pending: list[bytes] = []
        # Fault switches set by tests / tools (in addition to the FaultConfig schedule).
        self._force_stall = False
        self._force_saturation: str | None = None
        # Known static load (calibration): added to the wing loads before the sensor model.
        self._applied = np.zeros(2)
        self._flap_hold: float | None = None
        self._load_file = AppliedLoadFile(cfg.load_file) if cfg.load_file else None
        self._load_poll_k = 0
        self._stats: dict[str, int] = dict.fromkeys(RigStats.__dataclass_fields__, 0)

    # ------------------------------------------------------------------ public API
    @property
    def time_s(self) -> float:
        """Device time [s]."""
        return self._k * self._dt

    @property
    def samples(self) -> int:
        """Samples simulated so far."""
        return self._k

    @property
    def sample_rate_hz(self) -> int:
        """SAMPLE rate [Hz]."""
        return self.config.firmware.sample_rate_hz

    @property
    def state(self) -> RigState:
        """Ground-truth snapshot."""
        with self._lock:
            return RigState(
                time_s=self.time_s,
                samples=self._k,
                frequency_hz=self._f,
                phase_rad=self._phase,
                voltage_v=self._v,
                motor_enabled=self._enabled,
                status=self._status,
                link_up=self._link_up,
                streaming=self._streaming,
                stalled=self._stalled(self.time_s),
                tare_offset_counts=(float(self._tare_offset[0]), float(self._tare_offset[1])),
            )

    @property
    def stats(self) -> RigStats:
        """Counters snapshot."""
        with self._lock:
            return RigStats(**self._stats)

    def hello(self) -> Hello:
        """The HELLO frame this device announces (without sequence number)."""
        fw = self.config.firmware
        return Hello(
            protocol_version=PROTOCOL_VERSION,
            firmware=fw.firmware,
            device_id=fw.device_id,
            sample_rate_hz=fw.sample_rate_hz,
            watchdog_ms=round(fw.watchdog_s * 1000.0),
            load_full_scale_counts=self.config.sensor.adc_full_scale_counts,
            tach_pulses_per_rev=fw.tach_pulses_per_rev,
            capabilities=Capability.DEVICE_TARE
            | Capability.FREQUENCY_MODE
            | Capability.WATCHDOG
            | Capability.CURRENT_SENSE,
            model=fw.model,
            reset_reason=ResetReason.POWER_ON,  # the virtual device never resets by itself
        )

    def link_up(self) -> None:
        """The host link came up: queue a HELLO; streaming starts at the first host frame."""
        with self._lock:
            self._link_up = True
            self._streaming = False
            self._decoder.reset()
            self._queue(self.hello())

    def link_down(self) -> None:
        """The host link went away: stop the motor at once (firmware contract) and stop sending."""
        with self._lock:
            self._link_up = False
            self._streaming = False
            self._tx_pending.clear()
            if self._enabled:
                self._stats['watchdog_trips'] += 1
                self._stop(Status.WATCHDOG_TRIPPED)

    def receive(self, data: bytes | bytearray | memoryview) -> None:
        """Bytes from the host; complete frames are executed at the current device time."""
        with self._lock:
            before = self._decoder.stats.rejected
            frames = self._decoder.feed(data)
            self._stats['rx_rejected'] += self._decoder.stats.rejected - before
            for frame in frames:
                self._execute(frame)

    def advance(self, n_samples: int) -> bytes:
        """Simulate ``n_samples`` samples and return the bytes the device sends meanwhile.

        Args:
            n_samples: Number of sample periods to simulate (>= 0).

        Returns:
            Device-to-host bytes (pending replies first, then SAMPLE frames if streaming), with
            the configured byte faults applied. Empty while the link is down.
        """
        with self._lock:
            if n_samples <= 0:
                return self._emit([])
            self._poll_load_file()
            frames = self._simulate(n_samples, emit=self._streaming and self._link_up)
            return self._emit(frames)

    def note_overrun(self, frames: int) -> None:
        """The link dropped ``frames`` frames (bridge back-pressure): flag TX_OVERRUN."""
        with self._lock:
            self._stats['overruns'] += frames
            self._tx_overrun = True

    def apply_load(
        self, force_x_n: float, force_z_n: float, flap_deg: float | None = None
    ) -> None:
        """Hang a known static load on the load cell (and optionally hold the wing at an angle).

        Args:
            force_x_n: Force along x (thrust) [N], added to the wing loads before the sensor.
            force_z_n: Force along z (lift) [N].
            flap_deg: Hold the flap angle here [deg] (None: the mechanism's angle).
        """
        with self._lock:
            self._applied = np.array([float(force_x_n), float(force_z_n)])
            self._flap_hold = None if flap_deg is None else math.radians(flap_deg)

    def _poll_load_file(self) -> None:
        if self._load_file is None or self._k < self._load_poll_k:
            return
        self._load_poll_k = self._k + max(1, round(0.02 * self.sample_rate_hz))
        load = self._load_file.poll()
        if load is not None:
            self.apply_load(load.force_x_n, load.force_z_n, load.flap_deg)

    def set_stall(self, stalled: bool) -> None:
        """Jam (True) or free (False) the mechanism, in addition to the fault schedule."""
        with self._lock:
            self._force_stall = stalled

    def set_saturation(self, axis: str | None) -> None:
        """Force channel ``'x'``, ``'z'`` or ``'both'`` to the ADC rail (None: release)."""
        if axis not in (None, 'x', 'z', 'both'):
            msg = f"saturation axis={axis!r} is not one of None, 'x', 'z', 'both'"
            raise ConfigError(msg)
        with self._lock:
            self._force_saturation = axis

    def generate(
        self,
        duration_s: float,
        commands: Iterable[tuple[float, Frame]] = (),
        *,
        chunk_s: float = 0.005,
        heartbeat_s: float | None = 0.05,
    ) -> bytes:
        """Run offline (not paced) and return the device's byte stream: a recording.

        The link comes up at the start; a GET_VERSION from the "host" starts streaming.

        Calling it again continues the same rig (the link comes up anew: a HELLO opens the
        stream), which makes a capture that starts after a warm-up.

        Args:
            duration_s: Device time to simulate from now [s].
            commands: (time_s, host frame) pairs, times relative to now, executed in order.
            chunk_s: Granularity of command execution [s].
            heartbeat_s: Send a HEARTBEAT this often (None: never, the watchdog will trip).

        Returns:
            The device-to-host bytes. Stops early at ``faults.disconnect_at_s``.
        """
        pending = sorted(commands, key=lambda c: c[0])
        out = bytearray()
        host_seq = 0
        self.link_up()
        self.receive(encode(GetVersion(), seq=host_seq))
        next_hb = 0.0 if heartbeat_s else math.inf
        chunk = max(1, round(chunk_s * self.sample_rate_hz))
        start_k = self._k
        end_k = start_k + round(duration_s * self.sample_rate_hz)
        while self._k < end_k:
            t = self.time_s
            if t >= self.config.faults.disconnect_at_s:
                self.link_down()
                break
            while pending and pending[0][0] <= t - start_k * self._dt:
                host_seq = (host_seq + 1) % 65536
                self.receive(encode(pending.pop(0)[1], seq=host_seq))
            if heartbeat_s and t - start_k * self._dt >= next_hb:
                host_seq = (host_seq + 1) % 65536
                self.receive(encode(Heartbeat(token=host_seq), seq=host_seq))
                next_hb += heartbeat_s
            out += self.advance(min(chunk, end_k - self._k))
        return bytes(out)

    # ------------------------------------------------------------------ firmware
    def _queue(self, frame: Frame) -> None:
        if self._link_up:
            self._tx_pending.append(encode(frame, seq=self._next_seq()))
            self._stats['frames_sent'] += 1

    def _next_seq(self) -> int:
        s = self._tx_seq
        self._tx_seq = (s + 1) % 65536
        return s

    def _ack(self, frame: Frame) -> None:
        self._stats['acks'] += 1
        self._queue(Ack(int(frame.TYPE), frame.seq))

    def _nack(self, frame: Frame, reason: NackReason) -> None:
        self._stats['nacks'] += 1
        self._queue(Nack(int(frame.TYPE), frame.seq, reason))

    def _stop(self, latch: Status = _NO_STATUS) -> None:
        self._enabled = False
        self._mode = MotorMode.STOP
        self._v_target = 0.0
        self._f_target = 0.0
        self._f_set = 0.0
        self._latched |= latch

    def _execute(self, frame: Frame) -> None:
        """One host frame (protocol v2, docs/rig-protocol.md 5.1 and 5.4, as the firmware).

        Every MOTOR and TARE is answered. STOP acts whatever its other fields hold; an unknown
        mode is NACK BAD_MODE, a NaN/inf field NACK BAD_VALUE, a value or ramp outside the
        limits NACK OUT_OF_RANGE, without touching the motor. Only accepted MOTOR commands and
        HEARTBEATs feed the watchdog: a host stuck re-sending a refused command lets it trip.
        """
        self._stats['commands'] += 1
        self._streaming = self._link_up
        t = self.time_s
        fw = self.config.firmware
        if isinstance(frame, GetVersion):
            self._queue(self.hello())
        elif isinstance(frame, Heartbeat):
            self._last_alive = t
        elif isinstance(frame, Tare):
            if frame.samples == 0:
                self._nack(frame, NackReason.OUT_OF_RANGE)
            elif self._tare_left > 0:
                self._nack(frame, NackReason.BUSY)
            else:
                self._tare_left = frame.samples
                self._tare_n = frame.samples
                self._tare_sum[:] = 0.0
                self._ack(frame)
        elif isinstance(frame, MotorCommand):
            mode = int(frame.mode)
            if mode == MotorMode.STOP:
                self._last_alive = t
                self._stop()
                self._ack(frame)
                return
            if mode not in (MotorMode.VOLTAGE, MotorMode.FREQUENCY):
                self._nack(frame, NackReason.BAD_MODE)
                return
            if not (math.isfinite(frame.value) and math.isfinite(frame.ramp_rate)):
                self._nack(frame, NackReason.BAD_VALUE)
                return
            if mode == MotorMode.VOLTAGE:
                v_max, r_max = fw.max_voltage_v, fw.max_ramp_v_per_s
            else:
                v_max, r_max = fw.max_frequency_hz, fw.max_ramp_hz_per_s
            if not (0.0 <= frame.value <= v_max and 0.0 < frame.ramp_rate <= r_max):
                self._nack(frame, NackReason.OUT_OF_RANGE)
                return
            self._last_alive = t
            if mode == MotorMode.VOLTAGE:
                self._start(MotorMode.VOLTAGE, frame.ramp_rate)
                self._v_target = frame.value
            else:
                if self._mode != MotorMode.FREQUENCY:
                    self._f_set = self.config.motor.steady_frequency_hz(self._v)
                self._start(MotorMode.FREQUENCY, frame.ramp_rate)
                self._f_target = frame.value
            self._ack(frame)
        # Device-to-host frames arriving at the device are ignored (counted as commands).

    def _start(self, mode: MotorMode, ramp: float) -> None:
        if not self._enabled:
            self._expect_since = self.time_s
            self._stats['motor_starts'] += 1
        self._latched = Status(0)
        self._enabled = True
        self._mode = mode
        self._ramp = ramp

    def _stalled(self, t: float) -> bool:
        fc = self.config.faults
        return self._force_stall or fc.stall_at_s <= t < fc.stall_at_s + fc.stall_for_s

    def _saturated_axes(self, t: float) -> str | None:
        if self._force_saturation is not None:
            return self._force_saturation
        fc = self.config.faults
        if fc.saturate_at_s <= t < fc.saturate_at_s + fc.saturate_for_s:
            return fc.saturate_axis
        return None

    def _peak_thrust(self, f: float) -> float:
        key = round(f * 20.0)  # 0.05 Hz bins
        peak = self._peak_thrust_cache.get(key)
        if peak is None:
            # The cycle's peak between samples too (cycle_peak), as the identification takes it.
            phase = np.linspace(0.0, TWO_PI, 256, endpoint=False)
            thrust, _, _ = self.load_model.loads(phase, np.full(256, key / 20.0))
            peak = cycle_peak(thrust)
            self._peak_thrust_cache[key] = peak
        return peak

    # ------------------------------------------------------------------ physics
    def _simulate(self, n: int, *, emit: bool) -> list[bytes]:
        cfg = self.config
        motor, fw, sensor, mech = cfg.motor, cfg.firmware, cfg.sensor, cfg.mechanism
        dt = self._dt
        ppr = fw.tach_pulses_per_rev
        a_run = 1.0 - math.exp(-dt / motor.time_constant_s)
        a_stall = 1.0 - math.exp(-dt / motor.stall_time_constant_s)
        k0 = self._k
        t_arr: npt.NDArray[np.float64] = (k0 + np.arange(n, dtype=np.float64)) * dt
        f_arr = np.empty(n)
        ph_arr = np.empty(n)
        v_arr = np.empty(n)
        stall_arr = np.zeros(n, dtype=bool)
        status_arr = np.empty(n, dtype=np.int64)
        tach_arr = np.empty(n, dtype=np.int64)
        period_arr = np.empty(n, dtype=np.int64)
        f, phase, v = self._f, self._phase, self._v
        for j in range(n):
            t = (k0 + j) * dt
            # Watchdog: no MOTOR/HEARTBEAT for watchdog_s stops a running motor.
            if self._enabled and fw.watchdog_s > 0 and t - self._last_alive > fw.watchdog_s:
                self._stats['watchdog_trips'] += 1
                self._stop(Status.WATCHDOG_TRIPPED)
            ramping = False
            if self._enabled:
                step = self._ramp * dt
                if self._mode == MotorMode.VOLTAGE:
                    target = self._v_target
                    v = min(v + step, target) if v < target else max(v - step, target)
                    ramping = v != target
                else:
                    target = self._f_target
                    fs = self._f_set
                    fs = min(fs + step, target) if fs < target else max(fs - step, target)
                    self._f_set = fs
                    ramping = fs != target
                    v = min(motor.voltage_for_frequency(fs), fw.max_voltage_v)
            else:
                v = 0.0  # STOP disables the driver: the crank coasts down
            stalled = self._stalled(t)
            if stalled:
                f += (0.0 - f) * a_stall
            else:
                f += (motor.steady_frequency_hz(v) - f) * a_run
            prev = phase
            phase += TWO_PI * f * dt
            pulses = math.floor(phase * ppr / TWO_PI) - math.floor(prev * ppr / TWO_PI)
            if pulses > 0:
                crossing = math.floor(phase * ppr / TWO_PI) * TWO_PI / ppr
                t_cross = t - dt + dt * (crossing - prev) / (phase - prev)
                self._prev_pulse = self._last_pulse if pulses == 1 else t_cross - dt
                self._last_pulse = t_cross
                self._tach_count = (self._tach_count + pulses) % 65536
            # Stall detection: pulses expected at the commanded speed but none arrive.
            if self._enabled:
                f_exp = motor.steady_frequency_hz(v) * ppr
                if f_exp < 0.3:  # too slow to expect pulses yet
                    self._expect_since = t
                else:
                    ref = max(self._last_pulse, self._expect_since)
                    limit = fw.stall_detect_s + 2.0 * motor.time_constant_s + 2.0 / f_exp
                    if t - ref > limit:
                        self._stats['stall_trips'] += 1
                        self._stop(Status.STALL)
                        v = 0.0
            # The reported period is at least the time since the last pulse, so that the
            # host's frequency estimate falls as soon as pulses stop (not only at the timeout).
            since = t - self._last_pulse
            period = max(self._last_pulse - self._prev_pulse, since)
            period_arr[j] = (
                min(round(period * 1e6), 0xFFFFFFFF)
                if since < fw.tach_timeout_s and math.isfinite(self._prev_pulse)
                else 0
            )
            tach_arr[j] = self._tach_count
            status = self._latched
            if self._enabled:
                status |= Status.MOTOR_ENABLED
            if ramping:
                status |= Status.RAMPING
            if self._tare_left > 0:
                status |= Status.TARE_ACTIVE
            if self._tared:
                status |= Status.TARED
            if self._tx_overrun:
                status |= Status.TX_OVERRUN
            status_arr[j] = int(status)
            f_arr[j], ph_arr[j], v_arr[j], stall_arr[j] = f, phase, v, stalled
        self._f, self._phase, self._v = f, phase, v
        self._k = k0 + n
        self._stats['samples'] += n
        self._tx_overrun = False
        return self._measure(t_arr, f_arr, ph_arr, v_arr, stall_arr, status_arr, tach_arr,
                             period_arr, sensor, mech, motor, emit)  # fmt: skip

    def _measure(
        self,
        t_arr: npt.NDArray[np.float64],
        f_arr: npt.NDArray[np.float64],
        ph_arr: npt.NDArray[np.float64],
        v_arr: npt.NDArray[np.float64],
        stall_arr: npt.NDArray[np.bool_],
        status_arr: npt.NDArray[np.int64],
        tach_arr: npt.NDArray[np.int64],
        period_arr: npt.NDArray[np.int64],
        sensor: SensorParams,
        mech: MechanismParams,
        motor: MotorParams,
        emit: bool,
    ) -> list[bytes]:
        n = t_arr.size
        rng = self._rng
        ns = self.config.noise_scale
        dt = self._dt
        thrust, lift, power = self.load_model.loads(ph_arr, f_arr)
        if sensor.delay_s > 0:
            # The load channels lag the crank by delay_s: loads of the phase delay_s ago (the
            # frequency changes slowly against the delay, motor time constant >> 10 ms).
            ph_load = ph_arr - TWO_PI * f_arr * sensor.delay_s
            thrust, lift, _ = self.load_model.loads(ph_load, f_arr)
        else:
            ph_load = ph_arr
        thrust = np.array(thrust, dtype=float)
        if mech.backlash_fraction > 0:
            # The bench model's window (flapwing_sim.core.bench): 1 over most of the downstroke.
            gap = mech.backlash_fraction * self._peak_thrust(float(np.mean(f_arr)))
            thrust -= gap * backlash_window(ph_load)
        loads = np.vstack([thrust, np.asarray(lift, dtype=float)]) + self._applied[:, None]
        y, self._zi = lfilter(self._b, self._a, loads, axis=1, zi=self._zi)
        measured = sensor.crosstalk_matrix @ y
        if ns > 0:
            sigma = np.array([[sensor.noise_x_n], [sensor.noise_z_n]]) * ns
            measured = measured + sigma * rng.standard_normal((2, n))
            rate = np.array([[sensor.drift_x_counts_per_s], [sensor.drift_z_counts_per_s]])
            steps = rate * dt + (
                sensor.random_walk_counts_per_sqrt_s * math.sqrt(dt) * rng.standard_normal((2, n))
            )
            drift = self._drift[:, None] + np.cumsum(steps * ns, axis=1)
            self._drift = drift[:, -1].copy()
        else:
            drift = np.repeat(self._drift[:, None], n, axis=1)
        gain = np.array([[sensor.counts_per_newton_x], [sensor.counts_per_newton_z]])
        offset = np.array([[sensor.offset_x_counts], [sensor.offset_z_counts]])
        raw = offset + drift + gain * measured
        fs = float(sensor.adc_full_scale_counts)
        sat_axes = self._saturated_axes(float(t_arr[0]))
        if sat_axes in ('x', 'both'):
            raw[0] = fs
        if sat_axes in ('z', 'both'):
            raw[1] = fs
        raw = np.clip(np.rint(raw), -fs, fs)
        sat = np.abs(raw) >= fs
        status_arr |= np.where(sat[0], int(Status.SATURATION_X), 0)
        status_arr |= np.where(sat[1], int(Status.SATURATION_Z), 0)
        # Device-side tare: average the next N raw samples, then subtract.
        if self._tare_left > 0:
            m = min(self._tare_left, n)
            self._tare_sum += raw[:, :m].sum(axis=1)
            self._tare_left -= m
            if self._tare_left == 0:
                self._tare_offset = self._tare_sum / self._tare_n
                self._tared = True
        reported = np.clip(raw - np.rint(self._tare_offset)[:, None], -0x80000000, 0x7FFFFFFF)
        limit = self.config.firmware.over_force_counts
        if limit > 0:
            over = np.flatnonzero(np.any(np.abs(reported) > limit, axis=0))
            if over.size and self._enabled:
                self._stats['over_force_trips'] += 1
                self._stop(Status.OVER_FORCE)
                status_arr[over[0] :] |= int(Status.OVER_FORCE)
                status_arr[over[0] :] &= ~int(Status.MOTOR_ENABLED)
        self._status = Status(int(status_arr[-1]))
        # Flap sensor on the hinge: harmonic profile (paper Eq. 5).
        gamma = mech.amplitude_rad * np.sin(ph_arr) + mech.mean_angle_rad
        if self._flap_hold is not None:  # the wing held at a stop (calibration)
            gamma = np.full(n, self._flap_hold)
        flap = gamma * sensor.flap_counts_per_rad + sensor.flap_offset_counts
        # Electrical side: wing power through the mechanism plus friction (paper Sec. 6).
        friction = motor.friction_power_w * (1.0 - np.exp(-f_arr / motor.friction_onset_hz))
        shaft = friction + np.asarray(power, dtype=float) / motor.mechanism_efficiency
        current = np.where(v_arr > 0.2, shaft / np.maximum(v_arr, 0.2), 0.0)
        stall_current = v_arr / motor.winding_resistance_ohm
        current = np.where(stall_arr & (v_arr > 0), stall_current, current)
        current = np.clip(current, -motor.current_limit_a, motor.current_limit_a)
        volts = v_arr.copy()
        if ns > 0:
            flap = flap + sensor.flap_noise_counts * ns * rng.standard_normal(n)
            volts = volts + sensor.voltage_noise_v * ns * rng.standard_normal(n)
            current = current + sensor.current_noise_a * ns * rng.standard_normal(n)
        flap_c = np.clip(np.rint(flap), *_INT16).astype(np.int64)
        mv = np.clip(np.rint(volts * 1000.0), *_INT16).astype(np.int64)
        ma = np.clip(np.rint(current * 1000.0), *_INT16).astype(np.int64)
        us = np.rint(t_arr * 1e6).astype(np.int64) % (1 << 32)
        if not emit:
            return []
        rep = reported.astype(np.int64)
        frames = []
        for j in range(n):
            sample = Sample(
                int(us[j]),
                int(rep[0, j]),
                int(rep[1, j]),
                int(flap_c[j]),
                int(tach_arr[j]),
                int(period_arr[j]),
                int(mv[j]),
                int(ma[j]),
                Status(int(status_arr[j])),
            )
            frames.append(encode(sample, seq=self._next_seq()))
        self._stats['frames_sent'] += n
        return frames

    # ------------------------------------------------------------------ faults and output
    def _emit(self, sample_frames: Sequence[bytes]) -> bytes:
        if not self._link_up:
            return b''
        frames = [*self._tx_pending, *sample_frames]
        self._tx_pending.clear()
        if not frames:
            return b''
        fc = self.config.faults
        if not fc.byte_faults:
            data = b''.join(frames)
            self._stats['bytes_sent'] += len(data)
            return data
        rng = self._rng
        m = len(frames)
        garbage = rng.random(m) < fc.garbage_rate
        corrupt = rng.random(m) < fc.corrupt_rate
        truncate = rng.random(m) < fc.truncate_rate
        self._stats['damaged'] += int(np.count_nonzero(corrupt | truncate))
        out = bytearray()
        for j, frame in enumerate(frames):
            if garbage[j]:
                out += rng.bytes(int(rng.integers(1, 9)))
                self._stats['garbage'] += 1
            buf = bytearray(frame)
            if corrupt[j]:
                pos = int(rng.integers(len(buf)))
                buf[pos] ^= 1 << int(rng.integers(8))
                self._stats['corrupted'] += 1
            if truncate[j]:
                del buf[int(rng.integers(1, len(buf))) :]
                self._stats['truncated'] += 1
            out += buf
        if fc.drop_byte_rate > 0:
            keep = rng.random(len(out)) >= fc.drop_byte_rate
            self._stats['dropped_bytes'] += int(len(out) - np.count_nonzero(keep))
            out = bytearray(np.frombuffer(bytes(out), dtype=np.uint8)[keep].tobytes())
        self._stats['bytes_sent'] += len(out)
        return bytes(out)
