"""The identification's power chain is the virtual bench's, and it recovers the bench's terms.

The bench model's ``electrical_power`` (flapwing_sim.core.bench) against the virtual rig's motor
(flapwing_rig.devices.virtual_rig: shaft power = wing power / efficiency + friction with its
onset, then the supply's current limit), sample by sample with the noise off; then the power fit
of the identification on a noisy default bench (truth file: efficiency 0.8, friction 4.8 W).
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from flapwing_rig.devices.virtual_bench import load_virtual_bench, record_steps
from flapwing_rig.devices.virtual_rig import MotorParams
from flapwing_sim.core.bench import BenchParams, electrical_power
from flapwing_sim.core.identify import WingModel, fit_power
from flapwing_sim.core.params import find_config, load_params


def _power_bench(truth: dict[str, float]) -> BenchParams:
    return BenchParams(
        mechanism_efficiency=truth['bench.mechanism_efficiency'],
        friction_power_w=truth['bench.friction_power_w'],
        friction_onset_hz=truth['bench.friction_onset_hz'],
    )


def test_power_model_is_the_virtual_benchs_sample_by_sample() -> None:
    vb = load_virtual_bench()
    freqs = (3.0, 8.0)  # 8 Hz: two thirds of the samples at the 5 A limit (37 W at 7.4 V)
    steps = record_steps(vb, freqs, settle_s=2.0, step_s=1.5, seed=0, noise_scale=0.0)
    table = vb.load_model(freqs)
    motor = MotorParams()
    bench = _power_bench(vb.truth())
    for s, f in zip(steps, freqs, strict=True):
        _, _, wing = table.loads(s.phase(), np.full(s.time_s.size, f))
        limit = motor.voltage_for_frequency(f) * motor.current_limit_a
        err = np.abs(electrical_power(bench, wing, f, limit) - s.power_w)
        # mV x mA quantisation of the recorded voltage and current: ~0.01 W; the flap tracker's
        # phase within a current-limited cycle adds up to ~0.1 W at the limit's edges.
        assert float(np.median(err)) < 0.02, f
        assert float(np.max(err)) < 0.2, f
        if f == 8.0:
            # Without the current limit the model would be tens of watts off: the test can fail.
            unlimited = np.abs(electrical_power(bench, wing, f) - s.power_w)
            assert float(np.max(unlimited)) > 10.0


@pytest.mark.slow
def test_power_fit_recovers_efficiency_and_friction_with_honest_errors() -> None:
    vb = load_virtual_bench()
    truth = vb.truth()
    steps = record_steps(vb, (2.0, 3.5, 5.0, 8.0), settle_s=2.0, step_s=2.0, seed=2)
    prior = load_params(find_config('bench_vehicle.yaml'))
    u, gj = truth['flight.forward_speed'], truth['vehicle.torsional_stiffness']
    waves = WingModel(prior, cycles=20, n_harmonics=20).waves(
        [(u, gj, s.frequency_hz) for s in steps]
    )
    fit = fit_power(steps, waves, BenchParams())
    assert fit.limited_samples > 0  # 5 and 8 Hz reach the current limit
    for key in ('bench.mechanism_efficiency', 'bench.friction_power_w'):
        est = fit.params[key]
        assert est.identified, est.reason
        assert est.value == pytest.approx(truth[key], rel=0.05)
        # Within 4 standard errors (a 1-in-16000 miss for a true error; the coverage benchmark
        # measures the 2-SE rate over many benches).
        assert abs(est.value - truth[key]) <= 4 * est.stderr, (key, est)
        assert math.isfinite(est.stderr)
        assert est.stderr > 0
