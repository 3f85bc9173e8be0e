"""ROS-free logic of the ``live`` node: its configuration, the bench page's batches, Trigger CDR.

The node (:mod:`flapwing_rig.nodes.live`) relays raw CDR bytes to Foxglove clients unchanged; for
the bench page it also decodes a few topics (with the rosbags typestore, so no rclpy message is
built), keeps a decimated subset of the samples and sends them as one JSON batch per
``page_rate_hz`` tick. Everything here works on plain values and on rosbags' decoded objects, so
it is unit-tested without ROS.

Page batch (JSON, one message of the page channel)::

    {"t": 1712.5,                                  # node clock at flush [s]
     "topics": {"/flapwing/rig/wrench": {"n": 10, "t": [...], "thrust": [...], "lift": [...]},
                ...},                              # decimated sample series, stamps [s]
     "latest": {"/flapwing/estimator/report": {...}, "/flapwing/rig/cycle": {...}, ...},
     "state": {"rig_lifecycle": "active", "diagnostics": {"device": {...}, "motor": {...}}}}
"""

from __future__ import annotations

import ipaddress
import math
import struct
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Any

from flapwing_rig.errors import ConfigError
from flapwing_rig.live_access import AccessPolicy

__all__ = [
    'PAGE_FIELDS',
    'LiveConfig',
    'PageBuffer',
    'bind_warning',
    'decode_trigger_response',
    'encode_trigger_request',
    'encode_trigger_response',
    'extract_fields',
    'header_stamp_s',
    'is_loopback',
]

# Per message type: the page's field names and how to read them from a rosbags-decoded message.
# Units: thrust/lift [N] (architecture.md wrench convention: force.x thrust, force.z lift),
# frequency [Hz], voltages [V], current [A], power [W].
_Getter = Callable[[Any], float]
PAGE_FIELDS: dict[str, dict[str, _Getter]] = {
    'geometry_msgs/msg/WrenchStamped': {
        'thrust': lambda m: m.wrench.force.x,
        'lift': lambda m: m.wrench.force.z,
    },
    'flapwing_msgs/msg/FlapState': {
        'frequency': lambda m: m.frequency,
        'motor_voltage': lambda m: m.motor_voltage,
    },
    'flapwing_msgs/msg/Power': {
        'mechanical': lambda m: m.mechanical,
        'electrical': lambda m: m.electrical,
        'voltage': lambda m: m.voltage,
        'current': lambda m: m.current,
    },
}
# Types of which the page wants every message's scalar fields (low-rate: once per cycle).
LATEST_TYPES = frozenset(
    {
        'flapwing_msgs/msg/CycleMetrics',
        'flapwing_msgs/msg/ValidationReport',
    }
)
DIAGNOSTICS_TYPE = 'diagnostic_msgs/msg/DiagnosticArray'
# CDR encapsulation header: little-endian plain CDR (XCDR1), options 0.
CDR_LE_HEADER = b'\x00\x01\x00\x00'
TRIGGER_REQUEST_DEFINITION = ''
TRIGGER_RESPONSE_DEFINITION = 'bool success\nstring message\n'


def is_loopback(address: str) -> bool:
    """True when ``address`` (an IP literal or 'localhost') only reaches this machine."""
    if address == 'localhost':
        return True
    try:
        return ipaddress.ip_address(address).is_loopback
    except ValueError:
        return False


def bind_warning(address: str) -> str | None:
    """The warning the node logs when its servers bind ``address`` (None for loopback)."""
    if is_loopback(address):
        return None
    return (
        f'address={address} is not loopback: the live view and its STOP/TARE services are '
        'reachable from other machines (STOP is not an emergency stop)'
    )


@dataclass(frozen=True)
class LiveConfig:
    """Every parameter of the ``live`` node (config/live.yaml documents them).

    Attributes:
        address: IP address both servers bind to (127.0.0.1: this machine only).
        port: Foxglove WebSocket port.
        http_port: Bench page HTTP port.
        page_rate_hz: Page batches per second [Hz].
        page_sample_rate_hz: Samples per second and topic kept for the page [Hz].
        message_backlog: Per-client outgoing queue of the WebSocket server [messages].
        poll_period_s: Period of taking the relayed messages in batches [s].
        queue_depth: KEEP_LAST depth of the relay's ROS subscriptions [messages].
        discovery_period_s: Period of the ROS graph polling for new topics [s].
        topic_regex: Only topics whose name matches (Python ``re.search``) are relayed.
        page_topics: Topics the page shows (relative names resolve in the node's namespace).
        rig_node: Name of the rig node (its lifecycle state, ``rig/stop``, ``rig/tare``).
        service_timeout_s: A service call through the server fails after this [s].
        allowed_origins: Origins besides the bench page's own whose WebSocket clients are served
            (e.g. ``https://app.foxglove.dev``); see :mod:`flapwing_rig.live_access`.
        allowed_hosts: Host names besides the loopback ones that requests may name (the bench
            PC's name when ``address`` is not loopback).
        allow_no_origin: Serve WebSocket clients that send no ``Origin`` (programs; browsers
            always send one).
        diagnostics_period_s: Period of the node's ``/diagnostics`` status (refusal counts) [s].
    """

    address: str = '127.0.0.1'
    port: int = 8765
    http_port: int = 8766
    page_rate_hz: float = 25.0
    page_sample_rate_hz: float = 400.0
    message_backlog: int = 16384
    poll_period_s: float = 0.01
    queue_depth: int = 4000
    discovery_period_s: float = 1.0
    topic_regex: str = '.*'
    page_topics: tuple[str, ...] = (
        'sim/wrench',
        'rig/wrench',
        'rig/flap_state',
        'rig/power',
        'sim/power',
        'sim/cycle',
        'rig/cycle',
        'estimator/report',
        '/diagnostics',
    )
    rig_node: str = 'rig'
    service_timeout_s: float = 2.0
    allowed_origins: tuple[str, ...] = ()
    allowed_hosts: tuple[str, ...] = ()
    allow_no_origin: bool = True
    diagnostics_period_s: float = 1.0

    def __post_init__(self) -> None:
        """Validate every field; raise :class:`ConfigError` naming the parameter and range."""
        for name in ('port', 'http_port'):
            value = getattr(self, name)
            if not 0 <= value <= 65535:
                msg = f'{name}={value} is outside 0 .. 65535 (0: any free port)'
                raise ConfigError(msg)
        if self.port == self.http_port and self.port != 0:
            msg = f'port and http_port are both {self.port}; they must differ'
            raise ConfigError(msg)
        try:
            ipaddress.ip_address(self.address)
        except ValueError:
            msg = f'address={self.address!r} is not an IP address (e.g. 127.0.0.1 or 0.0.0.0)'
            raise ConfigError(msg) from None
        ranges: Mapping[str, tuple[float, float]] = {
            'page_rate_hz': (1.0, 100.0),
            'page_sample_rate_hz': (10.0, 5000.0),
            'message_backlog': (64, 1_000_000),
            'queue_depth': (1, 100_000),
            'discovery_period_s': (0.05, 60.0),
            'poll_period_s': (0.001, 0.1),
            'service_timeout_s': (0.1, 60.0),
            'diagnostics_period_s': (0.1, 60.0),
        }
        for name, (lo, hi) in ranges.items():
            value = getattr(self, name)
            if not (math.isfinite(value) and lo <= value <= hi):
                msg = f'{name}={value} is outside {lo:g} .. {hi:g}'
                raise ConfigError(msg)
        if not self.rig_node:
            msg = 'rig_node must name the rig node (e.g. rig)'
            raise ConfigError(msg)
        # Validates allowed_origins / allowed_hosts (ConfigError naming the parameter).
        AccessPolicy(self.http_port, self.allowed_hosts, self.allowed_origins)


def header_stamp_s(cdr: bytes) -> float:
    """Header stamp [s] of a serialized message whose first field is ``std_msgs/Header``.

    Reads the two 32-bit words after the 4-byte encapsulation header (``sec``, ``nanosec``)
    without decoding the rest; little- or big-endian from the encapsulation id.

    Raises:
        ValueError: fewer than 12 bytes.
    """
    if len(cdr) < 12:
        msg = f'CDR message of {len(cdr)} bytes is too short for a header stamp (12)'
        raise ValueError(msg)
    fmt = '<iI' if cdr[1] & 1 else '>iI'
    sec, nsec = struct.unpack_from(fmt, cdr, 4)
    return sec + nsec * 1e-9


def _stamp(msg: Any) -> float:
    stamp = msg.header.stamp
    return float(stamp.sec) + float(stamp.nanosec) * 1e-9


def _scalars(msg: Any) -> dict[str, Any]:
    """The scalar (number, bool, string) fields of a decoded message, plus its stamp [s]."""
    out: dict[str, Any] = {}
    for name in getattr(msg, '__dataclass_fields__', {}):
        if name.startswith('_'):
            continue
        value = getattr(msg, name)
        if isinstance(value, bool | int | str):
            out[name] = value
        elif isinstance(value, float):
            out[name] = value if math.isfinite(value) else None  # JSON has no NaN
    if hasattr(msg, 'header'):
        out['stamp'] = _stamp(msg)
    return out


def extract_fields(msgtype: str, msg: Any) -> dict[str, float | None]:
    """The page's sample fields of one decoded message (NaN/inf become None for JSON).

    Raises:
        KeyError: ``msgtype`` is not one of :data:`PAGE_FIELDS`.
    """
    out: dict[str, float | None] = {}
    for name, get in PAGE_FIELDS[msgtype].items():
        value = float(get(msg))
        out[name] = value if math.isfinite(value) else None
    return out


def diagnostics_of(msg: Any, node_fqn: str) -> dict[str, dict[str, Any]]:
    """Statuses of one node from a decoded ``DiagnosticArray``, keyed by task name.

    ``DiagnosticsPublisher`` names statuses ``'<node fqn>: <task>'`` (ros_common.py).
    """
    out: dict[str, dict[str, Any]] = {}
    prefix = f'{node_fqn}: '
    for st in msg.status:
        if not st.name.startswith(prefix):
            continue
        level = st.level
        out[st.name[len(prefix) :]] = {
            'level': int(level[0] if isinstance(level, bytes | bytearray) else level),
            'message': st.message,
            'values': {kv.key: kv.value for kv in st.values},
        }
    return out


@dataclass
class _Series:
    """Pending page samples of one topic (stamp-decimated)."""

    min_dt: float
    last_t: float = -math.inf
    t: list[float] = field(default_factory=list)
    values: dict[str, list[float | None]] = field(default_factory=dict)


class PageBuffer:
    """Collects decimated samples and latest states between two page flushes.

    Decimation is by header stamp: a sample is kept when it is at least ``1/sample_rate_hz``
    after the last kept one of its topic (less 1 % so that a rate that divides evenly keeps
    every n-th sample), so the page gets at most ``sample_rate_hz`` samples per second and topic
    whatever the publisher's rate. Not thread-safe: the node calls it from its executor thread.

    Args:
        sample_rate_hz: Largest page sample rate per topic [Hz].
    """

    def __init__(self, sample_rate_hz: float) -> None:
        if not sample_rate_hz > 0:
            msg = f'sample_rate_hz={sample_rate_hz} must be > 0'
            raise ConfigError(msg)
        self._min_dt = 0.99 / sample_rate_hz
        self._series: dict[str, _Series] = {}
        self._latest: dict[str, dict[str, Any]] = {}
        self.state: dict[str, Any] = {}
        self.kept = 0
        self.skipped = 0
        self._dirty = False

    def wants(self, topic: str, stamp_s: float) -> bool:
        """Whether a sample of ``topic`` stamped ``stamp_s`` [s] would be kept (cheap check)."""
        series = self._series.get(topic)
        if series is None:
            return True
        # A stamp that jumps back (a restarted publisher, a replayed bag) restarts decimation.
        return stamp_s - series.last_t >= series.min_dt or stamp_s < series.last_t

    def add_sample(self, topic: str, stamp_s: float, values: Mapping[str, float | None]) -> bool:
        """Add one sample [s, field values]; return whether it was kept."""
        series = self._series.setdefault(topic, _Series(self._min_dt))
        if not self.wants(topic, stamp_s):
            self.skipped += 1
            return False
        series.last_t = stamp_s
        series.t.append(stamp_s)
        for name, value in values.items():
            series.values.setdefault(name, []).append(value)
        self.kept += 1
        return True

    def set_latest(self, topic: str, msg: Any) -> None:
        """Keep the scalar fields of a low-rate message (cycle metrics, estimator report)."""
        self._latest[topic] = _scalars(msg)

    def latest(self) -> dict[str, dict[str, Any]]:
        """Latest low-rate messages by topic (kept across flushes)."""
        return dict(self._latest)

    def flush(self, now_s: float, *, full: bool = False) -> dict[str, Any] | None:
        """Return the batch since the last flush (None if nothing new and not ``full``).

        Args:
            now_s: Node clock [s], stored as the batch's ``t``.
            full: Include the latest states even without new samples (a new page client).
        """
        topics: dict[str, Any] = {}
        for topic, series in self._series.items():
            if not series.t:
                continue
            topics[topic] = {'n': len(series.t), 't': series.t, **series.values}
            series.t = []
            series.values = {}
        if not topics and not full and not self._dirty:
            return None
        self._dirty = False
        return {'t': now_s, 'topics': topics, 'latest': self.latest(), 'state': dict(self.state)}

    def mark_dirty(self) -> None:
        """Force the next flush to send the states (they changed)."""
        self._dirty = True


def encode_trigger_request() -> bytes:
    """CDR of an empty ``std_srvs/srv/Trigger`` request (a structure needs one byte)."""
    return CDR_LE_HEADER + b'\x00'


def encode_trigger_response(success: bool, message: str) -> bytes:
    """CDR (little-endian) of a ``std_srvs/srv/Trigger`` response: bool, then a string."""
    text = message.encode('utf-8') + b'\x00'
    body = struct.pack('<?3xI', success, len(text)) + text
    return CDR_LE_HEADER + body


def decode_trigger_response(cdr: bytes) -> tuple[bool, str]:
    """Inverse of :func:`encode_trigger_response` (little-endian CDR only).

    Raises:
        ValueError: the bytes are not a little-endian CDR Trigger response.
    """
    if len(cdr) < 12 or cdr[:2] != CDR_LE_HEADER[:2]:
        msg = f'not a little-endian CDR Trigger response ({len(cdr)} bytes: {cdr[:12].hex()})'
        raise ValueError(msg)
    success, length = struct.unpack_from('<?3xI', cdr, 4)
    text = cdr[12 : 12 + length]
    if len(text) != length or not text.endswith(b'\x00'):
        msg = f'Trigger response string of {length} bytes is truncated'
        raise ValueError(msg)
    return bool(success), text[:-1].decode('utf-8', errors='replace')
