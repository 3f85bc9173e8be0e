"""The recorder's parameters: :class:`RecorderConfig` (validated) and their ROS declaration.

Split from :mod:`flapwing_rig.nodes.recorder` (the node), which describes what they do.
"""

from __future__ import annotations

import os
import re
from dataclasses import dataclass, field, fields
from pathlib import Path
from types import SimpleNamespace
from typing import Any

from rclpy.exceptions import ParameterException
from rclpy.node import Node
from rclpy.parameter import Parameter

from flapwing_rig.bags import BagWriterOptions
from flapwing_rig.bags.writer import COMPRESSIONS, DEFAULT_RESERVE_BYTES, STORAGES
from flapwing_rig.errors import ConfigError
from flapwing_sim.ros_common import declare_typed

__all__ = [
    'DEFAULT_MAX_CACHE_SIZE',
    'DEFAULT_QUEUE_DEPTH',
    'DEFAULT_RECEIVE_BATCH_S',
    'RecorderConfig',
    'declare_config',
]

# rosbag2's --max-cache-size default (ros2bag/verb/record.py, Jazzy): 100 MiB.
DEFAULT_MAX_CACHE_SIZE = 100 * 1024 * 1024
# Subscription depth: 4000 messages is 2 s at 2 kHz. 1000 (0.5 s) lost ~0.5 s chunks of rig/wrench
# when the recorder was descheduled beside the whole --mcu demo graph on the 2-core VM.
DEFAULT_QUEUE_DEPTH = 4000
# Pause of the executor thread after each callback [s]: messages then arrive in batches that one
# callback drains, instead of one executor round trip (~100 us of Python) per message
# (benchmarks/README.md, "recorder receive batching").
DEFAULT_RECEIVE_BATCH_S = 0.002


@dataclass(frozen=True)
class RecorderConfig:
    """Recorder parameters, validated (see the module docstring for their meaning).

    Attributes:
        topics: Explicit topic names (relative names resolve against the node namespace).
        namespace: Record every topic under this namespace ('' = none).
        regex: Record every topic matching this Python regex ('' = none).
        exclude_regex: Exclude matches from the namespace/regex selection ('' = none).
        output: Bag directory to create ('' = ``rosbag2_YYYY_MM_DD-HH_MM_SS`` under cwd).
        storage: 'mcap' or 'sqlite3'.
        max_bag_size: Split a file at this size [bytes]; 0 = never.
        max_bag_duration_s: Split a file at this duration of log time [s]; 0 = never.
        flush_interval_s: Forced-flush period [s]; bounds the loss on a crash.
        fsync: Force every flush to the device (covers power loss too).
        compression: 'none' or 'zstd' (mcap only).
        discovery_period_s: Graph polling period for new topics [s].
        queue_depth: KEEP_LAST depth of every subscription [messages].
        max_cache_size: Bound of the queue between executor and writer thread [bytes];
            0 = unbounded.
        receive_batch_s: Pause of the executor thread after each callback [s] (messages are
            taken in batches; their log time is up to a few pauses after their arrival);
            0 = no pause.
        overwrite: Replace an existing ``output`` that holds an old bag (never other files).
        reserve_bytes: Space kept free in the bag's file system and released when a write fails
            (disk full), so the bag can still be finalised [bytes]; 0 = none.
    """

    topics: tuple[str, ...] = ()
    namespace: str = ''
    regex: str = ''
    exclude_regex: str = ''
    output: str = ''
    storage: str = 'mcap'
    max_bag_size: int = 0
    max_bag_duration_s: float = 0.0
    flush_interval_s: float = 1.0
    fsync: bool = True
    compression: str = 'none'
    discovery_period_s: float = 0.2
    queue_depth: int = DEFAULT_QUEUE_DEPTH
    max_cache_size: int = DEFAULT_MAX_CACHE_SIZE
    receive_batch_s: float = DEFAULT_RECEIVE_BATCH_S
    overwrite: bool = False
    reserve_bytes: int = DEFAULT_RESERVE_BYTES
    bag_options: BagWriterOptions = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        # BagWriterOptions validates storage, compression and the split/flush values with
        # messages that name the parameter (same names) and its valid range.
        options = BagWriterOptions(
            storage=self.storage,
            max_bag_size=self.max_bag_size,
            max_bag_duration_s=self.max_bag_duration_s,
            flush_interval_s=self.flush_interval_s,
            fsync=self.fsync,
            compression=self.compression,
            reserve_bytes=self.reserve_bytes,
        )
        object.__setattr__(self, 'bag_options', options)
        for name in ('regex', 'exclude_regex'):
            pattern = getattr(self, name)
            try:
                re.compile(pattern)
            except re.error as err:
                msg = f'{name}={pattern!r} is not a valid Python regular expression: {err}'
                raise ConfigError(msg) from None
        if not 0.01 <= self.discovery_period_s <= 3600.0:
            msg = f'discovery_period_s={self.discovery_period_s} must be in [0.01, 3600] s'
            raise ConfigError(msg)
        if not 1 <= self.queue_depth <= 1_000_000:
            msg = f'queue_depth={self.queue_depth} must be in [1, 1000000] messages'
            raise ConfigError(msg)
        if self.max_cache_size < 0:
            msg = f'max_cache_size={self.max_cache_size} B must be >= 0 (0 = unbounded)'
            raise ConfigError(msg)
        if not 0.0 <= self.receive_batch_s <= 0.05:
            msg = f'receive_batch_s={self.receive_batch_s} must be in [0, 0.05] s (0 = no pause)'
            raise ConfigError(msg)
        for i, name in enumerate(self.topics):
            if not name.strip():
                msg = f'topics[{i}]={name!r} is empty; give topic names like sim/twist'
                raise ConfigError(msg)
        if not (self.topics or self.namespace or self.regex):
            msg = (
                'nothing to record: set topics (a list of names), namespace (record all '
                'topics under it) or regex'
            )
            raise ConfigError(msg)
        if self.output:
            out = Path(self.output)
            if out.exists() and not self.overwrite:
                msg = (
                    f'output={self.output!r} exists already; a bag is always a new directory '
                    '(overwrite:=true replaces an old bag there)'
                )
                raise ConfigError(msg)
            parent = out.absolute().parent
            if not parent.is_dir():
                msg = f'output={self.output!r}: the directory {parent} does not exist'
                raise ConfigError(msg)
            if not os.access(parent, os.W_OK):
                msg = f'output={self.output!r}: the directory {parent} is not writable'
                raise ConfigError(msg)


def declare_config(node: Node) -> RecorderConfig:
    """Declare every recorder parameter (read-only, with description and unit) and read them.

    Raises:
        ConfigError: A value has the wrong type or is out of range; the message names the
            parameter and its valid range.
    """
    # The class defaults (an instance would fail validation: it selects no topic).
    d = SimpleNamespace(**{f.name: f.default for f in fields(RecorderConfig) if f.init})
    try:
        # An empty-list default would be typed BYTE_ARRAY by rclpy: declare the type instead.
        topics = declare_typed(
            node,
            'topics',
            Parameter.Type.STRING_ARRAY,
            'Topics to record (relative to the node namespace or absolute)',
            read_only=True,
        )
        values: dict[str, Any] = {'topics': tuple(topics or ())}
        spec: list[tuple[str, Any, str, dict[str, Any]]] = [
            ('namespace', d.namespace, 'Record all topics under this namespace', {}),
            ('regex', d.regex, 'Record all topics matching this Python regex', {}),
            ('exclude_regex', d.exclude_regex, 'Exclude from the namespace/regex matches', {}),
            ('output', d.output, 'Bag directory to create (empty: time-named under cwd)', {}),
            ('storage', d.storage, 'Storage plugin', {'choices': sorted(STORAGES)}),
            ('max_bag_size', d.max_bag_size, 'Split size, 0 = off', {'unit': 'B', 'min': 0}),
            (
                'max_bag_duration_s',
                d.max_bag_duration_s,
                'Split duration, 0 = off',
                {'unit': 's', 'min': 0.0},
            ),
            (
                'flush_interval_s',
                d.flush_interval_s,
                'Forced flush period (bounds the loss on a crash), > 0',
                {'unit': 's', 'max': 3600.0},
            ),
            ('fsync', d.fsync, 'fsync every flush (power-loss safety)', {}),
            ('compression', d.compression, 'Chunk compression', {'choices': COMPRESSIONS}),
            (
                'discovery_period_s',
                d.discovery_period_s,
                'Graph polling period for new topics',
                {'unit': 's', 'min': 0.01, 'max': 3600.0},
            ),
            (
                'queue_depth',
                d.queue_depth,
                'KEEP_LAST depth of each subscription',
                {'unit': 'messages', 'min': 1, 'max': 1_000_000},
            ),
            (
                'max_cache_size',
                d.max_cache_size,
                'Bound of the queue to the writer thread, 0 = unbounded',
                {'unit': 'B', 'min': 0},
            ),
            (
                'overwrite',
                d.overwrite,
                'Replace an existing output folder that holds an old bag (never other files)',
                {},
            ),
            (
                'reserve_bytes',
                d.reserve_bytes,
                'Disk space kept free and released when the disk fills, to finalise the bag',
                {'unit': 'B', 'min': 0, 'max': 1 << 30},
            ),
            (
                'receive_batch_s',
                d.receive_batch_s,
                (
                    'Pause after each callback so that messages are taken in batches (CPU); '
                    'their log time is then up to a few pauses late, 0 = no pause'
                ),
                {'unit': 's', 'min': 0.0, 'max': 0.05},
            ),
        ]
        for name, default, text, extra in spec:
            values[name] = declare_typed(
                node,
                name,
                default,
                text,
                unit=extra.get('unit', ''),
                min_value=extra.get('min'),
                max_value=extra.get('max'),
                choices=extra.get('choices', ()),
                read_only=True,
            )
    except ParameterException as err:
        msg = f'invalid recorder parameter: {err}'
        raise ConfigError(msg) from None
    return RecorderConfig(**values)
