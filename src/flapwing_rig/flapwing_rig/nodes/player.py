"""``player``: republish a bag with its original timing (``ros2 bag play`` for this workspace).

Run::

    ros2 run flapwing_rig player bags/steady_5hz --rate 2 --clock 100
    ros2 run flapwing_rig player BAG --topics /flapwing/rig/wrench --start-offset 10 --loop

Each message's serialized CDR bytes, as stored, are published unchanged (``Publisher.publish``
with ``bytes``) on a publisher of the recorded type; the type's Python class is imported from
its name (``pkg/msg/Name``), so the package must be installed (topics of unknown types are
skipped with a warning). A message with log time *t* is published at wall time
``start + delay + (t - t0) / rate`` with ``t0`` = bag start + ``--start-offset``; the deadlines
are absolute (``time.monotonic``), so sleep overshoot never accumulates. Playback runs in its own
thread; the main thread spins the node (parameters, use_sim_time).

``--wait-for-subscribers S`` (not a rosbag2 option) first waits up to S seconds until every
topic's publisher has matched a subscriber, then ``--delay`` applies: DDS discovery between two
processes took from 0.1 s to over 2 s on the test VM, and a message published before the match
is lost.

QoS per topic from the bag's recorded offered profiles: RELIABLE unless a recorded publisher
was best effort, TRANSIENT_LOCAL only if every recorded publisher was; KEEP_LAST with
``--qos-depth`` (DDS does not report the publishers' depth, so the bag cannot tell it).

``--clock [HZ]`` publishes ``rosgraph_msgs/Clock`` on ``/clock`` at HZ (40 Hz if given bare, as
rosbag2) with the bag time that corresponds to the current wall time, so nodes with
``use_sim_time`` follow the bag; a recorded ``/clock`` topic is then not played. The clock never
runs ahead of the next message not yet published (after a stall it waits for the messages), and
within a pass it never goes back; ``--loop`` starts each pass at the bag's start time again (a
backwards jump for every node on ``use_sim_time``, as with ``ros2 bag play --loop``).

Pause: the ``paused`` parameter (``ros2 param set /player paused true``, ``false`` continues;
``--start-paused``) holds the playback: no message goes out, the clock keeps being published at
the bag time of the pause, and on resuming every deadline moves by the pause's length, so the
bag's timing and the clock continue where they stopped. The clock
publisher is BEST_EFFORT depth 1, like rclcpp's ``ClockQoS`` (rclpy's time source subscribes so).

Exit status: 0 after the last message (``--loop``: after SIGINT/SIGTERM), 1 if the bag cannot be
played, 2 on invalid arguments.
"""

from __future__ import annotations

import argparse
import math
import signal
import sys
import threading
import time
from collections.abc import Callable, Mapping, Sequence
from contextlib import ExitStack
from dataclasses import dataclass, field
from pathlib import Path
from types import FrameType
from typing import Any

import rclpy
from rcl_interfaces.msg import ParameterDescriptor, SetParametersResult
from rclpy.duration import Duration
from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from rclpy.signals import SignalHandlerOptions
from rosbags.interfaces import QosDurability, QosReliability
from rosgraph_msgs.msg import Clock

from flapwing_rig.bags import BagError, BagReadError, open_reader
from flapwing_rig.errors import ConfigError
from flapwing_rig.tools.echo import message_class
from flapwing_sim.ros_common import init_ros

NODE_NAME = 'player'
CLOCK_TOPIC = '/clock'
# rosbag2 play: "--clock" without a value publishes at 40 Hz (ros2bag/verb/play.py, Jazzy).
DEFAULT_CLOCK_HZ = 40.0
DEFAULT_QOS_DEPTH = 1000
# After the last message, wait this long for reliable subscribers to acknowledge everything.
ACK_TIMEOUT_S = 2.0
_NS_PER_S = 1_000_000_000


@dataclass(frozen=True)
class PlayerOptions:
    """What to play and how (the command-line options).

    Attributes:
        bag: Bag directory (or a single .mcap/.db3 file).
        rate: Playback rate factor (> 0; 2 = twice as fast).
        loop: Start over at the end, until stopped.
        topics: Only these recorded topic names (empty: all).
        start_offset_s: Skip this much of the bag's start [s], >= 0.
        clock_hz: Publish /clock at this rate [Hz]; 0 = off.
        delay_s: Wait this long before the first message [s], >= 0 (lets subscribers match).
        remap: Recorded topic name -> published name.
        qos_depth: KEEP_LAST depth of every publisher [messages], >= 1.
        progress: Print a progress line to stderr every second.
        wait_for_subscribers_s: Before playing, wait up to this long [s] until every topic's
            publisher has a matched subscriber (0 = do not wait; not a rosbag2 option).
        start_paused: Start paused (the ``paused`` parameter then continues it).
    """

    bag: Path
    rate: float = 1.0
    loop: bool = False
    topics: tuple[str, ...] = ()
    start_offset_s: float = 0.0
    clock_hz: float = 0.0
    delay_s: float = 0.0
    remap: Mapping[str, str] = field(default_factory=dict)
    qos_depth: int = DEFAULT_QOS_DEPTH
    progress: bool = False
    wait_for_subscribers_s: float = 0.0
    start_paused: bool = False

    def __post_init__(self) -> None:
        checks = (
            ('rate', self.rate, 0.0 < self.rate <= 1e6, '(0, 1e6]'),
            ('start_offset', self.start_offset_s, 0.0 <= self.start_offset_s < 1e9, '>= 0 s'),
            ('clock', self.clock_hz, 0.0 <= self.clock_hz <= 10_000.0, '(0, 10000] Hz'),
            ('delay', self.delay_s, 0.0 <= self.delay_s <= 3600.0, '[0, 3600] s'),
            (
                'wait_for_subscribers',
                self.wait_for_subscribers_s,
                0.0 <= self.wait_for_subscribers_s <= 3600.0,
                '[0, 3600] s',
            ),
            ('qos_depth', self.qos_depth, 1 <= self.qos_depth <= 1_000_000, '[1, 1000000]'),
        )
        for name, value, ok, valid in checks:
            # math.isfinite also rejects NaN, which every comparison above lets through.
            if not ok or not math.isfinite(value):
                msg = f'--{name.replace("_", "-")}={value} must be in {valid}'
                raise ConfigError(msg)


def parse_remap(items: Sequence[str]) -> dict[str, str]:
    """Parse ``old:=new`` pairs (``--remap``).

    Raises:
        ConfigError: An item is not of the form ``old:=new`` with both names non-empty.
    """
    out: dict[str, str] = {}
    for item in items:
        old, sep, new = item.partition(':=')
        if not sep or not old.strip() or not new.strip():
            msg = f'--remap {item!r} is not of the form old:=new'
            raise ConfigError(msg)
        out[old.strip()] = new.strip()
    return out


def publisher_qos(offered: Sequence[Any], depth: int) -> QoSProfile:
    """QoS to republish a topic with, from its recorded offered profiles (rosbags ``Qos``).

    Args:
        offered: Recorded profiles (may be empty: then RELIABLE, VOLATILE).
        depth: KEEP_LAST depth [messages].
    """
    best_effort = any(q.reliability == QosReliability.BEST_EFFORT for q in offered)
    latched = bool(offered) and all(q.durability == QosDurability.TRANSIENT_LOCAL for q in offered)
    return QoSProfile(
        history=HistoryPolicy.KEEP_LAST,
        depth=depth,
        reliability=ReliabilityPolicy.BEST_EFFORT if best_effort else ReliabilityPolicy.RELIABLE,
        durability=DurabilityPolicy.TRANSIENT_LOCAL if latched else DurabilityPolicy.VOLATILE,
    )


class Playback:
    """The timing loop, free of ROS: messages in log-time order in, publish calls out.

    Args:
        messages: Called once per pass; yields ``(topic, log_time_ns, data)`` from ``t0_ns``
            on, in log-time order.
        publish: ``publish(topic, data)``.
        t0_ns: Bag time that maps to the start of a pass [ns].
        rate: Rate factor (> 0).
        loop: Repeat passes until stopped.
        clock: ``clock(bag_time_ns)`` publishes the clock, or None.
        clock_hz: Clock rate [Hz] (used when ``clock`` is given).
        delay_s: Wait before the first pass [s].
        progress: ``progress(bag_time_ns, published)`` called about once per second, or None.
    """

    def __init__(
        self,
        messages: Callable[[], Any],
        publish: Callable[[str, bytes], None],
        *,
        t0_ns: int,
        rate: float = 1.0,
        loop: bool = False,
        clock: Callable[[int], None] | None = None,
        clock_hz: float = DEFAULT_CLOCK_HZ,
        delay_s: float = 0.0,
        progress: Callable[[int, int], None] | None = None,
    ) -> None:
        self._messages = messages
        self._publish = publish
        self._t0 = t0_ns
        self._rate = rate
        self._loop = loop
        self._clock = clock
        self._clock_period = 1.0 / clock_hz if clock is not None else math.inf
        self._delay = delay_s
        self._progress = progress
        self.stop_event = threading.Event()
        self.published = 0
        self.passes = 0
        self._wall0 = 0.0
        self._next_clock = math.inf
        self._clock_ns = t0_ns
        self._next_progress = math.inf
        # Pause: guarded by _lock; _changed wakes the loop (pause, resume, stop).
        self._lock = threading.Lock()
        self._changed = threading.Event()
        self._paused_at: float | None = None

    def bag_time_ns(self, wall: float) -> int:
        """Bag time [ns] that corresponds to monotonic wall time ``wall`` in the current pass."""
        with self._lock:
            if self._paused_at is not None:
                wall = min(wall, self._paused_at)
            wall0 = self._wall0
        return self._t0 + round((wall - wall0) * self._rate * _NS_PER_S)

    @property
    def paused(self) -> bool:
        """True while playback is paused."""
        return self._paused_at is not None

    def pause(self) -> None:
        """Hold playback: no message is published, the clock stays at the pause's bag time.

        The clock is still published at ``clock_hz`` (as ``ros2 bag play`` does), so a node
        that joins during the pause gets it.
        """
        with self._lock:
            if self._paused_at is None:
                self._paused_at = time.monotonic()
        self._changed.set()

    def resume(self) -> None:
        """Continue from the bag time of the pause (every deadline moves by the pause's length)."""
        with self._lock:
            if self._paused_at is not None:
                held = time.monotonic() - self._paused_at
                self._wall0 += held
                self._next_progress += held
                self._paused_at = None
        self._changed.set()

    def stop(self) -> None:
        """Ask :meth:`run` to return (from any thread)."""
        self.stop_event.set()
        self._changed.set()

    def _sleep(self, seconds: float) -> bool:
        """Sleep up to ``seconds`` or until paused, resumed or stopped; False if stopped.

        Woken by :meth:`pause`, :meth:`resume` and :meth:`stop`; a bare ``stop_event.set()``
        is seen within 50 ms.
        """
        end = time.monotonic() + seconds
        while not self.stop_event.is_set():
            left = end - time.monotonic()
            if left <= 0.0 or self._changed.wait(min(left, 0.05)):
                break
        self._changed.clear()
        return not self.stop_event.is_set()

    def _tick(self, bag_ns: int) -> None:
        """Publish the clock, never backwards within a pass."""
        assert self._clock is not None
        self._clock_ns = max(self._clock_ns, bag_ns)
        self._clock(self._clock_ns)

    def _deadline(self, t_ns: int) -> float:
        """Monotonic wall time at which the message with log time ``t_ns`` is due."""
        with self._lock:
            return self._wall0 + (t_ns - self._t0) / (self._rate * _NS_PER_S)

    def _wait_until(self, t_ns: int) -> bool:
        """Sleep until the message with log time ``t_ns`` is due, with clock ticks; False: stopped.

        A tick carries the bag time of its wall time, but never more than ``t_ns``: after a
        stall, the clock must not run ahead of messages not yet published. While paused, ticks
        carry the pause's bag time and the deadline moves with the pause.
        """
        while True:
            if self.stop_event.is_set():
                return False
            now = time.monotonic()
            paused = self.paused
            target = math.inf if paused else self._deadline(t_ns)
            if self._clock is not None and self._next_clock <= target:
                if self._next_clock > now:
                    if not self._sleep(self._next_clock - now):
                        return False
                    if self.paused != paused or time.monotonic() < self._next_clock:
                        continue  # paused or resumed meanwhile: recompute the deadline
                now = time.monotonic()
                self._tick(min(self.bag_time_ns(now), t_ns))
                self._next_clock += self._clock_period
                if self._next_clock < now:  # fell behind (a stall): skip the missed ticks
                    self._next_clock = now + self._clock_period
                continue
            if self._progress is not None and now >= self._next_progress and not paused:
                self._progress(self.bag_time_ns(now), self.published)
                self._next_progress += 1.0
            if target <= now:
                return True
            wait = min(target, self._next_progress) - now
            if not self._sleep(wait if math.isfinite(wait) else 0.1):
                return False

    def run(self) -> None:
        """Play (blocking) until the end, or until :meth:`stop`."""
        if self._delay and self.stop_event.wait(self._delay):
            return
        while not self.stop_event.is_set():
            with self._lock:
                self._wall0 = time.monotonic()
                if self._paused_at is not None:  # paused between passes: start the pass paused
                    self._paused_at = self._wall0
            self._next_clock = self._wall0 if self._clock is not None else math.inf
            self._clock_ns = self._t0
            self._next_progress = self._wall0 + 1.0 if self._progress is not None else math.inf
            played = 0
            last_ns = self._t0
            for topic, t_ns, data in self._messages():
                if not self._wait_until(t_ns):
                    return
                self._publish(topic, data)
                self.published += 1
                played += 1
                last_ns = t_ns
            self.passes += 1
            if self._clock is not None:
                self._tick(last_ns)
            if not self._loop or played == 0:
                return


class Player(Node):
    """Node that plays a bag (see the module docstring); call :meth:`start`, then wait.

    Args:
        options: What to play.
        **kwargs: Passed to :class:`rclpy.node.Node` (``context``, ``parameter_overrides``...).

    Raises:
        BagReadError: The bag cannot be opened (e.g. no metadata.yaml after a crash:
            ``recover``).
        BagError: None of its (selected) topics can be played.
    """

    def __init__(self, options: PlayerOptions, **kwargs: Any) -> None:
        super().__init__(NODE_NAME, **kwargs)
        self.options = options
        self.error: Exception | None = None
        self._stack = ExitStack()
        try:
            self._setup()
        except (BagError, BagReadError):
            self._stack.close()
            super().destroy_node()
            raise
        self._thread = threading.Thread(target=self._run, name='bag-playback', daemon=True)
        # `ros2 param set /player paused true|false`: hold and continue the playback (the clock
        # stays at the pause's bag time meanwhile).
        self.declare_parameter(
            'paused',
            options.start_paused,
            ParameterDescriptor(
                description='Hold playback (no messages; --clock keeps publishing the bag time '
                'of the pause); false continues from there'
            ),
        )
        if options.start_paused:
            self.playback.pause()
        self.add_on_set_parameters_callback(self._on_parameters)

    def _setup(self) -> None:
        opts = self.options
        log = self.get_logger()
        reader = self._stack.enter_context(open_reader(opts.bag))
        self._reader = reader
        wanted = set(opts.topics)
        known = {c.topic for c in reader.connections}
        for name in sorted(wanted - known):
            log.warning(f'--topics {name}: not in the bag (it has {sorted(known)})')
        self._topic_pubs: dict[str, Any] = {}
        self._out_names: dict[str, str] = {}
        conns = []
        for conn in reader.connections:
            name = conn.topic
            if wanted and name not in wanted:
                continue
            if opts.clock_hz and name == CLOCK_TOPIC:
                log.info('not playing the recorded /clock: --clock publishes it')
                continue
            if name not in self._topic_pubs:
                try:
                    cls = message_class(conn.msgtype)
                except ValueError as err:
                    log.warning(f'skipping {name}: {err}')
                    continue
                offered = getattr(conn.ext, 'offered_qos_profiles', [])
                qos = publisher_qos(offered, opts.qos_depth)
                out = opts.remap.get(name, name)
                self._topic_pubs[name] = self.create_publisher(cls, out, qos)
                self._out_names[name] = out
            conns.append(conn)
        if not conns:
            msg = f'nothing to play in {opts.bag}: no playable topic selected'
            raise BagError(msg)
        self._connections = conns
        self._clock_pub = None
        if opts.clock_hz:
            qos = QoSProfile(depth=1, reliability=ReliabilityPolicy.BEST_EFFORT)
            self._clock_pub = self.create_publisher(Clock, CLOCK_TOPIC, qos)
        self.t0_ns = int(reader.start_time) + round(opts.start_offset_s * _NS_PER_S)
        self.end_ns = int(reader.end_time)
        self.counts: dict[str, int] = dict.fromkeys(self._topic_pubs, 0)
        self.playback = Playback(
            self._iter_messages,
            self._publish,
            t0_ns=self.t0_ns,
            rate=opts.rate,
            loop=opts.loop,
            clock=self._publish_clock if self._clock_pub is not None else None,
            clock_hz=opts.clock_hz or DEFAULT_CLOCK_HZ,
            delay_s=opts.delay_s,
            progress=self._print_progress if opts.progress else None,
        )
        topics = ', '.join(
            f'{n}' + (f' -> {self._out_names[n]}' if self._out_names[n] != n else '')
            for n in sorted(self._topic_pubs)
        )
        log.info(
            f'playing {opts.bag} at rate {opts.rate:g} from +{opts.start_offset_s:g} s'
            f'{" in a loop" if opts.loop else ""}; topics: {topics}'
        )

    def _on_parameters(self, params: Sequence[Parameter]) -> SetParametersResult:
        for p in params:
            if p.name != 'paused':
                continue
            if p.type_ != Parameter.Type.BOOL:
                return SetParametersResult(successful=False, reason='paused must be a bool')
            if p.value:
                self.playback.pause()
                self.get_logger().info('paused')
            else:
                self.playback.resume()
                self.get_logger().info('resumed')
        return SetParametersResult(successful=True)

    def _iter_messages(self) -> Any:
        for conn, t_ns, data in self._reader.messages(
            connections=self._connections, start=self.t0_ns
        ):
            yield conn.topic, t_ns, data

    def _publish(self, topic: str, data: bytes) -> None:
        # rclpy publishes bytes as serialized data (publish_raw); memoryviews must be copied.
        self._topic_pubs[topic].publish(data if isinstance(data, bytes) else bytes(data))
        self.counts[topic] += 1

    def _publish_clock(self, t_ns: int) -> None:
        msg = Clock()
        msg.clock.sec, msg.clock.nanosec = divmod(max(0, t_ns), _NS_PER_S)
        assert self._clock_pub is not None
        self._clock_pub.publish(msg)

    def _print_progress(self, t_ns: int, published: int) -> None:
        total = max(0, self.end_ns - self.t0_ns) / _NS_PER_S
        done = max(0, t_ns - self.t0_ns) / _NS_PER_S
        print(
            f'[player] {done:8.2f} / {total:.2f} s bag time, {published} messages',
            file=sys.stderr,
            flush=True,
        )

    def _wait_for_subscribers(self) -> None:
        timeout = self.options.wait_for_subscribers_s
        deadline = time.monotonic() + timeout
        stop = self.playback.stop_event
        while not stop.is_set():
            missing = [n for n, p in self._topic_pubs.items() if not p.get_subscription_count()]
            if not missing:
                return
            if time.monotonic() >= deadline:
                self.get_logger().warning(
                    f'no subscriber within {timeout:g} s for {missing}; playing anyway'
                )
                return
            stop.wait(0.05)

    def _run(self) -> None:
        try:
            if self.options.wait_for_subscribers_s:
                self._wait_for_subscribers()
            self.playback.run()
        except Exception as err:  # report in the log; the thread must not die silently
            self.error = err
            self.get_logger().error(f'playback failed: {err}')

    def start(self) -> None:
        """Start the playback thread."""
        self._thread.start()

    def stop(self) -> None:
        """Ask the playback thread to stop (returns immediately)."""
        self.playback.stop()

    @property
    def playing(self) -> bool:
        """True while the playback thread runs."""
        return self._thread.is_alive()

    def join(self, timeout: float | None = None) -> bool:
        """Wait for the playback thread; True if it has ended."""
        self._thread.join(timeout)
        return not self._thread.is_alive()

    def wait_for_acks(self, timeout_s: float = ACK_TIMEOUT_S) -> bool:
        """Wait until reliable subscribers acknowledged every message (or the timeout)."""
        deadline = time.monotonic() + timeout_s
        ok = True
        for pub in self._topic_pubs.values():
            left = max(0.0, deadline - time.monotonic())
            ok = pub.wait_for_all_acked(Duration(seconds=left)) and ok
        return ok

    def destroy_node(self) -> None:
        """Stop playback, close the bag, destroy the node."""
        self.stop()
        if hasattr(self, '_thread') and self._thread.is_alive():
            self._thread.join(5.0)
        self._stack.close()
        super().destroy_node()


def build_parser() -> argparse.ArgumentParser:
    """Command-line interface (options named like ``ros2 bag play``)."""
    p = argparse.ArgumentParser(
        prog='player',
        description='Republish a rosbag2 bag with its original timing (like ros2 bag play).',
        epilog='ROS arguments may follow after --ros-args (e.g. -p use_sim_time:=true).',
    )
    p.add_argument('bag', type=Path, help='bag directory (or one .mcap/.db3 file)')
    p.add_argument('-r', '--rate', type=float, default=1.0, help='rate factor (default 1)')
    p.add_argument('-l', '--loop', action='store_true', help='play in a loop until Ctrl-C')
    p.add_argument('--topics', nargs='+', default=[], metavar='TOPIC', help='only these topics')
    p.add_argument(
        '--start-offset',
        type=float,
        default=0.0,
        metavar='S',
        help='skip the first S seconds of the bag',
    )
    p.add_argument(
        '--clock',
        type=float,
        nargs='?',
        const=DEFAULT_CLOCK_HZ,
        default=0.0,
        metavar='HZ',
        help=f'publish /clock at HZ (default {DEFAULT_CLOCK_HZ:g} if given without a value)',
    )
    p.add_argument(
        '-d', '--delay', type=float, default=0.0, metavar='S', help='wait S seconds first'
    )
    p.add_argument(
        '-m',
        '--remap',
        nargs='+',
        default=[],
        metavar='OLD:=NEW',
        help='publish recorded topic OLD as NEW',
    )
    p.add_argument(
        '--qos-depth',
        type=int,
        default=DEFAULT_QOS_DEPTH,
        metavar='N',
        help=f'KEEP_LAST depth of the publishers (default {DEFAULT_QOS_DEPTH})',
    )
    p.add_argument(
        '--wait-for-subscribers',
        type=float,
        default=0.0,
        metavar='S',
        help='first wait up to S seconds until every topic has a subscriber',
    )
    p.add_argument(
        '--start-paused',
        action='store_true',
        help='start paused; `ros2 param set /player paused false` plays (true pauses again)',
    )
    p.add_argument('--progress', action='store_true', help='print progress every second')
    return p


def main(args: Sequence[str] | None = None) -> int:
    """Entry point (``ros2 run flapwing_rig player BAG [options]``)."""
    argv = list(sys.argv[1:] if args is None else args)
    own = rclpy.utilities.remove_ros_args(['player', *argv])[1:]
    parsed = build_parser().parse_args(own)
    try:
        options = PlayerOptions(
            bag=parsed.bag,
            rate=parsed.rate,
            loop=parsed.loop,
            topics=tuple(parsed.topics),
            start_offset_s=parsed.start_offset,
            clock_hz=parsed.clock,
            delay_s=parsed.delay,
            remap=parse_remap(parsed.remap),
            qos_depth=parsed.qos_depth,
            progress=parsed.progress,
            wait_for_subscribers_s=parsed.wait_for_subscribers,
            start_paused=parsed.start_paused,
        )
    except ConfigError as err:
        print(f'player: {err}', file=sys.stderr)
        return 2
    init_ros(args=['player', *argv], signal_handler_options=SignalHandlerOptions.NO)
    stop = threading.Event()

    def on_signal(signum: int, frame: FrameType | None) -> None:
        stop.set()

    signal.signal(signal.SIGINT, on_signal)
    signal.signal(signal.SIGTERM, on_signal)
    try:
        node = Player(options)
    except (BagError, BagReadError) as err:
        rclpy.logging.get_logger(NODE_NAME).fatal(str(err))
        rclpy.try_shutdown()
        return 1
    executor = SingleThreadedExecutor()
    executor.add_node(node)
    status = 0
    try:
        node.start()
        while node.playing and not stop.is_set():
            executor.spin_once(timeout_sec=0.1)
        node.stop()
        node.join(5.0)
        if not stop.is_set():
            node.wait_for_acks()
        if node.error is not None:
            status = 1
        counts = ', '.join(f'{k}: {v}' for k, v in sorted(node.counts.items()))
        node.get_logger().info(f'published {node.playback.published} messages ({counts})')
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        executor.remove_node(node)
        node.destroy_node()
        executor.shutdown(timeout_sec=1.0)
        rclpy.try_shutdown()
    return status


if __name__ == '__main__':
    sys.exit(main())
