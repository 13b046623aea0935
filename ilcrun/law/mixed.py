"""The mixed feedforward / feedback ILC law, equations (4)-(6) of the paper.

Notation (m inputs, relative degree r = 2, ``Ups_i`` m x m gain matrices)::

    (5)  e_j(t)  = sum_{i=0}^{r} Ups_i (y_d^(i)(t) - y_j^(i)(t))                   composite error
    (4)  u_{j+1} = u_j + Lff_j e_j + Lfb_{j+1} e_{j+1}
    (6)  Lfb_{j+1} = Gamma_fb Ups_r D^-1(x_{j+1}) Ups_r^-1
         Lff_j     = Gamma_ff eps D^-1(x_j) Ups_r^-1

The feedforward and feedback composite errors use their own weights (Table I of the
paper: feedback [20, 10, 1], feedforward [10, 1, 1]). ``Gamma_fb = Gamma_ff = 1`` is
the paper's rule; the scales let a user depart from it (negative values allowed).

Splitting (4) into its two parts, iteration j+1 applies at every t

    u_{j+1}(t) = w_{j+1}(t) + u_fb(t),   w_{j+1} = u_j + Lff_j e_j         (feedforward, known before the trial)
                                          u_fb    = Lfb_{j+1} e_{j+1}      (current-iteration feedback)

where ``u_j`` is the *total* input applied in trial j and ``Lff_j``, ``e_j`` use the
state and output derivatives recorded in trial j (``y_j''`` is the measured acceleration).

Algebraic loop. ``e_{j+1}`` contains ``y^(r) = L_f^r h(x) + D(x) u``, which depends on
the input being computed. With the controller's model, write
``e_{j+1} = a(x, t) - Ups_r D(x) u`` with

    a(x, t) = sum_{i<r} Ups_i (y_d^(i) - L_f^i h(x)) + Ups_r (y_d^(r) - L_f^r h(x)),

so that ``u = w + Lfb (a - Ups_r D u)`` is linear in u and has the unique solution

    u = (I + Lfb Ups_r D)^-1 (w + Lfb a).

For the gain (6), ``Lfb Ups_r D = Gamma_fb Ups_r D^-1 Ups_r^-1 Ups_r D = Gamma_fb Ups_r`` is
constant, so ``u = (I + Gamma_fb Ups_r)^-1 (w + Gamma_fb Ups_r D^-1 Ups_r^-1 a)``; this
needs ``I + Gamma_fb Ups_r`` invertible (Gamma_fb = -1 with Ups_r = I is not allowed).
This is the ``model`` loop resolution (exact when the controller's model is the plant).
The alternative ``previous_step`` uses the output's r-th derivative measured at the
previous integration step instead (no model in the loop, one step of delay).
"""

from __future__ import annotations

import dataclasses
import functools
from dataclasses import dataclass
from typing import Any

import numpy as np

from ilcrun.errors import ConfigError
from ilcrun.law import qfilter as _qf  # the module (MixedILCLaw.qfilter is the filter)


@functools.lru_cache(maxsize=64)
def _butter(order: int, cutoff: float, dt: float):
    b, a = _qf.butter(order, cutoff, dt)
    b.flags.writeable = a.flags.writeable = False  # shared between calls
    return b, a


@functools.lru_cache(maxsize=64)
def _iir(order: int, cutoff: float, dt: float) -> _qf.IIR:
    return _qf.IIR(*_butter(order, cutoff, dt))


@dataclass(frozen=True)
class QFilter:
    """Zero-phase low-pass Butterworth filter Q (order, cut-off [Hz]) applied with filtfilt along time
    (:mod:`ilcrun.law.qfilter`: the design, lfilter and filtfilt, equal to scipy.signal's to rounding)."""

    order: int
    cutoff: float
    apply: str = "input"  # 'input': Q[u_j + Lff e_j]; 'increment': u_j + Q[Lff e_j]

    def coefficients(self, dt: float):
        """(b, a) of the digital Butterworth design at sample time dt (computed once per filter and dt)."""
        return _butter(self.order, float(self.cutoff), float(dt))

    def _iir(self, dt: float) -> _qf.IIR:
        return _iir(self.order, float(self.cutoff), float(dt))

    def __call__(self, x: np.ndarray, dt: float) -> np.ndarray:
        return self._iir(dt).filtfilt(x)

    def adjoint(self, y: np.ndarray, dt: float) -> np.ndarray:
        """Q^T y for the linear operator ``x -> filtfilt(b, a, x, axis=0)`` (scipy's default odd padding; the
        derivation in :meth:`ilcrun.law.qfilter.IIR.filtfilt_adjoint`)."""
        return self._iir(dt).filtfilt_adjoint(y)


@dataclass
class MixedILCLaw:
    """Equations (4)-(6). All matrices are m x m; ``ups_*`` have shape (r+1, m, m)."""

    ups_fb: np.ndarray
    ups_ff: np.ndarray
    epsilon: float
    scale_fb: float = 1.0
    scale_ff: float = 1.0
    feedback: bool = True
    feedforward: bool = True
    loop: str = "model"
    ff_rule: str = "paper"  # 'paper' (eq. 6), 'arimoto' (Lff = scale * I on Kp e + Kd e') or a rule (ilcrun.rules)
    qfilter: QFilter | None = None
    dt: float | None = None  # sample time of the trials (needed by the Q-filter)
    gain_rule: str = "paper"
    # controller.feedback.kind (ilcrun.law.feedback): 'paper' (6) or the D^-1-free 'pd' / 'state' feedback
    # u_fb = -scale_fb K_s (x - x*(t)); fb_design holds their configured gains, fb_gain the resolved K_s (m x 2n)
    fb_kind: str = "paper"
    fb_design: Any = None
    fb_gain: np.ndarray | None = None

    def __post_init__(self):
        self.m = self.ups_fb.shape[1]
        self.r = self.ups_fb.shape[0] - 1
        I = np.eye(self.m)
        Ur = self.ups_fb[self.r]
        self.Ur_fb_inv = np.linalg.inv(Ur)
        self.Ur_ff_inv = np.linalg.inv(self.ups_ff[self.r]) if self.ff_rule == "paper" else I
        if self.feedback and self.fb_kind == "paper":
            Mloop = I + self.scale_fb * Ur
            if abs(np.linalg.det(Mloop)) < 1e-12:
                raise ConfigError(
                    f"controller.feedback.scale = {self.scale_fb:g}: I + scale * Ups_r is singular, "
                    "the algebraic loop of the feedback term has no unique solution"
                )
            self.loop_inv = np.linalg.inv(Mloop)
        else:
            self.loop_inv = I

    @property
    def state_gain(self) -> np.ndarray | None:
        """scale_fb K_s (m x 2n) of a pd or state feedback that is on (u_fb = -scale_fb K_s (x - x*(t)),
        :mod:`ilcrun.law.feedback`); None for the paper kind or with the feedback off."""
        if self.fb_kind == "paper" or not self.feedback:
            return None
        if self.fb_gain is None:
            raise ValueError(f"controller.feedback.kind = '{self.fb_kind}': the state gain K_s is not resolved "
                             "(ilcrun.law.feedback.resolve_gain)")
        return self.scale_fb * np.asarray(self.fb_gain, dtype=float)

    @property
    def input_map(self) -> np.ndarray:
        """The matrix applied to ``w + Lfb a`` by the implemented law: ``(I + Lfb Ups_r D)^-1 = (I + Gamma Ups_r)^-1``
        for the ``model`` loop resolution, the identity for ``previous_step`` (``u = w + Lfb e`` with the measured
        y'')."""
        return self.loop_inv if self.loop == "model" else np.eye(self.m)

    def with_feedback_scale(self, scale: float) -> "MixedILCLaw":
        """The same law with another Gamma_fb (used by the kappa gain rule)."""
        return dataclasses.replace(self, scale_fb=float(scale))

    # ------------------------------------------------------------------ gains (6)
    def L_fb(self, D: np.ndarray) -> np.ndarray:
        """Lfb = Gamma_fb Ups_r D^-1 Ups_r^-1 (zero when feedback is off or of a kind other than paper)."""
        if not self.feedback or self.fb_kind != "paper":
            return np.zeros((self.m, self.m))
        Ur = self.ups_fb[self.r]
        return self.scale_fb * Ur @ np.linalg.solve(D, self.Ur_fb_inv)

    def L_ff(self, D: np.ndarray) -> np.ndarray:
        """Lff = Gamma_ff eps D^-1 Ups_r^-1 (time-major stacks of D broadcast); Gamma_ff I for the arimoto rule."""
        if self.ff_rule == "arimoto":
            return self.scale_ff * np.broadcast_to(np.eye(self.m), D.shape).copy()
        return self.scale_ff * self.epsilon * np.linalg.solve(D, np.broadcast_to(self.Ur_ff_inv, D.shape))

    # ------------------------------------------------------------------ errors (5)
    @staticmethod
    def composite_error(ups: np.ndarray, yd: np.ndarray, y: np.ndarray) -> np.ndarray:
        """sum_i Ups_i (y_d^(i) - y^(i)); yd, y of shape (..., p, r+1) -> (..., p)."""
        return np.einsum("iab,...bi->...a", ups, yd - y)

    # The input at one instant, u = P (w + Lfb e_fb) with the loop resolved as configured, is computed in one place:
    # ilcrun.loop.closed_loop.ClosedLoop.step (tests/reference.py holds an independent transcription for the tests).

    # ------------------------------------------------------------------ learning (4)
    def next_feedforward(self, u: np.ndarray, w: np.ndarray, e_ff: np.ndarray, D: np.ndarray) -> np.ndarray:
        """w_{j+1}(t) = u_j(t) + Lff_j(t) e_j(t) for all samples (time-major arrays).

        With feedforward learning off the feedforward is kept: ``w_{j+1} = w_j``.
        With a Q-filter (zero-phase Butterworth ``Q``, filtfilt along time, :func:`ilcrun.law.qfilter.filtfilt`):
        ``w_{j+1} = Q[u_j + Lff_j e_j]`` (apply: input) or ``w_{j+1} = u_j + Q[Lff_j e_j]`` (apply: increment).
        """
        if not self.feedforward:
            return w.copy()
        L = self.L_ff(D)
        du = np.einsum("kab,kb->ka", L, e_ff)
        if self.qfilter is None:
            return u + du
        assert self.dt is not None  # the experiment builds its law with the trials' dt
        if self.qfilter.apply == "input":
            return self.qfilter(u + du, self.dt)
        return u + self.qfilter(du, self.dt)

    def describe(self) -> dict:
        return {
            "gain_rule": self.gain_rule,
            "qfilter": None if self.qfilter is None else dataclasses.asdict(self.qfilter),
            "equation": "u_{j+1} = u_j + Gamma_ff*eps*D^-1(x_j) Ups_r^-1 e_j + Gamma_fb*Ups_r D^-1(x_{j+1}) Ups_r^-1 "
                        "e_{j+1}",
            "epsilon": self.epsilon,
            "scale_fb": self.scale_fb,
            "scale_ff": self.scale_ff,
            "feedback": self.feedback,
            "feedforward": self.feedforward,
            "loop": self.loop,
            "ups_fb": self.ups_fb.tolist(),
            "ups_ff": self.ups_ff.tolist(),
            **({} if self.fb_kind == "paper" else {  # the paper's description as it was (older files rerun equal)
                "feedback_kind": self.fb_kind,
                "feedback_design": None if self.fb_design is None else self.fb_design.describe(),
                "feedback_gain": None if self.fb_gain is None else np.asarray(self.fb_gain).tolist(),
                "feedback_equation": "u = w - scale_fb K_s (x - x*(t)), x* the quasi-static path"}),
        }
