"""Reference twins used only to test the closed-loop core (ilcrun.closed_loop).

``reference_rollout`` is an independent, deliberately plain transcription of one trial: per sample the
controller's model gives a0 and B = M^-1 S by :meth:`ArmModel.drift_and_input_matrix` (one ABA + computeMinverse),
the output map its (y, J, J' q'), the law its input through :meth:`MixedILCLaw.feedback_input` (the law module's own
formula, not the core's), the plant's q'' by :meth:`ArmModel.acceleration`, then RK4 with u held.
``core_rollout`` is the same call signature onto the core, for tests that need one trial of given objects.
"""

from __future__ import annotations

import numpy as np
import pinocchio as pin

from ilcrun.closed_loop import ClosedLoop, Lane
from ilcrun.law import MixedILCLaw


def core_rollout(plant, ctrl, output, law, y_d, w, q0, dt, disturbances=(), q_max=100.0, dq_max=1e4, noise=None):
    lane = Lane(plant, ctrl, output, law, y_d, np.asarray(q0, dtype=float), dt, q_max, dq_max)
    return ClosedLoop([lane]).trial([w], [list(disturbances)], [noise])[0]


def reference_law_input(ctrl, output, law, q, v, w, yd, y2_prev):
    a0, B = ctrl.drift_and_input_matrix(q, v)
    y0, J, Jdv = output.evaluate(ctrl, q, v)
    lie = np.stack([y0, J @ v, J @ a0 + Jdv], axis=-1)
    return law.feedback_input(w, J @ B, lie, yd, y2_prev), J @ B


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


__all__ = ["core_rollout", "reference_rollout", "reference_step", "reference_law_input", "MixedILCLaw"]
