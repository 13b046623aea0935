"""``ilcrun report RESULT.h5 --animate``: a GIF of the arm moving, the last trial and the evaluation side by side.

The arm is built from the file alone, as ``ilcrun rerun`` rebuilds experiments: the URDF text of ``/model/urdf`` and
the robot section of ``/config_resolved`` (actuated joints, springs, gravity). Its links are drawn from Pinocchio's
forward kinematics (``pin.forwardKinematics`` / ``pin.updateFramePlacements``, ``data.oMi`` and ``data.oMf``): a
segment from each joint to its child joints, and from a leaf joint to the frame farthest from it on the same body
(the tip). They are drawn in the plane of motion: perpendicular to the joint axes when all revolute axes are
parallel, else the plane of the two principal directions of the drawn points over the motion; "down" on the screen
is gravity projected into that plane. For a one-angle output ``y = C q`` the reference orientation of the link
whose angle y is (``y_d``) is drawn dashed at its joint; a timeline under each arm shows y_d, y, the time cursor and
the disturbance instants (the arm is drawn red for 0.3 s after each). Frames are decimated to ``fps`` (default 25)
of simulated time; the GIF is written by matplotlib's ``PillowWriter`` (no external encoder), each frame drawn by
redrawing only the moving artists over the still parts (``FuncAnimation.save`` redraws the whole figure three times
per frame: some 200 s for the paper's 251 frames on a busy 2-core machine).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from matplotlib.animation import PillowWriter
from matplotlib.artist import Artist
from matplotlib.axes import Axes
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
from matplotlib.lines import Line2D
from matplotlib.text import Text

from ilcrun.report.run_figures import disturbances
from ilcrun.report.style import Context, SkipFigure, new_figure, plain
from ilcrun.results.views import RolloutData, RunData

FPS: int = 25
DPI_GIF = 90
FLASH = 0.3  # s: the arm is drawn red this long after a disturbance


@dataclass
class Kinematics:
    """The arm's Pinocchio model and what is drawn of it: segments between points of the chain."""

    model: object  # pinocchio.Model
    segments: list[tuple[int, int]]  # pairs of point indices
    tips: list[tuple[int, int]]  # (frame id, parent joint id) of the end points of leaf joints
    n_joints: int

    def points(self, q: np.ndarray) -> np.ndarray:
        """3-D points of the chain at q: the joint origins (data.oMi[1..]) then the tips (data.oMf)."""
        import pinocchio as pin

        data = self.model.createData()  # type: ignore[attr-defined]
        pin.forwardKinematics(self.model, data, np.asarray(q, float))
        pin.updateFramePlacements(self.model, data)
        pts = [np.array(data.oMi[j].translation) for j in range(1, self.n_joints + 1)]
        pts += [np.array(data.oMf[f].translation) for f, _ in self.tips]
        return np.array(pts)


def build_kinematics(run: RunData) -> Kinematics:
    """The arm of the file, as rerun builds it (``/model/urdf`` and the robot section of ``/config_resolved``)."""
    from ilcrun.errors import IlcrunError
    from ilcrun.model.arm import ArmModel

    if not run.urdf:
        raise SkipFigure("no /model/urdf in the file: the arm cannot be drawn")
    robot = run.config_resolved.get("robot") or {}
    try:
        arm = ArmModel(run.urdf, list(robot.get("actuated") or run.actuated), robot.get("stiffness", [0.0]),
                       robot.get("damping", [0.0]), robot.get("rest", [0.0]), robot.get("gravity", [0, 0, -9.81]),
                       robot.get("armature", [0.0]), source=f"{run.path}:/model/urdf")
    except (IlcrunError, TypeError, ValueError) as exc:
        raise SkipFigure(f"the arm cannot be rebuilt from /model/urdf ({exc})") from None
    model = arm.model
    n = model.njoints - 1
    parents = list(model.parents)
    segments = [(parents[j] - 1, j - 1) for j in range(2, n + 1) if parents[j] >= 1]
    tips = []
    for j in range(1, n + 1):
        if j in parents[j + 1:]:
            continue  # has a child joint: its link ends there
        best, far = None, 1e-9
        for fid, fr in enumerate(model.frames):
            if fr.parentJoint == j and np.linalg.norm(fr.placement.translation) > far:
                best, far = fid, float(np.linalg.norm(fr.placement.translation))
        if best is not None:
            tips.append((best, j))
    for k, (_, j) in enumerate(tips):
        segments.append((j - 1, n + k))
    return Kinematics(model, segments, tips, n)


def world_axes(kin: Kinematics, q: np.ndarray) -> np.ndarray:
    """The rotation axis of each joint in the world frame at q (angular part of its Jacobian column)."""
    import pinocchio as pin

    data = kin.model.createData()  # type: ignore[attr-defined]
    pin.computeJointJacobians(kin.model, data, np.asarray(q, float))
    axes = []
    for j in range(1, kin.n_joints + 1):
        J = pin.getJointJacobian(kin.model, data, j, pin.ReferenceFrame.WORLD)
        idx = kin.model.joints[j].idx_v  # type: ignore[attr-defined]
        axes.append(np.array(J[3:, idx]))
    return np.array(axes)


@dataclass
class Plane:
    """Screen coordinates of a 3-D point: ((p - origin) . e1, (p - origin) . e2); n = e1 x e2 faces the viewer."""

    origin: np.ndarray
    e1: np.ndarray
    e2: np.ndarray
    how: str

    @property
    def normal(self) -> np.ndarray:
        return np.cross(self.e1, self.e2)

    def project(self, p: np.ndarray) -> np.ndarray:
        d = np.asarray(p, float) - self.origin
        return np.stack([d @ self.e1, d @ self.e2], axis=-1)


def motion_plane(kin: Kinematics, qs: np.ndarray, gravity: np.ndarray) -> Plane:
    """The plane of motion: perpendicular to the joint axes if they are all parallel, else the principal plane of
    the chain's points over the motion. Screen "up" is against gravity (projected), else the plane's second axis."""
    q0 = qs[0]
    axes = world_axes(kin, q0)
    norms = np.linalg.norm(axes, axis=1)
    rev = axes[norms > 0.5] / norms[norms > 0.5, None]
    pts = np.concatenate([kin.points(q) for q in qs])
    origin = kin.points(q0)[0]
    if len(rev) and np.all(np.abs(rev @ rev[0]) > 1 - 1e-6):
        n, how = rev[0], "perpendicular to the joint axes"
    else:
        _, _, vt = np.linalg.svd(pts - pts.mean(axis=0), full_matrices=True)
        n, how = vt[2], "principal plane of the motion"
    n = n / np.linalg.norm(n)
    g = np.asarray(gravity, float)
    up = -(g - (g @ n) * n)
    if np.linalg.norm(up) < 1e-9:  # gravity along the normal (or none): the principal in-plane direction
        d = pts - pts.mean(axis=0)
        d = d - np.outer(d @ n, n)
        _, _, vt = np.linalg.svd(d, full_matrices=True)
        up = vt[0]
    e2 = up / np.linalg.norm(up)
    e1 = np.cross(e2, n)
    return Plane(origin, e1 / np.linalg.norm(e1), e2, how)


@dataclass
class ArmAnimation:
    """The animation and what it draws (for inspection): per panel the link line, the sample index of each frame."""

    fig: object
    kin: Kinematics
    plane: Plane
    rollouts: list[RolloutData]
    frames: np.ndarray  # sample index of each frame
    links: list[Line2D]
    refs: list[Line2D | None]
    cursors: list[Line2D]
    clock: Text
    fps: int
    ref_row: int | None = None  # the row of y whose reference orientation is drawn
    ref_yd: np.ndarray | None = None  # y_d of that row
    ref_link: tuple[int, int] = (0, 0)  # (joint point, end point) of the link whose angle it is
    ref_sign: float = 1.0  # +1: the angle grows counter-clockwise on the screen
    notes: list[str] = field(default_factory=list)

    def set_frame(self, k: int) -> None:
        """Draw frame k (the sample ``frames[k]`` of every rollout)."""
        i = int(self.frames[k])
        for ro, ln, ref, cur in zip(self.rollouts, self.links, self.refs, self.cursors):
            q = np.asarray(ro.q, float)
            ii = min(i, len(q) - 1)
            t = float(np.asarray(ro.t, float)[ii]) if ro.t is not None else ii
            if not np.isfinite(q[ii]).all():
                ln.set_data([], [])
                continue
            pts = self.plane.project(self.kin.points(q[ii]))
            xs, ys = _polyline(pts, self.kin.segments)
            ln.set_data(xs, ys)
            hit = any(0.0 <= t - d[0] <= FLASH for d in disturbances(ro))
            ln.set_color("tab:red" if hit else "tab:blue")
            cur.set_xdata([t, t])
            if ref is not None:
                ref.set_data(*self._reference(ro, ii, pts))
        t0 = np.asarray(self.rollouts[0].t, float) if self.rollouts[0].t is not None else None
        self.clock.set_text(f"t = {t0[min(i, len(t0) - 1)]:.2f} s" if t0 is not None else "")

    def _reference(self, ro: RolloutData, i: int, pts: np.ndarray) -> tuple[list[float], list[float]]:
        """The link of the output row, turned by y_d - y about the plane's normal, from its joint."""
        if self.ref_row is None or ro.y is None or self.ref_yd is None:
            return [], []
        j, end = self.ref_link
        y = float(np.asarray(ro.y, float)[i, self.ref_row, 0]) if np.ndim(ro.y) == 3 else float(ro.y[i, self.ref_row])
        yd = float(self.ref_yd[min(i, len(self.ref_yd) - 1)])
        if not (np.isfinite(y) and np.isfinite(yd)):
            return [], []
        a = self.ref_sign * (yd - y)
        d = pts[end] - pts[j]
        c, s = np.cos(a), np.sin(a)
        r = np.array([c * d[0] - s * d[1], s * d[0] + c * d[1]])
        return [pts[j][0], pts[j][0] + r[0]], [pts[j][1], pts[j][1] + r[1]]

    def moving(self) -> list[Artist]:
        return [a for a in [*self.links, *self.refs, *self.cursors, self.clock] if a is not None]

    def save(self, path: Path) -> None:
        """Write the GIF: the still parts are drawn once, each frame redraws only the moving artists on a copy
        of them (a full redraw per frame costs about 100 times more), and Pillow encodes the frames."""
        fig = self.fig
        assert isinstance(fig, Figure)
        fig.set_dpi(DPI_GIF)
        moving = self.moving()
        for a in moving:
            a.set_animated(True)
        canvas = fig.canvas
        assert isinstance(canvas, FigureCanvasAgg)
        canvas.draw()
        background = canvas.copy_from_bbox(fig.bbox)
        writer = _CanvasWriter(fps=self.fps)
        with writer.saving(fig, str(path), DPI_GIF):
            for k in range(len(self.frames)):
                self.set_frame(k)
                canvas.restore_region(background)
                for a in moving:
                    fig.draw_artist(a)
                writer.grab_frame()
        for a in moving:
            a.set_animated(False)


class _CanvasWriter(PillowWriter):
    """PillowWriter taking each frame from the canvas as it is (no redraw of the whole figure)."""

    def grab_frame(self, **savefig_kwargs: object) -> None:
        from PIL import Image

        canvas = self.fig.canvas
        assert isinstance(canvas, FigureCanvasAgg)
        w, h = canvas.get_width_height()
        frame = Image.frombuffer("RGBA", (w, h), bytes(canvas.buffer_rgba()), "raw", "RGBA", 0, 1)
        self._frames.append(frame)  # type: ignore[attr-defined]  # the list PillowWriter.setup makes


def _polyline(pts: np.ndarray, segments: Sequence[tuple[int, int]]) -> tuple[list[float], list[float]]:
    """Segments as one line with NaN breaks where a segment does not start at the previous one's end."""
    xs: list[float] = []
    ys: list[float] = []
    last = None
    for a, b in segments:
        if last != a:
            if xs:
                xs.append(np.nan)
                ys.append(np.nan)
            xs.append(float(pts[a][0]))
            ys.append(float(pts[a][1]))
        xs.append(float(pts[b][0]))
        ys.append(float(pts[b][1]))
        last = b
    return xs, ys


def _output_row(run: RunData, kin: Kinematics) -> tuple[int, int, int] | None:
    """(row of C, joint point, end point) for a row of a linear output that is one link's angle (a prefix of ones
    over a chain with parallel axes); None otherwise."""
    if run.C is None or (run.output.get("kind") not in (None, "linear")):
        return None
    C = np.atleast_2d(np.asarray(run.C, float))
    n = kin.n_joints
    if C.shape[1] != n:
        return None
    parents = list(kin.model.parents)  # type: ignore[attr-defined]
    for row in range(C.shape[0]) if C.shape[0] == 1 else range(C.shape[0] - 1, -1, -1):
        nz = np.flatnonzero(C[row])
        if not nz.size or not np.allclose(C[row][nz], 1.0):
            continue
        k = int(nz.max())  # the link of joint k + 1
        chain = [k + 1]
        while parents[chain[-1]] >= 1:
            chain.append(parents[chain[-1]])
        if sorted(j - 1 for j in chain) != sorted(nz.tolist()):
            continue
        ends = [b for a, b in kin.segments if a == k]
        if ends:
            return row, k, ends[0]
    return None


def make_animation(run: RunData, ctx: Context | None = None, fps: int = FPS) -> ArmAnimation:
    """The animation of the last trial and the evaluation (whichever exist) side by side."""
    ctx = ctx if ctx is not None else Context()
    ros = [r for r in (run.last, run.evaluation) if r is not None and r.q is not None]
    if not ros:
        raise SkipFigure("no rollout with joint angles q in the file")
    kin = build_kinematics(run)
    gravity = np.asarray((run.config_resolved.get("robot") or {}).get("gravity", [0, 0, -9.81]), float)
    qs = [np.asarray(r.q, float) for r in ros]
    step = max(1, len(qs[0]) // 200)
    samples = np.concatenate([q[::step][np.isfinite(q[::step]).all(axis=1)] for q in qs])
    if not len(samples):
        raise SkipFigure("no finite joint angles to draw")
    plane = motion_plane(kin, samples, gravity)
    t = np.asarray(ros[0].t, float) if ros[0].t is not None else np.arange(len(qs[0])) * 1.0
    dt = float(np.median(np.diff(t))) if len(t) > 1 else 1.0
    stride = max(1, int(round(1.0 / (fps * dt))))
    frames = np.arange(0, max(len(q) for q in qs), stride)
    allp = np.concatenate([plane.project(kin.points(q)) for q in samples[:: max(1, len(samples) // 300)]])
    reach = float(np.max(np.linalg.norm(allp, axis=1))) * 1.1 or 1.0
    with ctx.rc():
        fig = new_figure(ctx, 2.6 * len(ros), 3.3)
        grid = fig.add_gridspec(2, len(ros), height_ratios=[3.0, 1.0])
        links, refs, cursors = [], [], []
        out = _output_row(run, kin)
        yd = run.y_d0[:, out[0]] if out is not None and run.y_d0 is not None else None
        for c, ro in enumerate(ros):
            ax: Axes = fig.add_subplot(grid[0, c])
            ax.set_aspect("equal")
            ax.set_xlim(-reach, reach)
            ax.set_ylim(-reach, reach)
            ax.set_xticks([])
            ax.set_yticks([])
            ax.grid(False)
            ax.plot([0], [0], "s", color="black", ms=5)
            ref = None
            if out is not None:
                (ref,) = ax.plot([], [], color="0.45", ls="--", lw=1.2, label=r"reference $y_d$")
            (ln,) = ax.plot([], [], "o-", color="tab:blue", lw=2.5, ms=4, mfc="white", label="arm")
            ax.set_title(plain(ro.label))
            axt: Axes = fig.add_subplot(grid[1, c])
            tt = np.asarray(ro.t, float) if ro.t is not None else t
            if ro.y0 is not None and out is not None and yd is not None:
                axt.plot(tt[: len(yd)], yd[: len(tt)], color="0.45", ls="--", lw=0.9)
                axt.plot(tt, ro.y0[:, out[0]], color="tab:blue", lw=1.0)
                axt.set_ylabel("$y$ [rad]")
            for d in disturbances(ro):
                axt.axvline(d[0], color="tab:red", ls=":", lw=1.0)
                axt.text(d[0], 1.0, " disturbance", transform=axt.get_xaxis_transform(), color="tab:red",
                         va="top", ha="left", fontsize=7)
            (cur,) = axt.plot([0, 0], [0, 1], color="black", lw=0.8, transform=axt.get_xaxis_transform())
            axt.set_xlim(float(tt[0]), float(tt[-1]))
            axt.set_xlabel("t [s]")
            links.append(ln)
            refs.append(ref)
            cursors.append(cur)
            if c == 0 and out is not None:
                ax.legend(loc="upper left", fontsize=7, frameon=False, handlelength=1.4)
        clock = fig.text(0.5, 0.995, "", ha="center", va="top")
        fig.draw_without_rendering()
        fig.set_layout_engine("none")  # the layout is fixed after the first pass: frames only move lines
    aa = ArmAnimation(fig, kin, plane, ros, frames, links, refs, cursors, clock, fps)
    if out is not None and yd is not None:
        aa.ref_row, aa.ref_yd, aa.ref_link = out[0], yd, (out[1], out[2])
        aa.ref_sign = _angle_sign(kin, plane, samples[0], out)
    else:
        aa.notes.append("animation: the output is not one link's angle; no reference orientation drawn")
    aa.set_frame(0)
    return aa


def _angle_sign(kin: Kinematics, plane: Plane, q: np.ndarray, out: tuple[int, int, int]) -> float:
    """+1 if the output angle grows counter-clockwise on the screen, -1 if clockwise (from the kinematics)."""
    _, j, end = out
    dq = np.zeros_like(q)
    dq[j] = 1e-4
    a, b = plane.project(kin.points(q)), plane.project(kin.points(q + dq))
    d0, d1 = a[end] - a[j], b[end] - b[j]
    cross = d0[0] * d1[1] - d0[1] * d1[0]
    return 1.0 if cross >= 0 else -1.0
