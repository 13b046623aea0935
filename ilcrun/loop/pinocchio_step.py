"""The Pinocchio side of the core's step: forward dynamics over lanes (:class:`PinocchioDynamics`) and the
per-lane linear solve of the law's D^-1 (:func:`solve_lanes`).

``aba(Q, V, T)`` is ``q'' = ABA(q, q', tau)`` per lane; ``drift_and_B(Q, V, T0)`` gives the drift ``a0 = ABA(q, q',
tau0)`` and ``B = M(q)^-1 S`` (q'' is affine in tau: ``q'' = a0 + B u``). One shared model over many lanes uses
Pinocchio's ``abaInParallel`` (at least :data:`PARALLEL_MIN_LANES` lanes); one lane binds the plain calls.
"""

from __future__ import annotations

from typing import Sequence, cast

import numpy as np
import pinocchio as pin

from ilcrun.loop.checks import apply_jump, state_reason
from ilcrun.loop.recorder import TrialRecord
from ilcrun.model.arm import dynamics_key, minverse

PARALLEL_MIN_LANES = 2  # fewer lanes: pin.aba / minverse; more (one shared model): abaInParallel on all lanes


def solve_lanes(D: np.ndarray, b: np.ndarray) -> np.ndarray:
    """D^-1 b per lane ((P, m, m), (P, m) or one lane (m, m), (m,)); NaN for a lane whose D is exactly singular, so
    that the lane stops as non-finite and the decoupling check reports where D lost rank (the other lanes go on)."""
    try:
        return np.linalg.solve(D, b[..., None])[..., 0]
    except np.linalg.LinAlgError:
        if D.ndim == 2:
            return np.full(b.shape, np.nan)
        out = np.full(b.shape, np.nan)
        for i in range(D.shape[0]):
            try:
                out[i] = np.linalg.solve(D[i], b[i])
            except np.linalg.LinAlgError:
                pass
        return out



# ---------------------------------------------------------------------------------------------------- dynamics
class PinocchioDynamics:
    """Forward dynamics of one Pinocchio model (shared by all lanes) or of one model per lane.

    ``aba(Q, V, T)`` -> (P, n) accelerations; ``drift_and_B(Q, V, T0)`` -> a0 (P, n), B = M^-1 S (P, n, m).
    """

    def __init__(self, arms: Sequence, threads: int = 1):
        self.arms = list(arms)
        a0 = self.arms[0]
        self.n, self.m = a0.n, a0.m
        self.act = a0.actuated_idx
        distinct = {id(a): a for a in self.arms}  # lanes often repeat one arm object
        self.shared = len({dynamics_key(a) for a in distinct.values()}) == 1
        self.P = len(self.arms)
        self.threads = max(1, int(threads))
        # fixed at construction, so that lanes dropping out of a batch do not change how the others are computed
        self.parallel = self.shared and self.P >= PARALLEL_MIN_LANES
        self._pool = None
        self._buffers: dict = {}
        self._datas = [a.model.createData() for a in self.arms] if not self.shared else None
        self._data = a0.model.createData() if self.shared else None
        self.E = np.zeros((self.m, 1, self.n))
        for i in range(self.m):
            self.E[i, 0, self.act[i]] = 1.0
        a_lo = int(self.act[0])
        contiguous = np.array_equal(self.act, np.arange(a_lo, a_lo + self.m))
        self._cols = slice(a_lo, a_lo + self.m) if contiguous else self.act  # a view of M^-1's columns when possible
        if self.shared and not self.parallel and self.P == 1:  # one lane: bind the plain calls (no per-step branching)
            model, data, cols = a0.model, self._data, self._cols
            aba, minv = pin.aba, minverse

            def aba1(Q, V, T):
                if Q.ndim == 1:
                    return aba(model, data, Q, V, T)
                return aba(model, data, Q[0], V[0], T[0])[None]

            def drift1(Q, V, T0):
                if Q.ndim == 1:
                    return aba(model, data, Q, V, T0), minv(model, data, Q)[:, cols]
                q = Q[0]
                return aba(model, data, q, V[0], T0[0])[None], minv(model, data, q)[:, cols][None]

            self.aba, self.drift_and_B = aba1, drift1  # type: ignore[method-assign]  # per-instance fast path

    def take(self, keep: np.ndarray) -> "PinocchioDynamics":
        new = object.__new__(PinocchioDynamics)
        new.__dict__.update(self.__dict__)
        new.arms = [a for a, k in zip(self.arms, keep) if k]
        new.P = len(new.arms)
        if not self.shared:
            assert self._datas is not None  # one data per arm when the lanes' models differ
            new._datas = [d for d, k in zip(self._datas, keep) if k]
        return new

    def _get_pool(self):
        if self._pool is None:
            self._pool = pin.ModelPool(self.arms[0].model, self.threads)
        return self._pool

    def _md(self, i):
        if self.shared:
            return self.arms[0].model, self._data
        assert self._datas is not None  # one data per arm when the lanes' models differ
        return self.arms[i].model, self._datas[i]

    def aba(self, Q, V, T):
        P = Q.shape[0]
        if self.parallel:
            out = np.empty((P, self.n))
            pin.abaInParallel(self.threads, self._get_pool(), Q.T, V.T, T.T, out.T)
            return out
        out = np.empty((P, self.n))  # one model per lane (one lane of a shared model is bound in __init__)
        for i in range(P):
            model, data = self._md(i)
            out[i] = pin.aba(model, data, Q[i], V[i], T[i])
        return out

    def drift_and_B(self, Q, V, T0):
        P, n, m = Q.shape[0], self.n, self.m
        if self.parallel:  # one batched call: the drift and, q'' being affine in tau, B = a(tau0 + S e_i) - a(tau0)
            buf = self._buffers.get(P)
            if buf is None:  # column blocks [drift, input 1, .., input m] of P lanes each, reused every step
                buf = self._buffers[P] = tuple(np.empty((1 + m, P, n)) for _ in range(4))
            Qs, Vs, Ts, As = buf
            Qs[:] = Q
            Vs[:] = V
            Ts[0] = T0
            np.add(T0, self.E, out=Ts[1:])
            pin.abaInParallel(self.threads, self._get_pool(), Qs.reshape(-1, n).T, Vs.reshape(-1, n).T,
                              Ts.reshape(-1, n).T, As.reshape(-1, n).T)
            a0 = As[0].copy()
            if m == 1:
                return a0, (As[1] - a0)[:, :, None]
            return a0, np.stack([As[1 + i] - a0 for i in range(m)], axis=-1)
        a0 = np.empty((P, n))  # one model per lane
        B = np.empty((P, n, m))
        for i in range(P):
            model, data = self._md(i)
            a0[i] = pin.aba(model, data, Q[i], V[i], T0[i])
            B[i] = minverse(model, data, Q[i])[:, self._cols]
        return a0, B

    def minv(self, i: int, q):
        model, data = self._md(i)
        return minverse(model, data, q)


def _narrowed(keep, K, cd, pd, lanes):
    """The lane constants, the controller's and the plant's dynamics and the lanes of the lanes still running
    (``keep``: a mask over the current ones); dynamics shared by plant and controller stay shared."""
    shared_dyn = pd is cd
    K, cd = K.take(keep), cd.take(keep)
    pd = cd if shared_dyn else pd.take(keep)
    return K, cd, pd, [l for l, kp in zip(lanes, keep) if kp]


class PinocchioTrials:
    """Trials of a :class:`ilcrun.loop.closed_loop.ClosedLoop` on its Pinocchio step (:meth:`ClosedLoop.step`, the
    numpy transcription of the module docstring of :mod:`ilcrun.loop.closed_loop`): sample by sample, every alive
    lane at once; a lane that leaves the divergence bounds drops out of the batch at that sample. One
    :class:`ilcrun.loop.recorder.TrialBackend`, like the compiled backend's ``CompiledTrials``."""

    def __init__(self, loop):
        self.loop = loop

    def run(self, Wall, c_all, tau_all, jumps, t, R: TrialRecord) -> None:
        """Fill ``R`` with every lane's samples (feedforward ``Wall`` (N, P, m), reference terms ``c_all``, external
        torques ``tau_all`` or None, state jumps ``{k: [(lane, Disturbance)]}``)."""
        loop = self.loop
        P0, N, n, p = len(loop.lanes), loop.N, loop.n, loop.p
        plant_D = R.Dp is not None
        tau_on = None if tau_all is None else cast(np.ndarray, tau_all.any(axis=(1, 2)))  # axes given: an array
        need_y2 = not loop.linear or not loop.consts.all_model

        alive = np.arange(P0)
        full = True
        K, cd, pd, lanes = loop.consts, loop.ctrl_dyn, loop.plant_dyn, loop.lanes
        X = np.zeros((P0, 2 * n))
        X[:, :n] = np.array([l.q0 for l in lanes], dtype=float)
        y2p = np.zeros((P0, p))
        # samples are kept in lists (cheaper than row writes) and written out per segment of constant lanes
        rec: list = []
        k0 = 0

        one = P0 == 1 and not cd.parallel   # a single lane runs on 1-D arrays (same arithmetic, fewer costs)
        if one:
            K, X, y2p = K.one(), X[0], y2p[0]
            c_rows, W_rows = list(c_all[:, 0]), list(Wall[:, 0])

        def flush(k_end):
            if not rec:
                return
            sl = slice(k0, k_end)

            def put(target, i):
                vals = np.asarray([r[i] for r in rec])
                target[sl, alive] = vals[:, None] if one else vals

            put(R.X, 0), put(R.A, 1), put(R.U, 2), put(R.D, 3)
            if R.Y is not None:
                put(R.Y, 4)
            if R.Dp is not None:
                put(R.Dp, 5)
            rec.clear()

        def bound(K) -> float:  # |x_i| <= b for every i: inside every divergence bound and envelope (cheap test)
            return min(float(np.min(np.minimum(K.q_max, K.dq_max))), K.env_bound())

        xb = bound(K)
        xb2 = xb * xb
        linear = loop.linear
        for k in range(N):
            if k in jumps:
                pos = {int(o): j for j, o in enumerate(alive)}
                X = X.copy()
                Xv = X.reshape(len(alive), 2 * n)  # a view: lane rows
                for i, d in jumps[k]:
                    if i in pos:
                        j = pos[i]
                        apply_jump(Xv[j], d, n, lambda q, j=j, pd=pd: pd.minv(j, q))
            # divergence bounds and safety envelope on the state at t_k (the start, after a jump, after each step): a
            # lane out of them stops here, its samples from k on stay NaN
            drop = None
            if not ((X @ X <= xb2) if one else (X.max() <= xb and X.min() >= -xb)):  # ||x|| <= b: every |x_i| <= b
                drop = np.zeros(len(alive), dtype=bool)
                Xv = X.reshape(len(alive), 2 * n)
                qm, dqm = np.atleast_1d(K.q_max), np.atleast_1d(K.dq_max)
                for j in range(len(alive)):
                    reason, viol = state_reason(Xv[j], n, qm[j], dqm[j], lanes[j].envelope, t[k])
                    if reason:
                        drop[j] = True
                        R.stop(int(alive[j]), t[k], reason, viol)
                if not drop.any():
                    drop = None
            if drop is not None:
                flush(k)
                k0 = k
                keep = ~drop
                if one:
                    break
                alive, X, y2p, full = alive[keep], X[keep], y2p[keep], False
                if not len(alive):
                    break
                K, cd, pd, lanes = _narrowed(keep, K, cd, pd, lanes)
                xb = bound(K)
                xb2 = xb * xb
            te = None
            if tau_on is not None and tau_on[k]:
                assert tau_all is not None  # tau_on is only set with tau_all
                te = tau_all[k, 0] if one else (tau_all[k] if full else tau_all[k, alive])
            if one:
                c_k, W_k = c_rows[k], W_rows[k]
            else:
                c_k = c_all[k] if full else c_all[k, alive]
                W_k = Wall[k] if full else Wall[k, alive]
            last = k == N - 1
            s = loop.step(X, y2p, W_k, c_k, K, te, lanes, cd, pd, integrate=not last, plant_D=plant_D)
            udrop = None
            if K.env_u_on and np.any(np.abs(s.u) > K.env_u):  # the envelope's input bound on what the plant receives
                U2 = s.u.reshape(len(alive), -1)
                udrop = np.zeros(len(alive), dtype=bool)
                for j in range(len(alive)):
                    env = lanes[j].envelope
                    viol = None if env is None else env.input_violation(U2[j], t[k])
                    if viol is not None:
                        udrop[j] = True
                        R.stop(int(alive[j]), t[k], viol.line(), viol)
            if udrop is not None and udrop.any():
                flush(k)
                k0 = k
                if one:
                    break
                keep = ~udrop
                sub = (X[keep], s.a[keep], s.u[keep], s.D[keep], None if linear else s.y[keep],
                       None if s.Dp is None else s.Dp[keep])
                nxt = None if last else s.x_next[keep]
                y2n = s.y2[keep] if need_y2 and not last else None
                alive, full = alive[keep], False
                if not len(alive):
                    break
                K, cd, pd, lanes = _narrowed(keep, K, cd, pd, lanes)
                xb = bound(K)
                xb2 = xb * xb
                rec.append(sub)
                if last or nxt is None:
                    break
                X = nxt
                if y2n is not None:
                    y2p = y2n
                continue
            rec.append((X, s.a, s.u, s.D, None if linear else s.y, s.Dp))
            if last:
                break
            X = s.x_next
            if need_y2:
                y2p = s.y2
        if rec:
            flush(k0 + len(rec))
