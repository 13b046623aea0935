"""The result files' one owner: names, writers and readers of run and sweep files (HDF5, schema version 3).

* :mod:`~ilcrun.results.names`: the names of groups, datasets, attributes and dimensions, with units and
  descriptions;
* :mod:`~ilcrun.results.run_writer`: :class:`ResultWriter` (one run, crash-consistent through the run folder),
  :func:`write_rollout_group` (one rollout into any group), :func:`write_summary`;
* :mod:`~ilcrun.results.sweep_writer`: :class:`SweepWriter`;
* :mod:`~ilcrun.results.describe`: units, descriptions and dimension scales of an assembled file;
* :mod:`~ilcrun.results.rollout`: :class:`RolloutData`, one stored rollout as plain data;
* :mod:`~ilcrun.results.readers`: the one place that opens a result file for reading; :class:`RunFile` (schemas 1-3);
* :mod:`~ilcrun.results.sweep_readers`: :class:`SweepFile` (schemas 1-3), :func:`rank_points`, the one ranking of
  sweep points, and the reads of a sweep's pieces a resume needs;
* :mod:`~ilcrun.results.tables`: :func:`trial_dataset` (xarray) and :func:`sweep_table` (pandas), optional extra
  ``ilcrun[xarray]``.

The atomic pieces and the no-clobber placement are :mod:`ilcrun.results.durable`'s
(:func:`ilcrun.results.durable.atomic_h5`).
"""

from __future__ import annotations

from ilcrun.results.durable import atomic_h5
from ilcrun.results.readers import RolloutData, RunFile, open_result
from ilcrun.results.run_writer import ResultWriter, write_rollout_group, write_summary
from ilcrun.results.sweep_readers import SweepFile, best_points, rank_points
from ilcrun.results.tables import sweep_table, trial_dataset

__all__ = ["ResultWriter", "RolloutData", "RunFile", "SweepFile", "atomic_h5", "best_points", "open_result",
           "rank_points", "sweep_table", "trial_dataset", "write_rollout_group", "write_summary"]
