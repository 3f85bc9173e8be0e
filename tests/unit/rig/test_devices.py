"""Device backends through real byte pipes: the virtual rig behind a pty, read by pyserial.

These tests run the rig thread in real time (2 kHz) and keep each scenario to a few seconds.
"""

from __future__ import annotations

import itertools
import os
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import pytest

from flapwing_rig.devices import (
    DEVICE_BACKENDS,
    DeviceConfig,
    DeviceState,
    ReplayDevice,
    SerialDevice,
    VirtualDevice,
    VirtualRig,
    VirtualRigConfig,
    make_device,
)
from flapwing_rig.errors import ConfigError, DeviceError, DeviceLostError, DeviceOpenError
from flapwing_rig.protocol import (
    Ack,
    DeviceFrame,
    FrameType,
    Heartbeat,
    Hello,
    MotorCommand,
    MotorMode,
    Nack,
    NackReason,
    Sample,
    Status,
)

REPO = Path(__file__).resolve().parents[3]
FS = 2000


@pytest.fixture
def device() -> Iterator[VirtualDevice]:
    dev = VirtualDevice(VirtualRig(VirtualRigConfig(seed=1)))
    dev.open()
    try:
        yield dev
    finally:
        dev.close()


def pump(
    dev: VirtualDevice, seconds: float, heartbeat_s: float | None = 0.05
) -> list[DeviceFrame]:
    """Poll like a node timer (every 10 ms), sending heartbeats; returns the frames."""
    frames: list[DeviceFrame] = []
    deadline = time.monotonic() + seconds
    next_hb = 0.0
    while time.monotonic() < deadline:
        if heartbeat_s is not None and time.monotonic() >= next_hb:
            dev.send(Heartbeat())
            next_hb = time.monotonic() + heartbeat_s
        frames += dev.poll()
        time.sleep(0.01)
    return frames + dev.poll()


def poll_until_lost(
    dev: SerialDevice | VirtualDevice, timeout_s: float, *, beat: bool = False
) -> None:
    """Poll (and optionally send heartbeats) until DeviceLostError propagates or time is up."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if beat:
            dev.send(Heartbeat())
        dev.poll()
        time.sleep(0.001)


def test_the_virtual_backend_goes_through_a_pty_and_pyserial(device: VirtualDevice) -> None:
    assert device.port.startswith('/dev/pts/')
    assert os.path.realpath(device.port) == device.port
    assert type(device._transport).__name__ == 'SerialTransport'


def test_four_seconds_at_2khz_through_the_pty_lose_no_frame(device: VirtualDevice) -> None:
    hello = device.handshake(1.0)
    assert (hello.sample_rate_hz, hello.watchdog_ms) == (FS, 200)
    device.send(MotorCommand(MotorMode.VOLTAGE, 6.0, ramp_rate=20.0))
    t0 = time.monotonic()
    # heartbeats on every poll (10 ms): the motor must still run at the end, and with the
    # default 50 ms a 150 ms stall of this VM once tripped the 200 ms device watchdog
    frames = pump(device, 4.0, heartbeat_s=0.0)
    elapsed = time.monotonic() - t0
    samples = [f for f in frames if isinstance(f, Sample)]
    stats = device.stats()
    # Sequence numbers run over all device frames: no gap anywhere in the stream.
    assert stats.decoder.seq_gaps == 0
    assert stats.decoder.frames_lost == 0
    assert stats.decoder.rejected == 0
    assert stats.frames_dropped == 0
    # Consecutive samples are one sample period apart in device time.
    dts = {b.device_time_us - a.device_time_us for a, b in itertools.pairwise(samples)}
    assert dts == {1_000_000 // FS}
    # Real-time pacing: the rig produced its sample rate of frames (batching jitter < 2 %).
    assert len(samples) == pytest.approx(FS * elapsed, rel=0.02)
    bridge = device.bridge
    assert bridge is not None
    assert bridge.stats.bytes_dropped == 0
    assert device.rig.stats.overruns == 0
    assert samples[-1].status & Status.MOTOR_ENABLED


def test_a_pulled_cable_is_detected_within_100_ms(device: VirtualDevice) -> None:
    device.handshake(1.0)
    device.send(MotorCommand(MotorMode.VOLTAGE, 6.0, ramp_rate=20.0))
    pump(device, 0.5)
    pulled_at = device.disconnect()
    with pytest.raises(DeviceLostError, match='lost'):
        poll_until_lost(device, 1.0)
    stats = device.stats()
    assert stats.state is DeviceState.LOST
    assert stats.lost_monotonic - pulled_at < 0.1  # issue 5: within 100 ms
    # The firmware stopped the motor itself on the link loss.
    assert not device.rig.state.motor_enabled
    with pytest.raises(DeviceLostError):
        device.send(Heartbeat())


def test_reopening_after_a_loss_resumes_streaming_but_not_the_motor(
    device: VirtualDevice,
) -> None:
    device.handshake(1.0)
    device.send(MotorCommand(MotorMode.VOLTAGE, 6.0, ramp_rate=20.0))
    pump(device, 0.3)
    device.disconnect()
    time.sleep(0.05)
    with pytest.raises(DeviceError):
        device.open()  # a lost device must be closed first
    device.close()
    device.open()
    hello = device.handshake(1.0)
    assert isinstance(hello, Hello)
    samples = [f for f in pump(device, 0.3) if isinstance(f, Sample)]
    assert len(samples) > 0.2 * FS
    assert not any(s.status & Status.MOTOR_ENABLED for s in samples)
    assert all(s.status & Status.WATCHDOG_TRIPPED for s in samples)  # latched by the loss
    assert device.stats().opens == 2


def test_the_device_watchdog_stops_the_motor_when_heartbeats_stop(device: VirtualDevice) -> None:
    device.handshake(1.0)
    device.send(MotorCommand(MotorMode.VOLTAGE, 6.0, ramp_rate=20.0))
    before = [f for f in pump(device, 0.6) if isinstance(f, Sample)]
    assert before[-1].status & Status.MOTOR_ENABLED
    assert not any(s.status & Status.WATCHDOG_TRIPPED for s in before)
    device.send(Heartbeat())
    last_sent = time.monotonic()
    tripped_at = None
    while time.monotonic() - last_sent < 1.0 and tripped_at is None:
        for f in device.poll():
            if isinstance(f, Sample) and f.status & Status.WATCHDOG_TRIPPED:
                tripped_at = time.monotonic()
                assert not f.status & Status.MOTOR_ENABLED
                break
        time.sleep(0.001)
    assert tripped_at is not None
    watchdog = device.hello.watchdog_ms * 1e-3 if device.hello else 0.2
    # Issue 5: within the watchdog period plus 50 ms, end to end through the pty.
    assert watchdog - 0.01 < tripped_at - last_sent < watchdog + 0.05


def test_out_of_range_commands_are_nacked_over_the_wire(device: VirtualDevice) -> None:
    device.handshake(1.0)
    ok = device.send(MotorCommand(MotorMode.VOLTAGE, 5.0, ramp_rate=20.0))
    bad = device.send(MotorCommand(MotorMode.FREQUENCY, 50.0, ramp_rate=1.0))
    frames = pump(device, 0.3)
    assert Ack(FrameType.MOTOR, ok) in [
        Ack(f.acked_type, f.acked_seq) for f in frames if isinstance(f, Ack)
    ]
    nacks = [f for f in frames if isinstance(f, Nack)]
    assert [(n.nacked_seq, n.reason) for n in nacks] == [(bad, NackReason.OUT_OF_RANGE)]
    assert device.rig.state.voltage_v == pytest.approx(5.0)


def test_the_queue_is_bounded_and_overflow_is_counted() -> None:
    dev = VirtualDevice(queue_size=100)
    with dev:
        dev.handshake(1.0)
        time.sleep(0.3)  # ~600 frames arrive, nobody polls
        stats = dev.stats()
        assert stats.queued == 100
        assert stats.frames_dropped == stats.frames_received - 100 - stats.frames_discarded
        assert stats.frames_discarded >= 1  # the HELLO (and what came before it)
        assert len(dev.poll()) == 100


def test_socketpair_transport_streams_in_process() -> None:
    with VirtualDevice(transport='socketpair') as dev:
        assert dev.port == 'socketpair'
        dev.handshake(1.0)
        samples = [f for f in pump(dev, 0.5) if isinstance(f, Sample)]
        assert len(samples) == pytest.approx(0.5 * FS, rel=0.1)
        assert dev.stats().decoder.frames_lost == 0
        pulled = dev.disconnect()
        with pytest.raises(DeviceLostError):
            poll_until_lost(dev, 1.0)
        assert dev.stats().lost_monotonic - pulled < 0.1


def test_a_missing_serial_port_raises_a_clear_error() -> None:
    dev = SerialDevice('/dev/ttyUSB_flapwing_missing')
    with pytest.raises(
        DeviceOpenError, match=r"device.port='/dev/ttyUSB_flapwing_missing'.*exist"
    ):
        dev.open()
    assert dev.state is DeviceState.CLOSED
    with pytest.raises(DeviceError, match='not open'):
        dev.send(Heartbeat())


def test_backends_are_chosen_by_device_backend(tmp_path: Path) -> None:
    assert set(DEVICE_BACKENDS) == {'serial', 'virtual', 'replay'}
    serial = make_device(DeviceConfig.from_mapping({'backend': 'serial', 'port': '/dev/ttyS9'}))
    assert isinstance(serial, SerialDevice)
    assert serial.port == '/dev/ttyS9'
    replay = make_device(DeviceConfig(backend='replay', port=str(tmp_path / 'x.bin')))
    assert isinstance(replay, ReplayDevice)
    virtual = make_device(DeviceConfig.from_mapping({'virtual.seed': 4, 'virtual.noise_scale': 0}))
    assert isinstance(virtual, VirtualDevice)
    assert virtual.rig.config.seed == 4
    with pytest.raises(ConfigError, match=r'device\.backend'):
        DeviceConfig(backend='can')


def test_serial_backend_on_the_standalone_virtual_rig_tool(tmp_path: Path) -> None:
    # The console script in its own process, the serial backend on its stable symlink; the
    # tool pulls the cable at 1.0 s and plugs it back 0.3 s later.
    link = tmp_path / 'rig'
    env = {**os.environ, 'PYTHONPATH': os.pathsep.join(sys.path)}
    cmd = [sys.executable, '-m', 'flapwing_rig.tools.virtual_rig', '--link', str(link),
           '--duration', '6', '--disconnect-at', '1.0', '--reconnect-after', '0.3']  # fmt: skip
    proc = subprocess.Popen(
        cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env
    )
    try:
        assert proc.stdout is not None
        path = proc.stdout.readline().strip()
        assert path == str(link)
        assert os.path.realpath(link).startswith('/dev/pts/')
        dev = SerialDevice(str(link))
        dev.open()
        assert dev.handshake(2.0).model == 'flapwing-virtual'
        with pytest.raises(DeviceLostError):
            poll_until_lost(dev, 3.0, beat=True)
        dev.close()
        # Reconnect with back-off until the tool offers a new pty behind the same path.
        for _ in range(50):
            try:
                dev.open()
                dev.handshake(0.5)
                break
            except DeviceError:
                dev.close()
                time.sleep(0.1)
        assert dev.state is DeviceState.OPEN
        assert dev.stats().opens == 2
        dev.close()
    finally:
        proc.terminate()
        proc.wait(10)
    assert proc.returncode == 0


# ------------------------------------------------------------------ issue 15: clean link start
def test_a_new_host_discards_the_backlog_of_a_device_that_kept_streaming(tmp_path: Path) -> None:
    from flapwing_rig.devices.pty_bridge import RigBridge

    link = tmp_path / 'rig-link'
    rig = VirtualRig(VirtualRigConfig(seed=2))
    with RigBridge(rig, link_path=link):
        old = SerialDevice(str(link))
        old.open()
        old.handshake(1.0)
        time.sleep(0.2)
        # The old host dies without a word: the device (pty kept open on its side) streams on
        # into the link, and the next host finds that backlog in front of its HELLO.
        old.close()
        time.sleep(0.3)
        new = SerialDevice(str(link))
        new.open()
        try:
            hello = new.handshake(1.0)
            t_answer = rig.time_s
            frames: list[DeviceFrame] = []
            deadline = time.monotonic() + 2.0
            while len(frames) < 20 and time.monotonic() < deadline:
                frames += new.poll()
                time.sleep(0.01)
            samples = [f for f in frames if isinstance(f, Sample)]
            assert len(samples) >= 10
            # What the link still held after pyserial's open (which flushes the kernel's input
            # buffer) went, with the HELLO: the rest of the 0.3 s the device streamed alone.
            assert new.stats().frames_discarded > 20
            # The first sample delivered was sent after the HELLO (by sequence) and taken
            # at most ~20 ms before the device answered (one bridge batch, scheduling).
            assert samples[0].seq == (hello.seq + 1) % 65536
            assert samples[0].device_time_us * 1e-6 >= t_answer - 0.02
            assert all((b.seq - a.seq) % 65536 == 1 for a, b in itertools.pairwise(samples))
        finally:
            new.close()


def test_a_vanished_port_reads_device_gone() -> None:
    with pytest.raises(DeviceOpenError, match=r'^device gone: device\.port='):
        SerialDevice('/dev/ttyUSB_flapwing_missing').open()


def test_a_pty_name_reused_by_another_process_reads_device_gone(tmp_path: Path) -> None:
    import serial

    from flapwing_rig.devices.pty_bridge import RigBridge

    link = tmp_path / 'rig-link'
    rig = VirtualRig(VirtualRigConfig(seed=2))
    with RigBridge(rig, link_path=link) as bridge:
        dev = SerialDevice(str(link))
        dev.open()
        dev.close()
        bridge.disconnect()
    # Another program's pty now sits behind the same name, locked by that program.
    master, slave = os.openpty()
    other = serial.Serial(os.ttyname(slave), exclusive=True)
    try:
        link.unlink(missing_ok=True)
        link.symlink_to(os.ttyname(slave))
        with pytest.raises(DeviceOpenError, match='device gone') as info:
            dev.open()
        assert 'in use' not in str(info.value)
        # A port this device never had, locked by someone else: "in use" (a second rig node).
        same = SerialDevice(str(link))
        with pytest.raises(DeviceOpenError, match='in use by another process'):
            same.open()
    finally:
        other.close()
        os.close(master)
        os.close(slave)
