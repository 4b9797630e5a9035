"""Splitting an experiment into batched chunks and running them on any Executor.

This module owns the distribution of work: a run is one or more *cells* (a scheme,
optionally with a conventional weight from a sweep); each cell's episodes are cut
into chunks, each chunk is one batched ``run_episodes`` call, and chunks go to a
``concurrent.futures.Executor``: a local ``ProcessPoolExecutor`` by default, or any
other with the same interface, e.g. a Dask cluster's
``distributed.Client(...).get_executor()``. Tasks are plain picklable data.
"""

from __future__ import annotations

import math
import os
from collections.abc import Callable, Sequence
from concurrent.futures import Executor, Future, ProcessPoolExecutor, as_completed
from dataclasses import dataclass

from swarmctl.experiment.episodes import run_episodes
from swarmctl.experiment.metrics import EpisodeResult, summarize
from swarmctl.experiment.results import CellResult, ExperimentResult
from swarmctl.experiment.spec import ExperimentSpec
from swarmctl.flocking import Scheme
from swarmctl.trace import Trace

__all__ = ["GUARD_CHUNK", "Cell", "ChunkTask", "run_chunk", "run_experiment"]


@dataclass(frozen=True)
class Cell:
    """One configuration to run every episode under."""

    scheme: Scheme
    weight: float | None = None  # conventional separation = avoidance weight (sweep), or None

    @property
    def label(self) -> str:
        return self.scheme if self.weight is None else f"{self.scheme} w={self.weight:g}"


@dataclass(frozen=True)
class ChunkTask:
    """A batch of episodes of one cell: what a worker receives."""

    spec: ExperimentSpec
    cell: Cell
    episodes: tuple[int, ...]
    trace_episode: int | None = None


def run_chunk(task: ChunkTask) -> tuple[Cell, list[EpisodeResult], Trace | None]:
    """Worker entry point (module level, so process and Dask executors can pickle it)."""
    spec = task.spec
    if task.cell.weight is not None:
        spec = spec.with_conventional_weight(task.cell.weight)
    results, trace = run_episodes(spec, task.cell.scheme, task.episodes, task.trace_episode)
    return task.cell, results, trace


# Default chunk size when the separation guard is on, whatever the worker count. The
# guard's edge search radius is computed over its whole batch, so round-off in a guarded
# episode can depend on which episodes share its chunk: a fixed chunking keeps every
# run (and --rerun, on any machine) bit-for-bit reproducible.
GUARD_CHUNK = 32


def _chunks(
    episodes: int, workers: int, cells: int, chunk_size: int | None, guarded: bool = False
) -> list[range]:
    if chunk_size is None and guarded:
        chunk_size = GUARD_CHUNK
    if chunk_size is None:
        # Big batches amortise the per-call cost of the law; enough chunks to keep
        # every worker busy while the last, slowest episodes finish.
        total = episodes * cells
        per_worker = max(1, math.ceil(total / max(1, workers * 2)))
        chunk_size = max(8, min(episodes, per_worker))
    return [range(s, min(s + chunk_size, episodes)) for s in range(0, episodes, chunk_size)]


def run_experiment(
    spec: ExperimentSpec,
    cells: Sequence[Cell],
    *,
    workers: int | None = None,
    executor: Executor | None = None,
    chunk_size: int | None = None,
    trace_episode: int | None = None,
    progress: Callable[[Cell, int], None] | None = None,
) -> ExperimentResult:
    """Run ``spec.episodes`` episodes (seed ``spec.seed``) for every cell.

    ``workers`` = processes of the default pool (None = CPU count; 1 = run in this
    process, no pool). ``executor`` overrides the pool (the caller owns it).
    ``chunk_size`` None = automatic (``GUARD_CHUNK`` with the guard on).
    ``progress(cell, finished)`` is called as chunks complete. Paired: every cell
    runs the same episode indices, hence the same starts and layouts.
    """
    n_workers = workers if workers is not None else (os.cpu_count() or 1)
    tasks = [
        ChunkTask(spec, cell, tuple(r), trace_episode if trace_episode in r else None)
        for cell in cells
        for r in _chunks(spec.episodes, n_workers, len(cells), chunk_size, spec.guard.enabled)
    ]
    gathered: dict[Cell, list[EpisodeResult]] = {c: [] for c in cells}
    traces: dict[str, Trace] = {}

    def take(cell: Cell, results: list[EpisodeResult], trace: Trace | None) -> None:
        gathered[cell].extend(results)
        if trace is not None:
            traces[cell.label] = trace
        if progress is not None:
            progress(cell, len(results))

    if executor is None and n_workers <= 1:
        for task in tasks:
            take(*run_chunk(task))
    else:
        own = executor is None
        pool: Executor = executor if executor is not None else ProcessPoolExecutor(n_workers)
        try:
            futures: list[Future[tuple[Cell, list[EpisodeResult], Trace | None]]] = [
                pool.submit(run_chunk, t) for t in tasks
            ]
            for fut in as_completed(futures):
                take(*fut.result())
        finally:
            if own:
                pool.shutdown(wait=True, cancel_futures=True)

    exclude = spec.procedure.capped_episodes == "exclude"
    cell_results = [
        CellResult(
            scheme=c.scheme,
            weight=c.weight,
            episodes=sorted(gathered[c], key=lambda r: r.index),
            summary=summarize(gathered[c], exclude),
        )
        for c in cells
    ]
    return ExperimentResult(spec=spec, cells=cell_results, traces=traces)
