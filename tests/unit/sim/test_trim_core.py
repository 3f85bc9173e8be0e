"""Trim against the real model core through the adapter (flapwing_sim.core.trim.model_simulator).

Measurements are the core's own settled cycle at a known U plus noise, so the fit must find U
again. U = 4 m/s at the reference vehicle (printed parameter set) settles in ~50 cycles; each run
costs tens of milliseconds, which keeps each test at a few seconds. (Below ~2.5 m/s the printed
set does not settle at 5 Hz, see test_unsettled_region_is_reported.)
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

from flapwing_sim.core.compare import LoadSeries
from flapwing_sim.core.params import ModelParams
from flapwing_sim.core.trim import (
    SCAN_SPEEDS_TABLE1,
    CachedModel,
    CoreModel,
    Waveform,
    model_simulator,
    trim_mean_thrust,
    trim_waveform,
)

F = 5.0
GJ = 0.0025  # reference GJ [N m^2], Table 1
U_TRUE = 4.0


def test_core_waveform_trim_recovers_speed_at_5_percent_noise() -> None:
    params = ModelParams()
    truth = model_simulator(params)(U_TRUE, GJ, F)
    assert truth.settled
    rng = np.random.default_rng(0)
    t = 0.0123 + np.arange(20 * 64) / (64 * F)  # 20 cycles at 64 samples per cycle
    x = truth.evaluate(2 * np.pi * F * t - 0.7)
    x = x + 0.05 * x.std(axis=0) * rng.standard_normal(x.shape)
    model = model_simulator(params)
    res = trim_waveform(
        LoadSeries(t, x[:, 0], x[:, 1]),
        frequency=F,
        simulate=model,
        initial_forward_speed=5.5,  # outside the right basin: the scan must find it
        torsional_stiffness=GJ,
        scan_speeds=SCAN_SPEEDS_TABLE1,
    )
    assert res.success, res.message
    # Issue 6 target: within 2 % at 5 % noise (measured: 0.03 %, stderr 0.03 %).
    assert abs(res.forward_speed - U_TRUE) < 0.02 * U_TRUE
    assert abs(res.forward_speed - U_TRUE) < 4 * res.forward_speed_stderr + 1e-3
    assert res.evaluations == model.evaluations
    # Each run is tens of ms; the scan (13) plus the fit should stay well below 100 runs.
    assert res.evaluations < 100


def test_core_mean_thrust_sweep_trim_uses_one_batch_per_residual() -> None:
    params = ModelParams()
    freqs = np.array([3.0, 4.0, 5.0, 6.0])
    waves = model_simulator(params).many([(U_TRUE, GJ, f) for f in freqs])
    assert all(w.settled for w in waves)
    # Standard error of a mean over 50 cycles of 64 samples with 5 % noise (see test_trim.py).
    sigma = 0.05 * np.array([w.thrust.std() for w in waves]) / math.sqrt(50 * 64)
    measured = np.array([w.mean_thrust for w in waves])
    measured = measured + sigma * np.random.default_rng(1).standard_normal(freqs.size)
    calls: list[int] = []
    core = CoreModel(params)

    def counting(keys: Sequence[tuple[float, float, float]]) -> list[Waveform]:
        calls.append(len(keys))
        return core.batch(keys)

    model = CachedModel(core, batch=counting)
    res = trim_mean_thrust(
        freqs,
        measured,
        simulate=model,
        initial_forward_speed=3.0,
        torsional_stiffness=GJ,
        sigma=sigma,
    )
    assert res.success, res.message
    assert abs(res.forward_speed - U_TRUE) < 0.02 * U_TRUE
    assert abs(res.forward_speed - U_TRUE) < 4 * res.forward_speed_stderr
    # Every residual evaluation ran its new frequencies as one batch.
    assert all(n == freqs.size for n in calls)


def test_unsettled_region_is_reported() -> None:
    """A model that does not settle: the fit says so instead of returning a confident U."""

    def chaotic(u: float, gj: float, f: float) -> Waveform:
        theta = np.linspace(0, 2 * np.pi, 64, endpoint=False)
        # Not smooth in u: a hash-like phase, as a non-periodic response would give.
        jitter = math.sin(1e4 * u)
        return Waveform(theta, np.sin(2 * theta + jitter), np.sin(theta), settled=u > 10.0)

    t = np.arange(640) / (64 * F)
    res = trim_waveform(
        LoadSeries(t, np.sin(4 * np.pi * F * t), np.sin(2 * np.pi * F * t)),
        frequency=F,
        simulate=chaotic,
        initial_forward_speed=2.0,
        torsional_stiffness=GJ,
    )
    assert not res.success
    assert res.unsettled == res.evaluations > 0
    assert 'did not settle' in res.message
