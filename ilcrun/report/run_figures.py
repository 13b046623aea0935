"""The figures of a run file, the equivalents of the paper's Fig. 1, each with its table beside it.

:data:`RUN_FIGURES` is the one list of figure specs: key, caption, the drawing function, the figure's height and the
function writing its tables for ``index.md``. A drawing function ``draw(run, target, ctx)`` draws into a figure or a
subfigure (so that :func:`plot_fig1` can combine (a)-(d) in one file) or raises :class:`SkipFigure` with the reason.

(a) RMS error against the trial, the evaluation rollout in its own panel; (b) tracking at the last trial and in the
evaluation, the error below; (c) joint angles; (d) learned input u_j of every trial, then u and u_ff of the last
trial and the evaluation, then u_fb on its own axis; (e) open/closed-loop eigenvalues; (f) stiffness against kappa.

Size: over 500 lines because every run figure (a)-(f) and Fig. 1 sits next to its table in one list of specs, so
that a figure and the numbers printed for it cannot drift apart.
"""

from __future__ import annotations

import json
import re
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, cast

import matplotlib
import matplotlib.cm
import matplotlib.ticker
import numpy as np
from matplotlib.axes import Axes
from matplotlib.colors import Normalize
from matplotlib.figure import Figure, FigureBase

from ilcrun.report.index import finite_max, fmt, last_finite, md_table
from ilcrun.report.style import (
    WIDE,
    WIDTH,
    Context,
    SkipFigure,
    figure_legend,
    finish,
    legend,
    log_ticks,
    new_figure,
    plain,
    plural,
    set_title,
    symlog_axis,
)
from ilcrun.results.views import RolloutData, RunData, as_text

Draw = Callable[[RunData, FigureBase, Context], None]


@dataclass(frozen=True)
class RunFigure:
    """One figure of a run report: how to draw it, how tall it is, and its tables in ``index.md``."""

    key: str
    caption: str
    draw: Draw
    height: Callable[[RunData], float]
    table: Callable[[RunData], str]
    width: float = WIDTH
    single: bool = True  # --size applies (not to the combined, two-column figure)

    def figure(self, run: RunData, ctx: Context | None = None) -> Figure:
        ctx = ctx if ctx is not None else Context()
        with ctx.rc():
            fig = new_figure(ctx, self.width, self.height(run), sized=self.single)
            self.draw(run, fig, ctx)
            return finish(fig, ctx)


# ----------------------------------------------------------------------------------------------- helpers


def disturbances(ro: RolloutData) -> list[tuple[float, list, list]]:
    out = []
    for d in ro.disturbances or []:
        try:
            t, joints, deltas = d[0], d[1], d[2]
            out.append((float(t), list(np.atleast_1d(joints)), list(np.atleast_1d(deltas))))
        except (TypeError, IndexError, ValueError):
            continue
    return out


def dist_text(run: RunData, d: tuple[float, list, list]) -> str:
    t, joints, deltas = d
    parts = []
    for j, dv in zip(joints, deltas):
        ok = isinstance(j, (int, np.integer)) and 0 <= int(j) < len(run.joint_names)
        parts.append(f"{run.joint_names[int(j)] if ok else j} {float(dv):+g} rad")
    return f"t = {t:g} s: " + ", ".join(parts)


def mark_events(ax: Axes, ros: list[RolloutData], label: bool = True) -> None:
    """Vertical lines at the disturbance instants and divergence times of these rollouts (``label``: in the
    legend)."""
    seen: set[float] = set()
    for ro in ros:
        for d in disturbances(ro):
            if d[0] not in seen:
                ax.axvline(d[0], color="0.35", ls=":", lw=1.0, label=None if seen or not label else "disturbance")
                seen.add(d[0])
    first = True
    for ro in ros:
        if ro.diverged and np.isfinite(ro.diverged_at):
            ax.axvline(ro.diverged_at, color="tab:red", ls="-.", lw=0.9,
                       label=("divergence" if _stopped(ro) == "diverged" else "left the safety envelope") if first
                       else None)
            first = False


def joint_label(run: RunData, i: int) -> str:
    nm = run.joint_names[i] if i < len(run.joint_names) else f"q{i + 1}"
    return f"{plain(nm)} ({'actuated' if nm in run.actuated else 'passive'})"


def clip_ylim(ax: Axes, arrays: list[np.ndarray | None], ref_span: tuple[float, float] | None,
              factor: float = 4.0) -> bool:
    """Keep a diverging trial from flattening the plot: clip the y range to a few times the reference span.
    Returns True if clipped."""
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
    ax.set_ylim(min(lo, max(vals.min(), lim_lo)) - 0.05 * span, max(hi, min(vals.max(), lim_hi)) + 0.05 * span)
    return True


def tracking_rollouts(run: RunData) -> list[RolloutData]:
    ros = []
    if run.last is not None and run.last.y is not None:
        ros.append(run.last)
    if run.evaluation is not None and run.evaluation.y is not None:
        ros.append(run.evaluation)
    return ros


def trial_time(ro: RolloutData, run: RunData, n: int) -> np.ndarray:
    if ro.t is not None:
        return np.asarray(ro.t, float)
    return run.t_ref if run.t_ref is not None else np.arange(n, dtype=float)


def columns(a: np.ndarray | None) -> np.ndarray | None:
    return None if a is None else np.asarray(a, float).reshape(len(a), -1)


def stability_array(run: RunData, key: str) -> np.ndarray | None:
    v = (run.stability or {}).get(key)
    return None if v is None else np.asarray(v)


def _present(a: np.ndarray | None) -> bool:
    """A dataset that is there and not empty."""
    return a is not None and a.size > 0


def _stopped(ro: RolloutData) -> str:
    """How a stopped trial stopped: ``diverged``, or ``left the safety envelope`` (its reason is the verdict)."""
    return "left the safety envelope" if str(ro.reason).startswith("left the safety envelope") else "diverged"


def _status(ro: RolloutData) -> str:
    return f"{_stopped(ro)} at t = {ro.diverged_at:.4g} s" if ro.diverged else "ok"


def trials_text(run: RunData) -> str:
    """``3 trials`` or ``2 of 3 trials finished``: counts what the file holds, never one more."""
    n, done = len(run.iterations), len(run.finished)
    return plural(n, "trial") if done == n else f"{done} of {plural(n, 'trial')} finished"


# ----------------------------------------------------------------------------------------------- (a) RMS


def draw_rms(run: RunData, target: FigureBase, ctx: Context) -> None:
    """(a) RMS of y_d - y against the trial (log y), diverged trials marked; the evaluation rollout apart."""
    rms, src = run.rms()
    if not rms.size:
        raise SkipFigure("no learning iteration in the file (no /summary/rms, no /iterations)")
    fin = np.isfinite(rms) & (rms > 0)
    if not fin.any():
        raise SkipFigure(f"no finite RMS value in {src} (every trial diverged)")
    ev = run.evaluation_rms if np.isfinite(run.evaluation_rms) else (run.evaluation.rms if run.evaluation else np.nan)
    has_ev = bool(np.isfinite(ev) and ev > 0)
    if has_ev:
        ax, axe = target.subplots(1, 2, gridspec_kw=dict(width_ratios=[5, 1], wspace=0.02))
    else:
        ax, axe = target.subplots(1, 1), None
    j = np.arange(rms.size)
    ax.plot(j, rms, "o-", color="tab:blue", label="learning trial")
    for k, jj in enumerate(np.where(~fin)[0]):
        ax.axvline(jj, color="tab:red", ls="-.", lw=0.9, label="diverged trial" if k == 0 else None)
    ax.set_yscale("log")
    log_ticks(ax, rms[fin])
    ax.set_xlabel("trial j")
    ax.set_ylabel(r"RMS of $y_d - y$ [rad]")
    ax.xaxis.set_major_locator(matplotlib.ticker.MaxNLocator(integer=True, nbins=8))
    ax.set_xlim(-0.5, max(rms.size - 0.5, 0.5))
    ax.grid(True, which="both", axis="y", alpha=0.3)
    set_title(ax, ctx, run.name, f"(a) RMS tracking error, {trials_text(run)}")
    legend(ctx, ax)
    if axe is not None:
        axe.plot([0], [ev], "s", color="tab:orange", ms=6, label="evaluation rollout")
        axe.set_yscale("log")
        axe.set_ylim(ev / 3.0, ev * 3.0)
        axe.set_xlim(-0.6, 0.6)
        axe.set_xticks([0])
        axe.set_xticklabels(["eval."])
        axe.yaxis.tick_right()
        axe.set_yticks([ev])
        axe.set_yticklabels([f"{ev:.3g}"])
        axe.yaxis.set_minor_locator(matplotlib.ticker.NullLocator())
        axe.grid(False)
        dist = run.evaluation is not None and bool(disturbances(run.evaluation))
        axe.set_xlabel("disturbed" if dist else " ")


def table_rms(run: RunData) -> str:
    rms, src = run.rms()
    rows: list[list] = []
    for j, v in enumerate(rms):
        ro = run.iterations[j] if j < len(run.iterations) else None
        rows.append([str(j), v, _status(ro) if ro is not None else ""])
    if run.evaluation is not None:
        rows.append(["eval", run.evaluation.rms, _status(run.evaluation)])
    return f"Source: `{src}`.\n\n" + md_table(["iteration j", "RMS y_d - y [rad]", "status"], rows)


# ----------------------------------------------------------------------------------------------- (b) tracking


def draw_tracking(run: RunData, target: FigureBase, ctx: Context) -> None:
    """(b) y_d and y against time at the last trial and in the evaluation rollout; below, the last trial's error."""
    if run.y_d0 is None:
        raise SkipFigure("no /reference/y_d in the file")
    ros = tracking_rollouts(run)
    if not ros:
        raise SkipFigure("no rollout with an output y (no /iterations/<j>/y, no /evaluation/y)")
    yd = run.y_d0
    p = yd.shape[1]
    t_ref = run.t_ref if run.t_ref is not None else np.arange(len(yd), dtype=float)
    last = run.last if (run.last is not None and run.last.y is not None) else None
    n_ax = p + (1 if last is not None else 0)
    ratios = [2.6] * p + ([1.0] if last is not None else [])
    axs = np.atleast_1d(target.subplots(n_ax, 1, sharex=True, gridspec_kw=dict(height_ratios=ratios)))
    styles = {"eval": dict(color="tab:orange", ls="-", lw=1.1),
              "last": dict(color="tab:blue", ls="-", lw=2.4, alpha=0.6)}
    for i in range(p):
        ax = axs[i]
        ax.plot(t_ref, yd[:, i], color="black", ls=(0, (4, 2)), lw=0.9, label=r"$y_d$ (reference)", zorder=3)
        for ro in ros:
            y0 = ro.y0
            assert y0 is not None
            ax.plot(trial_time(ro, run, len(y0)), y0[:, i], label=f"$y$, {ro.label}",
                    **styles["eval" if ro.index is None else "last"])
        mark_events(ax, ros)
        span = (float(np.nanmin(yd[:, i])), float(np.nanmax(yd[:, i])))
        if clip_ylim(ax, [r.y0[:, i] for r in ros if r.y0 is not None], span):
            ctx.note("(b) y axis clipped to the reference range: a diverging rollout leaves it")
        ax.set_ylabel(output_label(run, i, p))
        legend(ctx, ax)
    if last is not None and last.y0 is not None:
        axe = cast(Axes, axs[p])
        y = last.y0
        n = min(len(y), len(yd))
        t = trial_time(last, run, len(y))[:n]
        for i in range(p):
            axe.plot(t, yd[:n, i] - y[:n, i], color="tab:blue" if p == 1 else None,
                     label=f"$y_d - y$, {last.label}" if p == 1 else f"output {i + 1}")
        axe.axhline(0, color="black", lw=0.5)
        mark_events(axe, [last])
        axe.set_ylabel(r"$y_d - y$ [rad]")
        clip_ylim(axe, [yd[:n] - y[:n]], (-finite_max(yd[:n]) * 0.05, finite_max(yd[:n]) * 0.05), factor=20)
        if p > 1:
            legend(ctx, axe, ncols=min(p, 3))
    axs[-1].set_xlabel("time t [s]")
    below = f", below: error at j = {last.index}" if last is not None else ""
    set_title(axs[0], ctx, run.name, "(b) tracking" + below)


_MATH_NAME = re.compile(r"[A-Za-z0-9_.]+")


def output_label(run: RunData, i: int, p: int) -> str:
    """The y label of output i: ``y = q_shoulder + q_elbow [rad]`` with the joint angles as subscripted q's in
    math text when every joint name can be one (letters, digits, ``_`` and ``.``), else as plain text; just
    ``y [rad]`` when the sum is too long for the axis or unknown."""
    expr = run.output_expr(i)
    names = run.joint_names or []
    if expr and all(_MATH_NAME.fullmatch(n) for n in names):
        math = re.sub(r"q_([A-Za-z0-9_.]+)", lambda m: r"q_\mathrm{" + m.group(1).replace("_", r"\_") + "}", expr)
        sub = sum(len(m.group(1)) for m in re.finditer(r"q_([A-Za-z0-9_.]+)", expr))
        if len(expr) - 0.35 * sub <= 26:  # subscripts are about two thirds the width of the text
            return f"$y{'' if p == 1 else f'_{i + 1}'} = {math}$ [rad]"
    lab = f"y{'' if p == 1 else f'$_{i + 1}$'}"
    return f"{lab} = {plain(expr)} [rad]" if expr and len(expr) <= 26 else f"{lab} [rad]"


def table_tracking(run: RunData) -> str:
    yd = run.y_d0
    if yd is None:
        return ""
    rows: list[list] = []
    p = yd.shape[1]
    ros = tracking_rollouts(run)
    for ro in ros:
        y = ro.y0
        assert y is not None
        n = min(len(y), len(yd))
        for i in range(p):
            e = yd[:n, i] - y[:n, i]
            fin = np.isfinite(e)
            yT = last_finite(y[:n, i:i + 1])
            rows.append([ro.label, f"y{i + 1}" if p > 1 else "y", float(yd[-1, i]),
                         float(yT[0]) if yT is not None else np.nan,
                         float(np.sqrt(np.mean(e[fin] ** 2))) if fin.all() else np.nan, finite_max(e),
                         _stopped(ro) if ro.diverged else "ok"])
    txt = ""
    exprs = [run.output_expr(i) for i in range(p)]
    if any(exprs):
        txt = "Output: " + "; ".join(f"y{i + 1 if p > 1 else ''} = {e}" for i, e in enumerate(exprs) if e) + ". "
    dists = [dist_text(run, d) for ro in ros for d in disturbances(ro)]
    if dists:
        txt += "Disturbances (dotted lines): " + "; ".join(sorted(set(dists))) + ". "
    return txt + "\n\n" + md_table(["rollout", "output", "y_d(T) [rad]", "y(T) [rad] (last finite)",
                                    "RMS y_d - y [rad]", "max abs(y_d - y) [rad]", "status"], rows)


# ----------------------------------------------------------------------------------------------- (c) joints


def _joint_rollouts(run: RunData) -> list[RolloutData]:
    return [r for r in (run.last, run.evaluation) if r is not None and r.q is not None]


def draw_joints(run: RunData, target: FigureBase, ctx: Context) -> None:
    """(c) every joint angle against time, actuated solid and passive dashed; last trial and evaluation."""
    ros = _joint_rollouts(run)
    if not ros:
        raise SkipFigure("no joint angles q in the file (no /iterations/<j>/q, no /evaluation/q)")
    axs = np.atleast_1d(target.subplots(len(ros), 1, sharex=True))
    colors = matplotlib.rcParams["axes.prop_cycle"].by_key()["color"]
    span = (float(np.nanmin(run.y_d0)), float(np.nanmax(run.y_d0))) if run.y_d0 is not None else None
    for ax, ro in zip(axs, ros):
        q = np.asarray(ro.q, float)
        t = trial_time(ro, run, len(q))
        for i in range(q.shape[1]):
            nm = run.joint_names[i] if i < len(run.joint_names) else f"q{i + 1}"
            ax.plot(t, q[:, i], color=colors[i % len(colors)], ls="-" if nm in run.actuated else "--",
                    label=joint_label(run, i))
        mark_events(ax, [ro])
        if clip_ylim(ax, [q], span):
            ctx.note(f"(c) {ro.label}: y axis clipped, a diverging rollout leaves the plotted range")
        ax.set_ylabel("joint angle [rad]")
        ax.text(0.01, 0.97, ro.label, transform=ax.transAxes, va="top", ha="left",
                bbox=dict(boxstyle="round,pad=0.2", fc="white", ec="0.7", alpha=0.85))
        if len(t) > 1 and np.isfinite([t[0], t[-1]]).all():
            ax.set_xlim(t[0], t[-1])
    figure_legend(target, axs)
    axs[-1].set_xlabel("time t [s]")
    set_title(axs[0], ctx, run.name, "(c) joint angles")


def table_joints(run: RunData) -> str:
    rows: list[list] = []
    for ro in _joint_rollouts(run):
        q = np.asarray(ro.q, float)
        qT = last_finite(q)
        for i in range(q.shape[1]):
            rows.append([ro.label, joint_label(run, i), float(qT[i]) if qT is not None else np.nan,
                         finite_max(q[:, i])])
    return md_table(["rollout", "joint", "q(T) [rad] (last finite)", "max abs(q) [rad]"], rows)


# ----------------------------------------------------------------------------------------------- (d) input


def _input_trials(run: RunData) -> list[RolloutData]:
    return [r for r in run.iterations if r.u is not None]


def _m(run: RunData) -> int:
    its = _input_trials(run)
    u = columns(its[0].u) if its else None
    return 1 if u is None else u.shape[1]


def _clip_outliers(ax: Axes, arrays: list[np.ndarray], ctx: Context) -> None:
    vals = np.concatenate([np.asarray(x, float).ravel() for x in arrays]) if arrays else np.zeros(0)
    vals = vals[np.isfinite(vals)]
    if vals.size:
        med = float(np.median(np.abs(vals))) + 1e-9
        q98 = float(np.quantile(np.abs(vals), 0.98))
        if np.abs(vals).max() > 20 * max(q98, med):
            ax.set_ylim(-1.2 * q98, 1.2 * q98)
            ctx.note("(d) y axis clipped: a diverging rollout's input leaves the plotted range")


def draw_input(run: RunData, target: FigureBase, ctx: Context) -> None:
    """(d) u_j(t) of every trial (colour ramp by j); u and u_ff of the last trial and the evaluation; u_fb of both on
    its own axis (it is small beside u)."""
    its = _input_trials(run)
    if not its:
        raise SkipFigure("no input u in the file (no /iterations/<j>/u)")
    m = _m(run)
    last = its[-1]
    ev = run.evaluation if run.evaluation is not None and run.evaluation.u is not None else None
    axs = np.atleast_1d(target.subplots(3 * m, 1, sharex=True, gridspec_kw=dict(height_ratios=[1.4, 1.2, 0.9] * m)))
    norm = Normalize(vmin=its[0].index or 0, vmax=max(last.index or 0, (its[0].index or 0) + 1))
    cmap = matplotlib.colormaps["viridis"]
    act = run.actuated
    for i in range(m):
        ax, ax2, ax3 = axs[3 * i], axs[3 * i + 1], axs[3 * i + 2]
        ulab = "u" if m == 1 else f"u$_{i + 1}$"
        for r in its:
            u = columns(r.u)
            assert u is not None
            lab = f"j = {r.index}" if r is its[0] or r is last else None
            ax.plot(trial_time(r, run, len(u)), u[:, i], color=cmap(norm(r.index if r.index is not None else 0)),
                    lw=0.9, label=lab)
        mark_events(ax, its)
        ax.set_ylabel("$u_j$ [N m]" if m == 1 else f"{ulab}$_{{,j}}$ [N m]")
        ramp = len(its) > 2  # a colour bar names the trials
        if ramp:
            cb = target.colorbar(matplotlib.cm.ScalarMappable(norm=norm, cmap=cmap), ax=ax, pad=0.01, fraction=0.05,
                                 aspect=10)
            cb.set_label("trial j")
            cb.locator = matplotlib.ticker.MaxNLocator(integer=True, nbins=4)
            cb.update_ticks()
        else:
            legend(ctx, ax, ncols=2)
        _clip_outliers(ax, [np.asarray(r.u, float) for r in its], ctx)
        u = columns(last.u)
        assert u is not None
        t = trial_time(last, run, len(u))
        ax2.plot(t, u[:, i], color="black", label="$u$ = $u_{ff}$ + $u_{fb}$")
        parts = [u]
        uff = columns(last.u_ff)
        if uff is not None:
            ax2.plot(t, uff[:, i], color="tab:green", ls="--", label="$u_{ff}$ (feedforward)")
            parts.append(uff)
        ufb = columns(last.u_fb)
        if ufb is not None:
            ax3.plot(t, ufb[:, i], color="tab:purple", label="$u_{fb}$ (feedback)")
        if ev is not None:
            uev = columns(ev.u)
            assert uev is not None
            ax2.plot(trial_time(ev, run, len(uev)), uev[:, i], color="tab:orange", lw=0.9, label="$u$, evaluation")
            parts.append(uev)
            fev = columns(ev.u_fb)
            if fev is not None:
                ax3.plot(trial_time(ev, run, len(fev)), fev[:, i], color="tab:orange", lw=0.9,
                         label="$u_{fb}$, evaluation")
        mark_events(ax2, [last] + ([ev] if ev is not None else []))
        mark_events(ax3, [last] + ([ev] if ev is not None else []), label=False)
        ax2.set_ylabel(f"{ulab}, j = {last.index} [N m]")
        ax3.set_ylabel("$u_{fb}$ [N m]" if m == 1 else f"$u_{{fb,{i + 1}}}$ [N m]")
        ax3.axhline(0, color="black", lw=0.5)
        legend(ctx, ax2)
        legend(ctx, ax3, always=True)
        _clip_outliers(ax2, parts, ctx)
    t_last = last.t
    if t_last is not None and len(t_last) > 1 and np.isfinite([t_last[0], t_last[-1]]).all():
        axs[-1].set_xlim(t_last[0], t_last[-1])
    set_title(axs[0], ctx, run.name, "(d) learned input" + (f" (actuated: {', '.join(act)})" if act else ""))
    axs[-1].set_xlabel("time t [s]")


def table_input(run: RunData) -> str:
    rows: list[list] = []
    for r in _input_trials(run) + ([run.evaluation] if run.evaluation is not None and run.evaluation.u is not None
                                   else []):
        uT = last_finite(r.u)
        rows.append([str(r.index) if r.index is not None else "eval", finite_max(r.u), finite_max(r.u_ff),
                     finite_max(r.u_fb), ", ".join(f"{v:.4g}" for v in uT) if uT is not None else "-"])
    return md_table(["iteration j", "max abs(u) [N m]", "max abs(u_ff) [N m]", "max abs(u_fb) [N m]", "u(T) [N m]"],
                    rows)


# ----------------------------------------------------------------------------------------------- (e) eigenvalues

EIG_SETS: list[tuple[str, str, dict[str, Any]]] = [
            ("eig_open", "open loop", dict(marker="x", color="tab:red", ms=6, mew=1.3, ls="none")),
            ("eig_closed", "closed loop, law (4)", dict(marker="o", mfc="none", color="tab:blue", ms=6, mew=1.2,
                                                        ls="none")),
            ("eig_closed_linear_counterpart", "closed loop, linear counterpart",
             dict(marker="+", color="tab:green", ms=7, mew=1.2, ls="none"))]


def _need_stability(run: RunData) -> None:
    if run.stability is None:
        raise SkipFigure("no /stability group in the file (written by the stability analysis)")


def stability_summary(run: RunData) -> str:
    """``open loop 1 unstable, stabilizable; closed stable`` from /stability (empty when nothing is known)."""
    info = []
    nu = stability_array(run, "n_unstable")
    if nu is not None:
        info.append(f"open loop {int(nu)} unstable")
    sb = stability_array(run, "stabilizable")
    if sb is not None:
        info.append("stabilizable" if bool(sb) else "not stabilizable")
    sc = stability_array(run, "stable_closed")
    ec = stability_array(run, "eig_closed")
    if sc is None and ec is not None and np.size(ec):
        sc = np.array(bool((ec.astype(complex).real < 0).all()))
    text = ", ".join(info)
    if sc is not None:
        text += ("; " if text else "") + "closed " + ("stable" if bool(sc) else "UNSTABLE")
    return text


def draw_eigenvalues(run: RunData, target: FigureBase, ctx: Context) -> None:
    """(e) open- and closed-loop eigenvalues at the final equilibrium, with the imaginary axis."""
    _need_stability(run)
    have = [(k, lab, st) for k, lab, st in EIG_SETS if _present(stability_array(run, k))]
    if not have:
        raise SkipFigure("/stability has none of eig_open, eig_closed, eig_closed_linear_counterpart")
    missing = [k for k, _, _ in EIG_SETS if k not in [h[0] for h in have]]
    if missing:
        ctx.note(f"(e) not in /stability, not drawn: {', '.join(missing)}")
    ax = target.subplots(1, 1)
    allv = []
    for k, lab, st in have:
        ev = np.asarray(stability_array(run, k)).astype(complex).ravel()
        allv.append(ev)
        ax.plot(ev.real, ev.imag, label=lab, **st)
    vals = np.concatenate(allv)
    vals = vals[np.isfinite(vals)]
    re_ = vals.real if vals.size else np.array([-1.0, 1.0])
    im_ = vals.imag if vals.size else np.array([-1.0, 1.0])
    span = max(np.abs(re_).max(), np.abs(im_).max(), 1e-3)
    symlog = symlog_axis(ax, re_, "x", decades=2.5, most=8.0)  # (e) is about the sign: keep the decades to 0
    if symlog:
        ctx.note(f"(e) symmetric-log real axis: the eigenvalues span more than 2.5 decades (linear within +-{symlog:g} "
                 "1/s)")
    else:
        xr = (min(re_.min(), 0.0), max(re_.max(), 0.0))
        pad = 0.12 * max(xr[1] - xr[0], 1e-3)
        ax.set_xlim(xr[0] - pad, xr[1] + pad)
    lin_im = symlog_axis(ax, im_, "y", decades=2.0, pad=0.12, symmetric=True, floor=1e-2)
    if lin_im:
        ctx.note(f"(e) symmetric-log imaginary axis: a fast mode would flatten the others onto zero (linear within "
                 f"+-{lin_im:g} 1/s)")
    else:
        yr = max(np.abs(im_).max(), 0.5 if symlog else 0.15 * span)  # on a symlog axis the span says nothing
        ax.set_ylim(-1.25 * yr, 1.25 * yr)
    ax.axvspan(0, ax.get_xlim()[1], color="tab:red", alpha=0.08, lw=0)
    ax.axvline(0, color="black", lw=1.0, label=r"stability boundary, Re $\lambda$ = 0")
    ax.axhline(0, color="0.5", lw=0.5)
    ax.set_xlabel(r"Re $\lambda$ [1/s]")
    ax.set_ylabel(r"Im $\lambda$ [1/s]")
    info = stability_summary(run)
    set_title(ax, ctx, run.name, "(e) eigenvalues at the equilibrium" + (f"\n{info}" if info else ""))
    ax.text(0.985, 0.03, "unstable", transform=ax.transAxes, rotation=90, ha="right", va="bottom", color="tab:red")
    legend(ctx, ax, always=True)


def table_eigenvalues(run: RunData) -> str:
    st = run.stability or {}
    lines: list[list] = []
    for k in ("q_eq", "u_eq", "residual", "n_unstable", "stabilizable", "n_unstable_closed", "stable_closed",
              "closed_loop_agreement"):
        v = st.get(k)
        if v is not None:
            lines.append([k, ", ".join(fmt(x) for x in np.atleast_1d(v))])
    for k in ("guess_source", "notes"):
        v = st.get(f"attr:{k}")
        if v is not None:
            v = as_text(v)
            try:
                v = "; ".join(json.loads(v)) if k == "notes" else v
            except (ValueError, TypeError):
                pass
            if v:
                lines.append([k, v])
    tab = md_table(["quantity", "value"], lines) if lines else ""
    cols = [k for k in ("eig_open", "eig_closed", "eig_closed_linear_counterpart") if st.get(k) is not None]
    if cols:
        evs = [np.sort_complex(np.asarray(st[k]).astype(complex).ravel()) for k in cols]
        rows = []
        for i in range(max(len(e) for e in evs)):
            rows.append([str(i + 1)] + [(f"{e[i].real:.4g} {'+' if e[i].imag >= 0 else '-'} {abs(e[i].imag):.4g}i"
                                         if i < len(e) else "") for e in evs])
        tab += "\n\nEigenvalues [1/s] (sorted by real part):\n\n" + md_table(["#"] + cols, rows)
    return tab


# ----------------------------------------------------------------------------------------------- (f) stiffness


def draw_stiffness(run: RunData, target: FigureBase, ctx: Context) -> None:
    """(f) entries of the open- and closed-loop stiffness K, and ||K_open - K_closed||_2 against kappa."""
    _need_stability(run)
    Ko, Kc = stability_array(run, "K_open"), stability_array(run, "K_closed")
    dist = stability_array(run, "stiffness_distance")
    if Ko is None and Kc is None and dist is None:
        raise SkipFigure("/stability has none of K_open, K_closed, stiffness_distance")
    kappa, _ = run.kappa()
    if kappa is None:
        ctx.note("(f) no kappa in /stability or /config_resolved: bound not drawn")
    if dist is None and Ko is not None and Kc is not None and np.shape(Ko) == np.shape(Kc):
        dist = np.asarray(np.linalg.norm(np.atleast_2d(Ko).astype(float) - np.atleast_2d(Kc).astype(float), 2))
        ctx.note("(f) stiffness_distance not in /stability: computed as ||K_open - K_closed||_2")
    mats = [(K, lab, c) for K, lab, c in ((Ko, "open loop $K_{open}$", "tab:red"),
                                          (Kc, "closed loop $K_{closed}$", "tab:blue")) if K is not None]
    if mats:
        ax, axd = target.subplots(2, 1, gridspec_kw=dict(height_ratios=[3, 1]))
    else:
        ax, axd = None, target.subplots(1, 1)
        ctx.note("(f) K_open and K_closed not in /stability: only the distance is drawn")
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
            ctx.note("(f) n > 3: only the diagonal stiffness entries are drawn (full matrices in index.md)")
        x = np.arange(len(idx))
        w = 0.8 / len(mats)
        for k, (K, lab, c) in enumerate(mats):
            K2 = np.atleast_2d(np.asarray(K, float))
            ax.bar(x + (k - (len(mats) - 1) / 2) * w, [K2[a, b] for a, b in idx], w, color=c, alpha=0.85, label=lab)
        ax.axhline(0, color="black", lw=0.6)
        ax.set_xticks(x)
        ax.set_xticklabels(labels)
        ax.set_ylabel("stiffness entry [N m/rad]")
        ax.grid(True, axis="y")
        ax.grid(False, axis="x")
        set_title(ax, ctx, run.name, "(f) open- vs closed-loop stiffness")
        legend(ctx, ax)
    else:
        set_title(axd, ctx, run.name, "(f) stiffness change")
    d = float(np.asarray(dist, float).ravel()[0]) if dist is not None else np.nan
    ok_ = stability_array(run, "stiffness_ok")
    ok = bool(ok_) if ok_ is not None else (d <= kappa if kappa is not None and np.isfinite(d) else None)
    if np.isfinite(d):
        axd.barh([0], [d], 0.5, color="tab:green" if ok else ("tab:red" if ok is False else "0.5"),
                 label=r"$\|K_{open} - K_{closed}\|_2$")
        rel = "" if kappa is None else (r" $\leq$ " if d <= kappa else " > ") + fr"$\kappa$ = {kappa:g}"
        verdict = "" if ok is None else (": within the bound" if ok else ": exceeds the bound")
        line = fr"$\|K_{{open}} - K_{{closed}}\|_2$ = {d:.3g}{rel}{verdict}"
        if ctx.style.titles and not ctx.panel:
            axd.set_title(line if ax is not None else axd.get_title() + "\n" + line)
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


def table_stiffness(run: RunData) -> str:
    st = run.stability or {}
    out = []
    for k in ("K_open", "K_closed"):
        K = st.get(k)
        if K is None:
            continue
        K = np.atleast_2d(np.asarray(K, float))
        names = run.joint_names if len(run.joint_names) == K.shape[1] else [f"q{i + 1}" for i in range(K.shape[1])]
        rows = [[names[i] if i < len(names) else str(i)] + list(K[i]) for i in range(K.shape[0])]
        out.append(f"`{k}` [N m/rad]:\n\n" + md_table([""] + names, rows))
    kappa, ksrc = run.kappa()
    d = run.stiffness_distance()
    rows2 = [["stiffness_distance [N m/rad]", fmt(d) if np.isfinite(d) else "-"],
             ["kappa", f"{kappa:g} ({ksrc})" if kappa is not None else "-"],
             ["stiffness_ok", fmt(bool(st["stiffness_ok"])) if st.get("stiffness_ok") is not None else "-"]]
    out.append(md_table(["quantity", "value"], rows2))
    return "\n\n".join(out)


# ----------------------------------------------------------------------------------------------- the list

def _h_tracking(run: RunData) -> float:
    p = run.y_d0.shape[1] if run.y_d0 is not None else 1
    return 3.2 if p == 1 else 1.6 + 1.3 * p


def _h_input(run: RunData) -> float:
    m = _m(run)
    return 4.4 if m == 1 else 1.2 + 2.6 * m


RUN_FIGURES: list[RunFigure] = [
    RunFigure("a_rms", "(a) RMS error against iteration", draw_rms, lambda run: 2.4, table_rms),
    RunFigure("b_tracking", "(b) output tracking, last trial and evaluation rollout", draw_tracking, _h_tracking,
              table_tracking),
    RunFigure("c_joints", "(c) joint angles", draw_joints,
              lambda run: 2.5 if len(_joint_rollouts(run)) == 1 else 3.8, table_joints),
    RunFigure("d_input", "(d) learned input", draw_input, _h_input, table_input),
    RunFigure("e_eigenvalues", "(e) eigenvalues at the final equilibrium", draw_eigenvalues, lambda run: 2.9,
              table_eigenvalues),
    RunFigure("f_stiffness", "(f) open- vs closed-loop stiffness", draw_stiffness,
              lambda run: 3.0 if (stability_array(run, "K_open") is not None
                                  or stability_array(run, "K_closed") is not None) else 1.5,
              table_stiffness),
]
FIGURES = {spec.key: spec for spec in RUN_FIGURES}


def plot_rms(run: RunData, ctx: Context | None = None) -> Figure:
    return FIGURES["a_rms"].figure(run, ctx)


def plot_tracking(run: RunData, ctx: Context | None = None) -> Figure:
    return FIGURES["b_tracking"].figure(run, ctx)


def plot_joints(run: RunData, ctx: Context | None = None) -> Figure:
    return FIGURES["c_joints"].figure(run, ctx)


def plot_input(run: RunData, ctx: Context | None = None) -> Figure:
    return FIGURES["d_input"].figure(run, ctx)


def plot_eigenvalues(run: RunData, ctx: Context | None = None) -> Figure:
    return FIGURES["e_eigenvalues"].figure(run, ctx)


def plot_stiffness(run: RunData, ctx: Context | None = None) -> Figure:
    return FIGURES["f_stiffness"].figure(run, ctx)


FIG1_PANELS = ("a_rms", "b_tracking", "c_joints", "d_input")


def draw_fig1(run: RunData, target: FigureBase, ctx: Context) -> None:
    """Fig. 1 (a)-(d) in one figure, two columns wide: each panel as its own figure draws it, lettered."""
    cells = np.asarray(target.subfigures(2, 2, height_ratios=[1.0, 1.45], wspace=0.03, hspace=0.03),
                       dtype=object).ravel()
    sub_ctx = ctx.sub()
    drawn = 0
    if ctx.style.titles:
        target.suptitle(f"{plain(run.name)}: {trials_text(run)}")
    for key, sub in zip(FIG1_PANELS, cells):
        try:
            FIGURES[key].draw(run, sub, sub_ctx)
        except SkipFigure as exc:
            sub.text(0.5, 0.5, f"({key[0]}) not drawn: {exc}", ha="center", va="center", wrap=True)
            continue
        drawn += 1
        sub.suptitle(f"({key[0]})", x=0.01, ha="left", fontweight="bold")  # laid out: never over a label
    if not drawn:
        raise SkipFigure("none of the panels (a)-(d) can be drawn")


FIG1 = RunFigure("fig1", "Fig. 1 (a)-(d) combined, two columns wide", draw_fig1, lambda run: 6.4,
                 lambda run: "", width=WIDE, single=False)


def plot_fig1(run: RunData, ctx: Context | None = None) -> Figure:
    """The combined Fig. 1 (a)-(d), 7.16 in wide (both columns of a paper)."""
    return FIG1.figure(run, ctx)
