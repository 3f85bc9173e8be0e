"""Serial backend (``device.backend: serial``): the rig's microcontroller on a serial port.

Uses pyserial on a real device path (``/dev/ttyUSB0``, ``/dev/ttyACM0``) or on a pseudo-terminal
slave (the virtual rig), which is how the tests exercise this exact code path.
"""

from __future__ import annotations

import errno
import os
import select
import time
from typing import TYPE_CHECKING, Any

import serial

from flapwing_rig.devices.base import StreamingDevice
from flapwing_rig.errors import DeviceLostError, DeviceOpenError, DeviceTimeoutError

if TYPE_CHECKING:
    from flapwing_rig.devices.config import DeviceConfig

__all__ = ['SerialDevice', 'SerialTransport']


def _identity(port: str) -> tuple[str, int, int] | None:
    """``(real path, st_rdev, st_ctime_ns)`` of a device node (None: it does not exist)."""
    real = os.path.realpath(port)
    try:
        st = os.stat(real)
    except OSError:
        return None
    return real, st.st_rdev, st.st_ctime_ns


def _locked_message(port: str) -> str:
    """Message for a port another process holds an exclusive lock on."""
    real = os.path.realpath(port)
    via = f' -> {real!r}' if real != port else ''
    return (
        f'device.port={port!r}{via} is in use by another process (exclusive lock): another '
        'program (a second rig node?) has it open'
    )


class SerialTransport:
    """A pyserial port as a :class:`~flapwing_rig.devices.base.Transport`.

    Args:
        port: Device path.
        baud: Baud rate (ignored by USB-CDC devices and pseudo-terminals).
        read_timeout_s: Longest wait of one read [s]; bounds the reader's batching latency.
        write_timeout_s: Longest wait of one write [s].
        exclusive: Take an exclusive lock on the port (two nodes must not drive one rig).

    Raises:
        DeviceOpenError: The port does not exist, is busy, or cannot be opened.
    """

    def __init__(
        self,
        port: str,
        baud: int = 921600,
        *,
        read_timeout_s: float = 0.005,
        write_timeout_s: float = 0.05,
        exclusive: bool = True,
    ) -> None:
        self.port = port
        self._write_timeout = write_timeout_s
        try:
            self._serial: Any = serial.Serial(
                port,
                baud,
                timeout=read_timeout_s,
                write_timeout=write_timeout_s,
                exclusive=exclusive,
            )
        except serial.SerialException as err:
            code = err.errno  # pyserial passes the OSError's errno through
            if code in (errno.ENOENT, errno.ENODEV, errno.ENXIO, errno.EIO):
                msg = (
                    f'device gone: device.port={port!r} does not exist (or its other end is '
                    'closed): is the rig plugged in and powered? (list ports with '
                    '`ls /dev/ttyUSB* /dev/ttyACM*`, or use device.backend: virtual)'
                )
            elif code in (errno.EAGAIN, errno.EWOULDBLOCK):
                msg = _locked_message(port)
            elif code in (errno.EACCES, errno.EPERM):
                msg = (
                    f'device.port={port!r}: permission denied (add the user to the dialout group)'
                )
            else:
                msg = f'device.port={port!r} cannot be opened at device.baud={baud}: {err}'
            raise DeviceOpenError(msg) from err
        except (ValueError, OSError) as err:
            msg = f'device.port={port!r} cannot be opened at device.baud={baud}: {err}'
            raise DeviceOpenError(msg) from err

    def read(self, max_bytes: int) -> bytes:
        """See :meth:`Transport.read`."""
        try:
            data: bytes = self._serial.read(max_bytes)
        except (serial.SerialException, OSError, TypeError, AttributeError) as err:
            # TypeError/AttributeError: pyserial's fd vanished under a concurrent close.
            # pyserial reports a hang-up (EOF) as "readiness to read but returned no data".
            msg = f'device gone: {self.port}: {err}'
            raise DeviceLostError(msg) from err
        return data

    def write(self, data: bytes) -> None:
        """See :meth:`Transport.write`.

        pyserial's timed ``write`` checks its deadline after ``os.write`` returns, so a thread
        that waited for the GIL meanwhile gets ``SerialTimeoutException`` although every byte
        was written (seen at 2 kHz with the rig node's threads). On POSIX the port's descriptor
        is non-blocking (pyserial opens it with O_NONBLOCK), so this writes to it directly and
        times out only when the port stays unwritable for ``write_timeout_s``.
        """
        try:
            fd = self._serial.fileno()
        except (AttributeError, OSError, ValueError, serial.SerialException):
            fd = None
        if fd is None:
            self._write_pyserial(data)
            return
        deadline = time.monotonic() + self._write_timeout
        view = memoryview(data)
        while view:
            try:
                n = os.write(fd, view)
            except BlockingIOError:
                n = 0
            except OSError as err:
                msg = f'{self.port}: {err}'
                raise DeviceLostError(msg) from err
            view = view[n:]
            if not view:
                return
            left = deadline - time.monotonic()
            if left <= 0:
                msg = f'{self.port}: write of {len(data)} bytes timed out'
                raise DeviceTimeoutError(msg)
            try:
                select.select([], [fd], [], left)
            except (OSError, ValueError) as err:
                msg = f'{self.port}: {err}'
                raise DeviceLostError(msg) from err

    def _write_pyserial(self, data: bytes) -> None:
        try:
            self._serial.write(data)
        except serial.SerialTimeoutException as err:
            msg = f'{self.port}: write of {len(data)} bytes timed out'
            raise DeviceTimeoutError(msg) from err
        except (serial.SerialException, OSError, TypeError, AttributeError) as err:
            msg = f'{self.port}: {err}'
            raise DeviceLostError(msg) from err

    def cancel_read(self) -> None:
        """See :meth:`Transport.cancel_read`."""
        self._serial.cancel_read()

    def close(self) -> None:
        """See :meth:`Transport.close`."""
        self._serial.close()


class SerialDevice(StreamingDevice):
    """The rig on a serial port.

    Args:
        port: Device path (``device.port``).
        baud: Baud rate (``device.baud``); 2 kHz SAMPLE frames need >= 921600 on a real UART.
        read_timeout_s: Reader batching latency bound [s].
        write_timeout_s: Write timeout [s].
        exclusive: Lock the port exclusively.
        queue_size: Frame queue bound.
    """

    BACKEND = 'serial'

    def __init__(
        self,
        port: str,
        baud: int = 921600,
        *,
        read_timeout_s: float = 0.005,
        write_timeout_s: float = 0.05,
        exclusive: bool = True,
        queue_size: int = 8192,
    ) -> None:
        super().__init__(queue_size=queue_size)
        self._port = port
        self._opened: tuple[str, int, int] | None = None  # identity at the last open
        self.baud = baud
        self.read_timeout_s = read_timeout_s
        self.write_timeout_s = write_timeout_s
        self.exclusive = exclusive

    @classmethod
    def from_config(cls, config: DeviceConfig, **_: object) -> SerialDevice:
        """Build from the ``device.*`` configuration."""
        return cls(
            config.port,
            config.baud,
            read_timeout_s=config.read_timeout_s,
            write_timeout_s=config.write_timeout_s,
            exclusive=config.exclusive,
            queue_size=config.queue_size,
        )

    @property
    def port(self) -> str:
        """Device path."""
        return self._port

    def _open_transport(self) -> SerialTransport:
        try:
            transport = SerialTransport(
                self._port,
                self.baud,
                read_timeout_s=self.read_timeout_s,
                write_timeout_s=self.write_timeout_s,
                exclusive=self.exclusive,
            )
        except DeviceOpenError as err:
            cause = err.__cause__
            code = getattr(cause, 'errno', None)
            now = _identity(self._port)
            if code in (errno.EAGAIN, errno.EWOULDBLOCK) and self._opened not in (None, now):
                # A pty name (or a symlink) outlived its device: the kernel reused /dev/pts/N
                # for another program's pty, which that program holds.
                real = now[0] if now is not None else self._port
                msg = (
                    f'device gone: device.port={self._port!r} now leads to {real!r}, a '
                    'different device than the one opened before (created anew since), held '
                    'by another process; the rig it named has vanished'
                )
                raise DeviceOpenError(msg) from cause
            raise
        self._opened = _identity(self._port)
        return transport
