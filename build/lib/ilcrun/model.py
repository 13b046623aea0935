"""The compliant arm: Pinocchio rigid-body dynamics plus diagonal springs and dampers.

Equation (1) of the paper::

    M(q) q'' + C(q, q') q' + G(q) + H q' + K (q - q_rest) = S u

* ``M(q)`` from CRBA (:func:`pinocchio.crba`), symmetrised;
* ``C(q, q') q' + G(q)`` from RNEA with zero acceleration (:func:`pinocchio.rnea`);
* ``K``, ``H`` diagonal, added by this module (Pinocchio ignores URDF ``<dynamics>``);
* ``S`` (n x m) selects the actuated joints: column k has a one in the row of the
  k-th actuated joint, passive joints are zero rows.

The integrator uses ABA (:func:`pinocchio.aba`), ``q'' = M^-1 (tau - C q' - G)`` with
``tau = S u - K (q - q_rest) - H q'``, which is the same as CRBA/RNEA (tested to 1e-10).
Since q'' is affine in u, one ABA call at u = 0 gives the drift acceleration
``a0(x) = -M^-1 (C q' + G + H q' + K (q - q_rest))`` and ``M^-1`` (from the same
the ABA recursion, :func:`pinocchio.computeMinverse` with q;
the ``computeMinverse(model, data)`` variant after ``aba`` returns a wrong M^-1 here) gives ``B(q) = M^-1 S``, so that
``q'' = a0(x) + B(q) u`` for any u.
"""

from __future__ import annotations

import importlib.metadata
import os
import sys
import tempfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pinocchio as pin

from .errors import ModelError

ERD_PREFIX = "example-robot-data:"
SHIPPED_ROBOTS = Path(__file__).resolve().parent / "robots"  # the arms shipped with the package (package data;
# the checkout's top-level robots/ is a link to it)


def example_robot_data_dir() -> Path:
    """The ``robots/`` folder installed by the example-robot-data distribution (found from its file list)."""
    try:
        dist = importlib.metadata.distribution("example-robot-data")
    except importlib.metadata.PackageNotFoundError:
        raise ModelError("example-robot-data is not installed (pip install example-robot-data)") from None
    for f in dist.files or []:
        parts = Path(str(f)).parts
        if "example-robot-data" in parts and "robots" in parts:
            i = parts.index("robots")
            return Path(dist.locate_file(Path(*parts[: i + 1])))
    raise ModelError("example-robot-data is installed but ships no robots/ folder")


def resolve_urdf(spec: str, base_dir: Path) -> Path:
    """Find a URDF: ``example-robot-data:<rel>``, absolute, relative to the config, in ./robots/, or among the arms
    shipped with ilcrun (``two_link.urdf``, ``three_link.urdf``; installed with the package)."""
    if spec.startswith(ERD_PREFIX):
        rel = spec[len(ERD_PREFIX):].lstrip("/")
        p = example_robot_data_dir() / rel
        if not p.is_file():
            raise ModelError(f"robot.urdf = '{spec}': no such file in example-robot-data ({p})")
        return p
    p = Path(spec)
    candidates = [p] if p.is_absolute() else [base_dir / p, Path.cwd() / "robots" / p, SHIPPED_ROBOTS / p]
    for c in candidates:
        if c.is_file():
            return c.resolve()
    tried = ", ".join(str(c) for c in candidates)
    raise ModelError(f"robot.urdf = '{spec}': file not found (looked in: {tried})")


def _per_joint(values: list[float], n: int, field: str) -> np.ndarray:
    if len(values) == 1:
        return np.full(n, float(values[0]))
    if len(values) != n:
        raise ModelError(f"robot.{field} has {len(values)} values; the arm has {n} joints (give {n} values or one for all)")
    return np.asarray(values, dtype=float)


def _parse_urdf(urdf_text: str, source: str):
    """pin.buildModelFromXML with one-line errors: XML syntax checked first (line, column); urdfdom's own
    messages, which it prints on the C stderr, are captured and put in the error instead."""
    import xml.etree.ElementTree as ET

    where = f"robot.urdf = '{source}'"
    try:
        root = ET.fromstring(urdf_text)
    except ET.ParseError as exc:
        line, col = exc.position
        raise ModelError(f"{where}: does not parse as a URDF: not well-formed XML at line {line}, column {col + 1}: "
                         f"{str(exc).split(':')[0]}") from None
    if root.tag != "robot":
        raise ModelError(f"{where}: does not parse as a URDF: the root element is <{root.tag}>, not <robot>")
    noise, failure = "", None
    try:
        sys.stderr.flush()
        saved = os.dup(2)
    except (OSError, ValueError):  # no usable fd 2: parse without capturing
        saved = None
    with tempfile.TemporaryFile() as cap:
        if saved is not None:
            os.dup2(cap.fileno(), 2)
        try:
            model = pin.buildModelFromXML(urdf_text)
        except Exception as exc:  # Pinocchio raises ValueError/RuntimeError with multi-line text
            failure = exc
        finally:
            if saved is not None:
                os.dup2(saved, 2)
                os.close(saved)
        cap.seek(0)
        noise = cap.read().decode("utf-8", "replace")
    if failure is None:
        if noise:
            sys.stderr.write(noise)  # warnings of a model that did build: pass them on
        return model
    lines = [ln.strip().removeprefix("Error:").strip() for ln in (noise + "\n" + str(failure)).splitlines()
             if ln.strip() and not ln.strip().startswith("at line")]
    detail = "; ".join(dict.fromkeys(lines)) or failure.__class__.__name__
    raise ModelError(f"{where}: does not parse as a URDF: {' '.join(detail.split())}")


@dataclass
class ArmParameters:
    """Everything that defines an :class:`ArmModel` besides the URDF text."""

    actuated: list[str]
    stiffness: np.ndarray
    damping: np.ndarray
    rest: np.ndarray
    gravity: np.ndarray
    armature: np.ndarray


class ArmModel:
    """A serial arm with active and passive elastic joints (equation (1))."""

    def __init__(self, urdf_text: str, actuated: list[str], stiffness, damping, rest=(0.0,), gravity=(0, 0, -9.81),
                 armature=(0.0,), source: str = "<urdf>"):
        self.urdf_text = urdf_text
        self.source = source
        model = _parse_urdf(urdf_text, source)
        if model.njoints <= 1:
            raise ModelError(f"robot.urdf = '{source}': the model has no movable joints")
        for jid in range(1, model.njoints):
            j = model.joints[jid]
            if j.nq != 1 or j.nv != 1:
                raise ModelError(
                    f"robot.urdf = '{source}': joint '{model.names[jid]}' is {j.shortname()} with nq={j.nq}, nv={j.nv}; "
                    "only 1-dof joints are supported (use 'revolute' with wide limits instead of 'continuous')"
                )
        self.model = model
        self.data = model.createData()
        self.n = model.nv
        self.joint_names = list(model.names[1:])
        missing = [a for a in actuated if a not in self.joint_names]
        if missing:
            raise ModelError(
                f"robot.actuated = {actuated}: joint(s) {missing} not in the URDF (its joints: {self.joint_names})"
            )
        self.actuated = list(actuated)
        self.m = len(actuated)
        self.actuated_idx = np.array([model.joints[model.getJointId(a)].idx_v for a in actuated], dtype=int)
        self.passive_idx = np.array([i for i in range(self.n) if i not in set(self.actuated_idx)], dtype=int)
        self.S = np.zeros((self.n, self.m))
        self.S[self.actuated_idx, np.arange(self.m)] = 1.0
        self.K = _per_joint(list(stiffness), self.n, "stiffness")
        self.H = _per_joint(list(damping), self.n, "damping")
        self.q_rest = _per_joint(list(rest), self.n, "rest")
        arm = _per_joint(list(armature), self.n, "armature")
        g = np.asarray(gravity, dtype=float)
        if g.shape != (3,):
            raise ModelError(f"robot.gravity = {list(gravity)}: must have 3 components")
        self.gravity = g
        model.gravity.linear = g
        model.armature = arm
        self.armature = arm
        self._zero = np.zeros(self.n)

    # ------------------------------------------------------------------ construction
    @classmethod
    def from_config(cls, robot_cfg, base_dir: Path) -> "ArmModel":
        path = resolve_urdf(robot_cfg.urdf, base_dir)
        try:
            text = path.read_text()
        except (OSError, UnicodeDecodeError) as exc:
            raise ModelError(f"robot.urdf = '{robot_cfg.urdf}': cannot read {path}: {exc.__class__.__name__}") from None
        return cls(text, robot_cfg.actuated, robot_cfg.stiffness, robot_cfg.damping, robot_cfg.rest,
                   robot_cfg.gravity, robot_cfg.armature, source=str(robot_cfg.urdf))

    def scaled(self, mass=(1.0,), inertia=(1.0,), com=(1.0,), stiffness=(1.0,), damping=(1.0,)) -> "ArmModel":
        """A copy with each link's mass, rotational inertia about its CoM and CoM position multiplied by the
        given factors (one per joint body or one for all) and K, H scaled per joint (for model-error studies)."""
        new = ArmModel(self.urdf_text, self.actuated, self.K * _per_joint(list(stiffness), self.n, "plant.scale.stiffness"),
                       self.H * _per_joint(list(damping), self.n, "plant.scale.damping"), self.q_rest, self.gravity,
                       self.armature, source=self.source)
        fm = _per_joint(list(mass), self.n, "plant.scale.mass")
        fi = _per_joint(list(inertia), self.n, "plant.scale.inertia")
        fc = _per_joint(list(com), self.n, "plant.scale.com")
        for jid in range(1, new.model.njoints):
            Y = new.model.inertias[jid]
            k = jid - 1
            new.model.inertias[jid] = pin.Inertia(Y.mass * fm[k], Y.lever * fc[k], Y.inertia * fi[k])
        new.data = new.model.createData()
        new.factors = {"mass": fm.tolist(), "inertia": fi.tolist(), "com": fc.tolist(),
                       "stiffness": _per_joint(list(stiffness), self.n, "s").tolist(),
                       "damping": _per_joint(list(damping), self.n, "d").tolist()}
        return new

    def link_parameters(self) -> dict:
        """Per joint body: mass, CoM in the joint frame, rotational inertia about the CoM (as Pinocchio holds them)."""
        Ys = [self.model.inertias[j] for j in range(1, self.model.njoints)]
        return {"link_mass": np.array([Y.mass for Y in Ys]), "link_com": np.array([np.array(Y.lever) for Y in Ys]),
                "link_inertia": np.array([np.array(Y.inertia) for Y in Ys])}

    # ------------------------------------------------------------------ terms of (1)
    def mass_matrix(self, q: np.ndarray) -> np.ndarray:
        """M(q) from CRBA (Pinocchio fills the upper triangle; symmetrised here)."""
        M = pin.crba(self.model, self.data, q)
        return np.triu(M) + np.triu(M, 1).T

    def bias(self, q: np.ndarray, v: np.ndarray) -> np.ndarray:
        """C(q, q') q' + G(q) from RNEA at zero acceleration."""
        return pin.rnea(self.model, self.data, q, v, self._zero).copy()

    def gravity_torque(self, q: np.ndarray) -> np.ndarray:
        """G(q)."""
        return pin.computeGeneralizedGravity(self.model, self.data, q).copy()

    def passive_torque(self, q: np.ndarray, v: np.ndarray) -> np.ndarray:
        """-K (q - q_rest) - H q'."""
        return -self.K * (q - self.q_rest) - self.H * v

    def acceleration(self, q: np.ndarray, v: np.ndarray, u: np.ndarray) -> np.ndarray:
        """q'' of (1) by ABA: M^-1 (S u - K (q - q_rest) - H q' - C q' - G)."""
        tau = self.S @ np.atleast_1d(u) + self.passive_torque(q, v)
        return pin.aba(self.model, self.data, q, v, tau).copy()

    # ------------------------------------------------------------------ energy
    def kinetic_energy(self, q: np.ndarray, v: np.ndarray) -> float:
        return float(pin.computeKineticEnergy(self.model, self.data, q, v))

    def potential_energy(self, q: np.ndarray) -> float:
        """Gravity potential (Pinocchio) plus spring energy 1/2 (q - q_rest)^T K (q - q_rest)."""
        dq = q - self.q_rest
        return float(pin.computePotentialEnergy(self.model, self.data, q)) + 0.5 * float(dq @ (self.K * dq))

    def energy(self, q: np.ndarray, v: np.ndarray) -> float:
        return self.kinetic_energy(q, v) + self.potential_energy(q)

    def describe(self) -> dict:
        return {
            "joint_names": self.joint_names, "actuated": self.actuated, "K": self.K.tolist(), "H": self.H.tolist(),
            "q_rest": self.q_rest.tolist(), "gravity": self.gravity.tolist(),
        }
