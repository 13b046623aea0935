"""The Pinocchio side of the core's step: forward dynamics over lanes (:class:`PinocchioDynamics`) and the
per-lane linear solve of the law's D^-1 (:func:`solve_lanes`).

``aba(Q, V, T)`` is ``q'' = ABA(q, q', tau)`` per lane; ``drift_and_B(Q, V, T0)`` gives the drift ``a0 = ABA(q, q',
tau0)`` and ``B = M(q)^-1 S`` (q'' is affine in tau: ``q'' = a0 + B u``). One shared model over many lanes uses
Pinocchio's ``abaInParallel`` (at least :data:`PARALLEL_MIN_LANES` lanes); one lane binds the plain calls.
"""

from __future__ import annotations

from typing import Sequence

import numpy as np
import pinocchio as pin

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
