"""Reference twins used only to test the closed-loop core (ilcrun.loop.closed_loop).

``reference_rollout`` is an independent, deliberately plain transcription of one trial: per sample the
controller's model gives a0 and B = M^-1 S by :func:`drift_and_input_matrix` below (one ABA + computeMinverse),
the output map its (y, J, J' q'), the law its input through :func:`feedback_input` below (written from (4)-(6)
directly, not the core's formula), the plant's q'' by :meth:`ArmModel.acceleration`, then RK4 with u held.
``core_rollout`` is the same call signature onto the core, for tests that need one trial of given objects.
"""

from __future__ import annotations

import numpy as np
import pinocchio as pin

from ilcrun.law.mixed import MixedILCLaw
from ilcrun.loop.closed_loop import ClosedLoop
from ilcrun.loop.lanes import Lane


def core_rollout(plant, ctrl, output, law, y_d, w, q0, dt, disturbances=(), q_max=100.0, dq_max=1e4, noise=None):
    lane = Lane(plant, ctrl, output, law, y_d, np.asarray(q0, dtype=float), dt, q_max, dq_max)
    return ClosedLoop([lane]).trial([w], [list(disturbances)], [noise])[0]


def drift_and_input_matrix(arm, q, v):
    """``a0(x)`` and ``B(q) = M^-1 S`` so that ``q'' = a0 + B u`` (one ABA, one computeMinverse(q))."""
    a0 = pin.aba(arm.model, arm.data, q, v, arm.passive_torque(q, v)).copy()
    Minv = pin.computeMinverse(arm.model, arm.data, q)  # not the (model, data) variant: wrong off-diagonals
    return a0, Minv[:, arm.actuated_idx].copy()


def acceleration_crba(arm, q, v, u):
    """q'' of (1) by CRBA + RNEA and a dense solve."""
    tau = arm.S @ np.atleast_1d(u) + arm.passive_torque(q, v) - arm.bias(q, v)
    return np.linalg.solve(arm.mass_matrix(q), tau)


def lie_derivatives(C, q, v, a0):
    """[L_f^0 h, L_f^1 h, L_f^2 h] = [C q, C q', C a0] (p x 3) for y = C q."""
    return np.stack([C @ q, C @ v, C @ a0], axis=-1)


def feedback_input(law, w, D, lie, yd, y_r_prev=None):
    """The law's input at one instant written from (4)-(6) directly (module docstring of ilcrun.law.mixed):
    model loop ``u = (I + Gamma Ups_r)^-1 (w + Lfb a)``, previous_step ``u = w + Lfb e`` with the measured y''."""
    if not law.feedback:
        return w
    if law.loop == "previous_step":
        y = lie.copy()
        y[:, law.r] = y_r_prev
        return w + law.L_fb(D) @ MixedILCLaw.composite_error(law.ups_fb, yd, y)
    a = MixedILCLaw.composite_error(law.ups_fb, yd, lie)
    return np.linalg.solve(np.eye(law.m) + law.L_fb(D) @ law.ups_fb[law.r] @ D, w + law.L_fb(D) @ a)


def reference_law_input(ctrl, output, law, q, v, w, yd, y2_prev):
    a0, B = drift_and_input_matrix(ctrl, q, v)
    y0, J, Jdv = output.evaluate(ctrl, q, v)
    lie = np.stack([y0, J @ v, J @ a0 + Jdv], axis=-1)
    return feedback_input(law, w, J @ B, lie, yd, y2_prev), J @ B


def reference_step(plant, ctrl, output, law, q, v, w, yd, y2_prev, dt, tau_ext=None):
    """(q_next, v_next, u, y'' measured, D) of one sample, independent of the core."""
    u, D = reference_law_input(ctrl, output, law, q, v, w, yd, y2_prev)
    te = np.zeros(plant.n) if tau_ext is None else tau_ext

    def acc(qq, vv):
        return pin.aba(plant.model, plant.data, qq, vv, plant.S @ u + te + plant.passive_torque(qq, vv)).copy()

    a1 = acc(q, v)
    _, J, Jdv = output.evaluate(ctrl, q, v)
    h2 = 0.5 * dt
    q2, v2 = q + h2 * v, v + h2 * a1
    a2 = acc(q2, v2)
    q3, v3 = q + h2 * v2, v + h2 * a2
    a3 = acc(q3, v3)
    q4, v4 = q + dt * v3, v + dt * a3
    a4 = acc(q4, v4)
    qn = q + dt / 6.0 * (v + 2 * (v2 + v3) + v4)
    vn = v + dt / 6.0 * (a1 + 2 * (a2 + a3) + a4)
    return qn, vn, u, J @ a1 + Jdv, D, a1


def reference_rollout(plant, ctrl, output, law, y_d, w, q0, dt, noise=None):
    """q, dq, u, y'' and D of one undisturbed trial (no divergence test), sample by sample."""
    N, n = y_d.shape[0], plant.n
    q, v = np.array(q0, dtype=float), np.zeros(n)
    y2p = np.zeros(output.p)
    Q, V, U, Y2, D = [], [], [], [], []
    for k in range(N):
        yd = y_d[k]
        if noise is not None:  # the feedback sees y + n: shift the reference instead (the law is affine in y_d - y)
            nz = noise[k].copy()
            if law.loop == "model":
                nz[:, 2] = 0.0
            yd = yd - nz
        qn, vn, u, y2, Dk, _ = reference_step(plant, ctrl, output, law, q, v, w[k], yd, y2p, dt)
        Q.append(q), V.append(v), U.append(u), Y2.append(y2), D.append(Dk)
        q, v, y2p = qn, vn, y2
    return dict(q=np.array(Q), dq=np.array(V), u=np.array(U), y2=np.array(Y2), D=np.array(D))


def assert_trial_map_predicts(exp, w, seed):
    """The certificate's tangent (TrialMap.apply) against central differences of real trials + learning updates
    (one-step prediction of w_{j+1} - w_j), and the adjoint identity <T dw, y> = <dw, T^T y>. Returns the map."""
    import pytest

    from ilcrun.loop.tangent import TrialMap

    ro = exp.simulate(w, [], "base")
    tm = TrialMap(exp, ro, w)
    rng = np.random.default_rng(seed)
    dw = 1e-4 * rng.standard_normal(w.shape)

    def upd(ww):
        r = exp.simulate(ww, [], "pert")
        return exp.law.next_feedforward(r.u, ww, r.e, r.D)

    fd = (upd(w + dw) - upd(w - dw)) / 2
    assert np.linalg.norm(tm.apply(dw) - fd) < 1e-5 * np.linalg.norm(fd)
    y = rng.standard_normal(w.shape)
    assert np.sum(tm.apply(dw) * y) == pytest.approx(np.sum(dw * tm.apply_T(y)), rel=1e-10)
    return tm


__all__ = ["assert_trial_map_predicts", "core_rollout", "reference_rollout", "reference_step", "reference_law_input", "drift_and_input_matrix",
           "acceleration_crba", "lie_derivatives", "feedback_input"]
