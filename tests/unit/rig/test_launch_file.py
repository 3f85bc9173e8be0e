"""The launch-file reader: the YAML frontend subset, substitutions, and refusals naming the tag."""

from __future__ import annotations

from pathlib import Path

import pytest

from flapwing_rig.graph import command_line, load_graph
from flapwing_rig.launch_file import LaunchError, parse_launch_arguments, read_launch

LAUNCH = Path(__file__).resolve().parents[3] / 'src' / 'flapwing_rig' / 'launch'


def _write(tmp_path: Path, text: str, name: str = 'x.launch.yaml') -> Path:
    path = tmp_path / name
    path.write_text(text)
    return path


def test_launch_arguments_parse() -> None:
    assert parse_launch_arguments(['a:=1', 'b:=x:=y', 'c:=']) == {'a': '1', 'b': 'x:=y', 'c': ''}
    with pytest.raises(LaunchError, match="malformed launch argument 'nope'"):
        parse_launch_arguments(['nope'])


def test_node_attributes_become_the_ros2_run_command_line(tmp_path: Path) -> None:
    f = _write(
        tmp_path,
        """
launch:
  - arg: {name: port, default: /dev/ttyUSB0}
  - let: {name: ns2, value: inner}
  - group:
      children:
        - push_ros_namespace: {namespace: /flapwing}
        - node:
            pkg: flapwing_rig
            exec: rig
            name: rig
            namespace: $(var ns2)
            args: --flag 1
            ros_args: --log-level debug
            respawn: 'true'
            respawn_delay: 2.5
            param:
              - from: $(dirname)/rig.yaml
              - {name: device.port, value: $(var port)}
              - name: limits
                param:
                  - {name: max_voltage_v, value: 6.0}
            remap:
              - {from: rig/wrench, to: wrench}
            env:
              - {name: FOO, value: bar}
  - node: {pkg: flapwing_rig, exec: recorder}
""",
    )
    graph = read_launch(f, {'port': '/dev/ttyACM0'})
    rig, rec = graph.specs
    assert rig.namespace == '/flapwing/inner'
    assert rig.params_files == (str(tmp_path / 'rig.yaml'),)
    assert dict(rig.parameters) == {'device.port': '/dev/ttyACM0', 'limits.max_voltage_v': 6.0}
    assert rig.respawn
    assert rig.respawn_delay == 2.5
    assert dict(rig.env) == {'FOO': 'bar'}
    # supervision of the project's executables comes from the runner's table
    assert rig.stop_first
    assert rig.ready == 'activated'
    cmd = command_line(rig, None, None)
    assert cmd[0].endswith('/lib/flapwing_rig/rig')
    assert cmd[1:] == [
        '--flag', '1', '--ros-args', '-r', '__node:=rig', '-r', '__ns:=/flapwing/inner',
        '--params-file', str(tmp_path / 'rig.yaml'), '-p', 'device.port:=/dev/ttyACM0',
        '-p', 'limits.max_voltage_v:=6.0', '-r', 'rig/wrench:=wrench', '--log-level', 'debug',
    ]  # fmt: skip
    # the group was scoped: the namespace push did not leak out of it
    assert rec.namespace is None
    assert rec.name == 'recorder'
    assert [a.name for a in graph.arguments] == ['port']


def test_conditions_include_and_executable(tmp_path: Path) -> None:
    _write(
        tmp_path,
        """
launch:
  - arg: {name: who, default: inner}
  - executable:
      cmd: $(find-pkg-prefix flapwing_rig)/lib/flapwing_rig/virtual_rig
      name: $(var who)
      args: --link /tmp/l.tty
""",
        'inner.launch.yaml',
    )
    f = _write(
        tmp_path,
        """
launch:
  - arg: {name: mcu, default: 'false'}
  - include:
      file: inner.launch.yaml
      arg: [{name: who, value: device}]
      unless: $(var mcu)
  - node: {pkg: flapwing_rig, exec: rig, if: $(var mcu)}
""",
    )
    plain = read_launch(f).specs
    assert [s.name for s in plain] == ['device']
    dev = plain[0]
    assert not dev.is_node
    assert dev.executable == 'virtual_rig'
    assert dev.package == 'flapwing_rig'
    assert dev.ready is not None
    assert '/tmp/l' in dev.ready
    assert command_line(dev, '/ns', None)[1:] == ['--link', '/tmp/l.tty']
    assert [s.name for s in read_launch(f, {'mcu': 'true'}).specs] == ['rig']


@pytest.mark.parametrize(
    ('body', 'match'),
    [
        ('  - timer: {period: 1.0}\n', 'tag <timer> is not supported'),
        ('  - node: {pkg: a, exec: b, output: screen, sigterm_timeout: 5}\n', "'sigterm_timeout'"),
        ('  - node: {pkg: a, exec: $(eval 1+1)}\n', r"substitution '\$\(eval 1\+1\)'"),
        ('  - node: {pkg: a, exec: $(var nope)}\n', "launch configuration 'nope' does not exist"),
        ('  - arg: {name: need}\n', "required launch argument 'need' was not given"),
        ('  - node: {pkg: a, exec: b, if: maybe}\n', "'if' must be true/false"),
        ('  - node: {exec: b}\n', "<node> needs 'pkg'"),
        (
            '  - node: {pkg: a, exec: b}\n  - node: {pkg: a, exec: b}\n',
            "two processes are named 'b'",
        ),
    ],
)
def test_unsupported_or_bad_input_is_refused_naming_it(
    tmp_path: Path, body: str, match: str
) -> None:
    f = _write(tmp_path, 'launch:\n' + body)
    with pytest.raises(LaunchError, match=match):
        read_launch(f)


def test_undeclared_argument_and_wrong_root(tmp_path: Path) -> None:
    f = _write(tmp_path, 'launch:\n  - arg: {name: a, default: x}\n')
    with pytest.raises(LaunchError, match="argument 'b' is not declared"):
        read_launch(f, {'b': '1'})
    g = _write(tmp_path, 'processes: []\nlaunch: []\n', 'y.launch.yaml')
    with pytest.raises(LaunchError, match="one root key, 'launch'"):
        read_launch(g)


def test_shipped_launch_files_read_with_the_demo_graph() -> None:
    plain = read_launch(LAUNCH / 'bench.launch.yaml')
    assert [s.name for s in plain.specs] == [
        'live', 'virtual_rig', 'rig', 'simulator', 'estimator', 'recorder',
    ]  # fmt: skip
    assert [s.name for s in plain.specs if s.stop_first] == ['rig']
    full = read_launch(
        LAUNCH / 'bench.launch.yaml',
        {'use_mcu': 'true', 'morphing': 'true', 'programme': 'true', 'respawn': 'true'},
    )
    names = [s.name for s in full.specs]
    assert names == [
        'live', 'emulated_mcu', 'rig', 'simulator', 'estimator', 'recorder', 'morphing',
        'programme',
    ]  # fmt: skip
    by = {s.name: s for s in full.specs}
    assert by['programme'].ends_graph
    assert by['simulator'].respawn
    assert not by['rig'].respawn
    assert all(s.namespace == '/flapwing' for s in full.specs if s.is_node)
    rig = read_launch(LAUNCH / 'rig.launch.yaml', {'port': '/dev/ttyACM0'}).specs
    assert [s.name for s in rig] == ['rig']
    assert rig[0].parameters['device.port'] == '/dev/ttyACM0'
    # `bench` reads launch files through load_graph, with their arguments
    ns, specs = load_graph(LAUNCH / 'rig.launch.yaml', {'backend': 'virtual'})
    assert ns is None
    assert specs[0].parameters['device.backend'] == 'virtual'
