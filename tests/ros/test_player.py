"""The player in-process: timing loop, topic filter, start offset, remap, loop, bag QoS."""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

import pytest

from flapwing_rig.bags import BagWriter, make_qos
from flapwing_rig.errors import ConfigError
from support import spin_until

T0 = 1_700_000_000 * 10**9
POWER = 'flapwing_msgs/msg/Power'


def _power_cdr(value: float) -> bytes:
    from flapwing_msgs.msg import Power
    from rclpy.serialization import serialize_message

    return bytes(serialize_message(Power(mechanical=value)))


def _write_bag(
    path: Path, topics: dict[str, list[int]], qos: dict[str, Any] | None = None
) -> None:
    """Power messages whose ``mechanical`` is the log time offset [ms]."""
    with BagWriter(path) as bag:
        for name in topics:
            bag.add_topic(name, POWER, qos=[(qos or {}).get(name, make_qos())])
        events = sorted((ms, name) for name, times in topics.items() for ms in times)
        for ms, name in events:
            bag.write(name, T0 + ms * 1_000_000, _power_cdr(float(ms)))


def test_playback_keeps_relative_timing_and_clock() -> None:
    from flapwing_rig.nodes.player import Playback

    offsets_ms = [0, 10, 15, 40, 41, 90, 200]
    published: list[tuple[float, float]] = []
    clock: list[tuple[float, int]] = []
    rate = 2.0
    pb = Playback(
        lambda: ((('/x', T0 + ms * 1_000_000, bytes([ms % 256]))) for ms in offsets_ms),
        lambda topic, data: published.append((time.monotonic(), data[0])),
        t0_ns=T0,
        rate=rate,
        clock=lambda t: clock.append((time.monotonic(), t)),
        clock_hz=100.0,
    )
    start = time.monotonic()
    pb.run()
    assert [d for _, d in published] == [ms % 256 for ms in offsets_ms]
    late = sorted(
        (t_wall - start) - ms / 1000 / rate
        for (t_wall, _), ms in zip(published, offsets_ms, strict=True)
    )
    # Absolute deadlines: never early; late by the sleep overshoot (< 1 ms on a quiet machine).
    # This VM stalls processes now and then (a bare 3 ms sleep overshot by up to ~120 ms), so
    # only the median is held to 5 ms and every message to 250 ms.
    assert late[0] >= -0.001
    assert late[len(late) // 2] < 0.005, late
    assert late[-1] < 0.25, late
    # 100 Hz over 0.1 s of wall time, plus the final tick at the last message time (fewer
    # ticks if a stall made the loop skip missed ones).
    assert 2 <= len(clock) <= 13
    ticks = [t for _, t in clock]
    assert ticks == sorted(ticks)
    assert ticks[-1] == T0 + offsets_ms[-1] * 1_000_000
    for t_wall, t_bag in clock[:-1]:
        # The published time is the bag time of the wall time of publication (rate 2); the
        # clock call follows the wall-time read directly, so 1 ms covers it.
        assert (t_bag - T0) / 1e9 <= rate * (t_wall - start) + 0.001


def test_playback_stops_promptly() -> None:
    from flapwing_rig.nodes.player import Playback

    pb = Playback(lambda: iter([('/x', T0 + 10**10, b'x')]), lambda *_: None, t0_ns=T0)
    start = time.monotonic()
    pb.stop_event.set()
    pb.run()
    assert time.monotonic() - start < 0.1
    assert pb.published == 0


def test_pause_holds_messages_and_clock_then_continues() -> None:
    """A pause publishes nothing, the clock holds the pause's bag time, timing resumes after."""
    import threading

    from flapwing_rig.nodes.player import Playback

    offsets_ms = [0, 50, 100, 150, 200]
    published: list[tuple[float, int]] = []
    clock: list[tuple[float, int]] = []
    pb = Playback(
        lambda: ((('/x', T0 + ms * 1_000_000, bytes([ms % 256]))) for ms in offsets_ms),
        lambda topic, data: published.append((time.monotonic(), data[0])),
        t0_ns=T0,
        clock=lambda t: clock.append((time.monotonic(), t)),
        clock_hz=100.0,
    )
    thread = threading.Thread(target=pb.run)
    start = time.monotonic()
    thread.start()
    deadline = start + 5.0
    while len(published) < 2 and time.monotonic() < deadline:  # wait on the condition
        time.sleep(0.001)
    pb.pause()
    paused_at = time.monotonic()
    n_paused = len(published)
    hold = 0.3
    time.sleep(hold)
    during = [t for w, t in clock if paused_at + 0.02 < w < paused_at + hold]
    pb.resume()
    resumed_at = time.monotonic()
    thread.join(5.0)
    assert not thread.is_alive()
    assert [d for _, d in published] == [ms % 256 for ms in offsets_ms]  # nothing lost
    # Nothing published while paused (the pause came after the 2nd message, within 50 ms).
    assert all(not (paused_at < w < resumed_at) for w, _ in published)
    assert n_paused in (2, 3)
    # The clock kept ticking (100 Hz) but held the bag time of the pause.
    assert len(during) >= 5, clock
    assert len(set(during)) == 1
    held_s = (during[0] - T0) / 1e9
    assert 0.05 - 0.001 <= held_s <= 0.1 + 0.001
    # After the pause the bag's timing continues: each later message is late by the pause
    # (one clock period and a sleep overshoot of tolerance; the VM stalls now and then).
    for (w, _), ms in zip(published, offsets_ms, strict=True):
        if w > resumed_at:
            assert w - start >= ms / 1000 + (resumed_at - paused_at) - 0.02
    ticks = [t for _, t in clock]
    assert ticks == sorted(ticks)  # never backwards, pause or not


@pytest.mark.parametrize(
    ('kwargs', 'match'),
    [
        ({'rate': 0.0}, r'--rate=0.0 must be in \(0, 1e6\]'),
        ({'rate': float('nan')}, r'--rate=nan'),
        ({'start_offset_s': -1.0}, r'--start-offset=-1.0 must be'),
        ({'delay_s': -0.5}, r'--delay=-0.5'),
        ({'clock_hz': -1.0}, r'--clock=-1.0'),
        ({'qos_depth': 0}, r'--qos-depth=0'),
    ],
)
def test_invalid_options(kwargs: dict[str, Any], match: str) -> None:
    from flapwing_rig.nodes.player import PlayerOptions

    with pytest.raises(ConfigError, match=match):
        PlayerOptions(bag=Path('x'), **kwargs)


def test_parse_remap() -> None:
    from flapwing_rig.nodes.player import parse_remap

    assert parse_remap(['/a:=/b', 'c := d']) == {'/a': '/b', 'c': 'd'}
    with pytest.raises(ConfigError, match='old:=new'):
        parse_remap(['/a=/b'])


def test_filter_offset_remap_loop_and_qos(tmp_path: Path, ros_context: Any, executor: Any) -> None:
    import rclpy
    from flapwing_msgs.msg import Power
    from rclpy.qos import QoSProfile, ReliabilityPolicy

    from flapwing_rig.nodes.player import Player, PlayerOptions

    bag = tmp_path / 'pl'
    times = list(range(0, 200, 10))  # 20 messages, 10 ms apart
    _write_bag(
        bag,
        {'/t_pl/a': times, '/t_pl/b': times, '/t_pl/c': times},
        qos={'/t_pl/b': make_qos(reliability='best_effort')},
    )
    opts = PlayerOptions(
        bag=bag,
        rate=4.0,
        loop=True,
        topics=('/t_pl/a', '/t_pl/b'),
        start_offset_s=0.1,
        remap={'/t_pl/a': '/t_pl/a2'},
        delay_s=0.3,
    )
    sub_node = rclpy.create_node('pl_sub', context=ros_context)
    executor.add_node(sub_node)
    got: dict[str, list[float]] = {'/t_pl/a2': [], '/t_pl/b': [], '/t_pl/c': [], '/t_pl/a': []}

    def collector(values: list[float]) -> Any:
        return lambda m: values.append(m.mechanical)

    qos = QoSProfile(depth=100, reliability=ReliabilityPolicy.BEST_EFFORT)
    for name, values in got.items():
        sub_node.create_subscription(Power, name, collector(values), qos)
    player = Player(opts, context=ros_context)
    executor.add_node(player)
    try:
        pubs = {p.topic_name: p for p in player.publishers}
        # Recorded best effort -> best effort; recorded reliable -> reliable.
        assert pubs['/t_pl/b'].qos_profile.reliability == ReliabilityPolicy.BEST_EFFORT
        assert pubs['/t_pl/a2'].qos_profile.reliability == ReliabilityPolicy.RELIABLE
        assert '/t_pl/c' not in pubs
        player.start()
        one_pass = [float(ms) for ms in times if ms >= 100]
        assert spin_until(executor, lambda: len(got['/t_pl/a2']) >= 2 * len(one_pass), 10)
        player.stop()
        assert player.join(2.0)
    finally:
        executor.remove_node(player)
        player.destroy_node()
    n = len(got['/t_pl/a2'])
    assert got['/t_pl/a2'] == (one_pass * 3)[:n]  # offset applies to every pass of the loop
    assert got['/t_pl/b'][: len(one_pass)] == one_pass
    assert got['/t_pl/c'] == []
    assert got['/t_pl/a'] == []  # remapped away
    assert player.playback.passes >= 2
