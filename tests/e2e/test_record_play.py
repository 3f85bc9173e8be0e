"""Recorder and player as processes (started the way ``ros2 run`` does).

* SIGINT / SIGTERM: the recorder finalises the bag (metadata.yaml) and every message is in it.
* SIGKILL: ``recover`` rebuilds the bag; every message older than the flush interval (plus a
  stated allowance) is recovered, and nothing after a gap.
* The player republishes every message in order, with the bag's relative timing scaled by
  ``--rate``, and ``--clock`` publishes the bag time on /clock.

The publishers and subscribers are rclpy nodes in the test process.
"""

from __future__ import annotations

import signal
import statistics
import subprocess
import time
from pathlib import Path
from typing import Any

import pytest

from flapwing_rig.bags import BagWriter, make_qos, open_reader
from support import ros2_run, stop

N_SIGNAL = 200
# Recorder flush interval of the SIGKILL test [s].
FLUSH_S = 0.2
# Extra age a message may have and still be lost at a SIGKILL [s]: the writer thread's poll
# (10 ms), the flusher's wake-up plus the flush itself (docs/bags.md allows 0.1 s on a loaded
# 2-core CI machine) and the DDS hop (~1 ms); rounded up.
KILL_ALLOWANCE_S = 0.15


def _frame_seq(raw: Any) -> int:
    """Sequence number in ``header.frame_id``, straight from the CDR bytes.

    Every type used here starts with std_msgs/Header: 4 B CDR header, stamp (8 B), then the
    frame_id string as uint32 length (with NUL) and the characters.
    """
    data = bytes(raw)
    n = int.from_bytes(data[12:16], 'little')
    return int(data[16 : 16 + n - 1])


def _bag_seqs(bag: Path) -> dict[str, list[int]]:
    out: dict[str, list[int]] = {}
    with open_reader(bag) as reader:
        for conn, _, raw in reader.messages():
            out.setdefault(conn.topic, []).append(_frame_seq(raw))
    return out


def _wait_subscribed(pubs: list[Any], proc: subprocess.Popen[str], timeout: float = 30.0) -> None:
    deadline = time.monotonic() + timeout
    while not all(p.get_subscription_count() for p in pubs):
        if proc.poll() is not None or time.monotonic() > deadline:
            out = stop(proc)
            pytest.fail(f'recorder did not subscribe (rc={proc.returncode}):\n{out}')
        time.sleep(0.05)


def _start_recorder(bag: Path, topics: list[str], **params: Any) -> subprocess.Popen[str]:
    values = {'output': str(bag), 'discovery_period_s': 0.05, **params}
    ros_args = ['-p', f'topics:=[{",".join(topics)}]']
    for k, v in values.items():
        ros_args += ['-p', f'{k}:={v}']
    return ros2_run('flapwing_rig', 'recorder', ros_args=ros_args)


@pytest.mark.parametrize(
    ('sig', 'storage'), [(signal.SIGINT, 'mcap'), (signal.SIGTERM, 'sqlite3')]
)
def test_recorder_finalises_on_signal(
    sig: signal.Signals, storage: str, tmp_path: Path, ros_context: Any
) -> None:
    import rclpy
    from flapwing_msgs.msg import WingTwist
    from geometry_msgs.msg import WrenchStamped

    ns = f'/t_sig_{storage}'
    bag = tmp_path / 'bag'
    rec = _start_recorder(bag, [f'{ns}/twist', f'{ns}/wrench'], storage=storage)
    node = rclpy.create_node('sig_pub', context=ros_context)
    try:
        twist = node.create_publisher(WingTwist, f'{ns}/twist', 1000)
        wrench = node.create_publisher(WrenchStamped, f'{ns}/wrench', 1000)
        _wait_subscribed([twist, wrench], rec)
        for i in range(N_SIGNAL):
            t = WingTwist(twist=[0.1 * i, 0.2])
            t.header.frame_id = str(i)
            w = WrenchStamped()
            w.header.frame_id = str(i)
            w.wrench.force.x = float(i)
            twist.publish(t)
            wrench.publish(w)
            time.sleep(0.001)
        # Delivery: wait until the recorder's readers acknowledged every message (reliable QoS),
        # not a fixed time a loaded machine may overrun.
        from rclpy.duration import Duration

        for pub in (twist, wrench):
            assert pub.wait_for_all_acked(Duration(seconds=30.0)), 'recorder did not ack'
        out = stop(rec, sig)
    finally:
        node.destroy_node()
    assert rec.returncode == 0, out
    assert (bag / 'metadata.yaml').is_file(), out
    seqs = _bag_seqs(bag)
    assert seqs == {f'{ns}/twist': list(range(N_SIGNAL)), f'{ns}/wrench': list(range(N_SIGNAL))}
    assert f'{2 * N_SIGNAL} messages' in out  # the summary line
    assert list(bag.glob(f'*{".mcap" if storage == "mcap" else ".db3"}'))


def test_sigkill_then_recover_loses_at_most_the_flush_interval(
    tmp_path: Path, ros_context: Any
) -> None:
    import rclpy
    from flapwing_msgs.msg import WingTwist

    topic = '/t_kill/twist'
    bag = tmp_path / 'killed'
    rec = _start_recorder(bag, [topic], flush_interval_s=FLUSH_S, max_bag_duration_s=0.5)
    node = rclpy.create_node('kill_pub', context=ros_context)
    sent_at: list[float] = []
    try:
        pub = node.create_publisher(WingTwist, topic, 1000)
        _wait_subscribed([pub], rec)
        msg = WingTwist(span_stations=[0.0, 0.1], twist=[0.0, 0.01])
        start = time.monotonic()
        while time.monotonic() - start < 1.3:  # ~1 kHz, over two 0.5 s splits
            msg.header.frame_id = str(len(sent_at))
            pub.publish(msg)
            sent_at.append(time.monotonic())
            time.sleep(0.001)
        t_kill = time.monotonic()
        rec.kill()
        rec.wait(10)
    finally:
        node.destroy_node()
    assert not (bag / 'metadata.yaml').exists()
    fix = ros2_run('flapwing_rig', 'recover', str(bag))
    out, _ = fix.communicate(timeout=60)
    assert fix.returncode == 0, out
    seqs = _bag_seqs(bag)[topic]
    n = len(seqs)
    assert seqs == list(range(n))  # a clean prefix: no gap, nothing invented
    must_have = sum(1 for t in sent_at if t < t_kill - FLUSH_S - KILL_ALLOWANCE_S)
    assert n >= must_have, (n, must_have, len(sent_at))
    assert n <= len(sent_at)


def _centred(values: Any) -> list[float]:
    """Values minus their median."""
    out = list(values)
    center = statistics.median(out)
    return [v - center for v in out]


def _play_bag(path: Path, offsets_ms: list[int]) -> int:
    """WingTwist and WrenchStamped alternating at the given log-time offsets; returns t0 [ns]."""
    from flapwing_msgs.msg import WingTwist
    from geometry_msgs.msg import WrenchStamped
    from rclpy.serialization import serialize_message

    t0 = 1_700_000_000 * 10**9
    with BagWriter(path) as bag:
        bag.add_topic('/t_play/twist', 'flapwing_msgs/msg/WingTwist', qos=[make_qos()])
        bag.add_topic('/t_play/wrench', 'geometry_msgs/msg/WrenchStamped', qos=[make_qos()])
        for i, ms in enumerate(offsets_ms):
            msg: Any = WingTwist(flap_angle=0.5) if i % 2 == 0 else WrenchStamped()
            msg.header.frame_id = str(i)
            name = '/t_play/twist' if i % 2 == 0 else '/t_play/wrench'
            bag.write(name, t0 + ms * 1_000_000, bytes(serialize_message(msg)))
    return t0


def test_player_replays_in_order_with_timing_and_clock(tmp_path: Path, ros_context: Any) -> None:
    import rclpy
    from flapwing_msgs.msg import WingTwist
    from geometry_msgs.msg import WrenchStamped
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.qos import QoSProfile, ReliabilityPolicy
    from rosgraph_msgs.msg import Clock

    gaps = [5, 13, 2, 30, 8, 1, 21]  # irregular intervals [ms]
    offsets = [0]
    while offsets[-1] < 1200:
        offsets.append(offsets[-1] + gaps[len(offsets) % len(gaps)])
    bag = tmp_path / 'play'
    t0 = _play_bag(bag, offsets)
    rate, clock_hz = 2.0, 50.0

    node = rclpy.create_node('play_sub', context=ros_context)
    got: list[tuple[float, int]] = []
    ticks: list[tuple[float, int]] = []

    def on_message(m: Any) -> None:
        got.append((time.monotonic(), int(m.header.frame_id)))

    def on_clock(m: Any) -> None:
        ticks.append((time.monotonic(), m.clock.sec * 10**9 + m.clock.nanosec))

    for cls, name in ((WingTwist, '/t_play/twist'), (WrenchStamped, '/t_play/wrench')):
        node.create_subscription(cls, name, on_message, 1000)
    best_effort = QoSProfile(depth=100, reliability=ReliabilityPolicy.BEST_EFFORT)
    node.create_subscription(Clock, '/clock', on_clock, best_effort)
    executor = SingleThreadedExecutor(context=ros_context)
    executor.add_node(node)
    player = ros2_run(
        'flapwing_rig',
        'player',
        str(bag),
        '--rate',
        str(rate),
        '--clock',
        str(clock_hz),
        '--wait-for-subscribers',
        '20',  # discovery between two processes took from 0.1 s to over 2 s here
        '--delay',
        '0.3',  # the publishers saw the subscriber: let the subscriber see them too
    )
    try:
        deadline = time.monotonic() + 30
        while (player.poll() is None or len(got) < len(offsets)) and time.monotonic() < deadline:
            executor.spin_once(timeout_sec=0.005)
        out = stop(player)
    finally:
        executor.remove_node(node)
        node.destroy_node()
        executor.shutdown()
    assert player.returncode == 0, out
    # Every message, in order per topic. Across the two topics a subscriber's executor may swap
    # two messages published 0.5 ms apart (it takes from its subscriptions in a fixed order).
    assert sorted(seq for _, seq in got) == list(range(len(offsets))), out
    for parity in (0, 1):
        assert [s for _, s in got if s % 2 == parity] == list(range(parity, len(offsets), 2))
    # Relative timing: receive time vs log offset / rate, after removing the constant latency.
    errors = sorted(
        abs(e) for e in _centred(t - got[0][0] - offsets[s] / 1e3 / rate for t, s in got)
    )
    # The player sleeps to absolute deadlines (overshoot < 1 ms when the VM is quiet) and DDS
    # loopback adds < 1 ms, so most messages are within a few ms of their slot. This 2-core VM
    # also stalls whole processes now and then (a bare time.sleep(3 ms) overshoots by up to
    # ~120 ms here): those delay a burst of messages, but the deadlines stay absolute, so no
    # error accumulates. Hence: median 2 ms, 75 % within 5 ms, all within 250 ms.
    assert errors[len(errors) // 2] < 0.002, errors
    assert errors[int(0.75 * len(errors))] < 0.005, errors
    assert errors[-1] < 0.25, errors

    values = [v for _, v in ticks]
    assert values == sorted(values)
    assert values[0] >= t0
    assert values[-1] == t0 + offsets[-1] * 1_000_000  # final tick: the last message's time
    wall_s = offsets[-1] / 1000 / rate
    assert len(ticks) >= 0.6 * clock_hz * wall_s  # best effort on loopback: most ticks arrive
    # The clock advances at `rate` bag seconds per wall second.
    # The clock advances at `rate` bag seconds per wall second (least squares over the ticks,
    # the final one excluded: it is published after the last message, not on the 50 Hz grid).
    fit = statistics.linear_regression([w for w, _ in ticks[:-1]], [v / 1e9 for v in values[:-1]])
    assert fit.slope == pytest.approx(rate, rel=0.1)
