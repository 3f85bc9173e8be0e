"""ROS-free logic of the live node: config validation, page decimation, CDR helpers."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from rosbags.typesys import Stores, get_types_from_msg, get_typestore

from flapwing_rig.errors import ConfigError
from flapwing_rig.live_relay import (
    TRIGGER_RESPONSE_DEFINITION,
    LiveConfig,
    PageBuffer,
    bind_warning,
    decode_trigger_response,
    diagnostics_of,
    encode_trigger_request,
    encode_trigger_response,
    extract_fields,
    header_stamp_s,
    is_loopback,
)

WRENCH = 'geometry_msgs/msg/WrenchStamped'


@pytest.fixture(scope='module')
def store():  # type: ignore[no-untyped-def]
    ts = get_typestore(Stores.ROS2_JAZZY)
    ts.register(get_types_from_msg(TRIGGER_RESPONSE_DEFINITION, 'std_srvs/msg/Trigger_Response'))
    return ts


def _wrench(store, sec: int, nsec: int, fx: float, fz: float):  # type: ignore[no-untyped-def]
    t = store.types
    return t[WRENCH](
        header=t['std_msgs/msg/Header'](
            stamp=t['builtin_interfaces/msg/Time'](sec=sec, nanosec=nsec), frame_id='base_link'
        ),
        wrench=t['geometry_msgs/msg/Wrench'](
            force=t['geometry_msgs/msg/Vector3'](x=fx, y=0.0, z=fz),
            torque=t['geometry_msgs/msg/Vector3'](x=0.0, y=0.0, z=0.0),
        ),
    )


@pytest.mark.parametrize(
    ('kwargs', 'names'),
    [
        ({'port': 70000}, 'port=70000 is outside 0 .. 65535'),
        ({'http_port': -1}, 'http_port=-1'),
        ({'port': 9000, 'http_port': 9000}, 'must differ'),
        ({'address': 'my-pc'}, "address='my-pc' is not an IP address"),
        ({'page_rate_hz': 0.5}, 'page_rate_hz=0.5 is outside 1 .. 100'),
        ({'page_sample_rate_hz': float('nan')}, 'page_sample_rate_hz=nan'),
        ({'message_backlog': 10}, 'message_backlog=10 is outside 64'),
        ({'rig_node': ''}, 'rig_node'),
    ],
)
def test_config_errors_name_the_parameter_and_range(kwargs: dict, names: str) -> None:
    with pytest.raises(ConfigError, match=names.replace('(', r'\(').replace('.', r'\.')):
        LiveConfig(**kwargs)


def test_defaults_bind_loopback_on_the_issue_ports() -> None:
    cfg = LiveConfig()
    assert (cfg.address, cfg.port, cfg.http_port) == ('127.0.0.1', 8765, 8766)
    assert cfg.message_backlog >= 16384  # 1024 dropped data at 2 kHz (issue 12)
    assert cfg.page_rate_hz >= 20.0


@pytest.mark.parametrize(
    ('address', 'loopback'),
    [
        ('127.0.0.1', True),
        ('127.0.0.2', True),
        ('::1', True),
        ('localhost', True),
        ('0.0.0.0', False),
        ('192.168.1.5', False),
        ('::', False),
    ],
)
def test_is_loopback(address: str, loopback: bool) -> None:
    assert is_loopback(address) is loopback


def test_a_non_loopback_address_gets_a_warning() -> None:
    assert bind_warning('127.0.0.1') is None
    warning = bind_warning('0.0.0.0')
    assert warning is not None
    assert 'address=0.0.0.0 is not loopback' in warning


def test_header_stamp_read_without_decoding(store) -> None:  # type: ignore[no-untyped-def]
    data = bytes(store.serialize_cdr(_wrench(store, 1712, 250_000_000, 0.5, -1.0), WRENCH))
    assert header_stamp_s(data) == pytest.approx(1712.25, abs=1e-9)
    with pytest.raises(ValueError, match='too short'):
        header_stamp_s(data[:8])


def test_extract_fields_follow_the_wrench_convention(store) -> None:  # type: ignore[no-untyped-def]
    msg = _wrench(store, 1, 0, 0.25, float('nan'))
    assert extract_fields(WRENCH, msg) == {'thrust': 0.25, 'lift': None}  # NaN: no JSON NaN


def test_page_buffer_decimates_by_stamp_and_batches() -> None:
    buf = PageBuffer(400.0)
    t = 100.0 + np.arange(2000) / 2000.0  # 1 s at 2 kHz
    kept = [buf.add_sample('/rig/wrench', float(s), {'thrust': float(s)}) for s in t]
    assert sum(kept) == 400  # every 5th sample: 400 Hz
    assert kept[:6] == [True, False, False, False, False, True]
    batch = buf.flush(5.0)
    assert batch is not None
    series = batch['topics']['/rig/wrench']
    assert series['n'] == 400 == len(series['t']) == len(series['thrust'])
    json.dumps(batch)  # the batch is plain JSON
    assert buf.flush(6.0) is None  # nothing new
    # 640 Hz at a 400 Hz page rate: every 2nd sample (320 Hz).
    t2 = 200.0 + np.arange(640) / 640.0
    assert sum(buf.add_sample('/sim/wrench', float(s), {}) for s in t2) == 320
    # A stamp that jumps back (publisher restarted) is kept and restarts the decimation.
    assert buf.add_sample('/sim/wrench', 10.0, {})


def test_page_buffer_latest_and_state_survive_flushes(store) -> None:  # type: ignore[no-untyped-def]
    buf = PageBuffer(100.0)
    buf.set_latest('/rig/wrench', _wrench(store, 3, 500_000_000, 1.0, 2.0))
    buf.state['rig_lifecycle'] = 'active'
    buf.mark_dirty()
    first = buf.flush(1.0)
    assert first is not None
    assert first['latest']['/rig/wrench']['stamp'] == pytest.approx(3.5)
    assert '__msgtype__' not in first['latest']['/rig/wrench']
    assert buf.flush(2.0) is None
    full = buf.flush(3.0, full=True)  # a new page client gets the states at once
    assert full is not None
    assert full['state'] == {'rig_lifecycle': 'active'}


def test_diagnostics_of_one_node(store) -> None:  # type: ignore[no-untyped-def]
    t = store.types
    arr = t['diagnostic_msgs/msg/DiagnosticArray'](
        header=t['std_msgs/msg/Header'](
            stamp=t['builtin_interfaces/msg/Time'](sec=0, nanosec=0), frame_id=''
        ),
        status=[
            t['diagnostic_msgs/msg/DiagnosticStatus'](
                level=1,
                name=f'{node}: motor',
                message='m',
                hardware_id='x',
                values=[t['diagnostic_msgs/msg/KeyValue'](key='running', value='True')],
            )
            for node in ('/fw/rig', '/fw/simulator')
        ],
    )
    assert diagnostics_of(arr, '/fw/rig') == {
        'motor': {'level': 1, 'message': 'm', 'values': {'running': 'True'}}
    }


def test_trigger_cdr_matches_rosbags(store) -> None:  # type: ignore[no-untyped-def]
    cls = store.types['std_srvs/msg/Trigger_Response']
    for success, text in ((True, 'motor stopped'), (False, ''), (True, 'héllo')):
        ours = encode_trigger_response(success, text)
        assert ours == bytes(
            store.serialize_cdr(cls(success=success, message=text), cls.__msgtype__)
        )
        assert decode_trigger_response(ours) == (success, text)
    assert encode_trigger_request() == b'\x00\x01\x00\x00\x00'
    with pytest.raises(ValueError, match='truncated'):
        decode_trigger_response(encode_trigger_response(True, 'motor stopped')[:-3])
    with pytest.raises(ValueError, match='little-endian'):
        decode_trigger_response(b'\x00\x00\x00\x00' + bytes(12))


SHARE = Path(__file__).resolve().parents[3] / 'src' / 'flapwing_rig' / 'share' / 'live'
# The graph's topics (docs/architecture.md) and their types.
GRAPH_TYPES = {
    'sim/twist': 'flapwing_msgs/msg/WingTwist',
    'sim/wrench': WRENCH,
    'sim/power': 'flapwing_msgs/msg/Power',
    'sim/cycle': 'flapwing_msgs/msg/CycleMetrics',
    'rig/wrench': WRENCH,
    'rig/flap_state': 'flapwing_msgs/msg/FlapState',
    'rig/power': 'flapwing_msgs/msg/Power',
    'rig/cycle': 'flapwing_msgs/msg/CycleMetrics',
    'estimator/report': 'flapwing_msgs/msg/ValidationReport',
}


def _walk_layout(node: object) -> list[str]:
    if isinstance(node, str):
        return [node]
    assert isinstance(node, dict)
    assert node['direction'] in ('row', 'column')
    return _walk_layout(node['first']) + _walk_layout(node['second'])


def test_foxglove_layout_plots_real_fields_and_calls_stop() -> None:
    from flapwing_rig.bags.typestore import flapwing_typestore

    store = flapwing_typestore()
    layout = json.loads((SHARE / 'flapwing_bench_layout.json').read_text())
    panels = _walk_layout(layout['layout'])
    assert sorted(panels) == sorted(layout['configById'])
    paths = [
        p['value']
        for key, cfg in layout['configById'].items()
        if key.startswith('Plot!')
        for p in cfg['paths']
    ]
    assert len(paths) >= 10
    for path in paths:
        topic, *fields = path.split('.')
        assert topic.startswith('/flapwing/'), path
        msgtype = GRAPH_TYPES[topic.removeprefix('/flapwing/')]
        for name in fields:  # every field of the path exists in the message definition
            defs = dict(store.fielddefs[msgtype][1])
            assert name in defs, (path, name, sorted(defs))
            _, arg = defs[name]
            msgtype = arg if isinstance(arg, str) else msgtype  # into a nested message
    services = {
        cfg['serviceName']
        for key, cfg in layout['configById'].items()
        if key.startswith('CallService!')
    }
    assert services == {'/flapwing/rig/stop', '/flapwing/rig/tare'}
    stop = layout['configById']['CallService!stop']
    assert 'not an emergency stop' in stop['buttonText']


def test_page_says_stop_is_not_an_emergency_stop_and_exposes_counts() -> None:
    html = (SHARE / 'index.html').read_text()
    assert 'Not an emergency stop' in html
    js = (SHARE / 'bench.js').read_text()
    assert 'window.flapwing = fw' in js
    assert "'foxglove.sdk.v1', 'foxglove.websocket.v1'" in js
