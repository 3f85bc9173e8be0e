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

A full disk, a deleted or a read-only bag folder (docs/bags.md "Disk full"): the first failed
write stops the bag (every later ``write`` raises the same :class:`BagError`); ``close()`` then
releases the space reserve (:class:`~flapwing_rig.bags.failsafe.SpaceReserve`, ``reserve_bytes``),
cuts the open MCAP file back to its last complete chunk, writes the pending chunk and the summary
again (or, if even that does not fit, a footer without summary) and writes ``metadata.yaml``: the
bag reads with every message handed over before the failure, or says how many were lost.

Loss bound (docs/bags.md): a message whose :meth:`BagWriter.write` returned at wall time t is
with the OS by t + flush_interval_s + delta + T_flush (delta: flusher wake-up; T_flush: the
flush's locked part, a few ms). A SIGKILL at time T therefore loses at most the messages written
after T - flush_interval_s - delta - T_flush; with ``fsync`` a power loss adds the fsync time.
:func:`flapwing_rig.bags.recover.recover_bag` rebuilds the rest.
"""

from __future__ import annotations

import contextlib
import os
import re
import shutil
import threading
import time
from dataclasses import dataclass
from datetime import datetime
from pathlib import Path
from typing import TYPE_CHECKING

from .errors import BagConfigError, BagError
from .failsafe import RESERVE_FILE, SpaceReserve
from .metadata import (
    METADATA_FILE,
    STORAGE_SUFFIX,
    FileMeta,
    TopicMeta,
    build_metadata,
    fsync_dir,
    write_metadata,
)
from .segment import (
    RECORD_OVERHEAD_BYTES,
    STORAGES,
    PendingSync,
    SegmentWriter,
    TopicSpec,
)
from .typestore import flapwing_typestore, message_definition

__all__ = [
    'COMPRESSIONS',
    'DEFAULT_RESERVE_BYTES',
    'MIN_BAG_SIZE',
    'RECORD_OVERHEAD_BYTES',
    'STORAGES',
    'BagWriter',
    'BagWriterOptions',
    'PendingSync',
    'SegmentWriter',
    'TopicSpec',
    'WrittenBag',
    'default_bag_name',
    'segment_index',
]

if TYPE_CHECKING:
    from collections.abc import Mapping, Sequence
    from types import TracebackType

    from rosbags.interfaces import Qos
    from rosbags.typesys.store import Typestore

COMPRESSIONS = ('none', 'zstd')
# rosbag2's default output name: "rosbag2_" + local time (ros2bag/verb/record.py, Jazzy).
DEFAULT_NAME_FORMAT = 'rosbag2_%Y_%m_%d-%H_%M_%S'
# Smallest max_bag_size [B]: below this a file holds little beyond its header, schemas and
# summary (a few kB for the flapwing topics), so a split every few messages would be the result.
MIN_BAG_SIZE = 16384
# Default space reserve [B]: more than one MCAP chunk (rosbags closes a chunk at 1 MiB; the
# flush closes it every flush_interval_s before that) plus footer and metadata.yaml.
DEFAULT_RESERVE_BYTES = 2 * 1024 * 1024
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
        reserve_bytes: Space kept free in the bag folder's file system while recording and
            released when a write fails, so the bag can still be finalised [bytes]; 0 = none.
    """

    storage: str = 'mcap'
    max_bag_size: int = 0
    max_bag_duration_s: float = 0.0
    flush_interval_s: float = 1.0
    fsync: bool = True
    compression: str = 'none'
    reserve_bytes: int = DEFAULT_RESERVE_BYTES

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
        if 0 < self.max_bag_size < MIN_BAG_SIZE:
            msg = (
                f'max_bag_size={self.max_bag_size} B is below the minimum {MIN_BAG_SIZE} B '
                '(0 = no size split)'
            )
            raise BagConfigError(msg)
        if not 0 <= self.reserve_bytes <= 1 << 30:
            msg = f'reserve_bytes={self.reserve_bytes} B must be in [0, 1 GiB] (0 = no reserve)'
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
        failure: The write error that stopped the bag early ('' if none).
        lost_messages: Messages handed to :meth:`BagWriter.write` that are not in the bag
            (only after a failure: the pending chunk did not fit even after the reserve).
        note: How the bag was finalised after a failure ('' if normally).
    """

    path: Path
    storage: str
    files: tuple[FileMeta, ...]
    topics: tuple[TopicMeta, ...]
    message_count: int
    failure: str = ''
    lost_messages: int = 0
    note: str = ''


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
        overwrite: Replace an existing ``path`` if it holds a bag (or nothing); a folder with
            other files is never deleted.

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
        overwrite: bool = False,
    ) -> None:
        self.options = options or BagWriterOptions()
        self.overwrite = overwrite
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
        self._failure: BagError | None = None
        self._reserve: SpaceReserve | None = None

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
            parent = self.path.parent
            if not parent.is_dir():
                msg = f'cannot create bag directory {self.path}: {parent} does not exist'
                raise BagError(msg)
            if self.path.exists() and self.overwrite:
                _remove_old_bag(self.path)
            try:
                self.path.mkdir(exist_ok=False)
            except FileExistsError:
                msg = (
                    f'{self.path} exists already; a bag is always written to a new directory '
                    '(overwrite replaces an old bag)'
                )
                raise BagError(msg) from None
            except OSError as err:
                msg = f'cannot create bag directory {self.path}: {err}'
                raise BagError(msg) from err
            try:
                if self.options.fsync:
                    fsync_dir(self.path.parent)
                self._reserve = SpaceReserve(self.path, self.options.reserve_bytes)
                self._open_segment()
            except (BagError, OSError) as err:
                shutil.rmtree(self.path, ignore_errors=True)
                if isinstance(err, BagError):
                    raise
                msg = f'cannot create bag {self.path}: {err}'
                raise BagError(msg) from err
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
            if self._segment is None and (self._failure is None or self._closed):
                raise self._not_open_error()
            if self._failure is None:
                assert self._segment is not None
                try:
                    pending, self._pending = self._pending, PendingSync()
                    self._run_sync(pending)
                    self._segment.check_folder()
                    self._files.append(self._segment.close())
                    self._segment = None
                    self._written = self._write_metadata()
                except (BagError, OSError) as err:
                    self._failure = err if isinstance(err, BagError) else BagError(str(err))
                else:
                    self._closed = True
                    if self._reserve is not None:
                        self._reserve.release()
                    return self._written
            return self._close_after_failure(self._failure)

    def _write_metadata(self, **extra: str | int) -> WrittenBag:
        topics = tuple(s.meta for s in self._topics.values())
        metadata = build_metadata(
            self.options.storage, topics, self._files, custom_data=self._custom
        )
        try:
            write_metadata(self.path, metadata, fsync=self.options.fsync)
        except OSError as err:
            msg = f'cannot write {self.path / METADATA_FILE}: {err}'
            raise BagError(msg) from err
        return WrittenBag(
            path=self.path,
            storage=self.options.storage,
            files=tuple(self._files),
            topics=topics,
            message_count=sum(f.message_count for f in self._files),
            **extra,  # type: ignore[arg-type]
        )

    def _close_after_failure(self, failure: BagError) -> WrittenBag:
        """Finalise what a failed bag holds (lock held); raise BagError if it cannot."""
        self._closed = True
        for fd in self._pending.fds:
            with contextlib.suppress(OSError):
                os.close(fd)
        self._pending = PendingSync()
        if self._reserve is not None:
            self._reserve.release()
        seg, self._segment = self._segment, None
        notes: list[str] = []
        copy_to = None
        if not self.path.is_dir():
            try:
                self.path.mkdir()
            except OSError as err:
                if seg is not None:
                    seg.abort()
                msg = f'{failure}; cannot recreate {self.path}: {err}'
                raise BagError(msg) from err
            if self._files:
                notes.append(f'{len(self._files)} file(s) closed before the deletion are gone')
            self._files = []
            if seg is not None:
                copy_to = seg.path
        lost = 0
        if seg is not None and seg.message_count:
            meta, lost, how = seg.finish_after_failure(copy_to)
            self._files.append(meta)
            notes.append(f'{meta.path}: {how}')
        elif seg is not None:
            seg.abort()
            with contextlib.suppress(OSError):
                seg.path.unlink(missing_ok=True)
                shutil.rmtree(seg.path.parent / seg.path.stem, ignore_errors=True)
        try:
            self._written = self._write_metadata(
                failure=str(failure), lost_messages=lost, note='; '.join(notes)
            )
        except BagError as err:
            msg = f'{failure}; {err}: run `recover {self.path}` once the disk is writable'
            raise BagError(msg) from err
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
            if self._reserve is not None:
                self._reserve.release()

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
            if self._failure is not None:
                raise self._failure
            if topic not in seg.connections:
                msg = f'topic {topic!r} was not added to bag {self.path} (add_topic first)'
                raise BagError(msg)
            try:
                self._raise_background_error()
                if seg.message_count and self._should_split(seg, t_ns, len(data)):
                    self._rotate()
                    seg = self._segment
                    assert seg is not None
                try:
                    seg.write(topic, t_ns, data)
                except OSError as err:  # e.g. disk full while rosbags writes a full chunk
                    msg = f'cannot write to bag file {seg.path}: {err}'
                    raise BagError(msg) from err
                # Belt and braces with the flusher thread: a busy writer flushes on time even
                # if the flusher is starved of the GIL.
                if time.monotonic() - self._last_flush >= self.options.flush_interval_s:
                    self._flush_locked()
            except BagError as err:
                self._failure = err
                raise
            if not self._pending.fds and not self._pending.dirs:
                return
            pending, self._pending = self._pending, PendingSync()
        self._run_sync(pending)

    def flush(self) -> None:
        """Force everything written so far to the file (and the device, if ``fsync``) now."""
        with self._lock:
            if self._failure is not None:
                raise self._failure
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
            if self._failure is not None:
                raise self._failure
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
        try:
            self._segment.check_folder()
            self._files.append(self._segment.close(self._pending))
            self._segment = None
            self._open_segment()
        except BagError as err:
            self._failure = self._failure or err
            raise
        self._last_flush = time.monotonic()

    def _flush_locked(self) -> None:
        assert self._segment is not None
        try:
            self._segment.check_folder()
            self._pending.merge(self._segment.flush())
        except BagError as err:
            self._failure = self._failure or err
            raise
        except OSError as err:
            msg = f'cannot flush bag file {self._segment.path}: {err}'
            self._failure = self._failure or BagError(msg)
            raise self._failure from err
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
                        self._failure = self._failure or err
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
            self._failure = self._failure or BagError(msg)
            raise BagError(msg) from err

    def _raise_background_error(self) -> None:
        err, self._error = self._error, None
        if err is not None:
            raise err

    @property
    def failure(self) -> BagError | None:
        """The write error that stopped the bag, if any (later writes raise it)."""
        return self._failure

    def _stop_flusher(self) -> None:
        self._stop.set()
        thread, self._flusher = self._flusher, None
        if thread is not None and thread is not threading.current_thread():
            thread.join()


_BAG_LEFTOVERS = (METADATA_FILE, f'.{METADATA_FILE}.tmp', RESERVE_FILE)


def _remove_old_bag(path: Path) -> None:
    """Delete an old bag at ``path`` (``overwrite``); refuse a folder holding anything else."""
    if not path.is_dir():
        msg = f'{path} exists and is not a bag directory; not overwriting it'
        raise BagError(msg)
    suffixes = tuple(STORAGE_SUFFIX.values())
    foreign = []
    for entry in path.iterdir():
        name = entry.name
        if entry.is_dir():
            if segment_index(entry) is None or any(
                not p.name.endswith((*suffixes, '.yaml', '-journal')) for p in entry.iterdir()
            ):
                foreign.append(name)
        elif name not in _BAG_LEFTOVERS and not name.split('.truncated')[0].endswith(suffixes):
            foreign.append(name)
    if foreign:
        msg = (
            f'{path} holds files that are not part of a bag ({sorted(foreign)[:5]}); '
            'overwrite deletes only an old bag'
        )
        raise BagError(msg)
    try:
        shutil.rmtree(path)
    except OSError as err:
        msg = f'cannot delete the old bag {path} (overwrite): {err}'
        raise BagError(msg) from err
