"""A rosbags typestore that knows the flapwing_msgs types, built without ROS.

Writing a bag needs each topic's message definition and RIHS01 type hash; rosbags derives both
from a typestore. The standard types come from rosbags' bundled ``ROS2_JAZZY`` store; the
flapwing_msgs types are parsed from their ``.msg`` files, found (in this order) through the ament
index (``share/flapwing_msgs/msg`` of the installed package), through a directory the caller
gives, or in the source tree next to this package. Reading a bag needs none of this: the bags
embed their definitions and :func:`flapwing_rig.bags.read.open_reader` rebuilds the types from
the bag itself.
"""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING

from rosbags.interfaces import Nodetype
from rosbags.typesys import Stores, TypesysError, get_types_from_msg, get_typestore

from .errors import MessageDefinitionError

if TYPE_CHECKING:
    from collections.abc import Iterable

    from rosbags.interfaces.typing import Typesdict
    from rosbags.typesys.store import Typestore

MSG_PACKAGE = 'flapwing_msgs'
# The message set of the contract in docs/architecture.md ("Messages (flapwing_msgs)").
FLAPWING_MSG_NAMES = (
    'WingTwist',
    'Power',
    'FlapState',
    'CycleMetrics',
    'MotorCommand',
    'ValidationReport',
)
# src/flapwing_rig/flapwing_rig/bags/typestore.py -> src/flapwing_msgs/msg (running from source).
_SOURCE_TREE_MSG_DIR = Path(__file__).resolve().parents[3] / MSG_PACKAGE / 'msg'


def _ament_msg_dir(package: str) -> Path | None:
    """Return ``share/<package>/msg`` of an installed package, or None if not installed."""
    try:
        from ament_index_python.packages import (
            PackageNotFoundError,
            get_package_share_directory,
        )
    except ImportError:  # a machine without the ROS wheels: fall back to the given path
        return None
    try:
        share = Path(get_package_share_directory(package))
    except (PackageNotFoundError, ValueError, OSError):  # OSError: AMENT_PREFIX_PATH unset
        return None
    msg_dir = share / 'msg'
    return msg_dir if any(msg_dir.glob('*.msg')) else None


def find_msg_dir(package: str = MSG_PACKAGE, fallback: Path | str | None = None) -> Path:
    """Locate the directory holding a package's ``.msg`` files.

    Args:
        package: ROS package name whose ``msg/*.msg`` files are wanted.
        fallback: Directory to use when the package is not in the ament index
            (``AMENT_PREFIX_PATH``), e.g. ``src/flapwing_msgs/msg`` of a checkout.

    Returns:
        The first existing candidate that contains at least one ``.msg`` file: the installed
        package's ``share/<package>/msg``, then ``fallback``, then (for ``flapwing_msgs``)
        the source tree next to this package.

    Raises:
        MessageDefinitionError: No candidate directory holds ``.msg`` files.
    """
    tried: list[str] = ['ament index (AMENT_PREFIX_PATH)']
    found = _ament_msg_dir(package)
    if found is not None:
        return found
    candidates: list[Path] = []
    if fallback is not None:
        candidates.append(Path(fallback))
    if package == MSG_PACKAGE:
        candidates.append(_SOURCE_TREE_MSG_DIR)
    for cand in candidates:
        tried.append(str(cand))
        if cand.is_dir() and any(cand.glob('*.msg')):
            return cand
    msg = f'no .msg files of package {package!r} found; tried: {", ".join(tried)}'
    raise MessageDefinitionError(msg)


def register_msg_files(
    typestore: Typestore, msg_files: Iterable[Path | str], package: str
) -> list[str]:
    """Parse ``.msg`` files and register their types in ``typestore``.

    Args:
        typestore: Store to extend (modified in place).
        msg_files: Paths of ``<Name>.msg`` files; the type name is ``<package>/msg/<Name>``.
        package: Package the messages belong to.

    Returns:
        The registered type names, e.g. ``['flapwing_msgs/msg/Power']``.

    Raises:
        MessageDefinitionError: A file cannot be read or parsed, or a type of the same name is
            already registered with a different definition.
    """
    types: Typesdict = {}
    names: list[str] = []
    for path in sorted(Path(p) for p in msg_files):
        name = f'{package}/msg/{path.stem}'
        try:
            types.update(get_types_from_msg(path.read_text(encoding='utf-8'), name))
        except (OSError, TypesysError) as err:
            msg = f'cannot parse message definition {path}: {err}'
            raise MessageDefinitionError(msg) from err
        names.append(name)
    try:
        typestore.register(types)
    except TypesysError as err:
        msg = f'cannot register {names}: {err}'
        raise MessageDefinitionError(msg) from err
    return names


def flapwing_typestore(
    msg_dir: Path | str | None = None,
    *,
    fallback: Path | str | None = None,
    store: Stores = Stores.ROS2_JAZZY,
) -> Typestore:
    """Build a typestore with the standard ROS 2 types plus all flapwing_msgs messages.

    Args:
        msg_dir: Directory of flapwing_msgs ``.msg`` files to use exclusively; None searches
            with :func:`find_msg_dir`.
        fallback: Directory tried when the package is not installed (ignored if ``msg_dir``).
        store: rosbags store of the standard types (Jazzy is what bench PCs run).

    Returns:
        A new typestore; ``typestore.types['flapwing_msgs/msg/WingTwist']`` etc. are classes.

    Raises:
        MessageDefinitionError: The .msg files are not found, are incomplete (one of
            :data:`FLAPWING_MSG_NAMES` missing) or do not parse.
    """
    directory = Path(msg_dir) if msg_dir is not None else find_msg_dir(MSG_PACKAGE, fallback)
    files = sorted(directory.glob('*.msg'))
    missing = sorted(set(FLAPWING_MSG_NAMES) - {p.stem for p in files})
    if missing:
        msg = f'{directory} lacks {MSG_PACKAGE} messages {missing}; expected {FLAPWING_MSG_NAMES}'
        raise MessageDefinitionError(msg)
    typestore = get_typestore(store)
    register_msg_files(typestore, files, MSG_PACKAGE)
    return typestore


def ensure_type(typestore: Typestore, msgtype: str) -> None:
    """Register ``msgtype`` (and the types it uses) from installed ``.msg`` files if unknown.

    For a recorder asked to record a topic whose type is neither a standard Jazzy type nor a
    flapwing_msgs type: the definition is read from ``share/<pkg>/msg/<Name>.msg`` of the
    package found through the ament index, recursively for the types it references.

    Args:
        typestore: Store to extend (modified in place).
        msgtype: Full type name, e.g. ``'my_pkg/msg/Thing'``.

    Raises:
        MessageDefinitionError: A definition is not installed or does not parse.
    """
    pending = [msgtype]
    while pending:
        name = pending.pop()
        if name in typestore.fielddefs:
            continue
        pkg, kind, short = [*name.split('/'), '', ''][:3]
        if kind != 'msg' or not short:
            msg = f'cannot resolve message type {name!r} (expected <package>/msg/<Name>)'
            raise MessageDefinitionError(msg)
        path = find_msg_dir(pkg) / f'{short}.msg'
        try:
            types = get_types_from_msg(path.read_text(encoding='utf-8'), name)
        except (OSError, TypesysError) as err:
            msg = f'cannot load definition of {name!r} from {path}: {err}'
            raise MessageDefinitionError(msg) from err
        missing = [
            ref
            for _, (node, arg) in types[name][1]
            for ref in _referenced(node, arg)
            if ref not in typestore.fielddefs
        ]
        if missing:
            pending += [name, *missing]  # dependencies first, then retry this one
            continue
        typestore.register(types)


def _referenced(node: int, arg: object) -> list[str]:
    """Type names a field definition refers to (empty for base types)."""
    if node == Nodetype.NAME and isinstance(arg, str):
        return [arg]
    if node in {Nodetype.ARRAY, Nodetype.SEQUENCE} and isinstance(arg, tuple):
        (sub_node, sub_arg), _ = arg
        return _referenced(sub_node, sub_arg)
    return []


def message_definition(typestore: Typestore, msgtype: str) -> tuple[str, str]:
    """Return the rosbag2 message definition text and RIHS01 hash of a registered type.

    Args:
        typestore: Store that knows ``msgtype`` and all types it depends on.
        msgtype: Full type name, e.g. ``'geometry_msgs/msg/WrenchStamped'``.

    Returns:
        ``(msgdef, rihs01)``: the concatenated ``ros2msg`` text that rosbag2 embeds in a bag, and
        the ``RIHS01_<sha256>`` type hash (equal to the hash rosidl generates, which is what
        ``rclpy`` reports for a topic).

    Raises:
        MessageDefinitionError: The type (or a dependency) is not registered.
    """
    try:
        msgdef, _ = typestore.generate_msgdef(msgtype, ros_version=2)
        rihs01 = typestore.hash_rihs01(msgtype)
    except (KeyError, TypesysError) as err:
        msg = f'message type {msgtype!r} is not registered in the typestore: {err}'
        raise MessageDefinitionError(msg) from err
    return msgdef, rihs01
