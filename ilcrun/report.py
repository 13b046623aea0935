"""Figures and a Markdown index for a result file (``ilcrun report``).

Everything is read from the HDF5 file alone (titles from the root attr ``name``, joint names
and actuated joints from ``/model``, the law from ``/law``); nothing is read from a config on
disk. Two kinds of files are handled:

* run files (root attr ``kind == "run"``): the equivalents of the paper's Fig. 1,
  (a) RMS error against iteration, (b) tracking at the last trial and in the evaluation
  rollout, (c) joint angles, (d) learned input, and, when ``/stability`` exists,
  (e) open/closed-loop eigenvalues at the final equilibrium and (f) open/closed-loop stiffness
  against the kappa bound;
* sweep files (``kind == "sweep"``): heatmaps (two axes), line plots (one axis) or one figure
  per pair of axes with the others fixed at the best point (more axes), and a sorted table of
  the best points.

A figure that cannot be drawn (missing group, every trial diverged, ...) is *skipped with a
reason*; the reasons are returned in :class:`ReportResult` and written into ``index.md``.
Every plotting function returns a :class:`matplotlib.figure.Figure` (Agg canvas, no pyplot,
no GUI) so that tests can inspect the artists, or raises :class:`SkipFigure`.

Style: 3.5 in wide figures (a paper's column), every font 8 pt, PNG at 150 dpi.
"""

from __future__ import annotations

import json
import math
import re
import textwrap
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import h5py
import matplotlib
import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.colors import LogNorm, Normalize
from matplotlib.figure import Figure
from matplotlib.patches import Patch, Rectangle

from .errors import IlcrunError

WIDTH = 3.5  # in, one column of a two-column paper
DPI = 150
FORMATS = ("png", "pdf")
STYLE = {
    "font.size": 8,
    "axes.titlesize": 8,
    "axes.labelsize": 8,
    "xtick.labelsize": 8,
    "ytick.labelsize": 8,
    "legend.fontsize": 8,
    "legend.title_fontsize": 8,
    "figure.titlesize": 8,
    "lines.linewidth": 1.1,
    "lines.markersize": 4,
    "axes.grid": True,
    "grid.linewidth": 0.4,
    "grid.alpha": 0.5,
    "legend.framealpha": 0.85,
    "legend.borderaxespad": 0.3,
    "legend.handlelength": 1.8,
    "savefig.dpi": DPI,
    "figure.dpi": DPI,
    "pdf.fonttype": 42,
    "image.cmap": "viridis",
}
INDEX = "index.md"
_OWN = re.compile(r"^fig_[A-Za-z0-9_.\-]+\.(png|pdf)$")


class ReportError(IlcrunError):
    """The file cannot be reported on (missing, not HDF5, not an ilcrun result, bad output folder)."""


class SkipFigure(Exception):
    """A figure cannot be drawn from this file; the message says why."""


@dataclass
class ReportResult:
    """What :func:`make_report` produced."""

    source: Path
    kind: str
    name: str
    out_dir: Path
    fmt: str
    index: Path
    figures: dict[str, Path] = field(default_factory=dict)  # key -> written file, in report order
    skipped: dict[str, str] = field(default_factory=dict)  # key -> reason
    notes: list[str] = field(default_factory=list)  # drawn, but with something left out or clipped
    stale: list[Path] = field(default_factory=list)  # files named like ours in out_dir from an earlier report
    objects: dict[str, Figure] = field(default_factory=dict)  # only with keep_figures=True
    found: dict[Path, tuple | None] = field(default_factory=dict, repr=False)  # our names: (dev, inode) at the start

    @property
    def files(self) -> list[Path]:
        return list(self.figures.values()) + [self.index]


# =============================================================================== reading


def _str(v) -> str:
    if isinstance(v, bytes):
        return v.decode("utf-8", "replace")
    if isinstance(v, np.ndarray) and v.shape == ():
        return _str(v[()])
    return str(v)


def _attr(obj, key, default=None):
    try:
        return obj.attrs[key] if key in obj.attrs else default
    except Exception:  # noqa: BLE001 - unreadable attribute: treat as missing
        return default


def _read(group, key):
    """Dataset ``key`` of ``group`` as an array, or None if missing/unreadable."""
    try:
        if group is None or key not in group or not isinstance(group[key], h5py.Dataset):
            return None
        return group[key][()]
    except Exception:  # noqa: BLE001
        return None


def _strings(arr) -> list[str]:
    if arr is None:
        return []
    return [_str(x) for x in np.atleast_1d(arr)]


@dataclass
class Rollout:
    label: str  # "trial j = 3" / "evaluation"
    index: int | None  # iteration index, None for the evaluation rollout
    t: np.ndarray | None
    q: np.ndarray | None
    u: np.ndarray | None
    u_ff: np.ndarray | None
    u_fb: np.ndarray | None
    y: np.ndarray | None  # N x p x (r + 1)
    rms: float
    diverged: bool
    diverged_at: float
    reason: str
    disturbances: list

    @property
    def y0(self) -> np.ndarray | None:
        if self.y is None:
            return None
        y = np.asarray(self.y, float)
        return y[:, :, 0] if y.ndim == 3 else y.reshape(len(y), -1)


def _rollout(g: h5py.Group, label: str, index: int | None) -> Rollout:
    try:
        dist = json.loads(_str(_attr(g, "disturbances", "[]")))
    except (ValueError, TypeError):
        dist = []
    da = _attr(g, "diverged_at", np.nan)
    return Rollout(label, index, *(_read(g, k) for k in ("t", "q", "u", "u_ff", "u_fb", "y")),
                   rms=float(_attr(g, "rms", np.nan)), diverged=bool(_attr(g, "diverged", False)),
                   diverged_at=float(da) if da is not None else np.nan, reason=_str(_attr(g, "reason", "")),
                   disturbances=dist if isinstance(dist, list) else [])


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
    iterations: list[Rollout]
    evaluation: Rollout | None
    summary_rms: np.ndarray | None
    evaluation_rms: float
    stability: dict | None  # dataset name -> value, None when /stability is absent
    config_resolved: dict
    law: dict

    @property
    def last(self) -> Rollout | None:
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
        """``y = shoulder + elbow`` from row i of /model/C and the joint names (empty if unknown)."""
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
            terms.append(("- " if c < 0 else "+ ") + mag + nm)
        if not terms:
            return ""
        s = " ".join(terms)
        return s[2:] if s.startswith("+ ") else "-" + s[2:]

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
                  # optional extras written by ilcrun.stability
                  "n_unstable_closed", "stable_closed", "closed_loop_agreement", "feedback_scale")


def _open(path: Path) -> h5py.File:
    path = Path(path)
    if not path.exists():
        raise ReportError(f"{path}: file not found")
    if path.is_dir():
        raise ReportError(f"{path}: is a directory, not a result file")
    try:
        return h5py.File(path, "r")
    except OSError as exc:
        raise ReportError(f"{path}: not a readable HDF5 file ({str(exc).split(';')[0].strip()})") from None


def file_kind(f: h5py.File, path: Path) -> str:
    kind = _attr(f, "kind")
    if kind is None:
        raise ReportError(f"{path}: not an ilcrun result file (no root attribute 'kind'; expected 'run' or 'sweep')")
    kind = _str(kind)
    if kind not in ("run", "sweep"):
        raise ReportError(f"{path}: root attribute kind = {kind!r}; ilcrun report handles 'run' and 'sweep' files")
    return kind


def load_run(path: str | Path) -> RunData:
    path = Path(path)
    with _open(path) as f:
        if file_kind(f, path) != "run":
            raise ReportError(f"{path}: a sweep file, not a run file")
        model = f["model"] if "model" in f else None
        iters = []
        if "iterations" in f:
            keys = sorted(f["iterations"].keys(), key=lambda k: int(k) if k.isdigit() else 10**9)
            for k in keys:
                j = int(k) if k.isdigit() else len(iters)
                iters.append(_rollout(f["iterations"][k], f"trial j = {j}", j))
        ev = _rollout(f["evaluation"], "evaluation", None) if "evaluation" in f else None
        summ = f["summary"] if "summary" in f else None
        stab = None
        if "stability" in f and isinstance(f["stability"], h5py.Group):
            g = f["stability"]
            stab = {k: _read(g, k) for k in STABILITY_KEYS}
            stab.update({f"attr:{k}": g.attrs[k] for k in g.attrs.keys()})
        try:
            cfg = json.loads(_str(f["config_resolved"][()])) if "config_resolved" in f else {}
        except (ValueError, TypeError):
            cfg = {}
        law = {}
        if "law" in f:
            try:
                law = json.loads(_str(_attr(f["law"], "description", "{}")))
            except (ValueError, TypeError):
                law = {}
        ref = f["reference"] if "reference" in f else None
        return RunData(
            path=path, name=_str(_attr(f, "name", path.stem)), status=_str(_attr(f, "status", "unknown")),
            message=_str(_attr(f, "message", "")), attrs={k: f.attrs[k] for k in f.attrs.keys()},
            joint_names=_strings(_read(model, "joint_names")), actuated=_strings(_read(model, "actuated")),
            C=_read(model, "C"), t_ref=_read(ref, "t"), y_d=_read(ref, "y_d"), iterations=iters, evaluation=ev,
            summary_rms=_read(summ, "rms"), evaluation_rms=float(_attr(summ, "evaluation_rms", np.nan)) if summ is not None else np.nan,
            stability=stab, config_resolved=cfg if isinstance(cfg, dict) else {}, law=law if isinstance(law, dict) else {},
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
    problem: str = ""
    tol: float = float("nan")  # attr tol of /table: the RMS tolerance of iterations_to_tol  # why the table cannot be used, if it cannot
    kappa_rows: np.ndarray | None = None  # each row's own kappa (ilcrun.results.SweepFile.kappa), when readable

    def column(self, key) -> np.ndarray | None:
        if self.table is None or self.table.dtype.names is None or key not in self.table.dtype.names:
            return None
        col = self.table[key]
        if col.dtype.kind in "SOU":
            return np.array([_str(v) for v in col], dtype=object)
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
        return np.array(["?"] * n, dtype=object) if c is None else np.array([_str(v) for v in c], dtype=object)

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
        name = _str(_attr(f, "name", path.stem))
        attrs = {k: f.attrs[k] for k in f.attrs.keys()}
        if "table" not in f or not isinstance(f["table"], h5py.Dataset):
            return SweepData(path, name, attrs, [], None, 2.0, "default", "no dataset /table in the file")
        ds = f["table"]
        table = ds[()]
        kappa_attr = _attr(ds, "kappa")
        try:
            kappa, ksrc = (float(kappa_attr), "attribute kappa of /table") if kappa_attr is not None else (2.0, "default 2.0")
        except (TypeError, ValueError):
            kappa, ksrc = 2.0, "default 2.0"
        try:
            axes = json.loads(_str(_attr(ds, "axes", "[]")))
            axes = [str(a) for a in axes] if isinstance(axes, list) else []
        except (ValueError, TypeError):
            axes = []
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
        try:  # each point's own kappa, as the sweep console ranks (ilcrun.results.rank_points)
            from .results import SweepFile

            with SweepFile(path) as sf:
                kappa_rows = sf.kappa
        except Exception:  # noqa: BLE001 - a damaged file is reported through the table's problem
            kappa_rows = None
        return SweepData(path, name, attrs, axes, table, kappa, ksrc, problem, tol, kappa_rows)


# =============================================================================== style helpers


def styled(fn: Callable) -> Callable:
    def wrapper(*a, **k):
        with matplotlib.rc_context(STYLE):
            return fn(*a, **k)

    wrapper.__name__, wrapper.__doc__ = fn.__name__, fn.__doc__
    return wrapper


def _figure(height: float, nrows: int = 1, ncols: int = 1, **kw) -> tuple[Figure, np.ndarray]:
    fig = Figure(figsize=(WIDTH, height), layout="constrained")
    FigureCanvasAgg(fig)
    axs = fig.subplots(nrows, ncols, squeeze=False, **kw)
    return fig, axs


def _plain(text: str) -> str:
    """A name from the file drawn as it is: a '$' would start matplotlib's math mode (and can fail to parse)."""
    return str(text).replace("$", r"\$")


def _title(name: str, what: str, width: int = 52) -> str:
    """``name: what``, wrapped to the column width; explicit newlines in ``what`` are kept."""
    name = _plain(name)
    nb = "\u00a0"  # keep "j = 3" together: textwrap does not break at no-break spaces
    first, *rest = f"{name}: {what}".replace(" = ", f"{nb}={nb}").split("\n")
    lines = textwrap.wrap(first, width) + [w for part in rest for w in textwrap.wrap(part, width)]
    return "\n".join(lines).replace(nb, " ") or what


def _legend(ax, **kw):
    handles, labels = ax.get_legend_handles_labels()
    if len(handles) > 1:
        ax.legend(**kw)


def _finite_rows(a: np.ndarray | None) -> np.ndarray:
    if a is None:
        return np.zeros(0, bool)
    a = np.asarray(a, float)
    return np.isfinite(a.reshape(len(a), -1)).all(axis=1)


def _clip_ylim(ax, arrays, ref_span: tuple[float, float] | None, factor: float = 4.0) -> bool:
    """Keep a diverging trial from flattening the plot: clip the y range to a few times the
    reference span. Returns True if clipped."""
    if ref_span is None:
        return False
    lo, hi = ref_span
    span = max(hi - lo, 1e-9)
    vals = np.concatenate([np.asarray(a, float).ravel() for a in arrays if a is not None] or [np.zeros(0)])
    vals = vals[np.isfinite(vals)]
    if not vals.size:
        return False
    lim_lo, lim_hi = lo - factor * span, hi + factor * span
    if vals.min() >= lim_lo and vals.max() <= lim_hi:
        return False
    # the reference range always stays in view
    ax.set_ylim(min(lo, max(vals.min(), lim_lo)) - 0.05 * span, max(hi, min(vals.max(), lim_hi)) + 0.05 * span)
    return True


def _disturbances(ro: Rollout) -> list[tuple[float, list, list]]:
    out = []
    for d in ro.disturbances or []:
        try:
            t, joints, deltas = d[0], d[1], d[2]
            out.append((float(t), list(np.atleast_1d(joints)), list(np.atleast_1d(deltas))))
        except (TypeError, IndexError, ValueError):
            continue
    return out


def _dist_text(run: RunData, d) -> str:
    t, joints, deltas = d
    parts = []
    for j, dv in zip(joints, deltas):
        nm = run.joint_names[int(j)] if isinstance(j, (int, np.integer)) and 0 <= int(j) < len(run.joint_names) else str(j)
        parts.append(f"{nm} {float(dv):+g} rad")
    return f"t = {t:g} s: " + ", ".join(parts)


def _mark_events(ax, run: RunData, ros: list[Rollout], notes: list | None = None) -> None:
    """Vertical lines at the disturbance instants and divergence times of these rollouts."""
    seen = set()
    first = True
    for ro in ros:
        for d in _disturbances(ro):
            if d[0] in seen:
                continue
            seen.add(d[0])
            ax.axvline(d[0], color="0.35", ls=":", lw=1.0, label="disturbance" if first else None)
            first = False
    firstd = True
    for ro in ros:
        if ro.diverged and np.isfinite(ro.diverged_at):
            ax.axvline(ro.diverged_at, color="tab:red", ls="-.", lw=0.9, label="divergence" if firstd else None)
            firstd = False


def _is_actuated(run: RunData, name: str) -> bool:
    return name in run.actuated


def _joint_label(run: RunData, i: int) -> str:
    nm = run.joint_names[i] if i < len(run.joint_names) else f"q{i + 1}"
    return f"{_plain(nm)} ({'actuated' if _is_actuated(run, nm) else 'passive'})"


# =============================================================================== run figures


@styled
def plot_rms(run: RunData) -> Figure:
    """(a) RMS of y_d - y against the iteration, log y axis; diverged trials marked."""
    rms, src = run.rms()
    if not rms.size:
        raise SkipFigure("no learning iteration in the file (no /summary/rms, no /iterations)")
    j = np.arange(rms.size)
    fin = np.isfinite(rms) & (rms > 0)
    if not fin.any():
        raise SkipFigure(f"no finite RMS value in {src} (every trial diverged)")
    fig, axs = _figure(2.4)
    ax = axs[0, 0]
    ax.plot(j, rms, "o-", color="tab:blue", label="learning trial")
    ev = run.evaluation_rms if np.isfinite(run.evaluation_rms) else (run.evaluation.rms if run.evaluation else np.nan)
    if np.isfinite(ev) and ev > 0:
        ax.plot([rms.size], [ev], "s", color="tab:orange", label="evaluation rollout")
    bad = np.where(~fin)[0]
    for k, jj in enumerate(bad):
        ax.axvline(jj, color="tab:red", ls="-.", lw=0.9, label="diverged trial" if k == 0 else None)
    ax.set_yscale("log")
    ax.set_xlabel("iteration j")
    ax.set_ylabel(r"RMS of $y_d - y$ [rad]")
    ax.set_title(_title(run.name, "(a) RMS tracking error"))
    n_ticks = rms.size + (1 if np.isfinite(ev) else 0)
    step = max(1, int(math.ceil(n_ticks / 10)))
    ticks = list(range(0, rms.size, step))
    ax.set_xticks(ticks + ([rms.size] if np.isfinite(ev) and ev > 0 else []))
    ax.set_xticklabels([str(t) for t in ticks] + (["eval"] if np.isfinite(ev) and ev > 0 else []))
    ax.grid(True, which="both", axis="y", alpha=0.3)
    _legend(ax, loc="best")
    return fig


def _tracking_rollouts(run: RunData) -> list[Rollout]:
    ros = []
    if run.last is not None and run.last.y is not None:
        ros.append(run.last)
    if run.evaluation is not None and run.evaluation.y is not None:
        ros.append(run.evaluation)
    return ros


@styled
def plot_tracking(run: RunData, notes: list | None = None) -> Figure:
    """(b) y_d and y against time at the last trial and in the evaluation rollout."""
    if run.y_d is None:
        raise SkipFigure("no /reference/y_d in the file")
    ros = _tracking_rollouts(run)
    if not ros:
        raise SkipFigure("no rollout with an output y (no /iterations/<j>/y, no /evaluation/y)")
    yd = run.y_d0
    p = yd.shape[1]
    t_ref = run.t_ref if run.t_ref is not None else np.arange(len(yd), dtype=float)
    last = run.last if (run.last is not None and run.last.y is not None) else None
    n_ax = p + (1 if last is not None else 0)
    ratios = [2.6] * p + ([1.0] if last is not None else [])
    fig, axs = _figure(3.2 if p == 1 else 1.6 + 1.3 * p, n_ax, 1, sharex=True, gridspec_kw=dict(height_ratios=ratios))
    styles = {None: dict(color="tab:orange", ls="-", lw=1.1), "last": dict(color="tab:blue", ls="-", lw=2.4, alpha=0.6)}
    for i in range(p):
        ax = axs[i, 0]
        ax.plot(t_ref, yd[:, i], color="black", ls=(0, (4, 2)), lw=0.9, label=r"$y_d$ (reference)", zorder=3)
        for ro in ros:
            y = ro.y0
            t = ro.t if ro.t is not None else t_ref
            st = styles[None] if ro.index is None else styles["last"]
            ax.plot(t, y[:, i], label=f"$y$, {ro.label}", **st)
        _mark_events(ax, run, ros)
        if _clip_ylim(ax, [r.y0[:, i] for r in ros], (float(np.nanmin(yd[:, i])), float(np.nanmax(yd[:, i])))) and notes is not None:
            notes.append("(b) y axis clipped to the reference range: a diverging rollout leaves it")
        expr = run.output_expr(i)
        lab = f"y{'' if p == 1 else f'$_{i + 1}$'}"
        ax.set_ylabel(f"{lab} = {_plain(expr)} [rad]" if expr and len(expr) <= 26 else f"{lab} [rad]")
        _legend(ax, loc="best")
    if last is not None:
        axe = axs[p, 0]
        y = last.y0
        n = min(len(y), len(yd))
        t = (last.t if last.t is not None else t_ref)[:n]
        for i in range(p):
            axe.plot(t, yd[:n, i] - y[:n, i], color="tab:blue" if p == 1 else None,
                     label=f"$y_d - y$, {last.label}" if p == 1 else f"output {i + 1}")
        axe.axhline(0, color="black", lw=0.5)
        _mark_events(axe, run, [last])
        axe.set_ylabel(r"$y_d - y$ [rad]")
        _clip_ylim(axe, [yd[:n] - y[:n]], (-_finite_max(yd[:n]) * 0.05, _finite_max(yd[:n]) * 0.05), factor=20)
        if p > 1:
            _legend(axe, loc="best", ncols=min(p, 3))
    axs[-1, 0].set_xlabel("time t [s]")
    axs[0, 0].set_title(_title(run.name, "(b) tracking" + (f", below: error at j = {last.index}" if last is not None else "")))
    return fig


@styled
def plot_joints(run: RunData, notes: list | None = None) -> Figure:
    """(c) every joint angle against time, actuated solid and passive dashed; last trial and evaluation."""
    ros = [r for r in (run.last, run.evaluation) if r is not None and r.q is not None]
    if not ros:
        raise SkipFigure("no joint angles q in the file (no /iterations/<j>/q, no /evaluation/q)")
    n = np.asarray(ros[0].q).shape[1]
    fig, axs = _figure(2.5 if len(ros) == 1 else 3.8, len(ros), 1, sharex=True)
    colors = matplotlib.rcParams["axes.prop_cycle"].by_key()["color"]
    for ax, ro in zip(axs[:, 0], ros):
        q = np.asarray(ro.q, float)
        t = ro.t if ro.t is not None else (run.t_ref if run.t_ref is not None else np.arange(len(q), dtype=float))
        for i in range(n):
            nm = run.joint_names[i] if i < len(run.joint_names) else f"q{i + 1}"
            ax.plot(t, q[:, i], color=colors[i % len(colors)], ls="-" if _is_actuated(run, nm) else "--",
                    label=_joint_label(run, i))
        _mark_events(ax, run, [ro])
        span = (float(np.nanmin(run.y_d0)), float(np.nanmax(run.y_d0))) if run.y_d is not None else None
        if _clip_ylim(ax, [q], span) and notes is not None:
            notes.append(f"(c) {ro.label}: y axis clipped, a diverging rollout leaves the plotted range")
        ax.set_ylabel("joint angle [rad]")
        ax.text(0.01, 0.97, ro.label, transform=ax.transAxes, va="top", ha="left",
                bbox=dict(boxstyle="round,pad=0.2", fc="white", ec="0.7", alpha=0.85))
        if len(t) > 1 and np.isfinite([t[0], t[-1]]).all():
            ax.set_xlim(t[0], t[-1])
        _legend(ax, loc="best")
    axs[-1, 0].set_xlabel("time t [s]")
    axs[0, 0].set_title(_title(run.name, "(c) joint angles (solid: actuated, dashed: passive)"))
    return fig


@styled
def plot_input(run: RunData, notes: list | None = None) -> Figure:
    """(d) u_j(t) for all trials (colour ramp by j), and u_ff, u_fb of the last trial."""
    its = [r for r in run.iterations if r.u is not None]
    if not its:
        raise SkipFigure("no input u in the file (no /iterations/<j>/u)")
    m = np.asarray(its[0].u).reshape(len(its[0].u), -1).shape[1]
    last = its[-1]
    fig, axs = _figure(3.6 if m == 1 else 1.2 + 1.8 * m, 2 * m, 1, sharex=True)
    norm = Normalize(vmin=its[0].index or 0, vmax=max(last.index or 0, (its[0].index or 0) + 1))
    cmap = matplotlib.colormaps["viridis"]
    act = run.actuated
    for i in range(m):
        ax, ax2 = axs[2 * i, 0], axs[2 * i + 1, 0]
        nm = f" ({_plain(act[i])})" if i < len(act) else ""
        ulab = "u" if m == 1 else f"u$_{i + 1}$"
        for r in its:
            u = np.asarray(r.u, float).reshape(len(r.u), -1)
            t = r.t if r.t is not None else np.arange(len(u), dtype=float)
            lab = f"j = {r.index}" if r is its[0] or r is last else None
            ax.plot(t, u[:, i], color=cmap(norm(r.index if r.index is not None else 0)), lw=0.9, label=lab)
        _mark_events(ax, run, its)
        ax.set_ylabel(f"$u_j$ [N m]" if m == 1 else f"{ulab}$_{{,j}}$ [N m]")
        if len(its) > 2:
            sm = matplotlib.cm.ScalarMappable(norm=norm, cmap=cmap)
            cb = fig.colorbar(sm, ax=ax, pad=0.01, fraction=0.05, aspect=12)
            cb.set_label("iteration j")
            cb.locator = matplotlib.ticker.MaxNLocator(integer=True, nbins=4)
            cb.update_ticks()
        _legend(ax, loc="best", ncols=2)
        t = last.t if last.t is not None else np.arange(len(last.u), dtype=float)
        u = np.asarray(last.u, float).reshape(len(last.u), -1)
        ax2.plot(t, u[:, i], color="black", label=f"$u$ = $u_{{ff}}$ + $u_{{fb}}$")
        if last.u_ff is not None:
            ax2.plot(t, np.asarray(last.u_ff, float).reshape(len(t), -1)[:, i], color="tab:green", ls="--", label="$u_{ff}$ (feedforward)")
        if last.u_fb is not None:
            ax2.plot(t, np.asarray(last.u_fb, float).reshape(len(t), -1)[:, i], color="tab:purple", ls="-.", label="$u_{fb}$ (feedback)")
        _mark_events(ax2, run, [last])
        ax2.set_ylabel(f"{ulab}, j = {last.index} [N m]")
        _legend(ax2, loc="best")
        for a, arrs in ((ax, [np.asarray(r.u, float) for r in its]),
                        (ax2, [u] + [x for x in (last.u_ff, last.u_fb) if x is not None])):
            vals = np.concatenate([np.asarray(x, float).ravel() for x in arrs])
            vals = vals[np.isfinite(vals)]
            if vals.size:
                med = float(np.median(np.abs(vals))) + 1e-9
                q99 = float(np.quantile(np.abs(vals), 0.98))
                if np.abs(vals).max() > 20 * max(q99, med):
                    a.set_ylim(-1.2 * q99, 1.2 * q99)
                    if notes is not None:
                        notes.append("(d) y axis clipped: a diverging rollout's input leaves the plotted range")
    t = last.t if last.t is not None else None
    if t is not None and len(t) > 1 and np.isfinite([t[0], t[-1]]).all():
        axs[-1, 0].set_xlim(t[0], t[-1])
    axs[0, 0].set_title(_title(run.name, "(d) learned input" + (f" (actuated: {', '.join(act)})" if act else "")))
    axs[-1, 0].set_xlabel("time t [s]")
    return fig


def _stab(run: RunData, key: str):
    st = run.stability or {}
    v = st.get(key)
    return None if v is None else np.asarray(v)


@styled
def plot_eigenvalues(run: RunData, notes: list | None = None) -> Figure:
    """(e) open- and closed-loop eigenvalues at the final equilibrium, with the imaginary axis."""
    if run.stability is None:
        raise SkipFigure("no /stability group in the file (written by the stability analysis)")
    sets = [("eig_open", "open loop", dict(marker="x", color="tab:red", ms=6, mew=1.3, ls="none")),
            ("eig_closed", "closed loop, law (4)", dict(marker="o", mfc="none", color="tab:blue", ms=6, mew=1.2, ls="none")),
            ("eig_closed_linear_counterpart", "closed loop, linear counterpart",
             dict(marker="+", color="tab:green", ms=7, mew=1.2, ls="none"))]
    have = [(k, lab, st) for k, lab, st in sets if _stab(run, k) is not None and np.size(_stab(run, k))]
    if not have:
        raise SkipFigure("/stability has none of eig_open, eig_closed, eig_closed_linear_counterpart")
    missing = [k for k, _, _ in sets if k not in [h[0] for h in have]]
    if missing and notes is not None:
        notes.append(f"(e) not in /stability, not drawn: {', '.join(missing)}")
    fig, axs = _figure(2.9)
    ax = axs[0, 0]
    allv = []
    for k, lab, st in have:
        ev = np.asarray(_stab(run, k)).astype(complex).ravel()
        allv.append(ev)
        ax.plot(ev.real, ev.imag, label=lab, **st)
    allv = np.concatenate(allv)
    allv = allv[np.isfinite(allv)]
    re_ = allv.real if allv.size else np.array([-1.0, 1.0])
    im_ = allv.imag if allv.size else np.array([-1.0, 1.0])
    span = max(np.abs(re_).max(), np.abs(im_).max(), 1e-3)
    nz = np.abs(re_[np.abs(re_) > 0])
    if nz.size and nz.max() / max(nz.min(), 1e-12) > 300:
        ax.set_xscale("symlog", linthresh=max(nz.min(), 1e-3))
        if notes is not None:
            notes.append("(e) symmetric-log real axis: the eigenvalues span more than 2.5 decades")
    xr = (min(re_.min(), 0.0), max(re_.max(), 0.0))
    pad = 0.12 * max(xr[1] - xr[0], 1e-3)
    ax.set_xlim(xr[0] - pad, xr[1] + pad)
    yr = max(np.abs(im_).max(), 0.15 * span)
    ax.set_ylim(-1.25 * yr, 1.25 * yr)
    ax.axvspan(0, ax.get_xlim()[1], color="tab:red", alpha=0.08, lw=0)
    ax.axvline(0, color="black", lw=1.0, label=r"stability boundary, Re $\lambda$ = 0")
    ax.axhline(0, color="0.5", lw=0.5)
    ax.set_xlabel(r"Re $\lambda$ [1/s]")
    ax.set_ylabel(r"Im $\lambda$ [1/s]")
    info = []
    nu = _stab(run, "n_unstable")
    if nu is not None:
        info.append(f"open loop {int(nu)} unstable")
    sb = _stab(run, "stabilizable")
    if sb is not None:
        info.append("stabilizable" if bool(sb) else "not stabilizable")
    sc = _stab(run, "stable_closed")
    if sc is None and _stab(run, "eig_closed") is not None and np.size(_stab(run, "eig_closed")):
        sc = np.array(bool((np.asarray(_stab(run, "eig_closed")).astype(complex).real < 0).all()))
    if sc is not None:
        info.append("; closed " + ("stable" if bool(sc) else "UNSTABLE"))
    ax.set_title(_title(run.name, "(e) eigenvalues at the equilibrium" + (("\n" + ", ".join(info).replace(", ;", ";").lstrip("; ")) if info else "")))
    ax.text(0.985, 0.03, "unstable", transform=ax.transAxes, rotation=90, ha="right", va="bottom", color="tab:red")
    ax.legend(loc="best")
    return fig


@styled
def plot_stiffness(run: RunData, notes: list | None = None) -> Figure:
    """(f) entries of the open- and closed-loop stiffness K, and ||K_open - K_closed||_2 against kappa."""
    if run.stability is None:
        raise SkipFigure("no /stability group in the file (written by the stability analysis)")
    Ko, Kc = _stab(run, "K_open"), _stab(run, "K_closed")
    dist = _stab(run, "stiffness_distance")
    if Ko is None and Kc is None and dist is None:
        raise SkipFigure("/stability has none of K_open, K_closed, stiffness_distance")
    kappa, ksrc = run.kappa()
    if kappa is None and notes is not None:
        notes.append("(f) no kappa in /stability or /config_resolved: bound not drawn")
    if dist is None and Ko is not None and Kc is not None and np.shape(Ko) == np.shape(Kc):
        dist = np.linalg.norm(np.atleast_2d(Ko).astype(float) - np.atleast_2d(Kc).astype(float), 2)
        if notes is not None:
            notes.append("(f) stiffness_distance not in /stability: computed as ||K_open - K_closed||_2")
    mats = [(K, lab, c) for K, lab, c in ((Ko, "open loop $K_{open}$", "tab:red"), (Kc, "closed loop $K_{closed}$", "tab:blue")) if K is not None]
    fig = Figure(figsize=(WIDTH, 3.0 if mats else 1.5), layout="constrained")
    FigureCanvasAgg(fig)
    if mats:
        ax, axd = fig.subplots(2, 1, gridspec_kw=dict(height_ratios=[3, 1]))
    else:
        ax, axd = None, fig.subplots(1, 1)
        if notes is not None:
            notes.append("(f) K_open and K_closed not in /stability: only the distance is drawn")
    if ax is not None:
        n = np.atleast_2d(mats[0][0]).shape[0]
        names = run.joint_names if len(run.joint_names) == n else [f"q{i + 1}" for i in range(n)]
        short = [nm[:4] for nm in names] if n > 2 else names
        if n <= 3:
            idx = [(a, b) for a in range(n) for b in range(n)]
            labels = [f"{short[a]},\n{short[b]}" for a, b in idx]
        else:
            idx = [(a, a) for a in range(n)]
            labels = [short[a] for a in range(n)]
            if notes is not None:
                notes.append("(f) n > 3: only the diagonal stiffness entries are drawn (full matrices in index.md)")
        x = np.arange(len(idx))
        w = 0.8 / len(mats)
        for k, (K, lab, c) in enumerate(mats):
            K = np.atleast_2d(np.asarray(K, float))
            ax.bar(x + (k - (len(mats) - 1) / 2) * w, [K[a, b] for a, b in idx], w, color=c, alpha=0.85, label=lab)
        ax.axhline(0, color="black", lw=0.6)
        ax.set_xticks(x)
        ax.set_xticklabels(labels)
        ax.set_ylabel("stiffness entry [N m/rad]")
        ax.grid(True, axis="y")
        ax.grid(False, axis="x")
        ax.set_title(_title(run.name, "(f) open- vs closed-loop stiffness"))
        _legend(ax, loc="best")
    else:
        axd.set_title(_title(run.name, "(f) stiffness change"))
    d = float(np.asarray(dist, float).ravel()[0]) if dist is not None else np.nan
    ok = _stab(run, "stiffness_ok")
    ok = bool(ok) if ok is not None else (d <= kappa if kappa is not None and np.isfinite(d) else None)
    if np.isfinite(d):
        axd.barh([0], [d], 0.5, color="tab:green" if ok else ("tab:red" if ok is False else "0.5"),
                 label=r"$\|K_{open} - K_{closed}\|_2$")
        rel = "" if kappa is None else (r" $\leq$ " if d <= kappa else " > ") + fr"$\kappa$ = {kappa:g}"
        verdict = "" if ok is None else (": within the bound" if ok else ": exceeds the bound")
        line = fr"$\|K_{{open}} - K_{{closed}}\|_2$ = {d:.3g}{rel}{verdict}"
        axd.set_title(line if ax is not None else _title(run.name, "(f) stiffness change") + "\n" + line)
    if kappa is not None:
        axd.axvline(kappa, color="black", ls="--", lw=1.2, label=fr"bound $\kappa$ = {kappa:g}")
    right = max([v for v in (d, kappa) if v is not None and np.isfinite(v)] or [1.0]) * 1.25
    axd.set_xlim(0, right)
    axd.set_yticks([])
    axd.set_xlabel(r"$\|K_{open} - K_{closed}\|_2$ [N m/rad]")
    axd.grid(True, axis="x")
    axd.grid(False, axis="y")
    if not np.isfinite(d) and kappa is None:
        axd.text(0.5, 0.5, "no distance, no kappa", transform=axd.transAxes, ha="center", va="center")
    return fig


RUN_FIGURES: list[tuple[str, str, Callable]] = [
    ("a_rms", "(a) RMS error against iteration", plot_rms),
    ("b_tracking", "(b) output tracking, last trial and evaluation rollout", plot_tracking),
    ("c_joints", "(c) joint angles", plot_joints),
    ("d_input", "(d) learned input", plot_input),
    ("e_eigenvalues", "(e) eigenvalues at the final equilibrium", plot_eigenvalues),
    ("f_stiffness", "(f) open- vs closed-loop stiffness", plot_stiffness),
]


# =============================================================================== sweep figures

_UNITS = [  # (suffix of the dotted path, unit)
    ("stiffness", "N m/rad"), ("damping", "N m s/rad"), ("armature", "kg m$^2$"), ("horizon", "s"), ("dt", "s"),
    ("reference.tf", "s"), (".tf", "s"), ("yf", "rad"), ("y0", "rad"), ("q0", "rad"), ("u0", "N m"), ("rest", "rad"),
    ("q_max", "rad"), ("dq_max", "rad/s"), (".t", "s"), ("delta", "rad"), ("gravity", "m/s$^2$"),
]


def axis_label(path: str) -> str:
    """A swept config path with its unit: ``horizon [s]``; dimensionless gains get ``[-]``."""
    p = re.sub(r"\.\d+$", "", path)  # list index
    for suf, unit in _UNITS:
        if p == suf or p.endswith("." + suf.lstrip(".")) or p.endswith(suf):
            return f"{path} [{unit}]"
    return f"{path} [-]"


def _axis_values(sw: SweepData, key: str) -> tuple[list, np.ndarray, bool]:
    """Sorted unique values of an axis column, the index of each row into them, and whether numeric."""
    col = sw.column(key)
    try:
        num = np.asarray(col, float)
        uniq = np.unique(num[np.isfinite(num)])
        pos = {v: i for i, v in enumerate(uniq)}
        return list(uniq), np.array([pos.get(v, -1) for v in num]), True
    except (TypeError, ValueError):
        vals = [_str(v) for v in col]
        uniq = sorted(set(vals))
        pos = {v: i for i, v in enumerate(uniq)}
        return uniq, np.array([pos[v] for v in vals]), False


def _fmt(v) -> str:
    if isinstance(v, (float, np.floating)):
        if not np.isfinite(v):
            return "-"
        return f"{v:.4g}"
    if isinstance(v, (bool, np.bool_)):
        return "yes" if v else "no"
    return str(v)


def _slice_rows(sw: SweepData, pair: tuple[str, ...]) -> tuple[np.ndarray, dict]:
    """Rows with the axes not in ``pair`` fixed at the best point's values."""
    n = len(sw.table)
    best = sw.best()
    fixed = {}
    mask = np.ones(n, bool)
    for a in sw.axes:
        if a in pair:
            continue
        col = sw.column(a)
        v = col[best]
        fixed[a] = v
        mask &= np.array([c == v for c in col])
    return mask, fixed


def _fixed_text(fixed: dict) -> str:
    return ", ".join(f"{k} = {_fmt(v)}" for k, v in fixed.items())


def _log_colorbar_labels(cb, norm) -> None:
    """Plain numbers (0.002, 0.5) on a log colour bar; minor ticks labelled when it spans less than a decade."""
    fmt = matplotlib.ticker.FuncFormatter(lambda v, _: f"{v:.3g}")
    cb.ax.yaxis.set_major_formatter(fmt)
    if norm.vmax / norm.vmin < 10:
        cb.ax.yaxis.set_minor_formatter(fmt)
    else:
        cb.ax.yaxis.set_minor_formatter(matplotlib.ticker.NullFormatter())


@styled
def plot_sweep_heatmap(sw: SweepData, ax_x: str, ax_y: str, metric: str = "final_rms") -> Figure:
    """Heatmap of ``final_rms`` (log colour) or ``iterations_to_tol`` over two axes; unstable and
    over-kappa points hatched, failed points marked, the best point starred. Other axes fixed at the best point."""
    if sw.problem:
        raise SkipFigure(sw.problem)
    mask, fixed = _slice_rows(sw, (ax_x, ax_y))
    xs, xi, xnum = _axis_values(sw, ax_x)
    ys, yi, ynum = _axis_values(sw, ax_y)
    vals = sw.num("final_rms") if metric == "final_rms" else sw.iterations_to_tol()
    status = sw.status()
    ok = sw.ok()
    Z = np.full((len(ys), len(xs)), np.nan)
    cell = {}
    for r in np.where(mask)[0]:
        if xi[r] < 0 or yi[r] < 0:
            continue
        cell[(yi[r], xi[r])] = r
        if ok[r] and np.isfinite(vals[r]):
            Z[yi[r], xi[r]] = vals[r]
    fin = Z[np.isfinite(Z)]
    h = 2.9 if len(ys) <= 8 else 3.3
    fig, axs = _figure(h)
    ax = axs[0, 0]
    ax.set_facecolor("0.85")
    ax.grid(False)
    if metric == "final_rms":
        pos = fin[fin > 0]
        norm = LogNorm(vmin=pos.min(), vmax=max(pos.max(), pos.min() * 1.0001)) if pos.size else LogNorm(1e-3, 1)
        Zp = np.where(Z > 0, Z, np.nan)
        clabel = "final RMS of $y_d - y$ [rad]"
        what = "final RMS"
    else:
        norm = Normalize(vmin=fin.min() if fin.size else 0, vmax=fin.max() if fin.size and fin.max() > fin.min() else (fin.min() + 1 if fin.size else 1))
        Zp = Z
        clabel = "iterations to tolerance"
        what = "iterations to tolerance" + (f" (RMS {sw.tol:g} rad)" if np.isfinite(sw.tol) else "")
    mesh = ax.pcolormesh(np.arange(len(xs) + 1) - 0.5, np.arange(len(ys) + 1) - 0.5, np.ma.masked_invalid(Zp), norm=norm,
                         cmap="viridis_r", shading="flat")  # bright = good (low RMS, few iterations)
    cb = fig.colorbar(mesh, ax=ax, pad=0.02)
    cb.set_label(clabel)
    if metric == "final_rms":
        _log_colorbar_labels(cb, norm)
    else:
        cb.locator = matplotlib.ticker.MaxNLocator(integer=True)
        cb.update_ticks()
    stable = sw.stable()
    over = sw.over_kappa()
    annotate = len(xs) * len(ys) <= 30 and len(xs) <= 6
    box = dict(boxstyle="round,pad=0.15", fc="white", ec="none", alpha=0.8)
    leg = {}
    for (yy, xx), r in cell.items():
        st = status[r]
        v = Z[yy, xx]
        if st != "complete":
            ax.text(xx, yy, {"diverged": "div.", "error": "err."}.get(st, st[:5]), ha="center", va="center", color="black")
            leg["fail"] = Patch(fc="0.85", ec="0.5", label="grey: failed / not run")
            continue
        if np.isfinite(v):
            rgba = mesh.cmap(norm(v))
            hc = "black" if 0.299 * rgba[0] + 0.587 * rgba[1] + 0.114 * rgba[2] > 0.5 else "white"
        else:
            hc = "black"
        if stable[r] is False:
            ax.add_patch(Rectangle((xx - 0.5, yy - 0.5), 1, 1, fill=False, hatch="////", ec=hc, lw=0))
            leg["unstable"] = Patch(fc="0.7", hatch="////", ec="black", label="unstable")
        if over[r]:
            ax.add_patch(Rectangle((xx - 0.5, yy - 0.5), 1, 1, fill=False, hatch="\\\\\\\\", ec="tab:red", lw=0))
            leg["kappa"] = Patch(fc="0.7", hatch="\\\\\\\\", ec="tab:red", label=fr"$\|\Delta K\|_2 > \kappa$ = {sw.kappa:g}")
        if not np.isfinite(v):
            ax.text(xx, yy, "n.r.", ha="center", va="center", color="black", bbox=box)
            leg["nr"] = Patch(fc="0.85", ec="0.5", label="n.r.: tol. not reached")
        elif annotate:
            ax.text(xx, yy, f"{v:.2g}" if metric == "final_rms" else f"{int(v)}", ha="center", va="center", color="black", bbox=box)
    best = sw.best()
    if best is not None and mask[best] and ok[best]:
        ax.plot([xi[best] - 0.32], [yi[best] + 0.28], marker="*", ms=9, color="tab:red", mec="white", mew=0.6, ls="none", label="best point")
        leg["best"] = ax.lines[-1]
    ax.set_xticks(np.arange(len(xs)))
    ax.set_xticklabels([_fmt(v) for v in xs], rotation=45 if len(xs) > 5 else 0, ha="right" if len(xs) > 5 else "center")
    ax.set_yticks(np.arange(len(ys)))
    ax.set_yticklabels([_fmt(v) for v in ys])
    ax.set_xlim(-0.5, len(xs) - 0.5)
    ax.set_ylim(-0.5, len(ys) - 0.5)
    ax.set_xlabel(axis_label(ax_x))
    ax.set_ylabel(axis_label(ax_y))
    title = what + (f"\n({_fixed_text(fixed)})" if fixed else "")
    ax.set_title(_title(sw.name, title))
    if leg:
        fig.legend(handles=list(leg.values()), loc="outside lower center", ncols=2, frameon=False)
    return fig


@styled
def plot_sweep_line(sw: SweepData, axis: str, metric: str = "final_rms") -> Figure:
    """Line plot of ``final_rms`` (log y) or ``iterations_to_tol`` against one axis; unstable,
    over-kappa and failed points marked."""
    if sw.problem:
        raise SkipFigure(sw.problem)
    mask, fixed = _slice_rows(sw, (axis,))
    xs, xi, xnum = _axis_values(sw, axis)
    x = np.array(xs, float)[xi] if xnum else xi.astype(float)
    vals = sw.num("final_rms") if metric == "final_rms" else sw.iterations_to_tol()
    ok = sw.ok() & mask & (xi >= 0)
    order = np.argsort(x[ok], kind="stable")
    fig, axs = _figure(2.5)
    ax = axs[0, 0]
    xo, vo = x[ok][order], vals[ok][order]
    ax.plot(xo, vo, "o-", color="tab:blue", label="complete")
    stable, over, status = sw.stable(), sw.over_kappa(), sw.status()
    uns = ok & np.array([s is False for s in stable])
    if uns.any():
        ax.plot(x[uns], vals[uns], "x", color="tab:red", ms=7, mew=1.4, ls="none", label="unstable")
    ok_over = ok & over
    if ok_over.any():
        ax.plot(x[ok_over], vals[ok_over], "^", mfc="none", color="tab:orange", ms=7, ls="none",
                label=fr"$\|\Delta K\|_2 > \kappa$ = {sw.kappa:g}")
    failed = mask & (xi >= 0) & ~sw.ok()
    for k, r in enumerate(np.where(failed)[0]):
        ax.axvline(x[r], color="0.4", ls=":", lw=1.0, label="diverged / error" if k == 0 else None)
    best = sw.best()
    if best is not None and ok[best]:
        ax.plot([x[best]], [vals[best]], "*", ms=10, color="tab:red", mec="white", ls="none", label="best point")
    if metric == "final_rms":
        if (vo > 0).any():
            ax.set_yscale("log")
        ax.set_ylabel("final RMS of $y_d - y$ [rad]")
        what = "final RMS"
    else:
        ax.set_ylabel("iterations to tolerance")
        what = "iterations to tolerance" + (f" (RMS {sw.tol:g} rad)" if np.isfinite(sw.tol) else "")
        ax.yaxis.set_major_locator(matplotlib.ticker.MaxNLocator(integer=True))
    if not xnum:
        ax.set_xticks(np.arange(len(xs)))
        ax.set_xticklabels([_fmt(v) for v in xs])
        ax.set_xlim(-0.5, len(xs) - 0.5)
    ax.set_xlabel(axis_label(axis))
    ax.set_title(_title(sw.name, what + (f"\n({_fixed_text(fixed)})" if fixed else "")))
    handles, labels = ax.get_legend_handles_labels()
    if len(handles) > 1:
        fig.legend(handles, labels, loc="outside lower center", ncols=2, frameon=False)
    return fig


def _safe(s: str) -> str:
    return re.sub(r"[^A-Za-z0-9_.\-]+", "_", s)


def sweep_figures(sw: SweepData) -> list[tuple[str, str, Callable]]:
    """(key, caption, draw) for the figures of a sweep file."""
    if sw.problem or not sw.axes:
        return [("sweep", "sweep figures", lambda: (_ for _ in ()).throw(SkipFigure(sw.problem or "no axes")))]
    out = []
    if len(sw.axes) == 1:
        a = sw.axes[0]
        out.append(("sweep_final_rms", f"final RMS against {a}", lambda: plot_sweep_line(sw, a, "final_rms")))
        out.append(("sweep_iterations_to_tol", f"iterations to tolerance against {a}", lambda: plot_sweep_line(sw, a, "iterations_to_tol")))
    elif len(sw.axes) == 2:
        a, b = sw.axes
        out.append(("sweep_final_rms", f"final RMS over {a} x {b}", lambda: plot_sweep_heatmap(sw, a, b, "final_rms")))
        out.append(("sweep_iterations_to_tol", f"iterations to tolerance over {a} x {b}", lambda: plot_sweep_heatmap(sw, a, b, "iterations_to_tol")))
    else:
        for i, a in enumerate(sw.axes):
            for b in sw.axes[i + 1:]:
                tag = f"{_safe(a)}__{_safe(b)}"
                out.append((f"sweep_final_rms__{tag}", f"final RMS over {a} x {b}, other axes at the best point",
                            (lambda a=a, b=b: plot_sweep_heatmap(sw, a, b, "final_rms"))))
                out.append((f"sweep_iterations_to_tol__{tag}", f"iterations to tolerance over {a} x {b}, other axes at the best point",
                            (lambda a=a, b=b: plot_sweep_heatmap(sw, a, b, "iterations_to_tol"))))
    return out


# =============================================================================== index.md


def _md_table(header: list[str], rows: list[list]) -> str:
    out = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    for r in rows:
        out.append("| " + " | ".join(_fmt(v) if not isinstance(v, str) else v for v in r) + " |")
    return "\n".join(out)


def _finite_max(a) -> float:
    if a is None:
        return np.nan
    a = np.asarray(a, float)
    a = a[np.isfinite(a)]
    return float(np.abs(a).max()) if a.size else np.nan


def _last_finite(a) -> np.ndarray | None:
    if a is None:
        return None
    a = np.asarray(a, float).reshape(len(a), -1)
    ok = _finite_rows(a)
    return a[np.where(ok)[0][-1]] if ok.any() else None


def _run_tables(run: RunData, key: str) -> str:
    if key == "a_rms":
        rms, src = run.rms()
        rows = []
        for j, v in enumerate(rms):
            ro = run.iterations[j] if j < len(run.iterations) else None
            st = (f"diverged at t = {ro.diverged_at:.4g} s" if ro.diverged else "ok") if ro is not None else ""
            rows.append([str(j), v, st])
        ev = run.evaluation
        if ev is not None:
            rows.append(["eval", ev.rms, f"diverged at t = {ev.diverged_at:.4g} s" if ev.diverged else "ok"])
        return f"Source: `{src}`.\n\n" + _md_table(["iteration j", "RMS y_d - y [rad]", "status"], rows)
    if key == "b_tracking":
        yd = run.y_d0
        rows = []
        p = yd.shape[1]
        for ro in _tracking_rollouts(run):
            y = ro.y0
            n = min(len(y), len(yd))
            for i in range(p):
                e = yd[:n, i] - y[:n, i]
                fin = np.isfinite(e)
                yT = _last_finite(y[:n, i:i + 1])
                rows.append([ro.label, f"y{i + 1}" if p > 1 else "y", float(yd[-1, i]), float(yT[0]) if yT is not None else np.nan,
                             float(np.sqrt(np.mean(e[fin] ** 2))) if fin.all() else np.nan,
                             _finite_max(e), "diverged" if ro.diverged else "ok"])
        txt = ""
        exprs = [run.output_expr(i) for i in range(p)]
        if any(exprs):
            txt = "Output: " + "; ".join(f"y{i + 1 if p > 1 else ''} = {e}" for i, e in enumerate(exprs) if e) + ". "
        dists = [_dist_text(run, d) for ro in _tracking_rollouts(run) for d in _disturbances(ro)]
        if dists:
            txt += "Disturbances (dotted lines): " + "; ".join(sorted(set(dists))) + ". "
        return txt + "\n\n" + _md_table(["rollout", "output", "y_d(T) [rad]", "y(T) [rad] (last finite)", "RMS y_d - y [rad]",
                                         "max abs(y_d - y) [rad]", "status"], rows)
    if key == "c_joints":
        rows = []
        for ro in (run.last, run.evaluation):
            if ro is None or ro.q is None:
                continue
            q = np.asarray(ro.q, float)
            qT = _last_finite(q)
            for i in range(q.shape[1]):
                rows.append([ro.label, _joint_label(run, i), float(qT[i]) if qT is not None else np.nan, _finite_max(q[:, i])])
        return _md_table(["rollout", "joint", "q(T) [rad] (last finite)", "max abs(q) [rad]"], rows)
    if key == "d_input":
        rows = []
        for r in run.iterations:
            if r.u is None:
                continue
            uT = _last_finite(r.u)
            rows.append([str(r.index), _finite_max(r.u), _finite_max(r.u_ff), _finite_max(r.u_fb),
                         ", ".join(f"{v:.4g}" for v in uT) if uT is not None else "-"])
        return _md_table(["iteration j", "max abs(u) [N m]", "max abs(u_ff) [N m]", "max abs(u_fb) [N m]", "u(T) [N m]"], rows)
    if key == "e_eigenvalues":
        st = run.stability
        lines = []
        for k in ("q_eq", "u_eq", "residual", "n_unstable", "stabilizable", "n_unstable_closed", "stable_closed",
                  "closed_loop_agreement"):
            v = st.get(k)
            if v is not None:
                lines.append([k, ", ".join(_fmt(x) for x in np.atleast_1d(v))])
        for k in ("guess_source", "notes"):
            v = st.get(f"attr:{k}")
            if v is not None:
                v = _str(v)
                try:
                    v = "; ".join(json.loads(v)) if k == "notes" else v
                except (ValueError, TypeError):
                    pass
                if v:
                    lines.append([k, v.replace("|", "/")])
        tab = _md_table(["quantity", "value"], lines) if lines else ""
        eig_rows = []
        cols = [k for k in ("eig_open", "eig_closed", "eig_closed_linear_counterpart") if st.get(k) is not None]
        if cols:
            evs = [np.sort_complex(np.asarray(st[k]).astype(complex).ravel()) for k in cols]
            for i in range(max(len(e) for e in evs)):
                eig_rows.append([str(i + 1)] + [(f"{e[i].real:.4g} {'+' if e[i].imag >= 0 else '-'} {abs(e[i].imag):.4g}i" if i < len(e) else "")
                                                 for e in evs])
            tab += "\n\nEigenvalues [1/s] (sorted by real part):\n\n" + _md_table(["#"] + cols, eig_rows)
        return tab
    if key == "f_stiffness":
        st = run.stability
        out = []
        for k in ("K_open", "K_closed"):
            K = st.get(k)
            if K is None:
                continue
            K = np.atleast_2d(np.asarray(K, float))
            names = run.joint_names if len(run.joint_names) == K.shape[1] else [f"q{i + 1}" for i in range(K.shape[1])]
            out.append(f"`{k}` [N m/rad]:\n\n" + _md_table([""] + names, [[names[i] if i < len(names) else str(i)] + list(K[i]) for i in range(K.shape[0])]))
        kappa, ksrc = run.kappa()
        rows = [["stiffness_distance [N m/rad]", _fmt(np.asarray(st["stiffness_distance"], float).ravel()[0]) if st.get("stiffness_distance") is not None else "-"],
                ["kappa", f"{kappa:g} ({ksrc})" if kappa is not None else "-"],
                ["stiffness_ok", _fmt(bool(st["stiffness_ok"])) if st.get("stiffness_ok") is not None else "-"]]
        out.append(_md_table(["quantity", "value"], rows))
        return "\n\n".join(out)
    return ""


def _sweep_tables(sw: SweepData, top: int = 15) -> str:
    if sw.table is None:
        return ""
    order = sw.order()
    rms, it, dist, wall = sw.num("final_rms"), sw.iterations_to_tol(), sw.num("stiffness_distance"), sw.num("wall_s")
    st, stat = sw.stable(), sw.status()
    over = sw.over_kappa()
    axes = [a for a in sw.axes if sw.column(a) is not None]
    cols = {a: sw.column(a) for a in axes}
    rows = []
    for rank, r in enumerate(order[:top], 1):
        rows.append([str(rank)] + [_fmt(cols[a][r]) for a in axes] +
                    [rms[r], _fmt(it[r]) if np.isfinite(it[r]) else "not reached", "?" if st[r] is None else _fmt(st[r]),
                     dist[r], "yes" if over[r] else "no", stat[r], wall[r]])
    counts = {s: int((stat == s).sum()) for s in sorted(set(stat))}
    head = (f"{len(sw.table)} points; " + ", ".join(f"{v} {k}" for k, v in counts.items()) +
            f"; kappa = {sw.kappa:g} ({sw.kappa_source})" + (f"; tolerance RMS {sw.tol:g} rad" if np.isfinite(sw.tol) else "") + ". Best first: complete and finite, then stable and within kappa, then lowest final RMS"
            + (f" (first {top} of {len(order)})" if len(order) > top else "") + ".\n\n")
    return head + _md_table(["rank"] + axes + ["final RMS [rad]", "iterations to tol", "stable", "stiffness distance [N m/rad]",
                                                 "> kappa", "status", "wall [s]"], rows)


def _write_index(res: ReportResult, header: str, sections: list[tuple[str, str, str]]) -> None:
    """sections: (key, caption, tables markdown)."""
    lines = [header, ""]
    for key, caption, tables in sections:
        lines.append(f"## {caption}")
        lines.append("")
        if key in res.figures:
            rel = res.figures[key].name
            if res.fmt == "png":
                lines.append(f"![{caption}]({rel})")
            else:
                lines.append(f"Figure: [{rel}]({rel})")
            lines.append("")
        elif key in res.skipped:
            lines.append(f"*Skipped: {res.skipped[key]}.*")
            lines.append("")
        if tables:
            lines.append(tables)
            lines.append("")
    if res.skipped:
        lines.append("## Skipped figures")
        lines.append("")
        for k, why in res.skipped.items():
            lines.append(f"* `{k}`: {why}")
        lines.append("")
    if res.notes:
        lines.append("## Notes")
        lines.append("")
        lines.extend(f"* {n}" for n in res.notes)
        lines.append("")
    _place_file(res.index, res.found.get(res.index), lambda tmp: tmp.write_text("\n".join(lines), encoding="utf-8"))


# =============================================================================== driver


def default_out_dir(path: str | Path) -> Path:
    return Path("results") / Path(path).stem


def _prepare_out(out_dir: Path) -> None:
    if out_dir.exists() and not out_dir.is_dir():
        raise ReportError(f"{out_dir}: exists and is not a directory")
    try:
        out_dir.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise ReportError(f"{out_dir}: cannot create the output folder ({exc.strerror or exc})") from None


def _check_targets(targets: list[Path]) -> dict[Path, tuple | None]:
    """Every name the report will write must be a regular file or free (never a symlink, FIFO, device or folder);
    returns what each name is now, so that a file that appears or is replaced meanwhile is not overwritten."""
    from . import journal
    from .errors import OutputExistsError

    found = {}
    for t in targets:
        try:
            journal.check_replaceable(t, what="report file")
        except OutputExistsError as exc:
            raise ReportError(f"{exc}".replace("--force replaces only regular files", "report writes only regular files "
                                               "in its output folder")) from None
        found[t] = journal.identity(t)
    return found


def _place_file(path: Path, found: tuple | None, write: Callable[[Path], None]) -> None:
    """Write ``path`` under a temporary name and put it in place: over the file that was there when the report
    started, or where nothing is; never over anything that appeared meanwhile."""
    import os

    from . import journal

    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    try:
        write(tmp)
        placed = journal.place(tmp, path, own=found)
    except OSError as exc:
        tmp.unlink(missing_ok=True)
        raise ReportError(f"{path}: cannot write ({exc.strerror or exc})") from None
    if not placed:
        raise ReportError(journal.refused_message(path, tmp, "report file").replace(" (rename it yourself, or use "
                                                                                     "--force)", ""))


def _save(fig: Figure, path: Path, found: tuple | None = None) -> None:
    with matplotlib.rc_context(STYLE):
        _place_file(path, found, lambda tmp: fig.savefig(tmp, dpi=DPI, format=path.suffix[1:]))


def make_report(path: str | Path, out_dir: str | Path | None = None, fmt: str = "png", keep_figures: bool = False) -> ReportResult:
    """Write the figures and ``index.md`` for the result file ``path`` into ``out_dir``
    (default ``results/<stem>/``). Only files named ``fig_*.<fmt>`` and ``index.md`` are
    written; nothing is deleted."""
    path = Path(path)
    if fmt not in FORMATS:
        raise ReportError(f"--format {fmt!r}: must be one of {', '.join(FORMATS)}")
    from .h5check import DamagedFileError, check_run_file, check_sweep_file

    with _open(path) as f:
        kind = file_kind(f, path)
        try:  # every member readable and laid out as ilcrun writes it: else one line naming the damaged member
            (check_run_file if kind == "run" else check_sweep_file)(f, str(path))
        except DamagedFileError as exc:
            raise ReportError(str(exc)) from None
    out = Path(out_dir) if out_dir is not None else default_out_dir(path)
    if kind == "run":
        data = load_run(path)
        specs = [(k, cap, (lambda fn=fn: fn(data) if fn is plot_rms else fn(data, notes))) for k, cap, fn in RUN_FIGURES]
        name = data.name
    else:
        data = load_sweep(path)
        specs = sweep_figures(data)
        name = data.name
    _prepare_out(out)
    res = ReportResult(source=path, kind=kind, name=name, out_dir=out, fmt=fmt, index=out / INDEX)
    res.found = _check_targets([out / f"fig_{key}.{fmt}" for key, _, _ in specs] + [res.index])
    notes = res.notes
    sections = []
    for key, caption, draw in specs:
        try:
            fig = draw()
        except SkipFigure as exc:
            res.skipped[key] = str(exc)
        else:
            target = out / f"fig_{key}.{fmt}"
            _save(fig, target, res.found.get(target))
            res.figures[key] = target
            if keep_figures:
                res.objects[key] = fig
        tables = ""
        if kind == "run" and (key in res.figures):
            tables = _run_tables(data, key)
        sections.append((key, caption, tables))
    if kind == "run":
        header = _run_header(data)
    else:
        header = _sweep_header(data)
        sections.append(("best", "Best points", _sweep_tables(data)))
    res.notes[:] = list(dict.fromkeys(res.notes))  # each note once
    produced = {p.name for p in res.figures.values()}
    res.stale = sorted(p for p in out.iterdir() if _OWN.match(p.name) and p.name not in produced)
    if res.stale:
        res.notes.append("left from an earlier report in this folder (not part of this one): " + ", ".join(p.name for p in res.stale))
    _write_index(res, header, sections)
    return res


def _run_header(run: RunData) -> str:
    a = run.attrs
    n_it = len(run.iterations)
    law = run.law
    rows = [["file", f"`{run.path.name}`"], ["status", run.status + (f" ({run.message})" if run.message else "")],
            ["created (UTC)", _str(a.get("created_utc", "-"))], ["ilcrun version", _str(a.get("ilcrun_version", "-"))],
            ["joints", ", ".join(f"{nm} ({'actuated' if nm in run.actuated else 'passive'})" for nm in run.joint_names) or "-"],
            ["learning trials in the file", str(n_it)], ["evaluation rollout", "yes" if run.evaluation is not None else "no"]]
    if law:
        desc = []
        for k in ("epsilon", "scale_fb", "scale_ff", "feedback", "feedforward", "loop"):
            if k in law:
                desc.append(f"{k} = {law[k]}")
        if "ups_fb" in law:
            desc.append(f"Ups_fb = {np.asarray(law['ups_fb']).ravel().tolist()}")
        if "ups_ff" in law:
            desc.append(f"Ups_ff = {np.asarray(law['ups_ff']).ravel().tolist()}")
        rows.append(["law", ", ".join(desc)])
    if run.stability is None:
        rows.append(["stability analysis", "none (no /stability group)"])
    return f"# ilcrun report: {run.name}\n\n" + _md_table(["", ""], rows)


def _sweep_header(sw: SweepData) -> str:
    a = sw.attrs
    rows = [["file", f"`{sw.path.name}`"], ["created (UTC)", _str(a.get("created_utc", "-"))],
            ["ilcrun version", _str(a.get("ilcrun_version", "-"))], ["axes", ", ".join(f"`{x}`" for x in sw.axes) or "-"],
            ["points", str(len(sw.table)) if sw.table is not None else "-"]]
    if "status" in a:
        rows.append(["status", _str(a["status"])])
    return f"# ilcrun report: sweep {sw.name}\n\n" + _md_table(["", ""], rows)
