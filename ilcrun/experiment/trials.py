"""The ILC trial loop: one loop for every experiment, run alone or in lockstep with others.

Iteration j = 0 .. J-1 applies ``u_j = w_j + u_fb`` from ``x_j(0) = x0``; ``w_0 = u0``; after trial j
``w_{j+1}`` is the learning rule's update (law (4): ``w_{j+1} = u_j + Lff_j e_j``). The evaluation rollout, when
configured, applies ``w_J`` or replays ``w_{J-1}`` under the evaluation disturbances. The trials of all experiments
run through one :class:`ilcrun.loop.closed_loop.ClosedLoop`, one lane per experiment.

A trial that leaves the safety envelope (``safety:``, :class:`ilcrun.loop.checks.Envelope`) ends its experiment
there, as a divergence does: the trial is kept (stopped at the violation), no further trial runs, and the result has
``status = "unsafe"``, ``violation`` (the first :class:`ilcrun.loop.checks.Violation`) and a one-line ``message``
(e.g. "trial 2 left the safety envelope: joint shoulder at t = 0.820 s, q = 6.29 rad > q_max = 6.28 rad", the
spinning target of tests/test_safety.py).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Callable, Protocol, Sequence

import numpy as np

from ilcrun.errors import RelativeDegreeError
from ilcrun.loop.checks import Violation, check_trial_decoupling, displacement_samples
from ilcrun.loop.closed_loop import ClosedLoop
from ilcrun.loop.problem import ILCProblem
from ilcrun.loop.rollout import Rollout

#: the status of a run stopped by the safety envelope (a verdict: ``ilcrun run`` exits 1 with its message)
STATUS_UNSAFE = "unsafe"


class ExperimentLike(Protocol):
    """What the trial loop needs of an experiment (:class:`ilcrun.experiment.experiment.Experiment`): its problem,
    its initial feedforward and its learning update."""

    problem: ILCProblem

    def initial_feedforward(self) -> np.ndarray: ...

    def next_feedforward(self, ro: Rollout, j: int) -> np.ndarray: ...

    @property
    def extra_rollouts(self) -> int: ...


@dataclass
class ExperimentResult:
    iterations: list[Rollout] = field(default_factory=list)
    evaluation: Rollout | None = None
    status: str = "complete"           # complete | diverged | unsafe (left the safety envelope) | incomplete
    message: str = ""
    extra_rollouts: list[int] = field(default_factory=list)  # per learning iteration: extra rollouts of its update
    u_lim: np.ndarray | None = None    # robot.effort_limits per input (None: no limits)
    violation: Violation | None = None  # where the first trial that left the safety envelope left it (None: none did)

    @property
    def rms(self) -> np.ndarray:
        return np.array([r.rms for r in self.iterations])


@dataclass
class TrialState:
    """One experiment's progress through its trials (the ILC trial loop)."""

    exp: ExperimentLike
    result: ExperimentResult
    w: np.ndarray
    w_last: np.ndarray
    j: int = 0
    phase: str = "iteration"        # iteration | evaluation | done
    wall: float = 0.0


def learns_after(exp: ExperimentLike, j: int) -> bool:
    """Whether the update after learning trial j is computed: before every further learning trial, and after the
    last one when the evaluation rollout applies it (``evaluation_feedforward: last_update``); an update nobody
    applies is not computed (a model_free update costs two extra rollouts)."""
    pb = exp.problem
    return j + 1 < pb.iterations or (pb.evaluation and pb.evaluation_feedforward == "last_update")


def run_trials(exps: Sequence[ExperimentLike], threads: int = 1, on_rollout: Callable | None = None,
               on_done: Callable | None = None, on_round: Callable | None = None, catch: bool = False,
               start: Sequence | None = None) -> list:
    """The ILC trial loop (law (4)) for one or more experiments in lockstep.

    Iteration j = 0 .. J-1 applies ``u_j = w_j + u_fb`` from ``x_j(0) = x0``; ``w_0 = u0``; after trial j
    ``w_{j+1} = u_j + Lff_j e_j`` (:meth:`MixedILCLaw.next_feedforward`); the evaluation rollout, when configured,
    applies ``w_J`` (``evaluation_feedforward: last_update``, the newest learned input) or replays ``w_{J-1}``
    (``last_trial``) with the evaluation disturbances. ``on_rollout(i, kind, j, rollout)`` after each rollout,
    ``on_done(i, result, wall_s)`` when experiment i has finished, ``on_round(active, finished)`` after each round.
    With ``catch`` a failed decoupling check ends that experiment with ``status = "error"``; without, it raises.
    ``start[i]`` (resume): the finished, non-diverged learning trials 0 .. k-1 of experiment i from an interrupted
    run; the loop continues with trial k from ``w_k = next_feedforward`` of trial k-1 (its ``u_ff`` is ``w_{k-1}``
    exactly), so the result equals an uninterrupted run. Only the last one needs to be a full rollout.
    """
    loop = ClosedLoop([e.problem.lane() for e in exps], threads)
    states = []
    for i, e in enumerate(exps):
        done = list(start[i]) if start is not None and start[i] else []
        extra = int(e.extra_rollouts)
        lim = e.problem.u_lim
        if done:
            last = done[-1]
            # the updates after trials 0 .. k-2 ran their extra rollouts (deterministic: counted, not re-run)
            res = ExperimentResult(iterations=done, extra_rollouts=[extra] * (len(done) - 1), u_lim=lim)
            w = last.u_ff
            if learns_after(e, len(done) - 1):
                w = e.next_feedforward(last, len(done) - 1)
                res.extra_rollouts.append(extra)
            states.append(TrialState(e, res, w, last.u_ff, j=len(done)))
        else:
            w0 = e.initial_feedforward()
            states.append(TrialState(e, ExperimentResult(u_lim=lim), w0, w0))
    results = [s.result for s in states]

    def finish(i):
        states[i].phase = "done"
        if on_done:
            on_done(i, states[i].result, states[i].wall)

    for i, s in enumerate(states):
        if s.j >= s.exp.problem.iterations:
            if s.exp.problem.evaluation:
                s.phase = "evaluation"
            else:
                finish(i)
    while True:
        active = [i for i, s in enumerate(states) if s.phase != "done"]
        if not active:
            break
        t0 = time.perf_counter()
        ws, dists, noises, wheres = [], [], [], []
        for i in active:
            s = states[i]
            j = s.j if s.phase == "iteration" else None
            ws.append(s.w if j is not None or s.exp.problem.evaluation_feedforward == "last_update" else s.w_last)
            dists.append(s.exp.problem.disturbances_for(j))
            noises.append(s.exp.problem.noise_for(j))
            wheres.append(f"iteration {j}" if j is not None else "evaluation rollout")
        sub = loop if len(active) == len(exps) else ClosedLoop([loop.lanes[i] for i in active], threads)
        ros = sub.trial(ws, dists, noises)
        dists_by_i = dict(zip(active, dists))
        share = (time.perf_counter() - t0) / len(active)
        finished = []
        for i, ro, where in zip(active, ros, wheres):
            s = states[i]
            s.wall += share
            dv = s.exp.problem.bounds
            try:
                check_trial_decoupling(ro, s.exp.problem.law, dv.d_min, dv.d_cond_max, where,
                                       displacement_samples(dists_by_i[i]))
            except RelativeDegreeError as exc:
                if not catch:
                    raise
                s.result.status, s.result.message = "error", str(exc)
                finished.append(i)
                continue
            if s.phase == "iteration":
                s.result.iterations.append(ro)
                if on_rollout:
                    on_rollout(i, "iteration", s.j, ro)
                if ro.violation is not None:  # the safety envelope: the run stops here, a verdict
                    s.result.status, s.result.violation = STATUS_UNSAFE, ro.violation
                    s.result.message = f"trial {s.j} {ro.violation.line()}"
                    finished.append(i)
                    continue
                if ro.diverged:
                    s.result.status = "diverged"
                    s.result.message = f"diverged in iteration {s.j} at t = {ro.diverged_at:.3f} s ({ro.reason})"
                    finished.append(i)
                    continue
                s.w_last = s.w
                if learns_after(s.exp, s.j):
                    s.w = s.exp.next_feedforward(ro, s.j)
                    s.result.extra_rollouts.append(int(s.exp.extra_rollouts))
                s.j += 1
                if s.j >= s.exp.problem.iterations:
                    if s.exp.problem.evaluation:
                        s.phase = "evaluation"
                    else:
                        finished.append(i)
            else:
                s.result.evaluation = ro
                if on_rollout:
                    on_rollout(i, "evaluation", None, ro)
                if ro.violation is not None:
                    s.result.status, s.result.violation = STATUS_UNSAFE, ro.violation
                    s.result.message = f"the evaluation rollout {ro.violation.line()}"
                elif ro.diverged:
                    s.result.status = "diverged"
                    s.result.message = f"evaluation rollout diverged at t = {ro.diverged_at:.3f} s ({ro.reason})"
                finished.append(i)
        for i in finished:
            finish(i)
        if on_round:
            on_round(active, finished)
    return results
