"""Convergence certificate: the trial-to-trial map linearised on the trial's own sample grid, matrix-free.

Pointwise factors (along each rollout; gains from the controller's model's D(x), the plant's D_plant(x)
where they differ)::

    rho_ff(t) = || I - Lff(t) Ups^ff_r D_plant(x(t)) ||_2          (= |1 - Gamma_ff eps| for the rule (6))
    rho_fb(t) = || (I + Lfb(t) Ups^fb_r D_plant(x(t)))^-1 ||_2      (= 1/|1 + Gamma_fb Ups_r| for the rule (6))

Trial map. Learning is ``w_{j+1} = T(w_j)``; about one recorded trial, ``T`` and ``T^T`` are the matrix-free
linearisation of :class:`ilcrun.loop.tangent.TrialMap` (the core's own step Jacobians at every sample, a chunked
scan forward and its adjoint backwards, the Q-filter and its adjoint), :class:`scipy.sparse.linalg.LinearOperator`
s of size N m on the trial's own grid; see :mod:`ilcrun.loop.tangent` for the equations.

Numbers: the spectral radius ``rho(T)`` (ARPACK ``eigs``, largest magnitude; without a Q-filter the paper's map is
causal, block lower triangular, and rho is the largest eigenvalue of its m x m diagonal blocks, exactly), the largest
singular value ``sigma_max = ||T||_2`` and the transient curve ``||T^j||_2`` (power iteration on ``(T^j)^T T^j``,
warm-started from one j to the next; each value is a lower bound that is tight to a few %).

Transient growth from the whole curve (:func:`growth_curve`), whatever J is configured: ``||T^j||`` is evaluated at
j = 1, 2, 3, 4, 6, 8, 12, 16, ... (about 1.5x apart) up to GROWTH_WINDOW = 16, and the window is doubled while the
curve still rises anywhere in its second half (a later value above an earlier one by more than RISE_TOL = 1 %), up to
GROWTH_HORIZON = 256 trials. The bound: the power iterations cost O(j) rollouts of the tangent at each j, and a
transient that peaks after 256 trials is beyond any run configured here (the longest measured runs have 200); a curve
still rising at the bound is reported as such ("not certified"). ``growth = max_j ||T^j||`` over the whole curve.

Fixed point (issue 23). About the trial (w_j, e_j) the learning is ``w_{j+1} ~ w_j^+ + T (w - w_j)`` with w_j^+ the
rule's real update from that trial; its fixed point solves ``(I - T) (w_inf - w_j) = w_j^+ - w_j`` (GMRES, matrix-free,
:func:`scipy.sparse.linalg.gmres` with T as a LinearOperator), and the tracking error it leaves is, by the output's
tangent y = y_j + Y dw (:meth:`TrialMap.output_tangent`)::

    e_inf ~ (y_d - y_j) - Y (w_inf - w_j),      RMS_inf = sqrt(mean(e_inf^2))

and after K more updates ``dw_K = sum_{i<K} T^i (w_j^+ - w_j)`` (the linear map iterated K times), ``RMS_K`` alike.
K = J - 1 from trial 0 (the last configured trial), J from a finished run's last trial (a ``continue`` by J).

Verdicts: ``diverges`` (the trial diverged, the final equilibrium is unstable in closed loop, or rho >= 1);
``explosive transient`` (growth > GROWTH_LIMIT = 10 anywhere on the curve); ``no learning`` when feedforward learning
is off (T = I); ``not certified`` when the map contracts but no final equilibrium was found (the end state's
stability is unknown) or the curve still rises at GROWTH_HORIZON; otherwise by the fixed point's RMS:
``converges`` (RMS_inf <= the tolerance, default RMS_TOLERANCE = 0.002 rad, the paper's final RMS;
``converges (monotone)`` when also sigma_max < 1: every update is smaller than the previous one),
``converges above tolerance`` (tolerance < RMS_inf <= the reference RMS: trial 0's) and ``biased fixed point``
(RMS_inf above trial 0's: the updates shrink, but to an error larger than where learning started), with the likely
causes named (:func:`likely_causes`). sigma_max and the growth values are power-iteration lower bounds (within about
1 % of the dense values in tests).

Rules. The paper's and the arimoto update are linearised by :class:`TrialMap`; ``norm_optimal``, ``gradient``,
``model_free`` and ``constrained`` (active set frozen) by :class:`ilcrun.analysis.rule_maps.RuleMap`; the
certificate's ``rule`` says which.

Size: one verdict from one linearisation: the spectral radius, the whole transient curve, the fixed point and its
predicted error, and the verdict texts read together (the optimisation rules' maps are in
:mod:`ilcrun.analysis.rule_maps`).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np

from ilcrun.analysis.rule_maps import RuleMap
from ilcrun.loop.tangent import TrialMap

if TYPE_CHECKING:
    from ilcrun.loop.problem import ILCProblem

GROWTH_LIMIT = 10.0
GROWTH_WINDOW = 16    # the curve ||T^j|| is always evaluated up to this j, whatever J is configured
GROWTH_HORIZON = 256  # the window doubles while the curve still rises in its second half, up to this j
RISE_TOL = 0.01       # a later value above an earlier one by more than this fraction counts as rising
RMS_TOLERANCE = 0.002  # rad: default tolerance of the fixed point's RMS (the paper's reported final RMS)
GMRES_RTOL = 1e-8
MARGINAL_TOL = 1e-9   # |lambda - 1| below this: a direction the learning neither changes nor amplifies
ARPACK_NOT_CONVERGED = "ARPACK eigs, not converged (a highly non-normal map, or eigenvalues clustered at the largest)"
GMRES_RESTART = 60
#: Arnoldi vectors of ARPACK's eigs: the map's eigenvalues next to the largest are close and it is far from normal, so
#: a shorter basis (40 were used) restarts several times and may stop on a Ritz value that passes ARPACK's residual
#: test but is visibly off the eigenvalue; one basis of 60 usually converges at once, to the eigenvalue of a 100-vector
#: reference (benchmarks/arpack_basis.py measures both on the example configs)
ARPACK_NCV = 60
#: the approximate maps of the optimisation rules (inner solves cut short: each product costs up to LARGE_INNER_MAX
#: inner iterations, and the map is only as exact as those) keep a shorter basis and fewer restarts
ARPACK_NCV_APPROXIMATE = 40
GMRES_MAXITER = 10    # restarts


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


def spectral_radius(tm: TrialMap | RuleMap, tol: float = 1e-6, max_restarts: int = 12,
                    ncv: int = ARPACK_NCV) -> tuple[float, str]:
    """rho(T) by ARPACK (largest magnitude, several Ritz values, ``ncv`` Arnoldi vectors); returns (rho, how)."""
    from scipy.sparse.linalg import ArpackError, ArpackNoConvergence, eigs

    if isinstance(tm, RuleMap) and tm.dense is not None:  # formed densely: all eigenvalues, those equal to 1 aside
        ev = np.linalg.eigvals(tm.dense)
        one = np.abs(ev - 1.0) <= MARGINAL_TOL
        rest = np.abs(ev[~one])
        tm.unit_eigenvalues = int(one.sum())  # said in the notes
        return (float(rest.max()) if len(rest) else 1.0), "exact"
    n = tm.N * tm.m
    rng = np.random.default_rng(0)
    v0 = rng.standard_normal(n)
    try:
        vals = eigs(tm.operator(), k=min(4, n - 2), which="LM", tol=tol, ncv=min(n - 1, ncv), maxiter=max_restarts,
                    v0=v0, return_eigenvectors=False)
        return float(np.max(np.abs(vals))), "ARPACK eigs"
    except ArpackNoConvergence as exc:
        if len(exc.eigenvalues):
            return float(np.max(np.abs(exc.eigenvalues))), ARPACK_NOT_CONVERGED
        return float("nan"), ARPACK_NOT_CONVERGED
    except ArpackError as exc:  # e.g. -9 "starting vector is zero" (T v0 = 0: every sample saturated), -9999
        return float("nan"), f"ARPACK eigs, failed ({' '.join(str(exc).split())})"


def norm_power(tm, power: int, v, iters: int = 4) -> tuple[float, tuple[int, np.ndarray]]:
    """A lower bound of ||T^power||_2 by ``iters`` power iterations on (T^j)^T T^j from block v (N, m, B).

    ``v`` is a block, or a pending start ``(j, y)`` returned by the previous call: its last product ``y = T^j v``
    whose back-multiplication ``(T^j)^T y`` (the next start) is done here, only when a next point is evaluated (the
    curve's last point needs none). Returns the bound and the pending start for the next call."""
    if isinstance(v, tuple):
        j, y = v
        for _ in range(j):
            y = tm.apply_T(y)
        v = y
    est, y = 0.0, v
    for it in range(iters):
        if it:
            for _ in range(power):
                y = tm.apply_T(y)
        v, _ = np.linalg.qr(y.reshape(tm.N * tm.m, -1))
        y = v.reshape(tm.N, tm.m, -1)
        for _ in range(power):
            y = tm.apply(y)
        est = float(np.linalg.norm(y.reshape(tm.N * tm.m, -1), 2))
    return est, (power, y)


def curve_grid(horizon: int = GROWTH_HORIZON) -> list[int]:
    """The j at which ||T^j|| is evaluated: 1, 2, 3, 4, 6, 8, 12, 16, 24, ... (powers of 2 and 1.5 times them)."""
    out, p = [1], 2
    while p <= horizon:
        out += [x for x in (p, p + p // 2) if x <= horizon and x not in out]
        p *= 2
    return sorted(out)


def rising(curve: list[tuple[int, float]], start: float) -> bool:
    """Does the curve rise anywhere at j >= start (a later value above an earlier one by more than RISE_TOL)?"""
    vals = [v for j, v in curve if j >= start]
    low = np.inf
    for v in vals:
        if v > low * (1.0 + RISE_TOL):
            return True
        low = min(low, v)
    return False


def growth_curve(tm, limit: float = GROWTH_LIMIT, window: int = GROWTH_WINDOW,
                 horizon: int = GROWTH_HORIZON) -> tuple[list[tuple[int, float]], float, str]:
    """(j, ||T^j|| lower bound) on :func:`curve_grid` (module docstring), ||T|| from the first point, and why it
    stopped: ``"limit"`` (a value above ``limit``), ``"settled"`` (not rising in the window's second half) or
    ``"horizon"`` (still rising at ``horizon``). Independent of the configured J."""
    rng = np.random.default_rng(1)
    v: np.ndarray | tuple[int, np.ndarray] = rng.standard_normal((tm.N, tm.m, 2))
    curve: list[tuple[int, float]] = []
    end = min(window, horizon)
    why = "settled"
    for j in curve_grid(horizon):
        while j > end:
            if not rising(curve, end / 2):
                return curve, curve[0][1], "settled"
            end = min(2 * end, horizon)
        est, v = norm_power(tm, j, v, iters=6 if j == 1 else 2 if j <= 4 else 1)
        curve.append((j, est))
        if est > limit:
            return curve, curve[0][1], "limit"
    if rising(curve, end / 2):
        why = "horizon"
    return curve, curve[0][1], why


@dataclass
class FixedPoint:
    """Where the linearised learning ends (module docstring): the RMS of y_d - y at the fixed point and after
    ``updates`` more updates, the trial's own RMS, GMRES's relative residual and its matrix-vector products, the
    relative size of the step ||w_inf - w_j|| / ||w_j||, and the learned error's RMS at the fixed point."""

    rms_final: float
    rms_after: float
    updates: int
    rms_about: float
    residual: float
    matvecs: int
    step: float
    learned_error_rms: float


def fixed_point(tm, w: np.ndarray, w_next: np.ndarray, err: np.ndarray, updates: int,
                e_learned: np.ndarray | None = None, maxiter: int = GMRES_MAXITER) -> FixedPoint:
    """Solve ``(I - T) d = w_next - w`` (GMRES) and predict the tracking error ``err - Y d`` (module docstring);
    ``err`` = y_d - y of the trial (N, p), ``e_learned`` its learned error (N, m) for the learned error's RMS."""
    from scipy.sparse.linalg import LinearOperator, gmres

    N, m = tm.N, tm.m
    b = (np.asarray(w_next, dtype=float) - np.asarray(w, dtype=float)).reshape(N * m)
    count = [0]

    def mv(x):
        count[0] += 1
        x = np.asarray(x, dtype=float).reshape(N, m)
        return (x - tm.apply(x)).reshape(N * m)

    A = LinearOperator((N * m, N * m), matvec=mv, dtype=float)
    bn = float(np.linalg.norm(b))
    if bn == 0.0:
        d = np.zeros(N * m)
    else:
        d, _info = gmres(A, b, rtol=GMRES_RTOL, restart=GMRES_RESTART, maxiter=maxiter)
    res = float(np.linalg.norm(b - mv(d)) / bn) if bn > 0 else 0.0
    count[0] -= 1 if bn > 0 else 0
    d = d.reshape(N, m)
    dK = np.zeros((N, m))
    bb = b.reshape(N, m)
    for _ in range(max(int(updates), 0)):
        dK = tm.apply(dK) + bb
    rms = lambda x: float(np.sqrt(np.mean(x ** 2)))  # noqa: E731
    e_inf = err - tm.output_tangent(d)
    e_K = err - tm.output_tangent(dK)
    le = float("nan")
    if e_learned is not None and hasattr(tm, "Ep"):
        le = rms(e_learned + tm.Ep.error_tangent(d))
    elif e_learned is not None:
        le = rms(e_learned + tm.error_tangent(d))
    wn = float(np.linalg.norm(w)) or 1.0
    return FixedPoint(rms(e_inf), rms(e_K), int(updates), rms(err), res, count[0], float(np.linalg.norm(d)) / wn, le)


def likely_causes(problem: ILCProblem, rule=None, fp: FixedPoint | None = None) -> list[str]:
    """What can leave a fixed point with an error (a biased fixed point), most likely first, from the problem's
    configuration (and the fixed point's learned error: a small learned error with a large tracking error means the
    learned error does not see what is tracked)."""
    law = problem.law
    out = []
    model_error = problem.ctrl is not problem.plant
    if model_error and law.feedback and law.loop == "model":
        out.append("the model loop's bias under plant model error: the feedback term resolves y'' with the "
                   "controller's model (loop: model), so the learning converges for the model's prediction, not the "
                   "plant's output (loop: previous_step measures y'' instead)")
    if model_error and rule is not None and rule.name != "model_free":
        out.append(f"the {rule.name} rule's model is the controller's, not the plant (plant model error)")
    elif model_error and not out:
        out.append("plant model error: the learning gains come from the controller's model")
    if fp is not None and np.isfinite(fp.learned_error_rms) and fp.rms_final > 0 \
            and fp.learned_error_rms < 0.1 * fp.rms_final and rule is None:
        out.append(f"the learned error (feedforward upsilon {np.round(law.ups_ff[:, 0, 0], 4).tolist()}) is small at "
                   f"the fixed point (RMS {fp.learned_error_rms:.3g}) while y_d - y is not: it does not see the "
                   "tracking error")
    if law.qfilter is not None:
        out.append(f"the Q-filter's cut-off ({law.qfilter.cutoff:g} Hz, apply: {law.qfilter.apply}): the fixed "
                   "point w = Q[...] keeps the error content the filter removes")
    if rule is not None and np.any(np.asarray(rule.R) != 0):
        out.append("the rule's input weight R > 0 pulls w towards zero")
    if problem.u_lim is not None:
        out.append("input limits (robot.effort_limits) saturate the input")
    if problem.noise is not None:
        out.append("measurement noise enters every update")
    return out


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
    rule: str = "paper"                      # the update that was linearised
    fixed_point: FixedPoint | None = None
    tolerance: float = RMS_TOLERANCE
    rms_reference: float = float("nan")      # trial 0's RMS ("above trial 0's")
    causes: list[str] = field(default_factory=list)
    iterations: int = 0                      # the configured J

    @property
    def predicted_rms_final(self) -> float:
        return self.fixed_point.rms_final if self.fixed_point is not None else float("nan")

    @property
    def predicted_rms_after(self) -> float:
        return self.fixed_point.rms_after if self.fixed_point is not None else float("nan")

    def summary(self) -> str:
        if self.verdict == "diverges" and not np.isfinite(self.spectral_radius):
            return f"diverges: {'; '.join(self.notes)}"
        if self.verdict == "not certified" and not np.isfinite(self.spectral_radius):
            return "not certified: " + "; ".join(n.removeprefix("not certified: ") for n in self.notes
                                                 if n.startswith("not certified: "))
        out = (f"{self.verdict}: spectral radius {self.spectral_radius:.4g}, largest singular value "
               f"{self.sigma_max:.4g}, max_j<={self.growth_iterations} ||T^j|| = {self.growth:.3g}")
        if self.fixed_point is not None and np.isfinite(self.predicted_rms_final) and self.spectral_radius < 1:
            out += f"; predicted RMS {self.predicted_rms_final:.3g} at convergence"
        return out

    def explanation(self) -> str:
        """One line saying why the verdict is what it is."""
        fp = f"{self.predicted_rms_final:.3g} rad" if self.fixed_point is not None else "?"
        if self.verdict.startswith("converges"):
            if self.verdict == "converges above tolerance":
                head = (f"converges, but to an error above the tolerance: predicted RMS {fp} at convergence "
                        f"(tolerance {self.tolerance:g}, trial 0 {self.rms_reference:.3g})")
            else:
                head = f"converges to RMS {fp} (<= tolerance {self.tolerance:g})"
            if self.sigma_max < 1:
                why = "every learning update is smaller than the previous one (||T|| < 1)"
            else:
                why = (f"updates shrink asymptotically (rho < 1) and grow at most {self.growth:.3g}x over "
                       f"{self.growth_iterations} iterations (limit {GROWTH_LIMIT:g})")
            tail = f"; likely cause: {self.causes[0]}" if self.verdict == "converges above tolerance" and self.causes \
                else ""
            return f"{head}: {why}{tail}"
        if self.verdict == "biased fixed point":
            return (f"converges, but to an error above trial 0's: predicted RMS {fp} at convergence vs "
                    f"{self.rms_reference:.3g} in trial 0 (updates shrink, rho {self.spectral_radius:.3g}); likely "
                    f"cause: {self.causes[0] if self.causes else 'the linearisation about this trial'}")
        if self.verdict == "not certified":
            note = next((n for n in self.notes if n.startswith("not certified: ")), "not certified")
            return note.removeprefix("not certified: ")
        if self.verdict == "no learning":
            return "feedforward learning is off: every trial repeats the first, nothing converges or grows"
        if self.verdict == "explosive transient":
            return (f"rho < 1, but an input perturbation can grow {self.growth:.3g}x within {self.growth_iterations} "
                    f"iterations (limit {GROWTH_LIMIT:g})")
        return "; ".join(self.notes) or "diverges"

    def json(self) -> dict:
        """The certificate's numbers for ``ilcrun certify --json`` (non-finite numbers are the caller's to map)."""
        fp = self.fixed_point
        return {"verdict": self.verdict, "explanation": self.explanation(), "rule": self.rule, "about": self.about,
                "spectral_radius": self.spectral_radius, "sigma_max": self.sigma_max, "growth": self.growth,
                "growth_iterations": self.growth_iterations, "samples": self.samples, "dt": self.dt,
                "rms_about": None if fp is None else fp.rms_about, "rms_trial0": self.rms_reference,
                "predicted_rms_final": self.predicted_rms_final, "predicted_rms_after": self.predicted_rms_after,
                "predicted_after_updates": None if fp is None else fp.updates, "tolerance": self.tolerance,
                "fixed_point_residual": None if fp is None else fp.residual, "likely_causes": self.causes,
                "notes": self.notes}


def rule_name(problem: ILCProblem, rule=None) -> str:
    return rule.name if rule is not None else problem.law.ff_rule


def not_computable(problem: ILCProblem, ro, about: str, why: str, iterations: int | None = None) -> Certificate:
    """The verdict "not certified" when the trial map's linearisation fails numerically (``why``: the error, one
    line): a verdict about this trial (exit 1), not bad input."""
    J = int(iterations if iterations is not None else problem.iterations) or 1
    note = (f"not certified: the trial map about {about or 'this trial'} is not computable ({why}); its states, "
            "inputs or the law's numbers are too extreme to linearise")
    nan = float("nan")
    return Certificate("not certified", nan, nan, nan, J, len(ro.t), problem.dt, about, notes=[note])


def certify(problem: ILCProblem, ro, w: np.ndarray, stability=None, iterations: int | None = None, about: str = "",
            noise: np.ndarray | None = None, disturbances=(), equilibrium_problem: str = "", rule=None,
            j: int = 0, updates: int | None = None, rms_reference: float | None = None,
            tolerance: float | None = None, w_next: np.ndarray | None = None) -> Certificate:
    """Verdict on learning convergence about rollout ``ro`` (trial ``j``) run with feedforward ``w`` (module
    docstring). ``rule``: the experiment's :class:`ilcrun.rules.base.Rule` (None: the law's paper or arimoto update);
    ``updates``: how many more updates the "after" prediction iterates (default J - 1); ``rms_reference``: trial 0's
    RMS (default this trial's); ``w_next``: the rule's update from this trial when already known."""
    J = int(iterations if iterations is not None else problem.iterations) or 1
    K = J - 1 if updates is None else int(updates)
    name = rule_name(problem, rule)
    notes: list[str] = []
    N = len(ro.t)
    ref = float(ro.rms) if rms_reference is None else float(rms_reference)
    tol = RMS_TOLERANCE if tolerance is None else float(tolerance)

    def made(verdict, rho, smax, growth, j_seen, curve=None, fp=None, causes=()) -> Certificate:
        return Certificate(verdict, rho, smax, growth, j_seen, N, problem.dt, about, curve, notes, rule=name,
                           fixed_point=fp, tolerance=tol, rms_reference=ref, causes=list(causes), iterations=J)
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
        return made("diverges", float("nan"), float("nan"), float("nan"), J)
    if not problem.law.feedforward:
        notes.append("feedforward learning is off: the trial map is the identity, every trial repeats the first")
        return made("no learning", 1.0, 1.0, 1.0, J, np.array([[1, 1.0]]),
                    FixedPoint(float(ro.rms), float(ro.rms), K, float(ro.rms), 0.0, 0, 0.0, float("nan")))
    if rule is None and problem.law.ff_rule not in ("paper", "arimoto"):
        notes.append(f"not certified: the {problem.law.ff_rule} rule needs its Rule object to be linearised")
        return made("not certified", float("nan"), float("nan"), float("nan"), J)
    if any(d.kind == "impulse" for d in disturbances):
        notes.append("impulse disturbances of this trial are taken as fixed (their dependence on q is not linearised)")
    w = np.asarray(w, dtype=float)
    tm: TrialMap | RuleMap
    if rule is None:
        tm = TrialMap(problem, ro, w, noise, disturbances)
        if w_next is None:
            w_next = problem.law.next_feedforward(ro.u, w, ro.e, ro.D)
    else:
        if w_next is None:
            w_next = rule.update(problem, ro, j)
        tm = RuleMap(problem, rule, ro, w, j, disturbances, w_next=w_next)
        if tm.unsupported:
            notes.append(f"not certified: {tm.unsupported}")
            return made("not certified", float("nan"), float("nan"), float("nan"), J)
        notes += tm.notes
        notes.append(f"the {name} update linearised with its weights and its model frozen at {about or 'this trial'} "
                     "(the change of the model's linearisation with w is left out)")
    if rule is None and problem.law.qfilter is None:  # causal map: block lower triangular
        assert isinstance(tm, TrialMap)
        diag = tm.Uw + tm.Lw
        rho = float(np.max(np.abs(np.linalg.eigvals(diag))))
        how = "exact"
        notes.append("no Q-filter: the trial map is causal (block lower triangular), so its eigenvalues are those of "
                     "the m x m blocks dw_{j+1}(t_k)/dw_j(t_k); the transient bound decides")
    elif isinstance(tm, RuleMap) and tm.approximate:   # each product an inner solve: fewer of them
        rho, how = spectral_radius(tm, tol=1e-3, max_restarts=3, ncv=ARPACK_NCV_APPROXIMATE)
    else:
        rho, how = spectral_radius(tm)
    curve, smax, why = growth_curve(tm)
    j_seen = curve[-1][0]
    growth = max(c[1] for c in curve)
    if why == "horizon":
        notes.append(f"not certified: ||T^j|| still rises at j = {j_seen} (the horizon looked at, "
                     f"||T^{j_seen}|| = {curve[-1][1]:.3g})")
    if j_seen > J:
        until = {"settled": "until it stopped rising", "limit": f"until it passed the limit {GROWTH_LIMIT:g}",
                 "horizon": "to the horizon"}[why]
        notes.append(f"the transient curve ||T^j|| was followed to j = {j_seen}, past the configured J = {J}, {until} "
                     "(the verdict does not depend on J)")
    if not np.isfinite(rho):  # no Ritz value converged (a highly non-normal map): estimate from the growth rate
        rho = curve[-1][1] ** (1.0 / curve[-1][0])
        how += (f"; estimated as ||T^{curve[-1][0]}||^(1/{curve[-1][0]}), the per-trial growth rate over "
                f"{curve[-1][0]} iterations (an estimate, not a bound)")
    if how not in ("ARPACK eigs", "exact"):
        notes.append(f"spectral radius from {how}")
    if not (np.isfinite(rho) and np.isfinite(growth) and np.isfinite(smax)):
        notes.append(f"not certified: the trial map's norms are not finite numbers (spectral radius {rho!r}, "
                     f"||T|| {smax!r}, growth {growth!r}; {how}): the linearisation about {about or 'this trial'} "
                     "is numerically unusable (input limits saturating every sample, extreme states or gains)")
        return made("not certified", float("nan"), float(smax), float(growth), j_seen,
                    np.array(curve, dtype=float))
    n_unit = int(getattr(tm, "unit_eigenvalues", 0))
    if n_unit:
        notes.append(f"{n_unit} eigenvalue(s) of T equal 1 to rounding: input directions the learned error does not "
                     "see (e.g. the input of the last samples, which acts after the error is measured); the rule "
                     f"neither learns nor amplifies them; the spectral radius {rho:.4g} is that of the rest")
    elif abs(rho - 1.0) <= MARGINAL_TOL:
        notes.append("the largest eigenvalue of T is 1 to rounding: a direction the learning neither changes nor "
                     "amplifies (not a divergence); the verdict follows the transient curve and the fixed point")
        rho = min(rho, 1.0 - 1e-15)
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
    fp: FixedPoint | None = None
    causes: list[str] = []
    if rho < 1.0:
        err = ro.y_d[:, :, 0] - ro.y[:, :, 0]
        fp = fixed_point(tm, w, w_next, err, K, np.asarray(ro.e, dtype=float),
                         maxiter=2 if isinstance(tm, RuleMap) and tm.approximate else GMRES_MAXITER)
        if fp.residual > 1e-3:
            notes.append(f"the fixed point's GMRES residual is {fp.residual:.2g} (not converged in {fp.matvecs} "
                         "products): its RMS is approximate")
        if fp.step > 0.5:
            notes.append(f"the fixed point is far from this trial (||w_inf - w|| = {fp.step:.2g} ||w||): the "
                         "linearised prediction of its RMS is rough; certify about a later trial (ilcrun certify "
                         "RESULT.h5) for a closer one")
        causes = likely_causes(problem, rule, fp)
    if rho >= 1.0 or (stability is not None and not stability.stable_closed):
        verdict = "diverges"
    elif growth > GROWTH_LIMIT:
        verdict = "explosive transient"
        notes.append(
            f"an input perturbation can grow {growth:.3g}x within {j_seen} iterations (limit {GROWTH_LIMIT:g})"
        )
    elif why == "horizon" or (stability is None and equilibrium_problem):
        verdict = "not certified"
    else:
        assert fp is not None
        if fp.rms_final > ref and fp.rms_final > tol:
            verdict = "biased fixed point"
            notes.append(f"biased fixed point: the updates converge, but the predicted RMS at convergence "
                         f"{fp.rms_final:.3g} is above trial 0's {ref:.3g}; likely causes: " + "; ".join(causes))
        elif fp.rms_final > tol:
            verdict = "converges above tolerance"
        else:
            verdict = "converges" + (" (monotone)" if smax < 1 else "")
    return made(verdict, rho, float(smax), float(growth), j_seen, np.array(curve, dtype=float), fp, causes)
