"""The boundary between the ROS-free core and ROS messages (the only module importing both).

Organised by message: one section per message type, each with the core -> message direction
(``*_msg`` builders, which can fill a message passed in ``out`` so that a high-rate publisher
reuses one object per topic) and, where a node consumes the message, the message -> core values
direction. Nodes call these functions and nothing else to cross the boundary.

Time: ROS stamps are integer nanoseconds (``builtin_interfaces/Time``: ``sec`` + ``nanosec``);
the core works in float seconds. A float is rounded to integer nanoseconds exactly once
(:func:`seconds_to_ns`); every stamp is built from integer nanoseconds (:func:`ns_to_time`), and
read back through integer nanoseconds (:func:`time_to_ns`, one int -> float division in
:func:`time_to_seconds`). Builders therefore take ``stamp_ns`` (int), never float seconds.

Message classes: the types that cross the boundary are re-exported here (``WingTwist``,
``WrenchStamped``, ``Power``, ``CycleMetricsMsg``, ``FlapState``, ``Time``), so that a node
creating publishers imports them from this module and this stays the only module importing both
message packages and the core.

Conventions (architecture.md): loads are vehicle totals (both wings); ``WrenchStamped`` carries
thrust on ``force.x`` (+forward), lift on ``force.z`` (+up) and the flap hinge moment on
``torque.x``; ``frame_id`` names the body frame. The simulator has no electrical side, so
``Power.electrical``, ``voltage`` and ``current`` are NaN.
"""

from __future__ import annotations

import math
from array import array
from collections.abc import Sequence
from typing import Any, NamedTuple

import numpy as np
from builtin_interfaces.msg import Time
from flapwing_msgs.msg import CycleMetrics as CycleMetricsMsg
from flapwing_msgs.msg import FlapState, Power, WingTwist
from geometry_msgs.msg import WrenchStamped
from numpy.typing import ArrayLike
from std_msgs.msg import Header

from flapwing_sim.core import CycleMetrics, SampleBlock, WingSample

__all__ = [
    'NS_PER_S',
    'CycleMetricsMsg',
    'FlapState',
    'FlapStateReading',
    'Power',
    'Time',
    'WingTwist',
    'WrenchStamped',
    'cycle_metrics_msg',
    'f64_array',
    'flap_state_reading',
    'ns_to_time',
    'power_msg',
    'seconds_to_ns',
    'seconds_to_time',
    'stamp_header',
    'time_to_ns',
    'time_to_seconds',
    'wing_twist_msg',
    'wrench_msg',
]

NS_PER_S = 1_000_000_000


# ------------------------------------------------------------------------------------ time
def seconds_to_ns(t_s: float) -> int:
    """Float seconds -> integer nanoseconds, rounded to nearest (the one rounding step).

    Args:
        t_s: Time or duration [s]; must be finite.

    Returns:
        The value in integer nanoseconds.

    Raises:
        ValueError: ``t_s`` is NaN or infinite.
    """
    if not math.isfinite(t_s):
        msg = f'time must be finite, got {t_s!r} s'
        raise ValueError(msg)
    return round(t_s * 1e9)


def ns_to_time(ns: int, out: Time | None = None) -> Time:
    """Integer nanoseconds -> ``builtin_interfaces/Time`` (``nanosec`` in [0, 1e9)).

    Args:
        ns: Time [ns] (negative values give a negative ``sec`` and a positive ``nanosec``).
        out: Message to fill (reused by high-rate publishers); a new one when None.

    Returns:
        The filled message.
    """
    msg = Time() if out is None else out
    sec, nanosec = divmod(int(ns), NS_PER_S)
    msg.sec = sec
    msg.nanosec = nanosec
    return msg


def time_to_ns(stamp: Time) -> int:
    """``builtin_interfaces/Time`` -> integer nanoseconds (exact)."""
    return int(stamp.sec) * NS_PER_S + int(stamp.nanosec)


def seconds_to_time(t_s: float, out: Time | None = None) -> Time:
    """Float seconds -> ``builtin_interfaces/Time`` through integer nanoseconds."""
    return ns_to_time(seconds_to_ns(t_s), out)


def time_to_seconds(stamp: Time) -> float:
    """``builtin_interfaces/Time`` -> float seconds (one int -> float division)."""
    return time_to_ns(stamp) / 1e9


def stamp_header(header: Header, stamp_ns: int, frame_id: str) -> Header:
    """Set a header's stamp (integer ns) and frame id in place; returns the header."""
    ns_to_time(stamp_ns, header.stamp)
    header.frame_id = frame_id
    return header


def f64_array(values: ArrayLike) -> array[float]:
    """Values as ``array('d')``, the type the generated ``float64[]`` setters take unchecked.

    A numpy array fails the setters' sequence check, and a list is checked element by element
    in Python; ``array('d')`` from the raw bytes is one memory copy.
    """
    return array('d', np.ascontiguousarray(values, dtype=np.float64).tobytes())


# ------------------------------------------------------------------ flapwing_msgs/WingTwist
# Span stations are one fixed array per simulation: their bytes are computed once (a new
# array('d') per message, so messages never share a mutable buffer). The source array is kept
# referenced, so its id cannot be reused by another array while it is cached.
_span_cache: tuple[object, bytes] | None = None


def _span_array(stations: np.ndarray) -> array[float]:
    global _span_cache
    if _span_cache is None or _span_cache[0] is not stations:
        _span_cache = (stations, np.ascontiguousarray(stations, dtype=np.float64).tobytes())
    return array('d', _span_cache[1])


def wing_twist_msg(
    sample: WingSample, stamp_ns: int, frame_id: str, out: WingTwist | None = None
) -> WingTwist:
    """Core sample -> ``WingTwist`` (one wing; the other is its mirror image).

    Args:
        sample: The model sample.
        stamp_ns: Header stamp [ns] (model time mapped onto the ROS clock by the caller).
        frame_id: Body frame name.
        out: Message to fill (reused); a new one when None.

    Returns:
        The message: flap angle/rate [rad, rad/s], frequency [Hz], phase in [0, 2 pi) [rad],
        span stations [m] and twist, twist rate, angle of attack per station [rad, rad/s, rad].
    """
    msg = WingTwist() if out is None else out
    stamp_header(msg.header, stamp_ns, frame_id)
    msg.flap_angle = sample.flap_angle
    msg.flap_rate = sample.flap_rate
    msg.flap_frequency = float(sample.frequency)
    msg.flap_phase = sample.phase
    msg.span_stations = _span_array(sample.span_stations)
    msg.twist = f64_array(sample.twist)
    msg.twist_rate = f64_array(sample.twist_rate)
    msg.angle_of_attack = f64_array(sample.angle_of_attack)
    return msg


# ------------------------------------------------------------- geometry_msgs/WrenchStamped
def wrench_msg(
    sample: WingSample, stamp_ns: int, frame_id: str, out: WrenchStamped | None = None
) -> WrenchStamped:
    """Core sample -> ``WrenchStamped`` (vehicle totals).

    ``force.x`` = thrust F_X [N] (+forward), ``force.z`` = lift F_Z [N] (+up),
    ``torque.x`` = flap hinge moment [N m] (both wings); the other axes are 0.
    """
    msg = WrenchStamped() if out is None else out
    stamp_header(msg.header, stamp_ns, frame_id)
    msg.wrench.force.x = sample.thrust
    msg.wrench.force.z = sample.lift
    msg.wrench.torque.x = sample.hinge_moment
    return msg


# ---------------------------------------------------------------------- flapwing_msgs/Power
def power_msg(sample: WingSample, stamp_ns: int, frame_id: str, out: Power | None = None) -> Power:
    """Core sample -> ``Power``: mechanical power into both wings [W]; electrical side NaN."""
    msg = Power() if out is None else out
    stamp_header(msg.header, stamp_ns, frame_id)
    msg.mechanical = sample.power
    msg.electrical = math.nan
    msg.voltage = math.nan
    msg.current = math.nan
    return msg


# --------------------------------------------------------------- flapwing_msgs/CycleMetrics
def cycle_metrics_msg(
    metrics: CycleMetrics, stamp_ns: int, frame_id: str, out: CycleMetricsMsg | None = None
) -> CycleMetricsMsg:
    """Core per-cycle metrics -> ``CycleMetrics`` message.

    Args:
        metrics: Metrics of one completed cycle (vehicle totals, SI).
        stamp_ns: Header stamp [ns]: the end of the cycle mapped onto the ROS clock.
        frame_id: Body frame name.
        out: Message to fill; a new one when None.

    Returns:
        The message (undefined dimensionless groups stay NaN, as in the core).
    """
    msg = CycleMetricsMsg() if out is None else out
    stamp_header(msg.header, stamp_ns, frame_id)
    msg.cycle_index = int(metrics.cycle_index)
    msg.frequency = float(metrics.frequency)
    msg.mean_thrust = float(metrics.mean_thrust)
    msg.mean_lift = float(metrics.mean_lift)
    msg.thrust_amplitude = float(metrics.thrust_amplitude)
    msg.lift_amplitude = float(metrics.lift_amplitude)
    msg.mean_power = float(metrics.mean_power)
    msg.propulsive_efficiency = float(metrics.propulsive_efficiency)
    msg.thrust_coefficient = float(metrics.thrust_coefficient)
    msg.reduced_frequency = float(metrics.reduced_frequency)
    msg.stiffness_parameter = float(metrics.stiffness_parameter)
    msg.tip_twist_amplitude = float(metrics.tip_twist_amplitude)
    msg.settled = bool(metrics.settled)
    return msg


# ------------------------------------------------------------------ flapwing_msgs/FlapState
class FlapStateReading(NamedTuple):
    """What the simulator takes from a measured ``FlapState`` (to follow the rig).

    Attributes:
        stamp_s: Header stamp [s] on the ROS clock.
        phase: Measured crank phase [rad] in [0, 2 pi), 0 at the up-going zero crossing.
        frequency: Measured flapping frequency [Hz] (tachometer).
    """

    stamp_s: float
    phase: float
    frequency: float


def flap_state_reading(msg: FlapState) -> FlapStateReading:
    """``FlapState`` -> (stamp [s], flap phase [rad], frequency [Hz])."""
    return FlapStateReading(
        time_to_seconds(msg.header.stamp), float(msg.flap_phase), float(msg.frequency)
    )


# =============================================================================================
# flapwing_msgs/ValidationReport (estimator node; appended by the estimator helper, issue 6)
# =============================================================================================
# Imported here rather than at the top so that this section stays appended as one block; the
# lead may move them up (and the name into __all__ at the top) when the file settles.
from flapwing_msgs.msg import ValidationReport  # noqa: E402

from flapwing_sim.core.compare import WindowComparison  # noqa: E402

__all__ += ['validation_report_msg']


def validation_report_msg(
    comparison: WindowComparison | None,
    *,
    window_start_ns: int,
    window_end_ns: int,
    frequency: float,
    trimmed_forward_speed: float = math.nan,
    trimmed_forward_speed_std: float = math.nan,
    status: str = 'ok',
) -> ValidationReport:
    """Window comparison (core) -> ``ValidationReport``.

    Args:
        comparison: Metrics of the window; None for a window that could not be compared
            (every metric is then NaN and ``samples``/``cycles`` are 0).
        window_start_ns: First compared instant [ns] on the ROS clock (simulation stamps).
        window_end_ns: Last compared instant [ns]; also the header stamp.
        frequency: Mean measured flapping frequency over the window [Hz].
        trimmed_forward_speed: Latest fitted forward speed [m/s] (NaN if none).
        trimmed_forward_speed_std: Its one-sigma uncertainty [m/s] (NaN if none).
        status: Human-readable summary.

    Returns:
        The message; ``time_shift`` [s] is the delay added to measured stamps
        (``measured(t + time_shift) ≈ simulated(t)``).
    """
    msg = ValidationReport()
    ns_to_time(window_end_ns, msg.header.stamp)
    ns_to_time(window_start_ns, msg.window_start)
    ns_to_time(window_end_ns, msg.window_end)
    msg.frequency = float(frequency)
    msg.trimmed_forward_speed = float(trimmed_forward_speed)
    msg.trimmed_forward_speed_std = float(trimmed_forward_speed_std)
    msg.status = status
    nan = math.nan
    if comparison is None:
        msg.samples = 0
        msg.cycles = 0
        for name in (
            'time_shift', 'thrust_rmse', 'lift_rmse', 'thrust_nrmse', 'lift_nrmse',
            'thrust_correlation', 'lift_correlation', 'mean_thrust_measured',
            'mean_thrust_simulated',
        ):  # fmt: skip
            setattr(msg, name, nan)
        return msg
    th, li = comparison.thrust, comparison.lift
    msg.samples = int(comparison.samples)
    msg.cycles = max(0, round(comparison.cycles))
    msg.time_shift = float(comparison.time_shift)
    msg.thrust_rmse = float(th.rmse)
    msg.lift_rmse = float(li.rmse)
    msg.thrust_nrmse = float(th.nrmse)
    msg.lift_nrmse = float(li.nrmse)
    msg.thrust_correlation = float(th.correlation)
    msg.lift_correlation = float(li.correlation)
    msg.mean_thrust_measured = float(th.mean_measured)
    msg.mean_thrust_simulated = float(th.mean_simulated)
    return msg


# --------------------------------------------------------------------------------------------
# Raw CDR readers of the 2 kHz streams (the estimator takes them raw: a struct read costs a few
# microseconds, a message conversion tens, and at 2 kHz that difference decides whether a node
# on a loaded machine keeps up).
# --------------------------------------------------------------------------------------------

import struct  # noqa: E402

__all__ += [
    'flap_state_from_cdr',
    'flap_state_with_angle_from_cdr',
    'motor_command_from_cdr',
    'power_electrical_from_cdr',
    'twist_frequency_from_cdr',
    'wrench_from_cdr',
]


def _cdr_header_end(raw: bytes) -> tuple[str, int, int, int]:
    """(endian, stamp sec, stamp nanosec, offset of the first 8-byte field) of a stamped msg."""
    endian = '<' if raw[1] & 1 else '>'
    sec, nsec, strlen = struct.unpack_from(endian + 'iII', raw, 4)
    pos = 12 + strlen  # relative to the end of the 4-byte encapsulation header
    pos = (pos + 7) & ~7
    return endian, sec, nsec, 4 + pos


def wrench_from_cdr(raw: bytes) -> tuple[int, float, float]:
    """``(stamp ns, force.x, force.z)`` of a serialized geometry_msgs/WrenchStamped.

    Raises:
        struct.error: Truncated or malformed bytes.
    """
    endian, sec, nsec, off = _cdr_header_end(raw)
    fx, _fy, fz = struct.unpack_from(endian + 'ddd', raw, off)
    return sec * NS_PER_S + nsec, fx, fz


def flap_state_from_cdr(raw: bytes) -> tuple[int, float, float]:
    """``(stamp ns, flap_phase [rad], frequency [Hz])`` of a serialized flapwing_msgs/FlapState.

    Raises:
        struct.error: Truncated or malformed bytes.
    """
    endian, sec, nsec, off = _cdr_header_end(raw)
    _angle, _rate, phase, freq = struct.unpack_from(endian + 'dddd', raw, off)
    return sec * NS_PER_S + nsec, phase, freq


def flap_state_with_angle_from_cdr(raw: bytes) -> tuple[int, float, float, float]:
    """``(stamp ns, flap_phase [rad], frequency [Hz], flap_angle [rad])`` of a FlapState.

    Raises:
        struct.error: Truncated or malformed bytes.
    """
    endian, sec, nsec, off = _cdr_header_end(raw)
    angle, _rate, phase, freq = struct.unpack_from(endian + 'dddd', raw, off)
    return sec * NS_PER_S + nsec, phase, freq, angle


def motor_command_from_cdr(raw: bytes) -> tuple[int, int, float]:
    """``(stamp ns, mode, value)`` of a serialized flapwing_msgs/MotorCommand.

    Raises:
        struct.error: Truncated or malformed bytes.
    """
    endian = '<' if raw[1] & 1 else '>'
    sec, nsec, strlen = struct.unpack_from(endian + 'iII', raw, 4)
    pos = 12 + strlen  # relative to the end of the 4-byte encapsulation header
    (mode,) = struct.unpack_from('B', raw, 4 + pos)
    pos = (pos + 1 + 7) & ~7
    (value,) = struct.unpack_from(endian + 'd', raw, 4 + pos)
    return sec * NS_PER_S + nsec, int(mode), float(value)


def power_electrical_from_cdr(raw: bytes) -> tuple[int, float]:
    """``(stamp ns, electrical [W])`` of a serialized flapwing_msgs/Power.

    Raises:
        struct.error: Truncated or malformed bytes.
    """
    endian, sec, nsec, off = _cdr_header_end(raw)
    _mechanical, electrical = struct.unpack_from(endian + 'dd', raw, off)
    return sec * NS_PER_S + nsec, electrical


def twist_frequency_from_cdr(raw: bytes) -> tuple[int, float]:
    """``(stamp ns, flap_frequency [Hz])`` of a serialized flapwing_msgs/WingTwist.

    Raises:
        struct.error: Truncated or malformed bytes.
    """
    endian, sec, nsec, off = _cdr_header_end(raw)
    _angle, _rate, freq = struct.unpack_from(endian + 'ddd', raw, off)
    return sec * NS_PER_S + nsec, freq


# --------------------------------------------------------------------------------------------
# Raw CDR writers of the sample streams (the simulator publishes 3 x 640 messages/s: building
# and serialising message objects costs some 30 times what these arrays do, benchmarks/README.md
# "sample encoding"; rclpy publishes the bytes as they are).
# --------------------------------------------------------------------------------------------

__all__ += ['SampleEncoder']

# XCDR1 little-endian encapsulation (identifier CDR_LE, options 0): valid on any host, and what
# rclpy's serialize_message produces on x86/ARM.
_CDR_LE = b'\x00\x01\x00\x00'


def _align(offset: int, size: int) -> int:
    return (offset + size - 1) & ~(size - 1)


class SampleEncoder:
    """Serialise blocks of model samples to the CDR bytes of the three sample topics.

    One numpy structured array per topic, laid out field by field as CDR (XCDR1, little
    endian) places them for this ``frame_id`` and span-node count, is filled column by column
    for a whole block; each row's bytes are then one message, identical to
    ``rclpy.serialization.serialize_message`` of the message :func:`wing_twist_msg`,
    :func:`wrench_msg` or :func:`power_msg` builds (tests/ros/test_sim_conversions.py).

    Args:
        frame_id: Header frame id (ASCII).
        nodes: Span nodes N of the twist arrays.
    """

    def __init__(self, frame_id: str, nodes: int) -> None:
        self.frame_id = frame_id
        self.nodes = nodes
        name = frame_id.encode('ascii') + b'\x00'
        # Offsets below are relative to the end of the 4-byte encapsulation header (CDR aligns
        # every primitive to its size from there).
        head = [('sec', '<i4', 0), ('nanosec', '<u4', 4), ('strlen', '<u4', 8),
                ('frame', f'S{len(name)}', 12)]  # fmt: skip
        body = _align(12 + len(name), 8)
        self._name = name
        self.twist = self._dtype(head, self._twist_fields(body, nodes))
        self.wrench = self._dtype(
            head,
            [(f, '<f8', body + 8 * i) for i, f in enumerate(('fx', 'fy', 'fz', 'tx', 'ty', 'tz'))],
        )
        self.power = self._dtype(
            head, [(f, '<f8', body + 8 * i) for i, f in enumerate(('mech', 'elec', 'volt', 'amp'))]
        )

    @staticmethod
    def _twist_fields(body: int, nodes: int) -> list[tuple[str, str | tuple[str, int], int]]:
        fields: list[tuple[str, str | tuple[str, int], int]] = [
            (f, '<f8', body + 8 * i) for i, f in enumerate(('angle', 'rate', 'freq', 'phase'))
        ]
        pos = body + 32
        for seq in ('span', 'twist', 'twist_rate', 'aoa'):
            fields.append((f'n_{seq}', '<u4', pos))
            pos = _align(pos + 4, 8)
            fields.append((seq, ('<f8', nodes), pos))
            pos += 8 * nodes
        return fields

    @staticmethod
    def _dtype(head: list[tuple[str, str, int]], fields: list[tuple[str, Any, int]]) -> np.dtype:
        every = [('enc', 'V4', 0)] + [(f, t, 4 + off) for f, t, off in head + fields]
        end = max(off + np.dtype(t).itemsize for _f, t, off in every)
        return np.dtype({
            'names': [f for f, _t, _o in every],
            'formats': [t for _f, t, _o in every],
            'offsets': [o for _f, _t, o in every],
            'itemsize': end,
        })  # fmt: skip

    def _rows(self, dtype: np.dtype, stamps_ns: Sequence[int]) -> np.ndarray:
        rows = np.zeros(len(stamps_ns), dtype=dtype)
        rows['enc'] = np.frombuffer(_CDR_LE, dtype='V4')[0]
        sec, nsec = np.divmod(np.asarray(stamps_ns, dtype=np.int64), NS_PER_S)
        rows['sec'] = sec
        rows['nanosec'] = nsec
        rows['strlen'] = len(self._name)
        rows['frame'] = self._name
        return rows

    @staticmethod
    def _split(rows: np.ndarray) -> list[bytes]:
        raw = rows.tobytes()
        size = rows.dtype.itemsize
        return [raw[i : i + size] for i in range(0, len(raw), size)]

    def encode(
        self, block: SampleBlock, stamps_ns: Sequence[int], start: int = 0
    ) -> tuple[list[bytes], list[bytes], list[bytes]]:
        """CDR bytes of ``sim/twist``, ``sim/wrench`` and ``sim/power`` for block rows.

        Args:
            block: Samples from :meth:`WingSimulation.advance_block`.
            stamps_ns: Header stamp [ns] of each encoded row, shape (R,).
            start: First block row encoded (rows ``start`` .. ``start + R - 1``).

        Returns:
            Three lists of R messages (bytes), oldest first.

        Raises:
            ValueError: The block has a different number of span nodes than the encoder.
        """
        if block.twist.shape[1] != self.nodes:
            msg = f'block has {block.twist.shape[1]} span nodes, encoder {self.nodes}'
            raise ValueError(msg)
        sl = slice(start, start + len(stamps_ns))
        tw = self._rows(self.twist, stamps_ns)
        tw['angle'] = block.flap_angle[sl]
        tw['rate'] = block.flap_rate[sl]
        tw['freq'] = block.frequency
        tw['phase'] = block.phase[sl]
        for seq in ('n_span', 'n_twist', 'n_twist_rate', 'n_aoa'):
            tw[seq] = self.nodes
        tw['span'] = block.span_stations
        tw['twist'] = block.twist[sl]
        tw['twist_rate'] = block.twist_rate[sl]
        tw['aoa'] = block.angle_of_attack[sl]
        wr = self._rows(self.wrench, stamps_ns)
        wr['fx'] = block.thrust[sl]
        wr['fz'] = block.lift[sl]
        wr['tx'] = block.hinge_moment[sl]
        pw = self._rows(self.power, stamps_ns)
        pw['mech'] = block.power[sl]
        pw['elec'] = pw['volt'] = pw['amp'] = math.nan
        return self._split(tw), self._split(wr), self._split(pw)
