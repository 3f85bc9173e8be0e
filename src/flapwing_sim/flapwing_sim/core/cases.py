"""Settled cycles of many cases in parallel: the one chunking policy and process-pool runner.

Everything that runs many model cases to settled state in worker processes (the design-space
sweep, :mod:`flapwing_sim.core.sweep`; the stiffness schedule, :mod:`flapwing_sim.core.schedule`)
forms its chunks with :func:`plan_chunks` and :func:`default_chunk_size` and runs them with
:func:`run_in_processes`; :func:`settled_cases` is the whole path for a list of cases. Each chunk
is one :func:`~flapwing_sim.core.simulation.run_batch` call. A case's result does not depend on
the chunk it travels in (the compiled kernel advances every case on its own), so the results are
bit for bit those of one ``run_batch`` over all cases, whatever the workers and chunks.
"""

from __future__ import annotations

import concurrent.futures
import math
from collections.abc import Callable, Iterable, Mapping, Sequence
from typing import Any, TypeVar

import numpy as np
from numpy.typing import ArrayLike

from flapwing_sim.core.params import ModelParams
from flapwing_sim.core.simulation import CaseResult, run_batch
from flapwing_sim.core.solver import steps_per_cycle
from flapwing_sim.errors import ParameterError

__all__ = [
    'batch_key',
    'default_chunk_size',
    'plan_chunks',
    'run_in_processes',
    'settled_cases',
]

R = TypeVar('R')


def batch_key(p: ModelParams) -> tuple[object, ...]:
    """Cases with equal keys advance in one batch of the solver (see run_batch grouping)."""
    v, n = p.vehicle, p.numerics
    return (
        v.half_span,
        v.root_chord,
        v.tip_chord_effective,
        v.planform,
        n.span_nodes,
        n.span_scheme,
        steps_per_cycle(p),
        n.max_cycles,
        n.min_cycles,
        n.settle_tolerance,
        n.settle_cycles,
    )


def plan_chunks(
    cases: Sequence[ModelParams], chunk_size: int, order: Iterable[int] | None = None
) -> list[list[int]]:
    """Split case indices into chunks whose cases share one solver batch where possible.

    Cases are grouped by their batch key (geometry, resolution, steps per cycle, run control),
    keeping ``order`` within each group, then cut into consecutive, nearly equal pieces of at
    most ``chunk_size``; a piece never spans two keys, so each chunk is one vectorised batch.

    Args:
        cases: All cases.
        chunk_size: Maximum cases per chunk, >= 1.
        order: Case indices in the preferred order (default 0, 1, ...). :func:`run_sweep`
            passes the y-major order (see :func:`default_chunk_size`).

    Returns:
        Lists of case indices (deterministic for given cases, chunk size and order).
    """
    if chunk_size < 1:
        msg = f'chunk_size = {chunk_size} is invalid: expected >= 1'
        raise ParameterError(msg)
    by_key: dict[tuple[object, ...], list[int]] = {}
    for i in range(len(cases)) if order is None else order:
        by_key.setdefault(batch_key(cases[i]), []).append(int(i))
    chunks: list[list[int]] = []
    for members in by_key.values():
        # Equal pieces rather than full chunks plus a small remainder.
        pieces = math.ceil(len(members) / chunk_size)
        size = math.ceil(len(members) / pieces)
        chunks.extend(members[k : k + size] for k in range(0, len(members), size))
    return chunks


def default_chunk_size(cases: int) -> int:
    """Default cases per chunk: an eighth of the cases, 32..128.

    Results do not depend on the chunking (the compiled kernel advances every case on its
    own), so the size is for progress reports and load balance; it depends on the number of
    cases only, so every way of running the same cases forms the same chunks and cache keys.
    Below ~32 cases a batch's fixed cost per cycle dominates. Sizes 32-128 were measured on the
    default 41 x 41 sweep with 2 workers (benchmarks/README.md, "sweep chunk size").
    """
    return int(min(128, max(32, math.ceil(cases / 8))))


def run_in_processes(
    fn: Callable[..., R],
    jobs: Mapping[int, tuple[Any, ...]],
    workers: int,
    finish: Callable[[int, R], None],
) -> str:
    """Run ``fn(*jobs[k])`` for every job in a local process pool, feeding ``finish`` as they end.

    Args:
        fn: A module-level (picklable) function.
        jobs: Arguments per job id.
        workers: Worker processes, >= 1.
        finish: Called as ``finish(job id, result)`` in this process, in completion order.

    Returns:
        ``'processes:N'`` (the backend's name in run statistics).
    """
    pool = concurrent.futures.ProcessPoolExecutor(workers)
    try:
        futures = {pool.submit(fn, *args): k for k, args in jobs.items()}
        for fut in concurrent.futures.as_completed(futures):
            finish(futures[fut], fut.result())
    except BaseException:
        # Interrupted (Ctrl-C) or a failed job: do not wait for queued jobs (a sweep's finished
        # chunks are already in its cache, so a rerun resumes from there).
        pool.shutdown(wait=False, cancel_futures=True)
        raise
    pool.shutdown()
    return f'processes:{workers}'


def _run_chunk(cases: list[ModelParams]) -> list[CaseResult]:
    return run_batch(cases)


def settled_cases(
    cases: Sequence[ModelParams],
    *,
    workers: int = 1,
    order: ArrayLike | None = None,
    progress: Callable[[int, int], None] | None = None,
) -> list[CaseResult]:
    """Run every case to settled state (or ``numerics.max_cycles``); results in input order.

    Args:
        cases: The cases.
        workers: Processes; > 1 runs chunks (:func:`plan_chunks`, :func:`default_chunk_size`)
            in a local pool when there are at least two chunks; 1 runs one ``run_batch`` here.
        order: Preferred case order for chunking (cases that settle alike travel together and
            the long-settling ones do not leave a core idle at the end); default input order.
        progress: Called as ``progress(cases_done, cases_total)`` (after each batch in this
            process, after each chunk in a pool).

    Returns:
        One :class:`~flapwing_sim.core.simulation.CaseResult` per case.
    """
    total = len(cases)
    chunks: list[list[int]] = []
    if workers > 1 and total > 1:
        index = None if order is None else np.asarray(order, dtype=np.intp).tolist()
        chunks = plan_chunks(cases, default_chunk_size(total), index)
    if len(chunks) < 2:
        return run_batch(list(cases), progress=progress)
    results: list[CaseResult | None] = [None] * total
    count = 0

    def finish(k: int, chunk_results: list[CaseResult]) -> None:
        nonlocal count
        for i, r in zip(chunks[k], chunk_results, strict=True):
            results[i] = r
        count += len(chunks[k])
        if progress is not None:
            progress(count, total)

    jobs = {k: ([cases[i] for i in members],) for k, members in enumerate(chunks)}
    run_in_processes(_run_chunk, jobs, min(workers, len(chunks)), finish)
    return [r for r in results if r is not None]
