"""``calibrate`` end to end: the virtual rig behind a pty, and the real firmware on emulated_mcu.

Processes as ``ros2 run`` starts them: the device (``virtual_rig`` or ``emulated_mcu``) plays a
virtual bench away from the defaults (``--bench``: gains 1.04 / 0.97, cross-talk 0.05 / -0.035,
offsets +10 / -20 mN) with known loads from ``--load-file``; a ``rig`` node opens it with the
serial backend; ``calibrate`` runs the default plan (config/calibration_plan.yaml, the motor step
included) and writes calibration.yaml. Then a new rig node loads the file
(``calibration_file``), tares, and each static load applied reads back on ``rig/wrench``.
"""

from __future__ import annotations

import subprocess
import time
import uuid
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import yaml

from support import REPO, ros2_run, spin_until, stop

RIG_YAML = REPO / 'src' / 'flapwing_rig' / 'config' / 'rig.yaml'
GAIN_X, GAIN_Z, XZ, ZX = 1.04, 0.97, 0.05, -0.035
KX, KZ = 200_000.0 * GAIN_X, 180_000.0 * GAIN_Z  # [counts/N] nominal x gain
FS = (0.4903325, 4.903325)  # [N] the default plan's largest load per axis
BENCH = {
    'bench': {
        'gain_x': GAIN_X,
        'gain_z': GAIN_Z,
        'crosstalk_xz': XZ,
        'crosstalk_zx': ZX,
        'offset_x_n': 0.01,
        'offset_z_n': -0.02,
    }
}


def _build_firmware() -> None:
    build = subprocess.run(
        ['make', '-s', '-C', str(REPO / 'firmware'), 'all'], capture_output=True, text=True
    )
    assert build.returncode == 0, build.stdout + build.stderr


class Setup:
    """Device process, rig node process, load file."""

    def __init__(self, tmp: Path, device: str) -> None:
        self.tmp, self.device = tmp, device
        self.ns = f'/cal_e2e_{uuid.uuid4().hex[:6]}'
        self.link = tmp / f'{device}-link'
        self.load_file = tmp / 'load.json'
        bench = tmp / 'bench.yaml'
        bench.write_text(yaml.safe_dump(BENCH))
        args = [
            '--link',
            str(self.link),
            '--bench',
            str(bench),
            '--load-file',
            str(self.load_file),
            '--seed',
            '5',
        ]
        if device == 'virtual_rig':
            args += ['--watchdog', '1.0']
        else:
            _build_firmware()
        self.dev_err = tmp / f'{device}.err'
        self.dev = ros2_run('flapwing_rig', device, *args, stderr=self.dev_err.open('w'))
        assert self.dev.stdout is not None
        line = self.dev.stdout.readline().strip()
        assert line == str(self.link), line + self.dev_err.read_text()
        self.rig: subprocess.Popen[str] | None = None

    def start_rig(self, *params: str, log: str = 'rig.log') -> None:
        ros_args = ['--params-file', str(RIG_YAML), '-r', f'__ns:={self.ns}']
        for p in (
            'device.backend:=serial',
            f'device.port:={self.link}',
            'autostart:=true',
            'watchdog_timeout_s:=1.0',
            'clock.resync_threshold_s:=1.0',
            *params,
        ):
            ros_args += ['-p', p]
        self.rig_log = self.tmp / log
        self.rig = ros2_run(
            'flapwing_rig', 'rig', ros_args=ros_args, stdout=self.rig_log.open('w')
        )
        deadline = time.monotonic() + 60.0
        while 'activated' not in self.rig_log.read_text():
            assert self.rig.poll() is None, self.rig_log.read_text()
            assert time.monotonic() < deadline, self.rig_log.read_text()
            time.sleep(0.1)

    def stop_rig(self) -> None:
        if self.rig is not None:
            stop(self.rig, timeout=10.0)
            self.rig = None

    def close(self) -> None:
        self.stop_rig()
        stop(self.dev, timeout=10.0)


@pytest.fixture(params=['virtual_rig', 'emulated_mcu'])
def setup(request: pytest.FixtureRequest, tmp_path: Path) -> Iterator[Setup]:
    s = Setup(tmp_path, request.param)
    try:
        yield s
    finally:
        s.close()


def _readback(ctx: Any, s: Setup) -> list[np.ndarray]:
    """Tare, then each static load on rig/wrench: the errors in % of full scale."""
    import rclpy
    from geometry_msgs.msg import WrenchStamped
    from rclpy.executors import SingleThreadedExecutor
    from std_srvs.srv import Trigger

    from flapwing_rig.devices.applied_load import AppliedLoad, write_applied_load
    from flapwing_sim.ros_common import sample_qos

    node = rclpy.create_node('readback', namespace=s.ns, context=ctx)
    ex = SingleThreadedExecutor(context=ctx)
    ex.add_node(node)
    got: list[tuple[int, float, float]] = []  # stamp [ns], thrust, lift

    def on_wrench(m: Any) -> None:
        stamp = m.header.stamp.sec * 1_000_000_000 + m.header.stamp.nanosec
        got.append((stamp, m.wrench.force.x, m.wrench.force.z))

    node.create_subscription(WrenchStamped, 'rig/wrench', on_wrench, sample_qos(20000))
    tare = node.create_client(Trigger, 'rig/tare')
    try:
        assert tare.wait_for_service(timeout_sec=10.0)
        assert spin_until(ex, lambda: len(got) > 50, timeout=10.0)
        future = tare.call_async(Trigger.Request())
        assert spin_until(ex, future.done, timeout=10.0)
        assert future.result().success, future.result().message
        errors = []
        for load in ((0.3, 0.0), (0.0, 3.0), (0.2, 2.0)):
            write_applied_load(s.load_file, AppliedLoad(*load))
            # samples stamped from 0.3 s after the load was applied, over 1 s (the stamps are
            # the device's sample times on this clock: a lagging subscriber does not matter)
            start = node.get_clock().now().nanoseconds + 300_000_000
            end = start + 1_000_000_000
            assert spin_until(ex, lambda end=end: bool(got) and got[-1][0] >= end, timeout=30.0)
            window = np.array([g[1:] for g in got if start <= g[0] < end])
            got.clear()
            assert len(window) > 50
            f = np.mean(window, axis=0)
            errors.append(100.0 * (f - np.asarray(load)) / np.asarray(FS))
        return errors
    finally:
        node.destroy_node()
        ex.shutdown(timeout_sec=1.0)


def test_calibrate_then_the_rig_reads_back_static_loads(setup: Setup, ros_context: Any) -> None:
    s = setup
    s.start_rig()
    out = s.tmp / 'calibration.yaml'
    t0 = time.monotonic()
    tool = ros2_run(
        'flapwing_rig',
        'calibrate',
        '--out',
        str(out),
        '--load-file',
        str(s.load_file),
        ros_args=['-r', f'__ns:={s.ns}'],
    )
    try:
        text, _ = tool.communicate(timeout=300.0)
    finally:
        if tool.poll() is None:
            stop(tool)
    wall = time.monotonic() - t0
    assert tool.returncode == 0, text
    # The default plan at the default dwell times: under 2 minutes of wall time.
    assert wall < 120.0, wall
    doc = yaml.safe_load(out.read_text())
    cal, fit = doc['calibration'], doc['fit']
    assert set(doc['uncertainty']) == set(cal)
    assert {'model', 'firmware', 'device_id'} <= set(doc['device'])
    np.testing.assert_allclose(cal['load_scale_n_per_count'], [1 / KX, 1 / KZ], rtol=0.005)
    assert fit['crosstalk_xz'] == pytest.approx(XZ, abs=0.005)
    assert fit['crosstalk_zx'] == pytest.approx(ZX, abs=0.005)
    # The virtual motor: f = 1.25 (V - 1) (MotorParams defaults); the steady frequency is the
    # plant's, so the map is within a few % (the crank's speed ripple, tachometer resolution).
    assert cal['motor_hz_per_v'] == pytest.approx(1.25, rel=0.05)
    assert cal['motor_deadband_v'] == pytest.approx(1.0, abs=0.2)
    # An existing file is never overwritten without --force.
    again = ros2_run(
        'flapwing_rig', 'calibrate', '--out', str(out), '--yes', ros_args=['-r', f'__ns:={s.ns}']
    )
    text2, _ = again.communicate(timeout=60.0)
    assert again.returncode == 2
    assert 'not overwritten' in text2
    # A rig node with the file reads back static loads within 0.5 % of full scale.
    s.stop_rig()
    # rig/wrench as block means of 20 samples (100 Hz): this Python subscriber keeps up
    s.start_rig(f'calibration_file:={out}', 'publish_decimation:=20', log='rig2.log')
    assert 'calibration from' in s.rig_log.read_text()
    for err in _readback(ros_context, s):
        assert np.all(np.abs(err) < 0.5), err
    # --check against the file: every plan load within tolerance.
    check = ros2_run(
        'flapwing_rig',
        'calibrate',
        '--check',
        str(out),
        '--load-file',
        str(s.load_file),
        ros_args=['-r', f'__ns:={s.ns}'],
    )
    text3, _ = check.communicate(timeout=200.0)
    assert check.returncode == 0, text3
    assert 'within 0.5 %' in text3
