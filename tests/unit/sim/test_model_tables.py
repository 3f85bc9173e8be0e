"""Load tables over flap phase and frequency (virtual rig)."""

from __future__ import annotations

import numpy as np
import pytest

from flapwing_sim.core import ModelParams, load_table, run_batch

P = ModelParams().with_values({'vehicle.torsional_stiffness': 0.05})


def test_table_reproduces_the_settled_waveforms_and_interpolates():
    freqs = [3.0, 5.0, 8.0]
    table = load_table(P, freqs)
    runs = run_batch({'kinematics.frequency': freqs}, base=table.params)
    assert table.settled.all()
    for i, r in enumerate(runs):
        w = r.waveform
        loads = table.at(freqs[i], w.phase)
        # The Fourier series through the samples reproduces them exactly (band-limited fit).
        np.testing.assert_allclose(loads.thrust, w.thrust, atol=1e-10 * np.ptp(w.thrust))
        np.testing.assert_allclose(loads.power, w.power, atol=1e-10 * np.ptp(w.power))
        np.testing.assert_allclose(loads.flap_angle, w.flap_angle, atol=1e-12)
        assert table.mean_thrust[i] == pytest.approx(r.metrics.mean_thrust)
    theta = np.linspace(0, 2 * np.pi, 7)
    mid = table.at(4.0, theta).lift
    np.testing.assert_allclose(mid, 0.5 * (table.at(3.0, theta).lift + table.at(5.0, theta).lift))
    # Periodic in phase, clamped in frequency.
    np.testing.assert_allclose(
        table.at(5.0, theta + 2 * np.pi).thrust, table.at(5.0, theta).thrust
    )
    np.testing.assert_allclose(table.at(20.0, theta).thrust, table.at(8.0, theta).thrust)
