"""Output map y = h(q) = C q and the quantities of its input-output normal form.

For a mechanical system (1) with a position output the relative degree is r = 2::

    y     = C q                          = L_f^0 h(x)
    y'    = C q'                         = L_f^1 h(x)
    y''   = C q'' = C a0(x) + C M^-1 S u = L_f^2 h(x) + D(x) u

with ``a0(x)`` the drift acceleration of :mod:`ilcrun.model` and the decoupling matrix
``D(x) = dh/dq M^-1(q) S = C B(q)`` (m x m when p = m). Assumption 1 of the paper
(fixed relative degree) is that D(x) is invertible along the motion.
"""

from __future__ import annotations

import numpy as np

from .errors import ConfigError


class LinearOutput:
    relative_degree = 2

    def __init__(self, C: np.ndarray):
        self.C = np.atleast_2d(np.asarray(C, dtype=float))
        self.p, self.n = self.C.shape

    @classmethod
    def from_config(cls, out_cfg, n: int, m: int) -> "LinearOutput":
        rows = out_cfg.C
        if rows is not None and len({len(r) for r in rows}) > 1:
            raise ConfigError(f"output.C = {rows}: rows of different lengths {[len(r) for r in rows]}; must be p x n with n = {n} joints")
        C = np.ones((1, n)) if rows is None else np.asarray(rows, dtype=float)
        if C.ndim != 2 or C.shape[1] != n:
            raise ConfigError(f"output.C has shape {list(np.shape(C))}; must be p x n with n = {n} joints")
        if C.shape[0] != m:
            raise ConfigError(
                f"output.C has p = {C.shape[0]} rows but robot.actuated has m = {m} joints; "
                "the law needs a square decoupling matrix (p = m)"
            )
        if not np.all(np.isfinite(C)) or np.linalg.matrix_rank(C) < C.shape[0]:
            raise ConfigError(f"output.C = {C.tolist()}: rows must be finite and linearly independent (rank p = {C.shape[0]}), "
                              "else D(x) = C M^-1 S is singular")
        return cls(C)

    def lie_derivatives(self, q: np.ndarray, v: np.ndarray, a0: np.ndarray) -> np.ndarray:
        """[L_f^0 h, L_f^1 h, L_f^2 h] as a p x 3 array (time-major arrays broadcast too)."""
        return np.stack([q @ self.C.T, v @ self.C.T, a0 @ self.C.T], axis=-1)

    def decoupling(self, B: np.ndarray) -> np.ndarray:
        """D(x) = C M^-1(q) S given B = M^-1 S."""
        return self.C @ B
