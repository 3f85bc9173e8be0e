"""Rig device layer (ROS-free): one interface, backends chosen by ``device.backend``.

Typical use (what the rig node does)::

    config = DeviceConfig.from_mapping(params['device'])
    device = make_device(config)           # not opened yet
    device.open()                          # DeviceOpenError if the port is missing
    hello = device.handshake(config.handshake_timeout_s)
    ...
    frames = device.poll()                 # from a timer; never blocks; DeviceLostError
    device.send(Heartbeat())               # from a timer, faster than hello.watchdog_ms
    device.send(MotorCommand(MotorMode.VOLTAGE, 6.0, ramp_rate=5.0))
    ...
    device.close()

Backends (the plugin map :data:`DEVICE_BACKENDS`): ``serial`` (pyserial), ``virtual`` (emulated
rig behind a pseudo-terminal or socketpair), ``replay`` (recorded byte stream).
"""

from __future__ import annotations

from typing import Any

from flapwing_rig.devices.base import Device, DeviceState, DeviceStats, StreamingDevice, Transport
from flapwing_rig.devices.config import DeviceConfig, VirtualDeviceConfig
from flapwing_rig.devices.load_model import HarmonicLoadModel, LoadModel, TableLoadModel
from flapwing_rig.devices.pty_bridge import BridgeStats, RigBridge
from flapwing_rig.devices.replay_device import ReplayDevice
from flapwing_rig.devices.serial_device import SerialDevice
from flapwing_rig.devices.virtual_device import VirtualDevice, make_load_model
from flapwing_rig.devices.virtual_rig import (
    FaultConfig,
    FirmwareParams,
    MechanismParams,
    MotorParams,
    RigState,
    RigStats,
    SensorParams,
    VirtualRig,
    VirtualRigConfig,
)
from flapwing_rig.errors import ConfigError

__all__ = [
    'DEVICE_BACKENDS',
    'BridgeStats',
    'Device',
    'DeviceConfig',
    'DeviceState',
    'DeviceStats',
    'FaultConfig',
    'FirmwareParams',
    'HarmonicLoadModel',
    'LoadModel',
    'MechanismParams',
    'MotorParams',
    'ReplayDevice',
    'RigBridge',
    'RigState',
    'RigStats',
    'SensorParams',
    'SerialDevice',
    'StreamingDevice',
    'TableLoadModel',
    'Transport',
    'VirtualDevice',
    'VirtualDeviceConfig',
    'VirtualRig',
    'VirtualRigConfig',
    'make_device',
    'make_load_model',
]

DEVICE_BACKENDS: dict[str, type[SerialDevice] | type[VirtualDevice] | type[ReplayDevice]] = {
    'serial': SerialDevice,
    'virtual': VirtualDevice,
    'replay': ReplayDevice,
}
"""Backend name (``device.backend``) -> device class (each has ``from_config``)."""


def make_device(config: DeviceConfig, **kwargs: Any) -> StreamingDevice:
    """Create (not open) the device selected by ``config.backend``.

    Args:
        config: Device configuration.
        **kwargs: Passed to the backend's ``from_config`` (e.g. ``load_model=`` for 'virtual').

    Raises:
        ConfigError: Unknown backend.
    """
    try:
        cls = DEVICE_BACKENDS[config.backend]
    except KeyError:
        msg = f'device.backend={config.backend!r} is not one of {sorted(DEVICE_BACKENDS)}'
        raise ConfigError(msg) from None
    return cls.from_config(config, **kwargs)
