"""The ``calibrate`` tool against the rig node in-process on a virtual bench away from defaults.

The bench (the rig node's ``device.virtual.sensor.*``): gains 1.04 / 0.97 of the nominal
counts/N, cross-talk 0.05 / -0.035 (nominal 0.03 / -0.02), offsets shifted by 10 mN / -20 mN
worth of counts; the loads come from the device's load file (``device.virtual.load_file``).
"""

from __future__ import annotations

import math
import time
import uuid
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import yaml

from support import spin_until

RATE = 500  # [Hz] the device, the node and the tool share this process (as test_rig_node.py)
KX, KZ = 200_000.0 * 1.04, 180_000.0 * 0.97  # [counts/N]
XZ, ZX = 0.05, -0.035
OX, OZ = 12_000.0 + 0.01 * KX, -8_500.0 - 0.02 * KZ  # [counts]
FS = (0.4903325, 4.903325)  # [N] the default plan's largest load per axis (50 g, 500 g)


def bench_params(load_file: Path, **extra: Any) -> dict[str, Any]:
    """Rig node parameters of the test bench."""
    return {
        'device.virtual.seed': 3,
        'device.virtual.firmware.sample_rate_hz': RATE,
        'device.virtual.sensor.counts_per_newton_x': KX,
        'device.virtual.sensor.counts_per_newton_z': KZ,
        'device.virtual.sensor.crosstalk_xz': XZ,
        'device.virtual.sensor.crosstalk_zx': ZX,
        'device.virtual.sensor.offset_x_counts': OX,
        'device.virtual.sensor.offset_z_counts': OZ,
        'device.virtual.load_file': str(load_file),
        'watchdog_timeout_s': 0.5,
        **extra,
    }


@pytest.fixture
def namespace() -> str:
    return f'/caltest_{uuid.uuid4().hex[:8]}'


def _rig(ctx: Any, executor: Any, namespace: str, params: dict[str, Any]) -> Any:
    from rclpy.lifecycle import TransitionCallbackReturn
    from rclpy.parameter import Parameter

    from flapwing_rig.nodes.rig import RigNode

    node = RigNode(
        context=ctx,
        namespace=namespace,
        parameter_overrides=[Parameter(k, value=v) for k, v in params.items()],
    )
    executor.add_node(node)
    assert node.trigger_configure() == TransitionCallbackReturn.SUCCESS
    assert node.trigger_activate() == TransitionCallbackReturn.SUCCESS
    return node


def _tool(ctx: Any, executor: Any, namespace: str) -> Any:
    import rclpy

    node = rclpy.create_node(f'calibrate_{uuid.uuid4().hex[:6]}', namespace=namespace, context=ctx)
    executor.add_node(node)
    return node


def _run(node: Any, executor: Any, *argv: str) -> int:
    from flapwing_rig.tools.calibrate import build_parser, run

    return run(build_parser().parse_args(list(argv)), node, executor)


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


def test_calibration_recovers_the_bench_and_the_file_reads_back_loads(
    ros_context: Any, executor: Any, namespace: str, tmp_path: Path
) -> None:
    from std_srvs.srv import Trigger

    from flapwing_rig.devices.applied_load import AppliedLoad, write_applied_load

    load_file = tmp_path / 'load.json'
    out = tmp_path / 'calibration.yaml'
    rig = _rig(ros_context, executor, namespace, bench_params(load_file))
    tool = _tool(ros_context, executor, namespace)
    t0 = time.monotonic()
    rc = _run(tool, executor, '--out', str(out), '--load-file', str(load_file), '--skip-motor')
    assert rc == 0
    print(f'calibrate (in-process, {RATE} Hz, no motor step): {time.monotonic() - t0:.1f} s')
    doc = yaml.safe_load(out.read_text())
    cal, unc = doc['calibration'], doc['uncertainty']
    assert set(unc) == set(cal)
    assert doc['device']['model'] == 'flapwing-virtual'
    assert doc['device']['firmware'] == '1.0.0'
    assert len(doc['points']) == 11
    assert all(len(p['residual_pct_fs']) == 2 for p in doc['points'])
    # Targets: scales within 0.5 % of the truth, cross-talk within 0.005.
    np.testing.assert_allclose(cal['load_scale_n_per_count'], [1 / KX, 1 / KZ], rtol=0.005)
    assert doc['fit']['crosstalk_xz'] == pytest.approx(XZ, abs=0.005)
    assert doc['fit']['crosstalk_zx'] == pytest.approx(ZX, abs=0.005)
    truth_m = np.linalg.inv(np.array([[1.0, XZ], [ZX, 1.0]])).ravel()
    np.testing.assert_allclose(cal['crosstalk_matrix'], truth_m, atol=0.005)
    assert cal['flap_scale_rad_per_count'] == pytest.approx(2 * math.pi / 16384, rel=0.005)
    assert cal['flap_offset_counts'] == pytest.approx(40.0, abs=1.0)
    assert doc['fit']['hysteresis_pct_fs'] is not None
    # The rig node loads the file (a second rig on the same bench) and reads loads back.
    rig.destroy_node()
    executor.remove_node(rig)
    write_applied_load(load_file, AppliedLoad())
    rig2 = _rig(
        ros_context, executor, namespace, bench_params(load_file, calibration_file=str(out))
    )
    assert rig2.config.calibration.load_scale_n_per_count == tuple(cal['load_scale_n_per_count'])
    tool.destroy_node()
    executor.remove_node(tool)
    tool = _tool(ros_context, executor, namespace)
    tare = tool.create_client(Trigger, 'rig/tare')
    assert tare.wait_for_service(timeout_sec=5.0)
    spin_until(executor, lambda: rig2.samples_processed > RATE, timeout=5.0)
    future = tare.call_async(Trigger.Request())
    assert spin_until(executor, future.done, timeout=10.0)
    assert future.result().success, future.result().message
    from geometry_msgs.msg import WrenchStamped

    from flapwing_sim.ros_common import sample_qos

    got: list[tuple[float, float]] = []
    tool.create_subscription(
        WrenchStamped,
        'rig/wrench',
        lambda m: got.append((m.wrench.force.x, m.wrench.force.z)),
        sample_qos(4096),
    )
    previous = (0.0, 0.0)
    for load in ((0.3, 0.0), (0.0, 3.0), (0.2, 2.0)):
        write_applied_load(load_file, AppliedLoad(*load))
        f = _mean_after_change(executor, got, previous, load, skip=RATE // 5, count=RATE)
        previous = load
        err_pct = 100.0 * (f - np.asarray(load)) / np.asarray(FS)
        assert np.all(np.abs(err_pct) < 0.5), (load, f, err_pct)
    rig2.destroy_node()


def test_offsets_lie_within_three_standard_errors(
    ros_context: Any, executor: Any, namespace: str, tmp_path: Path
) -> None:
    """Offsets against the truth: the bench's linear drift on, its random walk off.

    With the random walk on, the offset at device time 0 carries the walk before the first
    point, which no point observes (the fit's errors cover white noise and linear drift).
    """
    load_file = tmp_path / 'load.json'
    out = tmp_path / 'calibration.yaml'
    params = bench_params(
        load_file, **{'device.virtual.sensor.random_walk_counts_per_sqrt_s': 0.0}
    )
    _rig(ros_context, executor, namespace, params)
    tool = _tool(ros_context, executor, namespace)
    plan = tmp_path / 'plan.yaml'
    plan.write_text(
        yaml.safe_dump(
            {
                'zero_dwell_s': 1.0,
                'dwell_s': 0.8,
                'points': [
                    {'axis': 'x', 'value': 50, 'unit': 'g'},
                    {'axis': 'zero'},
                    {'axis': 'z', 'value': 500, 'unit': 'g'},
                    {'axis': 'zero'},
                    {'force': [50, 500], 'unit': 'g'},
                    {'axis': 'zero'},
                ],
            }
        )
    )
    assert (
        _run(tool, executor, '--out', str(out), '--load-file', str(load_file), '--plan', str(plan))
        == 0
    )
    fit = yaml.safe_load(out.read_text())['fit']
    off, se = np.array(fit['offset_t0_counts']), np.array(fit['offset_t0_se_counts'])
    assert np.all(np.abs(off - [OX, OZ]) <= 3.0 * se), (off - [OX, OZ], se)
    np.testing.assert_allclose(
        fit['drift_counts_per_s'], [20.0, -15.0], atol=3.0 * np.max(fit['drift_se']) + 1.0
    )


def test_bad_input_is_refused_and_nothing_is_overwritten(
    ros_context: Any, executor: Any, namespace: str, tmp_path: Path
) -> None:
    from flapwing_rig.tools.calibrate import RigLink, StepError, _measure

    load_file = tmp_path / 'load.json'
    out = tmp_path / 'calibration.yaml'
    tool = _tool(ros_context, executor, namespace)
    # No rig node: exit 3.
    assert _run(tool, executor, '--out', str(out), '--yes', '--wait-rig', '1') == 3
    # Both watchdogs relaxed: the motor must keep running while _measure spins (a starved
    # executor on a loaded machine let the 0.2 s device watchdog stop it)
    relaxed = {'watchdog_timeout_s': 5.0, 'device.virtual.firmware.watchdog_s': 5.0}
    rig = _rig(ros_context, executor, namespace, bench_params(load_file, **relaxed))
    # A plan that cannot determine the matrix: exit 2 before any step.
    plan = tmp_path / 'plan.yaml'
    plan.write_text('- {axis: x, value: 10, unit: g}\n- {axis: x, value: 20, unit: g}\n')
    assert _run(tool, executor, '--out', str(out), '--yes', '--plan', str(plan)) == 2
    plan.write_text('- {axis: x, value: -10, unit: g}\n')
    assert _run(tool, executor, '--out', str(out), '--yes', '--plan', str(plan)) == 2
    assert not out.exists()
    # An existing file is not overwritten without --force.
    out.write_text('precious\n')
    assert _run(tool, executor, '--out', str(out), '--load-file', str(load_file)) == 2
    assert out.read_text() == 'precious\n'
    # A load step while the motor runs is refused.
    link = RigLink(tool, executor)
    link.spin(0.3)
    for _ in range(5):
        link.command(0)  # STOP arms
        link.spin(0.05)
    link.spin(0.5, refresh=lambda: link.command(1, 3.0))
    assert rig.device.rig.state.motor_enabled
    with pytest.raises(StepError, match='motor is running'):
        _measure(link, '20 g on +x', 0.5, 5.0, load_step=True)
    link.command(0)
    link.spin(0.1)


def test_missing_or_malformed_calibration_file_refuses_to_configure(
    ros_context: Any, executor: Any, namespace: str, tmp_path: Path
) -> None:
    from rclpy.lifecycle import TransitionCallbackReturn
    from rclpy.parameter import Parameter

    from flapwing_rig.nodes.rig import RigNode
    from flapwing_rig.nodes.rig_params import apply_calibration_file

    bad = tmp_path / 'bad.yaml'
    cases = {
        tmp_path / 'missing.yaml': 'does not exist',
        bad: 'calibration.crosstalk_matrix',
    }
    bad.write_text('calibration:\n  crosstalk_matrix: [1.0, 0.0]\n')
    for path, expected in cases.items():
        params = bench_params(tmp_path / 'load.json', calibration_file=str(path))
        node = RigNode(
            context=ros_context,
            namespace=namespace,
            parameter_overrides=[Parameter(k, value=v) for k, v in params.items()],
        )
        executor.add_node(node)
        assert node.trigger_configure() == TransitionCallbackReturn.FAILURE
        assert node.device is None
        with pytest.raises(ValueError, match=expected) as info:
            apply_calibration_file(node.config)
        assert str(path) in str(info.value)
        node.destroy_node()
        executor.remove_node(node)
    bad.write_text('calibration:\n  crosstalk_matrix: [1.0, 2.0, 0.5, 1.0]\n  colour: red\n')
    node = RigNode(
        context=ros_context,
        namespace=namespace,
        parameter_overrides=[Parameter('calibration_file', value=str(bad))],
    )
    with pytest.raises(ValueError, match=r'calibration\.colour is unknown'):
        apply_calibration_file(node.config)
    bad.write_text('calibration:\n  crosstalk_matrix: [1.0, 2.0, 0.5, 1.0]\n')
    with pytest.raises(ValueError, match='singular'):
        apply_calibration_file(node.config)
    node.destroy_node()


def test_motor_step_recovers_the_feed_forward_map(
    ros_context: Any, executor: Any, namespace: str, tmp_path: Path
) -> None:
    """The virtual motor: f = 1.25 (V - 1) above the dead band (MotorParams defaults)."""
    load_file = tmp_path / 'load.json'
    out = tmp_path / 'calibration.yaml'
    # Watchdogs and ACK timeout relaxed: not about them (a starved in-process executor on a
    # loaded machine tripped the 0.5 s ones while the motor ran)
    relaxed = {
        'watchdog_timeout_s': 5.0,
        'device.virtual.firmware.watchdog_s': 5.0,
        'ack_timeout_s': 5.0,
    }
    rig = _rig(ros_context, executor, namespace, bench_params(load_file, **relaxed))
    tool = _tool(ros_context, executor, namespace)
    plan = tmp_path / 'plan.yaml'
    plan.write_text(
        yaml.safe_dump(
            {
                'zero_dwell_s': 0.5,
                'dwell_s': 0.5,
                'points': [
                    {'axis': 'x', 'value': 50, 'unit': 'g'},
                    {'axis': 'z', 'value': 500, 'unit': 'g'},
                    {'axis': 'zero'},
                ],
                'motor': {'voltages_v': [3.0, 5.0, 6.0], 'settle_s': 1.5, 'dwell_s': 1.0},
            }
        )
    )
    assert (
        _run(tool, executor, '--out', str(out), '--load-file', str(load_file), '--plan', str(plan))
        == 0
    )
    doc = yaml.safe_load(out.read_text())
    cal, unc = doc['calibration'], doc['uncertainty']
    assert cal['motor_hz_per_v'] == pytest.approx(1.25, rel=0.01)
    assert cal['motor_deadband_v'] == pytest.approx(1.0, abs=0.05)
    assert unc['motor_hz_per_v'] is not None
    assert [s['voltage_v'] for s in doc['motor']['steps']] == [3.0, 5.0, 6.0]
    # the motor is stopped and the rig disarmed again afterwards
    assert spin_until(executor, lambda: not rig.device.rig.state.motor_enabled, timeout=5.0)
    assert not rig.supervisor.armed
