"""ROS-free rosbag2 I/O on rosbags: crash-bounded writer, recovery, summaries.

Reading is :mod:`flapwing_sim.bagio`, the one bag reader of the workspace; its general functions
are re-exported here. See docs/bags.md for the file layout, the crash-loss bound and the tools.
"""

from flapwing_sim.bagio import BagReadError, TopicArrays, open_reader, read_topics

from .errors import BagConfigError, BagError, MessageDefinitionError
from .info import BagSummary, TopicSummary, summarize_bag
from .qos import make_qos
from .recover import RecoveredFile, RecoveryReport, recover_bag
from .typestore import (
    ensure_type,
    find_msg_dir,
    flapwing_typestore,
    message_definition,
    register_msg_files,
)
from .writer import BagWriter, BagWriterOptions, WrittenBag, default_bag_name

__all__ = [
    'BagConfigError',
    'BagError',
    'BagReadError',
    'BagSummary',
    'BagWriter',
    'BagWriterOptions',
    'MessageDefinitionError',
    'RecoveredFile',
    'RecoveryReport',
    'TopicArrays',
    'TopicSummary',
    'WrittenBag',
    'default_bag_name',
    'ensure_type',
    'find_msg_dir',
    'flapwing_typestore',
    'make_qos',
    'message_definition',
    'open_reader',
    'read_topics',
    'recover_bag',
    'register_msg_files',
    'summarize_bag',
]
