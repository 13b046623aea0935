"""Figure style of the report: sizes, fonts, titles, and legends placed where no data is.

Two styles: ``default`` (3.5 in wide, 8 pt text, a title naming the experiment above each figure) and ``paper``
(no titles, serif text and math in STIX at the sizes of a two-column paper). ``size`` overrides the size of every
single figure. Every figure is drawn through a :class:`Context`, which carries the style and collects the notes
(what a figure left out or clipped) and the legends to place: :func:`legend` only records a request, and
:func:`finish` places each legend, after the layout is known, at the first location where it covers no data point
(inside the axes, then with head room added above the data, then outside the axes on the right).
"""

from __future__ import annotations

import math
import textwrap
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from typing import Any, cast

import matplotlib
import matplotlib.ticker
import numpy as np
from matplotlib.axes import Axes
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure, FigureBase
from matplotlib.transforms import Bbox

WIDTH = 3.5  # in, one column of a two-column paper
WIDE = 7.16  # in, both columns (IEEE)
DPI = 150
FORMATS = ("png", "pdf")
STYLES = ("default", "paper")

BASE_RC: dict[str, Any] = {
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
PAPER_RC: dict[str, Any] = {
    "font.family": "serif",
    "font.serif": ["STIXGeneral", "DejaVu Serif"],
    "mathtext.fontset": "stix",
    "lines.linewidth": 1.0,
    "axes.linewidth": 0.6,
    "xtick.major.width": 0.6,
    "ytick.major.width": 0.6,
    "grid.linewidth": 0.3,
    "legend.framealpha": 0.9,
    "legend.handlelength": 1.6,
}
STYLE = BASE_RC  # the default style's rc parameters


class SkipFigure(Exception):
    """A figure cannot be drawn from this file; the message says why."""


@dataclass(frozen=True)
class Style:
    """``name`` is ``default`` or ``paper``; ``size`` (width, height) in inches overrides every single figure's."""

    name: str = "default"
    size: tuple[float, float] | None = None

    @property
    def titles(self) -> bool:
        return self.name != "paper"

    @property
    def rc(self) -> dict[str, Any]:
        return {**BASE_RC, **(PAPER_RC if self.name == "paper" else {})}


@dataclass
class Context:
    """What a drawing function needs besides the data: the style, the notes it adds, the legends to place."""

    style: Style = field(default_factory=Style)
    notes: list[str] = field(default_factory=list)
    legends: list[tuple[Axes, dict[str, Any]]] = field(default_factory=list)
    panel: bool = False  # drawing a panel of a combined figure: lettered, no title of its own

    def sub(self) -> "Context":
        """The context of a panel of a combined figure (same style, notes and legends)."""
        return Context(self.style, self.notes, self.legends, panel=True)

    @contextmanager
    def rc(self) -> Iterator[None]:
        with matplotlib.rc_context(cast(Any, self.style.rc)):
            yield

    def note(self, text: str) -> None:
        if text not in self.notes:
            self.notes.append(text)


def new_figure(ctx: Context, width: float, height: float, sized: bool = True) -> Figure:
    """An Agg figure (no pyplot, no display) of the style's size (``sized``), else ``width`` x ``height`` inches."""
    w, h = (ctx.style.size if sized else None) or (width, height)
    fig = Figure(figsize=(w, h), layout="constrained")
    FigureCanvasAgg(fig)
    return fig


def plain(text: str) -> str:
    """A name from the file drawn as it is: a '$' would start matplotlib's math mode (and can fail to parse)."""
    return str(text).replace("$", r"\$")


def wrap_title(name: str, what: str, width: int = 52) -> str:
    """``name: what``, wrapped to the column width; explicit newlines in ``what`` are kept."""
    name = plain(name)
    nb = "\u00a0"  # keep "j = 3" together: textwrap does not break at no-break spaces
    first, *rest = f"{name}: {what}".replace(" = ", f"{nb}={nb}").split("\n")
    lines = textwrap.wrap(first, width) + [w for part in rest for w in textwrap.wrap(part, width)]
    return "\n".join(lines).replace(nb, " ") or what


def set_title(ax: Axes, ctx: Context, name: str, what: str) -> None:
    """The figure's title (``name: what``), or none in the paper style."""
    if ctx.style.titles and not ctx.panel:
        ax.set_title(wrap_title(name, what))


def plural(n: int, word: str) -> str:
    """``1 trial``, ``0 trials``, ``3 trials``."""
    return f"{n} {word}{'' if n == 1 else 's'}"


def figure_legend(target: FigureBase, axes: Any, ncols: int | None = None) -> None:
    """One legend for several panels, below them (outside every axes: never over data); each label once. Two
    columns unless a label is long."""
    seen: dict[str, Any] = {}
    for ax in axes:
        for h, lab in zip(*ax.get_legend_handles_labels()):
            if not lab.startswith("_"):
                seen.setdefault(lab, h)
    if len(seen) > 1:
        if ncols is None:
            ncols = 1 if max(len(k) for k in seen) > 24 else 2
        ncols = min(ncols, len(seen))
        renderer = target.get_figure(root=True).canvas.get_renderer()  # type: ignore[attr-defined]
        while True:  # fewer columns until the legend fits the width: a centred legend wider than the figure
            leg = target.legend(list(seen.values()), list(seen.keys()), loc="outside lower center", ncols=ncols,
                                frameon=False)  # loses its first and last columns' ends at the edges
            if ncols == 1 or leg.get_window_extent(renderer).width <= 0.98 * cast(Any, target).bbox.width:
                break
            leg.remove()
            ncols -= 1


def legend(ctx: Context, ax: Axes, **kw: Any) -> None:
    """Ask for a legend on ``ax`` (when it has more than one labelled artist); :func:`finish` places it."""
    always = kw.pop("always", False)
    handles, _ = ax.get_legend_handles_labels()
    if len(handles) > 1 or (always and handles):
        ctx.legends.append((ax, kw))


# ----------------------------------------------------------------------------------------------- legend placement

INSIDE = ("upper right", "upper left", "lower left", "lower right", "center right", "center left", "upper center",
          "lower center")
_UPPER = ("upper right", "upper left", "upper center")


def _densify(xy: np.ndarray, step: float = 2.0) -> np.ndarray:
    """Points along a polyline in display coordinates, at most ``step`` pixels apart (NaN breaks the line)."""
    if len(xy) < 2:
        return xy
    a, b = xy[:-1], xy[1:]
    ok = np.isfinite(a).all(axis=1) & np.isfinite(b).all(axis=1)
    a, b = a[ok], b[ok]
    n = np.maximum(1, np.ceil(np.hypot(*(b - a).T) / step).astype(int))
    n = np.minimum(n, 2000)
    reps = np.repeat(np.arange(len(a)), n)
    frac = np.concatenate([np.arange(k) / k for k in n]) if len(n) else np.zeros(0)
    pts = a[reps] + (b[reps] - a[reps]) * frac[:, None]
    return np.vstack([pts, xy[np.isfinite(xy).all(axis=1)]])


def data_points(ax: Axes) -> tuple[np.ndarray, list[Bbox]]:
    """The data of ``ax`` in display pixels: points along every data line (with marker radius added as boxes where
    markers are drawn), scatter offsets, and the boxes of bars and texts. Reference lines spanning the axes
    (axvline, axhline, axvspan) are not data."""
    pts: list[np.ndarray] = []
    boxes: list[Bbox] = []
    fig = ax.get_figure()
    dpi = fig.dpi if fig is not None else DPI
    for ln in ax.lines:
        if not ln.get_visible() or ln.get_transform() != ax.transData:
            continue
        xy = ax.transData.transform(np.asarray(ln.get_xydata(), float))
        if ln.get_linestyle() not in ("None", "none", "", " "):
            pts.append(_densify(xy))
        if ln.get_marker() not in (None, "None", "none", "", " "):
            r = 0.5 * float(ln.get_markersize()) * dpi / 72.0
            for x, y in xy[np.isfinite(xy).all(axis=1)]:
                boxes.append(Bbox([[x - r, y - r], [x + r, y + r]]))
    for col in ax.collections:
        offs = np.asarray(col.get_offsets(), float)
        if offs.size and col.get_offset_transform() == ax.transData and len(offs) < 100000:
            pts.append(ax.transData.transform(offs))
    for p in ax.patches:
        if p.get_transform() == ax.transData or getattr(p, "_ilc_data", False):
            boxes.append(p.get_window_extent())
    for t in ax.texts:
        if t.get_visible() and t.get_text():
            boxes.append(t.get_window_extent())
    allp = np.vstack(pts) if pts else np.zeros((0, 2))
    return allp[np.isfinite(allp).all(axis=1)], boxes


def covered(bb: Bbox, pts: np.ndarray, boxes: list[Bbox], pad: float = 1.0) -> bool:
    """True if a point or a box lies (partly) under ``bb``."""
    x0, y0, x1, y1 = bb.x0 - pad, bb.y0 - pad, bb.x1 + pad, bb.y1 + pad
    if pts.size and ((pts[:, 0] >= x0) & (pts[:, 0] <= x1) & (pts[:, 1] >= y0) & (pts[:, 1] <= y1)).any():
        return True
    return any(b.x1 >= x0 and b.x0 <= x1 and b.y1 >= y0 and b.y0 <= y1 for b in boxes)


def _try(ax: Axes, kw: dict[str, Any], loc: str, renderer: Any) -> bool:
    """Legend at ``loc``: inside the axes and over no data?"""
    leg = ax.legend(loc=cast(Any, loc), **kw)
    bb, frame = leg.get_window_extent(renderer), ax.bbox
    if bb.x0 < frame.x0 - 1 or bb.x1 > frame.x1 + 1 or bb.y0 < frame.y0 - 1 or bb.y1 > frame.y1 + 1:
        return False
    pts, boxes = data_points(ax)
    return not covered(bb, pts, boxes)


def _headroom(ax: Axes, factor: float) -> None:
    """Raise the top of the y axis by ``factor`` of its height, in the axis' own scale (linear, log or symlog)."""
    lo, hi = ax.get_ylim()
    if ax.get_yscale() == "log" and not (lo > 0 and hi > 0):
        return
    tr = ax.yaxis.get_transform()
    tlo, thi = tr.transform(np.array([[lo], [hi]], float)).ravel()
    ax.set_ylim(lo, float(tr.inverted().transform(np.array([[thi + (thi - tlo) * factor]], float)).ravel()[0]))


def _outside(ax: Axes, kw: dict[str, Any]) -> None:
    ax.legend(loc="upper left", bbox_to_anchor=(1.02, 1.0), borderaxespad=0.0, **kw)


def _variants(ax: Axes, kw: dict[str, Any]) -> list[dict[str, Any]]:
    """The legend as asked, and in two or three columns (wider, less tall) when it has more than two entries."""
    n = len(ax.get_legend_handles_labels()[0])
    out = [kw]
    for cols in (2, 3):
        if n > cols and kw.get("ncols", 1) < cols:
            out.append({**kw, "ncols": cols, "columnspacing": 1.0, "handlelength": 1.5})
    return out


def _place(ax: Axes, kw: dict[str, Any], fig: Figure) -> bool:
    """Put the legend where it covers no data; True if inside the axes, False if it went outside."""
    renderer = fig.canvas.get_renderer()  # type: ignore[attr-defined]
    variants = _variants(ax, kw)
    for v in variants:
        for loc in INSIDE:
            if _try(ax, v, loc, renderer):
                return True
    ylim = ax.get_ylim()
    for factor in (0.3, 0.6, 1.0):
        _headroom(ax, factor)
        for v in variants:
            for loc in _UPPER:
                if _try(ax, v, loc, renderer):
                    return True
        ax.set_ylim(ylim)
    _outside(ax, kw)
    return False


def finish(fig: Figure, ctx: Context) -> Figure:
    """Place the requested legends (after a layout pass, so that positions are final) and check them once more."""
    if not ctx.legends:
        return fig
    fig.draw_without_rendering()
    inside = [(ax, kw) for ax, kw in ctx.legends if _place(ax, kw, fig)]
    for _ in range(2):  # an outside legend changes the layout: what is now covered goes outside as well
        fig.draw_without_rendering()
        renderer = fig.canvas.get_renderer()  # type: ignore[attr-defined]
        moved = []
        for ax, kw in inside:
            leg = ax.get_legend()
            pts, boxes = data_points(ax)
            if leg is not None and covered(leg.get_window_extent(renderer), pts, boxes):
                _outside(ax, kw)
                moved.append((ax, kw))
        inside = [x for x in inside if x not in moved]
        if not moved:
            break
    ctx.legends.clear()
    return fig


def nice_log_ticks(lo: float, hi: float) -> list[float]:
    """At least three readable ticks between lo and hi (> 0): decades, else 1-2-5, else 1..9 per decade."""
    if not (lo > 0 and hi > 0 and math.isfinite(lo) and math.isfinite(hi)):
        return []
    for subs in ((1.0,), (1.0, 2.0, 5.0), tuple(float(k) for k in range(1, 10))):
        ticks = [m * 10.0 ** e for e in range(math.floor(math.log10(lo)) - 1, math.ceil(math.log10(hi)) + 1)
                 for m in subs]
        ticks = [t for t in ticks if lo * (1 - 1e-9) <= t <= hi * (1 + 1e-9)]
        if len(ticks) >= 3:
            return ticks
    return list(np.geomspace(lo, hi, 3))


def log_ticks(ax: Axes, vals: np.ndarray) -> None:
    """Readable ticks on a log y axis over ``vals`` (> 0): at least three, labelled as plain numbers."""
    import matplotlib.ticker

    v = np.asarray(vals, float)
    v = v[np.isfinite(v) & (v > 0)]
    if not v.size:
        return
    lo, hi = float(v.min()), float(v.max())
    if hi / lo < 1.5:
        lo, hi = lo / 1.2, hi * 1.2
    lo, hi = lo / 1.15, hi * 1.15
    ax.set_ylim(lo, hi)
    ticks = nice_log_ticks(lo, hi)
    ax.set_yticks(ticks)
    ax.set_yticklabels([tick_text(t) for t in ticks])
    ax.yaxis.set_minor_formatter(matplotlib.ticker.NullFormatter())


def tick_text(v: float) -> str:
    """0.002, 0.05, 1, 20, 1e-05: short and exact enough for a tick."""
    return f"{v:.2g}" if v < 1e-3 or v >= 1e4 else f"{v:.3g}"


def _symlog_label(v: float, _pos: Any = None) -> str:
    if v == 0:
        return "0"
    if 1e-3 <= abs(v) < 1e4:
        return f"{v:g}".replace("-", "\N{MINUS SIGN}")  # the minus of the mathtext labels beside it
    return ("$-" if v < 0 else "$") + f"10^{{{round(math.log10(abs(v)))}}}$"


def symlog_axis(ax: Axes, values: np.ndarray, which: str = "x", decades: float = 2.0, pad: float = 0.08,
                symmetric: bool = False, floor: float = 1e-3, most: float = 5.0) -> float:
    """A symmetric-log ``which`` axis over ``values`` when their nonzero magnitudes span more than ``decades``
    decades (else nothing is changed and 0 is returned): linear within +-linthresh (returned), logarithmic beyond.
    linthresh is the smallest magnitude, at least ``floor`` and at most ``most`` decades below the largest (one
    stray pole at 0.002 must not give the decades down to it as much room as the modes). The limits take 0 and
    ``pad`` of the span beyond the extreme values *in the axis' own scale* (a linear pad on a log axis leaves the
    extreme markers cut by the edge); ``symmetric`` makes them symmetric about 0. The ticks are 0 and the decades
    +-10^k, every second or third decade when there are too many for the axis' length, so that no two labels
    touch (a 1e-3 linthresh put "-0.001", "0" and "0.001" side by side)."""
    v = np.asarray(values, float).ravel()
    v = v[np.isfinite(v)]
    nz = np.abs(v[v != 0])
    if not nz.size or nz.max() / nz.min() <= 10.0 ** decades:
        return 0.0
    lin = max(float(nz.min()), floor, float(nz.max()) * 10.0 ** -most)
    axis = ax.xaxis if which == "x" else ax.yaxis
    (ax.set_xscale if which == "x" else ax.set_yscale)("symlog", linthresh=lin)
    tr = axis.get_transform()
    lo, hi = min(float(v.min()), 0.0), max(float(v.max()), 0.0)
    if symmetric:
        lo, hi = -max(-lo, hi), max(-lo, hi)
    tlo, thi = tr.transform(np.array([[lo], [hi]], float)).ravel()
    span = max(thi - tlo, 1e-9)
    inv = tr.inverted()
    lims = inv.transform(np.array([[tlo - pad * span], [thi + pad * span]], float)).ravel()
    (ax.set_xlim if which == "x" else ax.set_ylim)(float(lims[0]), float(lims[1]))
    fig = ax.get_figure(root=True)
    w, h = fig.get_size_inches() if fig is not None else (4.0, 3.0)
    pos = ax.get_position()
    length = (pos.width * w) if which == "x" else (pos.height * h)
    max_ticks = max(3, int(length / (0.45 if which == "x" else 0.3)))
    k0, k1 = math.ceil(math.log10(lin) - 1e-9), math.floor(math.log10(max(abs(lims[0]), abs(lims[1]))) + 1e-9)
    for step in range(1, 20):
        ks = [k for k in range(k1, k0 - 1, -1) if (k1 - k) % step == 0]
        ticks = sorted([0.0] + [s * 10.0 ** k for k in ks for s in (-1.0, 1.0) if lims[0] <= s * 10.0 ** k <= lims[1]])
        if len(ticks) <= max_ticks:
            break
    axis.set_major_locator(matplotlib.ticker.FixedLocator(ticks))
    axis.set_major_formatter(matplotlib.ticker.FuncFormatter(_symlog_label))
    axis.set_minor_locator(matplotlib.ticker.NullLocator())
    return lin
