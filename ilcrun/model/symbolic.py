"""The arm's dynamics and kinematics transcribed from a Pinocchio model into CasADi SX expressions.

The pip ``pin`` wheel has no ``pinocchio.casadi``, so this module reads the model's own joint tree (``parents``),
joint placements, joint axes (from each joint's motion subspace), link inertias, armature and gravity, and writes
the recursive algorithms symbolically, in Pinocchio's conventions (spatial motion ``(v, w)`` and force ``(f, n)``
expressed in each joint's frame, linear part first):

Forward pass, joint i with parent l(i) and placement ``liMi(q_i) = jointPlacement_i * X_J(q_i)`` (``X_J`` a rotation
``exp(a q_i)`` about the unit axis a of a revolute joint, a translation ``a q_i`` of a prismatic one, motion
subspace ``S_i = (0, a)`` or ``(a, 0)``)::

    v_i = liMi^-1 v_l + S_i q'_i
    a_i = liMi^-1 a_l + S_i q''_i + v_i x S_i q'_i          a_0 = (-g, 0)   (gravity as a base acceleration)
    f_i = I_i a_i + v_i x* I_i v_i

Backward pass: ``tau_i = S_i^T f_i``, ``f_l += liMi f_i``. This is RNEA (Featherstone, *Rigid Body Dynamics
Algorithms*, 2008, Table 5.1), so ``rnea(q, q', 0) = C(q, q') q' + G(q)`` and, with q' = 0 and no gravity,
``rnea(q, 0, e_j)`` is column j of ``M(q)`` (the mass matrix by n unit-acceleration passes; ``armature`` is added
to its diagonal as Pinocchio does). The acceleration of equation (1) is then ``q'' = M^-1 (tau - C q' - G)``
by a Cholesky solve (M is symmetric positive definite).

Spatial inertia of a link with mass m, CoM c (joint frame) and rotational inertia I_c about the CoM::

    I (v, w) = (m (v + w x c),  I_c w + c x m (v + w x c))

Every expression built here is checked against ``pin.aba``, ``pin.crba``, ``pin.rnea`` (and the frame kinematics
of a frame output) on random states whenever a backend is built (:func:`self_check`).
"""

from __future__ import annotations

import casadi as ca
import numpy as np
import pinocchio as pin


class UnsupportedModel(ValueError):
    """A joint this transcription does not cover (the Pinocchio backend is used instead)."""


def _joint_kinds(model) -> list[tuple[str, np.ndarray]]:
    """('revolute' | 'prismatic', unit axis in the joint frame) per joint 1 .. njoints-1, read from the motion
    subspace S of each joint (constant for these joint types)."""
    data = model.createData()
    pin.forwardKinematics(model, data, pin.neutral(model))
    kinds = []
    for jid in range(1, model.njoints):
        j = model.joints[jid]
        if j.nq != 1 or j.nv != 1:
            raise UnsupportedModel(f"joint '{model.names[jid]}' ({j.shortname()}) has nq = {j.nq}, nv = {j.nv}")
        name = j.shortname()
        if "Mimic" in name or "Helical" in name:
            raise UnsupportedModel(f"joint '{model.names[jid]}' is {name}")
        S = np.array(data.joints[jid].S).reshape(6)
        lin, ang = S[:3], S[3:]
        if np.linalg.norm(ang) > 1e-12 and np.linalg.norm(lin) < 1e-12:
            kinds.append(("revolute", ang / np.linalg.norm(ang)))
        elif np.linalg.norm(lin) > 1e-12 and np.linalg.norm(ang) < 1e-12:
            kinds.append(("prismatic", lin / np.linalg.norm(lin)))
        else:
            raise UnsupportedModel(f"joint '{model.names[jid]}' ({name}) has motion subspace {S.tolist()}")
    return kinds


def _rot(axis: np.ndarray, q):
    """exp(skew(axis) q) for a unit axis (Rodrigues), with the exact 0/1 entries of a coordinate axis kept."""
    c, s = ca.cos(q), ca.sin(q)
    x, y, z = (float(a) for a in axis)
    t = 1 - c
    return ca.vertcat(
        ca.horzcat(c + x * x * t, x * y * t - z * s, x * z * t + y * s),
        ca.horzcat(y * x * t + z * s, c + y * y * t, y * z * t - x * s),
        ca.horzcat(z * x * t - y * s, z * y * t + x * s, c + z * z * t))


def _const(M) -> ca.SX:
    """A numeric array as an SX constant (its exact zeros become structural zeros, so products with them vanish)."""
    A = np.asarray(M, dtype=float)
    return ca.sparsify(ca.SX(ca.DM(A)))


class SymbolicArm:
    """The arm of an :class:`ilcrun.model.arm.ArmModel` (its Pinocchio model, K, H, q_rest, S) as SX expressions."""

    def __init__(self, arm):
        model = arm.model
        self.arm = arm
        self.n, self.m = arm.n, arm.m
        self.kinds = _joint_kinds(model)
        self.parents = [int(model.parents[j]) for j in range(model.njoints)]
        self.idx_v = [int(model.joints[j].idx_v) for j in range(model.njoints)]
        self.placements = [(np.array(model.jointPlacements[j].rotation), np.array(model.jointPlacements[j].translation))
                           for j in range(model.njoints)]
        self.inertias = [(float(model.inertias[j].mass), np.array(model.inertias[j].lever),
                          np.array(model.inertias[j].inertia)) for j in range(model.njoints)]
        self.gravity = np.array(model.gravity.linear)
        self.armature = np.array(model.armature, dtype=float)
        self.K, self.H, self.q_rest, self.S = arm.K, arm.H, arm.q_rest, arm.S

    # ------------------------------------------------------------------------------------------ kinematics
    def placements_of(self, q):
        """liMi(q) per joint: (R, p) with R 3x3 and p 3x1 SX (index 0 unused)."""
        out: list = [None]
        for j in range(1, len(self.parents)):
            Rp, pp = self.placements[j]
            kind, a = self.kinds[j - 1]
            qi = q[self.idx_v[j]]
            if kind == "revolute":
                R = _const(Rp) @ _rot(a, qi)
                p = _const(pp.reshape(3, 1))
            else:
                R = _const(Rp)
                p = _const(pp.reshape(3, 1)) + _const((Rp @ a).reshape(3, 1)) * qi
            out.append((R, p))
        return out

    def world_placements(self, q, liMi=None):
        """oMi(q) per joint: (R, p) in the world frame."""
        liMi = liMi or self.placements_of(q)
        oMi = [(ca.SX.eye(3), ca.SX.zeros(3, 1))]
        for j in range(1, len(self.parents)):
            Rl, pl = oMi[self.parents[j]]
            R, p = liMi[j]
            oMi.append((Rl @ R, pl + Rl @ p))
        return oMi

    def _subspace(self, j):
        kind, a = self.kinds[j - 1]
        A = _const(a.reshape(3, 1))
        Z = ca.SX.zeros(3, 1)
        return (Z, A) if kind == "revolute" else (A, Z)

    # ------------------------------------------------------------------------------------------ RNEA
    def rnea(self, q, v, a, gravity: bool = True, liMi=None):
        """tau = M(q) q'' + C(q, q') q' + G(q) (``gravity``: with G) by RNEA; ``v`` or ``a`` may be None (zero)."""
        nj = len(self.parents)
        liMi = liMi or self.placements_of(q)
        g = self.gravity if gravity else np.zeros(3)
        V = [(ca.SX.zeros(3, 1), ca.SX.zeros(3, 1))]
        A = [(_const(-g.reshape(3, 1)), ca.SX.zeros(3, 1))]
        F: list = [None] * nj
        for j in range(1, nj):
            R, p = liMi[j]
            Sl, Sa = self._subspace(j)
            iv = self.idx_v[j]
            vl, wl = V[self.parents[j]]
            al, bl = A[self.parents[j]]
            RT = R.T
            w = RT @ wl
            vv = RT @ (vl + ca.cross(wl, p))
            ab = RT @ bl
            aa = RT @ (al + ca.cross(bl, p))
            if v is not None:
                qd = v[iv]
                vj = (vv + Sl * qd, w + Sa * qd)
                cl, ca_ = Sl * qd, Sa * qd                              # v_i x S q'_i
                aa = aa + ca.cross(vj[1], cl) + ca.cross(vj[0], ca_)
                ab = ab + ca.cross(vj[1], ca_)
            else:
                vj = (vv, w)
            if a is not None:
                aa = aa + Sl * a[iv]
                ab = ab + Sa * a[iv]
            V.append(vj)
            A.append((aa, ab))
            m, c, Ic = self.inertias[j]
            cc = _const(c.reshape(3, 1))
            Icc = _const(Ic)
            hl = m * (vj[0] + ca.cross(vj[1], cc))                      # I v
            ha = Icc @ vj[1] + ca.cross(cc, hl)
            fl = m * (aa + ca.cross(ab, cc))                             # I a
            fa = Icc @ ab + ca.cross(cc, fl)
            if v is not None:                                            # + v x* I v
                fl = fl + ca.cross(vj[1], hl)
                fa = fa + ca.cross(vj[1], ha) + ca.cross(vj[0], hl)
            F[j] = [fl, fa]
        tau: list = [None] * self.n
        for j in range(nj - 1, 0, -1):
            fl, fa = F[j]
            Sl, Sa = self._subspace(j)
            tau[self.idx_v[j]] = ca.dot(Sl, fl) + ca.dot(Sa, fa)
            par = self.parents[j]
            if par > 0:
                R, p = liMi[j]
                Rf = R @ fl
                F[par][0] = F[par][0] + Rf
                F[par][1] = F[par][1] + R @ fa + ca.cross(p, Rf)
        return ca.vertcat(*tau)

    def mass_matrix(self, q, liMi=None):
        """M(q) (+ armature) by n unit-acceleration RNEA passes without velocity and gravity."""
        liMi = liMi or self.placements_of(q)
        cols = []
        for j in range(self.n):
            e = ca.SX.zeros(self.n, 1)
            e[j] = 1.0
            cols.append(self.rnea(q, None, e, gravity=False, liMi=liMi))
        M = ca.horzcat(*cols)
        M = 0.5 * (M + M.T)
        return M + ca.diag(_const(self.armature))

    def bias(self, q, v, liMi=None):
        """C(q, q') q' + G(q)."""
        return self.rnea(q, v, None, gravity=True, liMi=liMi)

    def passive_torque(self, q, v):
        """-K (q - q_rest) - H q'."""
        return (
            -_const(self.K.reshape(-1, 1)) * (q - _const(self.q_rest.reshape(-1, 1)))
            - _const(self.H.reshape(-1, 1)) * v
        )

    def factor(self, q, v, liMi=None):
        """(L, b): Cholesky factor of M(q) and the bias C q' + G, for :func:`chol_solve`."""
        liMi = liMi or self.placements_of(q)
        return cholesky(self.mass_matrix(q, liMi)), self.bias(q, v, liMi)


def cholesky(M):
    """Lower-triangular L with L L^T = M (M symmetric positive definite, small n)."""
    n = M.shape[0]
    L = ca.SX.zeros(n, n)
    for j in range(n):
        s = M[j, j]
        for k in range(j):
            s = s - L[j, k] * L[j, k]
        L[j, j] = ca.sqrt(s)
        for i in range(j + 1, n):
            s = M[i, j]
            for k in range(j):
                s = s - L[i, k] * L[j, k]
            L[i, j] = s / L[j, j]
    return L


def chol_solve(L, B):
    """M^-1 B with M = L L^T (forward then backward substitution), B n x k."""
    n = L.shape[0]
    k = B.shape[1]
    Y = [[None] * k for _ in range(n)]
    for c in range(k):
        for i in range(n):
            s = B[i, c]
            for j in range(i):
                s = s - L[i, j] * Y[j][c]
            Y[i][c] = s / L[i, i]
    X: list[list] = [[None] * k for _ in range(n)]
    for c in range(k):
        for i in range(n - 1, -1, -1):
            s = Y[i][c]
            for j in range(i + 1, n):
                s = s - L[j, i] * X[j][c]
            X[i][c] = s / L[i, i]
    return ca.vertcat(*[ca.horzcat(*row) for row in X])


def solve_small(D, b):
    """D^-1 b for a small square D (m <= 3 by cofactors, else CasADi's symbolic QR)."""
    m = D.shape[0]
    if m == 1:
        return b / D[0, 0]
    if m == 2:
        det = D[0, 0] * D[1, 1] - D[0, 1] * D[1, 0]
        return ca.vertcat(D[1, 1] * b[0] - D[0, 1] * b[1], -D[1, 0] * b[0] + D[0, 0] * b[1]) / det
    return ca.solve(D, b)


# ---------------------------------------------------------------------------------------------- frame outputs
def _log3(R):
    """log3 of a rotation matrix (axis * angle), smooth at the identity (Taylor branch), valid for angles below pi."""
    v = 0.5 * ca.vertcat(R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1])   # sin(theta) * axis
    c = 0.5 * (R[0, 0] + R[1, 1] + R[2, 2] - 1)                                     # cos(theta)
    s2 = ca.dot(v, v)
    s = ca.sqrt(ca.if_else(s2 > 1e-16, s2, 1.0))
    big = ca.atan2(s, c) / s
    small = 1 + s2 / 6 + 3 * s2 * s2 / 40                                           # theta / sin(theta), small theta
    return v * ca.if_else(s2 > 1e-16, big, small)


def frame_output(sarm: SymbolicArm, output, q, v, oMi=None):
    """(y, J, J' q') of an :class:`ilcrun.model.outputs.FrameOutput` on the symbolic kinematics: the same quantities as
    ``FrameOutput.evaluate`` (angle: ``a . log3(R R0^T)``, ``J = a^T J_w``, ``J' q' = a . dw/dt|_{q''=0}``;
    position: ``p[idx]``, ``J = dp/dq``, ``J' q' = d(J q')/dq q'``, the classical drift acceleration)."""
    model = sarm.arm.model
    fr = model.frames[output.fid]
    jid = int(fr.parentJoint)
    oMi = oMi or sarm.world_placements(q)
    Rj, pj = oMi[jid]
    Rf = Rj @ _const(np.array(fr.placement.rotation))
    pf = pj + Rj @ _const(np.array(fr.placement.translation).reshape(3, 1))
    if output.kind == "angle":
        a = _const(output.axis.reshape(3, 1))
        y = ca.dot(a, _log3(Rf @ _const(output.R0.T)))
        # world angular velocity of the frame: sum over the supporting revolute joints of (world axis) q'_i
        w = ca.SX.zeros(3, 1)
        j = jid
        while j > 0:
            kind, ax = sarm.kinds[j - 1]
            if kind == "revolute":
                w = w + oMi[j][0] @ _const(ax.reshape(3, 1)) * v[sarm.idx_v[j]]
            j = sarm.parents[j]
        yd = ca.dot(a, w)
        J = ca.jacobian(yd, v)
        Jdv = ca.jtimes(yd, q, v)
        return ca.vertcat(y), J, ca.vertcat(Jdv)
    y = pf[output.idx.tolist()]
    J = ca.jacobian(y, q)
    Jdv = ca.jtimes(J @ v, q, v)
    return y, J, Jdv


# ---------------------------------------------------------------------------------------------- self-check
def self_check(sarm: SymbolicArm, output=None, samples: int = 5, tol: float = 1e-10, seed: int = 0) -> float:
    """Largest relative difference between the symbolic M, C q' + G, q'' = ABA and the frame output's (y, J, J' q')
    and Pinocchio's ``crba``, ``rnea``, ``aba`` and the output's own ``evaluate`` at random states. Raises
    :class:`UnsupportedModel` when it exceeds ``tol``."""
    arm = sarm.arm
    n = sarm.n
    q, v, tau = ca.SX.sym("q", n), ca.SX.sym("v", n), ca.SX.sym("tau", n)
    liMi = sarm.placements_of(q)
    M = sarm.mass_matrix(q, liMi)
    b = sarm.bias(q, v, liMi)
    acc = chol_solve(cholesky(M), tau - b)
    outs = [M, b, acc]
    if output is not None and not output.linear:
        outs += list(frame_output(sarm, output, q, v))
    f = ca.Function("check", [q, v, tau], outs)
    rng = np.random.default_rng(seed)
    worst = 0.0
    model, data = arm.model, arm.model.createData()
    for _ in range(samples):
        qn, vn, tn = rng.uniform(-1.5, 1.5, n), rng.uniform(-2, 2, n), rng.uniform(-3, 3, n)
        res = [np.array(r) for r in f(qn, vn, tn)]
        Mp = pin.crba(model, data, qn)
        Mp = np.triu(Mp) + np.triu(Mp, 1).T
        ref = [Mp, pin.rnea(model, data, qn, vn, np.zeros(n)), pin.aba(model, data, qn, vn, tn)]
        if output is not None and not output.linear:
            ref += list(output.evaluate(arm, qn, vn))
        for got, want in zip(res, ref):
            want = np.asarray(want, dtype=float).reshape(got.shape) if np.size(want) == got.size else np.asarray(want)
            scale = max(1.0, float(np.max(np.abs(want))))
            err = float(np.max(np.abs(got.reshape(np.shape(want)) - want))) / scale
            worst = max(worst, err)
    if not worst <= tol:
        raise UnsupportedModel(f"symbolic dynamics differ from Pinocchio by {worst:.3g} (tolerance {tol:g})")
    return worst
