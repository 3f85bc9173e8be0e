"""Typed configuration of the device layer (the ``device.*`` keys of config/rig.yaml).

:meth:`DeviceConfig.from_mapping` accepts the ``device`` section either nested (as in the YAML
file) or flattened with dotted keys (as ROS parameters arrive, e.g.
``'virtual.faults.stall_at_s'``); it validates every value and names the offending key in errors.
"""

from __future__ import annotations

import dataclasses
import math
import types
import typing
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any, Final, TypeVar

from flapwing_rig.devices.virtual_rig import VirtualRigConfig
from flapwing_rig.errors import ConfigError

__all__ = ['DeviceConfig', 'VirtualDeviceConfig', 'dataclass_from_mapping', 'nest_mapping']

BACKENDS: Final = ('serial', 'virtual', 'replay')
T = TypeVar('T')


@dataclass(frozen=True)
class VirtualDeviceConfig:
    """``device.virtual.*``: the emulated rig and how it is connected.

    Attributes:
        transport: ``'pty'`` (through a pseudo-terminal and pyserial: the serial path) or
            ``'socketpair'`` (in-process socket, no termios).
        batch_s: Pacing period of the rig thread; SAMPLE frames are written in batches [s].
        load_model: ``'harmonic'`` (analytic stand-in), ``'core'`` (the model core of
            flapwing_sim, tabulated at start-up) or a path to a saved table (``.npz``).
        link_path: Optional stable symlink to the pty slave ('' for none).
        rig: Rig physics, firmware and faults (keys ``seed``, ``noise_scale``, ``motor.*``,
            ``mechanism.*``, ``sensor.*``, ``firmware.*``, ``faults.*`` at this level).
    """

    transport: str = 'pty'
    batch_s: float = 0.004
    load_model: str = 'harmonic'
    link_path: str = ''
    rig: VirtualRigConfig = field(default_factory=VirtualRigConfig)

    def __post_init__(self) -> None:
        if self.transport not in ('pty', 'socketpair'):
            msg = f"device.virtual.transport={self.transport!r} is not one of 'pty', 'socketpair'"
            raise ConfigError(msg)
        if not 1e-4 <= self.batch_s <= 0.1:
            msg = f'device.virtual.batch_s={self.batch_s!r} is outside [0.0001, 0.1]'
            raise ConfigError(msg)


@dataclass(frozen=True)
class DeviceConfig:
    """``device.*``: which backend and how to reach it.

    Attributes:
        backend: ``'serial'``, ``'virtual'`` or ``'replay'``.
        port: Serial device path (serial) or recorded byte stream file (replay).
        baud: Serial baud rate; replay paces at baud / 10 bytes per second (0: unpaced).
        exclusive: Lock the serial port exclusively.
        read_timeout_s: Longest wait of one transport read (reader batching latency) [s].
        write_timeout_s: Longest wait of one write [s].
        queue_size: Frames buffered between the reader thread and ``poll()``.
        handshake_timeout_s: How long ``handshake()`` waits for HELLO [s].
        virtual: Virtual-rig settings (backend 'virtual' only).
    """

    backend: str = 'virtual'
    port: str = '/dev/ttyUSB0'
    baud: int = 921600
    exclusive: bool = True
    read_timeout_s: float = 0.005
    write_timeout_s: float = 0.05
    queue_size: int = 8192
    handshake_timeout_s: float = 1.0
    virtual: VirtualDeviceConfig = field(default_factory=VirtualDeviceConfig)

    def __post_init__(self) -> None:
        if self.backend not in BACKENDS:
            msg = f'device.backend={self.backend!r} is not one of {BACKENDS}'
            raise ConfigError(msg)
        checks = (
            ('baud', self.baud, 0, 20_000_000),
            ('read_timeout_s', self.read_timeout_s, 1e-4, 1.0),
            ('write_timeout_s', self.write_timeout_s, 1e-4, 10.0),
            ('queue_size', self.queue_size, 1, 10_000_000),
            ('handshake_timeout_s', self.handshake_timeout_s, 0.01, 60.0),
        )
        for name, value, lo, hi in checks:
            if not lo <= value <= hi:
                msg = f'device.{name}={value!r} is outside [{lo}, {hi}]'
                raise ConfigError(msg)

    @classmethod
    def from_mapping(cls, mapping: Mapping[str, Any]) -> DeviceConfig:
        """Build from the ``device`` section (nested and/or dotted keys, without 'device.').

        Raises:
            ConfigError: Unknown key, wrong type or out-of-range value (named as device.KEY).
        """
        tree = nest_mapping(mapping)
        virtual = tree.pop('virtual', {})
        if not isinstance(virtual, Mapping):
            msg = f'device.virtual must be a mapping, got {virtual!r}'
            raise ConfigError(msg)
        virtual = dict(virtual)
        rig_keys = {f.name for f in dataclasses.fields(VirtualRigConfig)}
        rig_tree = {k: virtual.pop(k) for k in list(virtual) if k in rig_keys}
        if rig_tree.get('seed') is not None and rig_tree['seed'] < 0:
            rig_tree['seed'] = None  # -1 in YAML / ROS parameters: fresh entropy
        rig = dataclass_from_mapping(VirtualRigConfig, rig_tree, 'device.virtual')
        vdev = dataclass_from_mapping(VirtualDeviceConfig, virtual, 'device.virtual', rig=rig)
        return dataclass_from_mapping(cls, tree, 'device', virtual=vdev)


def nest_mapping(mapping: Mapping[str, Any]) -> dict[str, Any]:
    """Turn dotted keys into nested dicts (``{'a.b': 1}`` -> ``{'a': {'b': 1}}``), merging.

    Raises:
        ConfigError: A key is both a value and a section.
    """
    out: dict[str, Any] = {}
    for key, value in mapping.items():
        parts = str(key).split('.')
        node = out
        for part in parts[:-1]:
            child = node.setdefault(part, {})
            if not isinstance(child, dict):
                msg = f'config key {key!r}: {part!r} is both a value and a section'
                raise ConfigError(msg)
            node = child
        leaf = parts[-1]
        if isinstance(value, Mapping):
            existing = node.setdefault(leaf, {})
            if not isinstance(existing, dict):
                msg = f'config key {key!r} is both a value and a section'
                raise ConfigError(msg)
            for sub_key, sub_value in nest_mapping(value).items():
                existing[sub_key] = sub_value
        else:
            node[leaf] = value
    return out


def _coerce(key: str, value: Any, hint: Any) -> Any:
    origin = typing.get_origin(hint)
    if origin in (typing.Union, types.UnionType):
        args = typing.get_args(hint)
        if value is None and type(None) in args:
            return None
        inner = [a for a in args if a is not type(None)]
        return _coerce(key, value, inner[0])
    if dataclasses.is_dataclass(hint) and isinstance(hint, type):
        if not isinstance(value, Mapping):
            msg = f'{key} must be a mapping, got {value!r}'
            raise ConfigError(msg)
        return dataclass_from_mapping(hint, value, key)
    if origin is tuple:
        args = typing.get_args(hint)
        if not isinstance(value, list | tuple) or len(value) != len(args):
            msg = f'{key}={value!r} must be a list of {len(args)} values'
            raise ConfigError(msg)
        return tuple(
            _coerce(f'{key}[{i}]', v, a) for i, (v, a) in enumerate(zip(value, args, strict=True))
        )
    if hint is bool:
        if not isinstance(value, bool):
            msg = f'{key}={value!r} must be true or false'
            raise ConfigError(msg)
        return value
    if hint is int:
        if isinstance(value, bool) or not (
            isinstance(value, int) or (isinstance(value, float) and value.is_integer())
        ):
            msg = f'{key}={value!r} must be an integer'
            raise ConfigError(msg)
        return int(value)
    if hint is float:
        if isinstance(value, str) and value.strip().lower() in ('inf', '.inf', '+inf'):
            return math.inf
        if isinstance(value, bool) or not isinstance(value, int | float):
            msg = f'{key}={value!r} must be a number'
            raise ConfigError(msg)
        return float(value)
    if hint is str:
        if not isinstance(value, str):
            msg = f'{key}={value!r} must be a string'
            raise ConfigError(msg)
        return value
    return value


def dataclass_from_mapping(
    cls: type[T], mapping: Mapping[str, Any], prefix: str, **given: Any
) -> T:
    """Build dataclass ``cls`` from a (nested) mapping, checking keys and types.

    Args:
        cls: A dataclass type.
        mapping: Field name -> value (nested mappings for dataclass-typed fields).
        prefix: Dotted key prefix used in error messages.
        **given: Fields already built (not read from ``mapping``).

    Raises:
        ConfigError: Unknown key, wrong type, or a validation error of ``cls`` (re-raised with the
            prefix).
    """
    if not dataclasses.is_dataclass(cls):
        msg = f'{cls!r} is not a dataclass'
        raise TypeError(msg)
    hints = typing.get_type_hints(cls)
    names = {f.name for f in dataclasses.fields(cls) if f.init}
    unknown = sorted(set(mapping) - names - set(given))
    if unknown:
        keys = ', '.join(f'{prefix}.{k}' for k in unknown)
        msg = f'unknown key(s) {keys}; valid: {sorted(names)}'
        raise ConfigError(msg)
    kwargs = dict(given)
    for name, value in mapping.items():
        kwargs[name] = _coerce(f'{prefix}.{name}', value, hints[name])
    try:
        return cls(**kwargs)
    except ConfigError as err:
        msg = f'{prefix}: {err}'
        raise ConfigError(msg) from None
