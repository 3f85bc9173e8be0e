"""Parameters: the spec table, validation messages, YAML loading and overrides."""

from __future__ import annotations

import dataclasses
import math

import pytest
import yaml

from flapwing_sim.core import (
    PARAM_SPECS,
    SPECS_BY_KEY,
    ModelParams,
    ParameterError,
    find_config,
    load_params,
    parse_override,
)

# issue 3: other tools rely on exactly these dotted keys.
REQUIRED_KEYS = (
    'vehicle.half_span', 'vehicle.root_chord', 'vehicle.tip_chord', 'vehicle.planform',
    'vehicle.areal_density', 'vehicle.torsional_stiffness', 'vehicle.cg_fraction',
    'vehicle.ac_fraction', 'aero.cl_max', 'aero.cd_max', 'kinematics.frequency',
    'kinematics.stroke_up_deg', 'kinematics.stroke_down_deg', 'flight.forward_speed',
    'flight.descent_speed', 'flight.air_density', 'numerics.span_nodes',
    'numerics.steps_per_cycle',
)  # fmt: skip


def test_required_keys_present_and_flat_round_trip():
    flat = ModelParams().to_flat()
    assert set(REQUIRED_KEYS) <= set(flat)
    assert list(flat) == [s.key for s in PARAM_SPECS]
    assert ModelParams.from_flat(flat) == ModelParams()


def test_specs_are_self_consistent():
    for spec in PARAM_SPECS:
        assert spec.validate(spec.default) == spec.default, spec.key
        assert spec.description, spec.key
        assert spec.unit, spec.key
        if spec.type is str:
            assert spec.choices
            assert spec.default in spec.choices
        else:
            assert spec.min is not None
            assert spec.max is not None
            assert spec.min <= spec.max
        assert spec.key.endswith('_deg') == (spec.unit == 'deg'), spec.key


def test_reference_values_are_the_papers_tables():
    # Tables 1-2 of the paper (docs/model.md): checked value by value, not against the code.
    p = ModelParams()
    assert (p.vehicle.half_span, p.vehicle.root_chord, p.vehicle.tip_chord) == (0.5, 0.20, 0.08)
    assert p.vehicle.planform == 'tapered'
    assert (p.vehicle.areal_density, p.vehicle.torsional_stiffness) == (0.2, 0.0025)
    assert (p.vehicle.cg_fraction, p.vehicle.ac_fraction) == (0.5, 0.25)
    assert (p.aero.cl_max, p.aero.cd_max) == (1.2, 2.0)
    assert (p.kinematics.frequency, p.kinematics.stroke_up_deg) == (5.0, 30.0)
    assert p.kinematics.stroke_down_deg == -30.0
    assert (p.flight.forward_speed, p.flight.air_density) == (4.0, 1.2)
    # Derived: S = 0.14 m^2 and m = 28 g for both wings (Table 1), Gamma = 60 deg.
    assert math.isclose(p.vehicle.wing_area, 0.14)
    assert math.isclose(p.vehicle.wing_mass, 0.028)
    assert math.isclose(p.kinematics.course, math.radians(60.0))


def test_shipped_yaml_equals_defaults():
    path = find_config('reference_vehicle.yaml')
    assert load_params(path) == ModelParams()
    data = yaml.safe_load(path.read_text())
    flat = {f'{g}.{k}': v for g, inner in data.items() for k, v in inner.items()}
    assert set(flat) == set(SPECS_BY_KEY)


@pytest.mark.parametrize(
    ('key', 'value', 'fragment'),
    [
        ('kinematics.frequency', -1.0, '[0, 200] Hz'),
        ('kinematics.frequency', math.nan, 'nan'),
        ('vehicle.torsional_stiffness', 0.0, '[1e-09, 1e+06] N m^2'),
        ('vehicle.planform', 'elliptic', "'tapered', 'constant'"),
        ('numerics.span_nodes', 2, '[3, 129]'),
        ('numerics.span_nodes', 9.5, 'int in'),
        ('flight.forward_speed', 'fast', 'float in'),
        ('flight.forward_speed', True, 'float in'),
    ],
)
def test_bad_value_message_names_key_value_and_range(key, value, fragment):
    with pytest.raises(ParameterError) as info:
        ModelParams().with_values({key: value})
    text = str(info.value)
    assert key in text
    assert repr(value) in text or str(value) in text
    assert fragment in text


def test_unknown_key_suggests_close_match():
    with pytest.raises(ParameterError, match=r"unknown parameter 'kinematics\.frequncy'.*"
                       r'did you mean kinematics\.frequency'):  # fmt: skip
        ModelParams().with_values({'kinematics.frequncy': 6.0})


def test_stroke_order_is_checked():
    with pytest.raises(ParameterError, match=r'stroke_up_deg.*stroke_down_deg'):
        ModelParams().with_values({'kinematics.stroke_up_deg': -40.0})


def test_with_values_returns_new_validated_object():
    base = ModelParams()
    new = base.with_values({'kinematics.frequency': 6, 'numerics.span_nodes': '11'})
    assert new.kinematics.frequency == 6.0
    assert isinstance(new.kinematics.frequency, float)
    assert new.numerics.span_nodes == 11
    assert isinstance(new.numerics.span_nodes, int)
    assert base.kinematics.frequency == 5.0  # unchanged
    with pytest.raises(dataclasses.FrozenInstanceError):
        new.kinematics.frequency = 7.0  # type: ignore[misc]


def test_overrides_strings_and_mappings(tmp_path):
    path = tmp_path / 'case.yaml'
    path.write_text(
        'vehicle:\n  torsional_stiffness: 0.05\nkinematics:\n  frequency: 4\n'
        'flight.forward_speed: "3.5"\n'
    )
    p = load_params(path, ['kinematics.frequency=6', 'vehicle.planform=constant'])
    assert p.vehicle.torsional_stiffness == 0.05
    assert p.kinematics.frequency == 6.0  # override wins over the file
    assert p.flight.forward_speed == 3.5  # dotted top-level key, quoted number
    assert p.vehicle.planform == 'constant'
    q = load_params(None, {'kinematics.frequency': 7.5})
    assert q.kinematics.frequency == 7.5


def test_yaml_errors_name_the_problem(tmp_path):
    bad_key = tmp_path / 'bad_key.yaml'
    bad_key.write_text('vehicle:\n  torsional_stifness: 0.01\n')
    with pytest.raises(ParameterError, match=r'vehicle\.torsional_stifness'):
        load_params(bad_key)
    bad_value = tmp_path / 'bad_value.yaml'
    bad_value.write_text('aero:\n  cl_max: -1\n')
    with pytest.raises(ParameterError, match=r'aero\.cl_max = -1'):
        load_params(bad_value)
    not_mapping = tmp_path / 'list.yaml'
    not_mapping.write_text('- 1\n- 2\n')
    with pytest.raises(ParameterError, match='expected a mapping'):
        load_params(not_mapping)


@pytest.mark.parametrize('text', ['kinematics.frequency', 'nokey=1', 'kinematics.frequency=x'])
def test_parse_override_rejects(text):
    with pytest.raises(ParameterError):
        parse_override(text)
