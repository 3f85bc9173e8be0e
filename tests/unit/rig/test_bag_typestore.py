"""Typestore helper: flapwing_msgs from .msg files (ament index or fallback), hashes = rosidl's."""

from __future__ import annotations

import json
import shutil
import sys
from pathlib import Path

import pytest
from rosbags.typesys import Stores, get_typestore

from flapwing_rig.bags.errors import MessageDefinitionError
from flapwing_rig.bags.typestore import (
    FLAPWING_MSG_NAMES,
    ensure_type,
    find_msg_dir,
    flapwing_typestore,
    message_definition,
    register_msg_files,
)

REPO = Path(__file__).resolve().parents[3]
SOURCE_MSG_DIR = REPO / 'src' / 'flapwing_msgs' / 'msg'

CUSTOM_MSG = """\
# A test-only message: header, a constant with a comment, a sequence and a fixed array.
uint8 MODE_A=1   # first mode
std_msgs/Header header
float64[] samples      # [N]
int32[3] triple
string label
"""


def _fake_prefix(root: Path, package: str, msg_files: list[Path]) -> Path:
    """An ament prefix with one package, as colcon installs it."""
    (root / 'share' / 'ament_index' / 'resource_index' / 'packages').mkdir(parents=True)
    (root / 'share' / 'ament_index' / 'resource_index' / 'packages' / package).write_text('')
    msg_dir = root / 'share' / package / 'msg'
    msg_dir.mkdir(parents=True)
    for f in msg_files:
        shutil.copy(f, msg_dir / f.name)
    return msg_dir


def test_flapwing_typestore_knows_all_six_messages() -> None:
    ts = flapwing_typestore(SOURCE_MSG_DIR)
    for name in FLAPWING_MSG_NAMES:
        full = f'flapwing_msgs/msg/{name}'
        assert full in ts.types
        fields = dict(ts.fielddefs[full][1])
        assert fields['header'][1] == 'std_msgs/msg/Header', full
    assert 'geometry_msgs/msg/WrenchStamped' in ts.types  # the standard types stay available


def test_find_msg_dir_prefers_the_ament_index(tmp_path: Path, monkeypatch: pytest.MonkeyPatch):
    installed = _fake_prefix(
        tmp_path / 'prefix', 'flapwing_msgs', sorted(SOURCE_MSG_DIR.glob('*.msg'))
    )
    monkeypatch.setenv('AMENT_PREFIX_PATH', str(tmp_path / 'prefix'))
    fallback = tmp_path / 'elsewhere'
    fallback.mkdir()
    (fallback / 'X.msg').write_text('int32 x\n')
    assert find_msg_dir('flapwing_msgs', fallback) == installed
    ts = flapwing_typestore()
    assert 'flapwing_msgs/msg/WingTwist' in ts.types


def test_find_msg_dir_falls_back_when_not_installed(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    (tmp_path / 'empty_prefix').mkdir()
    monkeypatch.setenv('AMENT_PREFIX_PATH', str(tmp_path / 'empty_prefix'))
    fallback = tmp_path / 'given'
    fallback.mkdir()
    (fallback / 'Thing.msg').write_text('int32 x\n')
    assert find_msg_dir('some_pkg', fallback) == fallback
    with pytest.raises(MessageDefinitionError, match='some_pkg'):
        find_msg_dir('some_pkg', tmp_path / 'nothing_here')


def test_custom_msg_registers_and_yields_definition_and_hash(tmp_path: Path) -> None:
    path = tmp_path / 'Probe.msg'
    path.write_text(CUSTOM_MSG)
    ts = get_typestore(Stores.ROS2_JAZZY)
    assert register_msg_files(ts, [path], 'test_msgs') == ['test_msgs/msg/Probe']
    msgdef, rihs01 = message_definition(ts, 'test_msgs/msg/Probe')
    assert msgdef.startswith('uint8 MODE_A=1\nstd_msgs/Header header\n')
    assert 'MSG: std_msgs/Header' in msgdef  # dependencies are embedded for readers without ROS
    assert rihs01.startswith('RIHS01_')
    assert len(rihs01) == len('RIHS01_') + 64
    assert getattr(ts.types['test_msgs/msg/Probe'], 'MODE_A') == 1  # noqa: B009


def test_incomplete_or_conflicting_definitions_raise(tmp_path: Path) -> None:
    (tmp_path / 'Power.msg').write_text('float64 mechanical\n')
    with pytest.raises(MessageDefinitionError, match='WingTwist'):
        flapwing_typestore(tmp_path)
    ts = flapwing_typestore(SOURCE_MSG_DIR)
    with pytest.raises(MessageDefinitionError, match='Power'):
        register_msg_files(ts, [tmp_path / 'Power.msg'], 'flapwing_msgs')
    with pytest.raises(MessageDefinitionError, match='not registered'):
        message_definition(ts, 'nope_msgs/msg/Nope')


def test_ensure_type_loads_installed_definitions_with_dependencies(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    src = tmp_path / 'src'
    src.mkdir()
    (src / 'Inner.msg').write_text('float64 value  # [m]\n')
    (src / 'Outer.msg').write_text('std_msgs/Header header\npkg_b/Inner[] items\n')
    prefix = tmp_path / 'prefix'
    _fake_prefix(prefix, 'pkg_b', [src / 'Inner.msg'])
    msg_dir_a = prefix / 'share' / 'pkg_a' / 'msg'
    msg_dir_a.mkdir(parents=True)
    shutil.copy(src / 'Outer.msg', msg_dir_a / 'Outer.msg')
    (prefix / 'share/ament_index/resource_index/packages/pkg_a').write_text('')
    monkeypatch.setenv('AMENT_PREFIX_PATH', str(prefix))
    ts = get_typestore(Stores.ROS2_JAZZY)
    ensure_type(ts, 'pkg_a/msg/Outer')
    assert {'pkg_a/msg/Outer', 'pkg_b/msg/Inner'} <= set(ts.types)
    assert 'MSG: pkg_b/Inner' in message_definition(ts, 'pkg_a/msg/Outer')[0]
    ensure_type(ts, 'std_msgs/msg/Header')  # known already: nothing to do
    with pytest.raises(MessageDefinitionError, match='pkg_c'):
        ensure_type(ts, 'pkg_c/msg/Missing')


def _rosidl_hash_files() -> list[Path]:
    """Type-description JSON files of rosidl (they carry the RIHS01 hashes rclpy reports)."""
    share = Path(sys.prefix) / 'share'
    files = [share / 'std_msgs/msg/Header.json', share / 'geometry_msgs/msg/WrenchStamped.json']
    files += sorted((REPO / 'install/flapwing_msgs/share/flapwing_msgs/msg').glob('*.json'))
    return [f for f in files if f.exists()]


@pytest.mark.parametrize('json_file', _rosidl_hash_files(), ids=lambda p: p.stem)
def test_rihs01_equals_the_hash_rosidl_generates(json_file: Path) -> None:
    # The writer stores rosbags' hash; it must be the one the ROS graph reports for the type.
    ts = flapwing_typestore(SOURCE_MSG_DIR)
    name = f'{json_file.parent.parent.name}/msg/{json_file.stem}'
    data = json.loads(json_file.read_text())
    expected = next(h['hash_string'] for h in data['type_hashes'] if h['type_name'] == name)
    assert message_definition(ts, name)[1] == expected
