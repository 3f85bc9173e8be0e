"""Messages <-> rig data: the only flapwing_rig module (besides nodes/tools) importing messages.

Writers fill *reusable* message objects in place (``fill_*``): the rig publishes up to three
messages per sample at 2 kHz, and mutating one object per topic costs a third of building a new
one (publish serialises synchronously, so reuse is safe).
"""

from __future__ import annotations

import math
from typing import Any

from flapwing_msgs.msg import CycleMetrics, FlapState, MotorCommand, Power
from geometry_msgs.msg import WrenchStamped
from std_msgs.msg import Float64MultiArray, MultiArrayDimension

from flapwing_rig.signal_chain import CycleResult

__all__ = [
    'RAW_FIELDS',
    'cycle_metrics',
    'fill_flap_state',
    'fill_power',
    'fill_wrench',
    'motor_command',
    'motor_command_fields',
    'raw_message',
    'raw_rows',
    'set_stamp',
]

RAW_FIELDS = (
    'device_time_us',
    'load_x_counts',
    'load_z_counts',
    'flap_counts',
    'tach_count',
    'tach_period_us',
    'motor_voltage_mv',
    'motor_current_ma',
    'status',
    'stamp_s',
)
"""Columns of ``rig/raw`` (std_msgs/Float64MultiArray, one row per SAMPLE; float64 holds every
int32/uint32 field exactly; ``stamp_s`` is the sample's stamp on the node clock [s], as on
rig/wrench, to 0.3 us)."""

_NS = 1_000_000_000


def set_stamp(header: Any, stamp_ns: int) -> None:
    """Set ``header.stamp`` from nanoseconds on the node clock."""
    header.stamp.sec = stamp_ns // _NS
    header.stamp.nanosec = stamp_ns % _NS


def fill_wrench(msg: WrenchStamped, stamp_ns: int, thrust_n: float, lift_n: float) -> None:
    """Thrust on ``force.x`` (+forward), lift on ``force.z`` (+up); other axes stay 0.

    The rig measures no hinge moment, so ``torque.x`` is 0 (architecture.md wrench convention).
    """
    set_stamp(msg.header, stamp_ns)
    msg.wrench.force.x = thrust_n
    msg.wrench.force.z = lift_n


def fill_flap_state(
    msg: FlapState,
    stamp_ns: int,
    angle_rad: float,
    rate_rad_s: float,
    phase_rad: float,
    frequency_hz: float,
    motor_voltage_v: float,
    cycle_index: int,
) -> None:
    """FlapState fields [rad, rad/s, rad, Hz, V]; NaN phase/rate before the first pulse."""
    set_stamp(msg.header, stamp_ns)
    msg.flap_angle = angle_rad
    msg.flap_rate = rate_rad_s
    msg.flap_phase = phase_rad
    msg.frequency = frequency_hz
    msg.motor_voltage = motor_voltage_v
    msg.cycle_index = cycle_index


def fill_power(
    msg: Power,
    stamp_ns: int,
    voltage_v: float,
    current_a: float,
    electrical_w: float | None = None,
    mechanical_w: float = math.nan,
) -> None:
    """Power [V, A, W]; electrical = V * I unless given; mechanical NaN unless estimated.

    ``electrical_w`` is passed for decimated output (the block mean of V * I).
    """
    set_stamp(msg.header, stamp_ns)
    msg.voltage = voltage_v
    msg.current = current_a
    msg.electrical = voltage_v * current_a if electrical_w is None else electrical_w
    msg.mechanical = mechanical_w


def cycle_metrics(result: CycleResult, frame_id: str) -> CycleMetrics:
    """CycleMetrics of one measured cycle.

    The dimensionless groups need the forward speed U_ref (model.md, Dimensionless groups); a
    static bench has none, so C_F, eta_P and f_R are NaN, as are the stiffness parameter (wing
    stiffness unknown on the rig) and the tip twist (not measured).
    """
    msg = CycleMetrics()
    msg.header.frame_id = frame_id
    set_stamp(msg.header, result.end_ns)
    msg.cycle_index = result.cycle_index
    msg.frequency = result.frequency_hz
    msg.mean_thrust = result.mean_thrust_n
    msg.mean_lift = result.mean_lift_n
    msg.thrust_amplitude = result.thrust_amplitude_n
    msg.lift_amplitude = result.lift_amplitude_n
    msg.mean_power = result.mean_mechanical_power_w
    msg.propulsive_efficiency = math.nan
    msg.thrust_coefficient = math.nan
    msg.reduced_frequency = math.nan
    msg.stiffness_parameter = math.nan
    msg.tip_twist_amplitude = math.nan
    msg.settled = result.settled
    return msg


def motor_command_fields(msg: MotorCommand) -> tuple[int, float, float]:
    """``(mode, value, ramp_rate)`` of a MotorCommand message."""
    return int(msg.mode), float(msg.value), float(msg.ramp_rate)


def motor_command(mode: int, value: float = 0.0, ramp_rate: float = 0.0) -> MotorCommand:
    """A MotorCommand message (header left for the sender to stamp)."""
    return MotorCommand(mode=mode, value=float(value), ramp_rate=float(ramp_rate))


def raw_message(rows: list[tuple[float, ...]]) -> Float64MultiArray:
    """``rig/raw``: the raw SAMPLE fields of a batch, rows x :data:`RAW_FIELDS` (row-major)."""
    msg = Float64MultiArray()
    msg.layout.dim = [
        MultiArrayDimension(label='samples', size=len(rows), stride=len(rows) * len(RAW_FIELDS)),
        MultiArrayDimension(label=','.join(RAW_FIELDS), size=len(RAW_FIELDS),
                            stride=len(RAW_FIELDS)),
    ]  # fmt: skip
    msg.data = [float(v) for row in rows for v in row]
    return msg


def raw_rows(msg: Float64MultiArray) -> list[tuple[float, ...]]:
    """Rows of a ``rig/raw`` message (see :data:`RAW_FIELDS`)."""
    n = len(RAW_FIELDS)
    data = list(msg.data)
    return [tuple(data[i : i + n]) for i in range(0, len(data) - n + 1, n)]
