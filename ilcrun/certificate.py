"""Convergence diagnostics: pointwise contraction factors and the lifted trial-to-trial map.

Pointwise (along each rollout; the gains from the controller's model's D(x), the plant's D_plant(x)
where they differ, else D_plant = D)::

    rho_ff(t) = || I - Lff(t) Ups^ff_r D_plant(x(t)) ||_2          (= |1 - Gamma_ff eps| for the rule (6))
    rho_fb(t) = || (I + Lfb(t) Ups^fb_r D_plant(x(t)))^-1 ||_2      (= 1/|1 + Gamma_fb Ups_r| for the rule (6))

These are the factors of the paper's proof sketch; for the gains (6) they are constant and
say nothing about the low-frequency behaviour, which is why the lifted map is needed.

Lifted map. The trial map is ``w_{j+1} = T(w_j)``: simulate the trial with feedforward
``w_j``, then ``w_{j+1} = u_j + Lff_j e_j`` (optionally Q-filtered). It is linearised about
one trajectory (x(t), w(t)) on a decimated grid of ``blocks`` blocks of length Delta:
``delta w`` is piecewise constant over blocks, the closed loop is linearised analytically at
each block start (:func:`ilcrun.stability.closed_loop_jacobian`) and discretised exactly
with a zero-order hold, ``[Phi, Gam] = expm([[A, Bw], [0, 0]] Delta)``. At block b::

    dx_{b+1} = Phi_b dx_b + Gam_b dw_b,           dx_0 = 0 (every trial starts at x(0))
    du_b     = du/dx dx_b + du/dw dw_b
    dy_b     = [C dq_b, C dv_b, C (da/dx dx_b + da/dw dw_b)]
    de_b     = -sum_i Ups^ff_i dy_b^(i)
    d(Lff e)_b = Lff_b de_b - D_b^-1 (dD/dq dq_b) Lff_b e_b

stacked into one (blocks m) x (blocks m) matrix T. Its spectral radius rho(T) decides
asymptotic convergence; ||T||_2 > 1 with rho < 1 means transient growth, and
``growth = max_{1 <= j <= J} ||T^j||_2`` bounds how much a perturbation of the input can
grow over the J configured iterations.

Verdicts: ``diverges`` (the linearisation trial itself diverged, the equilibrium's closed
loop is unstable -- the error then grows in time once the motion settles -- or rho >= 1); ``explosive transient`` (growth > GROWTH_LIMIT = 10);
``converges`` otherwise (``monotone`` when ||T||_2 < 1).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy.linalg import expm

from .stability import closed_loop_jacobian, closed_loop_point

GROWTH_LIMIT = 10.0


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
    if law.feedback:
        Lfb = np.stack([law.L_fb(d) for d in Dk]) if m > 1 else law.scale_fb * law.ups_fb[law.r] / Dk * law.Ur_fb_inv
        rfb = np.linalg.norm(np.linalg.inv(I + Lfb @ law.ups_fb[law.r] @ Dp), 2, axis=(1, 2))
    else:
        rfb = np.ones(len(Dk))
    return dict(D_min=dmin, D_max=dmax, D_sign=sign, rho_ff_max=float(rff.max()), rho_fb_max=float(rfb.max()))


@dataclass
class Certificate:
    verdict: str
    spectral_radius: float
    sigma_max: float
    growth: float
    growth_iterations: int
    blocks: int
    block_dt: float
    about: str
    T: np.ndarray | None = None
    growth_curve: np.ndarray | None = None
    notes: list[str] = field(default_factory=list)

    def summary(self) -> str:
        if self.verdict == "diverges":
            return f"diverges: {'; '.join(self.notes)}"
        return (f"{self.verdict}: spectral radius {self.spectral_radius:.3g}, largest singular value {self.sigma_max:.3g}, "
                f"max_j<={self.growth_iterations} ||T^j|| = {self.growth:.3g}")


def _output_rows(exp, J, q, v, w, yd, h=1e-6):
    """Sensitivities of the measured [y, y', y''] to (x, w) at one point: (Y0x, Y1x, Y2x, Y2w).

    Linear output: ``[C, 0]``, ``[0, C]``, ``C dq''/dx``, ``C dq''/dw``. Frame output: central differences of
    ``[h(q), J q', J q'' + J' q']`` with q'' the plant's acceleration under the law (as in the simulator).
    """
    out, n = exp.output, exp.plant.n
    if out.linear:
        C = out.C
        Z = np.zeros_like(C)
        return np.hstack([C, Z]), np.hstack([Z, C]), C @ J.da_dx, C @ J.da_dw
    plant = exp.plant

    def g(x, ww):
        qq, vv = x[:n], x[n:]
        _, a, _ = closed_loop_point(plant, exp.ctrl, out, exp.law, qq, vv, ww, yd)
        y0, Jy, Jdv = out.evaluate(plant, qq, vv)
        return np.concatenate([y0, Jy @ vv, Jy @ a + Jdv])

    x = np.concatenate([q, v])
    Gx = np.column_stack([(g(x + h * e, w) - g(x - h * e, w)) / (2 * h) for e in np.eye(2 * n)])
    Gw = np.column_stack([(g(x, w + h * e) - g(x, w - h * e)) / (2 * h) for e in np.eye(len(w))])
    p = out.p
    return Gx[:p], Gx[p:2 * p], Gx[2 * p:], Gw[2 * p:]


def lifted_map(exp, ro, w: np.ndarray, blocks: int = 200, notes: list | None = None) -> tuple[np.ndarray, float]:
    """The lifted trial-to-trial Jacobian T (blocks*m square) about rollout ``ro`` with feedforward ``w``.

    A Q-filter whose cut-off is not below the block grid's Nyquist frequency 1/(2 Delta) passes everything the grid
    can represent and is taken as the identity there (a note is appended to ``notes``).
    """
    plant, ctrl, law, C = exp.plant, exp.ctrl, exp.law, exp.output
    n, m = plant.n, plant.m
    N = len(ro.t)
    L = max(1, (N - 1) // blocks)
    ks = np.arange(0, N - 1, L)[:blocks]
    Nb = len(ks)
    Delta = L * exp.dt
    U = law.ups_ff
    X = np.zeros((2 * n, Nb * m))
    Tu = np.zeros((Nb * m, Nb * m))
    Tl = np.zeros((Nb * m, Nb * m))
    for b, k in enumerate(ks):
        J = closed_loop_jacobian(plant, ctrl, C, law, ro.q[k], ro.dq[k], w[k], ro.y_d[k])
        E = np.zeros((m, Nb * m))
        E[:, b * m:(b + 1) * m] = np.eye(m)
        rows = slice(b * m, (b + 1) * m)
        Tu[rows] = J.du_dx @ X + J.du_dw @ E
        Y0x, Y1x, Y2x, Y2w = _output_rows(exp, J, ro.q[k], ro.dq[k], w[k], ro.y_d[k])
        dy0 = Y0x @ X
        dy1 = Y1x @ X
        dy2 = Y2x @ X + Y2w @ E
        de = -(U[0] @ dy0 + U[1] @ dy1 + U[2] @ dy2)
        Lff = law.L_ff(J.D[None])[0]
        inc = Lff @ ro.e[k]
        if law.ff_rule == "arimoto":  # constant learning gain
            corr = np.zeros((m, n))
        else:
            corr = -np.linalg.solve(J.D, np.einsum("akj,k->aj", J.dD_dq, inc))  # (m x n): d(Lff) dq applied to e
        Tl[rows] = Lff @ de + corr @ X[:n]
        Z = np.zeros((2 * n + m, 2 * n + m))
        Z[:2 * n, :2 * n] = J.A
        Z[:2 * n, 2 * n:] = J.Bw
        Phi = expm(Z * Delta)
        X = Phi[:2 * n, :2 * n] @ X + Phi[:2 * n, 2 * n:] @ E
    if not law.feedforward:
        return np.eye(Nb * m), Delta
    if law.qfilter is None:
        return Tu + Tl, Delta
    if law.qfilter.cutoff >= 0.5 / Delta:
        if notes is not None:
            notes.append(f"Q-filter cut-off {law.qfilter.cutoff:g} Hz >= the block grid's Nyquist {0.5 / Delta:g} Hz: "
                         "taken as the identity on the grid (use more --blocks to resolve it)")
        return Tu + Tl, Delta
    Q = law.qfilter.matrix(Nb, Delta)
    Qm = np.kron(Q, np.eye(m))
    if law.qfilter.apply == "input":
        return Qm @ (Tu + Tl), Delta
    return Tu + Qm @ Tl, Delta


def certify(exp, ro, w: np.ndarray, stability=None, blocks: int = 200, iterations: int | None = None,
            about: str = "") -> Certificate:
    """Verdict on learning convergence about rollout ``ro`` (see the module docstring)."""
    J = iterations or exp.cfg.iterations
    notes = []
    if ro.diverged:
        notes.append(f"{about or 'the linearisation trial'} itself diverges at t = {ro.diverged_at:.3f} s under this law")
    if stability is not None and not stability.stable_closed:
        notes.append(f"the final equilibrium is unstable in closed loop (max Re = {stability.eig_closed.real.max():.3g} 1/s)")
    if ro.diverged:
        return Certificate("diverges", float("nan"), float("nan"), float("nan"), J, blocks, float("nan"), about, notes=notes)
    T, Delta = lifted_map(exp, ro, w, blocks, notes)
    rho = float(np.max(np.abs(np.linalg.eigvals(T))))
    smax = float(np.linalg.norm(T, 2))
    curve = []
    P = np.eye(T.shape[0])
    for _ in range(J):
        P = T @ P
        curve.append(np.linalg.norm(P, 2))
    growth = float(max(curve)) if curve else 1.0
    if rho >= 1.0:
        notes.append(f"spectral radius {rho:.3g} >= 1")
    if rho >= 1.0 or ro.diverged or (stability is not None and not stability.stable_closed):
        verdict = "diverges"
    elif growth > GROWTH_LIMIT:
        verdict = "explosive transient"
        notes.append(f"an input perturbation can grow {growth:.3g}x within {J} iterations (limit {GROWTH_LIMIT:g})")
    else:
        verdict = "converges" + (" (monotone)" if smax < 1 else "")
    return Certificate(verdict, rho, smax, growth, J, T.shape[0] // exp.plant.m, Delta, about, T=T,
                       growth_curve=np.array(curve), notes=notes)
