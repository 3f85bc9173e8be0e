"""Small ROS helpers shared by the flapwing nodes (simulator, estimator, rig, recorder).

Kept here because ``flapwing_rig`` already depends on ``flapwing_sim``. Nothing in this module
knows the model; it only deals with QoS, parameters and diagnostics plumbing.

* QoS: sample streams are RELIABLE with a KEEP_LAST depth of a few flapping cycles, so a
  subscriber or recorder that keeps up on average receives every sample (architecture.md,
  "Time, rates and data integrity"); per-cycle topics are RELIABLE with depth 50.
* Parameters: :func:`declare_typed` declares one parameter with a descriptor that carries its
  unit and range, so ``ros2 param describe`` shows them.
* Batched takes: :func:`make_taker` and :func:`draining_subscription` take every message
  queued behind the one the executor delivered (rclpy's executor costs tens of microseconds
  per message; a kHz stream on a loaded machine outruns it and KEEP_LAST queues drop samples).
* Diagnostics: :class:`DiagnosticsPublisher` publishes ``diagnostic_msgs/DiagnosticArray`` on the
  absolute topic ``/diagnostics`` like ``diagnostic_updater`` does (which is not on PyPI).
* DDS: :func:`init_ros` starts rclpy with Fast DDS pointed at flapwing's writer profile
  (``config/fastdds_writers.xml``, :func:`use_writer_profile`).
"""

from __future__ import annotations

import math
import os
from collections.abc import Callable, MutableMapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import rclpy
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from rcl_interfaces.msg import (
    FloatingPointRange,
    IntegerRange,
    ParameterDescriptor,
    ParameterType,
)
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

from flapwing_sim.errors import ParameterError

# Depth of the sample-stream queues, in samples. 4 cycles at 64 samples/cycle: enough for a
# subscriber to ride out a scheduling hiccup of several hundred milliseconds at 10 Hz flapping.
SAMPLE_QUEUE_DEPTH = 256


# Environment variables Fast DDS reads its XML profile file from (2.x name first, 3.x name).
PROFILE_ENV = ('FASTRTPS_DEFAULT_PROFILES_FILE', 'FASTDDS_DEFAULT_PROFILES_FILE')
WRITER_PROFILE = 'fastdds_writers.xml'


def writer_profile_path() -> Path:
    """Flapwing's Fast DDS writer profile: the installed share copy, else the source tree's."""
    try:
        from ament_index_python.packages import (
            PackageNotFoundError,
            get_package_share_directory,
        )

        try:
            installed = Path(get_package_share_directory('flapwing_sim')) / 'config'
            if (installed / WRITER_PROFILE).is_file():
                return installed / WRITER_PROFILE
        except PackageNotFoundError:
            pass
    except ImportError:
        pass
    return Path(__file__).resolve().parents[1] / 'config' / WRITER_PROFILE


def use_writer_profile(environ: MutableMapping[str, str] | None = None) -> Path | None:
    """Make Fast DDS load flapwing's writer profile; call before ``rclpy.init``.

    The profile (``config/fastdds_writers.xml``, which says why) sets only the reliable
    writers' NACK suppression to 10 ms: with Fast DDS's 0 every sample wakes the DDS event
    thread, which cost the simulator about a quarter of its CPU at 1,920 samples/s. A profile
    file the user already named in ``FASTRTPS_DEFAULT_PROFILES_FILE`` or
    ``FASTDDS_DEFAULT_PROFILES_FILE`` is left alone. Other middlewares ignore the variable.

    Args:
        environ: Environment to update (default ``os.environ``, which Fast DDS reads when the
            first participant is created).

    Returns:
        The profile now in use, or None when the user's own profile file is kept (or ours is
        missing).
    """
    env = os.environ if environ is None else environ
    if any(env.get(name) for name in PROFILE_ENV):
        return None
    path = writer_profile_path()
    if not path.is_file():
        return None
    env[PROFILE_ENV[0]] = str(path)
    return path


def init_ros(args: Sequence[str] | None = None, **kwargs: Any) -> None:
    """``rclpy.init(args=args, **kwargs)`` with flapwing's Fast DDS writer profile in effect.

    Every flapwing executable starts ROS through this, so none can forget the profile
    (:func:`use_writer_profile`: Fast DDS reads it when the first participant is created).
    """
    use_writer_profile()
    rclpy.init(args=None if args is None else list(args), **kwargs)


# Most messages one callback of :func:`draining_subscription` takes after the delivered one: a
# bound, so that one flooding topic cannot starve the executor's other callbacks and timers.
DRAIN_LIMIT = 2048


def make_taker(sub: Any) -> Callable[[], Any | None] | None:
    """A function taking the next queued message of ``sub`` (None when empty), if rclpy allows.

    Uses the call rclpy's executor uses (``sub.handle.take_message`` with the subscription's
    type and raw flag), so the message is what the subscription's callback would get. Returns
    None if this rclpy lacks it; callers then get one message per callback.
    """
    handle = getattr(sub, 'handle', None)
    if handle is None or not hasattr(handle, 'take_message'):
        return None
    msg_type = sub.msg_type
    raw = bool(getattr(sub, 'raw', False))

    def take() -> Any | None:
        with handle:
            info = handle.take_message(msg_type, raw)
        return None if info is None else info[0]

    return take


def draining_subscription(
    node: Node,
    msg_type: Any,
    topic: str,
    handler: Callable[[Any], None],
    qos: QoSProfile,
    *,
    raw: bool = False,
    limit: int = DRAIN_LIMIT,
    callback_group: Any = None,
) -> Any:
    """A subscription whose callback hands ``handler`` every queued message, not just one.

    The executor wakes once for a backlog and the rest is taken in a loop (a few microseconds a
    message instead of an executor round trip), so the node keeps up under load instead of
    losing samples to a full queue. Messages keep their order.

    Args:
        node: Node that owns the subscription.
        msg_type: Message class.
        topic: Topic name (relative names resolve in the node's namespace).
        handler: Called with each message (bytes when ``raw``).
        qos: Subscription QoS.
        raw: Deliver serialized bytes instead of message objects.
        limit: At most this many extra messages per callback (:data:`DRAIN_LIMIT`).
        callback_group: rclpy callback group (None: the node's default).

    Returns:
        The rclpy subscription.
    """
    taker: list[Callable[[], Any | None] | None] = [None]

    def callback(msg: Any) -> None:
        handler(msg)
        take = taker[0]
        if take is None:
            return
        for _ in range(limit):
            more = take()
            if more is None:
                return
            handler(more)

    sub = node.create_subscription(
        msg_type, topic, callback, qos, raw=raw, callback_group=callback_group
    )
    taker[0] = make_taker(sub)
    return sub


def sample_qos(depth: int = SAMPLE_QUEUE_DEPTH) -> QoSProfile:
    """QoS of the high-rate sample streams (twist, wrench, power, flap state).

    RELIABLE + KEEP_LAST(depth): a subscriber that keeps up on average loses nothing, and a
    subscriber that cannot keep up does not stall the publisher forever.
    """
    return QoSProfile(
        history=HistoryPolicy.KEEP_LAST,
        depth=depth,
        reliability=ReliabilityPolicy.RELIABLE,
        durability=DurabilityPolicy.VOLATILE,
    )


def cycle_qos() -> QoSProfile:
    """QoS of the once-per-cycle and report topics (reliable, depth 50)."""
    return QoSProfile(
        history=HistoryPolicy.KEEP_LAST,
        depth=50,
        reliability=ReliabilityPolicy.RELIABLE,
        durability=DurabilityPolicy.VOLATILE,
    )


def declare_typed(
    node: Node,
    name: str,
    default: Any,
    description: str,
    *,
    unit: str = '',
    min_value: float | None = None,
    max_value: float | None = None,
    choices: Sequence[str] = (),
    read_only: bool = False,
) -> Any:
    """Declare one parameter with description, unit and range; return its value.

    The range is also put in the descriptor (``floating_point_range`` / ``integer_range``) when
    both bounds are finite, so rclpy itself rejects out-of-range ``set_parameters`` calls; the
    node's own validation still runs for one-sided ranges and cross-parameter rules.
    """
    text = description
    if unit:
        text += f' [{unit}]'
    if min_value is not None or max_value is not None:
        lo = '-inf' if min_value is None else f'{min_value:g}'
        hi = 'inf' if max_value is None else f'{max_value:g}'
        text += f' (range {lo} .. {hi})'
    if choices:
        text += f' (one of: {", ".join(choices)})'
    desc = ParameterDescriptor(description=text, read_only=read_only)
    lo_v = -math.inf if min_value is None else float(min_value)
    hi_v = math.inf if max_value is None else float(max_value)
    finite = math.isfinite(lo_v) and math.isfinite(hi_v)
    if isinstance(default, bool):
        desc.type = ParameterType.PARAMETER_BOOL
    elif isinstance(default, int):
        desc.type = ParameterType.PARAMETER_INTEGER
        if finite:
            desc.integer_range = [IntegerRange(from_value=int(lo_v), to_value=int(hi_v), step=0)]
    elif isinstance(default, float):
        desc.type = ParameterType.PARAMETER_DOUBLE
        if finite:
            desc.floating_point_range = [FloatingPointRange(from_value=lo_v, to_value=hi_v)]
    elif isinstance(default, str):
        desc.type = ParameterType.PARAMETER_STRING
    elif isinstance(default, list):
        desc.type = ParameterType.PARAMETER_STRING_ARRAY
    return node.declare_parameter(name, default, desc).value


@dataclass(frozen=True)
class NodeParam:
    """One node parameter: name, default, description, unit and range (for the descriptor)."""

    name: str
    default: Any
    description: str
    unit: str = ''
    min_value: float | None = None
    max_value: float | None = None
    choices: tuple[str, ...] = ()
    read_only: bool = False

    def check(self, value: Any) -> Any:
        """Return ``value`` if valid, else raise ParameterError naming the parameter and range."""
        kind = type(self.default)
        if kind is float and isinstance(value, int) and not isinstance(value, bool):
            value = float(value)
        if type(value) is not kind:
            msg = (
                f'parameter {self.name} = {value!r} is invalid: expected a '
                f'{kind.__name__}{self._range()}'
            )
            raise ParameterError(msg)
        bad = False
        if isinstance(value, int | float) and not isinstance(value, bool):
            bad = not math.isfinite(float(value))
            bad = bad or (self.min_value is not None and value < self.min_value)
            bad = bad or (self.max_value is not None and value > self.max_value)
        if self.choices and value not in self.choices:
            bad = True
        if bad:
            msg = f'parameter {self.name} = {value!r} is invalid: expected{self._range()}'
            raise ParameterError(msg)
        return value

    def _range(self) -> str:
        if self.choices:
            return f' one of {", ".join(self.choices)}'
        if self.min_value is None and self.max_value is None:
            return ''
        lo = '-inf' if self.min_value is None else f'{self.min_value:g}'
        hi = 'inf' if self.max_value is None else f'{self.max_value:g}'
        unit = f' {self.unit}' if self.unit else ''
        return f' in [{lo}, {hi}]{unit}'


OK = DiagnosticStatus.OK
WARN = DiagnosticStatus.WARN
ERROR = DiagnosticStatus.ERROR
STALE = DiagnosticStatus.STALE


@dataclass
class StatusReport:
    """One diagnostic task's result: level (OK/WARN/ERROR/STALE), message, key/values."""

    level: bytes = OK
    message: str = 'ok'
    values: dict[str, str] = field(default_factory=dict)

    def add(self, key: str, value: object) -> None:
        """Attach a key/value (stringified) to the status."""
        self.values[key] = f'{value:.6g}' if isinstance(value, float) else str(value)


class DiagnosticsPublisher:
    """Publish ``DiagnosticArray`` on ``/diagnostics`` from registered task functions.

    Args:
        node: the owning node (its clock stamps the array, its FQN names the statuses).
        hardware_id: hardware id of every status ('none' when there is no device).
        period_s: publishing period [s].
    """

    def __init__(self, node: Node, hardware_id: str = 'none', period_s: float = 1.0) -> None:
        self._node = node
        self._hardware_id = hardware_id
        self._tasks: list[tuple[str, Callable[[StatusReport], StatusReport]]] = []
        self._pub = node.create_publisher(DiagnosticArray, '/diagnostics', 10)
        self._timer = node.create_timer(period_s, self.publish)

    def add(self, name: str, task: Callable[[StatusReport], StatusReport]) -> None:
        """Register a task: ``task(report) -> report`` fills level, message and values."""
        self._tasks.append((name, task))

    def publish(self) -> None:
        """Run every task once and publish the array (also called by the timer)."""
        arr = DiagnosticArray()
        arr.header.stamp = self._node.get_clock().now().to_msg()
        base = self._node.get_fully_qualified_name()
        for name, task in self._tasks:
            try:
                rep = task(StatusReport())
            except Exception as err:
                rep = StatusReport(ERROR, f'diagnostic task failed: {err}')
            arr.status.append(
                DiagnosticStatus(
                    level=rep.level,
                    name=f'{base}: {name}',
                    message=rep.message,
                    hardware_id=self._hardware_id,
                    values=[KeyValue(key=k, value=v) for k, v in rep.values.items()],
                )
            )
        self._pub.publish(arr)

    def destroy(self) -> None:
        """Stop the timer and destroy the publisher."""
        self._node.destroy_timer(self._timer)
        self._node.destroy_publisher(self._pub)


def spin_node(node: Node, *, before_destroy: Callable[[], None] | None = None) -> int:
    """Spin ``node`` on its own single-threaded executor until Ctrl-C / SIGTERM; return 0.

    The shutdown order every flapwing node's ``main`` shares: leave the spin on
    ``KeyboardInterrupt`` or ``ExternalShutdownException``, run ``before_destroy`` (the rig stops
    its motor there, through the device, even when the ROS context is already shut down), then
    shut the executor down, destroy the node and the context.
    """
    import rclpy
    from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor

    executor = SingleThreadedExecutor()
    executor.add_node(node)
    try:
        executor.spin()
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        if before_destroy is not None:
            before_destroy()
        executor.remove_node(node)
        node.destroy_node()
        executor.shutdown(timeout_sec=1.0)
        rclpy.try_shutdown()
    return 0
