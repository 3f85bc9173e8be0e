"""The rig node against the real firmware binary on an emulated ATmega2560 (issue 16).

``emulated_mcu`` runs ``firmware/build/mega2560/flapwing.elf`` in simavr (the C harness) with the
virtual rig's physics around it, behind a pty; the ``rig`` node opens it with
``device.backend: serial``, exactly as the board on /dev/ttyACM0. The harness observes the PWM
(events file) so the device watchdog is timed at the motor driver, not at the host. The
firmware and harness are built by ``make -C firmware all`` (incremental) if missing.

The plant's motor is deliberately not the firmware's nominal one (1.0 Hz/V instead of 1.25):
the feed-forward alone would give 4 Hz for a 5 Hz command, so reaching 5 Hz shows the
tachometer loop at work.
"""

from __future__ import annotations

import json
import signal
import subprocess
import time
import uuid
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import serial

from flapwing_rig.protocol import (
    Ack,
    GetVersion,
    Heartbeat,
    MotorCommand,
    MotorMode,
    Nack,
    RejectReason,
    Sample,
    StreamDecoder,
    Tare,
    crc16_ccitt,
    encode,
)
from support import REPO, ros2_run, stop

RIG_YAML = REPO / 'src' / 'flapwing_rig' / 'config' / 'rig.yaml'
PLANT_HZ_PER_V = 1.0  # the firmware's nominal map is 1.25 Hz/V (firmware/src/config.h)
VOLTAGE, FREQUENCY, STOP = 1, 2, 0


def _build_firmware() -> None:
    build = subprocess.run(
        ['make', '-s', '-C', str(REPO / 'firmware'), 'all'], capture_output=True, text=True
    )
    assert build.returncode == 0, build.stdout + build.stderr


class Mcu:
    """An emulated_mcu process with its event file."""

    def __init__(self, tmp: Path, *args: str) -> None:
        self.link = tmp / f'mcu-{uuid.uuid4().hex[:6]}'
        self.events = tmp / 'mcu-events.jsonl'
        self.err = tmp / 'mcu.err'
        self.proc = ros2_run(
            'flapwing_rig',
            'emulated_mcu',
            '--link', str(self.link),
            '--events', str(self.events),
            '--stats-every', '0.2',
            '--motor-hz-per-volt', str(PLANT_HZ_PER_V),
            *args,
            stderr=self.err.open('w'),
        )  # fmt: skip
        assert self.proc.stdout is not None
        line = self.proc.stdout.readline().strip()
        assert line == str(self.link), line + self.err.read_text()

    def read_events(self, kind: str | None = None) -> list[dict[str, Any]]:
        out = []
        for line in self.events.read_text().splitlines():
            ev = json.loads(line)
            if kind is None or ev.get('event') == kind:
                out.append(ev)
        return out

    def device_time_s(self) -> float:
        stats = self.read_events('stats')
        return float(stats[-1]['t_s']) if stats else 0.0

    def close(self) -> None:
        stop(self.proc, timeout=10.0)


def _stamp(msg: Any) -> int:
    return int(msg.header.stamp.sec * 1_000_000_000 + msg.header.stamp.nanosec)


class Listener:
    """In-process subscriber to the rig node's topics and /diagnostics, publisher of commands."""

    def __init__(self, ctx: Any, namespace: str) -> None:
        import rclpy
        from diagnostic_msgs.msg import DiagnosticArray
        from flapwing_msgs.msg import FlapState
        from flapwing_msgs.msg import MotorCommand as MotorMsg
        from geometry_msgs.msg import WrenchStamped
        from rclpy.executors import SingleThreadedExecutor
        from std_srvs.srv import Trigger

        from flapwing_sim.ros_common import cycle_qos, sample_qos

        self.node = rclpy.create_node('mcu_listener', namespace=namespace, context=ctx)
        self.executor = SingleThreadedExecutor(context=ctx)
        self.executor.add_node(self.node)
        self.stamps: list[int] = []
        self.flap: list[Any] = []
        self.status: dict[str, dict[str, str]] = {}
        self.node.create_subscription(WrenchStamped, 'rig/wrench', self._wrench, sample_qos(4000))
        self.node.create_subscription(FlapState, 'rig/flap_state', self.flap.append, sample_qos())
        self.node.create_subscription(DiagnosticArray, '/diagnostics', self._diag, 10)
        self.cmd = self.node.create_publisher(MotorMsg, 'rig/motor_command', cycle_qos())
        self.tare = self.node.create_client(Trigger, 'rig/tare')
        self._msg = MotorMsg
        self._trigger = Trigger

    def _wrench(self, msg: Any) -> None:
        self.stamps.append(msg.header.stamp.sec * 1_000_000_000 + msg.header.stamp.nanosec)

    def _diag(self, arr: Any) -> None:
        for st in arr.status:
            key = st.name.rsplit(': ', 1)[-1]
            self.status[key] = {kv.key: kv.value for kv in st.values}

    def flags(self) -> set[str]:
        return set(self.status.get('device', {}).get('status_flags', '').split('|'))

    def spin(self, seconds: float, command: tuple[int, float, float] | None = None) -> None:
        self.wait(lambda: False, seconds, command)

    def wait(
        self,
        predicate: Callable[[], bool],
        timeout: float,
        command: tuple[int, float, float] | None = None,
    ) -> bool:
        deadline = time.monotonic() + timeout
        next_cmd = 0.0
        while time.monotonic() < deadline:
            if predicate():
                return True
            if command is not None and time.monotonic() >= next_cmd:
                mode, value, ramp = command
                self.cmd.publish(self._msg(mode=mode, value=value, ramp_rate=ramp))
                next_cmd = time.monotonic() + 0.05
            self.executor.spin_once(timeout_sec=0.005)
        return bool(predicate())

    def newest_stamp(self) -> int:
        """Device time of the newest rig/flap_state message, mapped to the ROS clock [ns]."""
        return _stamp(self.flap[-1])

    def run_for(self, command: tuple[int, float, float], device_s: float) -> bool:
        """Command for ``device_s`` of *device* time (the emulator may lag the wall clock)."""
        t0 = self.newest_stamp()
        return self.wait(lambda: self.newest_stamp() - t0 >= device_s * 1e9, 60.0, command)

    def steady(
        self, mcu: Mcu, command: tuple[int, float, float], settle_s: float, window_s: float
    ) -> tuple[float, float]:
        """Mean frequency and motor voltage over a window in which the motor never stopped.

        Times are device time. Each attempt re-arms (STOP, then the command). An attempt in
        which the harness saw the PWM go to 0 (a starved host tripping the 200 ms device
        watchdog or the node's command timeout, which a loaded 2-core CI machine can do) is
        discarded, at most 4 times.
        """
        for _ in range(4):
            assert self.run_for((STOP, 0.0, 0.0), 0.3)
            n_off = len(mcu.read_events('motor_off'))
            assert self.run_for(command, settle_s + window_s)
            end = self.newest_stamp()
            start = end - window_s * 1e9
            window = [m for m in self.flap if _stamp(m) >= start]
            if len(mcu.read_events('motor_off')) == n_off and window:
                return (float(np.mean([m.frequency for m in window])),
                        float(np.mean([m.motor_voltage for m in window])))  # fmt: skip
        pytest.fail('the motor stopped in every measurement window')

    def call_tare(self, timeout: float = 15.0) -> Any:
        assert self.tare.wait_for_service(timeout_sec=10.0)
        future = self.tare.call_async(self._trigger.Request())
        self.wait(future.done, timeout)
        assert future.done()
        return future.result()

    def close(self) -> None:
        self.executor.remove_node(self.node)
        self.node.destroy_node()
        self.executor.shutdown(timeout_sec=1.0)


class Bench:
    """An emulated chip and a rig node on it."""

    def __init__(self, tmp: Path) -> None:
        self.namespace = f'/mcu_e2e_{uuid.uuid4().hex[:6]}'
        self.mcu = Mcu(tmp)
        self.rig_log = tmp / 'rig.log'
        ros_args = ['--params-file', str(RIG_YAML), '-r', f'__ns:={self.namespace}']
        for p in ('device.backend:=serial', f'device.port:={self.mcu.link}',
                  'device.baud:=1000000', 'autostart:=true', 'diagnostics_period_s:=0.5',
                  'link_timeout_s:=5.0', 'ack_timeout_s:=2.0', 'watchdog_timeout_s:=2.0',
                  'clock.resync_threshold_s:=1.0'):  # fmt: skip
            ros_args += ['-p', p]
        self.rig: subprocess.Popen[str] | None = ros2_run(
            'flapwing_rig', 'rig', ros_args=ros_args, stdout=self.rig_log.open('w')
        )

    def rig_output(self) -> str:
        return self.rig_log.read_text()

    def close(self) -> None:
        if self.rig is not None:
            stop(self.rig, timeout=10.0)
        self.mcu.close()


@pytest.fixture(scope='module')
def bench(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Bench]:
    _build_firmware()
    b = Bench(tmp_path_factory.mktemp('mcu_e2e'))
    try:
        yield b
    finally:
        b.close()


@pytest.fixture
def listener(ros_context: Any, bench: Bench) -> Iterator[Listener]:
    lis = Listener(ros_context, bench.namespace)
    try:
        assert lis.wait(lambda: 'device' in lis.status and len(lis.flap) > 10, 40.0), (
            bench.rig_output()
        )
        yield lis
    finally:
        lis.close()


def test_hello_fields_and_an_uninterrupted_2khz_stream(bench: Bench, listener: Listener) -> None:
    dev = dict(listener.status['device'])
    assert dev['model'] == 'flapwing-avr'
    assert dev['firmware'] == '1.1.0'
    assert dev['protocol_version'] == '2'
    assert dev['sample_rate_hz'] == '2000'
    assert dev['device_watchdog_ms'] == '200'
    assert dev['device_id'] == str(0x2560)
    assert dev['reset_reason'] == 'power_on'  # protocol v2: MCUSR at start-up (simavr: PORF)
    listener.stamps.clear()
    # At least 5 s of device time (10000 samples at 2 kHz) received here.
    assert listener.wait(
        lambda: len(listener.stamps) > 1 and listener.stamps[-1] - listener.stamps[0] >= 5e9,
        timeout=40.0,
    )
    listener.spin(1.1)
    end = dict(listener.status['device'])
    assert end['frames_lost'] == '0', end
    assert end['seq_gaps'] == '0', end
    assert end['rejected_total'] == '0', end
    assert end['queue_dropped'] == '0', end
    # The node processed every sample of the window (device time, whatever the scheduling).
    assert int(end['samples_processed']) - int(dev['samples_processed']) >= 10000
    stamps = np.array(listener.stamps)
    if end['clock_resyncs'] == dev['clock_resyncs']:
        # On the device's 500 us grid (this Python subscriber may miss some under load).
        assert np.all(np.diff(stamps) % 500_000 == 0)
        assert np.all(np.diff(stamps) > 0)


def test_frequency_command_is_followed_through_the_tachometer_loop(
    bench: Bench, listener: Listener
) -> None:
    cmd = (FREQUENCY, 5.0, 5.0)
    f, volts = listener.steady(bench.mcu, cmd, settle_s=5.0, window_s=2.0)
    assert f == pytest.approx(5.0, abs=0.15)
    # Feed-forward alone gives 1 + 5 / 1.25 = 5 V (4 Hz on this plant); the loop adds ~1 V.
    assert volts == pytest.approx(1.0 + 5.0 / PLANT_HZ_PER_V, abs=0.3)
    # The main loop keeps up with the 2 kHz timer while the frequency loop runs: ticks processed
    # per second of device time over the last 2 s (stats every 0.2 s; the firmware refreshes the
    # count every 16 ticks, hence the tolerance). The control step every 4th tick made it fall
    # behind for good: 1,880 ticks/s at 6 Hz, sample times labelled up to seconds late.
    stats = bench.mcu.read_events('stats')[-11:]
    ticks = stats[-1]['firmware']['ticks'] - stats[0]['firmware']['ticks']
    span = stats[-1]['t_s'] - stats[0]['t_s']
    assert span > 1.5
    assert ticks / span == pytest.approx(2000.0, abs=12.0)


def test_voltage_then_stop(bench: Bench, listener: Listener) -> None:
    cmd = (VOLTAGE, 4.0, 10.0)
    f, volts = listener.steady(bench.mcu, cmd, settle_s=2.5, window_s=1.5)
    assert f == pytest.approx(PLANT_HZ_PER_V * (4.0 - 1.0), abs=0.15)  # open loop, 3 Hz
    assert volts == pytest.approx(4.0, abs=0.2)
    n_off = len(bench.mcu.read_events('motor_off'))
    listener.spin(0.5, (STOP, 0.0, 0.0))
    assert listener.wait(lambda: len(bench.mcu.read_events('motor_off')) > n_off, 10.0)
    offs = bench.mcu.read_events('motor_off')
    assert len(offs) == n_off + 1  # the harness saw the PWM go to 0
    assert offs[-1]['since_host_frame_ms'] < 5.0  # at the STOP frame, not by the watchdog
    assert listener.wait(lambda: listener.flap[-1].frequency < 0.5, 10.0)


def test_device_tare(bench: Bench, listener: Listener) -> None:
    listener.spin(0.5, (STOP, 0.0, 0.0))
    result = listener.call_tare()
    assert result.success, result.message
    assert 'device tare' in result.message
    assert listener.wait(lambda: 'TARED' in listener.flags(), 5.0), listener.status
    assert 'TARE_ACTIVE' not in listener.flags()


def test_device_watchdog_stops_the_motor_when_the_host_goes_silent(
    bench: Bench, listener: Listener
) -> None:
    rig = bench.rig
    assert rig is not None
    cmd = (VOLTAGE, 4.0, 10.0)
    for _ in range(4):  # running steadily (pulses), and not stopped by a starved host meanwhile
        assert listener.run_for((STOP, 0.0, 0.0), 0.3)
        n_off = len(bench.mcu.read_events('motor_off'))
        assert listener.run_for(cmd, 2.5)
        if len(bench.mcu.read_events('motor_off')) == n_off and listener.flap[-1].frequency > 2:
            break
    n_off = len(bench.mcu.read_events('motor_off'))
    t_stop = bench.mcu.device_time_s()
    rig.send_signal(signal.SIGSTOP)  # the host freezes: no heartbeat, no command
    try:  # 1 s of device time (the emulator itself may be slowed down by the machine's load)
        deadline = time.monotonic() + 30.0
        while bench.mcu.device_time_s() < t_stop + 1.2 and time.monotonic() < deadline:
            time.sleep(0.1)
    finally:
        rig.send_signal(signal.SIGCONT)
    offs = bench.mcu.read_events('motor_off')[n_off:]
    assert len(offs) == 1, offs
    # PWM 0 at the driver within watchdog_ms + 10 ms of the last host frame that feeds the
    # watchdog (issue target), and not before the watchdog period (it was the watchdog).
    assert 200.0 <= offs[0]['since_host_frame_ms'] <= 210.0, offs
    assert listener.wait(lambda: 'WATCHDOG_TRIPPED' in listener.flags(), 10.0)
    listener.spin(0.5, (STOP, 0.0, 0.0))  # the node runs on: STOP re-arms it


def test_over_force_trips_the_motor(bench: Bench, listener: Listener) -> None:
    cmd = (VOLTAGE, 3.0, 10.0)
    listener.spin(0.3, (STOP, 0.0, 0.0))
    n_on = len(bench.mcu.read_events('motor_on'))
    assert listener.wait(lambda: len(bench.mcu.read_events('motor_on')) > n_on, 20.0, cmd)
    n_off = len(bench.mcu.read_events('motor_off'))
    bench.mcu.proc.send_signal(signal.SIGUSR1)  # load channel x pinned at the ADC rail
    try:
        assert listener.wait(lambda: 'OVER_FORCE' in listener.flags(), 10.0, cmd), listener.status
        flags = listener.flags()
        assert 'SATURATION_X' in flags
        assert 'MOTOR_ENABLED' not in flags
        assert len(bench.mcu.read_events('motor_off')) > n_off
    finally:
        bench.mcu.proc.send_signal(signal.SIGUSR1)
    listener.spin(0.5, (STOP, 0.0, 0.0))
    assert listener.wait(lambda: 'SATURATION_X' not in listener.flags(), 5.0)
    assert 'OVER_FORCE' in listener.flags()  # latched until a new MOTOR command


def test_a_device_reset_is_a_stop_that_disarms_and_says_why(
    bench: Bench, listener: Listener
) -> None:
    # The chip's RESET pin (emulated_mcu SIGUSR2) while the motor runs: the firmware starts
    # again with the driver off and a HELLO of sequence number 0 that says why (external
    # reset); the node counts it in /diagnostics and disarms, so the command stream that goes
    # on never restarts the motor by itself (issue 31).
    cmd = (VOLTAGE, 3.0, 10.0)
    listener.spin(0.3, (STOP, 0.0, 0.0))
    n_on = len(bench.mcu.read_events('motor_on'))
    assert listener.wait(lambda: len(bench.mcu.read_events('motor_on')) > n_on, 20.0, cmd)
    before = int(listener.status['device'].get('device_resets', '0'))
    bench.mcu.proc.send_signal(signal.SIGUSR2)
    assert listener.wait(lambda: len(bench.mcu.read_events('reset')) == 1, 20.0, cmd)
    n_on = len(bench.mcu.read_events('motor_on'))

    def reset_seen() -> bool:
        return int(listener.status['device'].get('device_resets', '0')) == before + 1

    assert listener.wait(reset_seen, 20.0, cmd), listener.status
    assert listener.status['device']['reset_reason'] == 'external'
    assert listener.wait(lambda: listener.status['motor'].get('armed') == 'False', 10.0, cmd)
    listener.spin(1.0, cmd)  # the old set-point keeps coming: rejected, disarmed
    assert len(bench.mcu.read_events('motor_on')) == n_on  # the motor never started again
    listener.spin(0.5, (STOP, 0.0, 0.0))  # STOP re-arms it for the tests after this one


# ------------------------------------------------------------------ garbage from the host
def _damaged_host_stream(rng: np.random.Generator, n: int) -> list[bytes]:
    """Chunks of host bytes: valid commands, garbage, flipped bits, cut frames, bad fields."""
    chunks = []
    for seq in range(n):
        kind = int(rng.integers(0, 3))
        if kind == 0:
            frame: Any = MotorCommand(MotorMode.VOLTAGE, float(rng.uniform(0, 14)), 5.0)
        elif kind == 1:
            frame = Heartbeat(seq)
        else:
            frame = Tare(int(rng.integers(1, 50)))
        buf = bytearray(encode(frame, seq=seq))
        damage = int(rng.integers(0, 6))
        if damage == 0:
            buf[int(rng.integers(len(buf)))] ^= 1 << int(rng.integers(8))
        elif damage == 1:
            del buf[int(rng.integers(1, len(buf))) :]
        elif damage == 2:
            buf = bytearray(b'\xa5\x5a' + bytes(rng.integers(0, 256, 5, dtype=np.uint8))) + buf
        elif damage == 3:
            buf[2] = 7  # bad version, CRC fixed up
            buf[-2:] = crc16_ccitt(bytes(buf[2:-2])).to_bytes(2, 'little')
        chunks.append(bytes(buf))
    return chunks


def test_garbage_and_corrupted_host_frames_are_rejected_and_counted(tmp_path: Path) -> None:
    _build_firmware()
    mcu = Mcu(tmp_path)
    try:
        port = serial.Serial(str(mcu.link), 1_000_000, timeout=0.01)
        device = StreamDecoder()
        frames: list[Any] = []

        def pump(seconds: float) -> None:
            deadline = time.monotonic() + seconds
            while time.monotonic() < deadline:
                frames.extend(device.feed(port.read(65536)))

        chunks = _damaged_host_stream(np.random.default_rng(16), 600)
        sent = encode(GetVersion(), seq=60000)
        port.write(sent)
        pump(0.5)
        for chunk in chunks:  # one damaged command every ~2 ms (a very noisy host link)
            port.write(chunk)
            sent += chunk
            pump(0.002)
        ok = encode(Heartbeat(1), seq=60001) + encode(MotorCommand(MotorMode.STOP), seq=60002)
        port.write(ok)
        sent += ok
        pump(1.5)
        port.close()
        time.sleep(0.5)
    finally:
        mcu.close()
    # What the firmware must have seen: the same bytes through the Python decoder, byte by byte.
    ref = StreamDecoder()
    accepted = []
    for b in sent:
        accepted += ref.feed(bytes([b]))
    fw = mcu.read_events('stats')[-1]['firmware']
    for reason in RejectReason:
        assert fw[reason.value] == getattr(ref.stats, reason.value), (reason, fw)
    assert ref.stats.rejected > 200
    assert fw['frames'] == ref.stats.frames
    assert fw['bytes_in'] == len(sent)
    assert fw['rx_overflows'] == 0
    # Every accepted MOTOR/TARE was answered (ACK or NACK with its sequence number), in order.
    answers = [(f.acked_seq if isinstance(f, Ack) else f.nacked_seq) for f in frames
               if isinstance(f, Ack | Nack)]  # fmt: skip
    expect = [f.seq for f in accepted if isinstance(f, MotorCommand | Tare)]
    assert answers == expect
    assert any(isinstance(f, Nack) for f in frames)  # 12-14 V and busy tares are refused
    # The stream never stopped and never lost a frame; the last STOP was obeyed.
    samples = [f for f in frames if isinstance(f, Sample)]
    assert len(samples) > 2000
    assert device.stats.seq_gaps == 0
    assert device.stats.rejected == 0
    assert not samples[-1].status & 1
