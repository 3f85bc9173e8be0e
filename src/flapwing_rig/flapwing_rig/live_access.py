"""Who may use the live view: ``Host`` and ``Origin`` allow-lists, and the WebSocket gate.

Why: a web page open in the bench PC's browser can open a WebSocket to ``ws://127.0.0.1:8765``
(WebSockets are not bound by the same-origin policy) and call ``rig/tare`` in the middle of a
run (cross-site WebSocket hijacking); a page whose name re-resolves to 127.0.0.1 can read the
bench page's HTTP answers (DNS rebinding). The browser always says who asks: the ``Origin`` header
of a WebSocket handshake names the page's origin, the ``Host`` header the name it resolved. Both
are checked here against allow-lists: the bench page's own origin and the loopback names by
default, plus what the ``allowed_origins``/``allowed_hosts`` parameters add.

The foxglove-sdk server (0.30) has no hook that sees the handshake's headers (its listener gets a
client id only), so it cannot refuse an origin itself. :class:`WebSocketGate` is the least code
that can: a TCP listener on the public WebSocket port that reads the handshake request, checks
``Host`` and ``Origin``, refuses with ``403`` or else forwards the connection's bytes both ways,
unchanged, to the SDK server. The SDK server listens on a random port of a random address of
127.0.0.0/8 (about 2^39 combinations), which a browser page cannot find by scanning; local
processes can, but they can call the rig's ROS services directly anyway (they are not what
this protects against).

No ROS here: the node (:mod:`flapwing_rig.nodes.live`) wires it; unit-tested without ROS.
"""

from __future__ import annotations

import contextlib
import ipaddress
import random
import socket
import threading
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from urllib.parse import urlsplit

from flapwing_rig.errors import ConfigError

__all__ = [
    'LOOPBACK_NAMES',
    'AccessCounters',
    'AccessPolicy',
    'WebSocketGate',
    'host_name',
    'normalise_origin',
    'random_loopback_address',
]

# Names that always mean this machine (RFC 6761 section 6.3: "localhost" resolves to loopback).
LOOPBACK_NAMES = ('localhost', '127.0.0.1', '::1')
# A WebSocket handshake request is a few hundred bytes; more than this is not one.
MAX_HANDSHAKE_BYTES = 16384
HANDSHAKE_TIMEOUT_S = 5.0
_PUMP_CHUNK = 65536


def host_name(host_header: str) -> str:
    """The name part of a ``Host`` header (``[::1]:8766`` -> ``::1``, ``A:1`` -> ``a``)."""
    text = host_header.strip().lower()
    if text.startswith('['):
        end = text.find(']')
        return text[1:end] if end > 0 else text
    if text.count(':') == 1:
        text = text.split(':', 1)[0]
    return text.rstrip('.')


def _is_loopback_name(name: str) -> bool:
    if name == 'localhost' or name.endswith('.localhost'):
        return True
    try:
        return ipaddress.ip_address(name).is_loopback
    except ValueError:
        return False


def normalise_origin(origin: str) -> str:
    """``scheme://host[:port]`` in lower case, the scheme's default port dropped.

    Raises:
        ConfigError: not an origin (no scheme or host, or a path).
    """
    parts = urlsplit(origin.strip())
    if not parts.scheme or not parts.hostname or parts.path not in ('', '/'):
        msg = f'{origin!r} is not an origin (scheme://host[:port], e.g. https://app.foxglove.dev)'
        raise ConfigError(msg)
    try:
        port = parts.port
    except ValueError as err:
        msg = f'{origin!r} is not an origin: {err}'
        raise ConfigError(msg) from None
    default = {'http': 80, 'https': 443}.get(parts.scheme.lower())
    host = parts.hostname.lower()
    if ':' in host:
        host = f'[{host}]'
    suffix = '' if port is None or port == default else f':{port}'
    return f'{parts.scheme.lower()}://{host}{suffix}'


@dataclass(frozen=True)
class AccessPolicy:
    """Which ``Host`` and ``Origin`` values the live view's servers answer.

    Attributes:
        http_port: Port of the bench page's HTTP server (its origin is ``http://<host>:<port>``).
        allowed_hosts: Extra host names (besides the loopback names) a request may name, e.g. the
            bench PC's name when ``address`` is not loopback.
        allowed_origins: Extra origins a WebSocket client may come from, e.g.
            ``https://app.foxglove.dev`` (the Foxglove web app).
        allow_no_origin: Whether a WebSocket handshake without ``Origin`` is served. Browsers
            always send one; programs (the Foxglove desktop app, Python clients) need not.
    """

    http_port: int
    allowed_hosts: tuple[str, ...] = ()
    allowed_origins: tuple[str, ...] = ()
    allow_no_origin: bool = True
    _origins: frozenset[str] = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        """Validate the extra origins and hosts; raise :class:`ConfigError` naming the bad one."""
        origins = set()
        for origin in self.allowed_origins:
            try:
                origins.add(normalise_origin(origin))
            except ConfigError as err:
                msg = f'allowed_origins: {err}'
                raise ConfigError(msg) from None
        for host in self.allowed_hosts:
            if not host or '/' in host or ' ' in host:
                msg = f'allowed_hosts: {host!r} is not a host name (e.g. benchpc.local)'
                raise ConfigError(msg)
        object.__setattr__(self, '_origins', frozenset(origins))

    def host_ok(self, host_header: str | None) -> bool:
        """Whether a request naming ``host_header`` (None: no ``Host``) is served."""
        if not host_header:
            return False
        name = host_name(host_header)
        return _is_loopback_name(name) or name in {h.lower() for h in self.allowed_hosts}

    def origin_ok(self, origin_header: str | None) -> bool:
        """Whether a WebSocket handshake from ``origin_header`` (None: none sent) is served.

        The bench page's own origin is ``http://<allowed host>:<http_port>``; ``null`` (a file or
        sandboxed page) is never served.
        """
        if origin_header is None:
            return self.allow_no_origin
        try:
            origin = normalise_origin(origin_header)
        except ConfigError:
            return False
        if origin in self._origins:
            return True
        parts = urlsplit(origin)
        return (
            parts.scheme == 'http'
            and parts.port == self.http_port
            and self.host_ok(parts.hostname or '')
        )

    def check(self, headers: dict[str, str]) -> str | None:
        """None if a handshake with these headers (names in lower case) is served, else why."""
        host, origin = headers.get('host'), headers.get('origin')
        if not self.host_ok(host):
            return f'Host {host!r} is not allowed'
        if not self.origin_ok(origin):
            return f'Origin {origin!r} is not allowed'
        return None


def random_loopback_address(rng: random.Random | None = None) -> str:
    """A random address of 127.0.0.0/8 other than 127.0.0.1 (Linux routes all of it to ``lo``)."""
    r = rng or random.SystemRandom()
    return f'127.{r.randint(1, 254)}.{r.randint(0, 255)}.{r.randint(1, 254)}'


@dataclass
class AccessCounters:
    """What the gates accepted and refused (read by the node's diagnostics; a lock guards it)."""

    websocket_accepted: int = 0
    websocket_refused_origin: int = 0
    websocket_refused_host: int = 0
    websocket_bad_request: int = 0
    http_refused_host: int = 0
    last_refused: str = ''
    lock: threading.Lock = field(default_factory=threading.Lock, repr=False, compare=False)

    def refused(self) -> int:
        """All refusals so far."""
        return (
            self.websocket_refused_origin
            + self.websocket_refused_host
            + self.websocket_bad_request
            + self.http_refused_host
        )

    def count(self, name: str, what: str = '') -> None:
        """Add one to counter ``name``; remember ``what`` as the last refusal when given."""
        with self.lock:
            setattr(self, name, getattr(self, name) + 1)
            if what:
                self.last_refused = what


def parse_head(data: bytes) -> tuple[str, dict[str, str]]:
    """Request line and headers (names in lower case) of an HTTP request head.

    Raises:
        ValueError: not an HTTP request head.
    """
    text = data.decode('latin-1')
    lines = text.split('\r\n')
    request = lines[0]
    words = request.split(' ')
    if len(words) != 3 or not words[2].startswith('HTTP/'):
        msg = f'not an HTTP request line: {request[:80]!r}'
        raise ValueError(msg)
    headers: dict[str, str] = {}
    for line in lines[1:]:
        if not line:
            break
        name, sep, value = line.partition(':')
        if not sep:
            msg = f'not an HTTP header line: {line[:80]!r}'
            raise ValueError(msg)
        key = name.strip().lower()
        if key in headers:  # a repeated Host/Origin is an attempt to confuse: keep both
            headers[key] = f'{headers[key]}, {value.strip()}'
        else:
            headers[key] = value.strip()
    return request, headers


class WebSocketGate:
    """Accept WebSocket connections on ``(address, port)``, check them, forward the good ones.

    Each accepted connection costs two threads (one per direction) while it lasts; the bench
    has a handful of clients. Bytes after the handshake head are forwarded unchanged.

    Args:
        address: IP address to listen on.
        port: Port to listen on (0: any free port; :attr:`port` is the bound one).
        backend: ``(address, port)`` of the foxglove-sdk server.
        policy: The allow-lists.
        counters: Where accepted/refused connections are counted.
        on_refuse: Called (gate thread) with a one-line reason for every refused connection.
    """

    def __init__(
        self,
        address: str,
        port: int,
        backend: tuple[str, int],
        policy: AccessPolicy,
        counters: AccessCounters,
        on_refuse: Callable[[str], None],
    ) -> None:
        self._backend = backend
        self._policy = policy
        self._counters = counters
        self._on_refuse = on_refuse
        self._closed = threading.Event()
        self._conns: set[socket.socket] = set()
        self._lock = threading.Lock()
        family = socket.AF_INET6 if ':' in address else socket.AF_INET
        self._sock = socket.socket(family, socket.SOCK_STREAM)
        self._sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        self._sock.bind((address, port))
        self._sock.listen(16)
        self.port = int(self._sock.getsockname()[1])
        self._thread = threading.Thread(target=self._accept, name='live-ws-gate', daemon=True)
        self._thread.start()

    def _accept(self) -> None:
        while not self._closed.is_set():
            try:
                conn, peer = self._sock.accept()
            except OSError:
                return
            threading.Thread(
                target=self._serve, args=(conn, peer), name='live-ws-handshake', daemon=True
            ).start()

    def _track(self, *socks: socket.socket, add: bool) -> None:
        with self._lock:
            for s in socks:
                if add:
                    self._conns.add(s)
                else:
                    self._conns.discard(s)

    def _serve(self, conn: socket.socket, peer: Iterable[object]) -> None:
        self._track(conn, add=True)
        backend: socket.socket | None = None
        try:
            head = self._read_head(conn)
            try:
                if head is None:
                    raise ValueError('no complete request head')
                _, headers = parse_head(head)
            except ValueError as err:
                self._refuse(conn, 'websocket_bad_request', f'bad handshake from {peer}: {err}')
                return
            reason = self._policy.check(headers)
            if reason is not None:
                name = (
                    'websocket_refused_host'
                    if reason.startswith('Host')
                    else 'websocket_refused_origin'
                )
                self._refuse(conn, name, f'WebSocket from {peer} refused: {reason}')
                return
            try:
                backend = socket.create_connection(self._backend, timeout=HANDSHAKE_TIMEOUT_S)
            except OSError as err:
                self._refuse(
                    conn, '', f'WebSocket from {peer}: the server is not reachable: {err}'
                )
                return
            self._counters.count('websocket_accepted')
            conn.settimeout(None)
            backend.settimeout(None)
            self._track(backend, add=True)
            assert head is not None
            backend.sendall(head)
            back = threading.Thread(
                target=self._pump, args=(backend, conn), name='live-ws-down', daemon=True
            )
            back.start()
            self._pump(conn, backend)
            back.join()
        except OSError:
            pass
        finally:
            self._track(conn, add=False)
            conn.close()
            if backend is not None:
                self._track(backend, add=False)
                backend.close()

    def _read_head(self, conn: socket.socket) -> bytes | None:
        """Everything the client sent up to the end of its request head (None: no end seen)."""
        conn.settimeout(HANDSHAKE_TIMEOUT_S)
        data = b''
        while b'\r\n\r\n' not in data:
            if len(data) > MAX_HANDSHAKE_BYTES:
                return None
            try:
                chunk = conn.recv(4096)
            except OSError:
                return None
            if not chunk:
                return None
            data += chunk
        return data

    def _refuse(self, conn: socket.socket, counter: str, why: str) -> None:
        if counter:
            self._counters.count(counter, why)
        self._on_refuse(why)
        body = (why + '\n').encode('utf-8', errors='replace')
        status = '403 Forbidden' if counter != 'websocket_bad_request' else '400 Bad Request'
        if not counter:
            status = '502 Bad Gateway'
        head = (
            f'HTTP/1.1 {status}\r\nContent-Type: text/plain; charset=utf-8\r\n'
            f'Content-Length: {len(body)}\r\nConnection: close\r\n\r\n'
        ).encode()
        with contextlib.suppress(OSError):
            conn.sendall(head + body)

    def _pump(self, src: socket.socket, dst: socket.socket) -> None:
        """Copy ``src`` to ``dst`` until ``src`` ends; then pass the end on (half-close)."""
        try:
            while True:
                data = src.recv(_PUMP_CHUNK)
                if not data:
                    break
                dst.sendall(data)
        except OSError:
            # A reset on either side: end both directions.
            for s in (src, dst):
                with contextlib.suppress(OSError):
                    s.shutdown(socket.SHUT_RDWR)
            return
        with contextlib.suppress(OSError):
            dst.shutdown(socket.SHUT_WR)

    def close(self) -> None:
        """Stop accepting and close every forwarded connection."""
        self._closed.set()
        with contextlib.suppress(OSError):
            self._sock.shutdown(socket.SHUT_RDWR)
        self._sock.close()
        with self._lock:
            conns = list(self._conns)
        for s in conns:
            with contextlib.suppress(OSError):
                s.shutdown(socket.SHUT_RDWR)
        self._thread.join(timeout=2.0)
