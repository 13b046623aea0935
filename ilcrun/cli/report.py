"""``ilcrun report``: figures and an index.md for a result file (thin layer over :mod:`ilcrun.report`)."""

from __future__ import annotations

from enum import Enum
from pathlib import Path
from typing import Optional

import typer

from .common import console, fail


class _Format(str, Enum):
    png = "png"
    pdf = "pdf"


_PARAGRAPHS = [
    "Draw the figures of a result file and an index.md that embeds them with numeric tables. "
    "Everything is read from the file (titles from its name, joint names from /model).",
    "Run file: (a) RMS error against iteration, (b) tracking y_d, y at the last trial and in the evaluation rollout, "
    "(c) joint angles (actuated solid, passive dashed), (d) learned input u_j for all j and u_ff, u_fb of the last trial; "
    "with /stability also (e) open/closed-loop eigenvalues at the final equilibrium and (f) open/closed-loop stiffness "
    "against kappa.",
    "Sweep file: heatmaps (two axes) or line plots (one axis) of final RMS and iterations to tolerance, one figure per "
    "pair of axes for more (others fixed at the best point), and a table of the best points.",
    "Figures that cannot be drawn (diverged or incomplete runs, no /stability) are skipped; the command and index.md "
    "say which and why. Errors (missing, unreadable or non-ilcrun file) are one line, exit code 2.",
]
_HELP = "\n\n".join(_PARAGRAPHS)


def register(app: typer.Typer) -> None:
    """Add the ``report`` command to the ilcrun app."""

    @app.command(help=_HELP)
    def report(
        result: Path = typer.Argument(..., help="Result file written by ilcrun (a run or a sweep .h5)."),
        output: Optional[Path] = typer.Option(None, "-o", "--output", help="Folder for the figures and index.md "
                                              "(default: results/<file stem>/). Only fig_*.<format> and index.md are written; "
                                              "nothing else there is touched."),
        fmt: _Format = typer.Option(_Format.png, "--format", help="Figure format (PNG at 150 dpi, or vector PDF).",
                                    case_sensitive=False),
        quiet: bool = typer.Option(False, "-q", "--quiet", help="Print only the index.md path."),
    ) -> None:
        """Draw the figures of a result file and an index.md with numeric tables (help: _HELP)."""
        from rich.markup import escape

        from ..errors import IlcrunError
        from ..report import make_report

        try:
            res = make_report(result, output, fmt.value)
        except IlcrunError as exc:
            fail(exc, 2)
            return
        def say(text: str) -> None:
            console.print(text, soft_wrap=True)

        if not quiet:
            say(f"{escape(res.name)} ({res.kind} file {escape(str(res.source))}):")
            for p in res.figures.values():
                say(f"  wrote {escape(str(p))}")
            for key, why in res.skipped.items():
                say(f"  [yellow]skipped {key}:[/] {escape(why)}")
            for n in res.notes:
                say(f"  note: {escape(n)}")
        say(f"wrote {escape(str(res.index))} ({len(res.figures)} figures, {len(res.skipped)} skipped)")
