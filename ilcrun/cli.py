"""Command-line interface (thin layer over the library)."""

from __future__ import annotations

import sys
import time
from pathlib import Path
from typing import Optional

import numpy as np
import typer
from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn
from rich.table import Table

from . import __version__
from .errors import IlcrunError

app = typer.Typer(
    add_completion=False,
    no_args_is_help=True,
    help="Iterative learning control experiments for underactuated compliant arms (Pinocchio dynamics, HDF5 results).",
    pretty_exceptions_enable=False,
)
console = Console(stderr=False, highlight=False)
err_console = Console(stderr=True, highlight=False)
_state = {"debug": False}


def _version(value: bool) -> None:
    if value:
        typer.echo(f"ilcrun {__version__}")
        raise typer.Exit()


@app.callback()
def main(
    version: bool = typer.Option(False, "--version", callback=_version, is_eager=True, help="Print the version and exit."),
    debug: bool = typer.Option(False, "--debug", help="Show full tracebacks instead of one-line errors."),
) -> None:
    """ilcrun: run, sweep and report ILC experiments."""
    _state["debug"] = debug


def _fail(exc: BaseException, code: int) -> None:
    if _state["debug"]:
        raise exc
    from rich.text import Text

    # no markup: messages quote user values such as [pi/4] that rich would read as tags
    err_console.print(Text.assemble(("error:", "bold red"), " ", " ".join(str(exc).split())), soft_wrap=True)
    if getattr(exc, "hard", False):  # a result file's write failed for want of space: HDF5 must not flush it again
        hard_exit(code)
    raise typer.Exit(code)


def hard_exit(code: int) -> None:
    """End the process now, without the interpreter's clean-up: after a write failed for want of space, closing the
    HDF5 file (which the library does at exit) would write again and can crash; what was flushed stays on disk."""
    import os

    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(code)


def default_output(stem: str) -> Path:
    return Path("results") / f"{stem}.h5"


@app.command()
def run(
    config: Path = typer.Argument(..., help="Experiment YAML file (see configs/two_link.yaml and the README)."),
    output: Optional[Path] = typer.Option(None, "-o", "--output", help="Result file (default: output_path in the config, else results/<config stem>.h5)."),
    force: bool = typer.Option(False, "--force", help="Replace an existing result file (only once the new run has finished)."),
    set_: list[str] = typer.Option([], "--set", help="Override a config field: --set controller.epsilon=0.5, list items by index "
                                   "(--set controller.feedback.upsilon.0=5). Repeatable; validated like the file."),
    resume: bool = typer.Option(False, "--resume", help="Continue the interrupted (killed, Ctrl-C) run of this output "
                                "and config from its last finished trial (same result as an uninterrupted run)."),
    quiet: bool = typer.Option(False, "-q", "--quiet", help="No progress bar or table."),
    max_work: Optional[float] = typer.Option(None, "--max-work", min=1, help="Refuse runs of more than this many simulated "
                                             "samples, (iterations + evaluation) x (horizon / dt + 1) [1e8]."),
) -> None:
    """Run the ILC iterations of one experiment and write every trial to an HDF5 file."""
    from rich.markup import escape

    from .config import check_work, load_config, run_work
    from .progress import make_progress
    from .experiment import Experiment
    from .journal import PlacementRefused, protect_as
    from .storage import ResultWriter

    try:
        loaded = load_config(config, set_)
        cfg = loaded.config
        check_work(run_work(cfg), max_work, str(config), f"(iterations + evaluation) x samples = "
                   f"{cfg.iterations + int(cfg.evaluation)} x {cfg.n_steps + 1}")
        exp = Experiment(loaded)
        out = output or (Path(loaded.config.output_path) if loaded.config.output_path else default_output(loaded.stem))
        writer = ResultWriter(out, force=force, protect=[protect_as(config, "config")], resume=resume)
        start = writer.resume_trials(exp) if resume else []
    except IlcrunError as exc:
        _fail(exc, 2)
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
    t0 = time.perf_counter()
    progress = make_progress(TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(), TextColumn("rms {task.fields[rms]}"),
                             TimeElapsedColumn(), TimeRemainingColumn(), console=console, disable=quiet, transient=False)
    try:
        with writer, progress:
            task = progress.add_task(f"{escape(loaded.name)}: rollouts", total=total, rms="-")
            if start:  # a resumed run: its finished trials
                progress.update(task, completed=len(start))
            writer.write_header(exp)

            def on_rollout(kind, j, ro):
                writer.on_rollout(kind, j, ro)
                progress.update(task, advance=1, rms=f"{ro.rms:.3g}" if not ro.diverged else "diverged")

            result = exp.run(on_rollout, start=start)
            progress.update(task, description=f"{escape(loaded.name)}: stability and certificate")
            from .analysis import analyze_run

            analysis = analyze_run(exp, result)
            writer.write_analysis(analysis)
            path = writer.finish(result)
    except KeyboardInterrupt:
        err_console.print(f"interrupted: {_kept(writer)} (status incomplete; continue with --resume)", markup=False,
                          soft_wrap=True)
        raise typer.Exit(130)
    except PlacementRefused as exc:
        _fail(exc, 2)
        return
    except IlcrunError as exc:
        err = type(exc)(f"{exc} [{_kept(writer)}, status incomplete]")
        err.hard = getattr(exc, "hard", False)
        _fail(err, 1)
        return
    wall = time.perf_counter() - t0

    if not quiet:
        n_it = len(result.iterations)
        done = sum(1 for ro in result.iterations if not ro.diverged and np.isfinite(ro.rms))
        trials = f"{n_it} iteration{'s' if n_it != 1 else ''}" + (f" ({done} finished)" if done != n_it else "")
        table = Table(title=f"{escape(loaded.name)}: {trials}, {wall:.2f} s")
        for col in ("iteration", "RMS y_d - y [rad]", "max |y_d - y| [rad]", "max |u| [N m]", "status"):
            table.add_column(col, justify="right")
        rows = [(str(j), ro) for j, ro in enumerate(result.iterations)]
        if result.evaluation is not None:
            rows.append(("eval", result.evaluation))
        for label, ro in rows:
            ok = np.isfinite(ro.q).all(axis=1)
            emax = float(np.max(np.abs(ro.y_d[ok, :, 0] - ro.y[ok, :, 0]))) if ok.any() else float("nan")
            umax = float(np.max(np.abs(ro.u[ok]))) if ok.any() else float("nan")
            status = f"diverged at {ro.diverged_at:.3f} s" if ro.diverged else "ok"
            table.add_row(label, f"{ro.rms:.4g}", f"{emax:.4g}", f"{umax:.4g}", status)
        console.print(table)
    if not quiet:
        print_analysis(analysis, exp)
    if result.status == "diverged":
        console.print(f"[yellow]{escape(result.message)}[/]")
    console.print(f"wrote {path} (status {result.status}, wall {wall:.2f} s)", markup=False, soft_wrap=True)


def _esc(text: str) -> str:
    from rich.markup import escape

    return escape(str(text))


def _kept(writer) -> str:
    """Where an unfinished run's trials are, in words (nothing finished: say so)."""
    n = writer.trials
    where = writer.final_path or writer.tmp
    if n == 0:
        return f"no trial had finished, no trial saved (header only: {where})" if Path(where).is_file() else \
            "no trial had finished, nothing saved"
    also = f" (and in {writer.folder} for --resume)" if writer.folder.exists() and where != writer.folder else ""
    return f"{n} finished trial{'s' if n != 1 else ''} saved in {where}{also}"


def _fmt_eigs(e) -> str:
    return ", ".join(f"{z.real:.3g}{z.imag:+.3g}i" if abs(z.imag) > 1e-12 else f"{z.real:.4g}" for z in e)


def print_analysis(an, exp) -> None:
    """Stability and certificate tables."""
    rep = an.stability
    t = Table(title="final equilibrium and stability (eq. 10)", show_header=True)
    t.add_column("quantity")
    t.add_column("value")
    if rep is not None:
        t.add_row("q_eq [rad]", ", ".join(f"{x:.4f}" for x in rep.q_eq))
        t.add_row("u_eq [N m]", ", ".join(f"{x:.4f}" for x in rep.u_eq))
        t.add_row("residual", f"{rep.residual:.2e} (solver started from {rep.guess_source})")
        t.add_row("open-loop eigenvalues [1/s]", _fmt_eigs(rep.eig_open))
        t.add_row("unstable / r m", f"{rep.n_unstable} / {exp.r * exp.plant.m}: "
                  + ("stabilizable (Prop. 1)" if rep.stabilizable else "NOT stabilizable (Prop. 1)"))
        t.add_row(f"closed-loop eigenvalues, as implemented (loop {rep.loop}) [1/s]", _fmt_eigs(rep.eig_closed))
        if rep.eig_closed_discrete is not None:
            t.add_row(f"  same, per step z (dt = {rep.dt:g} s)", _fmt_eigs(rep.eig_closed_discrete))
        agree = rep.closed_loop_agreement
        t.add_row("closed-loop eigenvalues, linear counterpart (Prop. 1)", _fmt_eigs(rep.eig_closed_linear_counterpart)
                  + (f" (max eigenvalue distance {agree:.2g} 1/s)" if np.isfinite(agree) else ""))
        t.add_row("closed loop", "[green]stable[/]" if rep.stable_closed else "[red]UNSTABLE[/]")
        t.add_row("||K - K_fb||_2 vs kappa", f"{rep.stiffness_distance:.4g} vs {rep.kappa:g}: "
                  + ("ok" if rep.stiffness_ok else "[red]exceeds kappa[/]"))
        t.add_row("feedback scale Gamma_fb", f"{rep.feedback_scale:g}" + (" (gain_rule kappa)" if exp.law.gain_rule == "kappa" else ""))
    for p in an.problems:
        t.add_row("[red]not computed[/]", _esc(p))
    c = an.certificate
    if c is not None:
        t.add_row("D(x) range / sign", f"[{an.diagnostics[-1]['D_min']:.4g}, {an.diagnostics[-1]['D_max']:.4g}] / "
                  f"{ {1: 'positive', -1: 'negative', 0: 'changes sign'}[an.diagnostics[-1]['D_sign']] }")
        t.add_row("pointwise |I - Lff Ups D|, 1/|I + Lfb Ups D|", f"{an.diagnostics[-1]['rho_ff_max']:.3g}, {an.diagnostics[-1]['rho_fb_max']:.3g}")
        colour = "green" if c.verdict.startswith("converges") else "red"
        t.add_row(f"certificate (about {c.about})", f"[{colour}]{_esc(c.summary())}[/]")
        t.add_row("  why", _esc(c.explanation()))
    console.print(t)
    notes = (list(rep.notes) if rep is not None else []) + (list(c.notes) if c is not None else [])
    notes.append("the certificate linearises the trial map about one trial (the core's tangent at dt); it cannot see "
                 "effects beyond that linearisation (other equilibria, large updates, a different plant)")
    if c is not None and exp.law.gain_rule == "kappa" and not c.verdict.startswith("converges"):
        notes.insert(0, f"gain_rule kappa chose Gamma_fb = {exp.law.scale_fb:.4g} (stable final equilibrium within "
                        f"kappa), but the learning certificate says '{c.verdict}': the rule does not make learning converge")
    for note in notes:
        console.print(f"note: {note}", markup=False, soft_wrap=True)


def _finite_or_null(x):
    """JSON for scripts: non-finite numbers (a diverged trial's spectral radius, a deadbeat mode's -inf) become null."""
    if isinstance(x, dict):
        return {k: _finite_or_null(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_finite_or_null(v) for v in x]
    if isinstance(x, (float, np.floating)):
        return float(x) if np.isfinite(x) else None
    if isinstance(x, (np.integer, np.bool_)):
        return x.item()
    return x


@app.command()
def certify(
    config: Path = typer.Argument(..., help="Experiment YAML file."),
    set_: list[str] = typer.Option([], "--set", help="Override a config field (as for `run`)."),
    json_: bool = typer.Option(False, "--json", help="Print the verdict and numbers as one JSON object (for scripts)."),
) -> None:
    """Before running: will learning converge? Simulates trial 0, linearises the trial-to-trial map about it on the
    trial's own time grid and reports its spectral radius, largest singular value and transient growth, with the
    stability report. Exit code: 0 converges, 1 explosive transient, diverges, no learning, not certified or relative
    degree lost, 2 bad input. With --json one JSON object on stdout (non-finite numbers as null)."""
    from .analysis import certify_config
    from .config import load_config
    from .experiment import Experiment

    try:
        loaded = load_config(config, set_)
        exp = Experiment(loaded)
    except IlcrunError as exc:
        _fail(exc, 2)
        return
    from .errors import RelativeDegreeError

    try:
        an, _ = certify_config(exp)
    except RelativeDegreeError as exc:  # a verdict on the law, not bad input
        from .tune import likely_fix

        fix = likely_fix(loaded, ("relative degree lost", float("inf"), float("inf")))
        if json_:
            import json

            typer.echo(json.dumps({"config": str(config), "verdict": "relative degree lost",
                                   "explanation": " ".join(str(exc).split()),
                                   "likely_fix": fix.line if fix else None, "likely_fix_set": fix.sets if fix else None}))
        elif fix:
            console.print(fix.line, markup=False, soft_wrap=True)
        _fail(exc, 1)
        return
    except IlcrunError as exc:
        _fail(exc, 2)
        return
    c = an.certificate
    fix = None
    if not c.verdict.startswith("converges"):
        from .tune import likely_fix

        def fin(x):
            return float(x) if x is not None and np.isfinite(x) else float("inf")
        fix = likely_fix(loaded, (c.verdict, fin(c.spectral_radius), fin(c.growth)))
    if json_:
        import json

        rep = an.stability
        out = {"config": str(config), "verdict": c.verdict, "explanation": c.explanation(),
               "spectral_radius": c.spectral_radius, "sigma_max": c.sigma_max, "growth": c.growth,
               "growth_iterations": c.growth_iterations, "samples": c.samples, "dt": c.dt, "notes": c.notes,
               "feedback_scale": exp.law.scale_fb if exp.law.feedback else 0.0, "loop": exp.law.loop,
               "stable_closed": None if rep is None else bool(rep.stable_closed),
               "stiffness_distance": None if rep is None else rep.stiffness_distance,
               "eig_closed": None if rep is None else [[z.real, z.imag] for z in rep.eig_closed],
               "problems": an.problems, "likely_fix": fix.line if fix else None,
               "likely_fix_set": fix.sets if fix else None}
        typer.echo(json.dumps(_finite_or_null(out), allow_nan=False))
    else:
        print_analysis(an, exp)
        console.print(f"verdict: {c.verdict} ({c.explanation()})", markup=False, soft_wrap=True)
        if fix:
            console.print(fix.line, markup=False, soft_wrap=True)
    raise typer.Exit(0 if c.verdict.startswith("converges") else 1)


def main_process(argv: list[str] | None = None) -> None:
    """The console script and ``python -m ilcrun``: a command-line usage error (unknown option, bad option value,
    missing argument) is one line ``error: ilcrun run: ...`` with exit code 2, like every other bad input."""
    from rich.text import Text

    try:
        code = app(args=argv, prog_name="ilcrun", standalone_mode=False)
    except Exception as exc:  # click's (typer's) UsageError family, matched by name: typer ships its own copy
        names = {c.__name__ for c in type(exc).__mro__}
        if "NoArgsIsHelpError" in names or ("UsageError" in names and not exc.format_message().strip()):
            sys.exit(2)  # the help was printed
        if "UsageError" in names and not _state["debug"]:
            ctx = getattr(exc, "ctx", None)
            where = getattr(ctx, "command_path", None) or "ilcrun"
            msg = " ".join(exc.format_message().split())
            err_console.print(Text.assemble(("error:", "bold red"), f" {where}: {msg} (see {where} --help)"), soft_wrap=True)
            sys.exit(2)
        if "Abort" in names:
            sys.exit(130)
        raise
    sys.exit(code if isinstance(code, int) else 0)


def entrypoint() -> None:  # pragma: no cover - console script
    main_process()


# --- command modules: each registers its commands on `app` (one line per module, keep at the end) ---
from .report_cli import register as _register_report; _register_report(app)
from .sweep_cli import register as _register_sweep; _register_sweep(app)
from .rerun_cli import register as _register_rerun; _register_rerun(app)
from .tune_cli import register as _register_tune; _register_tune(app)
