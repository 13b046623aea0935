"""``ilcrun sweep``: a gain grid of one experiment, run locally or on a Dask cluster (over :mod:`ilcrun.sweep`)."""

from __future__ import annotations

import math
import time
from pathlib import Path
from typing import Any, Optional

import typer

from ilcrun.cli.common import console, err_console, fail
from ilcrun.cli.signals import exit_code


def register(app: typer.Typer) -> None:
    @app.command()
    def sweep(
        sweep_file: Path = typer.Argument(
            ..., help="Sweep YAML file (see configs/sweeps/two_link_gains.yaml and the README)."
        ),
        output: Optional[Path] = typer.Option(
            None, "-o", "--output", help="Result file (default: results/<sweep stem>.h5)."
        ),
        force: bool = typer.Option(
            False, "--force", help="Replace an existing result file (only once the sweep has finished)."
        ),
        resume: bool = typer.Option(
            False,
            "--resume",
            help="Keep the points already in the result file (matched by their "
            "parameter values) and simulate only the others.",
        ),
        scheduler: Optional[str] = typer.Option(
            None,
            "--scheduler",
            help="Run the chunks on a Dask distributed cluster, "
            "e.g. tcp://127.0.0.1:8786 (default: this machine, nothing to start).",
        ),
        workers: Optional[int] = typer.Option(
            None,
            "--workers",
            min=1,
            help="Local worker processes (default: the number of cores; "
            "a small sweep, under about 8 s of work, runs in this process).",
        ),
        chunk: Optional[int] = typer.Option(
            None,
            "--chunk",
            min=1,
            help="Points per lockstep batch (default: the points split evenly over the workers, at most 64).",
        ),
        quiet: bool = typer.Option(False, "-q", "--quiet", help="No progress bar or table."),
        max_work: Optional[float] = typer.Option(
            None,
            "--max-work",
            min=1,
            help="Refuse sweeps of more than this many "
            "simulated samples in total, the sum over the points of (iterations + "
            "evaluation) x (horizon / dt + 1), each point counted at least 1000 [1e8].",
        ),
    ) -> None:
        """Run a grid (or zip) of experiment variants in lockstep batches; write one HDF5 file with a result table.

        Exit code 0: written (points that diverged, left the safety envelope or failed are rows of the table with
        their status); 1: the sweep stopped on an error of the experiments (the finished points are kept); 2: bad
        input (the sweep file, its base config or a point does not validate, --resume onto a file of another sweep)
        or the output cannot be placed; 130 (Ctrl-C) or 143 (SIGTERM): interrupted, finished points and trials kept
        for --resume."""
        from ilcrun.errors import IlcrunError
        from ilcrun.sweep.spec import load_sweep_spec

        if force and resume:
            fail(IlcrunError("--force and --resume exclude each other (start over, or complete the file)"), 2)
        try:
            from ilcrun.config import default_result_file

            skip: set[str] = set()
            if resume:  # the points the file already holds are validated, not built again
                from ilcrun.sweep.resume import finished_keys

                plain = load_sweep_spec(sweep_file, build=False, max_work=max_work)
                skip = finished_keys(plain, output or default_result_file(plain.name))
            # the validation bar starts with the first validated point: a sweep file or base config that is bad
            # input fails before rich's progress is imported (a one-line error costs the imports it needs)
            checking = _LazyBar(sweep_file.name, quiet)
            try:
                sw = load_sweep_spec(sweep_file, max_work=max_work, skip_build=skip, on_validated=checking.update)
            finally:
                checking.stop()
            from ilcrun.results.durable import PlacementRefused
            from ilcrun.sweep import SweepWriter, run_sweep

            out = output or default_result_file(sw.name)
            writer = SweepWriter(out, sw, force=force, resume=resume)
            from ilcrun.sweep.executors import DaskExecutor, Executor, LocalExecutor

            executor: Executor = DaskExecutor(scheduler) if scheduler else LocalExecutor(workers)
        except IlcrunError as exc:
            fail(exc, 2)
            return

        from rich.markup import escape
        from rich.progress import BarColumn, MofNCompleteColumn, TextColumn, TimeElapsedColumn, TimeRemainingColumn

        from ilcrun.cli.progress import make_progress

        t0 = time.perf_counter()
        progress = make_progress(
            TextColumn("{task.description}"),
            BarColumn(bar_width=24),
            MofNCompleteColumn(),
            TextColumn("{task.fields[rate]}"),
            TimeElapsedColumn(),
            TextColumn("ETA"),
            TimeRemainingColumn(),
            console=console,
            disable=quiet,
            transient=False,
        )
        counts = {"complete": 0, "diverged": 0, "unsafe": 0, "error": 0}
        try:
            with writer:
                todo = len(sw.points) - len(writer.done)
                work = sum(pt.work for pt in sw.points if pt.key not in writer.done)
                if scheduler:
                    where = f"on {scheduler}"
                elif executor.workers_for(work) == 1:
                    where = "in this process"
                else:
                    where = f"on {executor.workers} local worker processes"
                if writer.leftovers:
                    err_console.print(f"note: interrupted sweep(s) of {out} left finished points or trials in "
                                      f"{', '.join(str(d) for d in writer.leftovers)}; complete them with --resume",
                                      markup=False, soft_wrap=True)
                if not quiet:
                    console.print(
                        f"sweep {sw.name}: {todo} of {len(sw.points)} points to simulate {where}", markup=False
                    )
                with progress:
                    task = progress.add_task(f"{escape(sw.name)}: points", total=max(todo, 1), rate="")

                    def on_progress(delta):
                        progress.advance(task, delta)
                        el = time.perf_counter() - t0
                        done = progress.tasks[0].completed
                        progress.update(task, rate=f"{done / el:.2f} pt/s" if el > 0 and done > 0 else "")

                    def on_point(rec):
                        counts[rec["status"]] = counts.get(rec["status"], 0) + 1

                    if resume and (writer.done or writer.partial):
                        extra = (
                            f", {writer.partial_trials()} finished trials of {len(writer.partial)} unfinished points"
                            if writer.partial
                            else ""
                        )
                        console.print(
                            f"resuming {writer.source}: {len(writer.done)} of {len(sw.points)} points already "
                            f"done{extra}",
                            markup=False,
                            soft_wrap=True,
                        )
                    path = run_sweep(sw, writer, executor, chunk_size=chunk, on_point=on_point, on_progress=on_progress)
                    progress.update(task, completed=max(todo, 1))
        except KeyboardInterrupt as stop:
            err_console.print(f"interrupted: {_kept(writer)}", markup=False, soft_wrap=True)
            raise typer.Exit(exit_code(stop)) from None
        except PlacementRefused as exc:
            fail(exc, 2)
            return
        except IlcrunError as exc:
            err = type(exc)(f"{exc} [{_kept(writer)}]")
            err.hard = exc.hard
            fail(err, 1)
            return
        finally:
            executor.close()
        wall = time.perf_counter() - t0
        if not quiet:
            _print_best(console, path, sw)
        n = len(sw.points)
        unsafe = f"{counts['unsafe']} left the safety envelope, " if counts["unsafe"] else ""
        console.print(f"wrote {path}: {n} points ({counts['complete']} complete, {counts['diverged']} diverged, "
                      f"{unsafe}{counts['error']} errors this run), wall {wall:.2f} s", markup=False)


class _LazyBar:
    """The "validating points" bar, started at the first validated point (rich's progress is imported then)."""

    def __init__(self, name: str, quiet: bool):
        self.name, self.quiet = name, quiet
        self.bar: Any = None
        self.task: Any = None

    def update(self, done: int, total: int) -> None:
        if self.bar is None:
            from rich.markup import escape
            from rich.progress import BarColumn, MofNCompleteColumn, TextColumn, TimeElapsedColumn

            from ilcrun.cli.progress import make_progress

            self.bar = make_progress(TextColumn("{task.description}"), BarColumn(bar_width=24), MofNCompleteColumn(),
                                     TimeElapsedColumn(), console=console, disable=self.quiet, transient=True)
            self.bar.__enter__()
            self.task = self.bar.add_task(f"{escape(self.name)}: validating points", total=total)
        self.bar.update(self.task, completed=done, total=total)

    def stop(self) -> None:
        if self.bar is not None:
            self.bar.__exit__(None, None, None)
            self.bar = None


def _kept(writer) -> str:
    """What an interrupted sweep kept, in words (nothing finished: say so; placed complete: say that)."""
    if writer.final_path is not None and writer.final_path == writer.path and not writer.refused:
        from ilcrun.cli.common import result_status

        status = result_status(writer.path)
        if status and status != "incomplete":
            return f"the sweep had finished: {writer.path} was written (status {status}; nothing to resume)"
    points, trials, partial = writer.kept()
    if points == 0 and trials == 0:
        return "no point and no learning trial had finished; nothing saved"
    where = []
    if writer.final_path is not None and writer.final_path != writer.folder:
        where.append(str(writer.final_path))
    if writer.folder.exists():
        where.append(str(writer.folder))
    parts = [f"{points} finished point{'s' if points != 1 else ''}"] if points else []
    if trials:
        parts.append(f"{trials} finished learning trial{'s' if trials != 1 else ''} of {partial} unfinished point"
                     f"{'s' if partial != 1 else ''}")
    what = " and ".join(parts)
    return f"{what} saved in {' and '.join(where)} (status incomplete; complete it with --resume)"


def column_names(axes: list[str]) -> list[str]:
    """Short, unique column names for the swept paths: the law's symbols (Gamma_fb, eps, Ups_ff,2), else the path's
    last parts; the console prints which path each stands for below the table."""
    from ilcrun.report.sweep_figures import plain_symbol

    names = [plain_symbol(a) for a in axes]
    out = []
    for a, nm in zip(axes, names):
        if names.count(nm) > 1 or not nm:
            nm = a
        out.append(nm)
    return out


def _print_best(console, path: Path, sw) -> None:
    from rich.markup import escape
    from rich.table import Table

    from ilcrun.results import SweepFile

    with SweepFile(path) as sf:  # one ranking (each point's own kappa), the one ilcrun report uses
        table, notes = sf.table, set(sf.notes)
        idx = sf.best()
        kappa = sf.kappa
        title = "best points by final RMS (complete, stable, ||K - K_fb|| <= kappa)"
        if len(idx) == 0:
            idx = sf.best(require_stable=False)
            title = "no point is stable within kappa: best points by final RMS among the complete ones"
    axes = [a for a in sw.axis_names if len(sw.axes[a]) > 1] or list(sw.axis_names)
    heads = column_names(axes)
    t = Table(title=title)
    for c in heads + ["final RMS [rad]", "trials to tol", "stable", "||K - K_fb||", "status"]:
        # headers wrap at spaces, never shortened to "feedb…"
        t.add_column(escape(c), justify="right", min_width=max(len(w) for w in c.split()), overflow="fold")
    for i in idx:
        row = table[i]
        cells = []
        for a in axes:
            v = row[a]
            cells.append(f"{v:.4g}" if isinstance(v, float) else str(v))
        sd = float(row["stiffness_distance"])
        its = int(row["iterations_to_tol"])
        cells += [f"{row['final_rms']:.4g}", str(its) if its >= 0 else "n.r.", str(bool(row["stable"])),
                  "-" if math.isnan(sd) else f"{sd:.3g}", _text(row["status"])]
        t.add_row(*(escape(c) for c in cells))
    console.print(t)
    _print_left_out(console, table, kappa, axes, heads, require_stable=title.startswith("best points"))
    legend = [f"{h} = {a}" for h, a in zip(heads, axes) if h != a]
    if legend:
        console.print(escape("columns: " + ", ".join(legend) + "; n.r.: tolerance not reached"), soft_wrap=True)
    for note in sorted(notes)[:3]:
        console.print(f"[yellow]note:[/] {escape(note)}")


def left_out_reason(row, kappa: float, require_stable: bool) -> str | None:
    """Why a sweep point is not in the best-points list (None: it is eligible): failed (not complete or no finite
    final RMS), unstable (closed loop not stable) or over kappa (||K - K_fb||_2 > kappa)."""
    status = _text(row["status"])
    rms = float(row["final_rms"])
    if status != "complete" or not math.isfinite(rms):
        reason = f"failed ({status})" if status != "complete" else "failed (no finite final RMS)"
        return reason
    if not require_stable:
        return None
    reasons = []
    if not bool(row["stable"]):
        reasons.append("unstable")
    sd = float(row["stiffness_distance"])
    if not (sd <= kappa):
        reasons.append(f"over kappa ({'-' if math.isnan(sd) else f'{sd:.3g}'} > {kappa:g})")
    return ", ".join(reasons) or None


def _print_left_out(console, table, kappa, axes, heads, require_stable: bool) -> None:
    """One line per point left out of the best-points list with the reason (over kappa, unstable, failed)."""
    import numpy as np
    from rich.markup import escape

    kap = np.broadcast_to(np.asarray(kappa, float), (len(table),))
    out = []
    for i in range(len(table)):
        why = left_out_reason(table[i], float(kap[i]), require_stable)
        if why is None:
            continue
        where = ", ".join(f"{h} = {table[i][a]:.4g}" if isinstance(table[i][a], float) else f"{h} = {table[i][a]}"
                          for h, a in zip(heads, axes))
        out.append(f"  {where}: {why}")
    if out:
        console.print(escape(f"left out of the best points ({len(out)} of {len(table)}):"), soft_wrap=True)
        for line in out[:20]:
            console.print(escape(line), soft_wrap=True)
        if len(out) > 20:
            console.print(escape(f"  ... and {len(out) - 20} more (the full table: ilcrun report or /table)"),
                          soft_wrap=True)


def _text(v: object) -> str:
    """A table cell's text (schema 3 stores UTF-8 strings, older files bytes)."""
    return v.decode("utf-8", "replace") if isinstance(v, bytes) else str(v)
