"""Parameter sweeps: a sweep file -> validated points -> lockstep batches -> one HDF5 file with a result table.

Sweep file (YAML, unknown keys rejected)::

    base: ../two_link.yaml                 # experiment config, relative to this file (or absolute)
    axes:                                  # dotted paths, as `ilcrun run --set` takes them
      controller.feedback.scale: {start: -0.9, stop: -0.1, num: 5}          # linear (default) or scale: log
      controller.epsilon: [0.5, 0.9]
    mode: grid                             # grid (full product, first axis slowest) or zip
    store: summary                         # summary | last | all
    tol: 0.002                             # RMS tolerance [rad] for iterations_to_tol

Every point is built (config validated, :class:`~ilcrun.experiment.experiment.Experiment` constructed) before
any simulation starts; a bad axis value is reported as ``FILE: axes.<path> = VALUE: what is allowed``.

Points are simulated by :func:`~ilcrun.sweep.work.run_chunk` (one lockstep batch of :mod:`ilcrun.experiment.batch` per
chunk), locally
or on Dask workers (:mod:`ilcrun.sweep.executors`); every finished point, and the latest finished trial of every
unfinished point, is a durable piece of the sweep's run folder as soon as it is done
(:class:`ilcrun.sweep.resume.SweepWriter`, :mod:`ilcrun.results.durable`), so an interrupted sweep keeps every
finished trial and ``--resume`` completes it.

The package: :mod:`.spec` (the sweep file and its points), :mod:`.work` (chunks and running one; the lockstep
batches of points are :mod:`ilcrun.experiment.batch`), :mod:`.executors` (where chunks run), :mod:`.run` (the whole
sweep), :mod:`.resume` (what a resume may take over; the sweep's writer). The sweep's result file is written and
read by :mod:`ilcrun.results` (the table: :func:`ilcrun.results.sweep_readers.read_table`).
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from ilcrun.sweep.executors import DaskExecutor, Executor, LocalExecutor
    from ilcrun.sweep.resume import SweepWriter
    from ilcrun.sweep.run import default_chunk_size, run_sweep
    from ilcrun.sweep.spec import Point, Sweep, SweepSpec, load_sweep_spec, params_key
    from ilcrun.sweep.work import Chunk, make_chunks, point_summary, run_chunk

# The names are imported when first used (PEP 562): ``ilcrun sweep`` validates a sweep file through :mod:`.spec`
# alone, before the numerical stack (executors, lockstep batches, writers) is imported.
_HOME = {"DaskExecutor": "executors", "Executor": "executors", "LocalExecutor": "executors", "SweepWriter": "resume",
         "default_chunk_size": "run", "run_sweep": "run", "Point": "spec", "Sweep": "spec", "SweepSpec": "spec",
         "load_sweep_spec": "spec", "params_key": "spec", "Chunk": "work", "make_chunks": "work",
         "point_summary": "work", "run_chunk": "work"}


def __getattr__(name: str) -> Any:
    if name not in _HOME:
        raise AttributeError(f"module 'ilcrun.sweep' has no attribute {name!r}")
    import importlib

    value = getattr(importlib.import_module(f"ilcrun.sweep.{_HOME[name]}"), name)
    globals()[name] = value
    return value


__all__ = ["Chunk", "DaskExecutor", "Executor", "LocalExecutor", "Point", "Sweep", "SweepSpec", "SweepWriter",
           "default_chunk_size", "load_sweep_spec", "make_chunks", "params_key", "point_summary", "run_chunk",
           "run_sweep"]
