"""What a config (or a bare URDF) describes, for writing a config for a new arm (``ilcrun info``).

:func:`urdf_info` reads a URDF with Pinocchio only: the joints (name, velocity index, Pinocchio joint type, axis in
the parent frame, position limits, child link), the frames (name, type, parent joint, position in the base frame at
q = 0) and each joint body's mass, centre of mass and rotational inertia about it. :func:`config_info` adds, for a
validated config (the controller's model, i.e. the config's robot):

* per joint: actuated or passive, stiffness K, damping H, rest angle q_rest;
* the output at q0: y = h(q0), its Jacobian J, and the decoupling matrix ``D(x0) = J M^-1(q0) S`` with its
  determinant and 2-norm condition number (the law needs D invertible along every trial);
* the final equilibrium for ``y_f = y_d(T)`` (:func:`ilcrun.model.equilibrium.find_equilibrium`, started where the
stability
  report starts without a trial: the least-squares solution of h(q) = y_f linearised at q0): q_eq, u_eq, residual;
* the diagnosis along the path (:mod:`ilcrun.analysis.diagnosis`): its lines, its findings, and whether the
  configured law (its feedback kind, a gain within kappa) stabilises the final equilibrium (``stabilizable``; Prop.
  1's count of unstable modes against r m, ``count_ok``, is necessary only);
* its open-loop eigenvalues: the closed-loop core's step at the rest point (q_eq, 0) with the feedforward held at
  u_eq and the feedback off (:func:`ilcrun.analysis.stability.linearise_rest`, i.e. :meth:`ClosedLoop.jacobians`), as
  continuous equivalents ``log(z) / dt`` of the step's eigenvalues z, and beside them the eigenvalues of A of (10)
  (:func:`ilcrun.model.equilibrium.open_loop`); they agree to the RK4 error of one step.

Every number comes from the model; nothing is typed by hand.
"""

from __future__ import annotations

import copy
import dataclasses
from pathlib import Path

import numpy as np
import pinocchio as pin

_FRAME_TYPES = {pin.FrameType.BODY: "body", pin.FrameType.JOINT: "joint", pin.FrameType.FIXED_JOINT: "fixed_joint",
                pin.FrameType.OP_FRAME: "op_frame", pin.FrameType.SENSOR: "sensor"}


def _joint_axis(model: pin.Model, jid: int) -> list[float] | None:
    """The axis of a revolute or prismatic joint in its own frame (aligned joints by their type name, unaligned ones
    from the concrete joint model), or None for other joint types."""
    j = model.joints[jid]
    name = j.shortname()
    if not name.startswith(("JointModelR", "JointModelP")):
        return None
    if "Unaligned" not in name and name[-1] in "XYZ":
        return {"X": [1.0, 0.0, 0.0], "Y": [0.0, 1.0, 0.0], "Z": [0.0, 0.0, 1.0]}[name[-1]]
    try:
        return [float(x) for x in np.asarray(j.extract().axis).ravel()]
    except Exception:  # noqa: BLE001 - a joint model without an axis attribute
        return None


def _urdf_joint_types(text: str | None) -> dict[str, str]:
    """{joint name: URDF type (revolute, continuous, prismatic, ...)} of a URDF text ({} when not parseable)."""
    if not text:
        return {}
    import xml.etree.ElementTree as ET

    try:
        root = ET.fromstring(text)
    except ET.ParseError:
        return {}
    return {name: kind for j in root.findall("joint") if (name := j.get("name")) and (kind := j.get("type"))}


def urdf_info(model: pin.Model, source: str = "<urdf>", urdf_text: str | None = None) -> dict:
    """Joints, frames and link inertias of a Pinocchio model (module docstring). With ``urdf_text`` each joint has
    its URDF type too (``urdf_type``: a continuous joint is Pinocchio's RUBY). A joint body's inertia includes the
    links attached to its child link by fixed joints (Pinocchio merges them): ``merged_links`` names them."""
    urdf_types = _urdf_joint_types(urdf_text)
    data = model.createData()
    q0 = pin.neutral(model)
    pin.framesForwardKinematics(model, data, q0)
    child = {}
    for f in model.frames:
        if f.type == pin.FrameType.BODY and f.parentJoint not in child:
            child[f.parentJoint] = f.name
    joints = []
    for jid in range(1, model.njoints):
        j = model.joints[jid]
        iq = j.idx_q
        joints.append({
            "name": model.names[jid], "index": int(j.idx_v), "type": j.shortname(),
            "urdf_type": urdf_types.get(model.names[jid]), "nq": int(j.nq), "nv": int(j.nv),
            "axis": _joint_axis(model, jid), "parent": model.names[model.parents[jid]],
            "child_link": child.get(jid),
            "lower": float(model.lowerPositionLimit[iq]) if j.nq == 1 else None,
            "upper": float(model.upperPositionLimit[iq]) if j.nq == 1 else None,
        })
    frames = []
    for i, f in enumerate(model.frames):
        if f.name == "universe":
            continue
        frames.append({"name": f.name, "type": _FRAME_TYPES.get(f.type, str(f.type)),
                       "parent_joint": model.names[f.parentJoint],
                       "position_at_zero": [float(x) for x in data.oMf[i].translation]})
    links = []
    for jid in range(1, model.njoints):
        Y = model.inertias[jid]
        merged = [f.name for f in model.frames if f.type == pin.FrameType.BODY and f.parentJoint == jid
                  and f.name != child.get(jid)]
        links.append({"joint": model.names[jid], "link": child.get(jid), "merged_links": merged, "mass": float(Y.mass),
                      "com": [float(x) for x in Y.lever], "inertia": np.asarray(Y.inertia, float).tolist()})
    return {"source": source, "nq": int(model.nq), "nv": int(model.nv), "joints": joints, "frames": frames,
            "links": links, "total_mass": float(sum(x["mass"] for x in links))}


def urdf_file_info(spec: str, base_dir: Path | None = None) -> dict:
    """:func:`urdf_info` of a URDF named as ``robot.urdf`` would be (a path, a shipped arm, example-robot-data:...)."""
    from ilcrun.config import read_text_file
    from ilcrun.model.arm import parse_urdf, resolve_urdf

    path = resolve_urdf(spec, Path.cwd() if base_dir is None else base_dir)
    text = read_text_file(path, limit=16 << 20)
    return urdf_info(parse_urdf(text, spec), source=str(spec), urdf_text=text)


def _open_loop_law(law):
    """The experiment's law with the feedback off (the arm as it is, the feedforward held)."""
    return dataclasses.replace(law, feedback=False)


def config_info(loaded) -> dict:
    """Everything of :func:`urdf_info` plus the config's springs, output, D(x0), final equilibrium and its open-loop
    eigenvalues (module docstring). The feedback scale does not matter here: a ``gain_rule: kappa`` config is built
    with the configured scale (the kappa rule is not run)."""
    from ilcrun.analysis.stability import final_guess, linearise_rest, n_unstable
    from ilcrun.errors import EquilibriumError, IlcrunError
    from ilcrun.experiment.experiment import Experiment
    from ilcrun.model.equilibrium import find_equilibrium, open_loop

    lc = copy.copy(loaded)  # the same file, text and --set; its config with the kappa rule off
    lc.config = loaded.config.model_copy(deep=True)
    lc.config.controller.gain_rule = "paper"
    cfg = lc.config
    exp = Experiment(lc)
    arm = exp.ctrl
    out = urdf_info(arm.model, source=str(cfg.robot.urdf), urdf_text=getattr(arm, "urdf_text", None))
    for j in out["joints"]:
        i = j["index"]
        j.update(actuated=j["name"] in arm.actuated, stiffness=float(arm.K[i]), damping=float(arm.H[i]),
                 rest=float(arm.q_rest[i]), armature=float(arm.armature[i]))
    out["actuated"] = list(arm.actuated)
    out["passive"] = [arm.joint_names[i] for i in arm.passive_idx]
    out["gravity"] = arm.gravity.tolist()
    q0 = exp.q0
    y, J, _ = exp.output.evaluate(arm, q0, np.zeros(arm.n))
    D = np.asarray(J, float) @ np.linalg.solve(arm.mass_matrix(q0), arm.S)
    out["output"] = {
        "description": exp.output.describe(),
        "p": int(exp.output.p),
        "relative_degree": int(exp.r),
        "q0": q0.tolist(),
        "y_q0": np.atleast_1d(y).astype(float).tolist(),
        "J_q0": np.asarray(J, float).tolist(),
    }
    out["D_q0"] = {"value": D.tolist(), "det": float(np.linalg.det(D)), "cond": float(np.linalg.cond(D)),
                   "singular_values": np.linalg.svd(D, compute_uv=False).tolist()}
    y_f = exp.y_d[-1, :, 0]
    out["reference"] = {
        "kind": cfg.reference.kind,
        "y_f": y_f.tolist(),
        "ends_at_rest": bool(exp.reference.ends_at_rest),
    }
    from ilcrun.reference.base import unused_samples_note

    note = unused_samples_note(exp.reference.source)
    if note:
        out["reference"]["note"] = note
    guess, source = final_guess(exp.problem, None)
    try:
        eq = find_equilibrium(arm, exp.output, y_f, guess, source)
    except EquilibriumError as exc:
        out["equilibrium"] = {"error": " ".join(str(exc).split())}
        return out
    lin = linearise_rest(arm, arm, exp.output, _open_loop_law(exp.law), eq.q, eq.u, y_f, exp.dt, exp.backend)
    A, _, _ = open_loop(arm, exp.output, eq.q)
    eig_core = lin.eig_continuous
    eig_a = np.linalg.eigvals(A)
    eig_a = eig_a[np.lexsort((eig_a.imag, eig_a.real))]
    nu = n_unstable(eig_core)
    out["equilibrium"] = {
        "y_f": y_f.tolist(), "q": eq.q.tolist(), "u": eq.u.tolist(), "residual": float(eq.residual),
        "guess_source": source, "eig_open": [[float(z.real), float(z.imag)] for z in eig_core],
        "eig_open_discrete": [[float(z.real), float(z.imag)] for z in lin.eig_discrete],
        "eig_A10": [[float(z.real), float(z.imag)] for z in eig_a], "dt": float(exp.dt),
        "n_unstable": nu, "count_ok": bool(nu <= exp.r * arm.m),
        "agreement": float(np.max(np.abs(eig_core - eig_a))) if eig_core.size == eig_a.size else float("nan"),
    }
    from ilcrun.experiment.experiment import config_diagnosis

    table = None
    ctl = loaded.config.controller
    if ctl.gain_rule == "kappa" and ctl.feedback.enabled:  # what the build would choose from: the kappa rule's table
        from ilcrun.analysis.kappa import kappa_table

        ks = ctl.kappa_search
        try:
            table = [(g, st, dist) for g, st, dist, _ in kappa_table(exp.problem, np.linspace(ks.scale_min,
                                                                                             ks.scale_max, ks.num))]
        except (IlcrunError, np.linalg.LinAlgError, ValueError):
            table = None
    dg = config_diagnosis(loaded, exp.problem, table)
    out["equilibrium"]["stabilizable"] = bool(dg.stabilizable)  # by the configured law, within kappa
    out["diagnosis"] = {"configured_kind": dg.configured, "stabilizable": bool(dg.stabilizable),
                        "kappa": float(exp.problem.kappa), "lines": list(dg.lines), "findings": list(dg.findings),
                        "blocking": list(dg.blocking), "D_crossings": dg.crossings.tolist(),
                        "zeros_final": [[float(z.real), float(z.imag)] for z in dg.zeros_final],
                        # per feedback kind: a gain within kappa holds the final pose / the whole path, the gain
                        # found, its ||K - K_fb|| and the smallest ||K - K_fb|| of a stabilising gain (null: none)
                        "kinds": {k: {"final": bool(v.final), "path": bool(v.path), "gain": v.gain,
                                      "distance": _finite(v.distance), "min_distance": _finite(v.min_distance)}
                                  for k, v in dg.kinds.items()}}
    return out


def _finite(x) -> float | None:
    """A float for JSON: None for NaN or an infinite value."""
    x = float(x)
    return x if np.isfinite(x) else None
