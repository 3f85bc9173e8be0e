"""One storage file of a bag (a *segment*), written through a rosbags ``Writer``.

Split from :mod:`flapwing_rig.bags.writer` (the bag: split policy, flusher, metadata.yaml),
which documents the layout and the loss bound. This module holds what one file needs: the
staging directory, the flush hooks into rosbags, the device syncs, and finishing a file after a
failed write (:meth:`SegmentWriter.finish_after_failure`, :mod:`flapwing_rig.bags.failsafe`).
"""

from __future__ import annotations

import contextlib
import os
import shutil
import sqlite3
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

from rosbags.rosbag2 import CompressionFormat, CompressionMode, StoragePlugin, Writer, WriterError

from .errors import BagError
from .failsafe import WholeWrites, mcap_data_end, seal_mcap
from .metadata import METADATA_FILE, STORAGE_SUFFIX, FileMeta, TopicMeta, fsync_dir

if TYPE_CHECKING:
    from collections.abc import Mapping

    from rosbags.interfaces import Connection

__all__ = ['RECORD_OVERHEAD_BYTES', 'STORAGES', 'PendingSync', 'SegmentWriter', 'TopicSpec']

STORAGES: Mapping[str, StoragePlugin] = {
    'mcap': StoragePlugin.MCAP,
    'sqlite3': StoragePlugin.SQLITE3,
}
# Bytes a storage adds per message, used for max_bag_size: the MCAP Message record header
# (opcode 1 + length 8 + channel id 2 + sequence 4 + log time 8 + publish time 8 = 31 B) plus its
# Message Index entry (timestamp 8 + offset 8 = 16 B), per the MCAP specification.
RECORD_OVERHEAD_BYTES = 47


@dataclass(frozen=True)
class TopicSpec:
    """A topic as a storage file needs it: metadata plus the embedded message definition.

    Attributes:
        meta: Name, type, hash, QoS.
        msgdef: rosbag2 ``ros2msg`` definition text (dependencies appended).
    """

    meta: TopicMeta
    msgdef: str


@dataclass
class PendingSync:
    """Device syncs still to do: file descriptors to fsync and close, directories to fsync."""

    fds: list[int] = field(default_factory=list)
    dirs: list[Path] = field(default_factory=list)

    def merge(self, other: PendingSync) -> None:
        """Take over ``other``'s work."""
        self.fds += other.fds
        self.dirs += other.dirs
        other.fds, other.dirs = [], []

    def run(self) -> None:
        """Do the syncs (safe without any lock); raises OSError after closing every fd."""
        fds, dirs = self.fds, self.dirs
        self.fds, self.dirs = [], []
        error: OSError | None = None
        for fd in fds:
            try:
                os.fsync(fd)
            except OSError as err:
                error = error or err
            finally:
                os.close(fd)
        for directory in dict.fromkeys(dirs):
            try:
                fsync_dir(directory)
            except OSError as err:
                error = error or err
        if error is not None:
            raise error


class SegmentWriter:
    """One storage file of a bag, written through a rosbags ``Writer``.

    Not thread-safe (the owner serialises calls). The file ends up at
    ``bag_dir/<stem><ext>``; while open, an MCAP file is already there and a sqlite3 file is in
    ``bag_dir/<stem>/``.

    Args:
        bag_dir: Existing bag directory.
        stem: File name without extension, e.g. ``'run_3'``.
        storage: ``'mcap'`` or ``'sqlite3'``.
        compression: ``'none'`` or ``'zstd'`` (mcap only).
        fsync: Force flushes and the final file to the device.

    Raises:
        BagError: The file exists already, or rosbags lacks the flush hooks used here.
    """

    def __init__(
        self,
        bag_dir: Path,
        stem: str,
        storage: str,
        *,
        compression: str = 'none',
        fsync: bool = True,
    ) -> None:
        self.storage = storage
        self.fsync = fsync
        self.path = bag_dir / f'{stem}{STORAGE_SUFFIX[storage]}'
        self._stage = bag_dir / stem
        if self.path.exists() or self._stage.exists():
            msg = f'{self.path} (or its staging directory) exists already, not overwriting'
            raise BagError(msg)
        self._writer = Writer(self._stage, version=9, storage_plugin=STORAGES[storage])
        if compression == 'zstd':
            self._writer.set_compression(CompressionMode.STORAGE, CompressionFormat.ZSTD)
        try:
            self._writer.open()
        except WriterError as err:
            msg = f'cannot create bag file {self.path}: {err}'
            raise BagError(msg) from err
        self._storage = self._writer.storage
        self._check_hooks()
        staged = self._stage / f'{stem}{STORAGE_SUFFIX[storage]}'
        self._bio: WholeWrites | None = None
        self._header_end = 0
        if storage == 'mcap':
            # rosbags writes through a BufferedWriter, which on a full disk may keep (or drop)
            # part of a record: swap in a file object whose writes land whole or raise.
            buffered = getattr(self._storage, 'bio')  # noqa: B009 - checked by _check_hooks
            buffered.flush()
            self._bio = WholeWrites(os.dup(buffered.fileno()))
            buffered.close()
            setattr(self._storage, 'bio', self._bio)  # noqa: B010
            self._header_end = self._bio.pos
            staged.rename(self.path)
            self._stage.rmdir()
        else:
            self._reconnect_sqlite(staged)
        self.connections: dict[str, Connection] = {}
        self.topic_counts: dict[str, int] = {}
        self.message_count = 0
        self.bytes_written = 0
        self.start_ns = 0
        self.end_ns = 0
        self._unflushed = 0
        self._entry_synced = False

    def _check_hooks(self) -> None:
        """Fail early if this rosbags version lacks the internals that make flushing possible."""
        st = self._storage
        ok = (
            hasattr(st, 'close_chunk') and hasattr(st, 'chunk') and hasattr(st, 'bio')
            if self.storage == 'mcap'
            else hasattr(st, 'conn') and hasattr(st, 'cursor')
        )
        if not ok:
            self._writer.abort()
            msg = (
                f'rosbags {type(st).__name__} lacks the flush hooks (close_chunk/bio or conn) '
                'this writer relies on (checked against rosbags 0.11.9); cannot bound crash loss'
            )
            raise BagError(msg)

    def _reconnect_sqlite(self, db_path: Path) -> None:
        """Swap rosbags' sqlite connection for one usable from any thread.

        rosbags opens it with sqlite3's default ``check_same_thread=True``, so a commit from the
        flusher thread, or a write from another executor thread, would raise. The owner
        serialises every call under its lock, which is what that check guards against. The
        schema was created in autocommit mode by rosbags, so nothing is pending here.
        """
        old = self._sql_conn()
        old.close()
        conn = sqlite3.connect(f'file:{db_path}', uri=True, check_same_thread=False)
        if not self.fsync:
            # Without fsync a commit need not reach the device: sqlite's own switch for that.
            conn.execute('PRAGMA synchronous=OFF')
        setattr(self._storage, 'conn', conn)  # noqa: B010 - rosbags internal, checked at open
        setattr(self._storage, 'cursor', conn.cursor())  # noqa: B010

    def _sql_conn(self) -> sqlite3.Connection:
        conn = getattr(self._storage, 'conn')  # noqa: B009 - rosbags internal, checked at open
        assert isinstance(conn, sqlite3.Connection)
        return conn

    def add(self, spec: TopicSpec) -> None:
        """Add a topic (its schema and channel go into the file before its first message)."""
        meta = spec.meta
        try:
            conn = self._writer.add_connection(
                meta.name,
                meta.msgtype,
                msgdef=spec.msgdef,
                rihs01=meta.rihs01,
                serialization_format=meta.serialization_format,
                offered_qos_profiles=list(meta.qos),
            )
        except WriterError as err:
            msg = f'cannot add topic {meta.name!r} to {self.path}: {err}'
            raise BagError(msg) from err
        self.connections[meta.name] = conn
        self.topic_counts[meta.name] = 0

    def write(self, topic: str, t_ns: int, data: bytes | memoryview) -> None:
        """Append one serialized message (no validation beyond what rosbags does)."""
        self._writer.write(self.connections[topic], t_ns, data)
        if self.message_count == 0:
            self.start_ns = self.end_ns = t_ns
        else:
            self.start_ns = min(self.start_ns, t_ns)
            self.end_ns = max(self.end_ns, t_ns)
        self.message_count += 1
        self.topic_counts[topic] += 1
        self.bytes_written += len(data) + RECORD_OVERHEAD_BYTES
        self._unflushed += 1

    def flush(self) -> PendingSync:
        """Hand every written message to the operating system.

        After this returns the messages survive the death of the process. Forcing them to the
        device (``fsync``) is left to the returned :class:`PendingSync`, so that the caller can
        run it without holding its lock (an fsync may take 100 ms on a busy disk).
        sqlite3 commits with its own fsyncs (``synchronous=FULL``) unless ``fsync`` is off.
        """
        pending = PendingSync()
        if not self._unflushed:
            return pending
        st = self._storage
        if self.storage == 'mcap':
            if getattr(st, 'chunk').msgs:  # noqa: B009 - rosbags internal, checked at open
                st.close_chunk()  # type: ignore[union-attr]
            bio = getattr(st, 'bio')  # noqa: B009
            bio.flush()
            if self.fsync:
                # A duplicate descriptor stays valid even if the file is closed meanwhile.
                pending.fds.append(os.dup(bio.fileno()))
        else:
            self._sql_conn().commit()
        if self.fsync and not self._entry_synced:
            # fsync of a file does not persist its directory entry: do that once per file.
            if self.storage == 'sqlite3':
                pending.dirs.append(self._stage)
            pending.dirs.append(self.path.parent)
            self._entry_synced = True
        self._unflushed = 0
        return pending

    def close(self, pending: PendingSync | None = None) -> FileMeta:
        """Finalise the file (MCAP summary and footer, sqlite3 commit); return its statistics.

        Args:
            pending: If given, the device sync of the closed file is added to it (to be run by
                the caller outside its lock); otherwise it is done here (when ``fsync``).
        """
        try:
            if self.storage == 'mcap':
                # rosbags writes a per-file metadata.yaml into its directory: give it one.
                self._stage.mkdir(exist_ok=True)
            self._writer.close()
            if self.storage == 'sqlite3':
                (self._stage / self.path.name).rename(self.path)
            (self._stage / METADATA_FILE).unlink(missing_ok=True)
            self._stage.rmdir()
        except (WriterError, OSError) as err:
            msg = f'cannot finalise bag file {self.path}: {err}'
            raise BagError(msg) from err
        if self.fsync:
            sync = PendingSync(fds=[os.open(self.path, os.O_RDONLY)], dirs=[self.path.parent])
            if pending is None:
                sync.run()
            else:
                pending.merge(sync)
        return self.file_meta()

    def abort(self) -> None:
        """Close the file handles without finalising (what a crash leaves, minus the tail)."""
        with contextlib.suppress(OSError):
            self._writer.abort()

    def check_folder(self) -> None:
        """Raise :class:`BagError` if the file or its folder was deleted or made read-only.

        An open descriptor keeps writing into a deleted file, and (as a non-root user) into a
        folder made read-only, without an error: only a look at the folder tells.
        """
        folder = self.path.parent
        if not folder.is_dir():
            msg = f'bag folder {folder} was deleted while recording'
            raise BagError(msg)
        if self._bio is not None and os.fstat(self._bio.fileno()).st_nlink == 0:
            msg = f'bag file {self.path} was deleted while recording'
            raise BagError(msg)
        if not os.access(folder, os.W_OK):
            msg = f'bag folder {folder} was made read-only while recording'
            raise BagError(msg)

    def finish_after_failure(self, copy_to: Path | None = None) -> tuple[FileMeta, int, str]:
        """Finalise the file after a failed write: (its statistics, messages lost, how).

        MCAP: the file is cut back to its last complete chunk; then the pending chunk and the
        summary are written again (all messages kept) or, if that fails too, the file is ended
        with a footer without summary (the pending chunk's messages are lost). sqlite3: the
        connection is closed (sqlite rolls back to the last commit, every flush).

        Args:
            copy_to: The folder was deleted: end the (unlinked, still open) file, then copy it
                to this path (the recreated folder).

        Raises:
            BagError: The file cannot be ended at all (run ``recover`` on the folder later).
        """
        handed = self.message_count
        if self._bio is None:
            self.abort()
            staged = self._stage / self.path.name
            try:
                if staged.is_file():
                    staged.replace(self.path)
                with contextlib.suppress(OSError):
                    shutil.rmtree(self._stage)
            except OSError as err:
                msg = f'cannot move {staged} to {self.path}: {err}'
                raise BagError(msg) from err
            meta = _file_meta_on_disk(self.path)
            return meta, max(0, handed - meta.message_count), 'sqlite3: rolled back to last commit'
        bio, st = self._bio, self._storage
        if copy_to is None:
            try:
                bio.truncate(mcap_data_end(st, self._header_end))
                meta = self.close()
            except (BagError, OSError):
                pass
            else:
                return meta, 0, 'pending chunk and summary written again after the failure'
        pending = sum(len(v) for v in getattr(st, 'chunk').msgs.values())  # noqa: B009
        try:
            seal_mcap(bio, mcap_data_end(st, self._header_end))
            if copy_to is not None:
                with open(f'/proc/self/fd/{bio.fileno()}', 'rb') as src, copy_to.open('xb') as out:
                    shutil.copyfileobj(src, out)
        except OSError as err:
            msg = f'cannot end bag file {self.path} after the failure: {err}'
            raise BagError(msg) from err
        finally:
            bio.close()
            with contextlib.suppress(OSError):
                shutil.rmtree(self._stage)
        meta = _file_meta_on_disk(copy_to or self.path)
        how = 'cut at its last complete chunk, footer without summary'
        return meta, max(pending, handed - meta.message_count), how

    def file_meta(self) -> FileMeta:
        """Statistics of what was written so far."""
        return FileMeta(
            path=self.path.name,
            message_count=self.message_count,
            start_ns=self.start_ns,
            end_ns=self.end_ns,
            topic_counts=dict(self.topic_counts),
        )


def _file_meta_on_disk(path: Path) -> FileMeta:
    """Statistics of a storage file as rosbags reads it (raises BagError if it cannot)."""
    from flapwing_sim.bagio import BagReadError, open_storage

    try:
        with open_storage(path) as reader:
            counts: dict[str, int] = {}
            for c in reader.connections:
                counts[c.topic] = counts.get(c.topic, 0) + c.msgcount
            total = reader.message_count
            start = reader.start_time if total else 0
            end = reader.end_time - 1 if total else 0
    except (BagReadError, OSError, ValueError, KeyError, AssertionError) as err:
        msg = f'{path} does not read back after the failure: {err}'
        raise BagError(msg) from err
    return FileMeta(path.name, total, start, end, counts)
