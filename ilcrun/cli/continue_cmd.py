"""``ilcrun continue``: add learning trials to a finished run (thin layer over :mod:`ilcrun.experiment.extend`)."""

from __future__ import annotations

from pathlib import Path
from typing import Optional

import typer

from ilcrun.cli.common import console, err_console, fail, require_existing, task_progress
from ilcrun.cli.signals import exit_code
from ilcrun.cli.tables import print_trials

_HELP = (
    "Add N learning trials to a finished run from its stored state, and redo its evaluation rollout: the new file "
    "equals a run configured with the larger iteration count (the same mechanism as `run --resume`).\n\n"
    "The original is never modified: the longer run goes to -o (default <stem>.continued.h5 beside RESULT); -o naming "
    "RESULT itself replaces it only with --force, once the continued run has finished.\n\n"
    "Exit code 0: written; 1: the continued run failed (its trials are kept, status incomplete); 2: bad input (not a "
    "finished run file, N < 1, the output exists without --force); 130: interrupted (Ctrl-C; 143 for SIGTERM)."
)


def register(app: typer.Typer) -> None:
    """Add the ``continue`` command to the ilcrun app."""

    @app.command(name="continue", help=_HELP)
    def continue_(
        result: Path = typer.Argument(..., help="Result file of a finished `ilcrun run` (status complete)."),
        iterations: int = typer.Option(..., "--iterations", "-n", help="Learning trials to add (N >= 1)."),
        output: Optional[Path] = typer.Option(None, "-o", "--output",
                                              help="New result file (default: <stem>.continued.h5 beside RESULT)."),
        force: bool = typer.Option(False, "--force",
                                   help="Replace an existing output file (only once the continued run has finished)."),
        quiet: bool = typer.Option(False, "-q", "--quiet", help="No progress bar."),
        max_work: Optional[float] = typer.Option(
            None, "--max-work", min=1, help="Bound on the simulated samples of the new rollouts ((N + evaluation) x "
            "samples; default 1e8, as for `run`)."),
    ) -> None:
        require_existing(result, "; continue needs the result file of one `ilcrun run`")
        from rich.markup import escape
        from rich.text import Text

        from ilcrun.errors import IlcrunError, RelativeDegreeError
        from ilcrun.experiment.extend import continue_run
        from ilcrun.results.durable import PlacementRefused

        progress = task_progress(quiet)
        task = progress.add_task(f"continue {escape(result.name)}: rollouts", total=None)
        started = [False]
        seen: list = []

        def on_rollout(kind: str, j: int | None, ro: object) -> None:
            started[0] = True
            seen.append((kind, j, ro))
            progress.update(task, advance=1)

        try:
            with progress:
                new, res, _an, _exp, J = continue_run(result, iterations, output, force, on_rollout=on_rollout,
                                                         max_work=max_work)
        except KeyboardInterrupt as stop:
            kept = getattr(stop, "ilcrun_kept", None)
            if kept is None:  # before the writer began: nothing on disk
                line = ("interrupted before the continued run began writing: nothing was written; the original is "
                        "unchanged")
            elif getattr(stop, "ilcrun_placed", False):  # after the longer run was placed
                line = (f"interrupted after the continued run was written: {kept[1]} (status complete, {kept[0]} "
                        "trials; nothing to resume)")
            else:
                n, where, J = kept
                if n == 0 or not Path(where).exists():
                    line = "interrupted: the continued run did not finish; nothing was kept; the original is unchanged"
                else:
                    what = (f"{n} finished trial{'s' if n != 1 else ''} ({J} stored, {n - J} new)" if n >= J else
                            f"{n} of its {J} stored trials (copied before the interrupt; no new trial)")
                    line = (f"interrupted: the continued run did not finish; the original is unchanged; {what} kept "
                            f"in {where} (status incomplete)")
            err_console.print(Text(line), soft_wrap=True)
            raise typer.Exit(exit_code(stop)) from None
        except PlacementRefused as exc:
            fail(exc, 2)
            return
        except IlcrunError as exc:  # a trial that failed (relative degree lost) is a result, not bad input: exit 1
            new_trials = [ro for kind, _j, ro in seen if kind != "evaluation"]
            if not quiet and new_trials:  # the new trials that finished, as a successful continue prints them
                from ilcrun.results import RunFile

                with RunFile(result) as run:
                    first = run.n_trials
                print_trials(f"continue {escape(result.name)}: failed after {len(new_trials)} new "
                             f"trial{'s' if len(new_trials) != 1 else ''}", new_trials, None, None, first=first)
            fail(exc, 1 if started[0] or isinstance(exc, RelativeDegreeError) else 2)
            return
        if not quiet:
            print_trials(f"{escape(new.name)}: trials 0 .. {len(res.iterations) - 1} ({J} from {escape(result.name)}, "
                         f"{len(res.iterations) - J} new)", res.iterations, res.evaluation, _exp)
        ev = f", evaluation RMS {res.evaluation.rms:.4g}" if res.evaluation is not None else ""
        last = f"{res.iterations[-1].rms:.4g}" if res.iterations else "-"
        if res.violation is not None:  # a new trial left the safety envelope: a verdict (its trials are written)
            from ilcrun.errors import SafetyError

            fail(SafetyError(f"{res.message} [trials 0 .. {len(res.iterations) - 1} ({J} from {result}) saved in "
                             f"{new}, status unsafe]"), 1)
        console.print(Text(f"wrote {new}: trials 0 .. {len(res.iterations) - 1} ({J} from {result}, "
                               f"{len(res.iterations) - J} new), final RMS {last}{ev} (status {res.status})"),
                          soft_wrap=True)
