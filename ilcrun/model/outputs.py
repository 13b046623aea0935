"""Output map y = h(q) = C q and the quantities of its input-output normal form.

For a mechanical system (1) with a position output the relative degree is r = 2::

    y     = C q                          = L_f^0 h(x)
    y'    = C q'                         = L_f^1 h(x)
    y''   = C q'' = C a0(x) + C M^-1 S u = L_f^2 h(x) + D(x) u

with ``a0(x)`` the drift acceleration of :mod:`ilcrun.model.arm` and the decoupling matrix
``D(x) = dh/dq M^-1(q) S = C B(q)`` (m x m when p = m). Assumption 1 of the paper
(fixed relative degree) is that D(x) is invertible along the motion.
"""

from __future__ import annotations

import numpy as np
import pinocchio as pin

from ilcrun.errors import ConfigError


class LinearOutput:
    relative_degree = 2
    linear = True

    def __init__(self, C: np.ndarray):
        self.C = np.atleast_2d(np.asarray(C, dtype=float))
        self.p, self.n = self.C.shape

    def evaluate(self, arm, q: np.ndarray, v: np.ndarray):
        """(y, J, J' q') = (C q, C, 0)."""
        return self.C @ q, self.C, np.zeros(self.p)

    def describe(self) -> dict:
        return {"kind": "linear", "C": self.C.tolist()}


_COMP = {"x": 0, "y": 1, "z": 2}


class FrameOutput:
    """A frame's orientation angle about a fixed axis, or components of its position (Pinocchio kinematics).

    With ``J6 = computeFrameJacobian(q, frame, LOCAL_WORLD_ALIGNED)`` (rows: linear, angular) and the drift
    accelerations from ``forwardKinematics(q, q', 0)``:

    * ``angle``:    y = a . log3(R(q) R(q0)^T),  J = a^T J_w,        J' q' = a . (angular drift acceleration)
    * ``position``: y = p(q)[components],       J = J_v[components], J' q' = classical drift acceleration[components]

    so that y' = J q', y'' = J q'' + J' q' = L_f^2 h + D u with ``L_f^2 h = J a0 + J' q'`` and ``D = J M^-1 S``
    (relative degree 2 wherever D is invertible). The angle is the rotation about ``a`` relative to the orientation at
    the config's q0, valid while it stays in (-pi, pi).
    """

    relative_degree = 2
    linear = False

    def __init__(self, arm, frame: str, kind: str, axis=(0.0, 1.0, 0.0), components=("x", "z"), q_ref=None):
        model = arm.model
        if not model.existFrame(frame):
            names = [f.name for f in model.frames]
            raise ConfigError(f"output.frame = '{frame}': no such frame in the URDF (its frames: {names})")
        self.frame, self.kind = frame, kind
        self.fid = model.getFrameId(frame)
        self.n = arm.n
        if kind == "angle":
            a = np.asarray(axis, dtype=float)
            if a.shape != (3,) or not np.all(np.isfinite(a)) or np.linalg.norm(a) < 1e-12:
                raise ConfigError(f"output.axis = {list(axis)}: must be a non-zero 3-vector")
            self.axis = a / np.linalg.norm(a)
            self.p = 1
            q0 = np.zeros(arm.n) if q_ref is None else np.asarray(q_ref, dtype=float)
            pin.framesForwardKinematics(model, arm.data, q0)
            self.R0 = arm.data.oMf[self.fid].rotation.copy()
        else:
            bad = [c for c in components if c not in _COMP]
            if bad or not components or len(set(components)) != len(components):
                raise ConfigError(f"output.components = {list(components)}: distinct entries of x, y, z")
            self.idx = np.array([_COMP[c] for c in components])
            self.p = len(self.idx)
        self.C = None

    def evaluate(self, arm, q: np.ndarray, v: np.ndarray):
        """(y, J, J' q') at (q, q') on ``arm``'s kinematics."""
        model, data = arm.model, arm.data
        J6 = np.array(pin.computeFrameJacobian(model, data, q, self.fid, pin.LOCAL_WORLD_ALIGNED))
        pin.forwardKinematics(model, data, q, v, np.zeros(arm.n))
        pin.updateFramePlacements(model, data)
        if self.kind == "angle":
            acc = pin.getFrameAcceleration(model, data, self.fid, pin.LOCAL_WORLD_ALIGNED)
            R = data.oMf[self.fid].rotation
            y = np.array([self.axis @ pin.log3(R @ self.R0.T)])
            return y, (self.axis @ J6[3:])[None, :], np.array([self.axis @ np.array(acc.angular)])
        acc = pin.getFrameClassicalAcceleration(model, data, self.fid, pin.LOCAL_WORLD_ALIGNED)
        y = np.array(data.oMf[self.fid].translation)[self.idx]
        return y, J6[:3][self.idx], np.array(acc.linear)[self.idx]

    def describe(self) -> dict:
        d: dict = {"kind": f"frame_{self.kind}", "frame": self.frame}
        d.update(
            {"axis": self.axis.tolist()}
            if self.kind == "angle"
            else {"components": [k for k, i in _COMP.items() if i in self.idx]}
        )
        return d
