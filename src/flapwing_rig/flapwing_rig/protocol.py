"""Pure codec of the flapwing rig wire protocol (version 2, decodes 1 too); no I/O, no threads.

The specification is ``docs/rig-protocol.md``. In short, every frame is::

    offset  size  field
    0       2     sync bytes 0xA5 0x5A
    2       1     protocol version (2; frames of version 1 are decoded too)
    3       1     frame type (FrameType)
    4       2     sequence number, uint16, per direction, wraps
    6       2     payload length in bytes (fixed per type, at most MAX_PAYLOAD)
    8       N     payload (little-endian fields, layout per type)
    8+N     2     CRC-16/CCITT-FALSE over bytes 2 .. 8+N-1 (version .. payload), little-endian

Frames are frozen dataclasses (``Sample``, ``Hello``, ...). :func:`encode` turns one into bytes;
:class:`StreamDecoder` turns an arbitrary byte stream back into frames, resynchronising on garbage,
never raising on any input, and counting every rejected candidate frame by reason.
"""

from __future__ import annotations

import dataclasses
import enum
import math
import struct
from dataclasses import dataclass
from typing import ClassVar, Final

from flapwing_rig.errors import ProtocolError

__all__ = [
    'CRC_SIZE',
    'FRAME_OVERHEAD',
    'HEADER_SIZE',
    'MAX_PAYLOAD',
    'PAYLOAD_SIZES',
    'PROTOCOL_VERSION',
    'SUPPORTED_VERSIONS',
    'SYNC',
    'Ack',
    'Capability',
    'DecoderStats',
    'DeviceFrame',
    'Frame',
    'FrameType',
    'GetVersion',
    'Heartbeat',
    'Hello',
    'HostFrame',
    'MotorCommand',
    'MotorMode',
    'Nack',
    'NackReason',
    'RejectReason',
    'ResetReason',
    'Sample',
    'Status',
    'StreamDecoder',
    'Tare',
    'crc16_ccitt',
    'decode_all',
    'encode',
    'frame_size',
]

PROTOCOL_VERSION: Final = 2
"""Wire protocol version carried in every frame header (docs/rig-protocol.md, version history)."""
SUPPORTED_VERSIONS: Final = (1, 2)
"""Header versions the decoder accepts: v1 frames (recordings, older firmware) decode too; their
layouts are v2's but for HELLO, which has no ``reset_reason`` in v1."""

SYNC: Final = b'\xa5\x5a'
"""The two bytes that open every frame (alternating bit patterns, rare on an idle line)."""

HEADER_SIZE: Final = 8
CRC_SIZE: Final = 2
FRAME_OVERHEAD: Final = HEADER_SIZE + CRC_SIZE
MAX_PAYLOAD: Final = 64
"""Largest payload a v1 frame may declare; a longer one is rejected at once (bad length),
so that a corrupted length field can never make the decoder wait for kilobytes."""

SEQ_MODULO: Final = 1 << 16

_HEADER = struct.Struct('<BBHH')  # version, type, seq, length (after the sync bytes)
_CRC = struct.Struct('<H')


# --------------------------------------------------------------------------------------------
# CRC-16/CCITT-FALSE: poly 0x1021, init 0xFFFF, no reflection, no final xor; check('123456789')
# = 0x29B1 (the catalogue check value). Table-driven, one byte per step.
# --------------------------------------------------------------------------------------------
def _make_crc_table(poly: int = 0x1021) -> tuple[int, ...]:
    table = []
    for byte in range(256):
        crc = byte << 8
        for _ in range(8):
            crc = ((crc << 1) ^ poly) if crc & 0x8000 else (crc << 1)
        table.append(crc & 0xFFFF)
    return tuple(table)


_CRC_TABLE: Final = _make_crc_table()


def crc16_ccitt(data: bytes | bytearray | memoryview, crc: int = 0xFFFF) -> int:
    """CRC-16/CCITT-FALSE of ``data``.

    Args:
        data: Bytes to checksum.
        crc: Initial register value (0xFFFF for CCITT-FALSE; pass a previous result to continue).

    Returns:
        The 16-bit CRC.
    """
    table = _CRC_TABLE
    for byte in data:
        crc = ((crc << 8) & 0xFF00) ^ table[(crc >> 8) ^ byte]
    return crc


# --------------------------------------------------------------------------------------------
# Enumerations
# --------------------------------------------------------------------------------------------
class FrameType(enum.IntEnum):
    """Frame type byte. Bit 7 set: host -> device; clear: device -> host."""

    HELLO = 0x01
    SAMPLE = 0x02
    ACK = 0x03
    NACK = 0x04
    MOTOR = 0x81
    TARE = 0x82
    HEARTBEAT = 0x83
    GET_VERSION = 0x84


class Status(enum.IntFlag):
    """Device status word carried in every SAMPLE (uint16). Unknown bits are preserved.

    Latched bits (WATCHDOG_TRIPPED, STALL, OVER_FORCE, OVER_CURRENT) stay set until the host sends
    the next accepted MOTOR command with a mode other than STOP.
    """

    MOTOR_ENABLED = 1 << 0
    WATCHDOG_TRIPPED = 1 << 1
    SATURATION_X = 1 << 2
    SATURATION_Z = 1 << 3
    STALL = 1 << 4
    OVER_FORCE = 1 << 5
    OVER_CURRENT = 1 << 6
    RAMPING = 1 << 7
    TARE_ACTIVE = 1 << 8
    TARED = 1 << 9
    TX_OVERRUN = 1 << 10


class MotorMode(enum.IntEnum):
    """MOTOR command mode. ``value`` is volts for VOLTAGE, hertz (flap frequency) for FREQUENCY."""

    STOP = 0
    VOLTAGE = 1
    FREQUENCY = 2


class NackReason(enum.IntEnum):
    """Why the device refused a command."""

    OUT_OF_RANGE = 1
    BAD_MODE = 2
    BUSY = 3
    UNSUPPORTED = 4
    FAULT = 5
    BAD_VALUE = 6
    """v2: a NaN or inf in a command field."""


class ResetReason(enum.IntFlag):
    """Why the device last (re)started: HELLO ``reset_reason`` (v2), the AVR's MCUSR bits.

    0 means not known (a v1 device, or a bootloader that cleared MCUSR before the firmware).
    """

    POWER_ON = 1 << 0
    EXTERNAL = 1 << 1
    BROWN_OUT = 1 << 2
    WATCHDOG = 1 << 3
    JTAG = 1 << 4


_RESET_UNKNOWN: Final = ResetReason(0)


class Capability(enum.IntFlag):
    """Capabilities announced in HELLO."""

    DEVICE_TARE = 1 << 0
    FREQUENCY_MODE = 1 << 1
    WATCHDOG = 1 << 2
    CURRENT_SENSE = 1 << 3


class RejectReason(enum.StrEnum):
    """Why the decoder rejected a candidate frame (a sync pattern that did not yield a frame)."""

    BAD_VERSION = 'bad_version'
    BAD_LENGTH = 'bad_length'
    BAD_CRC = 'bad_crc'
    TRUNCATED = 'truncated'
    UNKNOWN_TYPE = 'unknown_type'
    BAD_PAYLOAD = 'bad_payload'


# --------------------------------------------------------------------------------------------
# Field validation used by the encoder
# --------------------------------------------------------------------------------------------
_INT_RANGES: Final = {
    'B': (0, 0xFF),
    'H': (0, 0xFFFF),
    'I': (0, 0xFFFFFFFF),
    'h': (-0x8000, 0x7FFF),
    'i': (-0x80000000, 0x7FFFFFFF),
}
_FLOAT32_MAX: Final = 3.4028234663852886e38


def _int(frame: str, name: str, value: int, code: str) -> int:
    lo, hi = _INT_RANGES[code]
    if isinstance(value, bool) or not isinstance(value, int) or not lo <= value <= hi:
        msg = f'{frame}.{name}={value!r} is not an integer in [{lo}, {hi}]'
        raise ProtocolError(msg)
    return value


def _float(frame: str, name: str, value: float) -> float:
    if not isinstance(value, int | float) or not math.isfinite(value) or abs(value) > _FLOAT32_MAX:
        msg = f'{frame}.{name}={value!r} is not a finite float32 value'
        raise ProtocolError(msg)
    return float(value)


class _BadPayloadError(Exception):
    """Internal: a CRC-valid payload holds a value outside its field's domain."""


# --------------------------------------------------------------------------------------------
# Frames
# --------------------------------------------------------------------------------------------
@dataclass(frozen=True, slots=True)
class Hello:
    """Device identity and capabilities; sent on link-up and in reply to GET_VERSION.

    Attributes:
        protocol_version: Protocol version the firmware implements.
        firmware: Firmware version (major, minor, patch).
        device_id: Serial number of the device.
        sample_rate_hz: SAMPLE frame rate [Hz].
        watchdog_ms: Device-side command watchdog period [ms]; 0 means no watchdog (unsafe).
        load_full_scale_counts: ADC magnitude at which the load channels saturate [counts].
        tach_pulses_per_rev: Tachometer pulses per crank revolution (= per flap cycle).
        capabilities: Capability flags.
        model: Device model name (ASCII, at most 16 characters, no NUL).
        seq: Sequence number from the frame header.
        reset_reason: Why the device last started (v2; 0 = not known, and for v1 frames).
    """

    protocol_version: int
    firmware: tuple[int, int, int]
    device_id: int
    sample_rate_hz: int
    watchdog_ms: int
    load_full_scale_counts: int
    tach_pulses_per_rev: int
    capabilities: Capability
    model: str
    seq: int = 0
    reset_reason: ResetReason = _RESET_UNKNOWN

    TYPE: ClassVar[FrameType] = FrameType.HELLO
    STRUCT: ClassVar[struct.Struct] = struct.Struct('<BBBBIHHIBB16sB')
    STRUCT_V1: ClassVar[struct.Struct] = struct.Struct('<BBBBIHHIBB16s')

    def _pack(self) -> bytes:
        n = 'Hello'
        if len(self.firmware) != 3:
            msg = f'Hello.firmware={self.firmware!r} must be (major, minor, patch)'
            raise ProtocolError(msg)
        model = self.model.encode('ascii', errors='replace')
        if len(model) > 16 or b'\x00' in model or not self.model.isascii():
            msg = f'Hello.model={self.model!r} must be ASCII, at most 16 characters, without NUL'
            raise ProtocolError(msg)
        return self.STRUCT.pack(
            _int(n, 'protocol_version', self.protocol_version, 'B'),
            *(_int(n, 'firmware', v, 'B') for v in self.firmware),
            _int(n, 'device_id', self.device_id, 'I'),
            _int(n, 'sample_rate_hz', self.sample_rate_hz, 'H'),
            _int(n, 'watchdog_ms', self.watchdog_ms, 'H'),
            _int(n, 'load_full_scale_counts', self.load_full_scale_counts, 'I'),
            _int(n, 'tach_pulses_per_rev', self.tach_pulses_per_rev, 'B'),
            _int(n, 'capabilities', int(self.capabilities), 'B'),
            model,
            _int(n, 'reset_reason', int(self.reset_reason), 'B'),
        )

    def _pack_v1(self) -> bytes:
        return self._pack()[:-1]

    @classmethod
    def _unpack(cls, buf: bytes | bytearray, offset: int, seq: int) -> Hello:
        hello = cls._unpack_v1(buf, offset, seq)
        reason = ResetReason(buf[offset + cls.STRUCT_V1.size])
        return dataclasses.replace(hello, reset_reason=reason)

    @classmethod
    def _unpack_v1(cls, buf: bytes | bytearray, offset: int, seq: int) -> Hello:
        v = cls.STRUCT_V1.unpack_from(buf, offset)
        raw_model: bytes = v[10]
        model = raw_model.rstrip(b'\x00')
        if b'\x00' in model or not model.isascii():
            raise _BadPayloadError
        return cls(
            protocol_version=v[0],
            firmware=(v[1], v[2], v[3]),
            device_id=v[4],
            sample_rate_hz=v[5],
            watchdog_ms=v[6],
            load_full_scale_counts=v[7],
            tach_pulses_per_rev=v[8],
            capabilities=Capability(v[9]),
            model=model.decode('ascii'),
            seq=seq,
        )


@dataclass(frozen=True, slots=True)
class Sample:
    """One sample of every rig channel, raw (calibration is the host's job).

    Attributes:
        device_time_us: Device clock at the sampling instant [µs], uint32, wraps after ~71.6 min.
        load_x_counts: Load channel 0 (thrust axis, body x forward) [ADC counts], int32.
        load_z_counts: Load channel 1 (lift axis, body z up) [ADC counts], int32.
        flap_counts: Flap-angle sensor on the wing hinge (encoder or potentiometer) [counts],
            int16; zero near the horizontal wing.
        tach_count: Tachometer pulses since device start, uint16, wraps.
        tach_period_us: Interval between the last two tachometer pulses [µs]; 0 when no pulse
            arrived for ``TACH_TIMEOUT`` (motor stopped).
        motor_voltage_mv: Measured motor terminal voltage [mV], int16.
        motor_current_ma: Measured motor current [mA], int16.
        status: Device status word.
        seq: Sequence number from the frame header.
    """

    device_time_us: int
    load_x_counts: int
    load_z_counts: int
    flap_counts: int
    tach_count: int
    tach_period_us: int
    motor_voltage_mv: int
    motor_current_ma: int
    status: Status
    seq: int = 0

    TYPE: ClassVar[FrameType] = FrameType.SAMPLE
    STRUCT: ClassVar[struct.Struct] = struct.Struct('<IiihHIhhH')

    def _pack(self) -> bytes:
        n = 'Sample'
        return self.STRUCT.pack(
            _int(n, 'device_time_us', self.device_time_us, 'I'),
            _int(n, 'load_x_counts', self.load_x_counts, 'i'),
            _int(n, 'load_z_counts', self.load_z_counts, 'i'),
            _int(n, 'flap_counts', self.flap_counts, 'h'),
            _int(n, 'tach_count', self.tach_count, 'H'),
            _int(n, 'tach_period_us', self.tach_period_us, 'I'),
            _int(n, 'motor_voltage_mv', self.motor_voltage_mv, 'h'),
            _int(n, 'motor_current_ma', self.motor_current_ma, 'h'),
            _int(n, 'status', int(self.status), 'H'),
        )

    @classmethod
    def _unpack(cls, buf: bytes | bytearray, offset: int, seq: int) -> Sample:
        t, x, z, flap, tc, tp, v, i, st = cls.STRUCT.unpack_from(buf, offset)
        return cls(t, x, z, flap, tc, tp, v, i, Status(st), seq)


@dataclass(frozen=True, slots=True)
class Ack:
    """The device accepted a command.

    Attributes:
        acked_type: FrameType of the accepted command (as an int; unknown values are kept).
        acked_seq: Host sequence number of the accepted command.
        seq: Sequence number from the frame header.
    """

    acked_type: int
    acked_seq: int
    seq: int = 0

    TYPE: ClassVar[FrameType] = FrameType.ACK
    STRUCT: ClassVar[struct.Struct] = struct.Struct('<BH')

    def _pack(self) -> bytes:
        return self.STRUCT.pack(
            _int('Ack', 'acked_type', int(self.acked_type), 'B'),
            _int('Ack', 'acked_seq', self.acked_seq, 'H'),
        )

    @classmethod
    def _unpack(cls, buf: bytes | bytearray, offset: int, seq: int) -> Ack:
        t, s = cls.STRUCT.unpack_from(buf, offset)
        return cls(t, s, seq)


@dataclass(frozen=True, slots=True)
class Nack:
    """The device refused a command.

    Attributes:
        nacked_type: FrameType of the refused command (int).
        nacked_seq: Host sequence number of the refused command.
        reason: Why it was refused.
        seq: Sequence number from the frame header.
    """

    nacked_type: int
    nacked_seq: int
    reason: NackReason
    seq: int = 0

    TYPE: ClassVar[FrameType] = FrameType.NACK
    STRUCT: ClassVar[struct.Struct] = struct.Struct('<BHB')

    def _pack(self) -> bytes:
        reason = _int('Nack', 'reason', int(self.reason), 'B')
        if reason not in NackReason._value2member_map_:
            msg = f'Nack.reason={self.reason!r} is not a NackReason {[int(r) for r in NackReason]}'
            raise ProtocolError(msg)
        return self.STRUCT.pack(
            _int('Nack', 'nacked_type', int(self.nacked_type), 'B'),
            _int('Nack', 'nacked_seq', self.nacked_seq, 'H'),
            reason,
        )

    @classmethod
    def _unpack(cls, buf: bytes | bytearray, offset: int, seq: int) -> Nack:
        t, s, r = cls.STRUCT.unpack_from(buf, offset)
        try:
            reason = NackReason(r)
        except ValueError:
            raise _BadPayloadError from None
        return cls(t, s, reason, seq)


@dataclass(frozen=True, slots=True)
class MotorCommand:
    """Motor set-point (host -> device). Also feeds the device watchdog once accepted.

    Decoded as sent (v2): the device, not the decoder, checks the fields and answers (NACK
    BAD_MODE for an unknown mode, kept as a plain int; BAD_VALUE for NaN/inf; OUT_OF_RANGE).
    The encoder refuses such fields.

    Attributes:
        mode: STOP (value and ramp ignored, motor disabled at once), VOLTAGE or FREQUENCY (an
            int outside MotorMode only in a decoded frame).
        value: Target motor voltage [V] (VOLTAGE) or flap frequency [Hz] (FREQUENCY), float32.
        ramp_rate: Slew rate of the set-point [V/s or Hz/s], float32, > 0 except for STOP.
        seq: Sequence number from the frame header.
    """

    mode: MotorMode | int
    value: float = 0.0
    ramp_rate: float = 0.0
    seq: int = 0

    TYPE: ClassVar[FrameType] = FrameType.MOTOR
    STRUCT: ClassVar[struct.Struct] = struct.Struct('<Bff')

    def _pack(self) -> bytes:
        mode = _int('MotorCommand', 'mode', int(self.mode), 'B')
        if mode not in MotorMode._value2member_map_:
            valid = [int(m) for m in MotorMode]
            msg = f'MotorCommand.mode={self.mode!r} is not a MotorMode {valid}'
            raise ProtocolError(msg)
        return self.STRUCT.pack(
            mode,
            _float('MotorCommand', 'value', self.value),
            _float('MotorCommand', 'ramp_rate', self.ramp_rate),
        )

    @classmethod
    def _unpack(cls, buf: bytes | bytearray, offset: int, seq: int) -> MotorCommand:
        m, value, ramp = cls.STRUCT.unpack_from(buf, offset)
        mode: MotorMode | int = MotorMode(m) if m in MotorMode._value2member_map_ else m
        return cls(mode, value, ramp, seq)


@dataclass(frozen=True, slots=True)
class Tare:
    """Zero the load channels on the device: average the next ``samples`` samples and subtract.

    A decoded TARE of 0 samples is the device's to refuse (NACK OUT_OF_RANGE, v2); the encoder
    refuses it.

    Attributes:
        samples: Number of samples to average (1..65535).
        seq: Sequence number from the frame header.
    """

    samples: int
    seq: int = 0

    TYPE: ClassVar[FrameType] = FrameType.TARE
    STRUCT: ClassVar[struct.Struct] = struct.Struct('<H')

    def _pack(self) -> bytes:
        if self.samples == 0:
            msg = 'Tare.samples=0 is not in [1, 65535]'
            raise ProtocolError(msg)
        return self.STRUCT.pack(_int('Tare', 'samples', self.samples, 'H'))

    @classmethod
    def _unpack(cls, buf: bytes | bytearray, offset: int, seq: int) -> Tare:
        (n,) = cls.STRUCT.unpack_from(buf, offset)
        return cls(n, seq)


@dataclass(frozen=True, slots=True)
class Heartbeat:
    """Host liveness (host -> device); feeds the device watchdog, never acknowledged.

    Attributes:
        token: Free 32-bit value (e.g. a host counter), for logs only.
        seq: Sequence number from the frame header.
    """

    token: int = 0
    seq: int = 0

    TYPE: ClassVar[FrameType] = FrameType.HEARTBEAT
    STRUCT: ClassVar[struct.Struct] = struct.Struct('<I')

    def _pack(self) -> bytes:
        return self.STRUCT.pack(_int('Heartbeat', 'token', self.token, 'I'))

    @classmethod
    def _unpack(cls, buf: bytes | bytearray, offset: int, seq: int) -> Heartbeat:
        (token,) = cls.STRUCT.unpack_from(buf, offset)
        return cls(token, seq)


@dataclass(frozen=True, slots=True)
class GetVersion:
    """Ask the device for a HELLO (host -> device).

    Attributes:
        seq: Sequence number from the frame header.
    """

    seq: int = 0

    TYPE: ClassVar[FrameType] = FrameType.GET_VERSION
    STRUCT: ClassVar[struct.Struct] = struct.Struct('<')

    def _pack(self) -> bytes:
        return b''

    @classmethod
    def _unpack(cls, buf: bytes | bytearray, offset: int, seq: int) -> GetVersion:
        del buf, offset
        return cls(seq)


DeviceFrame = Hello | Sample | Ack | Nack
"""Frames the device sends."""
HostFrame = MotorCommand | Tare | Heartbeat | GetVersion
"""Frames the host sends."""
Frame = DeviceFrame | HostFrame

_CLASSES: Final[dict[int, type[Frame]]] = {
    cls.TYPE: cls for cls in (Hello, Sample, Ack, Nack, MotorCommand, Tare, Heartbeat, GetVersion)
}
PAYLOAD_SIZES: Final[dict[FrameType, int]] = {
    FrameType(t): cls.STRUCT.size for t, cls in _CLASSES.items()
}
"""Payload length in bytes of every frame type (fixed per type and version; this is v2)."""

_SIZES_BY_INT: Final[dict[int, int]] = {int(t): n for t, n in PAYLOAD_SIZES.items()}
_SIZES_BY_VERSION: Final[dict[int, dict[int, int]]] = {
    2: _SIZES_BY_INT,
    1: {**_SIZES_BY_INT, int(FrameType.HELLO): Hello.STRUCT_V1.size},
}


def frame_size(frame_type: FrameType) -> int:
    """Total encoded size of a frame of ``frame_type`` [bytes]."""
    return PAYLOAD_SIZES[frame_type] + FRAME_OVERHEAD


def encode(frame: Frame, seq: int | None = None, *, version: int = PROTOCOL_VERSION) -> bytes:
    """Encode one frame.

    Args:
        frame: The frame.
        seq: Sequence number to put in the header; ``None`` uses ``frame.seq``.
        version: Header version, one of :data:`SUPPORTED_VERSIONS` (a v1 HELLO has no
            ``reset_reason``; every other layout is the same). Hosts send GET_VERSION as v1,
            which devices of either version answer.

    Returns:
        The frame's bytes, sync to CRC.

    Raises:
        ProtocolError: A field does not fit its wire type (the message names the field).
    """
    s = frame.seq if seq is None else seq
    if isinstance(s, bool) or not isinstance(s, int) or not 0 <= s < SEQ_MODULO:
        msg = f'{type(frame).__name__}.seq={s!r} is not an integer in [0, 65535]'
        raise ProtocolError(msg)
    if version not in SUPPORTED_VERSIONS:
        msg = f'version={version!r} is not one of {SUPPORTED_VERSIONS}'
        raise ProtocolError(msg)
    payload = frame._pack_v1() if version == 1 and isinstance(frame, Hello) else frame._pack()
    body = _HEADER.pack(version, frame.TYPE, s, len(payload)) + payload
    return SYNC + body + _CRC.pack(crc16_ccitt(body))


# --------------------------------------------------------------------------------------------
# Stream decoder
# --------------------------------------------------------------------------------------------
@dataclass(frozen=True, slots=True)
class DecoderStats:
    """Counters of a :class:`StreamDecoder` (a snapshot).

    Byte accounting always balances:
    ``bytes_in == bytes_accepted + bytes_skipped + bytes_pending``.

    Attributes:
        frames: Frames accepted.
        bytes_in: Bytes fed.
        bytes_accepted: Bytes that were part of accepted frames.
        bytes_skipped: Bytes discarded (garbage between frames and bytes of rejected candidates).
        bytes_pending: Bytes buffered, waiting for the rest of a frame.
        bad_version: Candidates with an unsupported version byte.
        bad_length: Candidates whose length field is too large or wrong for their type.
        bad_crc: Candidates whose CRC did not match (and no sync inside: corruption).
        truncated: Candidates whose CRC did not match with another sync inside (cut short by the
            next frame), or that were incomplete at :meth:`StreamDecoder.flush`.
        unknown_type: CRC-valid frames of a type this decoder does not know (skipped whole).
        bad_payload: CRC-valid frames with an invalid field (enum code, NaN float, ...).
        seq_gaps: Discontinuities of the sequence number between accepted frames.
        frames_lost: Frames missing according to the sequence numbers (forward gaps only).
    """

    frames: int = 0
    bytes_in: int = 0
    bytes_accepted: int = 0
    bytes_skipped: int = 0
    bytes_pending: int = 0
    bad_version: int = 0
    bad_length: int = 0
    bad_crc: int = 0
    truncated: int = 0
    unknown_type: int = 0
    bad_payload: int = 0
    seq_gaps: int = 0
    frames_lost: int = 0

    @property
    def rejected(self) -> int:
        """Total rejected candidates over all reasons."""
        return (
            self.bad_version
            + self.bad_length
            + self.bad_crc
            + self.truncated
            + self.unknown_type
            + self.bad_payload
        )

    def rejected_by_reason(self) -> dict[RejectReason, int]:
        """Rejected candidates per reason."""
        return {r: getattr(self, r.value) for r in RejectReason}


class StreamDecoder:
    """Incremental decoder: bytes in (any chunking), frames out.

    ``feed`` never raises on any input. A candidate frame starts at every occurrence of the sync
    bytes; it is rejected (and counted under one :class:`RejectReason`) when its version, length,
    CRC or payload is wrong, after which the search resumes one byte after the rejected sync, so a
    good frame hidden inside a bad one is still found. CRC-valid frames of an unknown type are
    skipped whole (forward compatibility within a protocol version).

    Sequence numbers are tracked over all accepted frames (one counter per direction): a jump
    forward by ``k`` counts one gap and ``k - 1`` lost frames. A HELLO restarts the tracking (the
    device may have rebooted).

    The decoder is not thread-safe; use one per reader thread.
    """

    def __init__(self) -> None:
        self._buf = bytearray()
        self._counts: dict[str, int] = dict.fromkeys(
            [r.value for r in RejectReason]
            + ['frames', 'bytes_in', 'bytes_accepted', 'bytes_skipped', 'seq_gaps', 'frames_lost'],
            0,
        )
        self._expected_seq: int | None = None

    @property
    def stats(self) -> DecoderStats:
        """A snapshot of the counters."""
        return DecoderStats(bytes_pending=len(self._buf), **self._counts)

    def feed(self, data: bytes | bytearray | memoryview) -> list[Frame]:
        """Add bytes and return the frames completed by them, in stream order.

        Args:
            data: Any bytes (any length, including empty).

        Returns:
            The decoded frames (possibly empty).
        """
        self._buf += data
        self._counts['bytes_in'] += len(data)
        return self._scan(final=False)

    def flush(self) -> list[Frame]:
        """End of stream: decode what is complete and count the incomplete rest as truncated.

        Returns:
            Frames found in the buffered bytes (normally none).
        """
        return self._scan(final=True)

    def reset(self) -> None:
        """Drop buffered bytes (counted as skipped) and restart sequence tracking.

        Use after reopening a device; counters are kept.
        """
        self._counts['bytes_skipped'] += len(self._buf)
        self._buf.clear()
        self._expected_seq = None

    def _scan(self, *, final: bool) -> list[Frame]:
        buf = self._buf
        counts = self._counts
        by_version = _SIZES_BY_VERSION
        classes = _CLASSES
        out: list[Frame] = []
        n = len(buf)
        pos = 0
        skipped = 0
        accepted = 0
        while True:
            i = buf.find(SYNC, pos)
            if i < 0:
                # A trailing first sync byte may be the start of the next frame.
                keep = 1 if (not final and n > pos and buf[n - 1] == SYNC[0]) else 0
                skipped += n - keep - pos
                pos = n - keep
                break
            skipped += i - pos
            pos = i
            avail = n - pos
            if avail < HEADER_SIZE:
                if avail >= 3 and buf[pos + 2] not in by_version:
                    reason = 'bad_version'
                elif final:
                    reason = 'truncated'
                else:
                    break
            else:
                version, ftype, seq, length = _HEADER.unpack_from(buf, pos + 2)
                sizes = by_version.get(version)
                expected = sizes.get(ftype) if sizes is not None else None
                if sizes is None:
                    reason = 'bad_version'
                elif length > MAX_PAYLOAD or (expected is not None and length != expected):
                    reason = 'bad_length'
                else:
                    reason = ''
            if reason:
                # A sync inside the header means this frame was cut short by the next one.
                if buf.find(SYNC, pos + 2, min(n, pos + HEADER_SIZE + 1)) >= 0:
                    reason = 'truncated'
                counts[reason] += 1
                skipped += 1
                pos += 1
                continue
            end = pos + HEADER_SIZE + length + CRC_SIZE
            if end > n:
                if not final:
                    break
                counts['truncated'] += 1
                skipped += 1
                pos += 1
                continue
            crc = crc16_ccitt(memoryview(buf)[pos + 2 : end - CRC_SIZE])
            if crc != buf[end - 2] | (buf[end - 1] << 8):
                # Another sync inside the span (or straddling its end) means this frame was cut
                # short by the next one.
                if buf.find(SYNC, pos + 2, min(n, end + 1)) >= 0:
                    counts['truncated'] += 1
                else:
                    counts['bad_crc'] += 1
                skipped += 1
                pos += 1
                continue
            cls = classes.get(ftype)
            if cls is None:
                counts['unknown_type'] += 1
                skipped += end - pos
                pos = end
                continue
            try:
                if version == 1 and cls is Hello:
                    frame: Frame = Hello._unpack_v1(buf, pos + HEADER_SIZE, seq)
                else:
                    frame = cls._unpack(buf, pos + HEADER_SIZE, seq)
            except _BadPayloadError:
                counts['bad_payload'] += 1
                skipped += end - pos
                pos = end
                continue
            accepted += end - pos
            pos = end
            out.append(frame)
            self._track_seq(ftype, seq)
        if pos:
            del buf[:pos]
        counts['frames'] += len(out)
        counts['bytes_skipped'] += skipped
        counts['bytes_accepted'] += accepted
        return out

    def _track_seq(self, ftype: int, seq: int) -> None:
        expected = self._expected_seq
        self._expected_seq = (seq + 1) % SEQ_MODULO
        if expected is None or ftype == FrameType.HELLO or seq == expected:
            return
        self._counts['seq_gaps'] += 1
        gap = (seq - expected) % SEQ_MODULO
        if gap < SEQ_MODULO // 2:
            self._counts['frames_lost'] += gap


def decode_all(data: bytes | bytearray | memoryview) -> tuple[list[Frame], DecoderStats]:
    """Decode a complete byte stream (feed + flush).

    Args:
        data: The whole stream.

    Returns:
        The frames and the decoder's final counters.
    """
    decoder = StreamDecoder()
    frames = decoder.feed(data)
    frames += decoder.flush()
    return frames, decoder.stats
