"""Summary of a bag (``ros2 bag info`` plus rates and gaps), computed with rosbags only.

Rates use the log (receive) times the recorder stored. Gaps use the messages' header stamps
where the type has a ``std_msgs/Header`` first field (the sample time the publisher assigned):
a batch of samples published together arrives at one receive time but is not a gap, while a
lost sample is a stamp step of two periods whatever the delivery did. Topics without a header
fall back to the log times; each topic says which clock its gap columns use (``gap_clock``:
``'header'`` or ``'log'``). The stamp is read from the CDR bytes (its first 8 bytes after the
encapsulation header), so no message is deserialised.
"""

from __future__ import annotations

import json
import struct
from dataclasses import dataclass, field
from datetime import UTC, datetime
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from flapwing_sim.bagio import open_reader

from .errors import BagConfigError
from .metadata import METADATA_FILE, STORAGE_SUFFIX, load_metadata

if TYPE_CHECKING:
    from collections.abc import Iterable, Mapping

    from numpy.typing import NDArray

# A gap is an inter-message interval longer than this many median periods (a missed sample at
# a steady rate shows as ~2 periods; 3 leaves room for scheduling jitter).
DEFAULT_GAP_FACTOR = 3.0
_NS_PER_S = 1e9


@dataclass(frozen=True)
class TopicSummary:
    """Statistics of one topic (times are log times).

    Attributes:
        name: Topic name.
        msgtype: Full type name.
        count: Messages.
        rate_hz: Mean rate (count - 1) / (last - first) [Hz]; 0 with fewer than 2 messages.
        first_ns: First message time [ns since epoch]; 0 if none.
        last_ns: Last message time [ns since epoch]; 0 if none.
        median_period_s: Median inter-message interval [s]; 0 with fewer than 2 messages.
        max_gap_s: Largest inter-message interval [s] on ``gap_clock``; 0 with fewer than 2.
        max_gap_at_ns: Time of the message that starts the largest interval [ns] (on
            ``gap_clock``).
        gaps: Intervals longer than ``gap_factor`` x median period (on ``gap_clock``).
        qos: Offered QoS of the publishers, as rosbag2 short strings (e.g. 'reliable/volatile/10').
        gap_clock: ``'header'`` (header stamps) or ``'log'`` (receive times): what the median
            period, the max gap and the gap count use.
    """

    name: str
    msgtype: str
    count: int
    rate_hz: float
    first_ns: int
    last_ns: int
    median_period_s: float
    max_gap_s: float
    max_gap_at_ns: int
    gaps: int
    qos: tuple[str, ...] = ()
    gap_clock: str = 'log'


@dataclass(frozen=True)
class BagSummary:
    """Whole-bag statistics.

    Attributes:
        path: Bag directory or file.
        storage: ``'mcap'`` or ``'sqlite3'``.
        files: Storage file names with their sizes [bytes].
        size_bytes: Total size of the storage files and metadata.yaml [bytes].
        message_count: Messages in the bag.
        start_ns: First message time [ns since epoch]; 0 if empty.
        end_ns: Last message time [ns since epoch]; 0 if empty.
        gap_factor: The ``k`` of :attr:`TopicSummary.gaps`.
        topics: Per-topic statistics, sorted by name.
        custom_data: metadata.yaml ``custom_data``.
    """

    path: Path
    storage: str
    files: tuple[tuple[str, int], ...]
    size_bytes: int
    message_count: int
    start_ns: int
    end_ns: int
    gap_factor: float
    topics: tuple[TopicSummary, ...]
    custom_data: Mapping[str, str] = field(default_factory=dict)

    @property
    def duration_s(self) -> float:
        """Time from first to last message [s]."""
        return (self.end_ns - self.start_ns) / _NS_PER_S

    def to_dict(self) -> dict[str, object]:
        """Plain-data form for ``--json`` (times in ns and as ISO 8601 UTC)."""
        return {
            'path': str(self.path),
            'storage': self.storage,
            'files': [{'path': p, 'size_bytes': s} for p, s in self.files],
            'size_bytes': self.size_bytes,
            'message_count': self.message_count,
            'start_ns': self.start_ns,
            'end_ns': self.end_ns,
            'start': _iso(self.start_ns),
            'end': _iso(self.end_ns),
            'duration_s': self.duration_s,
            'gap_factor': self.gap_factor,
            'custom_data': dict(self.custom_data),
            'topics': [
                {
                    'name': t.name,
                    'type': t.msgtype,
                    'count': t.count,
                    'rate_hz': t.rate_hz,
                    'first_ns': t.first_ns,
                    'last_ns': t.last_ns,
                    'median_period_s': t.median_period_s,
                    'max_gap_s': t.max_gap_s,
                    'max_gap_at_ns': t.max_gap_at_ns,
                    'gaps': t.gaps,
                    'gap_clock': t.gap_clock,
                    'qos': list(t.qos),
                }
                for t in self.topics
            ],
        }

    def to_json(self) -> str:
        """JSON text of :meth:`to_dict`."""
        return json.dumps(self.to_dict(), indent=2)

    def format(self) -> str:
        """Human-readable report: bag facts, then one table row per topic."""
        lines = [
            f'Bag:       {self.path}',
            f'Storage:   {self.storage}, {len(self.files)} file(s), {_size(self.size_bytes)}',
            f'Start:     {_iso(self.start_ns)}  ({self.start_ns} ns)',
            f'End:       {_iso(self.end_ns)}  ({self.end_ns} ns)',
            f'Duration:  {self.duration_s:.3f} s',
            f'Messages:  {self.message_count}',
        ]
        lines.extend(f'Custom:    {k} = {v}' for k, v in self.custom_data.items())
        header = (
            'Topic', 'Type', 'Count', 'Rate Hz', 'Max gap s', f'Gaps>{self.gap_factor:g}x',
            'Gap clock',
        )  # fmt: skip
        rows = [
            (
                t.name,
                t.msgtype,
                str(t.count),
                f'{t.rate_hz:.2f}',
                f'{t.max_gap_s:.4f}',
                str(t.gaps),
                t.gap_clock,
            )
            for t in self.topics
        ]
        widths = [max(len(r[i]) for r in [header, *rows]) for i in range(len(header))]
        align = ('<', '<', '>', '>', '>', '>', '<')

        def fmt(row: tuple[str, ...]) -> str:
            return '  '.join(f'{c:{a}{w}}' for c, a, w in zip(row, align, widths, strict=True))

        lines += ['', fmt(header), '  '.join('-' * w for w in widths)]
        lines.extend(fmt(r) for r in rows)
        lines.append(
            'Rates: log (receive) times. Gaps: header stamps (publisher sample times) where the '
            'type has a header, else log times.'
        )
        return '\n'.join(lines)


def _iso(ns: int) -> str:
    if not ns:
        return '-'
    stamp = datetime.fromtimestamp(ns // 1_000_000_000, tz=UTC)
    return f'{stamp:%Y-%m-%dT%H:%M:%S}.{ns % 1_000_000_000:09d}Z'


def _size(n: int) -> str:
    value = float(n)
    for unit in ('B', 'KiB', 'MiB', 'GiB'):
        if value < 1024 or unit == 'GiB':
            return f'{value:.1f} {unit}' if unit != 'B' else f'{n} B'
        value /= 1024
    return f'{n} B'  # pragma: no cover


def interval_stats(
    times_ns: NDArray[np.int64], gap_factor: float
) -> tuple[float, float, int, int]:
    """Median period [s], largest interval [s], its start time [ns], and the gap count.

    Args:
        times_ns: (N,) message times [ns], any order (sorted here).
        gap_factor: An interval > gap_factor x median counts as a gap.
    """
    if times_ns.size < 2:
        return 0.0, 0.0, 0, 0
    t = np.sort(times_ns)
    dt = np.diff(t)
    median = float(np.median(dt))
    i_max = int(np.argmax(dt))
    gaps = int(np.count_nonzero(dt > gap_factor * median)) if median > 0 else 0
    return median / _NS_PER_S, float(dt[i_max]) / _NS_PER_S, int(t[i_max]), gaps


def _qos_short(qos: object) -> str:
    rel = getattr(getattr(qos, 'reliability', None), 'name', '?').lower()
    dur = getattr(getattr(qos, 'durability', None), 'name', '?').lower()
    return f'{rel}/{dur}/{getattr(qos, "depth", "?")}'


def has_header(msgdef: object) -> bool:
    """Whether a message definition's first field is a ``std_msgs/Header``.

    Args:
        msgdef: rosbags ``Connection.msgdef`` (``(format, text)`` or the text).
    """
    text = msgdef[1] if isinstance(msgdef, tuple) else msgdef
    if not isinstance(text, str):
        return False
    for raw in text.splitlines():
        line = raw.split('#', 1)[0].strip()
        if not line or '=' in line:  # blank, comment, or a constant (uint8 STOP=0)
            continue
        return line.split()[0] in ('std_msgs/Header', 'std_msgs/msg/Header', 'Header')
    return False


def header_stamp_ns(data: bytes | memoryview) -> int | None:
    """The header stamp [ns] of a CDR-serialised message whose first field is a Header."""
    if len(data) < 12:
        return None
    fmt = '<iI' if data[1] == 1 else '>iI'  # encapsulation: CDR_LE (0x0001) or CDR_BE
    sec, nsec = struct.unpack_from(fmt, data, 4)
    return int(sec) * 1_000_000_000 + int(nsec)


def summarize_bag(
    path: Path | str,
    *,
    gap_factor: float = DEFAULT_GAP_FACTOR,
    topics: Iterable[str] | None = None,
) -> BagSummary:
    """Read a bag once and summarise it.

    Args:
        path: Bag directory (or one .mcap/.db3 file).
        gap_factor: ``k`` for gap counting, > 1.
        topics: Restrict the table to these topics (None: all).

    Returns:
        The summary.

    Raises:
        BagConfigError: ``gap_factor`` <= 1.
        BagReadError: The bag cannot be read (flapwing_sim.bagio).
    """
    if not gap_factor > 1.0:
        msg = f'gap_factor={gap_factor} must be > 1 (an interval of k median periods)'
        raise BagConfigError(msg)
    bag = Path(path)
    wanted = None if topics is None else set(topics)
    with open_reader(bag) as reader:
        conns = [c for c in reader.connections if wanted is None or c.topic in wanted]
        times: dict[str, list[int]] = {c.topic: [] for c in conns}
        types: dict[str, str] = {c.topic: c.msgtype for c in conns}
        qos: dict[str, list[str]] = {c.topic: [] for c in conns}
        for c in conns:
            for q in getattr(c.ext, 'offered_qos_profiles', []):
                short = _qos_short(q)
                if short not in qos[c.topic]:
                    qos[c.topic].append(short)
        stamped = {c.id for c in conns if has_header(getattr(c, 'msgdef', None))}
        stamps: dict[str, list[int]] = {c.topic: [] for c in conns if c.id in stamped}
        for conn, t_ns, data in reader.messages(connections=conns):
            times[conn.topic].append(t_ns)
            if conn.id in stamped:
                stamp = header_stamp_ns(data)
                if stamp is not None:
                    stamps[conn.topic].append(stamp)
    summaries = []
    for name in sorted(times):
        t = np.asarray(times[name], dtype=np.int64)
        st = np.asarray(stamps.get(name, ()), dtype=np.int64)
        # header stamps when every message had one (an unset stamp, 0, is no sample time)
        use_header = st.size == t.size and st.size > 0 and bool(np.all(st > 0))
        median, max_gap, at, gaps = interval_stats(st if use_header else t, gap_factor)
        first, last = (int(t.min()), int(t.max())) if t.size else (0, 0)
        rate = (t.size - 1) / ((last - first) / _NS_PER_S) if t.size > 1 and last > first else 0.0
        summaries.append(
            TopicSummary(
                name,
                types[name],
                int(t.size),
                rate,
                first,
                last,
                median,
                max_gap,
                at,
                gaps,
                tuple(qos[name]),
                'header' if use_header else 'log',
            )
        )
    info = load_metadata(bag) if bag.is_dir() else None
    custom = {str(k): str(v) for k, v in ((info or {}).get('custom_data') or {}).items()}
    files = _storage_files(bag)
    size = sum(s for _, s in files)
    if bag.is_dir() and (bag / METADATA_FILE).exists():
        size += (bag / METADATA_FILE).stat().st_size
    nonempty = [s for s in summaries if s.count]
    return BagSummary(
        path=bag,
        storage=_storage_of(files),
        files=tuple(files),
        size_bytes=size,
        message_count=sum(s.count for s in summaries),
        start_ns=min((s.first_ns for s in nonempty), default=0),
        end_ns=max((s.last_ns for s in nonempty), default=0),
        gap_factor=gap_factor,
        topics=tuple(summaries),
        custom_data=custom,
    )


def _storage_files(bag: Path) -> list[tuple[str, int]]:
    if bag.is_file():
        return [(bag.name, bag.stat().st_size)]
    paths = [p for p in sorted(bag.iterdir()) if p.suffix in STORAGE_SUFFIX.values()]
    return [(p.name, p.stat().st_size) for p in paths]


def _storage_of(files: list[tuple[str, int]]) -> str:
    inverse = {v: k for k, v in STORAGE_SUFFIX.items()}
    kinds = sorted({inverse[Path(name).suffix] for name, _ in files})
    return '+'.join(kinds) if kinds else '-'
