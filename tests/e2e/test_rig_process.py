"""The rig node as its own process, on the virtual rig in a third process, through a pty.

Processes are started the way ``ros2 run`` starts them (support.ros2_run): ``virtual_rig`` serves
the emulated rig behind a pseudo-terminal with a stable ``--link`` symlink, the ``rig`` node opens
it with the *serial* backend (the bench's code path), and ``freq_sweep`` drives it.
"""

from __future__ import annotations

import json
import re
import signal
import subprocess
import time
import uuid
from collections.abc import Iterator
from pathlib import Path
from typing import Any, Literal

import numpy as np
import pytest

from support import REPO, ros2_run, stop

RIG_YAML = REPO / 'src' / 'flapwing_rig' / 'config' / 'rig.yaml'
MOTOR_ENABLED, WATCHDOG_TRIPPED = 1, 2  # status bits (docs/rig-protocol.md)
# These tests are not about the watchdogs (tests/ros/test_rig_node.py checks the 0.2 s ones
# tightly): 1 s on both sides keeps a loaded 2-core CI machine from tripping them, and makes the
# SIGINT check sharp (a motor off within 0.5 s of the node's exit was stopped by its STOP).
WATCHDOG_S = 1.0
# The emulator runs in Python: when the machine is loaded it falls behind real time, which the
# node rightly treats as a slow device clock (re-estimated beyond clock.resync_threshold_s).
# Here the stamps must stay exactly on the device's 500 us grid, so allow 1 s.


class Bench:
    """A virtual_rig process and a rig node process on it."""

    def __init__(
        self, tmp: Path, namespace: str, *, device_watchdog_s: float = WATCHDOG_S
    ) -> None:
        self.tmp = tmp
        self.namespace = namespace
        self.link = tmp / 'rig-link'
        self.vr_err = tmp / 'virtual_rig.err'
        self.rig_log = tmp / 'rig.log'
        self.vr = ros2_run(
            'flapwing_rig',
            'virtual_rig',
            '--link',
            str(self.link),
            '--stats-every',
            '0.2',
            '--watchdog',
            str(device_watchdog_s),
            stderr=self.vr_err.open('w'),
        )
        assert self.vr.stdout is not None
        path = self.vr.stdout.readline().strip()
        assert path == str(self.link), path
        self.rig: subprocess.Popen[str] | None = None

    def start_rig(
        self, *params: str, log_name: str = 'rig.log', node_name: str = 'rig'
    ) -> subprocess.Popen[str]:
        ros_args = ['--params-file', str(RIG_YAML), '-r', f'__ns:={self.namespace}']
        ros_args += ['-r', f'__node:={node_name}']
        for p in ('device.backend:=serial', f'device.port:={self.link}', 'autostart:=true',
                  'diagnostics_period_s:=0.5', f'watchdog_timeout_s:={WATCHDOG_S}',
                  'clock.resync_threshold_s:=1.0', *params):  # fmt: skip
            ros_args += ['-p', p]
        self.rig_log = self.tmp / log_name
        log = self.rig_log.open('w')
        self.rig = ros2_run('flapwing_rig', 'rig', ros_args=ros_args, stdout=log)
        return self.rig

    def rig_output(self) -> str:
        return self.rig_log.read_text()

    def rig_stats(self) -> dict[str, Any]:
        """The virtual rig's latest counters line (printed every 0.2 s)."""
        return self.rig_stats_history()[-1]

    def rig_stats_history(self) -> list[dict[str, Any]]:
        """Every counters line of the virtual rig so far (ground truth over time)."""
        lines = [ln for ln in self.vr_err.read_text().splitlines() if ln.startswith('{')]
        assert lines, self.vr_err.read_text()
        return [dict(json.loads(ln)) for ln in lines]

    def close(self) -> None:
        if self.rig is not None:
            stop(self.rig, timeout=10.0)
        stop(self.vr, timeout=10.0)


@pytest.fixture(scope='module')
def bench(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Bench]:
    b = Bench(tmp_path_factory.mktemp('rig_e2e'), f'/rig_e2e_{uuid.uuid4().hex[:6]}')
    b.start_rig()
    try:
        yield b
    finally:
        b.close()


class Listener:
    """In-process subscriber to the rig node's topics and /diagnostics."""

    def __init__(self, ctx: Any, namespace: str, *, wrench: bool = True) -> None:
        import rclpy
        from diagnostic_msgs.msg import DiagnosticArray
        from flapwing_msgs.msg import FlapState, MotorCommand
        from geometry_msgs.msg import WrenchStamped
        from rclpy.executors import SingleThreadedExecutor

        from flapwing_sim.ros_common import cycle_qos, sample_qos

        # 10 s at 2 kHz: this Python subscriber may lag behind (at 4000, a slow phase of the
        # VM once lost 2,969 of 10,194 samples here while the rig node lost none)
        deep = sample_qos(20000)

        self.node = rclpy.create_node('e2e_listener', namespace=namespace, context=ctx)
        self.executor = SingleThreadedExecutor(context=ctx)
        self.executor.add_node(self.node)
        self.stamps: list[int] = []
        self.wrench_rx: list[float] = []  # arrival times (monotonic) of the stamps
        self.flap: list[Any] = []
        self.status: dict[str, dict[str, str]] = {}
        if wrench:
            # raw: only the header stamp is read, so the callback keeps up with 2 kHz
            self.node.create_subscription(
                WrenchStamped, 'rig/wrench', self._wrench, deep, raw=True
            )
        self.node.create_subscription(FlapState, 'rig/flap_state', self.flap.append, sample_qos())
        self.node.create_subscription(DiagnosticArray, '/diagnostics', self._diag, 10)
        self.cmd = self.node.create_publisher(MotorCommand, 'rig/motor_command', cycle_qos())
        self._cmd_type = MotorCommand

    def _wrench(self, data: bytes) -> None:
        # CDR: 4-byte encapsulation (byte 1 odd: little endian), then the Header's int32 sec
        # and uint32 nanosec
        order: Literal['little', 'big'] = 'little' if data[1] & 1 else 'big'
        sec = int.from_bytes(data[4:8], order, signed=True)
        self.stamps.append(sec * 1_000_000_000 + int.from_bytes(data[8:12], order))
        self.wrench_rx.append(time.monotonic())

    def _diag(self, arr: Any) -> None:
        for st in arr.status:
            key = st.name.rsplit(': ', 1)[-1]
            self.status[key] = {kv.key: kv.value for kv in st.values}
            self.status[st.name] = self.status[key]  # also by full name (several rig nodes)

    def spin(self, seconds: float, *, command: tuple[int, float, float] | None = None) -> None:
        deadline = time.monotonic() + seconds
        next_cmd = 0.0
        while time.monotonic() < deadline:
            if command is not None and time.monotonic() >= next_cmd:
                mode, value, ramp = command
                self.cmd.publish(self._cmd_type(mode=mode, value=value, ramp_rate=ramp))
                next_cmd = time.monotonic() + 0.05
            self.executor.spin_once(timeout_sec=0.005)

    def wait(self, predicate: Any, timeout: float) -> bool:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if predicate():
                return True
            self.executor.spin_once(timeout_sec=0.02)
        return bool(predicate())

    def close(self) -> None:
        self.executor.remove_node(self.node)
        self.node.destroy_node()
        self.executor.shutdown(timeout_sec=1.0)


@pytest.fixture
def listener(ros_context: Any, bench: Bench) -> Iterator[Listener]:
    lis = Listener(ros_context, bench.namespace)
    try:
        yield lis
    finally:
        lis.close()


def test_the_rig_streams_2khz_through_the_pty_without_losing_a_frame(
    bench: Bench, listener: Listener
) -> None:
    assert listener.wait(lambda: len(listener.stamps) > 100, timeout=20.0), bench.rig_output()
    assert listener.wait(lambda: 'device' in listener.status, timeout=5.0)
    start = dict(listener.status['device'])
    listener.stamps.clear()
    # At least 4 s of device time (8000 samples at 2 kHz) received here.
    assert listener.wait(
        lambda: len(listener.stamps) > 1 and listener.stamps[-1] - listener.stamps[0] >= 4e9,
        timeout=30.0,
    )
    listener.spin(1.1)  # the next two diagnostics reports cover the window
    end = dict(listener.status['device'])
    # The node's decoder saw every sequence number: nothing lost, rejected or dropped.
    assert end['frames_lost'] == '0', end
    assert end['seq_gaps'] == '0', end
    assert end['rejected_total'] == '0', end
    assert end['queue_dropped'] == '0', end
    assert int(end['samples_processed']) - int(start['samples_processed']) >= 8000
    # Every sample reached this process, one device period apart (publish_decimation 1):
    # 2 kHz in device time, whatever the scheduling on this machine.
    stamps = np.array(listener.stamps)
    assert len(stamps) > 8000
    assert np.all(np.diff(stamps) == 500_000), np.unique(np.diff(stamps), return_counts=True)


def test_freq_sweep_end_to_end(bench: Bench, tmp_path: Path) -> None:
    out_json = tmp_path / 'sweep.json'
    out_csv = tmp_path / 'sweep.csv'
    sweep = ros2_run(
        'flapwing_rig',
        'freq_sweep',
        '--frequencies', '3,4,5',
        '--dwell-cycles', '3',
        '--ramp', '5',
        '--settle-timeout', '10',
        '--json', str(out_json),
        '--csv', str(out_csv),
        ros_args=['-r', f'__ns:={bench.namespace}'],
    )  # fmt: skip
    try:
        out, _ = sweep.communicate(timeout=60)
    finally:
        if sweep.poll() is None:
            sweep.kill()
    assert sweep.returncode == 0, out + bench.rig_output()
    steps = re.findall(r'^step (\d)/3 f=(\d\.\d\d) Hz done', out, flags=re.MULTILINE)
    assert steps == [('1', '3.00'), ('2', '4.00'), ('3', '5.00')]
    doc = json.loads(out_json.read_text())
    rows = doc['steps']
    assert [r['ok'] for r in rows] == [True, True, True]
    for r in rows:
        # Settled cycles are within the sweep's 3 % tolerance of the set-point.
        assert r['frequency_hz'] == pytest.approx(r['frequency_cmd_hz'], rel=0.03)
        assert r['cycles'] == 3
    thrust = [r['mean_thrust_n'] for r in rows]
    # Fig. 8 shape on the virtual rig: mean thrust rises with frequency above the dead band.
    assert thrust[0] > 0.01
    assert thrust[0] < thrust[1] < thrust[2]
    assert out_csv.read_text().splitlines()[0].startswith('step,frequency_cmd_hz')
    # The tool stopped the motor at the end: the device is disabled, without a watchdog trip.
    time.sleep(0.5)
    stats = bench.rig_stats()
    assert not stats['status'] & MOTOR_ENABLED, stats
    assert not stats['status'] & WATCHDOG_TRIPPED, stats


def test_sigint_stops_the_motor_and_exits_cleanly(ros_context: Any, bench: Bench) -> None:
    rig = bench.rig
    assert rig is not None
    listener = Listener(ros_context, bench.namespace, wrench=False)
    try:
        assert listener.wait(lambda: len(listener.flap) > 10, timeout=20.0)
        # Ground truth from the virtual rig's own counters: 6 V -> 6.25 Hz steady.
        deadline = time.monotonic() + 5.0
        while bench.rig_stats()['frequency_hz'] < 4.0 and time.monotonic() < deadline:
            listener.spin(0.2, command=(1, 6.0, 20.0))
        stats = bench.rig_stats()
        assert stats['frequency_hz'] > 4.0, stats
        assert stats['status'] & MOTOR_ENABLED
        rig.send_signal(signal.SIGINT)
        # The controller keeps commanding: only the node's own shutdown can stop the motor.
        listener.spin(0.3, command=(1, 6.0, 20.0))
        assert rig.wait(timeout=10.0) == 0
    finally:
        listener.close()
    log = bench.rig_output()
    assert 'motor stopped, device closed' in log, log
    time.sleep(0.5)
    stats = bench.rig_stats()
    # Stopped by the node's STOP on the way out (the 1 s device watchdog cannot have acted).
    assert not stats['status'] & MOTOR_ENABLED, stats
    assert not stats['status'] & WATCHDOG_TRIPPED, stats
    bench.rig = None


def test_an_invalid_parameter_refuses_to_start(tmp_path: Path) -> None:
    proc = ros2_run('flapwing_rig', 'rig', ros_args=['-p', 'limits.voltage_max_v:=60.0'])
    out, _ = proc.communicate(timeout=30)
    assert proc.returncode == 2
    assert 'limits.voltage_max_v=60.0 is outside [0, 48] V' in out


def test_a_node_restarted_after_sigkill_never_moves_the_motor_until_armed(
    ros_context: Any, tmp_path: Path
) -> None:
    """Issue 15: kill -9 the rig node while a controller keeps sending 6 V; start a new node.

    Ground truth is the virtual rig's own counters (applied voltage every ~0.1 s, motor starts);
    the new node's stream must be clean from its first sample: no spurious ``device_reset``, at
    most 2 clock resyncs at the default 0.05 s threshold, stamps exactly 500 us apart.
    """
    bench = Bench(tmp_path, f'/rig_restart_{uuid.uuid4().hex[:6]}', device_watchdog_s=1.0)
    six_volts = (1, 6.0, 20.0)
    # Generous link and ACK timeouts: on a loaded 2-core machine the emulator process can stall
    # for 0.5 s, which is not what this test is about. The clock threshold is the default.
    params = ('link_timeout_s:=3.0', 'ack_timeout_s:=2.0', 'clock.resync_threshold_s:=0.05')
    lis = Listener(ros_context, bench.namespace)
    try:
        first = bench.start_rig(*params, log_name='rig_a.log')
        assert lis.wait(lambda: len(lis.flap) > 10, timeout=30.0), bench.rig_output()
        lis.spin(0.2, command=(0, 0.0, 0.0))  # arm
        deadline = time.monotonic() + 10.0
        while bench.rig_stats()['voltage_v'] < 5.0 and time.monotonic() < deadline:
            lis.spin(0.2, command=six_volts)
        assert bench.rig_stats()['voltage_v'] >= 5.0, bench.rig_output()
        starts = bench.rig_stats()['rig']['motor_starts']
        assert starts == 1
        first.send_signal(signal.SIGKILL)
        killed_ns = time.time_ns()
        assert first.wait(timeout=10.0) == -signal.SIGKILL
        bench.rig = None
        # The controller keeps going; past the device watchdog (1 s), old messages drained.
        lis.spin(1.3, command=six_volts)
        lis.flap.clear()
        lis.stamps.clear()
        lis.wrench_rx.clear()
        lis.status.clear()
        n_before = len(bench.rig_stats_history())
        bench.start_rig(*params, log_name='rig_b.log', node_name='rig_b')
        assert lis.wait(lambda: len(lis.flap) > 10, timeout=30.0), bench.rig_output()
        # 4 s of the new node with the controller still streaming its stale 6 V command.
        lis.spin(4.0, command=six_volts)
        history = bench.rig_stats_history()[n_before:]
        assert len(history) > 20
        # The device watchdog (1 s) stopped the motor after the kill; nothing started it.
        assert all(h['voltage_v'] < 0.1 for h in history), [h['voltage_v'] for h in history]
        assert all(h['rig']['motor_starts'] == starts for h in history)
        assert all(not h['status'] & MOTOR_ENABLED for h in history)
        # The new node measured it too (rig/flap_state motor voltage, every sample it sent;
        # this listener may still deliver old messages of the killed node: stamps tell).

        def stamp(m: Any) -> int:
            return int(m.header.stamp.sec * 1_000_000_000 + m.header.stamp.nanosec)

        volts = [m.motor_voltage for m in lis.flap if stamp(m) > killed_ns]
        assert len(volts) > 200
        assert max(volts) < 0.1
        lis.spin(0.6)  # the next diagnostics report (0.5 s)
        motor = lis.status[f'{bench.namespace}/rig_b: motor']
        device = lis.status[f'{bench.namespace}/rig_b: device']
        assert motor['armed'] == 'False', motor
        assert int(motor['rejected.disarmed']) > 10, motor
        assert motor['accepted'] == '0', motor
        assert motor['trips.device_reset'] == '0', motor
        resyncs = int(device['clock_resyncs'])
        assert resyncs <= 2, device
        assert int(device['frames_discarded']) > 20, device  # the link's backlog went
        # Every stamp the new node published, from its first sample, one period apart, except
        # at a counted resync (a starved process on a loaded machine: the slow-clock rule).
        rx = [t for t, s in zip(lis.wrench_rx, lis.stamps, strict=True) if s > killed_ns]
        stamps = np.array([s for s in lis.stamps if s > killed_ns])
        assert len(stamps) > 2000  # (this Python listener may lag far behind on a loaded machine)
        steps = np.diff(stamps)
        assert np.all(steps > 0)
        # A sample this listener itself lost (a full queue while it lagged) shows as a step of
        # an exact multiple of the period: the stamps are still on the device's grid.
        off_grid = steps % 500_000 != 0
        assert np.count_nonzero(off_grid) <= resyncs, np.unique(steps)
        # Stamps are not stale: the first one maps to within 50 ms of its arrival here.
        first_rx_ns = (rx[0] - time.monotonic()) * 1e9 + time.time_ns()
        assert stamps[0] - first_rx_ns < 50e6  # (arrival here may lag on a loaded machine)
        assert first_rx_ns - stamps[0] < 1e9
        log = bench.rig_output()
        assert 'device_reset' not in log, log
        assert 'disarmed' in log
        # STOP arms; then the same command starts the motor.
        lis.spin(0.2, command=(0, 0.0, 0.0))
        lis.spin(1.0, command=six_volts)
        deadline = time.monotonic() + 5.0
        while bench.rig_stats()['voltage_v'] < 1.0 and time.monotonic() < deadline:
            lis.spin(0.2, command=six_volts)
        assert bench.rig_stats()['voltage_v'] >= 1.0
        assert bench.rig_stats()['rig']['motor_starts'] == starts + 1
    finally:
        lis.close()
        bench.close()
