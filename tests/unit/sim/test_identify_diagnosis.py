"""When the residual check fails the identification says which key, freed, explains the data.

A virtual bench whose wing has its centre of gravity at 0.3 c (the prior's is 0.5 c) is refused
by the fixed model; freeing each candidate key in turn, the diagnosis must pick
``vehicle.cg_fraction`` by BIC with the true value, and on a bench the model explains it must
pick none. ``validate --free`` of an unknown key is a clear error naming the valid ones.
"""

from __future__ import annotations

import pytest

from flapwing_rig.devices.virtual_bench import load_virtual_bench, record_steps
from flapwing_sim.core.identify import (
    CANDIDATE_WING_KEYS,
    IdentifyOptions,
    diagnose,
    identify,
    valid_free_keys,
)
from flapwing_sim.core.identify.fit import prepare
from flapwing_sim.core.params import find_config, load_params
from flapwing_sim.errors import ParameterError
from flapwing_sim.tools.validate import ValidationOptions, main

FREQS = (2.0, 5.0, 8.0)


def _prior():
    return load_params(find_config('bench_vehicle.yaml'))


@pytest.mark.slow
@pytest.mark.timeout(1200)  # five refits: about 40 s of CPU, several minutes on a loaded machine
def test_shifted_centre_of_gravity_is_diagnosed() -> None:
    bench = load_virtual_bench(overrides={'vehicle.cg_fraction': 0.3})
    steps = record_steps(bench, FREQS, settle_s=2.0, step_s=2.0, seed=3)
    res = identify(steps, _prior())
    assert not res.residual_ok, res.residual_note
    diag = res.diagnosis
    assert diag is not None
    assert diag.criterion == 'BIC'
    assert set(diag.candidates) == set(CANDIDATE_WING_KEYS)  # every load-bench term is free
    assert diag.chosen == 'vehicle.cg_fraction', diag.to_dict()
    assert diag.value == pytest.approx(0.3, abs=0.01)
    assert abs(diag.value - 0.3) <= 4 * diag.stderr + 1e-4
    cand = diag.candidates['vehicle.cg_fraction']
    assert cand['residual_check'] is True
    assert cand['delta'] < 0
    # The others do not restore the residual check.
    assert not any(c['residual_check'] for k, c in diag.candidates.items() if k != diag.chosen)
    # report.json's layout (issue 27).
    d = res.to_dict()['diagnosis']
    assert set(d) >= {'criterion', 'candidates', 'chosen', 'value', 'stderr'}
    assert set(d['candidates']['vehicle.cg_fraction']) >= {
        'criterion',
        'residual_check',
        'value',
        'stderr',
    }
    assert 'freeing vehicle.cg_fraction explains the data' in diag.sentence()


@pytest.mark.slow
@pytest.mark.timeout(1200)
def test_a_correct_model_needs_no_key() -> None:
    steps = record_steps(load_virtual_bench(), FREQS, settle_s=2.0, step_s=2.0, seed=4)
    prior = _prior()
    res = identify(steps, prior)
    assert res.residual_ok, res.residual_note
    assert res.diagnosis is None  # not run: the fixed model passes
    # Run anyway: no freed key lowers BIC enough and passes, so none is chosen.
    prep = prepare(steps, prior, IdentifyOptions(), lambda _t: None)
    diag = diagnose(prep, prior, res)
    assert diag.chosen is None, diag.to_dict()
    assert 'no candidate key' in diag.sentence()
    # Freed, each wing key comes out at its true (the prior's) value.
    truth = {'vehicle.cg_fraction': 0.5, 'vehicle.areal_density': 0.2,
             'vehicle.ac_fraction': 0.25, 'kinematics.stroke_amplitude_deg': 30.0,
             'aero.cl_max': 1.2}  # fmt: skip
    for key, value in truth.items():
        assert diag.candidates[key]['value'] == pytest.approx(value, rel=0.01), key


def test_free_of_an_unknown_key_is_a_clear_error(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(ValueError, match=r'unknown key.*bogus.*valid keys: vehicle\.cg_fraction'):
        ValidationOptions(free=('bogus',))
    assert ValidationOptions(free=('vehicle.cg_fraction', 'bench.delay_s')).free
    # The command line: exit status 2, the message naming the valid keys.
    assert main(['no_such_bag', '--free', 'vehicle.cg_fraction,bogus.key']) == 2
    err = capsys.readouterr().err
    assert 'bogus.key' in err
    for key in valid_free_keys():
        assert key in err
    with pytest.raises(ParameterError, match='free_wing'):
        IdentifyOptions(free_wing=('bench.delay_s',))
