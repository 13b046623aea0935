"""The feedforward's parameterisation by a B-spline basis (``controller.learning.basis``; basis-function ILC).

Without a basis the feedforward is free at every sample, ``w in R^(N x m)``. With one it is ``w = Phi theta``: one
block per input, the same N x n_b design matrix for each of the m inputs (``theta in R^(n_b x m)``)::

    w_i(t_k) = sum_l B_l(t_k) theta_{l,i},   [Phi]_{k,l} = B_l(t_k),   k = 0 .. N-1,  l = 0 .. n_b-1

with ``B_l`` the B-splines of degree p (3: cubic) on the clamped uniform knot vector of the trial's grid,
``tau = (0 x (p+1), h, 2h, .., (n-1) h, T x (p+1))``, ``T = t_{N-1}`` the last sample, ``n = ceil(T / h_asked)``
intervals and the spacing used ``h = T / n <= h_asked`` (so that the knots divide the horizon), ``n_b = n + p``
coefficients per input. ``Phi`` is sparse (each row has at most p + 1 nonzeros: B-splines have support p + 1
intervals) and is evaluated by :meth:`scipy.interpolate.BSpline.design_matrix`. B-splines are nonnegative and sum to
one (partition of unity), so ``Phi theta`` lies between the smallest and the largest coefficient of each input (the
convex-hull property: a coefficient box is inside the same sample box), and constants are in the span.

Least-squares projection. ``theta(w) = argmin ||Phi theta - w||^2 = G^-1 Phi^T w`` with the Gram matrix
``G = Phi^T Phi`` (banded, bandwidth p, positive definite when every B-spline has samples in its support: the knot
spacing must be at least the grid step; factorised once by banded Cholesky, :func:`scipy.linalg.cholesky_banded`),
and the orthogonal projection onto the span ``P w = Phi G^-1 Phi^T w``. The learning rules of
:mod:`ilcrun.rules.base` use ``lift`` (``Phi theta``), ``restrict`` (``Phi^T z``, the adjoint: ``<Phi a, b> =
<a, Phi^T b>``) and ``gram_solve`` (``G^-1``); nothing dense in N is formed.
"""

from __future__ import annotations

import math

import numpy as np


class BasisError(ValueError):
    """The basis does not fit the grid (knot spacing below the step, or beyond the horizon)."""


class BSplineBasis:
    """``Phi`` of the module docstring on the grid ``t`` (equally spaced, from 0)."""

    kind = "bspline"

    def __init__(self, t: np.ndarray, knot_spacing: float, degree: int = 3):
        from scipy.interpolate import BSpline
        from scipy.linalg import cholesky_banded

        t = np.asarray(t, dtype=float)
        T = float(t[-1])
        h_asked = float(knot_spacing)
        if not (np.isfinite(h_asked) and h_asked > 0):
            raise BasisError(f"the knot spacing must be > 0 [s], got {h_asked:g}")
        if h_asked > T * (1 + 1e-12):
            raise BasisError(f"the knot spacing {h_asked:g} s is longer than the trial (its last sample is at "
                             f"t = {T:g} s); use at most {T:g} s")
        dt = float(t[1] - t[0]) if len(t) > 1 else T
        if h_asked < dt * (1 - 1e-12):
            raise BasisError(f"the knot spacing {h_asked:g} s is shorter than the grid step dt = {dt:g} s (the "
                             f"coefficients would not be determined by the samples); use at least {dt:g} s")
        p = int(degree)
        n = max(1, math.ceil(T / h_asked - 1e-9))
        self.degree, self.knot_spacing, self.intervals = p, h_asked, n
        self.spacing = T / n
        inner = np.linspace(0.0, T, n + 1)
        self.knots = np.concatenate([np.zeros(p), inner, np.full(p, T)])
        self.N = len(t)
        self.size = n + p  # n_b
        if self.size > self.N:
            raise BasisError(f"{self.size} coefficients per input for {self.N} samples; use a knot spacing of at "
                             f"least {(p + 1) * dt:g} s")
        self.Phi = BSpline.design_matrix(np.clip(t, 0.0, T), self.knots, p).tocsr()
        self.PhiT = self.Phi.T.tocsr()
        G = (self.PhiT @ self.Phi).tocsr()
        ab = np.zeros((p + 1, self.size))  # upper banded storage of G (bandwidth p): ab[p + i - j, j] = G[i, j]
        for d in range(p + 1):
            ab[p - d, d:] = G.diagonal(d)
        try:
            self._chol = cholesky_banded(ab, lower=False)
        except np.linalg.LinAlgError:
            raise BasisError(f"the Gram matrix of the basis is singular (knot spacing {h_asked:g} s, degree {p}); "
                             f"use a longer knot spacing") from None
        piv = np.abs(self._chol[p])
        if not piv.min() > 1e-8 * piv.max():
            raise BasisError(f"the Gram matrix of the basis is numerically singular (knot spacing {h_asked:g} s, "
                             f"degree {p}); use a longer knot spacing")

    # ------------------------------------------------------------------ maps
    def lift(self, theta: np.ndarray) -> np.ndarray:
        """``Phi theta``: (n_b, m) or (n_b, m, B) -> (N, m) or (N, m, B)."""
        th = np.asarray(theta, dtype=float)
        out = self.Phi @ th.reshape(self.size, -1)
        return np.asarray(out).reshape((self.N,) + th.shape[1:])

    def restrict(self, z: np.ndarray) -> np.ndarray:
        """``Phi^T z`` (the adjoint of :meth:`lift`): (N, m[, B]) -> (n_b, m[, B])."""
        z = np.asarray(z, dtype=float)
        out = self.PhiT @ z.reshape(self.N, -1)
        return np.asarray(out).reshape((self.size,) + z.shape[1:])

    def gram(self, theta: np.ndarray) -> np.ndarray:
        """``G theta = Phi^T Phi theta``."""
        return self.restrict(self.lift(theta))

    def gram_solve(self, b: np.ndarray) -> np.ndarray:
        """``G^-1 b`` (banded Cholesky)."""
        from scipy.linalg import cho_solve_banded

        b = np.asarray(b, dtype=float)
        x = cho_solve_banded((self._chol, False), b.reshape(self.size, -1))
        return x.reshape(b.shape)

    def coefficients(self, w: np.ndarray) -> np.ndarray:
        """``theta(w) = G^-1 Phi^T w``, the least-squares coefficients of ``w`` (N, m)."""
        return self.gram_solve(self.restrict(w))

    def project(self, w: np.ndarray) -> np.ndarray:
        """``P w = Phi G^-1 Phi^T w``, the orthogonal projection of ``w`` onto the span."""
        return self.lift(self.coefficients(w))

    def describe(self) -> dict:
        """What the result file records of the basis (``/law/basis``)."""
        return {
            "kind": self.kind,
            "degree": self.degree,
            "knot_spacing": self.knot_spacing,
            "knot_spacing_used": self.spacing,
            "intervals": self.intervals,
            "coefficients_per_input": self.size,
            "equation": "w_i(t_k) = sum_l B_l(t_k) theta_{l,i} (clamped uniform B-splines of the given degree; "
                        "w = Phi theta, one block per input)",
        }
