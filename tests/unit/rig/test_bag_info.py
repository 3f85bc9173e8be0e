"""bag_info: counts, rates, duration and gaps from known synthetic timing; CLI table and JSON."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from rosbags.typesys import Stores, get_typestore

from flapwing_rig.bags.errors import BagConfigError
from flapwing_rig.bags.info import interval_stats, summarize_bag
from flapwing_rig.bags.writer import BagWriter, BagWriterOptions
from flapwing_rig.tools import bag_info
from flapwing_sim.bagio import BagReadError

TS = get_typestore(Stores.ROS2_JAZZY)
U64 = 'std_msgs/msg/UInt64'
T0 = 1_750_000_000_000_000_000
PERIOD = 10_000_000  # [ns] 100 Hz


def fast_times() -> np.ndarray:
    """100 Hz for 2 s with two 5-period gaps (4 samples lost each) and one 2-period gap."""
    t = T0 + PERIOD * np.arange(201)
    drop = list(range(50, 54)) + list(range(120, 124)) + [170]
    return np.delete(t, drop)


def write(bag: Path, storage: str = 'mcap') -> None:
    raw = bytes(TS.serialize_cdr(TS.types[U64](7), U64))
    opts = BagWriterOptions(storage=storage, max_bag_duration_s=0.7)
    with BagWriter(bag, options=opts, typestore=TS, custom_data={'run': 'unit'}) as w:
        w.add_topic('/fast', U64)
        w.add_topic('/slow', 'std_msgs/msg/String')
        w.add_topic('/silent', U64)
        s = bytes(TS.serialize_cdr(TS.types['std_msgs/msg/String']('x'), 'std_msgs/msg/String'))
        events = [(int(t), '/fast', raw) for t in fast_times()]
        events += [(T0 + k * 500_000_000 + 1, '/slow', s) for k in range(5)]  # 2 Hz
        for t, topic, data in sorted(events):  # in time order, as a recorder receives them
            w.write(topic, t, data)


@pytest.mark.parametrize('storage', ['mcap', 'sqlite3'])
def test_summary_matches_the_known_timing(tmp_path: Path, storage: str) -> None:
    bag = tmp_path / 'b'
    write(bag, storage)
    s = summarize_bag(bag)
    assert s.storage == storage
    assert len(s.files) == 3  # 2 s of data split every 0.7 s
    assert s.size_bytes == sum(p.stat().st_size for p in bag.iterdir())
    topics = {t.name: t for t in s.topics}
    fast, slow, silent = topics['/fast'], topics['/slow'], topics['/silent']
    n = len(fast_times())
    assert fast.count == n
    assert fast.msgtype == U64
    assert fast.first_ns == T0
    assert fast.last_ns == T0 + 200 * PERIOD
    # rate = (n - 1) / duration: exact arithmetic on the synthetic times (float rounding only).
    np.testing.assert_allclose(fast.rate_hz, (n - 1) / 2.0, rtol=1e-12)
    np.testing.assert_allclose(fast.median_period_s, 0.01, rtol=1e-12)
    np.testing.assert_allclose(fast.max_gap_s, 0.05, rtol=1e-12)
    assert fast.max_gap_at_ns == T0 + 49 * PERIOD
    assert fast.gaps == 2  # the 2-period gap is below the default 3x factor
    assert summarize_bag(bag, gap_factor=1.5).topics[0].gaps == 3
    np.testing.assert_allclose(slow.rate_hz, 2.0, rtol=1e-12)
    assert (silent.count, silent.rate_hz, silent.max_gap_s) == (0, 0.0, 0.0)
    assert s.message_count == n + 5
    assert s.start_ns == T0
    assert s.end_ns == T0 + 2_000_000_001
    np.testing.assert_allclose(s.duration_s, 2.000000001, rtol=1e-15)
    assert s.custom_data == {'run': 'unit'}
    assert fast.qos == ()  # none offered in this test


def test_interval_stats_edge_cases() -> None:
    assert interval_stats(np.array([], dtype=np.int64), 3.0) == (0.0, 0.0, 0, 0)
    assert interval_stats(np.array([5], dtype=np.int64), 3.0) == (0.0, 0.0, 0, 0)
    med, gap, at, n = interval_stats(np.array([30, 0, 10, 20], dtype=np.int64), 3.0)
    assert (med, gap, at, n) == (1e-8, 1e-8, 0, 0)  # unsorted input is sorted first
    with pytest.raises(BagConfigError, match='gap_factor'):
        summarize_bag(Path('.'), gap_factor=1.0)


def test_cli_table_and_json(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    bag = tmp_path / 'b'
    write(bag)
    assert bag_info.main([str(bag)]) == 0
    table = capsys.readouterr().out
    for expected in ('/fast', 'std_msgs/msg/UInt64', 'Gaps>3x'):
        assert expected in table
    assert bag_info.main([str(bag), '--json', '--topic', '/fast', '--gap-factor', '4']) == 0
    data = json.loads(capsys.readouterr().out)
    assert [t['name'] for t in data['topics']] == ['/fast']
    assert data['topics'][0]['gaps'] == 2
    assert data['start'].startswith('2025-06-15T')
    assert bag_info.main([str(bag), '--gap-factor', '0.5']) == 2
    with pytest.raises(SystemExit) as exc:
        bag_info.main(['--help'])
    assert exc.value.code == 0
    assert 'gap' in capsys.readouterr().out


def test_unreadable_bag_points_to_recover(tmp_path: Path, capsys: pytest.CaptureFixture[str]):
    bag = tmp_path / 'killed'
    write(bag)
    (bag / 'metadata.yaml').unlink()
    with pytest.raises(BagReadError, match='recover'):
        summarize_bag(bag)
    assert bag_info.main([str(bag)]) == 1
    assert 'recover' in capsys.readouterr().err


def test_gaps_use_header_stamps_where_the_type_has_one(tmp_path: Path) -> None:
    # 1 kHz samples published in batches of 10 (one receive time per batch), 3 samples lost:
    # on the header stamps that is 1 gap; on the receive times every batch boundary would be.
    from flapwing_rig.bags.info import has_header, header_stamp_ns

    ws = 'geometry_msgs/msg/WrenchStamped'
    bag = tmp_path / 'stamped'
    period = 1_000_000
    with BagWriter(bag, typestore=TS) as w:
        w.add_topic('/w', ws)
        for k in range(1000):
            if 500 <= k <= 502:
                continue  # the lost samples: a 4-period step
            stamp = T0 + k * period
            msg = TS.types[ws](
                TS.types['std_msgs/msg/Header'](
                    TS.types['builtin_interfaces/msg/Time'](stamp // 10**9, stamp % 10**9), 'x'
                ),
                TS.types['geometry_msgs/msg/Wrench'](
                    TS.types['geometry_msgs/msg/Vector3'](1.0, 0.0, 0.0),
                    TS.types['geometry_msgs/msg/Vector3'](0.0, 0.0, 0.0),
                ),
            )
            data = bytes(TS.serialize_cdr(msg, ws))
            assert header_stamp_ns(data) == stamp
            w.write('/w', T0 + (k // 10) * 10 * period + 7_000_000, data)  # batch arrival
    topic = summarize_bag(bag).topics[0]
    assert topic.gap_clock == 'header'
    assert topic.gaps == 1
    assert topic.max_gap_s == pytest.approx(4e-3)
    assert topic.median_period_s == pytest.approx(1e-3)
    assert topic.max_gap_at_ns == T0 + 499 * period
    assert 'Gap clock' in summarize_bag(bag).format()
    # types without a header (and constants before the fields) keep the receive times
    assert not has_header('uint64 data\n')
    assert has_header('uint8 STOP=0  # a constant\nstd_msgs/Header header\nuint8 mode\n')
