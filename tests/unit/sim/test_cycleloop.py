"""The compiled cycle loop decides like the numpy settle test and step guard it replaces."""

from __future__ import annotations

import numpy as np

from flapwing_sim.core import ModelParams, run
from flapwing_sim.core.cycleloop import SETTLE_SAMPLES
from flapwing_sim.core.metrics import SettleTracker, settle_quantities
from flapwing_sim.core.stepguard import FINAL_FRACTION, high_band_fraction


def test_settle_flags_equal_the_numpy_tracker_on_the_returned_series():
    p = ModelParams().with_values({'numerics.steps_per_cycle': 48})
    r = run(p, with_aoa=False)
    assert r.settled
    s = r.steps_per_cycle
    stride = max(d for d in range(1, s + 1) if s % d == 0 and s // d >= SETTLE_SAMPLES)
    n = p.numerics
    tracker = SettleTracker(1, n.settle_tolerance, n.settle_cycles, n.min_cycles)
    flags = []
    for k in range(r.cycles_run):
        rows = np.arange(k * s, (k + 1) * s, stride)
        fp = settle_quantities(
            None, r.thrust[rows][None], r.power[rows][None], r.twist[rows, -1][None]
        )
        flags.append(bool(tracker.update(fp)[0]))
    assert flags == [c.settled for c in r.cycles]
    # the run stops at the first settled cycle
    assert flags[-1]
    assert not any(flags[:-1])
    # the step guard passed the returned cycle: its high-band fraction is below the bound
    last = r.twist[r.cycle_rows(-1), -1]
    assert high_band_fraction(last[:, None])[0] < FINAL_FRACTION
