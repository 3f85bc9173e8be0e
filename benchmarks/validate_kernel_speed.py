"""Speed of ``validate`` on bags/sweep_2_8hz: compiled kernel against the previous numpy step.

In one process, interleaved, best of ``--repeats`` each:

* kernel: :func:`flapwing_sim.tools.validate.validate_bag` as shipped (trim included, where
  most of the time goes into model runs);
* numpy: the same call with the model's batch runner replaced by the previous numpy
  implementation of the same scheme (``benchmarks/numpy_baseline/simulation.py`` and
  ``solver.py``, a copy kept only as this baseline). The trim and the identification import
  ``run_batch`` from :mod:`flapwing_sim.core.simulation` when they call it, so replacing that
  module attribute reaches them.

Both must report the same trimmed parameters (to rounding); printed: wall times, ratio, the
largest relative difference of the fitted values. Run (about a minute)::

    PYTHONPATH=src/flapwing_sim .venv/bin/python benchmarks/validate_kernel_speed.py [--repeats 2]
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time
from pathlib import Path
from typing import Any

for _var in ('OPENBLAS_NUM_THREADS', 'OMP_NUM_THREADS', 'MKL_NUM_THREADS'):
    os.environ.setdefault(_var, '1')

_ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(_ROOT / 'benchmarks' / 'numpy_baseline'))
import simulation as numpy_simulation  # noqa: E402  (benchmarks/numpy_baseline/simulation.py)

import flapwing_sim.core.simulation as simulation  # noqa: E402
from flapwing_sim.tools.validate import validate_bag  # noqa: E402


def _numbers(obj: Any, prefix: str = '') -> dict[str, float]:
    """Flatten the finite numbers of a JSON-like report."""
    out: dict[str, float] = {}
    if isinstance(obj, dict):
        for k, v in obj.items():
            out.update(_numbers(v, f'{prefix}.{k}' if prefix else str(k)))
    elif isinstance(obj, list):
        for i, v in enumerate(obj):
            out.update(_numbers(v, f'{prefix}[{i}]'))
    elif isinstance(obj, int | float) and not isinstance(obj, bool) and math.isfinite(obj):
        out[prefix] = float(obj)
    return out


def _timed(bag: Path) -> tuple[float, dict[str, Any]]:
    t0 = time.perf_counter()
    val = validate_bag(bag)
    return time.perf_counter() - t0, val.report


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument('--bag', type=Path, default=_ROOT / 'bags' / 'sweep_2_8hz')
    parser.add_argument('--repeats', type=int, default=2, help='interleaved repeats (best kept)')
    args = parser.parse_args(argv)
    kernel_batch = simulation.run_batch
    _timed(args.bag)  # warm-up (kernel cache load, bag reader imports)
    best = {'kernel': math.inf, 'numpy': math.inf}
    reports: dict[str, dict[str, Any]] = {}
    for _ in range(args.repeats):
        for name, runner in (('kernel', kernel_batch), ('numpy', numpy_simulation.run_batch)):
            simulation.run_batch = runner  # type: ignore[assignment]
            try:
                wall, reports[name] = _timed(args.bag)
            finally:
                simulation.run_batch = kernel_batch
            best[name] = min(best[name], wall)
    a, b = _numbers(reports['kernel']), _numbers(reports['numpy'])
    # Wall times differ by design; standard errors of the trim are reported apart (they come
    # from the fit's curvature and are sensitive to rounding where a parameter is flat).
    common = [k for k in a if k in b and not k.startswith('timing') and 'time' not in k]
    spread = [k for k in common if k.endswith('_stderr')]
    common = [k for k in common if not k.endswith('_stderr')]
    # The joint identification fails its residual check on this bag (every term not
    # identified, U and GJ at bounds, with both steppers), so where its optimiser stops is not
    # a property of the model; it is compared apart.
    ident = [k for k in common if k.startswith('identification')]
    common = [k for k in common if not k.startswith('identification')]
    rel = sorted(
        ((abs(a[k] - b[k]) / max(abs(b[k]), 1e-12), k) for k in common if abs(b[k]) > 1e-9),
        reverse=True,
    )
    diff = rel[0][0] if rel else 0.0
    result = {
        'bag': str(args.bag),
        'kernel_s': best['kernel'],
        'numpy_s': best['numpy'],
        'speedup': best['numpy'] / best['kernel'],
        'report_numbers_compared': len(common),
        'max_relative_difference': diff,
        'load_average': os.getloadavg()[0],
    }
    print(f'validate {args.bag.name} (best of {args.repeats}, interleaved, one process):')
    print(f'  compiled kernel {best["kernel"]:.2f} s, previous numpy step {best["numpy"]:.2f} s '
          f'-> {result["speedup"]:.2f}x')  # fmt: skip
    print(f'  {len(common)} report numbers compared: largest relative difference {diff:.2g}')
    for d, k in rel[:5]:
        print(f'    {k}: kernel {a[k]:.6g}, numpy {b[k]:.6g} (relative difference {d:.2g})')
    ident_ok = [k for k in ident if k.endswith('.identified') and a[k]]
    print(f'  identification: {len(ident_ok)} terms identified (kernel run); its {len(ident)} '
          f'numbers are not compared (failed fit on this bag)')  # fmt: skip
    worst = max((abs(a[k] - b[k]) / max(abs(b[k]), 1e-12) for k in spread), default=0.0)
    print(f'  {len(spread)} standard errors of the trim: largest relative difference {worst:.2g}')
    print(json.dumps(result))
    return 0


if __name__ == '__main__':
    sys.exit(main())
