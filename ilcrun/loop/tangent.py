"""The tangent of one trial: the trial-to-trial map linearised on the trial's own sample grid, matrix-free.

Trial map. Learning is ``w_{j+1} = T(w_j)``: run the trial with feedforward ``w_j`` through the closed-loop core
(:class:`ilcrun.loop.closed_loop.ClosedLoop`), then ``w_{j+1} = Q[u_j + Lff_j e_j]`` (Q-filter on the input),
``u_j + Q[Lff_j e_j]`` (on the increment) or ``u_j + Lff_j e_j`` (no filter). About one recorded trial it is linearised
exactly as it runs: at every sample k the core's step ``s_{k+1} = F_k(s_k, w_k)`` (s = (q, q', y''_prev), the last
part only for ``loop: previous_step``) and the learned input ``g_k = u_k + Lff(D_k) e_k`` give, by
:meth:`ClosedLoop.jacobians` (central differences of the core's own step, all samples and directions as lanes of one
batched call)::

    ds_{k+1} = A_k ds_k + F^w_k dw_k,   ds_0 = 0           (every trial starts at x0)
    dg_k     = G^s_k ds_k + G^w_k dw_k,
    dg_k     = du_k + Lff_k de_k - D_k^-1 (dD_k) Lff_k e_k,   de_k = -sum_i Ups^ff_i dy_k^(i)

and ``dw_{j+1} = Q[dg]`` (or ``du + Q[d(Lff e)]``) with the real filtfilt at the trial's dt. The state recurrence is
evaluated by a chunked scan (sqrt(N) chunks swept together, then their carries), its adjoint by the same scan
backwards in time, and the
Q-filter's adjoint by :meth:`ilcrun.law.mixed.QFilter.adjoint`, so ``T`` and ``T^T`` are
:class:`scipy.sparse.linalg.LinearOperator`
s of size N m. No grid is chosen by the user.

The learning rules of :mod:`ilcrun.rules.base` use :class:`TrialMap` as their model of the plant (the lifted error
map E = de/dw and its adjoint on the controller's model's loop); the certificate of
:mod:`ilcrun.analysis.certificate` its spectral radius and norms.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    from ilcrun.loop.closed_loop import ClosedLoop
    from ilcrun.loop.problem import ILCProblem


class _Recursion:
    """The tangent recursion of one trial and its adjoint as one banded triangular system.

    ``ds_{k+1} = A_k ds_k + b_k`` (ds_0 = 0, k = 0 .. N-2) is ``L x = b`` for x = (ds_1, .., ds_{N-1}) with the
    block-bidiagonal ``L = I - subdiag(A_1, .., A_{N-2})`` (unit lower triangular, bandwidth 2d - 1), and the co-state
    recursion ``lam_k = r_k + A_k^T lam_{k+1}`` (lam_N = 0, k = N-1 .. 1) is ``L^T y = r`` with the same L. Both are
    one call of LAPACK's banded triangular solve (``dtbtrs``, forward or transposed substitution: the recursions
    themselves, O(N d^2) per right-hand side, no Python loop over time).
    """

    def __init__(self, A: np.ndarray):
        N, d = A.shape[0], A.shape[1]
        self.M, self.d = max(N - 1, 0), d
        kd = 2 * d - 1
        ab = np.zeros((kd + 1, self.M * d))   # ab[r - c, c] = L[r, c]; row 0 (the unit diagonal) is not read
        if self.M > 1:
            base = np.arange(1, self.M) * d
            for i in range(d):
                for j in range(d):
                    off = d + i - j                  # L[k d + i, (k - 1) d + j] = -A_k[i, j], k = 1 .. N-2
                    ab[off, base + i - off] = -A[1:self.M, i, j]
        self.ab = np.asfortranarray(ab)

    def _solve(self, b: np.ndarray, trans: str) -> np.ndarray:
        from scipy.linalg import lapack

        M, d, B = b.shape
        if M == 0:
            return b.copy()
        x, info = lapack.dtbtrs(self.ab, np.asfortranarray(b.reshape(M * d, B)), uplo="L", trans=trans, diag="U")
        if info != 0:  # pragma: no cover - a unit-diagonal triangular system is never singular
            raise np.linalg.LinAlgError(f"dtbtrs info = {info}")
        return np.ascontiguousarray(x).reshape(M, d, B)

    def forward(self, b: np.ndarray) -> np.ndarray:
        """(ds_1 .. ds_{N-1}) from (b_0 .. b_{N-2}), each (d, B)."""
        return self._solve(b, "N")

    def adjoint(self, r: np.ndarray) -> np.ndarray:
        """(lam_1 .. lam_{N-1}) from (r_1 .. r_{N-1})."""
        return self._solve(r, "T")


class TrialMap:
    """The linearised trial-to-trial map ``dw_j -> dw_{j+1}`` about one recorded trial (see the module docstring).

    The same pieces give the tangent of the trial itself, the lifted error map ``E = d e / d w`` of the learned
    (feedforward composite) error ``e_k = sum_i Ups^ff_i (y_d^(i) - y^(i))_k`` (:meth:`error_tangent`) and its adjoint
    ``E^T`` (:meth:`error_adjoint`): ``de_k = E^s_k ds_k + E^w_k dw_k`` with the state recursion above, and
    ``E^T z = (E^w)^T z + (F^w)^T lam`` with the co-states ``lam_k = (E^s_k)^T z_k + A_k^T lam_{k+1}`` (one banded
    triangular solve each). For a lifted plant ``y = G w`` with the error ``e = r - G w`` this is ``E = -G``.
    ``loop``: the closed loop linearised (default the experiment's, i.e. the simulated plant; the learning rules of
    :mod:`ilcrun.rules.base` pass the controller's model's loop)."""

    def __init__(self, problem: ILCProblem, ro, w: np.ndarray, noise: np.ndarray | None = None, disturbances=(),
                 loop: ClosedLoop | None = None):
        loop = problem.closed_loop() if loop is None else loop
        law = problem.law
        self.law, self.dt = law, problem.dt
        n, m, p = loop.n, loop.m, loop.p
        N = len(ro.t)
        self.N, self.m = N, m
        X = np.concatenate([ro.q, ro.dq], axis=1)
        Y2 = np.zeros((N, p))
        Y2[1:] = ro.y[:-1, :, 2]
        c = loop.reference_terms(0, noise)
        tau = None
        for dist in disturbances:
            if dist.kind == "torque":
                tau = np.zeros((N, n)) if tau is None else tau
                tau[dist.k:dist.k_end, dist.idx] += dist.delta
        jac = loop.jacobians(X, Y2, np.asarray(w, dtype=float), c, tau)
        d = loop.state_dim()
        self.d = d
        s_val, s_jac = jac["s"]
        u_val, u_jac = jac["u"]
        y_val, y_jac = jac["y"]
        D_val, D_jac = jac["D"]
        self.A = np.ascontiguousarray(s_jac[:, :, :d])          # (N, d, d)
        self.Fw = np.ascontiguousarray(s_jac[:, :, d:])         # (N, d, m)
        y_meas = y_val if noise is None else y_val + noise
        e = np.einsum("iab,kbi->ka", law.ups_ff, ro.y_d - y_meas)               # (N, m)
        de = -np.einsum("iab,kbiz->kaz", law.ups_ff, y_jac)                     # (N, m, nz)
        if law.ff_rule in ("paper", "arimoto"):
            Lff = law.L_ff(D_val)                                               # (N, m, m)
            inc = np.einsum("kab,kb->ka", Lff, e)
            dl = Lff @ de
            if law.ff_rule != "arimoto":  # d(D^-1) = -D^-1 dD D^-1:  d(Lff) e = -D^-1 dD (Lff e)
                dl = dl - np.linalg.solve(D_val, np.einsum("kabz,kb->kaz", D_jac, inc))
        else:  # a rule of ilcrun.rules uses E only (no Lff, no D^-1: it may cross D = 0); T has no Lff part
            dl = np.zeros_like(de)
        self.Es, self.Ew = np.ascontiguousarray(de[:, :, :d]), np.ascontiguousarray(de[:, :, d:])
        self.Us, self.Uw = u_jac[:, :, :d], u_jac[:, :, d:]
        self.Ls, self.Lw = dl[:, :, :d], dl[:, :, d:]
        self.rec = _Recursion(self.A)
        self.rest_residual = float(np.abs(s_val[:-1, :2 * n] - X[1:]).max()) if N > 1 else 0.0

    # ---------------------------------------------------------------- pieces
    def _states(self, dw):
        """ds_k for k = 0 .. N-1 (dw: (N, m, B))."""
        ds = np.zeros((self.N, self.d, dw.shape[-1]))
        if self.N > 1:
            ds[1:] = self.rec.forward(self.Fw[:-1] @ dw[:-1])
        return ds

    def _costates(self, r):
        """lam_k = r_k + A_k^T lam_{k+1} (lam_N = 0) for k = N-1 .. 1, returned as lam_{k} at index k (0 unused)."""
        lam = np.zeros_like(r)
        if self.N > 1:
            lam[1:] = self.rec.adjoint(r[1:])
        return lam

    def _filter(self, x):
        return self.law.qfilter(x, self.dt) if self.law.qfilter is not None else x

    def _filter_T(self, x):
        return self.law.qfilter.adjoint(x, self.dt) if self.law.qfilter is not None else x

    # ---------------------------------------------------------------- T and T^T
    def apply(self, dw: np.ndarray) -> np.ndarray:
        """T dw for dw of shape (N, m) or (N, m, B)."""
        one = dw.ndim == 2
        dw = dw[..., None] if one else dw
        if not self.law.feedforward:
            return dw[..., 0] if one else dw
        ds = self._states(dw)
        du = self.Us @ ds + self.Uw @ dw
        dl = self.Ls @ ds + self.Lw @ dw
        qf = self.law.qfilter
        if qf is None:
            out = du + dl
        elif qf.apply == "input":
            out = self._filter(du + dl)
        else:
            out = du + self._filter(dl)
        return out[..., 0] if one else out

    def apply_T(self, y: np.ndarray) -> np.ndarray:
        """T^T y (the adjoint: filter adjoint, then the time-reversed co-state scan)."""
        one = y.ndim == 2
        y = y[..., None] if one else y
        if not self.law.feedforward:
            return y[..., 0] if one else y
        qf = self.law.qfilter
        if qf is None:
            yu = yl = y
        elif qf.apply == "input":
            yu = yl = self._filter_T(y)
        else:
            yu, yl = y, self._filter_T(y)
        tr = lambda M: np.transpose(M, (0, 2, 1))  # noqa: E731
        r = tr(self.Us) @ yu + tr(self.Ls) @ yl                # (N, d, B): G^s_k^T y_k
        lam = self._costates(r)
        out = tr(self.Uw) @ yu + tr(self.Lw) @ yl
        out[:-1] += tr(self.Fw[:-1]) @ lam[1:]
        return out[..., 0] if one else out

    # ---------------------------------------------------------------- E = de/dw and E^T
    def error_tangent(self, dw: np.ndarray) -> np.ndarray:
        """E dw: the change of the learned error e (N, m) of the trial for a feedforward change dw (N, m) or
        (N, m, B) (a tangent rollout: the banded forward recursion)."""
        one = dw.ndim == 2
        dw = dw[..., None] if one else dw
        out = self.Es @ self._states(dw) + self.Ew @ dw
        return out[..., 0] if one else out

    def error_adjoint(self, z: np.ndarray) -> np.ndarray:
        """E^T z (an adjoint rollout: the co-state recursion backwards in time); <E v, z> = <v, E^T z>."""
        one = z.ndim == 2
        z = z[..., None] if one else z
        tr = lambda M: np.transpose(M, (0, 2, 1))  # noqa: E731
        lam = self._costates(tr(self.Es) @ z)
        out = tr(self.Ew) @ z
        out[:-1] += tr(self.Fw[:-1]) @ lam[1:]
        return out[..., 0] if one else out

    def operator(self, power: int = 1):
        """``T^power`` as a :class:`scipy.sparse.linalg.LinearOperator` on flattened (N m) vectors."""
        from scipy.sparse.linalg import LinearOperator

        N, m = self.N, self.m

        def mv(x):
            v = np.asarray(x, dtype=float).reshape(N, m, -1)
            for _ in range(power):
                v = self.apply(v)
            return v.reshape(N * m, -1).squeeze(-1) if np.ndim(x) == 1 else v.reshape(N * m, -1)

        def rmv(x):
            v = np.asarray(x, dtype=float).reshape(N, m, -1)
            for _ in range(power):
                v = self.apply_T(v)
            return v.reshape(N * m, -1).squeeze(-1) if np.ndim(x) == 1 else v.reshape(N * m, -1)

        return LinearOperator((N * m, N * m), matvec=mv, rmatvec=rmv, matmat=mv, rmatmat=rmv, dtype=float)
