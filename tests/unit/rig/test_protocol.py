"""The rig wire codec: CRC, frame layouts, round trips, and a decoder that never raises."""

from __future__ import annotations

import binascii
import math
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
    Sample,
    Status,
    StreamDecoder,
    Tare,
    crc16_ccitt,
    decode_all,
    encode,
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
        (FrameType.HELLO, 34),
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
                'a5 5a 01 02 2a 00 1a 00 e8 03 00 00 e0 2e 00 00 cc de ff ff 28 00 07 00 40 0d 03'
                ' 00 70 17 dc 05 01 00 71 f1'
            ),
        ),
        (
            MotorCommand(MotorMode.VOLTAGE, 6.0, 5.0, seq=7),
            'a5 5a 01 81 07 00 09 00 01 00 00 c0 40 00 00 a0 40 2e 6d',
        ),
        (Heartbeat(0, seq=8), 'a5 5a 01 83 08 00 04 00 00 00 00 00 f1 04'),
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
        (raw_frame(0x02, bytes(26), version=2), RejectReason.BAD_VERSION, 0),
        (raw_frame(0x02, bytes(25)), RejectReason.BAD_LENGTH, 0),  # wrong size for SAMPLE
        (SYNC + struct.pack('<BBHH', 1, 0x55, 0, 200) + bytes(100), RejectReason.BAD_LENGTH, 0),
        (raw_frame(0x55, b'future'), RejectReason.UNKNOWN_TYPE, 0),
        (raw_frame(0x81, struct.pack('<Bff', 9, 1.0, 1.0)), RejectReason.BAD_PAYLOAD, 0),
        (raw_frame(0x81, struct.pack('<Bff', 1, math.nan, 1.0)), RejectReason.BAD_PAYLOAD, 0),
        (raw_frame(0x82, struct.pack('<H', 0)), RejectReason.BAD_PAYLOAD, 0),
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
    rng = np.random.default_rng(20120472)  # fixed seed: the same 100,000 streams every run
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
