"""Convergence certificate: the trial-to-trial map linearised on the trial's own sample grid, matrix-free.

Pointwise factors (along each rollout; gains from the controller's model's D(x), the plant's D_plant(x)
where they differ)::

    rho_ff(t) = || I - Lff(t) Ups^ff_r D_plant(x(t)) ||_2          (= |1 - Gamma_ff eps| for the rule (6))
    rho_fb(t) = || (I + Lfb(t) Ups^fb_r D_plant(x(t)))^-1 ||_2      (= 1/|1 + Gamma_fb Ups_r| for the rule (6))

Trial map. Learning is ``w_{j+1} = T(w_j)``; about one recorded trial, ``T`` and ``T^T`` are the matrix-free
linearisation of :class:`ilcrun.loop.tangent.TrialMap` (the core's own step Jacobians at every sample, a chunked
scan forward and its adjoint backwards, the Q-filter and its adjoint), :class:`scipy.sparse.linalg.LinearOperator`
s of size N m on the trial's own grid; see :mod:`ilcrun.loop.tangent` for the equations.

Numbers: the spectral radius ``rho(T)`` (ARPACK ``eigs``, largest magnitude; without a Q-filter the map is causal,
block lower triangular, and rho is the largest eigenvalue of its m x m diagonal blocks, exactly), the largest singular
value
``sigma_max = ||T||_2`` (``svds``) and the transient bound ``growth = max_{1<=j<=J} ||T^j||_2`` (power iteration on
``(T^j)^T T^j`` at j = 1, 2, 4, ..., J, warm-started; each value is a lower bound that is tight to a few %).

Verdicts: ``diverges`` (the trial diverged, the final equilibrium is unstable in closed loop, or rho >= 1);
``explosive transient`` (growth > GROWTH_LIMIT = 10 within the configured iterations, or beyond them while ||T^j|| is
still growing at J, up to GROWTH_HORIZON = 64); ``converges`` otherwise (``converges (monotone)`` when sigma_max < 1:
every update is smaller than the previous one); ``no learning`` when feedforward learning is off (T = I);
``not certified`` when the map contracts but no final equilibrium was found (the end state's stability is unknown).
sigma_max and the growth values are power-iteration lower bounds (within about 1 % of the dense values in tests).

The optimisation-based rules norm_optimal, gradient and constrained (:mod:`ilcrun.rules.base`) are certified with their
own update linearised (:class:`RuleMap`, given the rule); model_free (probe rollouts) is ``not certified``.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np

from ilcrun.loop.tangent import TrialMap

if TYPE_CHECKING:
    from ilcrun.loop.problem import ILCProblem

GROWTH_LIMIT = 10.0
GROWTH_HORIZON = 64  # iterations looked at beyond the configured ones while ||T^j|| is still growing


def pointwise_factors(law, D: np.ndarray, D_plant: np.ndarray | None = None) -> dict:
    """rho_ff, rho_fb and the D range for one rollout's recorded D (N x m x m, NaN after a divergence)."""
    ok = np.isfinite(D).all(axis=(1, 2))
    Dk = D[ok]
    Dp = Dk if D_plant is None else D_plant[ok]
    m = D.shape[1]
    I = np.eye(m)
    if not len(Dk):
        nan = float("nan")
        return dict(D_min=nan, D_max=nan, D_sign=0, rho_ff_max=nan, rho_fb_max=nan)
    if m == 1:
        dvals = Dk[:, 0, 0]
        dmin, dmax = float(dvals.min()), float(dvals.max())
        sign = int(np.sign(dmin)) if np.sign(dmin) == np.sign(dmax) else 0
    else:
        sv = np.linalg.svd(Dk, compute_uv=False)
        det = np.linalg.det(Dk)
        dmin, dmax = float(sv[:, -1].min()), float(sv[:, 0].max())
        sign = int(np.sign(det.min())) if np.sign(det.min()) == np.sign(det.max()) else 0
    Lff = law.L_ff(Dk)
    rff = np.linalg.norm(I - Lff @ law.ups_ff[law.r] @ Dp, 2, axis=(1, 2))
    if law.feedback and law.fb_kind == "paper":  # pd / state feedback: no Lfb on the relative-degree channel
        Lfb = np.stack([law.L_fb(d) for d in Dk]) if m > 1 else law.scale_fb * law.ups_fb[law.r] / Dk * law.Ur_fb_inv
        rfb = np.linalg.norm(np.linalg.inv(I + Lfb @ law.ups_fb[law.r] @ Dp), 2, axis=(1, 2))
    else:
        rfb = np.ones(len(Dk))
    return dict(D_min=dmin, D_max=dmax, D_sign=sign, rho_ff_max=float(rff.max()), rho_fb_max=float(rfb.max()))


def spectral_radius(tm, tol: float = 1e-6, max_restarts: int = 12, ncv: int = 40, k: int = 4) -> tuple[float, str]:
    """rho(T) by ARPACK (largest magnitude, ``k`` Ritz values, ``ncv`` Lanczos vectors); returns (rho, how)."""
    from scipy.sparse.linalg import ArpackNoConvergence, eigs

    n = tm.N * tm.m
    rng = np.random.default_rng(0)
    v0 = rng.standard_normal(n)
    try:
        vals = eigs(tm.operator(), k=min(k, n - 2), which="LM", tol=tol, ncv=min(n - 1, ncv), maxiter=max_restarts,
                    v0=v0, return_eigenvectors=False)
        return float(np.max(np.abs(vals))), "ARPACK eigs"
    except ArpackNoConvergence as exc:
        if len(exc.eigenvalues):
            return float(np.max(np.abs(exc.eigenvalues))), "ARPACK eigs, not converged (a highly non-normal map)"
        return float("nan"), "ARPACK eigs, not converged (a highly non-normal map)"


def norm_power(tm: TrialMap, power: int, v: np.ndarray, iters: int = 4) -> tuple[float, np.ndarray]:
    """A lower bound of ||T^power||_2 by ``iters`` power iterations on (T^j)^T T^j from block v (N, m, B)."""
    for _ in range(iters):
        v, _ = np.linalg.qr(v.reshape(tm.N * tm.m, -1))
        v = v.reshape(tm.N, tm.m, -1)
        y = v
        for _ in range(power):
            y = tm.apply(y)
        est = float(np.linalg.norm(y.reshape(tm.N * tm.m, -1), 2))
        z = y
        for _ in range(power):
            z = tm.apply_T(z)
        v = z
    return est, v


@dataclass
class Certificate:
    verdict: str
    spectral_radius: float
    sigma_max: float
    growth: float
    growth_iterations: int
    samples: int
    dt: float
    about: str
    growth_curve: np.ndarray | None = None   # (j, ||T^j|| lower bound) pairs
    notes: list[str] = field(default_factory=list)

    def summary(self) -> str:
        if self.verdict == "diverges" and not np.isfinite(self.spectral_radius):
            return f"diverges: {'; '.join(self.notes)}"
        if self.verdict == "not certified" and not np.isfinite(self.spectral_radius):  # a rule it does not linearise
            return (
                "not certified: no spectral radius (the certificate linearises the paper's and the arimoto update only)"
            )
        return (
            f"{self.verdict}: spectral radius {self.spectral_radius:.4g}, largest singular value {self.sigma_max:.4g}, "
            f"max_j<={self.growth_iterations} ||T^j|| = {self.growth:.3g}"
        )

    def explanation(self) -> str:
        """One line saying why the verdict is what it is."""
        if self.verdict.startswith("converges"):
            if self.sigma_max < 1:
                return "every learning update is smaller than the previous one (||T|| < 1)"
            return (f"updates shrink asymptotically (rho < 1) and grow at most {self.growth:.3g}x within "
                    f"{self.growth_iterations} iterations (limit {GROWTH_LIMIT:g})")
        if self.verdict == "not certified":
            note = next((n for n in self.notes if n.startswith("not certified: ")), "not certified")
            return note.removeprefix("not certified: ")
        if self.verdict == "no learning":
            return "feedforward learning is off: every trial repeats the first, nothing converges or grows"
        if self.verdict == "explosive transient":
            return (f"rho < 1, but an input perturbation can grow {self.growth:.3g}x within {self.growth_iterations} "
                    f"iterations (limit {GROWTH_LIMIT:g})")
        return "; ".join(self.notes) or "diverges"


def certify(problem: ILCProblem, ro, w: np.ndarray, stability=None, iterations: int | None = None, about: str = "",
            noise: np.ndarray | None = None, disturbances=(), equilibrium_problem: str = "",
            rule=None) -> Certificate:
    """Verdict on learning convergence about rollout ``ro`` run with feedforward ``w`` (module docstring).
    ``rule``: the optimisation-based rule of the experiment (:class:`ilcrun.rules.base.Rule`; its map is linearised
    by :class:`RuleMap`), None for the paper's and the arimoto rule."""
    J = int(iterations if iterations is not None else problem.iterations) or 1
    notes = []
    N = len(ro.t)
    if ro.diverged:
        viol = getattr(ro, "violation", None)
        notes.append(
            f"{about or 'the linearisation trial'} itself diverges at t = {ro.diverged_at:.3f} s under this law"
            if viol is None else f"{about or 'the linearisation trial'} itself {viol.line()} under this law")
    if stability is not None and not stability.stable_closed:
        notes.append(
            f"the final equilibrium is unstable in closed loop (max |z| = "
            f"{np.abs(stability.eig_closed_discrete).max():.6g} per step)"
        )
    if ro.diverged:
        return Certificate("diverges", float("nan"), float("nan"), float("nan"), J, N, problem.dt, about, notes=notes)
    if not problem.law.feedforward:
        notes.append("feedforward learning is off: the trial map is the identity, every trial repeats the first")
        return Certificate("no learning", 1.0, 1.0, 1.0, J, N, problem.dt, about, np.array([[1, 1.0]]), notes)
    if problem.law.ff_rule in RULE_MAP_RULES and rule is not None and getattr(rule, "name", "") == problem.law.ff_rule:
        return _certify_rule(problem, ro, w, rule, stability, J, about, noise, disturbances, equilibrium_problem,
                             notes)
    if problem.law.ff_rule not in ("paper", "arimoto"):
        notes.append(
            f"not certified: the certificate linearises the paper's and the arimoto update; the "
            f"{problem.law.ff_rule} rule's own argument (ilcrun.rules) is monotone convergence for a linear plant, "
            "which this nonlinear loop is not"
        )
        return Certificate("not certified", float("nan"), float("nan"), float("nan"), J, N, problem.dt, about,
                           notes=notes)
    if any(d.kind == "impulse" for d in disturbances):
        notes.append("impulse disturbances of this trial are taken as fixed (their dependence on q is not linearised)")
    tm = TrialMap(problem, ro, w, noise, disturbances)
    if problem.law.qfilter is None:  # causal map: block lower triangular, its eigenvalues are the diagonal blocks'
        diag = tm.Uw + tm.Lw
        rho = float(np.max(np.abs(np.linalg.eigvals(diag))))
        how = "exact"
        notes.append("no Q-filter: the trial map is causal (block lower triangular), so its eigenvalues are those of "
                     "the m x m blocks dw_{j+1}(t_k)/dw_j(t_k); the transient bound decides")
    else:
        rho, how = spectral_radius(tm)
    rng = np.random.default_rng(1)
    v = rng.standard_normal((tm.N, tm.m, 2))
    curve = []
    j = 1
    js = []
    while j < J:
        js.append(j)
        j *= 2
    js.append(J)
    smax = None
    for j in js:
        est, v = norm_power(tm, j, v, iters=6 if j == 1 else 3)
        if j == 1:
            smax = est
        curve.append((j, est))
    assert smax is not None  # js starts at j = 1
    # still growing at J (the last value is the largest and above 1): look further, up to GROWTH_HORIZON iterations,
    # so that the verdict does not depend on how few iterations happen to be configured
    while curve[-1][1] >= max(c[1] for c in curve) and curve[-1][1] > 1.0 and curve[-1][1] <= GROWTH_LIMIT \
            and curve[-1][0] < GROWTH_HORIZON:
        j = min(2 * curve[-1][0], GROWTH_HORIZON)
        est, v = norm_power(tm, j, v, iters=3)
        curve.append((j, est))
    if curve[-1][0] > J:
        notes.append(f"||T^j|| still grows at the configured J = {J}: looked up to j = {curve[-1][0]} "
                     f"(||T^{curve[-1][0]}|| = {curve[-1][1]:.3g})")
    J_seen = max(J, curve[-1][0])
    growth = max(c[1] for c in curve)
    if not np.isfinite(rho):  # no Ritz value converged (a highly non-normal map): estimate from the growth rate
        rho = curve[-1][1] ** (1.0 / curve[-1][0])
        how += (f"; estimated as ||T^{curve[-1][0]}||^(1/{curve[-1][0]}), the per-trial growth rate over "
                f"{curve[-1][0]} iterations (an estimate, not a bound)")
    if how not in ("ARPACK eigs", "exact"):
        notes.append(f"spectral radius from {how}")
    if rho >= 1.0:
        notes.append(f"spectral radius {rho:.4g} >= 1: some input direction is amplified every trial"
                     if how in ("ARPACK eigs", "exact") else
                     f"growth rate {rho:.4g} >= 1 per trial over {curve[-1][0]} iterations: updates keep growing")
    if noise is not None:
        notes.append("with measurement noise the map is linearised about one noisy trial: it says whether the learning "
                     "dynamics contract, not how far the noise itself keeps the updates from shrinking")
    if stability is None and equilibrium_problem:
        notes.append(f"not certified: {equilibrium_problem}; without the final equilibrium the end state's stability "
                     "is unknown (an unreachable y_f cannot be learned)")
    if rho >= 1.0 or (stability is not None and not stability.stable_closed):
        verdict = "diverges"
    elif growth > GROWTH_LIMIT:
        verdict = "explosive transient"
        notes.append(
            f"an input perturbation can grow {growth:.3g}x within {J_seen} iterations (limit {GROWTH_LIMIT:g})"
        )
    else:
        verdict = "converges" + (" (monotone)" if smax < 1 else "")
    if verdict.startswith("converges") and stability is None and equilibrium_problem:
        verdict = "not certified"
    return Certificate(verdict, rho, float(smax), float(growth), J_seen, N, problem.dt, about,
                       np.array(curve, dtype=float), notes)


#: the optimisation-based rules whose update the certificate linearises (:class:`RuleMap`); model_free's probe
#: rollouts are not linearised
RULE_MAP_RULES = ("norm_optimal", "gradient", "constrained")
#: at most this many unknowns (coefficients x inputs): the rule's map is formed as a matrix (exact eigenvalues, norms)
DENSE_MAX = 400


class RuleMap:
    """The trial map of an optimisation-based rule (:mod:`ilcrun.rules.base`) linearised about one recorded trial.

    The rule's update is affine in the recorded pair (w_j, e_j) for a fixed tangent, ``w_{j+1} = w_j + Inc(w_j, e_j)``:
    norm_optimal (and constrained where no bound is active) ``Inc(w, e) = -(E_m^T Q E_m + S + R)^-1 (E_m^T Q e + R w)``,
    gradient ``Inc(w, e) = -beta (E_m^T Q e + R w)``, with ``E_m`` the tangent of the controller's model's loop that the
    rule itself uses (:func:`ilcrun.rules.base.lifted_map`). The error of the next trial moves with the plant's tangent,
    ``de = E_p dw``, so about the trial::

        dw_{j+1} = T dw_j,   T dw = F(dw + Inc(dw, E_p dw))

    (F: the configured Q-filter on the input, or on the increment). With a feedforward basis ``w = Phi theta``
    (``controller.learning.basis``) and no Q-filter every trial's w lies in the span, and the map is the one of the
    coefficients, ``dtheta_{j+1} = dtheta_j + Inc_theta(Phi dtheta_j, E_p Phi dtheta_j)`` (n_b m unknowns; the rule's
    own coefficient step). Each application of T is one tangent rollout of the plant and one linear solve of the rule
    (conjugate gradients with the rule's own ``cg_iterations`` and ``cg_tol``). For a linear plant equal to the
    model, R = 0 and S = s I this is ``T = s (E^T Q E + s I)^-1``, whose eigenvalues ``s / (s + lambda_i(E^T Q E))``
    lie in (0, 1] (monotone convergence; Amann, Owens and Rogers 1996). No transpose is formed: the spectral radius
    is ARPACK's (matrix-vector products only) and the transient growth ``max_j ||T^j V|| / ||V||`` over a block V of
    random inputs is a lower bound of ``max_j ||T^j||``."""

    def __init__(self, problem, ro, w, rule, noise=None, disturbances=()):
        from ilcrun.loop.tangent import TrialMap

        self.law, self.dt, self.rule = problem.law, problem.dt, rule
        B = getattr(problem, "basis", None)
        if hasattr(rule, "_basis"):
            rule._basis = B  # the rule's steps work on the coefficients of the problem's basis (set as update does)
        self.tm_p = TrialMap(problem, ro, w, noise, disturbances)
        self.tm_m = TrialMap(problem, ro, w, ro.noise, disturbances, loop=problem.model_loop())
        self.coefficients = B is not None and self.law.qfilter is None
        self.B = B
        self.N, self.m = (B.size if B is not None and self.coefficients else self.tm_p.N), self.tm_p.m
        self.beta: float = 1.0
        if rule.name == "gradient":
            if rule.beta is not None:
                self.beta = rule.beta
            else:
                lam = (rule.largest_eigenvalue(self.tm_m, with_S=False, gram=True) if B is not None else
                       rule.largest_eigenvalue(self.tm_m, with_S=False))
                self.beta = 1.0 / lam

    def _step(self, dw: np.ndarray, de: np.ndarray) -> np.ndarray:
        """The rule's increment for (dw, de): in coefficients with a basis, else in samples."""
        r, B = self.rule, self.B
        if r.name == "gradient":
            g = r._grad(self.tm_m, dw, de)
            return -self.beta * (g if B is None else B.gram_solve(g))
        return r._norm_optimal_step(self.tm_m, dw, de)

    def apply(self, dv: np.ndarray) -> np.ndarray:
        """T dv for dv of shape (N, m) or (N, m, B) (columns one at a time: the rule's solver works on one); N is
        the number of coefficients per input with a basis and no Q-filter."""
        if dv.ndim == 3:
            return np.stack([self.apply(dv[:, :, b]) for b in range(dv.shape[2])], axis=2)
        if self.coefficients:
            assert self.B is not None
            dw = self.B.lift(dv)
            return dv + self._step(dw, self.tm_p.error_tangent(dw))
        inc = self._step(dv, self.tm_p.error_tangent(dv))
        if self.B is not None:
            inc = self.B.lift(inc)
        qf = self.law.qfilter
        if qf is None:
            return dv + inc
        return qf(dv + inc, self.dt) if qf.apply == "input" else dv + qf(inc, self.dt)

    def operator(self):
        from scipy.sparse.linalg import LinearOperator

        N, m = self.N, self.m

        def mv(x):
            return self.apply(np.asarray(x, dtype=float).reshape(N, m)).reshape(-1)
        return LinearOperator((N * m, N * m), matvec=mv, dtype=float)


def _certify_rule(problem, ro, w, rule, stability, J, about, noise, disturbances, equilibrium_problem, notes):
    """The certificate of an optimisation-based rule (:class:`RuleMap`): the same verdicts as for the paper's law."""
    N = len(ro.t)
    rm = RuleMap(problem, ro, w, rule, noise, disturbances)
    curve = []
    if rm.N * rm.m <= DENSE_MAX:  # few unknowns (a basis): T as a matrix, its numbers exact
        n = rm.N * rm.m
        eye = np.eye(n).reshape(rm.N, rm.m, n)
        T = rm.apply(eye).reshape(n, n)
        # directions that do not move the error (E_p Phi v = 0, e.g. a spline acting only after the last sample that
        # matters) are left unchanged by the update (eigenvalue 1 with R = 0) and cannot grow: T on the rest,
        # T_r = U^T T U with U the right singular vectors of E_p Phi above 1e-9 of its largest singular value
        lift = rm.B.lift if rm.coefficients and rm.B is not None else (lambda v: v)  # noqa: E731
        E = np.stack([rm.tm_p.error_tangent(lift(eye[:, :, i])).reshape(-1) for i in range(n)], axis=1)
        _, sv, Vt = np.linalg.svd(E, full_matrices=False)
        keep = sv > 1e-9 * (sv[0] if len(sv) and sv[0] > 0 else 1.0)
        if not keep.all():
            U = Vt[keep].T
            T = U.T @ T @ U
            notes.append(f"{int((~keep).sum())} of {n} directions do not change the error (E_p v = 0): the update "
                         "leaves them as they are; the map is taken on the other directions")
        rho, how = float(np.max(np.abs(np.linalg.eigvals(T)))), f"the dense {len(T)} x {len(T)} map"
        n = len(T)
        P = np.eye(n)
        for j in range(1, J + 1):
            P = T @ P
            curve.append((j, float(np.linalg.norm(P, 2))))
        smax = curve[0][1]
        bound = "exact (dense)"
    else:
        rho, how = spectral_radius(rm, tol=1e-4, max_restarts=3, ncv=20, k=2)
        rng = np.random.default_rng(1)
        V = rng.standard_normal((rm.N, rm.m, 2))
        n0 = np.linalg.norm(V.reshape(-1, 2), axis=0)
        for j in range(1, J + 1):
            V = rm.apply(V)
            curve.append((j, float(np.max(np.linalg.norm(V.reshape(-1, 2), axis=0) / n0))))
        smax = float("nan")  # no transpose: ||T|| is not computed (the growth curve's j = 1 value is a lower bound)
        bound = f"a lower bound from {J} forward iterations of 2 random inputs; ||T|| is not computed"
    growth = max(c[1] for c in curve)
    how_map = ("dtheta -> dtheta + Inc_theta(Phi dtheta, E_p Phi dtheta) on the basis coefficients"
               if rm.coefficients else "T dw = F(dw + Inc(dw, E_p dw))")
    notes.append(f"the {rule.name} update linearised about {about or 'the trial'}: {how_map} "
                 f"(ilcrun.analysis.certificate.RuleMap); spectral radius from {how}; the transient growth: {bound}")
    if not np.isfinite(rho):
        rho = curve[-1][1] ** (1.0 / curve[-1][0])
        notes.append(f"spectral radius estimated as the growth rate ||T^{J} V||^(1/{J}) (an estimate, not a bound)")
    if rho >= 1.0:
        notes.append(f"spectral radius {rho:.4g} >= 1: some input direction is amplified every trial")
    if stability is None and equilibrium_problem:
        notes.append(f"not certified: {equilibrium_problem}; without the final equilibrium the end state's stability "
                     "is unknown (an unreachable y_f cannot be learned)")
    if rho >= 1.0 or (stability is not None and not stability.stable_closed):
        verdict = "diverges"
    elif growth > GROWTH_LIMIT:
        verdict = "explosive transient"
        notes.append(f"an input perturbation can grow {growth:.3g}x within {J} iterations (limit {GROWTH_LIMIT:g})")
    else:
        verdict = "converges" + (" (monotone)" if smax < 1 else "")
    if verdict.startswith("converges") and stability is None and equilibrium_problem:
        verdict = "not certified"
    return Certificate(verdict, float(rho), float(smax), float(growth), J, N, problem.dt, about,
                       np.array(curve, dtype=float), notes)
