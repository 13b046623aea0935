"""Final equilibrium, linearisation (10), closed-loop eigenvalues and the stiffness bound.

Equilibrium. For the final output value y_f, find q~ with::

    C q~ = y_f                                           (p = m equations)
    [G(q~) + K (q~ - q_rest)]_i = 0   for passive i       (n - m equations: static balance)
    u~ = [G(q~) + K (q~ - q_rest)]_actuated               (the actuated rows of (1) at rest)

solved by :func:`scipy.optimize.root` (hybr) with the analytical Jacobian
``[C; (dG/dq + K)_passive]`` (``dG/dq`` from :func:`pinocchio.computeGeneralizedGravityDerivatives`).
Several equilibria can exist; the one returned is the one the solver reaches from the
guess (the end state of the last trial when there is one), and the report says so.

Open loop, eq. (10), at x~ = [q~, 0], u~::

    A = [[0, I], [-A21, -A22]],  A21 = M^-1 (dG/dq + K),  A22 = M^-1 H,  B = [0; M^-1 S],  C = [C1, 0]

Closed loop as implemented. The simulator applies ``u(x) = P (w + Gamma Ups_r D(x)^-1 Ups_r^-1 b(x))``
(:mod:`ilcrun.law`, ``P = (I + Gamma Ups_r)^-1``,
``b = Ups_0 (y_d - C q) + Ups_1 (y_d' - C q') + Ups_2 (y_d'' - C a0(x))``) and the plant moves
with ``q'' = ABA(q, q', S u(x) + tau_passive)``. Its Jacobian at (x~, w = u~, y_d = y_f, 0, 0) is
obtained analytically from :func:`pinocchio.computeABADerivatives` (for ``a0`` and, through the
linearity of q'' in tau, for ``dB/dq``)::

    du/dx = P Gamma Ups_r D^-1 (Ups_r^-1 db/dx - (dD/dx) s),   s = D^-1 Ups_r^-1 b
    A_cl  = [[0, I], [dq''/dq|_u + B du/dq, dq''/dv|_u + B du/dv]]

The paper's "linear counterpart" (Proposition 1) is
``u_fb = -(I + Gamma Ups_r)^-1 Lfb(x~) sum_i Ups_i C A^i z`` with ``A``, ``C`` of (10); at an
equilibrium with w = u~ the dD/dx terms cancel and both must agree (reported as
``closed_loop_agreement``).

Stiffness. Linearising the feedback as ``u_fb ~ F_q z_q + F_v z_v`` (``F = du/dx`` above), the
torque ``S u_fb`` acts as a spring ``-S F_q``, so the closed-loop stiffness is::

    K_fb = K - S F_q,        stiffness_distance = ||K - K_fb||_2 = ||S F_q||_2   (<= kappa ?)

``K`` is the joint spring matrix of (1) (gravity is not counted as stiffness).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import pinocchio as pin
from scipy import optimize

from .errors import IlcrunError
from .law import MixedILCLaw
from .model import ArmModel

UNSTABLE_TOL = 1e-9  # an eigenvalue with real part above this counts as unstable


class EquilibriumError(IlcrunError):
    """No static equilibrium reaching y_f was found."""


@dataclass
class Equilibrium:
    q: np.ndarray
    u: np.ndarray
    residual: float
    guess: np.ndarray
    guess_source: str


def gravity_jacobian(arm: ArmModel, q: np.ndarray) -> np.ndarray:
    """dG/dq (analytical, Pinocchio)."""
    return np.array(pin.computeGeneralizedGravityDerivatives(arm.model, arm.data, q), dtype=float)


def static_torque(arm: ArmModel, q: np.ndarray) -> np.ndarray:
    """G(q) + K (q - q_rest): the torque the joints must carry at rest."""
    return arm.gravity_torque(q) + arm.K * (q - arm.q_rest)


def as_output(C_or_output):
    """An output map from a matrix C (y = C q) or an output object (passed through)."""
    if hasattr(C_or_output, "evaluate"):
        return C_or_output
    from .output import LinearOutput

    return LinearOutput(np.asarray(C_or_output, dtype=float))


def find_equilibrium(arm: ArmModel, C, y_f: np.ndarray, guess: np.ndarray, guess_source: str) -> Equilibrium:
    """``C`` is the matrix of y = C q or an output map (frame outputs: h(q) and its Jacobian from Pinocchio)."""
    pas = arm.passive_idx
    act = arm.actuated_idx
    out = as_output(C)
    zero = np.zeros(arm.n)

    def fun(q):
        tau = static_torque(arm, q)
        y, Jy, _ = out.evaluate(arm, q, zero)
        F = np.concatenate([y - y_f, tau[pas]])
        J = np.vstack([Jy, (gravity_jacobian(arm, q) + np.diag(arm.K))[pas]])
        return F, J

    sol = optimize.root(fun, np.asarray(guess, dtype=float), jac=True, method="hybr", options={"xtol": 1e-14})
    q = sol.x
    tau = static_torque(arm, q)
    u = tau[act]
    residual = float(max(np.abs(out.evaluate(arm, q, zero)[0] - y_f).max(), np.abs(tau - arm.S @ u).max()))
    if not np.all(np.isfinite(q)) or residual > 1e-8:
        raise EquilibriumError(
            f"no static equilibrium with y = {np.round(y_f, 6).tolist()} found from the guess q = "
            f"{np.round(guess, 4).tolist()} ({guess_source}): residual {residual:.3g} ({' '.join(str(sol.message).split())})")
    return Equilibrium(q=q, u=u, residual=residual, guess=np.asarray(guess, dtype=float), guess_source=guess_source)


def open_loop(arm: ArmModel, C, q: np.ndarray):
    """(A, B, Cx) of eq. (10) at x~ = [q, 0] (C1 = dh/dq at q for a frame output)."""
    n = arm.n
    C = as_output(C).evaluate(arm, q, np.zeros(n))[1]
    M = arm.mass_matrix(q)
    A21 = np.linalg.solve(M, gravity_jacobian(arm, q) + np.diag(arm.K))
    A22 = np.linalg.solve(M, np.diag(arm.H))
    B2 = np.linalg.solve(M, arm.S)
    A = np.block([[np.zeros((n, n)), np.eye(n)], [-A21, -A22]])
    B = np.vstack([np.zeros((n, arm.m)), B2])
    Cx = np.hstack([C, np.zeros((C.shape[0], n))])
    return A, B, Cx


@dataclass
class ClosedLoopJacobian:
    """Jacobians of the implemented closed loop x' = F(x, w) at one (x, w, y_d)."""

    A: np.ndarray        # dF/dx (2n x 2n)
    Bw: np.ndarray       # dF/dw (2n x m)
    du_dx: np.ndarray    # (m x 2n)
    du_dw: np.ndarray    # (m x m)
    da_dx: np.ndarray    # dq''/dx (n x 2n), plant, with the feedback
    da_dw: np.ndarray    # (n x m)
    dD_dq: np.ndarray    # (m x m x n) controller decoupling matrix derivative
    D: np.ndarray        # (m x m)
    u: np.ndarray        # (m,)
    a: np.ndarray        # (n,) plant acceleration


def _aba_derivatives(arm: ArmModel, q, v, tau):
    dq, dv, _ = pin.computeABADerivatives(arm.model, arm.data, q, v, tau)
    return np.array(dq), np.array(dv)


def closed_loop_point(plant, ctrl, out, law, q, v, w, yd):
    """(u, q'', D) of the implemented closed loop at one state through the law's general path (``model`` loop):
    ``lie = [y, J q', J a0 + J' q']`` and ``D = J M^-1 S`` on the controller's model, q'' on the plant."""
    a0 = pin.aba(ctrl.model, ctrl.data, q, v, ctrl.passive_torque(q, v)).copy()
    B = np.array(pin.computeMinverse(ctrl.model, ctrl.data, q))[:, ctrl.actuated_idx]
    y0, J, Jdv = out.evaluate(ctrl, q, v)
    D = J @ B
    u = law.feedback_input(w, D, np.stack([y0, J @ v, J @ a0 + Jdv], axis=-1), yd) if law.feedback else w
    a = pin.aba(plant.model, plant.data, q, v, plant.S @ u + plant.passive_torque(q, v)).copy()
    return u, a, D


def _closed_loop_fd(plant, ctrl, out, law, q, v, w, yd, h=1e-6) -> ClosedLoopJacobian:
    """Frame outputs: the same Jacobians by central differences of the law's general path (``model`` loop)."""
    n, m = plant.n, plant.m

    def parts(x, ww):
        return closed_loop_point(plant, ctrl, out, law, x[:n], x[n:], ww, yd)

    x = np.concatenate([q, v])
    u, a, D = parts(x, w)
    du_dx, da_dx, dD = np.zeros((m, 2 * n)), np.zeros((n, 2 * n)), np.zeros((m, m, n))
    for i in range(2 * n):
        e = np.zeros(2 * n)
        e[i] = h
        up, ap, Dp = parts(x + e, w)
        um, am, Dm = parts(x - e, w)
        du_dx[:, i], da_dx[:, i] = (up - um) / (2 * h), (ap - am) / (2 * h)
        if i < n:
            dD[:, :, i] = (Dp - Dm) / (2 * h)
    du_dw, da_dw = np.zeros((m, m)), np.zeros((n, m))
    for i in range(m):
        e = np.zeros(m)
        e[i] = h
        up, ap, _ = parts(x, w + e)
        um, am, _ = parts(x, w - e)
        du_dw[:, i], da_dw[:, i] = (up - um) / (2 * h), (ap - am) / (2 * h)
    A = np.vstack([np.hstack([np.zeros((n, n)), np.eye(n)]), da_dx])
    Bw = np.vstack([np.zeros((n, m)), da_dw])
    return ClosedLoopJacobian(A=A, Bw=Bw, du_dx=du_dx, du_dw=du_dw, da_dx=da_dx, da_dw=da_dw, dD_dq=dD, D=D, u=u, a=a)


def closed_loop_jacobian(plant: ArmModel, ctrl: ArmModel, C, law: MixedILCLaw, q: np.ndarray,
                         v: np.ndarray, w: np.ndarray, yd: np.ndarray) -> ClosedLoopJacobian:
    """Analytical Jacobian of the simulator's closed loop (``model`` loop resolution) at one point.

    ``yd`` is the reference [y_d, y_d', y_d''] as a p x 3 array. ``C`` is the matrix of a linear output or an output
    map; for a frame output the Jacobian is taken by central differences of the law's general path instead.
    """
    out = as_output(C)
    if not out.linear:
        return _closed_loop_fd(plant, ctrl, out, law, q, v, w, yd)
    C = out.C
    n, m, r = plant.n, plant.m, law.r
    U = law.ups_fb
    Ur = U[r]
    # controller model: drift a0c, B = M^-1 S, D and their derivatives
    tau0c = ctrl.passive_torque(q, v)
    a0c = pin.aba(ctrl.model, ctrl.data, q, v, tau0c).copy()
    Minv_c = np.array(pin.computeMinverse(ctrl.model, ctrl.data, q))
    Bc = Minv_c[:, ctrl.actuated_idx]
    D = C @ Bc
    d0q, d0v = _aba_derivatives(ctrl, q, v, tau0c)
    da0_dx = np.hstack([d0q - Minv_c * ctrl.K[None, :], d0v - Minv_c * ctrl.H[None, :]])
    dD_dq = np.empty((m, m, n))
    for k in range(m):
        dkq, _ = _aba_derivatives(ctrl, q, v, tau0c + ctrl.S[:, k])
        dD_dq[:, k, :] = C @ (dkq - d0q)  # d(M^-1 S e_k)/dq, by linearity of q'' in tau
    if law.feedback:
        P = law.loop_inv
        b = (U[0] @ (yd[:, 0] - C @ q) + U[1] @ (yd[:, 1] - C @ v) + Ur @ (yd[:, 2] - C @ a0c))
        db_dx = -np.hstack([U[0] @ C, U[1] @ C]) - Ur @ C @ da0_dx
        s = np.linalg.solve(D, law.Ur_fb_inv @ b)
        dDs = np.concatenate([np.einsum("akj,k->aj", dD_dq, s), np.zeros((m, n))], axis=1)
        ds_dx = np.linalg.solve(D, law.Ur_fb_inv @ db_dx - dDs)
        u = P @ (w + law.scale_fb * Ur @ s)
        du_dx = P @ (law.scale_fb * Ur) @ ds_dx
        du_dw = P
    else:
        u = np.asarray(w, dtype=float)
        du_dx = np.zeros((m, 2 * n))
        du_dw = np.eye(m)
    # plant
    tau_p = plant.S @ u + plant.passive_torque(q, v)
    a = pin.aba(plant.model, plant.data, q, v, tau_p).copy()
    Minv_p = np.array(pin.computeMinverse(plant.model, plant.data, q))
    Bp = Minv_p[:, plant.actuated_idx]
    dpq, dpv = _aba_derivatives(plant, q, v, tau_p)
    da_dx = np.hstack([dpq - Minv_p * plant.K[None, :], dpv - Minv_p * plant.H[None, :]]) + Bp @ du_dx
    da_dw = Bp @ du_dw
    A = np.vstack([np.hstack([np.zeros((n, n)), np.eye(n)]), da_dx])
    Bw = np.vstack([np.zeros((n, m)), da_dw])
    return ClosedLoopJacobian(A=A, Bw=Bw, du_dx=du_dx, du_dw=du_dw, da_dx=da_dx, da_dw=da_dw, dD_dq=dD_dq, D=D, u=u, a=a)


def linear_counterpart(A: np.ndarray, Cx: np.ndarray, law: MixedILCLaw, D: np.ndarray) -> np.ndarray:
    """Feedback gain of Proposition 1: u_fb = -(I + Gamma Ups_r)^-1 Lfb sum_i Ups_i C A^i z (m x 2n)."""
    if not law.feedback:
        return np.zeros((D.shape[0], A.shape[0]))
    S = sum(law.ups_fb[i] @ Cx @ np.linalg.matrix_power(A, i) for i in range(law.r + 1))
    return -law.loop_inv @ law.L_fb(D) @ S


def n_unstable(eigs: np.ndarray) -> int:
    return int(np.sum(eigs.real > UNSTABLE_TOL))


@dataclass
class StabilityReport:
    q_eq: np.ndarray
    u_eq: np.ndarray
    residual: float
    guess_source: str
    A: np.ndarray
    B: np.ndarray
    C: np.ndarray
    eig_open: np.ndarray
    n_unstable: int
    stabilizable: bool           # Proposition 1: n_unstable <= r m
    A_closed: np.ndarray
    eig_closed: np.ndarray
    eig_closed_linear_counterpart: np.ndarray
    closed_loop_agreement: float  # max |A_cl - A_lc| entry
    n_unstable_closed: int
    stable_closed: bool
    K_open: np.ndarray
    K_closed: np.ndarray
    stiffness_distance: float
    kappa: float
    stiffness_ok: bool
    feedback_scale: float
    feedforward_at_end: np.ndarray | None = None
    notes: list[str] = field(default_factory=list)

    def datasets(self) -> dict:
        keys = ["q_eq", "u_eq", "residual", "A", "B", "C", "eig_open", "n_unstable", "stabilizable", "A_closed",
                "eig_closed", "eig_closed_linear_counterpart", "closed_loop_agreement", "n_unstable_closed",
                "stable_closed", "K_open", "K_closed", "stiffness_distance", "kappa", "stiffness_ok", "feedback_scale"]
        return {k: getattr(self, k) for k in keys}


def _sort(e: np.ndarray) -> np.ndarray:
    return e[np.lexsort((e.imag, e.real))]


def analyze_law(plant: ArmModel, ctrl: ArmModel, C: np.ndarray, law: MixedILCLaw, eq: Equilibrium,
                y_f: np.ndarray, kappa: float, r: int) -> StabilityReport:
    """Open loop (10), closed loop as implemented and linear counterpart, stiffness, at an equilibrium."""
    n, m = plant.n, plant.m
    A, B, Cx = open_loop(plant, C, eq.q)
    eig_open = _sort(np.linalg.eigvals(A))
    nu = n_unstable(eig_open)
    yd = np.stack([y_f, np.zeros_like(y_f), np.zeros_like(y_f)], axis=-1)
    J = closed_loop_jacobian(plant, ctrl, C, law, eq.q, np.zeros(n), eq.u, yd)
    eig_cl = _sort(np.linalg.eigvals(J.A))
    Klc = linear_counterpart(A, Cx, law, J.D)
    A_lc = A + B @ Klc
    eig_lc = _sort(np.linalg.eigvals(A_lc))
    F_q = J.du_dx[:, :n]
    K_open = np.diag(plant.K)
    K_closed = K_open - plant.S @ F_q
    dist = float(np.linalg.norm(K_open - K_closed, 2))
    notes = [f"equilibrium reached by the solver from {eq.guess_source}; other equilibria with the same y_f may exist"]
    if law.loop != "model":
        notes.append("closed loop linearised with the 'model' loop resolution (the run used 'previous_step')")
    return StabilityReport(
        q_eq=eq.q, u_eq=eq.u, residual=eq.residual, guess_source=eq.guess_source, A=A, B=B, C=Cx,
        eig_open=eig_open, n_unstable=nu, stabilizable=nu <= r * m, A_closed=J.A, eig_closed=eig_cl,
        eig_closed_linear_counterpart=eig_lc, closed_loop_agreement=float(np.abs(J.A - A_lc).max()),
        n_unstable_closed=n_unstable(eig_cl), stable_closed=n_unstable(eig_cl) == 0 and bool(np.all(eig_cl.real < -UNSTABLE_TOL)),
        K_open=K_open, K_closed=K_closed, stiffness_distance=dist, kappa=float(kappa), stiffness_ok=dist <= kappa,
        feedback_scale=law.scale_fb if law.feedback else 0.0, notes=notes,
    )


def final_guess(exp, result=None) -> tuple[np.ndarray, str]:
    """The trial end state if there is a finite one, else the least-squares solution of C q = y_f."""
    if result is not None:
        for ro in ([result.evaluation] if result.evaluation is not None else []) + result.iterations[::-1]:
            if ro is not None and np.all(np.isfinite(ro.q[-1])):
                return ro.q[-1].copy(), "the end state of the " + ("evaluation rollout" if ro is result.evaluation else "last finite trial")
    yf = exp.y_d[-1, :, 0]
    y0, J, _ = exp.output.evaluate(exp.ctrl, exp.q0, np.zeros(exp.plant.n))
    guess = exp.q0 + np.linalg.lstsq(J, yf - y0, rcond=None)[0]
    return guess, "the least-squares solution of h(q) = y_f linearised at q0 (no finite trial)"


def closed_loop_equilibrium(exp, w: np.ndarray, guess: np.ndarray) -> np.ndarray:
    """q with q'' = 0, q' = 0 of the implemented closed loop (plant + law on the controller's model) for a constant
    feedforward w and the reference held at y_f (scipy root, Jacobian from :func:`closed_loop_jacobian`)."""
    n = exp.plant.n
    yd = np.stack([exp.y_d[-1, :, 0], np.zeros(exp.output.p), np.zeros(exp.output.p)], axis=-1)

    def fun(q):
        J = closed_loop_jacobian(exp.plant, exp.ctrl, exp.output, exp.law, q, np.zeros(n), w, yd)
        return J.a, J.da_dx[:, :n]

    sol = optimize.root(fun, np.asarray(guess, dtype=float), jac=True, method="hybr", options={"xtol": 1e-14})
    res = float(np.abs(fun(sol.x)[0]).max())
    if not np.all(np.isfinite(sol.x)) or res > 1e-8:
        raise EquilibriumError(f"no rest point of the closed loop with the final feedforward {np.round(w, 4).tolist()} "
                               f"found from q = {np.round(guess, 4).tolist()}: residual {res:.3g} "
                               f"({' '.join(str(sol.message).split())})")
    return sol.x


def analyze(exp, result=None) -> StabilityReport:
    """The stability report of an experiment (after a run: about the end state it reached).

    With a model error (plant != controller's model) the plant's static equilibrium for y_f is not a rest point of
    the implemented closed loop (the law acts on the model's prediction of y''). Then the closed loop is linearised
    at its own rest point for the last trial's final feedforward (or u_eq of the model when there is no trial), the
    open loop (10) at the plant's static equilibrium, and the report says so.
    """
    guess, source = final_guess(exp, result)
    y_f = exp.y_d[-1, :, 0]
    eq = find_equilibrium(exp.plant, exp.output, y_f, guess, source)
    rep = analyze_law(exp.plant, exp.ctrl, exp.output, exp.law, eq, y_f, exp.cfg.controller.kappa, exp.r)
    if exp.ctrl is not exp.plant:
        w_end = None
        if result is not None and result.iterations and np.all(np.isfinite(result.iterations[-1].u_ff[-1])):
            w_end = result.iterations[-1].u_ff[-1]
        if w_end is None:
            w_end = find_equilibrium(exp.ctrl, exp.output, y_f, guess, source).u
        try:
            q_cl = closed_loop_equilibrium(exp, w_end, eq.q)
        except EquilibriumError as exc:
            q_cl = None
            rep.notes.append(f"model error: {exc}; the closed loop is linearised at the plant's static equilibrium with "
                             "w = u_eq, which is only approximately a rest point of the implemented loop")
    if exp.ctrl is not exp.plant and q_cl is not None:
        yd = np.stack([y_f, np.zeros_like(y_f), np.zeros_like(y_f)], axis=-1)
        J = closed_loop_jacobian(exp.plant, exp.ctrl, exp.output, exp.law, q_cl, np.zeros(exp.plant.n), w_end, yd)
        eig_cl = _sort(np.linalg.eigvals(J.A))
        K_closed = rep.K_open - exp.plant.S @ J.du_dx[:, :exp.plant.n]
        dist = float(np.linalg.norm(rep.K_open - K_closed, 2))
        rep.A_closed, rep.eig_closed, rep.K_closed, rep.stiffness_distance = J.A, eig_cl, K_closed, dist
        rep.stiffness_ok = dist <= rep.kappa
        rep.n_unstable_closed = n_unstable(eig_cl)
        rep.stable_closed = rep.n_unstable_closed == 0 and bool(np.all(eig_cl.real < -UNSTABLE_TOL))
        rep.closed_loop_agreement = float("nan")
        rep.notes.append(
            f"model error: closed loop linearised at its rest point q = {np.round(q_cl, 4).tolist()} with the final "
            f"feedforward {np.round(w_end, 4).tolist()} (y = {np.round(exp.output.evaluate(exp.plant, q_cl, 0 * q_cl)[0], 4).tolist()}, not exactly "
            f"y_f); the linear counterpart is at the plant's static equilibrium and is not expected to agree")
    if result is not None and result.iterations:
        last = result.iterations[-1]
        rep.feedforward_at_end = last.u_ff[-1] if np.all(np.isfinite(last.u_ff[-1])) else None
    return rep


def kappa_rule(exp) -> tuple[float, StabilityReport, list[tuple[float, bool, float]]]:
    """gain_rule 'kappa': the Gamma_fb of largest |Gamma| on the grid with a stable equilibrium and ||K - K_fb|| <= kappa,
    evaluated on the controller's model (the plant is unknown to the controller).

    Returns (scale, report at that scale, [(scale, stable, distance) for every grid point]).
    Raises IlcrunError if no grid point qualifies.
    """
    ks = exp.cfg.controller.kappa_search
    kappa = exp.cfg.controller.kappa
    guess, source = final_guess(exp, None)
    y_f = exp.y_d[-1, :, 0]
    ctrl = exp.ctrl  # the controller can only tune on its own model
    eq = find_equilibrium(ctrl, exp.output, y_f, guess, source)
    Ur = exp.law.ups_fb[exp.r]
    table = []
    best = None
    for g in np.linspace(ks.scale_min, ks.scale_max, ks.num):
        if abs(np.linalg.det(np.eye(exp.plant.m) + g * Ur)) < 1e-9:
            continue
        rep = analyze_law(ctrl, ctrl, exp.output, exp.law.with_feedback_scale(g), eq, y_f, kappa, exp.r)
        table.append((float(g), rep.stable_closed, rep.stiffness_distance))
        if rep.stable_closed and rep.stiffness_ok and (best is None or abs(g) > abs(best[0])):
            best = (float(g), rep)
    if best is None:
        raise IlcrunError(
            f"controller.gain_rule = 'kappa': no feedback scale in [{ks.scale_min:g}, {ks.scale_max:g}] ({ks.num} points) "
            f"makes the final equilibrium stable with ||K - K_fb|| <= kappa = {kappa:g}")
    return best[0], best[1], table
