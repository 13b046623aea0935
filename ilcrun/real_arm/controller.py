"""The feedback term of law (4) for a lab's real-time loop: :class:`FeedbackController`, the core's own step
(:meth:`ilcrun.loop.closed_loop.ClosedLoop.step` with ``integrate=False``) on a one-lane loop of the controller's model.
"""

from __future__ import annotations

import math

import numpy as np

from ilcrun.real_arm.trial import TrialError


# ------------------------------------------------------------------------------------------------ the controller
class FeedbackController:
    """The feedback term of law (4) for a real-time loop: ``compute_input(t, q, dq) -> u``.

    At the sample ``k`` nearest to ``t`` (the core holds ``w_k`` and the reference over the step, so the loop should
    run at the config's dt) the input is the core's (:meth:`ilcrun.loop.closed_loop.ClosedLoop.step`, items 1-3,
    ``integrate=False``, on a one-lane loop whose plant *is* the controller's model, so nothing but the controller's
    model enters)::

        e_fb = sum_i Ups^fb_i (y_d^(i)(t_k) - y^(i)),   y = h(q), y' = J q', y'' = L_f^2 h(x) (model) or y''_{k-1}
        u    = P (w_k + Gamma Ups_r D^-1(x) Ups_r^-1 e_fb)

    ``loop: previous_step`` needs the output's measured second derivative of the previous sample: pass
    ``ddy_prev`` (p,) or ``ddq_prev`` (n,) (then y''_{k-1} = J(q_{k-1}) q''_{k-1} + J'(x_{k-1}) q'_{k-1} with the
    previous call's J); after :meth:`reset` the first call uses 0, as the core does at k = 0.
    """

    def __init__(self, exp, w: np.ndarray):
        from ilcrun.loop.closed_loop import ClosedLoop
        from ilcrun.loop.lanes import Lane

        lane = Lane(exp.ctrl, exp.ctrl, exp.output, exp.law, exp.y_d, exp.q0, exp.dt, exp.cfg.divergence.q_max,
                    exp.cfg.divergence.dq_max, backend="pinocchio", u_lim=getattr(exp, "u_lim", None),
                    x_ref=exp.problem.feedback_target())
        self.loop = ClosedLoop([lane], backend="pinocchio")
        self.exp = exp
        self.dt = float(exp.dt)
        self.N = int(exp.N)
        self.n, self.m, self.p = self.loop.n, self.loop.m, self.loop.p
        self._K = self.loop.consts.one()
        self._c = [np.ascontiguousarray(r) for r in self.loop.reference_terms(0)]
        self.needs_ddy = bool(self._K.fb_any and not self._K.all_model)
        self.set_feedforward(w)
        self.reset()

    def set_feedforward(self, w: np.ndarray) -> None:
        """The feedforward ``w`` (N, m) of the coming trial, on the config's grid."""
        w = np.asarray(w, dtype=float)
        if w.shape != (self.N, self.m):
            raise TrialError(f"feedforward: shape {list(w.shape)}; the config's grid needs ({self.N}, {self.m}) "
                             f"(horizon / dt + 1 samples, one column per actuated joint)")
        if not np.all(np.isfinite(w)):
            k = int(np.flatnonzero(~np.isfinite(w).all(axis=1))[0])
            raise TrialError(f"feedforward: not finite at sample {k} (t = {k * self.dt:g} s)")
        self._w = [np.ascontiguousarray(r) for r in w]

    def reset(self) -> None:
        """Start a trial: no previous sample (y''_{k-1} = 0 at the first call)."""
        self._y2 = np.zeros(self.p)
        self._prev: tuple | None = None     # (J, J' q') of the previous call, for ddq_prev
        self._calls = 0

    def sample(self, t: float) -> int:
        """The sample index k of time t (nearest grid point; t within [-dt/2, T + dt/2])."""
        if not math.isfinite(t):
            raise ValueError(f"t = {t!r} s is not a finite time")
        k = int(math.floor(t / self.dt + 0.5))
        if not 0 <= k < self.N:
            raise ValueError(f"t = {t!r} s is outside the trial [0, {(self.N - 1) * self.dt:g}] s")
        return k

    def compute_input(self, t: float, q: np.ndarray, dq: np.ndarray, ddy_prev: np.ndarray | None = None,
                      ddq_prev: np.ndarray | None = None) -> np.ndarray:
        """u (m,) at time t for the measured state (q, q') (see the class docstring)."""
        k = self.sample(t)
        if self.needs_ddy:
            if ddy_prev is not None:
                self._y2 = np.asarray(ddy_prev, dtype=float).reshape(self.p)
            elif ddq_prev is not None:
                if self._prev is None:
                    raise ValueError("ddq_prev given at the first call after reset(): there is no previous sample")
                J, Jdv = self._prev
                y2 = J @ np.asarray(ddq_prev, dtype=float)
                self._y2 = y2 if Jdv is None else y2 + Jdv
            elif self._calls:
                raise ValueError("loop previous_step needs the measured y'' of the previous sample: pass ddy_prev (p,) "
                                 "or ddq_prev (n,)")
        X = np.concatenate((q, dq)).astype(float, copy=False)
        if X.shape != (2 * self.exp.plant.n,) or not np.isfinite(X).all():
            raise ValueError(f"compute_input: q and dq must be {self.exp.plant.n} finite numbers each, got q = "
                             f"{np.asarray(q).tolist()}, dq = {np.asarray(dq).tolist()}")
        s = self.loop.step(X, self._y2, self._w[k], self._c[k], self._K, integrate=False)
        if self.needs_ddy:
            self._prev = (s.J, s.Jdv)
        self._calls += 1
        u = s.u
        return u.copy() if u is self._w[k] else u   # feedback off: u = w_k, never the controller's own row

    def step_out(self, k: int, q: np.ndarray, dq: np.ndarray, y2_prev: np.ndarray, c: np.ndarray | None = None):
        """The core's StepOut at sample k (u, D, J, J' q', h(q)) for state (q, q'), previous y'' and reference term c
        (default: the noise-free c_k)."""
        X = np.concatenate((q, dq)).astype(float, copy=False)
        return self.loop.step(X, np.asarray(y2_prev, dtype=float), self._w[k], self._c[k] if c is None else c,
                              self._K, integrate=False)
