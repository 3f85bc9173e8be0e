"""Speed of the comparison core on the offline tool's target recording (issue 6).

A 60 s, 640 Hz recording at 10 Hz flapping (64 samples per cycle, 600 cycles), bench delayed by
3.71 samples with gain, offset and 5 % noise. Times, in one process:

- ``estimate_time_shift`` (FFT cross-correlation + parabola + Brent refinement on a spline)
  against a baseline that gets the same 1 %-of-a-sample resolution the straightforward way: a
  scan of the shift on a grid of 0.01 samples over ±half a period, each candidate by linear
  interpolation (``np.interp``) and ``np.corrcoef``;
- the full offline pass (window comparison + per-cycle comparison of 600 cycles).

Prints the errors, the wall times and the speed-up ratio. Run:
``PYTHONPATH=src/flapwing_sim .venv/bin/python benchmarks/compare_speed.py``
"""

from __future__ import annotations

import time

import numpy as np

from flapwing_sim.core.compare import LoadSeries, compare_cycles, compare_window
from flapwing_sim.core.signals import cycle_edges_from_frequency, estimate_time_shift

F = 10.0  # flapping frequency [Hz]
RATE = 640.0  # sample rate [Hz]
DURATION = 60.0  # [s]
DT = 1.0 / RATE
SHIFT = 3.71 * DT


def loads(t: np.ndarray) -> np.ndarray:
    th = 2 * np.pi * F * t
    thrust = 0.3 + 0.5 * np.sin(2 * th + 0.4) + 0.1 * np.sin(4 * th - 1.0)
    lift = np.sin(th + 0.2) + 0.2 * np.sin(3 * th + 1.0)
    return np.column_stack([thrust, lift])


def baseline_shift(t_s: np.ndarray, x_s: np.ndarray, t_m: np.ndarray, x_m: np.ndarray) -> float:
    """Grid scan at 0.01-sample resolution with linear interpolation (straightforward way)."""
    inner = t_s[(t_s > t_s[0] + 0.5 / F) & (t_s < t_s[-1] - 0.5 / F)]
    best, best_c = 0.0, -np.inf
    for tau in np.arange(-0.5 / F, 0.5 / F, 0.01 * DT):
        c = 0.0
        for j in range(2):
            c += np.corrcoef(
                np.interp(inner, t_s, x_s[:, j]), np.interp(inner + tau, t_m, x_m[:, j])
            )[0, 1]
        if c > best_c:
            best, best_c = float(tau), c
    return best


def main() -> None:
    rng = np.random.default_rng(0)
    t_s = np.arange(0.0, DURATION, DT)
    x_s = loads(t_s)
    t_m = np.arange(0.0007, DURATION, DT)
    x_m = 1.1 * loads(t_m - SHIFT) + [0.2, -0.1]
    x_m += 0.05 * x_m.std(axis=0) * rng.standard_normal(x_m.shape)

    t0 = time.perf_counter()
    est = estimate_time_shift(t_s, x_s, t_m, x_m, max_shift=0.5 / F)
    t_core = time.perf_counter() - t0

    t0 = time.perf_counter()
    base = baseline_shift(t_s, x_s, t_m, x_m)
    t_base = time.perf_counter() - t0

    meas = LoadSeries(t_m, x_m[:, 0], x_m[:, 1])
    sim = LoadSeries(t_s, x_s[:, 0], x_s[:, 1])
    t0 = time.perf_counter()
    window = compare_window(meas, sim, frequency=F)
    edges = cycle_edges_from_frequency(t_s[0], t_s[-1], F)
    cycles = compare_cycles(meas, sim, edges=edges, time_shift=window.time_shift)
    t_full = time.perf_counter() - t0

    print(f'samples per stream       {t_s.size}')
    print(
        f'core shift error         {(est.shift - SHIFT) / DT:+.5f} samples '
        f'(stderr {est.stderr / DT:.5f}), {t_core * 1e3:.1f} ms'
    )
    print(f'baseline shift error     {(base - SHIFT) / DT:+.5f} samples, {t_base * 1e3:.1f} ms')
    print(f'speed-up (baseline/core) {t_base / t_core:.0f}x')
    print(f'offline pass             window + {len(cycles)} cycles in {t_full * 1e3:.0f} ms')


if __name__ == '__main__':
    main()
