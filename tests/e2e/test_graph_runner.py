"""The graph runner starts executables as `ros2 run` does and stops the graph when one dies."""

from __future__ import annotations

import io
import os
import time
from pathlib import Path

import pytest

from flapwing_rig.graph import GraphError, GraphRunner, ProcessSpec, command_line, load_graph


def _echo(name: str, topic: str, *extra: str, **kw: object) -> ProcessSpec:
    args = (topic, '--type', 'std_msgs/msg/String', *extra)
    return ProcessSpec(name=name, package='flapwing_rig', executable='echo', args=args, **kw)  # type: ignore[arg-type]


def test_command_line_is_ros2_run_shaped(tmp_path: Path) -> None:
    spec = ProcessSpec(
        name='rig',
        package='flapwing_rig',
        executable='echo',
        parameters={'autostart': True, 'limits': [1, 2]},
        params_file='rig.yaml',
    )
    cmd = command_line(spec, '/flapwing', tmp_path)
    assert cmd[0].endswith('/lib/flapwing_rig/echo')
    assert cmd[1:] == [
        '--ros-args', '-r', '__node:=rig', '-r', '__ns:=/flapwing',
        '--params-file', str(tmp_path / 'rig.yaml'),
        '-p', 'autostart:=true', '-p', 'limits:=[1,2]',
    ]  # fmt: skip


def test_missing_executable_is_a_clear_error() -> None:
    spec = ProcessSpec(name='x', package='flapwing_rig', executable='no_such_tool')
    with pytest.raises(GraphError, match='no executable'):
        GraphRunner([spec], log=None).start()


def test_graph_file_rejects_unknown_keys(tmp_path: Path) -> None:
    f = tmp_path / 'g.yaml'
    f.write_text('processes:\n  - {name: a, package: p, executable: e, colour: red}\n')
    with pytest.raises(GraphError, match='colour'):
        load_graph(f)


def test_dead_process_stops_the_graph() -> None:
    log = io.StringIO()
    specs = [
        _echo('owner', '/fw_graph/a', stop_first=True),
        _echo('other', '/fw_graph/b'),
        _echo('dies', '/fw_graph/c', '--timeout', '1'),  # exits 1: nothing is published
    ]
    runner = GraphRunner(specs, log=log)
    runner.start()
    try:
        state = runner.wait(timeout_s=30.0)
    finally:
        codes = runner.stop()
    assert state.startswith('dies exited with status 1'), state
    # The survivors were stopped with SIGINT and exited cleanly (status 0), not killed.
    assert codes == {'owner': 0, 'other': 0, 'dies': 1}
    assert '[dies]  echo: no message on /fw_graph/c' in log.getvalue()  # padded to [owner]


def _nice_of(pid: int) -> int:
    # /proc/PID/stat: field 19 is the nice value (after the parenthesised command name)
    return int(Path(f'/proc/{pid}/stat').read_text().rsplit(')', 1)[1].split()[16])


def test_nice_sets_the_niceness_of_the_process() -> None:
    base = os.getpriority(os.PRIO_PROCESS, 0)
    runner = GraphRunner([_echo('low', '/fw_graph/n', nice=7), _echo('plain', '/fw_graph/p')],
                         log=None)  # fmt: skip
    runner.start()
    try:
        pids = runner.pids()
        # `nice` sets the value before it execs the executable: wait for that moment
        deadline = time.monotonic() + 10.0
        while _nice_of(pids['low']) != base + 7 and time.monotonic() < deadline:
            time.sleep(0.01)
        nice = {name: _nice_of(pid) for name, pid in pids.items()}
    finally:
        runner.stop()
    assert nice == {'low': base + 7, 'plain': base}
