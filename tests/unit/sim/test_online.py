"""The live estimator's ROS-free logic (flapwing_sim.core.online): step cut, status words."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from flapwing_sim.core.online import RunFit, StepOptions, settled_step, trim_status


def test_step_options_are_validates() -> None:
    """The live cut uses validate's segmentation options (one definition each, same values)."""
    from flapwing_sim.tools.validate import ValidationOptions

    v, o = ValidationOptions(), StepOptions()
    for name in ('rel_tol', 'abs_tol', 'skip_cycles', 'min_cycles'):
        assert getattr(o, name) == getattr(v, name), name


def test_settled_step_leaves_out_the_ramp_and_settling_cycles() -> None:
    """A set-point step: 1 s ramp from 3 to 4 Hz, then 4 Hz for 4 s (500 Hz tachometer)."""
    t = np.arange(0.0, 5.0, 0.002)
    f = np.where(t < 1.0, 3.0 + t, 4.0)
    step = settled_step(t, f, 7)
    assert step is not None
    assert step.index == 7
    assert step.frequency == pytest.approx(4.0)
    # Steady from 1 s (within a quarter of the 2 % tolerance of 4 Hz: 3.98 Hz at 0.98 s),
    # then 3 settling cycles (0.75 s) dropped.
    assert step.start == pytest.approx(0.98 + 0.75, abs=0.01)
    assert step.end == pytest.approx(t[-1])


def test_settled_step_none_when_too_short() -> None:
    t = np.arange(0.0, 1.5, 0.002)  # 6 cycles at 4 Hz: 3 remain after settling, < 5
    assert settled_step(t, np.full(t.size, 4.0), 0) is None
    assert settled_step(t, np.zeros(t.size), 0) is None  # stopped


def _fit(**kw: object) -> RunFit:
    base = RunFit(
        steps=2, frequencies=(2.0, 3.0), forward_speed=2.75, forward_speed_stderr=0.003,
        identified=True, reason='', torsional_stiffness=0.05, torsional_stiffness_stderr=math.nan,
        stiffness_identified=False, residual_ok=True, residual_note='ok', reduced_chi2=1.1,
        unsettled=0, model_runs=40, cpu_s=1.0, wall_s=1.0,
    )  # fmt: skip
    return dataclasses.replace(base, **kw)  # type: ignore[arg-type]


@pytest.mark.parametrize(
    ('changes', 'reliable', 'words'),
    [
        ({}, True, 'identified'),
        ({'identified': False, 'reason': 'at a bound'}, False, 'not identified: at a bound'),
        ({'residual_ok': False, 'residual_note': '17 %'}, False, 'not identified: residual'),
        ({'unsettled': 2}, False, 'not identified: the model runs of 2 step(s)'),
        ({'forward_speed_stderr': 0.2}, False, 'not identified: standard error 0.2 m/s'),
        ({'forward_speed_stderr': math.nan}, False, 'not identified: standard error nan'),
    ],
)
def test_trim_status_words(changes: dict[str, object], reliable: bool, words: str) -> None:
    ok, status = trim_status(_fit(**changes))
    assert ok is reliable
    assert status.startswith(words), status
    assert not status.startswith('ok')
