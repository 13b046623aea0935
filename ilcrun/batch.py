"""Batched rollouts: many experiments that share robot, horizon and step, simulated in lockstep.

Each point is an :class:`ilcrun.experiment.Experiment` (built from its own validated config,
so every law option, disturbance and divergence bound comes from one place). The points of a
batch advance through their trials together: in round ``i`` every active point simulates its
next rollout (learning iteration j, or its evaluation), and within a rollout every RK4 step
makes ONE batched Pinocchio call per integrator stage for all points
(:func:`pinocchio.abaInParallel` on ``nq x B`` arrays, one column per point):

* stage 1, at the sample ``x_k``: columns ``[q_k; v_k; tau0]`` (the drift ``a0(x_k)``) and, for
  each input ``i < m``, columns ``[q_k; v_k; tau0 + S e_i]``: q'' is affine in the torque, so the
  difference is ``B(q_k)[:, i] = M^-1(q_k) S e_i`` (to rounding of ``a0``). ``D = C B``, the law's
  input ``u_k``, and ``q''_k = a0 + B u_k`` follow as in :func:`ilcrun.simulation.rollout`;
  that is 1 + m ABA per point for stage 1, the same count as the single run's ABA + computeMinverse;
* stages 2-4: one call each, ``u_k`` held, ``tau = S u_k + K q_rest - K q - H q'``.

This is the arithmetic of :func:`ilcrun.simulation.rollout` (including its scalar path for
m = 1, ``u = P (w + Gamma b / D)``), so each point's rollouts equal its single run to
rounding (the tests check 1e-9 of each array's scale; only the last sample of a runaway, where
|q''| ~ 1e5 and the state grows by orders of magnitude per step, amplifies the ~1e-14 differences
between ``abaInParallel`` and ``aba`` beyond that). ``computeMinverse`` is not used: Pinocchio has no batched
variant, and the data-only ``computeMinverse(model, data)`` after ABA is wrong in Pinocchio 4.1.

A point whose state leaves the divergence bounds drops out of the batch at that step (its
columns are removed; the others' columns are independent, so they are not disturbed). A point
whose decoupling matrix becomes singular (:func:`ilcrun.simulation.check_decoupling`) stops
with status ``error``, the others go on. Points the lockstep simulator does not reproduce
(``Experiment.lockstep_ok`` false: model error, measurement noise, impulse or torque disturbances)
are run one by one with :meth:`Experiment.run`, in the same sweep.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Callable, Sequence

import numpy as np
import pinocchio as pin

from .errors import IlcrunError, RelativeDegreeError
from .experiment import Experiment, ExperimentResult
from .law import MixedILCLaw
from .simulation import Disturbance, Rollout, check_decoupling


def batch_key(exp: Experiment) -> tuple:
    """Points with equal keys can share one batch (same Pinocchio model, horizon, step, input count)."""
    p = exp.plant
    return (p.urdf_text, tuple(p.gravity.tolist()), tuple(p.armature.tolist()), tuple(p.actuated), exp.N, float(exp.dt),
            exp.r, _lockstep_ok(exp))


def _lockstep_ok(exp: Experiment) -> bool:
    """Whether the lockstep simulator reproduces this point: no model error, no measurement noise, displacement
    disturbances only (``Experiment.lockstep_ok``); the others are run one by one with :meth:`Experiment.run`."""
    ok = getattr(exp, "lockstep_ok", None)
    return bool(ok) if ok is not None else exp.ctrl is exp.plant


def group_points(exps: Sequence[Experiment]) -> list[list[int]]:
    """Indices of ``exps`` grouped by :func:`batch_key`, in first-seen order."""
    groups: dict[tuple, list[int]] = {}
    for i, e in enumerate(exps):
        groups.setdefault(batch_key(e), []).append(i)
    return list(groups.values())


class _Lanes:
    """Per-point constants of one lockstep rollout, as arrays over the active points (first axis)."""

    def __init__(self, exps: Sequence[Experiment], ws: Sequence[np.ndarray]):
        P = len(exps)
        e0 = exps[0]
        n, m = e0.plant.n, e0.plant.m
        self.n, self.m = n, m
        self.K = np.array([e.plant.K for e in exps])                          # (P, n)
        self.H = np.array([e.plant.H for e in exps])
        self.Kqr = np.array([e.plant.K * e.plant.q_rest for e in exps])
        C = np.array([e.output.C for e in exps])                              # (P, m, n)
        laws: list[MixedILCLaw] = [e.law for e in exps]
        r = e0.r
        # b_k = c_k - G0 q - G1 v - G2 acc, the same constants as simulation.rollout
        self.c = np.stack([np.einsum("iab,kbi->ka", L.ups_fb, e.y_d) for L, e in zip(laws, exps)], axis=1)  # (N, P, m)
        self.G0 = np.array([L.ups_fb[0] @ e.output.C for L, e in zip(laws, exps)])                            # (P, m, n)
        self.G1 = np.array([L.ups_fb[1] @ e.output.C for L, e in zip(laws, exps)])
        self.G2 = np.array([L.ups_fb[r] @ e.output.C for L, e in zip(laws, exps)])
        self.Pinv = np.array([L.input_map for L in laws])                                                     # (P, m, m)
        self.gUr = np.array([L.scale_fb * L.ups_fb[r] for L in laws])
        self.Ur_inv = np.array([L.Ur_fb_inv for L in laws])
        self.g_s = np.array([float(L.scale_fb) for L in laws])                                               # m = 1 path
        self.P_s = np.array([float(L.input_map[0, 0]) for L in laws])
        self.feedback = np.array([bool(L.feedback) for L in laws])
        self.model_loop = np.array([L.loop == "model" for L in laws])
        self.W = np.stack([np.asarray(w, dtype=float) for w in ws], axis=1)                                  # (N, P, m)
        self.q_max = np.array([float(e.cfg.divergence.q_max) for e in exps])
        self.dq_max = np.array([float(e.cfg.divergence.dq_max) for e in exps])
        self.x_max2 = np.minimum(self.q_max, self.dq_max) ** 2  # ||x|| below the smaller bound: both bounds hold
        self.C = C
        self.P = P
        self._derive()

    def _derive(self) -> None:
        self.KH = np.hstack([self.K, self.H])                 # (P, 2n): K q + H v = halves of KH * x
        self.GX = np.concatenate([self.G0, self.G1], axis=2)  # (P, m, 2n)
        self.GX1, self.G21, self.C1 = self.GX[:, 0, :], self.G2[:, 0, :], self.C[:, 0, :]
        self.all_fb, self.no_fb = bool(self.feedback.all()), not self.feedback.any()
        self.all_model, self.no_model = bool(self.model_loop.all()), not self.model_loop.any()
        self.x_max2_min = float(self.x_max2.min()) if self.P else 0.0

    _PER_POINT = ("K", "H", "Kqr", "G0", "G1", "G2", "Pinv", "gUr", "Ur_inv", "g_s", "P_s", "feedback", "model_loop",
                  "q_max", "dq_max", "x_max2", "C")

    def keep(self, mask: np.ndarray) -> None:
        for name in self._PER_POINT:
            setattr(self, name, getattr(self, name)[mask])
        self.c = self.c[:, mask]
        self.W = self.W[:, mask]
        self.P = int(mask.sum())
        self._derive()


def simulate_batch(exps: Sequence[Experiment], ws: Sequence[np.ndarray], disturbances: Sequence[Sequence[Disturbance]],
                   pool: "pin.ModelPool", threads: int = 1) -> list[Rollout]:
    """One rollout of every point, in lockstep; the i-th result is ``exps[i].simulate``'s rollout (before its D check)."""
    P0 = len(exps)
    e0 = exps[0]
    n, m = e0.plant.n, e0.plant.m
    N, dt = e0.N, e0.dt
    t = np.arange(N) * dt
    S = e0.plant.S
    act = e0.plant.actuated_idx
    scalar = m == 1
    L = _Lanes(exps, ws)

    nan = np.nan
    Xr = np.full((N, P0, 2 * n), nan)        # recorded [q, v] of every sample
    Ar = np.full((N, P0, n), nan)
    Ur = np.full((N, P0, m), nan)
    Dr = np.full((N, P0, m, m), nan)
    div_at: list[float | None] = [None] * P0
    reasons = [""] * P0

    dist_at: dict[int, list[tuple[int, Disturbance]]] = {}
    for i, ds in enumerate(disturbances):
        for d in ds:
            dist_at.setdefault(d.k, []).append((i, d))

    alive = np.arange(P0)                    # original index of each active lane
    full = True                              # alive == arange(P0): record with slices
    X = np.zeros((P0, 2 * n))
    X[:, :n] = np.array([e.q0 for e in exps], dtype=float)
    acc_prev = np.zeros((P0, n))
    h2, h3, h6 = 0.5 * dt, dt / 3.0, dt / 6.0
    aba = pin.abaInParallel

    def buffers(P):
        # stage 1 columns, block 0: [q, v, tau0] (drift); block 1 + i: [q, v, tau0 + S e_i]
        Qs = np.empty((1 + m, P, n))
        Vs = np.empty((1 + m, P, n))
        Ts = np.empty((1 + m, P, n))
        E = np.zeros((m, 1, n))
        for i in range(m):
            E[i, 0, act[i]] = 1.0
        return Qs, Vs, Ts, np.empty((1 + m, P, n)), (1 + m) * P, E

    Qs, Vs, Ts, As, nb, E = buffers(P0)
    ta = np.empty((P0, n))
    for k in range(N):
        if k in dist_at:
            pos = {int(o): j for j, o in enumerate(alive)}
            for i, d in dist_at[k]:
                if i in pos:
                    X[pos[i], d.idx] += d.delta
        q = X[:, :n]
        v = X[:, n:]
        # ---- stage 1: drift a0(x_k) and B(q_k) = M^-1 S in one batched call
        Qs[:] = q
        Vs[:] = v
        KHX = L.KH * X
        np.subtract(L.Kqr, KHX[:, :n] + KHX[:, n:], out=Ts[0])
        np.add(Ts[0], E, out=Ts[1:])
        aba(threads, pool, Qs.reshape(nb, n).T, Vs.reshape(nb, n).T, Ts.reshape(nb, n).T, As.reshape(nb, n).T)
        a0 = As[0]
        acc = a0 if L.all_model else (acc_prev if L.no_model else np.where(L.model_loop[:, None], a0, acc_prev))
        if scalar:
            Bv = As[1] - As[0]                                        # (P, n) = M^-1 S e_0
            D = (L.C1 * Bv).sum(1)                                     # (P,)
            w_k = L.W[k, :, 0]
            b = L.c[k, :, 0] - (L.GX1 * X).sum(1) - (L.G21 * acc).sum(1)
            if L.all_fb:
                uk = L.P_s * (w_k + L.g_s * b / D)
            elif L.no_fb:
                uk = w_k
            else:
                with np.errstate(divide="ignore", invalid="ignore"):
                    uk = np.where(L.feedback, L.P_s * (w_k + L.g_s * b / D), w_k)
            a1 = a0 + Bv * uk[:, None]
            tc = L.Kqr + S[:, 0] * uk[:, None]
            Dk = D[:, None, None]
            uk = uk[:, None]
        else:
            Bm = np.stack([As[1 + i] - As[0] for i in range(m)], axis=-1)   # (P, n, m)
            Dk = np.einsum("pan,pnb->pab", L.C, Bm)
            w_k = L.W[k]
            b = L.c[k] - np.einsum("pan,pn->pa", L.GX, X) - np.einsum("pan,pn->pa", L.G2, acc)
            uk = w_k.copy()
            on = L.feedback
            if on.any():
                z = np.linalg.solve(Dk[on], np.einsum("pab,pb->pa", L.Ur_inv[on], b[on])[..., None])[..., 0]
                fb_in = w_k[on] + np.einsum("pab,pb->pa", L.gUr[on], z)
                uk[on] = np.einsum("pab,pb->pa", L.Pinv[on], fb_in)
            a1 = a0 + np.einsum("pnb,pb->pn", Bm, uk)
            tc = L.Kqr + uk @ S.T
        if full:
            Xr[k] = X
            Ar[k] = a1
            Ur[k] = uk
            Dr[k] = Dk
        else:
            Xr[k, alive] = X
            Ar[k, alive] = a1
            Ur[k, alive] = uk
            Dr[k, alive] = Dk
        acc_prev = a1
        if k == N - 1:
            break
        # ---- stages 2-4, u_k held: f(x) = [v; aba(q, v, S u_k + K q_rest - K q - H v)]
        k1 = np.concatenate((v, a1), axis=1)
        x2 = X + h2 * k1
        KHX = L.KH * x2
        aba(threads, pool, x2[:, :n].T, x2[:, n:].T, (tc - (KHX[:, :n] + KHX[:, n:])).T, ta.T)
        k2 = np.concatenate((x2[:, n:], ta), axis=1)
        x3 = X + h2 * k2
        KHX = L.KH * x3
        aba(threads, pool, x3[:, :n].T, x3[:, n:].T, (tc - (KHX[:, :n] + KHX[:, n:])).T, ta.T)
        k3 = np.concatenate((x3[:, n:], ta), axis=1)
        x4 = X + dt * k3
        KHX = L.KH * x4
        aba(threads, pool, x4[:, :n].T, x4[:, n:].T, (tc - (KHX[:, :n] + KHX[:, n:])).T, ta.T)
        k4 = np.concatenate((x4[:, n:], ta), axis=1)
        X = X + (h6 * (k1 + k4) + h3 * (k2 + k3))
        xx = (X * X).sum(1)
        if not (xx.max() <= L.x_max2_min):
            bad = ~(xx <= L.x_max2)
            drop = np.zeros(len(alive), dtype=bool)
            for j in np.flatnonzero(bad):
                qa = np.abs(X[j, :n]).max()
                va = np.abs(X[j, n:]).max()
                if not (np.isfinite(qa) and np.isfinite(va)):
                    reason = "non-finite state"
                elif qa > L.q_max[j]:
                    reason = f"|q| = {qa:.3g} > divergence.q_max = {L.q_max[j]:g}"
                elif va > L.dq_max[j]:
                    reason = f"|q'| = {va:.3g} > divergence.dq_max = {L.dq_max[j]:g}"
                else:
                    continue
                o = int(alive[j])
                drop[j] = True
                div_at[o] = float(t[k + 1])
                reasons[o] = reason
            if drop.any():
                keep = ~drop
                alive = alive[keep]
                full = False
                X, acc_prev = X[keep], acc_prev[keep]
                L.keep(keep)
                if L.P == 0:
                    break
                Qs, Vs, Ts, As, nb, E = buffers(L.P)
                ta = np.empty((L.P, n))

    out = []
    for i, e in enumerate(exps):
        out.append(_finish(e, ws[i], disturbances[i], t, Xr[:, i, :n], Xr[:, i, n:], Ar[:, i], Ur[:, i], Dr[:, i],
                           div_at[i], reasons[i]))
    return out


def _finish(exp: Experiment, w, disturbances, t, Q, V, A, U, D, t_div, reason) -> Rollout:
    """The rollout's derived arrays, computed as in :func:`ilcrun.simulation.rollout`."""
    nan = np.nan
    law = exp.law
    C = exp.output.C
    y_d = exp.y_d
    Q = np.ascontiguousarray(Q)
    V = np.ascontiguousarray(V)
    A = np.ascontiguousarray(A)
    U = np.ascontiguousarray(U)
    D = np.ascontiguousarray(D)
    diverged = t_div is not None
    y = np.stack([Q @ C.T, V @ C.T, A @ C.T], axis=-1)
    u_ff = np.where(np.isfinite(U), w, nan)
    u_fb = U - u_ff
    e = MixedILCLaw.composite_error(law.ups_ff, y_d, y)
    e_fb = MixedILCLaw.composite_error(law.ups_fb, y_d, y)
    err = y_d[:, :, 0] - y[:, :, 0]
    rms = float(np.sqrt(np.mean(err**2))) if not diverged else float("nan")
    return Rollout(t=t.copy(), q=Q, dq=V, ddq=A, u=U, u_ff=u_ff, u_fb=u_fb, y=y, y_d=y_d, D=D, e=e, e_fb=e_fb,
                   rms=rms, diverged=diverged, diverged_at=t_div, reason=reason,
                   disturbances=[(float(t[d.k]), d.idx.tolist(), d.delta.tolist()) for d in disturbances])


@dataclass
class _PointState:
    exp: Experiment
    result: ExperimentResult = field(default_factory=ExperimentResult)
    w: np.ndarray | None = None
    w_last: np.ndarray | None = None
    j: int = 0
    phase: str = "iteration"        # iteration | evaluation | done
    wall: float = 0.0


def run_batch(exps: Sequence[Experiment], threads: int = 1,
              on_done: Callable[[int, ExperimentResult, float], None] | None = None,
              on_round: Callable[[list[int], list[int]], None] | None = None) -> list[ExperimentResult]:
    """Run every experiment's iterations and evaluation as :meth:`Experiment.run` would, in lockstep batches.

    ``on_done(i, result, wall_s)`` is called as soon as point i has finished (``wall_s`` is its share of
    the batch's wall time: each rollout round's time split evenly over the points in it);
    ``on_round(active, finished)`` after each rollout round (indices into ``exps``). A point whose decoupling check fails gets
    ``status = "error"`` and the message of the :class:`RelativeDegreeError`.
    """
    results: list[ExperimentResult | None] = [None] * len(exps)
    for group in group_points(exps):
        _run_group([exps[i] for i in group], group, threads, results, on_done, on_round)
    return results  # type: ignore[return-value]


def _run_group(exps, idx, threads, results, on_done, on_round) -> None:
    if not _lockstep_ok(exps[0]):  # model error, noise, impulse/torque disturbances: one run each
        for i, e in zip(idx, exps):
            t0 = time.perf_counter()
            results[i] = _single(e)
            if on_done:
                on_done(i, results[i], time.perf_counter() - t0)
            if on_round:
                on_round([i], [i])
        return
    states = [_PointState(e) for e in exps]
    for s in states:
        s.w = s.exp.initial_feedforward()
        s.w_last = s.w
    pool = pin.ModelPool(exps[0].plant.model, max(1, threads))

    def finish(pos: int) -> None:
        s = states[pos]
        s.phase = "done"
        results[idx[pos]] = s.result
        if on_done:
            on_done(idx[pos], s.result, s.wall)

    while True:
        active = [p for p, s in enumerate(states) if s.phase != "done"]
        if not active:
            break
        t0 = time.perf_counter()
        ws, dists, wheres = [], [], []
        for p in active:
            s = states[p]
            if s.phase == "iteration":
                ws.append(s.w)
                dists.append(s.exp.disturbances_for(s.j))
                wheres.append(f"iteration {s.j}")
            else:
                ws.append(s.w_last)
                dists.append(s.exp.disturbances_for(None))
                wheres.append("evaluation rollout")
        ros = simulate_batch([states[p].exp for p in active], ws, dists, pool, threads)
        share = (time.perf_counter() - t0) / len(active)
        finished = []
        for p, ro, where in zip(active, ros, wheres):
            s = states[p]
            s.wall += share
            dv = s.exp.cfg.divergence
            t1 = time.perf_counter()
            try:
                if not _decoupling_surely_fine(ro.D, dv.d_min):
                    check_decoupling(ro.D, ro.t, dv.d_min, dv.d_cond_max, where)
            except RelativeDegreeError as exc:
                s.result.status = "error"
                s.result.message = str(exc)
                finished.append(p)
                s.wall += time.perf_counter() - t1
                continue
            if s.phase == "iteration":
                s.result.iterations.append(ro)
                if ro.diverged:
                    s.result.status = "diverged"
                    s.result.message = f"diverged in iteration {s.j} at t = {ro.diverged_at:.3f} s ({ro.reason})"
                    finished.append(p)
                else:
                    s.w_last = s.w
                    s.w = s.exp.law.next_feedforward(ro.u, s.w, ro.e, ro.D)
                    s.j += 1
                    if s.j >= s.exp.cfg.iterations:
                        if s.exp.cfg.evaluation:
                            s.phase = "evaluation"
                        else:
                            finished.append(p)
            else:
                s.result.evaluation = ro
                if ro.diverged:
                    s.result.status = "diverged"
                    s.result.message = f"evaluation rollout diverged at t = {ro.diverged_at:.3f} s ({ro.reason})"
                finished.append(p)
            s.wall += time.perf_counter() - t1
        for p in finished:
            finish(p)
        if on_round:
            on_round([idx[p] for p in active], [idx[p] for p in finished])


def _decoupling_surely_fine(D: np.ndarray, d_min: float) -> bool:
    """For m = 1, the exact outcome of check_decoupling's test without its SVD of N 1 x 1 matrices.

    With one input, smallest = largest singular value = |D| and the condition number is 1 (inf at D = 0,
    which |D| < d_min catches too; d_cond_max > 1 by validation): the check fails iff some finite |D| < d_min.
    Anything else (m > 1, or a failing sample) goes through check_decoupling itself, which words the error.
    """
    if D.shape[1:] != (1, 1):
        return False
    d = np.abs(D[:, 0, 0])
    d = d[np.isfinite(d)]
    return bool(np.all(d >= d_min))


def _single(exp: Experiment) -> ExperimentResult:
    """:meth:`Experiment.run`, with a failed decoupling check turned into ``status = "error"``."""
    seen = ExperimentResult()

    def keep(kind, j, ro):
        if kind == "iteration":
            seen.iterations.append(ro)
        else:
            seen.evaluation = ro

    try:
        return exp.run(keep)
    except IlcrunError as exc:
        seen.status, seen.message = "error", str(exc)
        return seen
