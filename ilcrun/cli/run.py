"""``ilcrun run`` and ``ilcrun certify``: one experiment, learned and analysed, or certified before running (thin layer
over :mod:`ilcrun.experiment.experiment`, :mod:`ilcrun.analysis.run`)."""

from __future__ import annotations

import time
from pathlib import Path
from typing import Optional

import typer

from ilcrun.cli.common import console, err_console, fail, finite_or_null, require_existing
from ilcrun.cli.signals import exit_code
from ilcrun.cli.tables import print_trials
from ilcrun.errors import IlcrunError, VerdictError


def run(
    config: Path = typer.Argument(..., help="Experiment YAML file (see configs/two_link.yaml and the README)."),
    output: Optional[Path] = typer.Option(
        None,
        "-o",
        "--output",
        help="Result file, relative to the working directory (default: output_path in the config, relative to the "
             "config's folder, else results/<config stem>.h5).",
    ),
    force: bool = typer.Option(
        False, "--force", help="Replace an existing result file (only once the new run has finished)."
    ),
    set_: list[str] = typer.Option(
        [],
        "--set", metavar="FIELD=VALUE",
        help="Override a config field: --set controller.epsilon=0.5, list items by index "
        "(--set controller.feedback.upsilon.0=5). Repeatable; validated like the file.",
    ),
    resume: bool = typer.Option(
        False,
        "--resume",
        help="Continue the interrupted (killed, Ctrl-C) run of this output "
        "and config from its last finished trial (same result as an uninterrupted run).",
    ),
    quiet: bool = typer.Option(False, "-q", "--quiet", help="No progress bar or table."),
    max_work: Optional[float] = typer.Option(
        None,
        "--max-work",
        min=1,
        help="Refuse runs of more than this many simulated "
        "samples, (iterations + evaluation) x (horizon / dt + 1) [1e8].",
    ),
) -> None:
    """Run the ILC iterations of one experiment and write every trial to an HDF5 file. Exit code: 0 written (also
    when a trial diverged: status diverged); 1 a trial left the safety envelope (safety:; the trials are written,
    status unsafe), a trial failed (relative degree lost; status incomplete) or the target is out of reach of any
    law (the holding input above the input limit; the trials are written); 2 bad input."""
    require_existing(config)  # load_config says the same, after importing the config models
    from ilcrun.config import check_work, load_config, run_work

    try:  # the config is validated before the numerical stack is imported (a bad config fails in a fraction of a s)
        loaded = load_config(config, set_)
        cfg = loaded.config
        check_work(run_work(cfg), max_work, str(config), f"(iterations + evaluation) x samples = "
                   f"{cfg.iterations + int(cfg.evaluation)} x {cfg.n_steps + 1}")
    except IlcrunError as exc:
        fail(exc, 2)
        return
    import numpy as np
    from rich.markup import escape
    from rich.progress import BarColumn, MofNCompleteColumn, TextColumn, TimeElapsedColumn, TimeRemainingColumn

    from ilcrun.cli.progress import make_progress
    from ilcrun.experiment.experiment import Experiment
    from ilcrun.experiment.record import record
    from ilcrun.loop.rollout import Rollout
    from ilcrun.results import ResultWriter
    from ilcrun.results.durable import PlacementRefused, protect_as

    try:
        exp = Experiment(loaded)
        from ilcrun.config import check_memory

        check_memory(run_work(cfg), exp.plant.n, exp.plant.m, exp.output.p, max_work, str(config),
                     "(iterations + evaluation) x samples")
        out = loaded.output_file(output)  # -o: working directory; output_path: the config's folder
        writer = ResultWriter(out, force=force, protect=[protect_as(config, "config")], resume=resume)
        start = writer.resume_trials(exp.problem, exp.provenance, Rollout) if resume else []
    except VerdictError as exc:  # no law of the configured kind can do it: a verdict, not bad input
        from ilcrun.cli.verdicts import verdict_exit

        verdict_exit(exc, loaded)
    except IlcrunError as exc:
        fail(exc, 2)
        return

    cfg = loaded.config
    total = cfg.iterations + (1 if cfg.evaluation else 0)
    if resume and writer.resumed_from is not None:
        console.print(f"resuming {writer.resumed_from}: {len(start)} of {cfg.iterations} trials already done",
                      markup=False, soft_wrap=True)
    elif resume:
        console.print(f"nothing to resume for {out}: running from the start", markup=False, soft_wrap=True)
    elif writer.leftovers:
        err_console.print(f"note: {len(writer.leftovers)} interrupted run(s) of {out} left finished trials in "
                          f"{', '.join(str(d) for d in writer.leftovers)}; continue with --resume", markup=False,
                          soft_wrap=True)
    damping_warning(exp)
    if not quiet:  # the problems the diagnosis along the path finds (also written to the file's /diagnosis)
        from ilcrun.cli.verdicts import print_diagnosis

        print_diagnosis(exp.diagnosis(), context=False)
    seen: list = []
    t0 = time.perf_counter()
    progress = make_progress(
        TextColumn("{task.description}"),
        BarColumn(),
        MofNCompleteColumn(),
        TextColumn("rms {task.fields[rms]}"),
        TimeElapsedColumn(),
        TimeRemainingColumn(),
        console=console,
        disable=quiet,
        transient=False,
    )
    try:
        with progress:
            task = progress.add_task(f"{escape(loaded.name)}: rollouts", total=total, rms="-")
            if start:  # a resumed run: its finished trials
                progress.update(task, completed=len(start))

            def on_rollout(kind, j, ro):
                seen.append((kind, j, ro))
                progress.update(task, advance=1, rms=f"{ro.rms:.3g}" if not ro.diverged else "diverged")

            def on_analysis():
                progress.update(task, description=f"{escape(loaded.name)}: stability and certificate")

            rec = record(exp, writer, on_rollout, start=start, on_analysis=on_analysis)
        result, analysis, path = rec.result, rec.analysis, rec.path
    except KeyboardInterrupt as stop:
        err_console.print(_interrupted(writer), markup=False, soft_wrap=True)
        raise typer.Exit(exit_code(stop)) from None
    except PlacementRefused as exc:
        fail(exc, 2)
        return
    except IlcrunError as exc:
        if not quiet and seen:  # the trials that finished before the failure, as a successful run prints them
            its = list(start) + [ro for kind, _j, ro in seen if kind != "evaluation"]
            ev = next((ro for kind, _j, ro in seen if kind == "evaluation"), None)
            print_trials(f"{escape(loaded.name)}: failed after {len(its)} trial{'s' if len(its) != 1 else ''}", its,
                         ev, exp)
        err = type(exc)(f"{exc} [{_kept(writer)}, status incomplete]")
        err.hard = exc.hard
        fail(err, 1)
        return
    wall = time.perf_counter() - t0

    if not quiet:
        n_it = len(result.iterations)
        done = sum(1 for ro in result.iterations if not ro.diverged and np.isfinite(ro.rms))
        trials = f"{n_it} iteration{'s' if n_it != 1 else ''}" + (f" ({done} finished)" if done != n_it else "")
        print_trials(f"{escape(loaded.name)}: {trials}, {wall:.2f} s", result.iterations, result.evaluation, exp)
    if not quiet:
        from ilcrun.cli.tables import print_analysis

        print_analysis(analysis, exp)
    if result.status == "diverged":
        console.print(f"[yellow]{escape(result.message)}[/]")
    if result.violation is not None:  # the safety envelope stopped the run: a verdict (the trials before it are kept)
        from ilcrun.errors import SafetyError

        fail(SafetyError(f"{result.message} [{_kept_unsafe(result, path)}, status unsafe]"), 1)
    console.print(f"wrote {path} (status {result.status}, wall {wall:.2f} s)", markup=False, soft_wrap=True)
    blocking = exp.diagnosis().blocking
    if blocking:  # a physical impossibility the trials ran into (e.g. the holding input above the limit): a verdict
        fail(VerdictError(f"{blocking[0]} [the trials are written to {path}]"), 1)


def _kept_unsafe(result, path) -> str:
    """What the result file of a run stopped by the safety envelope holds, in words."""
    done = len(result.iterations) - (0 if result.evaluation is not None else 1)
    what = "its evaluation rollout" if result.evaluation is not None else f"trial {done}"
    return (f"{done} finished trial{'s' if done != 1 else ''} and {what} up to the violation saved in {path}")


def urdf_damping_ignored(exp) -> list[tuple[str, float]]:
    """(joint, value) of every nonzero ``<dynamics damping=...>`` in the URDF that the config's robot.damping does
    not use (the model's damping H comes from robot.damping only)."""
    import xml.etree.ElementTree as ET

    import numpy as np

    arm = exp.plant
    try:
        root = ET.fromstring(arm.urdf_text)
    except ET.ParseError:
        return []
    H = np.asarray(getattr(arm, "H", np.zeros(arm.n)), float)
    names = list(arm.joint_names)
    out = []
    for j in root.iter("joint"):
        dyn = j.find("dynamics")
        if dyn is None or dyn.get("damping") is None:
            continue
        try:
            val = float(dyn.get("damping", "0"))
        except ValueError:
            continue
        name = j.get("name", "")
        if val != 0.0 and name in names and float(H[names.index(name)]) != val:
            out.append((name, val))
    return out


def damping_warning(exp) -> None:
    """One stderr line when the URDF has nonzero damping that the config does not use, and one when a file
    reference's samples run past the horizon (the rest of the file is not used)."""
    from ilcrun.reference.base import unused_samples_note

    note = unused_samples_note(exp.reference.source)
    if note:
        err_console.print(f"note: {note}", markup=False, soft_wrap=True)
    ignored = urdf_damping_ignored(exp)
    if ignored:
        import numpy as np

        vals = ", ".join(f"{n} {v:g}" for n, v in ignored)
        err_console.print(f"warning: {exp.plant.source}: <dynamics damping> of joint{'s' if len(ignored) > 1 else ''} "
                          f"{vals} is ignored; robot.damping sets the damping H [N m s/rad] (now "
                          f"{', '.join(f'{x:g}' for x in np.asarray(exp.plant.H, float))})", markup=False,
                          soft_wrap=True)


GLOSSARY = (
    "Symbols in the tables: RMS y_d - y = root mean square of the tracking error over the trial; eval = the "
    "evaluation rollout after learning (its label names the disturbance it includes, e.g. a kick of the configured "
    "size); r m = relative degree r times actuated joints m, the number of unstable open-loop modes the feedback can "
    "stabilise; Prop. 1 = the paper's Proposition 1 (stabilisable if the unstable modes are at most r m); K - K_fb = "
    "the joint stiffness minus the stiffness the feedback adds, ||.||_2 its largest singular value, kappa its allowed "
    "bound (controller.kappa); Gamma_fb = the feedback scale; D(x) = the decoupling matrix J M^-1 S of "
    "y'' = ... + D(x) u; "
    "rho = the spectral radius of the trial-to-trial map (learning converges asymptotically if rho < 1); sigma_max "
    "= its largest singular value (the worst one-trial growth); max_j ||T^j|| = transient growth within the horizon; "
    "Lff, Lfb = the feedforward and feedback learning gains; Ups = the weights of the composite errors (5)."
)


def _interrupted(writer) -> str:
    """The line of an interrupted run: what was kept, or, when the interrupt came after the finished result had been
    placed (between the writer's last step and the command's return), that the result is complete."""
    from ilcrun.cli.common import result_status

    status = None
    if writer.final_path is not None and writer.final_path == writer.path and not writer.refused:
        status = result_status(writer.path)
    if status and status != "incomplete":
        return f"interrupted after the result was written: {writer.path} (status {status}; nothing to resume)"
    # with --force over an existing file, that file is still there (the new result was not placed): --resume must
    # replace it too
    again = "--resume --force" if writer.force and writer.path.exists() and writer.final_path != writer.path \
        else "--resume"
    return f"interrupted: {_kept(writer)} (status incomplete; continue with {again})"


def _kept(writer) -> str:
    """Where an unfinished run's trials are, in words (nothing finished: say so)."""
    n = writer.trials
    where = writer.final_path or writer.tmp
    if n == 0:
        return f"no trial had finished, no trial saved (header only: {where})" if Path(where).is_file() else \
            "no trial had finished, nothing saved"
    also = f" (and in {writer.folder} for --resume)" if writer.folder.exists() and where != writer.folder else ""
    return f"{n} finished trial{'s' if n != 1 else ''} saved in {where}{also}"


def _is_result_file(path: Path) -> bool:
    """An HDF5 file (by its signature) or a file named .h5 / .hdf5 (whose reader then says what is wrong with it)."""
    try:
        with open(path, "rb") as fh:
            if fh.read(8) == b"\x89HDF\r\n\x1a\n":
                return True
    except OSError:
        pass
    return path.suffix.lower() in (".h5", ".hdf5")


def certify(
    config: Path = typer.Argument(..., help="Experiment YAML file, or the result file (.h5) of a finished run."),
    set_: list[str] = typer.Option([], "--set", metavar="FIELD=VALUE",
                                      help="Override a config field (as for `run`; not with a result file)."),
    json_: bool = typer.Option(False, "--json", help="Print the verdict and numbers as one JSON object (for scripts)."),
    tolerance: float = typer.Option(0.002, "--tolerance", min=0.0,
                                    help="RMS of y_d - y (in the output's units) below which the fixed point counts as "
                                         "learnt ('converges'); above it 'converges above tolerance', above trial "
                                         "0's 'biased fixed point'."),
) -> None:
    """Will learning converge, and to what error? With a config: simulates trial 0 and linearises the learning rule's
    trial-to-trial map about it on the trial's own time grid; with a finished run's result file: about its last trial
    (will `ilcrun continue` keep learning?). Reports the spectral radius, largest singular value, the transient growth
    over the whole curve ||T^j||, the fixed point's predicted RMS after the configured trials and at convergence, the
    rule linearised, the stiffness ||K - K_fb|| along the trial beside its equilibrium value, with the stability
    report. Exit code: 0 converges (also above tolerance), 1 biased fixed point, explosive transient, diverges, no
    learning, not certified or relative degree lost, 2 bad input. With --json one JSON object on stdout (non-finite
    numbers as null)."""
    if config.suffix.lower() == ".csv" and not _is_result_file(config):
        fail(IlcrunError(f"{config}: a CSV file; certify takes an experiment YAML file or the result file (.h5) of "
                         "one `ilcrun run`"), 2)
        return
    if _is_result_file(config):
        if set_:
            fail(IlcrunError(f"{config}: --set does not apply to a result file (the run's stored config is "
                             "certified)"), 2)
            return
        from ilcrun.experiment.extend import certify_stored

        try:
            an, exp, _J = certify_stored(config, tolerance)
        except IlcrunError as exc:
            fail(exc, 2)
            return
        _certify_out(an, exp, None, config, json_)
        return
    require_existing(config)  # load_config says the same, after importing the config models
    from ilcrun.config import load_config

    try:  # validated before the numerical stack is imported
        loaded = load_config(config, set_)
    except IlcrunError as exc:
        fail(exc, 2)
        return
    from ilcrun.analysis.run import certify_config
    from ilcrun.cli.verdicts import diagnosis_json, print_diagnosis, verdict_exit
    from ilcrun.experiment.experiment import Experiment

    try:
        exp = Experiment(loaded)
    except VerdictError as exc:  # no law of the configured kind can do it: a verdict, not bad input
        verdict_exit(exc, loaded, json_)
    except IlcrunError as exc:
        fail(exc, 2)
        return
    damping_warning(exp)
    from ilcrun.errors import RelativeDegreeError

    diag = exp.diagnosis()

    try:
        an, _ = certify_config(exp.problem, rule=exp.rule, tolerance=tolerance)
    except RelativeDegreeError as exc:  # a verdict on the law, not bad input
        from ilcrun.tuning.search import likely_fix

        fix = likely_fix(loaded, ("relative degree lost", float("inf"), float("inf")))
        if json_:
            import json

            typer.echo(
                json.dumps(
                    {
                        "config": str(config),
                        "verdict": "relative degree lost",
                        "explanation": " ".join(str(exc).split()),
                        "likely_fix": fix.line if fix else None,
                        "likely_fix_set": fix.sets if fix else None,
                        "diagnosis": diagnosis_json(diag),
                    }
                )
            )
        else:
            print_diagnosis(diag)
            if fix:
                console.print(fix.line, markup=False, soft_wrap=True)
        fail(exc, 1)
        return
    except IlcrunError as exc:
        fail(exc, 2)
        return
    _certify_out(an, exp, loaded, config, json_, diag)


def _certify_out(an, exp, loaded, config: Path, json_: bool, path_diag=None) -> None:
    """Print the certificate (table or JSON), the path diagnosis ``path_diag`` (:mod:`ilcrun.analysis.diagnosis`,
    None for a result file) and exit with its code: 1 also when the diagnosis finds that no law of the configured
    kind can solve the problem."""
    import numpy as np
    from rich.text import Text

    from ilcrun.cli.verdicts import diagnosis_json, print_diagnosis

    c = an.certificate
    assert c is not None  # certify_config always certifies (a failure raises)
    fix = None
    if not c.verdict.startswith("converges") and loaded is not None:
        from ilcrun.tuning.search import likely_fix

        def fin(x):
            return float(x) if x is not None and np.isfinite(x) else float("inf")
        fix = likely_fix(loaded, (c.verdict, fin(c.spectral_radius), fin(c.growth)))
    stiff = an.stiffness_exceeded()
    diag = an.diagnostics[-1] if an.diagnostics else {}
    if json_:
        import json

        rep = an.stability
        out = {"config": str(config), **c.json(),
               "feedback_scale": exp.law.scale_fb if exp.law.feedback else 0.0, "loop": exp.law.loop,
               "stable_closed": None if rep is None else bool(rep.stable_closed),
               "stiffness_distance": None if rep is None else rep.stiffness_distance,
               "stiffness_path_max": diag.get("stiffness_max"), "stiffness_path_max_t": diag.get("stiffness_max_t"),
               "stiffness_path_every": diag.get("stiffness_every"),
               "stiffness_path_max_evaluation": None if an.evaluation_stiffness is None
               else an.evaluation_stiffness["stiffness_max"], "kappa": exp.problem.kappa,
               "stiffness_ok": not stiff, "stiffness_exceeded": stiff,
               "eig_closed": None if rep is None else [[z.real, z.imag] for z in rep.eig_closed],
               "problems": an.problems, "likely_fix": fix.line if fix else None,
               "likely_fix_set": fix.sets if fix else None,
               "diagnosis": None if path_diag is None else diagnosis_json(path_diag)}
        typer.echo(json.dumps(finite_or_null(out), allow_nan=False))
    else:
        from ilcrun.cli.tables import print_analysis

        print_analysis(an, exp, show_stiffness=False)
        for line in stiff:
            console.print(Text(f"stiffness bound exceeded: {line}", style="red"), soft_wrap=True)
        if path_diag is not None:
            print_diagnosis(path_diag)
        if fix:
            console.print(fix.line, markup=False, soft_wrap=True)
        if path_diag is not None and path_diag.blocking:  # the exit status is the diagnosis's: say so in the verdict
            console.print(f"verdict: no law of the configured kind can solve it ({path_diag.blocking[0]}); the "
                          f"learning updates alone: {c.verdict} ({c.explanation()})", markup=False, soft_wrap=True)
        else:
            console.print(f"verdict: {c.verdict} ({c.explanation()})", markup=False, soft_wrap=True)  # the last line
    if path_diag is not None and path_diag.blocking:  # no law of the configured kind can solve it, whatever the
        fail(VerdictError(path_diag.blocking[0]), 1)    # certificate of the updates says
    raise typer.Exit(0 if c.verdict.startswith("converges") else 1)


def register(app: typer.Typer) -> None:
    """Add ``run`` and ``certify`` to the ilcrun app."""
    app.command(epilog=GLOSSARY)(run)
    app.command(epilog=GLOSSARY)(certify)
