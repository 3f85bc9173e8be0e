"""Long runs are numerically the same as short ones (issue 32, item 2).

The equivalent of 24 h at 10 Hz is 864,000 flap cycles and 86,400 s. The live model counts whole
cycles and seconds in integers and steps with the rest (core/live.py), so a model whose counters
start at that offset computes its cycles bit for bit like a fresh one; the rig's device clock
unwraps its 32-bit microsecond counter in integers, so its stamps stay exact across the 20 wraps
of a day. The contrast (what an unwrapped phase of 5.4e6 rad did) is measured too.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from flapwing_rig.signal_chain import Calibration as RigCalibration
from flapwing_rig.signal_chain import DeviceClock, FlapTracker
from flapwing_sim.core import ModelParams, WingSimulation

DAY_S = 86_400
F_HZ = 10.0
DAY_CYCLES = round(DAY_S * F_HZ)  # 864,000
P = ModelParams().with_values({'kinematics.frequency': F_HZ})
DT = 1.0 / (64 * F_HZ)  # the simulator's 64 samples per cycle


def seconds_to_ns(t_s: float) -> int:
    # as flapwing_sim.conversions.seconds_to_ns (which imports ROS messages: not in this tier)
    return round(t_s * 1e9)


FIELDS = ('phase', 'flap_angle', 'flap_rate', 'thrust', 'lift', 'power', 'hinge_moment',
          'twist', 'mid_twist')  # fmt: skip


def _run(sim: WingSimulation, blocks: int) -> list:
    # 50 ms blocks, as the simulator node computes them (LOOKAHEAD_S): 32 samples each.
    return [sim.advance_block(DT, 32) for _ in range(blocks)]


def test_a_day_later_a_cycle_is_bit_for_bit_a_fresh_one() -> None:
    fresh = WingSimulation(P)
    late = WingSimulation(P)
    late.offset_clock(DAY_CYCLES, DAY_S)
    a, b = _run(fresh, 60), _run(late, 60)  # 3 s: 30 cycles, through many rebasings
    for x, y in zip(a, b, strict=True):
        for name in FIELDS:
            assert np.array_equal(getattr(x, name), getattr(y, name)), name
        assert np.array_equal(y.cycle_index, x.cycle_index + DAY_CYCLES)
        # Stamps: integer ns, exactly one day apart (the float time is good to 1.5e-11 s).
        ns_a = [seconds_to_ns(t) for t in x.time.tolist()]
        ns_b = [seconds_to_ns(t) for t in y.time.tolist()]
        assert [q - p for p, q in zip(ns_a, ns_b, strict=True)] == [DAY_S * 10**9] * len(ns_a)
        assert len(x.cycles) == len(y.cycles)
        for ca, cb in zip(x.cycles, y.cycles, strict=True):
            assert cb.cycle_index == ca.cycle_index + DAY_CYCLES
            assert cb.mean_thrust == ca.mean_thrust  # bit for bit
            assert cb.tip_twist_max == ca.tip_twist_max
            assert cb.start_time == pytest.approx(ca.start_time + DAY_S, abs=2e-11)
    assert late.cycle_count == fresh.cycle_count + DAY_CYCLES
    assert late.time == pytest.approx(fresh.time + DAY_S, abs=2e-11)


def test_the_stepped_phase_and_time_stay_small() -> None:
    sim = WingSimulation(P)
    sim.offset_clock(DAY_CYCLES, DAY_S)
    for block in _run(sim, 100):  # 5 s
        # what the kernel steps with: below one cycle plus one block, below 1 s plus one block
        assert 0.0 <= float(sim._solver.phase[0]) < 2 * math.pi + 1e-9
        assert 0.0 <= float(sim._solver.time[0]) < 1.0
        assert np.all(np.diff(block.cycle_index) >= 0)
    # the cycles counted across the rebasings: consecutive, none lost or doubled
    indices = [c.cycle_index for c in sim.pop_cycles()]
    assert indices == list(range(indices[0], indices[0] + len(indices)))
    assert len(indices) >= 48


def test_without_rebasing_the_day_old_phase_was_not_exact() -> None:
    """The contrast: a phase of 864,000 x 2 pi rad put into the solver as it was before."""
    fresh = WingSimulation(P)
    old = WingSimulation(P)
    old._solver.phase = old._solver.phase + DAY_CYCLES * 2 * math.pi
    a, b = fresh.advance_block(DT, 32), old.advance_block(DT, 32)
    diff = np.max(np.abs(b.flap_angle - a.flap_angle))
    # the float spacing of 5.4e6 rad is 9.3e-10 rad; the flap angle (amplitude ~0.5 rad) moved
    # by a few 1e-10 rad: small, but not the same numbers
    assert 0.0 < diff < 1e-8, diff


def test_device_clock_stamps_stay_exact_over_a_day_of_wraps() -> None:
    """The rig: uint32 microseconds wrap every 71.6 min; 24 h is 20 wraps."""
    period_us = 500  # 2 kHz
    clock = DeviceClock(resync_threshold_s=0.05)
    arrival0 = 1_000_000_000_000
    first = clock.map_batch([0, period_us], arrival0 + period_us * 1000)
    offset = first[0]
    # jump to the last hour of the day, batch by batch across the wraps (the clock unwraps
    # from consecutive device times, so feed every wrap: one batch per 35 min of device time)
    step_us = 35 * 60 * 10**6
    t_us = period_us
    stamps = []
    while t_us < DAY_S * 10**6:
        t_us += step_us
        batch = [(t_us + k * period_us) % (1 << 32) for k in range(4)]
        arrival = arrival0 + (t_us + 3 * period_us) * 1000 + 2_000_000  # 2 ms late
        stamps = clock.map_batch(batch, arrival)
        assert stamps[0] == offset + t_us * 1000, (t_us, stamps[0] - offset - t_us * 1000)
        assert np.all(np.diff(stamps) == period_us * 1000)
    assert clock.resyncs == 0
    assert stamps


def test_flap_tracker_phase_has_no_long_run_state() -> None:
    """The rig's crank phase: integers only (pulses in the cycle, time since the last pulse).

    A day's pulse count and time give the same phase as a fresh run.
    """
    cal = RigCalibration()
    period_us = 100_000  # 10 Hz, one pulse per cycle
    fresh, late = FlapTracker(cal), FlapTracker(cal)
    day_us = DAY_S * 10**6
    day_pulses = DAY_CYCLES % 65536  # the uint16 pulse counter after a day
    for k in range(40):
        t = k * 5_000  # 200 Hz samples over 2 cycles
        pulses = t // period_us + 1
        a = fresh.update(t, 2048, pulses % 65536, period_us)
        b = late.update(t + day_us, 2048, (pulses + day_pulses) % 65536, period_us)
        assert (a.phase_rad == b.phase_rad) or (
            math.isnan(a.phase_rad) and math.isnan(b.phase_rad)
        )
        assert a.cycle_start == b.cycle_start
