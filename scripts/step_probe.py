#!/usr/bin/env python3
"""Probe the automatic step on random valid parameter sets against a 4x finer step (issue 13).

Each set draws every vehicle, aero, kinematics and flight key of ``PARAM_SPECS``: scale keys
log-uniformly (``--spread near``: within a decade of the default, clipped to the range;
``full``: across the whole range), fractions, angles and descent speed uniformly (stroke
angles sorted; ``near`` keeps |w| <= 2 m/s). ``--numerics`` also draws ``numerics.span_nodes``
(3, 5, 9, 17, 33) and ``numerics.span_scheme``. For each set:

1. ``run_batch`` at the automatic numerics (``numerics.max_cycles`` 100, as in
   ``tests/unit/sim/test_stepguard.py``);
2. if settled, a fresh run at 4x its steps per cycle, settled to 1e-5 within 200 cycles;
3. the deviation of the test's grid check (mean thrust and mean power relative to
   max(|mean|, amplitude), tip-twist amplitude relative to itself).

One line per set (``BAD`` above 1 %, with the values as JSON), then a summary. Sets whose
automatic count exceeds ``--max-steps`` are skipped for time. docs/validation.md (known
issue 1) reports what seeds 4, 5 and 6 gave.

Run: ``PYTHONPATH=src/flapwing_sim .venv/bin/python scripts/step_probe.py --seed 4 --count 200``
"""

from __future__ import annotations

import argparse
import json
import math
import time

import numpy as np

from flapwing_sim.core import ModelParams, run_batch, steps_per_cycle
from flapwing_sim.core.params import SPECS_BY_KEY

SCALE_KEYS = ('vehicle.half_span', 'vehicle.root_chord', 'vehicle.tip_chord',
              'vehicle.areal_density', 'vehicle.torsional_stiffness', 'kinematics.frequency',
              'flight.forward_speed', 'flight.air_density')  # fmt: skip
UNIFORM_KEYS = ('vehicle.cg_fraction', 'vehicle.ac_fraction', 'aero.cl_max', 'aero.cd_max',
                'kinematics.stroke_up_deg', 'kinematics.stroke_down_deg',
                'kinematics.initial_tip_twist_deg', 'flight.descent_speed')  # fmt: skip
TOLERANCE = 0.01  # issue 13: no settled result more than 1 % from the 4x-finer step


def draw(rng: np.random.Generator, spread: str, numerics: bool) -> dict[str, object]:
    """One random parameter set as ``{dotted key: value}``."""
    values: dict[str, object] = {}
    for key in SCALE_KEYS:
        spec = SPECS_BY_KEY[key]
        lo, hi = float(spec.min or 0.0), float(spec.max or 1.0)
        if spread == 'near':
            d = float(spec.default)  # type: ignore[arg-type]
            lo, hi = max(lo, d / 10), min(hi, d * 10)
        if lo == 0.0:  # a log draw needs lo > 0 (f = 0, U = 0 and rho = 0 are not drawn)
            lo = 1e-3 * hi
        values[key] = math.exp(rng.uniform(math.log(lo), math.log(hi)))
    for key in UNIFORM_KEYS:
        spec = SPECS_BY_KEY[key]
        lo, hi = float(spec.min or 0.0), float(spec.max or 1.0)
        if spread == 'near' and key == 'flight.descent_speed':
            lo, hi = -2.0, 2.0
        values[key] = rng.uniform(lo, hi)
    strokes = sorted(float(values[k]) for k in ('kinematics.stroke_up_deg',  # type: ignore[arg-type]
                                                 'kinematics.stroke_down_deg'))  # fmt: skip
    values['kinematics.stroke_down_deg'], values['kinematics.stroke_up_deg'] = strokes
    values['vehicle.planform'] = str(rng.choice(['tapered', 'constant']))
    if numerics:
        values['numerics.span_nodes'] = int(rng.choice([3, 5, 9, 17, 33]))
        values['numerics.span_scheme'] = str(rng.choice(['gll', 'uniform']))
    return values


def deviation(a: object, b: object) -> float:
    """The grid check's measure between two settled ``CaseResult`` metrics."""
    ma, mb = a.metrics, b.metrics  # type: ignore[attr-defined]
    return max(
        abs(ma.mean_thrust - mb.mean_thrust) / max(abs(mb.mean_thrust), mb.thrust_amplitude),
        abs(ma.mean_power - mb.mean_power) / max(abs(mb.mean_power), mb.power_amplitude),
        abs(ma.tip_twist_amplitude - mb.tip_twist_amplitude) / max(mb.tip_twist_amplitude, 1e-9),
    )


def main() -> int:
    """Draw, run and compare; exit status 1 if any set is above the tolerance."""
    parser = argparse.ArgumentParser(description=__doc__.split('\n', 1)[0])
    parser.add_argument('--seed', type=int, default=4, help='random seed')
    parser.add_argument('--count', type=int, default=200, help='parameter sets to draw')
    parser.add_argument(
        '--spread', choices=('near', 'full'), default='near',
        help='scale keys within a decade of the default, or across the whole range',
    )  # fmt: skip
    parser.add_argument('--numerics', action='store_true',
                        help='also draw span_nodes and span_scheme')  # fmt: skip
    parser.add_argument('--max-steps', type=int, default=1500,
                        help='skip sets whose automatic steps per cycle exceed this')  # fmt: skip
    args = parser.parse_args()
    rng = np.random.default_rng(args.seed)
    tally = {'compared': 0, 'bad': 0, 'unsettled': 0, 'errors': 0, 'skipped': 0}
    worst = 0.0
    start = time.perf_counter()
    for i in range(args.count):
        values = draw(rng, args.spread, args.numerics)
        p = ModelParams().with_values({**values, 'numerics.max_cycles': 100})
        if steps_per_cycle(p) > args.max_steps:
            tally['skipped'] += 1
            print(i, 'skipped: automatic steps per cycle', steps_per_cycle(p))
            continue
        (a,) = run_batch([p])
        if not a.settled:
            tally['errors' if a.error else 'unsettled'] += 1
            print(i, f'not settled at {a.steps_per_cycle} steps/cycle', a.error or '')
            continue
        fine = p.with_values({
            'numerics.steps_per_cycle': 4 * a.steps_per_cycle,
            'numerics.settle_tolerance': 1e-5,
            'numerics.max_cycles': 200,
        })  # fmt: skip
        (b,) = run_batch([fine])
        if not b.settled:
            tally['unsettled'] += 1
            print(i, 'the 4x run did not settle')
            continue
        dev = deviation(a, b)
        tally['compared'] += 1
        worst = max(worst, dev)
        bad = dev > TOLERANCE
        tally['bad'] += bad
        print(i, f'deviation {dev:.4f} at {a.steps_per_cycle} steps/cycle',
              'BAD ' + json.dumps(values) if bad else '', flush=True)  # fmt: skip
    print(f'{tally["compared"]} compared: {tally["bad"]} above {TOLERANCE:.0%} (worst '
          f'{worst:.2%}); {tally["unsettled"]} not settled, {tally["errors"]} errors, '
          f'{tally["skipped"]} skipped; {time.perf_counter() - start:.0f} s')  # fmt: skip
    return 1 if tally['bad'] else 0


if __name__ == '__main__':
    raise SystemExit(main())
