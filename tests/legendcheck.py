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
