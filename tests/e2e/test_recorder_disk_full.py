"""The recorder when its disk fills or its folder goes away, beside a running rig and simulator.

A 2 MiB tmpfs mounted by the test (the tests run as root; unmounted in teardown) holds the bag.
The recorder must stop recording with an ERROR log and a /diagnostics ERROR naming the path,
leave a bag that ``summarize_bag`` reads with every message it wrote before the failure, and
stay up; the rig (virtual device, motor running) and the simulator keep publishing. The same
for a bag folder deleted while recording. Bad input at start: a clear error and exit status 2.
"""

from __future__ import annotations

import os
import re
import shutil
import subprocess
import threading
import time
import uuid
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

from flapwing_rig.bags import summarize_bag
from support import REPO, ros2_run, stop

RIG_YAML = REPO / 'src' / 'flapwing_rig' / 'config' / 'rig.yaml'
SIM_YAML = REPO / 'src' / 'flapwing_sim' / 'config' / 'simulator.yaml'
REC_YAML = REPO / 'src' / 'flapwing_rig' / 'config' / 'recorder.yaml'
TMPFS_SIZE = '2m'  # fills in about 20 s at the graph's rates
# The reserve must fit beside the data on the small disk (a quarter of it), and hold more than
# one chunk (a flush every 0.2 s: tens of kB).
RESERVE_B = 512 * 1024
MOTOR_V = 4.0  # [V]


def _mount_tmpfs(path: Path, *options: str) -> None:
    path.mkdir(parents=True, exist_ok=True)
    opts = ','.join((f'size={TMPFS_SIZE}', *options))
    subprocess.run(['mount', '-t', 'tmpfs', '-o', opts, 'tmpfs', str(path)], check=True)


def _umount(path: Path) -> None:
    subprocess.run(['umount', '-l', str(path)], check=False)


@pytest.fixture
def tmpfs(tmp_path: Path) -> Iterator[Path]:
    assert os.geteuid() == 0, 'this test mounts a tmpfs: the test suite runs as root'
    mnt = tmp_path / 'small_disk'
    _mount_tmpfs(mnt)
    try:
        yield mnt
    finally:
        _umount(mnt)


class Watcher:
    """rclpy subscriptions in a thread: the recorder's /diagnostics status, rig and sim streams."""

    def __init__(self, ctx: Any, ns: str) -> None:
        import rclpy
        from diagnostic_msgs.msg import DiagnosticArray
        from flapwing_msgs.msg import FlapState, MotorCommand
        from geometry_msgs.msg import WrenchStamped
        from rclpy.executors import SingleThreadedExecutor

        from flapwing_sim.ros_common import cycle_qos, sample_qos

        self.node = rclpy.create_node('disk_full_watcher', namespace=ns, context=ctx)
        self.executor = SingleThreadedExecutor(context=ctx)
        self.executor.add_node(self.node)
        self.lock = threading.Lock()
        self.diag: list[tuple[int, str, dict[str, str]]] = []
        self.sim: list[float] = []  # arrival [monotonic s]
        self.flap: list[tuple[float, float]] = []  # (arrival, motor voltage)
        rec_name = f'{ns}/recorder: bag'

        def on_diag(msg: Any) -> None:
            with self.lock:
                self.diag.extend(
                    (st.level[0], st.message, {kv.key: kv.value for kv in st.values})
                    for st in msg.status
                    if st.name == rec_name
                )

        def on_sim(_msg: Any) -> None:
            with self.lock:
                self.sim.append(time.monotonic())

        def on_flap(msg: Any) -> None:
            with self.lock:
                self.flap.append((time.monotonic(), msg.motor_voltage))

        self.node.create_subscription(DiagnosticArray, '/diagnostics', on_diag, 50)
        self.node.create_subscription(WrenchStamped, 'sim/wrench', on_sim, sample_qos(4000))
        self.node.create_subscription(FlapState, 'rig/flap_state', on_flap, sample_qos(50))
        self.cmd = self.node.create_publisher(MotorCommand, 'rig/motor_command', cycle_qos())
        # The rig comes up disarmed: a STOP arms it, then the set-point (re-sent at 10 Hz).
        self._stop_cmd = MotorCommand(mode=MotorCommand.STOP)
        self._cmd = MotorCommand(mode=MotorCommand.VOLTAGE, value=MOTOR_V, ramp_rate=20.0)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._spin, daemon=True)
        self._thread.start()

    def _spin(self) -> None:
        next_cmd = 0.0
        while not self._stop.is_set():
            if time.monotonic() >= next_cmd:
                # STOP until 1.5 s after the rig's first flap state: a STOP sent before the
                # node is active (or before its subscription matched ours) does not arm it, and
                # a rig that took over 3 s to start would otherwise never see one.
                with self.lock:
                    first = self.flap[0][0] if self.flap else None
                early = first is None or time.monotonic() - first < 1.5
                self.cmd.publish(self._stop_cmd if early else self._cmd)
                next_cmd = time.monotonic() + 0.1
            self.executor.spin_once(timeout_sec=0.01)

    def sim_count(self, since: float) -> int:
        with self.lock:
            return sum(1 for t in self.sim if t > since)

    def voltages(self, since: float) -> list[float]:
        with self.lock:
            return [v for t, v in self.flap if t > since]

    def last_diag(self) -> tuple[int, str, dict[str, str]] | None:
        with self.lock:
            return self.diag[-1] if self.diag else None

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=5.0)
        self.executor.remove_node(self.node)
        self.node.destroy_node()
        self.executor.shutdown(timeout_sec=1.0)


def wait(predicate: Any, timeout: float) -> bool:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if predicate():
            return True
        time.sleep(0.05)
    return bool(predicate())


class Graph:
    """rig (virtual device) + simulator (640 Hz) + recorder, each its own process."""

    def __init__(self, tmp: Path, bag: Path, **rec_params: Any) -> None:
        self.ns = f'/disk_e2e_{uuid.uuid4().hex[:6]}'
        self.logs = {n: tmp / f'{n}.log' for n in ('rig', 'simulator', 'recorder')}
        common = ['-r', f'__ns:={self.ns}']
        rig = (
            'autostart:=true',
            'device.backend:=virtual',
            'watchdog_timeout_s:=5.0',
            'device.virtual.firmware.watchdog_s:=3.0',
            'ack_timeout_s:=5.0',
            'link_timeout_s:=3.0',
            'publish_decimation:=4',
        )
        sim = ('kinematics.frequency:=10.0', 'samples_per_cycle:=64')
        rec = {
            'output': str(bag),
            'namespace': self.ns,
            'discovery_period_s': 0.2,
            'flush_interval_s': 0.2,
            'reserve_bytes': RESERVE_B,
            **rec_params,
        }
        rec_args = [a for k, v in rec.items() for a in ('-p', f'{k}:={v}')]
        self.procs: dict[str, subprocess.Popen[str]] = {}
        for name, pkg, yaml, params in (
            ('rig', 'flapwing_rig', RIG_YAML, [a for p in rig for a in ('-p', p)]),
            ('simulator', 'flapwing_sim', SIM_YAML, [a for p in sim for a in ('-p', p)]),
            ('recorder', 'flapwing_rig', REC_YAML, rec_args),
        ):
            self.procs[name] = ros2_run(
                pkg,
                name,
                ros_args=[*common, '--params-file', str(yaml), *params],
                stdout=self.logs[name].open('w'),
            )

    def log(self, name: str) -> str:
        return self.logs[name].read_text()

    def close(self) -> dict[str, int | None]:
        for proc in self.procs.values():
            stop(proc, timeout=15.0)
        return {n: p.returncode for n, p in self.procs.items()}


def _run_until_failure(graph: Graph, watcher: Watcher, bag: Path, timeout: float) -> float:
    """Wait for the recorder to record, then for its failure; return when it was seen."""
    assert wait(lambda: 'recording /' in graph.log('recorder'), 60.0), graph.log('recorder')
    motor_on = lambda: any(v > 0.8 * MOTOR_V for v in watcher.voltages(0.0))  # noqa: E731
    assert wait(motor_on, 60.0), graph.log('rig')
    assert wait(lambda: 'recording stopped' in graph.log('recorder'), timeout), (
        graph.log('recorder'),
        shutil.disk_usage(bag.parent) if bag.parent.exists() else None,
    )
    return time.monotonic()


def _check_graph_alive(graph: Graph, watcher: Watcher, since: float) -> None:
    # The others keep running: the simulator publishes, the rig keeps its motor at MOTOR_V.
    assert wait(lambda: watcher.sim_count(since) > 300, 20.0), graph.log('simulator')
    volts = watcher.voltages(since)
    assert volts, graph.log('rig')
    assert min(volts[-5:]) > 0.8 * MOTOR_V, (volts[-10:], graph.log('rig'))
    for name in ('rig', 'simulator', 'recorder'):
        assert graph.procs[name].poll() is None, (name, graph.log(name))


def _check_diag(watcher: Watcher, bag: Path) -> dict[str, str]:
    def finalised() -> bool:
        last = watcher.last_diag()
        return last is not None and last[2].get('after_failure', '').startswith('finalised')

    assert wait(finalised, 20.0), watcher.last_diag()
    last = watcher.last_diag()
    assert last is not None
    level, message, values = last
    assert level == 2, last  # ERROR
    assert str(bag) in message, message
    return values


def test_disk_full_stops_recording_and_leaves_a_readable_bag(
    tmpfs: Path, tmp_path: Path, ros_context: Any
) -> None:
    bag = tmpfs / 'bag'
    graph = Graph(tmp_path, bag)
    watcher = Watcher(ros_context, graph.ns)
    try:
        seen = _run_until_failure(graph, watcher, bag, 90.0)
        log = graph.log('recorder')
        assert re.search(r'\[ERROR\].*writing the bag .* failed, recording stopped', log), log
        assert 'No space left on device' in log, log
        values = _check_diag(watcher, bag)
        _check_graph_alive(graph, watcher, seen)
        written = int(values['messages_written'])
    finally:
        watcher.close()
        codes = graph.close()
    assert codes['recorder'] == 1, graph.log('recorder')  # stopped after a failure
    summary = summarize_bag(bag)
    # Every message the recorder handed to the bag before the failure is in it.
    assert summary.message_count == written, (summary.message_count, written, values)
    assert written > 1000
    assert (bag / 'metadata.yaml').is_file()
    # The recorder's summary says what became of the bag.
    assert 'finalised:' in graph.log('recorder')


def test_deleted_bag_folder_stops_recording_and_keeps_the_open_file(
    tmp_path: Path, ros_context: Any
) -> None:
    bag = tmp_path / 'doomed'
    graph = Graph(tmp_path, bag)
    watcher = Watcher(ros_context, graph.ns)
    try:
        assert wait(lambda: 'recording /' in graph.log('recorder'), 60.0), graph.log('recorder')
        assert wait(lambda: watcher.sim_count(0.0) > 640, 60.0), graph.log('simulator')
        shutil.rmtree(bag)
        seen = _run_until_failure(graph, watcher, bag, 30.0)
        assert 'was deleted while recording' in graph.log('recorder')
        _check_diag(watcher, bag)
        _check_graph_alive(graph, watcher, seen)
    finally:
        watcher.close()
        graph.close()
    summary = summarize_bag(bag)  # recreated from the open file's descriptor
    assert summary.message_count > 0


@pytest.mark.parametrize(
    ('case', 'match'),
    [
        ('missing_parent', r'output=.*does not exist'),
        ('read_only', r'output=.* is not writable'),
        ('small_split', r'max_bag_size=1000 B is below the minimum 16384 B'),
        ('exists', r'exists already.*overwrite:=true'),
    ],
)
def test_bad_output_refuses_to_start(tmp_path: Path, case: str, match: str) -> None:
    params = {'namespace': '/nothing_here', 'discovery_period_s': 0.2}
    if case == 'missing_parent':
        params['output'] = str(tmp_path / 'no' / 'such' / 'bag')
    elif case == 'read_only':
        ro = tmp_path / 'ro'
        _mount_tmpfs(ro, 'ro')
        params['output'] = str(ro / 'bag')
    elif case == 'small_split':
        params['output'] = str(tmp_path / 'bag')
        params['max_bag_size'] = 1000
    else:
        (tmp_path / 'bag').mkdir()
        params['output'] = str(tmp_path / 'bag')
    args = [a for k, v in params.items() for a in ('-p', f'{k}:={v}')]
    try:
        proc = ros2_run('flapwing_rig', 'recorder', ros_args=args)
        out, _ = proc.communicate(timeout=60.0)
    finally:
        if case == 'read_only':
            _umount(tmp_path / 'ro')
    assert proc.returncode == 2, out
    assert re.search(match, out), out


def test_overwrite_replaces_an_old_bag(tmp_path: Path) -> None:
    bag = tmp_path / 'bag'
    (bag).mkdir()
    (bag / 'metadata.yaml').write_text('old')
    args = ['-p', f'output:={bag}', '-p', 'namespace:=/nothing_here', '-p', 'overwrite:=true']
    proc = ros2_run('flapwing_rig', 'recorder', ros_args=args)
    try:
        assert wait(lambda: (bag / 'bag_0.mcap').exists(), 60.0)
    finally:
        out = stop(proc)
    assert proc.returncode == 0, out
    assert 'old' not in (bag / 'metadata.yaml').read_text()
