"""Whole result files as plain data for the report: :func:`load_run` (:class:`RunData`) and :func:`load_sweep`
(:class:`SweepData`).

The report (:mod:`ilcrun.report`) reads result files only through this module, which reads them through the readers
of the file format
(:mod:`ilcrun.results.readers`: the open, the tolerant reads of members and attributes, :class:`RolloutData`), and
the layout check of :mod:`ilcrun.results.check`. It reads schemas 1-3; text (attributes, string datasets, the sweep
table's text columns) may be stored as bytes or as str and is returned as str. A member or attribute that cannot be
read counts as missing.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path

import h5py
import numpy as np

from ilcrun.errors import IlcrunError
from ilcrun.results.readers import attr as _attr
from ilcrun.results.readers import dataset as _read
from ilcrun.results.readers import json_attr, json_dataset, member, open_h5, read_rollout_data, strings
from ilcrun.results.readers import text as as_text
from ilcrun.results.rollout import RolloutData

__all__ = ["STABILITY_KEYS", "ReportError", "RolloutData", "RunData", "SweepData", "as_text", "check_file",
           "file_kind", "load_run", "load_sweep"]


class ReportError(IlcrunError):
    """The file cannot be reported on (missing, not HDF5, not an ilcrun result, bad output folder)."""


#: the arrays of a rollout the report draws (the others are not read)
REPORT_ROLLOUT_KEYS = ("t", "q", "u", "u_ff", "u_fb", "y")


def _rollout(g, index: int | None) -> RolloutData:
    return read_rollout_data(g, index, keys=REPORT_ROLLOUT_KEYS, tolerant=True)


@dataclass
class RunData:
    path: Path
    name: str
    status: str
    message: str
    attrs: dict
    joint_names: list[str]
    actuated: list[str]
    C: np.ndarray | None
    t_ref: np.ndarray | None
    y_d: np.ndarray | None  # N x p x (r + 1)
    iterations: list[RolloutData]
    evaluation: RolloutData | None
    summary_rms: np.ndarray | None
    evaluation_rms: float
    stability: dict | None  # dataset name -> value, None when /stability is absent
    config_resolved: dict
    law: dict
    urdf: str = ""  # /model/urdf: the arm's URDF text
    output: dict = field(default_factory=dict)  # /model attr output (JSON: kind, C or frame/axis/components)
    verdict: str = ""  # /diagnostics attr verdict of the convergence certificate
    K: np.ndarray | None = None  # /model/K
    #: /diagnostics attr stiffness_exceeded: one line per place ||K - K_fb|| > kappa (None: not recorded, older file)
    stiffness_exceeded: list | None = None

    def stability_exceeded_known(self) -> bool:
        """Whether the file records where the stiffness bound is exceeded (certificate version 2 on)."""
        return self.stiffness_exceeded is not None

    @property
    def finished(self) -> list[RolloutData]:
        """The learning trials that ran to the end of the horizon (not diverged)."""
        return [r for r in self.iterations if not r.diverged and np.isfinite(r.rms)]

    @property
    def last(self) -> RolloutData | None:
        return self.iterations[-1] if self.iterations else None

    def rms(self) -> tuple[np.ndarray, str]:
        """RMS per learning iteration and where it came from."""
        if self.summary_rms is not None and np.size(self.summary_rms):
            return np.asarray(self.summary_rms, float).ravel(), "/summary/rms"
        return np.array([r.rms for r in self.iterations], float), "attribute rms of /iterations/<j>"

    @property
    def y_d0(self) -> np.ndarray | None:
        if self.y_d is None:
            return None
        y = np.asarray(self.y_d, float)
        return y[:, :, 0] if y.ndim == 3 else y.reshape(len(y), -1)

    def output_expr(self, i: int) -> str:
        """``q_shoulder + q_elbow`` from row i of /model/C and the joint names (empty if unknown): the joint angles
        ``q_<joint>``, not the joints' names, are what the output sums."""
        if self.C is None or not self.joint_names:
            return ""
        C = np.atleast_2d(np.asarray(self.C, float))
        if i >= C.shape[0] or C.shape[1] != len(self.joint_names):
            return ""
        terms = []
        for c, nm in zip(C[i], self.joint_names):
            if c == 0:
                continue
            mag = "" if abs(c) == 1 else f"{abs(c):g} "
            terms.append(("- " if c < 0 else "+ ") + mag + f"q_{nm}")
        if not terms:
            return ""
        s = " ".join(terms)
        return s[2:] if s.startswith("+ ") else "-" + s[2:]

    def final_rms(self) -> float:
        """RMS of the last learning trial in the file (NaN when there is none or it diverged)."""
        rms, _ = self.rms()
        return float(rms[-1]) if rms.size else math.nan

    def trials_to_tol(self, tol: float) -> int | None:
        """Index of the first learning trial with RMS <= tol (None: never)."""
        rms, _ = self.rms()
        below = np.flatnonzero(np.isfinite(rms) & (rms <= tol))
        return int(below[0]) if below.size else None

    def stiffness_distance(self) -> float:
        """||K_open - K_closed||_2 of /stability (NaN without it)."""
        st = self.stability or {}
        d = st.get("stiffness_distance")
        if d is None:
            return math.nan
        v = np.asarray(d, float).ravel()
        return float(v[0]) if v.size else math.nan

    def kappa(self) -> tuple[float | None, str]:
        st = self.stability or {}
        if st.get("kappa") is not None and np.isfinite(np.asarray(st["kappa"], float)).all():
            return float(np.asarray(st["kappa"], float).ravel()[0]), "/stability/kappa"
        k = (self.config_resolved.get("controller") or {}).get("kappa")
        if isinstance(k, (int, float)):
            return float(k), "controller.kappa in /config_resolved"
        return None, ""


STABILITY_KEYS = ("q_eq", "u_eq", "residual", "eig_open", "eig_closed", "eig_closed_linear_counterpart", "n_unstable",
                  "stabilizable", "K_open", "K_closed", "stiffness_distance", "kappa", "stiffness_ok",
                  # optional extras written by ilcrun.analysis.stability
                  "n_unstable_closed", "stable_closed", "closed_loop_agreement", "feedback_scale")


def _open(path: Path) -> h5py.File:
    path = Path(path)
    if not path.exists():
        raise ReportError(f"{path}: file not found")
    if path.is_dir():
        raise ReportError(f"{path}: is a directory, not a result file")
    try:
        return open_h5(path)
    except OSError as exc:
        raise ReportError(f"{path}: not a readable HDF5 file ({str(exc).split(';')[0].strip()})") from None


def file_kind(f: h5py.File, path: Path) -> str:
    kind = _attr(f, "kind")
    if kind is None:
        raise ReportError(f"{path}: not an ilcrun result file (no root attribute 'kind'; expected 'run' or 'sweep')")
    kind = as_text(kind)
    if kind not in ("run", "sweep"):
        raise ReportError(f"{path}: root attribute kind = {kind!r}; ilcrun report handles 'run' and 'sweep' files")
    return kind


def check_file(path: Path) -> str:
    """The file's kind (``run`` or ``sweep``) after checking that every member is readable and laid out as ilcrun
    writes it (else one line naming the damaged member)."""
    from ilcrun.results.check import DamagedFileError, check_run_file, check_sweep_file

    with _open(path) as f:
        kind = file_kind(f, path)
        try:
            (check_run_file if kind == "run" else check_sweep_file)(f, str(path))
        except DamagedFileError as exc:
            raise ReportError(str(exc)) from None
    return kind


def load_run(path: str | Path) -> RunData:
    path = Path(path)
    with _open(path) as f:
        if file_kind(f, path) != "run":
            raise ReportError(f"{path}: a sweep file, not a run file")
        model = member(f, "model")
        iters: list[RolloutData] = []
        if "iterations" in f:
            keys = sorted(f["iterations"].keys(), key=lambda k: int(k) if k.isdigit() else 10**9)
            for k in keys:
                iters.append(_rollout(f["iterations"][k], int(k) if k.isdigit() else len(iters)))
        ev = _rollout(f["evaluation"], None) if "evaluation" in f else None
        summ = member(f, "summary")
        stab = None
        if "stability" in f and isinstance(f["stability"], h5py.Group):
            g = f["stability"]
            stab = {k: _read(g, k) for k in STABILITY_KEYS}
            stab.update({f"attr:{k}": g.attrs[k] for k in g.attrs.keys()})
        cfg = json_dataset(f, "config_resolved")
        law = json_attr(f["law"], "description", "{}", dict) if "law" in f else {}
        ref = member(f, "reference")
        diag = member(f, "diagnostics")
        output = json_attr(model, "output", "{}", dict) if model is not None else {}
        urdf = _read(model, "urdf")
        return RunData(
            path=path, name=as_text(_attr(f, "name", path.stem)), status=as_text(_attr(f, "status", "unknown")),
            message=as_text(_attr(f, "message", "")), attrs={k: f.attrs[k] for k in f.attrs.keys()},
            joint_names=strings(_read(model, "joint_names")), actuated=strings(_read(model, "actuated")),
            C=_read(model, "C"), t_ref=_read(ref, "t"), y_d=_read(ref, "y_d"), iterations=iters, evaluation=ev,
            summary_rms=_read(summ, "rms"),
            evaluation_rms=float(_attr(summ, "evaluation_rms", np.nan)) if summ is not None else np.nan,
            stability=stab, config_resolved=cfg if isinstance(cfg, dict) else {},
            law=law,
            urdf=as_text(urdf) if urdf is not None else "", output=output,
            verdict=as_text(_attr(diag, "verdict", "")) if diag is not None else "", K=_read(model, "K"),
            stiffness_exceeded=json_attr(diag, "stiffness_exceeded", "null", list)
            if diag is not None and "stiffness_exceeded" in diag.attrs else None,
        )


@dataclass
class SweepData:
    path: Path
    name: str
    attrs: dict
    axes: list[str]
    table: np.ndarray | None  # structured
    kappa: float
    kappa_source: str
    problem: str = ""  # why the table cannot be used, if it cannot
    tol: float = float("nan")  # attr tol of /table: the RMS tolerance of iterations_to_tol
    kappa_rows: np.ndarray | None = None  # each row's own kappa (ilcrun.results.SweepFile.kappa), when readable

    def column(self, key) -> np.ndarray | None:
        if self.table is None or self.table.dtype.names is None or key not in self.table.dtype.names:
            return None
        col = self.table[key]
        if col.dtype.kind in "SOU":
            return np.array([as_text(v) for v in col], dtype=object)
        return col

    def num(self, key) -> np.ndarray:
        """A numeric column as float (NaN where missing)."""
        c = self.column(key)
        n = 0 if self.table is None else len(self.table)
        if c is None:
            return np.full(n, np.nan)
        try:
            return np.asarray(c, float)
        except (TypeError, ValueError):
            return np.full(n, np.nan)

    def status(self) -> np.ndarray:
        c = self.column("status")
        n = 0 if self.table is None else len(self.table)
        return np.array(["?"] * n, dtype=object) if c is None else np.array([as_text(v) for v in c], dtype=object)

    def stable(self) -> np.ndarray:
        """True / False / None (unknown) per row."""
        c = self.column("stable")
        n = 0 if self.table is None else len(self.table)
        if c is None:
            return np.array([None] * n, dtype=object)
        return np.array([None if (isinstance(v, float) and math.isnan(v)) else bool(v) for v in c], dtype=object)

    def over_kappa(self) -> np.ndarray:
        d = self.num("stiffness_distance")
        k = self.kappa_rows if self.kappa_rows is not None and len(self.kappa_rows) == len(d) else self.kappa
        return np.isfinite(d) & (d > k)

    def iterations_to_tol(self) -> np.ndarray:
        it = self.num("iterations_to_tol")
        return np.where(np.isfinite(it) & (it >= 0), it, np.nan)

    def feasible(self) -> np.ndarray:
        st = self.stable()
        return np.array([s is not False for s in st]) & ~self.over_kappa()

    def ok(self) -> np.ndarray:
        return (self.status() == "complete") & np.isfinite(self.num("final_rms"))

    def order(self) -> np.ndarray:
        """Rows sorted best first: complete and finite, then feasible (stable, within kappa), then lowest final RMS."""
        rms = self.num("final_rms")
        key = np.lexsort((np.where(np.isfinite(rms), rms, np.inf), ~self.feasible(), ~self.ok()))
        return key

    def best(self) -> int | None:
        if self.table is None or not len(self.table):
            return None
        return int(self.order()[0])


def load_sweep(path: str | Path) -> SweepData:
    path = Path(path)
    with _open(path) as f:
        if file_kind(f, path) != "sweep":
            raise ReportError(f"{path}: a run file, not a sweep file")
        name = as_text(_attr(f, "name", path.stem))
        attrs = {k: f.attrs[k] for k in f.attrs.keys()}
        if "table" not in f or not isinstance(f["table"], h5py.Dataset):
            return SweepData(path, name, attrs, [], None, 2.0, "default", "no dataset /table in the file")
        ds = f["table"]
        table = ds[()]
        kappa_attr = _attr(ds, "kappa")
        try:
            kappa, ksrc = ((float(kappa_attr), "attribute kappa of /table") if kappa_attr is not None
                           else (2.0, "default 2.0"))
        except (TypeError, ValueError):
            kappa, ksrc = 2.0, "default 2.0"
        axes = [str(a) for a in json_attr(ds, "axes", "[]", list)]
        problem = ""
        if table.dtype.names is None:
            problem, table = "/table is not a structured (compound) dataset", None
        else:
            missing = [a for a in axes if a not in table.dtype.names]
            if missing:
                problem = f"axis column(s) {missing} listed in /table attr axes are not columns of /table"
            elif not axes:
                problem = "/table has no attribute 'axes' (JSON list of the swept config paths)"
            elif not len(table):
                problem = "/table has no rows"
        try:
            tol = float(_attr(ds, "tol", np.nan))
        except (TypeError, ValueError):
            tol = np.nan
        try:  # each point's own kappa: the one ranking of ilcrun.results (the sweep console's too)
            from ilcrun.results import SweepFile

            with SweepFile(path) as sf:
                kappa_rows = sf.kappa
        except Exception:  # noqa: BLE001 - a damaged file is reported through the table's problem
            kappa_rows = None
        return SweepData(path, name, attrs, axes, table, kappa, ksrc, problem, tol, kappa_rows)


