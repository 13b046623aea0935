"""Test helper: does any legend of a figure lie over data, or outside the figure?

Written apart from the report's own legend placement (``ilcrun.report.style``) so that it checks it rather than
repeating it. Data are the artists drawn in data coordinates: lines (vertices, and points along every segment at
most one pixel apart, plus the marker size where markers are drawn), scatter offsets and bars. Reference lines
that span an axes (axvline, axhline, axvspan) are not data.
"""

from __future__ import annotations

import numpy as np
from matplotlib.figure import Figure, FigureBase


def _legends(fb: FigureBase):
    """(legend, the axes it may cover) of a figure and its subfigures, axes legends and figure legends."""
    out = []
    for ax in fb.axes if isinstance(fb, Figure) else []:
        if ax.get_legend() is not None:
            out.append((ax.get_legend(), [ax]))
    stack = [fb]
    while stack:
        f = stack.pop()
        out += [(leg, list(f.get_figure(root=True).axes)) for leg in f.legends]
        stack += list(f.subfigs)
    return out


def _segment_points(xy: np.ndarray) -> np.ndarray:
    pts = [xy[np.isfinite(xy).all(axis=1)]]
    for a, b in zip(xy[:-1], xy[1:]):
        if np.isfinite(a).all() and np.isfinite(b).all():
            n = int(np.ceil(np.hypot(*(b - a)))) + 1
            if n > 2:
                pts.append(a + np.outer(np.linspace(0, 1, min(n, 5000)), b - a))
    return np.vstack(pts) if pts else np.zeros((0, 2))


def legend_overlaps(fig: Figure) -> list[str]:
    """Descriptions of every data artist partly under a legend box, and of legends not inside the figure."""
    fig.canvas.draw()
    renderer = fig.canvas.get_renderer()
    problems = []
    W, H = fig.canvas.get_width_height()
    for leg, axes in _legends(fig):
        bb = leg.get_window_extent(renderer)
        if bb.x0 < -1 or bb.y0 < -1 or bb.x1 > W + 1 or bb.y1 > H + 1:
            problems.append(f"legend {[t.get_text() for t in leg.get_texts()]} leaves the figure")

        def under(x, y, pad=0.0, bb=bb):
            return (x >= bb.x0 - pad) & (x <= bb.x1 + pad) & (y >= bb.y0 - pad) & (y <= bb.y1 + pad)

        for ax in axes:
            for ln in ax.lines:
                if not ln.get_visible() or ln.get_transform() != ax.transData:
                    continue
                xy = ax.transData.transform(np.asarray(ln.get_xydata(), float))
                pts = _segment_points(xy) if ln.get_linestyle() not in ("None", "") else xy
                r = ln.get_markersize() * fig.dpi / 72 / 2 if ln.get_marker() not in ("None", None, "") else 0.0
                pts = pts[np.isfinite(pts).all(axis=1)]
                if pts.size and under(pts[:, 0], pts[:, 1], r).any():
                    problems.append(f"line {ln.get_label()!r} of axes {ax.get_ylabel()!r} under legend "
                                    f"{[t.get_text() for t in leg.get_texts()]}")
            for p in ax.patches:
                if p.get_transform() != ax.transData:
                    continue
                pb = p.get_window_extent(renderer)
                if pb.x1 >= bb.x0 and pb.x0 <= bb.x1 and pb.y1 >= bb.y0 and pb.y0 <= bb.y1:
                    problems.append(f"patch {p.get_label()!r} under legend")
            for c in ax.collections:
                offs = np.asarray(c.get_offsets(), float)
                if offs.size and c.get_offset_transform() == ax.transData and len(offs) < 10000:
                    xy = ax.transData.transform(offs)
                    if under(xy[:, 0], xy[:, 1]).any():
                        problems.append(f"scatter {c.get_label()!r} under legend")
    return problems


def has_legend(fig: Figure) -> bool:
    return bool(_legends(fig))


# ---------------------------------------------------------------------------------------------- other layout checks


def tick_label_overlaps(fig: Figure, axis: str = "both") -> list[str]:
    """Pairs of visible, non-empty tick labels of one axis whose drawn boxes overlap ("-0.0010.001")."""
    fig.canvas.draw()
    renderer = fig.canvas.get_renderer()
    problems = []
    for ax in fig.axes:
        for name, xa in (("x", ax.xaxis), ("y", ax.yaxis)):
            if axis not in ("both", name):
                continue
            labs = [t for t in xa.get_ticklabels() if t.get_visible() and t.get_text()]
            lo, hi = sorted(xa.get_view_interval())
            labs = [t for t, v in zip(xa.get_ticklabels(), xa.get_ticklocs())
                    if t in labs and lo - 1e-12 * abs(hi - lo) <= v <= hi + 1e-12 * abs(hi - lo)]
            boxes = [(t.get_text(), t.get_window_extent(renderer)) for t in labs]
            for i, (ta, a) in enumerate(boxes):
                for tb, b in boxes[i + 1:]:
                    if a.x0 < b.x1 and b.x0 < a.x1 and a.y0 < b.y1 and b.y0 < a.y1:
                        problems.append(f"{name} tick labels {ta!r} and {tb!r} of axes {ax.get_ylabel()!r} overlap")
    return problems


def marker_points(ax) -> list[tuple[str, np.ndarray, float]]:
    """(label, display xy, marker radius in pixels) of every line drawn with markers and of every scatter."""
    fig = ax.get_figure(root=True)
    out = []
    for ln in ax.lines:
        if ln.get_visible() and ln.get_transform() == ax.transData and ln.get_marker() not in ("None", None, ""):
            xy = ax.transData.transform(np.asarray(ln.get_xydata(), float))
            out.append((str(ln.get_label()), xy[np.isfinite(xy).all(axis=1)], ln.get_markersize() * fig.dpi / 72 / 2))
    for c in ax.collections:
        offs = np.asarray(c.get_offsets(), float)
        if offs.size and c.get_offset_transform() == ax.transData:
            sizes = np.asarray(c.get_sizes(), float)
            r = float(np.sqrt(sizes.max()) * fig.dpi / 72 / 2) if sizes.size else 0.0
            xy = ax.transData.transform(offs)
            out.append((str(c.get_label()), xy[np.isfinite(xy).all(axis=1)], r))
    return out


def clipped_markers(fig: Figure) -> list[str]:
    """Markers drawn partly outside their axes (half a pole at the left edge), each described once per artist."""
    fig.canvas.draw()
    problems = []
    for ax in fig.axes:
        bb = ax.get_window_extent()
        for label, xy, r in marker_points(ax):
            inside = (xy[:, 0] >= bb.x0 - r) & (xy[:, 0] <= bb.x1 + r) & (xy[:, 1] >= bb.y0 - r) \
                & (xy[:, 1] <= bb.y1 + r)
            whole = (xy[:, 0] - r >= bb.x0 - 0.5) & (xy[:, 0] + r <= bb.x1 + 0.5) & (xy[:, 1] - r >= bb.y0 - 0.5) \
                & (xy[:, 1] + r <= bb.y1 + 0.5)
            if (inside & ~whole).any():  # a marker cut by the axes' edge (one entirely outside is clipped away)
                problems.append(f"{label!r} markers cut by the edge of axes {ax.get_xlabel()!r}")
    return problems


def legends_outside_figure(fig: Figure) -> list[str]:
    """Legends (their box and every handle and text) not entirely inside the figure."""
    fig.canvas.draw()
    renderer = fig.canvas.get_renderer()
    W, H = fig.canvas.get_width_height()
    problems = []
    for leg, _ in _legends(fig):
        parts = [leg.get_window_extent(renderer)] + [t.get_window_extent(renderer) for t in leg.get_texts()] + \
            [h.get_window_extent(renderer) for h in leg.legend_handles if h is not None]
        for bb in parts:
            if bb.width > 0 and (bb.x0 < 0 or bb.y0 < 0 or bb.x1 > W or bb.y1 > H):
                problems.append(f"legend {[t.get_text() for t in leg.get_texts()]} leaves the figure "
                                f"({bb.x0:.1f}..{bb.x1:.1f} of 0..{W})")
                break
    return problems
