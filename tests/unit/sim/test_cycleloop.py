"""The compiled cycle loop decides like the numpy settle test and step guard it replaces."""

from __future__ import annotations

import numpy as np

from flapwing_sim.core import ModelParams, run
from flapwing_sim.core.cycleloop import SETTLE_SAMPLES, CycleLoop
from flapwing_sim.core.kernel import DONE
from flapwing_sim.core.metrics import SettleTracker, settle_quantities
from flapwing_sim.core.solver import TorsionSolver, cycle_period, steps_per_cycle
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


def _loop_run(cases, full: bool, calls: tuple[int, ...]):
    """The compiled cycle loop over ``cases`` in calls of the given cycle counts."""
    solver = TorsionSolver(cases)
    spc = steps_per_cycle(cases[0])
    h = np.asarray([[cycle_period(p) / spc] for p in cases])
    loop = CycleLoop(cases[0], len(cases), solver.modes, solver.grid.nodes, spc, None, False,
                     keep_all=False, full=full, with_aoa=False)  # fmt: skip
    for limit in calls:
        loop.allocate(limit)
        solver.advance_cycles(spc, h, loop, limit)
    return loop, solver


def test_batch_settle_test_skips_loads_without_changing_a_decision():
    # Batch runs (full=False) evaluate thrust and power only in cycles whose tip twist matched
    # the previous cycle's; full=True evaluates every row. Soft wings at high frequency
    # (chaotic: tip twist rarely matches) and stiff ones (settle within ~10 cycles), whole
    # runs and runs split into calls (the skipped loads of a call's last cycle are filled in).
    base = ModelParams()
    cases = [
        base.with_values({'vehicle.torsional_stiffness': gj, 'kinematics.frequency': f})
        for gj in (0.003, 0.02, 0.5)
        for f in (4.0, 9.0, 14.0)
    ]
    groups: dict[int, list[ModelParams]] = {}
    for p in cases:
        groups.setdefault(steps_per_cycle(p), []).append(p)
    outcomes: set[tuple[int, bool]] = set()
    for members in groups.values():
        for calls in ((60,), (1, 2, 7, 50)):
            lazy, lazy_solver = _loop_run(members, False, calls)
            full, full_solver = _loop_run(members, True, calls)
            assert np.array_equal(lazy.count, full.count)
            assert np.array_equal(lazy.streak, full.streak)
            assert np.array_equal(lazy.status, full.status)
            assert np.array_equal(lazy.flags, full.flags)
            # prev holds every fingerprint of the last cycle after each call, bit for bit
            assert np.array_equal(lazy.prev, full.prev, equal_nan=True)
            for a, b in zip(lazy_solver.current_state(), full_solver.current_state(), strict=True):
                assert np.array_equal(a, b)
            outcomes.update(zip(full.status.tolist(), full.flags[0].tolist(), strict=True))
    # both kinds of run are in the set: settled ones, and ones still running (or stopped at
    # max_cycles) unsettled, whose loads the settle test skipped in most cycles
    assert (DONE, True) in outcomes
    assert any(not settled for _, settled in outcomes)
