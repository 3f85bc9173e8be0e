"""The recorder node in-process: every field survives, selection, QoS, services, sim time, refusal.

The publishers are rclpy nodes in the same executor as the recorder; messages are rclpy objects
(serialized by rclpy's type support), read back with rosbags from the definitions embedded in
the bag, and compared field by field with what was sent.
"""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from rosbags.highlevel import AnyReader
from rosbags.interfaces import QosReliability

from flapwing_rig.bags.synth import message_differences, random_message
from flapwing_rig.bags.typestore import flapwing_typestore
from flapwing_rig.errors import ConfigError
from support import spin_until

TS = flapwing_typestore()
N_MESSAGES = 150
TWIST = 'flapwing_msgs/msg/WingTwist'
WRENCH = 'geometry_msgs/msg/WrenchStamped'


def _params(**values: Any) -> list[Any]:
    from rclpy.parameter import Parameter

    return [Parameter(k, value=v) for k, v in values.items()]


@pytest.fixture
def make_recorder(ros_context: Any, executor: Any) -> Iterator[Any]:
    """Factory of recorder nodes added to the test's executor; closed at teardown."""
    from flapwing_rig.nodes.recorder import Recorder

    made: list[Any] = []

    def make(node_namespace: str = '', **params: Any) -> Any:
        rec = Recorder(
            context=ros_context,
            namespace=node_namespace or None,
            parameter_overrides=_params(discovery_period_s=0.05, **params),
        )
        made.append(rec)
        executor.add_node(rec)
        return rec

    yield make
    for rec in made:
        rec.close()


def _reliable(depth: int = 1000) -> Any:
    from rclpy.qos import QoSProfile, ReliabilityPolicy

    return QoSProfile(depth=depth, reliability=ReliabilityPolicy.RELIABLE)


def _to_rclpy(msg: object, msgtype: str) -> Any:
    """A rosbags message as the equivalent rclpy message (through CDR)."""
    from rclpy.serialization import deserialize_message

    from flapwing_rig.tools.echo import message_class

    return deserialize_message(bytes(TS.serialize_cdr(msg, msgtype)), message_class(msgtype))


def _read(bag: Path) -> dict[str, list[tuple[int, Any, Any]]]:
    """Topic -> [(log_time_ns, message, connection)] from the bag's own definitions."""
    out: dict[str, list[tuple[int, Any, Any]]] = {}
    with AnyReader([bag]) as reader:
        for conn, t_ns, raw in reader.messages():
            out.setdefault(conn.topic, []).append(
                (t_ns, reader.deserialize(raw, conn.msgtype), conn)
            )
    return out


@pytest.mark.parametrize('storage', ['mcap', 'sqlite3'])
def test_every_field_round_trips(
    storage: str, tmp_path: Path, ros_context: Any, executor: Any, make_recorder: Any
) -> None:
    import rclpy

    from flapwing_rig.tools.echo import message_class

    bag = tmp_path / 'bag'
    # Relative and absolute names, resolved against the recorder's namespace.
    rec = make_recorder(
        '/t_rt', topics=['twist', '/t_rt/wrench'], output=str(bag), storage=storage
    )
    pub_node = rclpy.create_node('rt_pub', namespace='/t_rt', context=ros_context)
    executor.add_node(pub_node)
    pubs = {
        TWIST: pub_node.create_publisher(message_class(TWIST), 'twist', _reliable()),
        WRENCH: pub_node.create_publisher(message_class(WRENCH), 'wrench', _reliable()),
    }
    assert spin_until(executor, lambda: all(p.get_subscription_count() for p in pubs.values()), 10)
    rng = np.random.default_rng(7)
    sent: dict[str, list[object]] = {TWIST: [], WRENCH: []}
    t_before = rec.get_clock().now().nanoseconds
    for _ in range(N_MESSAGES):
        for msgtype, pub in pubs.items():
            msg = random_message(TS, msgtype, rng)
            sent[msgtype].append(msg)
            pub.publish(_to_rclpy(msg, msgtype))
        executor.spin_once(timeout_sec=0)
    assert spin_until(executor, lambda: sum(rec.received.values()) == 2 * N_MESSAGES, 10), (
        rec.received
    )
    t_after = rec.get_clock().now().nanoseconds
    written = rec.close()
    assert written is not None
    assert (bag / 'metadata.yaml').is_file()
    assert written.message_count == 2 * N_MESSAGES

    got = _read(bag)
    for msgtype, topic in ((TWIST, '/t_rt/twist'), (WRENCH, '/t_rt/wrench')):
        rows = got[topic]
        assert len(rows) == N_MESSAGES
        conn = rows[0][2]
        assert conn.msgtype == msgtype
        assert conn.digest == TS.hash_rihs01(msgtype)
        assert [q.reliability for q in conn.ext.offered_qos_profiles] == [QosReliability.RELIABLE]
        times = [t for t, _, _ in rows]
        # Log time = recorder clock at reception: between the first publish and the last take.
        assert times == sorted(times)
        assert t_before <= times[0]
        assert times[-1] <= t_after
        for i, (exp, (_, act, _)) in enumerate(zip(sent[msgtype], rows, strict=True)):
            assert message_differences(exp, act, TS, msgtype) == [], (topic, i)


def test_namespace_selection_exclude_and_offered_qos(
    tmp_path: Path, ros_context: Any, executor: Any, make_recorder: Any
) -> None:
    import rclpy
    from flapwing_msgs.msg import Power
    from rclpy.qos import QoSProfile, ReliabilityPolicy

    node = rclpy.create_node('ns_pub', context=ros_context)
    executor.add_node(node)
    best_effort = QoSProfile(depth=10, reliability=ReliabilityPolicy.BEST_EFFORT)
    names = {
        '/t_ns/a': _reliable(),
        '/t_ns/sub/c': best_effort,
        '/t_ns/b_skip': _reliable(),  # excluded by exclude_regex
        '/t_ns/_hidden': _reliable(),  # hidden: only recorded when listed
        '/t_nsx/d': _reliable(),  # a sibling namespace with the same prefix
    }
    pubs = {n: node.create_publisher(Power, n, q) for n, q in names.items()}
    rec = make_recorder(namespace='/t_ns', exclude_regex='_skip$', output=str(tmp_path / 'b'))
    want = {'/t_ns/a', '/t_ns/sub/c'}
    assert spin_until(executor, lambda: set(rec.recorded_topics) >= want, 10)
    spin_until(executor, lambda: False, 0.5)  # give the excluded ones a chance to appear
    assert set(rec.recorded_topics) == want
    assert all(pubs[n].get_subscription_count() == 0 for n in set(names) - want)
    qos = {n: t.subscription.qos_profile for n, t in rec._topics.items()}
    # rosbag2 rule: reliable only if every publisher is reliable.
    assert qos['/t_ns/a'].reliability == ReliabilityPolicy.RELIABLE
    assert qos['/t_ns/sub/c'].reliability == ReliabilityPolicy.BEST_EFFORT
    assert qos['/t_ns/a'].depth >= 1000


def _trigger(executor: Any, node: Any, name: str) -> Any:
    from std_srvs.srv import Trigger

    client = node.create_client(Trigger, name)
    assert client.wait_for_service(timeout_sec=5.0)
    future = client.call_async(Trigger.Request())
    executor.spin_until_future_complete(future, timeout_sec=5.0)
    assert future.done(), name
    node.destroy_client(client)
    return future.result()


def test_split_pause_resume_services(
    tmp_path: Path, ros_context: Any, executor: Any, make_recorder: Any
) -> None:
    import rclpy
    from flapwing_msgs.msg import Power

    bag = tmp_path / 'svc'
    rec = make_recorder(topics=['/t_svc/power'], output=str(bag))
    node = rclpy.create_node('svc_client', context=ros_context)
    executor.add_node(node)
    pub = node.create_publisher(Power, '/t_svc/power', _reliable())
    assert spin_until(executor, lambda: pub.get_subscription_count() > 0, 10)

    def send(seqs: range) -> None:
        for i in seqs:
            pub.publish(Power(mechanical=float(i)))
        spin_until(executor, lambda: False, 0.3)  # let the recorder take them

    send(range(10))
    assert _trigger(executor, node, '/recorder/split_bagfile').success
    send(range(10, 20))
    assert _trigger(executor, node, '/recorder/pause').success
    assert rec.paused
    send(range(20, 30))  # discarded
    assert _trigger(executor, node, '/recorder/resume').success
    send(range(30, 40))
    written = rec.close()
    assert written is not None
    assert [f.message_count for f in written.files] == [10, 20]
    values = [m.mechanical for _, m, _ in _read(bag)['/t_svc/power']]
    assert values == [float(i) for i in (*range(20), *range(30, 40))]


def test_log_time_follows_sim_time(
    tmp_path: Path, ros_context: Any, executor: Any, make_recorder: Any
) -> None:
    import rclpy
    from flapwing_msgs.msg import Power
    from rclpy.qos import QoSProfile, ReliabilityPolicy
    from rosgraph_msgs.msg import Clock

    bag = tmp_path / 'sim'
    rec = make_recorder(topics=['/t_sim/power'], output=str(bag), use_sim_time=True)
    node = rclpy.create_node('sim_pub', context=ros_context)
    executor.add_node(node)
    clock_pub = node.create_publisher(
        Clock, '/clock', QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE)
    )
    pub = node.create_publisher(Power, '/t_sim/power', _reliable())
    sim_ns = 1234 * 10**9 + 500_000_000
    tick = Clock()
    tick.clock.sec, tick.clock.nanosec = divmod(sim_ns, 10**9)

    def clock_set() -> bool:
        clock_pub.publish(tick)
        return rec.get_clock().now().nanoseconds == sim_ns

    assert spin_until(executor, clock_set, 10)
    assert spin_until(executor, lambda: pub.get_subscription_count() > 0, 10)
    for i in range(5):
        pub.publish(Power(mechanical=float(i)))
    assert spin_until(executor, lambda: rec.received.get('/t_sim/power') == 5, 10)
    rec.close()
    assert [t for t, _, _ in _read(bag)['/t_sim/power']] == [sim_ns] * 5


@pytest.mark.parametrize(
    ('params', 'match'),
    [
        (
            {'topics': ['/a'], 'storage': 'hdf5'},
            r"storage='hdf5' is not one of \['mcap', 'sqlite3'\]",
        ),
        ({'topics': ['/a'], 'max_bag_size': -1}, r'max_bag_size=-1 B must be >= 0'),
        (
            {'topics': ['/a'], 'flush_interval_s': 0.0},
            r'flush_interval_s=0.0 must be in \(0, 3600\]',
        ),
        ({'topics': ['/a'], 'max_bag_duration_s': -2.0}, r'max_bag_duration_s=-2.0 must be >= 0'),
        ({'topics': ['/a'], 'compression': 'lz4'}, r"compression='lz4' is not one of"),
        ({'topics': ['/a'], 'storage': 'sqlite3', 'compression': 'zstd'}, r'needs storage mcap'),
        ({'topics': ['/a'], 'queue_depth': 0}, r'queue_depth.*(1|range)'),
        ({'topics': ['/a'], 'max_cache_size': -5}, r'max_cache_size=-5 B must be >= 0'),
        ({'topics': ['/a'], 'receive_batch_s': 0.2}, r'receive_batch_s.*(range|0\.05)'),
        ({'topics': ['/a'], 'discovery_period_s': 0.0}, r'discovery_period_s.*0\.01'),
        ({'regex': '(unclosed'}, r"regex='\(unclosed' is not a valid Python regular expression"),
        ({'topics': ['/a'], 'exclude_regex': '['}, r'exclude_regex=.* not a valid'),
        ({'topics': ['/ok', 'not a name']}, r"topics\[1\]='not a name' is not a valid topic name"),
        ({'topics': ['/a'], 'namespace': 'bad ns'}, r"namespace='bad ns' is not a valid"),
        ({}, r'nothing to record: set topics .*namespace .*regex'),
        ({'topics': ['/a'], 'storage': 7}, r'invalid recorder parameter.*storage'),
    ],
)
def test_invalid_parameter_refuses_to_start(
    params: dict[str, Any], match: str, ros_context: Any, tmp_path: Path
) -> None:
    from flapwing_rig.nodes.recorder import Recorder

    overrides = _params(output=str(tmp_path / 'never'), **params)
    with pytest.raises(ConfigError, match=match):
        Recorder(context=ros_context, parameter_overrides=overrides)
    assert not (tmp_path / 'never').exists()  # refused before creating anything


def test_existing_output_refuses_to_start(ros_context: Any, tmp_path: Path) -> None:
    from flapwing_rig.nodes.recorder import Recorder

    with pytest.raises(ConfigError, match=r"output='.*' exists already"):
        Recorder(
            context=ros_context, parameter_overrides=_params(topics=['/a'], output=str(tmp_path))
        )


def test_full_queue_drops_are_counted_and_reported(
    tmp_path: Path, ros_context: Any, executor: Any, make_recorder: Any
) -> None:
    import rclpy
    from flapwing_msgs.msg import Power

    from flapwing_sim.ros_common import ERROR, StatusReport

    # A 1-byte queue bound: every message overflows it (the writer thread never sees one).
    rec = make_recorder(topics=['/t_drop/power'], output=str(tmp_path / 'd'), max_cache_size=1)
    node = rclpy.create_node('drop_pub', context=ros_context)
    executor.add_node(node)
    pub = node.create_publisher(Power, '/t_drop/power', _reliable())
    assert spin_until(executor, lambda: pub.get_subscription_count() > 0, 10)
    for i in range(7):
        pub.publish(Power(mechanical=float(i)))
    assert spin_until(executor, lambda: rec.received.get('/t_drop/power') == 7, 10)
    rep = rec._diag_task(StatusReport())
    assert rep.level == ERROR
    assert rep.values['dropped_messages'] == '7'
    assert rep.values['messages_written'] == '0'
    written = rec.close()
    assert written is not None
    assert written.message_count == 0


def test_write_failure_stops_recording(
    tmp_path: Path, ros_context: Any, executor: Any, make_recorder: Any
) -> None:
    import rclpy
    from flapwing_msgs.msg import Power

    from flapwing_rig.bags import BagError

    rec = make_recorder(topics=['/t_fail/power'], output=str(tmp_path / 'f'))

    def broken_write(*args: Any) -> None:
        raise BagError('disk full (simulated)')

    rec.bag.write = broken_write
    node = rclpy.create_node('fail_pub', context=ros_context)
    executor.add_node(node)
    pub = node.create_publisher(Power, '/t_fail/power', _reliable())
    assert spin_until(executor, lambda: pub.get_subscription_count() > 0, 10)
    pub.publish(Power(mechanical=1.0))
    # main() polls `failed` and then finalises: what reached the bag stays readable.
    assert spin_until(executor, lambda: rec.failed is not None, 10)
    assert 'disk full' in str(rec.failed)
    assert rec.close() is not None
    assert (tmp_path / 'f' / 'metadata.yaml').is_file()
