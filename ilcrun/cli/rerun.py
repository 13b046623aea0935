"""``ilcrun rerun``: run the experiment stored in a result file again and compare (over
:mod:`ilcrun.experiment.replay`)."""

from __future__ import annotations

from pathlib import Path
from typing import Optional

import typer

from ilcrun.cli.common import console, err_console, fail, require_existing, task_progress
from ilcrun.cli.signals import exit_code

_HELP = (
    "Run the experiment stored in a result file again, from the file alone (its /config_resolved and the URDF text "
    "in /model/urdf; the original config and URDF on disk are not needed), into a new file (default "
    "<stem>.rerun.h5 beside it), and compare every dataset of the two files bit for bit.\n\n"
    "Bit-for-bit identity holds only on one CPU and library build: when the replay is not bitwise equal and the "
    "environment recorded in the file (libraries, BLAS, CPU, OS, Python) differs from this one, or is unknown (older "
    "files), values within --rtol pass as 'equal to rtol X (environment differs: ...)'. In the same environment any "
    "difference counts.\n\n"
    "Prints one line per group with differences and a verdict. Exit code 0: identical, or equal within --rtol in "
    "another environment; 1: different; "
    "2: the file cannot be rerun (missing, not a run file) or the new file exists (use --force)."
)


def register(app: typer.Typer) -> None:
    """Add the ``rerun`` command to the ilcrun app."""

    @app.command(help=_HELP)
    def rerun(
        result: Path = typer.Argument(..., help="Result file of `ilcrun run`."),
        output: Optional[Path] = typer.Option(
            None, "-o", "--output", help="New result file (default: <stem>.rerun.h5 beside RESULT)."
        ),
        force: bool = typer.Option(
            False, "--force", help="Replace an existing output file (only once the rerun has finished)."
        ),
        quiet: bool = typer.Option(False, "-q", "--quiet", help="No progress bar."),
        rtol: Optional[float] = typer.Option(
            None, "--rtol", help="Relative tolerance |a-b| <= rtol*max(1,|a|,|b|) of a replay in another "
            "environment (default 1e-9: cross-build differences measured were below 3e-14); 0: bit for bit only.",
        ),
    ) -> None:
        require_existing(result)
        from rich.markup import escape
        from rich.text import Text

        from ilcrun.errors import IlcrunError
        from ilcrun.experiment.replay import rerun as do_rerun

        progress = task_progress(quiet)
        task = progress.add_task(f"rerun of {escape(result.name)}: rollouts", total=None)
        try:
            with progress:
                new, cmp = do_rerun(result, output, force, on_rollout=lambda *a: progress.update(task, advance=1),
                                    **({} if rtol is None else {"rtol": rtol}))
        except KeyboardInterrupt as stop:
            err_console.print(Text("interrupted: the rerun did not finish; no file was replaced"), soft_wrap=True)
            raise typer.Exit(exit_code(stop)) from None
        except IlcrunError as exc:
            fail(exc, 2)
            return
        for line in cmp.lines()[:-1]:
            console.print(Text(line), soft_wrap=True)
        verdict = cmp.lines()[-1]
        console.print(Text(f"wrote {new} (status {cmp.rerun_status})"), soft_wrap=True)
        style = ("green" if cmp.bitwise else "yellow") if cmp.identical else "bold red"
        console.print(Text(verdict, style=style), soft_wrap=True)
        if not cmp.identical:
            raise typer.Exit(1)
