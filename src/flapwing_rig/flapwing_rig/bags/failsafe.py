"""What the bag writer needs to survive a full, deleted or read-only bag folder.

* :class:`WholeWrites`: the file object rosbags' MCAP writer writes through. Every ``write``
  lands whole or raises (a short write on a full disk would otherwise be ignored by rosbags and
  corrupt the file), nothing is buffered, and ``truncate`` cuts a failed tail off.
* :func:`mcap_data_end`: where the last complete chunk (with its message indexes) ends; the
  file is consistent up to there whatever a failed write left behind it.
* :func:`seal_mcap`: end a file at that point with a Data End and a Footer record without a
  summary (MCAP specification: ``summary_start`` 0 means "no summary"; rosbags then scans the
  file). 50 bytes: what a full disk can still take once :class:`SpaceReserve` is released.
* :class:`SpaceReserve`: a file of ``size`` bytes kept in the bag folder while recording and
  deleted when a write fails, so that the pending chunk, the footer and ``metadata.yaml`` fit.
"""

from __future__ import annotations

import contextlib
import os
import struct
from pathlib import Path
from typing import Any

from .errors import BagError

__all__ = [
    'RESERVE_FILE',
    'SpaceReserve',
    'WholeWrites',
    'mcap_data_end',
    'seal_mcap',
]

RESERVE_FILE = '.flapwing_space_reserve'
MCAP_MAGIC = b'\x89MCAP0\r\n'
# MCAP records (specification, "Records"): opcode 1 byte, length uint64, content.
_OP_FOOTER = 0x02
_OP_DATA_END = 0x0F


class WholeWrites:
    """Unbuffered binary file: ``write`` writes everything or raises ``OSError``.

    Args:
        fd: An open file descriptor (owned from now on); writing continues at its end.
    """

    def __init__(self, fd: int) -> None:
        self._fd = fd
        self.pos = os.lseek(fd, 0, os.SEEK_END)

    def write(self, data: bytes | bytearray | memoryview) -> int:
        """Write all of ``data`` (looping over short writes); raise OSError on failure."""
        view = memoryview(data).cast('B')
        done = 0
        while done < len(view):
            n = os.write(self._fd, view[done:])
            if n <= 0:  # pragma: no cover - os.write raises instead on Linux
                raise OSError(28, 'No space left on device (zero-length write)')
            done += n
            self.pos += n
        return done

    def tell(self) -> int:
        """Current end of the file [bytes]."""
        return self.pos

    def flush(self) -> None:
        """Nothing is buffered here."""

    def fileno(self) -> int:
        """The file descriptor (for fsync)."""
        return self._fd

    def truncate(self, size: int) -> None:
        """Cut the file at ``size`` bytes and continue writing there."""
        os.ftruncate(self._fd, size)
        os.lseek(self._fd, size, os.SEEK_SET)
        self.pos = size

    def close(self) -> None:
        """Close the descriptor (idempotent)."""
        if self._fd >= 0:
            fd, self._fd = self._fd, -1
            os.close(fd)

    @property
    def closed(self) -> bool:
        """True once closed."""
        return self._fd < 0


def mcap_data_end(storage: Any, header_end: int) -> int:
    """End [bytes] of the last chunk rosbags' MCAP writer ``storage`` has indexed.

    rosbags appends a chunk's index entry (``storage.chunks``) only after the chunk record and
    its message index records were written, so everything up to there is complete.
    The index entry (a ChunkIndex record body) starts with message start time, end time, chunk
    start offset, chunk length (uint64 each), then a uint32-prefixed offsets map and the message
    index length (uint64).
    """
    chunks = getattr(storage, 'chunks', [])
    if not chunks:
        return header_end
    body = chunks[-1].getvalue()
    start, length = struct.unpack_from('<QQ', body, 16)
    (map_len,) = struct.unpack_from('<I', body, 32)
    (index_len,) = struct.unpack_from('<Q', body, 36 + map_len)
    return int(start + length + index_len)


def seal_mcap(bio: WholeWrites, data_end: int) -> None:
    """Cut the file at ``data_end`` and end it with Data End + Footer (no summary section)."""
    bio.truncate(data_end)
    data_end_rec = bytes([_OP_DATA_END]) + struct.pack('<QI', 4, 0)
    footer = bytes([_OP_FOOTER]) + struct.pack('<QQQI', 20, 0, 0, 0)
    bio.write(data_end_rec + footer + MCAP_MAGIC)


class SpaceReserve:
    """Keep ``size`` bytes of the bag folder's file system in use until :meth:`release`.

    Args:
        directory: The bag folder.
        size: Bytes to keep [B]; 0 keeps none.

    Raises:
        BagError: The file system has not even ``size`` bytes free (the message says so).
    """

    def __init__(self, directory: Path, size: int) -> None:
        self.path = directory / RESERVE_FILE
        self.size = size
        if size <= 0:
            return
        try:
            fd = os.open(self.path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
        except OSError as err:
            msg = f'cannot create the space reserve {self.path}: {err}'
            raise BagError(msg) from err
        try:
            # Written, not fallocated: some file systems (tmpfs before 3.5, NFS) do not
            # allocate on posix_fallocate, and written blocks are what a full disk frees.
            block = b'\0' * 65536
            left = size
            while left > 0:
                left -= os.write(fd, block[: min(left, len(block))])
            os.fsync(fd)
        except OSError as err:
            os.close(fd)
            self.path.unlink(missing_ok=True)
            msg = (
                f'{directory}: not even {size} B free for the space reserve (reserve_bytes) '
                f'that keeps a full disk from losing the bag: {err}'
            )
            raise BagError(msg) from err
        os.close(fd)

    def release(self) -> None:
        """Delete the reserve (idempotent; a deleted folder is fine)."""
        with contextlib.suppress(OSError):
            self.path.unlink(missing_ok=True)
