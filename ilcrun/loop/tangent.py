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
evaluated by one banded triangular solve (:class:`_Recursion`), its adjoint by the transposed solve (backwards in
time), a block of B vectors at once, stored column by column; ``G = U + L`` is summed once; and the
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


def _mv(M: np.ndarray, x: np.ndarray) -> np.ndarray:
    """out[b, k, a] = sum_i M[k, a, i] x[b, k, i]: M (K, A, I) per sample, x (B, K, I) a block of columns -> (B, K, A).
    One einsum per row of M (numpy's einsum over all indices at once is several times slower for A, B > 1), one
    broadcast product when I = 1."""
    if M.shape[2] == 1:
        return M[:, :, 0] * x[:, :, :1]
    out = np.empty(x.shape[:2] + (M.shape[1],))
    for a in range(M.shape[1]):
        out[:, :, a] = np.einsum("ki,bki->bk", M[:, a], x)
    return out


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
        """b: (B, M, d) C-contiguous, one right-hand side per leading index (overwritten); x of the same shape."""
        from scipy.linalg import lapack

        B, M, d = b.shape
        if M == 0:
            return b.copy()
        # (B, M d) in C order is the (M d, B) Fortran matrix LAPACK wants: no copy in, none out
        x, info = lapack.dtbtrs(self.ab, b.reshape(B, M * d).T, uplo="L", trans=trans, diag="U", overwrite_b=1)
        if info != 0:  # pragma: no cover - a unit-diagonal triangular system is never singular
            raise np.linalg.LinAlgError(f"dtbtrs info = {info}")
        return x.T.reshape(B, M, d)

    def forward(self, b: np.ndarray) -> np.ndarray:
        """(ds_1 .. ds_{N-1}) from (b_0 .. b_{N-2}): (B, N-1, d), one column per leading index."""
        return self._solve(b, "N")

    def adjoint(self, r: np.ndarray) -> np.ndarray:
        """(lam_1 .. lam_{N-1}) from (r_1 .. r_{N-1}): (B, N-1, d)."""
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
        # the tracked output's tangent (dy_k = Y^s_k ds_k + Y^w_k dw_k, position only): what the RMS of y_d - y sees
        self.Ys, self.Yw = np.ascontiguousarray(y_jac[:, :, 0, :d]), np.ascontiguousarray(y_jac[:, :, 0, d:])
        self.Us, self.Uw = np.ascontiguousarray(u_jac[:, :, :d]), np.ascontiguousarray(u_jac[:, :, d:])
        self.Ls, self.Lw = np.ascontiguousarray(dl[:, :, :d]), np.ascontiguousarray(dl[:, :, d:])
        self.rec = _Recursion(self.A)
        self.rest_residual = float(np.abs(s_val[:-1, :2 * n] - X[1:]).max()) if N > 1 else 0.0
        # the learned input's total tangent g = u + Lff e (what T is without a filter or with the filter on the
        # input): G^s_k = U^s_k + L^s_k, G^w_k = U^w_k + L^w_k, summed once here instead of at every application
        self.Gs, self.Gw = np.ascontiguousarray(self.Us + self.Ls), np.ascontiguousarray(self.Uw + self.Lw)
        self._Fw0 = np.ascontiguousarray(self.Fw[:-1])     # F^w_k, k = 0 .. N-2 (what drives ds_1 .. ds_{N-1})
        if law.qfilter is not None and law.qfilter.apply == "increment":  # T^T: [U; L]^T (y; Q^T y), one co-state
            self.ULs, self.ULw = np.concatenate([self.Us, self.Ls], axis=1), np.concatenate([self.Uw, self.Lw], axis=1)
        self._transposed: dict[str, np.ndarray] = {}

    # ---------------------------------------------------------------- pieces
    # Internally a block of B vectors is stored column by column, (B, N, .) in C order: each column is contiguous,
    # which is the Fortran (N d, B) matrix the banded solve takes (no copies), and the per-sample products are one
    # einsum over the block. The public methods take and return (N, m) or (N, m, B).
    @staticmethod
    def _cols(x: np.ndarray) -> np.ndarray:
        """(N, k, B) -> (B, N, k), C-contiguous."""
        return np.ascontiguousarray(np.moveaxis(x, -1, 0))

    @staticmethod
    def _out(y: np.ndarray, one: bool) -> np.ndarray:
        """(B, N, k) -> (N, k) when ``one``, else (N, k, B) (C-contiguous)."""
        return y[0] if one else np.ascontiguousarray(np.moveaxis(y, 0, -1))

    def _states_c(self, xc: np.ndarray) -> np.ndarray:
        """ds_k for k = 1 .. N-1, (B, N-1, d), from the columns dw (B, N, m) (ds_0 = 0)."""
        return self.rec.forward(_mv(self._Fw0, xc[:, :-1]))

    def _costates_c(self, rc: np.ndarray) -> np.ndarray:
        """lam_k = r_k + A_k^T lam_{k+1} (lam_N = 0) for k = 1 .. N-1, (B, N-1, d), from r_1 .. r_{N-1}."""
        return self.rec.adjoint(rc)

    def _tr(self, name: str) -> np.ndarray:
        """The per-sample transpose of the coefficient ``name`` (K, I, A), formed once."""
        got = self._transposed.get(name)
        if got is None:
            got = self._transposed[name] = np.ascontiguousarray(np.transpose(getattr(self, name), (0, 2, 1)))
        return got

    def _tangent_c(self, Ms: str, Mw: str, xc: np.ndarray, ds: np.ndarray | None = None) -> np.ndarray:
        """M^s_k ds_k + M^w_k dw_k for every k, (B, N, rows of M), from the columns dw (B, N, m); ``Ms``, ``Mw``
        name the coefficients (N, rows, d) and (N, rows, m)."""
        out = _mv(getattr(self, Mw), xc)
        if self.N > 1:
            ds = self._states_c(xc) if ds is None else ds
            out[:, 1:] += _mv(getattr(self, Ms)[1:], ds)
        return out

    def _adjoint_c(self, Ms: str, Mw: str, zc: np.ndarray) -> np.ndarray:
        """The transpose of :meth:`_tangent_c`: (M^w_k)^T z_k + (F^w_k)^T lam_{k+1}, lam the co-states of
        r_k = (M^s_k)^T z_k; (B, N, m) from the columns z (B, N, rows of M)."""
        out = _mv(self._tr(Mw), zc)
        if self.N > 1:
            lam = self._costates_c(_mv(self._tr(Ms)[1:], zc[:, 1:]))
            out[:, :-1] += _mv(self._tr("_Fw0"), lam)
        return out

    def _filter(self, x):
        return self.law.qfilter(x, self.dt) if self.law.qfilter is not None else x

    def _filter_T(self, x):
        return self.law.qfilter.adjoint(x, self.dt) if self.law.qfilter is not None else x

    # ---------------------------------------------------------------- T and T^T
    def apply(self, dw: np.ndarray) -> np.ndarray:
        """T dw for dw of shape (N, m) or (N, m, B)."""
        one = dw.ndim == 2
        if not self.law.feedforward:
            return dw
        xc = self._cols(dw[..., None] if one else dw)
        qf = self.law.qfilter
        if qf is None or qf.apply == "input":
            out = self._out(self._tangent_c("Gs", "Gw", xc), one)       # du + dl
            return out if qf is None else self._filter(out)
        ds = self._states_c(xc) if self.N > 1 else None
        du = self._out(self._tangent_c("Us", "Uw", xc, ds), one)
        return du + self._filter(self._out(self._tangent_c("Ls", "Lw", xc, ds), one))

    def apply_T(self, y: np.ndarray) -> np.ndarray:
        """T^T y (the adjoint: filter adjoint, then the time-reversed co-state scan)."""
        one = y.ndim == 2
        if not self.law.feedforward:
            return y
        qf = self.law.qfilter
        y3 = y[..., None] if one else y
        if qf is None or qf.apply == "input":
            return self._out(self._adjoint_c("Gs", "Gw", self._cols(self._filter_T(y3))), one)
        yu, yl = self._cols(y3), self._cols(self._filter_T(y3))
        # [U L] (du; dl) with yu on u and yl on the learned part: one co-state solve for both
        return self._out(self._adjoint_c("ULs", "ULw", np.concatenate([yu, yl], axis=2)), one)

    # ---------------------------------------------------------------- E = de/dw and E^T
    def error_tangent(self, dw: np.ndarray) -> np.ndarray:
        """E dw: the change of the learned error e (N, m) of the trial for a feedforward change dw (N, m) or
        (N, m, B) (a tangent rollout: the banded forward recursion)."""
        one = dw.ndim == 2
        return self._out(self._tangent_c("Es", "Ew", self._cols(dw[..., None] if one else dw)), one)

    def output_tangent(self, dw: np.ndarray) -> np.ndarray:
        """dy: the change of the trial's output y (N, p; position, as measured without noise) for a feedforward
        change dw (N, m) or (N, m, B); the tracking error y_d - y changes by -dy."""
        one = dw.ndim == 2
        return self._out(self._tangent_c("Ys", "Yw", self._cols(dw[..., None] if one else dw)), one)

    def error_adjoint(self, z: np.ndarray) -> np.ndarray:
        """E^T z (an adjoint rollout: the co-state recursion backwards in time); <E v, z> = <v, E^T z>."""
        one = z.ndim == 2
        return self._out(self._adjoint_c("Es", "Ew", self._cols(z[..., None] if one else z)), one)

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
