"""The optimisation-based learning rules' trial maps linearised about one trial, matrix-free (issue 23, item 3).

Each rule of :mod:`ilcrun.rules.base` updates ``w_{j+1} = F[w_j + x(w_j, e_j)]`` (F: the configured Q-filter on the
input, ``w + Q[x]`` on the increment, or none). For fixed weights and the rule's model frozen at trial j (the
controller's model's lifted map ``E_m = de/dw`` about the recorded trial, :class:`ilcrun.loop.tangent.TrialMap` on
``problem.model_loop()``) the step ``x`` is linear in the learned error, and the error is linearised on the plant,
``de = E_p dw`` (the same :class:`TrialMap` on the simulated plant's loop). With ``G = E_m^T Q E_p + R`` (Q, S, R the
m x m weights of ``controller.learning`` at every sample) the step's derivative is::

    gradient:      dx = -beta G dw                                 (beta: the rule's, or 1/lambda_max(E_m^T Q E_m + R))
    norm_optimal:  dx = -H^-1 G dw,   H = E_m^T Q E_m + S + R       (H^-1 by conjugate gradients)
    model_free:    dx = -beta (Rev E_b Rev Q E_p + R) dw            (E_b: the plant's map about the probe rollout at
                                                                     the time mean wbar of w_j, Rev: time reversal)
    constrained:   dx_A = -dw_A,   H_FF dx_F = -(G dw)_F + H_FA dw_A  (active set A of the box frozen: the samples
                                                                     where the QP's solution lies on a bound; F the
                                                                     free rest)

With a feedforward basis ``w = Phi theta`` (``controller.learning.basis``, :mod:`ilcrun.law.basis`) the steps are
the same restricted to the span: norm_optimal ``dx = -Phi (Phi^T H Phi)^-1 Phi^T G dw`` (the inner solve in the
coefficients), gradient and model_free ``dx = -beta P G dw`` with ``P = Phi (Phi^T Phi)^-1 Phi^T`` the projection onto
the span (beta: auto from the largest eigenvalue of ``P (E_m^T Q E_m + R) P`` in the metric ``Phi^T Phi``, as the rule
computes it); the constrained rule with a basis (a box on the coefficients) is not linearised.

so ``dw_{j+1} = C F[dw + dx]`` (``dw + Q[dx]`` on the increment), with ``C`` the mask of samples the constrained rule's
final clip leaves free. Its transpose follows term by term (``G^T = E_p^T Q E_m + R``, H symmetric, the filter's
adjoint :meth:`ilcrun.law.mixed.QFilter.adjoint`). With no model error and no filter ``E_p = E_m`` and the
norm-optimal map is ``H^-1 S`` (symmetric positive definite for a scalar S, every eigenvalue in (0, 1)).

What is left out: the change of the frozen model ``E_m`` with ``w`` (second derivatives of the loop, multiplied by the
error e_j), and for model_free the change of the probe's linearisation point with ``w`` and of the probe amplitude
(the finite difference is taken as exact). The tests check the map against finite differences of the real update.

:class:`RuleMap` has the interface of :class:`TrialMap` that the certificate uses (``N``, ``m``, ``apply``,
``apply_T``, ``operator``, ``output_tangent``); maps of at most DENSE_MAX unknowns are formed densely once (one
batched application to the unit vectors). ``rule`` is the experiment's :class:`ilcrun.rules.base.Rule`
(duck-typed here: analysis and rules are independent layers).
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from ilcrun.loop.tangent import TrialMap

if TYPE_CHECKING:
    from ilcrun.loop.problem import ILCProblem

#: relative residual of the inner conjugate-gradient solves with H (and H_FF), and their largest iteration count
INNER_TOL = 1e-8
INNER_MAX = 200
#: power iterations for beta: auto (as the rule does)
POWER_ITERATIONS = 20
#: |w| >= limit (1 - ACTIVE_TOL) counts as on the bound
ACTIVE_TOL = 1e-9
#: maps of at most this many unknowns (N m) are formed as a dense matrix once (every unit vector one column of one
#: batched application, the inner solves batched too); larger ones stay matrix-free
DENSE_MAX = 1500
#: larger norm-optimal and constrained maps (each application an inner solve of up to INNER_MAX tangent and adjoint
#: rollouts, minutes on a 10001-sample grid) limit their inner solves to LARGE_INNER_MAX iterations to LARGE_INNER_TOL:
#: an approximate map (said in a note), so that the certificate of a run stays within about a minute
LARGE_INNER_MAX = 30
LARGE_INNER_TOL = 1e-5


def _cg(op, b: np.ndarray, tol: float = INNER_TOL, maxiter: int = INNER_MAX) -> np.ndarray:
    """x with op(x) = b (op symmetric positive definite) by conjugate gradients on (N, m, B) blocks (per column)."""
    x = np.zeros_like(b)
    r = b.copy()
    p = r.copy()
    rr = np.sum(r * r, axis=(0, 1))
    bb = np.where(rr > 0, rr, 1.0)
    for _ in range(maxiter):
        if np.all(rr <= tol ** 2 * bb):
            break
        hp = op(p)
        php = np.sum(p * hp, axis=(0, 1))
        a = np.where(php > 0, rr / np.where(php > 0, php, 1.0), 0.0)
        x += a * p
        r -= a * hp
        rr_new = np.sum(r * r, axis=(0, 1))
        p = r + np.where(rr > 0, rr_new / np.where(rr > 0, rr, 1.0), 0.0) * p
        rr = rr_new
    return x


class RuleMap:
    """``dw_j -> dw_{j+1}`` of one optimisation-based rule about a recorded trial (module docstring)."""

    def __init__(self, problem: ILCProblem, rule, ro, w: np.ndarray, j: int, disturbances=(),
                 plant_map: TrialMap | None = None, w_next: np.ndarray | None = None):
        self.rule, self.name, self.law, self.dt = rule, rule.name, problem.law, problem.dt
        w = np.asarray(w, dtype=float)
        self.Ep = TrialMap(problem, ro, w, ro.noise, disturbances) if plant_map is None else plant_map
        self.N, self.m = self.Ep.N, self.Ep.m
        self.Q, self.S, self.R = (np.asarray(rule.Q, float), np.asarray(rule.S, float), np.asarray(rule.R, float))
        self.notes: list[str] = []
        self.basis = getattr(problem, "basis", None)
        #: why this rule cannot be linearised here (None: it can); the certificate then says "not certified"
        self.unsupported: str | None = None
        if self.basis is not None and self.name == "constrained":
            self.unsupported = ("the constrained rule with a feedforward basis (a box on the B-spline coefficients) "
                                "is not linearised")
            self.dense: np.ndarray | None = None
            self.approximate = False
            return
        if self.basis is not None:
            self.notes.append(f"the update linearised in the span of the feedforward basis ({self.basis.size} "
                              "B-splines per input)")
        self.Em = None
        if self.name != "model_free":
            self.Em = TrialMap(problem, ro, w, ro.noise, disturbances, loop=problem.model_loop())
        self.beta = None if rule.beta is None else float(rule.beta)
        if self.name == "gradient" and self.beta is None:
            self.beta = 1.0 / self._largest_eigenvalue()
        self.Eb = None
        if self.name == "model_free":
            wbar = np.broadcast_to(w.mean(axis=0), w.shape).copy()
            probe = problem.simulate(wbar, list(disturbances), f"iteration {j}, model_free probe (certificate)",
                                     noise=problem.probe_noise(j, 0), check=False)
            self.Eb = TrialMap(problem, probe, wbar, probe.noise, disturbances)
            self.notes.append("model_free linearised with its finite-difference gradient taken as exact: "
                              "-Rev E_b Rev Q e with E_b the plant's map about the probe rollout at the time mean "
                              "of w_j")
        self.free = None      # constrained: True where the QP's solution is off the bounds (frozen active set)
        self.clip_free = None  # constrained: True where the final clip leaves the sample free
        if self.name == "constrained":
            lim = np.asarray(rule.u_lim, dtype=float)[None, :]
            x = rule.raw_step(problem, ro, j)
            self.free = np.abs(w + x) < lim * (1 - ACTIVE_TOL)
            nxt = rule.update(problem, ro, j) if w_next is None else w_next
            self.clip_free = np.abs(nxt) < lim * (1 - ACTIVE_TOL)
            act = 1.0 - self.free.mean()
            self.notes.append(f"constrained: active set frozen at trial {j} ({100 * act:.3g} % of the samples on a "
                              "bound); the linearised map holds while it does not change")

        self.unit_eigenvalues = 0   # eigenvalues equal to 1 (set by the certificate's spectral radius)
        self.dense = None
        self.inner = (INNER_TOL, INNER_MAX)
        self.approximate = False    # inner solves limited (a large map): the certificate uses fewer products too
        if self.N * self.m > DENSE_MAX and self.name in ("norm_optimal", "constrained"):
            self.inner, self.approximate = (LARGE_INNER_TOL, LARGE_INNER_MAX), True
            self.notes.append(f"approximate map: {self.N * self.m} unknowns (more than {DENSE_MAX}), so each inner "
                              f"solve with H is limited to {LARGE_INNER_MAX} conjugate-gradient iterations (relative "
                              f"residual {LARGE_INNER_TOL:g}) and the spectral radius and the fixed point to fewer "
                              "products: their digits beyond the second are not to be trusted")
        if self.N * self.m <= DENSE_MAX:
            n = self.N * self.m
            self.dense = self.apply(np.eye(n).reshape(self.N, self.m, n)).reshape(n, n)

    # ------------------------------------------------------------ pieces
    def _Qm(self, z, M=None):
        M = self.Q if M is None else M
        return np.einsum("ab,kbz->kaz", M, z)

    def _H(self, v):
        """(E_m^T Q E_m + S + R) v."""
        assert self.Em is not None
        return self.Em.error_adjoint(self._Qm(self.Em.error_tangent(v))) + self._Qm(v, self.S + self.R)

    def _largest_eigenvalue(self) -> float:
        """lambda_max(E_m^T Q E_m + R) by power iteration from the same start as the rule (rules.base)."""
        assert self.Em is not None
        rng = np.random.default_rng(0)
        B = self.basis
        lam = 0.0
        if B is not None:  # of P (E^T Q E + R) P in the metric Phi^T Phi, from the rule's start (rules.base)
            th = rng.standard_normal((B.size, self.m))[..., None]
            for _ in range(POWER_ITERATIONS):
                th = th / np.sqrt(float(np.sum(th * B.gram(th))))
                dw = B.lift(th)
                hv = B.restrict(self.Em.error_adjoint(self._Qm(self.Em.error_tangent(dw))) + self._Qm(dw, self.R))
                lam = float(np.sum(th * hv))
                th = B.gram_solve(hv)
            return lam
        v = rng.standard_normal((self.N, self.m))[..., None]
        for _ in range(POWER_ITERATIONS):
            v = v / np.linalg.norm(v)
            hv = self.Em.error_adjoint(self._Qm(self.Em.error_tangent(v))) + self._Qm(v, self.R)
            lam = float(np.sum(v * hv))
            v = hv
        return lam

    def _G(self, v):
        """G v = E_m^T Q E_p v + R v (model_free: Rev E_b Rev Q E_p v + R v)."""
        de = self._Qm(self.Ep.error_tangent(v))
        if self.name == "model_free":
            assert self.Eb is not None
            return self.Eb.error_tangent(de[::-1])[::-1] + self._Qm(v, self.R)
        assert self.Em is not None
        return self.Em.error_adjoint(de) + self._Qm(v, self.R)

    def _G_T(self, y):
        """G^T y."""
        if self.name == "model_free":
            assert self.Eb is not None
            z = self.Eb.error_adjoint(y[::-1])[::-1]
        else:
            assert self.Em is not None
            z = self.Em.error_tangent(y)
        return self.Ep.error_adjoint(self._Qm(z, self.Q.T)) + self._Qm(y, self.R.T)

    def _H_free_inv(self, r):
        """K r = P (P H P)^-1 P r (P: the free samples; all samples outside the constrained rule)."""
        tol, maxiter = self.inner
        B = self.basis
        if B is not None:  # Phi (Phi^T H Phi)^-1 Phi^T r: the solve in the coefficients
            return B.lift(_cg(lambda th: B.restrict(self._H(B.lift(th))), B.restrict(r), tol, maxiter))
        if self.free is None:
            return _cg(self._H, r, tol, maxiter)
        P = self.free[..., None].astype(float)
        return _cg(lambda v: P * self._H(P * v), P * r, tol, maxiter)

    # ------------------------------------------------------------ the raw step's derivative and its transpose
    def _raw(self, dw):
        """d(w + x): dw + dx."""
        if self.name in ("gradient", "model_free"):
            assert self.beta is not None
            g = self._G(dw)
            return dw - self.beta * (g if self.basis is None else self.basis.project(g))
        if self.name == "norm_optimal":
            return dw - self._H_free_inv(self._G(dw))
        assert self.free is not None
        P = self.free[..., None].astype(float)
        return P * (dw + self._H_free_inv(-self._G(dw) + self._H((1 - P) * dw)))

    def _raw_T(self, y):
        if self.name in ("gradient", "model_free"):
            assert self.beta is not None
            return y - self.beta * self._G_T(y if self.basis is None else self.basis.project(y))
        if self.name == "norm_optimal":
            return y - self._G_T(self._H_free_inv(y))
        assert self.free is not None
        P = self.free[..., None].astype(float)
        k = self._H_free_inv(P * y)
        return P * y - self._G_T(k) + (1 - P) * self._H(k)

    # ------------------------------------------------------------ T and T^T
    def _dense(self, M: np.ndarray, v: np.ndarray) -> np.ndarray:
        one = v.ndim == 2
        x = v.reshape(self.N * self.m, -1)
        out = (M @ x).reshape(self.N, self.m, -1)
        return out[..., 0] if one else out

    def apply(self, dw: np.ndarray) -> np.ndarray:
        if self.dense is not None:
            return self._dense(self.dense, dw)
        one = dw.ndim == 2
        dw = dw[..., None] if one else dw
        raw = self._raw(dw)
        qf = self.law.qfilter
        if qf is None:
            out = raw
        elif qf.apply == "input":
            out = qf(raw, self.dt)
        else:
            out = dw + qf(raw - dw, self.dt)
        if self.clip_free is not None:
            out = out * self.clip_free[..., None]
        return out[..., 0] if one else out

    def apply_T(self, y: np.ndarray) -> np.ndarray:
        if self.dense is not None:
            return self._dense(self.dense.T, y)
        one = y.ndim == 2
        y = y[..., None] if one else y
        if self.clip_free is not None:
            y = y * self.clip_free[..., None]
        qf = self.law.qfilter
        if qf is None:
            out = self._raw_T(y)
        elif qf.apply == "input":
            out = self._raw_T(qf.adjoint(y, self.dt))
        else:
            fy = qf.adjoint(y, self.dt)
            out = y - fy + self._raw_T(fy)
        return out[..., 0] if one else out

    def output_tangent(self, dw: np.ndarray) -> np.ndarray:
        return self.Ep.output_tangent(dw)

    def operator(self, power: int = 1):
        return TrialMap.operator(self, power)  # type: ignore[arg-type]  # the same LinearOperator wrapper
