"""Seeded fuzz campaign against a rig device behind a pseudo-terminal (issue 31); ROS-free.

A :class:`Campaign` opens the device's pty like a host (raw ``os.open``, no pyserial) and runs
*phases*: per input kind (``garbage`` random bytes, ``heartbeats`` valid HEARTBEAT frames only,
``fuzz`` malformed frames of every kind: bit flips, cut and oversized frames, wrong lengths,
unknown types, bad versions, CRC-valid MOTOR / TARE frames with NaN, inf, out-of-range values or
an unknown mode, STOPs with NaN in their ignored fields) at an input rate [bytes/s], with a valid
HEARTBEAT every 20 ms unless the phase stops feeding the watchdog. It measures what the device
sent back: SAMPLE rate, longest gap between SAMPLEs, resets (a HELLO of sequence number 0),
answers to every MOTOR / TARE the device's decoder accepted (the same bytes through
:class:`~flapwing_rig.protocol.StreamDecoder`, the decoding rules both implementations share),
spurious motor starts (MOTOR_ENABLED without an accepted start command), and the time from the
last frame that feeds the watchdog to the motor stop.

Targets: ``emulated_mcu`` (the firmware ELF on simavr; rates, gaps and watchdog times come from
the harness, in simulated time, which is the chip's real time) and ``virtual_rig`` (the Python
device; measured at the host in wall time: arrival gaps include the bridge's 4 ms batches).
``benchmarks/link_fuzz.py`` prints the table; ``tests/e2e/test_link_fuzz.py`` runs a short
campaign and asserts the issue's targets.
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import struct
import subprocess
import sys
import tempfile
import threading
import time
import uuid
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Final

import numpy as np

from flapwing_rig.protocol import (
    PROTOCOL_VERSION,
    SYNC,
    Ack,
    GetVersion,
    Heartbeat,
    Hello,
    MotorCommand,
    MotorMode,
    Nack,
    Sample,
    Status,
    StreamDecoder,
    Tare,
    crc16_ccitt,
    encode,
)

__all__ = [
    'INPUT_KINDS',
    'Campaign',
    'EmulatedTarget',
    'PhaseResult',
    'Target',
    'VirtualTarget',
    'fuzz_inputs',
    'raw_frame',
]

INPUT_KINDS: Final = ('garbage', 'heartbeats', 'fuzz')
HEARTBEAT_S: Final = 0.020  # a valid HEARTBEAT this often (the 20 ms)
_WRITE_STEP_S: Final = 0.001


def raw_frame(ftype: int, payload: bytes, seq: int, *, version: int = PROTOCOL_VERSION) -> bytes:
    """A CRC-valid frame with any header and payload (the encoder refuses invalid fields)."""
    body = struct.pack('<BBHH', version, ftype, seq & 0xFFFF, len(payload)) + payload
    return SYNC + body + struct.pack('<H', crc16_ccitt(body))


def _motor_payload(mode: int, value: float, ramp: float) -> bytes:
    return struct.pack('<Bff', mode, value, ramp)


@dataclass
class _Stream:
    """Host bytes of one phase, and the MOTOR / TARE sequence numbers among them."""

    data: bytearray = field(default_factory=bytearray)
    inputs: int = 0


def fuzz_inputs(rng: np.random.Generator, kind: str, n_bytes: int, seq0: int) -> tuple[bytes, int]:
    """``n_bytes`` (about) of host input of ``kind``; returns the bytes and the inputs in them.

    Sequence numbers start at ``seq0`` (wrapping). ``fuzz`` never holds a CRC-valid accepted
    MOTOR command that would start the motor: every valid-looking start is out of range, NaN,
    inf or of an unknown mode, so a motor start is spurious by construction.
    """
    out = bytearray()
    inputs = 0
    seq = seq0
    nan, inf = float('nan'), float('inf')
    while len(out) < n_bytes:
        seq = (seq + 1) & 0xFFFF
        inputs += 1
        if kind == 'garbage':
            out += rng.integers(0, 256, int(rng.integers(1, 64)), dtype=np.uint8).tobytes()
            continue
        if kind == 'heartbeats':
            out += encode(Heartbeat(seq), seq=seq)
            continue
        k = int(rng.integers(0, 14))
        if k == 0:  # random bytes
            out += rng.integers(0, 256, int(rng.integers(1, 40)), dtype=np.uint8).tobytes()
        elif k == 1:  # a valid frame with one bit flipped
            buf = bytearray(encode(Heartbeat(seq), seq=seq))
            buf[int(rng.integers(len(buf)))] ^= 1 << int(rng.integers(8))
            out += buf
        elif k == 2:  # cut short
            buf = bytearray(encode(Tare(5), seq=seq))
            out += buf[: int(rng.integers(1, len(buf)))]
        elif k == 3:  # oversized length
            out += SYNC + struct.pack('<BBHH', PROTOCOL_VERSION, 0x81, seq, 200) + bytes(20)
        elif k == 4:  # wrong length for its type, CRC-valid
            out += raw_frame(0x83, bytes(int(rng.integers(5, 12))), seq)
        elif k == 5:  # unknown type, CRC-valid
            out += raw_frame(int(rng.integers(0x85, 0xFF)), bytes(4), seq)
        elif k == 6:  # bad version, CRC-valid
            out += raw_frame(0x83, bytes(4), seq, version=int(rng.integers(3, 256)))
        elif k == 7:  # NaN / inf value in a start command
            v = [nan, inf, -inf][int(rng.integers(3))]
            mode = int(rng.integers(1, 3))
            pl = (
                _motor_payload(mode, v, 5.0)
                if rng.random() < 0.5
                else _motor_payload(mode, 3.0, v)
            )
            out += raw_frame(0x81, pl, seq)
        elif k == 8:  # out of range
            v = float(rng.choice([-1.0, 12.5, 50.0, 1e30]))
            out += raw_frame(0x81, _motor_payload(int(rng.integers(1, 3)), v, 5.0), seq)
        elif k == 9:  # ramp out of range
            ramp = float(rng.choice([0.0, -3.0, 1000.0]))
            out += raw_frame(0x81, _motor_payload(1, 3.0, ramp), seq)
        elif k == 10:  # unknown mode
            out += raw_frame(0x81, _motor_payload(int(rng.integers(3, 256)), 3.0, 5.0), seq)
        elif k == 11:  # STOP with NaN / inf in its ignored fields
            out += raw_frame(0x81, _motor_payload(0, nan, inf), seq)
        elif k == 12:  # TARE of 0 samples (out of range) or a real one (ACK or BUSY)
            n = 0 if rng.random() < 0.5 else int(rng.integers(1, 20))
            out += raw_frame(0x82, struct.pack('<H', n), seq)
        else:  # a CRC-valid HEARTBEAT inside the noise
            out += encode(Heartbeat(seq), seq=seq)
    return bytes(out), inputs


# ------------------------------------------------------------------ the host end of the link
class _Link:
    """The pty, opened raw: a reader thread decodes and time-stamps every frame."""

    def __init__(self, path: Path) -> None:
        self.fd = os.open(str(path), os.O_RDWR | os.O_NOCTTY | os.O_NONBLOCK)
        import termios
        import tty

        with contextlib.suppress(termios.error):
            tty.setraw(self.fd)
        self.decoder = StreamDecoder()
        self.frames: list[tuple[float, Any]] = []
        self.lock = threading.Lock()
        self._stop = threading.Event()
        self._pending = bytearray()
        self.recording: bytearray | None = None  # bytes written, while a phase records them
        self.thread = threading.Thread(target=self._read, name='link_fuzz-reader', daemon=True)
        self.thread.start()

    def _read(self) -> None:
        import select

        while not self._stop.is_set():
            r, _, _ = select.select([self.fd], [], [], 0.01)
            if not r:
                continue
            try:
                data = os.read(self.fd, 65536)
            except BlockingIOError:
                continue
            except OSError:
                return
            t = time.monotonic()
            frames = self.decoder.feed(data)
            with self.lock:
                self.frames.extend((t, f) for f in frames)

    def write(self, data: bytes) -> None:
        """Queue bytes and write what the pty takes now (never blocks)."""
        if self.recording is not None:
            self.recording += data
        self._pending += data
        self.flush()

    def flush(self) -> None:
        while self._pending:
            try:
                n = os.write(self.fd, self._pending)
            except BlockingIOError:
                return
            del self._pending[:n]

    def frames_since(self, index: int) -> list[tuple[float, Any]]:
        with self.lock:
            return self.frames[index:]

    def count(self) -> int:
        with self.lock:
            return len(self.frames)

    def close(self) -> None:
        self._stop.set()
        self.thread.join(timeout=2.0)
        os.close(self.fd)


# ------------------------------------------------------------------ targets
class Target:
    """A device process behind a pty."""

    name = 'target'

    def __init__(self, workdir: Path) -> None:
        self.workdir = workdir
        self.link = workdir / f'{self.name}-{uuid.uuid4().hex[:6]}'
        self.proc: subprocess.Popen[str] | None = None

    def command(self) -> list[str]:
        """The command line that starts the device."""
        raise NotImplementedError

    def start(self, timeout_s: float = 60.0) -> None:
        """Start it and wait for its pty link."""
        err = (self.workdir / f'{self.name}.err').open('w')
        self.proc = subprocess.Popen(self.command(), stdout=subprocess.PIPE, stderr=err, text=True)
        assert self.proc.stdout is not None
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline and not self.link.exists():
            if self.proc.poll() is not None:
                msg = f'{self.name} exited: {(self.workdir / f"{self.name}.err").read_text()}'
                raise RuntimeError(msg)
            time.sleep(0.05)

    def harness_stats(self) -> dict[str, Any] | None:
        """The newest harness stats event (emulated chip only)."""
        return None

    def motor_events(self) -> list[dict[str, Any]]:
        """motor_on / motor_off events at the driver (emulated chip only)."""
        return []

    def stop(self) -> None:
        """Terminate the device process."""
        if self.proc is None:
            return
        if self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(timeout=10.0)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(timeout=5.0)


class VirtualTarget(Target):
    """``virtual_rig`` (the Python device) in serve mode."""

    name = 'virtual_rig'

    def command(self) -> list[str]:  # noqa: D102
        return [sys.executable, '-m', 'flapwing_rig.tools.virtual_rig', '--link', str(self.link),
                '--noise-scale', '0']  # fmt: skip


class EmulatedTarget(Target):
    """``emulated_mcu`` (the firmware ELF on simavr) with its harness events."""

    name = 'emulated_mcu'

    def __init__(
        self,
        workdir: Path,
        firmware_dir: Path | None = None,
        realtime_priority: int = 20,
        extra_args: tuple[str, ...] = (),
    ) -> None:
        super().__init__(workdir)
        self.extra_args = extra_args  # more emulated_mcu options (e.g. --fixed-inputs)
        # SCHED_FIFO where allowed (emulated_mcu --realtime-priority): the chip keeps real time
        # on a loaded machine, so the host's input rate is the rate the chip sees
        self.realtime_priority = realtime_priority
        self.events = workdir / f'{self.name}-{self.link.name}.jsonl'
        self.firmware_dir = firmware_dir
        self._offset = 0
        self._stats: dict[str, Any] | None = None
        self._motor: list[dict[str, Any]] = []
        self._partial = ''

    def command(self) -> list[str]:  # noqa: D102
        cmd = [sys.executable, '-m', 'flapwing_rig.tools.emulated_mcu',
               '--link', str(self.link), '--events', str(self.events),
               '--stats-every', '0.1', '--noise-scale', '0',
               '--realtime-priority', str(self.realtime_priority)]  # fmt: skip
        if self.firmware_dir is not None:
            cmd += ['--firmware-dir', str(self.firmware_dir)]
        return cmd + list(self.extra_args)

    def _poll_events(self) -> None:
        if not self.events.exists():
            return
        with self.events.open() as fh:
            fh.seek(self._offset)
            text = fh.read()
            self._offset = fh.tell()
        text = self._partial + text
        lines = text.split('\n')
        self._partial = lines.pop()
        for line in lines:
            if not line.strip():
                continue
            ev = json.loads(line)
            if ev.get('event') == 'stats':
                self._stats = ev
            elif ev.get('event') in ('motor_on', 'motor_off'):
                self._motor.append(ev)

    def harness_stats(self) -> dict[str, Any] | None:  # noqa: D102
        self._poll_events()
        return self._stats

    def motor_events(self) -> list[dict[str, Any]]:  # noqa: D102
        self._poll_events()
        return list(self._motor)


# ------------------------------------------------------------------ results
@dataclass(frozen=True)
class PhaseResult:
    """What one phase measured.

    Attributes:
        target: ``emulated_mcu`` or ``virtual_rig``.
        phase: Phase name (``<kind>@<rate>`` or a watchdog phase).
        kind: Input kind.
        rate_bps: Input rate [bytes/s].
        inputs: Inputs sent (frames or garbage chunks, heartbeats not included).
        bytes_sent: Host bytes sent, heartbeats included.
        duration_s: Phase length [s] (wall).
        sample_rate_hz: SAMPLE frames per second (emulated: simulated time at the harness;
            virtual: arrival at the host, wall time).
        max_gap_ms: Longest interval between two SAMPLE frames [ms] (same clocks).
        resets: Device resets seen (HELLO of sequence number 0).
        clock_ratio: Device clock (``device_time_us``) per real second (emulated only; NaN
            otherwise).
        commands: MOTOR / TARE frames the device's decoder accepts from these bytes.
        answered: Of those, answered with ACK or NACK (by sequence number).
        nack_reasons: NACK reasons seen, name -> count.
        spurious_starts: SAMPLEs with MOTOR_ENABLED while no start command was accepted (plus
            the harness's motor_on events, emulated).
        watchdog_ms: Last watchdog-feeding frame to motor off [ms] (watchdog phases), else NaN.
        trips: WATCHDOG_TRIPPED stops seen (phases that keep the watchdog fed expect 0).
        host_silent_ms: Longest interval between two heartbeats this host wrote [ms] (a loaded
            PC can stall the campaign itself past the 200 ms watchdog).
        false_trips: Watchdog trips although a frame that feeds it had arrived within the
            watchdog period: on the emulated chip from the harness (the time since the last such
            frame at the driver's stop, < 200 ms), on the virtual rig ``trips`` when neither this
            host went silent for 190 ms nor the rig's SAMPLEs for 150 ms (its own thread starved).
        rx_dropped: Host bytes lost before the decoder (the firmware's ring and UART overruns,
            and the harness's 8 KiB link buffer), emulated only.
    """

    target: str
    phase: str
    kind: str
    rate_bps: float
    inputs: int
    bytes_sent: int
    duration_s: float
    sample_rate_hz: float
    max_gap_ms: float
    resets: int
    clock_ratio: float
    commands: int
    answered: int
    nack_reasons: dict[str, int]
    spurious_starts: int
    watchdog_ms: float
    trips: int
    rx_dropped: int
    host_silent_ms: float = 0.0
    false_trips: int = 0

    @property
    def coverage(self) -> float:
        """Fraction of MOTOR / TARE frames answered (1.0 when there were none)."""
        return self.answered / self.commands if self.commands else 1.0


# ------------------------------------------------------------------ the campaign
class Campaign:
    """Phases against one target; see the module docstring.

    Args:
        target: A started target.
        seed: Seed of the inputs.
        progress: Called with a line per finished phase.
    """

    def __init__(
        self, target: Target, seed: int = 0, progress: Callable[[str], None] | None = None
    ) -> None:
        self.target = target
        self.rng = np.random.default_rng(seed)
        self.link = _Link(target.link)
        self.seq = 0
        self.progress = progress or (lambda line: None)
        self.results: list[PhaseResult] = []
        self.host_silent_s = 0.0  # longest gap between heartbeats written in the last _pump

    def close(self) -> None:
        """Close the link."""
        self.link.close()

    # -------------------------------------------------------------- helpers
    def _next(self) -> int:
        self.seq = (self.seq + 1) & 0xFFFF
        return self.seq

    def send(self, frame: Any) -> None:
        """Send one frame with the next sequence number."""
        self.link.write(encode(frame, seq=self._next()))

    def _wait(self, predicate: Callable[[], bool], timeout_s: float) -> bool:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            self.link.flush()
            if predicate():
                return True
            time.sleep(0.005)
        return predicate()

    def _samples_after(self, index: int) -> list[tuple[float, Sample]]:
        return [(t, f) for t, f in self.link.frames_since(index) if isinstance(f, Sample)]

    def start_stream(self, timeout_s: float = 30.0) -> None:
        """GET_VERSION until the SAMPLE stream flows; STOP the motor."""
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            n = self.link.count()
            self.send(GetVersion())
            if self._wait(lambda n=n: len(self._samples_after(n)) > 20, 1.0):  # type: ignore[misc]
                break
        else:
            msg = f'{self.target.name}: no SAMPLE stream within {timeout_s} s'
            raise RuntimeError(msg)
        self.send(MotorCommand(MotorMode.STOP))
        self._idle(0.3)

    def _idle(self, seconds: float) -> None:
        """Heartbeats only, for ``seconds``."""
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            self.send(Heartbeat(0))
            self._wait(lambda: False, min(HEARTBEAT_S, max(0.0, end - time.monotonic())))

    def _pump(
        self, data: bytes, rate_bps: float, seconds: float, heartbeats: bool,
        extra: Callable[[float], bytes | None] | None = None,
        until: Callable[[], bool] | None = None,
    ) -> tuple[int, int]:  # fmt: skip
        """Write ``data`` at ``rate_bps`` for ``seconds`` (+ a HEARTBEAT every 20 ms).

        Returns (bytes written, index into ``data`` reached). ``extra(t)`` may return a frame
        to write at phase time t; ``until()`` ends the phase early.
        """
        t0 = time.monotonic()
        sent = pos = 0
        next_hb = 0.0
        hb = b''
        last_hb: float | None = None
        self.host_silent_s = 0.0
        while True:
            t = time.monotonic() - t0
            if t >= seconds or (until is not None and until()):
                break
            due = int(rate_bps * t) - pos
            if due > 0 and pos < len(data):
                chunk = data[pos : pos + due]
                self.link.write(chunk)
                pos += len(chunk)
                sent += len(chunk)
            if heartbeats and t >= next_hb:
                hb = encode(Heartbeat(0), seq=self._next())
                self.link.write(hb)
                sent += len(hb)
                now = time.monotonic()
                if last_hb is not None:
                    self.host_silent_s = max(self.host_silent_s, now - last_hb)
                last_hb = now
                next_hb = max(next_hb + HEARTBEAT_S, t)
            if extra is not None:
                more = extra(t)
                if more:
                    self.link.write(more)
                    sent += len(more)
            self.link.flush()
            time.sleep(_WRITE_STEP_S)
        return sent, pos

    def _harness(self) -> dict[str, Any] | None:
        return self.target.harness_stats()

    def _harness_after(self, t_s: float, timeout_s: float = 10.0) -> dict[str, Any] | None:
        """The first harness stats event at or after simulated time ``t_s``."""
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            st = self._harness()
            if st is None:
                return None
            if st['t_s'] >= t_s:
                return st
            time.sleep(0.02)
        return self._harness()

    # -------------------------------------------------------------- phases
    def rate_phase(self, kind: str, rate_bps: float, seconds: float) -> PhaseResult:
        """``kind`` input at ``rate_bps`` with heartbeats, motor stopped."""
        data, inputs = fuzz_inputs(self.rng, kind, int(rate_bps * seconds) + 64, self.seq)
        self.seq = (self.seq + inputs + 1) & 0xFFFF
        # the phase's own sequence numbers must not collide with the heartbeats': a fresh range
        start_hs = self._harness()
        n0 = self.link.count()
        motor0 = len(self.target.motor_events())
        t_start = time.monotonic()
        # record what is written, in order, for the reference decoder
        written = self.link.recording = bytearray()
        try:
            sent, _ = self._pump(data, rate_bps, seconds, heartbeats=True)
        finally:
            self.link.recording = None
        duration = time.monotonic() - t_start
        self._idle(0.4)  # let the replies come in (and the device drain its input)
        end_hs = self._harness_after(start_hs['t_s'] + 0.0) if start_hs else None
        return self._result(
            f'{kind}@{rate_bps / 1000:g}k', kind, rate_bps, inputs, sent, duration, n0,
            bytes(written), start_hs, end_hs, motor0, t_start, t_start + duration,
        )  # fmt: skip

    def _result(
        self, phase: str, kind: str, rate_bps: float, inputs: int, sent: int, duration: float,
        n0: int, written: bytes, start_hs: dict[str, Any] | None, end_hs: dict[str, Any] | None,
        motor0: int, t_a: float, t_b: float, *, watchdog_ms: float = math.nan,
        allow_start: bool = False,
    ) -> PhaseResult:  # fmt: skip
        frames = self.link.frames_since(n0)
        in_phase = [(t, f) for t, f in frames if t_a <= t <= t_b + 0.05]
        samples = [(t, f) for t, f in in_phase if isinstance(f, Sample)]
        resets = sum(1 for _, f in frames if isinstance(f, Hello) and f.seq == 0)
        ref = StreamDecoder()
        accepted = ref.feed(written)
        expect = {f.seq for f in accepted if isinstance(f, MotorCommand | Tare)}
        answered = {f.acked_seq for _, f in frames if isinstance(f, Ack)} | {
            f.nacked_seq for _, f in frames if isinstance(f, Nack)
        }
        reasons: dict[str, int] = {}
        for _, f in frames:
            if isinstance(f, Nack) and f.nacked_seq in expect:
                reasons[f.reason.name] = reasons.get(f.reason.name, 0) + 1
        trips = 0  # a running motor stopped with WATCHDOG_TRIPPED
        prev = Status(0)
        running = Status.MOTOR_ENABLED
        for _, s in samples:
            if (prev & running and not prev & Status.WATCHDOG_TRIPPED
                    and s.status & Status.WATCHDOG_TRIPPED):  # fmt: skip
                trips += 1
            prev = s.status
        spurious = 0
        if not allow_start:
            spurious = sum(1 for _, s in samples if s.status & Status.MOTOR_ENABLED)
            spurious += sum(
                1 for e in self.target.motor_events()[motor0:] if e['event'] == 'motor_on'
            )
        clock = math.nan
        rx_dropped = 0
        if start_hs is not None and end_hs is not None and end_hs['t_s'] > start_hs['t_s']:
            span = end_hs['t_s'] - start_hs['t_s']
            d0, d1 = start_hs['device'], end_hs['device']
            rate = (d1['samples'] - d0['samples']) / span
            gap = max(d1['max_sample_gap_ms'], self._max_gap_between(start_hs, end_hs))
            resets = d1['resets'] - d0['resets']
            clock = d1['clock_ratio']
            fw0, fw1 = start_hs.get('firmware', {}), end_hs.get('firmware', {})
            # the firmware's ring and UART overruns, and what the harness could not pass on
            rx_dropped = (
                sum(
                    int(fw1.get(k, 0)) - int(fw0.get(k, 0))
                    for k in ('rx_overflows', 'rx_overruns')
                )
                + int(end_hs['from_host_dropped'])
                - int(start_hs['from_host_dropped'])
            )
        elif len(samples) > 2:
            times = np.array([t for t, _ in samples])
            rate = (len(samples) - 1) / (times[-1] - times[0])
            gap = float(np.max(np.diff(times))) * 1e3
        else:
            rate, gap = 0.0, math.inf
        silent_ms = self.host_silent_s * 1e3
        offs = [e for e in self.target.motor_events()[motor0:] if e['event'] == 'motor_off']
        if isinstance(self.target, EmulatedTarget):
            # a stop at the driver 5-199 ms after a frame that feeds the watchdog (a commanded
            # STOP stops it within 5 ms of its frame; a watchdog stop comes after >= 200 ms)
            false_trips = sum(1 for e in offs if 5.0 <= e['since_host_frame_ms'] < 199.0)
        else:
            # the virtual rig runs the watchdog on its simulated samples; when its own thread
            # is starved (a SAMPLE gap at this host of >= 150 ms on a loaded machine) it catches
            # up a batch of samples past heartbeats it has not read yet, which trips it
            false_trips = trips if silent_ms < 190.0 and gap < 150.0 else 0
        if math.isfinite(watchdog_ms):
            false_trips = 0  # starved on purpose: the stop is the watchdog doing its job
        result = PhaseResult(
            target=self.target.name, phase=phase, kind=kind, rate_bps=rate_bps, inputs=inputs,
            bytes_sent=sent, duration_s=duration, sample_rate_hz=rate, max_gap_ms=gap,
            resets=resets, clock_ratio=clock, commands=len(expect),
            answered=len(expect & answered), nack_reasons=reasons, spurious_starts=spurious,
            watchdog_ms=watchdog_ms, trips=trips, rx_dropped=rx_dropped,
            host_silent_ms=silent_ms, false_trips=false_trips,
        )  # fmt: skip
        self.results.append(result)
        self.progress(format_row(result))
        return result

    def _max_gap_between(self, a: dict[str, Any], b: dict[str, Any]) -> float:
        return max(
            (ev['device']['max_sample_gap_ms'] for ev in self._stats_log
             if a['t_s'] < ev['t_s'] <= b['t_s']),
            default=0.0,
        )  # fmt: skip

    @property
    def _stats_log(self) -> list[dict[str, Any]]:
        if not isinstance(self.target, EmulatedTarget):
            return []
        out = []
        with contextlib.suppress(OSError), self.target.events.open() as fh:
            for line in fh:
                if '"stats"' in line:
                    with contextlib.suppress(json.JSONDecodeError):
                        out.append(json.loads(line))
        return out

    def watchdog_phase(self, feed: str, rate_bps: float, seconds: float = 1.5) -> PhaseResult:
        """Motor at 3 V, then the watchdog is starved: ``feed`` says what still arrives.

        ``garbage``: random bytes at ``rate_bps``, no heartbeat. ``refused``: out-of-range MOTOR
        frames (NACKed) at 20 Hz, no heartbeat. ``heartbeats+garbage``: garbage at ``rate_bps``
        with a valid HEARTBEAT every 20 ms (no trip expected).
        """
        self.send(MotorCommand(MotorMode.VOLTAGE, 3.0, ramp_rate=100.0))
        self._idle(0.5)
        start_hs = self._harness()
        n0 = self.link.count()
        motor0 = len(self.target.motor_events())
        hb = encode(Heartbeat(0), seq=self._next())
        self.link.write(hb)  # the last frame that feeds the watchdog (garbage / refused)
        last_feed = time.monotonic()
        t_a = last_feed
        inputs = 0
        data = b''
        if feed in ('garbage', 'heartbeats+garbage'):
            data, inputs = fuzz_inputs(self.rng, 'garbage', int(rate_bps * seconds) + 64, 0)
        next_refused = [0.0]
        refused_count = [0]

        def refused(t: float) -> bytes | None:
            if feed != 'refused' or t < next_refused[0]:
                return None
            next_refused[0] += 0.05
            refused_count[0] += 1
            return raw_frame(0x81, _motor_payload(1, 50.0, 5.0), self._next())

        def stopped() -> bool:
            if feed == 'heartbeats+garbage':
                return False
            return any(not f.status & Status.MOTOR_ENABLED for _, f in self._samples_after(n0))

        written = self.link.recording = bytearray()
        try:
            sent, _ = self._pump(
                data, rate_bps, seconds, heartbeats=feed == 'heartbeats+garbage', extra=refused,
                until=stopped,
            )  # fmt: skip
        finally:
            self.link.recording = None
        t_b = time.monotonic()
        inputs += refused_count[0]
        wd = math.nan
        if feed != 'heartbeats+garbage':
            offs = [e for e in self.target.motor_events()[motor0:] if e['event'] == 'motor_off']
            if offs:
                wd = float(offs[0]['since_host_frame_ms'])
            else:
                off = [
                    t for t, f in self._samples_after(n0) if not f.status & Status.MOTOR_ENABLED
                ]
                if off:
                    wd = (off[0] - last_feed) * 1e3
        self.send(MotorCommand(MotorMode.STOP))
        self._idle(0.4)
        end_hs = self._harness_after(start_hs['t_s']) if start_hs else None
        return self._result(
            f'watchdog:{feed}', feed, rate_bps, inputs, sent, t_b - t_a, n0, bytes(written),
            start_hs, end_hs, motor0, t_a, t_b, watchdog_ms=wd, allow_start=True,
        )  # fmt: skip

    def run(self, phase_s: float, rates: tuple[float, ...], kinds: tuple[str, ...] = INPUT_KINDS
            ) -> list[PhaseResult]:  # fmt: skip
        """The whole campaign: every kind at every rate, then the three watchdog phases."""
        self.start_stream()
        for kind in kinds:
            for rate in rates:
                self.rate_phase(kind, rate, phase_s)
        self.watchdog_phase('garbage', 50_000.0)
        self.watchdog_phase('refused', 0.0)
        self.watchdog_phase('heartbeats+garbage', 45_000.0, seconds=max(1.0, phase_s))
        return self.results


def format_row(r: PhaseResult) -> str:
    """One table line of a result."""
    reasons = ','.join(f'{k}:{v}' for k, v in sorted(r.nack_reasons.items())) or '-'
    wd = f'{r.watchdog_ms:7.1f}' if math.isfinite(r.watchdog_ms) else '      -'
    clock = f'{r.clock_ratio:.5f}' if math.isfinite(r.clock_ratio) else '      -'
    return (f'{r.target:13s} {r.phase:26s} {r.inputs:7d} {r.sample_rate_hz:8.1f} '
            f'{r.max_gap_ms:7.2f} {r.resets:3d} {r.answered:5d}/{r.commands:<5d} '
            f'{r.spurious_starts:4d} {wd} {r.trips:3d} {r.false_trips:3d} {r.host_silent_ms:6.0f} '
            f'{r.rx_dropped:7d} {clock}  '
            f'{reasons}')  # fmt: skip


HEADER: Final = (
    f'{"target":13s} {"phase (kind@rate)":26s} {"inputs":>7s} {"SAMPLE/s":>8s} {"gap ms":>7s} '
    f'{"rst":>3s} {"answered":>11s} {"spur":>4s} {"wd ms":>7s} {"trp":>3s} {"fls":>3s} '
    f'{"silent":>6s} {"rx drop":>7s} '
    f'{"clock":>7s}  NACK reasons'
)


@contextlib.contextmanager
def started(
    kind: str, workdir: Path | None = None, extra_args: tuple[str, ...] = ()
) -> Iterator[Target]:
    """A started target of ``kind`` (``emulated_mcu`` or ``virtual_rig``), stopped after.

    ``extra_args``: more ``emulated_mcu`` options.
    """
    tmp = workdir or Path(tempfile.mkdtemp(prefix='link_fuzz-'))
    target: Target
    if kind == 'emulated_mcu':
        target = EmulatedTarget(tmp, extra_args=extra_args)
    else:
        target = VirtualTarget(tmp)
    target.start()
    try:
        yield target
    finally:
        target.stop()
