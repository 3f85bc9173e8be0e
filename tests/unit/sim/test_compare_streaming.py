"""Ring buffer and the windowed (streaming) comparator the estimator node feeds."""

from __future__ import annotations

import numpy as np
import pytest

from flapwing_sim.core.compare import (
    LoadSeries,
    RingBuffer,
    WindowComparison,
    WindowedComparator,
    compare_window,
)

F = 5.0
SPC = 64
DT = 1.0 / (SPC * F)


def loads(t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    th = 2 * np.pi * F * t
    return 0.4 + 0.5 * np.sin(2 * th + 0.3), 2.0 * np.sin(th) + 0.3 * np.sin(3 * th)


def test_ring_buffer_keeps_newest_in_order() -> None:
    buf = RingBuffer(5, 2)
    for i in range(8):
        buf.append(float(i), [i, -i])
    t, v = buf.data()
    np.testing.assert_array_equal(t, [3, 4, 5, 6, 7])
    np.testing.assert_array_equal(v[:, 1], [-3, -4, -5, -6, -7])
    assert (buf.first_time, buf.last_time) == (3.0, 7.0)
    buf.append(np.arange(8.0, 20.0), np.zeros((12, 2)))  # more than capacity at once
    np.testing.assert_array_equal(buf.data()[0], [15, 16, 17, 18, 19])
    buf.drop_before(17.0)
    np.testing.assert_array_equal(buf.data()[0], [17, 18, 19])
    t_b, _ = buf.between(17.5, 19.0)
    np.testing.assert_array_equal(t_b, [18, 19])
    buf.clear()
    assert len(buf) == 0
    with pytest.raises(ValueError, match='capacity'):
        RingBuffer(1, 2)


def feed(
    comp: WindowedComparator, t_end: float, delay: float, step: int = 1
) -> list[WindowComparison]:
    """Interleave simulated and (delayed, 1.5x rate) measured samples, polling as a node would."""
    t_s = np.arange(0.0, t_end, DT)
    t_m = np.arange(0.0021, t_end, DT / 1.5)
    out = []
    i_m = 0
    for i in range(0, t_s.size, step):
        ts = t_s[i : i + step]
        comp.add_simulated(ts, *loads(ts))
        j = np.searchsorted(t_m, ts[-1], side='right')
        tm = t_m[i_m:j]
        comp.add_measured(tm, *(x + 0.05 for x in loads(tm - delay)))
        i_m = j
        res = comp.poll()
        if res is not None:
            out.append(res)
    return out


def test_streaming_windows_every_n_cycles_sample_by_sample() -> None:
    delay = 1.7 * DT
    comp = WindowedComparator(window_cycles=4)
    assert comp.poll() is None  # no frequency, no data
    comp.set_frequency(F)
    results = feed(comp, 3.5, delay)  # 17.5 cycles: 4 windows of 4 cycles
    assert len(results) == 4
    starts = [r.window_start for r in results]
    # Consecutive, non-overlapping windows of window_cycles / f = 0.8 s (sample-quantised).
    np.testing.assert_allclose(np.diff(starts), 0.8, atol=DT)
    for r in results:
        assert r.cycles == pytest.approx(4.0, abs=1.0 / SPC)
        assert r.time_shift == pytest.approx(delay, abs=1e-3 * DT)  # see test_compare_align
        assert r.thrust.rmse == pytest.approx(0.05, abs=2e-3)  # offset + interpolation error
        assert r.thrust.mean_difference == pytest.approx(0.05, abs=1e-3)


def test_streaming_matches_offline_on_the_same_window() -> None:
    comp = WindowedComparator(window_cycles=3)
    comp.set_frequency(F)
    results = feed(comp, 2.0, 0.0, step=16)
    assert results
    r = results[0]
    t_s = np.arange(0.0, 2.0, DT)
    t_m = np.arange(0.0021, 2.0, DT / 1.5)
    thrust_m, lift_m = loads(t_m)
    offline = compare_window(
        LoadSeries(t_m, thrust_m + 0.05, lift_m + 0.05),
        LoadSeries(t_s, *loads(t_s)),
        frequency=F,
        start=r.window_start,
        end=r.window_start + 3 / F,
    )
    # The offline estimate sees all the data, the window only its own: both are noise-free
    # estimates of the same delay (0), each within the spline error (~1e-5 of a sample).
    assert r.time_shift == pytest.approx(offline.time_shift, abs=1e-4 * DT)
    same = compare_window(
        LoadSeries(t_m, thrust_m + 0.05, lift_m + 0.05),
        LoadSeries(t_s, *loads(t_s)),
        frequency=F,
        time_shift=r.time_shift,
        start=r.window_start,
        end=r.window_start + 3 / F,
    )
    # Same shift, same grid, same maths: identical to rounding.
    assert r.samples == same.samples
    assert r.thrust.rmse == pytest.approx(same.thrust.rmse, rel=1e-12)
    assert r.lift.correlation == pytest.approx(same.lift.correlation, rel=1e-12)
    assert r.lift.phase_f_measured == pytest.approx(same.lift.phase_f_measured, abs=1e-12)


def test_streaming_pauses_without_frequency_and_resets_on_backwards_clock() -> None:
    comp = WindowedComparator(window_cycles=2)
    comp.set_frequency(0.0)  # motor stopped: no windows
    assert feed(comp, 1.0, 0.0) == []
    assert comp.frequency is None
    comp.set_frequency(F)
    t = np.array([0.1, 0.2])
    comp.add_simulated(t, *loads(t))  # stamps went backwards: a new run
    assert comp.window_start is None
    assert feed(comp, 1.5, 0.0, step=8)  # and windows resume from the new data


def test_poll_all_returns_every_ready_window() -> None:
    comp = WindowedComparator(window_cycles=2, estimate_shift=False, fixed_shift=0.0)
    comp.set_frequency(F)
    t = np.arange(0.0, 2.1, DT)
    comp.add_simulated(t, *loads(t))
    comp.add_measured(t, *loads(t))
    results = comp.poll_all()
    # Windows start half a period in (room for the shift search) and need half a period of
    # measurement after their end: (2.1 - 0.1 - 0.1) / 0.4 s -> 4 full windows.
    assert len(results) == 4
    assert all(r.thrust.rmse < 1e-12 for r in results)
    assert comp.windows_done == 4


def test_overflowed_buffers_reanchor_instead_of_failing() -> None:
    """A node that stops polling for a while: the ring buffers wrap, the next poll still works."""
    comp = WindowedComparator(window_cycles=2, capacity=1024)
    comp.set_frequency(F)
    t = np.arange(0.0, 0.5, DT)
    comp.add_simulated(t, *loads(t))
    comp.add_measured(t, *loads(t))
    assert comp.poll() is None  # anchored, not yet complete
    t = np.arange(0.5, 10.0, DT)  # 3040 samples: the 1024-sample buffers wrap
    comp.add_simulated(t, *loads(t))
    comp.add_measured(t, *loads(t))
    res = comp.poll()
    assert res is not None
    assert res.window_start > 10.0 - 1024 * DT  # re-anchored on the retained data
    assert res.thrust.rmse < 1e-6  # shift estimated to the 1e-4-sample Brent tolerance


def test_a_gap_excludes_only_the_cycles_it_touches_never_the_window() -> None:
    """A 0.1 s hole in the bench stream (lost samples) inside a 6-cycle window."""
    comp = WindowedComparator(window_cycles=6)
    comp.set_frequency(F)
    t_s = np.arange(0.0, 3.0, DT)
    t_m = np.arange(0.0021, 3.0, DT / 1.5)
    hole = (t_m > 0.93) & (t_m < 1.03)  # inside the first window (0.1 s = half a cycle)
    t_m = t_m[~hole]
    comp.add_simulated(t_s, *loads(t_s))
    comp.add_measured(t_m, *(x + 0.05 for x in loads(t_m)))
    first = comp.poll()
    assert first is not None  # the window is reported, not failed
    # The hole touches one or two of the six cycles; the rest is compared as usual.
    assert 1 <= first.excluded_cycles <= 2
    assert first.cycles == pytest.approx(6 - first.excluded_cycles, abs=1.0 / SPC)
    assert not (first.window_start < 0.98 < first.window_end)
    assert first.thrust.mean_difference == pytest.approx(0.05, abs=1e-3)
    second = comp.poll()
    assert second is not None
    assert second.excluded_cycles == 0
    assert second.cycles == pytest.approx(6.0, abs=1.0 / SPC)
