"""What one trial of the closed-loop core produces: :class:`Rollout` (one lane's recorded trial, shared by the
simulation, the writers, the analysis and the report), :class:`StepOut` (what one step computes for every lane) and
:class:`Disturbance` (an event the plant meets during a trial).

A rollout's arrays are sampled on the grid ``t_k = k dt``, k = 0 .. N-1; samples after a divergence are NaN. A
trial that left the safety envelope stopped the same way (``diverged``, ``diverged_at``, ``reason``) and carries its
``violation``.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np


@dataclass
class Disturbance:
    """At sample k: ``displacement`` q[idx] += delta; ``impulse`` q' += M(q)^-1 p with p[idx] = delta;
    ``torque``: tau_ext[idx] = delta on the steps k .. k_end - 1 (held over each step like u)."""

    k: int
    idx: np.ndarray
    delta: np.ndarray
    kind: str = "displacement"
    k_end: int | None = None


@dataclass
class Rollout:
    """One trial. Shared by the simulation, the writers, the analysis and the learning rules."""

    t: np.ndarray          # (N,)
    q: np.ndarray          # (N, n)
    dq: np.ndarray         # (N, n)
    ddq: np.ndarray        # (N, n)
    u: np.ndarray          # (N, m)
    u_ff: np.ndarray       # (N, m)
    u_fb: np.ndarray       # (N, m)
    y: np.ndarray          # (N, p, r+1) true output and derivatives (y'' from the plant's q'')
    y_d: np.ndarray        # (N, p, r+1)
    D: np.ndarray          # (N, m, m) controller-model decoupling matrix
    e: np.ndarray          # (N, p) feedforward composite error (5) with Ups_ff (the learning error)
    e_fb: np.ndarray       # (N, p) feedback composite error (5) with Ups_fb
    rms: float             # RMS of y_d - y over the horizon (all outputs)
    diverged: bool = False
    diverged_at: float | None = None
    reason: str = ""
    disturbances: list = field(default_factory=list)
    D_plant: np.ndarray | None = None  # (N, m, m) plant decoupling matrix, when the plant is not the controller's model
    noise: np.ndarray | None = None     # (N, p, r+1) measurement noise added to what the law saw
    d_crossings: list = field(default_factory=list)  # [(k, t_k)] det D(x) sign changes of a law without D^-1
    violation: Any = None               # ilcrun.loop.checks.Violation: where the trial left the safety envelope
    # (then diverged is True too: the trial stopped there, its later samples are NaN, and reason is its line)

    @property
    def valid(self) -> int:
        """Number of finite samples."""
        ok = np.isfinite(self.q).all(axis=1)
        return int(ok.sum()) if not ok.all() else len(self.t)


class StepOut:
    """What one step of the core computes for every lane: ``x_next`` (P, 2n) state after the RK4 step (the input state
    at the last sample), ``u`` (P, m) input held over the step, ``a`` (P, n) plant acceleration at the sample,
    ``D`` (P, m, m) controller-model decoupling matrix, ``Dp`` the plant's (model error only), ``J`` the output
    Jacobian (P, p, n), ``Jdv`` J' q' (P, p; None for a linear output), ``y0`` h(q) for a frame output."""

    __slots__ = ("x_in", "x_next", "u", "a", "D", "Dp", "J", "Jdv", "y0", "_y")

    def __init__(self, X, u, a, D, Dp, J, Jdv, y0):
        self.x_in = self.x_next = X
        self.u, self.a, self.D, self.Dp, self.J, self.Jdv, self.y0 = u, a, D, Dp, J, Jdv, y0
        self._y = None

    @property
    def y2(self) -> np.ndarray:
        """The measured y'' = J q'' + J' q' (P, p)."""
        if self.a.ndim == 1:
            y2 = self.J @ self.a
            return y2 if self.Jdv is None else y2 + self.Jdv
        y2 = np.matmul(self.J, self.a[..., None])[..., 0]
        return y2 if self.Jdv is None else y2 + self.Jdv

    @property
    def y(self) -> np.ndarray:
        """[y, y', y''] at the sample (P, p, 3)."""
        if self._y is None:
            X = self.x_in
            n = self.a.shape[-1]
            y0 = np.matmul(self.J, X[..., :n, None])[..., 0] if self.y0 is None else self.y0
            y1 = np.matmul(self.J, X[..., n:, None])[..., 0]
            self._y = np.stack([y0, y1, self.y2], axis=-1)
        return self._y
