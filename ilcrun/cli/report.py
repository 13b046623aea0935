"""``ilcrun report``: figures and an index.md for a result file (thin layer over :mod:`ilcrun.report`)."""

from __future__ import annotations

from enum import Enum
from pathlib import Path
from typing import Optional

import typer

from ilcrun.cli.common import console, err_console, fail, require_existing
from ilcrun.cli.signals import exit_code


class _Format(str, Enum):
    png = "png"
    pdf = "pdf"


class _StyleName(str, Enum):
    default = "default"
    paper = "paper"


_PARAGRAPHS = [
    "Draw the figures of a result file and an index.md that embeds them with numeric tables. "
    "Everything is read from the file (titles from its name, joint names from /model).",
    "Run file: (a) RMS error against trial (the evaluation rollout apart), (b) tracking y_d, y at the last trial and "
    "in the evaluation rollout, (c) joint angles (actuated solid, passive dashed), (d) learned input u_j for all j, "
    "u and u_ff of the last trial and the evaluation, u_fb on its own axis; with /stability also (e) open/closed-loop "
    "eigenvalues at the final equilibrium and (f) open/closed-loop stiffness against kappa. --combined adds Fig. 1 "
    "(a)-(d) in one two-column file, --animate a GIF of the arm moving (last trial and evaluation).",
    "Several run files: comparison figures labelled by run name (RMS against trial, the last trial's and the "
    "evaluation's output and input overlaid, eigenvalues beside the stiffness distance) and a comparison table.",
    "Sweep file: heatmaps (two varied axes) or line plots (one) of final RMS and trials to tolerance, one figure per "
    "pair of varied axes for more (others fixed at the best point); axes with one value are not drawn.",
    "Figures that cannot be drawn (diverged or incomplete runs, no /stability) are skipped; the command and index.md "
    "say which and why. Errors (missing, unreadable or non-ilcrun file, a sweep among several runs, a bad --size) "
    "are one line, exit code 2.",
]
_HELP = "\n\n".join(_PARAGRAPHS)


def parse_size(text: str) -> tuple[float, float]:
    """``--size W,H`` in inches (each 0.5-30)."""
    from ilcrun.report import ReportError

    parts = text.replace("x", ",").split(",")
    try:
        w, h = (float(p) for p in parts)
    except ValueError:
        raise ReportError(f"--size {text!r}: must be WIDTH,HEIGHT in inches, e.g. 3.5,2.5") from None
    if not (0.5 <= w <= 30 and 0.5 <= h <= 30):
        raise ReportError(f"--size {text!r}: width and height must be between 0.5 and 30 inches")
    return w, h


def register(app: typer.Typer) -> None:
    """Add the ``report`` command to the ilcrun app."""

    @app.command(help=_HELP)
    def report(
        results: list[Path] = typer.Argument(..., help="Result file(s) written by ilcrun: a run or a sweep .h5, or "
                                             "several run files to compare."),
        output: Optional[Path] = typer.Option(None, "-o", "--output", help="Folder for the figures and index.md "
                                              "(default: results/<file stem>/, results/compare_<stems>/ for several). "
                                              "Only fig_*.<format>, fig_arm.gif and index.md are written; nothing "
                                              "else there is touched."),
        fmt: _Format = typer.Option(_Format.png, "--format", help="Figure format (PNG at 150 dpi, or vector PDF).",
                                    case_sensitive=False),
        style: _StyleName = typer.Option(_StyleName.default, "--style", help="default (titles naming the "
                                         "experiment) or paper (no titles, serif fonts at paper sizes).",
                                         case_sensitive=False),
        size: Optional[str] = typer.Option(None, "--size", help="W,H: the size of every single figure in inches "
                                           "(default 3.5 wide, one paper column)."),
        combined: bool = typer.Option(False, "--combined", help="Also Fig. 1 (a)-(d) in one two-column file "
                                      "(fig_fig1)."),
        animate: bool = typer.Option(False, "--animate", help="Also a GIF of the arm moving (fig_arm.gif): the last "
                                     "trial and the evaluation side by side, 25 frames per simulated second."),
        quiet: bool = typer.Option(False, "-q", "--quiet", help="Print only the index.md path."),
    ) -> None:
        """Draw the figures of result files and an index.md with numeric tables (help: _HELP)."""
        for r in results:
            require_existing(r)
        from rich.markup import escape
        from rich.text import Text

        from ilcrun.errors import IlcrunError
        from ilcrun.report import make_comparison, make_report

        try:
            sz = parse_size(size) if size is not None else None
            if len(results) == 1:
                res = make_report(results[0], output, fmt.value, style=style.value, size=sz, combined=combined,
                                  animate=animate)
            else:
                if combined or animate:
                    raise IlcrunError("--combined and --animate take one run file, not a comparison of "
                                      f"{len(results)} files")
                res = make_comparison(results, output, fmt.value, style=style.value, size=sz)
        except KeyboardInterrupt as stop:  # Ctrl-C or SIGTERM
            err_console.print(Text("interrupted: the report did not finish (the figures drawn so far are whole files; "
                                   "index.md is written last); run it again for the whole report"), soft_wrap=True)
            raise typer.Exit(exit_code(stop)) from None
        except IlcrunError as exc:
            fail(exc, 2)
            return

        def say(text: str) -> None:
            console.print(text, soft_wrap=True)

        if not quiet:
            what = (f"{res.kind} file {escape(str(res.source))}" if len(res.sources) <= 1 else
                    "runs " + ", ".join(escape(str(p)) for p in res.sources))
            say(f"{escape(res.name)} ({what}):")
            for p in res.figures.values():
                say(f"  wrote {escape(str(p))}")
            for key, why in res.skipped.items():
                say(f"  [yellow]skipped {key}:[/] {escape(why)}")
            for n in res.notes:
                say(f"  note: {escape(n)}")
        n_fig = len(res.figures)
        say(f"wrote {escape(str(res.index))} ({n_fig} figure{'s' if n_fig != 1 else ''}, {len(res.skipped)} skipped)")
