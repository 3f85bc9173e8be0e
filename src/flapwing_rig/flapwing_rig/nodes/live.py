r"""``live``: a Foxglove WebSocket server relaying the graph, and a bench page fed by it.

Run::

    ros2 run flapwing_rig live --ros-args -r __ns:=/flapwing \\
        --params-file install/flapwing_rig/share/flapwing_rig/config/live.yaml

then open ``http://127.0.0.1:8766/`` (the bench page) or connect the Foxglove app (or Lichtblick)
to ``ws://127.0.0.1:8765`` and import ``share/flapwing_rig/live/flapwing_bench_layout.json``.

What it does (the way foxglove_bridge does it, with the ``foxglove-sdk`` server):

* Every ROS topic of the graph matching ``topic_regex`` becomes a channel with message encoding
  ``cdr`` and schema encoding ``ros2msg`` (the full concatenated message definition, from the bag
  layer's typestore: :mod:`flapwing_rig.bags.typestore`). Discovery polls the graph every
  ``discovery_period_s``, so topics that appear later are advertised when they appear.
* A ROS subscription (``raw=True``) exists only while at least one client subscribes to the
  topic's channel (or the page channel needs the topic); its serialized bytes go out unchanged.
* The bench page channel (``<namespace>/live/page``, JSON) carries decimated samples and the
  latest states (cycle metrics, estimator report, rig diagnostics and lifecycle state) in one batch
  per ``1/page_rate_hz`` (:class:`flapwing_rig.live_relay.PageBuffer`). A client that subscribes
  gets the latest states at once.
* Services: ``<ns>/rig/stop`` and ``<ns>/rig/tare`` (std_srvs/Trigger, CDR) are offered as
  Foxglove services and forwarded to the rig node. Nothing else: the server has no client-publish
  and no parameter capability, so a client cannot command the motor. **STOP here is not an
  emergency stop**: it is a request over the network and through the ROS graph; the bench needs
  its own hardware emergency stop.

Servers bind ``address`` (127.0.0.1 by default; any other address logs a warning). Both answer
only requests whose ``Host`` is a loopback name (or one of ``allowed_hosts``), and the WebSocket
only clients whose ``Origin`` is the bench page's own (or one of ``allowed_origins``): a web page
of another site open in the bench PC's browser cannot drive STOP/TARE
(:mod:`flapwing_rig.live_access` says how and why; refusals are logged and counted on
``/diagnostics``).
"""

from __future__ import annotations

import functools
import http.server
import json
import queue
import re
import sys
import threading
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import foxglove
import rclpy
from ament_index_python.packages import get_package_share_directory
from foxglove import Channel, Schema
from foxglove.websocket import Capability, ChannelView, Client, ServerListener
from lifecycle_msgs.srv import GetState
from rcl_interfaces.msg import ParameterDescriptor, ParameterType
from rclpy.exceptions import ParameterException
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.subscription import Subscription
from std_srvs.srv import Trigger

from flapwing_rig.bags.errors import MessageDefinitionError
from flapwing_rig.bags.typestore import ensure_type, flapwing_typestore, message_definition
from flapwing_rig.errors import ConfigError
from flapwing_rig.live_access import (
    AccessCounters,
    AccessPolicy,
    WebSocketGate,
    random_loopback_address,
)
from flapwing_rig.live_relay import (
    DIAGNOSTICS_TYPE,
    LATEST_TYPES,
    PAGE_FIELDS,
    TRIGGER_REQUEST_DEFINITION,
    TRIGGER_RESPONSE_DEFINITION,
    LiveConfig,
    PageBuffer,
    bind_warning,
    diagnostics_of,
    encode_trigger_response,
    extract_fields,
    header_stamp_s,
)
from flapwing_rig.nodes.recorder import subscription_qos
from flapwing_rig.tools.echo import message_class
from flapwing_sim.ros_common import (
    OK,
    WARN,
    DiagnosticsPublisher,
    StatusReport,
    declare_typed,
    init_ros,
    make_taker,
    spin_node,
)

__all__ = ['LiveNode', 'declare_config', 'main']

NODE_NAME = 'live'
PAGE_CHANNEL = 'live/page'
STATIC_FILES = {
    '/': ('index.html', 'text/html; charset=utf-8'),
    '/index.html': ('index.html', 'text/html; charset=utf-8'),
    '/bench.js': ('bench.js', 'text/javascript; charset=utf-8'),
}


def declare_config(node: Node) -> LiveConfig:
    """Declare the node's parameters (descriptions, units, ranges) and build its config.

    Raises:
        ConfigError: a value is invalid (the message names the parameter and the valid range).
    """
    d = LiveConfig()
    p = functools.partial(declare_typed, node, read_only=True)
    return LiveConfig(
        address=p(
            'address',
            d.address,
            'IP address the WebSocket and HTTP servers bind to; not loopback logs a warning',
        ),
        port=p(
            'port',
            d.port,
            'Foxglove WebSocket port (0: any free port)',
            min_value=0,
            max_value=65535,
        ),
        http_port=p(
            'http_port',
            d.http_port,
            'Bench page HTTP port (0: any free port)',
            min_value=0,
            max_value=65535,
        ),
        page_rate_hz=p(
            'page_rate_hz',
            d.page_rate_hz,
            'Bench page batches per second',
            unit='Hz',
            min_value=1.0,
            max_value=100.0,
        ),
        page_sample_rate_hz=p(
            'page_sample_rate_hz',
            d.page_sample_rate_hz,
            'Samples per second and topic sent to the page (stamp decimation)',
            unit='Hz',
            min_value=10.0,
            max_value=5000.0,
        ),
        message_backlog=p(
            'message_backlog',
            d.message_backlog,
            'Outgoing messages buffered per WebSocket client before the oldest is dropped',
            unit='messages',
            min_value=64,
            max_value=1_000_000,
        ),
        poll_period_s=p(
            'poll_period_s',
            d.poll_period_s,
            'Period of taking the relayed messages in batches (adds at most this latency)',
            unit='s',
            min_value=0.001,
            max_value=0.1,
        ),
        queue_depth=p(
            'queue_depth',
            d.queue_depth,
            'KEEP_LAST depth of the relay subscriptions',
            unit='messages',
            min_value=1,
            max_value=100_000,
        ),
        discovery_period_s=p(
            'discovery_period_s',
            d.discovery_period_s,
            'Period of polling the ROS graph for new topics',
            unit='s',
            min_value=0.05,
            max_value=60.0,
        ),
        topic_regex=p(
            'topic_regex',
            d.topic_regex,
            'Relay only topics whose name matches this regex (re.search)',
        ),
        page_topics=tuple(
            p(
                'page_topics',
                list(d.page_topics),
                "Topics the bench page shows (relative names resolve in the node's namespace)",
            )
        ),
        rig_node=p('rig_node', d.rig_node, 'Name of the rig node (lifecycle state, services)'),
        service_timeout_s=p(
            'service_timeout_s',
            d.service_timeout_s,
            'A service call through the server fails after this',
            unit='s',
            min_value=0.1,
            max_value=60.0,
        ),
        allowed_origins=_string_list(
            node,
            'allowed_origins',
            'Origins besides the bench page own whose WebSocket clients are served '
            '(scheme://host[:port], e.g. https://app.foxglove.dev)',
        ),
        allowed_hosts=_string_list(
            node,
            'allowed_hosts',
            'Host names besides the loopback ones that HTTP and WebSocket requests may name',
        ),
        allow_no_origin=p(
            'allow_no_origin',
            d.allow_no_origin,
            'Serve WebSocket clients that send no Origin header (programs; browsers send one)',
        ),
        diagnostics_period_s=p(
            'diagnostics_period_s',
            d.diagnostics_period_s,
            'Period of the /diagnostics status with the refused-request counts',
            unit='s',
            min_value=0.1,
            max_value=60.0,
        ),
    )


def _string_list(node: Node, name: str, description: str) -> tuple[str, ...]:
    """A string-array parameter that defaults to empty (declared without a value).

    ``declare_parameter(name, [])`` would type it as a byte array, and a YAML list of strings
    would then be refused; declaring the type alone keeps both ``[]`` and a list of strings.
    """
    desc = ParameterDescriptor(
        description=description, read_only=True, type=ParameterType.PARAMETER_STRING_ARRAY
    )
    value = node.declare_parameter(name, Parameter.Type.STRING_ARRAY, desc).value
    return tuple(str(v) for v in (value or ()))


@dataclass
class _Topic:
    """One relayed topic: its channel and (while needed) its raw ROS subscription."""

    name: str
    msgtype: str
    channel: Channel
    clients: set[int] = field(default_factory=set)
    subscription: Subscription | None = None
    take: Callable[[], bytes | None] | None = None
    relayed: int = 0


class _Listener(ServerListener):
    """The server's listener: forwards (un)subscriptions to the node (other callbacks: no-op)."""

    def __init__(self, node: LiveNode) -> None:
        self._node = node

    def on_subscribe(self, client: Client, channel: ChannelView) -> None:
        """A client subscribed to a channel (server thread)."""
        self._node.on_subscribe(client, channel)

    def on_unsubscribe(self, client: Client, channel: ChannelView) -> None:
        """A client unsubscribed from a channel or disconnected (server thread)."""
        self._node.on_unsubscribe(client, channel)


class LiveNode(Node):
    """The ``live`` node (see the module docstring)."""

    def __init__(self, **kwargs: Any) -> None:
        super().__init__(NODE_NAME, **kwargs)
        log = self.get_logger()
        try:
            self.config = declare_config(self)
            self._regex = re.compile(self.config.topic_regex)
        except (ParameterException, ConfigError, re.error) as err:
            msg = f'invalid parameters: {err}'
            raise ConfigError(msg) from err
        cfg = self.config
        ns = self.get_namespace().rstrip('/')
        self._typestore = flapwing_typestore()
        self._fx = foxglove.Context()
        self._topics: dict[str, _Topic] = {}
        self._by_channel: dict[int, _Topic] = {}
        self._refused: dict[str, str] = {}
        self._events: queue.SimpleQueue[tuple[str, int, int]] = queue.SimpleQueue()
        self._page_clients: set[int] = set()
        self._page_new_client = False
        self._page = PageBuffer(cfg.page_sample_rate_hz)
        self._page_topics = {self.resolve_topic_name(t) for t in cfg.page_topics}
        self._rig_fqn = f'{ns}/{cfg.rig_node}'
        self.page_channel = Channel(
            f'{ns}/{PAGE_CHANNEL}', message_encoding='json', context=self._fx
        )
        self._stop_client = self.create_client(Trigger, f'{cfg.rig_node}/stop')
        self._tare_client = self.create_client(Trigger, f'{cfg.rig_node}/tare')
        self._state_client = self.create_client(GetState, f'{cfg.rig_node}/get_state')
        self._wake = self.create_guard_condition(self._apply_events)
        # Relay subscriptions live on a second node that no executor spins (see _poll).
        self._relay = Node(
            f'{NODE_NAME}_relay',
            namespace=self.get_namespace(),
            context=self.context,
            use_global_arguments=False,
            start_parameter_services=False,
        )
        self._poll_timer = self.create_timer(cfg.poll_period_s, self._poll)
        self._poll_timer.cancel()
        services = [
            self._service(f'{ns}/{cfg.rig_node}/stop', self._stop_client),
            self._service(f'{ns}/{cfg.rig_node}/tare', self._tare_client),
        ]
        # The SDK server listens on a random loopback address and port that only the gate
        # forwards to (flapwing_rig.live_access: the SDK cannot check Origin itself).
        backend = random_loopback_address()
        self.server = foxglove.start_server(
            name='flapwing live',
            host=backend,
            port=0,
            capabilities=[Capability.Services],
            supported_encodings=['cdr', 'json'],
            services=services,
            server_listener=_Listener(self),
            context=self._fx,
            message_backlog_size=cfg.message_backlog,
        )
        self.access = AccessCounters()
        self.http = _start_http(
            cfg.address, cfg.http_port, self._page_config, self._host_ok, self._refused_http
        )
        self.http_port = int(self.http.server_address[1])
        self.policy = AccessPolicy(
            self.http_port, cfg.allowed_hosts, cfg.allowed_origins, cfg.allow_no_origin
        )
        try:
            self.gate = WebSocketGate(
                cfg.address,
                cfg.port,
                (backend, int(self.server.port)),
                self.policy,
                self.access,
                self._log_refusal,
            )
        except OSError:
            self.server.stop()
            self.http.shutdown()
            self.http.server_close()
            raise
        self.ws_port = self.gate.port
        self._diagnostics = DiagnosticsPublisher(self, period_s=cfg.diagnostics_period_s)
        self._diagnostics.add('access', self._access_status)
        warning = bind_warning(cfg.address)
        if warning is not None:
            log.warning(warning)
        self.create_timer(cfg.discovery_period_s, self._discover)
        # Page timers run only while a page client is subscribed (idle CPU, issue 12 target).
        self._page_timers = [
            self.create_timer(1.0 / cfg.page_rate_hz, self._flush_page),
            self.create_timer(1.0, self._poll_lifecycle),
        ]
        for timer in self._page_timers:
            timer.cancel()
        self._discover()
        log.info(
            f'live: Foxglove WebSocket ws://{cfg.address}:{self.ws_port} '
            f'bench page http://{cfg.address}:{self.http_port}/ '
            '(STOP there is not an emergency stop)'
        )

    # ----------------------------------------------------------- foxglove server listener
    # Called from the server's thread: queue the event, wake the executor (thread-safe).
    def on_subscribe(self, client: Client, channel: ChannelView) -> None:
        """A client subscribed to a channel (server thread)."""
        self._events.put(('sub', int(client.id), int(channel.id)))
        self._wake.trigger()

    def on_unsubscribe(self, client: Client, channel: ChannelView) -> None:
        """A client unsubscribed from a channel or disconnected (server thread)."""
        self._events.put(('unsub', int(client.id), int(channel.id)))
        self._wake.trigger()

    def _apply_events(self) -> None:
        """Apply queued (un)subscriptions in the executor thread."""
        while True:
            try:
                kind, client, channel = self._events.get_nowait()
            except queue.Empty:
                break
            if channel == self.page_channel.id():
                if kind == 'sub':
                    self._page_clients.add(client)
                    self._page_new_client = True
                else:
                    self._page_clients.discard(client)
            else:
                topic = self._by_channel.get(channel)
                if topic is None:
                    continue
                if kind == 'sub':
                    topic.clients.add(client)
                else:
                    topic.clients.discard(client)
        for topic in self._topics.values():
            self._update_subscription(topic)
        for timer in self._page_timers:
            if self._page_clients and timer.is_canceled():
                timer.reset()
            elif not self._page_clients and not timer.is_canceled():
                timer.cancel()
        if self._page_new_client:
            self._poll_lifecycle()

    def _needed(self, topic: _Topic) -> bool:
        return bool(topic.clients) or (
            bool(self._page_clients) and topic.name in self._page_topics
        )

    def _update_subscription(self, topic: _Topic) -> None:
        """Create or destroy the topic's raw ROS subscription as clients need it."""
        log = self.get_logger()
        if self._needed(topic) and topic.subscription is None:
            offered = [i.qos_profile for i in self.get_publishers_info_by_topic(topic.name)]
            qos = subscription_qos(offered, self.config.queue_depth)
            # On the relay node (not spun): the poll timer takes its messages in batches.
            sub = self._relay.create_subscription(
                message_class(topic.msgtype), topic.name, _unused_callback, qos, raw=True
            )
            take = make_taker(sub)
            if take is None:  # an rclpy without take_message: one callback per message
                self._relay.destroy_subscription(sub)
                sub = self.create_subscription(
                    message_class(topic.msgtype),
                    topic.name,
                    functools.partial(self._on_raw, topic),
                    qos,
                    raw=True,
                )
            topic.subscription, topic.take = sub, take
            log.info(f'subscribed {topic.name} [{topic.msgtype}] ({len(topic.clients)} clients)')
        elif not self._needed(topic) and topic.subscription is not None:
            if topic.take is not None:
                self._relay.destroy_subscription(topic.subscription)
            else:
                self.destroy_subscription(topic.subscription)
            topic.subscription = topic.take = None
            log.info(f'unsubscribed {topic.name} (no client needs it)')
        polled = any(t.take is not None for t in self._topics.values())
        if polled and self._poll_timer.is_canceled():
            self._poll_timer.reset()
        elif not polled and not self._poll_timer.is_canceled():
            self._poll_timer.cancel()

    # ------------------------------------------------------------------ data path
    def _poll(self) -> None:
        """Take every queued message of every relay subscription (``poll_period_s`` timer).

        Why polling: rclpy's executor costs tens of microseconds per wake-up; at 4,000 messages
        a second that alone is most of the CPU budget. Taking the messages queued over one
        period in a batch costs a few microseconds each (benchmarks/live_node.py).
        """
        limit = self.config.queue_depth
        for topic in list(self._topics.values()):
            take = topic.take
            if take is None:
                continue
            page = bool(self._page_clients) and topic.name in self._page_topics
            fox = bool(topic.clients)
            log_ = topic.channel.log
            for _ in range(limit):
                data = take()
                if data is None:
                    break
                if fox:
                    log_(data)
                    topic.relayed += 1
                if page:
                    self._to_page(topic, data)

    def _on_raw(self, topic: _Topic, data: bytes) -> None:
        """Relay one serialized message (fallback path without ``take_message``)."""
        if topic.clients:
            topic.channel.log(data)
            topic.relayed += 1
        if self._page_clients and topic.name in self._page_topics:
            self._to_page(topic, data)

    def _to_page(self, topic: _Topic, data: bytes) -> None:
        msgtype = topic.msgtype
        try:
            if msgtype in PAGE_FIELDS:
                stamp = header_stamp_s(data)
                if not self._page.wants(topic.name, stamp):
                    self._page.skipped += 1
                    return
                msg = self._typestore.deserialize_cdr(data, msgtype)
                self._page.add_sample(topic.name, stamp, extract_fields(msgtype, msg))
            elif msgtype in LATEST_TYPES:
                self._page.set_latest(topic.name, self._typestore.deserialize_cdr(data, msgtype))
            elif msgtype == DIAGNOSTICS_TYPE:
                msg = self._typestore.deserialize_cdr(data, msgtype)
                diag = diagnostics_of(msg, self._rig_fqn)
                if diag:
                    self._page.state.setdefault('diagnostics', {}).update(diag)
                    self._page.mark_dirty()
        except (ValueError, KeyError, AssertionError, IndexError) as err:
            self.get_logger().warning(
                f'page: cannot decode a {msgtype} on {topic.name}: {err}',
                throttle_duration_sec=5.0,
            )

    def _flush_page(self) -> None:
        if not self._page_clients:
            return
        now = self.get_clock().now().nanoseconds * 1e-9
        batch = self._page.flush(now, full=self._page_new_client)
        self._page_new_client = False
        if batch is not None:
            self.page_channel.log(json.dumps(batch, separators=(',', ':')).encode())

    def _poll_lifecycle(self) -> None:
        """Ask the rig node for its lifecycle state (1 Hz while a page is connected)."""
        if not self._page_clients or not self._state_client.service_is_ready():
            if self._page_clients and 'rig_lifecycle' not in self._page.state:
                self._page.state['rig_lifecycle'] = 'not running'
            return
        future = self._state_client.call_async(GetState.Request())

        def done(fut: Any) -> None:
            res = fut.result()
            label = res.current_state.label if res is not None else 'unknown'
            if self._page.state.get('rig_lifecycle') != label:
                self._page.state['rig_lifecycle'] = label
                self._page.mark_dirty()

        future.add_done_callback(done)

    # ------------------------------------------------------------------ discovery
    def _discover(self) -> None:
        """Advertise a channel for every new topic of the graph that matches the selection."""
        # Also applies queued (un)subscriptions: the wake-up guard condition does so at once,
        # this bounds the delay to one discovery period should a trigger ever be missed.
        self._apply_events()
        for name, types in self.get_topic_names_and_types():
            if name in self._topics or name in self._refused or not self._regex.search(name):
                continue
            if len(types) != 1:
                self._refuse(name, f'it has several types {types}')
                continue
            if not self.get_publishers_info_by_topic(name):
                continue  # only subscribers so far; advertised once something publishes
            msgtype = types[0]
            try:
                if msgtype not in self._typestore.fielddefs:
                    ensure_type(self._typestore, msgtype)
                msgdef, _ = message_definition(self._typestore, msgtype)
                message_class(msgtype)
            except (MessageDefinitionError, ValueError) as err:
                self._refuse(name, str(err))
                continue
            schema = Schema(name=msgtype, encoding='ros2msg', data=msgdef.encode())
            channel = Channel(name, message_encoding='cdr', schema=schema, context=self._fx)
            topic = _Topic(name, msgtype, channel)
            self._topics[name] = topic
            self._by_channel[channel.id()] = topic
            self.get_logger().info(f'advertised {name} [{msgtype}]')
            self._update_subscription(topic)

    def _refuse(self, name: str, reason: str) -> None:
        self._refused[name] = reason
        self.get_logger().warning(f'not relaying {name}: {reason}')

    # ------------------------------------------------------------------ services
    def _service(self, name: str, client: Any) -> foxglove.Service:
        """A Foxglove service (std_srvs/Trigger in CDR) forwarded to a ROS Trigger service."""
        schema = foxglove.ServiceSchema(
            'std_srvs/srv/Trigger',
            request=foxglove.MessageSchema(
                encoding='cdr',
                schema=Schema(
                    name='std_srvs/srv/Trigger_Request',
                    encoding='ros2msg',
                    data=TRIGGER_REQUEST_DEFINITION.encode(),
                ),
            ),
            response=foxglove.MessageSchema(
                encoding='cdr',
                schema=Schema(
                    name='std_srvs/srv/Trigger_Response',
                    encoding='ros2msg',
                    data=TRIGGER_RESPONSE_DEFINITION.encode(),
                ),
            ),
        )

        def handler(request: Any) -> bytes:
            # Server thread: the ROS call completes in the executor thread.
            del request
            log = self.get_logger()
            if not client.service_is_ready():
                msg = f'{client.srv_name} is not available (is the rig node running?)'
                log.warning(f'service call {name}: {msg}')
                raise RuntimeError(msg)
            done = threading.Event()
            future = client.call_async(Trigger.Request())
            future.add_done_callback(lambda _f: done.set())
            if not done.wait(self.config.service_timeout_s):
                future.cancel()
                msg = f'{client.srv_name} did not answer within {self.config.service_timeout_s} s'
                log.error(f'service call {name}: {msg}')
                raise RuntimeError(msg)
            res = future.result()
            log.info(f'service call {name} from a client: success={res.success} {res.message!r}')
            return encode_trigger_response(bool(res.success), str(res.message))

        return foxglove.Service(name, schema=schema, handler=handler)

    def _page_config(self) -> dict[str, Any]:
        ns = self.get_namespace().rstrip('/')
        return {
            'ws_port': int(self.ws_port),
            'namespace': ns or '/',
            'page_channel': self.page_channel.topic(),
            'stop_service': f'{ns}/{self.config.rig_node}/stop',
            'page_rate_hz': self.config.page_rate_hz,
            'rig_node': self._rig_fqn,
        }

    # ------------------------------------------------------------------ access control
    def _host_ok(self, host: str | None) -> bool:
        # Until the policy exists (the HTTP server is bound first) nothing is served.
        policy = getattr(self, 'policy', None)
        return policy is not None and policy.host_ok(host)

    def _refused_http(self, why: str) -> None:
        self.access.count('http_refused_host', why)
        self._log_refusal(why)

    def _log_refusal(self, why: str) -> None:
        # Server threads; throttled so that a page retrying in a loop cannot flood the log
        # (the counters on /diagnostics count every refusal).
        self.get_logger().warning(f'refused: {why}', throttle_duration_sec=1.0)

    def _access_status(self, rep: StatusReport) -> StatusReport:
        a = self.access
        with a.lock:
            refused = a.refused()
            rep.values = {
                'websocket_accepted': str(a.websocket_accepted),
                'websocket_refused_origin': str(a.websocket_refused_origin),
                'websocket_refused_host': str(a.websocket_refused_host),
                'websocket_bad_request': str(a.websocket_bad_request),
                'http_refused_host': str(a.http_refused_host),
                'last_refused': a.last_refused,
                'allowed_origins': ' '.join(self.config.allowed_origins) or '(page only)',
                'allowed_hosts': ' '.join(self.config.allowed_hosts) or '(loopback only)',
            }
        if refused:
            rep.level = WARN
            rep.message = f'{refused} requests refused (foreign Origin or Host)'
        else:
            rep.level = OK
            rep.message = 'no request refused'
        return rep

    def close(self) -> None:
        """Stop both servers and destroy the relay node."""
        self._relay.destroy_node()
        self.gate.close()
        self.server.stop()
        self.http.shutdown()
        self.http.server_close()
        relayed = sum(t.relayed for t in self._topics.values())
        # print, not the ROS logger: after SIGINT the context (and /rosout) is already gone.
        print(f'[live] shutdown: servers stopped ({relayed} messages relayed)', flush=True)


def _unused_callback(_msg: bytes) -> None:
    """Callback of the relay node's subscriptions (never spun: :meth:`LiveNode._poll` takes)."""


def _static_dir() -> Path:
    """``share/flapwing_rig/live`` of the installed package (or the source tree)."""
    try:
        return Path(get_package_share_directory('flapwing_rig')) / 'live'
    except (LookupError, ValueError, OSError):  # pragma: no cover - running from source
        return Path(__file__).resolve().parents[2] / 'share' / 'live'


def _start_http(
    address: str,
    port: int,
    config: Callable[[], dict[str, Any]],
    host_ok: Callable[[str | None], bool],
    on_refuse: Callable[[str], None],
) -> http.server.ThreadingHTTPServer:
    """Serve the bench page's files and ``/config.json`` in a daemon thread.

    A request whose ``Host`` header ``host_ok`` refuses gets 403 (DNS rebinding: a foreign
    name resolved to this machine) and ``on_refuse`` is called with the reason.
    """
    root = _static_dir()

    class Handler(http.server.BaseHTTPRequestHandler):
        def do_GET(self) -> None:
            host = self.headers.get('Host')
            if not host_ok(host):
                on_refuse(
                    f'HTTP {self.path[:80]!r} from {self.client_address} refused: '
                    f'Host {host!r} is not allowed'
                )
                self.send_error(403, 'Host not allowed (see docs/live.md: allowed_hosts)')
                return
            path = self.path.split('?', 1)[0]
            if path == '/config.json':
                body, ctype = json.dumps(config()).encode(), 'application/json'
            elif path in STATIC_FILES:
                name, ctype = STATIC_FILES[path]
                body = (root / name).read_bytes()
            else:
                self.send_error(404, f'no such page: {path}')
                return
            self.send_response(200)
            self.send_header('Content-Type', ctype)
            self.send_header('Content-Length', str(len(body)))
            self.send_header('Cache-Control', 'no-store')
            self.end_headers()
            self.wfile.write(body)

        def log_message(self, format: str, *args: Any) -> None:
            del format, args  # quiet: one line per request would flood the node's log

    server = http.server.ThreadingHTTPServer((address, port), Handler)
    server.daemon_threads = True
    threading.Thread(target=server.serve_forever, name='live-http', daemon=True).start()
    return server


def main(args: Sequence[str] | None = None) -> int:
    """Entry point (``ros2 run flapwing_rig live``); exit status 2 on invalid parameters."""
    argv = list(sys.argv if args is None else ['live', *args])
    own = argv[1 : argv.index('--ros-args')] if '--ros-args' in argv else argv[1:]
    if '-h' in own or '--help' in own:
        print(__doc__)
        print('Parameters (set with --ros-args -p NAME:=VALUE; config/live.yaml):')
        for name, value in LiveConfig().__dict__.items():
            print(f'  {name} (default {value!r})')
        return 0
    init_ros(args=argv)
    try:
        node = LiveNode()
    except (ConfigError, OSError, RuntimeError) as err:
        print(f'live: {err}', file=sys.stderr)
        rclpy.try_shutdown()
        return 2
    return spin_node(node, before_destroy=node.close)


if __name__ == '__main__':
    sys.exit(main())
