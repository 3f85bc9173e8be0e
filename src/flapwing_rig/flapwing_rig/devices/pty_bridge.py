"""Run a :class:`~flapwing_rig.devices.virtual_rig.VirtualRig` in real time behind a link.

The link is a pseudo-terminal (``os.openpty()``): the rig sits on the master side and the host
opens the slave path with pyserial exactly as it would open ``/dev/ttyUSB0``, so the serial code
path is the one under test. A ``socketpair`` link is also offered for in-process use without
termios.

The bridge thread paces the rig by a monotonic clock: at each wake-up (every ``batch_s``) it
simulates every sample that became due since the start, so samples are never skipped when the
thread is late, only delivered in a larger batch. Output goes through a non-blocking outbox; if the
host stops reading and the outbox exceeds ``max_backlog_s`` of data, the oldest bytes are dropped
and the rig flags TX_OVERRUN, as a real device with a full transmit buffer would.
"""

from __future__ import annotations

import contextlib
import errno
import math
import os
import select
import socket
import threading
import time
import tty
from dataclasses import dataclass
from pathlib import Path
from typing import Final

from flapwing_rig.devices.virtual_rig import VirtualRig
from flapwing_rig.errors import ConfigError, DeviceError
from flapwing_rig.protocol import FrameType, frame_size

__all__ = ['BridgeStats', 'RigBridge']

TRANSPORTS: Final = ('pty', 'socketpair')
_SAMPLE_BYTES: Final = frame_size(FrameType.SAMPLE)


@dataclass(frozen=True)
class BridgeStats:
    """Counters of a bridge.

    Attributes:
        batches: Wake-ups that simulated at least one sample.
        samples: Samples simulated by this bridge.
        bytes_written: Bytes the link accepted.
        bytes_dropped: Bytes dropped from a full outbox.
        max_batch: Largest number of samples simulated in one wake-up.
        max_late_s: Largest lateness of a wake-up against its schedule [s].
        links: Links opened (1 + reconnects).
        disconnects: Links closed by :meth:`RigBridge.disconnect` or the fault schedule.
        busy_s: Thread CPU-side time spent simulating and writing [s] (wall clock inside work).
    """

    batches: int = 0
    samples: int = 0
    bytes_written: int = 0
    bytes_dropped: int = 0
    max_batch: int = 0
    max_late_s: float = 0.0
    links: int = 0
    disconnects: int = 0
    busy_s: float = 0.0


class RigBridge:
    """Paces a virtual rig in a thread and connects it to the host through a pty or socketpair.

    Args:
        rig: The emulated device.
        transport: ``'pty'`` (default) or ``'socketpair'``.
        batch_s: Wake-up period of the pacing thread [s]; samples are written in batches.
        max_backlog_s: Outbox size, in seconds of SAMPLE data, before the oldest bytes are dropped.
        link_path: Optional symlink kept pointing at the current pty slave (stable across
            reconnects, for hosts that reopen the same path).
    """

    def __init__(
        self,
        rig: VirtualRig,
        *,
        transport: str = 'pty',
        batch_s: float = 0.004,
        max_backlog_s: float = 0.5,
        link_path: str | Path | None = None,
    ) -> None:
        if transport not in TRANSPORTS:
            msg = f'transport={transport!r} is not one of {TRANSPORTS}'
            raise ConfigError(msg)
        if not 1e-4 <= batch_s <= 0.1:
            msg = f'batch_s={batch_s!r} is outside [0.0001, 0.1]'
            raise ConfigError(msg)
        self.rig = rig
        self.transport = transport
        self.batch_s = batch_s
        self.link_path = Path(link_path) if link_path is not None else None
        self._max_backlog = max(4096, int(max_backlog_s * rig.sample_rate_hz * _SAMPLE_BYTES))
        self._lock = threading.Lock()
        self._thread: threading.Thread | None = None
        self._stop_event = threading.Event()
        self._link_fd: int | None = None  # pty master or our socket end
        self._keep_fd: int | None = None  # our own slave fd: keeps the pty alive across reopens
        self._sock: socket.socket | None = None
        self._host_sock: socket.socket | None = None
        self._path = ''
        self._outbox = bytearray()
        self._want_disconnect = threading.Event()
        self._link_closed = threading.Event()
        self._auto_disconnect_done = False
        self._disconnected_at = math.nan
        self._reconnect_at = math.inf
        self._stats: dict[str, float] = dict.fromkeys(BridgeStats.__dataclass_fields__, 0)
        self._error: BaseException | None = None

    # ------------------------------------------------------------------ public API
    @property
    def path(self) -> str:
        """Device path for the host (pty slave, or the symlink if configured); '' otherwise."""
        if self.link_path is not None and self._path:
            return str(self.link_path)
        return self._path

    @property
    def connected(self) -> bool:
        """Whether a link is currently open."""
        return self._link_fd is not None

    @property
    def disconnected_at(self) -> float:
        """``time.monotonic()`` when the last link was closed (NaN if never)."""
        return self._disconnected_at

    @property
    def running(self) -> bool:
        """Whether the pacing thread is alive."""
        return self._thread is not None and self._thread.is_alive()

    @property
    def error(self) -> BaseException | None:
        """Exception that ended the pacing thread, if any."""
        return self._error

    @property
    def stats(self) -> BridgeStats:
        """Counters snapshot."""
        with self._lock:
            return BridgeStats(**self._stats)  # type: ignore[arg-type]

    def start(self) -> str:
        """Open the first link and start the pacing thread.

        Returns:
            The device path to open (pty) or '' (socketpair: use :meth:`host_socket`).
        """
        if self.running:
            return self.path
        self._open_link()
        self._stop_event.clear()
        self._thread = threading.Thread(target=self._run, name='virtual-rig', daemon=True)
        self._thread.start()
        return self.path

    def host_socket(self) -> socket.socket:
        """The host end of a socketpair link (transport 'socketpair' only)."""
        if self._host_sock is None:
            msg = 'host_socket() needs transport="socketpair" and an open link'
            raise DeviceError(msg)
        return self._host_sock

    def disconnect(self, wait_s: float = 1.0) -> float:
        """Pull the cable: close the link from the rig side (the host sees EOF/EIO).

        Args:
            wait_s: How long to wait for the pacing thread to close it [s].

        Returns:
            ``time.monotonic()`` at which the link was closed.
        """
        if not self.running:
            self._close_link()
            return self._disconnected_at
        self._link_closed.clear()
        self._want_disconnect.set()
        self._link_closed.wait(wait_s)
        return self._disconnected_at

    def reconnect(self) -> str:
        """Plug back in: open a new link (new pty path unless ``link_path`` is set)."""
        with self._lock:
            if self._link_fd is None:
                self._open_link_locked()
        return self.path

    def stop(self, timeout_s: float = 2.0) -> None:
        """Stop the pacing thread and close the link (the rig sees a link loss)."""
        self._stop_event.set()
        if self._thread is not None:
            self._thread.join(timeout_s)
            self._thread = None
        self._close_link()

    def __enter__(self) -> RigBridge:
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()

    # ------------------------------------------------------------------ link handling
    def _open_link(self) -> None:
        with self._lock:
            self._open_link_locked()

    def _open_link_locked(self) -> None:
        if self.transport == 'pty':
            master, slave = os.openpty()
            # Raw mode at once, so nothing written before the host opens the port is echoed or
            # translated by the line discipline (pyserial sets raw mode again on open).
            tty.setraw(slave)
            os.set_blocking(master, False)
            self._link_fd, self._keep_fd = master, slave
            self._path = os.ttyname(slave)
            if self.link_path is not None:
                tmp = self.link_path.with_name(self.link_path.name + '.tmp')
                with contextlib.suppress(FileNotFoundError):
                    tmp.unlink()
                tmp.symlink_to(self._path)
                tmp.replace(self.link_path)
        else:
            ours, theirs = socket.socketpair()
            ours.setblocking(False)
            self._sock, self._host_sock = ours, theirs
            self._link_fd = ours.fileno()
            self._path = ''
        self._outbox.clear()
        self._stats['links'] += 1
        self._reconnect_at = math.inf
        self.rig.link_up()

    def _close_link(self) -> None:
        with self._lock:
            self._close_link_locked()

    def _close_link_locked(self) -> None:
        if self._link_fd is None:
            return
        self.rig.link_down()
        if self._sock is not None:
            self._sock.close()
            self._sock = None
        else:
            for fd in (self._link_fd, self._keep_fd):
                if fd is not None:
                    with contextlib.suppress(OSError):
                        os.close(fd)
        self._link_fd = self._keep_fd = None
        self._outbox.clear()
        self._disconnected_at = time.monotonic()
        self._stats['disconnects'] += 1
        self._link_closed.set()

    # ------------------------------------------------------------------ pacing thread
    def _run(self) -> None:
        try:
            self._loop()
        except BaseException as err:  # surfaced through .error; the host sees a dead link
            self._error = err
            self._close_link()

    def _loop(self) -> None:
        rig = self.rig
        fs = rig.sample_rate_hz
        faults = rig.config.faults
        t_start = time.monotonic()
        k_start = rig.samples
        batch = 0
        while not self._stop_event.is_set():
            now = time.monotonic()
            work_start = now
            with self._lock:
                if self._want_disconnect.is_set():
                    self._want_disconnect.clear()
                    self._close_link_locked()
                    self._reconnect_at = now + faults.reconnect_after_s
                if self._link_fd is None and now >= self._reconnect_at:
                    self._open_link_locked()
                fd = self._link_fd
                if fd is not None:
                    self._read_commands(fd)
                due = int((now - t_start) * fs) + k_start - rig.samples
                if due > 0:
                    data = rig.advance(due)
                    self._stats['batches'] += 1
                    self._stats['samples'] += due
                    self._stats['max_batch'] = max(self._stats['max_batch'], due)
                    if fd is not None:
                        self._outbox += data
                if fd is not None and self._outbox:
                    self._write_outbox(fd)
                if (
                    not self._auto_disconnect_done
                    and fd is not None
                    and rig.time_s >= faults.disconnect_at_s
                ):
                    self._auto_disconnect_done = True
                    self._close_link_locked()
                    self._reconnect_at = time.monotonic() + faults.reconnect_after_s
                self._stats['busy_s'] += time.monotonic() - work_start
            batch += 1
            wake = t_start + batch * self.batch_s
            late = time.monotonic() - wake
            if late > 0:
                self._stats['max_late_s'] = max(self._stats['max_late_s'], late)
                # Far behind (e.g. the process was suspended): re-anchor the schedule.
                if late > 10 * self.batch_s:
                    batch = int((time.monotonic() - t_start) / self.batch_s) + 1
                continue
            self._wait(self._link_fd, wake - time.monotonic())

    def _wait(self, fd: int | None, timeout: float) -> None:
        if timeout <= 0:
            return
        if fd is None:
            self._stop_event.wait(timeout)
            return
        try:
            select.select([fd], [], [], timeout)
        except (OSError, ValueError):  # fd closed concurrently by disconnect()
            time.sleep(min(timeout, self.batch_s))

    def _read_commands(self, fd: int) -> None:
        while True:
            try:
                data = os.read(fd, 4096)
            except BlockingIOError:
                return
            except OSError as err:
                if err.errno == errno.EIO:  # no slave open (cannot happen while we keep one)
                    return
                raise
            if not data:
                return
            self.rig.receive(data)

    def _write_outbox(self, fd: int) -> None:
        out = self._outbox
        try:
            n = os.write(fd, out)
        except BlockingIOError:
            n = 0
        except OSError as err:
            if err.errno in (errno.EIO, errno.EPIPE, errno.ECONNRESET):
                n = 0
            else:
                raise
        if n:
            del out[:n]
            self._stats['bytes_written'] += n
        excess = len(out) - self._max_backlog
        if excess > 0:
            del out[:excess]
            self._stats['bytes_dropped'] += excess
            self.rig.note_overrun(max(1, excess // _SAMPLE_BYTES))
