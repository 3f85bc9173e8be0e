"""The firmware's C codec (firmware/src/proto.c, compiled for the host) against the Python codec.

Golden bytes: every device frame the firmware sends (HELLO with its v2 reset reason, SAMPLE, ACK,
NACK with every reason, BAD_VALUE included) must be byte-identical to
``flapwing_rig.protocol.encode`` of the same fields. Decoding: a host byte
stream with valid commands, garbage, flipped bits, cut frames, bad versions/lengths/payloads and
unknown types must give the same accepted commands and the same per-reason reject counts in C
(fed one byte at a time, as the UART interrupt delivers them) as ``StreamDecoder`` fed the same
way. The C program is built by ``make -C firmware codec-host`` (incremental) with ``cc``.
"""

from __future__ import annotations

import subprocess
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest

from flapwing_rig.protocol import (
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
    RejectReason,
    ResetReason,
    Sample,
    Status,
    StreamDecoder,
    Tare,
    crc16_ccitt,
    encode,
)

REPO = Path(__file__).resolve().parents[3]
FIRMWARE = REPO / 'firmware'


class CodecHost:
    """The host build of the firmware codec, one request line -> one or more reply lines."""

    def __init__(self, exe: Path) -> None:
        self.proc = subprocess.Popen(
            [str(exe)], stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True
        )

    def ask(self, line: str) -> str:
        assert self.proc.stdin is not None
        assert self.proc.stdout is not None
        self.proc.stdin.write(line + '\n')
        self.proc.stdin.flush()
        return self.proc.stdout.readline().strip()

    def decode(self, data: bytes) -> tuple[list[list[str]], list[int]]:
        assert self.proc.stdin is not None
        assert self.proc.stdout is not None
        self.proc.stdin.write('decode ' + data.hex() + '\n')
        self.proc.stdin.flush()
        commands = []
        while True:
            words = self.proc.stdout.readline().split()
            if words[0] == 'stats':
                return commands, [int(w) for w in words[1:]]
            commands.append(words[1:])

    def close(self) -> None:
        assert self.proc.stdin is not None
        self.proc.stdin.close()
        self.proc.wait(timeout=5)


@pytest.fixture(scope='module')
def codec() -> Iterator[CodecHost]:
    build = subprocess.run(
        ['make', '-s', '-C', str(FIRMWARE), 'codec-host'], capture_output=True, text=True
    )
    assert build.returncode == 0, build.stdout + build.stderr
    host = CodecHost(FIRMWARE / 'build' / 'codec_host')
    try:
        yield host
    finally:
        host.close()


def _random_device_frames(rng: np.random.Generator, n: int) -> list[tuple[Frame, int, str]]:
    out: list[tuple[Frame, int, str]] = []
    for _ in range(n):
        seq = int(rng.integers(0, 65536))
        kind = int(rng.integers(0, 4))
        if kind == 0:
            s = Sample(
                int(rng.integers(0, 2**32)),
                int(rng.integers(-(2**31), 2**31)),
                int(rng.integers(-(2**31), 2**31)),
                int(rng.integers(-(2**15), 2**15)),
                int(rng.integers(0, 2**16)),
                int(rng.integers(0, 2**32)),
                int(rng.integers(-(2**15), 2**15)),
                int(rng.integers(-(2**15), 2**15)),
                Status(int(rng.integers(0, 2**16))),
            )
            line = (f'sample {seq} {s.device_time_us} {s.load_x_counts} {s.load_z_counts} '
                    f'{s.flap_counts} {s.tach_count} {s.tach_period_us} {s.motor_voltage_mv} '
                    f'{s.motor_current_ma} {int(s.status)}')  # fmt: skip
            out.append((s, seq, line))
        elif kind == 1:
            fw = tuple(int(v) for v in rng.integers(0, 256, 3))
            model = ''.join(chr(c) for c in rng.integers(33, 127, int(rng.integers(1, 17))))
            ints = [int(rng.integers(0, hi)) for hi in (2**32, 2**16, 2**16, 2**32, 256, 16)]
            reset = ResetReason(int(rng.integers(0, 32)))
            h = Hello(2, fw, ints[0], ints[1], ints[2], ints[3], ints[4], Capability(ints[5]),
                      model, reset_reason=reset)  # fmt: skip
            line = (f'hello {seq} {fw[0]} {fw[1]} {fw[2]} {h.device_id} {h.sample_rate_hz} '
                    f'{h.watchdog_ms} {h.load_full_scale_counts} {h.tach_pulses_per_rev} '
                    f'{int(h.capabilities)} {model} {int(reset)}')  # fmt: skip
            out.append((h, seq, line))
        elif kind == 2:
            a = Ack(int(rng.integers(0, 256)), int(rng.integers(0, 65536)))
            out.append((a, seq, f'ack {seq} {a.acked_type} {a.acked_seq}'))
        else:
            reason = NackReason(int(rng.integers(1, 7)))  # BAD_VALUE (6) included
            k = Nack(int(rng.integers(0, 256)), int(rng.integers(0, 65536)), reason)
            out.append((k, seq, f'nack {seq} {k.nacked_type} {k.nacked_seq} {int(reason)}'))
    return out


def test_crc_check_value(codec: CodecHost) -> None:
    assert int(codec.ask('crc ' + b'123456789'.hex())) == 0x29B1
    data = bytes(range(256)) * 3
    assert int(codec.ask('crc ' + data.hex())) == crc16_ccitt(data)


def test_worked_example_sample_is_byte_identical(codec: CodecHost) -> None:
    # docs/rig-protocol.md section 9
    doc = bytes.fromhex(
        'a55a0202 2a001a00 e8030000 e02e0000 ccdeffff 2800 0700 400d0300 7017 dc05 0100 bb1a'
    )
    assert codec.ask('sample 42 1000 12000 -8500 40 7 200000 6000 1500 1') == doc.hex()


def test_device_frames_are_byte_identical_to_the_python_encoder(codec: CodecHost) -> None:
    rng = np.random.default_rng(16)
    frames = _random_device_frames(rng, 400)
    # the firmware's own HELLO, as main.c fills it
    hello = Hello(2, (1, 1, 0), 0x2560, 2000, 200, 8388607, 1, Capability(15), 'flapwing-avr',
                  reset_reason=ResetReason.WATCHDOG)  # fmt: skip
    frames.append((hello, 0, 'hello 0 1 1 0 9568 2000 200 8388607 1 15 flapwing-avr 8'))
    mismatches = [
        (line, encode(frame, seq=seq).hex(), got)
        for frame, seq, line in frames
        if (got := codec.ask(line)) != encode(frame, seq=seq).hex()
    ]
    assert not mismatches, mismatches[:3]
    kinds = {type(f).__name__ for f, _, _ in frames}
    assert kinds == {'Sample', 'Hello', 'Ack', 'Nack'}
    reasons = {f.reason for f, _, _ in frames if isinstance(f, Nack)}
    assert NackReason.BAD_VALUE in reasons


def _host_stream(rng: np.random.Generator, n: int) -> bytes:
    """Valid host commands interleaved with every kind of damage the decoder must survive."""
    out = bytearray()
    seq = 0
    for _ in range(n):
        kind = int(rng.integers(0, 5))
        version = 1 if rng.random() < 0.2 else 2  # v1 host frames decode too
        if kind == 4:  # a device frame (validated and counted, not passed on): v1 or v2 HELLO
            hello = Hello(2, (1, 1, 0), 1, 2000, 200, 1, 1, Capability(15), 'x',
                          reset_reason=ResetReason.POWER_ON)  # fmt: skip
            out += encode(hello, seq=seq, version=version)
            seq = (seq + 1) % 65536
            continue
        if kind == 0:
            mode = MotorMode(int(rng.integers(0, 3)))
            frame: Frame = MotorCommand(mode, float(rng.uniform(0, 12)), float(rng.uniform(0, 50)))
        elif kind == 1:
            frame = Tare(int(rng.integers(1, 65536)))
        elif kind == 2:
            frame = Heartbeat(int(rng.integers(0, 2**32)))
        else:
            frame = GetVersion()
        buf = bytearray(encode(frame, seq=seq, version=version))
        seq = (seq + 1) % 65536
        damage = int(rng.integers(0, 10))
        if damage == 0:  # one flipped bit
            pos = int(rng.integers(len(buf)))
            buf[pos] ^= 1 << int(rng.integers(8))
        elif damage == 1:  # cut short
            del buf[int(rng.integers(1, len(buf))) :]
        elif damage == 2:  # garbage before, sometimes with a false sync
            junk = bytes(rng.integers(0, 256, int(rng.integers(1, 9)), dtype=np.uint8))
            out += (b'\xa5\x5a' if rng.random() < 0.5 else b'') + junk
        elif damage == 3:  # bad version / length, CRC fixed up so only that rule applies
            field = int(rng.integers(0, 2))
            if field == 0:
                buf[2] = int(rng.choice([0, int(rng.integers(3, 256))]))
            else:
                buf[6] = int(rng.integers(0, 256))
            crc = crc16_ccitt(bytes(buf[2:-2]))
            buf[-2:] = crc.to_bytes(2, 'little')
        elif damage == 4:  # CRC-valid: fields for the device to refuse (v2), bad payload, unknown
            if rng.random() < 0.25:  # a NACK of reason 0: bad payload
                nack = bytearray(b'\xa5\x5a\x02\x04') + seq.to_bytes(2, 'little') + b'\x04\x00'
                nack += b'\x81\x01\x00\x00'
                buf = nack + crc16_ccitt(bytes(nack[2:])).to_bytes(2, 'little') + buf
            elif rng.random() < 0.5:
                bad = bytearray(encode(MotorCommand(MotorMode.VOLTAGE, 1.0, 1.0), seq=seq))
                choice = int(rng.integers(0, 3))
                if choice == 0:
                    bad[8] = 3  # mode
                elif choice == 1:
                    bad[9:13] = b'\x00\x00\xc0\x7f'  # NaN value
                else:
                    bad = bytearray(b'\xa5\x5a\x01\x82') + seq.to_bytes(2, 'little') + b'\x02\x00'
                    bad += b'\x00\x00'  # TARE of 0 samples
                body = bad[2:-2] if choice != 2 else bad[2:]
                crc = crc16_ccitt(bytes(body))
                buf = (bad[:-2] if choice != 2 else bad) + crc.to_bytes(2, 'little') + buf
            else:
                unk = bytearray(b'\xa5\x5a\x01\x90') + seq.to_bytes(2, 'little') + b'\x03\x00abc'
                buf = unk + crc16_ccitt(bytes(unk[2:])).to_bytes(2, 'little') + buf
        out += buf
    return bytes(out)


def test_decoder_agrees_with_the_python_decoder_on_a_damaged_stream(codec: CodecHost) -> None:
    rng = np.random.default_rng(7)
    data = _host_stream(rng, 1500)
    commands, stats = codec.decode(data)
    py = StreamDecoder()
    frames: list[Frame] = []
    for b in data:
        frames += py.feed(bytes([b]))
    st = py.stats
    expected = [getattr(st, r.value) for r in RejectReason]
    assert stats[:6] == expected, (stats[:6], expected)
    for reason in RejectReason:  # the stream exercised every rule
        assert getattr(st, reason.value) > 0, reason
    assert stats[6] == st.frames
    assert stats[7:10] == [st.bytes_in, st.bytes_accepted, st.bytes_skipped]
    assert stats[10] == st.bytes_pending
    host = [f for f in frames if isinstance(f, MotorCommand | Tare | Heartbeat | GetVersion)]
    assert len(commands) == len(host) > 500
    # v2: commands the device must answer with a NACK reach it (mode 3, NaN, TARE 0)
    assert any(isinstance(f, MotorCommand) and int(f.mode) == 3 for f in host)
    assert any(isinstance(f, MotorCommand) and np.isnan(f.value) for f in host)
    assert any(isinstance(f, Tare) and f.samples == 0 for f in host)
    for words, frame in zip(commands, host, strict=True):
        ftype, seq, mode, value, ramp, samples, token = words
        assert int(seq) == frame.seq
        if isinstance(frame, MotorCommand):
            assert int(ftype) == 0x81
            assert int(mode) == int(frame.mode)
            for got, want in ((value, frame.value), (ramp, frame.ramp_rate)):
                g, w = np.float32(float(got)), np.float32(want)
                assert g == w or (np.isnan(g) and np.isnan(w))
        elif isinstance(frame, Tare):
            assert int(ftype) == 0x82
            assert int(samples) == frame.samples
        elif isinstance(frame, Heartbeat):
            assert int(ftype) == 0x83
            assert int(token) == frame.token
        else:
            assert int(ftype) == 0x84


def test_decoder_never_locks_up_on_random_bytes(codec: CodecHost) -> None:
    rng = np.random.default_rng(3)
    junk = bytes(rng.integers(0, 256, 20000, dtype=np.uint8)) + b'\xa5\x5a' * 50
    good = encode(Heartbeat(0xDEADBEEF), seq=5)
    commands, stats = codec.decode(junk + good)
    assert commands[-1][:2] == ['131', '5']
    assert commands[-1][-1] == str(0xDEADBEEF)
    assert stats[7] == len(junk) + len(good)
    assert stats[8] + stats[9] + stats[10] == stats[7]  # bytes in = accepted + skipped + pending
