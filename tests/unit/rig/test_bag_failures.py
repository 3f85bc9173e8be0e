"""BagWriter when the disk fills, the folder goes away, or the options are bad at start.

The disk is simulated here (a byte budget on the writer's file object); the e2e test
(tests/e2e/test_recorder_disk_full.py) fills a real tmpfs.
"""

from __future__ import annotations

import errno
import shutil
from pathlib import Path

import pytest
from rosbags.highlevel import AnyReader
from rosbags.typesys import Stores, get_typestore

from flapwing_rig.bags import failsafe
from flapwing_rig.bags.errors import BagConfigError, BagError
from flapwing_rig.bags.info import summarize_bag
from flapwing_rig.bags.metadata import load_metadata
from flapwing_rig.bags.recover import recover_bag
from flapwing_rig.bags.writer import MIN_BAG_SIZE, BagWriter, BagWriterOptions

TS = get_typestore(Stores.ROS2_JAZZY)
STR = 'std_msgs/msg/String'
T0 = 1_750_000_000_000_000_000  # [ns]


def payload(i: int) -> bytes:
    return bytes(TS.serialize_cdr(TS.types[STR](f'{i:08d}' + 'x' * 492), STR))


def read_indices(bag: Path) -> list[int]:
    with AnyReader([bag]) as reader:
        return [int(TS.deserialize_cdr(bytes(d), STR).data[:8]) for _, _, d in reader.messages()]


class Disk:
    """A byte budget for the bag files' writes; releasing the reserve adds ``freed`` bytes."""

    def __init__(self, budget: int, freed: int) -> None:
        self.budget = budget
        self.freed = freed


@pytest.fixture
def disk(monkeypatch: pytest.MonkeyPatch) -> Disk:
    d = Disk(budget=1 << 40, freed=0)
    real_write = failsafe.WholeWrites.write
    real_release = failsafe.SpaceReserve.release

    def write(self: failsafe.WholeWrites, data: bytes | bytearray | memoryview) -> int:
        n = len(memoryview(data).cast('B'))
        if n > d.budget:
            part = max(0, d.budget)
            if part:
                real_write(self, memoryview(data).cast('B')[:part])
            d.budget = 0
            raise OSError(errno.ENOSPC, 'No space left on device')
        d.budget -= n
        return real_write(self, data)

    real_truncate = failsafe.WholeWrites.truncate

    def truncate(self: failsafe.WholeWrites, size: int) -> None:
        d.budget += max(0, self.pos - size)  # a real file system gets the blocks back
        real_truncate(self, size)

    def release(self: failsafe.SpaceReserve) -> None:
        if self.path.exists():
            d.budget += d.freed
        real_release(self)

    monkeypatch.setattr(failsafe.WholeWrites, 'write', write)
    monkeypatch.setattr(failsafe.WholeWrites, 'truncate', truncate)
    monkeypatch.setattr(failsafe.SpaceReserve, 'release', release)
    return d


def fill(writer: BagWriter, disk: Disk, after: int) -> int:
    """Write messages (flushing every 20) until a write fails; return how many were accepted."""
    writer.add_topic('/s', STR)
    accepted = 0
    for i in range(100_000):
        if i == after:
            disk.budget = 3000  # the disk fills a few kB from now
        try:
            writer.write('/s', T0 + i * 1_000_000, payload(i))
            accepted += 1
            if i % 20 == 19:
                writer.flush()
        except BagError as err:
            failure = str(err)
            break
    else:
        pytest.fail('the disk never filled')
    assert 'No space left' in failure
    return accepted


def test_disk_full_keeps_every_accepted_message(tmp_path: Path, disk: Disk) -> None:
    disk.freed = 1 << 20  # the reserve frees enough for the pending chunk and the summary
    bag = tmp_path / 'full'
    writer = BagWriter(bag, options=BagWriterOptions(reserve_bytes=65536), typestore=TS).open()
    accepted = fill(writer, disk, after=200)
    # Sticky: the bag does not accept anything after the failure.
    with pytest.raises(BagError, match='No space left'):
        writer.write('/s', T0, payload(0))
    written = writer.close()
    assert 'No space left' in written.failure
    assert written.lost_messages == 0
    assert read_indices(bag) == list(range(accepted))
    assert load_metadata(bag) is not None
    summary = summarize_bag(bag)
    assert summary.message_count == accepted
    assert not (bag / failsafe.RESERVE_FILE).exists()


def test_disk_full_without_room_for_the_summary_seals_the_file(tmp_path: Path, disk: Disk) -> None:
    disk.freed = 200  # enough for a footer, not for the pending chunk
    bag = tmp_path / 'sealed'
    writer = BagWriter(bag, options=BagWriterOptions(reserve_bytes=4096), typestore=TS).open()
    accepted = fill(writer, disk, after=200)
    written = writer.close()
    got = read_indices(bag)
    # What is in the bag is a prefix of what was accepted; the loss is counted, not hidden.
    assert got == list(range(len(got)))
    assert len(got) + written.lost_messages == accepted
    assert len(got) >= 200  # everything flushed before the disk began to fill
    assert written.message_count == len(got)
    assert 'footer without summary' in written.note


def test_deleted_folder_is_noticed_and_the_open_file_kept(tmp_path: Path) -> None:
    bag = tmp_path / 'gone'
    opts = BagWriterOptions(max_bag_duration_s=0.05, flush_interval_s=0.01)
    writer = BagWriter(bag, options=opts, typestore=TS).open()
    writer.add_topic('/s', STR)
    for i in range(100):  # 0.1 s of log time: a split at 50, the second file open
        writer.write('/s', T0 + i * 1_000_000, payload(i))
    writer.flush()
    shutil.rmtree(bag)

    def more() -> None:
        for i in range(100, 200):
            writer.write('/s', T0 + i * 1_000_000, payload(i))
            writer.flush()

    with pytest.raises(BagError, match='deleted while recording'):
        more()
    written = writer.close()
    assert 'deleted' in written.failure
    assert 'gone' in written.note  # the closed first file went with the folder
    got = read_indices(bag)
    assert got == list(range(50, 100))  # the open file, recovered from its descriptor


def test_start_errors_are_clear(tmp_path: Path) -> None:
    with pytest.raises(BagError, match='does not exist'):
        BagWriter(tmp_path / 'no' / 'such' / 'bag').open()
    with pytest.raises(BagConfigError, match=f'below the minimum {MIN_BAG_SIZE}'):
        BagWriterOptions(max_bag_size=1000)
    with pytest.raises(BagConfigError, match='reserve_bytes'):
        BagWriterOptions(reserve_bytes=-1)
    old = tmp_path / 'old'
    with BagWriter(old, typestore=TS) as w:
        w.add_topic('/s', STR)
        w.write('/s', T0, payload(1))
    with pytest.raises(BagError, match=r'exists already.*overwrite'):
        BagWriter(old, typestore=TS).open()
    with BagWriter(old, typestore=TS, overwrite=True) as w:
        w.add_topic('/s', STR)
        w.write('/s', T0, payload(2))
    assert read_indices(old) == [2]
    foreign = tmp_path / 'home'
    foreign.mkdir()
    (foreign / 'thesis.tex').write_text('precious')
    with pytest.raises(BagError, match='not part of a bag'):
        BagWriter(foreign, typestore=TS, overwrite=True).open()
    assert (foreign / 'thesis.tex').read_text() == 'precious'


def test_no_room_for_the_reserve_is_an_error_at_start(tmp_path: Path) -> None:
    with pytest.raises(BagConfigError, match='reserve_bytes'):
        BagWriterOptions(reserve_bytes=1 << 31)
    bag = tmp_path / 'r'
    writer = BagWriter(bag, options=BagWriterOptions(reserve_bytes=8192), typestore=TS).open()
    assert (bag / failsafe.RESERVE_FILE).stat().st_size == 8192
    writer.close()
    assert not (bag / failsafe.RESERVE_FILE).exists()


def test_recover_a_copy_of_a_bag_whose_close_failed(tmp_path: Path) -> None:
    """What the recorder left before this fix: no metadata.yaml and an empty staging folder."""
    bag = tmp_path / 'failed'
    writer = BagWriter(bag, options=BagWriterOptions(flush_interval_s=0.01), typestore=TS).open()
    writer.add_topic('/s', STR)
    for i in range(300):
        writer.write('/s', T0 + i * 1_000_000, payload(i))
    writer.flush()
    writer.abort()
    (bag / 'failed_0').mkdir()  # SegmentWriter.close made it, then rosbags' close failed
    (bag / 'failed_0' / 'metadata.yaml').write_text('')
    copy = tmp_path / 'copy'
    shutil.copytree(bag, copy)
    report = recover_bag(copy)
    assert report.message_count == 300
    assert read_indices(copy) == list(range(300))
