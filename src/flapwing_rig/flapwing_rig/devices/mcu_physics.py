"""Bench physics for the emulated microcontroller: the virtual rig's models, driven by the PWM.

The simavr harness (``firmware/harness/harness.c``) runs the real firmware ELF; what the chip's
pins see of the bench comes from here, so the physics is not written twice: a
:class:`~flapwing_rig.devices.virtual_rig.VirtualRig` is used as the plant. Its own firmware
layer is reduced to a pass-through (no watchdog, no stall or over-force trip, immediate ramp,
limits opened): each batch, the voltage the AVR applies (PWM duty x supply, 0 with the driver
disabled) is handed to it as a VOLTAGE set-point, and the SAMPLE frames it produces for the
batch are the sensor readings (load-cell ADC counts with noise, drift, cross-talk and
saturation; flap-encoder counts; tachometer count; motor voltage and current) that the harness
puts on the chip's SPI, ADC and interrupt pins.

Exchange format (must match ``in_msg_t`` / ``out_msg_t`` in harness.c): little-endian, one
message per batch of ``batch`` sample slots, padded to :data:`MAX_BATCH` slots.
"""

from __future__ import annotations

import dataclasses
import struct
from dataclasses import dataclass
from typing import Final

import numpy as np
import numpy.typing as npt

from flapwing_rig.devices.load_model import LoadModel
from flapwing_rig.devices.virtual_rig import VirtualRig, VirtualRigConfig
from flapwing_rig.errors import ConfigError
from flapwing_rig.protocol import (
    FrameType,
    GetVersion,
    MotorCommand,
    MotorMode,
    StreamDecoder,
    encode,
)

__all__ = ['IN_MSG', 'MAX_BATCH', 'OUT_MSG', 'McuBench', 'McuBenchConfig', 'PwmBatch']

MAX_BATCH: Final = 64
#: Python -> harness: batch index, slots, then MAX_BATCH x (load_x, load_z, flap, tach_count,
#: supply_mv, motor_mv, current_ma), all int32.
IN_MSG: Final = struct.Struct('<II' + 'iiiiiii' * MAX_BATCH)
#: Harness -> Python: batch index, slots, then MAX_BATCH x (duty_ppm, enabled), int32.
OUT_MSG: Final = struct.Struct('<II' + 'ii' * MAX_BATCH)
_PLANT_RAMP_V_PER_S: Final = 1.0e4  # the plant follows the applied voltage within one sample
#: A SAMPLE frame as bytes (docs/rig-protocol.md sections 2 and 4), for vectorised reading.
_SAMPLE_DTYPE: Final = np.dtype(
    [('sync', '<u2'), ('version', 'u1'), ('type', 'u1'), ('seq', '<u2'), ('length', '<u2'),
     ('time_us', '<u4'), ('load_x', '<i4'), ('load_z', '<i4'), ('flap', '<i2'),
     ('tach_count', '<u2'), ('period_us', '<u4'), ('motor_mv', '<i2'), ('current_ma', '<i2'),
     ('status', '<u2'), ('crc', '<u2')]
)  # fmt: skip


@dataclass(frozen=True)
class McuBenchConfig:
    """The bench around the emulated chip.

    Attributes:
        rig: Virtual rig configuration whose motor, mechanism, sensor and fault models are the
            plant (its firmware limits and protections are overridden: the AVR does those).
        supply_v: Motor supply voltage at the driver [V] (a 15 V bench supply; it must exceed
            the firmware's 12 V limit so that every set-point is reachable).
        batch: Sample slots per exchange with the harness (40 at 2 kHz = 20 ms).
        fixed_inputs: Constant sensor inputs instead of the plant's, for tests of the chip's
            front end (issue 31: each value in its own SAMPLE field): ``(load_x_counts,
            load_z_counts, flap_counts, supply_mv, motor_mv, current_ma)``; None: the plant.
    """

    rig: VirtualRigConfig = dataclasses.field(default_factory=VirtualRigConfig)
    supply_v: float = 15.0
    batch: int = 40
    fixed_inputs: tuple[int, int, int, int, int, int] | None = None

    def __post_init__(self) -> None:
        if not 1.0 <= self.supply_v <= 32.0:
            msg = f'McuBenchConfig.supply_v={self.supply_v!r} is outside [1, 32] V'
            raise ConfigError(msg)
        if not 1 <= self.batch <= MAX_BATCH:
            msg = f'McuBenchConfig.batch={self.batch!r} is outside [1, {MAX_BATCH}]'
            raise ConfigError(msg)
        if self.rig.faults.byte_faults:
            msg = (
                'McuBenchConfig.rig.faults: byte faults (corrupt/truncate/garbage/drop) belong to'
                ' the link, not the plant; the emulated chip sends its own bytes'
            )
            raise ConfigError(msg)


@dataclass(frozen=True)
class PwmBatch:
    """What the firmware drove during one batch, as the harness observed it.

    Attributes:
        batch: Batch index.
        duty: PWM duty per slot [0..1], shape (n,); 0 when the output or driver is off.
        enabled: Driver-enable pin per slot, shape (n,).
    """

    batch: int
    duty: npt.NDArray[np.float64]
    enabled: npt.NDArray[np.bool_]

    @classmethod
    def unpack(cls, data: bytes) -> PwmBatch:
        """Decode one harness -> Python message (:data:`OUT_MSG`)."""
        values = OUT_MSG.unpack(data)
        n = values[1]
        if not 1 <= n <= MAX_BATCH:
            msg = f'harness message with {n} slots (expected 1..{MAX_BATCH})'
            raise ValueError(msg)
        slots = np.asarray(values[2:], dtype=np.int64).reshape(MAX_BATCH, 2)[:n]
        return cls(values[0], slots[:, 0] / 1e6, slots[:, 1] != 0)


class McuBench:
    """The plant of the emulated chip: the virtual rig's physics under the AVR's PWM.

    Args:
        config: Bench configuration.
        load_model: Wing-load model of the virtual rig (default: its harmonic stand-in).
    """

    def __init__(self, config: McuBenchConfig | None = None, load_model: LoadModel | None = None):
        self.config = cfg = config or McuBenchConfig()
        fw = dataclasses.replace(
            cfg.rig.firmware,
            watchdog_s=0.0,
            max_voltage_v=max(cfg.supply_v, cfg.rig.firmware.max_voltage_v),
            max_ramp_v_per_s=_PLANT_RAMP_V_PER_S,
            stall_detect_s=60.0,
            over_force_counts=0,
        )
        self.rig = VirtualRig(dataclasses.replace(cfg.rig, firmware=fw), load_model)
        self._decoder = StreamDecoder()
        self._seq = 0
        self._voltage = -1.0
        self.batches = 0
        self._saturated = False
        self.rig.link_up()
        self._send(GetVersion())  # the plant streams from now on (its HELLO is discarded)

    @property
    def sample_rate_hz(self) -> int:
        """Sample slots per second [Hz]."""
        return self.rig.sample_rate_hz

    def toggle_saturation(self, axis: str = 'x') -> bool:
        """Pin a load channel at the ADC rail, or release it; returns True if now pinned."""
        self._saturated = not self._saturated
        self.rig.set_saturation(axis if self._saturated else None)
        return self._saturated

    def _send(self, frame: GetVersion | MotorCommand) -> None:
        self.rig.receive(encode(frame, seq=self._seq))
        self._seq = (self._seq + 1) % 65536

    def applied_voltage(self, pwm: PwmBatch) -> float:
        """Mean motor voltage the driver applies over a batch [V]: duty x supply when enabled."""
        on = np.where(pwm.enabled, pwm.duty, 0.0)
        return float(np.mean(on)) * self.config.supply_v

    def step(self, voltage_v: float) -> bytes:
        """Simulate one batch at a motor voltage; return the harness message of its inputs.

        Args:
            voltage_v: Voltage across the motor during the batch [V] (0: driver off).

        Returns:
            One :data:`IN_MSG` message for batch :attr:`batches` (then incremented).
        """
        v = min(max(voltage_v, 0.0), self.rig.config.firmware.max_voltage_v)
        if v != self._voltage:
            if v <= 0.0:
                self._send(MotorCommand(MotorMode.STOP))
            else:
                self._send(MotorCommand(MotorMode.VOLTAGE, v, ramp_rate=_PLANT_RAMP_V_PER_S))
            self._voltage = v
        n = self.config.batch
        data = self.rig.advance(n)
        # The plant's output is exactly its replies plus n SAMPLE frames (no byte faults): the
        # replies go through the decoder, the samples are read in one vectorised step.
        head = len(data) - n * _SAMPLE_DTYPE.itemsize
        if head < 0:
            msg = f'plant produced {len(data)} bytes for a batch of {n} samples'
            raise RuntimeError(msg)
        if head:
            self._decoder.feed(data[:head])
        rec = np.frombuffer(data, dtype=_SAMPLE_DTYPE, offset=head)
        if not (np.all(rec['sync'] == 0x5AA5) and np.all(rec['type'] == FrameType.SAMPLE)):
            msg = 'plant output is not a run of SAMPLE frames'
            raise RuntimeError(msg)
        slots = np.zeros((MAX_BATCH, 7), dtype='<i4')
        slots[:n, 0] = rec['load_x']
        slots[:n, 1] = rec['load_z']
        slots[:n, 2] = rec['flap']
        slots[:n, 3] = rec['tach_count']
        slots[:n, 4] = round(self.config.supply_v * 1000.0)
        slots[:n, 5] = rec['motor_mv']
        slots[:n, 6] = rec['current_ma']
        fixed = self.config.fixed_inputs
        if fixed is not None:
            for col, value in zip((0, 1, 2, 4, 5, 6), fixed, strict=True):
                slots[:n, col] = value
        out = struct.pack('<II', self.batches, n) + slots.tobytes()
        self.batches += 1
        return out
