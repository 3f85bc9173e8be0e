"""``calibrate`` end to end: the virtual rig behind a pty, and the real firmware on emulated_mcu.

Processes as ``ros2 run`` starts them: the device (``virtual_rig`` or ``emulated_mcu``) plays a
virtual bench away from the defaults (``--bench``: gains 1.04 / 0.97, cross-talk 0.05 / -0.035,
offsets +10 / -20 mN) with known loads from ``--load-file``; a ``rig`` node opens it with the
serial backend; ``calibrate`` runs the default plan (config/calibration_plan.yaml; the motor step
is checked in-process) and writes calibration.yaml. Then a new rig node loads the file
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
            # not about ACK timing: a loaded CI machine delays ACKs past the 0.5 s default
            'ack_timeout_s:=5.0',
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


def _mean_after_change(
    executor: Any,
    got: list[tuple[float, float]],
    previous: tuple[float, float],
    load: tuple[float, float],
    *,
    skip: int,
    count: int,
) -> np.ndarray:
    """The mean wrench once it has moved half-way from ``previous`` to ``load``.

    Waits for the first message past half-way on the axis that changes most (a delivery that
    lags behind on a loaded machine shows the old load first), skips ``skip`` messages (the
    mount settling) and averages the next ``count``.
    """
    axis = int(np.argmax(np.abs(np.subtract(load, previous))))
    half = 0.5 * (load[axis] + previous[axis])
    sign = 1.0 if load[axis] > previous[axis] else -1.0
    got.clear()

    def first() -> int | None:
        return next((i for i, g in enumerate(got) if sign * (g[axis] - half) > 0), None)

    assert spin_until(executor, lambda: first() is not None, timeout=60.0), got[-3:]
    i0 = first()
    assert i0 is not None
    assert spin_until(executor, lambda: len(got) >= i0 + skip + count, timeout=60.0)
    return np.mean(np.array(got[i0 + skip : i0 + skip + count]), axis=0)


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
    got: list[tuple[float, float]] = []  # thrust, lift
    node.create_subscription(
        WrenchStamped,
        'rig/wrench',
        lambda m: got.append((m.wrench.force.x, m.wrench.force.z)),
        sample_qos(20000),
    )
    tare = node.create_client(Trigger, 'rig/tare')
    try:
        assert tare.wait_for_service(timeout_sec=10.0)
        assert spin_until(ex, lambda: len(got) > 50, timeout=10.0)
        future = tare.call_async(Trigger.Request())
        assert spin_until(ex, future.done, timeout=90.0)
        assert future.result().success, future.result().message
        errors = []
        previous = (0.0, 0.0)
        for load in ((0.3, 0.0), (0.0, 3.0), (0.2, 2.0)):
            write_applied_load(s.load_file, AppliedLoad(*load))
            # 100 Hz block means: skip 0.2 s, average 1 s
            f = _mean_after_change(ex, got, previous, load, skip=20, count=100)
            previous = load
            errors.append(100.0 * (f - np.asarray(load)) / np.asarray(FS))
        return errors
    finally:
        node.destroy_node()
        ex.shutdown(timeout_sec=1.0)


# Three processes at 2 kHz plus the tool: about 2 minutes on an idle machine, 10 on a loaded one.
@pytest.mark.timeout(1500)
def test_calibrate_then_the_rig_reads_back_static_loads(setup: Setup, ros_context: Any) -> None:
    s = setup
    s.start_rig()
    out = s.tmp / 'calibration.yaml'
    t0 = time.monotonic()
    # The motor step is checked in-process (tests/ros/test_calibrate_tool.py): across
    # processes on a loaded 2-core CI machine the rig node fell 10 s behind the device's
    # stream while the motor ran and tripped no_ack (the ACK waited behind the backlog).
    tool = ros2_run(
        'flapwing_rig',
        'calibrate',
        '--out',
        str(out),
        '--skip-motor',
        '--settle-timeout',
        '60',
        '--load-file',
        str(s.load_file),
        ros_args=['-r', f'__ns:={s.ns}'],
    )
    try:
        text, _ = tool.communicate(timeout=900.0)
    finally:
        if tool.poll() is None:
            stop(tool)
    wall = time.monotonic() - t0
    assert tool.returncode == 0, text
    # Wall time of the default plan (target: under 2 minutes on an idle machine); reported,
    # not asserted (no timed tests: a loaded CI machine delivers the counts seconds late).
    print(f'calibrate ({s.device}): default plan in {wall:.1f} s wall time')
    doc = yaml.safe_load(out.read_text())
    cal, fit = doc['calibration'], doc['fit']
    assert set(doc['uncertainty']) == set(cal)
    assert {'model', 'firmware', 'device_id'} <= set(doc['device'])
    np.testing.assert_allclose(cal['load_scale_n_per_count'], [1 / KX, 1 / KZ], rtol=0.005)
    assert fit['crosstalk_xz'] == pytest.approx(XZ, abs=0.005)
    assert fit['crosstalk_zx'] == pytest.approx(ZX, abs=0.005)
    # An existing file is never overwritten without --force.
    again = ros2_run(
        'flapwing_rig', 'calibrate', '--out', str(out), '--yes', ros_args=['-r', f'__ns:={s.ns}']
    )
    text2, _ = again.communicate(timeout=300.0)
    assert again.returncode == 2
    assert 'not overwritten' in text2
    # A rig node with the file reads back static loads within 0.5 % of full scale.
    s.stop_rig()
    # rig/wrench as block means of 20 samples (100 Hz): this Python subscriber keeps up
    s.start_rig(
        f'calibration_file:={out}',
        'publish_decimation:=20',
        'tare.timeout_s:=60.0',
        log='rig2.log',
    )
    assert 'calibration from' in s.rig_log.read_text()
    for err in _readback(ros_context, s):
        assert np.all(np.abs(err) < 0.5), err
    # --check against the file: every plan load within tolerance.
    check_plan = s.tmp / 'check_plan.yaml'  # fewer points than the calibration's
    check_plan.write_text(
        '- {axis: x, value: 50, unit: g}\n- {axis: zero}\n- {axis: z, value: 500, unit: g}\n'
        '- {axis: zero}\n- {force: [20, 200], unit: g}\n- {axis: zero}\n'
    )
    check = ros2_run(
        'flapwing_rig',
        'calibrate',
        '--check',
        str(out),
        '--plan',
        str(check_plan),
        '--settle-timeout',
        '60',
        '--load-file',
        str(s.load_file),
        ros_args=['-r', f'__ns:={s.ns}'],
    )
    text3, _ = check.communicate(timeout=900.0)
    assert check.returncode == 0, text3
    assert 'within 0.5 %' in text3
