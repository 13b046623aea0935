"""Comparison of several run files (``ilcrun report A.h5 B.h5 ...``): figures labelled by run name and a table.

:data:`COMPARE_FIGURES` is the list of figure specs: RMS against trial for every run (the evaluation rollouts in
their own panel), the output of each run's last trial and evaluation overlaid, the input of both overlaid, and the
closed-loop eigenvalues beside the stiffness distance against kappa. :func:`compare_table` is the Markdown table:
final RMS, evaluation RMS, trials to tolerance, stiffness distance and the certificate's verdict per run.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass

import matplotlib
import matplotlib.ticker
import numpy as np
from matplotlib.figure import Figure, FigureBase

from ilcrun.report.index import md_table
from ilcrun.report.run_figures import columns, mark_events, stability_array, trial_time, trials_text
from ilcrun.report.style import (
    WIDE,
    WIDTH,
    Context,
    SkipFigure,
    figure_legend,
    finish,
    new_figure,
    plain,
    symlog_axis,
)
from ilcrun.results.views import RunData

TOL = 0.002  # rad: the RMS tolerance of "trials to tolerance" (the paper's final RMS, the sweeps' default tol)


def run_labels(runs: Sequence[RunData]) -> list[str]:
    """The runs' names; where two share a name, the file stem is added."""
    names = [r.name for r in runs]
    return [f"{n} ({r.path.stem})" if names.count(n) > 1 else n for n, r in zip(names, runs)]


def _numbered(labels: Sequence[str]) -> list[str]:
    return [f"{k}. {plain(lab)}" for k, lab in enumerate(labels, 1)]


def _colors(n: int) -> list[str]:
    cyc = matplotlib.rcParams["axes.prop_cycle"].by_key()["color"]
    return [cyc[i % len(cyc)] for i in range(n)]


DrawMany = Callable[[Sequence[RunData], Sequence[str], FigureBase, Context], None]


@dataclass(frozen=True)
class CompareFigure:
    key: str
    caption: str
    draw: DrawMany
    width: float
    height: float

    def figure(self, runs: Sequence[RunData], labels: Sequence[str], ctx: Context | None = None) -> Figure:
        ctx = ctx if ctx is not None else Context()
        rows = len(runs) if max(len(x) for x in _numbered(labels)) > 24 else (len(runs) + 1) // 2
        with ctx.rc():
            room = 0.16 * (rows + 1)
            fig = new_figure(ctx, self.width, self.height + room)  # room for the legend below
            self.draw(runs, labels, fig, ctx)
            if not ctx.style.size and fig.legends:  # fewer columns than guessed (to fit the width): a taller figure
                renderer = fig.canvas.get_renderer()  # type: ignore[attr-defined]
                need = max(leg.get_window_extent(renderer).height for leg in fig.legends) / fig.dpi
                if need > room:
                    fig.set_figheight(fig.get_figheight() + need - room)
            return finish(fig, ctx)


def _title(fig: FigureBase, ctx: Context, text: str) -> None:
    if ctx.style.titles:
        fig.suptitle(text)


def draw_rms(runs: Sequence[RunData], labels: Sequence[str], fig: FigureBase, ctx: Context) -> None:
    """RMS of y_d - y against the trial for every run; each run's evaluation RMS in the panel on the right."""
    have = [(r, lab, c) for r, lab, c in zip(runs, _numbered(labels), _colors(len(runs))) if r.rms()[0].size]
    if not any(np.isfinite(r.rms()[0]).any() for r, _, _ in have):
        raise SkipFigure("no run has a finite RMS value")
    ax, axe = fig.subplots(1, 2, gridspec_kw=dict(width_ratios=[5, 1.3], wspace=0.03), sharey=True)
    for k, (r, lab, c) in enumerate(have):
        rms = r.rms()[0]
        ax.plot(np.arange(rms.size), rms, "o-", color=c, ms=3, label=lab)
        ev = r.evaluation_rms if np.isfinite(r.evaluation_rms) else (r.evaluation.rms if r.evaluation else np.nan)
        if np.isfinite(ev) and ev > 0:
            axe.plot([k], [ev], "s", color=c, ms=5)
    ax.set_yscale("log")
    ax.set_xlabel("trial j")
    ax.set_ylabel(r"RMS of $y_d - y$ [rad]")
    ax.xaxis.set_major_locator(matplotlib.ticker.MaxNLocator(integer=True, nbins=8))
    ax.axhline(TOL, color="0.4", ls=":", lw=0.9)
    ax.text(0.0, TOL, f" {TOL:g} rad", transform=ax.get_yaxis_transform(), va="bottom", ha="left", color="0.3")
    axe.set_xticks(range(len(have)))
    axe.set_xticklabels([str(k + 1) for k in range(len(have))])
    axe.set_xlim(-0.6, len(have) - 0.4)
    axe.set_xlabel("evaluation\n(run #)")
    axe.tick_params(labelleft=False)
    figure_legend(fig, [ax])
    _title(fig, ctx, "RMS tracking error per trial")


def _overlay(runs: Sequence[RunData], labels: Sequence[str], fig: FigureBase, ctx: Context, what: str) -> None:
    axs = fig.subplots(2, 1, sharex=True)
    drawn = 0
    for which, ax in zip(("last", "evaluation"), axs):
        ref_drawn = False
        for r, lab, c in zip(runs, _numbered(labels), _colors(len(runs))):
            ro = r.last if which == "last" else r.evaluation
            if ro is None:
                continue
            if what == "y":
                y = ro.y0
                if y is None:
                    continue
                if not ref_drawn and r.y_d0 is not None:
                    t_ref = r.t_ref if r.t_ref is not None else np.arange(len(r.y_d0), dtype=float)
                    ax.plot(t_ref, r.y_d0[:, 0], color="black", ls=(0, (4, 2)), lw=0.9, label=r"$y_d$", zorder=3)
                    ref_drawn = True
                ax.plot(trial_time(ro, r, len(y)), y[:, 0], color=c, lw=1.0, label=lab)
            else:
                u = columns(ro.u)
                if u is None:
                    continue
                ax.plot(trial_time(ro, r, len(u)), u[:, 0], color=c, lw=1.0, label=lab)
            drawn += 1
        ax.text(0.01, 0.97, "last trial" if which == "last" else "evaluation", transform=ax.transAxes, va="top",
                ha="left", bbox=dict(boxstyle="round,pad=0.2", fc="white", ec="0.7", alpha=0.85))
        ax.set_ylabel("$y$ [rad]" if what == "y" else "$u$ [N m]")
        mark_events(ax, [ro for ro in (r.last if which == "last" else r.evaluation for r in runs) if ro is not None],
                    label=False)
    figure_legend(fig, axs)
    if not drawn:
        raise SkipFigure(f"no run has {'an output y' if what == 'y' else 'an input u'} in its last trial or evaluation")
    axs[-1].set_xlabel("time t [s]")
    if any(_several(r) for r in runs):
        ctx.note("comparison: only the first output / input of each run is drawn")
    _title(fig, ctx, ("output" if what == "y" else "input") + ": last trial and evaluation of each run")


def _several(r: RunData) -> bool:
    u = columns(r.last.u) if r.last is not None else None
    return (r.y_d0 is not None and r.y_d0.shape[1] > 1) or (u is not None and u.shape[1] > 1)


def draw_tracking(runs: Sequence[RunData], labels: Sequence[str], fig: FigureBase, ctx: Context) -> None:
    _overlay(runs, labels, fig, ctx, "y")


def draw_input(runs: Sequence[RunData], labels: Sequence[str], fig: FigureBase, ctx: Context) -> None:
    _overlay(runs, labels, fig, ctx, "u")


def draw_stability(runs: Sequence[RunData], labels: Sequence[str], fig: FigureBase, ctx: Context) -> None:
    """Closed-loop eigenvalues of every run (open loop once per distinct set) beside the stiffness distances."""
    with_st = [(r, lab, c) for r, lab, c in zip(runs, _numbered(labels), _colors(len(runs))) if r.stability is not None]
    if not with_st:
        raise SkipFigure("no run has a /stability group")
    axl, axr = fig.subplots(1, 2, gridspec_kw=dict(width_ratios=[1.4, 1]))
    opened: list[np.ndarray] = []
    drawn: list[np.ndarray] = []
    for k, (r, lab, c) in enumerate(with_st):
        eo = stability_array(r, "eig_open")
        if eo is not None and np.size(eo):
            eo = np.asarray(eo).astype(complex).ravel()
            if not any(len(o) == len(eo) and np.allclose(np.sort_complex(o), np.sort_complex(eo)) for o in opened):
                axl.plot(eo.real, eo.imag, "x", color="0.3", ms=6, mew=1.2, ls="none",
                         label="open loop" if not opened else None)
                opened.append(eo)
                drawn.append(eo)
        ec = stability_array(r, "eig_closed")
        if ec is not None and np.size(ec):
            ec = np.asarray(ec).astype(complex).ravel()
            drawn.append(ec)
            ms = max(3.0, 10.0 - 1.6 * k)  # concentric rings: runs with the same eigenvalues stay visible
            axl.plot(ec.real, ec.imag, "o", mfc="none", color=c, ms=ms, mew=1.1, ls="none", label=lab)
    axl.axvline(0, color="black", lw=1.0)
    axl.axhline(0, color="0.5", lw=0.5)
    ev = np.concatenate(drawn) if drawn else np.zeros(0, complex)
    ev = ev[np.isfinite(ev)]
    # One fast mode (a stiff joint's 3140i) on linear axes sets the scale and flattens every other eigenvalue onto
    # zero: each axis whose magnitudes span more than two decades is symmetric-log instead (linear near zero, so
    # the sign and the imaginary axis stay where they are), and the note says so.
    logs = []
    for name, vals, sym, floor in (("real", ev.real, False, 1e-3), ("imaginary", ev.imag, True, 1e-2)):
        lin = symlog_axis(axl, vals, "x" if name == "real" else "y", decades=2.0, pad=0.1, symmetric=sym, floor=floor)
        if lin:
            logs.append(f"{name} (linear within +-{lin:g} 1/s)")
    if logs:
        fast = ev[np.argmax(np.abs(ev))] if ev.size else 0j
        ctx.note("comparison stability: symmetric-log " + " and ".join(logs) + " axis; the fastest eigenvalue, "
                 f"{fast.real:.4g} {'+' if fast.imag >= 0 else '-'} {abs(fast.imag):.4g}i 1/s, would flatten the "
                 "others onto zero on a linear axis")
    axl.set_xlabel(r"Re $\lambda$ [1/s]")
    axl.set_ylabel(r"Im $\lambda$ [1/s]")
    figure_legend(fig, [axl], ncols=3)
    d = [r.stiffness_distance() for r, _, _ in with_st]
    ys = np.arange(len(with_st))[::-1]
    axr.barh(ys, [v if np.isfinite(v) else 0.0 for v in d], 0.6, color=[c for _, _, c in with_st])
    kappas = {k for k in (r.kappa()[0] for r, _, _ in with_st) if k is not None}
    for kap in sorted(kappas):
        axr.axvline(kap, color="black", ls="--", lw=1.1)
        axr.text(kap, 1.0, fr" $\kappa$ = {kap:g}", transform=axr.get_xaxis_transform(), va="bottom", ha="center")
    axr.set_yticks(ys)
    axr.set_yticklabels([lab.split(".")[0] for _, lab, _ in with_st])
    axr.set_ylabel("run #")
    axr.set_xlabel(r"$\|K_{open} - K_{closed}\|_2$ [N m/rad]")
    axr.grid(False, axis="y")
    right = float(max([v for v in d if np.isfinite(v)] + [float(k) for k in kappas] + [1e-3])) * 1.2
    axr.set_xlim(0, right)
    _title(fig, ctx, "closed-loop eigenvalues and stiffness change")


COMPARE_FIGURES: list[CompareFigure] = [
    CompareFigure("compare_rms", "RMS error against trial, every run", draw_rms, WIDTH, 2.4),
    CompareFigure("compare_tracking", "output of each run's last trial and evaluation", draw_tracking, WIDTH, 3.4),
    CompareFigure("compare_input", "input of each run's last trial and evaluation", draw_input, WIDTH, 3.4),
    CompareFigure("compare_stability", "closed-loop eigenvalues (symmetric-log axes where they span more than two "
                  "decades, see the notes) and stiffness distance against kappa", draw_stability, WIDE, 2.4),
]


def compare_table(runs: Sequence[RunData], labels: Sequence[str]) -> str:
    """One row per run, every number read from its file."""
    rows = []
    for k, (r, lab) in enumerate(zip(runs, labels), 1):
        to_tol = r.trials_to_tol(TOL)
        kappa = r.kappa()[0]
        rows.append([str(k), lab.replace("|", "/"), f"`{r.path.name}`", r.status, trials_text(r), r.final_rms(),
                     r.evaluation_rms if np.isfinite(r.evaluation_rms) else (r.evaluation.rms if r.evaluation else
                                                                             np.nan),
                     str(to_tol) if to_tol is not None else "not reached", r.stiffness_distance(),
                     f"{kappa:g}" if kappa is not None else "-", r.verdict or "-"])
    return (f"Trials to tolerance: the first trial j with RMS <= {TOL:g} rad. Verdict: the convergence certificate's "
            "(`/diagnostics` attr `verdict`).\n\n"
            + md_table(["#", "run", "file", "status", "trials", "final RMS [rad]", "evaluation RMS [rad]",
                        "trials to tolerance", "stiffness distance [N m/rad]", "kappa", "verdict"], rows))


def compare_header(runs: Sequence[RunData], labels: Sequence[str]) -> str:
    return f"# ilcrun report: comparison of {len(runs)} runs\n\n" + ", ".join(
        f"{k}. {lab} (`{r.path}`)" for k, (r, lab) in enumerate(zip(runs, labels), 1))
