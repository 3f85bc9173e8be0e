"""Read bag topics into numpy arrays, without ROS (types come from the bag's own definitions).

:func:`read_topics` is what the offline tools (validation, plots) use: one pass over the bag,
one deserialisation per message, then column arrays per field. Field names are the message's
attribute paths joined with dots, header excluded (it becomes ``stamp``/``stamp_ns`` and
``frame_id``)::

    data = read_topics(Path('bags/steady_5hz'), ['/flapwing/sim/wrench'])
    w = data['/flapwing/sim/wrench']
    w.stamp            # (N,) float64 [s since epoch], from header.stamp
    w['wrench.force.x']  # (N,) float64 [N]

Conversions: numeric and bool scalars keep their numpy dtype; ``builtin_interfaces`` Time and
Duration fields become float64 seconds; strings become object arrays; numeric sequences
become an ``(N, M)`` array when every message has the same length M, else an object array of
1-D arrays; sequences of messages stay object arrays of message objects.
"""

from __future__ import annotations

from contextlib import contextmanager
from dataclasses import dataclass, field
from operator import attrgetter
from pathlib import Path
from typing import TYPE_CHECKING, Any, cast

import numpy as np
from rosbags.highlevel import AnyReader, AnyReaderError
from rosbags.interfaces import Nodetype
from rosbags.rosbag2 import ReaderError
from rosbags.serde import SerdeError

from .errors import BagError

if TYPE_CHECKING:
    from collections.abc import Callable, Iterable, Iterator, Mapping, Sequence

    from numpy.typing import NDArray
    from rosbags.typesys.store import Typestore

HEADER_TYPE = 'std_msgs/msg/Header'
TIME_TYPES = ('builtin_interfaces/msg/Time', 'builtin_interfaces/msg/Duration')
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
_NS_PER_S = 1_000_000_000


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


def field_leaves(typestore: Typestore, msgtype: str, prefix: str = '') -> list[_Leaf]:
    """Flatten a message type into output columns (headers excluded at every level)."""
    leaves: list[_Leaf] = []
    for name, (node, arg) in typestore.fielddefs[msgtype][1]:
        path = f'{prefix}{name}'
        if node == Nodetype.BASE:
            base = cast('tuple[str, int]', arg)[0]
            if base in _NUMERIC:
                leaves.append(_Leaf(path, 'scalar', _NUMERIC[base]))
            else:
                leaves.append(_Leaf(path, 'string'))
        elif node == Nodetype.NAME:
            sub = cast('str', arg)
            if sub == HEADER_TYPE and not prefix:
                continue
            if sub in TIME_TYPES:
                leaves.append(_Leaf(path, 'time'))
            else:
                leaves.extend(field_leaves(typestore, sub, f'{path}.'))
        else:  # ARRAY or SEQUENCE: ((element node, element arg), length)
            (sub_node, sub_arg), _ = cast('tuple[tuple[int, Any], int]', arg)
            if sub_node == Nodetype.BASE and sub_arg[0] in _NUMERIC:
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


@contextmanager
def open_reader(bag: Path | str) -> Iterator[AnyReader]:
    """Open a bag directory (or one .mcap/.db3 file) with rosbags' AnyReader.

    The types are rebuilt from the definitions embedded in the bag, so flapwing_msgs need not
    be installed.

    Raises:
        BagError: The bag is missing or unreadable (a crashed bag: run ``recover`` first).
    """
    path = Path(bag)
    try:
        reader = AnyReader([path])
        reader.open()
    except (AnyReaderError, FileNotFoundError, OSError) as err:
        hint = ''
        if path.is_dir() and not (path / 'metadata.yaml').exists():
            hint = ' (no metadata.yaml: if the recorder was killed, run `recover` on it)'
        msg = f'cannot read bag {path}: {err}{hint}'
        raise BagError(msg) from err
    try:
        yield reader
    finally:
        reader.close()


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
        BagError: Bag unreadable, topic missing, unknown field, or a message does not decode.
    """
    wanted = None if topics is None else list(dict.fromkeys(topics))
    with open_reader(bag) as reader:
        conns = [c for c in reader.connections if wanted is None or c.topic in wanted]
        missing = sorted(set(wanted or ()) - {c.topic for c in conns})
        if missing:
            have = sorted({c.topic for c in reader.connections})
            msg = f'bag {bag} has no topic(s) {missing}; it has {have}'
            raise BagError(msg)
        plans: dict[str, _Plan] = {}
        for c in conns:
            plan = plans.get(c.topic)
            if plan is None:
                only = (fields or {}).get(c.topic)
                plans[c.topic] = _Plan.make(reader.typestore, c.topic, c.msgtype, only)
            elif plan.msgtype != c.msgtype:
                msg = f'topic {c.topic} has several types ({plan.msgtype}, {c.msgtype})'
                raise BagError(msg)
        deserialize = reader.typestore.deserialize_cdr
        try:
            for conn, t_ns, raw in reader.messages(
                connections=conns, start=start_ns, stop=stop_ns
            ):
                plan = plans[conn.topic]
                plan.add(t_ns, deserialize(raw, plan.msgtype))
        except (SerdeError, ReaderError, AnyReaderError) as err:
            msg = f'cannot decode the messages of bag {bag}: {err}'
            raise BagError(msg) from err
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
    def make(
        cls, typestore: Typestore, topic: str, msgtype: str, only: Sequence[str] | None
    ) -> _Plan:
        leaves = field_leaves(typestore, msgtype)
        if only is not None:
            known = {leaf.path: leaf for leaf in leaves}
            unknown = sorted(set(only) - set(known))
            if unknown:
                msg = f'{topic} ({msgtype}) has no field(s) {unknown}; has {sorted(known)}'
                raise BagError(msg)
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
