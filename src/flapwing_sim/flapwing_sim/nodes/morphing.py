r"""``morphing``: a variable-stiffness wing following its schedule GJ*(f) live (off unless run).

Run::

    ros2 run flapwing_sim schedule --out out/sched
    ros2 run flapwing_sim morphing --ros-args -r __ns:=/flapwing -p max_rate:=0.02 \
        -p schedule_file:=out/sched/schedule.yaml

The node follows the flapping frequency -- ``rig/flap_state`` (flapwing_msgs/FlapState,
``frequency``) or ``sim/cycle`` (flapwing_msgs/CycleMetrics, ``frequency``), chosen by
``frequency_source`` -- looks up the scheduled stiffness GJ*(f) (:meth:`Schedule.lookup`:
linear in log GJ between the schedule's frequencies, held at its ends) and moves the
simulator's ``vehicle.torsional_stiffness`` toward it through the simulator's parameter service
(rcl_interfaces/SetParameters on ``<simulator_node>/set_parameters``), never faster than
``max_rate``. The simulator moves to a new stiffness with its state kept, so the flap angle does
not jump (simulator docstring, live-changeable parameters).

Rate limit, exactly: one request is outstanding at a time; a new value differs from the last
accepted one by at most ``max_rate * (t_send - t_ack)``, where ``t_ack`` is when the previous
request's response arrived (a done callback notes the time; for the first one, when the
simulator's current value was read through ``get_parameters``). The simulator applies a value
between sending and acceptance, so two consecutive values take effect at least
``(t_send - t_ack)`` apart: the stiffness the simulator sees changes at most at ``max_rate``,
whatever the service latency. The elapsed time a step may use is capped at two update periods,
so after a hold (no flapping, or no fresh frequency) the stiffness ramps instead of jumping.

Topics: ``morphing/stiffness`` (flapwing_msgs/StiffnessSetpoint: frequency, scheduled GJ,
commanded (accepted) GJ, the rate limit and whether it is limiting), once per update while a
fresh frequency is known. ``/diagnostics`` is not published (the node has no device).

Parameters (``ros2 param describe`` shows units and ranges; :data:`NODE_PARAMS`):
``schedule_file`` (required, read at start), ``frequency_source`` (rig|sim), ``max_rate``
[N m^2/s], ``update_period`` [s], ``min_frequency`` [Hz] (below it the wing is taken as not
flapping and the stiffness is held), ``frequency_timeout`` [s] (older measurements are ignored:
hold), ``deadband`` [N m^2] (a move starts only when the simulator's GJ is further than this
from the schedule's, then runs until it equals it), ``simulator_node``. All but
``schedule_file`` and ``simulator_node`` are live-changeable. Invalid values: the node refuses to
start (exit 2, message naming the parameter and range), or a live change is rejected.
"""

from __future__ import annotations

import math
import sys
import time
from collections.abc import Sequence
from dataclasses import dataclass, replace
from typing import Any

import rclpy
from flapwing_msgs.msg import CycleMetrics, FlapState, StiffnessSetpoint
from rcl_interfaces.msg import Parameter as ParameterMsg
from rcl_interfaces.msg import ParameterType, ParameterValue, SetParametersResult
from rcl_interfaces.srv import GetParameters, SetParameters
from rclpy.exceptions import ParameterException
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy

from flapwing_sim.core.schedule import Schedule, rate_limited_step
from flapwing_sim.errors import ParameterError
from flapwing_sim.ros_common import (
    NodeParam,
    cycle_qos,
    declare_typed,
    init_ros,
    spin_node,
)

__all__ = ['NODE_PARAMS', 'MorphingConfig', 'MorphingNode', 'main']

NODE_NAME = 'morphing'
# A step of the commanded GJ uses at most this many update periods of elapsed time (no jump
# after a hold: the stiffness then ramps at max_rate).
MAX_STEP_PERIODS = 2.0
# A "stiffness steady" log line when GJ stayed near the schedule's value this long [s]
# and moved by more than this fraction since the last such line (the demo's summary reads it).
STEADY_TIME = 1.0
STEADY_CHANGE = 0.01
# ... "within" meaning within the deadband or this fraction of the scheduled GJ, whichever is
# larger (the rig's frequency jitters by ~0.01 Hz, i.e. ~0.3 % of GJ, at 5-8 Hz).
STEADY_NEAR = 0.005
STIFFNESS_KEY = 'vehicle.torsional_stiffness'

NODE_PARAMS: tuple[NodeParam, ...] = (
    NodeParam('schedule_file', '',
              'Stiffness schedule (schedule.yaml or .csv written by the schedule tool)',
              read_only=True),
    NodeParam('frequency_source', 'rig',
              'Flapping frequency followed: rig (rig/flap_state) or sim (sim/cycle)',
              choices=('rig', 'sim')),
    NodeParam('max_rate', 0.01,
              'Largest rate of change of the commanded stiffness GJ (the actuator limit)',
              'N m^2/s', 1e-9, 1e6),
    NodeParam('update_period', 0.1, 'Period of the set-point update', 's', 0.005, 10.0),
    NodeParam('min_frequency', 0.5,
              'Below this frequency the wing is not flapping: the stiffness is held', 'Hz',
              0.0, 100.0),
    NodeParam('frequency_timeout', 1.0,
              'A frequency measurement older than this is ignored (the stiffness is held)', 's',
              0.01, 3600.0),
    NodeParam('deadband', 1e-4,
              'A move starts only when the simulator GJ is further than this from the scheduled '
              'one, and then runs until it equals it (keeps tachometer noise from '
              'reconfiguring the simulator)', 'N m^2', 0.0, 1.0),
    NodeParam('simulator_node', 'simulator',
              "Simulator whose vehicle.torsional_stiffness is set (relative names resolve in "
              "this node's namespace)", read_only=True),
)  # fmt: skip
PARAMS_BY_NAME = {p.name: p for p in NODE_PARAMS}


@dataclass(frozen=True)
class MorphingConfig:
    """Typed node configuration (see :data:`NODE_PARAMS` for meanings, units and ranges)."""

    schedule_file: str = ''
    frequency_source: str = 'rig'
    max_rate: float = 0.01
    update_period: float = 0.1
    min_frequency: float = 0.5
    frequency_timeout: float = 1.0
    deadband: float = 1e-4
    simulator_node: str = 'simulator'

    def with_values(self, values: dict[str, Any]) -> MorphingConfig:
        """A copy with validated ``values`` (ParameterError on an invalid one)."""
        checked = {k: PARAMS_BY_NAME[k].check(v) for k, v in values.items()}
        return replace(self, **checked)


class MorphingNode(Node):
    """Follows the flapping frequency and sets the simulator's stiffness from a schedule.

    Args:
        **kwargs: Passed to :class:`rclpy.node.Node` (namespace, context, parameter_overrides).

    Raises:
        ParameterError: Invalid parameter or unreadable schedule (message names it).
    """

    def __init__(self, **kwargs: Any) -> None:
        super().__init__(NODE_NAME, **kwargs)
        self.config = self._declare_parameters()
        if not self.config.schedule_file:
            msg = 'parameter schedule_file is required: a schedule.yaml from the schedule tool'
            raise ParameterError(msg)
        self.schedule = Schedule.load(self.config.schedule_file)
        self.frequency = math.nan
        self._frequency_time = -math.inf
        self.commanded = math.nan  # last value accepted by the simulator [N m^2]
        self._ack_time = math.nan  # monotonic time that value was confirmed [s]
        self._pending: Any = None
        self._response_time = math.nan  # monotonic time the pending request's response arrived
        self._pending_value = math.nan
        self.sent = 0
        self.rejected = 0
        self._close_since = math.nan  # monotonic time the GJ came within the deadband [s]
        self._moving = False  # a move towards the schedule is under way (see _update)
        self._logged = math.nan  # last steady GJ logged [N m^2]
        sim = self.config.simulator_node.rstrip('/')
        self._set_client = self.create_client(SetParameters, f'{sim}/set_parameters')
        self._get_client = self.create_client(GetParameters, f'{sim}/get_parameters')
        self._pub = self.create_publisher(StiffnessSetpoint, 'morphing/stiffness', cycle_qos())
        # Only the newest measurement matters; best effort matches reliable and best-effort rigs.
        rig_qos = QoSProfile(
            history=HistoryPolicy.KEEP_LAST, depth=10, reliability=ReliabilityPolicy.BEST_EFFORT
        )
        self.create_subscription(FlapState, 'rig/flap_state', self._on_flap_state, rig_qos)
        self.create_subscription(CycleMetrics, 'sim/cycle', self._on_cycle, cycle_qos())
        self._timer = self.create_timer(self.config.update_period, self._update)
        self.add_on_set_parameters_callback(self._validate_parameters)
        self.add_post_set_parameters_callback(self._apply_parameters)
        s = self.schedule
        source = 'rig/flap_state' if self.config.frequency_source == 'rig' else 'sim/cycle'
        self.get_logger().info(
            f'following {source} with schedule {self.config.schedule_file} ({s.objective}, '
            f'{s.frequency.size} '
            f'frequencies {s.frequency[0]:g}-{s.frequency[-1]:g} Hz, GJ '
            f'{s.torsional_stiffness.min():.4g}-{s.torsional_stiffness.max():.4g} N m^2); '
            f'max rate {self.config.max_rate:g} N m^2/s; setting {sim}.{STIFFNESS_KEY}'
        )

    # ------------------------------------------------------------------- parameters
    def _declare_parameters(self) -> MorphingConfig:
        values: dict[str, Any] = {}
        for p in NODE_PARAMS:
            try:
                values[p.name] = declare_typed(
                    self,
                    p.name,
                    p.default,
                    p.description,
                    unit=p.unit,
                    min_value=p.min_value,
                    max_value=p.max_value,
                    choices=p.choices,
                    read_only=p.read_only,
                )
            except ParameterException as err:
                msg = f'parameter {p.name} is invalid: expected{p._range()} ({err})'
                raise ParameterError(msg) from None
        return MorphingConfig().with_values(values)

    def _changes(self, parameters: Sequence[Parameter]) -> MorphingConfig:
        values = {}
        for param in parameters:
            spec = PARAMS_BY_NAME.get(param.name)
            if spec is None:
                continue
            if spec.read_only:
                msg = f'parameter {param.name} is read at start only; restart the node'
                raise ParameterError(msg)
            values[param.name] = param.value
        return self.config.with_values(values)

    def _validate_parameters(self, parameters: Sequence[Parameter]) -> SetParametersResult:
        try:
            self._changes(parameters)
        except ParameterError as err:
            return SetParametersResult(successful=False, reason=str(err))
        return SetParametersResult(successful=True)

    def _apply_parameters(self, parameters: Sequence[Parameter]) -> None:
        old, self.config = self.config, self._changes(parameters)
        if self.config.update_period != old.update_period:
            self.destroy_timer(self._timer)
            self._timer = self.create_timer(self.config.update_period, self._update)

    # ------------------------------------------------------------------- inputs
    def _set_frequency(self, frequency: float) -> None:
        if math.isfinite(frequency):
            self.frequency = float(frequency)
            self._frequency_time = time.monotonic()

    def _on_flap_state(self, msg: FlapState) -> None:
        if self.config.frequency_source == 'rig':
            self._set_frequency(msg.frequency)

    def _on_cycle(self, msg: CycleMetrics) -> None:
        if self.config.frequency_source == 'sim':
            self._set_frequency(msg.frequency)

    # ------------------------------------------------------------------- update
    def _update(self) -> None:
        now = time.monotonic()
        if self._pending is not None:
            if not self._pending.done() or math.isnan(self._response_time):
                return  # one request at a time (see the rate-limit note in the docstring)
            self._finish_pending(self._response_time)
        if not math.isfinite(self.commanded):
            self._read_current()
            return
        fresh = now - self._frequency_time <= self.config.frequency_timeout
        if not fresh or not self.frequency >= self.config.min_frequency:
            return  # not flapping, or no recent measurement: hold
        target = float(self.schedule.lookup(self.frequency))
        # The elapsed time is capped at MAX_STEP_PERIODS update periods, so that after a hold
        # the stiffness ramps at max_rate instead of jumping to the new target.
        elapsed = min(now - self._ack_time, MAX_STEP_PERIODS * self.config.update_period)
        value = rate_limited_step(self.commanded, target, self.config.max_rate, elapsed)
        # Hysteresis: a move starts when GJ is more than the deadband from the schedule and
        # then runs until GJ equals the scheduled value, so it never stops short by up to a
        # deadband depending on where the last rate-limited step happened to land.
        if abs(target - self.commanded) > self.config.deadband:
            self._moving = True
        close = not self._moving or self.commanded == target
        if close:
            self._moving = False
        self._publish(target, not close and value != target)
        near = abs(target - self.commanded) <= max(self.config.deadband, STEADY_NEAR * target)
        self._log_steady(now, target, near)
        if close or not self._set_client.service_is_ready():
            return
        request = SetParameters.Request(
            parameters=[
                ParameterMsg(
                    name=STIFFNESS_KEY,
                    value=ParameterValue(type=ParameterType.PARAMETER_DOUBLE, double_value=value),
                )
            ]
        )
        self._response_time = math.nan
        self._pending = self._set_client.call_async(request)
        self._pending.add_done_callback(self._on_response)
        self._pending_value = value
        self.sent += 1

    def _log_steady(self, now: float, target: float, near: bool) -> None:
        """One info line per new steady stiffness (held near the schedule for 1 s)."""
        if not near:
            self._close_since = math.nan
            return
        if math.isnan(self._close_since):
            self._close_since = now
        moved = abs(self.commanded - self._logged) > STEADY_CHANGE * self._logged
        if (math.isnan(self._logged) or moved) and now - self._close_since >= STEADY_TIME:
            self._logged = self.commanded
            self.get_logger().info(
                f'stiffness steady: GJ = {self.commanded:.5g} N m^2 at f = {self.frequency:.3f} '
                f'Hz (schedule {target:.5g} N m^2)'
            )

    def _finish_pending(self, now: float) -> None:
        """Take the finished request's result; ``now``: when its response arrived [s]."""
        future, self._pending = self._pending, None
        if future is None:
            return
        result = future.result()
        if isinstance(result, GetParameters.Response):
            values = result.values
            if values and values[0].type == ParameterType.PARAMETER_DOUBLE:
                self.commanded = float(values[0].double_value)
                self._ack_time = now
                self.get_logger().info(
                    f'simulator stiffness is {self.commanded:.5g} N m^2; following the schedule'
                )
            return
        ok = result is not None and all(r.successful for r in result.results)
        if ok:
            previous = self.commanded
            self.commanded = self._pending_value
            self._ack_time = now
            if abs(self.commanded - previous) > 1e-3 * previous:
                self.get_logger().debug(f'{STIFFNESS_KEY} = {self.commanded:.5g} N m^2')
        else:
            self.rejected += 1
            reasons = [r.reason for r in result.results] if result is not None else []
            self.get_logger().warning(f'{STIFFNESS_KEY} rejected by the simulator: {reasons}')
            self._ack_time = now

    def _read_current(self) -> None:
        if not self._get_client.service_is_ready():
            return
        self._response_time = math.nan
        self._pending = self._get_client.call_async(GetParameters.Request(names=[STIFFNESS_KEY]))
        self._pending.add_done_callback(self._on_response)

    def _on_response(self, _future: Any) -> None:
        # The response is in: the simulator applied the value before sending it, so from here
        # on a new value may differ by max_rate * elapsed (module docstring).
        self._response_time = time.monotonic()

    def _publish(self, target: float, limited: bool) -> None:
        msg = StiffnessSetpoint()
        msg.header.stamp = self.get_clock().now().to_msg()
        msg.frequency = self.frequency
        msg.scheduled_stiffness = target
        msg.commanded_stiffness = self.commanded
        msg.max_rate = self.config.max_rate
        msg.rate_limited = limited
        self._pub.publish(msg)


def main(args: Sequence[str] | None = None) -> int:
    """Entry point (``ros2 run flapwing_sim morphing``): run until SIGINT/SIGTERM.

    Returns:
        0 after a clean shutdown, 2 if the parameters or the schedule are invalid.
    """
    init_ros(args=None if args is None else [NODE_NAME, *args])
    try:
        node = MorphingNode()
    except ParameterError as err:
        print(f'{NODE_NAME}: refusing to start: {err}', file=sys.stderr)
        rclpy.try_shutdown()
        return 2
    return spin_node(node)


if __name__ == '__main__':
    sys.exit(main())
