"""Parameters of the ``rig`` node: the frozen :class:`RigNodeConfig` and its declaration.

Every parameter is declared once, read-only, with its description, unit and range
(:func:`declare_rig_parameters`); an invalid value raises a ConfigError naming the parameter and
its valid range (the node then refuses to start). The ``device.*`` parameters are generated from
the device dataclasses' fields and docstrings. Split from :mod:`flapwing_rig.nodes.rig`.
"""

from __future__ import annotations

import dataclasses
import inspect
import math
import re
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from typing import Any, Final

from rclpy.exceptions import InvalidParameterValueException, ParameterException
from rclpy.lifecycle import Node as LifecycleNode

from flapwing_rig.calibration import CalibrationFile, read_calibration_file
from flapwing_rig.devices import DeviceConfig
from flapwing_rig.devices.config import VirtualDeviceConfig
from flapwing_rig.devices.virtual_rig import VirtualRigConfig
from flapwing_rig.errors import CalibrationError, ConfigError
from flapwing_rig.safety import CommandLimits
from flapwing_rig.signal_chain import Calibration
from flapwing_sim.ros_common import declare_typed

__all__ = ['RigNodeConfig', 'apply_calibration_file', 'declare_rig_parameters']

_RCL_PARAMETERS: Final = ('use_sim_time', 'start_type_description_service')
_TWO_PI: Final = 2.0 * math.pi


@dataclass(frozen=True)
class RigNodeConfig:
    """Every parameter of the rig node, validated (built once at start; read-only parameters).

    Attributes:
        device: Device backend and connection (``device.*``).
        calibration: Host calibration (``calibration.*``).
        limits: Motor command limits (``limits.*``).
        autostart: Configure and activate on start.
        frame_id: Header frame_id of the wrench and cycle messages (the vehicle body frame).
        poll_rate_hz: Rate of the device poll timer [Hz].
        heartbeat_period_s: Period of HEARTBEAT frames to the device [s].
        watchdog_timeout_s: Node-side command watchdog [s].
        ack_timeout_s: A motor command not ACKed within this trips ``no_ack`` [s].
        ack_retries: Re-sends of an unacknowledged motor command within ``ack_timeout_s``.
        link_timeout_s: No data from an open device for this long counts as a lost device [s].
        reconnect_backoff_initial_s: First reconnect delay [s] (doubles per failed attempt).
        reconnect_backoff_max_s: Largest reconnect delay [s].
        publish_decimation: rig/wrench carries block means of N samples (1: every sample).
        state_decimation: rig/flap_state and rig/power every N samples (power: block means).
        sample_queue_depth: KEEP_LAST depth of the sample topics (reliable) [messages].
        diagnostics_period_s: /diagnostics period [s].
        clock_resync_threshold_s: Device-clock offset error tolerated before re-estimation [s]
            (see :class:`~flapwing_rig.signal_chain.DeviceClock`).
        flap_phase_offset_rad: Crank phase at the cycle-start tachometer pulse [rad].
        flap_rate_window: Samples spanned by the flap-rate difference.
        settle_rel_tol: Relative settling tolerance of cycle metrics [-].
        settle_abs_tol_n: Absolute thrust settling tolerance [N].
        tare_mode: ``'auto'``, ``'device'`` or ``'host'``.
        tare_samples: Samples averaged per tare.
        tare_timeout_s: A tare not finished within this fails [s].
        estimate_mechanical_power: Publish an estimate of the mechanical power.
        friction_power_w: Frictional power subtracted for the estimate [W].
        mechanism_efficiency: Mechanism efficiency of the estimate [-].
        calibration_file: A ``calibration.yaml`` written by ``calibrate`` ('' none): read at
            configure, its values override ``calibration.*``.
    """

    device: DeviceConfig
    calibration: Calibration
    limits: CommandLimits
    autostart: bool = False
    frame_id: str = 'base_link'
    poll_rate_hz: float = 100.0
    heartbeat_period_s: float = 0.05
    watchdog_timeout_s: float = 0.2
    ack_timeout_s: float = 0.5
    ack_retries: int = 3
    link_timeout_s: float = 0.5
    reconnect_backoff_initial_s: float = 0.1
    reconnect_backoff_max_s: float = 2.0
    publish_decimation: int = 1
    state_decimation: int = 4
    sample_queue_depth: int = 1024
    diagnostics_period_s: float = 1.0
    clock_resync_threshold_s: float = 0.05
    flap_phase_offset_rad: float = 0.0
    flap_rate_window: int = 4
    settle_rel_tol: float = 0.02
    settle_abs_tol_n: float = 0.005
    tare_mode: str = 'auto'
    tare_samples: int = 1000
    tare_timeout_s: float = 3.0
    estimate_mechanical_power: bool = False
    friction_power_w: float = 4.8
    mechanism_efficiency: float = 0.8
    calibration_file: str = ''


# ---------------------------------------------------------------------------------------------
# Parameters
# ---------------------------------------------------------------------------------------------
def _attribute_docs(cls: type) -> dict[str, str]:
    """``name -> description`` from the Google-style ``Attributes:`` section of a docstring."""
    out: dict[str, str] = {}
    current = ''
    inside = False
    for line in (inspect.getdoc(cls) or '').splitlines():
        if line.strip() == 'Attributes:':
            inside = True
            continue
        if not inside:
            continue
        m = re.match(r'^ {4}(\w+): (.*)$', line)
        if m:
            current = m[1]
            out[current] = m[2].strip()
        elif line.startswith(' ' * 8) and current:
            out[current] += ' ' + line.strip()
        elif line.strip():
            break
    return out


def _default(f: dataclasses.Field[Any]) -> Any:
    if f.default is not dataclasses.MISSING:
        return f.default
    if f.default_factory is not dataclasses.MISSING:
        return f.default_factory()
    msg = f'field {f.name} has no default'
    raise TypeError(msg)


def _device_leaves() -> Iterator[tuple[str, Any, str]]:
    """``(dotted key under device., default, description)`` of every device parameter.

    The tree is the one :meth:`DeviceConfig.from_mapping` reads: DeviceConfig's fields, then
    ``virtual.*`` (VirtualDeviceConfig without ``rig``, and VirtualRigConfig's fields at the same
    level, recursing into motor/mechanism/sensor/firmware/faults).
    """

    def walk(cls: type, prefix: str, skip: tuple[str, ...] = ()) -> Iterator[tuple[str, Any, str]]:
        docs = _attribute_docs(cls)
        for f in dataclasses.fields(cls):  # type: ignore[arg-type]
            if not f.init or f.name in skip:
                continue
            default = _default(f)
            if dataclasses.is_dataclass(default):
                yield from walk(type(default), f'{prefix}{f.name}.')
                continue
            if isinstance(default, tuple):
                default = list(default)
            if default is None:
                default = -1
            yield f'{prefix}{f.name}', default, docs.get(f.name, f.name)

    yield from walk(DeviceConfig, '', skip=('virtual',))
    yield from walk(VirtualDeviceConfig, 'virtual.', skip=('rig',))
    yield from walk(VirtualRigConfig, 'virtual.')


_DEVICE_CHOICES: Final = {
    'backend': ('serial', 'virtual', 'replay'),
    'virtual.transport': ('pty', 'socketpair'),
    'virtual.faults.saturate_axis': ('x', 'z', 'both'),
}


class _Declarer:
    """Declares parameters once, read-only, and turns every failure into a ConfigError."""

    def __init__(self, node: LifecycleNode) -> None:
        self.node = node
        self.names: list[str] = []

    def _override(self, name: str) -> Any:
        overrides = getattr(self.node, '_parameter_overrides', {}) or {}
        param = overrides.get(name)
        return param.value if param is not None else '?'

    def __call__(
        self,
        name: str,
        default: Any,
        description: str,
        *,
        unit: str = '',
        lo: float | None = None,
        hi: float | None = None,
        choices: Sequence[str] = (),
    ) -> Any:
        self.names.append(name)
        rng = ''
        if lo is not None or hi is not None:
            rng = f' [{"-inf" if lo is None else f"{lo:g}"}, {"inf" if hi is None else f"{hi:g}"}]'
        try:
            value = declare_typed(
                self.node,
                name,
                default,
                description,
                unit=unit,
                min_value=lo,
                max_value=hi,
                choices=choices,
                read_only=True,
            )
        except InvalidParameterValueException:
            # rclpy's own range check (declare_typed puts finite ranges in the descriptor).
            value = self._override(name)
            msg = f'parameter {name}={value!r} is outside{rng}{" " + unit if unit else ""}'
            raise ConfigError(msg) from None
        except ParameterException as err:
            kind = type(default).__name__
            if isinstance(default, list) and default:
                kind = f'list of {type(default[0]).__name__}'
            msg = (
                f'parameter {name}: {err} (expected {kind}{rng}'
                f'{" " + unit if unit else ""}; write floats with a decimal point, e.g. 12.0)'
            )
            raise ConfigError(msg) from None
        numeric = isinstance(value, int | float) and not isinstance(value, bool)
        if numeric and ((lo is not None and value < lo) or (hi is not None and value > hi)):
            msg = f'parameter {name}={value!r} is outside{rng}{" " + unit if unit else ""}'
            raise ConfigError(msg)
        if choices and value not in choices:
            msg = f'parameter {name}={value!r} is not one of {list(choices)}'
            raise ConfigError(msg)
        return value


def declare_rig_parameters(node: LifecycleNode) -> RigNodeConfig:
    """Declare every parameter of the rig node (read-only) and build the frozen config.

    Raises:
        ConfigError: A value is invalid; the message names the parameter and its valid range.
    """
    p = _Declarer(node)
    # Device: one parameter per field of the device dataclasses (descriptions from their docs).
    device: dict[str, Any] = {}
    for key, default, doc in _device_leaves():
        device[key] = p(f'device.{key}', default, doc, choices=_DEVICE_CHOICES.get(key, ()))
    try:
        device_config = DeviceConfig.from_mapping(device)
    except ConfigError as err:
        msg = f'parameter {err}'
        raise ConfigError(msg) from None
    d = Calibration()
    try:
        calibration = Calibration(
            load_scale_n_per_count=tuple(
                p(
                    'calibration.load_scale_n_per_count',
                    list(d.load_scale_n_per_count),
                    'Load scale (x thrust, z lift)',
                    unit='N/count',
                )
            ),  # type: ignore[arg-type]
            load_offset_counts=tuple(
                p(
                    'calibration.load_offset_counts',
                    list(d.load_offset_counts),
                    'Zero-load readings (x, z); not used while the device reports TARED',
                    unit='counts',
                )
            ),  # type: ignore[arg-type]
            crosstalk_matrix=tuple(
                p(
                    'calibration.crosstalk_matrix',
                    list(d.crosstalk_matrix),
                    'Cross-talk decoupling matrix M, row-major (xx, xz, zx, zz): F = M @ scaled',
                )
            ),  # type: ignore[arg-type]
            flap_scale_rad_per_count=p(
                'calibration.flap_scale_rad_per_count',
                d.flap_scale_rad_per_count,
                'Flap sensor scale',
                unit='rad/count',
            ),
            flap_offset_counts=p(
                'calibration.flap_offset_counts',
                d.flap_offset_counts,
                'Flap sensor reading at zero flap angle',
                unit='counts',
            ),
            tach_pulses_per_cycle=p(
                'calibration.tach_pulses_per_cycle',
                d.tach_pulses_per_cycle,
                'Tachometer pulses per flapping cycle',
                lo=1,
                hi=255,
            ),
        )
        lim = CommandLimits()
        limits = CommandLimits(
            voltage_max_v=p(
                'limits.voltage_max_v',
                lim.voltage_max_v,
                'Largest voltage set-point',
                unit='V',
                lo=0.0,
                hi=48.0,
            ),
            frequency_max_hz=p(
                'limits.frequency_max_hz',
                lim.frequency_max_hz,
                'Largest frequency set-point',
                unit='Hz',
                lo=0.0,
                hi=100.0,
            ),
            ramp_rate_max_v_per_s=p(
                'limits.ramp_rate_max_v_per_s',
                lim.ramp_rate_max_v_per_s,
                'Largest voltage ramp rate',
                unit='V/s',
                lo=1e-3,
                hi=1e4,
            ),
            ramp_rate_max_hz_per_s=p(
                'limits.ramp_rate_max_hz_per_s',
                lim.ramp_rate_max_hz_per_s,
                'Largest frequency ramp rate',
                unit='Hz/s',
                lo=1e-3,
                hi=1e4,
            ),
            default_ramp_v_per_s=p(
                'limits.default_ramp_v_per_s',
                lim.default_ramp_v_per_s,
                'Voltage ramp used for ramp_rate 0 (<= ramp_rate_max_v_per_s)',
                unit='V/s',
                lo=1e-3,
                hi=1e4,
            ),
            default_ramp_hz_per_s=p(
                'limits.default_ramp_hz_per_s',
                lim.default_ramp_hz_per_s,
                'Frequency ramp used for ramp_rate 0 (<= ramp_rate_max_hz_per_s)',
                unit='Hz/s',
                lo=1e-3,
                hi=1e4,
            ),
            over_force_n=p(
                'limits.over_force_n',
                lim.over_force_n,
                '|thrust| or |lift| above this stops the motor',
                unit='N',
                lo=1e-3,
                hi=1e4,
            ),
        )
    except ConfigError as err:
        text = str(err)
        msg = text if text.startswith('parameter ') else f'parameter {text}'
        raise ConfigError(msg) from None
    c = RigNodeConfig(device=device_config, calibration=calibration, limits=limits)
    config = dataclasses.replace(
        c,
        autostart=p('autostart', c.autostart, 'Configure and activate on start (unattended use)'),
        frame_id=p('frame_id', c.frame_id, 'frame_id of rig/wrench and rig/cycle (body frame)'),
        poll_rate_hz=p(
            'poll_rate_hz', c.poll_rate_hz, 'Device poll timer rate', unit='Hz', lo=20.0, hi=2000.0
        ),
        heartbeat_period_s=p(
            'heartbeat_period_s',
            c.heartbeat_period_s,
            'Heartbeat period to the device (<= device watchdog / 4)',
            unit='s',
            lo=0.005,
            hi=1.0,
        ),
        watchdog_timeout_s=p(
            'watchdog_timeout_s',
            c.watchdog_timeout_s,
            'Node-side watchdog: no motor command for this long stops the motor',
            unit='s',
            lo=0.02,
            hi=10.0,
        ),
        ack_timeout_s=p(
            'ack_timeout_s',
            c.ack_timeout_s,
            'A motor command the device does not ACK within this stops the motor',
            unit='s',
            lo=0.01,
            hi=10.0,
        ),
        ack_retries=p(
            'ack_retries',
            c.ack_retries,
            'Re-sends of a motor command whose ACK is missing, spread over ack_timeout_s',
            lo=0,
            hi=20,
        ),
        link_timeout_s=p(
            'link_timeout_s',
            c.link_timeout_s,
            'No data from the device for this long counts as a lost device',
            unit='s',
            lo=0.02,
            hi=60.0,
        ),
        reconnect_backoff_initial_s=p(
            'reconnect.backoff_initial_s',
            c.reconnect_backoff_initial_s,
            'First reconnect delay after a lost device (doubles per failed attempt)',
            unit='s',
            lo=0.0,
            hi=60.0,
        ),
        reconnect_backoff_max_s=p(
            'reconnect.backoff_max_s',
            c.reconnect_backoff_max_s,
            'Largest reconnect delay',
            unit='s',
            lo=0.01,
            hi=600.0,
        ),
        publish_decimation=p(
            'publish_decimation',
            c.publish_decimation,
            'rig/wrench carries block means of N samples (1: every sample)',
            lo=1,
            hi=10000,
        ),
        state_decimation=p(
            'state_decimation',
            c.state_decimation,
            'rig/flap_state and rig/power every N samples (power: block means)',
            lo=1,
            hi=10000,
        ),
        sample_queue_depth=p(
            'sample_queue_depth',
            c.sample_queue_depth,
            'Reliable KEEP_LAST depth of rig/wrench, rig/flap_state, rig/power (0.5 s at 2 kHz)',
            lo=1,
            hi=100000,
        ),
        diagnostics_period_s=p(
            'diagnostics_period_s',
            c.diagnostics_period_s,
            'Period of /diagnostics',
            unit='s',
            lo=0.05,
            hi=60.0,
        ),
        clock_resync_threshold_s=p(
            'clock.resync_threshold_s',
            c.clock_resync_threshold_s,
            'Device-clock offset error tolerated before it is re-estimated',
            unit='s',
            lo=1e-3,
            hi=60.0,
        ),
        flap_phase_offset_rad=p(
            'flap.phase_offset_rad',
            c.flap_phase_offset_rad,
            'Crank phase of the cycle-start tachometer pulse',
            unit='rad',
            lo=-_TWO_PI,
            hi=_TWO_PI,
        ),
        flap_rate_window=p(
            'flap.rate_window_samples',
            c.flap_rate_window,
            'Samples spanned by the flap-rate difference',
            lo=1,
            hi=1000,
        ),
        settle_rel_tol=p(
            'cycle.settle_rel_tol',
            c.settle_rel_tol,
            'Relative cycle-to-cycle change of frequency and mean thrust for "settled"',
            lo=0.0,
            hi=1.0,
        ),
        settle_abs_tol_n=p(
            'cycle.settle_abs_tol_n',
            c.settle_abs_tol_n,
            'Absolute cycle-to-cycle change of mean thrust for "settled"',
            unit='N',
            lo=0.0,
            hi=100.0,
        ),
        tare_mode=p(
            'tare.mode',
            c.tare_mode,
            'Where rig/tare zeroes the loads (auto: on the device if it can)',
            choices=('auto', 'device', 'host'),
        ),
        tare_samples=p(
            'tare.samples', c.tare_samples, 'Samples averaged by a tare', lo=1, hi=65535
        ),
        tare_timeout_s=p(
            'tare.timeout_s',
            c.tare_timeout_s,
            'A tare not finished within this fails',
            unit='s',
            lo=0.05,
            hi=600.0,
        ),
        estimate_mechanical_power=p(
            'power.estimate_mechanical',
            c.estimate_mechanical_power,
            'Estimate mechanical power as efficiency * (V I - friction) (else NaN)',
        ),
        friction_power_w=p(
            'power.friction_w',
            c.friction_power_w,
            'Frictional power of the mechanism (paper Sec. 6: 4.8 W)',
            unit='W',
            lo=0.0,
            hi=1e4,
        ),
        mechanism_efficiency=p(
            'power.mechanism_efficiency',
            c.mechanism_efficiency,
            'Wing power / shaft power of the mechanism',
            lo=0.01,
            hi=1.0,
        ),
        calibration_file=p(
            'calibration_file',
            c.calibration_file,
            "calibration.yaml written by `calibrate` ('' none): read at configure, its "
            'calibration: values override calibration.*',
        ),
    )
    if config.reconnect_backoff_initial_s > config.reconnect_backoff_max_s:
        msg = (
            f'parameter reconnect.backoff_initial_s={config.reconnect_backoff_initial_s!r} is '
            f'outside [0, reconnect.backoff_max_s={config.reconnect_backoff_max_s!r}]'
        )
        raise ConfigError(msg)
    if not config.frame_id:
        msg = "parameter frame_id='' must not be empty"
        raise ConfigError(msg)
    if config.heartbeat_period_s >= config.watchdog_timeout_s:
        msg = (
            f'parameter heartbeat_period_s={config.heartbeat_period_s!r} is outside '
            f'[0.005, watchdog_timeout_s={config.watchdog_timeout_s!r})'
        )
        raise ConfigError(msg)
    overrides = getattr(node, '_parameter_overrides', {}) or {}
    unknown = sorted(
        k
        for k in overrides
        if k not in p.names and k not in _RCL_PARAMETERS and not k.startswith('qos_overrides.')
    )
    if unknown:
        node.get_logger().warning(f'ignoring unknown parameter(s): {", ".join(unknown)}')
    return config


def apply_calibration_file(config: RigNodeConfig) -> tuple[RigNodeConfig, CalibrationFile | None]:
    """``config`` with the values of its ``calibration_file`` (if any) over ``calibration.*``.

    Raises:
        CalibrationError: Missing or malformed file; the message names the file and the key.
    """
    if not config.calibration_file:
        return config, None
    cal_file = read_calibration_file(config.calibration_file)
    fields = {f.name for f in dataclasses.fields(Calibration)}
    values = {k: v for k, v in cal_file.values.items() if k in fields}
    try:
        calibration = dataclasses.replace(config.calibration, **values)
    except ConfigError as err:
        msg = f'calibration file {cal_file.path!r}: key {err}'
        raise CalibrationError(msg) from None
    return dataclasses.replace(config, calibration=calibration), cal_file
