"""Running a sweep: chunks, their cache, the local pool or Dask, and the tidy table."""

from __future__ import annotations

import hashlib
import json
import os
import time
import zipfile
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, fields
from pathlib import Path
from typing import Any, cast

import numpy as np
from numpy.typing import NDArray

from flapwing_sim.core.cases import default_chunk_size, plan_chunks, run_in_processes
from flapwing_sim.core.metrics import HARMONICS, CycleMetrics
from flapwing_sim.core.params import ModelParams
from flapwing_sim.core.simulation import CaseResult, run_batch
from flapwing_sim.core.sweep.grid import (
    DIMENSIONLESS_KEYS,
    INPUT_KEYS,
    SweepGrid,
    reduced_frequency,
    stiffness_parameter,
)

FloatArray = NDArray[np.float64]
Table = dict[str, NDArray[Any]]

# Bump when the chunk file layout or the metric columns change (invalidates cached chunks).
SWEEP_FORMAT = 1

# Metric fields not copied to the table: run bookkeeping, and the groups f_R and k_W, which the
# table carries as input columns (same definitions, computed from the same parameters).
_SKIPPED_METRICS = frozenset(
    {
        'cycle_index',
        'start_time',
        'end_time',
        'frequency',
        'samples',
        'undefined_groups',
        'settled',
        'reduced_frequency',
        'stiffness_parameter',
    }
)


_FINGERPRINT: str | None = None


def model_fingerprint() -> str:
    """Hash of the model source (the core modules outside this package) for cache invalidation."""
    global _FINGERPRINT
    if _FINGERPRINT is None:
        digest = hashlib.sha256()
        core = Path(__file__).resolve().parents[1]
        for path in sorted(core.glob('*.py')):
            digest.update(path.name.encode())
            digest.update(path.read_bytes())
        _FINGERPRINT = digest.hexdigest()
    return _FINGERPRINT


def chunk_key(cases: Sequence[ModelParams], cycles: int | None = None) -> str:
    """Content hash of a chunk: its cases (all parameters), run length and model source.

    Args:
        cases: The chunk's cases.
        cycles: Fixed cycle count, or None (run to settled).

    Returns:
        24 hex digits; equal keys mean equal results.
    """
    payload = json.dumps(
        {
            'format': SWEEP_FORMAT,
            'model': model_fingerprint(),
            'cycles': cycles,
            'cases': [p.to_flat() for p in cases],
        },
        sort_keys=True,
    )
    return hashlib.sha256(payload.encode()).hexdigest()[:24]


def _metric_names() -> list[str]:
    names: list[str] = []
    for f in fields(CycleMetrics):
        if f.name in _SKIPPED_METRICS:
            continue
        if f.name.endswith('_harmonics'):
            names.extend(f'{f.name}_{k}' for k in range(HARMONICS + 1))
        else:
            names.append(f.name)
    return names


METRIC_COLUMNS: tuple[str, ...] = tuple(_metric_names())
RUN_COLUMNS = ('settled', 'cycles_run', 'steps_per_cycle', 'error')


# (metric field, is a harmonics tuple) in METRIC_COLUMNS order
_METRIC_FIELDS = tuple(
    (f.name, f.name.endswith('_harmonics'))
    for f in fields(CycleMetrics)
    if f.name not in _SKIPPED_METRICS
)


def _columns_from(results: Sequence[CaseResult]) -> Table:
    table: Table = {}
    for name, harmonics in _METRIC_FIELDS:
        values = np.asarray([getattr(r.metrics, name) for r in results], dtype=float)
        if harmonics:
            values = values.reshape(len(results), HARMONICS + 1)
            for k in range(HARMONICS + 1):
                table[f'{name}_{k}'] = np.ascontiguousarray(values[:, k])
        else:
            table[name] = values
    table['settled'] = np.asarray([r.settled for r in results], dtype=bool)
    table['cycles_run'] = np.asarray([r.cycles_run for r in results], dtype=np.int64)
    table['steps_per_cycle'] = np.asarray([r.steps_per_cycle for r in results], dtype=np.int64)
    table['error'] = np.asarray([r.error or '' for r in results], dtype=str)
    return table


def run_chunk(cases: Sequence[ModelParams], cycles: int | None = None) -> Table:
    """Run one chunk with :func:`run_batch` and return its metric columns.

    Module-level (picklable) so process pools and Dask workers can call it.

    Args:
        cases: The chunk's cases.
        cycles: Fixed cycle count, or None (each case to settled or max cycles).

    Returns:
        ``{column: (len(cases),)}``: :data:`METRIC_COLUMNS` (float), ``settled`` (bool),
        ``cycles_run`` and ``steps_per_cycle`` (int) and ``error`` (str, '' if none).
    """
    return _columns_from(run_batch(list(cases), cycles=cycles))


def _save_chunk(path: Path, table: Table) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f'.{path.stem}.{os.getpid()}.tmp.npz')
    np.savez(tmp, **cast(dict[str, Any], table))
    os.replace(tmp, path)  # atomic: an interrupted write never leaves a half chunk


def _load_chunk(path: Path, expected: int) -> Table | None:
    try:
        with np.load(path, allow_pickle=False) as data:
            table = {name: data[name] for name in data.files}
    except (OSError, ValueError, KeyError, EOFError, zipfile.BadZipFile):
        return None  # unreadable or truncated: recompute
    names = {*METRIC_COLUMNS, *RUN_COLUMNS}
    if set(table) != names or any(col.shape != (expected,) for col in table.values()):
        return None
    return table


# ---------------------------------------------------------------------------------- runs
@dataclass(frozen=True, eq=False)
class SweepResult:
    """A finished sweep.

    Attributes:
        grid: The grid.
        table: Tidy table, ``{column: (size,)}`` in flat grid order (index = ix * ny + iy):
            ``ix``, ``iy``, ``f_R``, ``k_W``, the axis keys, the physical inputs
            (:data:`INPUT_KEYS`), ``wing_area`` [m^2], ``wing_mass`` [kg], the metrics
            (:data:`METRIC_COLUMNS`, SI, vehicle totals) and :data:`RUN_COLUMNS`.
        chunks_total: Number of chunks.
        chunks_run: Chunks computed in this call.
        chunks_cached: Chunks loaded from the cache.
        elapsed: Wall time of the call [s].
        backend: ``'serial'``, ``'processes:N'``, ``'dask:<scheduler address>'``, or
            ``'cache'`` when every chunk came from the cache.
    """

    grid: SweepGrid
    table: Table
    chunks_total: int
    chunks_run: int
    chunks_cached: int
    elapsed: float
    backend: str

    def grid_values(self, column: str) -> NDArray[Any]:
        """A column reshaped to the grid, (nx, ny)."""
        return self.table[column].reshape(self.grid.shape)

    def columns(self) -> list[str]:
        """Column names in table order."""
        return list(self.table)


def _input_columns(grid: SweepGrid, cases: Sequence[ModelParams]) -> Table:
    nx, ny = grid.shape
    ix, iy = np.meshgrid(np.arange(nx), np.arange(ny), indexing='ij')
    table: Table = {'ix': ix.reshape(-1), 'iy': iy.reshape(-1)}
    requested = grid.requested()
    # f_R, k_W: the requested values on their axes (exact), else computed from the inputs.
    table['f_R'] = requested.get('f_R', np.asarray([reduced_frequency(p) for p in cases]))
    table['k_W'] = requested.get('k_W', np.asarray([stiffness_parameter(p) for p in cases]))
    keys = [k for k in (grid.x.key, grid.y.key) if k not in DIMENSIONLESS_KEYS]
    keys += [k for k in INPUT_KEYS if k not in keys]
    for key in keys:
        table[key] = np.asarray([p.get(key) for p in cases], dtype=float)
    table['wing_area'] = np.asarray([p.vehicle.wing_area for p in cases])
    table['wing_mass'] = np.asarray([p.vehicle.wing_mass for p in cases])
    return table


def plan_sweep(
    grid: SweepGrid,
    chunk_size: int | None = None,
    cycles: int | None = None,
    cases: Sequence[ModelParams] | None = None,
) -> tuple[list[list[int]], list[str]]:
    """The chunks :func:`run_sweep` forms, and their cache keys.

    Args:
        grid: The grid.
        chunk_size: Cases per chunk (default :func:`default_chunk_size`).
        cycles: Fixed cycle count, or None (part of the cache key).
        cases: ``grid.cases()`` if already built.

    Returns:
        ``(chunks, keys)``: flat case indices per chunk (y-major within each solver batch
        group) and the :func:`chunk_key` of each; a finished chunk is ``<key>.npz``.
    """
    if cases is None:
        cases = grid.cases()
    chunks = _sweep_chunks(grid, chunk_size, cases)
    keys = [chunk_key([cases[i] for i in c], cycles) for c in chunks]
    return chunks, keys


def _sweep_chunks(
    grid: SweepGrid, chunk_size: int | None, cases: Sequence[ModelParams]
) -> list[list[int]]:
    """The chunks of :func:`plan_sweep` without their keys (y-major within each batch group)."""
    size = chunk_size if chunk_size is not None else default_chunk_size(len(cases))
    nx, ny = grid.shape
    y_major = np.arange(grid.size).reshape(nx, ny).T.reshape(-1)
    return plan_chunks(cases, size, y_major.tolist())


def _backend_client(dask: object, workers: int) -> tuple[Any, list[Any]]:
    """Client for ``dask`` ('local', a scheduler address, or a Client) and what to close."""
    if not isinstance(dask, str):
        return dask, []
    from distributed import Client, LocalCluster  # lazily: only this code path needs Dask

    if dask == 'local':
        # One single-threaded process per worker (the solver is numpy-bound and holds the
        # GIL); no dashboard, so nothing listens beyond the scheduler on localhost.
        cluster = LocalCluster(
            n_workers=workers, threads_per_worker=1, processes=True, dashboard_address=None
        )
        client = Client(cluster)
        return client, [client, cluster]
    client = Client(dask)
    return client, [client]


def run_sweep(
    grid: SweepGrid,
    *,
    workers: int | None = None,
    chunk_size: int | None = None,
    cache_dir: str | Path | None = None,
    resume: bool = True,
    dask: object = None,
    cycles: int | None = None,
    progress: Callable[[int, int], None] | None = None,
) -> SweepResult:
    """Run every case of a grid to settled state, in chunks, in parallel.

    Args:
        grid: The grid.
        workers: Local worker processes (default ``os.cpu_count()``); 1 runs in this process.
            With ``dask='local'`` the number of Dask workers.
        chunk_size: Cases per chunk (default :func:`default_chunk_size`). Results depend
            neither on it nor on ``workers`` or ``dask`` (each case advances on its own).
        cache_dir: Folder for finished chunks (``<chunk_key>.npz``); None disables caching.
        resume: Load chunks already in ``cache_dir`` instead of recomputing them.
        dask: None (local processes), ``'local'`` (start a Dask LocalCluster), a scheduler
            address such as ``'tcp://host:8786'``, or an existing ``distributed.Client``.
            Workers must be able to import flapwing_sim. Results are identical to the local
            pool: each chunk is the same :func:`run_chunk` call.
        cycles: Run every case exactly this many cycles instead of to settled state.
        progress: Called as ``progress(cases_done, cases_total)`` after loading the cache and
            after each finished chunk.

    Returns:
        The table and run statistics.

    Raises:
        ParameterError: A case is invalid (e.g. a mapped GJ or f out of range).
    """
    start = time.perf_counter()
    cases = grid.cases()
    n_workers = max(1, workers if workers is not None else (os.cpu_count() or 1))
    cache = Path(cache_dir) if cache_dir is not None else None
    if cache is not None or dask is not None:
        chunks, keys = plan_sweep(grid, chunk_size, cycles, cases)
    else:
        # the keys only name cache files and Dask tasks (hashing every case costs ~0.1 s)
        chunks, keys = _sweep_chunks(grid, chunk_size, cases), []
    done: dict[int, Table] = {}
    if cache is not None and resume:
        for k, (members, key) in enumerate(zip(chunks, keys, strict=True)):
            path = cache / f'{key}.npz'
            if path.is_file():
                table = _load_chunk(path, len(members))
                if table is not None:
                    done[k] = table
    cached = len(done)
    total = len(cases)
    count = sum(len(chunks[k]) for k in done)
    if progress is not None:
        progress(count, total)

    def finish(k: int, table: Table) -> None:
        nonlocal count
        done[k] = table
        if cache is not None:
            _save_chunk(cache / f'{keys[k]}.npz', table)
        count += len(chunks[k])
        if progress is not None:
            progress(count, total)

    pending = [k for k in range(len(chunks)) if k not in done]
    payloads = {k: [cases[i] for i in chunks[k]] for k in pending}
    if not pending:
        backend = 'cache'
    elif dask is not None:
        backend = _run_dask(dask, n_workers, pending, payloads, keys, cycles, finish)
    elif n_workers > 1 and len(pending) > 1:
        jobs = {k: (payloads[k], cycles) for k in pending}
        backend = run_in_processes(run_chunk, jobs, min(n_workers, len(pending)), finish)
    else:
        backend = 'serial'
        for k in pending:
            finish(k, run_chunk(payloads[k], cycles))

    table = _input_columns(grid, cases)
    order = np.concatenate([np.asarray(c, dtype=np.intp) for c in chunks])
    for name in (*METRIC_COLUMNS, *RUN_COLUMNS):
        merged = np.concatenate([done[k][name] for k in range(len(chunks))])
        column = np.empty_like(merged)
        column[order] = merged
        table[name] = column
    return SweepResult(
        grid=grid,
        table=table,
        chunks_total=len(chunks),
        chunks_run=len(chunks) - cached,
        chunks_cached=cached,
        elapsed=time.perf_counter() - start,
        backend=backend,
    )


def _run_dask(
    dask: object,
    workers: int,
    pending: list[int],
    payloads: Mapping[int, list[ModelParams]],
    keys: Sequence[str],
    cycles: int | None,
    finish: Callable[[int, Table], None],
) -> str:
    """Run pending chunks with ``client.map`` and feed them to ``finish`` as they complete."""
    client, owned = _backend_client(dask, workers)
    try:
        from distributed import as_completed

        address = getattr(getattr(client, 'scheduler', None), 'address', None) or str(dask)
        futures = client.map(
            run_chunk,
            [payloads[k] for k in pending],
            [cycles] * len(pending),
            key=[f'flapwing-sweep-{keys[k]}' for k in pending],
        )
        index = {f.key: k for f, k in zip(futures, pending, strict=True)}
        for fut in as_completed(futures):
            finish(index[fut.key], fut.result())
            fut.release()
        return f'dask:{address}'
    finally:
        for item in owned:
            item.close()
