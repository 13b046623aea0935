"""The figures of a sweep file and the table of its best points.

Only the axes with more than one value are drawn (the others are "pins": fixed values of the grid, named in the
caption): one varied axis gives line plots, two give heatmaps, more give one heatmap per pair with the other varied
axes fixed at the best point. Axis labels are the symbols of the law (Gamma_fb, eps, Ups_i, ...) with units; the
config path is in the caption. :func:`sweep_figures` returns the list of figure specs of a file.
"""

from __future__ import annotations

import re
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import matplotlib
import matplotlib.ticker
import numpy as np
from matplotlib.colorbar import Colorbar
from matplotlib.colors import LogNorm, Normalize
from matplotlib.figure import Figure
from matplotlib.lines import Line2D
from matplotlib.patches import Patch, Rectangle

from ilcrun.report.index import fmt, md_table
from ilcrun.report.style import (
    WIDTH,
    Context,
    SkipFigure,
    finish,
    log_ticks,
    new_figure,
    nice_log_ticks,
    set_title,
    tick_text,
)
from ilcrun.results.views import SweepData, as_text

# (dotted path, with an optional list index, symbol without / with the index "{i}" in mathtext, unit)
_IDX = r"(?:\.(\d+))?"
_SYMBOLS: list[tuple[str, str, str, str]] = [
    (r"controller\.feedback\.scale", r"$\Gamma_{fb}$", "", ""),
    (r"controller\.feedforward\.scale", r"$\Gamma_{ff}$", "", ""),
    (r"controller\.epsilon", r"$\varepsilon$", "", ""),
    (r"controller\.kappa", r"$\kappa$", "", "N m/rad"),
    (r"controller\.feedback\.upsilon" + _IDX, r"$\Upsilon_{fb}$", r"$\Upsilon_{{fb,{i}}}$", ""),
    (r"controller\.feedforward\.upsilon" + _IDX, r"$\Upsilon_{ff}$", r"$\Upsilon_{{ff,{i}}}$", ""),
    (r"controller\.qfilter\.cutoff", r"$f_c$", "", "Hz"),
    (r"controller\.qfilter\.order", "Q-filter order", "", ""),
    (r"controller\.gain_rule", "gain rule", "", ""),
    (r"controller\.feedback\.loop", "loop", "", ""),
    (r"horizon", r"$T$", "", "s"),
    (r"dt", r"$\Delta t$", "", "s"),
    (r"iterations", r"$J$", "", ""),
    (r"reference\.tf", r"$t_f$", "", "s"),
    (r"reference\.yf" + _IDX, r"$y_f$", r"$y_{{f,{i}}}$", "rad"),
    (r"robot\.stiffness" + _IDX, r"$K$", r"$K_{{{i}}}$", "N m/rad"),
    (r"robot\.damping" + _IDX, r"$H$", r"$H_{{{i}}}$", "N m s/rad"),
    (r"q0" + _IDX, r"$q_0$", r"$q_{{0,{i}}}$", "rad"),
    (r"u0" + _IDX, r"$u_0$", r"$u_{{0,{i}}}$", "N m"),
]
_UNITS = [  # (suffix of the dotted path, unit) for paths without a symbol
    ("stiffness", "N m/rad"), ("damping", "N m s/rad"), ("armature", "kg m$^2$"), ("horizon", "s"), ("dt", "s"),
    ("reference.tf", "s"), (".tf", "s"), ("yf", "rad"), ("y0", "rad"), ("q0", "rad"), ("u0", "N m"), ("rest", "rad"),
    ("q_max", "rad"), ("dq_max", "rad/s"), (".t", "s"), ("delta", "rad"), ("gravity", "m/s$^2$"),
]


_SHORT = {"diverged": "div.", "error": "err.", "unsafe": "uns."}  # status labels in the heat map cells
_FAILED_WORDS = {"diverged": "diverged", "error": "error", "unsafe": "left the safety envelope"}
#: smallest font a heat-map cell label is drawn in; a cell narrower than that label has none (its colour and the
#: legend say what it is)
MIN_CELL_FONT = 5.0


def _fitting_fontsize(fig: Figure, columns: int, label: str) -> float | None:
    """The font size [pt] at which ``label`` fits in one of ``columns`` heat-map cells across the axes (taken as 70 %
    of the figure's width; a character about 0.6 em wide): the default size when it fits, smaller down to
    MIN_CELL_FONT, None when not even that fits."""
    size = float(matplotlib.rcParams["font.size"])
    cell = 0.7 * fig.get_size_inches()[0] * 72.0 / max(columns, 1)
    fit = 0.9 * cell / (0.6 * max(len(label), 1))
    if fit >= size:
        return size
    return fit if fit >= MIN_CELL_FONT else None


def symbol(path: str) -> tuple[str, str]:
    r"""(symbol, unit) of a swept config path: ``controller.feedback.scale`` -> (``$\Gamma_{fb}$``, ``""``);
    paths without a symbol keep their last component."""
    for pat, sym, with_index, unit in _SYMBOLS:
        m = re.fullmatch(pat, path)
        if m:
            idx = m.group(1) if m.groups() else None
            return (with_index.format(i=idx) if idx is not None and with_index else sym), unit
    p = re.sub(r"\.\d+$", "", path)
    for suf, unit in _UNITS:
        if p == suf or p.endswith("." + suf.lstrip(".")) or p.endswith(suf):
            return path.split(".")[-1] if not path.split(".")[-1].isdigit() else ".".join(path.split(".")[-2:]), unit
    return path.split(".")[-1], ""


def axis_label(path: str) -> str:
    r"""The axis label of a swept path: its symbol and unit, ``$T$ [s]``, ``$\\Gamma_{fb}$``."""
    sym, unit = symbol(path)
    return f"{sym} [{unit}]" if unit else sym


def plain_symbol(path: str) -> str:
    """The symbol as plain text for Markdown: Gamma_fb, eps, Ups_ff,2."""
    sym, _ = symbol(path)
    rep = {r"\Gamma": "Gamma", r"\varepsilon": "eps", r"\Upsilon": "Ups", r"\kappa": "kappa", r"\Delta ": "d"}
    for k, v in rep.items():
        sym = sym.replace(k, v)
    return sym.replace("$", "").replace("{", "").replace("}", "").replace("^2", "2")


def varied_axes(sw: SweepData) -> list[str]:
    """The axes with more than one distinct value (only those are drawn)."""
    return [a for a in sw.axes if len(_axis_values(sw, a)[0]) > 1]


def pinned(sw: SweepData) -> dict[str, Any]:
    """The axes with a single value and that value."""
    out = {}
    for a in sw.axes:
        vals = _axis_values(sw, a)[0]
        if len(vals) == 1:
            out[a] = vals[0]
    return out


def _axis_values(sw: SweepData, key: str) -> tuple[list, np.ndarray, bool]:
    """Sorted unique values of an axis column, the index of each row into them, and whether numeric."""
    col = sw.column(key)
    if col is None:
        return [], np.zeros(0, int), False
    try:
        num = np.asarray(col, float)
        uniq = np.unique(num[np.isfinite(num)])
        pos = {v: i for i, v in enumerate(uniq)}
        return list(uniq), np.array([pos.get(v, -1) for v in num]), True
    except (TypeError, ValueError):
        vals = [as_text(v) for v in col]
        suniq = sorted(set(vals))
        spos = {v: i for i, v in enumerate(suniq)}
        return list(suniq), np.array([spos[v] for v in vals]), False


def _slice_rows(sw: SweepData, pair: tuple[str, ...]) -> tuple[np.ndarray, dict]:
    """Rows with the axes not in ``pair`` fixed at the best point's values."""
    assert sw.table is not None
    n = len(sw.table)
    best = sw.best()
    fixed = {}
    mask = np.ones(n, bool)
    for a in sw.axes:
        col = sw.column(a)
        if a in pair or col is None or best is None:
            continue
        v = col[best]
        fixed[a] = v
        mask &= np.array([c == v for c in col])
    return mask, fixed


def _fixed_text(fixed: dict, sw: SweepData) -> str:
    """The other varied axes at the best point, as symbols (pins are in the caption)."""
    vary = set(varied_axes(sw))
    return ", ".join(f"{symbol(k)[0]} = {fmt(v)}" for k, v in fixed.items() if k in vary)


def _log_colorbar(cb: Colorbar, lo: float, hi: float) -> None:
    """Plain numbers (0.002, 0.5) on a log colour bar from lo to hi, at least three of them."""
    ticks = nice_log_ticks(lo, hi)
    cb.set_ticks(ticks)
    cb.set_ticklabels([tick_text(t) for t in ticks])
    cb.ax.yaxis.set_minor_formatter(matplotlib.ticker.NullFormatter())


FAILED_FC, NOT_REACHED_FC = "0.35", "0.9"


def _metric(sw: SweepData, metric: str) -> tuple[np.ndarray, str, str]:
    if metric == "final_rms":
        return sw.num("final_rms"), "final RMS of $y_d - y$ [rad]", "final RMS"
    what = "trials to tolerance" + (f" (RMS {sw.tol:g} rad)" if np.isfinite(sw.tol) else "")
    return sw.iterations_to_tol(), "trials to tolerance", what


def plot_sweep_heatmap(sw: SweepData, ax_x: str, ax_y: str, metric: str = "final_rms",
                       ctx: Context | None = None) -> Figure:
    """Heatmap of ``final_rms`` (log colour) or ``iterations_to_tol`` over two axes; unstable and over-kappa
    points hatched, failed points dark grey, tolerance not reached light grey, the best point starred at its cell's
    centre. Other axes fixed at the best point."""
    ctx = ctx if ctx is not None else Context()
    if sw.problem:
        raise SkipFigure(sw.problem)
    for a in (ax_x, ax_y):
        if sw.column(a) is None:
            raise SkipFigure(f"axis {a} is not a column of /table")
    with ctx.rc():
        fig = new_figure(ctx, WIDTH, 3.1)
        _heatmap(sw, ax_x, ax_y, metric, fig, ctx)
        return finish(fig, ctx)


NO_VALUE_NOTE = {"iterations_to_tol": "no point reached tolerance",
                 "final_rms": "no point has a finite final RMS"}


def _heatmap(sw: SweepData, ax_x: str, ax_y: str, metric: str, fig: Figure, ctx: Context) -> None:
    mask, fixed = _slice_rows(sw, (ax_x, ax_y))
    xs, xi, _ = _axis_values(sw, ax_x)
    ys, yi, _ = _axis_values(sw, ax_y)
    vals, clabel, what = _metric(sw, metric)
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
    ax = fig.subplots(1, 1)
    ax.set_facecolor("white")
    ax.grid(False)
    norm: Normalize
    if metric == "final_rms":
        pos = fin[fin > 0]
        lo, hi = (float(pos.min()), float(pos.max())) if pos.size else (1e-3, 1.0)
        if hi / lo < 1.5:  # one value (or nearly): a readable range around it
            lo, hi = lo / 1.5, hi * 1.5
        norm = LogNorm(vmin=lo, vmax=hi)
        Zp = np.where(Z > 0, Z, np.nan)
    else:
        lo, hi = (float(fin.min()), float(fin.max())) if fin.size else (0.0, 1.0)
        norm = Normalize(vmin=lo - (0.5 if hi == lo else 0), vmax=hi + (0.5 if hi == lo else 0))
        Zp = Z
    mesh = ax.pcolormesh(np.arange(len(xs) + 1) - 0.5, np.arange(len(ys) + 1) - 0.5, np.ma.masked_invalid(Zp),
                         norm=norm, cmap="viridis_r", shading="flat")  # bright = good (low RMS, few trials)
    if fin.size:
        cb = fig.colorbar(mesh, ax=ax, pad=0.02)
        cb.set_label(clabel)
        if isinstance(norm, LogNorm):
            _log_colorbar(cb, lo, hi)
        else:
            cb.locator = matplotlib.ticker.MaxNLocator(integer=True)
            cb.update_ticks()
    else:  # a colour bar over no value would show a made-up range: say so in the panel instead
        note = NO_VALUE_NOTE[metric] if metric in NO_VALUE_NOTE else "no point has a value"
        ax.text(0.5, 0.98, note, transform=ax.transAxes, ha="center", va="top", zorder=5,
                bbox=dict(boxstyle="round,pad=0.3", fc="white", ec="0.5"))
        ctx.note(f"{what}: {note}, no colour bar")
    stable, over = sw.stable(), sw.over_kappa()
    annotate = len(xs) * len(ys) <= 30 and len(xs) <= 6
    box = dict(boxstyle="round,pad=0.15", fc="white", ec="none", alpha=0.8)
    leg: dict[str, Any] = {}
    best = sw.best()
    best_cell = (yi[best], xi[best]) if best is not None and mask[best] and ok[best] else None
    failed: set[str] = set()
    for (yy, xx), r in cell.items():
        st = status[r]
        v = Z[yy, xx]
        if st != "complete":
            ax.add_patch(Rectangle((xx - 0.5, yy - 0.5), 1, 1, fc=FAILED_FC, ec="none"))
            label = _SHORT.get(st, st[:5])
            fs = _fitting_fontsize(fig, len(xs), label)
            if fs is not None:  # a label wider than its cell ran into its neighbours' ("err. err.uns.")
                ax.text(xx, yy, label, ha="center", va="center", color="white", fontsize=fs)
            failed.add(st)
            continue
        if not np.isfinite(v):
            ax.add_patch(Rectangle((xx - 0.5, yy - 0.5), 1, 1, fc=NOT_REACHED_FC, ec="none"))
            leg["nr"] = Patch(fc=NOT_REACHED_FC, ec="0.6", label="n.r.: tolerance not reached")
        rgba = mesh.cmap(norm(v)) if np.isfinite(v) else (1.0, 1.0, 1.0, 1.0)
        hc = "black" if 0.299 * rgba[0] + 0.587 * rgba[1] + 0.114 * rgba[2] > 0.5 else "white"
        if stable[r] is False:
            ax.add_patch(Rectangle((xx - 0.5, yy - 0.5), 1, 1, fill=False, hatch="////", ec=hc, lw=0))
            leg["unstable"] = Patch(fc="0.8", hatch="////", ec="black", label="unstable")
        if over[r]:
            ax.add_patch(Rectangle((xx - 0.5, yy - 0.5), 1, 1, fill=False, hatch="\\\\\\\\", ec="tab:red", lw=0))
            leg["kappa"] = Patch(fc="0.8", hatch="\\\\\\\\", ec="tab:red",
                                 label=fr"$\|\Delta K\|_2 > \kappa$ = {sw.kappa:g}")
        dy = -0.22 if (yy, xx) == best_cell else 0.0  # below the star
        if not np.isfinite(v):
            fs = _fitting_fontsize(fig, len(xs), "n.r.")
            if fs is not None:
                ax.text(xx, yy + dy, "n.r.", ha="center", va="center", color="black", bbox=box, fontsize=fs)
        elif annotate:
            ax.text(xx, yy + dy, f"{v:.2g}" if metric == "final_rms" else f"{int(v)}", ha="center", va="center",
                    color="black", bbox=box)
    if failed:  # every cell label present (the legend fits a one-column figure: index.md spells them out)
        said = ", ".join(_SHORT.get(k, k[:5]) for k in sorted(failed))
        leg["fail"] = Patch(fc=FAILED_FC, ec="none", label=f"failed ({said})")
        ctx.note("failed cells: " + ", ".join(f"{_SHORT.get(k, k[:5])} {_FAILED_WORDS.get(k, k)}"
                                               for k in sorted(failed)))
    if best_cell is not None:
        ax.plot([best_cell[1]], [best_cell[0]], marker="*", ms=10, color="tab:red", mec="white", mew=0.6, ls="none",
                label="best point")
        leg["best"] = Line2D([], [], marker="*", ms=9, color="tab:red", mec="white", ls="none", label="best point")
    ax.set_xticks(np.arange(len(xs)))
    rot = len(xs) > 5
    ax.set_xticklabels([fmt(v) for v in xs], rotation=45 if rot else 0, ha="right" if rot else "center")
    ax.set_yticks(np.arange(len(ys)))
    ax.set_yticklabels([fmt(v) for v in ys])
    ax.set_xlim(-0.5, len(xs) - 0.5)
    ax.set_ylim(-0.5, len(ys) - 0.5)
    ax.set_xlabel(axis_label(ax_x))
    ax.set_ylabel(axis_label(ax_y))
    ft = _fixed_text(fixed, sw)
    set_title(ax, ctx, sw.name, what + (f" at {ft}" if ft else ""))
    if leg:
        fig.legend(handles=list(leg.values()), loc="outside lower center", ncols=2, frameon=False)


def plot_sweep_line(sw: SweepData, axis: str, metric: str = "final_rms", ctx: Context | None = None) -> Figure:
    """Line plot of ``final_rms`` (log y) or ``iterations_to_tol`` against one axis; unstable, over-kappa and
    failed points marked."""
    ctx = ctx if ctx is not None else Context()
    if sw.problem:
        raise SkipFigure(sw.problem)
    if sw.column(axis) is None:
        raise SkipFigure(f"axis {axis} is not a column of /table")
    with ctx.rc():
        fig = new_figure(ctx, WIDTH, 2.6)
        _line(sw, axis, metric, fig, ctx)
        return finish(fig, ctx)


def _line(sw: SweepData, axis: str, metric: str, fig: Figure, ctx: Context) -> None:
    mask, fixed = _slice_rows(sw, (axis,))
    xs, xi, xnum = _axis_values(sw, axis)
    x = np.array(xs, float)[xi] if xnum else xi.astype(float)
    vals, ylabel, what = _metric(sw, metric)
    ok = sw.ok() & mask & (xi >= 0)
    order = np.argsort(x[ok], kind="stable")
    ax = fig.subplots(1, 1)
    xo, vo = x[ok][order], vals[ok][order]
    ax.plot(xo, vo, "o-", color="tab:blue", label="complete")
    stable, over = sw.stable(), sw.over_kappa()
    uns = ok & np.array([s is False for s in stable])
    if uns.any():
        ax.plot(x[uns], vals[uns], "x", color="tab:red", ms=7, mew=1.4, ls="none", label="unstable")
    ok_over = ok & over
    if ok_over.any():
        ax.plot(x[ok_over], vals[ok_over], "^", mfc="none", color="tab:orange", ms=7, ls="none",
                label=fr"$\|\Delta K\|_2 > \kappa$ = {sw.kappa:g}")
    nr = ok & ~np.isfinite(vals)
    if nr.any() and metric != "final_rms":
        for k, r in enumerate(np.where(nr)[0]):
            ax.axvline(x[r], color="0.7", ls="--", lw=1.0, label="tolerance not reached" if k == 0 else None)
    if not np.isfinite(vo).any():  # nothing to draw on the y axis: say why instead of a bare 0-1 range
        note = NO_VALUE_NOTE[metric] if metric in NO_VALUE_NOTE else "no point has a value"
        ax.text(0.5, 0.5, note, transform=ax.transAxes, ha="center", va="center", zorder=5,
                bbox=dict(boxstyle="round,pad=0.3", fc="white", ec="0.5"))
        ctx.note(f"{what}: {note}")
    failed = mask & (xi >= 0) & ~sw.ok()
    for k, r in enumerate(np.where(failed)[0]):
        ax.axvline(x[r], color="0.3", ls=":", lw=1.0, label="failed (diverged, error)" if k == 0 else None)
    best = sw.best()
    if best is not None and ok[best] and np.isfinite(vals[best]):
        ax.plot([x[best]], [vals[best]], "*", ms=10, color="tab:red", mec="white", ls="none", label="best point")
    if metric == "final_rms":
        if (vo > 0).any():
            ax.set_yscale("log")
            log_ticks(ax, vo)
    elif np.isfinite(vo).any():
        ax.yaxis.set_major_locator(matplotlib.ticker.MaxNLocator(integer=True))
    else:
        ax.set_yticks([])  # no value: no scale to read
    ax.set_ylabel(ylabel)
    if xnum:  # at most five or six labels: "-0.60-0.55-0.50" touched on a column-wide axis
        ax.xaxis.set_major_locator(matplotlib.ticker.MaxNLocator(nbins=5, steps=[1, 2, 2.5, 5, 10]))
    else:
        ax.set_xticks(np.arange(len(xs)))
        ax.set_xticklabels([fmt(v) for v in xs])
        ax.set_xlim(-0.5, len(xs) - 0.5)
    ax.set_xlabel(axis_label(axis))
    ft = _fixed_text(fixed, sw)
    set_title(ax, ctx, sw.name, what + (f" at {ft}" if ft else ""))
    handles, labels = ax.get_legend_handles_labels()
    if len(handles) > 1:
        fig.legend(handles, labels, loc="outside lower center", ncols=2, frameon=False)


# ----------------------------------------------------------------------------------------------- specs


@dataclass(frozen=True)
class SweepFigure:
    """One figure of a sweep report."""

    key: str
    caption: str
    draw: Callable[[SweepData, Context], Figure]


def _safe(s: str) -> str:
    return re.sub(r"[^A-Za-z0-9_.\-]+", "_", s)


def _named(path: str) -> str:
    return f"`{path}` ({plain_symbol(path)})"


def _unusable(sw: SweepData, ctx: Context) -> Figure:
    raise SkipFigure(sw.problem or "every axis of the sweep has one value: nothing to plot against")


def _pins_text(sw: SweepData) -> str:
    pins = pinned(sw)
    return ("; fixed: " + ", ".join(f"`{k}` = {fmt(v)}" for k, v in pins.items())) if pins else ""


def _pair(metric: str, a: str, b: str) -> Callable[[SweepData, Context], Figure]:
    def draw(sw: SweepData, ctx: Context) -> Figure:
        return plot_sweep_heatmap(sw, a, b, metric, ctx)
    return draw


def _single(metric: str, a: str) -> Callable[[SweepData, Context], Figure]:
    def draw(sw: SweepData, ctx: Context) -> Figure:
        return plot_sweep_line(sw, a, metric, ctx)
    return draw


def sweep_figures(sw: SweepData) -> list[SweepFigure]:
    """The figure specs of a sweep file: over its varied axes only."""
    axes = varied_axes(sw) if not sw.problem else []
    if not axes:
        return [SweepFigure("sweep", "sweep figures", _unusable)]
    pins = _pins_text(sw)
    metrics = (("final_rms", "final RMS"), ("iterations_to_tol", "trials to tolerance"))
    out = []
    if len(axes) == 1:
        a = axes[0]
        for m, what in metrics:
            out.append(SweepFigure(f"sweep_{m}", f"{what} against {_named(a)}{pins}", _single(m, a)))
    elif len(axes) == 2:
        a, b = axes
        for m, what in metrics:
            out.append(SweepFigure(f"sweep_{m}", f"{what} over {_named(a)} x {_named(b)}{pins}", _pair(m, a, b)))
    else:
        for i, a in enumerate(axes):
            for b in axes[i + 1:]:
                tag = f"{_safe(a)}__{_safe(b)}"
                for m, what in metrics:
                    out.append(SweepFigure(f"sweep_{m}__{tag}", f"{what} over {_named(a)} x {_named(b)}, other axes "
                                           f"at the best point{pins}", _pair(m, a, b)))
    return out


def sweep_table(sw: SweepData, top: int = 15) -> str:
    """The best points, best first, as a Markdown table (every axis by its full path)."""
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
        rows.append([str(rank)] + [fmt(cols[a][r]) for a in axes]  # type: ignore[index]
                    + [rms[r], fmt(it[r]) if np.isfinite(it[r]) else "not reached",
                       "?" if st[r] is None else fmt(st[r]), dist[r], "yes" if over[r] else "no", stat[r], wall[r]])
    counts = {s: int((stat == s).sum()) for s in sorted(set(stat))}
    head = (f"{len(sw.table)} points; " + ", ".join(f"{v} {k}" for k, v in counts.items())
            + f"; kappa = {sw.kappa:g} ({sw.kappa_source})"
            + (f"; tolerance RMS {sw.tol:g} rad" if np.isfinite(sw.tol) else "")
            + ". Best first: complete and finite, then stable and within kappa, then lowest final RMS"
            + (f" (first {top} of {len(order)})" if len(order) > top else "") + ".\n\n")
    return head + md_table(["rank"] + axes + ["final RMS [rad]", "iterations to tol", "stable",
                                              "stiffness distance [N m/rad]", "> kappa", "status", "wall [s]"], rows)
