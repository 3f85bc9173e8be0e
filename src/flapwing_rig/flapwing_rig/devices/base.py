"""The device interface the rig node programs against, and the streaming machinery behind it.

Every backend (serial, virtual, replay) is a :class:`StreamingDevice`: ``open()`` starts a reader
thread that decodes the incoming byte stream into a bounded, thread-safe queue; the node drains it
with the non-blocking :meth:`StreamingDevice.poll` from a timer and writes commands with
:meth:`StreamingDevice.send`. No method blocks for longer than the write timeout, except
:meth:`StreamingDevice.handshake` (bounded by its timeout; meant for lifecycle transitions).

A disconnect (serial exception, EOF, closed pseudo-terminal) ends the reader thread and moves the
device to :attr:`DeviceState.LOST`; once the queued frames are drained, ``poll`` and ``send``
raise :class:`~flapwing_rig.errors.DeviceLostError`. The node then calls ``close()`` and, after
its back-off, ``open()`` again on the same object.
"""

from __future__ import annotations

import collections
import contextlib
import enum
import math
import threading
import time
from dataclasses import dataclass
from typing import ClassVar, Final, Protocol, Self, runtime_checkable

from flapwing_rig.errors import (
    DeviceError,
    DeviceLostError,
    DeviceTimeoutError,
    ProtocolVersionError,
)
from flapwing_rig.protocol import (
    PROTOCOL_VERSION,
    DecoderStats,
    DeviceFrame,
    FrameType,
    GetVersion,
    Hello,
    HostFrame,
    StreamDecoder,
    encode,
)

__all__ = [
    'CAUGHT_UP_S',
    'HANDSHAKE_ROUNDS',
    'Device',
    'DeviceState',
    'DeviceStats',
    'StreamingDevice',
    'Transport',
]


HANDSHAKE_ROUNDS: Final = 5
"""Most GET_VERSION rounds of a handshake (a backlog before the HELLO asks again)."""
CAUGHT_UP_S: Final = 0.05
"""A HELLO with at most this much of sample data [s] before it ends the handshake: the link is
caught up (a few ms of transport and device batching, plus scheduling on a busy host)."""


class DeviceState(enum.StrEnum):
    """Connection state of a device."""

    CLOSED = 'closed'
    OPEN = 'open'
    LOST = 'lost'


@dataclass(frozen=True)
class DeviceStats:
    """Counters of a device (snapshot; counters accumulate over reopens).

    Attributes:
        backend: Backend name ('serial', 'virtual', 'replay').
        port: What was opened (device path, pty path, file).
        state: Connection state.
        opens: Successful ``open()`` calls.
        losses: Times the device was lost.
        bytes_received: Bytes read from the transport.
        frames_received: Frames decoded (all types).
        samples_received: SAMPLE frames decoded.
        frames_dropped: Frames discarded because the queue was full (the node did not poll).
        frames_discarded: Frames the link held before a handshake's HELLO (and that HELLO),
            discarded as stale.
        frames_sent: Frames written.
        bytes_sent: Bytes written.
        queued: Frames waiting in the queue.
        decoder: Decoder counters (rejected frames by reason, bytes skipped, sequence gaps).
        last_rx_monotonic: ``time.monotonic()`` of the last byte received (NaN: never).
        lost_monotonic: ``time.monotonic()`` when the loss was detected (NaN: not lost).
        lost_reason: Why the device was lost ('' if not).
    """

    backend: str
    port: str
    state: DeviceState
    opens: int
    losses: int
    bytes_received: int
    frames_received: int
    samples_received: int
    frames_dropped: int
    frames_discarded: int
    frames_sent: int
    bytes_sent: int
    queued: int
    decoder: DecoderStats
    last_rx_monotonic: float
    lost_monotonic: float
    lost_reason: str


@runtime_checkable
class Device(Protocol):
    """What the rig node needs from a device backend (selected by ``device.backend``)."""

    @property
    def backend(self) -> str:
        """Backend name."""
        ...

    @property
    def port(self) -> str:
        """Human-readable location of the device (path)."""
        ...

    @property
    def state(self) -> DeviceState:
        """Connection state."""
        ...

    @property
    def hello(self) -> Hello | None:
        """Last HELLO received since ``open()``, if any."""
        ...

    def open(self) -> None:
        """Connect and start receiving. Raises DeviceOpenError if the device is absent."""
        ...

    def close(self) -> None:
        """Stop receiving and disconnect. Idempotent; never raises for an already lost device."""
        ...

    def send(self, frame: HostFrame) -> int:
        """Write one host frame; returns its sequence number. Raises DeviceLostError."""
        ...

    def poll(self, max_frames: int | None = None) -> list[DeviceFrame]:
        """Return queued frames without blocking. Raises DeviceLostError when lost and drained."""
        ...

    def handshake(self, timeout_s: float = 1.0) -> Hello:
        """Send GET_VERSION until a HELLO arrives; checks the protocol version (blocking)."""
        ...

    def stats(self) -> DeviceStats:
        """Counters snapshot."""
        ...


class Transport(Protocol):
    """Byte pipe under a :class:`StreamingDevice` (pyserial port, socket, file)."""

    def read(self, max_bytes: int) -> bytes:
        """Return available bytes, waiting at most the transport's read timeout.

        Returns b'' on timeout; raises DeviceLostError on disconnect or end of stream.
        """
        ...

    def write(self, data: bytes) -> None:
        """Write all of ``data``; raises DeviceLostError or DeviceTimeoutError."""
        ...

    def cancel_read(self) -> None:
        """Wake a blocked :meth:`read` (used by close)."""
        ...

    def close(self) -> None:
        """Release the transport."""
        ...


class StreamingDevice:
    """Reader thread + decoder + bounded queue over a :class:`Transport` (subclasses open it).

    Args:
        queue_size: Frames kept when the caller does not poll; older frames are dropped (and
            counted) beyond it.
        read_chunk: Largest read from the transport [bytes].
    """

    BACKEND: ClassVar[str] = ''

    def __init__(self, *, queue_size: int = 8192, read_chunk: int = 4096) -> None:
        if queue_size < 1:
            msg = f'device.queue_size={queue_size!r} must be >= 1'
            raise DeviceError(msg)
        self._queue_size = queue_size
        self._read_chunk = read_chunk
        self._lock = threading.Lock()
        self._tx_lock = threading.Lock()
        self._hello_cond = threading.Condition(self._lock)
        self._queue: collections.deque[DeviceFrame] = collections.deque()
        self._decoder = StreamDecoder()
        self._transport: Transport | None = None
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self._state = DeviceState.CLOSED
        self._hello: Hello | None = None
        self._hello_count = 0
        self._tx_seq = 0
        self._lost_reason = ''
        self._lost_at = math.nan
        self._last_rx = math.nan
        self._counts = dict.fromkeys(
            [
                'opens',
                'losses',
                'bytes_received',
                'frames_received',
                'samples_received',
                'frames_dropped',
                'frames_discarded',
                'frames_sent',
                'bytes_sent',
            ],
            0,
        )

    # ------------------------------------------------------------------ for subclasses
    def _open_transport(self) -> Transport:
        raise NotImplementedError

    def _after_close(self) -> None:
        """Hook run after the transport is closed (virtual backend stops its bridge)."""

    # ------------------------------------------------------------------ Device API
    @property
    def backend(self) -> str:
        """Backend name."""
        return self.BACKEND

    @property
    def port(self) -> str:
        """Location of the device."""
        return ''

    @property
    def state(self) -> DeviceState:
        """Connection state."""
        return self._state

    @property
    def hello(self) -> Hello | None:
        """Last HELLO received since ``open()``."""
        return self._hello

    @property
    def last_rx_monotonic(self) -> float:
        """``time.monotonic()`` of the last bytes the reader received (NaN: none yet).

        A lock-free read of one float (atomic in CPython), cheap enough for every poll, unlike
        :meth:`stats`, which waits for the reader's lock.
        """
        return self._last_rx

    @property
    def lost_reason(self) -> str:
        """Why the device was lost ('' if it was not)."""
        return self._lost_reason

    def open(self) -> None:
        """Open the transport and start the reader thread (no-op when already open).

        Raises:
            DeviceOpenError: The device does not exist or cannot be opened.
            DeviceError: The device is LOST; call ``close()`` first.
        """
        if self._state is DeviceState.OPEN:
            return
        if self._state is DeviceState.LOST:
            msg = f'{self.backend} device {self.port!r} was lost; close() it before open()'
            raise DeviceError(msg)
        transport = self._open_transport()
        with self._lock:
            self._transport = transport
            self._decoder.reset()
            self._queue.clear()
            self._hello = None
            self._lost_reason = ''
            self._lost_at = math.nan
            self._state = DeviceState.OPEN
            self._counts['opens'] += 1
        self._stop.clear()
        self._thread = threading.Thread(
            target=self._reader, args=(transport,), name=f'{self.backend}-reader', daemon=True
        )
        self._thread.start()

    def close(self) -> None:
        """Stop the reader thread and close the transport. Idempotent, never raises."""
        self._stop.set()
        transport = self._transport
        if transport is not None:
            with contextlib.suppress(Exception):  # closing must not fail on a dead transport
                transport.cancel_read()
        if self._thread is not None and self._thread is not threading.current_thread():
            self._thread.join(2.0)
        self._thread = None
        if transport is not None:
            with contextlib.suppress(Exception):
                transport.close()
        with self._lock:
            self._transport = None
            self._state = DeviceState.CLOSED
            self._queue.clear()
        self._after_close()

    def send(self, frame: HostFrame) -> int:
        """Encode and write one host frame.

        Args:
            frame: MotorCommand, Tare, Heartbeat or GetVersion (its ``seq`` is ignored).

        Returns:
            The sequence number used (the device's ACK/NACK echo it).

        Raises:
            DeviceLostError: The device is lost (or the write found it gone).
            DeviceTimeoutError: The write did not complete within the write timeout.
            DeviceError: The device is not open.
        """
        with self._tx_lock:
            transport = self._transport
            if self._state is DeviceState.LOST:
                raise DeviceLostError(self._lost_message())
            if transport is None or self._state is not DeviceState.OPEN:
                msg = f'{self.backend} device {self.port!r} is not open'
                raise DeviceError(msg)
            seq = self._tx_seq
            # GET_VERSION goes out as a v1 frame (same layout): a device of either version
            # answers it, so an older one is refused by name, not by a handshake timeout
            version = 1 if isinstance(frame, GetVersion) else PROTOCOL_VERSION
            data = encode(frame, seq=seq, version=version)
            try:
                transport.write(data)
            except DeviceLostError as err:
                self._mark_lost(str(err))
                raise
            self._tx_seq = (seq + 1) % 65536
            self._counts['frames_sent'] += 1
            self._counts['bytes_sent'] += len(data)
            return seq

    def poll(self, max_frames: int | None = None) -> list[DeviceFrame]:
        """Return up to ``max_frames`` queued frames (all if None), oldest first; never blocks.

        Raises:
            DeviceLostError: The device is lost and every frame received before has been
                returned.
        """
        with self._lock:
            q = self._queue
            n = len(q) if max_frames is None else min(max_frames, len(q))
            out = [q.popleft() for _ in range(n)]
            if not out and self._state is DeviceState.LOST:
                raise DeviceLostError(self._lost_message())
            return out

    def handshake(self, timeout_s: float = 1.0, retry_s: float = 0.1) -> Hello:
        """Ask for a HELLO (GET_VERSION, resent every ``retry_s``) and check the version.

        Blocks for at most ``timeout_s``; frames keep flowing into the queue meanwhile.
        Everything the link held before the HELLO (a backlog of a device that kept streaming
        to a host that went away) is discarded with it and counted in
        ``DeviceStats.frames_discarded``. A HELLO that came behind a backlog was itself sent
        behind it (the device's transmit buffer), and so are the samples after it: the
        handshake then asks again, up to :data:`HANDSHAKE_ROUNDS` times, until a HELLO arrives
        with at most :data:`CAUGHT_UP_S` of frames before it. The first frame ``poll`` returns
        afterwards was sent after the device answered, on a link that is caught up.

        Returns:
            The device's (last) HELLO.

        Raises:
            DeviceTimeoutError: No HELLO within ``timeout_s``.
            ProtocolVersionError: The device speaks another protocol version.
            DeviceLostError: The device went away.
        """
        deadline = time.monotonic() + timeout_s
        hello, discarded = self._ask_hello(deadline, retry_s)
        if hello is None:
            msg = (
                f'{self.backend} device {self.port!r} sent no HELLO within {timeout_s} s '
                '(wrong port or baud rate, or not a flapwing rig?)'
            )
            raise DeviceTimeoutError(msg)
        if hello.protocol_version != PROTOCOL_VERSION:
            msg = (
                f'{self.backend} device {self.port!r} ({hello.model}) speaks protocol version '
                f'{hello.protocol_version}; this host supports {PROTOCOL_VERSION}'
            )
            raise ProtocolVersionError(msg)
        caught_up = max(20, round(CAUGHT_UP_S * hello.sample_rate_hz))
        for _ in range(HANDSHAKE_ROUNDS - 1):
            if discarded <= caught_up:
                break
            again, discarded = self._ask_hello(deadline, retry_s)
            if again is None:
                break  # out of time: the first answer stands
            hello = again
        return hello

    def _ask_hello(self, deadline: float, retry_s: float) -> tuple[Hello | None, int]:
        """One GET_VERSION round: ``(HELLO or None at the deadline, frames discarded)``."""
        with self._lock:
            seen = self._hello_count
        while True:
            self.send(GetVersion())
            with self._hello_cond:
                self._hello_cond.wait_for(
                    lambda: self._hello_count > seen or self._state is not DeviceState.OPEN,
                    timeout=max(0.0, min(retry_s, deadline - time.monotonic())),
                )
                hello = self._hello if self._hello_count > seen else None
                state = self._state
                discarded = self._discard_before(hello) if hello is not None else 0
            if state is DeviceState.LOST:
                raise DeviceLostError(self._lost_message())
            if hello is not None:
                return hello, discarded
            if time.monotonic() >= deadline:
                return None, 0

    def stats(self) -> DeviceStats:
        """Counters snapshot."""
        with self._lock:
            return DeviceStats(
                backend=self.backend,
                port=self.port,
                state=self._state,
                queued=len(self._queue),
                decoder=self._decoder.stats,
                last_rx_monotonic=self._last_rx,
                lost_monotonic=self._lost_at,
                lost_reason=self._lost_reason,
                **self._counts,
            )

    def __enter__(self) -> Self:
        self.open()
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def _discard_before(self, hello: Hello) -> int:
        """Drop the queued frames up to and including ``hello`` (caller holds the lock).

        Returns:
            The number of frames dropped (0 if ``hello`` is no longer queued).
        """
        q = self._queue
        if not any(f is hello for f in q):
            return 0
        n = 0
        while q:
            n += 1
            if q.popleft() is hello:
                break
        self._counts['frames_discarded'] += n
        return n

    # ------------------------------------------------------------------ reader thread
    def _lost_message(self) -> str:
        return f'{self.backend} device {self.port!r} lost: {self._lost_reason}'

    def _mark_lost(self, reason: str) -> None:
        with self._hello_cond:
            if self._state is DeviceState.OPEN:
                self._state = DeviceState.LOST
                self._lost_reason = reason
                self._lost_at = time.monotonic()
                self._counts['losses'] += 1
            self._hello_cond.notify_all()

    def _reader(self, transport: Transport) -> None:
        decoder = self._decoder
        queue = self._queue
        limit = self._queue_size
        counts = self._counts
        while not self._stop.is_set():
            try:
                data = transport.read(self._read_chunk)
            except DeviceLostError as err:
                if not self._stop.is_set():
                    self._mark_lost(str(err))
                return
            except Exception as err:
                if not self._stop.is_set():
                    self._mark_lost(f'{type(err).__name__}: {err}')
                return
            if not data:
                continue
            now = time.monotonic()
            with self._hello_cond:
                frames = decoder.feed(data)
                self._last_rx = now
                counts['bytes_received'] += len(data)
                counts['frames_received'] += len(frames)
                for frame in frames:
                    ftype = frame.TYPE
                    if ftype == FrameType.SAMPLE:
                        counts['samples_received'] += 1
                    elif ftype & 0x80:  # a host frame echoed back: not for the node
                        continue
                    elif isinstance(frame, Hello):
                        self._hello = frame
                        self._hello_count += 1
                        self._hello_cond.notify_all()
                    if len(queue) >= limit:
                        queue.popleft()
                        counts['frames_dropped'] += 1
                    queue.append(frame)  # type: ignore[arg-type]
