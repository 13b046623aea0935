"""The feedback term of law (4) for a lab's real-time loop: :class:`FeedbackController`, the core's own step
(:meth:`ilcrun.loop.closed_loop.ClosedLoop.step` with ``integrate=False``) on a one-lane loop of the controller's model.
"""

from __future__ import annotations

import math
import numbers

import numpy as np

from ilcrun.real_arm.trial import TrialError


# ------------------------------------------------------------------------------------------------ the controller
def _real_vector(name: str, x, size: int, what: str) -> np.ndarray:
    """``x`` as ``size`` finite real numbers (float64), else one ValueError line naming the argument (a complex,
    boolean, text or None value, a scalar or another length, NaN or infinity are refused, not converted; so is a
    masked array with a masked entry, whose data numpy would use as if it were a value)."""
    if np.ma.isMaskedArray(x) and np.ma.getmaskarray(x).any():
        raise ValueError(f"compute_input: {name} must be {size} finite real numbers ({what}), got a masked array with "
                         f"{int(np.ma.getmaskarray(x).sum())} masked entries")
    a = np.asarray(x)
    if a.dtype.kind not in "iuf" or a.ndim > 1 or a.size != size or not np.isfinite(a).all():
        shown = a.tolist() if a.dtype.kind != "O" or a.ndim else repr(x)
        raise ValueError(f"compute_input: {name} must be {size} finite real numbers ({what}), got {shown}")
    return a.astype(float).reshape(size)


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
        if isinstance(t, (bool, np.bool_)) or not isinstance(t, numbers.Real):
            raise ValueError(f"t = {t!r}: must be a time in s (a real number)")
        if not math.isfinite(t):
            raise ValueError(f"t = {t!r} s is not a finite time")
        k = int(math.floor(t / self.dt + 0.5))
        if not 0 <= k < self.N:
            raise ValueError(f"t = {t!r} s is outside the trial [0, {(self.N - 1) * self.dt:g}] s")
        return k

    def compute_input(self, t: float, q: np.ndarray, dq: np.ndarray, ddy_prev: np.ndarray | None = None,
                      ddq_prev: np.ndarray | None = None) -> np.ndarray:
        """u (m,) at time t for the measured state (q, q') (see the class docstring). Refused (ValueError, one line):
        arguments that are not finite real numbers of the right count, a state beyond divergence.q_max / dq_max, and
        an input that comes out non-finite."""
        return self.input_at(t, q, dq, ddy_prev, ddq_prev, checked=True)

    def input_at(self, t: float, q, dq, ddy_prev=None, ddq_prev=None, checked: bool = True) -> np.ndarray:
        """:meth:`compute_input`; ``checked=False`` (replaying a logged trial, whose states may have diverged)
        computes the input at any finite state and returns it as it comes out, non-finite included."""
        k = self.sample(t)
        n = self.exp.plant.n
        qv = _real_vector("q", q, n, "the joint positions")
        dqv = _real_vector("dq", dq, n, "the joint velocities")
        div = self.exp.cfg.divergence
        if checked and (np.abs(qv).max() > div.q_max or np.abs(dqv).max() > div.dq_max):
            raise ValueError(f"compute_input: the state q = {qv.tolist()}, dq = {dqv.tolist()} is beyond "
                             f"divergence.q_max = {div.q_max:g} rad or dq_max = {div.dq_max:g} rad/s, where a "
                             "simulated trial counts as diverged: no input is computed for it")
        if ddy_prev is not None and ddq_prev is not None:
            raise ValueError("compute_input: ddy_prev and ddq_prev both given; pass one of them (the output's y'' or "
                             "the joints' q'' at the previous sample)")
        # an acceleration that changes a velocity by more than divergence.dq_max within one step is no measurement
        acc_max = float(div.dq_max) / self.dt
        if self.needs_ddy:
            if ddy_prev is not None:
                y2 = _real_vector("ddy_prev", ddy_prev, self.p, "the output's y'' at the previous sample")
                if checked and np.abs(y2).max() > acc_max:
                    raise ValueError(f"compute_input: ddy_prev = {y2.tolist()} is beyond divergence.dq_max / dt = "
                                     f"{acc_max:g} (a velocity change above dq_max within one step): not a measured "
                                     "y''")
                self._y2 = y2
            elif ddq_prev is not None:
                if self._prev is None:
                    raise ValueError("ddq_prev given at the first call after reset(): there is no previous sample")
                a = _real_vector("ddq_prev", ddq_prev, n, "the joints' q'' at the previous sample")
                if checked and np.abs(a).max() > acc_max:
                    raise ValueError(f"compute_input: ddq_prev = {a.tolist()} is beyond divergence.dq_max / dt = "
                                     f"{acc_max:g} rad/s^2 (a velocity change above dq_max within one step): not a "
                                     "measured q''")
                J, Jdv = self._prev
                y2 = J @ a
                self._y2 = y2 if Jdv is None else y2 + Jdv
            elif self._calls:
                raise ValueError("loop previous_step needs the measured y'' of the previous sample: pass ddy_prev (p,) "
                                 "or ddq_prev (n,)")
        X = np.concatenate((qv, dqv))
        with np.errstate(all="ignore"):
            s = self.loop.step(X, self._y2, self._w[k], self._c[k], self._K, integrate=False)
        u = s.u
        if checked and not np.isfinite(u).all():
            raise ValueError(f"compute_input: the input at t = {t!r} s is not finite (u = {np.asarray(u).tolist()}) "
                             f"for q = {qv.tolist()}, dq = {dqv.tolist()}: D(x) is singular there (the relative "
                             "degree is lost) or the law's numbers overflow")
        if self.needs_ddy:
            self._prev = (s.J, s.Jdv)
        self._calls += 1
        return u.copy() if u is self._w[k] else u   # feedback off: u = w_k, never the controller's own row

    def step_out(self, k: int, q: np.ndarray, dq: np.ndarray, y2_prev: np.ndarray, c: np.ndarray | None = None):
        """The core's StepOut at sample k (u, D, J, J' q', h(q)) for state (q, q'), previous y'' and reference term c
        (default: the noise-free c_k)."""
        X = np.concatenate((q, dq)).astype(float, copy=False)
        return self.loop.step(X, np.asarray(y2_prev, dtype=float), self._w[k], self._c[k] if c is None else c,
                              self._K, integrate=False)
