"""A sweep from start to finish: the points not yet in the writer's file, cut into chunks, run by an executor, written
as they finish."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Callable

from ilcrun.results.sweep_writer import SweepWriter
from ilcrun.sweep.executors import Executor
from ilcrun.sweep.spec import Sweep
from ilcrun.sweep.work import make_chunks

# --------------------------------------------------------------------------- orchestration


def default_chunk_size(n_points: int, workers: int) -> int:
    """One chunk per worker (the widest batches amortise the per-step Python best), at most 64 points each."""
    return max(1, min(64, math.ceil(n_points / max(1, workers))))


def run_sweep(
    sweep: Sweep,
    writer: SweepWriter,
    executor: Executor,
    chunk_size: int | None = None,
    threads: int = 1,
    on_point: Callable[[dict], None] | None = None,
    on_progress: Callable[[float], None] | None = None,
) -> Path:
    """Simulate every point not yet in the writer's file and write them as they finish."""
    todo = [pt for pt in sweep.points if pt.key not in writer.done]
    workers = executor.workers_for(sum(pt.work for pt in todo))
    size = chunk_size or default_chunk_size(len(todo), workers)
    shares_disk = executor.shares_disk  # local workers write their pieces into the run folder
    chunks = make_chunks(sweep, todo, size, threads, journal_dir=str(writer.folder) if shares_disk else None,
                         starts=writer.starts_for(todo))
    for rec in executor.run(chunks, on_progress):
        writer.add(rec)
        if on_point:
            on_point(rec)
    return writer.finish()
