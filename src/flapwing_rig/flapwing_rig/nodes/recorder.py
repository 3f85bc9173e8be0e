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

import math
import re
import signal
import sys
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from types import FrameType
from typing import Any

import rclpy
from rclpy.callback_groups import MutuallyExclusiveCallbackGroup
from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor
from rclpy.node import Node
from rclpy.signals import SignalHandlerOptions
from rclpy.subscription import Subscription
from rclpy.validate_full_topic_name import validate_full_topic_name
from std_srvs.srv import Trigger

from flapwing_rig.bags import (
    BagError,
    BagWriter,
    MessageDefinitionError,
    WrittenBag,
    ensure_type,
    flapwing_typestore,
    message_definition,
)
from flapwing_rig.errors import ConfigError
from flapwing_rig.nodes.recorder_config import (
    DEFAULT_MAX_CACHE_SIZE,
    DEFAULT_QUEUE_DEPTH,
    DEFAULT_RECEIVE_BATCH_S,
    RecorderConfig,
    declare_config,
)
from flapwing_rig.nodes.recorder_io import (
    WRITER_POLL_S,
    WriterThread,
    is_hidden,
    matches_selection,
    offered_to_bag_qos,
    rihs01_of,
    subscription_qos,
)
from flapwing_rig.tools.echo import message_class
from flapwing_sim.ros_common import (
    ERROR,
    OK,
    WARN,
    DiagnosticsPublisher,
    StatusReport,
    draining_subscription,
    init_ros,
    make_taker,
)

__all__ = [
    'DEFAULT_MAX_CACHE_SIZE',
    'DEFAULT_QUEUE_DEPTH',
    'DEFAULT_RECEIVE_BATCH_S',
    'WRITER_POLL_S',
    'Recorder',
    'RecorderConfig',
    'WriterThread',
    'declare_config',
    'is_hidden',
    'main',
    'matches_selection',
    'offered_to_bag_qos',
    'rihs01_of',
    'subscription_qos',
]

NODE_NAME = 'recorder'
# Messages taken per callback beyond the one the executor delivered; bounded so that one busy
# topic cannot starve the others or the timers.
DRAIN_LIMIT = 256
# ... except after a callback that took at least this many messages (a backlog to work off).
BACKLOG_MESSAGES = 64
_NS_PER_S = 1_000_000_000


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
        self._after_failure = ''  # what became of the bag after a failure (diagnostics)
        self._closed: WrittenBag | None = None
        self._rec_clock = self.get_clock()
        try:
            self.bag = BagWriter(
                cfg.output or None,
                options=cfg.bag_options,
                typestore=self._typestore,
                parent=Path.cwd(),
                custom_data={'flapwing.recorder': self.get_fully_qualified_name()},
                overwrite=cfg.overwrite,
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
        # The writer thread reports a failed write here; the bag is finalised in this thread.
        self._failure_wake = self.create_guard_condition(
            self._stop_after_failure, callback_group=self._control_group
        )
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
        # Writer (or diagnostics) thread: stop here, finalise in the executor thread.
        if self._failed is not None:
            return
        self._failed = err
        self.get_logger().error(
            f'writing the bag {self.bag.path} failed, recording stopped: {err}; '
            'finalising what was written (the rest of the graph is not affected)'
        )
        self._failure_wake.trigger()

    def _stop_after_failure(self) -> None:
        """Unsubscribe and finalise the bag after a failed write (once; executor thread).

        The node stays up (its /diagnostics status says ERROR and what became of the bag) until
        it is stopped; nothing else in the graph depends on it.
        """
        if self._failed is None or self._after_failure:
            return
        log = self.get_logger()
        self._discovery_timer.cancel()
        for topic in self._topics.values():
            if topic.subscription is not None:
                self.destroy_subscription(topic.subscription)
                topic.subscription = None
        self._writer.stop()
        unwritten = self._writer.unwritten
        try:
            written = self.bag.close()
        except BagError as err:
            self._after_failure = f'not finalised: {err}'
            log.error(f'{self.bag.path}: {self._after_failure}')
            return
        self._closed = written
        lost = written.lost_messages + unwritten
        self._after_failure = (
            f'finalised: {written.message_count} messages readable in {len(written.files)} '
            f'file(s); {lost} received messages not in it ({written.note or "nothing to repair"})'
        )
        log.error(f'{self.bag.path}: {self._after_failure}')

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
        failure = self._failed or self.bag.failure
        if failure is not None and self._failed is None:
            self._on_writer_error(failure)  # the flusher found it (e.g. the folder deleted)
        if failure is not None:
            rep.add('after_failure', self._after_failure or 'finalising')
            rep.level = ERROR
            rep.message = f'recording to {self.bag.path} stopped: {failure}'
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
        if self._failed is not None:
            self._stop_after_failure()
            self._diag.destroy()
            return self._closed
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
        # After a failed write the node stays up (not recording, /diagnostics ERROR) until
        # stopped, so the failure stays visible; the exit status is then 1.
        while not stop.is_set():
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
