"""One trial (rollout) of the closed loop: fixed-step RK4 with the input held over each step.

Samples ``t_k = k dt``, k = 0 .. N-1 with ``N = T/dt + 1``. At each sample:

1. apply the disturbances scheduled at t_k (``q[joints] += delta``);
2. one ABA call on the *controller's* model gives ``a0(x_k)``, one ``computeMinverse(q)``
   gives ``B = M^-1 S`` (the data-only variant after ABA does *not* return M^-1 in
   Pinocchio 3/4: it leaves the off-diagonal blocks zero), hence
   ``D(x_k) = C B`` and ``L_f^2 h(x_k) = C a0``; the law computes the input
   ``u_k = (I + Lfb Ups_r D)^-1 (w_k + Lfb a_k)`` (see :mod:`ilcrun.law`);
3. the plant's acceleration at the sample is ``q''_k = a0 + B u_k`` (shared with step 2
   when the plant is the controller's model), the first RK4 stage;
4. three more ABA calls give the remaining RK4 stages with u_k held:
   ``x_{k+1} = x_k + dt/6 (k1 + 2 k2 + 2 k3 + k4)``.

The input at the last sample is computed and recorded but not integrated.

Divergence: the rollout stops when a state is not finite, ``|q_i| > q_max`` or
``|q'_i| > dq_max``; the samples after it are NaN. The relative-degree check
(Assumption 1) looks at D(x) at every sample: smallest singular value below ``d_min``
or condition number above ``d_cond_max`` raises :class:`RelativeDegreeError`.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import pinocchio as pin

from .errors import RelativeDegreeError
from .law import MixedILCLaw
from .model import ArmModel
from .output import LinearOutput


@dataclass
class Disturbance:
    """At sample k: ``displacement`` q[idx] += delta; ``impulse`` q' += M(q)^-1 p with p[idx] = delta;
    ``torque``: tau_ext[idx] = delta on the steps k .. k_end - 1 (held over each step like u)."""

    k: int
    idx: np.ndarray
    delta: np.ndarray
    kind: str = "displacement"
    k_end: int | None = None


@dataclass
class Rollout:
    t: np.ndarray          # (N,)
    q: np.ndarray          # (N, n)
    dq: np.ndarray         # (N, n)
    ddq: np.ndarray        # (N, n)
    u: np.ndarray          # (N, m)
    u_ff: np.ndarray       # (N, m)
    u_fb: np.ndarray       # (N, m)
    y: np.ndarray          # (N, p, r+1) measured output and derivatives (y'' from the plant's q'')
    y_d: np.ndarray        # (N, p, r+1)
    D: np.ndarray          # (N, m, m) controller-model decoupling matrix
    e: np.ndarray          # (N, p) feedforward composite error (5) with Ups_ff (the learning error)
    e_fb: np.ndarray       # (N, p) feedback composite error (5) with Ups_fb
    rms: float             # RMS of y_d - y over the horizon (all outputs)
    diverged: bool = False
    diverged_at: float | None = None
    reason: str = ""
    disturbances: list = field(default_factory=list)
    D_plant: np.ndarray | None = None   # (N, m, m) plant decoupling matrix, when the plant is not the controller's model
    noise: np.ndarray | None = None     # (N, p, r+1) measurement noise added to what the law saw

    @property
    def valid(self) -> int:
        """Number of finite samples."""
        ok = np.isfinite(self.q).all(axis=1)
        return int(ok.sum()) if not ok.all() else len(self.t)


def check_decoupling(D: np.ndarray, t: np.ndarray, d_min: float, d_cond_max: float, where: str) -> None:
    """Raise RelativeDegreeError at the first sample where D is (nearly) singular."""
    finite = np.isfinite(D).all(axis=(1, 2))
    if not finite.any():
        return
    sv = np.linalg.svd(D[finite], compute_uv=False)
    smin, smax = sv[:, -1], sv[:, 0]
    with np.errstate(divide="ignore"):
        cond = np.where(smin > 0, smax / np.where(smin > 0, smin, 1.0), np.inf)
    bad = (smin < d_min) | (cond > d_cond_max)
    if bad.any():
        i = int(np.flatnonzero(bad)[0])
        k = int(np.flatnonzero(finite)[i])
        raise RelativeDegreeError(
            f"{where}: relative degree lost at t = {t[k]:.4f} s: decoupling matrix D(x) = C M^-1 S has smallest "
            f"singular value {smin[i]:.3g} (threshold divergence.d_min = {d_min:g}) and condition number "
            f"{cond[i]:.3g} (threshold divergence.d_cond_max = {d_cond_max:g}); Assumption 1 fails, the gains (6) need D^-1"
        )


def rollout(plant: ArmModel, ctrl: ArmModel, output: LinearOutput, law: MixedILCLaw, y_d: np.ndarray,
            w: np.ndarray, q0: np.ndarray, dt: float, disturbances: list[Disturbance] = (),
            q_max: float = 100.0, dq_max: float = 1e4, noise: np.ndarray | None = None) -> Rollout:
    """Simulate one trial with feedforward ``w`` (N x m); see the module docstring.

    ``noise`` (N x p x (r+1)) is added to the measured [y, y', y''] the law sees: the feedback's composite error
    and the recorded errors ``e``, ``e_fb`` use ``y + noise``; ``y`` and the RMS are the true output's.
    """
    if not output.linear:
        return _rollout_general(plant, ctrl, output, law, y_d, w, q0, dt, disturbances, q_max, dq_max, noise)
    N = y_d.shape[0]
    n, m, r = plant.n, plant.m, law.r
    C = output.C
    t = np.arange(N) * dt
    nan = np.nan
    X = np.full((N, 2 * n), nan)
    A = np.full((N, n), nan)
    U = np.full((N, m), nan)
    Dall = np.full((N, m, m), nan)

    # --- per-sample constants of the law (see ilcrun.law): b_k = c_k - G0 q - G1 v - G2 acc
    Ur = law.ups_fb[r]
    w = np.asarray(w, dtype=float)
    c = np.einsum("iab,kbi->ka", law.ups_fb, y_d)  # (N, m)
    if noise is not None:  # the feedback sees y + n0, y' + n1 (and y'' + n2 when y'' is measured: previous_step)
        nz = noise.copy()
        if law.loop == "model":
            nz[:, :, r] = 0.0
        c = c - np.einsum("iab,kbi->ka", law.ups_fb, nz)
    G0 = law.ups_fb[0] @ C
    G1 = law.ups_fb[1] @ C
    G2 = Ur @ C
    P = law.input_map
    gUr = law.scale_fb * Ur
    Ur_inv = law.Ur_fb_inv
    feedback = law.feedback
    model_loop = law.loop == "model"
    scalar = m == 1
    if scalar:
        g_s = float(law.scale_fb)  # Lfb = Gamma Ups_r D^-1 Ups_r^-1 = Gamma / D for m = 1
        P_s = float(P[0, 0])

    pm, pdata = plant.model, plant.data
    cm, cdata = ctrl.model, ctrl.data
    same = ctrl is plant
    S = plant.S
    act = plant.actuated_idx
    # passive torque -K (q - q_rest) - H q' = Kqr - KH @ x with the stacked state x = [q; q']
    KH = np.hstack([np.diag(plant.K), np.diag(plant.H)])
    Kqr = plant.K * plant.q_rest
    KHc = np.hstack([np.diag(ctrl.K), np.diag(ctrl.H)])
    Kqrc = ctrl.K * ctrl.q_rest
    G01 = np.hstack([G0, G1])  # b_k = c_k - G01 @ x - G2 @ acc
    if scalar:
        G01r, G2r, Cr, a_i = G01[0], G2[0], C[0], int(act[0])
        S0 = S[:, 0]
    aba = pin.aba
    minv = pin.computeMinverse
    cat = np.concatenate
    h2 = 0.5 * dt
    h3 = dt / 3.0
    h6 = dt / 6.0
    x_max2 = min(q_max, dq_max) ** 2  # cheap first test: ||x|| <= min bound implies both bounds hold; exact test below

    dist_at: dict[int, list[Disturbance]] = {}
    tau_ext = None
    for d in disturbances:
        if d.kind == "torque":
            if tau_ext is None:
                tau_ext = np.zeros((N, n))
            tau_ext[d.k:d.k_end, d.idx] += d.delta
        else:
            dist_at.setdefault(d.k, []).append(d)
    ext_on = tau_ext.any(axis=1).tolist() if tau_ext is not None else None
    Dpl = [] if not same else None

    x = np.concatenate([np.asarray(q0, dtype=float), np.zeros(n)])
    acc_prev = np.zeros(n)
    Xl, Al, Ul, Dl = [], [], [], []  # list appends are cheaper than row writes in the loop
    if scalar:
        w_s = w[:, 0].tolist()
        c_s = c[:, 0].tolist()
    diverged, t_div, reason = False, None, ""
    for k in range(N):
        if k in dist_at:
            for d in dist_at[k]:
                if d.kind == "impulse":
                    p_imp = np.zeros(n)
                    p_imp[d.idx] = d.delta
                    x[n:] += minv(pm, pdata, x[:n]) @ p_imp
                else:
                    x[d.idx] += d.delta
        q = x[:n]
        v = x[n:]
        # controller model at x_k: drift a0 and B = M^-1 S
        tau0 = Kqr - KH @ x
        a0c = aba(cm, cdata, q, v, tau0 if same else Kqrc - KHc @ x)
        Minv = minv(cm, cdata, q)
        if scalar:
            Bc = Minv[:, a_i]
            D = float(Cr @ Bc)
            if feedback:
                b = c_s[k] - float(G01r @ x) - float(G2r @ (a0c if model_loop else acc_prev))
                uk = P_s * (w_s[k] + g_s * b / D)
            else:
                uk = w_s[k]
            tau_u = S0 * uk
        else:
            wk = w[k]
            Bc = Minv[:, act]
            D = C @ Bc
            if feedback:
                b = c[k] - G01 @ x - G2 @ (a0c if model_loop else acc_prev)
                uk = P @ (wk + gUr @ np.linalg.solve(D, Ur_inv @ b))
            else:
                uk = wk
            tau_u = S @ uk
        if ext_on is not None and ext_on[k]:
            tau_u = tau_u + tau_ext[k]
            a1 = aba(pm, pdata, q, v, tau_u + (tau0 if same else Kqr - KH @ x))
        elif same:
            a1 = a0c + (Bc * uk if scalar else Bc @ uk)
        else:
            a1 = aba(pm, pdata, q, v, tau_u + Kqr - KH @ x)
        if Dpl is not None:
            Dpl.append(C @ minv(pm, pdata, q)[:, act])
        Xl.append(x)
        Al.append(a1)
        Ul.append(uk)
        Dl.append(D)
        acc_prev = a1
        if k == N - 1:
            break
        # RK4 stages 2-4 with u_k held; f(x) = [q'; q''(x, u_k)]
        tc = tau_u + Kqr
        k1 = cat((v, a1))
        x2 = x + h2 * k1
        v2 = x2[n:]
        k2 = cat((v2, aba(pm, pdata, x2[:n], v2, tc - KH @ x2)))
        x3 = x + h2 * k2
        v3 = x3[n:]
        k3 = cat((v3, aba(pm, pdata, x3[:n], v3, tc - KH @ x3)))
        x4 = x + dt * k3
        v4 = x4[n:]
        k4 = cat((v4, aba(pm, pdata, x4[:n], v4, tc - KH @ x4)))
        x = x + (h6 * (k1 + k4) + h3 * (k2 + k3))
        if not (x @ x <= x_max2):
            qa = np.abs(x[:n]).max()
            va = np.abs(x[n:]).max()
            if not (np.isfinite(qa) and np.isfinite(va)):
                reason = "non-finite state"
            elif qa > q_max:
                reason = f"|q| = {qa:.3g} > divergence.q_max = {q_max:g}"
            elif va > dq_max:
                reason = f"|q'| = {va:.3g} > divergence.dq_max = {dq_max:g}"
            else:
                continue
            diverged, t_div = True, float(t[k + 1])
            break

    done = len(Xl)
    X[:done] = Xl
    A[:done] = Al
    U[:done] = np.reshape(Ul, (done, m))
    Dall[:done] = np.reshape(Dl, (done, m, m))
    Q = X[:, :n]
    V = X[:, n:]
    y = np.stack([Q @ C.T, V @ C.T, A @ C.T], axis=-1)
    u_ff = np.where(np.isfinite(U), w, nan)
    u_fb = U - u_ff
    y_meas = y if noise is None else y + noise
    e = MixedILCLaw.composite_error(law.ups_ff, y_d, y_meas)
    e_fb = MixedILCLaw.composite_error(law.ups_fb, y_d, y_meas)
    D_plant = None
    if Dpl is not None:
        D_plant = np.full((N, m, m), nan)
        D_plant[:done] = np.reshape(Dpl, (done, m, m))
    err = y_d[:, :, 0] - y[:, :, 0]
    rms = float(np.sqrt(np.mean(err**2))) if not diverged else float("nan")
    return Rollout(t=t, q=Q, dq=V, ddq=A, u=U, u_ff=u_ff, u_fb=u_fb, y=y, y_d=y_d, D=Dall, e=e, e_fb=e_fb,
                   rms=rms, diverged=diverged, diverged_at=t_div, reason=reason, D_plant=D_plant, noise=noise,
                   disturbances=[(float(t[d.k]), d.idx.tolist(), d.delta.tolist()) for d in disturbances])


def _rollout_general(plant, ctrl, output, law, y_d, w, q0, dt, disturbances, q_max, dq_max, noise) -> Rollout:
    """The same trial for a nonlinear output map (frame angle / position), through the law's general path.

    At each sample the controller's model gives a0, B = M^-1 S and the output's (y, J, J' q'):
    ``lie = [y, J q', J a0 + J' q']``, ``D = J B``; the law gives u (:meth:`MixedILCLaw.feedback_input`,
    ``previous_step`` with the measured y'' of the previous sample); the plant's q'' = ABA(q, q', S u + tau_p + tau_ext)
    and RK4 with u held, as in :func:`rollout`. The recorded y'' is ``J q'' + J' q'``.
    """
    N = y_d.shape[0]
    n, m, p, r = plant.n, plant.m, output.p, law.r
    t = np.arange(N) * dt
    nan = np.nan
    Q, V, A = np.full((N, n), nan), np.full((N, n), nan), np.full((N, n), nan)
    U, Y, Dall = np.full((N, m), nan), np.full((N, p, r + 1), nan), np.full((N, m, m), nan)
    Dpl = None if ctrl is plant else np.full((N, m, m), nan)
    w = np.asarray(w, dtype=float)
    nz = None
    if noise is not None:
        nz = noise.copy()
        if law.loop == "model":
            nz[:, :, r] = 0.0
    tau_ext = np.zeros((N, n))
    jumps: dict[int, list[Disturbance]] = {}
    for d in disturbances:
        if d.kind == "torque":
            tau_ext[d.k:d.k_end, d.idx] += d.delta
        else:
            jumps.setdefault(d.k, []).append(d)

    def acc(q, v, tau_u):
        return pin.aba(plant.model, plant.data, q, v, tau_u + plant.passive_torque(q, v)).copy()

    q = np.array(q0, dtype=float)
    v = np.zeros(n)
    y2_prev = np.zeros(p)
    diverged, t_div, reason = False, None, ""
    for k in range(N):
        for d in jumps.get(k, ()):
            if d.kind == "impulse":
                imp = np.zeros(n)
                imp[d.idx] = d.delta
                v = v + pin.computeMinverse(plant.model, plant.data, q) @ imp
            else:
                q = q.copy()
                q[d.idx] += d.delta
        a0c = pin.aba(ctrl.model, ctrl.data, q, v, ctrl.passive_torque(q, v)).copy()
        Bc = np.array(pin.computeMinverse(ctrl.model, ctrl.data, q))[:, ctrl.actuated_idx]
        y0, J, Jdv = output.evaluate(ctrl, q, v)
        D = J @ Bc
        lie = np.stack([y0, J @ v, J @ a0c + Jdv], axis=-1)
        if nz is not None:
            lie = lie + nz[k]
        uk = law.feedback_input(w[k], D, lie, y_d[k], y2_prev + (0 if nz is None else nz[k, :, r]))
        tau_u = plant.S @ uk + tau_ext[k]
        a1 = acc(q, v, tau_u)
        Q[k], V[k], A[k], U[k], Dall[k] = q, v, a1, uk, D
        Y[k] = np.stack([y0, J @ v, J @ a1 + Jdv], axis=-1)
        if Dpl is not None:
            Dpl[k] = output.evaluate(plant, q, v)[1] @ np.array(pin.computeMinverse(plant.model, plant.data, q))[:, plant.actuated_idx]
        y2_prev = Y[k, :, 2]
        if k == N - 1:
            break
        h2 = 0.5 * dt
        q2, v2 = q + h2 * v, v + h2 * a1
        a2 = acc(q2, v2, tau_u)
        q3, v3 = q + h2 * v2, v + h2 * a2
        a3 = acc(q3, v3, tau_u)
        q4, v4 = q + dt * v3, v + dt * a3
        a4 = acc(q4, v4, tau_u)
        q = q + dt / 6.0 * (v + 2 * (v2 + v3) + v4)
        v = v + dt / 6.0 * (a1 + 2 * (a2 + a3) + a4)
        qa, va = np.abs(q).max(), np.abs(v).max()
        if not (qa <= q_max and va <= dq_max):
            if not (np.isfinite(qa) and np.isfinite(va)):
                reason = "non-finite state"
            elif qa > q_max:
                reason = f"|q| = {qa:.3g} > divergence.q_max = {q_max:g}"
            else:
                reason = f"|q'| = {va:.3g} > divergence.dq_max = {dq_max:g}"
            diverged, t_div = True, float(t[k + 1])
            break
    u_ff = np.where(np.isfinite(U), w, nan)
    y_meas = Y if noise is None else Y + noise
    err = y_d[:, :, 0] - Y[:, :, 0]
    return Rollout(t=t, q=Q, dq=V, ddq=A, u=U, u_ff=u_ff, u_fb=U - u_ff, y=Y, y_d=y_d, D=Dall,
                   e=MixedILCLaw.composite_error(law.ups_ff, y_d, y_meas),
                   e_fb=MixedILCLaw.composite_error(law.ups_fb, y_d, y_meas),
                   rms=float(np.sqrt(np.mean(err**2))) if not diverged else float("nan"), diverged=diverged,
                   diverged_at=t_div, reason=reason, D_plant=Dpl, noise=noise,
                   disturbances=[(float(t[d.k]), d.idx.tolist(), d.delta.tolist()) for d in disturbances])
