"""``ilcrun tune``: search the law family (4)-(6) for a controller that learns and certifies (thin layer over
:mod:`ilcrun.tuning.search`)."""

from __future__ import annotations

import os
from pathlib import Path
from typing import Optional

import typer

from ilcrun.cli.common import console, err_console, fail, place_text, task_progress
from ilcrun.cli.signals import exit_code

_HELP = (
    "Tune the controller of an experiment: keep the problem (robot, output, reference, horizon, dt, iterations, "
    "kappa, disturbances, plant, noise, output_path) exactly, search the law family (4)-(6) (loop resolution, "
    "feedback weights and scale within kappa, feedforward weights, epsilon, Q-filter, initial guess) and, where it "
    "cannot work (D(x) crosses zero along the path, no stabilising scale within kappa, or no law reaching 2e-3 rad), "
    "the wider family (pd or state feedback within kappa; the norm_optimal, gradient, constrained and arimoto "
    "rules; a B-spline basis) with real learning runs batched as lockstep lanes, reject every law with a trial "
    "outside the safety envelope, certify the best ones, and write a complete YAML with the new "
    "controller section and a header saying what was searched, chosen and measured.\n\n"
    "Exit code 0: tuned; 1: no candidate meets the constraints (the binding one is named); 2: bad input or the "
    "output exists (use --force); 130: interrupted (Ctrl-C; 143 for SIGTERM; no YAML is written)."
)


def _relocate_urdf(raw: dict, lc, out_dir: Path) -> str | None:
    """robot.urdf relative to the config's folder, rewritten relative to the output's folder when they differ (the
    same file); returns a note or None."""
    spec = (raw.get("robot") or {}).get("urdf")
    if not isinstance(spec, str) or spec.startswith("example-robot-data:") or Path(spec).is_absolute():
        return None
    src = (lc.base_dir / spec)
    if not src.is_file() or out_dir.resolve() == lc.base_dir.resolve():
        return None
    raw["robot"]["urdf"] = os.path.relpath(src.resolve(), out_dir.resolve())
    return (
        f"robot.urdf '{spec}' (relative to {lc.base_dir}) written as '{raw['robot']['urdf']}' (relative to this file)"
    )


def _relocate_paths(raw: dict, lc, out_dir: Path) -> list[str]:
    """robot.urdf (:func:`_relocate_urdf`), a file reference's ``reference.path`` and ``output_path`` are relative to
    the config's folder: rewritten relative to the output's folder when they differ, so that they name the same
    files; returns the notes."""
    notes = [n for n in [_relocate_urdf(raw, lc, out_dir)] if n]
    if out_dir.resolve() == lc.base_dir.resolve():
        return notes
    ref = raw.get("reference")
    targets = [("reference.path", ref, "path")] if isinstance(ref, dict) and ref.get("kind") == "file" else []
    targets.append(("output_path", raw, "output_path"))
    for name, holder, key in targets:
        spec = holder.get(key)
        if not isinstance(spec, str) or Path(spec).expanduser().is_absolute():
            continue
        holder[key] = os.path.relpath((lc.base_dir / spec).resolve(), out_dir.resolve())
        notes.append(f"{name} '{spec}' (relative to {lc.base_dir}) written as '{holder[key]}' (relative to this file)")
    return notes


def _start_diagnosis(lc):
    """The diagnosis of the config as given (:mod:`ilcrun.analysis.diagnosis`), also when its kappa rule finds no
    scale (the problem the verdict carries); None when the problem cannot be built (the search reports that)."""
    from ilcrun.cli.verdicts import diagnosis_of
    from ilcrun.errors import ConfigError, IlcrunError, VerdictError
    from ilcrun.experiment.experiment import Experiment

    try:
        return Experiment(lc).diagnosis()
    except VerdictError as exc:
        return diagnosis_of(lc, exc.problem, exc.table)
    except ConfigError:  # bad input no law can change (q0 beyond divergence.q_max, ...): said as certify says it
        raise
    except IlcrunError:
        return None


def register(app: typer.Typer) -> None:
    """Add the ``tune`` command to the ilcrun app."""

    @app.command(help=_HELP)
    def tune(
        config: Path = typer.Argument(..., help="Experiment YAML file (its controller section is the starting point)."),
        output: Optional[Path] = typer.Option(
            None, "-o", "--output", help="Tuned YAML (default: ./<stem>.tuned.yaml)."
        ),
        set_: list[str] = typer.Option([], "--set", metavar="FIELD=VALUE",
                                      help="Override a config field before tuning (as for `run`)."),
        budget: float = typer.Option(
            300.0,
            "--budget",
            min=1.0,
            help="Wall-time budget of the search in seconds: no new batch of candidate laws starts once it is spent, "
            "and the best so far is certified. Not a hard bound: the feedback scan, the first batch of learning runs "
            "and the certificates of the best few laws always run, and a note "
            "says when the search took longer than the budget.",
        ),
        workers: int = typer.Option(1, "--workers", min=1, max=64, help="Threads for the batched learning runs."),
        force: bool = typer.Option(
            False, "--force", help="Replace an existing output file (only once tuning has finished)."
        ),
        quiet: bool = typer.Option(False, "-q", "--quiet", help="No progress bar and no table."),
        tolerance: Optional[float] = typer.Option(
            None, "--tolerance", min=0.0,
            help="RMS (rad, or m for a position output) the tuned law must reach after the configured trials: when "
            "the best law ends above it, exit 1 naming the cause and write nothing (default: any law that learns is "
            "written; a note says when it ends above 2e-3).",
        ),
    ) -> None:
        from ilcrun.config import load_config
        from ilcrun.errors import IlcrunError, VerdictError

        try:  # validated before the numerical stack is imported
            lc = load_config(config, set_)
        except IlcrunError as exc:
            fail(exc, 2)
            return
        diag = None
        try:  # from the validated config on: an interrupt in the imports, the checks, the diagnosis or the search
            import yaml
            from rich.table import Table
            from rich.text import Text

            from ilcrun.results import durable as journal
            from ilcrun.tuning.search import TuneError, tuned_yaml, y_unit
            from ilcrun.tuning.search import tune as do_tune

            out = output if output is not None else Path(f"{lc.stem}.tuned.yaml")
            if out.exists() and not force:
                fail(IlcrunError(f"{out}: exists; use --force to replace it, or -o another file"), 2)
            try:
                journal.check_replaceable(out, "tuned config", protect=[journal.protect_as(config, "config")])
            except IlcrunError as exc:
                fail(exc, 2)
            if not out.parent.is_dir():
                fail(IlcrunError(f"{out}: folder {out.parent} does not exist"), 2)

            from rich.markup import escape

            from ilcrun.cli.verdicts import print_diagnosis

            def on_progress(stage: str, done: int, total: int) -> None:
                progress.update(
                    task, description=f"tune {escape(lc.name)}: {escape(stage)}", completed=done, total=total or None
                )

            diag = _start_diagnosis(lc)  # the configured problem's diagnosis: context now, the cause if tuning fails
            if not quiet:
                print_diagnosis(diag, context=False)
            if diag is not None and diag.impossible:  # no law of any kind can (the holding input above the limit):
                raise TuneError(f"no law can do it: {diag.impossible[0]}")  # said now, not after the whole search
            progress = task_progress(quiet)  # the name printed as it is (no markup)
            task = progress.add_task(f"tune {escape(lc.name)}: feedback (stability at the final equilibrium)",
                                     total=None)
            with progress:
                res = do_tune(lc, budget=budget, threads=workers, progress=on_progress)
        except KeyboardInterrupt as stop:
            err_console.print("interrupted: tuning did not finish; no YAML was written", markup=False, soft_wrap=True)
            raise typer.Exit(exit_code(stop)) from None
        except (TuneError, VerdictError) as exc:  # no law found (or none of the configured kind can work): a verdict
            if not quiet:
                print_diagnosis(diag)
            fail(exc, 1)
            return
        except IlcrunError as exc:
            fail(exc, 2)
            return
        if tolerance is not None and not res.chosen.final <= tolerance:
            print_diagnosis(diag)
            c = res.chosen
            fail(TuneError(f"{res.cause + ' and ' if res.cause else ''}no law reached the tolerance {tolerance:g} in "
                           f"{len(c.rms)} trials (best: RMS {c.rms[0]:.3g} -> {c.final:.3g} with {c.label})"), 1)
        res.searched.extend(_relocate_paths(res.raw, lc, out.parent))
        text = tuned_yaml(lc, res)
        yaml.safe_load(text)  # what is written parses
        place_text(out, text, "tuned config", force, [config])  # never clobbers without --force
        if not quiet:
            t = Table(title=f"best of {res.runs} learning runs ({res.elapsed:.0f} s)")
            for col in ("#", "law", "RMS trial 0 [rad]", f"RMS trial {len(res.chosen.rms) - 1} [rad]"):
                t.add_column(col)
            for i, c in enumerate(res.table[:8], 1):
                t.add_row(
                    str(i) + (" *" if c is res.chosen else ""), Text(c.label), f"{c.rms[0]:.4g}", f"{c.final:.4g}"
                )
            console.print(t)
        c = res.chosen
        console.print(Text(f"chosen: {c.label}; {c.verdict} (spectral radius {c.spectral_radius:.4g}), "
                           f"||K - K_fb|| = {c.stiffness_distance:.3g}, RMS {c.rms[0]:.4g} -> {c.final:.4g} "
                           f"{y_unit(lc)} in {len(c.rms)} trials"), soft_wrap=True)
        if res.shortfall:
            console.print(Text(f"note: {res.shortfall}"), soft_wrap=True)
        if res.elapsed > 1.1 * budget:
            console.print(Text(f"note: the search took {res.elapsed:.0f} s, past the budget of {budget:g} s (the "
                               "feedback scan, the first batch of learning runs and the certificates of the best laws "
                               "always run)"), soft_wrap=True)
        console.print(Text(f"wrote {out}"), soft_wrap=True)
