"""Device configuration: config/rig.yaml parses, its calibration matches the virtual rig."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
import yaml

from flapwing_rig.devices import DeviceConfig, SensorParams, VirtualRigConfig
from flapwing_rig.devices.config import nest_mapping
from flapwing_rig.errors import ConfigError

RIG_YAML = Path(__file__).resolve().parents[3] / 'src' / 'flapwing_rig' / 'config' / 'rig.yaml'


@pytest.fixture(scope='module')
def params() -> dict:
    data = yaml.safe_load(RIG_YAML.read_text())
    return data['/**']['ros__parameters']


def test_rig_yaml_device_section_parses(params: dict) -> None:
    config = DeviceConfig.from_mapping(params['device'])
    assert config.backend == 'virtual'
    assert config.virtual.transport == 'pty'
    assert config.virtual.rig.firmware.watchdog_s == pytest.approx(params['watchdog_timeout_s'])
    assert math.isinf(config.virtual.rig.faults.disconnect_at_s)


def test_dotted_keys_as_ros_parameters_give_the_same_config(params: dict) -> None:
    def flatten(tree: dict, prefix: str = '') -> dict:
        out = {}
        for key, value in tree.items():
            if isinstance(value, dict):
                out.update(flatten(value, f'{prefix}{key}.'))
            else:
                out[f'{prefix}{key}'] = value
        return out

    flat = flatten(params['device'])
    assert 'virtual.faults.stall_at_s' in flat
    assert DeviceConfig.from_mapping(flat) == DeviceConfig.from_mapping(params['device'])
    assert nest_mapping(flat) == params['device']


def test_rig_yaml_calibration_inverts_the_virtual_sensor(params: dict) -> None:
    cal = params['calibration']
    sensor = VirtualRigConfig().sensor
    assert sensor == SensorParams()
    rng = np.random.default_rng(1)
    true = rng.uniform(-3.0, 3.0, (2, 50))  # thrust, lift [N]
    gain = np.array([[sensor.counts_per_newton_x], [sensor.counts_per_newton_z]])
    offset = np.array([[sensor.offset_x_counts], [sensor.offset_z_counts]])
    counts = offset + gain * (sensor.crosstalk_matrix @ true)  # the virtual sensor, noiseless
    scale = np.array(cal['load_scale_n_per_count'])[:, None]
    m = np.array(cal['crosstalk_matrix']).reshape(2, 2)
    recovered = m @ (scale * (counts - np.array(cal['load_offset_counts'])[:, None]))
    # The YAML holds 16 significant digits: recovery to ~1e-12 N.
    np.testing.assert_allclose(recovered, true, atol=1e-9)
    assert cal['flap_scale_rad_per_count'] == pytest.approx(1.0 / sensor.flap_counts_per_rad)
    assert cal['flap_offset_counts'] == sensor.flap_offset_counts


def test_rig_yaml_limits_are_inside_the_device_limits(params: dict) -> None:
    fw = DeviceConfig.from_mapping(params['device']).virtual.rig.firmware
    limits = params['limits']
    assert limits['voltage_max_v'] <= fw.max_voltage_v
    assert limits['frequency_max_hz'] <= fw.max_frequency_hz
    assert limits['ramp_rate_max_v_per_s'] <= fw.max_ramp_v_per_s
    # Heartbeats must arrive well inside the device watchdog.
    assert params['heartbeat_period_s'] <= fw.watchdog_s / 2


@pytest.mark.parametrize(
    ('mapping', 'match'),
    [
        ({'backend': 'usb'}, r'device\.backend'),
        ({'baud': -1}, r'device\.baud'),
        ({'bogus': 1}, r'device\.bogus'),
        ({'virtual.transport': 'tcp'}, r'device\.virtual\.transport'),
        ({'virtual.motor.deadband_v': -1.0}, r'device\.virtual\.motor.*deadband_v'),
        ({'virtual.faults.corrupt_rate': 'high'}, r'device\.virtual\.faults\.corrupt_rate'),
        ({'virtual.firmware.firmware': [1, 2]}, r'device\.virtual\.firmware\.firmware'),
        ({'virtual.sensor.nope': 1.0}, r'device\.virtual\.sensor\.nope'),
        ({'queue_size': 2.5}, r'device\.queue_size'),
    ],
)
def test_bad_values_name_the_key(mapping: dict, match: str) -> None:
    with pytest.raises(ConfigError, match=match):
        DeviceConfig.from_mapping(mapping)


def test_seed_minus_one_means_fresh_entropy() -> None:
    assert DeviceConfig.from_mapping({'virtual.seed': -1}).virtual.rig.seed is None
    assert DeviceConfig.from_mapping({'virtual': {'seed': 7}}).virtual.rig.seed == 7
