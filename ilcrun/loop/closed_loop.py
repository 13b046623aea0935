"""The one closed-loop core: the law's input at one instant, the plant's acceleration and the RK4 step (the numpy step,
:meth:`ClosedLoop.step`), with the divergence and decoupling checks of :mod:`ilcrun.loop.checks`, the trials of
either backend (:mod:`ilcrun.loop.pinocchio_step`, :mod:`ilcrun.loop.casadi_step`) and the
:class:`ilcrun.loop.rollout.Rollout` they produce, vectorised over a leading *lane* axis (one lane for ``ilcrun
run``, many for a sweep's lockstep batch or for the finite-difference directions of a linearisation). Everything
that simulates or linearises the closed loop goes through :meth:`ClosedLoop.step`; nothing else in the package
computes the law's input, integrates, or builds a Rollout.

State of one lane at sample ``t_k = k dt`` (k = 0 .. N-1, ``N = T/dt + 1``)::

    s_k = (q_k, q'_k, y''_{k-1})        y''_{k-1}: the output's measured 2nd derivative one step earlier
                                        (used by loop: previous_step, zero at k = 0)

One step (the paper's equations (4)-(6), with the algebraic loop resolved as configured, see :mod:`ilcrun.law.mixed`):

1. controller's model at x_k: ``a0 = ABA(q, q', tau_p)``, ``B = M^-1 S`` (one lane: :func:`ilcrun.model.arm.minverse`; a
batch: one ``abaInParallel`` call on the columns
   ``tau0`` and ``tau0 + S e_i``, q'' being affine in tau, so B is their difference; equal to rounding), the output's
   ``y = h(q)``, ``J = dh/dq``, ``J' q'``,
   so ``D = J B`` and ``L_f^2 h = J a0 + J' q'``;
2. measured derivatives the feedback sees: ``lie = [y, J q', L2] + noise_k`` with ``L2 = L_f^2 h`` (``model``
   loop; its noise entry is dropped: it is a prediction) or ``L2 = y''_{k-1}`` (``previous_step``);
3. the feedback composite error (5) ``e_fb = sum_i Ups^fb_i (y_d^(i) - lie_i)`` and the input::

       u_k = P (w_k + Gamma Ups_r D^-1 Ups_r^-1 e_fb),   P = (I + Gamma Ups_r)^-1 (model), I (previous_step)

   (``u_k = w_k`` with the feedback off); with a feedback kind ``pd`` or ``state`` (:mod:`ilcrun.law.feedback`,
   no D^-1, no algebraic loop) instead ``u_k = w_k + c_k - Gamma K_s x_k``, ``c_k = Gamma K_s x*(t_k)`` the
   reference part about the quasi-static path x*; saturated to ``robot.effort_limits`` when configured:
   ``u_k <- clip(u_k, -limit, limit)`` (the recorded ``u`` is what the plant receives);
4. the plant's acceleration ``q''_k = ABA_plant(q, q', S u_k + tau_ext,k + tau_p)`` (``a0 + B u_k`` when the plant is
   the controller's model and no external torque acts), the measured ``y''_k = J q''_k + J' q'_k``;
5. RK4 with ``u_k`` held: ``x_{k+1} = x_k + dt/6 (k1 + 2 k2 + 2 k3 + k4)``, ``f(x) = [q'; q''(x, u_k)]``.

Divergence: a lane stops when its state is not finite, ``|q_i| > q_max`` or ``|q'_i| > dq_max`` (samples after it
are NaN). Safety envelope (the lane's :class:`ilcrun.loop.checks.Envelope`, ``safety:``): a lane stops the same way at
the first sample whose state leaves ``q_lo <= q <= q_hi``, ``|q'| <= dq_max`` or whose input (after the saturation
of item 3) exceeds ``u_max``; its rollout carries the :class:`ilcrun.loop.checks.Violation`.
Relative degree (Assumption 1, :func:`check_decoupling`): D(x) at every sample with smallest singular value
below ``d_min`` or condition number above ``d_cond_max``, *or* ``det D`` changing sign between two consecutive samples
(rank lost between samples, however large the sampled values are), is a :class:`RelativeDegreeError`.

Linearisation (:meth:`ClosedLoop.jacobians`): the Jacobian of the step map ``s_{k+1} = F(s_k, w_k)`` and of its
outputs (``u_k``, the learned input ``u_k + Lff_k e_k``) by central differences *of this same step*, all directions
evaluated at once as lanes. The certificate and the stability report are built on it, so what is analysed is
what runs (including the one-step delay of ``previous_step``, model error and frame outputs).

Backends. Everything outside this module uses :class:`ClosedLoop` through four calls with lane-first arrays:
``trial(W, disturbances, noises) -> [Rollout]``, ``step(X, y2p, W, c, ...) -> StepOut``,
``jacobians(X, Y2, W, c, tau_ext) -> {name: (value, d value / d z)}`` and ``state_dim()``; the Pinocchio dynamics sit
behind :class:`ilcrun.loop.pinocchio_step.PinocchioDynamics` (``aba``, ``drift_and_B``, ``minv``). The compiled
backend (:mod:`ilcrun.loop.casadi_step`, a CasADi transcription of the same step) replaces those calls and keeps the
trial loop (:func:`ilcrun.experiment.trials.run_trials`), :class:`ilcrun.loop.rollout.Rollout` and the analysis as they
are; it is checked against :meth:`ClosedLoop.pinocchio_twin` and never imports this module.
"""


from __future__ import annotations

import os
from typing import Sequence

import numpy as np

from ilcrun.law.mixed import MixedILCLaw
from ilcrun.loop.lanes import Lane, LaneConstants
from ilcrun.loop.pinocchio_step import PinocchioDynamics, PinocchioTrials, solve_lanes
from ilcrun.loop.recorder import TrialBackend, TrialRecord
from ilcrun.loop.rollout import Disturbance, Rollout, StepOut


class ClosedLoop:
    """The closed loop of one or more lanes that share n, m, p, dt and the output kind."""

    def __init__(self, lanes: Sequence[Lane], threads: int = 1, backend: str | None = None):
        self.lanes = list(lanes)
        l0 = self.lanes[0]
        # the backend asked for: the lanes' (simulation.backend), unless given; "pinocchio" if they differ
        asked = {l.backend for l in self.lanes} if backend is None else {backend}
        self.backend_asked = asked.pop() if len(asked) == 1 else "pinocchio"
        self.threads = max(1, int(threads))
        self._compiled: dict = {}
        self.n, self.m, self.p, self.r = l0.plant.n, l0.plant.m, l0.output.p, l0.law.r
        self.dt = float(l0.dt)
        self.N = l0.y_d.shape[0]
        self.linear = all(l.output.linear for l in self.lanes)
        self.consts = LaneConstants(self.lanes)
        self.ctrl_dyn = PinocchioDynamics([l.ctrl for l in self.lanes], threads)
        same = self.consts.all_same
        self.plant_dyn = self.ctrl_dyn if same else PinocchioDynamics([l.plant for l in self.lanes], threads)
        # reference part of the feedback error, c_k = sum_i Ups_i y_d^(i): (N, P, m); of a pd / state feedback
        # lane c_k = Gamma K_s x*(t_k) (ilcrun.law.feedback)
        self.c = np.stack([self._lane_c(l) for l in self.lanes], axis=1)

    def _lane_c(self, lane: Lane) -> np.ndarray:
        G = lane.law.state_gain
        if G is None:
            return np.einsum("iab,kbi->ka", lane.law.ups_fb, lane.y_d)
        if lane.x_ref is None:
            raise ValueError(f"controller.feedback.kind = '{lane.law.fb_kind}': the lane has no target x*(t) (x_ref)")
        xr = np.asarray(lane.x_ref, dtype=float)
        return np.broadcast_to(xr @ G.T, (self.N, self.m)) if len(xr) == 1 else xr @ G.T

    def reference_terms(self, i: int, noise: np.ndarray | None = None) -> np.ndarray:
        """c_k = sum_i Ups^fb_i (y_d^(i)(t_k) - n^(i)(t_k)) of lane i (N, m): the feedback sees y + n; with the
        ``model`` loop the y'' entry is the model's prediction, not a measurement, and carries no noise."""
        if noise is None or self.consts.sf_lane[i]:  # a pd / state feedback reads the state, not the noisy output
            return self.c[:, i]
        law = self.lanes[i].law
        z = np.array(noise, dtype=float)
        if law.loop == "model":
            z[:, :, self.r] = 0.0
        return self.c[:, i] - np.einsum("iab,kbi->ka", law.ups_fb, z)

    # ------------------------------------------------------------------------------------------------ output
    def _output(self, K, dyn, Q, V, lanes):
        """(y0, J, Jdv) per lane: (P, p), (P, p, n), (P, p) on the controller's kinematics."""
        if K.C is not None:
            y0 = np.matmul(K.C, Q[..., None])[..., 0]
            return y0, K.C, None
        if Q.ndim == 1:  # one lane without the lane axis
            return lanes[0].output.evaluate(lanes[0].ctrl, Q, V)
        P = Q.shape[0]
        y0 = np.empty((P, self.p))
        J = np.empty((P, self.p, self.n))
        Jdv = np.empty((P, self.p))
        for i in range(P):
            y0[i], J[i], Jdv[i] = lanes[i].output.evaluate(lanes[i].ctrl, Q[i], V[i])
        return y0, J, Jdv

    # ------------------------------------------------------------------------------------------------ the step
    def step(self, X, y2p, W, c, K: LaneConstants | None = None, tau_ext=None, lanes=None, ctrl_dyn=None,
             plant_dyn=None, integrate: bool = True, plant_D: bool = False) -> StepOut:
        """One sample of every lane (module docstring, items 1-5). ``X`` (P, 2n), ``y2p`` (P, p) the measured y''
        of the previous step, ``W`` (P, m) feedforward, ``c`` (P, m) = sum_i Ups^fb_i (y_d^(i)(t_k) - n^(i)(t_k)) with
        the
        measurement noise n the feedback sees, ``tau_ext`` (P, n) or None. A single lane may also be given without the
        lane axis (X (2n,), ...) with ``K = consts.one()``: the same arithmetic on 1-D arrays, which is cheaper."""
        K = K or self.consts
        lanes = lanes or self.lanes
        cd = ctrl_dyn or self.ctrl_dyn
        pd = plant_dyn or self.plant_dyn
        n, dt, mm = self.n, self.dt, np.matmul
        Q, V = X[..., :n], X[..., n:]
        # 1. controller's model
        a0, B = cd.drift_and_B(Q, V, K.Kqrc - K.KHcm.mv(X))
        # type ignores in this step: the branch taken (linear output, model loop) fixes which optionals are set
        linear = K.GX is not None
        if linear:
            J, Jdv = K.C, None
            D = mm(J, B) if not K.Cm.shared else mm(K.Cm.M[0], B)  # type: ignore[arg-type, union-attr]
        else:
            y0, J, Jdv = self._output(K, cd, Q, V, lanes)
            D = mm(J, B)
        # 2.-3. the law's input (noise is already in c: c = sum_i Ups_i (y_d^(i) - n^(i)))
        if K.fb_any:
            if linear:
                L2m = None if K.no_model else K.G2C.mv(a0)  # type: ignore[union-attr]  # linear: G2C set
                L2p = None if K.all_model else K.U2m.mv(y2p)
                U2L2 = L2m if K.all_model else (L2p if K.no_model else np.where(K.model_loop[:, None], L2m, L2p))  # type: ignore[arg-type]
                e_fb = c - K.GX.mv(X) - U2L2  # type: ignore[union-attr]  # linear: GX set
            else:
                y1 = mm(J, V[..., None])[..., 0]  # type: ignore[arg-type]  # frame output: J from _output
                L2m = None if K.no_model else mm(J, a0[..., None])[..., 0] + Jdv  # type: ignore[arg-type]
                L2 = L2m if K.all_model else (y2p if K.no_model else np.where(K.model_loop[:, None], L2m, y2p))
                e_fb = c - K.U0m.mv(y0) - K.U1m.mv(y1) - K.U2m.mv(L2)  # type: ignore[arg-type]
            if self.m == 1:  # Lfb e = Gamma Ups_r D^-1 Ups_r^-1 e is a scalar product per lane
                u = W + K.gUr_s * e_fb / D[..., 0]
            else:
                u = W + K.gUrm.mv(solve_lanes(D, K.Ur_invm.mv(e_fb)))
            if not K.no_model:
                u = K.Pinm.mv(u)
        else:
            u = W
        if K.sf_any:  # pd / state feedback (ilcrun.law.feedback): u = w + Gamma K_s (x*(t_k) - x), c = Gamma K_s x*
            usf = W + c - K.Ksm.mv(X)
            u = usf if K.sf_all else np.where(K.sf_lane[..., None], usf, u)
        if K.ulim is not None:  # robot.effort_limits: the plant receives sat(u) = clip(u, -limit, limit)
            u = np.clip(u, -K.ulim, K.ulim)
        # 4. plant acceleration at the sample
        tau_u = u @ K.SpT
        if tau_ext is not None:
            tau_u = tau_u + tau_ext
        tc = tau_u + K.Kqrp
        if K.all_same and tau_ext is None:
            a = a0 + (B[..., 0] * u if self.m == 1 else mm(B, u[..., None])[..., 0])
        else:
            a = pd.aba(Q, V, tc - K.KHpm.mv(X))
        Dp = None
        if plant_D and not K.all_same:
            Bp = pd.drift_and_B(Q, V, np.zeros_like(Q))[1]
            if linear:
                Jp = J
            elif Q.ndim == 1:
                Jp = lanes[0].output.evaluate(lanes[0].plant, Q, V)[1]
            else:
                Jp = np.stack([l.output.evaluate(l.plant, Q[i], V[i])[1] for i, l in enumerate(lanes)])
            Dp = mm(Jp, Bp)  # type: ignore[arg-type]  # J set by either branch
        out = StepOut(X, u, a, D, Dp, J, Jdv, None if linear else y0)
        if not integrate:
            return out
        # 5. RK4 with u held, f(x) = [q'; q''(x, u_k)]
        aba, KH = pd.aba, K.KHpm.mv
        h2 = 0.5 * dt
        cat = np.concatenate
        k1 = cat((V, a), axis=-1)
        X2 = X + h2 * k1
        V2 = X2[..., n:]
        k2 = cat((V2, aba(X2[..., :n], V2, tc - KH(X2))), axis=-1)
        X3 = X + h2 * k2
        V3 = X3[..., n:]
        k3 = cat((V3, aba(X3[..., :n], V3, tc - KH(X3))), axis=-1)
        X4 = X + dt * k3
        V4 = X4[..., n:]
        k4 = cat((V4, aba(X4[..., :n], V4, tc - KH(X4))), axis=-1)
        out.x_next = X + ((dt / 6.0) * (k1 + k4) + (dt / 3.0) * (k2 + k3))
        return out

    # ------------------------------------------------------------------------------------------------ one trial
    def trial(self, W: Sequence[np.ndarray], disturbances: Sequence[Sequence[Disturbance]] | None = None,
              noises: Sequence[np.ndarray | None] | None = None) -> list[Rollout]:
        """One trial of every lane in lockstep with feedforward ``W[i]`` (N, m); lanes that leave the divergence
        bounds drop out at that step. Returns one :class:`Rollout` per lane (before the decoupling check).
        Floating-point warnings are silenced: a lane that meets an exactly singular D or overflows becomes non-finite
        and stops, and the decoupling check or the divergence reason says why, in one line."""
        with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
            return self._trial(W, disturbances, noises)

    def _trial(self, W, disturbances, noises) -> list[Rollout]:
        P0, N, n, m, p = len(self.lanes), self.N, self.n, self.m, self.p
        t = np.arange(N) * self.dt
        disturbances = disturbances or [()] * P0
        noises = noises or [None] * P0
        Wall = np.stack([np.asarray(w, dtype=float) for w in W], axis=1)            # (N, P, m)
        tau_all = None
        jumps: dict[int, list[tuple[int, Disturbance]]] = {}
        for i, ds in enumerate(disturbances):
            for d in ds:
                if d.kind == "torque":
                    if tau_all is None:
                        tau_all = np.zeros((N, P0, n))
                    tau_all[d.k:d.k_end, i, d.idx] += d.delta
                else:
                    jumps.setdefault(d.k, []).append((i, d))
        c_all = np.stack([self.reference_terms(i, z) for i, z in enumerate(noises)], axis=1) \
            if any(z is not None for z in noises) else self.c
        comp = self.compiled(tau_all is not None)
        plant_D = not self.consts.all_same
        R = TrialRecord(N, P0, n, m, p, self.r, self.linear, plant_D)
        backend: TrialBackend
        if comp is not None:
            from ilcrun.loop.casadi_step import CompiledTrials  # CasADi is loaded only when a trial is compiled

            backend = CompiledTrials(self, comp, self.threads)
        else:
            backend = PinocchioTrials(self)
        backend.run(Wall, c_all, tau_all, jumps, t, R)
        return self._rollouts(R, t, Wall, noises, disturbances)

    def _rollouts(self, R: TrialRecord, t, Wall, noises, disturbances) -> list[Rollout]:
        """One :class:`Rollout` per lane from the trial's record (either backend's)."""
        return [self._assemble(i, t, R.X[:, i], R.A[:, i], R.U[:, i], R.D[:, i], None if R.Y is None else R.Y[:, i],
                               None if R.Dp is None else R.Dp[:, i], Wall[:, i], noises[i], R.div_at[i], R.reasons[i],
                               disturbances[i], R.violations[i]) for i in range(len(self.lanes))]

    def _assemble(self, i, t, X, A, U, D, Y, Dp, w, noise, t_div, reason, disturbances, violation=None) -> Rollout:
        lane = self.lanes[i]
        n = self.n
        law, y_d = lane.law, lane.y_d
        Q, V = np.ascontiguousarray(X[:, :n]), np.ascontiguousarray(X[:, n:])
        if self.linear:
            C = lane.output.C
            Y = np.stack([Q @ C.T, V @ C.T, A @ C.T], axis=-1)
        U = np.ascontiguousarray(U)
        u_ff = np.where(np.isfinite(U), w, np.nan)
        y_meas = Y if noise is None else Y + noise
        diverged = t_div is not None
        err = y_d[:, :, 0] - Y[:, :, 0]
        return Rollout(t=t.copy(), q=Q, dq=V, ddq=np.ascontiguousarray(A), u=U, u_ff=u_ff, u_fb=U - u_ff,
                       y=np.ascontiguousarray(Y), y_d=y_d, D=np.ascontiguousarray(D),
                       e=MixedILCLaw.composite_error(law.ups_ff, y_d, y_meas),
                       e_fb=MixedILCLaw.composite_error(law.ups_fb, y_d, y_meas),
                       rms=float(np.sqrt(np.mean(err**2))) if not diverged else float("nan"),
                       diverged=diverged, diverged_at=t_div, reason=reason, D_plant=Dp, noise=noise,
                       disturbances=[(float(t[d.k]), d.idx.tolist(), d.delta.tolist()) for d in disturbances],
                       violation=violation)

    # ------------------------------------------------------------------------------------------------ backend
    def compiled(self, has_tau: bool):
        """The compiled groups of :mod:`ilcrun.loop.casadi_step` for these lanes (None: run on Pinocchio)."""
        if self.backend_asked == "pinocchio":
            return None
        if has_tau not in self._compiled:
            from ilcrun.loop.casadi_step import build_groups

            self._compiled[has_tau] = build_groups(self, self.backend_asked, has_tau)
        return self._compiled[has_tau]

    @staticmethod
    def pinocchio_twin(lanes: Sequence[Lane]) -> "ClosedLoop":
        """The same lanes on the Pinocchio step (what the compiled step is checked against)."""
        return ClosedLoop(lanes, backend="pinocchio")

    @property
    def backend(self) -> str:
        """The backend trials run on: ``casadi`` or ``pinocchio``."""
        return "casadi" if self.compiled(False) is not None else "pinocchio"

    # ------------------------------------------------------------------------------------------------ tangent
    def state_dim(self) -> int:
        """Dimension of the step map's state s = (q, q', y''_prev): 2n, plus p when the law uses the measured y'' of
        the previous step (``previous_step`` with the feedback on)."""
        K = self.consts
        return 2 * self.n + (0 if K.all_model or not K.fb_any else self.p)

    def jacobians(self, X, Y2, W, c, tau_ext=None, h: float = 1e-6, lane_of: np.ndarray | None = None) -> dict:
        """Jacobians of the step at R points at once: point r on lane ``lane_of[r]`` (default lane 0 for all). On
        the compiled backend CasADi's exact forward-mode Jacobians of the compiled step (one mapped call); on
        Pinocchio central differences (every point and every direction one lane of a single batched :meth:`step`
        call).

        ``X`` (R, 2n), ``Y2`` (R, p) measured y'' of the previous step, ``W`` (R, m), ``c`` (R, m), ``tau_ext`` (R, n)
        or None. With z = (s, w), s = (x, y''_prev) of :meth:`state_dim`, returns for each output name
        ``(value, d value / d z)``: ``s`` the next state (R, d) / (R, d, d + m), ``u`` (R, m) / (R, m, d + m),
        ``y`` the measured [y, y', y''] (R, p, 3) / (R, p, 3, d + m) and ``D`` (R, m, m) / (R, m, m, d + m).
        The step size is ``h (1 + |z_i|)`` per coordinate.
        """
        n, m = self.n, self.m
        d = self.state_dim()
        R = X.shape[0]
        lane_of = np.zeros(R, dtype=int) if lane_of is None else np.asarray(lane_of, dtype=int)
        comp = self.compiled(tau_ext is not None)
        if comp is not None:  # exact derivatives of the compiled step (forward mode), one call per compiled function
            from ilcrun.loop.casadi_step import jacobians

            parts = []
            for fn, idx in comp.values():
                rows = np.flatnonzero(np.isin(lane_of, idx))
                if len(rows):
                    sub = (X[rows], Y2[rows], W[rows], c[rows], None if tau_ext is None else tau_ext[rows])
                    parts.append((rows, jacobians(fn, [self.lanes[i] for i in lane_of[rows]], *sub,
                                                  2 if len(rows) >= 1000 else 1)))
            if len(parts) == 1:
                return parts[0][1]
            res = {}
            for name in parts[0][1]:
                val = np.empty((R,) + parts[0][1][name][0].shape[1:])
                jac = np.empty((R,) + parts[0][1][name][1].shape[1:])
                for rows, part in parts:
                    val[rows], jac[rows] = part[name]
                res[name] = (val, jac)
            return res
        Z0 = np.concatenate([X, Y2[:, :d - 2 * n], W], axis=1)               # (R, d + m)
        nz = d + m
        H = h * (1.0 + np.abs(Z0))                                            # (R, nz)
        Z = np.repeat(Z0[:, None, :], 2 * nz + 1, axis=1)                      # (R, 2 nz + 1, nz)
        ar = np.arange(nz)
        Z[:, 1 + 2 * ar, ar] += H
        Z[:, 2 + 2 * ar, ar] -= H
        L = 2 * nz + 1
        Zf = Z.reshape(R * L, nz)
        Xf = Zf[:, :2 * n]
        Y2f = Zf[:, 2 * n:d] if d > 2 * n else np.repeat(Y2, L, axis=0)
        cf = np.repeat(c, L, axis=0)
        tf = None if tau_ext is None else np.repeat(tau_ext, L, axis=0)
        tl = self._copies_of(np.repeat(lane_of, L))
        with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
            st = tl.step(
                np.ascontiguousarray(Xf), np.ascontiguousarray(Y2f), np.ascontiguousarray(Zf[:, d:]), cf, tau_ext=tf
            )
        nxt = st.x_next if d == 2 * n else np.concatenate([st.x_next, st.y2], axis=1)
        res = {}
        for name, val in (("s", nxt), ("u", st.u), ("y", st.y), ("D", st.D)):
            val = val.reshape((R, L) + val.shape[1:])
            den = (2 * H).reshape((R, nz) + (1,) * (val.ndim - 2))
            jac = (val[:, 1::2] - val[:, 2::2]) / den                          # (R, nz, ...)
            res[name] = (val[:, 0], np.moveaxis(jac, 1, -1))
        return res

    def input_jacobian_q(self, X, Y2, W, c, tau_ext=None, h: float = 1e-6) -> np.ndarray:
        """``F_q = du_k/dq`` (R, m, n) of the law's input (items 1-3 of the module docstring, with the saturation) at R
        points of lane 0, by central differences of :meth:`step` without the integration: the n directions of q
        (step ``h (1 + |q_i|)``, as :meth:`jacobians`) of every point as lanes of one call, on the Pinocchio step
        (the compiled one is checked against it). The input does not depend on the RK4 stages, so this is the q
        block of ``jacobians(...)["u"]`` at a fraction of its cost. A frame output on the compiled backend: that q
        block of the compiled step's exact Jacobians (cheaper there than per-lane kinematics)."""
        n = self.n
        if not self.linear and self.compiled(tau_ext is not None) is not None:  # frame output: its lanes' kinematics
            return self.jacobians(X, Y2, W, c, tau_ext)["u"][1][:, :, :n]     # run per lane; the compiled AD is cheaper
        R = X.shape[0]
        H = h * (1.0 + np.abs(X[:, :n]))                                       # (R, n)
        L = 2 * n
        Xf = np.repeat(X[:, None, :], L, axis=1)                               # (R, 2n, 2n)
        ar = np.arange(n)
        Xf[:, 2 * ar, ar] += H
        Xf[:, 2 * ar + 1, ar] -= H
        rep = (lambda a: None if a is None else np.repeat(a, L, axis=0))
        tl = self._copies_of(np.zeros(R * L, dtype=int))
        with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
            u = tl.step(Xf.reshape(R * L, -1), np.ascontiguousarray(rep(Y2)), rep(W), rep(c), tau_ext=rep(tau_ext),
                        integrate=False).u.reshape(R, n, 2, self.m)
        return np.moveaxis((u[:, :, 0] - u[:, :, 1]) / (2 * H)[:, :, None], 1, -1)

    def _copies_of(self, idx: np.ndarray) -> "ClosedLoop":
        """A closed loop whose lane r is a copy of lane ``idx[r]`` (constants taken per lane)."""
        new = object.__new__(ClosedLoop)
        new.__dict__.update(self.__dict__)
        R = len(idx)
        new.lanes = [self.lanes[i] for i in idx]
        new.backend_asked, new._compiled = "pinocchio", {}
        new.consts = self.consts.take(np.asarray(idx, dtype=int))
        threads = min(2, os.cpu_count() or 1) if R >= 1000 else 1  # a large batch pays for a second thread
        new.ctrl_dyn = PinocchioDynamics([lane.ctrl for lane in new.lanes], threads)
        same = all(lane.plant is lane.ctrl for lane in new.lanes)
        new.plant_dyn = new.ctrl_dyn if same else PinocchioDynamics([lane.plant for lane in new.lanes], threads)
        return new
