"""``metadata.yaml`` of a multi-file rosbag2 bag (format version 9, as Jazzy writes it).

rosbags' own Writer always produces one storage file and writes the YAML only for that file; a
split bag needs one YAML listing every file, which this module builds. The layout follows
rosbag2's ``rosbag2_storage/yaml.hpp`` (version 9: offered QoS as a YAML list, RIHS01 hashes,
per-file statistics, ``custom_data``, ``ros_distro``) and is what rosbags' own Writer writes for
a single file, so ``rosbags`` readers and ``ros2 bag`` read it.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from io import StringIO
from typing import TYPE_CHECKING, Any

from rosbags.rosbag2.metadata import dump_qos_v9
from ruamel.yaml import YAML
from ruamel.yaml.error import YAMLError

if TYPE_CHECKING:
    from collections.abc import Mapping, Sequence
    from pathlib import Path

    from rosbags.interfaces import Qos

METADATA_FILE = 'metadata.yaml'
METADATA_VERSION = 9
# rosbags writes this as ros_distro; kept identical so per-file and bag-level metadata agree.
ROS_DISTRO = 'rosbags'
STORAGE_SUFFIX = {'mcap': '.mcap', 'sqlite3': '.db3'}


@dataclass(frozen=True)
class TopicMeta:
    """One topic of a bag.

    Attributes:
        name: Topic name, e.g. ``'/flapwing/sim/twist'``.
        msgtype: Full type name, e.g. ``'flapwing_msgs/msg/WingTwist'``.
        rihs01: RIHS01 type hash (``''`` if unknown).
        qos: Offered QoS profiles (one per publisher seen).
        serialization_format: Always ``'cdr'`` for ROS 2.
    """

    name: str
    msgtype: str
    rihs01: str = ''
    qos: tuple[Qos, ...] = ()
    serialization_format: str = 'cdr'


@dataclass(frozen=True)
class FileMeta:
    """Statistics of one storage file of a bag.

    Attributes:
        path: File name relative to the bag directory, e.g. ``'run_0.mcap'``.
        message_count: Messages in the file.
        start_ns: Smallest message (log) time [ns since epoch]; 0 if empty.
        end_ns: Largest message (log) time [ns since epoch]; 0 if empty.
        topic_counts: Messages per topic name.
    """

    path: str
    message_count: int
    start_ns: int
    end_ns: int
    topic_counts: Mapping[str, int] = field(default_factory=dict)


def build_metadata(
    storage: str,
    topics: Sequence[TopicMeta],
    files: Sequence[FileMeta],
    *,
    compression_format: str = '',
    compression_mode: str = '',
    custom_data: Mapping[str, str] | None = None,
) -> dict[str, object]:
    """Assemble the ``rosbag2_bagfile_information`` mapping for a bag.

    Args:
        storage: ``'mcap'`` or ``'sqlite3'``.
        topics: All topics of the bag (also those without messages).
        files: The storage files in playback order.
        compression_format: ``''`` or ``'zstd'`` (file/message compression only; MCAP chunk
            compression is internal to the storage and recorded as ``''``).
        compression_mode: ``''``, ``'file'`` or ``'message'``.
        custom_data: Free-form string pairs (recorder parameters, provenance).

    Returns:
        The mapping ``{'rosbag2_bagfile_information': {...}}`` ready for YAML dumping.
    """
    nonempty = [f for f in files if f.message_count]
    start = min((f.start_ns for f in nonempty), default=0)
    end = max((f.end_ns for f in nonempty), default=0)
    counts: dict[str, int] = {t.name: 0 for t in topics}
    for f in files:
        for name, n in f.topic_counts.items():
            counts[name] = counts.get(name, 0) + n
    info: dict[str, object] = {
        'version': METADATA_VERSION,
        'storage_identifier': storage,
        'relative_file_paths': [f.path for f in files],
        'duration': {'nanoseconds': max(0, end - start)},
        'starting_time': {'nanoseconds_since_epoch': start},
        'message_count': sum(f.message_count for f in files),
        'topics_with_message_count': [
            {
                'topic_metadata': {
                    'name': t.name,
                    'type': t.msgtype,
                    'serialization_format': t.serialization_format,
                    'offered_qos_profiles': dump_qos_v9(list(t.qos)),
                    'type_description_hash': t.rihs01,
                },
                'message_count': counts.get(t.name, 0),
            }
            for t in topics
        ],
        'compression_format': compression_format,
        'compression_mode': compression_mode,
        'files': [
            {
                'path': f.path,
                'starting_time': {'nanoseconds_since_epoch': f.start_ns},
                'duration': {'nanoseconds': max(0, f.end_ns - f.start_ns)},
                'message_count': f.message_count,
            }
            for f in files
        ],
        'custom_data': dict(custom_data) if custom_data else None,
        'ros_distro': ROS_DISTRO,
    }
    return {'rosbag2_bagfile_information': info}


def load_metadata(bag_dir: Path) -> dict[str, Any] | None:
    """The ``rosbag2_bagfile_information`` mapping of ``bag_dir/metadata.yaml``, or None.

    None means the file is missing or is not a rosbag2 metadata file.
    """
    try:
        loaded = YAML(typ='safe').load((bag_dir / METADATA_FILE).read_text(encoding='utf-8'))
        info = loaded['rosbag2_bagfile_information']
    except (OSError, YAMLError, KeyError, TypeError):
        return None
    return info if isinstance(info, dict) else None


def dump_metadata(metadata: Mapping[str, object]) -> str:
    """Serialise a metadata mapping to YAML text (block style, as rosbag2 writes it)."""
    yaml = YAML(typ='safe')
    yaml.default_flow_style = False
    stream = StringIO()
    yaml.dump(dict(metadata), stream)
    return stream.getvalue()


def write_metadata(bag_dir: Path, metadata: Mapping[str, object], *, fsync: bool = True) -> Path:
    """Write ``bag_dir/metadata.yaml`` atomically (temporary file, then rename).

    Args:
        bag_dir: Bag directory (must exist).
        metadata: Mapping from :func:`build_metadata`.
        fsync: Force the file and the directory entry to disk before returning, so that a
            power loss leaves either no YAML or the complete one.

    Returns:
        Path of the written file.
    """
    target = bag_dir / METADATA_FILE
    tmp = bag_dir / f'.{METADATA_FILE}.tmp'
    with tmp.open('w', encoding='utf-8') as out:
        out.write(dump_metadata(metadata))
        out.flush()
        if fsync:
            os.fsync(out.fileno())
    tmp.replace(target)
    if fsync:
        fsync_dir(bag_dir)
    return target


def fsync_dir(directory: Path) -> None:
    """Force a directory's entries (renames, new files) to disk."""
    fd = os.open(directory, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)
