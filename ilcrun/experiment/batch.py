"""Sweeps in lockstep: many experiments that share robot, horizon and step, simulated as lanes of one
:class:`ilcrun.loop.closed_loop.ClosedLoop`.

Each point is an :class:`ilcrun.experiment.experiment.Experiment` (built from its own validated config, so every law
option,
disturbance and divergence bound comes from one place). Points with equal :func:`batch_key` advance through their
trials together (:func:`ilcrun.experiment.trials.run_trials`, the trial loop a single run uses): in every round each
active point simulates its next rollout, and within a rollout every RK4 stage is one batched Pinocchio call for all
points (:func:`pinocchio.abaInParallel`, one column per point, when they share one Pinocchio model). A point whose
state leaves the divergence bounds drops out of the batch at that step; a point whose decoupling matrix becomes
singular stops with status ``error``; the others go on. Model error, measurement noise, impulse and torque
disturbances and frame outputs are lanes like any other (points with a model error get their own plant model and
are grouped by it).
"""

from __future__ import annotations

from typing import Callable, Sequence

from ilcrun.experiment.experiment import Experiment
from ilcrun.experiment.trials import ExperimentResult, run_trials
from ilcrun.model.arm import dynamics_key


def batch_key(exp: Experiment) -> tuple:
    """Points with equal keys can share one batch (same Pinocchio models, horizon, step, sizes, output kind)."""
    return (dynamics_key(exp.ctrl), dynamics_key(exp.plant), exp.plant is exp.ctrl, exp.N, float(exp.dt), exp.r,
            exp.output.p, bool(exp.output.linear))


def group_points(exps: Sequence[Experiment]) -> list[list[int]]:
    """Indices of ``exps`` grouped by :func:`batch_key`, in first-seen order."""
    groups: dict[tuple, list[int]] = {}
    for i, e in enumerate(exps):
        groups.setdefault(batch_key(e), []).append(i)
    return list(groups.values())


def run_batch(exps: Sequence[Experiment], threads: int = 1,
              on_done: Callable[[int, ExperimentResult, float], None] | None = None,
              on_round: Callable[[list[int], list[int]], None] | None = None,
              on_rollout: Callable | None = None, start: Sequence | None = None) -> list[ExperimentResult]:
    """Run every experiment's iterations and evaluation as :meth:`Experiment.run` would, in lockstep batches.

    ``on_done(i, result, wall_s)`` is called as soon as point i has finished (``wall_s`` is its share of
    the batch's wall time: each rollout round's time split evenly over the points in it);
    ``on_round(active, finished)`` after each rollout round (indices into ``exps``). A point whose decoupling check
    fails gets ``status = "error"`` and the message of the :class:`RelativeDegreeError`. ``on_rollout(i, kind, j,
    rollout)`` after each rollout, ``start[i]``: the finished trials point i continues from (see ``run_trials``).
    """
    results: list[ExperimentResult | None] = [None] * len(exps)
    for group in group_points(exps):
        sub = [exps[i] for i in group]
        done = (lambda g: (lambda i, res, wall: on_done(g[i], res, wall)))(group) if on_done else None
        rnd = (lambda g: (lambda a, f: on_round([g[i] for i in a], [g[i] for i in f])))(group) if on_round else None
        ro_cb = (lambda g: (lambda i, kind, j, ro: on_rollout(g[i], kind, j, ro)))(group) if on_rollout else None
        st = [start[i] for i in group] if start is not None else None
        for i, res in zip(group, run_trials(sub, threads, on_done=done, on_round=rnd, catch=True, on_rollout=ro_cb,
                                            start=st)):
            results[i] = res
    return results  # type: ignore[return-value]
