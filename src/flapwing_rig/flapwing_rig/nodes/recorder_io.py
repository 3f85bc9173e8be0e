"""Recorder helpers without a node: which topics, with which QoS, and the writer thread.

Split from :mod:`flapwing_rig.nodes.recorder` (the node).
"""

from __future__ import annotations

import collections
import re
import threading
from collections.abc import Callable, Sequence
from typing import Any

from rclpy.qos import (
    DurabilityPolicy,
    HistoryPolicy,
    QoSProfile,
    ReliabilityPolicy,
)

from flapwing_rig.bags import BagError, BagWriter, make_qos

__all__ = [
    'WRITER_POLL_S',
    'WriterThread',
    'is_hidden',
    'matches_selection',
    'offered_to_bag_qos',
    'rihs01_of',
    'subscription_qos',
]

# Writer-thread poll period [s]: adds at most this to the crash-loss bound (docs/bags.md).
WRITER_POLL_S = 0.01


def subscription_qos(offered: Sequence[QoSProfile], depth: int) -> QoSProfile:
    """QoS to record a topic with, adapted to its publishers' offered QoS like rosbag2.

    Args:
        offered: QoS of every publisher of the topic (from the graph).
        depth: KEEP_LAST depth [messages].

    Returns:
        RELIABLE if every publisher is reliable (else BEST_EFFORT, which matches both);
        TRANSIENT_LOCAL if every publisher is (else VOLATILE).
    """
    reliable = bool(offered) and all(p.reliability == ReliabilityPolicy.RELIABLE for p in offered)
    latched = bool(offered) and all(
        p.durability == DurabilityPolicy.TRANSIENT_LOCAL for p in offered
    )
    return QoSProfile(
        history=HistoryPolicy.KEEP_LAST,
        depth=depth,
        reliability=ReliabilityPolicy.RELIABLE if reliable else ReliabilityPolicy.BEST_EFFORT,
        durability=DurabilityPolicy.TRANSIENT_LOCAL if latched else DurabilityPolicy.VOLATILE,
    )


def offered_to_bag_qos(profile: QoSProfile) -> Any:
    """Convert an rclpy QoS profile (a publisher's offered QoS) to the bag's QoS record."""

    def ns(duration: Any) -> int:
        return max(0, int(duration.nanoseconds))

    return make_qos(
        reliability=int(profile.reliability),
        durability=int(profile.durability),
        history=int(profile.history),
        depth=int(profile.depth),
        deadline_ns=ns(profile.deadline),
        lifespan_ns=ns(profile.lifespan),
        liveliness=int(profile.liveliness),
        liveliness_lease_duration_ns=ns(profile.liveliness_lease_duration),
        avoid_ros_namespace_conventions=bool(profile.avoid_ros_namespace_conventions),
    )


def is_hidden(topic: str) -> bool:
    """True for a hidden topic name (a token starting with '_', rclpy's convention)."""
    return any(token.startswith('_') for token in topic.split('/'))


def matches_selection(
    topic: str,
    *,
    namespace: str,
    regex: re.Pattern[str] | None,
    exclude: re.Pattern[str] | None,
) -> bool:
    """Whether a discovered topic falls into the namespace/regex selection.

    Args:
        topic: Absolute topic name.
        namespace: Absolute namespace without trailing '/' ('' = no namespace selection; '/'
            selects everything).
        regex: Include pattern (``re.search``), or None.
        exclude: Exclude pattern (``re.search``), or None.
    """
    if is_hidden(topic):
        return False
    selected = False
    if namespace:
        selected = namespace == '/' or topic.startswith(namespace + '/')
    if not selected and regex is not None:
        selected = regex.search(topic) is not None
    return selected and not (exclude is not None and exclude.search(topic) is not None)


def rihs01_of(type_hash: Any) -> str:
    """RIHS01 string of an rclpy ``TypeHash`` ('' if the publisher reports none)."""
    if type_hash is None or getattr(type_hash, 'version', -1) != 1:
        return ''
    return f'RIHS01_{bytes(type_hash.value).hex()}'


class WriterThread:
    """Queue between the executor thread and the bag: ``put`` never touches the disk.

    One producer thread (the executor) calls :meth:`put`; the writer thread drains the queue
    into ``bag.write`` every :data:`WRITER_POLL_S`. Counters are single-writer (bytes in by the
    producer, bytes out by the writer), so no lock is needed on the hot path.

    Args:
        bag: An open bag writer.
        max_cache_size: Queue bound [bytes]; 0 = unbounded.
        on_error: Called once from the writer thread when a write fails (the thread stops).
    """

    def __init__(
        self,
        bag: BagWriter,
        max_cache_size: int,
        on_error: Callable[[BagError], None],
    ) -> None:
        self._bag = bag
        self._max = max_cache_size
        self._on_error = on_error
        self._queue: collections.deque[tuple[str, int, bytes]] = collections.deque()
        self._bytes_in = 0
        self._bytes_out = 0
        self.written = 0
        self.dropped: collections.Counter[str] = collections.Counter()
        self.error: BagError | None = None
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name='bag-writer', daemon=True)
        self._thread.start()

    @property
    def queued(self) -> int:
        """Messages waiting for the writer thread."""
        return len(self._queue)

    @property
    def queued_bytes(self) -> int:
        """Bytes waiting for the writer thread."""
        return self._bytes_in - self._bytes_out

    def put(self, topic: str, t_ns: int, data: bytes) -> bool:
        """Queue one message (executor thread); False if dropped (queue full or failed)."""
        if self.error is not None or (
            self._max and self._bytes_in - self._bytes_out + len(data) > self._max
        ):
            self.dropped[topic] += 1
            return False
        self._bytes_in += len(data)
        self._queue.append((topic, t_ns, data))
        return True

    @property
    def unwritten(self) -> int:
        """Messages still queued (after a failure: those the bag will never get)."""
        return len(self._queue)

    def _drain(self) -> None:
        queue, write = self._queue, self._bag.write
        while queue:
            topic, t_ns, data = queue[0]
            write(topic, t_ns, data)
            queue.popleft()
            self._bytes_out += len(data)
            self.written += 1

    def _run(self) -> None:
        try:
            while not self._stop.wait(WRITER_POLL_S):
                self._drain()
            self._drain()
        except BagError as err:
            self.error = err
            self._on_error(err)

    def stop(self) -> None:
        """Write everything still queued, then end the thread (idempotent)."""
        self._stop.set()
        self._thread.join()
