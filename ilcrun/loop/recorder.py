"""The record of one trial of P lanes, shared by both backends of the core.

A backend fills, for every lane i and sample k that the lane reaches, the state ``X[k, i] = x_k`` (q, q'), the
plant's acceleration ``A[k, i] = q''_k``, the input ``U[k, i] = u_k`` (what the plant receives, after saturation),
the controller-model decoupling matrix ``D[k, i]``, the measured output ``Y[k, i] = [y, y', y'']`` (frame outputs
only: a linear output's y is ``C q`` and is formed afterwards) and the plant's ``D_plant`` (model error only).
Samples a lane does not reach stay NaN; :meth:`TrialRecord.stop` notes when and why a lane left the divergence
bounds or the safety envelope (then with the :class:`ilcrun.loop.checks.Violation`).
:meth:`ilcrun.loop.closed_loop.ClosedLoop.trial` turns the record into one :class:`ilcrun.loop.rollout.Rollout` per
lane.
"""

from __future__ import annotations

from typing import Protocol

import numpy as np


class TrialRecord:
    """The arrays (N, P, ...) one trial of P lanes fills, and each lane's divergence time and reason."""

    def __init__(self, N: int, P: int, n: int, m: int, p: int, r: int, linear: bool, plant_D: bool):
        nan = np.nan
        self.X = np.full((N, P, 2 * n), nan)
        self.A = np.full((N, P, n), nan)
        self.U = np.full((N, P, m), nan)
        self.D = np.full((N, P, m, m), nan)
        self.Y = None if linear else np.full((N, P, p, r + 1), nan)  # linear: y from q, q', q'' afterwards
        self.Dp = np.full((N, P, m, m), nan) if plant_D else None
        self.div_at: list[float | None] = [None] * P
        self.reasons: list[str] = [""] * P
        self.violations: list = [None] * P

    def stop(self, i: int, t: float, reason: str, violation=None) -> None:
        """Lane i left the divergence bounds, or the safety envelope (``violation``), at time t (its samples from
        there on stay NaN)."""
        self.div_at[i] = float(t)
        self.reasons[i] = reason
        self.violations[i] = violation


class TrialBackend(Protocol):
    """What a backend of the core implements for a trial: fill the core's :class:`TrialRecord` for every lane of its
    closed loop (``Wall`` (N, P, m) the feedforward, ``c_all`` (N, P, m) the reference terms of the feedback error,
    ``tau_all`` (N, P, n) external torques or None, ``jumps`` ``{k: [(lane, Disturbance)]}`` the displacements and
    impulses at the start of sample k, ``t`` the grid). The Pinocchio backend
    (:class:`ilcrun.loop.pinocchio_step.PinocchioTrials`) and the compiled one
    (:class:`ilcrun.loop.casadi_step.CompiledTrials`) implement it; the core
    (:meth:`ilcrun.loop.closed_loop.ClosedLoop.trial`) picks one and turns the record into rollouts. Neither
    backend imports the core: each receives the loop it runs."""

    def run(self, Wall: np.ndarray, c_all: np.ndarray, tau_all: np.ndarray | None, jumps: dict, t: np.ndarray,
            record: TrialRecord) -> None: ...
