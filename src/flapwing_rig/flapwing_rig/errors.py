"""Exceptions of flapwing_rig.

Every exception derives from a builtin so callers can catch broadly (``OSError``, ``ValueError``)
or precisely. Messages name the offending key or field, its value and the valid range; low-level
failures (pyserial, ``OSError``) are translated at the device boundary with ``raise ... from err``.
"""

from __future__ import annotations

__all__ = [
    'CalibrationError',
    'ConfigError',
    'DeviceError',
    'DeviceLostError',
    'DeviceOpenError',
    'DeviceTimeoutError',
    'ProtocolError',
    'ProtocolVersionError',
]


class ConfigError(ValueError):
    """A configuration key (rig.yaml / node parameter) has an invalid value or is unknown."""


class ProtocolError(ValueError):
    """A frame cannot be encoded: a field is outside the range its wire type can carry."""


class DeviceError(OSError):
    """Base class of errors raised by rig devices (serial, virtual, replay)."""


class DeviceOpenError(DeviceError):
    """The device could not be opened (missing port, permission denied, port busy)."""


class DeviceLostError(DeviceError):
    """The device went away while open (serial error, EOF, pseudo-terminal closed).

    The device is unusable afterwards; the caller closes it and reopens it (with back-off).
    """


class DeviceTimeoutError(DeviceError, TimeoutError):
    """The device did not answer in time (e.g. no HELLO after GET_VERSION)."""


class ProtocolVersionError(DeviceError):
    """The device speaks a protocol version this host does not support."""


class CalibrationError(ValueError):
    """A calibration plan, measurement or file is invalid (the message names file and key)."""
