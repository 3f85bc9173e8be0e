"""The one bag reader of the workspace: rosbag2 bags read with rosbags only (no ROS install).

Everything that reads a bag goes through this module: the offline ``validate`` tool, the
player, ``bag_info`` and ``recover`` (``flapwing_rig.bags`` re-exports the general functions).
It lives in ``flapwing_sim`` because ``flapwing_rig`` depends on ``flapwing_sim`` (the reverse
import would be a package cycle); writing and recovery stay in :mod:`flapwing_rig.bags`.

* :func:`open_reader` opens a bag directory (or one storage file) with
  ``rosbags.highlevel.AnyReader``, which rebuilds the message types from the definitions the bag
  embeds, so custom flapwing_msgs types decode without flapwing_msgs installed;
  :func:`open_storage` opens one storage file or directory at the rosbag2 level (what recovery
  probes). Both raise :class:`BagReadError` with a hint when a crashed bag needs ``recover``.
* :func:`read_topics` reads whole topics into column arrays (:class:`TopicArrays`): every field,
  any type.
* :func:`read_fields` reads a few numeric fields fast (:class:`StampedFields`), for long bags.

Stamps in :func:`read_fields`: header stamps are integer nanoseconds since the epoch; as float64
seconds they would keep only ~0.2 µs at today's epoch. Every series is therefore returned
relative to one common origin (the earliest stamp read, integer ns), exact to 1 ns over days.

Speed: building a message object costs ~15 µs in rosbags, which dominates reading a long bag
(60 s of three 640 Hz topics is 115 200 messages). When the wanted fields are numeric and at
most one string (the header's ``frame_id``) precedes them, their CDR offsets follow from that
string's length alone, so :func:`read_fields` reads them with ``struct.unpack_from`` instead
(:class:`_FastPlan`, a few µs per message). The first message of each topic is decoded both ways
and the fast path is used only if they agree; any other layout takes the full deserialiser.
"""

from __future__ import annotations

import struct
from collections.abc import Callable, Iterable, Iterator, Mapping, Sequence
from contextlib import contextmanager
from dataclasses import dataclass, field
from operator import attrgetter
from pathlib import Path
from typing import Any, cast

import numpy as np
from numpy.typing import NDArray

__all__ = [
    'BagReadError',
    'StampedFields',
    'TopicArrays',
    'bag_topics',
    'find_topic',
    'open_reader',
    'open_storage',
    'read_fields',
    'read_topics',
]

FloatArray = NDArray[np.float64]
_NS_PER_S = 1_000_000_000
#: Messages between two progress callbacks.
PROGRESS_EVERY = 20_000


class BagReadError(OSError):
    """Raised when a bag cannot be opened or decoded, or lacks a requested topic or field."""


def _crash_hint(bag: Path) -> str:
    if bag.is_dir() and not (bag / 'metadata.yaml').exists():
        return ' (no metadata.yaml: if the recorder was killed, run `recover` on it)'
    return ''


@dataclass(frozen=True, eq=False)
class StampedFields:
    """Selected numeric fields of all messages of one topic, in log-time order.

    Attributes:
        topic: Topic name.
        msgtype: Full message type name.
        stamp: Header stamps [s] relative to ``origin_ns``, shape (n,); the log time for types
            without a header.
        origin_ns: The origin of ``stamp`` [ns since the epoch].
        fields: Dotted field path -> values, float64, shape (n,).
        frame_id: ``header.frame_id`` of the first message ('' without header or messages).
    """

    topic: str
    msgtype: str
    stamp: FloatArray
    origin_ns: int
    fields: Mapping[str, FloatArray] = field(default_factory=dict)
    frame_id: str = ''

    def __len__(self) -> int:
        return int(self.stamp.size)

    def __getitem__(self, name: str) -> FloatArray:
        try:
            return self.fields[name]
        except KeyError:
            msg = f'{self.topic}: field {name!r} was not read (read: {sorted(self.fields)})'
            raise KeyError(msg) from None


def _open(bag: Path) -> Any:
    from rosbags.highlevel import AnyReader, AnyReaderError

    try:
        reader = AnyReader([bag])
        reader.open()
    except (AnyReaderError, OSError) as err:
        msg = f'cannot read bag {bag}: {err}{_crash_hint(bag)}'
        raise BagReadError(msg) from None
    return reader


@contextmanager
def open_reader(bag: Path | str) -> Iterator[Any]:
    """Open a bag directory (or one .mcap/.db3 file) with rosbags' ``AnyReader``.

    The types are rebuilt from the definitions embedded in the bag, so flapwing_msgs need not
    be installed. Yields the open ``rosbags.highlevel.AnyReader``; it is closed on exit.

    Raises:
        BagReadError: The bag is missing or unreadable (a crashed bag: run ``recover`` first).
    """
    reader = _open(Path(bag))
    try:
        yield reader
    finally:
        reader.close()


@contextmanager
def open_storage(path: Path | str) -> Iterator[Any]:
    """Open one storage file or a bag directory at the rosbag2 level (``rosbags.rosbag2.Reader``).

    This is what recovery uses to probe whether a file is intact: no type store is built.
    Errors while iterating the yielded reader (a damaged file) are the caller's to handle.

    Raises:
        BagReadError: The file or directory cannot be opened as a rosbag2 bag.
    """
    from rosbags.rosbag2 import Reader, ReaderError

    bag = Path(path)
    try:
        reader = Reader(bag)
        reader.open()
    except (ReaderError, OSError, ValueError, KeyError, AssertionError) as err:
        msg = f'cannot read bag {bag}: {err}{_crash_hint(bag)}'
        raise BagReadError(msg) from None
    try:
        yield reader
    finally:
        reader.close()


def bag_topics(bag: Path | str) -> dict[str, str]:
    """Topics of a bag and their message types.

    Args:
        bag: Bag directory (or a single .mcap/.db3 file).

    Returns:
        ``{topic: msgtype}``.

    Raises:
        BagReadError: The bag cannot be opened.
    """
    reader = _open(Path(bag))
    try:
        return {c.topic: c.msgtype for c in reader.connections}
    finally:
        reader.close()


def find_topic(topics: Mapping[str, str], suffix: str, namespace: str | None = None) -> str | None:
    """The topic named ``<namespace>/<suffix>``, or the only topic ending in ``/<suffix>``.

    Nodes use relative names, so the same graph records ``/flapwing/rig/wrench`` or
    ``/bench2/rig/wrench``; without a namespace the suffix must match exactly one topic.

    Args:
        topics: ``{topic: msgtype}`` of the bag.
        suffix: Relative name, e.g. ``'rig/wrench'``.
        namespace: Namespace to use, e.g. ``'/flapwing'``; None matches any.

    Returns:
        The topic name, or None if no topic matches.

    Raises:
        BagReadError: Several topics match and no namespace was given.
    """
    if namespace is not None:
        name = f'/{namespace.strip("/")}/{suffix}' if namespace.strip('/') else f'/{suffix}'
        return name if name in topics else None
    hits = sorted(t for t in topics if t == f'/{suffix}' or t.endswith(f'/{suffix}'))
    if len(hits) > 1:
        msg = f'several topics end in /{suffix}: {hits}; choose one with --namespace'
        raise BagReadError(msg)
    return hits[0] if hits else None


def read_fields(
    bag: Path | str,
    wanted: Mapping[str, Sequence[str]],
    *,
    progress: Callable[[int, int], None] | None = None,
) -> dict[str, StampedFields]:
    """Read numeric fields of several topics in one pass over the bag.

    Args:
        bag: Bag directory (or a single storage file).
        wanted: ``{topic: [dotted field paths]}``, e.g.
            ``{'/flapwing/rig/wrench': ['wrench.force.x', 'wrench.force.z']}``.
        progress: Called as ``progress(messages_read, messages_total)`` every
            :data:`PROGRESS_EVERY` messages and at the end.

    Returns:
        ``{topic: StampedFields}``, all stamps relative to one common origin (the earliest
        stamp read). Messages whose stamp is not later than the previous one on the same topic
        are kept; sorting and deduplication are the caller's choice.

    Raises:
        BagReadError: The bag cannot be read, a topic is absent, a field does not exist or is
            not numeric, or a message does not decode.
    """
    path = Path(bag)
    reader = _open(path)
    try:
        conns = [c for c in reader.connections if c.topic in wanted]
        missing = sorted(set(wanted) - {c.topic for c in conns})
        if missing:
            have = sorted({c.topic for c in reader.connections})
            msg = f'bag {path} has no topic(s) {missing}; it has {have}'
            raise BagReadError(msg)
        types = {c.topic: c.msgtype for c in conns}
        getters: dict[str, Callable[[Any], tuple[Any, ...]]] = {}
        paths_of: dict[str, list[str]] = {}
        has_header: dict[str, bool] = {}
        for topic, msgtype in types.items():
            fields_def = dict(reader.typestore.fielddefs[msgtype][1])
            has_header[topic] = 'header' in fields_def
            paths = list(wanted[topic])
            if has_header[topic]:
                paths += ['header.stamp.sec', 'header.stamp.nanosec']
            getters[topic] = _getter(paths)
            paths_of[topic] = paths
        fast = {t: _FastPlan.make(reader.typestore, types[t], paths_of[t]) for t in types}
        rows: dict[str, list[tuple[Any, ...]]] = {t: [] for t in types}
        log_ns: dict[str, list[int]] = {t: [] for t in types}
        frames: dict[str, str] = {}
        total = sum(c.msgcount for c in conns)
        done = 0
        deserialize = reader.deserialize
        try:
            for conn, t_ns, raw in reader.messages(connections=conns):
                topic = conn.topic
                plan = fast[topic]
                values = plan.decode(raw) if plan is not None else None
                if values is None:
                    message = deserialize(raw, conn.msgtype)
                    values = getters[topic](message)
                    if topic not in frames:
                        frames[topic] = str(message.header.frame_id) if has_header[topic] else ''
                        if plan is not None and not plan.verify(raw, values):
                            fast[topic] = None
                rows[topic].append(values)
                log_ns[topic].append(t_ns)
                done += 1
                if progress is not None and done % PROGRESS_EVERY == 0:
                    progress(done, total)
        except AttributeError as err:
            msg = f'bag {path}: a requested field does not exist: {err}'
            raise BagReadError(msg) from None
        except Exception as err:  # rosbags raises several unrelated decode errors
            msg = f'cannot decode the messages of bag {path}: {err}'
            raise BagReadError(msg) from None
        if progress is not None:
            progress(done, total)
    finally:
        reader.close()
    return _assemble(path, types, wanted, rows, log_ns, has_header, frames)


_PRIMITIVES = {
    'bool': '?', 'byte': 'B', 'char': 'B', 'int8': 'b', 'uint8': 'B', 'int16': 'h',
    'uint16': 'H', 'int32': 'i', 'uint32': 'I', 'int64': 'q', 'uint64': 'Q', 'float32': 'f',
    'float64': 'd',
}  # fmt: skip
_CDR_HEADER = 4  # encapsulation header; CDR alignment counts from the byte after it


class _UnsupportedLayoutError(Exception):
    """The layout before the wanted fields is not fixed up to one string length."""


def _align(pos: int, size: int) -> int:
    return -(-pos // size) * size


class _FastPlan:
    """Read numeric fields straight from CDR bytes at offsets fixed by one string's length.

    Built by :meth:`make` from the bag's own type definitions; :meth:`decode` returns the
    values in ``paths`` order, or None for a message it cannot handle (the caller then uses
    the full deserialiser).
    """

    def __init__(self, typestore: Any, msgtype: str, paths: Sequence[str]) -> None:
        self._defs = typestore.fielddefs
        self._msgtype = msgtype
        self._paths = list(paths)
        self._string_at: int | None = None
        self._structs: dict[int, tuple[struct.Struct, list[int]]] = {}
        self._endian = '<'
        self._rep = 1  # second byte of the encapsulation header: 1 little-, 0 big-endian
        self._verified = False
        self._layout(1)  # raises _UnsupportedLayoutError; also finds the string's position

    @classmethod
    def make(cls, typestore: Any, msgtype: str, paths: Sequence[str]) -> _FastPlan | None:
        """A plan, or None when the layout is not supported."""
        try:
            return cls(typestore, msgtype, paths)
        except _UnsupportedLayoutError:
            return None

    def _layout(self, strlen: int) -> dict[str, tuple[int, str]]:
        """Payload offsets and struct codes of the wanted fields, for a string of ``strlen``."""
        found: dict[str, tuple[int, str]] = {}
        wanted = set(self._paths)
        state = {'pos': 0, 'strings': 0}

        def walk(msgtype: str, prefix: str) -> None:
            for name, (node, arg) in self._defs[msgtype][1]:
                if len(found) == len(wanted):
                    return
                path = f'{prefix}{name}'
                if node == 1 and arg[0] in _PRIMITIVES:  # BASE numeric
                    code = _PRIMITIVES[arg[0]]
                    size = struct.calcsize(code)
                    state['pos'] = _align(state['pos'], size)
                    if path in wanted:
                        found[path] = (state['pos'], code)
                    state['pos'] += size
                elif node == 1 and arg[0] == 'string':
                    if state['strings'] or path in wanted:
                        raise _UnsupportedLayoutError(path)
                    state['strings'] += 1
                    state['pos'] = _align(state['pos'], 4)
                    self._string_at = state['pos']
                    state['pos'] += 4 + strlen
                elif node == 2:  # NAME: nested message
                    walk(arg, f'{path}.')
                elif node == 3 and arg[0][0] == 1 and arg[0][1][0] in _PRIMITIVES:  # ARRAY
                    code = _PRIMITIVES[arg[0][1][0]]
                    size = struct.calcsize(code)
                    if any(p.startswith(path) for p in wanted):
                        raise _UnsupportedLayoutError(path)
                    state['pos'] = _align(state['pos'], size) + size * int(arg[1])
                else:
                    raise _UnsupportedLayoutError(path)

        walk(self._msgtype, '')
        if len(found) != len(wanted):
            raise _UnsupportedLayoutError(str(sorted(wanted - set(found))))
        return found

    def _compile(self, strlen: int) -> tuple[struct.Struct, list[int]]:
        layout = self._layout(strlen)
        order = sorted(self._paths, key=lambda p: layout[p][0])
        fmt, pos = self._endian, 0
        for p in order:
            off, code = layout[p]
            fmt += 'x' * (off - pos) + code
            pos = off + struct.calcsize(code)
        index = [order.index(p) for p in self._paths]
        compiled = (struct.Struct(fmt), index)
        self._structs[strlen] = compiled
        return compiled

    def decode(self, raw: bytes | memoryview) -> tuple[Any, ...] | None:
        """The wanted values of one serialized message, or None (use the deserialiser)."""
        if not self._verified or raw[1] != self._rep:
            return None  # not verified yet, or another byte order
        strlen = 0
        if self._string_at is not None:
            (strlen,) = struct.unpack_from(self._endian + 'I', raw, _CDR_HEADER + self._string_at)
        compiled = self._structs.get(strlen) or self._compile(strlen)
        st, index = compiled
        try:
            vals = st.unpack_from(raw, _CDR_HEADER)
        except struct.error:
            return None
        return tuple(vals[i] for i in index)

    def verify(self, raw: bytes | memoryview, expected: Sequence[Any]) -> bool:
        """Enable the plan if it reproduces the deserialiser's values for this message."""
        self._rep = raw[1]
        self._endian = '<' if self._rep == 1 else '>'
        self._structs.clear()
        self._verified = True
        try:
            got = self.decode(raw)
        except (struct.error, _UnsupportedLayoutError):
            got = None
        self._verified = got is not None and all(
            a == b or (a != a and b != b)  # NaN == NaN here
            for a, b in zip(got, expected, strict=True)
        )
        return self._verified


def _getter(paths: Sequence[str]) -> Callable[[Any], tuple[Any, ...]]:
    if len(paths) == 1:
        single = attrgetter(paths[0])

        def one(m: Any) -> tuple[Any, ...]:
            return (single(m),)

        return one
    return attrgetter(*paths)


def _assemble(
    path: Path,
    types: Mapping[str, str],
    wanted: Mapping[str, Sequence[str]],
    rows: Mapping[str, list[tuple[Any, ...]]],
    log_ns: Mapping[str, list[int]],
    has_header: Mapping[str, bool],
    frames: Mapping[str, str],
) -> dict[str, StampedFields]:
    stamps_ns: dict[str, NDArray[np.int64]] = {}
    columns: dict[str, list[FloatArray]] = {}
    for topic in types:
        n_fields = len(wanted[topic])
        cols = list(zip(*rows[topic], strict=True)) if rows[topic] else []
        try:
            values = [np.asarray(cols[i], dtype=np.float64) if cols else np.empty(0)
                      for i in range(n_fields)]  # fmt: skip
        except (TypeError, ValueError) as err:
            msg = f'bag {path}: a field of {topic} is not numeric: {err}'
            raise BagReadError(msg) from None
        if has_header[topic] and cols:
            sec = np.asarray(cols[-2], dtype=np.int64)
            nsec = np.asarray(cols[-1], dtype=np.int64)
            stamps_ns[topic] = sec * _NS_PER_S + nsec
        else:
            stamps_ns[topic] = np.asarray(log_ns[topic], dtype=np.int64)
        columns[topic] = values
    firsts = [int(s.min()) for s in stamps_ns.values() if s.size]
    origin = min(firsts) if firsts else 0
    return {
        topic: StampedFields(
            topic=topic,
            msgtype=types[topic],
            stamp=(stamps_ns[topic] - origin).astype(np.float64) / _NS_PER_S,
            origin_ns=origin,
            fields=dict(zip(wanted[topic], columns[topic], strict=True)),
            frame_id=frames.get(topic, ''),
        )
        for topic in types
    }


# --- whole topics as column arrays -----------------------------------------------------------
# Field names are the message's attribute paths joined with dots, header excluded (it becomes
# ``stamp``/``stamp_ns`` and ``frame_id``)::
#
#     data = read_topics(Path('bags/steady_5hz'), ['/flapwing/sim/wrench'])
#     w = data['/flapwing/sim/wrench']
#     w.stamp              # (N,) float64 [s since epoch], from header.stamp
#     w['wrench.force.x']  # (N,) float64 [N]
#
# Conversions: numeric and bool scalars keep their numpy dtype; builtin_interfaces Time and
# Duration fields become float64 seconds; strings become object arrays; numeric sequences become
# an (N, M) array when every message has the same length M, else an object array of 1-D arrays;
# sequences of messages stay object arrays of message objects.

HEADER_TYPE = 'std_msgs/msg/Header'
TIME_TYPES = ('builtin_interfaces/msg/Time', 'builtin_interfaces/msg/Duration')
# rosbags.interfaces.Nodetype values (kept literal so importing this module stays light).
_BASE, _NAME = 1, 2
_NUMERIC = {
    'bool': np.bool_,
    'byte': np.uint8,
    'char': np.uint8,
    'int8': np.int8,
    'uint8': np.uint8,
    'int16': np.int16,
    'uint16': np.uint16,
    'int32': np.int32,
    'uint32': np.uint32,
    'int64': np.int64,
    'uint64': np.uint64,
    'float32': np.float32,
    'float64': np.float64,
}


@dataclass(frozen=True)
class TopicArrays:
    """All messages of one topic as column arrays (N messages, in log-time order).

    Attributes:
        topic: Topic name.
        msgtype: Full type name.
        log_time_ns: (N,) int64 receive (log) time [ns since epoch].
        stamp_ns: (N,) int64 header stamp [ns]; the log time if the type has no header.
        stamp: (N,) float64 header stamp [s] (same source as ``stamp_ns``).
        frame_id: Header frame_id of the first message ('' if none or no messages).
        fields: Field path -> array (see module docstring for the conversions).
    """

    topic: str
    msgtype: str
    log_time_ns: NDArray[np.int64]
    stamp_ns: NDArray[np.int64]
    stamp: NDArray[np.float64]
    frame_id: str = ''
    fields: Mapping[str, NDArray[Any]] = field(default_factory=dict)

    def __len__(self) -> int:
        return int(self.log_time_ns.shape[0])

    def __getitem__(self, name: str) -> NDArray[Any]:
        try:
            return self.fields[name]
        except KeyError:
            msg = f'{self.topic} ({self.msgtype}) has no field {name!r}; has {sorted(self.fields)}'
            raise KeyError(msg) from None


@dataclass(frozen=True)
class _Leaf:
    """One output column: attribute path, kind and dtype."""

    path: str
    kind: str  # 'scalar' | 'time' | 'string' | 'sequence' | 'object'
    dtype: type[np.generic] | None = None


def field_leaves(typestore: Any, msgtype: str, prefix: str = '') -> list[_Leaf]:
    """Flatten a message type into output columns (headers excluded at every level)."""
    leaves: list[_Leaf] = []
    for name, (node, arg) in typestore.fielddefs[msgtype][1]:
        path = f'{prefix}{name}'
        if node == _BASE:
            base = cast('tuple[str, int]', arg)[0]
            if base in _NUMERIC:
                leaves.append(_Leaf(path, 'scalar', _NUMERIC[base]))
            else:
                leaves.append(_Leaf(path, 'string'))
        elif node == _NAME:
            sub = cast('str', arg)
            if sub == HEADER_TYPE and not prefix:
                continue
            if sub in TIME_TYPES:
                leaves.append(_Leaf(path, 'time'))
            else:
                leaves.extend(field_leaves(typestore, sub, f'{path}.'))
        else:  # ARRAY or SEQUENCE: ((element node, element arg), length)
            (sub_node, sub_arg), _ = cast('tuple[tuple[int, Any], int]', arg)
            if sub_node == _BASE and sub_arg[0] in _NUMERIC:
                leaves.append(_Leaf(path, 'sequence', _NUMERIC[sub_arg[0]]))
            else:
                leaves.append(_Leaf(path, 'object'))
    return leaves


def _column(leaf: _Leaf, values: Sequence[Any]) -> NDArray[Any]:
    n = len(values)
    if leaf.kind == 'scalar':
        return np.fromiter(values, dtype=leaf.dtype, count=n)
    if leaf.kind == 'time':
        sec = np.fromiter((v.sec for v in values), dtype=np.int64, count=n)
        nsec = np.fromiter((v.nanosec for v in values), dtype=np.int64, count=n)
        return sec + nsec * 1e-9
    if leaf.kind == 'sequence':
        lengths = {len(v) for v in values}
        if len(lengths) == 1:
            width = lengths.pop()
            if width == 0:
                return np.zeros((n, 0), dtype=leaf.dtype)
            return np.stack([np.asarray(v, dtype=leaf.dtype) for v in values])
        out = np.empty(n, dtype=object)
        for i, v in enumerate(values):
            out[i] = np.asarray(v, dtype=leaf.dtype)
        return out
    out = np.empty(n, dtype=object)
    for i, v in enumerate(values):
        out[i] = v
    return out


def read_topics(
    bag: Path | str,
    topics: Iterable[str] | None = None,
    *,
    fields: Mapping[str, Sequence[str]] | None = None,
    start_ns: int | None = None,
    stop_ns: int | None = None,
) -> dict[str, TopicArrays]:
    """Read topics of a bag into column arrays (one pass over the bag for all topics).

    Args:
        bag: Bag directory (or a single storage file).
        topics: Topic names to read; None reads all. A listed topic that is absent is an error.
        fields: Optional per-topic subset of field paths (faster for wide messages).
        start_ns: Only messages with log time >= this [ns].
        stop_ns: Only messages with log time < this [ns].

    Returns:
        Topic name -> :class:`TopicArrays` (topics without messages give N = 0 arrays).

    Raises:
        BagReadError: Bag unreadable, topic missing, unknown field, or a message does not decode.
    """
    from rosbags.highlevel import AnyReaderError
    from rosbags.rosbag2 import ReaderError
    from rosbags.serde import SerdeError

    wanted = None if topics is None else list(dict.fromkeys(topics))
    with open_reader(bag) as reader:
        conns = [c for c in reader.connections if wanted is None or c.topic in wanted]
        missing = sorted(set(wanted or ()) - {c.topic for c in conns})
        if missing:
            have = sorted({c.topic for c in reader.connections})
            msg = f'bag {bag} has no topic(s) {missing}; it has {have}'
            raise BagReadError(msg)
        plans: dict[str, _Plan] = {}
        for c in conns:
            plan = plans.get(c.topic)
            if plan is None:
                only = (fields or {}).get(c.topic)
                plans[c.topic] = _Plan.make(reader.typestore, c.topic, c.msgtype, only)
            elif plan.msgtype != c.msgtype:
                msg = f'topic {c.topic} has several types ({plan.msgtype}, {c.msgtype})'
                raise BagReadError(msg)
        deserialize = reader.typestore.deserialize_cdr
        try:
            for conn, t_ns, raw in reader.messages(
                connections=conns, start=start_ns, stop=stop_ns
            ):
                plan = plans[conn.topic]
                plan.add(t_ns, deserialize(raw, plan.msgtype))
        except (SerdeError, ReaderError, AnyReaderError) as err:
            msg = f'cannot decode the messages of bag {bag}: {err}'
            raise BagReadError(msg) from err
        return {topic: plan.finish() for topic, plan in plans.items()}


@dataclass
class _Plan:
    """Accumulates one topic's rows during the pass over the bag."""

    topic: str
    msgtype: str
    leaves: list[_Leaf]
    has_header: bool
    getter: Callable[[Any], tuple[Any, ...]] | None
    n_paths: int
    log_times: list[int] = field(default_factory=list)
    rows: list[Any] = field(default_factory=list)
    frame_id: str = ''

    @classmethod
    def make(cls, typestore: Any, topic: str, msgtype: str, only: Sequence[str] | None) -> _Plan:
        leaves = field_leaves(typestore, msgtype)
        if only is not None:
            known = {leaf.path: leaf for leaf in leaves}
            unknown = sorted(set(only) - set(known))
            if unknown:
                msg = f'{topic} ({msgtype}) has no field(s) {unknown}; has {sorted(known)}'
                raise BagReadError(msg)
            leaves = [known[p] for p in only]
        has_header = any(
            name == 'header' and arg == HEADER_TYPE
            for name, (_, arg) in typestore.fielddefs[msgtype][1]
        )
        paths = [leaf.path for leaf in leaves]
        if has_header:
            paths += ['header.stamp.sec', 'header.stamp.nanosec']
        # One attrgetter call per message fetches every column (dotted paths are supported).
        getter: Callable[[Any], tuple[Any, ...]] | None = None
        if len(paths) > 1:
            getter = attrgetter(*paths)
        elif paths:
            single = attrgetter(paths[0])

            def getter(m: Any) -> tuple[Any, ...]:
                return (single(m),)

        return cls(topic, msgtype, leaves, has_header, getter, len(paths))

    def add(self, t_ns: int, message: Any) -> None:
        if not self.log_times and self.has_header:
            self.frame_id = message.header.frame_id
        self.log_times.append(t_ns)
        if self.getter is not None:
            self.rows.append(self.getter(message))

    def finish(self) -> TopicArrays:
        columns: list[Sequence[Any]] = (
            list(zip(*self.rows, strict=True)) if self.rows else [() for _ in range(self.n_paths)]
        )
        log_time_ns = np.asarray(self.log_times, dtype=np.int64)
        if self.has_header:
            sec = np.asarray(columns[-2], dtype=np.int64)
            nsec = np.asarray(columns[-1], dtype=np.int64)
            stamp_ns = sec * _NS_PER_S + nsec
            stamp = sec + nsec * 1e-9
            columns = columns[:-2]
        else:
            stamp_ns = log_time_ns.copy()
            stamp = log_time_ns * 1e-9
        arrays = {
            leaf.path: _column(leaf, col) for leaf, col in zip(self.leaves, columns, strict=True)
        }
        return TopicArrays(
            topic=self.topic,
            msgtype=self.msgtype,
            log_time_ns=log_time_ns,
            stamp_ns=stamp_ns,
            stamp=stamp,
            frame_id=self.frame_id,
            fields=arrays,
        )
