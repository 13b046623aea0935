"""Measured trials of a real arm: :class:`MeasuredTrial` (one trial on the config's grid ``t_k = k dt``), its CSV
columns (:func:`csv_columns`) and units, reading and writing trial CSVs, a trial of an ilcrun run file as a measured
trial (:func:`read_trial_run`, through :mod:`ilcrun.results.readers`), and the feedforward CSV a lab's loop applies
(:func:`feedforward_csv`). Every problem is one :class:`TrialError` line naming the source, the column and what is
allowed.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol, Sequence

import numpy as np

from ilcrun.errors import IlcrunError
from ilcrun.reference.csv_text import SPACES, header_line, kind_hint
from ilcrun.reference.csv_text import cells as csv_cells
from ilcrun.reference.csv_text import number as csv_number


class HasExperiment(Protocol):
    """What reading a trial CSV needs of a :class:`ilcrun.real_arm.learner.Learner`: its experiment."""

    @property
    def exp(self) -> Any: ...


#: largest CSV of measured signals read (a 10 s trial at 1 kHz on a 6-joint arm is a few MB)
MAX_CSV_BYTES = 512 << 20
#: relative tolerance of a measured time grid against the config's t_k = k dt (in units of dt)
T_TOL = 1e-6


class TrialError(IlcrunError):
    """A measured trial (arrays, CSV or run file) that does not fit the experiment: one line naming the source, the
    field or column, the value and what is allowed."""


# ------------------------------------------------------------------------------------------------ measured trial
@dataclass
class MeasuredTrial:
    """One trial as measured on the arm, on the config's time grid ``t_k = k dt``, k = 0 .. N-1.

    ``q``, ``dq`` (N, n) joint positions [rad or m] and velocities of every joint (URDF order, passive joints
    included); ``ddq`` (N, n) accelerations, optional when ``y`` gives y''; ``u`` (N, m) the total input applied
    [N m or N] (feedforward plus feedback), ``u_ff`` (N, m) the feedforward ``w_j`` that was applied; ``y`` (N, p, 3)
    the measured output and its first and second derivatives, optional: any order given as NaN (or ``y`` None) is
    computed from q, q', q'' through the controller's output map (``y = h(q)``, ``y' = J q'``, ``y'' = J q'' + J' q'``).
    """

    t: np.ndarray
    q: np.ndarray
    dq: np.ndarray
    u: np.ndarray
    u_ff: np.ndarray
    ddq: np.ndarray | None = None
    y: np.ndarray | None = None
    source: str = "measured trial"
    fields: dict = field(default_factory=dict)   # field -> name used in messages (CSV columns)

    @classmethod
    def from_csv(cls, path: str | Path, learner: HasExperiment) -> "MeasuredTrial":
        """Read a CSV of measured signals (columns in :func:`csv_columns`; the arm's joint names from the learner's
        URDF)."""
        return read_trial_csv(path, learner)

    @classmethod
    def from_run(cls, path: str | Path, trial: int | None = None) -> tuple["MeasuredTrial", int]:
        """Trial ``trial`` (default: the last that did not diverge) of an ilcrun run file, as a measured trial: the
        stored q, q', q'', u, u_ff and the output the law saw (the true y plus the stored measurement noise). Returns
        (trial, its index)."""
        return read_trial_run(path, trial)


def csv_columns(exp) -> dict:
    """The CSV columns of a measured trial for this experiment: ``required``, ``optional`` (names) and ``units``."""
    ctrl = exp.ctrl
    joints, act = ctrl.joint_names, ctrl.actuated
    unit_q = {nm: ("m" if prismatic(ctrl, nm) else "rad") for nm in joints}
    unit_u = {nm: ("N" if prismatic(ctrl, nm) else "N m") for nm in act}
    req = ["t"] + [f"q_{j}" for j in joints] + [f"dq_{j}" for j in joints] + [f"u_{a}" for a in act] + \
        [f"u_ff_{a}" for a in act]
    p = exp.output.p
    opt = [f"ddq_{j}" for j in joints] + [f"{pre}y_{i}" for pre in ("", "d", "dd") for i in range(p)]
    check_column_names(ctrl, req + opt)
    units = {"t": "s"}
    for j in joints:
        units[f"q_{j}"], units[f"dq_{j}"], units[f"ddq_{j}"] = unit_q[j], f"{unit_q[j]}/s", f"{unit_q[j]}/s^2"
    for a in act:
        units[f"u_{a}"] = units[f"u_ff_{a}"] = unit_u[a]
    for i in range(p):
        units[f"y_{i}"], units[f"dy_{i}"], units[f"ddy_{i}"] = "output unit", "output unit/s", "output unit/s^2"
    return {"required": req, "optional": opt, "units": units}


def check_column_names(arm, names: Sequence[str]) -> None:
    """Every CSV column names one signal: refuse joint names that make two columns one (joints ``shoulder`` and
    ``ff_shoulder`` both actuated: ``u_ff_shoulder`` is u of one and u_ff of the other) or break a line."""
    source = "robot.urdf"
    for nm in arm.joint_names:
        if any(ch in nm for ch in "\r\n") or nm != nm.strip():
            raise TrialError(f"{source}: joint name {nm!r}: a line break or spaces around it cannot be a CSV column "
                             "name; rename the joint in the URDF")
    seen: dict[str, int] = {}
    for i, c in enumerate(names):
        if c in seen:
            raise TrialError(f"{source}: joint names {', '.join(repr(j) for j in arm.joint_names)}: the CSV column "
                             f"'{c}' would name two signals (u_ff_<joint> of one joint is u_<joint> of another); "
                             "rename a joint in the URDF")
        seen[c] = i


def prismatic(arm, name: str) -> bool:
    """A prismatic joint (positions in m, inputs in N); Pinocchio names them JointModelP{X,Y,Z} or
    JointModelPrismaticUnaligned."""
    sn = arm.model.joints[arm.model.getJointId(name)].shortname()
    return sn.startswith("JointModelP") and not sn.startswith("JointModelPlanar")


def feedforward_csv(t: np.ndarray, w: np.ndarray, actuated: Sequence[str]) -> str:
    """The CSV text of a feedforward: ``t`` then ``u_ff_<joint>`` per actuated joint, every number in ``repr`` (the
    shortest text that reads back as the same double)."""
    lines = [header_line(["t"] + [f"u_ff_{a}" for a in actuated])]
    for tk, row in zip(np.asarray(t, dtype=float), np.asarray(w, dtype=float)):
        lines.append(",".join([repr(float(tk))] + [repr(float(x)) for x in row]))
    return "\n".join(lines) + "\n"


# ------------------------------------------------------------------------------------------------ readers
def check_finite(src: str, name: str, a: np.ndarray, t: np.ndarray) -> None:
    bad = ~np.isfinite(a)
    if bad.any():
        k, i = (int(x[0]) for x in np.nonzero(bad))
        at = f"t = {float(t[k])!r} s" if np.isfinite(t[k]) else "its time is not finite either"
        raise TrialError(
            f"{src}: {name}: value {float(a[k, i])!r} at sample {k} ({at}); every value must be a finite number"
        )


def read_csv(path: Path) -> tuple[list[str], np.ndarray]:
    """(header, data) of a CSV: '#' lines are comments, the first other line names the columns, then one row of
    numbers per sample (commas; spaces around values allowed), each row ended by a line end: a file whose last row
    has none is refused as truncated (a copy or a logger cut off inside the row: ``7.9970902788772955e-08`` cut to
    ``7.9970902788`` is still a number; the measured trials and feedforward tables this reads are written by
    programs, which end every row)."""
    import os
    import stat

    try:
        st = os.stat(path)
    except FileNotFoundError:
        raise TrialError(f"{path}: file not found") from None
    except OSError as exc:
        raise TrialError(f"{path}: cannot read ({exc.strerror or exc})") from None
    if not stat.S_ISREG(st.st_mode):
        raise TrialError(f"{path}: not a regular file")
    if st.st_size > MAX_CSV_BYTES:
        raise TrialError(f"{path}: {st.st_size} bytes; at most {MAX_CSV_BYTES} are read")
    try:
        text = path.read_text(encoding="utf-8")
    except UnicodeDecodeError as exc:
        raise TrialError(f"{path}: not a text file (byte {exc.start} is not UTF-8)") from None
    except OSError as exc:
        raise TrialError(f"{path}: cannot read ({exc.strerror or exc})") from None
    header, rows, lines = None, [], []
    text = text.removeprefix("\ufeff")   # a byte-order mark written by spreadsheet programs
    split = text.splitlines()
    unended = len(split) if not text.endswith(("\n", "\r")) else 0   # the last line when no line end follows it
    for ln, raw in enumerate(split, 1):
        s = raw.strip(SPACES)
        if not s or s.startswith("#"):
            continue
        if ln == unended and header is not None:
            raise TrialError(f"{path}: line {ln}: the file ends inside this row (no line end after it): a truncated "
                             "file? Every row of a measured trial or feedforward table ends with a line end")
        try:
            cells = csv_cells(s)
        except ValueError as exc:
            raise TrialError(f"{path}: line {ln}: {exc}") from None
        if header is None:
            header = cells
            seen = set()
            for c in header:
                if not c:
                    raise TrialError(f"{path}: line {ln}: an empty column name in the header")
                if c in seen:
                    raise TrialError(f"{path}: line {ln}: column '{c}' appears twice in the header")
                seen.add(c)
            continue
        if len(cells) != len(header):
            raise TrialError(f"{path}: line {ln}: {len(cells)} values; the header has {len(header)} columns")
        vals = []
        for c, name in zip(cells, header):
            try:
                vals.append(csv_number(c))
            except ValueError:
                raise TrialError(f"{path}: line {ln}: column '{name}': {c[:40]!r} is not a number (ASCII digits, "
                                 "'.', an exponent)") from None
        rows.append(vals)
        lines.append(ln)
    if header is None:
        raise TrialError(f"{path}: no header line (the first line that is not a '#' comment names the columns)")
    if not rows:
        raise TrialError(f"{path}: no data rows after the header")
    data = np.array(rows, dtype=float)
    for i, name in enumerate(header):   # NaN or inf spelled out: named with its line
        bad = np.flatnonzero(~np.isfinite(data[:, i]))
        if bad.size:
            raise TrialError(
                f"{path}: line {lines[bad[0]]}: column '{name}': value {float(data[bad[0], i])!r}; every value "
                "must be a finite number"
            )
    return header, data


def read_trial_csv(path: str | Path, learner: HasExperiment) -> MeasuredTrial:
    """A measured trial from a CSV (columns of :func:`csv_columns`): every required column, no unknown one."""
    path = Path(path)
    exp = learner.exp
    cols, data = read_csv(path)
    spec = csv_columns(exp)
    known = set(spec["required"]) | set(spec["optional"])
    joints, act = exp.ctrl.joint_names, exp.ctrl.actuated
    for c in cols:
        if c in known:
            continue
        for pre, names, what in (
            ("u_ff_", act, "an actuated joint"),
            ("ddq_", joints, "a joint"),
            ("dq_", joints, "a joint"),
            ("q_", joints, "a joint"),
            ("u_", act, "an actuated joint"),
        ):
            if c.startswith(pre):
                name = c[len(pre):]
                extra = " (a passive joint has no input)" if what == "an actuated joint" and name in joints else ""
                raise TrialError(f"{path}: column '{c}': '{name}' is not {what} of the URDF{extra} (its "
                                 f"{what.split(' ', 1)[1]}s: {', '.join(names)})")
        raise TrialError(f"{path}: column '{c}' is not a column of a measured trial (required: "
                         f"{', '.join(spec['required'])}; optional: {', '.join(spec['optional'])})"
                         f"{kind_hint(cols, 'measured trial')}")
    for c in spec["required"]:
        if c not in cols:
            raise TrialError(f"{path}: column '{c}' [{spec['units'][c]}] is missing (required: "
                             f"{', '.join(spec['required'])}){kind_hint(cols, 'measured trial')}")

    def block(names: list[str], optional: bool, label: str):
        have = [nm in cols for nm in names]
        if optional and not any(have):
            return None
        if not all(have):
            miss = names[have.index(False)]
            raise TrialError(f"{path}: column '{miss}' is missing: {label} are given for all or none of "
                             f"{', '.join(names)}")
        return data[:, [cols.index(nm) for nm in names]]

    p = exp.output.p
    y = None
    ys = [block([f"{pre}y_{i}" for i in range(p)], True, f"{pre}y columns") for pre in ("", "d", "dd")]
    if any(b is not None for b in ys):
        y = np.full((len(data), p, exp.r + 1), np.nan)
        for i, b in enumerate(ys):
            if b is not None:
                y[:, :, i] = b
    fields = {"t": "column 't'", "q": "columns q_*", "dq": "columns dq_*", "ddq": "columns ddq_*", "u": "columns u_*",
              "u_ff": "columns u_ff_*", "y": "columns y_*", "y0": "columns y_*", "y1": "columns dy_*",
              "y2": "columns ddy_*"}
    return MeasuredTrial(t=data[:, cols.index("t")], q=block([f"q_{j}" for j in joints], False, "positions"),
                         dq=block([f"dq_{j}" for j in joints], False, "velocities"),
                         ddq=block([f"ddq_{j}" for j in joints], True, "accelerations"),
                         u=block([f"u_{a}" for a in act], False, "inputs"),
                         u_ff=block([f"u_ff_{a}" for a in act], False, "feedforward inputs"),
                         y=y, source=str(path), fields=fields)


def trial_csv_text(ro, joints: Sequence[str], actuated: Sequence[str], with_y: bool = True) -> str:
    """The text of a measured-trial CSV (the columns :func:`read_trial_csv` reads) of a rollout or a
    :class:`MeasuredTrial`: t, q_*, dq_*, ddq_*, u_*, u_ff_* and, ``with_y``, the output the law saw (y plus the
    stored noise) and its derivatives y_*, dy_*, ddy_*; every number in ``repr`` (the shortest text that reads back as
    the same double), so reading it back gives the same arrays bit for bit."""
    head = ["t"] + [f"q_{j}" for j in joints] + [f"dq_{j}" for j in joints] + [f"ddq_{j}" for j in joints] + \
        [f"u_{a}" for a in actuated] + [f"u_ff_{a}" for a in actuated]
    y = None
    if with_y and getattr(ro, "y", None) is not None:
        y = np.asarray(ro.y, dtype=float)
        noise = getattr(ro, "noise", None)
        if noise is not None:
            y = y + noise
        p = y.shape[1]
        head += [f"{pre}y_{i}" for pre in ("", "d", "dd") for i in range(p)]
    dup = next((c for i, c in enumerate(head) if c in head[:i]), None)
    if dup is not None:
        raise TrialError(f"robot.urdf: joint names {', '.join(repr(j) for j in joints)}: the CSV column '{dup}' would "
                         "name two signals (u_ff_<joint> of one joint is u_<joint> of another); rename a joint in the "
                         "URDF")
    lines = [header_line(head)]
    for k in range(len(ro.t)):
        vals = [ro.t[k], *ro.q[k], *ro.dq[k], *ro.ddq[k], *ro.u[k], *ro.u_ff[k]]
        if y is not None:
            vals += [*y[k, :, 0], *y[k, :, 1], *y[k, :, 2]]
        lines.append(",".join(repr(float(v)) for v in vals))
    return "\n".join(lines) + "\n"


def write_trial_csv(path: str | Path, ro, joints: Sequence[str], actuated: Sequence[str], with_y: bool = True) -> None:
    """A rollout as a measured-trial CSV (:func:`trial_csv_text`; overwrites: ``ilcrun export`` places it without
    clobbering)."""
    Path(path).write_text(trial_csv_text(ro, joints, actuated, with_y))


@dataclass
class RunTrial:
    """One rollout of a run file as a measured trial (:func:`read_run_trial`): the trial, its index j (None: the
    evaluation rollout), the run's joint and actuated names and its disturbances [(kind, joint, value, t)]."""

    trial: MeasuredTrial
    index: int | None
    joints: list[str]
    actuated: list[str]
    disturbances: list = field(default_factory=list)
    #: said when the default (the last trial) was not taken: it diverged, the last trial that did not is used
    note: str = ""

    @property
    def label(self) -> str:
        return "the evaluation rollout" if self.index is None else f"learning trial {self.index}"


def read_trial_run(path: str | Path, trial: int | None = None) -> tuple[MeasuredTrial, int]:
    """Trial ``trial`` of a run file as a measured trial (see :meth:`MeasuredTrial.from_run`)."""
    got = read_run_trial(path, trial)
    assert got.index is not None  # a learning trial, not the evaluation
    return got.trial, got.index


def read_run_trial(path: str | Path, trial: int | None = None, evaluation: bool = False,
                   command: str = "learn") -> RunTrial:
    """Learning trial ``trial`` (default: the last that did not diverge) or, ``evaluation``, the evaluation rollout of
    a run file, as a measured trial: the stored q, q', q'', u, u_ff and the output the law saw (the true y plus the
    stored measurement noise). Every problem is one :class:`TrialError` line naming the file and what is wrong."""
    from ilcrun.results.check import DamagedFileError, check_run_file
    from ilcrun.results.readers import open_h5, read_rollout_data, root_kind, strings

    path = Path(path)
    if not path.is_file():
        raise TrialError(f"{path}: file not found" if not path.exists() else f"{path}: not a regular file")
    try:
        f = open_h5(path)
    except OSError as exc:
        raise TrialError(f"{path}: not a readable HDF5 file ({' '.join(str(exc).split())[:160]})") from None
    with f:
        kind = root_kind(f)
        if kind != "run":
            what = f"a {kind} file" if isinstance(kind, str) and kind else "not a file written by ilcrun run"
            raise TrialError(f"{path}: {what}; {command} needs the result file of one `ilcrun run` (root attr kind = "
                             "run)" + (" or a CSV of measured signals" if command == "learn" else ""))
        try:
            check_run_file(f, str(path))
        except DamagedFileError as exc:
            raise TrialError(str(exc)) from None
        its = sorted(f["iterations"].keys()) if "iterations" in f else []
        note, ok = "", []
        if evaluation:
            if trial is not None:
                raise TrialError(f"{path}: --trial {trial} and --evaluation: give one of them")
            if "evaluation" not in f:
                raise TrialError(f"{path}: no evaluation rollout in the file (the run had evaluation: false or "
                                 f"stopped before it); its learning trials are 0 .. {len(its) - 1}")
            g, where = f["evaluation"], "evaluation"
        else:
            if not its:
                raise TrialError(f"{path}: no learning trial in the file (/iterations is empty)")
            ok = [i for i, k in enumerate(its) if not bool(f["iterations"][k].attrs.get("diverged", False))]
            if trial is None:
                if not ok:
                    g0 = f["iterations"][its[0]]
                    raise TrialError(f"{path}: every learning trial diverged (trial 0 at t = "
                                     f"{float(g0.attrs.get('diverged_at', float('nan'))):.3f} s); there is no trial "
                                     f"to {command}")
                trial = ok[-1]
                if trial != len(its) - 1:
                    note = (f"the last learning trial ({len(its) - 1}) diverged; using trial {trial}, the last that "
                            "did not")
            if not 0 <= trial < len(its):
                raise TrialError(f"{path}: --trial {trial}: out of range; the file has learning trials 0 .. "
                                 f"{len(its) - 1}")
            g, where = f["iterations"][its[trial]], f"iterations/{its[trial]}"
        which = "the evaluation rollout" if evaluation else f"trial {trial}"
        if bool(g.attrs.get("diverged", False)):
            why = {"learn": "a diverged trial has no next feedforward",
                   "codegen": "a diverged trial's feedforward is no controller for the arm",
                   "export": "a diverged trial stops at the divergence, it is no whole trial"}.get(
                       command, "a diverged trial stops at the divergence")
            hint = "" if evaluation or not ok else (f" (the last learning trial that did not diverge: --trial "
                                                    f"{ok[-1]})")
            raise TrialError(f"{path}: {which} diverged at t = {float(g.attrs['diverged_at']):.3f} s "
                             f"({g.attrs.get('reason', '')}); {why}{hint}")
        need = ("q", "dq", "ddq", "u", "u_ff", "y")
        missing = [k for k in need if k not in g]
        if missing:
            raise TrialError(f"{path}: /{where}/{missing[0]}: missing (a trial of a run file holds "
                             f"{', '.join(need)}); the file is damaged")
        try:
            ro = read_rollout_data(g, None if evaluation else trial,
                                   keys=("t", "q", "dq", "ddq", "u", "u_ff", "y", "noise"))
        except KeyError as exc:  # a member the layout check does not require (a dangling t link, ...)
            raise TrialError(f"{path}: /{where}: member {exc} missing; the file is damaged") from None
        from ilcrun.results.readers import divergence_bounds, json_dataset, trial_state_problem

        problem = trial_state_problem(ro.arrays, False, *divergence_bounds(json_dataset(f, "config_resolved")))
        if problem is not None:
            raise TrialError(f"{path}: damaged result file: /{where}/{problem}")
        model = f["model"] if "model" in f else {}
        joints = strings(model["joint_names"][()]) if "joint_names" in model else []
        actuated = strings(model["actuated"][()]) if "actuated" in model else []
    arr, noise = ro.arrays, ro.noise
    y = arr["y"] if noise is None else arr["y"] + noise
    tr = MeasuredTrial(t=arr["t"], q=arr["q"], dq=arr["dq"], ddq=arr["ddq"], u=arr["u"], u_ff=arr["u_ff"], y=y,
                       source=f"{path}:/{where}")
    return RunTrial(tr, None if evaluation else trial, joints, actuated, list(ro.disturbances), note)


def check_run_reference(path: str | Path, exp, config: str | Path) -> None:
    """The run file's reference file, by its stored sha256 (``/reference/source``), is the one the config reads now:
    else one TrialError line (a reference CSV edited after the run would make every error and RMS of the trial one
    against another reference)."""
    from ilcrun.results.readers import open_h5

    src = getattr(getattr(exp, "reference", None), "source", None)
    try:
        with open_h5(path) as f:
            ds = f["reference/source"] if "reference/source" in f else None
            old = ds.attrs.get("sha256") if ds is not None else None
    except (OSError, KeyError):
        return  # read_run_trial reports an unreadable file
    if isinstance(old, bytes):
        old = old.decode("utf-8", "replace")
    new = src["sha256"] if src is not None else None
    if old is None and new is None:
        return
    if old is None:
        assert src is not None  # new is src's sha256
        raise TrialError(f"{config}: reference.path = '{src['path']}': {path} was not run with a reference file "
                         "(no /reference/source); learn from a run of this config")
    if new is None:
        raise TrialError(f"{config}: reference.kind = '{exp.cfg.reference.kind}': {path} was run with a reference file "
                         "(/reference/source); learn with the config of that run")
    if str(old) != new:
        assert src is not None
        raise TrialError(f"{config}: reference.path = '{src['path']}' has sha256 {new[:16]}..., but {path} was run "
                         f"with a reference file of sha256 {str(old)[:16]}... (/reference/source attr sha256): the "
                         "file changed after the run, so the trial's error would be measured against another "
                         "reference; restore it (the run's copy is /reference/source) or learn from a run of the new "
                         "one")


def run_config_differences(path: str | Path, exp) -> list[str]:
    """Fields of the run file's /config_resolved that differ from the experiment's (robot.urdf and output_path,
    which name files, are not compared)."""
    from ilcrun.experiment.replay import json_paths
    from ilcrun.results.readers import open_h5

    try:
        with open_h5(path) as f:
            stored = json.loads(f["config_resolved"][()])
    except Exception:  # noqa: BLE001 - checked by read_trial_run already; nothing to compare
        return []
    mine = json.loads(exp.loaded.resolved_json())
    for d in (stored, mine):
        d.get("robot", {}).pop("urdf", None)
        d.pop("output_path", None)
    return json_paths(stored, mine)
