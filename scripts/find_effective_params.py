#!/usr/bin/env python3
"""Search for an effective parameter set that reproduces the paper's reported behaviour.

The printed parameter set (``config/reference_vehicle.yaml``) over-feathers in this model (see
docs/validation.md). This script searches, with the unchanged model equations, the inputs the
paper does not pin down:

* ``vehicle.torsional_stiffness`` (GJ): the printed 25 N cm^2 is the bare leading-edge spar;
  the ribbed, skinned wing is stiffer in torsion (docs/model.md, "What the paper reports");
* ``flight.forward_speed`` (U): the paper tuned it on the bench (Section 7);
* optionally ``vehicle.cg_fraction`` (``--free-cg``): printed as C/2 (Table 1), but a wing with
  a carbon leading-edge spar and a Mylar skin has its section centre of gravity forward of
  mid-chord.

Every grid point is run over a frequency sweep (settled cycles, :func:`run_batch`) and scored
against the paper's reported behaviour (targets below). The script prints the ranked table
and the best set. Usage::

    source scripts/env.sh
    python scripts/find_effective_params.py              # GJ x U, printed cg (x_cg = c/2)
    python scripts/find_effective_params.py --free-cg    # GJ x U x cg
    python scripts/find_effective_params.py --gj 0.035:0.07:13 --speed 2:4:9   # refine
    python scripts/find_effective_params.py --top 20 --json best.json

Targets (paper Sections 5-6, docs/model.md):

* at 5 Hz: tip twist peak about 40 deg (Fig. 9), mid-span twist below tip twist, twist phase
  against the flap angle 90 + atan(1/4.5) = 102.5 deg (aero:inertia 4.5:1, Figs. 9 and 11;
  phase sign convention of :mod:`flapwing_sim.core.metrics`), positive mean power;
* mean thrust positive and increasing at every 0.5 Hz step 2..8 Hz (hard constraints; the
  demo's virtual bench needs them), quasi-linear between 2 and 7 Hz, a dead band below 2 Hz
  (the 2-7 Hz line crosses zero near 1-2 Hz) and saturation above 7 Hz (slope 7-8 Hz below
  the 2-7 Hz fit, Fig. 8);
* settled within 40 cycles at every frequency 2..8 Hz (hard constraint).
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / 'src' / 'flapwing_sim'))

from numpy.typing import NDArray

from flapwing_sim.core import (
    CaseResult,
    ModelParams,
    find_config,
    load_params,
    run_batch,
)

FREQUENCIES = tuple(float(f) for f in np.arange(1.0, 8.01, 0.5))  # [Hz]: Fig. 8 range
BENCH_BAND = (2.0, 8.0)  # [Hz]: thrust > 0 and rising; settled within SETTLE_LIMIT cycles
LINEAR_BAND = (2.0, 7.0)  # [Hz]: quasi-linear rise (Fig. 8)
SETTLE_LIMIT = 40  # cycles
TIP_TARGET_DEG = 40.0  # Fig. 9
PHASE_TARGET_DEG = 90.0 + math.degrees(math.atan(1.0 / 4.5))  # 102.5 deg, aero:inertia 4.5:1

GJ_GRID = tuple(float(v) for v in np.geomspace(0.005, 0.32, 19))  # [N m^2], 2x..128x printed
U_GRID = (2.0, 3.0, 4.0, 5.0, 6.0, 7.0, 8.0)  # [m/s]: Table 1 range
CG_GRID = (0.5, 0.4, 0.3, 0.25, 0.2, 0.15)  # x_cg/c (--free-cg only)


@dataclass(frozen=True)
class Candidate:
    """Scored result of one (GJ, U, cg) point.

    Attributes:
        gj: GJ [N m^2].
        speed: U [m/s].
        cg: x_cg/c.
        thrust: Mean thrust at each of FREQUENCIES [N].
        power: Mean power at each of FREQUENCIES [W].
        cycles: Cycles run at each frequency.
        settled: Settled flag at each frequency.
        tip_deg: Tip twist peak at 5 Hz [deg].
        mid_deg: Mid-span twist peak at 5 Hz [deg].
        phase_deg: Twist phase at 5 Hz [deg].
        linear_r2: R^2 of the linear fit of thrust over LINEAR_BAND.
        zero_hz: Frequency where that fit crosses zero [Hz].
        saturation: Slope 7-8 Hz over the slope of the fit [-].
        feasible: Hard constraints met.
        score: Weighted distance from the targets (lower is better).
    """

    gj: float
    speed: float
    cg: float
    thrust: tuple[float, ...]
    power: tuple[float, ...]
    cycles: tuple[int, ...]
    settled: tuple[bool, ...]
    tip_deg: float
    mid_deg: float
    phase_deg: float
    linear_r2: float
    zero_hz: float
    saturation: float
    feasible: bool
    score: float


def _score(
    gj: float,
    speed: float,
    cg: float,
    results: list[CaseResult],
    freqs: NDArray[np.float64],
    phase_weight: float,
) -> Candidate:
    thrust = np.array([r.metrics.mean_thrust for r in results])
    power = np.array([r.metrics.mean_power for r in results])
    cycles = tuple(r.cycles_run for r in results)
    settled = tuple(bool(r.settled) for r in results)
    i5 = int(np.flatnonzero(freqs == 5.0)[0])
    m5 = results[i5].metrics
    tip = math.degrees(m5.tip_twist_max)
    mid = math.degrees(m5.mid_twist_max)
    phase = math.degrees(m5.twist_phase)
    band = (freqs >= BENCH_BAND[0]) & (freqs <= BENCH_BAND[1])
    t_band = thrust[band]
    feasible = bool(
        np.all(t_band > 0.0)
        and np.all(np.diff(t_band) > 0.0)
        and all(
            s and c <= SETTLE_LIMIT for s, c, b in zip(settled, cycles, band, strict=True) if b
        )
        and mid < tip
        and m5.mean_power > 0.0
    )
    lin = (freqs >= LINEAR_BAND[0]) & (freqs <= LINEAR_BAND[1])
    slope, icpt = np.polyfit(freqs[lin], thrust[lin], 1)
    fit = slope * freqs[lin] + icpt
    ss = float(np.sum((thrust[lin] - thrust[lin].mean()) ** 2))
    r2 = 1.0 - float(np.sum((thrust[lin] - fit) ** 2)) / ss if ss > 0 else 0.0
    zero = -icpt / slope if slope > 0 else math.nan
    i7, i8 = (int(np.flatnonzero(freqs == f)[0]) for f in (7.0, 8.0))
    sat = (thrust[i8] - thrust[i7]) / slope if slope > 0 else math.nan
    # Weights: one unit per "clearly off" (5 deg of tip twist, 10 deg of phase, R^2 0.02 off
    # a line, the zero crossing outside 1-2.5 Hz by 0.5 Hz, no slope reduction above 7 Hz).
    score = (
        ((tip - TIP_TARGET_DEG) / 5.0) ** 2
        + phase_weight * ((phase - PHASE_TARGET_DEG) / 10.0) ** 2
        + ((1.0 - r2) / 0.02) ** 2
        + (max(0.0, 1.0 - zero, zero - 2.5) / 0.5) ** 2
        + (max(0.0, sat - 0.8) / 0.2) ** 2
    )
    if not math.isfinite(score):
        score = math.inf
    return Candidate(
        gj, speed, cg, tuple(thrust), tuple(power), cycles, settled, tip, mid, phase, r2, zero,
        sat, feasible, score,
    )  # fmt: skip


def search(
    base: ModelParams,
    gjs: tuple[float, ...] = GJ_GRID,
    speeds: tuple[float, ...] = U_GRID,
    cgs: tuple[float, ...] | None = None,
    phase_weight: float = 1.0,
) -> list[Candidate]:
    """Run the grid GJ x U x cg over FREQUENCIES and score every point.

    Args:
        base: Base parameters (the printed set).
        gjs: GJ values [N m^2].
        speeds: U values [m/s].
        cgs: x_cg/c values; None keeps the base value.
        phase_weight: Weight of the twist-phase term of the score (0 drops it).

    Returns:
        One scored candidate per grid point.
    """
    cgs = cgs if cgs is not None else (base.vehicle.cg_fraction,)
    points = [(g, u, c) for g in gjs for u in speeds for c in cgs]
    freqs = np.asarray(FREQUENCIES)
    cases = [
        base.with_values(
            {
                'vehicle.torsional_stiffness': g,
                'flight.forward_speed': u,
                'vehicle.cg_fraction': c,
                'kinematics.frequency': f,
            }
        )
        for g, u, c in points
        for f in freqs
    ]
    results = run_batch(cases)
    n = freqs.size
    return [
        _score(g, u, c, results[i * n : (i + 1) * n], freqs, phase_weight)
        for i, (g, u, c) in enumerate(points)
    ]


def pareto(candidates: list[Candidate]) -> list[Candidate]:
    """Points not dominated in (|tip - 40 deg|, |phase - 102.5 deg|), by tip-twist error."""

    def errors(c: Candidate) -> tuple[float, float]:
        return abs(c.tip_deg - TIP_TARGET_DEG), abs(c.phase_deg - PHASE_TARGET_DEG)

    front = []
    for c in candidates:
        e = errors(c)
        dominated = any(
            errors(o)[0] <= e[0] and errors(o)[1] <= e[1] and errors(o) != e for o in candidates
        )
        if not dominated:
            front.append(c)
    return sorted(front, key=lambda c: errors(c)[0])


def _row(c: Candidate) -> str:
    shown = [i for i, f in enumerate(FREQUENCIES) if float(f).is_integer()]
    thrust = ' '.join(f'{c.thrust[i]:+.3f}' for i in shown)
    return (
        f'| {c.gj:.4f} | {c.speed:.2f} | {c.cg:.2f} | {c.tip_deg:.1f} | {c.mid_deg:.1f} | '
        f'{c.phase_deg:.1f} | {thrust} | {c.linear_r2:.3f} | {c.zero_hz:.2f} | '
        f'{c.saturation:.2f} | {max(c.cycles[2:])} | {"yes" if c.feasible else "no"} | '
        f'{c.score:.2f} |'
    )


def _parts(text: str) -> tuple[float, float, int]:
    try:
        start, stop, n = text.split(':')
        return float(start), float(stop), int(n)
    except ValueError:
        msg = f'expected START:STOP:N, got {text!r}'
        raise argparse.ArgumentTypeError(msg) from None


def _grid(text: str) -> tuple[float, ...]:
    start, stop, n = _parts(text)
    return tuple(float(v) for v in np.geomspace(start, stop, n))


def _grid_lin(text: str) -> tuple[float, ...]:
    start, stop, n = _parts(text)
    return tuple(float(v) for v in np.linspace(start, stop, n))


def main(argv: list[str] | None = None) -> int:
    """Run the search and print the ranked table (markdown)."""
    parser = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
    parser.add_argument('--params', default=str(find_config()), help='base YAML (printed set)')
    parser.add_argument('--free-cg', action='store_true', help='also search vehicle.cg_fraction')
    parser.add_argument(
        '--gj',
        type=_grid,
        metavar='START:STOP:N',
        help='GJ grid [N m^2], geometric (default 0.005:0.32:19)',
    )
    parser.add_argument(
        '--speed',
        type=_grid_lin,
        metavar='START:STOP:N',
        help='U grid [m/s], linear (default 2:8:7)',
    )
    parser.add_argument(
        '--cg',
        type=_grid_lin,
        metavar='START:STOP:N',
        help='x_cg/c grid, linear (default: 0.5 0.4 0.3 0.25 0.2 0.15 with '
        '--free-cg, else the base value)',
    )
    parser.add_argument(
        '--phase-weight',
        type=float,
        default=1.0,
        help='weight of the twist-phase target in the score (0: ignore it, '
        'e.g. when no grid point can reach it)',
    )
    parser.add_argument('--top', type=int, default=12, help='rows of the ranked table')
    parser.add_argument('--json', metavar='FILE', help='write the best set as JSON')
    args = parser.parse_args(argv)
    base = load_params(args.params)
    start = time.perf_counter()
    cgs = args.cg if args.cg is not None else (CG_GRID if args.free_cg else None)
    results = search(base, args.gj or GJ_GRID, args.speed or U_GRID, cgs, args.phase_weight)
    ranked = sorted(results, key=lambda c: (not c.feasible, c.score))
    wall = time.perf_counter() - start
    feasible = sum(c.feasible for c in ranked)
    print(f'grid: {len(ranked)} points x {len(FREQUENCIES)} frequencies, {wall:.1f} s wall, '
          f'{feasible} feasible')  # fmt: skip
    print(f'targets: tip twist {TIP_TARGET_DEG:.0f} deg and phase {PHASE_TARGET_DEG:.1f} deg at '
          f'5 Hz; thrust > 0 and rising over {BENCH_BAND[0]:g}-{BENCH_BAND[1]:g} Hz; settled '
          f'<= {SETTLE_LIMIT} cycles')  # fmt: skip
    ok = [c for c in ranked if c.feasible]
    if ok:
        print(f'feasible points: tip twist {min(c.tip_deg for c in ok):.1f}..'
              f'{max(c.tip_deg for c in ok):.1f} deg, phase {min(c.phase_deg for c in ok):.1f}..'
              f'{max(c.phase_deg for c in ok):.1f} deg at 5 Hz')  # fmt: skip
    freqs = ' '.join(f'{f:g}' for f in FREQUENCIES if float(f).is_integer())
    print()
    header = (
        f'| GJ [N m^2] | U [m/s] | x_cg/c | tip [deg] | mid [deg] | phase [deg] | '
        f'thrust [N] at f = {freqs} Hz | R^2 2-7 Hz | zero [Hz] | sat. 7-8 Hz | max cycles | '
        f'feasible | score |\n' + '|' + '---|' * 13
    )
    print(header)
    for c in ranked[: args.top]:
        print(_row(c))
    front = pareto(ok)
    if front:
        print()
        print('Pareto front of the feasible points (no other feasible point is closer to both '
              'the tip-twist and the phase target):')  # fmt: skip
        print()
        print(header)
        for c in front:
            print(_row(c))
    best = ranked[0]
    print()
    print(
        f'best: vehicle.torsional_stiffness={best.gj:.4g} flight.forward_speed={best.speed:g} '
        f'vehicle.cg_fraction={best.cg:g} (feasible={best.feasible}, score={best.score:.2f})'
    )
    if args.json:
        Path(args.json).write_text(
            json.dumps(
                {
                    'vehicle.torsional_stiffness': best.gj,
                    'flight.forward_speed': best.speed,
                    'vehicle.cg_fraction': best.cg,
                    'feasible': best.feasible,
                    'score': best.score,
                },
                indent=2,
            )
            + '\n',
            encoding='utf-8',
        )
    return 0


if __name__ == '__main__':
    raise SystemExit(main())
