"""The Markdown side of a report: number formatting, tables, the header of ``index.md`` and the writer.

``index.md`` is a header table (file, status, law, ...) and then one section per figure: its caption, the figure
(embedded for PNG, linked for PDF, or why it was skipped) and the figure's numeric tables; then the skipped figures
and the notes.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from ilcrun.results.views import RunData, SweepData, as_text


@dataclass(frozen=True)
class Section:
    """One section of ``index.md``: the figure ``key`` (if any was drawn or skipped), its caption and tables."""

    key: str
    caption: str
    tables: str = ""


def fmt(v: Any) -> str:
    """A table cell: 4 significant digits, ``-`` for non-finite numbers, yes/no for booleans."""
    if isinstance(v, (bool, np.bool_)):
        return "yes" if v else "no"
    if isinstance(v, (float, np.floating)):
        if not np.isfinite(v):
            return "-"
        return f"{v:.4g}"
    return str(v)


def md_table(header: Sequence[str], rows: Sequence[Sequence[Any]]) -> str:
    out = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    for r in rows:
        out.append("| " + " | ".join(fmt(v) if not isinstance(v, str) else v.replace("|", "/") for v in r) + " |")
    return "\n".join(out)


def finite_max(a: np.ndarray | None) -> float:
    """max |a| over the finite entries (NaN when there are none)."""
    if a is None:
        return np.nan
    a = np.asarray(a, float)
    a = a[np.isfinite(a)]
    return float(np.abs(a).max()) if a.size else np.nan


def finite_rows(a: np.ndarray | None) -> np.ndarray:
    if a is None:
        return np.zeros(0, bool)
    a = np.asarray(a, float)
    return np.isfinite(a.reshape(len(a), -1)).all(axis=1)


def last_finite(a: np.ndarray | None) -> np.ndarray | None:
    """The last row of ``a`` without NaN (a diverged rollout is NaN after the divergence)."""
    if a is None:
        return None
    a = np.asarray(a, float).reshape(len(a), -1)
    ok = finite_rows(a)
    return a[np.where(ok)[0][-1]] if ok.any() else None


def run_header(run: RunData) -> str:
    a = run.attrs
    n_it, n_done = len(run.iterations), len(run.finished)
    law = run.law
    joints = ", ".join(f"{nm} ({'actuated' if nm in run.actuated else 'passive'})" for nm in run.joint_names)
    rows = [["file", f"`{run.path.name}`"], ["status", run.status + (f" ({run.message})" if run.message else "")],
            ["created (UTC)", as_text(a.get("created_utc", "-"))],
            ["ilcrun version", as_text(a.get("ilcrun_version", "-"))],
            ["joints", joints or "-"],
            ["learning trials in the file", f"{n_it} ({n_done} finished)" if n_done != n_it else str(n_it)],
            ["evaluation rollout", "yes" if run.evaluation is not None else "no"]]
    if law:
        desc = [f"{k} = {law[k]}" for k in ("epsilon", "scale_fb", "scale_ff", "feedback", "feedforward", "loop")
                if k in law]
        for k, nm in (("ups_fb", "Ups_fb"), ("ups_ff", "Ups_ff")):
            if k in law:
                desc.append(f"{nm} = {np.asarray(law[k]).ravel().tolist()}")
        rows.append(["law", ", ".join(desc)])
    if run.stability is None:
        rows.append(["stability analysis", "none (no /stability group)"])
    if run.stability_exceeded_known():
        ex = run.stiffness_exceeded or []
        rows.append(["stiffness bound ||K - K_fb|| <= kappa",
                     "**exceeded**: " + "; ".join(ex) if ex else "holds at the final equilibrium and along every path"])
    return f"# ilcrun report: {run.name}\n\n" + md_table(["", ""], rows)


def sweep_header(sw: SweepData) -> str:
    a = sw.attrs
    rows = [["file", f"`{sw.path.name}`"], ["created (UTC)", as_text(a.get("created_utc", "-"))],
            ["ilcrun version", as_text(a.get("ilcrun_version", "-"))],
            ["axes", ", ".join(f"`{x}`" for x in sw.axes) or "-"],
            ["points", str(len(sw.table)) if sw.table is not None else "-"]]
    if "status" in a:
        rows.append(["status", as_text(a["status"])])
    return f"# ilcrun report: sweep {sw.name}\n\n" + md_table(["", ""], rows)


def index_text(header: str, sections: Sequence[Section], figures: dict[str, Path], skipped: dict[str, str],
               notes: Sequence[str], fmt_: str) -> str:
    """The whole ``index.md``: figures are named relative to its folder."""
    lines = [header, ""]
    for sec in sections:
        lines += [f"## {sec.caption}", ""]
        if sec.key in figures:
            rel = figures[sec.key].name
            lines += [f"![{sec.caption}]({rel})" if fmt_ == "png" or rel.endswith(".gif") else
                      f"Figure: [{rel}]({rel})", ""]
        elif sec.key in skipped:
            lines += [f"*Skipped: {skipped[sec.key]}.*", ""]
        if sec.tables:
            lines += [sec.tables, ""]
    if skipped:
        lines += ["## Skipped figures", ""]
        lines += [f"* `{k}`: {why}" for k, why in skipped.items()]
        lines.append("")
    if notes:
        lines += ["## Notes", ""]
        lines += [f"* {n}" for n in notes]
        lines.append("")
    return "\n".join(lines)


def write_index(path: Path, text: str, place: Callable[[Path, Callable[[Path], None]], None]) -> None:
    """Write ``index.md`` through the driver's no-clobber placement ``place(path, write)``."""
    def write(tmp: Path) -> None:
        tmp.write_text(text, encoding="utf-8")

    place(path, write)
