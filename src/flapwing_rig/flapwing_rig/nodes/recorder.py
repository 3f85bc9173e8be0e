"""``recorder``: record topics to a rosbag2 bag (MCAP by default) without losing messages.

Run::

    cfg=install/flapwing_rig/share/flapwing_rig/config/recorder.yaml
    ros2 run flapwing_rig recorder --ros-args -r __ns:=/flapwing --params-file $cfg

What is recorded: the ``topics`` listed (names relative to the node's namespace, or absolute),
plus every topic under ``namespace`` and every topic whose name matches ``regex`` (Python
``re.search``), minus those matching ``exclude_regex`` (applied to the namespace/regex
selection only; an explicitly listed topic is always recorded). Hidden topics (a name token
starting with ``_``) are recorded only when listed. A topic is subscribed once the graph shows at
least one publisher for it; discovery polls every ``discovery_period_s`` and stops when every
listed topic is subscribed and no namespace/regex is given (continued polling costs CPU, see
rosbag2 #1467).

How (docs/bags.md): each subscription is ``raw=True``, so the serialized CDR bytes go straight
into :class:`~flapwing_rig.bags.BagWriter` (no deserialise/serialise round trip); the log time is
the node clock at reception (so ``use_sim_time`` works). The subscription QoS follows the
publishers' offered QoS like rosbag2 (#355): RELIABLE only if every publisher is reliable,
TRANSIENT_LOCAL only if every publisher is; KEEP_LAST with ``queue_depth`` (4000 by default)
so a burst does not overflow the queue. Message definitions and RIHS01 hashes come from the bag
layer's typestore (standard Jazzy types plus flapwing_msgs; other installed types are loaded with
:func:`~flapwing_rig.bags.ensure_type`); a topic whose publisher reports a different type hash is
refused, because its bag would describe the bytes wrongly.

Threads: the executor thread only takes messages and appends them to an in-memory queue; a
dedicated writer thread hands them to the ``BagWriter`` every 10 ms. So disk I/O (a split, an
fsync) never blocks discovery, services or the subscriptions, and the executor never blocks the
disk. The queue is bounded by ``max_cache_size`` bytes (rosbag2's ``--max-cache-size``); a message
that would overflow it is dropped and counted (reported in /diagnostics and the summary).

Why a SingleThreadedExecutor (not the MultiThreadedExecutor): with 3 x 2 kHz + 640 Hz, rclpy's
MultiThreadedExecutor could not keep up (it lost over half the 2 kHz messages), and the
SingleThreadedExecutor draining each ready subscription in its callback (``take_message`` until
empty, as the executor itself takes messages) costs the least CPU, nothing lost
(benchmarks/README.md, "recorder throughput"). The writer thread supplies the decoupling that the
multi-threaded executor would. At that rate most wake-ups still found a single message to take;
a pause of ``receive_batch_s`` (2 ms) after each callback lets messages gather so that one
callback drains several, at about a third of the CPU ("recorder receive batching"). No pause
follows a callback that took a backlog (``BACKLOG_MESSAGES``), so bursts are drained at once.
Log times are then up to a few pauses after their arrival (header stamps are untouched).

Stopping: SIGINT and SIGTERM finalise the bag (pending messages written, last file closed,
``metadata.yaml`` written) and log a summary; exit status 0 (1 if writing failed, 2 if the
parameters are invalid). A SIGKILL leaves a bag for ``recover`` (loss bounded by
``flush_interval_s``; docs/bags.md "Crash-loss bound").

Services (std_srvs/Trigger): ``~/split_bagfile``, ``~/pause`` (messages are discarded while
paused), ``~/resume``. /diagnostics: messages written, write rate, current file, queue, drops.
"""

from __future__ import annotations

import collections
import math
import re
import signal
import sys
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, fields
from pathlib import Path
from types import FrameType, SimpleNamespace
from typing import Any

import rclpy
from rclpy.callback_groups import MutuallyExclusiveCallbackGroup
from rclpy.exceptions import ParameterException
from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.qos import (
    DurabilityPolicy,
    HistoryPolicy,
    QoSProfile,
    ReliabilityPolicy,
)
from rclpy.signals import SignalHandlerOptions
from rclpy.subscription import Subscription
from rclpy.validate_full_topic_name import validate_full_topic_name
from std_srvs.srv import Trigger

from flapwing_rig.bags import (
    BagError,
    BagWriter,
    BagWriterOptions,
    MessageDefinitionError,
    WrittenBag,
    ensure_type,
    flapwing_typestore,
    make_qos,
    message_definition,
)
from flapwing_rig.bags.writer import COMPRESSIONS, STORAGES
from flapwing_rig.errors import ConfigError
from flapwing_rig.tools.echo import message_class
from flapwing_sim.ros_common import (
    ERROR,
    OK,
    WARN,
    DiagnosticsPublisher,
    StatusReport,
    declare_typed,
    draining_subscription,
    init_ros,
    make_taker,
)

NODE_NAME = 'recorder'
# rosbag2's --max-cache-size default (ros2bag/verb/record.py, Jazzy): 100 MiB.
DEFAULT_MAX_CACHE_SIZE = 100 * 1024 * 1024
# Subscription depth: 4000 messages is 2 s at 2 kHz. 1000 (0.5 s) lost ~0.5 s chunks of rig/wrench
# when the recorder was descheduled beside the whole --mcu demo graph on the 2-core VM.
DEFAULT_QUEUE_DEPTH = 4000
# Writer-thread poll period [s]: adds at most this to the crash-loss bound (docs/bags.md).
WRITER_POLL_S = 0.01
# Messages taken per callback beyond the one the executor delivered; bounded so that one busy
# topic cannot starve the others or the timers.
DRAIN_LIMIT = 256
# Pause of the executor thread after each callback [s]: messages then arrive in batches that one
# callback drains, instead of one executor round trip (~100 us of Python) per message
# (benchmarks/README.md, "recorder receive batching").
DEFAULT_RECEIVE_BATCH_S = 0.002
# ... except after a callback that took at least this many messages (a backlog to work off).
BACKLOG_MESSAGES = 64
_NS_PER_S = 1_000_000_000


@dataclass(frozen=True)
class RecorderConfig:
    """Recorder parameters, validated (see the module docstring for their meaning).

    Attributes:
        topics: Explicit topic names (relative names resolve against the node namespace).
        namespace: Record every topic under this namespace ('' = none).
        regex: Record every topic matching this Python regex ('' = none).
        exclude_regex: Exclude matches from the namespace/regex selection ('' = none).
        output: Bag directory to create ('' = ``rosbag2_YYYY_MM_DD-HH_MM_SS`` under cwd).
        storage: 'mcap' or 'sqlite3'.
        max_bag_size: Split a file at this size [bytes]; 0 = never.
        max_bag_duration_s: Split a file at this duration of log time [s]; 0 = never.
        flush_interval_s: Forced-flush period [s]; bounds the loss on a crash.
        fsync: Force every flush to the device (covers power loss too).
        compression: 'none' or 'zstd' (mcap only).
        discovery_period_s: Graph polling period for new topics [s].
        queue_depth: KEEP_LAST depth of every subscription [messages].
        max_cache_size: Bound of the queue between executor and writer thread [bytes];
            0 = unbounded.
        receive_batch_s: Pause of the executor thread after each callback [s] (messages are
            taken in batches; their log time is up to a few pauses after their arrival);
            0 = no pause.
    """

    topics: tuple[str, ...] = ()
    namespace: str = ''
    regex: str = ''
    exclude_regex: str = ''
    output: str = ''
    storage: str = 'mcap'
    max_bag_size: int = 0
    max_bag_duration_s: float = 0.0
    flush_interval_s: float = 1.0
    fsync: bool = True
    compression: str = 'none'
    discovery_period_s: float = 0.2
    queue_depth: int = DEFAULT_QUEUE_DEPTH
    max_cache_size: int = DEFAULT_MAX_CACHE_SIZE
    receive_batch_s: float = DEFAULT_RECEIVE_BATCH_S
    bag_options: BagWriterOptions = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        # BagWriterOptions validates storage, compression and the split/flush values with
        # messages that name the parameter (same names) and its valid range.
        options = BagWriterOptions(
            storage=self.storage,
            max_bag_size=self.max_bag_size,
            max_bag_duration_s=self.max_bag_duration_s,
            flush_interval_s=self.flush_interval_s,
            fsync=self.fsync,
            compression=self.compression,
        )
        object.__setattr__(self, 'bag_options', options)
        for name in ('regex', 'exclude_regex'):
            pattern = getattr(self, name)
            try:
                re.compile(pattern)
            except re.error as err:
                msg = f'{name}={pattern!r} is not a valid Python regular expression: {err}'
                raise ConfigError(msg) from None
        if not 0.01 <= self.discovery_period_s <= 3600.0:
            msg = f'discovery_period_s={self.discovery_period_s} must be in [0.01, 3600] s'
            raise ConfigError(msg)
        if not 1 <= self.queue_depth <= 1_000_000:
            msg = f'queue_depth={self.queue_depth} must be in [1, 1000000] messages'
            raise ConfigError(msg)
        if self.max_cache_size < 0:
            msg = f'max_cache_size={self.max_cache_size} B must be >= 0 (0 = unbounded)'
            raise ConfigError(msg)
        if not 0.0 <= self.receive_batch_s <= 0.05:
            msg = f'receive_batch_s={self.receive_batch_s} must be in [0, 0.05] s (0 = no pause)'
            raise ConfigError(msg)
        for i, name in enumerate(self.topics):
            if not name.strip():
                msg = f'topics[{i}]={name!r} is empty; give topic names like sim/twist'
                raise ConfigError(msg)
        if not (self.topics or self.namespace or self.regex):
            msg = (
                'nothing to record: set topics (a list of names), namespace (record all '
                'topics under it) or regex'
            )
            raise ConfigError(msg)
        if self.output and Path(self.output).exists():
            msg = f'output={self.output!r} exists already; a bag is always a new directory'
            raise ConfigError(msg)


def declare_config(node: Node) -> RecorderConfig:
    """Declare every recorder parameter (read-only, with description and unit) and read them.

    Raises:
        ConfigError: A value has the wrong type or is out of range; the message names the
            parameter and its valid range.
    """
    # The class defaults (an instance would fail validation: it selects no topic).
    d = SimpleNamespace(**{f.name: f.default for f in fields(RecorderConfig) if f.init})
    try:
        # An empty-list default would be typed BYTE_ARRAY by rclpy: declare the type instead.
        topics = declare_typed(
            node,
            'topics',
            Parameter.Type.STRING_ARRAY,
            'Topics to record (relative to the node namespace or absolute)',
            read_only=True,
        )
        values: dict[str, Any] = {'topics': tuple(topics or ())}
        spec: list[tuple[str, Any, str, dict[str, Any]]] = [
            ('namespace', d.namespace, 'Record all topics under this namespace', {}),
            ('regex', d.regex, 'Record all topics matching this Python regex', {}),
            ('exclude_regex', d.exclude_regex, 'Exclude from the namespace/regex matches', {}),
            ('output', d.output, 'Bag directory to create (empty: time-named under cwd)', {}),
            ('storage', d.storage, 'Storage plugin', {'choices': sorted(STORAGES)}),
            ('max_bag_size', d.max_bag_size, 'Split size, 0 = off', {'unit': 'B', 'min': 0}),
            (
                'max_bag_duration_s',
                d.max_bag_duration_s,
                'Split duration, 0 = off',
                {'unit': 's', 'min': 0.0},
            ),
            (
                'flush_interval_s',
                d.flush_interval_s,
                'Forced flush period (bounds the loss on a crash), > 0',
                {'unit': 's', 'max': 3600.0},
            ),
            ('fsync', d.fsync, 'fsync every flush (power-loss safety)', {}),
            ('compression', d.compression, 'Chunk compression', {'choices': COMPRESSIONS}),
            (
                'discovery_period_s',
                d.discovery_period_s,
                'Graph polling period for new topics',
                {'unit': 's', 'min': 0.01, 'max': 3600.0},
            ),
            (
                'queue_depth',
                d.queue_depth,
                'KEEP_LAST depth of each subscription',
                {'unit': 'messages', 'min': 1, 'max': 1_000_000},
            ),
            (
                'max_cache_size',
                d.max_cache_size,
                'Bound of the queue to the writer thread, 0 = unbounded',
                {'unit': 'B', 'min': 0},
            ),
            (
                'receive_batch_s',
                d.receive_batch_s,
                (
                    'Pause after each callback so that messages are taken in batches (CPU); '
                    'their log time is then up to a few pauses late, 0 = no pause'
                ),
                {'unit': 's', 'min': 0.0, 'max': 0.05},
            ),
        ]
        for name, default, text, extra in spec:
            values[name] = declare_typed(
                node,
                name,
                default,
                text,
                unit=extra.get('unit', ''),
                min_value=extra.get('min'),
                max_value=extra.get('max'),
                choices=extra.get('choices', ()),
                read_only=True,
            )
    except ParameterException as err:
        msg = f'invalid recorder parameter: {err}'
        raise ConfigError(msg) from None
    return RecorderConfig(**values)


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

    def _drain(self) -> None:
        queue, write = self._queue, self._bag.write
        while queue:
            topic, t_ns, data = queue.popleft()
            write(topic, t_ns, data)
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


@dataclass
class _Topic:
    """A topic being recorded."""

    name: str
    msgtype: str
    subscription: Subscription | None = None
    received: int = 0


class Recorder(Node):
    """The recorder node (see the module docstring).

    Args:
        node_name: Node name.
        **kwargs: Passed to :class:`rclpy.node.Node` (``context``, ``parameter_overrides``,
            ``namespace``...).

    Raises:
        ConfigError: Invalid parameters (names the parameter and its valid range), or the
            output directory exists.
        BagError: The bag cannot be created.
    """

    def __init__(self, node_name: str = NODE_NAME, **kwargs: Any) -> None:
        super().__init__(node_name, **kwargs)
        try:
            self.config = declare_config(self)
            self._explicit = self._resolve_explicit(self.config.topics)
            self._namespace = self._resolve_namespace(self.config.namespace)
        except ConfigError:
            self.destroy_node()
            raise
        cfg = self.config
        self._regex = re.compile(cfg.regex) if cfg.regex else None
        self._exclude = re.compile(cfg.exclude_regex) if cfg.exclude_regex else None
        self._typestore = flapwing_typestore()
        self._topics: dict[str, _Topic] = {}
        self._takers: dict[str, Callable[[], bytes | None] | None] = {}
        self._refused: dict[str, str] = {}
        self._paused = False
        self._discarded_paused = 0
        self.taken = 0  # messages taken since the main loop last looked (receive_batch_s)
        self._failed: BagError | None = None
        self._closed: WrittenBag | None = None
        self._rec_clock = self.get_clock()
        try:
            self.bag = BagWriter(
                cfg.output or None,
                options=cfg.bag_options,
                typestore=self._typestore,
                parent=Path.cwd(),
                custom_data={'flapwing.recorder': self.get_fully_qualified_name()},
            ).open()
        except (BagError, ConfigError):
            self.destroy_node()
            raise
        self._writer = WriterThread(self.bag, cfg.max_cache_size, self._on_writer_error)
        # Subscriptions in one group, everything else in another: with a multi-threaded
        # executor (composition) the control plane stays responsive; with the single-threaded
        # one the writer thread already keeps disk time out of all callbacks.
        self._data_group = MutuallyExclusiveCallbackGroup()
        self._control_group = MutuallyExclusiveCallbackGroup()
        self._discovery_timer = self.create_timer(
            cfg.discovery_period_s, self._discover, callback_group=self._control_group
        )
        for name, cb in (
            ('~/split_bagfile', self._srv_split),
            ('~/pause', self._srv_pause),
            ('~/resume', self._srv_resume),
        ):
            self.create_service(Trigger, name, cb, callback_group=self._control_group)
        self._diag = DiagnosticsPublisher(self, period_s=1.0)
        self._diag.add('bag', self._diag_task)
        self._diag_last = (time.monotonic(), 0)
        self.get_logger().info(
            f'recording to {self.bag.path} ({cfg.storage}, flush every '
            f'{cfg.flush_interval_s:g} s); topics: {sorted(self._explicit) or "-"}, '
            f'namespace: {self._namespace or "-"}, regex: {cfg.regex or "-"}'
        )
        self._discover()

    # -- configuration -----------------------------------------------------------------------

    def _resolve_explicit(self, topics: Sequence[str]) -> frozenset[str]:
        resolved = set()
        for i, name in enumerate(topics):
            try:
                full = self.resolve_topic_name(name.strip())
                validate_full_topic_name(full)
            except Exception as err:  # rclpy raises several name-validation exception types
                msg = f'topics[{i}]={name!r} is not a valid topic name: {err}'
                raise ConfigError(msg) from None
            resolved.add(full)
        return frozenset(resolved)

    def _resolve_namespace(self, namespace: str) -> str:
        ns = namespace.strip()
        if not ns:
            return ''
        if ns == '/':
            return '/'
        if not ns.startswith('/'):
            base = self.get_namespace().rstrip('/')
            ns = f'{base}/{ns}'
        ns = ns.rstrip('/')
        try:
            validate_full_topic_name(ns)
        except Exception as err:
            msg = f'namespace={namespace!r} is not a valid namespace: {err}'
            raise ConfigError(msg) from None
        return ns

    # -- discovery ---------------------------------------------------------------------------

    @property
    def waiting_for(self) -> list[str]:
        """Listed topics not subscribed yet (no publisher seen, or refused)."""
        return sorted(self._explicit - self._topics.keys())

    @property
    def recorded_topics(self) -> dict[str, str]:
        """Subscribed topics and their types."""
        return {t.name: t.msgtype for t in self._topics.values()}

    def _discover(self) -> None:
        if self._closed is not None:
            return
        for name, types in self.get_topic_names_and_types():
            if name in self._topics or name in self._refused:
                continue
            if name not in self._explicit and not matches_selection(
                name, namespace=self._namespace, regex=self._regex, exclude=self._exclude
            ):
                continue
            self._try_subscribe(name, types)
        if not self.waiting_for and not self._namespace and self._regex is None:
            # Everything listed is subscribed: stop polling the graph.
            self._discovery_timer.cancel()

    def _try_subscribe(self, name: str, types: Sequence[str]) -> None:
        log = self.get_logger()
        publishers = self.get_publishers_info_by_topic(name)
        if not publishers:
            return  # only subscribers so far (like rosbag2 without --include-unpublished)
        msgtype = types[0]
        if len(types) > 1:
            log.warning(f'{name} has several types {list(types)}; recording {msgtype}')
        try:
            if msgtype not in self._typestore.fielddefs:
                ensure_type(self._typestore, msgtype)
            msgdef, rihs01 = message_definition(self._typestore, msgtype)
            cls = message_class(msgtype)
        except (MessageDefinitionError, ValueError) as err:
            self._refuse(name, f'no message definition for {msgtype}: {err}')
            return
        reported = {rihs01_of(p.topic_type_hash) for p in publishers if p.topic_type == msgtype}
        reported.discard('')
        if reported and reported != {rihs01}:
            self._refuse(
                name,
                f'publishers report type hash {sorted(reported)} but the definition found for '
                f'{msgtype} hashes to {rihs01}: the bag would misdescribe the messages',
            )
            return
        offered = [p.qos_profile for p in publishers if p.topic_type == msgtype]
        try:
            self.bag.add_topic(
                name,
                msgtype,
                qos=[offered_to_bag_qos(q) for q in offered],
                msgdef=msgdef,
                rihs01=rihs01,
            )
        except BagError as err:
            self._refuse(name, str(err))
            return
        topic = _Topic(name, msgtype)
        qos = subscription_qos(offered, self.config.queue_depth)
        # One executor wake-up takes the whole backlog (one round trip per message is what makes
        # rclpy slow at kHz rates, module docstring).
        sub = draining_subscription(
            self,
            cls,
            name,
            self._make_callback(topic),
            qos,
            raw=True,
            limit=DRAIN_LIMIT,
            callback_group=self._data_group,
        )
        topic.subscription = sub
        self._topics[name] = topic
        self._takers[name] = make_taker(sub)
        log.info(
            f'recording {name} [{msgtype}] ({qos.reliability.name.lower()}, '
            f'{qos.durability.name.lower()}, depth {qos.depth})'
        )

    def _refuse(self, name: str, reason: str) -> None:
        self._refused[name] = reason
        self.get_logger().error(f'not recording {name}: {reason}')

    # -- messages ----------------------------------------------------------------------------

    def _make_callback(self, topic: _Topic) -> Callable[[bytes], None]:
        name = topic.name
        put = self._writer.put
        now = self._rec_clock.now

        def on_message(data: bytes) -> None:
            self.taken += 1
            if self._paused:
                self._discarded_paused += 1
                return
            put(name, now().nanoseconds, data)
            topic.received += 1

        return on_message

    def _on_writer_error(self, err: BagError) -> None:
        self._failed = err
        self.get_logger().fatal(f'writing the bag failed, stopping: {err}')

    @property
    def failed(self) -> BagError | None:
        """The write error that stopped recording, if any."""
        return self._failed

    @property
    def received(self) -> dict[str, int]:
        """Messages received per topic (including any dropped at a full queue)."""
        return {t.name: t.received for t in self._topics.values()}

    @property
    def written(self) -> int:
        """Messages handed to the bag writer so far."""
        return self._writer.written

    # -- services ----------------------------------------------------------------------------

    def _srv_split(self, request: Trigger.Request, response: Trigger.Response) -> Any:
        try:
            split = self.bag.split()
        except BagError as err:
            response.success, response.message = False, f'split failed: {err}'
            return response
        files = self.bag.file_paths
        response.success = True
        response.message = (
            f'now writing {files[-1].name}' if split else 'current file is empty, not split'
        )
        return response

    def _srv_pause(self, request: Trigger.Request, response: Trigger.Response) -> Any:
        was, self._paused = self._paused, True
        response.success = True
        response.message = 'already paused' if was else 'paused (messages are discarded)'
        if not was:
            self.get_logger().info('paused')
        return response

    def _srv_resume(self, request: Trigger.Request, response: Trigger.Response) -> Any:
        was, self._paused = self._paused, False
        response.success = True
        response.message = 'resumed' if was else 'was not paused'
        if was:
            self.get_logger().info('resumed')
        return response

    @property
    def paused(self) -> bool:
        """True while recording is paused."""
        return self._paused

    # -- diagnostics -------------------------------------------------------------------------

    def _diag_task(self, rep: StatusReport) -> StatusReport:
        now, written = time.monotonic(), self._writer.written
        t0, w0 = self._diag_last
        self._diag_last = (now, written)
        rate = (written - w0) / (now - t0) if now > t0 else math.nan
        dropped = sum(self._writer.dropped.values())
        files = self.bag.file_paths if self.bag.is_open else []
        rep.add('bag', str(self.bag.path))
        rep.add('current_file', files[-1].name if files else '')
        rep.add('files', len(files))
        rep.add('messages_written', written)
        rep.add('write_rate_hz', float(rate))
        rep.add('topics', len(self._topics))
        rep.add('queued_messages', self._writer.queued)
        rep.add('queued_bytes', self._writer.queued_bytes)
        rep.add('dropped_messages', dropped)
        rep.add('paused', self._paused)
        rep.add('discarded_while_paused', self._discarded_paused)
        if self._failed is not None:
            rep.level, rep.message = ERROR, f'writing failed: {self._failed}'
        elif dropped:
            rep.level, rep.message = ERROR, f'{dropped} messages dropped (queue full)'
        elif self._refused:
            rep.level, rep.message = WARN, f'not recording {sorted(self._refused)}'
        elif self._paused:
            rep.level, rep.message = WARN, 'paused'
        elif self.waiting_for:
            rep.level, rep.message = WARN, f'waiting for publishers of {self.waiting_for}'
        else:
            rep.level, rep.message = OK, 'recording'
        return rep

    # -- shutdown ----------------------------------------------------------------------------

    def close(self) -> WrittenBag | None:
        """Finalise the bag: take what is queued, write it, close, log a summary. Idempotent.

        Returns:
            What was written, or None if the bag could not be finalised (run ``recover``).
        """
        if self._closed is not None:
            return self._closed
        log = self.get_logger()
        self._discovery_timer.cancel()
        self._diag.destroy()
        # Take what the middleware already holds, then stop receiving.
        for topic in self._topics.values():
            take = self._takers.get(topic.name)
            while take is not None and not self._paused:
                data = take()
                if data is None:
                    break
                self._writer.put(topic.name, self._rec_clock.now().nanoseconds, data)
                topic.received += 1
            if topic.subscription is not None:
                self.destroy_subscription(topic.subscription)
                topic.subscription = None
        self._writer.stop()
        counts = self.bag.message_counts
        try:
            written = self.bag.close()
        except BagError as err:
            log.error(f'cannot finalise {self.bag.path}: {err}; run `recover` on it')
            self.bag.abort()
            return None
        self._closed = written
        dropped = sum(self._writer.dropped.values())
        duration = 0.0
        if written.files and written.message_count:
            start = min(f.start_ns for f in written.files if f.message_count)
            end = max(f.end_ns for f in written.files if f.message_count)
            duration = (end - start) / _NS_PER_S
        head = (
            f'bag {written.path}: {written.message_count} messages in {len(written.files)} '
            f'{written.storage} file(s) over {duration:.3f} s; dropped {dropped}'
        )
        lines = [head]
        width = max((len(n) for n in counts), default=0)
        for name in sorted(counts):
            lost = self._writer.dropped[name]
            extra = f' (dropped {lost})' if lost else ''
            lines.append(f'  {name:<{width}}  {counts[name]:>9d}{extra}')
        for name, reason in sorted(self._refused.items()):
            lines.append(f'  {name:<{width}}  not recorded: {reason}')
        log.info('\n'.join(lines))
        return written


def main(args: Sequence[str] | None = None) -> int:
    """Entry point (``ros2 run flapwing_rig recorder``): record until SIGINT/SIGTERM.

    Returns:
        0 after a clean finish, 1 if writing failed, 2 if the parameters are invalid.
    """
    argv = list(sys.argv if args is None else ['recorder', *args])
    init_ros(args=argv, signal_handler_options=SignalHandlerOptions.NO)
    stop = threading.Event()

    def on_signal(signum: int, frame: FrameType | None) -> None:
        # Runs in the main thread between two spin_once calls (<= 0.1 s after the signal).
        stop.set()

    signal.signal(signal.SIGINT, on_signal)
    signal.signal(signal.SIGTERM, on_signal)
    logger = rclpy.logging.get_logger(NODE_NAME)
    try:
        node = Recorder()
    except (ConfigError, BagError) as err:
        logger.fatal(f'refusing to start: {err}')
        rclpy.try_shutdown()
        return 2
    executor = SingleThreadedExecutor()
    executor.add_node(node)
    status = 0
    try:
        while not stop.is_set() and node.failed is None:
            executor.spin_once(timeout_sec=0.1)
            # Pause only while messages trickle in; a callback that took a backlog (a burst,
            # or catching up after this process was descheduled) is followed at once.
            taken, node.taken = node.taken, 0
            if node.config.receive_batch_s and taken < BACKLOG_MESSAGES:
                time.sleep(node.config.receive_batch_s)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        # A second signal while finalising must not interrupt writing metadata.yaml.
        signal.signal(signal.SIGINT, signal.SIG_IGN)
        signal.signal(signal.SIGTERM, signal.SIG_IGN)
        written = node.close()
        if written is None or node.failed is not None:
            status = 1
        executor.remove_node(node)
        node.destroy_node()
        executor.shutdown(timeout_sec=1.0)
        rclpy.try_shutdown()
    return status


if __name__ == '__main__':
    sys.exit(main())
