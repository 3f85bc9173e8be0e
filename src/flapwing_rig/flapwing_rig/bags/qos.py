"""Offered-QoS records for bag topics, built from plain values (no rclpy needed).

rosbag2 stores, per topic, the QoS profiles its publishers offered, so that a player can offer
the same. The rosbags enums use the rmw numeric values (``rmw/types.h``), so an rclpy profile
converts field by field: ``make_qos(reliability=profile.reliability.value, ...)``.
"""

from __future__ import annotations

from enum import Enum
from typing import TypeVar

from rosbags.interfaces import (
    Qos,
    QosDurability,
    QosHistory,
    QosLiveliness,
    QosReliability,
    QosTime,
)

from .errors import BagConfigError

_E = TypeVar('_E', bound=Enum)
_NS_PER_S = 1_000_000_000
# RMW_DURATION_INFINITE of rmw/time.h (INT64_MAX ns), how rosbag2 on Jazzy writes "no deadline".
DURATION_INFINITE_NS = 2**63 - 1


def _enum(cls: type[_E], value: str | int | _E, name: str) -> _E:
    """Convert a name ('reliable'), an rmw integer (1) or an enum member to ``cls``."""
    if isinstance(value, cls):
        return value
    try:
        if isinstance(value, str):
            return cls.__members__[value.strip().upper()]
        return cls(int(value))  # type: ignore[arg-type]
    except (KeyError, ValueError, TypeError):
        valid = ', '.join(m.lower() for m in cls.__members__)
        msg = f'QoS {name}={value!r} is not one of {valid} (or their rmw integer values)'
        raise BagConfigError(msg) from None


def qos_time(ns: int) -> QosTime:
    """Split a non-negative duration in integer nanoseconds into rosbag2's ``{sec, nsec}``."""
    if ns < 0:
        msg = f'QoS duration {ns} ns must be >= 0'
        raise BagConfigError(msg)
    return QosTime(ns // _NS_PER_S, ns % _NS_PER_S)


def make_qos(
    *,
    reliability: str | int | QosReliability = QosReliability.RELIABLE,
    durability: str | int | QosDurability = QosDurability.VOLATILE,
    history: str | int | QosHistory = QosHistory.KEEP_LAST,
    depth: int = 10,
    deadline_ns: int = 0,
    lifespan_ns: int = 0,
    liveliness: str | int | QosLiveliness = QosLiveliness.AUTOMATIC,
    liveliness_lease_duration_ns: int = 0,
    avoid_ros_namespace_conventions: bool = False,
) -> Qos:
    """Build one offered-QoS profile as stored in a rosbag2 bag.

    Args:
        reliability: 'reliable', 'best_effort', 'system_default', ... or the rmw integer.
        durability: 'volatile', 'transient_local', ... or the rmw integer.
        history: 'keep_last', 'keep_all', ... or the rmw integer.
        depth: History depth [messages], >= 0.
        deadline_ns: Deadline [ns]; 0 = unspecified, :data:`DURATION_INFINITE_NS` = infinite.
        lifespan_ns: Lifespan [ns]; same conventions.
        liveliness: 'automatic', 'manual_by_topic', ... or the rmw integer.
        liveliness_lease_duration_ns: Lease duration [ns]; same conventions.
        avoid_ros_namespace_conventions: The rmw flag of that name.

    Returns:
        A rosbags :class:`~rosbags.interfaces.Qos`.

    Raises:
        BagConfigError: A policy name or value is not valid.
    """
    if depth < 0:
        msg = f'QoS depth={depth} must be >= 0'
        raise BagConfigError(msg)
    return Qos(
        _enum(QosHistory, history, 'history'),
        int(depth),
        _enum(QosReliability, reliability, 'reliability'),
        _enum(QosDurability, durability, 'durability'),
        qos_time(deadline_ns),
        qos_time(lifespan_ns),
        _enum(QosLiveliness, liveliness, 'liveliness'),
        qos_time(liveliness_lease_duration_ns),
        bool(avoid_ros_namespace_conventions),
    )
