"""Learning rules beside the paper's law: norm-optimal, gradient, model-free gradient and bound-constrained ILC.

All of them update the feedforward ``w`` of law (4) (the feedback term ``Lfb_{j+1} e_{j+1}`` of (4)-(6) stays in the
loop as configured) from the recorded trial j, at the one seam
:meth:`ilcrun.experiment.experiment.Experiment.next_feedforward`.
The learned error is the feedforward composite error (5), ``e_k = sum_i Ups^ff_i (y_d^(i) - y^(i))(t_k)`` with
``controller.feedforward.upsilon`` (here Ups_r may be singular, e.g. ``[1, 0, 0]`` for the position error), and the
costs are sums over the trial's samples, ``||e||_Q^2 = sum_k e_k^T Q e_k`` with the m x m weights of
``controller.learning`` (the same at every sample).

Lifted trial map. Trial j maps ``w -> e(w)``; about the recorded trial it is ``e(w_j + dw) ~ e_j + E_j dw`` with
``E_j = de/dw``, the tangent of the closed-loop core (:class:`ilcrun.loop.tangent.TrialMap`: the exact
Jacobians of the
core's step at every recorded sample, :meth:`ilcrun.loop.closed_loop.ClosedLoop.jacobians`, then the banded forward
recursion for ``E v`` and its adjoint, the co-state recursion backwards in time, for ``E^T z``). For the usual lifted
plant ``y = G w``, ``e = r - G w``, ``E = -G``. The rules linearise the *controller's model* about the recorded
states (the lane ``problem.lane(model=True)``): with a plant error they do not see the plant, as on a real arm.

Rules (w_j = the feedforward of trial j, ``ro.u_ff``):

* ``norm_optimal`` (Amann, Owens and Rogers, "Iterative learning control for discrete-time systems with exponential
  rate of convergence", IEE Proc. Control Theory Appl. 143(2), 1996)::

      w_{j+1} = argmin_w ||e_{j+1}||_Q^2 + ||w - w_j||_S^2 + ||w||_R^2,   e_{j+1} ~ e_j + E_j (w - w_j)
      <=>  (E^T Q E + S + R) dw = -(E^T Q e_j + R w_j),   w_{j+1} = w_j + dw

  (with G = -E: ``(G^T Q G + S + R) dw = G^T Q e_j - R w_j``), solved matrix-free by conjugate gradients on these
  normal equations, each iteration one tangent and one adjoint rollout (at most ``cg_iterations``, relative
  residual ``cg_tol``). For a linear plant (E constant) and R = 0 the error then decreases monotonically.
* ``gradient`` (Owens, Hatonen and Daley, "Robust monotone gradient-based discrete-time iterative learning control",
  Int. J. Robust Nonlinear Control 19(6), 2009)::

      w_{j+1} = w_j + beta (G_j^T Q e_j - R w_j) = w_j - beta (E_j^T Q e_j + R w_j)

  with ``E_j^T`` applied by one adjoint (time-reversed co-state) rollout; ``beta: auto`` is ``1 / lambda`` with
  lambda the largest eigenvalue of ``E^T Q E + R`` from 20 power iterations (tangent and adjoint rollouts), inside
  the monotone range ``0 < beta < 2 / lambda`` of the linear theory.
* ``model_free`` (Huo, Freeman and Liu, "Model-free gradient iterative learning control for non-linear systems",
  IFAC-PapersOnLine 52(29), 2019): no model; the gradient ``G^T Q e_j`` is estimated from two extra rollouts per
  iteration (three with the trial itself), using ``G^T ~ Rev G Rev`` (Rev: time reversal, exact for a lifted
  time-invariant SISO plant, whose G is Toeplitz lower triangular)::

      wbar = the time mean of w_j (a constant signal per input),  a = alpha / max |Q e_j|
      rollout 2: e(wbar),  rollout 3: e(wbar + a Rev(Q e_j))
      w_{j+1} = w_j + beta Rev(e(wbar) - e(wbar + a Rev(Q e_j))) / a          (~ w_j + beta G^T Q e_j)

  The two extra rollouts run through the closed-loop core on the plant (with the feedback, the disturbances of
  trial j and their own measurement-noise streams ``(noise.seed, j + 1, 1 .. 2)``); they are counted, not stored:
  each is a deterministic function of the recorded trial j, ``/summary/extra_rollouts`` holds their number per
  learning iteration and ``/summary`` attr ``rollouts`` the total of all rollouts (learning, extra, evaluation).
* ``constrained`` (bound-constrained norm-optimal ILC; e.g. Chu and Owens, "Iterative learning control for
  constrained linear systems", Int. J. Control 83(7), 2010, and Mishra, Topcu and Tomizuka, "Optimization-based
  constrained iterative learning control", IEEE Trans. Control Syst. Technol. 19(6), 2011)::

      w_{j+1} = argmin_{|w_i(t_k)| <= limit_i} ||e_j + E_j (w - w_j)||_Q^2 + ||w - w_j||_S^2 + ||w||_R^2

  (``robot.effort_limits``), a convex box-constrained QP solved matrix-free by accelerated projected gradients
  (FISTA with step 1/L, L the largest eigenvalue of ``E^T Q E + S + R`` from power iterations, at most
  ``cg_iterations`` steps, started from the projected unconstrained norm-optimal step): the learned feedforward
  respects the limits at every sample by construction.

Basis (``controller.learning.basis``, :mod:`ilcrun.law.basis`; basis-function ILC, e.g. Phan and Frueh, "Learning
control for trajectory tracking using basis functions", Proc. 35th IEEE CDC, 1996; van de Wijdeven and Bosgra,
"Using basis functions in iterative learning control: analysis and design theory", Int. J. Control 83(4), 2010).
With a basis the feedforward is ``w = Phi theta`` (``Phi``: the N x n_b B-spline design matrix, one block per input,
sparse) and the rules update the coefficients about the recorded trial, ``w_{j+1} = w_j + Phi dtheta``, through
the same tangent and adjoint composed with ``Phi`` and ``Phi^T`` (``E Phi`` and ``Phi^T E^T``: nothing dense in N).
The weights keep their per-sample meaning, the costs are the same sums over the samples restricted to the span
(``||Phi v||_S^2 = v^T (Phi^T Phi (x) S) v``), so with ``Phi = I`` every equation is the per-sample one::

    norm_optimal:  theta_{j+1} = argmin ||e_j + E Phi (theta - theta_j)||_Q^2 + ||Phi (theta - theta_j)||_S^2
                                        + ||Phi theta||_R^2
                   <=>  Phi^T (E^T Q E + S + R) Phi dtheta = -Phi^T (E^T Q e_j + R w_j)   (CG on theta)
                   (with G = -E: theta_{j+1} = theta_j + (Phi^T G^T Q G Phi + S_Phi + R_Phi)^-1
                                                          (Phi^T G^T Q e_j - R_Phi theta_j),  X_Phi = Phi^T X Phi,
                    for w_j = Phi theta_j; the code solves for the increment dtheta, which needs no theta_j)
    gradient:      w_{j+1} = w_j - beta P (E^T Q e_j + R w_j),   P = Phi (Phi^T Phi)^-1 Phi^T
                   (theta_{j+1} = theta_j - beta (Phi^T Phi)^-1 Phi^T (E^T Q e_j + R w_j): the steepest descent of
                   the cost restricted to the span, in the samples' metric, so beta keeps its meaning;
                   beta: auto = 1 / lambda_max(P (E^T Q E + R) P) <= 1 / lambda_max(E^T Q E + R), from power
                   iterations of the pencil (Phi^T (E^T Q E + R) Phi, Phi^T Phi))
    model_free:    w_{j+1} = w_j + beta P (g_j - R w_j),  g_j the probe estimate of G^T Q e_j above
                   (the probes themselves are per sample; only the step is projected)
    constrained:   min over dtheta of the norm-optimal cost with |theta_j + dtheta| <= limit per coefficient,
                   theta_j = (Phi^T Phi)^-1 Phi^T w_j (FISTA in theta, L = lambda_max(Phi^T (E^T Q E + S + R) Phi));
                   B-splines are >= 0 and sum to 1, so the coefficient box lies inside the sample box
                   |w(t_k)| <= limit (conservative); the final clip keeps the bounds exact after any filter.

The Q-filter composes as without a basis (on ``w_j + Phi dtheta`` or on the increment ``Phi dtheta``); it leaves
the span, so with a Q-filter ``w_j`` is in general not ``Phi theta_j``, which the increments above do not need.
The initial feedforward is projected onto the span by least squares
(:meth:`ilcrun.loop.problem.ILCProblem.initial_feedforward`), so without a Q-filter every ``w_j`` is
``Phi theta_j``. What a basis changes (``benchmarks/basis_learning.py``, docs/explanation/learning-rules.md): on a
non-minimum-phase output ``E`` has small singular values in the directions of the right-half-plane zeros; an update
that inverts the plant there is large and rough, the norm-optimal step is bounded by ``S`` and converges, slowly in
those directions. With a small ``S`` the per-sample feedforward gathers a rough part trial after trial that buys
little error; a smooth basis of ``n_b << N`` coefficients cannot hold it and keeps the update small.

Input limits (``robot.effort_limits``) saturate the plant's input inside the core's step for every rule;
:func:`saturation` is what the result file records per trial.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ilcrun.errors import IlcrunError
from ilcrun.law.basis import BSplineBasis
from ilcrun.loop.problem import ILCProblem
from ilcrun.loop.tangent import TrialMap

#: power iterations for beta: auto and the step of the constrained rule
POWER_ITERATIONS = 20


#: magnitudes of the learning weights' entries (beyond them the cost sums over a trial overflow or underflow)
WEIGHT_MIN, WEIGHT_MAX = 1e-100, 1e100


def saturation(ro, u_lim: np.ndarray | None) -> np.ndarray | None:
    """Per input, the fraction of the trial's finite samples at which the plant's input was saturated (the recorded
    ``u`` equals +-limit: the core stores ``clip(u, -limit, limit)``). None without limits."""
    if u_lim is None:
        return None
    u = np.asarray(ro.u, dtype=float)
    ok = np.isfinite(u).all(axis=1)
    if not ok.any():
        return np.zeros(u.shape[1])
    return (np.abs(u[ok]) >= np.asarray(u_lim)[None, :]).mean(axis=0)


@dataclass
class RuleStats:
    """What the last update cost: tangent and adjoint rollouts of the linearisation, extra plant rollouts, the
    solver's iterations and its final relative residual."""

    tangents: int = 0
    adjoints: int = 0
    extra_rollouts: int = 0
    iterations: int = 0
    residual: float = float("nan")


@dataclass
class Rule:
    """One optimisation-based learning rule with its weights (module docstring)."""

    name: str
    Q: np.ndarray
    S: np.ndarray
    R: np.ndarray
    beta: float | None       # None: auto (gradient)
    alpha: float
    iterations: int
    tol: float
    u_lim: np.ndarray | None = None
    stats: RuleStats = field(default_factory=RuleStats)
    _basis: BSplineBasis | None = field(default=None, init=False, repr=False)  # the problem's, set by update

    @property
    def extra_rollouts(self) -> int:
        """Plant rollouts per update besides the learning trial (model_free: 2)."""
        return 2 if self.name == "model_free" else 0

    # ------------------------------------------------------------------ the update
    def update(self, problem: ILCProblem, ro, j: int) -> np.ndarray:
        """w_{j+1} from the recorded trial ``ro`` (its ``u_ff`` is w_j) of learning iteration j."""
        self.stats = RuleStats()
        self._basis = problem.basis
        lift = (lambda v: v) if self._basis is None else self._basis.lift  # noqa: E731
        w = np.asarray(ro.u_ff, dtype=float)
        e = np.asarray(ro.e, dtype=float)
        if self.name == "model_free":
            new = self._model_free(problem, w, e, j)
        else:
            tm = lifted_map(problem, ro, j)
            if self.name == "gradient":
                new = w + lift(self._gradient_step(tm, w, e))
            elif self.name == "norm_optimal":
                new = w + lift(self._norm_optimal_step(tm, w, e))
            else:
                new = w + lift(self._constrained_step(tm, w, e))
        law = problem.law
        if law.qfilter is not None:  # the configured Q-filter on the input or on the increment, as for the paper's law
            assert law.dt is not None  # the problem's law is built with the trials' dt
            new = law.qfilter(new, law.dt) if law.qfilter.apply == "input" else w + law.qfilter(new - w, law.dt)
        if self.name == "constrained":  # the bounds hold exactly (after any filter)
            assert self.u_lim is not None  # the constrained rule is built with the input limits
            new = np.clip(new, -self.u_lim, self.u_lim)
        return new

    # pieces: H v = E^T Q E v + S v + R v and the right-hand side; with a basis, v holds coefficients and
    # H v = Phi^T (E^T Q E + S + R) Phi v, the gradient Phi^T (E^T Q e + R w)
    def _Qm(self, z):
        return z @ self.Q.T if z.ndim == 2 else np.einsum("ab,kbz->kaz", self.Q, z)

    def _H(self, tm, v, with_S: bool = True):
        self.stats.tangents += 1
        self.stats.adjoints += 1
        B = self._basis
        if B is not None:
            dw = B.lift(v)
            out = tm.error_adjoint(self._Qm(tm.error_tangent(dw))) + dw @ self.R.T
            return B.restrict(out + dw @ self.S.T if with_S else out)
        out = tm.error_adjoint(self._Qm(tm.error_tangent(v))) + v @ self.R.T
        return out + v @ self.S.T if with_S else out

    def _grad(self, tm, w, e):
        """E^T Q e + R w: half the gradient of ||e||_Q^2 + ||w||_R^2 in w (with a basis Phi^T of it: in theta)."""
        self.stats.adjoints += 1
        g = tm.error_adjoint(self._Qm(e)) + w @ self.R.T
        return g if self._basis is None else self._basis.restrict(g)

    def largest_eigenvalue(self, tm, with_S: bool, gram: bool = False) -> float:
        """Largest eigenvalue of E^T Q E + R (+ S) by power iteration (a lower bound, tight to a few %). With a basis:
        of Phi^T (E^T Q E + R (+ S)) Phi, or with ``gram`` of the pencil (that, Phi^T Phi), i.e. of
        P (E^T Q E + R) P on the span (Rayleigh quotients in the metric Phi^T Phi)."""
        B = self._basis
        rng = np.random.default_rng(0)
        v = rng.standard_normal((tm.N if B is None else B.size, tm.m))
        lam = 0.0
        for _ in range(POWER_ITERATIONS):
            if B is not None and gram:
                v /= np.sqrt(float(np.sum(v * B.gram(v))))
                hv = self._H(tm, v, with_S)
                lam = float(np.sum(v * hv))
                v = B.gram_solve(hv)
                continue
            v /= np.linalg.norm(v)
            hv = self._H(tm, v, with_S)
            lam = float(np.sum(v * hv))
            v = hv
        return lam

    def _gradient_step(self, tm, w, e):
        """-beta (E^T Q e + R w); with a basis the coefficients -beta (Phi^T Phi)^-1 Phi^T (E^T Q e + R w)."""
        beta = self.beta
        if beta is None:
            beta = 1.0 / self.largest_eigenvalue(tm, with_S=False, gram=True)
        self.stats.residual = float(beta)
        g = self._grad(tm, w, e)
        return -beta * (g if self._basis is None else self._basis.gram_solve(g))

    def _norm_optimal_step(self, tm, w, e, x0: np.ndarray | None = None):
        """CG on (E^T Q E + S + R) dw = -(E^T Q e + R w); with a basis on
        Phi^T (E^T Q E + S + R) Phi dtheta = -Phi^T (E^T Q e + R w), preconditioned by the weights' part
        (Phi^T Phi) (x) (S + R) (a banded solve and an m x m one: CG then sees the samples' conditioning, not the
        Gram matrix's). Both stop at ||b - H x|| <= cg_tol ||b||."""
        if self._basis is not None:
            return self._pcg(tm, w, e)
        b = -self._grad(tm, w, e)
        x = np.zeros_like(b) if x0 is None else x0.copy()
        r = b - self._H(tm, x) if x0 is not None else b.copy()
        p = r.copy()
        rr = float(np.sum(r * r))
        bb = float(np.sum(b * b)) or 1.0
        k = 0
        while k < self.iterations and rr > self.tol ** 2 * bb:
            hp = self._H(tm, p)
            php = float(np.sum(p * hp))
            if not (np.isfinite(php) and php > 0):  # the residual is at rounding level: no further descent
                break
            a = rr / php
            x += a * p
            r -= a * hp
            rr_new = float(np.sum(r * r))
            p = r + (rr_new / rr) * p
            rr = rr_new
            k += 1
        self.stats.iterations = k
        self.stats.residual = float(np.sqrt(rr / bb))
        return x

    def _pcg(self, tm, w, e):
        B = self._basis
        assert B is not None
        W_inv = np.linalg.inv(self.S + self.R)  # S is positive definite for the solving rules

        def prec(r):
            return B.gram_solve(r) @ W_inv.T

        b = -self._grad(tm, w, e)
        x = np.zeros_like(b)
        r = b.copy()
        z = prec(r)
        p = z.copy()
        rz = float(np.sum(r * z))
        rr = float(np.sum(r * r))
        bb = float(np.sum(b * b)) or 1.0
        k = 0
        while k < self.iterations and rr > self.tol ** 2 * bb:
            hp = self._H(tm, p)
            php = float(np.sum(p * hp))
            if not (np.isfinite(php) and php > 0):  # the residual is at rounding level: no further descent
                break
            a = rz / php
            x += a * p
            r -= a * hp
            z = prec(r)
            rz_new = float(np.sum(r * z))
            p = z + (rz_new / rz) * p
            rz, rr = rz_new, float(np.sum(r * r))
            k += 1
        self.stats.iterations = k
        self.stats.residual = float(np.sqrt(rr / bb))
        return x

    def _constrained_step(self, tm, w, e):
        """FISTA on the box-constrained QP in dw: min 1/2 dw^T H dw + g^T dw, -lim - w <= dw <= lim - w (with a basis
        in dtheta, the box on the coefficients theta_j + dtheta)."""
        assert self.u_lim is not None  # the constrained rule is built with the input limits
        base = w if self._basis is None else self._basis.coefficients(w)
        lo, hi = -self.u_lim[None, :] - base, self.u_lim[None, :] - base
        g = self._grad(tm, w, e)
        L = self.largest_eigenvalue(tm, with_S=True) * 1.05  # margin over the power-iteration lower bound
        x0 = self._norm_optimal_step(tm, w, e)
        x = np.clip(x0, lo, hi)
        if np.array_equal(x, x0):  # the unconstrained optimum is feasible: it is the constrained one
            return x
        yv, t = x.copy(), 1.0
        k = 0
        for k in range(1, self.iterations + 1):  # noqa: B007 - k, the iterations done, is read after the loop
            x_new = np.clip(yv - (self._H(tm, yv) + g) / L, lo, hi)
            t_new = 0.5 * (1.0 + np.sqrt(1.0 + 4.0 * t * t))
            yv = x_new + ((t - 1.0) / t_new) * (x_new - x)
            step = float(np.linalg.norm(x_new - x))
            x, t = x_new, t_new
            if step <= self.tol * max(1.0, float(np.linalg.norm(x))):
                break
        self.stats.iterations += k
        return x

    def _model_free(self, problem: ILCProblem, w, e, j):
        Qe = self._Qm(e)
        scale = float(np.max(np.abs(Qe)))
        if not scale > 0:  # nothing to learn
            return w.copy()
        a = self.alpha / scale
        wbar = np.broadcast_to(w.mean(axis=0), w.shape).copy()
        e_probe = []
        for k, wp in enumerate((wbar, wbar + a * Qe[::-1])):
            ro = problem.simulate(wp, problem.disturbances_for(j), f"iteration {j}, model_free probe rollout {k + 1}",
                                  noise=problem.probe_noise(j, k))
            if ro.diverged:
                raise IlcrunError(
                    f"iteration {j}: the model_free probe rollout {k + 1} (feedforward "
                    f"{'the mean of w_j' if k == 0 else 'the mean of w_j + alpha Rev(Q e_j)'}) diverged at "
                    f"t = {ro.diverged_at:.3f} s ({ro.reason}); use a smaller controller.learning.alpha"
                )
            e_probe.append(ro.e)
        self.stats.extra_rollouts = 2
        grad = (e_probe[0] - e_probe[1])[::-1] / a          # ~ G^T Q e_j
        if self._basis is not None:  # the step projected onto the span: w + beta P (g - R w)
            return w + self.beta * self._basis.project(grad - w @ self.R.T)
        return w + self.beta * (grad - w @ self.R.T)


def lifted_map(problem: ILCProblem, ro, j: int) -> TrialMap:
    """The tangent of trial j's map w -> e about the recorded trial, on the controller's model's closed loop
    (:class:`ilcrun.loop.tangent.TrialMap` with ``loop = problem.model_loop()``)."""
    w = np.asarray(ro.u_ff, dtype=float)
    return TrialMap(problem, ro, w, ro.noise, problem.disturbances_for(j), loop=problem.model_loop())
