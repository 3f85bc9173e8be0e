"""The live view's Host/Origin allow-lists and its WebSocket gate (plain sockets, no ROS)."""

from __future__ import annotations

import socket
import threading
from collections.abc import Iterator

import pytest

from flapwing_rig.errors import ConfigError
from flapwing_rig.live_access import (
    AccessCounters,
    AccessPolicy,
    WebSocketGate,
    host_name,
    normalise_origin,
    parse_head,
    random_loopback_address,
)
from flapwing_rig.live_relay import LiveConfig


def test_host_names() -> None:
    assert host_name('127.0.0.1:8766') == '127.0.0.1'
    assert host_name('[::1]:8766') == '::1'
    assert host_name('LocalHost.') == 'localhost'
    assert host_name('evil.example:8766') == 'evil.example'


def test_policy_hosts() -> None:
    pol = AccessPolicy(8766)
    for ok in ('127.0.0.1:8766', 'localhost:8766', '[::1]:8766', '127.4.5.6', 'a.localhost'):
        assert pol.host_ok(ok), ok
    for bad in ('evil.example:8766', 'evil.example', '', None, '10.0.0.5:8766', '0.0.0.0'):
        assert not pol.host_ok(bad), bad
    assert AccessPolicy(8766, allowed_hosts=('benchpc.local',)).host_ok('BenchPC.local:8766')


def test_policy_origins() -> None:
    pol = AccessPolicy(8766)
    assert pol.origin_ok('http://127.0.0.1:8766')
    assert pol.origin_ok('http://localhost:8766')
    assert pol.origin_ok(None)  # a program, not a browser
    for bad in (
        'http://evil.example',
        'http://evil.example:8766',
        'null',
        'http://127.0.0.1:9999',  # another local page (another port is another origin)
        'https://127.0.0.1:8766',
        'https://app.foxglove.dev',
        'garbage',
    ):
        assert not pol.origin_ok(bad), bad
    fox = AccessPolicy(8766, allowed_origins=('https://app.foxglove.dev/',))
    assert fox.origin_ok('https://app.foxglove.dev')
    assert fox.origin_ok('https://APP.foxglove.dev:443')
    assert not AccessPolicy(8766, allow_no_origin=False).origin_ok(None)


def test_policy_check_reasons() -> None:
    pol = AccessPolicy(8766)
    assert pol.check({'host': '127.0.0.1:8765', 'origin': 'http://127.0.0.1:8766'}) is None
    assert 'Host' in str(pol.check({'host': 'evil.example:8765'}))
    why = pol.check({'host': '127.0.0.1:8765', 'origin': 'http://evil.example'})
    assert why is not None
    assert 'evil.example' in why
    assert 'Origin' in why


def test_bad_parameters_are_refused_naming_them() -> None:
    with pytest.raises(ConfigError, match='allowed_origins'):
        LiveConfig(allowed_origins=('app.foxglove.dev',))
    with pytest.raises(ConfigError, match='allowed_origins'):
        LiveConfig(allowed_origins=('https://app.foxglove.dev/some/path',))
    with pytest.raises(ConfigError, match='allowed_hosts'):
        LiveConfig(allowed_hosts=('http://x/',))
    with pytest.raises(ConfigError, match='diagnostics_period_s'):
        LiveConfig(diagnostics_period_s=0.0)
    assert normalise_origin('http://[::1]:80') == 'http://[::1]'


def test_parse_head() -> None:
    req, headers = parse_head(b'GET / HTTP/1.1\r\nHost: a\r\nOrigin: b\r\nHost: c\r\n\r\n')
    assert req == 'GET / HTTP/1.1'
    assert headers == {'host': 'a, c', 'origin': 'b'}  # a repeated Host matches no name
    with pytest.raises(ValueError, match='request line'):
        parse_head(b'hello\r\n\r\n')


def test_random_loopback_address_is_loopback_not_127_0_0_1() -> None:
    import ipaddress

    for _ in range(100):
        addr = random_loopback_address()
        assert ipaddress.ip_address(addr).is_loopback
        assert addr != '127.0.0.1'


class _Echo:
    """A backend on a random loopback address: answers a head with 'HELLO', then echoes."""

    def __init__(self) -> None:
        self.sock = socket.socket()
        self.sock.bind((random_loopback_address(), 0))
        self.sock.listen(4)
        self.address = self.sock.getsockname()
        threading.Thread(target=self._run, daemon=True).start()

    def _run(self) -> None:
        while True:
            try:
                conn, _ = self.sock.accept()
            except OSError:
                return
            with conn:
                data = b''
                while b'\r\n\r\n' not in data:
                    chunk = conn.recv(4096)
                    if not chunk:
                        break
                    data += chunk
                conn.sendall(b'HELLO' + data[data.index(b'\r\n\r\n') + 4 :])
                while chunk := conn.recv(65536):
                    conn.sendall(chunk)


@pytest.fixture
def gate() -> Iterator[tuple[WebSocketGate, AccessCounters, list[str]]]:
    echo = _Echo()
    counters = AccessCounters()
    refusals: list[str] = []
    g = WebSocketGate('127.0.0.1', 0, echo.address, AccessPolicy(8766), counters, refusals.append)
    try:
        yield g, counters, refusals
    finally:
        g.close()
        echo.sock.close()


def _exchange(port: int, head: bytes, payload: bytes = b'') -> bytes:
    with socket.create_connection(('127.0.0.1', port), timeout=5.0) as s:
        s.sendall(head + payload)
        s.shutdown(socket.SHUT_WR)
        out = b''
        while chunk := s.recv(65536):
            out += chunk
        return out


def test_gate_forwards_the_bench_page_unchanged(gate: tuple) -> None:
    g, counters, refusals = gate
    head = b'GET / HTTP/1.1\r\nHost: 127.0.0.1:8765\r\nOrigin: http://127.0.0.1:8766\r\n\r\n'
    payload = bytes(range(256)) * 1000  # 256 kB both ways, byte for byte
    out = _exchange(g.port, head, payload)
    assert out == b'HELLO' + payload
    assert counters.websocket_accepted == 1
    assert counters.refused() == 0
    assert not refusals


def test_gate_refuses_a_foreign_origin_and_host(gate: tuple) -> None:
    g, counters, refusals = gate
    out = _exchange(
        g.port, b'GET / HTTP/1.1\r\nHost: 127.0.0.1:8765\r\nOrigin: http://evil.example\r\n\r\n'
    )
    assert out.startswith(b'HTTP/1.1 403')
    assert b'evil.example' in out
    out = _exchange(g.port, b'GET / HTTP/1.1\r\nHost: evil.example:8766\r\n\r\n')
    assert out.startswith(b'HTTP/1.1 403')
    out = _exchange(g.port, b'\x16\x03\x01 not http\r\n\r\n')
    assert out.startswith(b'HTTP/1.1 400')
    assert counters.websocket_refused_origin == 1
    assert counters.websocket_refused_host == 1
    assert counters.websocket_bad_request == 1
    assert counters.websocket_accepted == 0
    assert len(refusals) == 3
    assert 'evil.example' in refusals[0]
