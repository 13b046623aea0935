"""One experiment recorded into one result file: the sequence shared by ``ilcrun run`` and ``ilcrun rerun``.

    write the header (config, model, law) -> run the trials, each written as it finishes -> analyse the final
    equilibrium and certify the learning -> write the analysis -> place the finished file

Data flow one way: the experiment is built before, the writer is opened before (it decides where the file goes and
what may be replaced); this module only drives them in order.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable

from ilcrun.experiment.experiment import Experiment
from ilcrun.experiment.trials import ExperimentResult
from ilcrun.loop.rollout import Rollout


@dataclass
class Recorded:
    """What :func:`record` produced: the trials, their analysis and the placed file."""

    result: ExperimentResult
    analysis: Any
    path: Path


def record(exp: Experiment, writer: Any, on_rollout: Callable[[str, int | None, Rollout], None] | None = None,
           start: list[Rollout] | None = None, on_analysis: Callable[[], None] | None = None,
           root_attrs: dict[str, str] | None = None) -> Recorded:
    """Run ``exp`` into ``writer`` (a :class:`~ilcrun.results.run_writer.ResultWriter`, already open for its path).

    ``on_rollout(kind, j, rollout)`` after each trial has been written; ``start``: the finished trials of an
    interrupted run to continue from (``--resume``); ``on_analysis()`` when the trials are done and the analysis
    starts; ``root_attrs``: extra attributes of the file's root (``rerun_of``).
    Errors propagate with the writer closed: what was written stays where the writer put it."""
    from ilcrun.analysis.run import analyze_run
    from ilcrun.rules.base import saturation

    with writer:
        for key, value in (root_attrs or {}).items():
            writer.f.attrs[key] = value
        writer.write_header(exp.problem, exp.provenance, exp.diagnosis())

        def _on(kind: str, j: int | None, ro: Rollout) -> None:
            writer.on_rollout(kind, j, ro)
            if on_rollout is not None:
                on_rollout(kind, j, ro)

        result = exp.run(_on, start=start)
        if on_analysis is not None:
            on_analysis()
        analysis = analyze_run(exp.problem, result, exp.rule)
        writer.write_analysis(analysis)
        path = writer.finish(result, saturation)
    return Recorded(result, analysis, Path(path))
