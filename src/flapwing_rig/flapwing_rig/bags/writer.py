"""Crash-bounded rosbag2 writer on rosbags: split files, periodic flush, one metadata.yaml.

Layout of a bag written by :class:`BagWriter` (the same as a split bag of ``ros2 bag record``)::

    <bag>/<bag>_0.mcap  <bag>/<bag>_1.mcap  ...  <bag>/metadata.yaml

rosbags' ``Writer`` writes exactly one storage file, ``<dir>/<dir>.<ext>``, holds MCAP messages
in a 1 MiB chunk in memory, commits sqlite3 only in ``close()``, and writes ``metadata.yaml`` only
in ``close()``. Therefore:

* each file of the bag is written by its own rosbags ``Writer`` (a *segment*) in a staging
  directory ``<bag>/<bag>_<i>/``; an MCAP file is moved to its final name right after it is
  created (the open descriptor keeps writing to it), a sqlite3 file when it is closed (its
  rollback journal lives beside it);
* every ``flush_interval_s`` the open segment is flushed: MCAP closes the pending chunk (rosbags'
  ``McapWriter.close_chunk``) and writes it out, sqlite3 commits. The messages are then with the
  operating system; with ``fsync`` they are also forced to the device (MCAP: after the lock is
  released, so writers never wait for the disk);
* a new segment starts when the open one reaches ``max_bag_size`` or ``max_bag_duration_s``;
* ``close()`` closes the last segment and writes one ``metadata.yaml`` listing all files.

Loss bound (docs/bags.md): a message whose :meth:`BagWriter.write` returned at wall time t is
with the OS by t + flush_interval_s + delta + T_flush (delta: flusher wake-up; T_flush: the
flush's locked part, a few ms). A SIGKILL at time T therefore loses at most the messages written
after T - flush_interval_s - delta - T_flush; with ``fsync`` a power loss adds the fsync time.
:func:`flapwing_rig.bags.recover.recover_bag` rebuilds the rest.
"""

from __future__ import annotations

import os
import re
import sqlite3
import threading
import time
from dataclasses import dataclass, field
from datetime import datetime
from pathlib import Path
from typing import TYPE_CHECKING

from rosbags.rosbag2 import CompressionFormat, CompressionMode, StoragePlugin, Writer, WriterError

from .errors import BagConfigError, BagError
from .metadata import (
    METADATA_FILE,
    STORAGE_SUFFIX,
    FileMeta,
    TopicMeta,
    build_metadata,
    fsync_dir,
    write_metadata,
)
from .typestore import flapwing_typestore, message_definition

if TYPE_CHECKING:
    from collections.abc import Mapping, Sequence
    from types import TracebackType

    from rosbags.interfaces import Connection, Qos
    from rosbags.typesys.store import Typestore

STORAGES: Mapping[str, StoragePlugin] = {
    'mcap': StoragePlugin.MCAP,
    'sqlite3': StoragePlugin.SQLITE3,
}
COMPRESSIONS = ('none', 'zstd')
# Bytes a storage adds per message, used for max_bag_size: the MCAP Message record header
# (opcode 1 + length 8 + channel id 2 + sequence 4 + log time 8 + publish time 8 = 31 B) plus its
# Message Index entry (timestamp 8 + offset 8 = 16 B), per the MCAP specification.
RECORD_OVERHEAD_BYTES = 47
# rosbag2's default output name: "rosbag2_" + local time (ros2bag/verb/record.py, Jazzy).
DEFAULT_NAME_FORMAT = 'rosbag2_%Y_%m_%d-%H_%M_%S'
_NS_PER_S = 1_000_000_000
_FILE_RE = re.compile(r'^(?P<stem>.+)_(?P<index>\d+)$')


def default_bag_name(now: datetime | None = None) -> str:
    """Return rosbag2's time-based bag name, e.g. ``'rosbag2_2025_01_31-14_05_09'`` (local)."""
    return (now or datetime.now()).strftime(DEFAULT_NAME_FORMAT)


def segment_index(path: Path) -> int | None:
    """Index ``i`` of a file or directory named ``<name>_<i>[.ext]``, or None."""
    match = _FILE_RE.match(path.name.split('.', 1)[0])
    return int(match['index']) if match else None


@dataclass(frozen=True)
class BagWriterOptions:
    """How a bag is stored, split and flushed.

    Attributes:
        storage: ``'mcap'`` (default, like rosbag2 since Iron) or ``'sqlite3'``.
        max_bag_size: Split when a file's payload plus record overhead reaches this [bytes];
            0 disables (rosbag2 ``--max-bag-size``).
        max_bag_duration_s: Split when a file spans this much message (log) time [s]; 0
            disables (rosbag2 ``--max-bag-duration``).
        flush_interval_s: Period of forced flushes [s], > 0; bounds the loss on a crash.
        fsync: Force each flush to the device (covers power loss, not only process death).
        compression: ``'none'`` or ``'zstd'`` (MCAP chunk compression; mcap storage only).
    """

    storage: str = 'mcap'
    max_bag_size: int = 0
    max_bag_duration_s: float = 0.0
    flush_interval_s: float = 1.0
    fsync: bool = True
    compression: str = 'none'

    def __post_init__(self) -> None:
        if self.storage not in STORAGES:
            msg = f'storage={self.storage!r} is not one of {sorted(STORAGES)}'
            raise BagConfigError(msg)
        if self.compression not in COMPRESSIONS:
            msg = f'compression={self.compression!r} is not one of {COMPRESSIONS}'
            raise BagConfigError(msg)
        if self.compression != 'none' and self.storage != 'mcap':
            msg = f'compression={self.compression!r} needs storage mcap (got {self.storage!r})'
            raise BagConfigError(msg)
        if self.max_bag_size < 0:
            msg = f'max_bag_size={self.max_bag_size} B must be >= 0 (0 = no size split)'
            raise BagConfigError(msg)
        if not 0.0 <= self.max_bag_duration_s < 1e9:  # also rejects NaN and inf
            msg = f'max_bag_duration_s={self.max_bag_duration_s} must be >= 0 (0 = no split)'
            raise BagConfigError(msg)
        if not 0.0 < self.flush_interval_s <= 3600.0:
            msg = f'flush_interval_s={self.flush_interval_s} must be in (0, 3600] s'
            raise BagConfigError(msg)


@dataclass(frozen=True)
class WrittenBag:
    """What :meth:`BagWriter.close` produced.

    Attributes:
        path: Bag directory.
        storage: ``'mcap'`` or ``'sqlite3'``.
        files: The storage files in order, with their statistics.
        topics: All topics.
        message_count: Messages in the bag.
    """

    path: Path
    storage: str
    files: tuple[FileMeta, ...]
    topics: tuple[TopicMeta, ...]
    message_count: int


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
        if storage == 'mcap':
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
        if self.storage == 'mcap':
            # rosbags writes a per-file metadata.yaml into its directory: give it one, drop it.
            self._stage.mkdir()
        try:
            self._writer.close()
        except (WriterError, OSError) as err:
            msg = f'cannot finalise bag file {self.path}: {err}'
            raise BagError(msg) from err
        if self.storage == 'sqlite3':
            (self._stage / self.path.name).rename(self.path)
        (self._stage / METADATA_FILE).unlink(missing_ok=True)
        self._stage.rmdir()
        if self.fsync:
            sync = PendingSync(fds=[os.open(self.path, os.O_RDONLY)], dirs=[self.path.parent])
            if pending is None:
                sync.run()
            else:
                pending.merge(sync)
        return self.file_meta()

    def abort(self) -> None:
        """Close the file handles without finalising (what a crash leaves, minus the tail)."""
        self._writer.abort()

    def file_meta(self) -> FileMeta:
        """Statistics of what was written so far."""
        return FileMeta(
            path=self.path.name,
            message_count=self.message_count,
            start_ns=self.start_ns,
            end_ns=self.end_ns,
            topic_counts=dict(self.topic_counts),
        )


class BagWriter:
    """Thread-safe rosbag2 writer for serialized messages with split and crash-loss bound.

    Typical use (the recorder hands over the CDR bytes it received with ``raw=True``)::

        with BagWriter('run1', options=BagWriterOptions(max_bag_duration_s=60)) as bag:
            bag.add_topic('/flapwing/rig/power', 'flapwing_msgs/msg/Power', qos=[make_qos()])
            bag.write('/flapwing/rig/power', receive_time_ns, cdr_bytes)

    Args:
        path: Bag directory to create (must not exist). None creates
            ``parent/rosbag2_YYYY_MM_DD-HH_MM_SS`` (local time).
        options: Storage, split and flush policy.
        typestore: Source of message definitions and type hashes for :meth:`add_topic`; None
            builds :func:`~flapwing_rig.bags.typestore.flapwing_typestore` when first needed.
        parent: Directory for the time-named bag when ``path`` is None (default: cwd).
        custom_data: String pairs stored in metadata.yaml ``custom_data``.

    Raises:
        BagConfigError: Invalid options or path.
    """

    def __init__(
        self,
        path: Path | str | None = None,
        *,
        options: BagWriterOptions | None = None,
        typestore: Typestore | None = None,
        parent: Path | str | None = None,
        custom_data: Mapping[str, str] | None = None,
    ) -> None:
        self.options = options or BagWriterOptions()
        if path is None:
            path = Path(parent or '.') / default_bag_name()
        self.path = Path(path)
        if not self.path.name or self.path.name in {'.', '..'}:
            msg = f'bag path {str(path)!r} must name a new directory'
            raise BagConfigError(msg)
        self.name = self.path.name
        self._typestore = typestore
        self._topics: dict[str, TopicSpec] = {}
        self._files: list[FileMeta] = []
        self._segment: SegmentWriter | None = None
        self._index = 0
        self._lock = threading.RLock()
        self._custom: dict[str, str] = {}
        for key, value in (custom_data or {}).items():
            self.set_custom_data(key, value)
        self._stop = threading.Event()
        self._flusher: threading.Thread | None = None
        self._last_flush = time.monotonic()
        self._pending = PendingSync()
        self._error: BagError | None = None
        self._max_duration_ns = round(self.options.max_bag_duration_s * _NS_PER_S)
        self._closed = False
        self._written: WrittenBag | None = None

    # -- lifecycle ---------------------------------------------------------------------------

    def open(self) -> BagWriter:
        """Create the bag directory and the first file; start the periodic flusher.

        Returns:
            self, for chaining.

        Raises:
            BagError: The directory exists already or cannot be created.
        """
        with self._lock:
            if self._segment is not None or self._closed:
                msg = f'bag {self.path} was already opened'
                raise BagError(msg)
            try:
                self.path.mkdir(parents=True, exist_ok=False)
            except FileExistsError:
                msg = f'{self.path} exists already; a bag is always written to a new directory'
                raise BagError(msg) from None
            except OSError as err:
                msg = f'cannot create bag directory {self.path}: {err}'
                raise BagError(msg) from err
            if self.options.fsync:
                fsync_dir(self.path.parent)
            self._open_segment()
            self._last_flush = time.monotonic()
        self._flusher = threading.Thread(
            target=self._flush_loop, name=f'bag-flush:{self.name}', daemon=True
        )
        self._flusher.start()
        return self

    def close(self) -> WrittenBag:
        """Close the last file and write metadata.yaml listing all files. Idempotent.

        Returns:
            What was written.
        """
        self._stop_flusher()
        with self._lock:
            if self._written is not None:
                return self._written
            if self._segment is None:
                raise self._not_open_error()
            pending, self._pending = self._pending, PendingSync()
            self._run_sync(pending)
            self._files.append(self._segment.close())
            self._segment = None
            self._closed = True
            topics = tuple(s.meta for s in self._topics.values())
            metadata = build_metadata(
                self.options.storage, topics, self._files, custom_data=self._custom
            )
            write_metadata(self.path, metadata, fsync=self.options.fsync)
            self._written = WrittenBag(
                path=self.path,
                storage=self.options.storage,
                files=tuple(self._files),
                topics=topics,
                message_count=sum(f.message_count for f in self._files),
            )
            return self._written

    def abort(self) -> None:
        """Stop without finalising: no footer, no metadata.yaml (a crash, for recovery tests)."""
        self._stop_flusher()
        with self._lock:
            if self._segment is not None:
                self._segment.abort()
                self._segment = None
            self._closed = True
            for fd in self._pending.fds:
                os.close(fd)
            self._pending = PendingSync()

    def __enter__(self) -> BagWriter:
        return self.open()

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        # Finalise even after an error: what was recorded stays a complete, readable bag.
        if not self._closed and self._segment is not None:
            self.close()

    # -- topics and messages -----------------------------------------------------------------

    def add_topic(
        self,
        topic: str,
        msgtype: str,
        *,
        qos: Sequence[Qos] = (),
        msgdef: str | None = None,
        rihs01: str | None = None,
        serialization_format: str = 'cdr',
    ) -> None:
        """Declare a topic before its first :meth:`write`. Repeating an identical call is a no-op.

        Args:
            topic: Topic name.
            msgtype: Full type name, e.g. ``'geometry_msgs/msg/WrenchStamped'``.
            qos: Offered QoS profiles of the topic's publishers (see :func:`make_qos`).
            msgdef: rosbag2 message definition text (``ros2msg``, dependencies appended); None
                takes it from the typestore.
            rihs01: RIHS01 type hash; None takes it from the typestore. Give both or neither
                unless the typestore knows the type.
            serialization_format: ``'cdr'``.

        Raises:
            BagError: The topic exists with another type/QoS, or the bag is closed.
            MessageDefinitionError: The typestore does not know ``msgtype``.
        """
        if msgdef is None or rihs01 is None:
            gen_def, gen_hash = message_definition(self._get_typestore(), msgtype)
            msgdef = gen_def if msgdef is None else msgdef
            rihs01 = gen_hash if rihs01 is None else rihs01
        spec = TopicSpec(
            TopicMeta(topic, msgtype, rihs01, tuple(qos), serialization_format), msgdef
        )
        with self._lock:
            self._check_open()
            have = self._topics.get(topic)
            if have is not None:
                if have == spec:
                    return
                msg = (
                    f'topic {topic!r} already added as {have.meta.msgtype} with other '
                    f'definition or QoS; cannot add it as {msgtype}'
                )
                raise BagError(msg)
            assert self._segment is not None
            self._segment.add(spec)
            self._topics[topic] = spec

    def write(self, topic: str, t_ns: int, data: bytes | memoryview) -> None:
        """Append one serialized (CDR) message; safe to call from several threads.

        Args:
            topic: A topic declared with :meth:`add_topic`.
            t_ns: Log (receive) time [ns since epoch], >= 0.
            data: Serialized message exactly as received (4-byte CDR header included).

        Raises:
            BagError: Unknown topic, or the bag is not open.
        """
        with self._lock:
            seg = self._segment
            if seg is None:
                raise self._not_open_error()
            self._raise_background_error()
            if topic not in seg.connections:
                msg = f'topic {topic!r} was not added to bag {self.path} (add_topic first)'
                raise BagError(msg)
            if seg.message_count and self._should_split(seg, t_ns, len(data)):
                self._rotate()
                seg = self._segment
                assert seg is not None
            try:
                seg.write(topic, t_ns, data)
            except OSError as err:  # e.g. disk full while rosbags writes a full chunk
                msg = f'cannot write to bag file {seg.path}: {err}'
                raise BagError(msg) from err
            # Belt and braces with the flusher thread: a busy writer flushes on time even if
            # the flusher is starved of the GIL.
            if time.monotonic() - self._last_flush >= self.options.flush_interval_s:
                self._flush_locked()
            if not self._pending.fds and not self._pending.dirs:
                return
            pending, self._pending = self._pending, PendingSync()
        self._run_sync(pending)

    def flush(self) -> None:
        """Force everything written so far to the file (and the device, if ``fsync``) now."""
        with self._lock:
            if self._segment is not None:
                self._raise_background_error()
                self._flush_locked()
            pending, self._pending = self._pending, PendingSync()
        self._run_sync(pending)

    def split(self) -> bool:
        """Close the open file now and continue in a new one (rosbag2's ``~/split_bagfile``).

        Returns:
            True if a new file was started; False if the open file has no message yet (an
            empty file is never closed, so repeated requests do not litter the bag).

        Raises:
            BagError: The bag is not open, or a background flush failed.
        """
        with self._lock:
            seg = self._segment
            if seg is None:
                raise self._not_open_error()
            self._raise_background_error()
            if not seg.message_count:
                return False
            self._rotate()
            pending, self._pending = self._pending, PendingSync()
        self._run_sync(pending)
        return True

    def set_custom_data(self, key: str, value: str) -> None:
        """Set a ``custom_data`` entry of metadata.yaml (strings only)."""
        if not isinstance(key, str) or not isinstance(value, str):
            msg = f'custom_data entries must be str -> str, got {key!r}: {value!r}'
            raise BagConfigError(msg)
        with self._lock:
            self._custom[key] = value

    # -- introspection -----------------------------------------------------------------------

    @property
    def is_open(self) -> bool:
        """True between :meth:`open` and :meth:`close`/:meth:`abort`."""
        return self._segment is not None

    @property
    def topics(self) -> dict[str, TopicMeta]:
        """Declared topics by name."""
        with self._lock:
            return {name: s.meta for name, s in self._topics.items()}

    @property
    def message_counts(self) -> dict[str, int]:
        """Messages written per topic so far (all files)."""
        with self._lock:
            counts = dict.fromkeys(self._topics, 0)
            files = [*self._files, *([self._segment.file_meta()] if self._segment else [])]
            for f in files:
                for name, n in f.topic_counts.items():
                    counts[name] = counts.get(name, 0) + n
            return counts

    @property
    def file_paths(self) -> list[Path]:
        """Storage files so far, closed ones first, the open one last."""
        with self._lock:
            paths = [self.path / f.path for f in self._files]
            if self._segment is not None:
                paths.append(self._segment.path)
            return paths

    # -- internals ---------------------------------------------------------------------------

    def _get_typestore(self) -> Typestore:
        if self._typestore is None:
            self._typestore = flapwing_typestore()
        return self._typestore

    def _not_open_error(self) -> BagError:
        state = 'closed' if self._closed else 'not opened'
        return BagError(f'bag {self.path} is {state}')

    def _check_open(self) -> None:
        if self._segment is None:
            raise self._not_open_error()

    def _open_segment(self) -> None:
        seg = SegmentWriter(
            self.path,
            f'{self.name}_{self._index}',
            self.options.storage,
            compression=self.options.compression,
            fsync=self.options.fsync,
        )
        for spec in self._topics.values():
            seg.add(spec)
        self._segment = seg
        self._index += 1

    def _should_split(self, seg: SegmentWriter, t_ns: int, size: int) -> bool:
        opts = self.options
        if opts.max_bag_size and seg.bytes_written + size + RECORD_OVERHEAD_BYTES > (
            opts.max_bag_size
        ):
            return True
        return bool(self._max_duration_ns and t_ns - seg.start_ns >= self._max_duration_ns)

    def _rotate(self) -> None:
        assert self._segment is not None
        self._files.append(self._segment.close(self._pending))
        self._segment = None
        self._open_segment()
        self._last_flush = time.monotonic()

    def _flush_locked(self) -> None:
        assert self._segment is not None
        try:
            self._pending.merge(self._segment.flush())
        except OSError as err:
            msg = f'cannot flush bag file {self._segment.path}: {err}'
            raise BagError(msg) from err
        self._last_flush = time.monotonic()

    def _flush_loop(self) -> None:
        interval = self.options.flush_interval_s
        while True:
            with self._lock:
                due = self._last_flush + interval
            if self._stop.wait(max(0.0, due - time.monotonic())):
                return
            with self._lock:
                if self._segment is None:
                    return
                if time.monotonic() - self._last_flush >= interval:
                    try:
                        self._flush_locked()
                    except BagError as err:
                        # Keep the thread alive; the next write() or flush() raises this.
                        self._error = self._error or err
                        self._last_flush = time.monotonic()
                pending, self._pending = self._pending, PendingSync()
            try:
                self._run_sync(pending)
            except BagError as err:
                with self._lock:
                    self._error = self._error or err

    def _run_sync(self, pending: PendingSync) -> None:
        """Force data to the device outside the lock, so writers never wait for a disk."""
        try:
            pending.run()
        except OSError as err:
            msg = f'cannot sync bag {self.path} to disk: {err}'
            raise BagError(msg) from err

    def _raise_background_error(self) -> None:
        err, self._error = self._error, None
        if err is not None:
            raise err

    def _stop_flusher(self) -> None:
        self._stop.set()
        thread, self._flusher = self._flusher, None
        if thread is not None and thread is not threading.current_thread():
            thread.join()
