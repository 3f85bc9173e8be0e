"""BagWriter: raw CDR in, rosbag2 bag out; splitting, one metadata.yaml, threads, errors."""

from __future__ import annotations

import os
import re
import threading
from datetime import datetime
from pathlib import Path

import numpy as np
import pytest
from rosbags.highlevel import AnyReader
from rosbags.rosbag2 import Reader
from rosbags.typesys import Stores, get_typestore

from flapwing_rig.bags.errors import BagConfigError, BagError
from flapwing_rig.bags.metadata import load_metadata
from flapwing_rig.bags.qos import make_qos
from flapwing_rig.bags.writer import (
    RECORD_OVERHEAD_BYTES,
    BagWriter,
    BagWriterOptions,
    default_bag_name,
)

TS = get_typestore(Stores.ROS2_JAZZY)
U64 = 'std_msgs/msg/UInt64'
T0 = 1_750_000_000_000_000_000  # [ns] an arbitrary epoch time
STORAGES = ['mcap', 'sqlite3']


def seq_raw(i: int) -> bytes:
    """Serialized std_msgs/UInt64 carrying i (what a raw subscription hands over)."""
    return bytes(TS.serialize_cdr(TS.types[U64](i), U64))


def seq_of(raw: bytes) -> int:
    """The integer a serialized std_msgs/UInt64 carries."""
    value: int = getattr(TS.deserialize_cdr(raw, U64), 'data')  # noqa: B009
    return value


def read_all(bag: Path) -> list[tuple[str, int, bytes]]:
    with AnyReader([bag]) as reader:
        return [(c.topic, t, bytes(d)) for c, t, d in reader.messages()]


@pytest.mark.parametrize('storage', STORAGES)
def test_raw_bytes_round_trip_unchanged(tmp_path: Path, storage: str) -> None:
    bag = tmp_path / 'run'
    qos = make_qos(reliability='best_effort', depth=5)
    sent = [('/a' if i % 3 else '/b', T0 + i * 1_000_000, seq_raw(i)) for i in range(300)]
    with BagWriter(bag, options=BagWriterOptions(storage=storage), typestore=TS) as writer:
        writer.add_topic('/a', U64, qos=[qos])
        writer.add_topic('/b', U64, qos=[qos])
        writer.add_topic('/never', U64)  # declared, no messages: still listed in the metadata
        for topic, t, raw in sent:
            writer.write(topic, t, memoryview(raw))
    assert read_all(bag) == sent
    with Reader(bag) as reader:  # directory mode needs the metadata.yaml we wrote
        conns = {c.topic: c for c in reader.connections}
        assert getattr(conns['/a'].ext, 'offered_qos_profiles', None) == [qos]
        assert conns['/never'].msgcount == 0
        assert conns['/a'].digest == TS.hash_rihs01(U64)
        assert reader.message_count == len(sent)
    assert sorted(p.name for p in bag.iterdir()) == sorted(
        ['metadata.yaml', f'run_0.{"mcap" if storage == "mcap" else "db3"}']
    )


@pytest.mark.parametrize('storage', STORAGES)
def test_split_by_duration_lists_every_file_once(tmp_path: Path, storage: str) -> None:
    bag = tmp_path / 'dur'
    opts = BagWriterOptions(storage=storage, max_bag_duration_s=1.0)
    n, dt = 350, 10_000_000  # 350 messages 10 ms apart: 3.49 s -> files of 100, 100, 100, 50
    with BagWriter(bag, options=opts, typestore=TS) as writer:
        writer.add_topic('/s', U64)
        for i in range(n):
            writer.write('/s', T0 + i * dt, seq_raw(i))
        assert len(writer.file_paths) == 4
    info = load_metadata(bag)
    assert info is not None
    ext = 'mcap' if storage == 'mcap' else 'db3'
    names = [f'dur_{i}.{ext}' for i in range(4)]
    assert info['relative_file_paths'] == names
    assert [f['message_count'] for f in info['files']] == [100, 100, 100, 50]
    assert [f['starting_time']['nanoseconds_since_epoch'] for f in info['files']] == [
        T0 + k * 100 * dt for k in range(4)
    ]
    assert info['message_count'] == n
    assert info['duration']['nanoseconds'] == (n - 1) * dt
    assert sorted(p.name for p in bag.iterdir()) == sorted([*names, 'metadata.yaml'])
    got = read_all(bag)
    assert [t for _, t, _ in got] == [T0 + i * dt for i in range(n)]
    assert [seq_of(d) for _, _, d in got] == list(range(n))


def test_split_by_size_keeps_files_near_the_limit(tmp_path: Path) -> None:
    bag = tmp_path / 'size'
    payload = bytes(
        TS.serialize_cdr(TS.types['std_msgs/msg/String']('x' * 996), 'std_msgs/msg/String')
    )
    per_msg = len(payload) + RECORD_OVERHEAD_BYTES
    limit = 50 * per_msg  # room for exactly 50 messages per file
    opts = BagWriterOptions(max_bag_size=limit)
    with BagWriter(bag, options=opts, typestore=TS) as writer:
        writer.add_topic('/big', 'std_msgs/msg/String')
        for i in range(175):
            writer.write('/big', T0 + i, payload)
    written = writer.close()  # idempotent: returns the same result
    assert [f.message_count for f in written.files] == [50, 50, 50, 25]
    for f in written.files[:-1]:
        size = (bag / f.path).stat().st_size
        # The file adds its header, schema/channel and summary records (a few kB) to the payload.
        assert limit <= size <= limit + 8192, (f.path, size)
    assert len(read_all(bag)) == 175


def test_concurrent_writers_lose_nothing(tmp_path: Path) -> None:
    bag = tmp_path / 'threads'
    opts = BagWriterOptions(flush_interval_s=0.01, max_bag_size=64 * 1024)
    n_threads, n_each = 4, 1500
    with BagWriter(bag, options=opts, typestore=TS) as writer:
        for k in range(n_threads):
            writer.add_topic(f'/t{k}', U64)

        def pump(k: int) -> None:
            for i in range(n_each):
                writer.write(f'/t{k}', T0 + i * 1000 + k, seq_raw(i))

        threads = [threading.Thread(target=pump, args=(k,)) for k in range(n_threads)]
        for th in threads:
            th.start()
        for th in threads:
            th.join()
        assert writer.message_counts == {f'/t{k}': n_each for k in range(n_threads)}
    got: dict[str, list[int]] = {}
    for topic, _, raw in read_all(bag):
        got.setdefault(topic, []).append(seq_of(raw))
    assert {k: sorted(v) for k, v in got.items()} == {
        f'/t{k}': list(range(n_each)) for k in range(n_threads)
    }
    assert len(writer.file_paths) > 1  # the size split happened while threads were writing


def test_default_name_is_time_based(tmp_path: Path) -> None:
    assert default_bag_name(datetime(2025, 1, 31, 14, 5, 9)) == 'rosbag2_2025_01_31-14_05_09'
    with BagWriter(parent=tmp_path, typestore=TS) as writer:
        writer.add_topic('/s', U64)
        writer.write('/s', T0, seq_raw(1))
    assert re.fullmatch(r'rosbag2_\d{4}_\d{2}_\d{2}-\d{2}_\d{2}_\d{2}', writer.path.name)
    assert writer.path.parent == tmp_path
    assert (writer.path / f'{writer.path.name}_0.mcap').is_file()


def test_custom_data_and_flapwing_types_from_default_typestore(tmp_path: Path) -> None:
    bag = tmp_path / 'custom'
    with BagWriter(bag, custom_data={'rig': 'virtual'}) as writer:  # flapwing typestore by default
        writer.add_topic('/p', 'flapwing_msgs/msg/Power')
        writer.set_custom_data('git', 'abc123')
    info = load_metadata(bag)
    assert info is not None
    assert info['custom_data'] == {'rig': 'virtual', 'git': 'abc123'}
    assert (
        info['topics_with_message_count'][0]['topic_metadata']['type'] == 'flapwing_msgs/msg/Power'
    )


def test_misuse_raises_clear_errors(tmp_path: Path) -> None:
    bag = tmp_path / 'x'
    writer = BagWriter(bag, typestore=TS)
    with pytest.raises(BagError, match='not opened'):
        writer.write('/s', T0, seq_raw(0))
    writer.open()
    writer.add_topic('/s', U64)
    writer.add_topic('/s', U64)  # identical: no-op
    with pytest.raises(BagError, match='already added'):
        writer.add_topic('/s', 'std_msgs/msg/Int32')
    with pytest.raises(BagError, match='add_topic first'):
        writer.write('/other', T0, seq_raw(0))
    writer.close()
    with pytest.raises(BagError, match='closed'):
        writer.write('/s', T0, seq_raw(0))
    with pytest.raises(BagError, match='exists already'):
        BagWriter(bag, typestore=TS).open()


@pytest.mark.parametrize(
    ('kwargs', 'match'),
    [
        ({'storage': 'rosbag1'}, 'storage'),
        ({'compression': 'lz4'}, 'compression'),
        ({'storage': 'sqlite3', 'compression': 'zstd'}, 'needs storage mcap'),
        ({'max_bag_size': -1}, 'max_bag_size'),
        ({'max_bag_duration_s': -0.5}, 'max_bag_duration_s'),
        ({'max_bag_duration_s': float('inf')}, 'max_bag_duration_s'),
        ({'flush_interval_s': 0.0}, 'flush_interval_s'),
        ({'flush_interval_s': float('nan')}, 'flush_interval_s'),
    ],
)
def test_invalid_options_are_rejected(kwargs: dict[str, object], match: str) -> None:
    with pytest.raises(BagConfigError, match=match):
        BagWriterOptions(**kwargs)  # type: ignore[arg-type]


def test_zstd_chunk_compression_reads_back(tmp_path: Path) -> None:
    bag = tmp_path / 'z'
    data = [seq_raw(i) for i in range(500)]
    with BagWriter(bag, options=BagWriterOptions(compression='zstd'), typestore=TS) as writer:
        writer.add_topic('/s', U64)
        for i, raw in enumerate(data):
            writer.write('/s', T0 + i, raw)
    assert [d for _, _, d in read_all(bag)] == data


def test_flush_puts_messages_on_disk_before_close(tmp_path: Path) -> None:
    # After flush() the open MCAP file already holds the messages (what recovery relies on).
    from mcap.exceptions import McapError
    from mcap.records import Message
    from mcap.stream_reader import StreamReader

    bag = tmp_path / 'f'
    writer = BagWriter(bag, options=BagWriterOptions(flush_interval_s=3600.0), typestore=TS)
    writer.open()
    writer.add_topic('/s', U64)
    for i in range(20):
        writer.write('/s', T0 + i, seq_raw(i))

    def on_disk() -> int:
        n = 0
        with (bag / 'f_0.mcap').open('rb') as f:
            try:
                for rec in StreamReader(f).records:
                    n += isinstance(rec, Message)
            except McapError:  # an unfinished file ends without footer
                pass
        return n

    assert on_disk() == 0  # still in rosbags' in-memory chunk
    writer.flush()
    assert on_disk() == 20
    writer.abort()
    assert not (bag / 'metadata.yaml').exists()
    np.testing.assert_equal(on_disk(), 20)


def test_pending_sync_reports_errors_and_always_closes() -> None:
    from flapwing_rig.bags.writer import PendingSync

    r, w = os.pipe()
    try:
        pending = PendingSync(fds=[r])  # fsync on a pipe fails with EINVAL
        with pytest.raises(OSError, match='Invalid argument'):
            pending.run()
        with pytest.raises(OSError, match='Bad file descriptor'):
            os.fstat(r)  # closed despite the error: no descriptor leak
        assert pending.fds == []
    finally:
        os.close(w)
