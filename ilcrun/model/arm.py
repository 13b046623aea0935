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
``a0(x) = -M^-1 (C q' + G + H q' + K (q - q_rest))`` and ``M^-1`` (:func:`minverse`) gives ``B(q) = M^-1 S``,
so that ``q'' = a0(x) + B(q) u`` for any u.

Size: just over 500 lines because the URDF's checks before urdfdom and Pinocchio see it (bounds, numbers, names,
inertias: the one place a user's file is read) belong next to the model they guard.
"""

from __future__ import annotations

import importlib.metadata
import math
import os
import sys
import tempfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pinocchio as pin

from ilcrun.errors import ModelError

ERD_PREFIX = "example-robot-data:"
#: largest URDF file read (example-robot-data's largest arms are a few hundred kB)
MAX_URDF_BYTES = 64 << 20
#: at most this many moving joints and links in a URDF, checked before Pinocchio builds it: its model, the closed
#: loop and the analysis grow faster than linearly with the joint count (`ilcrun info --urdf` of a 500-joint chain
#: ran out of 4 GB, a 5000-joint chain crashed the process); an arm has tens of joints
MAX_URDF_JOINTS = 100
MAX_URDF_LINKS = 200
#: at most this many attributes on one element and elements in all (a URDF element has a handful: <inertia> six):
#: urdfdom's XML reader looks attributes up one by one, so an element with 200 000 of them (2.3 MB) kept Pinocchio's
#: build busy for minutes, inside C where no signal is acted on
MAX_URDF_ATTRIBUTES = 64
MAX_URDF_ELEMENTS = 200_000
#: magnitudes beyond which the model's terms are not those of an arm (and their products overflow)
NUMERIC_BOUND = 1e100
#: largest condition number of M(q) accepted (beyond it M^-1 and D(x) = C M^-1 S are numerically singular)
COND_MAX = 1e12
SHIPPED_ROBOTS = Path(__file__).resolve().parent.parent / "robots"  # the arms shipped with the package (package data;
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
            return Path(str(dist.locate_file(Path(*parts[: i + 1]))))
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
    special = [c for c in candidates if c.exists() and not c.is_dir()]
    if special:  # a device, FIFO or socket: never opened (reading /dev/zero would not end)
        raise ModelError(f"robot.urdf = '{spec}': {special[0]} is not a regular file")
    folders = [c for c in candidates if c.is_dir()]
    if folders and spec.strip():  # robot.urdf = "" names the config folder itself: "file not found" below
        raise ModelError(f"robot.urdf = '{spec}': {folders[0]} is a folder, not a URDF file (name the .urdf file "
                         "in it)")
    tried = ", ".join(str(c) for c in candidates)
    raise ModelError(f"robot.urdf = '{spec}': file not found (looked in: {tried})")


def minverse(model: pin.Model, data: pin.Data, q: np.ndarray) -> np.ndarray:
    """M(q)^-1 (the full symmetric matrix) by Pinocchio's ABA-based recursion."""
    # Pass q: the data-only variant computeMinverse(model, data) called after aba() returns a wrong M^-1 (measured
    # on Pinocchio 4.1.0: entries off by ~1e2 on the three_link arm), while computeMinverse(model, data, q) agrees
    # with inv(crba(q)) to 1e-13.
    return pin.computeMinverse(model, data, q)


def _per_joint(values: list[float], n: int, field: str) -> np.ndarray:
    if len(values) == 1:
        return np.full(n, float(values[0]))
    if len(values) != n:
        raise ModelError(
            f"robot.{field} has {len(values)} values; the arm has {n} joints (give {n} values or one for all)"
        )
    return np.asarray(values, dtype=float)


#: numeric attributes of URDF elements: (element, attribute) -> number of components
_URDF_NUMBERS = {
    ("origin", "xyz"): 3, ("origin", "rpy"): 3, ("axis", "xyz"): 3, ("mass", "value"): 1,
    **{("inertia", k): 1 for k in ("ixx", "ixy", "ixz", "iyy", "iyz", "izz")},
    **{("limit", k): 1 for k in ("lower", "upper", "effort", "velocity")},
    ("dynamics", "damping"): 1, ("dynamics", "friction"): 1,
    ("calibration", "rising"): 1, ("calibration", "falling"): 1,
    **{("safety_controller", k): 1 for k in ("soft_lower_limit", "soft_upper_limit", "k_position", "k_velocity")},
    ("box", "size"): 3, ("cylinder", "radius"): 1, ("cylinder", "length"): 1, ("sphere", "radius"): 1,
    ("capsule", "radius"): 1, ("capsule", "length"): 1, ("mesh", "scale"): 3,
    ("mimic", "multiplier"): 1, ("mimic", "offset"): 1,
}
_MOVABLE = ("revolute", "prismatic", "continuous", "planar", "floating")


class _Oversized(Exception):
    """A URDF beyond the element or attribute bounds (raised inside expat's handler, said as a ModelError)."""


def _urdf_elements(urdf_text: str) -> list[tuple[str, dict, int, int]]:
    """(tag, attributes, line, index of the parent element or -1) of every element, in document order (expat keeps
    line numbers)."""
    import xml.parsers.expat

    out: list[tuple[str, dict, int, int]] = []
    stack: list[int] = []
    parser = xml.parsers.expat.ParserCreate()

    def start(tag, attrs):
        if len(attrs) > MAX_URDF_ATTRIBUTES:
            raise _Oversized(f"line {parser.CurrentLineNumber}: <{tag}> has {len(attrs)} attributes; at most "
                             f"{MAX_URDF_ATTRIBUTES} per element are read")
        if len(out) >= MAX_URDF_ELEMENTS:
            raise _Oversized(f"more than {MAX_URDF_ELEMENTS} elements; at most that many are read")
        out.append((tag, dict(attrs), parser.CurrentLineNumber, stack[-1] if stack else -1))
        stack.append(len(out) - 1)

    def end(tag):
        stack.pop()

    parser.StartElementHandler = start
    parser.EndElementHandler = end
    parser.Parse(urdf_text, True)
    return out


def check_urdf(urdf_text: str, source: str) -> None:
    """What urdfdom does not check, or silently repairs, as one ModelError line with the line number: every number
    finite (urdfdom drops a whole <inertial> whose mass reads 'nan', 'abc' or '1e309'), the right count of components,
    no <mimic> joints (ilcrun has no coupled joints), a positive mass and a positive-definite inertia on every link a
    joint moves, a non-zero axis on every moving joint."""
    where = f"robot.urdf = '{source}'"
    try:
        el = _urdf_elements(urdf_text)
    except _Oversized as exc:
        raise ModelError(f"{where}: {exc} (checked before Pinocchio builds the model)") from None
    kids: dict[int, list[int]] = {}
    for i, (_, _, _, par) in enumerate(el):
        kids.setdefault(par, []).append(i)

    def owner(i: int) -> str:
        par = el[i][3]
        while par >= 0:
            if el[par][0] in ("link", "joint"):
                return f"{el[par][0]} '{el[par][1].get('name', '?')}' "
            par = el[par][3]
        return ""

    top = [i for i in kids.get(0, [])] if el and el[0][0] == "robot" else []
    n_links = sum(1 for i in top if el[i][0] == "link")
    n_moving = sum(1 for i in top if el[i][0] == "joint" and el[i][1].get("type") in _MOVABLE)
    if n_moving > MAX_URDF_JOINTS or n_links > MAX_URDF_LINKS:
        raise ModelError(f"{where}: {n_moving} moving joints and {n_links} links; at most {MAX_URDF_JOINTS} moving "
                         f"joints and {MAX_URDF_LINKS} links are modelled (the dynamics and analysis grow faster than "
                         "linearly with the joint count)")
    moved: dict[str, str] = {}  # child link -> the movable joint that carries it
    parent_joint: dict[str, str] = {}  # child link -> the joint (any type) whose child it is
    for i in top:
        tag, attrs, line, _ = el[i]
        if tag != "joint":
            continue
        for k in kids.get(i, []):
            if el[k][0] == "child" and "link" in el[k][1]:
                child, name = el[k][1]["link"], attrs.get("name", "?")
                if child in parent_joint:
                    raise ModelError(f"{where}: line {line}: link '{child}' is the child of joints "
                                     f"'{parent_joint[child]}' and '{name}': a URDF is a tree (one parent joint per "
                                     "link), a closed kinematic chain cannot be modelled")
                parent_joint[child] = name
        mimic = [k for k in kids.get(i, []) if el[k][0] == "mimic"]
        if mimic:
            raise ModelError(f"{where}: line {el[mimic[0]][2]}: joint '{attrs.get('name', '?')}' has <mimic>: coupled "
                             "(mimic) joints are not supported; model the coupling as one joint or remove the element")
        if attrs.get("type") in _MOVABLE:
            name = attrs.get("name", "?")
            if name != name.strip() or any(ord(ch) < 32 or ord(ch) == 127 for ch in name):
                raise ModelError(f"{where}: line {line}: joint name {name!r}: a moving joint's name names the CSV "
                                 "columns of its signals (q_<joint>, u_<joint>, ...): no line breaks or other control "
                                 "characters, no spaces around it")
            for k in kids.get(i, []):
                if el[k][0] == "child" and "link" in el[k][1]:
                    moved[el[k][1]["link"]] = attrs.get("name", "?")
    for i, (tag, attrs, line, _) in enumerate(el):
        for (etag, attr), count in _URDF_NUMBERS.items():
            if etag != tag or attr not in attrs:
                continue
            text = attrs[attr]
            try:
                vals = [float(x) for x in text.split()]
            except ValueError:
                vals = None
            if vals is None or len(vals) != count or not all(math.isfinite(v) for v in vals):
                need = "a finite number" if count == 1 else f"{count} finite numbers separated by spaces"
                raise ModelError(f"{where}: line {line}: {owner(i)}<{tag} {attr}=\"{text}\">: must be {need}")
    for i in top:
        tag, attrs, line, _ = el[i]
        if tag == "joint" and attrs.get("type") in _MOVABLE:
            for k in kids.get(i, []):
                if el[k][0] == "axis" and "xyz" in el[k][1]:
                    ax = [float(x) for x in el[k][1]["xyz"].split()]
                    if math.sqrt(sum(x * x for x in ax)) < 1e-12:
                        raise ModelError(f"{where}: line {el[k][2]}: joint '{attrs.get('name', '?')}' <axis xyz=\""
                                         f"{el[k][1]['xyz']}\">: a moving joint needs a non-zero axis")
        if tag != "link":
            continue
        link = attrs.get("name", "?")
        inertial = [k for k in kids.get(i, []) if el[k][0] == "inertial"]
        parts = {el[k][0]: (el[k][1], el[k][2]) for j in inertial for k in kids.get(j, [])}
        mass = float(parts["mass"][0].get("value", 0.0)) if "mass" in parts else None
        mline = parts["mass"][1] if "mass" in parts else (el[inertial[0]][2] if inertial else line)
        if mass is not None and mass < 0:
            raise ModelError(f"{where}: line {mline}: link '{link}' <mass value=\"{parts['mass'][0].get('value')}\">: "
                             "a mass must be >= 0")
        if link in moved and inertial and not (mass is not None and mass > 0):
            raise ModelError(f"{where}: line {mline}: link '{link}' (moved by joint '{moved[link]}') has mass "
                             f"{0 if mass is None else mass:g}: a link that a joint moves needs a positive mass")
        if "inertia" in parts and (mass or 0) > 0:
            a2, l2 = parts["inertia"]
            w = np.linalg.eigvalsh(_inertia_matrix(a2))
            if not (w.min() > 0 and w.min() > 1e-12 * abs(w).max()):
                raise ModelError(f"{where}: line {l2}: link '{link}' <inertia>: the inertia matrix must be positive "
                                 f"definite, its eigenvalues are {', '.join(f'{x:.3g}' for x in w)}")


def _inertia_matrix(a: dict) -> np.ndarray:
    g = lambda k: float(a.get(k, 0.0))  # noqa: E731 - urdfdom reads a missing entry as 0
    return np.array([[g("ixx"), g("ixy"), g("ixz")], [g("ixy"), g("iyy"), g("iyz")], [g("ixz"), g("iyz"), g("izz")]])


def parse_urdf(urdf_text: str, source: str):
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
    check_urdf(urdf_text, source)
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
        errors = [ln.strip() for ln in noise.splitlines() if ln.strip().lower().startswith("error")]
        if not errors:
            if noise:
                sys.stderr.write(noise)  # warnings of a model that did build: pass them on
            return model
        # urdfdom reported an error but built a model anyway (it drops what it could not read): refuse it
        failure = RuntimeError("urdfdom reported errors")
        noise = "\n".join(errors)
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

    factors: dict[str, list[float]] | None = None  # the model-error factors of a perturbed copy (plant: section)

    def __init__(self, urdf_text: str, actuated: list[str], stiffness, damping, rest=(0.0,), gravity=(0, 0, -9.81),
                 armature=(0.0,), source: str = "<urdf>"):
        self.urdf_text = urdf_text
        self.source = source
        model = parse_urdf(urdf_text, source)
        if model.njoints <= 1:
            raise ModelError(f"robot.urdf = '{source}': the model has no movable joints")
        for jid in range(1, model.njoints):
            j = model.joints[jid]
            if j.nq != 1 or j.nv != 1:
                short = j.shortname()
                hint = ("use 'revolute' with wide limits instead of 'continuous'" if j.nq == 2 and j.nv == 1 else
                        "a floating or planar joint gives the body free motion, which has no actuator or spring "
                        "here: model it as 1-dof joints (revolute, prismatic) or fix it ('fixed')")
                raise ModelError(
                    f"robot.urdf = '{source}': joint '{model.names[jid]}' is {short} with nq={j.nq}, nv={j.nv}; "
                    f"only 1-dof joints are supported ({hint})"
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
        self.check_numerics()

    def check_numerics(self) -> None:
        """The arm's dynamics are representable: M(q) (armature included) finite, positive definite and not
        singular to working precision (a chain of massless links makes it singular), and M^-1 K, M^-1 H, M^-1 G
        well inside the float range (a finite 1e308 stiffness overflows as soon as it is divided by an inertia).
        Checked at q = 0 and at a generic q, once, when the model is built: every later step divides by M."""
        where = f"robot.urdf = '{self.source}'"
        with np.errstate(all="ignore"):
            for q in (np.zeros(self.n), np.linspace(0.31, 0.97, self.n)):
                at = "q = 0" if not q.any() else "q = [" + ", ".join(f"{x:.2f}" for x in q) + "]"
                M = self.mass_matrix(q)
                arm, self.model.armature = self.model.armature.copy(), np.zeros(self.n)
                try:
                    M0 = self.mass_matrix(q)  # the links alone
                finally:
                    self.model.armature = arm
                big = float(np.max(np.abs(M))) if np.isfinite(M).all() else math.inf
                if not big <= NUMERIC_BOUND:
                    if float(np.max(self.armature)) > NUMERIC_BOUND:
                        raise ModelError(f"robot.armature = {self.armature.tolist()}: M(q) would have entries of "
                                         f"{big:.3g} (at most {NUMERIC_BOUND:.0e}): not a rotor inertia")
                    raise ModelError(
                        f"{where}: the mass matrix M(q) at {at} has entries of {big:.3g} (at most "
                        f"{NUMERIC_BOUND:.0e}): the link masses, inertias or lengths are not those of an arm"
                    )
                w = np.linalg.eigvalsh(M)
                if not w.min() > w.max() / COND_MAX:
                    w0 = np.linalg.eigvalsh(M0)
                    if w0.min() > w0.max() / COND_MAX:
                        raise ModelError(f"robot.armature = {self.armature.tolist()}: makes M(q) ill-conditioned "
                                         f"(condition number {w.max() / max(w.min(), 1e-300):.3g} at {at}, at most "
                                         f"{COND_MAX:.0e}); D(x) = C M^-1 S would be numerically singular")
                    i = int(np.argmin(np.diag(M) / max(w.max(), 1e-300)))
                    raise ModelError(
                        f"{where}: the mass matrix M(q) at {at} is singular (eigenvalues "
                        f"{', '.join(f'{x:.3g}' for x in w)}): joint '{self.joint_names[i]}' moves no mass "
                        "or inertia about its axis (a chain of massless links); give the links it carries "
                        "a positive <mass> and <inertia>"
                    )
                Minv = np.linalg.inv(M)
                for name, vec, unit in (("stiffness", self.K, "1/s^2"), ("damping", self.H, "1/s")):
                    X = np.abs(Minv * vec[None, :])
                    worst = float(np.max(X)) if np.isfinite(X).all() else math.inf
                    if not worst <= NUMERIC_BOUND:
                        raise ModelError(
                            f"robot.{name} = {vec.tolist()}: M(q)^-1 {'K' if name == 'stiffness' else 'H'} reaches "
                            f"{worst:.3g} "
                            f"{unit} at {at} (at most {NUMERIC_BOUND:.0e}): the linearised dynamics overflow"
                        )
                spring = Minv @ (self.K * self.q_rest)
                worst = float(np.max(np.abs(spring))) if np.isfinite(spring).all() else math.inf
                if not worst <= NUMERIC_BOUND:
                    raise ModelError(
                        f"robot.rest = {self.q_rest.tolist()}: M(q)^-1 K q_rest reaches {worst:.3g} rad/s^2 "
                        f"at {at} (at most {NUMERIC_BOUND:.0e})"
                    )
                G = self.gravity_torque(q)
                worst = float(np.max(np.abs(Minv @ G))) if np.isfinite(G).all() else math.inf
                if not worst <= NUMERIC_BOUND:
                    raise ModelError(
                        f"robot.gravity = {self.gravity.tolist()}: M(q)^-1 G(q) reaches {worst:.3g} rad/s^2 "
                        f"at {at} (at most {NUMERIC_BOUND:.0e})"
                    )

    # ------------------------------------------------------------------ construction
    def scaled(self, mass=(1.0,), inertia=(1.0,), com=(1.0,), stiffness=(1.0,), damping=(1.0,)) -> "ArmModel":
        """A copy with each link's mass, rotational inertia about its CoM and CoM position multiplied by the
        given factors (one per joint body or one for all) and K, H scaled per joint (for model-error studies)."""
        new = ArmModel(
            self.urdf_text,
            self.actuated,
            self.K * _per_joint(list(stiffness), self.n, "plant.scale.stiffness"),
            self.H * _per_joint(list(damping), self.n, "plant.scale.damping"),
            self.q_rest,
            self.gravity,
            self.armature,
            source=self.source,
        )
        fm = _per_joint(list(mass), self.n, "plant.scale.mass")
        fi = _per_joint(list(inertia), self.n, "plant.scale.inertia")
        fc = _per_joint(list(com), self.n, "plant.scale.com")
        for jid in range(1, new.model.njoints):
            Y = new.model.inertias[jid]
            k = jid - 1
            new.model.inertias[jid] = pin.Inertia(Y.mass * fm[k], Y.lever * fc[k], Y.inertia * fi[k])
        new.data = new.model.createData()
        new.check_numerics()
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


def dynamics_key(arm) -> tuple:
    """Arms with equal keys have the same Pinocchio model (URDF, gravity, armature, inertia factors)."""
    f = getattr(arm, "factors", None)
    return (arm.urdf_text, tuple(arm.gravity.tolist()), tuple(arm.armature.tolist()), tuple(arm.actuated),
            None if f is None else tuple((k, tuple(v)) for k, v in sorted(f.items())))

