"""Replay backend (``device.backend: replay``): a recorded device byte stream as a device.

``device.port`` names the file (raw bytes as the device sent them, e.g. written by
``virtual_rig --record``); it is read in chunks paced at ``device.baud / 10`` bytes per second
(the rate of an 8N1 UART; 0 reads as fast as possible). Commands are accepted and discarded. The
end of the file is reported as a lost device, like a cable pulled at that point.
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import TYPE_CHECKING, BinaryIO

from flapwing_rig.devices.base import StreamingDevice
from flapwing_rig.errors import DeviceLostError, DeviceOpenError

if TYPE_CHECKING:
    from flapwing_rig.devices.config import DeviceConfig

__all__ = ['FileTransport', 'ReplayDevice']


class FileTransport:
    """A file read as a byte stream at a fixed byte rate.

    Args:
        path: File to replay.
        bytes_per_s: Pacing rate (0: unpaced).
        chunk_s: Pacing granularity [s].

    Raises:
        DeviceOpenError: The file cannot be opened.
    """

    def __init__(self, path: str | Path, bytes_per_s: float = 0.0, chunk_s: float = 0.005) -> None:
        self.path = Path(path)
        try:
            self._file: BinaryIO = self.path.open('rb')
        except OSError as err:
            msg = f'device.port={str(path)!r} (replay file) cannot be opened: {err.strerror}'
            raise DeviceOpenError(msg) from err
        self._rate = bytes_per_s
        self._chunk_s = chunk_s
        self._start = time.monotonic()
        self._sent = 0
        self._closed = False
        self.discarded_writes = 0

    def read(self, max_bytes: int) -> bytes:
        """See :meth:`Transport.read`."""
        if self._closed:
            msg = f'{self.path}: replay closed'
            raise DeviceLostError(msg)
        n = max_bytes
        if self._rate > 0:
            time.sleep(self._chunk_s)
            allowed = int((time.monotonic() - self._start) * self._rate) - self._sent
            n = max(0, min(max_bytes, allowed))
            if n == 0:
                return b''
        data = self._file.read(n)
        if not data:
            msg = f'{self.path}: end of replay after {self._sent} bytes'
            raise DeviceLostError(msg)
        self._sent += len(data)
        return data

    def write(self, data: bytes) -> None:
        """Discard (a recording cannot be commanded)."""
        del data
        self.discarded_writes += 1

    def cancel_read(self) -> None:
        """Reads return within ``chunk_s``; nothing to wake."""

    def close(self) -> None:
        """See :meth:`Transport.close`."""
        self._closed = True
        self._file.close()


class ReplayDevice(StreamingDevice):
    """A recorded byte stream as a device.

    Args:
        path: Recorded stream (``device.port``).
        baud: Pacing: ``baud / 10`` bytes per second; 0 for as fast as possible.
        queue_size: Frame queue bound (make it large for unpaced replay).
    """

    BACKEND = 'replay'

    def __init__(self, path: str | Path, baud: int = 921600, *, queue_size: int = 8192) -> None:
        super().__init__(queue_size=queue_size)
        self.path = Path(path)
        self.baud = baud

    @classmethod
    def from_config(cls, config: DeviceConfig, **_: object) -> ReplayDevice:
        """Build from the ``device.*`` configuration."""
        return cls(config.port, config.baud, queue_size=config.queue_size)

    @property
    def port(self) -> str:
        """The replayed file."""
        return str(self.path)

    def _open_transport(self) -> FileTransport:
        return FileTransport(self.path, self.baud / 10.0)
