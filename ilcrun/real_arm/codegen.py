"""The real-arm controller as C (``ilcrun codegen``): the input of :class:`ilcrun.real_arm.FeedbackController` for
a trial of a run file, generated from the CasADi expressions of the compiled step, with the trial's feedforward as a
table, a small C layer that keeps the controller's state, a ``Makefile`` and the program ``replay``.

What is generated. The compiled step of :mod:`ilcrun.loop.casadi_step` (``_Compiled``: the controller's model
transcribed from its Pinocchio model by :mod:`ilcrun.model.symbolic`, checked against Pinocchio and against the core's
step) is built for the controller's one-lane loop (the loop of :class:`~ilcrun.real_arm.FeedbackController`, whose
plant is the controller's model) and evaluated symbolically with the lane's constants (gains, scale, P, input limits)
as numbers. Its input record gives, as one CasADi function (items 1-3 of the core's step, paper eqs. (4)-(6))::

    ilc_input(q, q', y''_{k-1}, w_k, c_k) -> u_k
        paper:     u = sat(P (w + Gamma Ups_r D^-1(x) Ups_r^-1 (c - U0 h(q) - U1 J q' - U2 L2)))
                   L2 = J a0(x) + J' q' (loop model, P = (I + Gamma Ups_r)^-1) or y''_{k-1} (previous_step, P = I)
        pd, state: u = sat(w + c - Gamma K_s x)                                       (ilcrun.law.feedback)
        sat(u) = min(max(u, -limit), limit) with robot.effort_limits, else u

and, from the same transcription (:func:`ilcrun.model.symbolic.frame_output`, or ``C`` of a linear output)::

    ilc_output_acc(q, q', q'') -> y'' = J(q) q'' + J'(q, q') q'

Both go through :class:`casadi.CodeGenerator` into ``ilc_casadi.c``; ``ilc_table.c`` holds the tables over the
trial's samples, ``w_k`` (the feedforward the trial applied, its stored ``u_ff``) and ``c_k`` (the reference term
of the core without noise, :meth:`ilcrun.loop.closed_loop.ClosedLoop.reference_terms`). The C API
(``ilc_controller.h``), the state layer (``ilc_controller.c``), ``replay.c`` and the ``Makefile`` are the files of
``ilcrun/real_arm/c/``, copied as they are; ``ilc_config.h`` says what this copy was generated for.

Before anything is written the generated function is evaluated on the trial's logged states (CasADi's virtual
machine) and compared with the logged input: the difference is reported (the C replay measures the same with the
compiled code).
"""

from __future__ import annotations

import hashlib
import os
import shutil
import tempfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Sequence

import numpy as np

from ilcrun.errors import IlcrunError

TEMPLATES = Path(__file__).resolve().parent / "c"
#: files copied from ilcrun/real_arm/c as they are
STATIC_FILES = ("ilc_controller.h", "ilc_controller.c", "replay.c", "Makefile")
#: files written for each trial
GENERATED_FILES = ("ilc_config.h", "ilc_table.c", "ilc_casadi.c", "ilc_casadi.h")
FILES = STATIC_FILES + GENERATED_FILES


class CodegenError(IlcrunError):
    """Bad input of ``ilcrun codegen`` (the run file, the trial, the output folder): one line, exit 2."""


class CodegenVerdict(IlcrunError):
    """The controller of a valid run cannot be generated (the model is not transcribed): one line, exit 1."""


@dataclass
class GeneratedController:
    """The C sources of one trial's controller (``files``: name -> text) and what they were generated for."""

    files: dict[str, str]
    label: str                # e.g. "learning trial 2 of run.h5"
    kind: str                 # paper | pd | state | off (feedback off)
    loop: str                 # model | previous_step ("" for pd, state and off)
    N: int
    dt: float
    n: int
    m: int
    p: int
    u_limit: np.ndarray | None
    check_diff: float         # max |u_generated - u_logged| on the trial's states (CasADi's virtual machine)
    u_max: float              # max |u_logged|
    noise: bool               # the run had measurement noise (seen by the logged u, not by the controller)
    notes: list[str] = field(default_factory=list)


# ------------------------------------------------------------------------------------------------ the functions
def controller_functions(ctrl):
    """``(ilc_input, ilc_output_acc)``: the CasADi functions of the module docstring for a
    :class:`~ilcrun.real_arm.FeedbackController` (its one-lane loop), from the compiled step of
    :mod:`ilcrun.loop.casadi_step` with the lane's constants as numbers. Raises :class:`CodegenVerdict` when the
    compiled step is not available for this arm (the reason of :func:`~ilcrun.loop.casadi_step.compiled_for`)."""
    import casadi as ca

    from ilcrun.loop.casadi_step import compiled_for, lane_params, signals_held
    from ilcrun.loop.closed_loop import ClosedLoop
    from ilcrun.model.symbolic import SymbolicArm, frame_output

    loop = ctrl.loop
    lane = loop.lanes[0]
    carry = loop.state_dim() > 2 * loop.n
    comp = compiled_for(lane, False, carry, ClosedLoop.pinocchio_twin)
    if isinstance(comp, str):
        raise CodegenVerdict(f"the controller's model cannot be transcribed to CasADi ({comp}); no C controller")
    lay = comp.layout
    n, m, p = lay.n, lay.m, lay.p
    SX = ca.SX
    q, dq, y2, w, c = SX.sym("q", n), SX.sym("dq", n), SX.sym("ddy_prev", p), SX.sym("w", m), SX.sym("c", m)
    s = ca.vertcat(q, dq, y2) if lay.ns > 2 * n else ca.vertcat(q, dq)
    with signals_held():
        _, rec = comp.step(s, w, c, ca.DM(lane_params(lane)))
    f_u = ca.Function("ilc_input", [q, dq, y2, w, c], [rec[lay.rec["u"]]],
                      ["q", "dq", "ddy_prev", "w", "c"], ["u"])
    ddq = SX.sym("ddq", n)
    out = lane.output
    if out.linear:
        y2e = ca.DM(np.asarray(out.C, dtype=float)) @ ddq
    else:
        _, J, Jdv = frame_output(SymbolicArm(lane.ctrl), out, q, dq)
        y2e = J @ ddq + Jdv
    f_a = ca.Function("ilc_output_acc", [q, dq, ddq], [y2e], ["q", "dq", "ddq"], ["ddy"])
    return f_u, f_a


def _generate_casadi(functions) -> dict[str, str]:
    """ilc_casadi.c / .h of the functions (casadi.CodeGenerator, with a header; casadi_real = double)."""
    import casadi as ca

    from ilcrun.loop.casadi_step import signals_held

    with tempfile.TemporaryDirectory(prefix="ilcrun-codegen-") as tmp, signals_held():
        g = ca.CodeGenerator("ilc_casadi.c", {"with_header": True, "casadi_real": "double"})
        for f in functions:
            g.add(f)
        g.generate(os.path.join(tmp, ""))
        return {name: (Path(tmp) / name).read_text() for name in ("ilc_casadi.c", "ilc_casadi.h")}


# ------------------------------------------------------------------------------------------------ C text
def c_string(text: str) -> str:
    """A C string literal of ``text`` (UTF-8; every byte that is not plain printable ASCII as an octal escape)."""
    out = []
    for b in text.encode("utf-8"):
        ch = chr(b)
        if 32 <= b < 127 and ch not in '"\\?':
            out.append(ch)
        else:
            out.append(f"\\{b:03o}")
    return '"' + "".join(out) + '"'


def _comment(text: str) -> str:
    """Text safe inside a C block comment."""
    return " ".join(str(text).split()).replace("*/", "* /")


def _num(x: float) -> str:
    """A double as C source: Python's repr, the shortest decimal that reads back as the same double."""
    v = float(x)
    if not np.isfinite(v):
        raise CodegenVerdict(f"a table entry is not finite ({v!r})")
    return repr(v)


def _table(name: str, a: np.ndarray, size: str) -> str:
    rows = [", ".join(_num(x) for x in row) for row in np.atleast_2d(np.asarray(a, dtype=float))]
    return f"const double {name}[{size}] = {{\n" + ",\n".join("    " + r for r in rows) + "\n};\n"


def _names(name: str, items: Sequence[str], size: str) -> str:
    return f"const char *const {name}[{size}] = {{" + ", ".join(c_string(s) for s in items) + "};\n"


def _fmt(a) -> str:
    return np.array2string(np.asarray(a, dtype=float), precision=6, separator=", ", max_line_width=10**6)


def _law_lines(exp, kind: str, loop: str) -> list[str]:
    law = exp.law
    lines = [f"feedback kind: {kind}" + (f", loop {loop}" if loop else "")]
    if kind == "paper":
        lines.append(f"Gamma (controller.feedback scale) = {law.scale_fb!r}; Ups^fb (r + 1 blocks of m x p) = "
                     f"{_fmt(law.ups_fb)}")
        lines.append(f"P = {_fmt(law.input_map)}")
    elif kind in ("pd", "state"):
        lines.append(f"Gamma = {law.scale_fb!r}; Gamma K_s (m x 2n, x = [q; q']) = {_fmt(law.state_gain)}")
    return lines


def _run_status(path: Path) -> tuple[str, str]:
    """The run file's root attributes ``status`` and ``message`` ('' where missing)."""
    import h5py

    try:
        with h5py.File(path, "r") as f:
            why = " ".join(str(f.attrs.get("message", "")).split())
            return str(f.attrs.get("status", "")), why if len(why) <= 300 else why[:297].rstrip() + " ..."
    except (OSError, KeyError):
        return "", ""


# ------------------------------------------------------------------------------------------------ generate
def generate_controller(result: str | Path, trial: int | None = None) -> GeneratedController:
    """The C sources of the controller of learning trial ``trial`` (default: the last that did not diverge) of the
    run file ``result``:
    the experiment rebuilt from the file (:func:`ilcrun.experiment.replay.stored_experiment`), the feedforward the
    trial applied (its ``u_ff``) as the table. Raises :class:`CodegenError` (bad input) or :class:`CodegenVerdict`."""
    from ilcrun.experiment.replay import RerunError, stored_experiment
    from ilcrun.loop.casadi_step import signals_held
    from ilcrun.real_arm.controller import FeedbackController
    from ilcrun.real_arm.trial import TrialError, read_run_trial

    result = Path(result)
    try:
        got = read_run_trial(result, trial, command="codegen")
    except TrialError as exc:
        raise CodegenError(str(exc)) from None
    tr = got.trial
    with tempfile.TemporaryDirectory(prefix="ilcrun-codegen-") as tmp:
        try:
            exp = stored_experiment(result, Path(tmp))
        except RerunError as exc:
            raise CodegenError(str(exc)) from None
        w = np.asarray(tr.u_ff, dtype=float)
        if w.shape != (exp.N, exp.ctrl.m):
            raise CodegenError(f"{result}: {got.label}: u_ff has shape {list(w.shape)}; the stored config's grid "
                               f"needs ({exp.N}, {exp.ctrl.m})")
        ctrl = FeedbackController(exp, w)
        f_u, f_a = controller_functions(ctrl)
    law, loopc = exp.law, ctrl.loop
    n, m, p, N = loopc.n, loopc.m, loopc.p, exp.N
    on = bool(law.feedback and law.scale_fb != 0.0)
    kind = law.fb_kind if on else "off"
    loop = law.loop if kind == "paper" else ""
    needs_ddy = kind == "paper" and loop == "previous_step"
    c = np.asarray(loopc.reference_terms(0), dtype=float)
    # the generated function on the trial's logged states (y''_{k-1} as the replay takes it: the logged ddy, else
    # J q''_{k-1} + J' q'_{k-1})
    Q, V = np.asarray(tr.q, dtype=float), np.asarray(tr.dq, dtype=float)
    if tr.y is not None and np.isfinite(np.asarray(tr.y)[:, :, 2]).all():
        Y2 = np.asarray(tr.y, dtype=float)[:, :, 2]
    else:
        with signals_held():
            Y2 = np.asarray(f_a.map(N)(Q.T, V.T, np.asarray(tr.ddq, dtype=float).T)).T
    Y2p = np.vstack([np.zeros((1, p)), Y2[:-1]])
    with signals_held():   # inside CasADi a Ctrl-C would be swallowed: held, then delivered
        U = np.asarray(f_u.map(N)(Q.T, V.T, Y2p.T, w.T, c.T)).T
    ulog = np.asarray(tr.u, dtype=float)
    check = float(np.max(np.abs(U - ulog)))
    noise = getattr(exp.cfg, "noise", None) is not None
    u_lim = None if getattr(exp, "u_lim", None) is None else np.asarray(exp.u_lim, dtype=float)
    files = {name: (TEMPLATES / name).read_text() for name in STATIC_FILES}
    files.update(_generate_casadi([f_u, f_a]))
    label = f"{got.label} of {result.name}"
    digest = hashlib.sha256(result.read_bytes()).hexdigest()
    units = ["N" if _prismatic(exp.ctrl, a) else "N m" for a in exp.ctrl.actuated]
    name = exp.cfg.name or result.stem
    head = [f"Source: {label} (sha256 {digest}), config '{name}', {N} samples, dt = {exp.dt!r} s.",
            f"Arm: joints {', '.join(exp.ctrl.joint_names)}; actuated {', '.join(exp.ctrl.actuated)} "
            f"[{', '.join(units)}]; outputs 0 .. {p - 1}.",
            *_law_lines(exp, kind, loop),
            "Input limits: " + ("none" if u_lim is None else f"|u_i| <= {_fmt(u_lim)}") + ".",
            f"Check when generated: the generated input at the trial's logged states differs from the logged u by at "
            f"most {check:.3g} (max |u| = {float(np.max(np.abs(ulog))):.4g})."]
    defines = [("ILC_N", str(N), "samples, k = 0 .. ILC_N - 1"), ("ILC_DT", _num(exp.dt), "s"),
               ("ILC_NQ", str(n), "joints (q, dq, ddq)"), ("ILC_M", str(m), "inputs (u)"),
               ("ILC_P", str(p), "outputs (ddy_prev)"),
               ("ILC_NEEDS_DDY", str(int(needs_ddy)), "loop previous_step: the step reads y''_{k-1}"),
               ("ILC_HAS_U_LIMIT", str(int(u_lim is not None)), "input limits (ilc_u_limit)"),
               ("ILC_FEEDBACK_KIND", c_string(kind), "paper, pd, state or off"),
               ("ILC_LOOP", c_string(loop), "model or previous_step (paper kind)"),
               ("ILC_SOURCE_TRIAL", c_string(label), "the trial of the built-in feedforward table")]
    config_h = ["/* ilc_config.h: what this copy of the C controller was generated for (written by `ilcrun "
                "codegen`; the API: ilc_controller.h).", " *"]
    config_h += [f" * {_comment(h)}" for h in head] + [" */", "#ifndef ILC_CONFIG_H", "#define ILC_CONFIG_H", ""]
    config_h += [f"#define {k} {v}  /* {_comment(what)} */" for k, v, what in defines] + ["", "#endif", ""]
    files["ilc_config.h"] = "\n".join(config_h)
    files["ilc_table.c"] = (
        "/* ilc_table.c: the tables of the C controller over the trial's samples (written by `ilcrun codegen`; "
        "row k = sample k). */\n#include \"ilc_controller.h\"\n\n"
        f"/* w_k: the feedforward {_comment(label)} applied [{_comment(', '.join(units))}] */\n"
        + _table("ilc_feedforward_table", w, "ILC_N * ILC_M")
        + "\n/* c_k: the reference term of the feedback (paper: sum_i Ups^fb_i y_d^(i)(t_k); pd, state: "
        "Gamma K_s x*(t_k)) */\n" + _table("ilc_reference_table", c, "ILC_N * ILC_M")
        + "\n" + _table("ilc_u_limit", np.zeros(m) if u_lim is None else u_lim, "ILC_M")
        + _names("ilc_joint_names", exp.ctrl.joint_names, "ILC_NQ")
        + _names("ilc_actuated_names", exp.ctrl.actuated, "ILC_M"))
    notes = [got.note] if got.note else []
    umax = float(np.max(np.abs(ulog)))
    if not noise and not check <= 1e-9 * max(1.0, umax):
        notes.append("the difference is above rounding (1e-9 max(1, max |u|)): the logged u of this trial is not the "
                     "controller's input at the logged states (another loop, delays or a damaged file?)")
    if noise:
        notes.append("the run had measurement noise: the logged u saw it, the controller (reading q, q') does not, so "
                     "the replay differs by the noise's effect")
    status, why = _run_status(result)
    if status and status != "complete":
        notes.append(f"the run's status is {status}" + (f" ({why})" if why else "") + f": the table is {got.label}'s "
                     "feedforward, from a run that did not finish its trials")
    return GeneratedController(files, label, kind, loop, N, float(exp.dt), n, m, p, u_lim, check, umax, noise, notes)


def _prismatic(arm, name: str) -> bool:
    from ilcrun.real_arm.trial import prismatic

    return prismatic(arm, name)


# ------------------------------------------------------------------------------------------------ write
def check_output_dir(out: str | Path, force: bool) -> None:
    """The output folder may be written: missing (its parent exists), empty, or (``force``) a folder whose files of
    the generated names are regular files. Raises :class:`CodegenError` (one line)."""
    out = Path(out)
    if out.is_symlink() or (out.exists() and not out.is_dir()):
        raise CodegenError(f"{out}: exists and is not a folder; -o names the folder to write the C sources into")
    if not out.exists():
        parent = out.parent if str(out.parent) else Path(".")
        if not parent.is_dir():
            there = next((a for a in [parent, *parent.parents] if a.exists() or a.is_symlink()), None)
            if there is not None and not there.is_dir():
                raise CodegenError(f"{out}: {there} is a file, not a folder; -o names the folder to write the C "
                                   "sources into")
            raise CodegenError(f"{out}: folder {parent} does not exist")
        return
    if any(out.iterdir()) and not force:
        raise CodegenError(f"{out}: exists and is not empty; use --force to replace its generated files "
                           f"({', '.join(FILES)}), or -o another folder")


def write_controller(gen: GeneratedController, out: str | Path, force: bool = False,
                     protect: Sequence[str | Path] = ()) -> Path:
    """Write the sources into ``out``: all files at once (a staged folder renamed into place) when ``out`` is missing
    or empty; with ``force`` into an existing folder, each file replaced atomically, only the generated names, never a
    protected file (the run file) nor anything that is not a regular file. Raises :class:`CodegenError`."""
    from ilcrun.results import durable as journal

    out = Path(out)
    check_output_dir(out, force)
    parent = out.parent if str(out.parent) else Path(".")
    stage: Path | None = Path(tempfile.mkdtemp(prefix=f".{out.name}.codegen-", dir=parent))
    assert stage is not None
    try:
        os.chmod(stage, 0o755)
        for name, text in gen.files.items():
            (stage / name).write_text(text)
        if not out.exists() or not any(out.iterdir()):
            try:
                os.rename(stage, out)   # replaces only a missing or empty folder, atomically
                stage = None
            except OSError:
                raise CodegenError(f"{out}: exists and is not empty (created meanwhile); use --force or -o another "
                                   "folder") from None
        else:
            for name in gen.files:
                try:
                    journal.check_replaceable(out / name, "generated file", protect=[Path(p) for p in protect])
                except IlcrunError as exc:
                    raise CodegenError(str(exc)) from None
            for name in gen.files:
                os.replace(stage / name, out / name)
            journal.fsync_dir(out)
    except OSError as exc:
        raise CodegenError(f"{out}: cannot write ({exc.strerror or exc})") from None
    finally:
        if stage is not None:
            shutil.rmtree(stage, ignore_errors=True)
    return out
