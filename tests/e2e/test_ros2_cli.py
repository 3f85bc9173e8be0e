"""The README's ``ros2`` commands, typed as a user types them, against a running graph.

Each runs through ``source scripts/env.sh`` in a bash subshell; the graph is the rig node on its
in-process virtual device and the simulator. The expected layouts are written from ros2cli's
(Jazzy) source: ros2node/verb/info.py,
ros2topic/verb/{list,info,hz,echo}.py, ros2param/verb/{get,set,describe}.py,
ros2service/verb/call.py, ros2lifecycle/verb/{get,set}.py, rosbag2_py format_bag_metadata.cpp.
"""

from __future__ import annotations

import itertools
import os
import re
import signal
import subprocess
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import pytest

from flapwing_rig.graph import GraphRunner, ProcessSpec

REPO = Path(__file__).resolve().parents[2]
NS = '/fwcli'
# simulator: 5 Hz x 64 samples per cycle (config/simulator.yaml)
SIM_RATE_HZ = 5.0 * 64


def ros2(cmd: str, timeout: float = 60.0) -> subprocess.CompletedProcess[str]:
    """Run ``ros2 CMD`` through scripts/env.sh in a bash subshell."""
    return subprocess.run(
        ['bash', '-c', f'source {REPO}/scripts/env.sh >/dev/null && ros2 {cmd}'],
        capture_output=True,
        text=True,
        timeout=timeout,
        env=os.environ,
        check=False,
    )


def ros2_until(
    cmd: str, ok: Callable[[subprocess.CompletedProcess[str]], bool], tries: int = 4
) -> subprocess.CompletedProcess[str]:
    """Repeat a listing command until ``ok`` (discovery on a loaded machine can miss a node)."""
    for _ in range(tries):
        res = ros2(cmd)
        if ok(res):
            return res
    return res


@pytest.fixture(scope='module')
def graph() -> Iterator[GraphRunner]:
    specs = [
        ProcessSpec(
            name='rig',
            package='flapwing_rig',
            executable='rig',
            parameters={
                'autostart': True,
                'device.backend': 'virtual',
                'watchdog_timeout_s': 0.5,
                'device.virtual.firmware.watchdog_s': 0.5,
            },
            ready='activated',
            stop_first=True,
        ),
        ProcessSpec(
            name='simulator',
            package='flapwing_sim',
            executable='simulator',
            params_file=str(REPO / 'src' / 'flapwing_sim' / 'config' / 'simulator.yaml'),
            parameters={'follow_rig': False},
            ready='simulating at',
        ),
    ]
    runner = GraphRunner(specs, namespace=NS, log=None)
    runner.start()
    try:
        yield runner
    finally:
        runner.stop()


def test_node_list_and_info_layout(graph: GraphRunner) -> None:
    res = ros2_until(
        'node list', lambda r: f'{NS}/simulator' in r.stdout and f'{NS}/rig' in r.stdout
    )
    assert res.returncode == 0
    assert res.stdout.split() == sorted(res.stdout.split())
    assert {f'{NS}/rig', f'{NS}/simulator'} <= set(res.stdout.split())
    info = ros2(f'node info {NS}/rig')
    assert info.returncode == 0, info.stderr
    lines = info.stdout.splitlines()
    assert lines[0] == f'{NS}/rig'
    sections = [ln for ln in lines if ln.startswith('  ') and not ln.startswith('    ')]
    assert sections == [
        '  Subscribers:', '  Publishers:', '  Service Servers:', '  Service Clients:',
        '  Action Servers:', '  Action Clients:',
    ]  # fmt: skip
    assert f'    {NS}/rig/motor_command: flapwing_msgs/msg/MotorCommand' in lines
    assert f'    {NS}/rig/wrench: geometry_msgs/msg/WrenchStamped' in lines
    assert f'    {NS}/rig/tare: std_srvs/srv/Trigger' in lines


def test_topic_list_info_echo_layout(graph: GraphRunner) -> None:
    # The simulator may still be loading its kernels when the first listing runs (twice in
    # fresh-clone suites): list until it is there, up to about a minute.
    res = ros2_until('topic list -t', lambda r: f'{NS}/sim/wrench' in r.stdout, tries=15)
    assert f'{NS}/sim/wrench [geometry_msgs/msg/WrenchStamped]' in res.stdout.splitlines()
    info = ros2(f'topic info {NS}/sim/wrench')
    assert re.fullmatch(
        r'Type: geometry_msgs/msg/WrenchStamped\nPublisher count: 1\nSubscription count: \d+\n',
        info.stdout,
    ), info.stdout
    echo = ros2(f'topic echo {NS}/rig/wrench --once')
    assert echo.returncode == 0, echo.stderr
    assert re.fullmatch(
        r'header:\n  stamp:\n    sec: \d+\n    nanosec: \d+\n  frame_id: \S+\nwrench:\n'
        r'  force:\n    x: \S+\n    y: \S+\n    z: \S+\n  torque:\n    x: \S+\n    y: \S+\n'
        r'    z: \S+\n---\n',
        echo.stdout,
    ), echo.stdout
    csv = ros2(f'topic echo {NS}/sim/wrench --csv --once --field wrench.force')
    assert re.fullmatch(r'[-\d.e]+,[-\d.e]+,[-\d.e]+\n', csv.stdout), csv.stdout


def _last_rate(text: str) -> float:
    rates = re.findall(r'average rate: ([\d.]+)\n\tmin: [\d.]+s max: [\d.]+s std dev: [\d.]+s '
                       r'window: \d+', text)  # fmt: skip
    assert rates, text
    return float(rates[-1])


def test_hz_and_param_set_change_the_published_rate(graph: GraphRunner) -> None:
    # 2 %: the receive-time estimate over a window of >= 1600 samples (20 ms publish batches)
    hz = ros2(f'topic hz {NS}/sim/wrench --window 2000 --duration 7')
    assert _last_rate(hz.stdout) == pytest.approx(SIM_RATE_HZ, rel=0.02)
    try:
        res = ros2(f'param set {NS}/simulator kinematics.frequency 6.0')
        assert res.stdout == 'Set parameter successful\n', res.stdout + res.stderr
        got = ros2(f'param get {NS}/simulator kinematics.frequency')
        assert got.stdout == 'Double value is: 6.0\n'
        hz = ros2(f'topic hz {NS}/sim/wrench --window 2000 --duration 7')
        assert _last_rate(hz.stdout) == pytest.approx(6.0 * 64, rel=0.02)
    finally:
        ros2(f'param set {NS}/simulator kinematics.frequency 5.0')


def test_param_describe_list_dump(graph: GraphRunner) -> None:
    res = ros2(f'param describe {NS}/simulator kinematics.frequency')
    assert res.stdout.splitlines() == [
        'Parameter name: kinematics.frequency',
        '  Type: double',
        '  Description: Flapping frequency f (Table 2: 5 Hz) [Hz] (range 0 .. 200)',
        '  Constraints:',
        '    Min value: 0.0',
        '    Max value: 200.0',
    ], res.stdout
    names = ros2(f'param list {NS}/rig').stdout.split()
    assert 'watchdog_timeout_s' in names
    # every parameter the node declares has a description (use_sim_time etc. are rclpy's own)
    ours = [n for n in names if n not in {'use_sim_time', 'start_type_description_service'}]
    described = ros2(f'param describe {NS}/rig {" ".join(ours)}').stdout
    assert described.count('Parameter name:') == len(ours)
    assert described.count('  Description: ') == len(ours), described
    dump = ros2(f'param dump {NS}/rig')
    assert dump.stdout.startswith(f'{NS}/rig:\n  ros__parameters:\n')


def test_service_call_and_lifecycle_set(graph: GraphRunner) -> None:
    res = ros2(f'service call {NS}/rig/tare std_srvs/srv/Trigger')
    assert res.returncode == 0, res.stderr
    # the layout (the tare itself may time out when the loaded VM starves the rig node)
    assert re.fullmatch(
        r'requester: making request: std_srvs.srv.Trigger_Request\(\)\n\nresponse:\n'
        r"std_srvs.srv.Trigger_Response\(success=(True|False), message='[^\n]*'\)\n\n",
        res.stdout,
    ), res.stdout
    assert f'{NS}/rig' in ros2('lifecycle nodes').stdout.split()
    assert ros2(f'lifecycle get {NS}/rig').stdout == 'active [3]\n'
    # run the motor: STOP arms it, then VOLTAGE set-points re-sent at 10 Hz (watchdog 0.5 s)
    ros2(f"topic pub --once {NS}/rig/motor_command flapwing_msgs/msg/MotorCommand '{{mode: 0}}'")
    pub = subprocess.Popen(
        ['bash', '-c', (f'source {REPO}/scripts/env.sh >/dev/null && exec python -m '
         f"flapwing_rig.cli topic pub -r 10 {NS}/rig/motor_command "
         "flapwing_msgs/msg/MotorCommand '{mode: 1, value: 4.0}'")],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )  # fmt: skip
    try:
        volts = 0.0
        for _ in range(10):
            out = ros2(f'topic echo {NS}/rig/flap_state --field motor_voltage --once').stdout
            volts = float(out.split()[0])
            if volts > 3.0:
                break
        assert volts > 3.0, 'the motor did not start'
        res = ros2(f'lifecycle set {NS}/rig deactivate')
        assert res.stdout == 'Transitioning successful\n', res.stdout + res.stderr
        assert ros2(f'lifecycle get {NS}/rig').stdout == 'inactive [2]\n'
        assert any('deactivated: motor stopped' in ln for ln in graph.output('rig'))
        assert ros2(f'lifecycle set {NS}/rig activate').stdout == 'Transitioning successful\n'
        # back active with the set-points still arriving: disarmed, the motor stays stopped
        out = ros2(f'topic echo {NS}/rig/flap_state --field motor_voltage --once').stdout
        assert abs(float(out.split()[0])) < 0.5
    finally:
        pub.send_signal(signal.SIGINT)
        pub.wait(10)
        ros2(
            f"topic pub --once {NS}/rig/motor_command flapwing_msgs/msg/MotorCommand '{{mode: 0}}'"
        )


@pytest.mark.parametrize(
    ('cmd', 'code', 'pattern'),
    [
        ('node info /fwcli/rg', 1, r"Node not found: '/fwcli/rg' \(closest: /fwcli/rig"),
        (
            'topic echo /fwcli/sim/wrnch',
            1,
            (
                r"'/fwcli/sim/wrnch' is not published \(closest: "
                r'/fwcli/sim/wrench'
            ),
        ),
        (
            'param get /fwcli/simulator kinematics.frequncy',
            1,
            (
                r"Parameter not set: 'kinematics.frequncy' on /fwcli/simulator \(closest: "
                r'kinematics.frequency'
            ),
        ),
        (
            'param set /fwcli/simulator kinematics.frequency abc',
            1,
            r'Setting parameter failed: Wrong parameter type',
        ),
        (
            'service call /fwcli/rig/tar std_srvs/srv/Trigger',
            1,
            r"Service not available: '/fwcli/rig/tar' \(closest: /fwcli/rig/tare",
        ),
        (
            'service call /fwcli/rig/tare std_srvs/srv/Triger',
            1,
            r"'std_srvs/srv/Triger' not found \(closest: std_srvs/srv/Trigger[,)]",
        ),
        (
            'lifecycle set /fwcli/rig deactvate',
            1,
            (
                r"Unknown transition requested: 'deactvate' \(closest: deactivate\); "
                r'available ones are: deactivate \[4\], shutdown \[7\]'
            ),
        ),
        (
            "topic pub --once /fwcli/x flapwing_msgs/msg/MotorCommand '{mode: abc}'",
            1,
            r"Failed to populate field: field 'mode' \(uint8\): cannot take 'abc'",
        ),
        ('topic delay /fwcli/sim/wrench', 2, r"invalid choice: 'delay' \(choose from 'list', "),
        ('interface list', 2, r"invalid choice: 'interface' \(choose from 'bag', "),
    ],
)
def test_bad_input_is_one_line_naming_it(
    graph: GraphRunner, cmd: str, code: int, pattern: str
) -> None:
    res = ros2(cmd)
    assert res.returncode == code, res.stdout + res.stderr
    assert re.search(pattern, res.stderr), res.stderr
    assert 'Traceback' not in res.stderr
    if code == 1:
        assert len(res.stderr.strip().splitlines()) == 1, res.stderr


def test_echo_csv_into_a_pipe_keeps_up_with_the_rig(graph: GraphRunner, tmp_path: Path) -> None:
    # 10 s of 2 kHz samples; every header stamp 0.5 ms after the previous one: none lost
    out = tmp_path / 'wrench.csv'
    cmd = f'topic echo {NS}/rig/wrench --csv | head -n 21000 > {out}'
    res = ros2(cmd, timeout=90)
    assert res.returncode == 0, res.stderr
    stamps = [int(s) * 1_000_000_000 + int(n) for s, n, *_ in
              (ln.split(',') for ln in out.read_text().splitlines())]  # fmt: skip
    assert len(stamps) == 21000
    steps = {b - a for a, b in itertools.pairwise(stamps)}
    # device time mapped onto the ROS clock: 500 us per sample (+- 1 us rounding)
    assert max(steps) <= 501_000, f'gap of {max(steps) / 1e6:.3f} ms: samples lost'
    assert min(steps) > 0


def test_bag_record_info_play_with_clock(graph: GraphRunner, tmp_path: Path) -> None:
    bag = tmp_path / 'bag'
    rec = subprocess.Popen(
        ['bash', '-c', (f'source {REPO}/scripts/env.sh >/dev/null && exec python -m '
         f'flapwing_rig.cli bag record -o {bag} {NS}/sim/wrench {NS}/sim/cycle')],
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )  # fmt: skip
    assert rec.stdout is not None
    deadline = time.monotonic() + 60
    for line in rec.stdout:
        if re.search('recording|Recording', line) or time.monotonic() > deadline:
            break
    time.sleep(5.0)  # the bag's length, not a wait for a condition
    rec.send_signal(signal.SIGINT)
    rec.wait(30)
    info = ros2(f'bag info {bag}')
    assert info.returncode == 0, info.stderr
    lines = info.stdout.splitlines()
    assert lines[1].startswith('Files:             ')
    assert lines[2].startswith('Bag size:          ')
    assert lines[3] == 'Storage id:        mcap'
    count = re.search(
        rf'Topic: {NS}/sim/wrench \| Type: geometry_msgs/msg/WrenchStamped \| Count: (\d+) \| '
        r'Serialization Format: cdr',
        info.stdout,
    )
    assert count is not None, info.stdout
    assert int(count[1]) > SIM_RATE_HZ  # over 1 s of the 5 (subscribing takes a moment)
    # played with --clock, the bag drives a node on use_sim_time: `topic hz` on the ROS clock
    # measures nothing without /clock (its clock stays at 0)
    play = subprocess.Popen(
        ['bash', '-c', (f'source {REPO}/scripts/env.sh >/dev/null && exec python -m '
         f'flapwing_rig.cli bag play {bag} --clock --loop --remap {NS}/sim/wrench:=/fwplay/w '
         f'{NS}/sim/cycle:=/fwplay/c')],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )  # fmt: skip
    try:
        hz = ros2('topic hz /fwplay/w --duration 8 --ros-args -p use_sim_time:=true')
        rates = sorted(float(r) for r in re.findall(r'average rate: ([\d.]+)', hz.stdout))
        assert rates, hz.stdout + hz.stderr
        # 10 %: /clock ticks at 40 Hz, and each loop restarts the window (a backwards jump)
        assert rates[len(rates) // 2] == pytest.approx(SIM_RATE_HZ, rel=0.1), hz.stdout
    finally:
        play.send_signal(signal.SIGINT)
        play.wait(20)


def test_launch_runs_a_launch_file_and_refuses_unsupported_tags(tmp_path: Path) -> None:
    bad = tmp_path / 'bad.launch.yaml'
    bad.write_text('launch:\n  - timer: {period: 1.0, children: []}\n')
    res = ros2(f'launch {bad}')
    assert res.returncode == 1
    assert re.search(r'tag <timer> is not supported', res.stderr), res.stderr
    missing = ros2('launch flapwing_rig rig.launch.yaml prot:=/dev/ttyACM0')
    assert missing.returncode == 1
    assert "argument 'prot' is not declared" in missing.stderr
    proc = subprocess.Popen(
        ['bash', '-c', (f'source {REPO}/scripts/env.sh >/dev/null && exec python -m '
         'flapwing_rig.cli launch flapwing_rig rig.launch.yaml backend:=virtual '
         'namespace:=/fwlaunch')],
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )  # fmt: skip
    assert proc.stdout is not None
    lines = []
    deadline = time.monotonic() + 60
    for line in proc.stdout:
        lines.append(line)
        if 'activated' in line or time.monotonic() > deadline:
            break
    proc.send_signal(signal.SIGINT)
    rest, _ = proc.communicate(timeout=30)
    text = ''.join(lines) + rest
    assert proc.returncode == 0, text
    assert re.search(r'^\[rig\] .*activated', text, re.M), text
    assert 'launch: stopped; exit status rig=0' in text
