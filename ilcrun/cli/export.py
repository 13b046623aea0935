"""``ilcrun export``: one rollout of a run file as the measured-trial CSV that ``ilcrun learn`` reads (thin layer over
:mod:`ilcrun.real_arm.trial`)."""

from __future__ import annotations

from pathlib import Path
from typing import Optional

import typer

from ilcrun.cli.common import console, fail, place_text, require_existing
from ilcrun.cli.signals import exit_code

_HELP = (
    "Write one rollout of a run file (RESULT.h5 of `ilcrun run`) as the CSV of a measured trial that `ilcrun learn "
    "CONFIG TRIAL.csv` reads: learning trial --trial J (default: the last that did not diverge) or, with "
    "--evaluation, the "
    "evaluation rollout. Columns: t, q_<joint>, dq_<joint>, ddq_<joint> for every joint (URDF order, passive ones "
    "included), u_<actuated> (the total input applied), u_ff_<actuated> (the feedforward w_J applied), and y_<i>, "
    "dy_<i>, ddy_<i> (the output the law saw: y plus the stored measurement noise); units rad, rad/s, rad/s^2 and "
    "N m (m and N for prismatic joints). Every number is written at full precision (repr), so `ilcrun learn CONFIG "
    "TRIAL.csv` gives the same next feedforward as `ilcrun learn CONFIG RESULT.h5 --trial J`. The file is written "
    "atomically and never replaces an existing file without --force.\n\n"
    "Exit code 0: written; 2: bad input (no such file, not a run file, no such trial, a diverged trial) or the output "
    "exists (use --force); 130: interrupted (nothing written)."
)


def register(app: typer.Typer) -> None:
    """Add the ``export`` command to the ilcrun app."""

    @app.command(help=_HELP)
    def export(
        result: Path = typer.Argument(..., help="Run file (.h5 written by `ilcrun run`)."),
        output: Path = typer.Option(
            ..., "-o", "--output", help="The trial CSV to write (never replaced without --force)."
        ),
        trial: Optional[int] = typer.Option(
            None, "--trial", help="Learning trial j to export, 0 .. J-1 (default: the last that did not diverge)."
        ),
        evaluation: bool = typer.Option(
            False, "--evaluation", help="Export the evaluation rollout instead of a learning trial."
        ),
        no_y: bool = typer.Option(
            False, "--no-y", help="Leave out the output columns y_*, dy_*, ddy_* (learn then computes y from q)."
        ),
        force: bool = typer.Option(False, "--force", help="Replace an existing output file."),
        quiet: bool = typer.Option(False, "-q", "--quiet", help="Print nothing but errors."),
    ) -> None:
        require_existing(result)
        from rich.text import Text

        from ilcrun.errors import IlcrunError
        from ilcrun.real_arm.trial import TrialError, read_run_trial, trial_csv_text
        from ilcrun.results import durable as journal

        try:
            if trial is not None and trial < 0:
                raise TrialError(f"--trial {trial}: a trial index is >= 0")
            protect = [journal.protect_as(result, "run file")]
            if (output.exists() or output.is_symlink()) and not force:
                raise IlcrunError(f"{output}: exists; use --force to replace it, or -o another file")
            journal.check_replaceable(output, "trial file", protect=protect)
            if not output.parent.is_dir():
                raise IlcrunError(f"{output}: folder {output.parent} does not exist")
            got = read_run_trial(result, trial, evaluation, command="export")
            if not got.joints or not got.actuated:
                raise TrialError(f"{result}: /model/joint_names or /model/actuated is missing; the run file has no "
                                 "joint names for the CSV columns")
            text = trial_csv_text(got.trial, got.joints, got.actuated, with_y=not no_y)
        except KeyboardInterrupt as stop:
            console.print(Text("interrupted: nothing was written"), soft_wrap=True)
            raise typer.Exit(exit_code(stop)) from None
        except IlcrunError as exc:
            fail(exc, 2)
            return
        place_text(output, text, "trial file", force, protect)
        if not quiet:
            dist = ""
            if got.disturbances:  # stored as (t, joint indices, deltas)
                times = ", ".join(f"{float(d[0]):g} s" for d in got.disturbances)
                dist = f"; it includes the configured disturbance{'s' if len(got.disturbances) > 1 else ''} at {times}"
            head = text.split("\n", 1)[0].split(",")
            if got.note:
                console.print(Text(f"note: {got.note}"), soft_wrap=True)
            console.print(Text(f"wrote {output}: {got.label} of {result} ({len(got.trial.t)} samples, {len(head)} "
                               f"columns{dist}); next: ilcrun learn CONFIG {output} -o next.csv"), soft_wrap=True)
