"""Design-space sweeps over two parameters: the paper's generalised curves (Section 8).

A :class:`SweepGrid` spans two :class:`Axis` objects over a base case. An axis is either a
dotted key of :data:`~flapwing_sim.core.params.PARAM_SPECS` (e.g. ``flight.forward_speed``) or
one of the two dimensionless design variables of paper Table 3, mapped back to physical inputs
case by case (:data:`MAPPING_DEFINITIONS`):

* ``f_R`` (reduced frequency)  ->  f  = f_R U / (b Gamma)
* ``k_W`` (stiffness parameter) ->  GJ = k_W m f^2 S^1.5

with U the forward speed, b the full span, Gamma the stroke course [rad], m and S the mass and
area of both wings (definitions of :mod:`flapwing_sim.core.groups`). Dotted keys are applied
first, then f_R (using the case's U, b, Gamma), then k_W (using the case's f, m, S), so the
default grid f_R x k_W is exactly the paper's Figs. 18-19 plane for the base vehicle.

:func:`run_sweep` builds every case, sorts the cases into chunks that share one batch of the
solver (same span grid and steps per cycle; y-major, so that cases of similar stiffness, which
settle after similar numbers of cycles, travel together), and runs each chunk with
:func:`~flapwing_sim.core.simulation.run_batch` -- the one implementation of the physics,
in one compiled call over the cases of the chunk -- to settled state (or
``numerics.max_cycles``).
Chunks run in a local process pool (default: one worker per core), or on an existing Dask
distributed cluster; the result is bit-identical either way (same chunks, same arithmetic; a
remote cluster with a different numpy/BLAS build may differ by rounding). With a cache
directory, each finished chunk is saved under a hash of its cases and of the model source, so
an interrupted sweep resumes where it stopped, and a changed model never reuses stale chunks.

The outcome is a tidy table (one row per case, grid order: index = ix * ny + iy) with the
requested axis values, f_R and k_W, the physical inputs, every per-cycle metric of the last
cycle, the settled flag and the cycle count. :func:`optimum_curve` extracts the optimal
stiffness curve (argmax over the y axis per x value, refined by a parabola in log y for log
axes) and :func:`trend_checks` compares the map with the trends the paper reports.

Modules: :mod:`.grid` (axes, grid, mapping), :mod:`.runner` (chunks, cache, pool, Dask, table),
:mod:`.trends` (optimum curve, trend checks), :mod:`.io` (CSV, npz, definitions); the chunking
policy and the process pool are :mod:`flapwing_sim.core.cases`, shared with the schedule.
"""

from __future__ import annotations

from flapwing_sim.core.cases import default_chunk_size, plan_chunks
from flapwing_sim.core.sweep.grid import (
    DIMENSIONLESS_KEYS,
    INPUT_KEYS,
    MAPPING_DEFINITIONS,
    Axis,
    SweepGrid,
    default_axes,
    reduced_frequency,
    stiffness_parameter,
)
from flapwing_sim.core.sweep.io import definitions, load_table_npz, save_table_npz, write_table_csv
from flapwing_sim.core.sweep.runner import (
    METRIC_COLUMNS,
    RUN_COLUMNS,
    SweepResult,
    chunk_key,
    model_fingerprint,
    plan_sweep,
    run_chunk,
    run_sweep,
)
from flapwing_sim.core.sweep.trends import (
    OptimumCurve,
    TrendCheck,
    optimum_curve,
    spearman,
    trend_checks,
)

__all__ = [
    'DIMENSIONLESS_KEYS',
    'INPUT_KEYS',
    'MAPPING_DEFINITIONS',
    'METRIC_COLUMNS',
    'RUN_COLUMNS',
    'Axis',
    'OptimumCurve',
    'SweepGrid',
    'SweepResult',
    'TrendCheck',
    'chunk_key',
    'default_axes',
    'default_chunk_size',
    'definitions',
    'load_table_npz',
    'model_fingerprint',
    'optimum_curve',
    'plan_chunks',
    'plan_sweep',
    'reduced_frequency',
    'run_chunk',
    'run_sweep',
    'save_table_npz',
    'spearman',
    'stiffness_parameter',
    'trend_checks',
    'write_table_csv',
]
