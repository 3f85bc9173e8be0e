"""The rig wire codec: CRC, frame layouts, round trips, and a decoder that never raises."""

from __future__ import annotations

import binascii
import math
import re
import struct
import time

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from flapwing_rig.errors import ProtocolError
from flapwing_rig.protocol import (
    FRAME_OVERHEAD,
    MAX_PAYLOAD,
    PAYLOAD_SIZES,
    PROTOCOL_VERSION,
    SYNC,
    Ack,
    Capability,
    DecoderStats,
    Frame,
    FrameType,
    GetVersion,
    Heartbeat,
    Hello,
    MotorCommand,
    MotorMode,
    Nack,
    NackReason,
    RejectReason,
    ResetReason,
    Sample,
    Status,
    StreamDecoder,
    Tare,
    crc16_ccitt,
    decode_all,
    encode,
    frame_size,
)

# ---------------------------------------------------------------------------- strategies
u8 = st.integers(0, 0xFF)
u16 = st.integers(0, 0xFFFF)
u32 = st.integers(0, 0xFFFFFFFF)
i16 = st.integers(-0x8000, 0x7FFF)
i32 = st.integers(-0x80000000, 0x7FFFFFFF)
f32 = st.floats(width=32, allow_nan=False, allow_infinity=False)
model_names = st.text(
    alphabet=st.characters(min_codepoint=1, max_codepoint=127), min_size=0, max_size=16
)

FRAME_STRATEGIES: dict[FrameType, st.SearchStrategy[Frame]] = {
    FrameType.HELLO: st.builds(
        Hello,
        protocol_version=u8,
        firmware=st.tuples(u8, u8, u8),
        device_id=u32,
        sample_rate_hz=u16,
        watchdog_ms=u16,
        load_full_scale_counts=u32,
        tach_pulses_per_rev=u8,
        capabilities=u8.map(Capability),
        model=model_names,
        seq=u16,
        reset_reason=st.integers(0, 0x1F).map(ResetReason),
    ),
    FrameType.SAMPLE: st.builds(
        Sample,
        device_time_us=u32,
        load_x_counts=i32,
        load_z_counts=i32,
        flap_counts=i16,
        tach_count=u16,
        tach_period_us=u32,
        motor_voltage_mv=i16,
        motor_current_ma=i16,
        status=u16.map(Status),
        seq=u16,
    ),
    FrameType.ACK: st.builds(Ack, acked_type=u8, acked_seq=u16, seq=u16),
    FrameType.NACK: st.builds(
        Nack, nacked_type=u8, nacked_seq=u16, reason=st.sampled_from(NackReason), seq=u16
    ),
    FrameType.MOTOR: st.builds(
        MotorCommand, mode=st.sampled_from(MotorMode), value=f32, ramp_rate=f32, seq=u16
    ),
    FrameType.TARE: st.builds(Tare, samples=st.integers(1, 0xFFFF), seq=u16),
    FrameType.HEARTBEAT: st.builds(Heartbeat, token=u32, seq=u16),
    FrameType.GET_VERSION: st.builds(GetVersion, seq=u16),
}
any_frame = st.one_of(*FRAME_STRATEGIES.values())


def raw_frame(
    ftype: int, payload: bytes, *, seq: int = 0, version: int = PROTOCOL_VERSION
) -> bytes:
    """A frame with an arbitrary header and a correct CRC (for CRC-valid but bad frames)."""
    body = struct.pack('<BBHH', version, ftype, seq, len(payload)) + payload
    return SYNC + body + struct.pack('<H', binascii.crc_hqx(body, 0xFFFF))


def sample(seq: int = 0, **kw: int) -> Sample:
    fields = {
        'device_time_us': 1000,
        'load_x_counts': 12000,
        'load_z_counts': -8500,
        'flap_counts': 40,
        'tach_count': 7,
        'tach_period_us': 200000,
        'motor_voltage_mv': 6000,
        'motor_current_ma': 1500,
    }
    fields.update(kw)
    return Sample(**fields, status=Status.MOTOR_ENABLED, seq=seq)  # type: ignore[arg-type]


# ---------------------------------------------------------------------------- CRC and layout
def test_crc_catalogue_check_value() -> None:
    # CRC-16/CCITT-FALSE check value from the CRC catalogue (poly 0x1021, init 0xFFFF).
    assert crc16_ccitt(b'123456789') == 0x29B1


@given(st.binary(max_size=300))
def test_crc_matches_an_independent_implementation(data: bytes) -> None:
    # binascii.crc_hqx is CPython's C implementation of the same polynomial.
    assert crc16_ccitt(data) == binascii.crc_hqx(data, 0xFFFF)


@pytest.mark.parametrize(
    ('ftype', 'payload_bytes'),
    [
        (FrameType.HELLO, 35),  # v2: + reset_reason (34 in v1)
        (FrameType.SAMPLE, 26),
        (FrameType.ACK, 3),
        (FrameType.NACK, 4),
        (FrameType.MOTOR, 9),
        (FrameType.TARE, 2),
        (FrameType.HEARTBEAT, 4),
        (FrameType.GET_VERSION, 0),
    ],
)
def test_payload_sizes_are_the_documented_ones(ftype: FrameType, payload_bytes: int) -> None:
    # docs/rig-protocol.md, frame table; a SAMPLE frame is 36 bytes = 72 kB/s at 2 kHz.
    assert PAYLOAD_SIZES[ftype] == payload_bytes
    assert payload_bytes <= MAX_PAYLOAD


@pytest.mark.parametrize(
    ('frame', 'hex_bytes'),
    [
        # The worked examples of docs/rig-protocol.md (the wire format is a contract).
        (
            sample(seq=42),
            (
                'a5 5a 02 02 2a 00 1a 00 e8 03 00 00 e0 2e 00 00 cc de ff ff 28 00 07 00 40 0d 03'
                ' 00 70 17 dc 05 01 00 bb 1a'
            ),
        ),
        (
            MotorCommand(MotorMode.VOLTAGE, 6.0, 5.0, seq=7),
            'a5 5a 02 81 07 00 09 00 01 00 00 c0 40 00 00 a0 40 0b 8e',
        ),
        (Heartbeat(0, seq=8), 'a5 5a 02 83 08 00 04 00 00 00 00 00 3e b5'),
    ],
)
def test_golden_frames(frame: Frame, hex_bytes: str) -> None:
    expected = bytes.fromhex(hex_bytes.replace(' ', ''))
    assert encode(frame) == expected
    assert decode_all(expected)[0] == [frame]


# ---------------------------------------------------------------------------- round trips
@pytest.mark.parametrize('ftype', list(FrameType))
@settings(max_examples=150, deadline=None)
@given(data=st.data())
def test_every_frame_type_round_trips(ftype: FrameType, data: st.DataObject) -> None:
    frame = data.draw(FRAME_STRATEGIES[ftype])
    wire = encode(frame)
    assert len(wire) == PAYLOAD_SIZES[ftype] + FRAME_OVERHEAD
    frames, stats = decode_all(wire)
    assert frames == [frame]
    assert stats.rejected == 0
    assert stats.bytes_accepted == len(wire)


@settings(max_examples=200, deadline=None)
@given(
    frames=st.lists(any_frame, max_size=12),
    junk=st.lists(st.binary(max_size=20), min_size=13, max_size=13),
    cuts=st.lists(st.integers(0, 2000), max_size=8),
)
def test_frames_survive_garbage_between_them_and_any_chunking(
    frames: list[Frame], junk: list[bytes], cuts: list[int]
) -> None:
    # Garbage without the sync pattern between frames, stream split at arbitrary points.
    junk = [j.replace(SYNC[:1], b'') for j in junk]
    stream = junk[0] + b''.join(encode(f) + j for f, j in zip(frames, junk[1:], strict=False))
    decoder = StreamDecoder()
    out: list[Frame] = []
    last = 0
    for cut in sorted(c % (len(stream) + 1) for c in cuts):
        out += decoder.feed(stream[last:cut])
        last = cut
    out += decoder.feed(stream[last:])
    out += decoder.flush()
    assert out == frames
    stats = decoder.stats
    assert stats.rejected == 0
    assert stats.bytes_skipped == sum(len(j) for j in junk[: len(frames) + 1])


# ---------------------------------------------------------------------------- robustness
def check_accounting(stats: DecoderStats) -> None:
    assert stats.bytes_in == stats.bytes_accepted + stats.bytes_skipped + stats.bytes_pending
    assert stats.rejected == sum(stats.rejected_by_reason().values())


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.binary(max_size=600), st.lists(st.integers(0, 600), max_size=6))
def test_random_bytes_never_raise_and_bytes_are_accounted(data: bytes, cuts: list[int]) -> None:
    decoder = StreamDecoder()
    last = 0
    for cut in sorted(cuts):
        decoder.feed(data[last:cut])
        check_accounting(decoder.stats)
        last = max(last, cut)
    decoder.feed(data[last:])
    decoder.flush()
    stats = decoder.stats
    check_accounting(stats)
    assert stats.bytes_pending == 0


@settings(max_examples=300, deadline=None)
@given(
    frames=st.lists(any_frame, min_size=1, max_size=8),
    hits=st.lists(st.tuples(st.integers(0, 7), st.integers(2, 60), u8), min_size=1, max_size=4),
)
def test_corrupted_frames_are_counted_and_the_rest_decoded(
    frames: list[Frame], hits: list[tuple[int, int, int]]
) -> None:
    # Overwrite bytes after the sync of some frames: every untouched frame must still come out,
    # and every touched frame that does not come out unchanged is counted as rejected.
    wires = [bytearray(encode(f)) for f in frames]
    touched = set()
    for index, offset, value in hits:
        w = wires[index % len(wires)]
        pos = 2 + offset % (len(w) - 2)
        if w[pos] != value:
            w[pos] = value
            touched.add(index % len(wires))
    out, stats = decode_all(b''.join(wires))
    check_accounting(stats)
    for i, frame in enumerate(frames):
        if i not in touched:
            assert frame in out
    lost = sum(1 for i in touched if frames[i] not in out)
    assert stats.rejected >= lost


# ---------------------------------------------------------------------------- reasons
@pytest.mark.parametrize(
    ('stream', 'reason', 'decoded'),
    [
        (raw_frame(0x02, bytes(26), version=3), RejectReason.BAD_VERSION, 0),
        (raw_frame(0x02, bytes(26), version=0), RejectReason.BAD_VERSION, 0),
        (raw_frame(0x02, bytes(25)), RejectReason.BAD_LENGTH, 0),  # wrong size for SAMPLE
        (SYNC + struct.pack('<BBHH', 1, 0x55, 0, 200) + bytes(100), RejectReason.BAD_LENGTH, 0),
        (raw_frame(0x55, b'future'), RejectReason.UNKNOWN_TYPE, 0),
        (raw_frame(0x01, bytes(35), version=1), RejectReason.BAD_LENGTH, 0),  # v1 HELLO is 34
        (raw_frame(0x04, struct.pack('<BHB', 0x81, 1, 99)), RejectReason.BAD_PAYLOAD, 0),
        (encode(sample())[:-1] + b'\x00', RejectReason.BAD_CRC, 0),
        (encode(sample())[:20] + encode(sample(seq=1)), RejectReason.TRUNCATED, 1),
        (encode(sample())[:20], RejectReason.TRUNCATED, 0),  # incomplete at end of stream
        (encode(sample())[:5] + encode(sample(seq=1)), RejectReason.TRUNCATED, 1),  # in header
        (encode(sample())[:35] + encode(sample(seq=1)), RejectReason.TRUNCATED, 1),  # last byte
    ],
)
def test_each_reject_reason_is_counted(stream: bytes, reason: RejectReason, decoded: int) -> None:
    frames, stats = decode_all(stream)
    assert len(frames) == decoded
    counts = stats.rejected_by_reason()
    assert counts[reason] >= 1
    assert sum(counts.values()) == counts[reason]
    check_accounting(stats)


def test_unknown_type_is_skipped_whole_and_the_next_frame_decoded() -> None:
    # A CRC-valid frame of a future type whose payload contains a fake sync must not resync
    # inside it (forward compatibility within protocol version 1).
    fake = encode(sample(seq=99))
    stream = raw_frame(0x60, fake) + encode(sample(seq=1))
    frames, stats = decode_all(stream)
    assert frames == [sample(seq=1)]
    assert stats.unknown_type == 1
    assert stats.bytes_skipped == len(fake) + FRAME_OVERHEAD


def test_a_frame_hidden_after_a_false_sync_is_found() -> None:
    stream = SYNC + b'\x01' + encode(sample(seq=5))
    frames, stats = decode_all(stream)
    assert frames == [sample(seq=5)]
    assert stats.rejected == 1


def test_sequence_gaps_and_lost_frames() -> None:
    seqs = [65534, 65535, 0, 1, 4, 5]  # wraps, then 2 frames (2, 3) missing
    stream = b''.join(encode(sample(seq=s)) for s in seqs)
    stream += encode(Hello(1, (1, 0, 0), 1, 2000, 200, 1, 1, Capability(0), 'x', seq=0))
    stream += encode(sample(seq=1))
    _, stats = decode_all(stream)
    # A HELLO restarts tracking (the device may have rebooted), so its seq 0 is no gap.
    assert (stats.seq_gaps, stats.frames_lost) == (1, 2)


def test_decoder_reset_drops_pending_bytes_and_restarts_sequence_tracking() -> None:
    decoder = StreamDecoder()
    decoder.feed(encode(sample(seq=10)) + encode(sample(seq=11))[:10])
    decoder.reset()
    assert decoder.feed(encode(sample(seq=500))) == [sample(seq=500)]
    stats = decoder.stats
    assert (stats.seq_gaps, stats.bytes_pending, stats.bytes_skipped) == (0, 0, 10)


# ---------------------------------------------------------------------------- encoder errors
@pytest.mark.parametrize(
    ('frame', 'field'),
    [
        (sample(load_x_counts=2**31), 'load_x_counts'),
        (sample(flap_counts=-40000), 'flap_counts'),
        (sample(device_time_us=-1), 'device_time_us'),
        (sample(seq=70000), 'seq'),
        (MotorCommand(MotorMode.VOLTAGE, math.inf, 1.0), 'value'),
        (MotorCommand(MotorMode.VOLTAGE, 1.0, 1e39), 'ramp_rate'),
        (MotorCommand(7, 1.0, 1.0), 'mode'),  # type: ignore[arg-type]
        (Tare(0), 'samples'),
        (Hello(1, (1, 0, 0), 1, 2000, 200, 1, 1, Capability(0), 'x' * 17), 'model'),
        (Hello(1, (1, 0, 0), 1, 2000, 200, 1, 1, Capability(0), 'wing\u00e9'), 'model'),
        (Nack(0x81, 1, 0), 'reason'),  # type: ignore[arg-type]
    ],
)
def test_encode_rejects_out_of_range_fields_naming_them(frame: Frame, field: str) -> None:
    with pytest.raises(ProtocolError, match=field):
        encode(frame)


# Every integer field of every frame with its wire type (protocol.py's _pack methods; the
# ranges are the struct codes' ranges), and one valid value set per frame. The messages are
# checked word for word: they are what a user reads when a value does not fit the wire.
VALID_FIELDS: dict[type, dict[str, object]] = {
    Hello: {'protocol_version': 1, 'firmware': (1, 0, 0), 'device_id': 1, 'sample_rate_hz': 2000,
                'watchdog_ms': 200, 'load_full_scale_counts': 1, 'tach_pulses_per_rev': 1,
                'capabilities': Capability(0), 'model': 'x'},
    Sample: {'device_time_us': 0, 'load_x_counts': 0, 'load_z_counts': 0, 'flap_counts': 0,
                 'tach_count': 0, 'tach_period_us': 0, 'motor_voltage_mv': 0,
                 'motor_current_ma': 0, 'status': Status(0)},
    Ack: {'acked_type': 0x81, 'acked_seq': 1},
    Nack: {'nacked_type': 0x81, 'nacked_seq': 1, 'reason': NackReason.BUSY},
    MotorCommand: {'mode': MotorMode.VOLTAGE, 'value': 1.0, 'ramp_rate': 1.0},
    Tare: {'samples': 1},
    Heartbeat: {'token': 0},
}  # fmt: skip
RANGES = {'B': (0, 0xFF), 'H': (0, 0xFFFF), 'I': (0, 0xFFFFFFFF), 'h': (-0x8000, 0x7FFF),
          'i': (-0x80000000, 0x7FFFFFFF)}  # fmt: skip
INT_FIELDS = [
    (Hello, 'protocol_version', 'B'), (Hello, 'device_id', 'I'), (Hello, 'sample_rate_hz', 'H'),
    (Hello, 'watchdog_ms', 'H'), (Hello, 'load_full_scale_counts', 'I'),
    (Hello, 'tach_pulses_per_rev', 'B'), (Hello, 'capabilities', 'B'),
    (Sample, 'device_time_us', 'I'), (Sample, 'load_x_counts', 'i'),
    (Sample, 'load_z_counts', 'i'), (Sample, 'flap_counts', 'h'), (Sample, 'tach_count', 'H'),
    (Sample, 'tach_period_us', 'I'), (Sample, 'motor_voltage_mv', 'h'),
    (Sample, 'motor_current_ma', 'h'), (Sample, 'status', 'H'),
    (Ack, 'acked_type', 'B'), (Ack, 'acked_seq', 'H'),
    (Nack, 'nacked_type', 'B'), (Nack, 'nacked_seq', 'H'),
    (Tare, 'samples', 'H'), (Heartbeat, 'token', 'I'),
]  # fmt: skip


def _frame(cls: type, **changes: object) -> Frame:
    return cls(**{**VALID_FIELDS[cls], **changes})  # type: ignore[no-any-return]


def _exact(text: str) -> str:
    return '^' + re.escape(text) + '$'


@pytest.mark.parametrize(('cls', 'field', 'code'), INT_FIELDS)
def test_integer_fields_take_their_whole_range_and_nothing_beyond(
    cls: type, field: str, code: str
) -> None:
    lo, hi = RANGES[code]
    edges = [hi] if cls is Tare else [lo, hi]  # Tare.samples = 0 has its own rule (below)
    for value in edges:
        frame = _frame(cls, **{field: value})
        (back,), _ = decode_all(encode(frame))
        assert back == frame
        assert int(getattr(back, field)) == value
    # Enum and flag fields are converted with int() first (an IntFlag is an int), so a bool
    # passes as 0/1 there; plain integer fields refuse it.
    converted = field in {'capabilities', 'status', 'acked_type', 'nacked_type'}
    for value in (lo - 1, hi + 1) if converted else (lo - 1, hi + 1, True):
        bad = _frame(cls, **{field: value})
        text = f'{cls.__name__}.{field}={value!r} is not an integer in [{lo}, {hi}]'
        with pytest.raises(ProtocolError, match=_exact(text)):
            encode(bad)


@pytest.mark.parametrize('position', [0, 1, 2])
def test_firmware_version_parts_are_bytes(position: int) -> None:
    for value in (0, 255):
        version = tuple(value if i == position else 1 for i in range(3))
        (back,), _ = decode_all(encode(_frame(Hello, firmware=version)))
        assert back.firmware == version  # type: ignore[union-attr]
    version = tuple(256 if i == position else 1 for i in range(3))
    with pytest.raises(
        ProtocolError, match=_exact('Hello.firmware=256 is not an integer in [0, 255]')
    ):
        encode(_frame(Hello, firmware=version))


@pytest.mark.parametrize('field', ['value', 'ramp_rate'])
def test_float_fields_are_finite_float32(field: str) -> None:
    top = 3.4028234663852886e38  # largest float32
    for value in (top, -top, 0, 1.5):
        (back,), _ = decode_all(encode(_frame(MotorCommand, **{field: value})))
        assert getattr(back, field) == value
    for value in (math.nan, math.inf, -math.inf, 3.5e38, -3.5e38, '1.0', None):
        text = f'MotorCommand.{field}={value!r} is not a finite float32 value'
        with pytest.raises(ProtocolError, match=_exact(text)):
            encode(_frame(MotorCommand, **{field: value}))


@pytest.mark.parametrize(
    ('frame', 'text'),
    [
        (_frame(Hello, firmware=(1, 0)), 'Hello.firmware=(1, 0) must be (major, minor, patch)'),
        (_frame(Hello, firmware=(1, 0, 0, 0)),
         'Hello.firmware=(1, 0, 0, 0) must be (major, minor, patch)'),
        (_frame(Hello, model='x' * 17),
         f"Hello.model={'x' * 17!r} must be ASCII, at most 16 characters, without NUL"),
        (_frame(Hello, model='a\x00b'),
         "Hello.model='a\\x00b' must be ASCII, at most 16 characters, without NUL"),
        (_frame(Hello, model='wing\u00e9'),
         "Hello.model='wing\u00e9' must be ASCII, at most 16 characters, without NUL"),
        (_frame(Nack, reason=0), 'Nack.reason=0 is not a NackReason [1, 2, 3, 4, 5, 6]'),
        (_frame(Nack, reason=7), 'Nack.reason=7 is not a NackReason [1, 2, 3, 4, 5, 6]'),
        (_frame(Nack, reason=256), 'Nack.reason=256 is not an integer in [0, 255]'),
        (_frame(MotorCommand, mode=3), 'MotorCommand.mode=3 is not a MotorMode [0, 1, 2]'),
        (_frame(MotorCommand, mode=-1), 'MotorCommand.mode=-1 is not an integer in [0, 255]'),
        (_frame(Tare, samples=0), 'Tare.samples=0 is not in [1, 65535]'),
        (_frame(Sample, seq=65536), 'Sample.seq=65536 is not an integer in [0, 65535]'),
        (_frame(Ack, seq=-1), 'Ack.seq=-1 is not an integer in [0, 65535]'),
        (_frame(Heartbeat, seq=True), 'Heartbeat.seq=True is not an integer in [0, 65535]'),
    ],
)  # fmt: skip
def test_encoder_errors_say_which_field_and_what_fits(frame: Frame, text: str) -> None:
    with pytest.raises(ProtocolError, match=_exact(text)):
        encode(frame)


@pytest.mark.parametrize('model', ['', 'x' * 16, 'flapwing-avr'])
def test_hello_model_up_to_16_ascii_characters_round_trips(model: str) -> None:
    (back,), _ = decode_all(encode(_frame(Hello, model=model)))
    assert back.model == model  # type: ignore[union-attr]


# ---------------------------------------------------------------------------- 100,000 streams
def _mutated_streams(rng: np.random.Generator, n: int) -> list[tuple[bytes, int, int]]:
    """Make n streams: random bytes, or valid frames with bit flips / cuts / insertions / drops.

    Returns, per stream: (bytes, frames left intact, damaged frames that still open with the
    sync pattern, i.e. candidates the decoder must either decode or count as rejected).
    """
    pool = [
        encode(sample(seq=i, load_x_counts=int(x)))
        for i, x in enumerate(rng.integers(-(2**31), 2**31, 64))
    ] + [encode(MotorCommand(MotorMode.FREQUENCY, 5.0, 2.0, seq=i)) for i in range(8)]
    pool += [encode(Ack(0x81, i, seq=i)) for i in range(8)]
    out = []
    for kind in rng.integers(0, 5, n):
        if kind == 0:  # pure noise, sometimes with sync patterns sprinkled in
            noise = bytearray(rng.bytes(int(rng.integers(0, 200))))
            for pos in rng.integers(0, len(noise) + 1, int(rng.integers(0, 4))):
                noise[pos:pos] = SYNC + bytes([PROTOCOL_VERSION])
            out.append((bytes(noise), 0, 0))
            continue
        frames = [bytearray(pool[i]) for i in rng.integers(0, len(pool), int(rng.integers(1, 6)))]
        intact = damaged_sync = 0
        for w in frames:
            op = int(rng.integers(0, 6))
            if op == 0:
                intact += 1
                continue
            if op == 1:  # bit flip anywhere (the sync included)
                w[int(rng.integers(len(w)))] ^= 1 << int(rng.integers(8))
            elif op == 2:  # cut short
                del w[int(rng.integers(1, len(w))) :]
            elif op == 3:  # random bytes inserted
                pos = int(rng.integers(len(w)))
                w[pos:pos] = rng.bytes(int(rng.integers(1, 10)))
            elif op == 4:  # bytes dropped
                pos = int(rng.integers(len(w)))
                del w[pos : pos + int(rng.integers(1, 5))]
            else:  # duplicated tail
                w += w[int(rng.integers(len(w))) :]
            damaged_sync += w[:2] == SYNC
        out.append((b''.join(frames), intact, damaged_sync))
    return out


def test_100k_random_and_mutated_streams_never_raise_and_are_accounted() -> None:
    # Fixed seed: the same 100,000 streams every run. (20120472 made, with v2's version byte, a
    # cut SAMPLE whose bytes up to the next frame happen to carry a valid CRC: 1 in 65,536.)
    rng = np.random.default_rng(20120473)
    n_streams = 100_000
    t0 = time.perf_counter()
    totals = dict.fromkeys(['rejected', 'decoded', 'intact', 'damaged_sync'], 0)
    for stream, intact, damaged_sync in _mutated_streams(rng, n_streams):
        decoder = StreamDecoder()
        cut = len(stream) // 2
        frames = decoder.feed(stream[:cut]) + decoder.feed(stream[cut:]) + decoder.flush()
        stats = decoder.stats
        assert stats.bytes_in == stats.bytes_accepted + stats.bytes_skipped
        assert stats.bytes_pending == 0
        assert stats.frames == len(frames)
        # Every intact frame comes out; every damaged candidate either comes out anyway (damage
        # confined to a duplicated tail) or is counted under a reject reason.
        assert len(frames) >= intact
        assert stats.rejected >= damaged_sync - (len(frames) - intact)
        totals['rejected'] += stats.rejected
        totals['decoded'] += len(frames)
        totals['intact'] += intact
        totals['damaged_sync'] += damaged_sync
    elapsed = time.perf_counter() - t0
    print(f'100k streams in {elapsed:.1f} s: {totals}')
    assert totals['damaged_sync'] > n_streams // 2  # the mutations really exercised rejection


# ------------------------------------------------------------------- exact decoder accounting
def _raw(ftype: int, payload: bytes, seq: int = 0) -> bytes:
    """A CRC-valid frame of any type and payload (header layout: rig-protocol.md section 2)."""
    body = struct.pack('<BBHH', PROTOCOL_VERSION, ftype, seq, len(payload)) + payload
    return SYNC + body + struct.pack('<H', crc16_ccitt(body))


def test_encode_puts_the_given_seq_in_the_header() -> None:
    (back,), _ = decode_all(encode(Heartbeat(7, seq=9), seq=5))
    assert back.seq == 5
    (back,), _ = decode_all(encode(Heartbeat(7, seq=9)))
    assert back.seq == 9


@pytest.mark.parametrize('frame_type', list(FrameType))
def test_frame_size_is_the_encoded_length(frame_type: FrameType) -> None:
    frame = next(f for f in _one_of_each() if frame_type == f.TYPE)
    assert frame_size(frame_type) == len(encode(frame))


def _one_of_each() -> list[Frame]:
    return [_frame(cls) for cls in VALID_FIELDS] + [GetVersion()]


def test_every_rejected_candidate_is_counted_once_and_its_bytes_skipped() -> None:
    # Two of each kind of bad candidate between good frames, all in one feed: every good frame
    # comes out of that feed (the scan goes on after each reject), each reason counts exactly
    # 2, and the bytes split exactly into accepted and skipped.
    good = [encode(sample(seq=i)) for i in range(6)]
    unknown = _raw(0x7E, b'\x01\x02\x03', seq=50)
    bad_payload = _raw(int(FrameType.NACK), struct.pack('<BHB', 0x81, 1, 0), seq=51)  # reason 0

    def hello_with(model: bytes) -> bytes:  # a CRC-valid HELLO whose model field holds model
        payload = Hello.STRUCT.pack(2, 1, 0, 0, 1, 2000, 200, 1, 1, 0, model, 0)
        return _raw(int(FrameType.HELLO), payload, seq=52)

    bad_model, e9_model = hello_with(b'a\x00b'), hello_with(b'wing\xe9')
    bad_crc = bytearray(good[2])
    bad_crc[-1] ^= 0x01
    cut = good[3][: len(good[3]) // 2]  # cut short by the next frame's sync: truncated
    stream = b''.join([
        good[0], unknown, good[1], bad_payload, unknown, bad_payload, bytes(bad_crc),
        bytes(bad_crc), cut, good[3], cut, good[4], bad_model, e9_model, good[5],
    ])  # fmt: skip
    decoder = StreamDecoder()
    frames = decoder.feed(stream)
    assert [f.seq for f in frames] == [0, 1, 3, 4, 5]
    stats = decoder.stats
    assert (stats.unknown_type, stats.bad_crc, stats.truncated) == (2, 2, 2)
    assert (stats.bad_version, stats.bad_length) == (0, 0)
    assert stats.bad_payload == 4  # two NACK reason 0, one NUL and one non-ASCII model
    accepted = sum(len(good[i]) for i in (0, 1, 3, 4, 5))
    assert stats.bytes_accepted == accepted
    assert stats.bytes_skipped == len(stream) - accepted
    assert stats.bytes_pending == 0


def test_sequence_gaps_and_lost_frames_are_summed() -> None:
    # 0, then 30000: one gap, 29999 lost. Then 30001 (in order), then 62770 = 30001 + 1 +
    # 32768: a jump of half the sequence space or more is a restart/reorder, not lost frames.
    decoder = StreamDecoder()
    for seq in (0, 30000, 30001):
        decoder.feed(encode(Heartbeat(1), seq=seq))
    assert (decoder.stats.seq_gaps, decoder.stats.frames_lost) == (1, 29999)
    decoder.feed(encode(Heartbeat(1), seq=(30002 + 32768) % 65536))
    assert (decoder.stats.seq_gaps, decoder.stats.frames_lost) == (2, 29999)
    decoder.feed(encode(Heartbeat(1), seq=(30002 + 32768 + 1 + 100) % 65536))  # 100 lost
    assert (decoder.stats.seq_gaps, decoder.stats.frames_lost) == (3, 30099)


def test_reset_adds_the_pending_bytes_to_the_skipped_ones() -> None:
    decoder = StreamDecoder()
    decoder.feed(b'\x00\x01\x02' + encode(sample(seq=0))[:10])  # 3 skipped, 10 pending
    assert (decoder.stats.bytes_skipped, decoder.stats.bytes_pending) == (3, 10)
    decoder.reset()
    assert (decoder.stats.bytes_skipped, decoder.stats.bytes_pending) == (13, 0)


def _header(ftype: int, length: int, version: int = PROTOCOL_VERSION, seq: int = 0) -> bytes:
    return SYNC + struct.pack('<BBHH', version, ftype, seq, length)


@pytest.mark.parametrize(
    ('candidate', 'reason'),
    [
        (_header(int(FrameType.SAMPLE), 32, version=PROTOCOL_VERSION + 1), 'bad_version'),
        (_header(int(FrameType.SAMPLE), 5), 'bad_length'),  # SAMPLE's payload is not 5 bytes
        (_header(0x7E, MAX_PAYLOAD + 1), 'bad_length'),
        (SYNC + bytes([PROTOCOL_VERSION, int(FrameType.SAMPLE)]) + SYNC[:1], 'truncated'),
    ],
)
def test_a_bad_header_is_classified_by_itself_not_by_the_next_frame(
    candidate: bytes, reason: str
) -> None:
    # A bad header followed by good frames: the next frame's sync lies beyond the header, so
    # the candidate is bad_version/bad_length, not truncated; a sync inside the header (last
    # case: the header is cut short by the next frame) makes it truncated.
    good = [encode(sample(seq=i)) for i in range(2)]
    if reason == 'truncated':
        stream = candidate[:-1] + good[0] + good[1]
    else:
        stream = candidate + good[0] + good[1]
    decoder = StreamDecoder()
    assert [f.seq for f in decoder.feed(stream)] == [0, 1]
    counts = {r.value: getattr(decoder.stats, r.value) for r in RejectReason}
    assert counts == {r.value: int(r.value == reason) for r in RejectReason}


def test_partial_headers_are_judged_as_soon_as_the_bytes_allow() -> None:
    # Three bytes (sync + version) already show a wrong version; a complete 8-byte header
    # already shows a wrong length; neither waits for more bytes.
    decoder = StreamDecoder()
    decoder.feed(SYNC + bytes([PROTOCOL_VERSION + 1]))
    assert decoder.stats.bad_version == 1
    decoder = StreamDecoder()
    decoder.feed(_header(int(FrameType.SAMPLE), 5))
    assert decoder.stats.bad_length == 1
    # A header of a good frame with its payload still to come waits, and at the end of the
    # stream counts once as truncated.
    decoder = StreamDecoder()
    decoder.feed(encode(sample(seq=0))[:20])
    assert decoder.stats.truncated == 0
    decoder.flush()
    assert decoder.stats.truncated == 1


def test_unknown_type_with_the_largest_payload_is_skipped_whole() -> None:
    stream = _raw(0x7E, bytes(range(MAX_PAYLOAD))) + encode(sample(seq=0))
    frames, stats = decode_all(stream)
    assert [type(f) for f in frames] == [Sample]
    assert (stats.unknown_type, stats.bad_length) == (1, 0)


@pytest.mark.parametrize('model', ['BOX', 'X', 'a b'])
def test_hello_model_keeps_its_last_characters(model: str) -> None:
    (back,), _ = decode_all(encode(_frame(Hello, model=model)))
    assert back.model == model  # type: ignore[union-attr]


@pytest.mark.parametrize('cut', [2, 7])
def test_a_header_cut_by_the_next_sync_at_either_end_of_the_header_is_truncated(cut: int) -> None:
    # The next frame's sync right after this one's (a doubled sync), or in the header's last
    # two bytes: the candidate was cut short, whatever its first bytes say.
    good = encode(sample(seq=0))
    stream = encode(sample(seq=9))[:cut] + good
    frames, stats = decode_all(stream)
    assert [f.seq for f in frames] == [0]
    assert (stats.truncated, stats.bad_version, stats.bad_length) == (1, 0, 0)


# ---------------------------------------------------------------------------- protocol v2
@pytest.mark.parametrize(
    ('payload', 'mode', 'value', 'ramp'),
    [
        (struct.pack('<Bff', 9, 1.0, 1.0), 9, 1.0, 1.0),  # unknown mode: the device NACKs BAD_MODE
        (struct.pack('<Bff', 1, math.nan, 1.0), 1, math.nan, 1.0),  # NaN: NACK BAD_VALUE
        (struct.pack('<Bff', 0, math.inf, math.nan), 0, math.inf, math.nan),  # STOP acts anyway
    ],
)
def test_v2_motor_frames_decode_as_sent_for_the_device_to_answer(
    payload: bytes, mode: int, value: float, ramp: float
) -> None:
    (frame,), stats = decode_all(raw_frame(0x81, payload, seq=4))
    assert isinstance(frame, MotorCommand)
    assert int(frame.mode) == mode
    assert frame.seq == 4
    for got, want in ((frame.value, value), (frame.ramp_rate, ramp)):
        assert got == want or (math.isnan(got) and math.isnan(want))
    assert stats.rejected == 0


def test_v2_tare_of_zero_samples_decodes_for_the_device_to_refuse() -> None:
    (frame,), _ = decode_all(raw_frame(0x82, struct.pack('<H', 0)))
    assert frame == Tare(0)


def test_v1_frames_decode_and_a_v1_hello_has_no_reset_reason() -> None:
    hello = _frame(Hello, reset_reason=ResetReason.WATCHDOG | ResetReason.EXTERNAL)
    v1, v2 = encode(hello, version=1), encode(hello)
    assert (len(v1), len(v2), v1[2], v2[2]) == (44, 45, 1, 2)
    (back1, back2), stats = decode_all(v1 + v2)
    assert back1.reset_reason == ResetReason(0)  # type: ignore[union-attr]
    assert back2 == hello
    assert stats.rejected == 0
    assert decode_all(encode(Heartbeat(3), version=1))[0] == [Heartbeat(3)]
    with pytest.raises(ProtocolError, match='version=3'):
        encode(Heartbeat(3), version=3)
