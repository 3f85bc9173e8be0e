"""Compile (or load from the on-disk cache) every model kernel once, before it is needed.

``scripts/bootstrap.sh`` runs :func:`main` after a build, so that the first node start or
``model`` call compiles nothing (the cache: :mod:`flapwing_sim.core.kernel`). Kept apart from the
kernel module, which the runs import: warming needs the runs
(:func:`~flapwing_sim.core.simulation.run`, :class:`~flapwing_sim.core.live.WingSimulation`), and
the kernel importing them back was an import cycle.
"""

from __future__ import annotations

import time
from pathlib import Path

from flapwing_sim.core.kernel import CACHE_DIR
from flapwing_sim.core.live import WingSimulation
from flapwing_sim.core.params import ModelParams
from flapwing_sim.core.simulation import run

__all__ = ['main', 'warm']


def warm() -> Path:
    """Compile (or load from the cache) every kernel with tiny runs; returns the cache dir.

    ``run`` uses ``cycles_kernel`` (and ``forcing_kernel``), the live simulation
    ``advance_kernel`` and ``outputs_kernel``.
    """
    params = ModelParams()
    run(params, cycles=1, with_aoa=True)
    WingSimulation(params).advance_many(0.01, 2)
    return CACHE_DIR


def main() -> None:
    """Warm the cache and say how long it took (called by scripts/bootstrap.sh)."""
    t0 = time.perf_counter()
    where = warm()
    print(f'flapwing model kernels ready in {time.perf_counter() - t0:.1f} s (cache: {where})')
