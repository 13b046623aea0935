"""Add learning trials to a finished run (``ilcrun continue``): the same mechanism as resuming an interrupted run.

A run file holds everything the trial loop needs to go on: the validated config (``/config_resolved``), the URDF
text, and every learning trial j = 0 .. J-1 bit for bit (trial J-1's u, u_ff = w_{J-1}, e and D give
w_J = next_feedforward(trial J-1), law (4)). :func:`continue_run` rebuilds the experiment from the file
(:func:`ilcrun.experiment.replay.stored_experiment`) with ``iterations = J + N``, hands the J stored trials to the
trial loop
as its start (``run_trials(start=...)``, exactly as ``ilcrun run --resume`` hands over the finished trials of an
interrupted run), and lets it run trials J .. J+N-1 and the evaluation rollout (redone with the new last
feedforward). Noise is seeded per trial (stream (seed, j + 1)), the Q-filter acts inside the update: the result
equals a run configured with J + N iterations from the start (the tests check it bit for bit).

The new file is the run file of that longer run: ``/config_resolved`` says J + N iterations, ``/config`` keeps the
original YAML text, the root attribute ``continued_from`` names the original. The original is never modified; it
is replaced only when ``-o`` names it and ``--force`` is given (then only once the continued run has finished, by
:func:`ilcrun.results.durable.place`; its trials are in the new file bit for bit, its evaluation rollout and analysis
are
redone).
"""

from __future__ import annotations

import tempfile
from pathlib import Path
from typing import Callable

from ilcrun.errors import IlcrunError
from ilcrun.results import names as N


class ContinueError(IlcrunError):
    """The run file cannot be continued (not a finished run file, a bad trial count, ...)."""


def default_continue_path(path: str | Path) -> Path:
    """``<stem>.continued.h5`` beside the original."""
    p = Path(path)
    return p.with_name(f"{p.stem}.continued.h5")


def _check_source(path: Path, n: int, max_work: float | None = None, command: str = "continue") -> int:
    """The number J of stored learning trials of a finished, non-diverged run file; else one ContinueError line
    naming ``command`` (continue, certify)."""
    from ilcrun.results.readers import ResultFileError, RunFile

    if isinstance(n, bool) or not isinstance(n, int) or n <= 0:
        raise ContinueError(f"{path}: --iterations = {n!r}: must be a whole number >= 1 (the learning trials to add)")
    try:
        run = RunFile(path)
    except ResultFileError as exc:
        raise ContinueError(f"{exc}; {command} needs the result file of one `ilcrun run`") from None
    with run:
        status, message = run.status, run.message
        keys = run.trial_keys()
        resolved = run.config_resolved
        text = run.config_resolved_text
        iterations = resolved.get("iterations")
        diverged = run.diverged_trials()
    if not text:
        raise ContinueError(f"{path}: damaged result file: /config_resolved: missing ({command} rebuilds the "
                            "experiment from the stored config)")
    if not resolved:
        import json

        try:
            got = json.loads(text)
            why = f"holds JSON {type(got).__name__}, not an object"
        except ValueError:
            why = "is not valid JSON"
        raise ContinueError(f"{path}: damaged result file: /config_resolved: {why} ({command} rebuilds the "
                            "experiment from the stored config)")
    if status == N.STATUS_DIVERGED or diverged:
        where = f" (trial {diverged[0]})" if diverged else ""
        what = "state to continue from" if command == "continue" else f"trial to {command} about"
        raise ContinueError(f"{path}: status = diverged{where}: {message or 'the run diverged'}; a diverged run has "
                            f"no {what}")
    if status != N.STATUS_COMPLETE:
        failed = bool(message) and "interrupt" not in message.lower()  # a failed trial (relative degree lost, ...)
        hint = ("; it stopped on a failed trial (its message above), which resuming the run would repeat: change "
                "the config" if failed else "; finish an interrupted one with `ilcrun run CONFIG --resume`")
        raise ContinueError(f"{path}: status = {status!r}{': ' + message if message else ''}; {command} needs a "
                            f"finished run (status complete){hint}")
    if keys != [N.trial_name(j) for j in range(len(keys))] or not keys:
        raise ContinueError(f"{path}: /iterations holds {', '.join(keys) or 'no trials'}; expected 0000 .. "
                            f"{N.trial_name(max(len(keys), 1) - 1)} without gaps")
    if iterations != len(keys):
        raise ContinueError(f"{path}: /config_resolved iterations = {iterations!r} but /iterations holds "
                            f"{len(keys)} trials")
    _check_work(path, n, resolved, max_work, command)
    return len(keys)


def _check_work(path: Path, n: int, resolved: dict, max_work: float | None, command: str = "continue") -> None:
    """The work bound of `run` (:func:`ilcrun.config.budget.check_work`) on the rollouts continue simulates: the n
    new trials and the evaluation rollout, each of horizon / dt + 1 samples. For ``certify`` (one trial rebuilt and
    linearised, no --max-work): the grid of the stored config against the bound on the steps of one rollout."""
    from ilcrun.config.budget import MAX_STEPS, check_work

    try:
        samples = int(round(float(resolved["horizon"]) / float(resolved["dt"]))) + 1
    except (KeyError, TypeError, ValueError, ZeroDivisionError, OverflowError):
        return  # an unreadable grid is reported where the stored experiment is built
    if command != "continue":
        if samples - 1 > MAX_STEPS:
            raise ContinueError(f"{path}: /config_resolved: horizon / dt = {resolved['horizon']!r} / "
                                f"{resolved['dt']!r} = {samples - 1:.3g} steps; at most {MAX_STEPS:.3g} (a damaged "
                                "file? ilcrun run refuses such a grid)")
        return
    ev = int(bool(resolved.get("evaluation", False)))
    check_work((n + ev) * samples, max_work, f"{path}: continue -n {n}",
               f"(new iterations + evaluation) x samples = {n + ev} x {samples}")


def continue_run(path: str | Path, n: int, output: str | Path | None = None, force: bool = False,
                 on_rollout: Callable[[str, int | None, object], None] | None = None, max_work: float | None = None):
    """Add ``n`` learning trials to the finished run ``path`` and write the longer run to ``output``
    (default :func:`default_continue_path`). Returns (new file, result, analysis, experiment, J).

    Raises :class:`~ilcrun.errors.IlcrunError` (one line) when ``path`` is not a finished run file, ``n < 1``, or
    ``output`` exists without ``force`` (``output`` = ``path`` needs ``force``)."""
    from ilcrun.analysis.run import analyze_run
    from ilcrun.experiment.replay import stored_experiment
    from ilcrun.loop.rollout import Rollout
    from ilcrun.results import ResultWriter, RunFile
    from ilcrun.rules.base import saturation

    path = Path(path)
    out = Path(output) if output is not None else default_continue_path(path)
    replace_original = out.exists() and path.exists() and out.resolve() == path.resolve()
    if replace_original and not force:
        raise ContinueError(f"{out}: is the run being continued; use --force to replace it with the longer run once "
                            "that has finished, or choose another -o")
    from ilcrun.results import durable as journal

    source_identity = journal.identity(path)  # before reading: a replace of it meanwhile is seen at placement
    J = _check_source(path, n, max_work)
    with tempfile.TemporaryDirectory(prefix="ilcrun-continue-") as tmp:
        exp = stored_experiment(path, Path(tmp), {"iterations": J + int(n)})
        from ilcrun.config.budget import check_memory, run_work

        check_memory(run_work(exp.cfg), exp.plant.n, exp.plant.m, exp.output.p, max_work, f"{path}: continue -n {n}",
                     f"(stored + new iterations + evaluation) x samples = {J} + {n} + {int(exp.cfg.evaluation)} x "
                     f"{exp.cfg.n_steps + 1}")
        with RunFile(path) as run:  # the stored trials, bit for bit: the trial loop's start
            start = [Rollout(**run.rollout_fields(j, exp.y_d)) for j in range(J)]
        _check_grid(path, start, exp)
        writer = ResultWriter(out, force=force, protect=[] if replace_original else [path])
        if replace_original:  # replace the original only if it is still the file read (another continue onto it
            writer.replace_if = source_identity  # may have finished meanwhile: its result is kept)
        try:
            with writer:
                assert writer.f is not None  # the header piece, open until write_header
                writer.f.attrs[N.ATTR_CONTINUED_FROM] = str(path)
                writer.write_header(exp.problem, exp.provenance)
                for j, ro in enumerate(start):  # the run folder holds them as an interrupted run's pieces would
                    writer.write_iteration(j, ro)

                def _on(kind: str, j: int | None, ro) -> None:
                    writer.on_rollout(kind, j, ro)
                    if on_rollout:
                        on_rollout(kind, j, ro)

                result = exp.run(_on, start=start)
                analysis = analyze_run(exp.problem, result, rule=exp.rule)
                writer.write_analysis(analysis)
                new = writer.finish(result, saturation)
        except KeyboardInterrupt as stop:  # what was kept, for the command's line (the writer placed it on exit)
            stop.ilcrun_kept = (writer.trials, Path(writer.final_path or writer.tmp), J)  # type: ignore[attr-defined]
            # the interrupt came after the finished result had been placed (it is held during the placement)
            stop.ilcrun_placed = (writer.final_path is not None and Path(writer.final_path) == writer.path  # type: ignore[attr-defined]
                                  and not writer.refused and writer.placed_complete)
            raise
    return new, result, analysis, exp, J


def _check_grid(path: Path, start: list, exp) -> None:
    """The stored trials are on the grid of the stored config (horizon / dt + 1 samples, the same inputs): else the
    file's /config_resolved does not describe its trials (damaged or edited), one ContinueError line."""
    import numpy as np

    for j, ro in enumerate(start):
        if len(ro.t) != exp.N or np.shape(ro.u_ff) != (exp.N, exp.ctrl.m):
            raise ContinueError(f"{path}: damaged result file: /iterations/{j:04d} has {len(ro.t)} samples of "
                                f"{np.shape(ro.u_ff)[-1] if np.ndim(ro.u_ff) == 2 else '?'} inputs but "
                                f"/config_resolved's grid (horizon / dt + 1) has {exp.N} of {exp.ctrl.m}: the stored "
                                "config does not describe the stored trials")


def certify_stored(path: str | Path, tolerance: float | None = None):
    """The certificate of a finished run about its last trial J - 1 (``ilcrun certify RESULT.h5``: will ``continue``
    keep learning?): the experiment rebuilt from the file, the stored last trial (bit for bit), the stability report
    about its end state, the certificate with the run's rule predicting the RMS after J more trials (``continue -n J``)
    and at convergence, trial 0's RMS the reference of "biased". Returns (analysis, experiment, J); one
    :class:`ContinueError` line when the file is not a finished, non-diverged run file."""
    from types import SimpleNamespace

    from ilcrun.analysis.certificate import certify
    from ilcrun.analysis.run import NUMERIC_ERRORS, RunAnalysis, numeric_problem, pointwise_factors
    from ilcrun.analysis.stability import analyze, path_stiffness
    from ilcrun.experiment.replay import stored_experiment
    from ilcrun.loop.rollout import Rollout
    from ilcrun.results import RunFile

    path = Path(path)
    J = _check_source(path, 1, command="certify")
    with tempfile.TemporaryDirectory(prefix="ilcrun-certify-") as tmp:
        exp = stored_experiment(path, Path(tmp))
        problem = exp.problem
        with RunFile(path) as run:
            last = Rollout(**run.rollout_fields(J - 1, exp.y_d))
            rms0 = float(run.rollout_fields(0, exp.y_d)["rms"]) if J > 1 else float(last.rms)
            try:  # the run's evaluation rollout (with its disturbance), for the stiffness along its path
                ev = Rollout(**run.rollout_fields(None, exp.y_d))
            except KeyError:
                ev = None
        problems: list[str] = []
        try:
            rep = analyze(problem, SimpleNamespace(iterations=[last], evaluation=None))
        except IlcrunError as exc:
            rep, problems = None, [f"stability report: {exc}"]
        except NUMERIC_ERRORS as exc:
            rep, problems = None, [numeric_problem("stability report", exc)]
        try:
            cert = certify(problem, last, last.u_ff, rep, about=f"iteration {J - 1} of {path.name}",
                           noise=last.noise, disturbances=problem.disturbances_for(J - 1),
                           equilibrium_problem="; ".join(problems), rule=exp.rule, j=J - 1, updates=J,
                           rms_reference=rms0, tolerance=tolerance)
        except NUMERIC_ERRORS as exc:
            raise IlcrunError(numeric_problem("certificate", exc)) from None
        diag = pointwise_factors(problem.law, last.D, last.D_plant)
        diag.update(path_stiffness(problem, last, problem.disturbances_for(J - 1)))
        ev_stiff = None if ev is None else path_stiffness(problem, ev, problem.disturbances_for(None))
    return RunAnalysis(rep, cert, [diag], problems, ev_stiff, problem.kappa), exp, J
