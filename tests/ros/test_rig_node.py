"""The rig lifecycle node in-process, on the virtual backend through a pty (the serial path).

Ground truth comes from the emulated rig object itself (``node.device.rig.state``), so the tests
check what the motor did, not only what the node believes.
"""

from __future__ import annotations

import math
import time
import uuid
from collections.abc import Callable
from typing import Any

import numpy as np
import pytest

from support import spin_until

WATCHDOG_S = 0.2
RATE = 500  # [Hz] device sample rate in these in-process tests


class Probe:
    """A test node: subscribes the rig's topics, publishes motor commands, calls services."""

    def __init__(self, ctx: Any, executor: Any, namespace: str) -> None:
        import rclpy
        from diagnostic_msgs.msg import DiagnosticArray
        from flapwing_msgs.msg import CycleMetrics, FlapState, MotorCommand, Power
        from geometry_msgs.msg import WrenchStamped
        from std_srvs.srv import Trigger

        from flapwing_sim.ros_common import cycle_qos, sample_qos

        self.node = rclpy.create_node('probe', namespace=namespace, context=ctx)
        executor.add_node(self.node)
        self.executor = executor
        self.wrench: list[Any] = []
        self.flap: list[Any] = []
        self.power: list[Any] = []
        self.cycles: list[Any] = []
        self.diagnostics: list[Any] = []
        n = self.node
        n.create_subscription(WrenchStamped, 'rig/wrench', self.wrench.append, sample_qos())
        n.create_subscription(FlapState, 'rig/flap_state', self.flap.append, sample_qos())
        n.create_subscription(Power, 'rig/power', self.power.append, sample_qos())
        n.create_subscription(CycleMetrics, 'rig/cycle', self.cycles.append, cycle_qos())
        n.create_subscription(DiagnosticArray, '/diagnostics', self.diagnostics.append, 10)
        self._cmd_pub = n.create_publisher(MotorCommand, 'rig/motor_command', cycle_qos())
        self._msg_type = MotorCommand
        self.tare = n.create_client(Trigger, 'rig/tare')
        self.stop = n.create_client(Trigger, 'rig/stop')
        self._trigger = Trigger
        self.last_command_t = -math.inf

    def command(self, mode: int, value: float = 0.0, ramp: float = 0.0) -> None:
        self._cmd_pub.publish(self._msg_type(mode=mode, value=value, ramp_rate=ramp))
        self.last_command_t = time.monotonic()

    def arm(self, node: Any, timeout: float = 5.0) -> None:
        """Send STOP (the rig starts disarmed) and wait until the rig is armed."""
        self.command(0)
        assert spin_until(self.executor, lambda: node.supervisor.armed, timeout=timeout)

    def drive(
        self,
        seconds: float,
        mode: int,
        value: float,
        ramp: float = 0.0,
        *,
        until: Callable[[], bool] | None = None,
        period: float = 0.05,
    ) -> bool:
        """Spin for ``seconds``, refreshing the command every ``period`` (20 Hz)."""
        deadline = time.monotonic() + seconds
        next_t = 0.0
        while time.monotonic() < deadline:
            if time.monotonic() >= next_t:
                self.command(mode, value, ramp)
                next_t = time.monotonic() + period
            self.executor.spin_once(timeout_sec=0.005)
            if until is not None and until():
                return True
        return until is None

    def spin(self, seconds: float) -> None:
        deadline = time.monotonic() + seconds
        while time.monotonic() < deadline:
            self.executor.spin_once(timeout_sec=0.01)

    def call(self, client: Any, timeout: float = 5.0) -> Any:
        assert client.wait_for_service(timeout_sec=timeout)
        future = client.call_async(self._trigger.Request())
        assert spin_until(self.executor, future.done, timeout=timeout)
        return future.result()


@pytest.fixture
def namespace() -> str:
    return f'/rigtest_{uuid.uuid4().hex[:8]}'


@pytest.fixture
def make_rig(ros_context: Any, executor: Any, namespace: str) -> Callable[..., Any]:
    """Build a RigNode on the virtual backend with parameter overrides (name=value)."""

    def make(**params: Any) -> Any:
        from rclpy.parameter import Parameter

        from flapwing_rig.nodes.rig import RigNode

        defaults: dict[str, Any] = {
            'device.virtual.seed': 3,
            # The emulator, its reader, the node and the probe share one Python process here:
            # 500 Hz keeps it light; 2 kHz is covered across processes (tests/e2e).
            'device.virtual.firmware.sample_rate_hz': RATE,
            'publish_decimation': 1,
            'state_decimation': 1,
            'watchdog_timeout_s': WATCHDOG_S,
        }
        defaults.update(params)
        overrides = [Parameter(k.replace('__', '.'), value=v) for k, v in defaults.items()]
        node = RigNode(context=ros_context, namespace=namespace, parameter_overrides=overrides)
        executor.add_node(node)
        return node

    return make


@pytest.fixture
def probe(ros_context: Any, executor: Any, namespace: str) -> Probe:
    return Probe(ros_context, executor, namespace)


def _activate(node: Any) -> None:
    from rclpy.lifecycle import TransitionCallbackReturn

    assert node.trigger_configure() == TransitionCallbackReturn.SUCCESS
    assert node.trigger_activate() == TransitionCallbackReturn.SUCCESS


def _rig_state(node: Any) -> Any:
    return node.device.rig.state


def test_lifecycle_transitions_through_the_standard_services(make_rig: Any, probe: Probe) -> None:
    from lifecycle_msgs.msg import Transition
    from lifecycle_msgs.srv import ChangeState, GetState

    from flapwing_rig.nodes.rig import LinkState

    # Not about the watchdogs (RELAXED below): a starved in-process executor tripped the 0.2 s
    # device watchdog while the motor was to be running (a fresh-clone CI run, 1 of 4).
    node = make_rig(**RELAXED)
    get_state = probe.node.create_client(GetState, 'rig/get_state')
    change = probe.node.create_client(ChangeState, 'rig/change_state')
    assert get_state.wait_for_service(timeout_sec=5.0)

    def state() -> str:
        fut = get_state.call_async(GetState.Request())
        assert spin_until(probe.executor, fut.done, timeout=5.0)
        return str(fut.result().current_state.label)

    def transition(tid: int) -> bool:
        fut = change.call_async(ChangeState.Request(transition=Transition(id=tid)))
        assert spin_until(probe.executor, fut.done, timeout=5.0)
        return bool(fut.result().success)

    # Unconfigured: no device I/O at all.
    assert state() == 'unconfigured'
    assert node.device is None
    assert transition(Transition.TRANSITION_CONFIGURE)
    assert state() == 'inactive'
    assert node.link is LinkState.UP
    # Inactive: the device streams into the node, nothing is published.
    assert spin_until(probe.executor, lambda: node.samples_processed > 100, timeout=5.0)
    assert probe.wrench == []
    assert transition(Transition.TRANSITION_ACTIVATE)
    assert state() == 'active'
    n0, t0 = node.samples_processed, time.monotonic()
    probe.spin(0.5)
    rate = (node.samples_processed - n0) / (time.monotonic() - t0)
    # The node keeps up with the device (the queue absorbs batching jitter).
    assert rate == pytest.approx(RATE, rel=0.15)
    assert len(probe.wrench) > 0.3 * RATE
    assert len(probe.flap) > 0.3 * RATE
    assert len(probe.power) > 0.3 * RATE
    w = probe.wrench[-1]
    assert w.header.frame_id == 'base_link'
    # At rest the calibrated, exactly inverted sensor reads ~0 (noise 2 mN, drift << 1 mN/s).
    thrust = np.array([m.wrench.force.x for m in probe.wrench])
    assert abs(thrust.mean()) < 0.003
    # Stamps are one device sample period apart (device clock, not arrival times).
    stamps = np.array([m.header.stamp.sec * 10**9 + m.header.stamp.nanosec for m in probe.wrench])
    assert np.all(np.diff(stamps) > 0)
    assert np.median(np.diff(stamps)) == 1_000_000_000 // RATE
    # Deactivate stops the motor (it was running).
    probe.arm(node)
    assert probe.drive(5.0, 1, 6.0, 20.0, until=lambda: _rig_state(node).voltage_v >= 6.0)
    probe.drive(0.3, 1, 6.0, 20.0)  # the probe shares the thread: let it catch up
    assert _rig_state(node).motor_enabled
    # (on a loaded machine the probe's queue lags: wait for the messages of the steady state)
    assert probe.drive(5.0, 1, 6.0, 20.0, until=lambda: abs(probe.power[-1].voltage - 6.0) < 0.05)
    # Electrical power is V * I (here a block mean of V * I: equal to the product of the block
    # means within the sense noise, 10 mV and 20 mA); mechanical power is not estimated.
    p = probe.power[-1]
    assert p.voltage == pytest.approx(6.0, abs=0.05)
    assert p.current > 0.5  # friction alone takes 4.8 W
    assert p.electrical == pytest.approx(p.voltage * p.current, rel=1e-2)
    assert math.isnan(p.mechanical)
    assert transition(Transition.TRANSITION_DEACTIVATE)
    probe.spin(0.05)
    assert not _rig_state(node).motor_enabled
    assert state() == 'inactive'
    assert transition(Transition.TRANSITION_CLEANUP)
    assert state() == 'unconfigured'
    assert node.device is None
    assert transition(Transition.TRANSITION_UNCONFIGURED_SHUTDOWN)
    assert state() == 'finalized'


def test_autostart_configures_activates_and_reports_diagnostics(
    make_rig: Any, probe: Probe
) -> None:
    node = make_rig(autostart=True, diagnostics_period_s=1.0)
    assert spin_until(probe.executor, lambda: len(probe.flap) > 50, timeout=5.0)
    assert node.active

    def device_status() -> Any:
        for arr in reversed(probe.diagnostics):
            for status in arr.status:
                if status.name.endswith(': device') and node.get_name() in status.name:
                    values = {kv.key: kv.value for kv in status.values}
                    if values.get('frame_rate_hz', 'nan') != 'nan':
                        return status
        return None

    assert spin_until(probe.executor, lambda: device_status() is not None, timeout=3.0)
    probe.diagnostics.clear()
    assert spin_until(probe.executor, lambda: device_status() is not None, timeout=3.0)
    status = device_status()
    values = {kv.key: kv.value for kv in status.values}
    # Measured over one 1 s diagnostics period: the device rate within the pacing/batching
    # jitter (4 ms batches) and report-timer jitter; a 0.1-0.2 s stall of this shared
    # in-process executor on a loaded 2-core machine shifts a window's count by up to 20 %.
    assert float(values['frame_rate_hz']) == pytest.approx(RATE, rel=0.2)
    assert values['frames_lost'] == '0'
    assert values['rejected.bad_crc'] == '0'
    assert values['link'] == 'up'
    assert values['model'] == 'flapwing-virtual'
    assert status.level == b'\x00'


def test_a_command_over_the_limits_is_refused_and_the_motor_state_is_unchanged(
    make_rig: Any, probe: Probe
) -> None:
    node = make_rig()
    _activate(node)
    probe.arm(node)
    assert probe.drive(5.0, 1, 6.0, 20.0, until=lambda: _rig_state(node).voltage_v >= 6.0)
    before = _rig_state(node)
    nacks_before = node.device.rig.stats.nacks
    for mode, value, ramp in [(1, 12.0, 5.0), (1, 6.0, 50.0), (2, 11.0, 1.0)]:
        probe.command(mode, value, ramp)
        probe.spin(0.02)
        probe.command(1, 6.0, 20.0)  # the controller's own refresh keeps going
        probe.spin(0.02)
    rejected = node.supervisor.rejected
    assert rejected['voltage_range'] == 1
    assert rejected['ramp_range'] == 1
    assert rejected['frequency_range'] == 1
    after = _rig_state(node)
    assert after.motor_enabled
    assert after.voltage_v == pytest.approx(before.voltage_v)
    assert node.supervisor.command.value == 6.0
    # Nothing over the limits reached the device (it would have NACKed or obeyed).
    assert node.device.rig.stats.nacks == nacks_before


def test_the_watchdog_stops_the_motor_when_commands_stop(make_rig: Any, probe: Probe) -> None:
    # Fewer rig/wrench messages (block means of 10): the probe and the node share one Python
    # executor here, and the test is about the watchdog's latency, not the stream.
    node = make_rig(publish_decimation=10)
    _activate(node)
    probe.arm(node)
    assert probe.drive(5.0, 1, 6.0, 20.0, until=lambda: _rig_state(node).voltage_v >= 6.0)
    assert spin_until(probe.executor, lambda: not _rig_state(node).motor_enabled, timeout=2.0)
    # Measured on the node's own clock: from the last command it received (supervisor) to its
    # trip (poll timer, 100 Hz). Within the watchdog period plus 2 x 50 ms, never earlier.
    latency = node.last_trip_monotonic - node.supervisor.last_command_monotonic
    assert WATCHDOG_S <= latency <= WATCHDOG_S + 0.1, latency
    assert node.supervisor.trips['command_timeout'] == 1
    assert not node.supervisor.armed
    assert node.device.rig.stats.watchdog_trips == 0  # the node's STOP, not the device's own


def test_a_pulled_cable_stops_the_motor_and_the_node_reconnects(
    make_rig: Any, probe: Probe
) -> None:
    from flapwing_rig.nodes.rig import LinkState

    node = make_rig()
    _activate(node)
    probe.arm(node)
    assert probe.drive(5.0, 2, 5.0, 10.0, until=lambda: _rig_state(node).frequency_hz > 4.0)
    device = node.device
    pulled = device.disconnect()
    assert not device.rig.state.motor_enabled  # the firmware stops at once on link loss
    assert probe.drive(2.0, 2, 5.0, 10.0, until=lambda: not node.supervisor.running)
    assert node.link is not LinkState.UP
    # The loss is detected (reader thread) and the node counts the motor stopped (its own
    # trip time) within 2 x 100 ms of the pull.
    assert device.stats().lost_monotonic - pulled < 0.2
    assert node.last_trip_monotonic - pulled < 0.2
    assert node.supervisor.trips['device_lost'] == 1
    # It reconnects on its own (back-off 0.1 s), while the controller keeps refreshing.
    assert probe.drive(5.0, 2, 5.0, 10.0, until=lambda: node.link is LinkState.UP)
    assert node.reconnects == 1
    probe.flap.clear()
    # streaming again (0.5 s of samples at RATE; waited for up to 3 s, as a loaded machine
    # once delivered 97 in the first 0.5 s)
    assert probe.drive(3.0, 2, 5.0, 10.0, until=lambda: len(probe.flap) > 100)
    # ... but the motor is not resumed, neither by the same command nor by a different one:
    # the rig is disarmed until a STOP command.
    assert not _rig_state(node).motor_enabled
    assert probe.drive(0.5, 2, 5.5, 10.0, until=lambda: _rig_state(node).motor_enabled) is False
    assert node.supervisor.rejected['disarmed'] > 0
    # (then its first samples on the new link showed the device's own latch)
    assert node.supervisor.disarm_reason in ('device_lost', 'device_watchdog')
    probe.arm(node)
    assert probe.drive(5.0, 2, 5.0, 10.0, until=lambda: _rig_state(node).motor_enabled)


@pytest.mark.parametrize('mode', ['device', 'host'])
def test_tare_zeroes_the_mean_load_within_the_noise(
    make_rig: Any, probe: Probe, mode: str
) -> None:
    # Wrong offsets on purpose: untared, the loads read ~(+60, -47) mN at rest.
    node = make_rig(
        **{
            'calibration.load_offset_counts': [0.0, 0.0],
            'tare.mode': mode,
            'tare.samples': 100,
        }
    )
    _activate(node)
    probe.spin(0.3)
    before = np.array([[m.wrench.force.x, m.wrench.force.z] for m in probe.wrench])
    assert abs(before[:, 0].mean()) > 0.05
    resp = probe.call(probe.tare)
    assert resp.success, resp.message
    assert mode in resp.message
    # Judge the samples the node stamped after the answer, plus 0.1 s (the node's own stamp of
    # its newest sample, not the probe's clock: the probe's queue may lag on a loaded machine).
    done_ns = node.clock_map._last_ns + 100_000_000

    def stamp(m: Any) -> int:
        return int(m.header.stamp.sec * 10**9 + m.header.stamp.nanosec)

    assert spin_until(
        probe.executor,
        lambda: sum(stamp(m) > done_ns for m in probe.wrench[-300:]) > 150,
        timeout=10.0,
    )
    after = np.array(
        [[m.wrench.force.x, m.wrench.force.z] for m in probe.wrench if stamp(m) > done_ns]
    )
    assert len(after) > 100
    # Tolerance: the noise level. The virtual load cell has 2 mN white noise per sample (plus
    # < 0.1 mN of offset drift over 0.5 s); the mean of 100 tare samples is within 0.2 mN.
    noise = after.std(axis=0)
    assert np.all(noise < 0.003)
    assert np.all(np.abs(after.mean(axis=0)) < noise)


def test_over_force_and_the_stop_service_stop_the_motor(make_rig: Any, probe: Probe) -> None:
    # Lift amplitude at ~6 Hz is ~0.9 N (harmonic stand-in): a 0.3 N limit must trip.
    node = make_rig(**{'limits.over_force_n': 0.3})
    _activate(node)
    probe.arm(node)
    assert probe.drive(5.0, 1, 6.0, 20.0, until=lambda: _rig_state(node).motor_enabled)
    assert probe.drive(8.0, 1, 6.0, 20.0, until=lambda: not _rig_state(node).motor_enabled)
    assert node.supervisor.trips['over_force'] == 1
    probe.drive(0.3, 1, 6.0, 20.0)
    assert not _rig_state(node).motor_enabled  # refreshes of the tripped command are refused
    probe.drive(0.3, 1, 2.0, 20.0)
    assert not _rig_state(node).motor_enabled  # and so is a different command
    # A STOP command arms; then it starts, and rig/stop stops it again.
    probe.arm(node)
    assert probe.drive(5.0, 1, 2.0, 20.0, until=lambda: _rig_state(node).motor_enabled)
    t_call = time.monotonic()
    resp = probe.call(probe.stop)
    assert resp.success
    # The node's own trip time lies between the call and its answer.
    assert t_call <= node.last_trip_monotonic <= time.monotonic()
    probe.spin(0.05)
    assert not _rig_state(node).motor_enabled
    assert node.supervisor.trips['stop_service'] == 1
    probe.drive(0.3, 1, 2.0, 20.0)
    assert not _rig_state(node).motor_enabled  # rig/stop disarmed it


@pytest.mark.parametrize(
    ('params', 'match'),
    [
        ({'limits.voltage_max_v': 100.0}, r'limits\.voltage_max_v.*100.*\[0, 48\]'),
        ({'watchdog_timeout_s': 0.0}, r'watchdog_timeout_s.*\[0\.02, 10\]'),
        ({'device.backend': 'can'}, r'device\.backend.*can'),
        ({'device.baud': 1.5}, r'device\.baud'),
        ({'calibration.crosstalk_matrix': [1.0, 1.0, 1.0, 1.0]}, r'crosstalk_matrix.*singular'),
        ({'heartbeat_period_s': 0.3}, r'heartbeat_period_s=0\.3 is outside'),
        ({'device.virtual.firmware.watchdog_s': -1.0}, r'device\.virtual.*watchdog_s'),
    ],
)
def test_an_invalid_parameter_refuses_to_start(
    ros_context: Any, params: dict[str, Any], match: str
) -> None:
    from rclpy.parameter import Parameter

    from flapwing_rig.errors import ConfigError
    from flapwing_rig.nodes.rig import RigNode

    overrides = [Parameter(k, value=v) for k, v in params.items()]
    with pytest.raises(ConfigError, match=match):
        RigNode(context=ros_context, parameter_overrides=overrides)


# ------------------------------------------------------------------ issue 15: arming, retries
# These tests are not about the 0.2 s watchdogs (tested above): 1 s on the node and the device
# keeps a starved in-process executor on a loaded 2-core machine from tripping them.
RELAXED = {'watchdog_timeout_s': 1.0, 'device.virtual.firmware.watchdog_s': 1.0}


def _motor_starts(node: Any) -> int:
    return int(node.device.rig.stats.motor_starts)


def test_a_new_node_is_disarmed_until_a_stop_command(make_rig: Any, probe: Probe) -> None:
    node = make_rig(**RELAXED)
    _activate(node)
    assert not node.supervisor.armed
    assert node.supervisor.disarm_reason == 'activated'
    # A controller streaming its set-point (even a changing one) does not start the motor.
    for k in range(10):
        probe.drive(0.05, 1, 6.0 + 0.1 * k, 20.0)
    assert not _rig_state(node).motor_enabled
    assert _motor_starts(node) == 0
    assert node.supervisor.rejected['disarmed'] >= 10
    assert 'send a STOP command' in node.supervisor.last_reject
    probe.arm(node)
    assert probe.drive(5.0, 1, 6.0, 20.0, until=lambda: _rig_state(node).motor_enabled)
    assert _motor_starts(node) == 1


def test_refused_commands_are_logged_once_per_reason(
    make_rig: Any, probe: Probe, capfd: pytest.CaptureFixture[str]
) -> None:
    node = make_rig(**RELAXED)
    _activate(node)
    probe.arm(node)
    probe.spin(0.1)
    capfd.readouterr()
    # Four different bad commands within ~60 ms, each twice: four lines, one per reason.
    for mode, value, ramp in [(1, math.nan, 1.0), (1, 6.0, 500.0), (9, 1.0, 1.0), (2, 50.0, 1.0)]:
        probe.command(mode, value, ramp)
        probe.command(mode, value, ramp)
        probe.spin(0.015)
    probe.spin(0.1)
    err = capfd.readouterr().err
    lines = [ln for ln in err.splitlines() if 'motor command rejected' in ln]
    reasons = sorted(ln.split('rejected (')[1].split(')')[0] for ln in lines)
    assert reasons == ['bad_mode', 'frequency_range', 'not_finite', 'ramp_range'], err
    assert sum(node.supervisor.rejected[r] for r in reasons) == 8


def test_set_point_changes_log_at_debug_and_state_changes_at_info(
    make_rig: Any, probe: Probe, capfd: pytest.CaptureFixture[str]
) -> None:
    node = make_rig(**RELAXED)
    _activate(node)
    capfd.readouterr()
    probe.arm(node)
    for k in range(20):  # 20 different set-points
        probe.drive(0.03, 1, 3.0 + 0.1 * k, 20.0)
    probe.command(0)
    probe.spin(0.1)
    err = capfd.readouterr().err
    motor_lines = [ln for ln in err.splitlines() if 'motor:' in ln]
    assert len(motor_lines) == 3, motor_lines  # armed, started, stopped
    assert 'armed' in motor_lines[0]
    assert 'started: VOLTAGE 3 V' in motor_lines[1]
    assert 'motor stopped' in motor_lines[2]
    assert node.supervisor.accepted == 20


def test_over_force_on_thrust_alone_trips(make_rig: Any, probe: Probe) -> None:
    from flapwing_rig.signal_chain import Calibration

    # Calibrate thrust 10x too high and lift 1000x too low: only the thrust axis can exceed
    # the limit (lift reads < 1 mN), so this trips through the thrust check alone.
    m = np.array(Calibration().crosstalk_matrix).reshape(2, 2)
    scaled = (np.diag([10.0, 1e-3]) @ m).ravel().tolist()
    node = make_rig(
        **RELAXED, **{'limits.over_force_n': 0.3, 'calibration.crosstalk_matrix': scaled}
    )
    _activate(node)
    probe.arm(node)
    assert probe.drive(5.0, 1, 6.0, 20.0, until=lambda: _rig_state(node).motor_enabled)
    assert probe.drive(8.0, 1, 6.0, 20.0, until=lambda: not _rig_state(node).motor_enabled)
    assert node.supervisor.trips['over_force'] == 1
    # The published loads show why (the probe's queue may lag: wait for the tripping sample).
    assert spin_until(
        probe.executor, lambda: max(abs(m.wrench.force.x) for m in probe.wrench) > 0.3, 5.0
    )
    assert max(abs(m.wrench.force.z) for m in probe.wrench) < 0.3


def test_parameters_are_read_only_on_a_running_rig(make_rig: Any, probe: Probe) -> None:
    from rcl_interfaces.msg import Parameter as ParameterMsg
    from rcl_interfaces.msg import ParameterType, ParameterValue
    from rcl_interfaces.srv import SetParameters

    node = make_rig(**RELAXED)
    _activate(node)
    client = probe.node.create_client(SetParameters, 'rig/set_parameters')
    assert client.wait_for_service(timeout_sec=5.0)
    double = ParameterType.PARAMETER_DOUBLE
    changes = {
        'limits.voltage_max_v': ParameterValue(type=double, double_value=20.0),
        'limits.over_force_n': ParameterValue(type=double, double_value=1e3),
        'watchdog_timeout_s': ParameterValue(type=double, double_value=5.0),
        'device.port': ParameterValue(type=ParameterType.PARAMETER_STRING, string_value='/dev/x'),
    }
    request = SetParameters.Request(
        parameters=[ParameterMsg(name=k, value=v) for k, v in changes.items()]
    )
    future = client.call_async(request)
    assert spin_until(probe.executor, future.done, timeout=5.0)
    results = future.result().results
    assert len(results) == len(changes)
    assert not any(r.successful for r in results)
    assert all('read-only' in r.reason or 'read only' in r.reason for r in results), results
    assert node.get_parameter('limits.voltage_max_v').value == 9.0
    assert node.get_parameter('watchdog_timeout_s').value == RELAXED['watchdog_timeout_s']
    # ... and in-process too, and the limits in force are the configured ones.
    from rclpy.parameter import Parameter

    (result,) = node.set_parameters([Parameter('limits.voltage_max_v', value=20.0)])
    assert not result.successful
    assert node.supervisor.limits.voltage_max_v == 9.0
    probe.arm(node)
    probe.drive(0.3, 1, 12.0, 20.0)
    assert node.supervisor.rejected['voltage_range'] > 0
    assert not _rig_state(node).motor_enabled


def test_a_lost_ack_is_resent_and_the_motor_keeps_running(make_rig: Any, probe: Probe) -> None:
    node = make_rig(**RELAXED)
    _activate(node)
    probe.arm(node)
    rig = node.device.rig
    real_ack = rig._ack
    dropped: list[int] = []

    def lossy_ack(frame: Any) -> None:  # the device drops the ACKs of the first two copies
        if frame.TYPE == 0x81 and frame.mode != 0 and len(dropped) < 2:  # not the STOP
            dropped.append(frame.seq)
            return
        real_ack(frame)

    rig._ack = lossy_ack
    assert probe.drive(3.0, 1, 5.0, 20.0, until=lambda: not node.supervisor.awaiting_ack)
    probe.drive(0.8, 1, 5.0, 20.0)  # past ack_timeout_s
    assert len(dropped) == 2
    assert node.supervisor.resends == 2
    assert node.supervisor.trips['no_ack'] == 0
    assert node.supervisor.running
    assert _rig_state(node).motor_enabled


def test_no_ack_trips_after_the_bounded_retries(make_rig: Any, probe: Probe) -> None:
    node = make_rig(**RELAXED, ack_timeout_s=0.4, ack_retries=3)
    _activate(node)
    probe.arm(node)
    rig = node.device.rig
    real_ack = rig._ack
    rig._ack = lambda frame: None if frame.TYPE == 0x81 else real_ack(frame)
    sent_at = time.monotonic()
    assert probe.drive(3.0, 1, 5.0, 20.0, until=lambda: node.supervisor.trips['no_ack'] == 1)
    # The device obeyed every copy (its ACKs were lost), so the node's STOP ends it.
    assert node.supervisor.resends == 3
    assert not node.supervisor.running
    assert not node.supervisor.armed
    latency = node.last_trip_monotonic - sent_at
    assert 0.4 <= latency <= 0.4 + 0.2, latency
    probe.spin(0.1)
    assert not _rig_state(node).motor_enabled
    probe.drive(0.3, 1, 5.0, 20.0)
    assert not _rig_state(node).motor_enabled  # disarmed


def test_a_corrupted_link_does_not_trip_no_ack(make_rig: Any, probe: Probe) -> None:
    # 10 % of the device's frames corrupted (ten times the bench's worst case): some ACKs are
    # lost, the retries deliver every set-point.
    node = make_rig(**RELAXED, **{'device.virtual.faults.corrupt_rate': 0.1})
    _activate(node)
    probe.arm(node)
    for k in range(40):
        probe.drive(0.15, 1, 3.0 + 0.05 * k, 20.0)
    probe.drive(0.6, 1, 4.95, 20.0)
    sup = node.supervisor
    assert sup.accepted == 40
    assert sup.trips['no_ack'] == 0, sup.trips
    assert sup.resends > 0
    assert not sup.awaiting_ack
    assert _rig_state(node).motor_enabled


def test_a_silent_device_counts_as_lost(make_rig: Any, probe: Probe) -> None:
    from flapwing_rig.nodes.rig import LinkState

    node = make_rig(**RELAXED, link_timeout_s=0.3)
    _activate(node)
    probe.arm(node)
    assert probe.drive(5.0, 1, 5.0, 20.0, until=lambda: _rig_state(node).motor_enabled)
    rig = node.device.rig
    real_advance = rig.advance
    rig.advance = lambda n: (real_advance(n), b'')[1]  # open, but nothing comes back
    silent_from = time.monotonic()
    assert probe.drive(3.0, 1, 5.0, 20.0, until=lambda: node.link is not LinkState.UP)
    # The node's own detection time: link_timeout_s after the last bytes, within 2 x 0.1 s.
    assert 0.3 <= node.last_lost_monotonic - silent_from <= 0.3 + 0.2
    assert 'no data for 0.3 s' in node.last_lost_reason
    assert node.supervisor.trips['device_lost'] == 1
    rig.advance = real_advance
    assert probe.drive(5.0, 1, 5.0, 20.0, until=lambda: node.link is LinkState.UP)
    probe.drive(0.3, 1, 5.0, 20.0)
    assert not _rig_state(node).motor_enabled  # not resumed


def test_reconnect_backoff_doubles_over_failed_attempts(
    make_rig: Any, probe: Probe, tmp_path: Any
) -> None:
    from flapwing_rig.devices import VirtualRig
    from flapwing_rig.devices.pty_bridge import RigBridge
    from flapwing_rig.devices.virtual_rig import FirmwareParams, VirtualRigConfig
    from flapwing_rig.nodes.rig import LinkState

    link = tmp_path / 'rig-link'
    cfg = VirtualRigConfig(firmware=FirmwareParams(sample_rate_hz=RATE), seed=1)
    bridge = RigBridge(VirtualRig(cfg), link_path=link)
    bridge.start()
    try:
        node = make_rig(
            **{
                'device.backend': 'serial',
                'device.port': str(link),
                'reconnect.backoff_initial_s': 0.1,
                'reconnect.backoff_max_s': 0.4,
            }
        )
        _activate(node)
        lost_at = bridge.disconnect()
        link.unlink()  # gone: every reopen fails at once
        assert spin_until(probe.executor, lambda: len(node.reconnect_attempt_times) >= 6, 10.0)
        assert node.link is LinkState.RECONNECTING
        assert 'device gone' in node._reconnect_error
        times = [lost_at, *list(node.reconnect_attempt_times)[:6]]
        gaps = np.diff(times)
        # 0.1, 0.2, 0.4 (doubling), then capped at backoff_max_s 0.4; each gap is the back-off
        # plus a failed open (< 10 ms) and the loss detection (first gap), 50 ms margin.
        expected = np.array([0.1, 0.2, 0.4, 0.4, 0.4, 0.4])
        assert np.all(gaps >= expected - 0.01), gaps
        assert np.all(gaps <= expected + 0.1), gaps
        bridge.reconnect()
        assert spin_until(probe.executor, lambda: node.link is LinkState.UP, timeout=5.0)
        assert node.reconnects == 1
    finally:
        bridge.stop()
