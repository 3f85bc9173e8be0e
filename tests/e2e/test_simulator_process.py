"""The simulator as a process started the way ``ros2 run`` does, read by another process."""

from __future__ import annotations

import json
import signal
import subprocess

from ament_index_python.packages import get_package_share_directory

from support import ros2_run, stop


def test_cycle_metrics_cross_processes_and_sigint_exits_cleanly() -> None:
    config = f'{get_package_share_directory("flapwing_sim")}/config/simulator.yaml'
    sim = ros2_run(
        'flapwing_sim',
        'simulator',
        ros_args=['-r', '__ns:=/ns', '--params-file', config, '-p', 'kinematics.frequency:=10.0'],
    )
    try:
        echo = ros2_run(
            'flapwing_rig', 'echo', '/ns/sim/cycle', '--count', '2', '--json', '--timeout', '20'
        )
        try:
            out, _ = echo.communicate(timeout=25.0)
        except subprocess.TimeoutExpired:
            out = stop(echo)
        assert echo.returncode == 0, out
        cycles = [json.loads(line) for line in out.splitlines() if line.startswith('{')]
        assert len(cycles) == 2
        first, second = cycles
        assert second['cycle_index'] == first['cycle_index'] + 1
        assert first['frequency'] == 10.0
        assert first['header']['frame_id'] == 'base_link'
        # One cycle apart on the stamps: 0.1 s at 10 Hz (1 ns rounding of each stamp).
        dt = (second['header']['stamp']['sec'] - first['header']['stamp']['sec']) * 10**9 + (
            second['header']['stamp']['nanosec'] - first['header']['stamp']['nanosec']
        )
        assert abs(dt - 100_000_000) <= 2
        assert sim.poll() is None, 'simulator exited early'
    finally:
        log = stop(sim, signal.SIGINT, timeout=10.0)
    assert sim.returncode == 0, log
    assert 'simulating at f = 10 Hz' in log


def test_invalid_parameter_refuses_to_start() -> None:
    sim = ros2_run('flapwing_sim', 'simulator', ros_args=['-p', 'samples_per_cycle:=2'])
    try:
        out, _ = sim.communicate(timeout=20.0)
    finally:
        stop(sim)
    assert sim.returncode == 2
    assert 'samples_per_cycle' in out
    assert '[8, 4096]' in out


def test_sigterm_shuts_down_cleanly() -> None:
    sim = ros2_run('flapwing_sim', 'simulator', ros_args=['-r', '__ns:=/term'])
    try:
        echo = ros2_run(
            'flapwing_rig', 'echo', '/term/sim/power', '--count', '1', '--json', '--timeout', '20'
        )
        try:
            echo.communicate(timeout=25.0)
        except subprocess.TimeoutExpired:
            stop(echo)
        assert echo.returncode == 0  # the node is up and publishing
    finally:
        log = stop(sim, signal.SIGTERM, timeout=10.0)
    assert sim.returncode == 0, log
