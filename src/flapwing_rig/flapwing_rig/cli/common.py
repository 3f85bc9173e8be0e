"""Shared pieces of the ``ros2`` verbs: argument splitting, the CLI node, names, errors.

The verbs follow ros2cli (Jazzy): a verb that fails returns a one-line message, printed on
stderr with exit status 1; argparse errors exit 2. Where a name is unknown, the message adds the
closest valid names (``difflib``).
"""

from __future__ import annotations

import contextlib
import difflib
import importlib
import os
import time
from collections.abc import Iterable, Iterator, Sequence
from typing import Any

# ros2cli's hidden CLI nodes are named _ros2cli_*; a leading underscore hides ours the same way.
NODE_NAME_PREFIX = '_ros2cli_flapwing'
# Without ros2cli's daemon every command discovers the graph itself: it spins at least
# DISCOVERY_MIN_S (--spin-time overrides it) and until the node and endpoint lists have not
# changed for DISCOVERY_QUIET_S, at most DISCOVERY_MAX_S. With less, a node whose process is
# busy (the rig at 2 kHz on a loaded 2-core machine) was sometimes missing from `node list`.
DISCOVERY_QUIET_S = 1.5
DISCOVERY_MIN_S = 2.0
DISCOVERY_MAX_S = 5.0
# ... but while nothing but this node is seen, up to this long: on the loaded 2-core machine a
# first discovery sometimes took 4-8 s (a missed initial announcement waits for the next one).
DISCOVERY_EMPTY_MAX_S = 10.0


class CliError(Exception):
    """A verb's one-line failure; ``code`` is the exit status (1, as ros2cli's returned str)."""

    def __init__(self, message: str, code: int = 1) -> None:
        super().__init__(message)
        self.code = code


def split_ros_args(argv: Sequence[str]) -> tuple[list[str], list[str]]:
    """Split ``argv`` into (verb arguments, ROS arguments after ``--ros-args``).

    ``--ros-args`` runs until a lone ``--`` or the end, as rcl reads it; several sections are
    joined.
    """
    user: list[str] = []
    ros: list[str] = []
    inside = False
    for arg in argv:
        if arg == '--ros-args':
            inside = True
        elif inside and arg == '--':
            inside = False
        elif inside:
            ros.append(arg)
        else:
            user.append(arg)
    return user, ros


def closest(name: str, candidates: Iterable[str], n: int = 3) -> str:
    """``' (closest: a, b)'`` with the nearest candidates, or ``''`` when none is near."""
    pool = sorted(set(candidates))
    hits = difflib.get_close_matches(name, pool, n=n, cutoff=0.5)
    if not hits:
        # a name given without its namespace: match on the last path element
        tail = name.rsplit('/', 1)[-1]
        hits = [c for c in pool if c.rsplit('/', 1)[-1] == tail][:n]
    return f' (closest: {", ".join(hits)})' if hits else ''


def absolute_name(name: str) -> str:
    """``name`` with a leading ``/`` (ros2cli's get_absolute_node_name)."""
    return name if name.startswith('/') else '/' + name


def is_hidden(name: str) -> bool:
    """ROS hidden name: a path element starting with ``_``."""
    return any(part.startswith('_') for part in name.split('/') if part)


def interface_class(type_name: str, kind: str) -> Any:
    """Import a message or service class from ``pkg/msg/Name`` (``pkg/Name`` also accepted).

    Raises:
        CliError: the name is malformed, the package or the type does not exist (names the
            closest types of that package).
    """
    parts = type_name.split('/')
    if len(parts) == 2:
        parts = [parts[0], kind, parts[1]]
    if len(parts) != 3 or parts[1] != kind or not all(parts):
        msg = f'The passed {"message" if kind == "msg" else "service"} type is invalid: '
        raise CliError(msg + f"'{type_name}' (expected pkg/{kind}/Name)")
    pkg, sub, name = parts
    try:
        module = importlib.import_module(f'{pkg}.{sub}')
    except ImportError:
        msg = f"The passed type is invalid: no interface package '{pkg}' with {sub} types"
        raise CliError(msg) from None
    cls = getattr(module, name, None)
    ok = cls is not None and (
        hasattr(cls, 'Request') if kind == 'srv' else hasattr(cls, 'get_fields_and_field_types')
    )
    if not ok:
        suffixes = ('_Request', '_Response', '_Event', '_Goal', '_Result', '_Feedback')
        known = [
            f'{pkg}/{sub}/{n}'
            for n in dir(module)
            if n[:1].isupper() and not n.endswith(suffixes) and not n.startswith('Metaclass')
        ]
        msg = f"The passed type is invalid: '{type_name}' not found" + closest(
            f'{pkg}/{sub}/{name}', known
        )
        raise CliError(msg)
    return cls


class CliNode:
    """An rclpy context and hidden node for one command (ros2cli's DirectNode, no daemon)."""

    def __init__(self, ros_args: Sequence[str], *, name: str | None = None) -> None:
        import rclpy
        from rclpy.context import Context
        from rclpy.executors import SingleThreadedExecutor

        os.environ.setdefault('ROS_AUTOMATIC_DISCOVERY_RANGE', 'LOCALHOST')
        self.context = Context()
        rclpy.init(args=['ros2', '--ros-args', *ros_args], context=self.context)
        self.node = rclpy.create_node(
            name or f'{NODE_NAME_PREFIX}_{os.getpid()}',
            context=self.context,
            start_parameter_services=False,
        )
        self.executor = SingleThreadedExecutor(context=self.context)
        self.executor.add_node(self.node)

    def spin_for(self, seconds: float) -> None:
        """Process callbacks for ``seconds``."""
        end = time.monotonic() + seconds
        while time.monotonic() < end and self.context.ok():
            self.executor.spin_once(timeout_sec=min(0.05, max(0.0, end - time.monotonic())))

    def spin_until(self, future: Any, timeout_s: float | None = None) -> bool:
        """Spin until ``future`` is done; False on timeout."""
        end = None if timeout_s is None else time.monotonic() + timeout_s
        while not future.done():
            if end is not None and time.monotonic() > end:
                return False
            if not self.context.ok():
                return False
            self.executor.spin_once(timeout_sec=0.05)
        return True

    def _graph_snapshot(self) -> tuple[Any, ...]:
        n = self.node
        return (
            tuple(sorted(n.get_node_names_and_namespaces())),
            tuple(sorted((t, tuple(ty)) for t, ty in n.get_topic_names_and_types())),
            tuple(sorted((s, tuple(ty)) for s, ty in n.get_service_names_and_types())),
        )

    def discover(
        self,
        min_s: float = DISCOVERY_MIN_S,
        quiet_s: float = DISCOVERY_QUIET_S,
        max_s: float = DISCOVERY_MAX_S,
    ) -> None:
        """Spin ``min_s`` and until the graph has not changed for ``quiet_s`` (<= ``max_s``)."""
        start = time.monotonic()
        max_s = max(max_s, min_s)
        last = self._graph_snapshot()
        changed = time.monotonic()
        while True:
            elapsed = time.monotonic() - start
            alone = len(last[0]) <= 1  # the list holds this node too
            if elapsed >= (max(max_s, DISCOVERY_EMPTY_MAX_S) if alone else max_s):
                return
            self.spin_for(0.05)
            now = self._graph_snapshot()
            if now != last:
                last, changed = now, time.monotonic()
            elif not alone and time.monotonic() - changed >= quiet_s and elapsed >= min_s:
                return

    def wait_for(self, predicate: Any, timeout_s: float) -> bool:
        """Spin until ``predicate()`` is true; False after ``timeout_s``."""
        end = time.monotonic() + timeout_s
        while not predicate():
            if time.monotonic() > end:
                return False
            self.spin_for(0.05)
        return True

    def node_names(self, include_hidden: bool = False) -> list[str]:
        """Full names of the nodes in the graph, sorted (hidden ones only on request)."""
        names = {
            (ns.rstrip('/') + '/' + n) if ns != '/' else '/' + n
            for n, ns in self.node.get_node_names_and_namespaces()
        }
        return sorted(n for n in names if include_hidden or not is_hidden(n))

    def require_node(self, name: str, timeout_s: float = 5.0) -> str:
        """The absolute node name, waiting up to ``timeout_s`` for it to appear.

        Raises:
            CliError: 'Node not found' (as ros2cli) with the closest names.
        """
        full = absolute_name(name)
        if self.wait_for(lambda: full in self.node_names(True), timeout_s):
            return full
        raise CliError(f"Node not found: '{full}'" + closest(full, self.node_names()))

    def close(self) -> None:
        """Destroy the node and shut the context down."""
        with contextlib.suppress(Exception):
            self.executor.shutdown(timeout_sec=0.1)
        with contextlib.suppress(Exception):
            self.node.destroy_node()
        with contextlib.suppress(Exception):
            self.context.try_shutdown()

    def __enter__(self) -> CliNode:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


SPIN_TIME_S: float | None = None  # --spin-time of the current command


@contextlib.contextmanager
def cli_node(ros_args: Sequence[str], *, discover: bool = True) -> Iterator[CliNode]:
    """A :class:`CliNode` that has discovered the graph (unless ``discover`` is False)."""
    node = CliNode(ros_args)
    try:
        if discover:
            if SPIN_TIME_S is None:
                node.discover()
            else:
                node.discover(min_s=SPIN_TIME_S, max_s=SPIN_TIME_S)
        yield node
    finally:
        node.close()


def add_common_arguments(parser: Any) -> None:
    """ros2cli's strategy options, accepted (there is no daemon here: both are no-ops)."""
    parser.add_argument(
        '--spin-time',
        type=float,
        default=None,
        help=f'seconds to discover the graph (default: at least {DISCOVERY_MIN_S} s and until '
        f'it is quiet for {DISCOVERY_QUIET_S} s, at most {DISCOVERY_MAX_S} s)',
    )
    parser.add_argument(
        '--no-daemon',
        action='store_true',
        help='accepted for ros2cli compatibility (this implementation never uses a daemon)',
    )
    parser.add_argument(
        '-s', '--use-sim-time', action='store_true', help='enable ROS simulation time'
    )
