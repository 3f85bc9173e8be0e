"""Rebuild a readable bag from what a killed recorder left on disk.

A :class:`~flapwing_rig.bags.writer.BagWriter` killed by SIGKILL or a power loss leaves its
closed files intact, the open file without summary/footer (MCAP) or with only the committed
transactions (sqlite3), and no ``metadata.yaml``. :func:`recover_bag`

1. keeps every file that rosbags reads as it is;
2. salvages a truncated MCAP file with :class:`mcap.stream_reader.StreamReader`, record by record,
   stopping at the first incomplete or inconsistent record, and rewrites the salvaged messages
   into a valid file of the same name (the original is kept as ``<name>.truncated`` unless told
   otherwise);
3. opens a sqlite3 file read-write once so that sqlite rolls back an interrupted transaction;
4. moves files out of the writer's staging directories and writes ``metadata.yaml``;
5. re-opens the result with rosbags and checks the message count.
"""

from __future__ import annotations

import shutil
import sqlite3
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, TYPE_CHECKING

from mcap.exceptions import EndOfFile, McapError
from mcap.records import Channel, Message, Schema
from mcap.stream_reader import StreamReader
from rosbags.interfaces import MessageDefinitionFormat
from rosbags.rosbag2 import ReaderError
from rosbags.rosbag2.metadata import parse_qos
from rosbags.typesys import Stores, TypesysError, get_types_from_msg, get_typestore

from flapwing_sim.bagio import BagReadError, open_storage

from .errors import BagError
from .failsafe import RESERVE_FILE
from .metadata import (
    METADATA_FILE,
    STORAGE_SUFFIX,
    FileMeta,
    TopicMeta,
    build_metadata,
    load_metadata,
)
from .metadata import write_metadata as _write_metadata
from .writer import SegmentWriter, TopicSpec, segment_index

if TYPE_CHECKING:
    from collections.abc import Iterator, Mapping

    from rosbags.interfaces import Connection

BACKUP_SUFFIX = '.truncated'
_SUFFIX_STORAGE = {v: k for k, v in STORAGE_SUFFIX.items()}
# A CDR payload starts with a 4-byte encapsulation header: 00 00 (CDR_BE) or 00 01 (CDR_LE),
# then two option bytes (OMG DDS-XTypes 1.3, 7.6.3.1.2). Anything else is not a ROS 2 message.
_CDR_IDS = (b'\x00\x00', b'\x00\x01')


@dataclass(frozen=True)
class RecoveredFile:
    """Outcome for one storage file.

    Attributes:
        path: File name in the bag directory after recovery.
        status: ``'intact'`` (read as is), ``'salvaged'`` (rewritten from a truncated file),
            ``'empty'`` (nothing salvageable; not listed in metadata.yaml) or
            ``'unreadable'`` (could not be opened; left alone, not listed).
        message_count: Messages in the file after recovery.
        topic_counts: Messages per topic.
        start_ns: First message (log) time [ns]; 0 if empty.
        end_ns: Last message (log) time [ns]; 0 if empty.
        lost_bytes: Bytes of the original file after the last salvaged record.
        note: Why salvage stopped, or why the file is unreadable.
    """

    path: str
    status: str
    message_count: int
    topic_counts: Mapping[str, int] = field(default_factory=dict)
    start_ns: int = 0
    end_ns: int = 0
    lost_bytes: int = 0
    note: str = ''


@dataclass(frozen=True)
class RecoveryReport:
    """What :func:`recover_bag` did.

    Attributes:
        path: Bag directory.
        storage: ``'mcap'`` or ``'sqlite3'``.
        was_complete: The bag already had a valid metadata.yaml; nothing was changed.
        files: Per-file outcomes, in bag order.
        topics: Topics of the recovered bag.
        topic_counts: Messages per topic in the recovered bag.
        message_count: Messages in the recovered bag.
        backups: Original truncated files kept beside the bag's files.
    """

    path: Path
    storage: str
    was_complete: bool
    files: tuple[RecoveredFile, ...]
    topics: tuple[TopicMeta, ...]
    topic_counts: Mapping[str, int]
    message_count: int
    backups: tuple[Path, ...] = ()

    def to_dict(self) -> dict[str, object]:
        """Plain-data form (JSON-serialisable)."""
        return {
            'path': str(self.path),
            'storage': self.storage,
            'was_complete': self.was_complete,
            'message_count': self.message_count,
            'topic_counts': dict(self.topic_counts),
            'files': [
                {
                    'path': f.path,
                    'status': f.status,
                    'message_count': f.message_count,
                    'topic_counts': dict(f.topic_counts),
                    'start_ns': f.start_ns,
                    'end_ns': f.end_ns,
                    'lost_bytes': f.lost_bytes,
                    'note': f.note,
                }
                for f in self.files
            ],
            'backups': [str(p) for p in self.backups],
        }

    def format(self) -> str:
        """Human-readable summary (one line per file and per topic)."""
        head = 'already complete, nothing to do' if self.was_complete else 'recovered'
        lines = [f'{self.path}: {head} ({self.storage}, {self.message_count} messages)']
        for f in self.files:
            extra = f', {f.lost_bytes} B lost' if f.lost_bytes else ''
            note = f' [{f.note}]' if f.note else ''
            lines.append(f'  {f.path:<40} {f.status:<10} {f.message_count:>9} msgs{extra}{note}')
        width = max((len(t) for t in self.topic_counts), default=5)
        lines.append('  topics:')
        lines.extend(f'    {t:<{width}}  {n:>9}' for t, n in self.topic_counts.items())
        lines.extend(f'  kept original: {p}' for p in self.backups)
        return '\n'.join(lines)


class _StrictIO:
    """File wrapper whose short reads raise, so a truncated record is never parsed as whole.

    ``mcap``'s stream reader treats a short read as data; a record cut by the crash would then
    come out shortened instead of failing.
    """

    def __init__(self, raw: IO[bytes]) -> None:
        self._raw = raw
        self.consumed = 0

    def read(self, size: int = -1) -> bytes:
        data = self._raw.read(size)
        if size > 0 and len(data) != size:
            raise EndOfFile
        self.consumed += len(data)
        return data


def _rihs01(msgtype: str, msgdef: str) -> str:
    """RIHS01 hash computed from an embedded ``ros2msg`` definition ('' if it does not parse)."""
    try:
        store = get_typestore(Stores.EMPTY)
        store.register(get_types_from_msg(msgdef, msgtype))
        return store.hash_rihs01(msgtype)
    except (TypesysError, KeyError, ValueError):
        return ''


@dataclass
class _FileState:
    """Connections and per-topic counts gathered from one file."""

    specs: dict[tuple[str, str], TopicSpec] = field(default_factory=dict)
    counts: dict[str, int] = field(default_factory=dict)


def _specs_from_connections(connections: list[Connection]) -> dict[tuple[str, str], TopicSpec]:
    specs: dict[tuple[str, str], TopicSpec] = {}
    for conn in connections:
        msgdef = conn.msgdef.data if conn.msgdef.format == MessageDefinitionFormat.MSG else ''
        rihs01 = conn.digest or (_rihs01(conn.msgtype, msgdef) if msgdef else '')
        qos = tuple(getattr(conn.ext, 'offered_qos_profiles', ()))
        fmt = getattr(conn.ext, 'serialization_format', 'cdr')
        meta = TopicMeta(conn.topic, conn.msgtype, rihs01, qos, fmt)
        specs.setdefault((conn.topic, conn.msgtype), TopicSpec(meta, msgdef))
    return specs


def _read_intact(path: Path) -> tuple[RecoveredFile, _FileState] | None:
    """Statistics of a file rosbags can open as it is, or None if it cannot."""
    try:
        with open_storage(path) as reader:
            conns = list(reader.connections)
            counts: dict[str, int] = {}
            for c in conns:
                counts[c.topic] = counts.get(c.topic, 0) + c.msgcount
            total = reader.message_count
            start = reader.start_time if total else 0
            end = reader.end_time - 1 if total else 0
    except (BagReadError, ReaderError, OSError, ValueError, KeyError, AssertionError):
        return None
    state = _FileState(_specs_from_connections(conns), counts)
    return RecoveredFile(path.name, 'intact', total, counts, start, end), state


@dataclass(frozen=True)
class _End:
    """Last item of :func:`_iter_salvage`: why reading stopped and how much was usable."""

    reason: str
    good_bytes: int


def _iter_salvage(source: Path) -> Iterator[Schema | Channel | Message | _End]:
    """Yield the complete records of a possibly truncated MCAP file, then an :class:`_End`."""
    with source.open('rb') as raw:
        strict = _StrictIO(raw)
        good = 0
        try:
            for record in StreamReader(strict).records:  # type: ignore[arg-type]
                good = strict.consumed
                if isinstance(record, (Schema, Channel, Message)):
                    yield record
        except McapError as err:
            yield _End(f'truncated after byte {good} ({type(err).__name__})', good)
        except (ValueError, UnicodeDecodeError, OverflowError, MemoryError) as err:
            yield _End(f'corrupt record after byte {good} ({err})', good)
        else:
            yield _End('', strict.consumed)


def _salvage_mcap(
    source: Path, bag_dir: Path, stem: str, *, fsync: bool
) -> tuple[RecoveredFile, _FileState]:
    """Rewrite the complete messages of ``source`` into a valid ``bag_dir/<stem>.mcap``."""
    schemas: dict[int, Schema] = {}
    channels: dict[int, str] = {}  # channel id -> topic
    state = _FileState()
    size = source.stat().st_size
    writer = SegmentWriter(bag_dir, stem, 'mcap', fsync=fsync)
    note = ''
    good = 0
    start = end = total = 0
    for item in _iter_salvage(source):
        if isinstance(item, _End):
            note, good = item.reason, item.good_bytes
            break
        if isinstance(item, Schema):
            schemas[item.id] = item
        elif isinstance(item, Channel):
            if item.topic in writer.connections:  # the same topic again (another file/chunk)
                channels[item.id] = item.topic
                continue
            schema = schemas.get(item.schema_id)
            if schema is None:
                note = f'channel {item.topic!r} without schema; stopped'
                break
            msgdef = schema.data.decode('utf-8') if schema.encoding == 'ros2msg' else ''
            qos = tuple(parse_qos(item.metadata.get('offered_qos_profiles', '')))
            meta = TopicMeta(
                item.topic, schema.name, _rihs01(schema.name, msgdef), qos, item.message_encoding
            )
            spec = TopicSpec(meta, msgdef)
            writer.add(spec)
            state.specs[(item.topic, schema.name)] = spec
            channels[item.id] = item.topic
        else:
            topic = channels.get(item.channel_id)
            if topic is None or len(item.data) < 4 or item.data[:2] not in _CDR_IDS:
                note = f'inconsistent message record at log time {item.log_time}; stopped'
                break
            writer.write(topic, item.log_time, item.data)
            start = item.log_time if total == 0 else min(start, item.log_time)
            end = max(end, item.log_time)
            total += 1
    lost = max(0, size - good)
    if total == 0:
        writer.abort()
        writer.path.unlink(missing_ok=True)
        return RecoveredFile(writer.path.name, 'empty', 0, lost_bytes=lost, note=note), state
    meta_out = writer.close()
    state.counts = dict(meta_out.topic_counts)
    outcome = RecoveredFile(
        meta_out.path, 'salvaged', total, state.counts, start, end, lost_bytes=lost, note=note
    )
    return outcome, state


def _find_storage_files(bag_dir: Path) -> list[tuple[Path, str]]:
    """Storage files of a bag: ``(path, stem)`` for top-level files and staging directories."""
    found: list[tuple[Path, str]] = []
    for suffix in STORAGE_SUFFIX.values():
        found.extend((p, p.stem) for p in bag_dir.glob(f'*{suffix}') if p.is_file())
    for sub in bag_dir.iterdir():
        if sub.is_dir():
            for suffix in STORAGE_SUFFIX.values():
                staged = sub / f'{sub.name}{suffix}'
                if staged.is_file():
                    found.append((staged, sub.name))

    def order(item: tuple[Path, str]) -> tuple[int, str]:
        idx = segment_index(Path(item[1]))
        return (idx if idx is not None else -1, item[1])

    return sorted(found, key=order)


def _bag_is_complete(bag_dir: Path, files: list[tuple[Path, str]]) -> bool:
    """True if metadata.yaml reads, lists every storage file, and no file is staged."""
    info = load_metadata(bag_dir)
    if info is None or any(p.parent != bag_dir for p, _ in files):
        return False
    listed = {bag_dir / Path(str(x)).name for x in info.get('relative_file_paths', [])}
    if {p for p, _ in files} != listed:
        return False
    try:
        with open_storage(bag_dir) as reader:
            _ = reader.message_count
    except (BagReadError, ReaderError, OSError, ValueError, KeyError, AssertionError):
        return False
    return True


def _complete_report(bag_dir: Path) -> RecoveryReport:
    info = load_metadata(bag_dir)
    assert info is not None
    files = tuple(
        RecoveredFile(
            Path(f['path']).name,
            'intact',
            int(f['message_count']),
            start_ns=(t0 := int(f['starting_time']['nanoseconds_since_epoch'])),
            end_ns=t0 + int(f['duration']['nanoseconds']),
        )
        for f in info.get('files', [])
    )
    with open_storage(bag_dir) as reader:
        counts: dict[str, int] = {}
        for c in reader.connections:
            counts[c.topic] = counts.get(c.topic, 0) + c.msgcount
        topics = tuple(m.meta for m in _specs_from_connections(list(reader.connections)).values())
        total = reader.message_count
    return RecoveryReport(
        bag_dir, str(info.get('storage_identifier', '')), True, files, topics, counts, total
    )


def _prepare_sqlite(path: Path) -> str:
    """Open a sqlite3 bag file read-write once so sqlite rolls back an unfinished transaction."""
    try:
        con = sqlite3.connect(path)
        try:
            con.execute('SELECT count(*) FROM messages').fetchone()
        finally:
            con.close()
    except sqlite3.Error as err:
        return f'sqlite: {err}'
    return ''


def recover_bag(
    path: Path | str,
    *,
    force: bool = False,
    keep_originals: bool = True,
    fsync: bool = True,
) -> RecoveryReport:
    """Make a bag directory readable again after its writer died, and say what it holds.

    Args:
        path: Bag directory (as given to the recorder).
        force: Rebuild metadata.yaml even if the bag looks complete.
        keep_originals: Keep each truncated MCAP file as ``<name>.mcap.truncated``; False
            deletes it after its messages were rewritten.
        fsync: Force rewritten files and metadata.yaml to the device.

    Returns:
        Per-file and per-topic outcome.

    Raises:
        BagError: ``path`` is not a directory, holds no storage files, mixes storages, or the
            rebuilt bag does not read back with the expected message count.
    """
    bag_dir = Path(path)
    if not bag_dir.is_dir():
        msg = f'{bag_dir} is not a bag directory'
        raise BagError(msg)
    (bag_dir / RESERVE_FILE).unlink(missing_ok=True)  # the writer's space reserve, if left
    found = _find_storage_files(bag_dir)
    if not force and _bag_is_complete(bag_dir, found):
        return _complete_report(bag_dir)
    # A staging directory without a storage file is what a failed close leaves (rosbags' per-file
    # metadata.yaml at most); it would stop the salvaged file of the same name being written.
    staged = {p.parent for p, _ in found if p.parent != bag_dir}
    for sub in list(bag_dir.iterdir()):
        if sub.is_dir() and segment_index(sub) is not None and sub not in staged:
            _remove_staging(sub)
    if not found:
        msg = f'{bag_dir} holds no .mcap or .db3 files; nothing to recover'
        raise BagError(msg)
    storages = {_SUFFIX_STORAGE[p.suffix] for p, _ in found}
    if len(storages) != 1:
        msg = f'{bag_dir} mixes storages {sorted(storages)}; cannot build one bag'
        raise BagError(msg)
    storage = storages.pop()

    outcomes: list[RecoveredFile] = []
    specs: dict[tuple[str, str], TopicSpec] = {}
    backups: list[Path] = []
    for file_path, stem in found:
        final = bag_dir / f'{stem}{STORAGE_SUFFIX[storage]}'
        note = _prepare_sqlite(file_path) if storage == 'sqlite3' else ''
        intact = _read_intact(file_path)
        if intact is not None:
            outcome, state = intact
            if file_path != final:
                file_path.replace(final)
        elif storage == 'mcap':
            backup = bag_dir / f'{final.name}{BACKUP_SUFFIX}'
            file_path.replace(backup)
            outcome, state = _salvage_mcap(backup, bag_dir, stem, fsync=fsync)
            if keep_originals or outcome.status != 'salvaged':
                backups.append(backup)
            else:
                backup.unlink()
        else:
            outcome = RecoveredFile(
                final.name, 'unreadable', 0, note=note or 'rosbags cannot open'
            )
            state = _FileState()
        if file_path.parent != bag_dir and file_path.parent.exists():
            _remove_staging(file_path.parent)
        outcomes.append(outcome)
        for key, spec in state.specs.items():
            specs.setdefault(key, spec)
    for sub in bag_dir.iterdir():
        if sub.is_dir() and segment_index(sub) is not None:
            _remove_staging(sub)

    listed = [o for o in outcomes if o.status in {'intact', 'salvaged'}]
    file_metas = [
        FileMeta(o.path, o.message_count, o.start_ns, o.end_ns, dict(o.topic_counts))
        for o in listed
    ]
    topics = tuple(s.meta for s in specs.values())
    _write_metadata(bag_dir, build_metadata(storage, topics, file_metas), fsync=fsync)
    total = sum(o.message_count for o in listed)
    _verify(bag_dir, total)
    counts: dict[str, int] = dict.fromkeys((t.name for t in topics), 0)
    for o in listed:
        for name, n in o.topic_counts.items():
            counts[name] = counts.get(name, 0) + n
    return RecoveryReport(
        bag_dir, storage, False, tuple(outcomes), topics, counts, total, tuple(backups)
    )


def _remove_staging(directory: Path) -> None:
    """Delete a writer staging directory once it holds nothing but rosbags' per-file YAML."""
    leftovers = [p for p in directory.iterdir() if p.name not in {METADATA_FILE, '.tmp'}]
    leftovers = [p for p in leftovers if not p.name.startswith(METADATA_FILE)]
    if not leftovers:
        shutil.rmtree(directory)


def _verify(bag_dir: Path, expected: int) -> None:
    try:
        with open_storage(bag_dir) as reader:
            have = sum(1 for _ in reader.messages())
    except (BagReadError, ReaderError, OSError) as err:
        msg = f'recovered bag {bag_dir} does not read back: {err}'
        raise BagError(msg) from err
    if have != expected:
        msg = f'recovered bag {bag_dir} reads {have} messages, expected {expected}'
        raise BagError(msg)
