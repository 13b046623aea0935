"""``ilcrun learn``: the next trial's feedforward from a measured (or simulated) trial (thin layer over
:mod:`ilcrun.real_arm.learner`)."""

from __future__ import annotations

from pathlib import Path
from typing import Optional

import typer

from ilcrun.cli.common import console, err_console, fail, place_text
from ilcrun.cli.signals import exit_code

_HELP = (
    "Compute the feedforward of the next trial from a measured trial: TRIAL is an ilcrun run file (its learning trial "
    "--trial J, default the last) or a CSV of measured signals (columns t, q_<joint>, dq_<joint>, u_<actuated>, "
    "u_ff_<actuated>, optionally ddq_<joint>, y_<i>, dy_<i>, ddy_<i>; see the docs' how-to 'The real-arm loop', "
    "docs/how-to/real-arm.md). The update is the config's learning rule (law (4)-(6)) applied with the controller's "
    "model. Writes NEXT.csv "
    "with the column t and one column u_ff_<joint> per actuated joint, every number at full precision. With "
    "--initial no trial is read and the first trial's feedforward w_0 (the config's u0) is written. A CSV of a "
    "run's trial is written by `ilcrun export`.\n\n"
    "Check of the logged input: learn prints max |u_law - u| (the law's input (4) at the logged states against the "
    "logged u, also relative to max |u|) and a threshold computed from the trial: how much the logged outputs' "
    "deviation from the output map (measurement noise) moves the law's input, plus rounding (1e-9 max(1, max |u|)). "
    "Within it, the logged u is the law's input; above it, the arm's loop did not apply law (4) with this config "
    "(gains, dt, controller model, saturation or delays), and the update learns from a different loop.\n\n"
    "Exit code 0: written; 1: written, but --certify does not say the learning converges, or (nothing written) the "
    "decoupling matrix D(x) is singular at the measured states; 2: bad input or the output exists (use --force); 130: "
    "interrupted (Ctrl-C; 143 for SIGTERM; nothing written)."
)


def logged_input_line(learner, tr) -> str:
    """The console line of the logged-u check (:meth:`ilcrun.real_arm.learner.Learner.logged_input_check`): the
    difference, relative to max |u|, against the computed threshold (the logged outputs' noise effect + rounding)."""
    from ilcrun.real_arm.trial import prismatic

    c = learner.logged_input_check(tr)
    unit = "N" if prismatic(learner.exp.ctrl, c["joint"]) else "N m"
    rel = c["difference"] / c["u_max"] if c["u_max"] > 0 else float("inf")
    head = (f"logged u against the law's input (4) at the logged states: max difference {c['difference']:.3g} {unit} "
            f"({rel:.2g} of max|u| = {c['u_max']:.4g} {unit}; u_{c['joint']} at t = {c['at']:g} s); threshold "
            f"{c['threshold']:.3g} {unit} = noise effect {c['noise_effect']:.3g} (the law's input moved by the logged "
            f"outputs' deviation from h(q), J q', J q'' + J' q') + rounding {c['rounding']:.1g}")
    for b in c.get("implausible", ()):
        share = (f"{b['deviation'] / b['range']:.0%} of its range {b['range']:.3g}" if b["range"] > 0 else
                 "it is constant")
        head += (f"; the logged {b['column']} departs from {b['map']} at the logged states by {b['deviation']:.3g} "
                 f"({share}): more than measurement noise (a damaged or mislabelled column, or a model whose output "
                 "map is far from the arm's); the threshold counts it as noise and the update learns from it")
    if c["matters"]:
        return (head + ": ABOVE it, so the arm's loop did not apply law (4) with this config (gains, dt, controller "
                "model, saturation or delays differ); the update learns from the logged u regardless")
    return head + ": within it, the logged u is the law's input"


def register(app: typer.Typer) -> None:
    """Add the ``learn`` command to the ilcrun app."""

    @app.command(help=_HELP)
    def learn(
        config: Path = typer.Argument(..., help="Experiment YAML file (the arm, output, reference, grid and law)."),
        trial: Optional[Path] = typer.Argument(None, help="Run file (.h5 of `ilcrun run`) or CSV of measured signals."),
        output: Path = typer.Option(
            ..., "-o", "--output", help="The next feedforward, as CSV (never replaced without --force)."
        ),
        trial_index: Optional[int] = typer.Option(
            None,
            "--trial",
            help="Run file: which learning trial j (default the last); CSV: the measured trial's index j (default 0).",
        ),
        set_: list[str] = typer.Option([], "--set", metavar="FIELD=VALUE",
                                      help="Override a config field (as for `run`)."),
        certify_: bool = typer.Option(
            False,
            "--certify",
            help="Also certify learning about the measured trial (the "
            "trial map of the controller's model linearised about it).",
        ),
        initial: bool = typer.Option(False, "--initial", help="Write w_0, the first trial's feedforward (no TRIAL)."),
        force: bool = typer.Option(False, "--force", help="Replace an existing output file."),
        quiet: bool = typer.Option(False, "-q", "--quiet", help="Print nothing but errors."),
    ) -> None:
        from ilcrun.config import load_config
        from ilcrun.errors import IlcrunError

        try:  # the config is validated before the numerical stack is imported
            loaded = load_config(config, set_)
        except IlcrunError as exc:
            fail(exc, 2)
            return
        import h5py
        import numpy as np
        from rich.text import Text

        from ilcrun.errors import RelativeDegreeError
        from ilcrun.experiment.experiment import Experiment
        from ilcrun.real_arm.learner import Learner
        from ilcrun.real_arm.trial import (
            MeasuredTrial,
            TrialError,
            check_run_reference,
            feedforward_csv,
            run_config_differences,
        )
        from ilcrun.results import durable as journal

        def say(msg: str) -> None:
            if not quiet:
                console.print(Text(msg), soft_wrap=True)

        try:
            if initial and trial is not None:
                raise TrialError(f"{trial}: --initial writes w_0 and reads no trial; give TRIAL or --initial, not both")
            if not initial and trial is None:
                raise TrialError(
                    "TRIAL is missing: give a run file or a CSV of measured signals (or --initial for w_0)"
                )
            protect = [journal.protect_as(config, "config")]
            if trial is not None:
                protect.append(journal.protect_as(trial, "trial file"))
            if (output.exists() or output.is_symlink()) and not force:
                raise IlcrunError(f"{output}: exists; use --force to replace it, or -o another file")
            journal.check_replaceable(output, "feedforward file", protect=protect)
            if not output.parent.is_dir():
                raise IlcrunError(f"{output}: folder {output.parent} does not exist")
            learner = Learner(Experiment(loaded))  # as Learner.from_config(config, set_)
            exp = learner.exp
            if initial:
                w = learner.initial_feedforward()
                j, tr = -1, None
            else:
                assert trial is not None  # checked above: TRIAL is given without --initial
                is_run = trial.is_file() and h5py.is_hdf5(trial)
                if is_run:
                    tr, j = MeasuredTrial.from_run(trial, trial_index)
                    check_run_reference(trial, exp, config)
                    diff = run_config_differences(trial, exp)
                    if diff:
                        more = f" (+{len(diff) - 5} more)" if len(diff) > 5 else ""
                        err_console.print(Text(f"note: {trial}: the run's config differs from {config} in "
                                                   f"{', '.join(diff[:5])}{more}; the update is the one of {config}"),
                                              soft_wrap=True)
                else:
                    if trial_index is not None and trial_index < 0:
                        raise TrialError(f"--trial {trial_index}: a trial index is >= 0")
                    tr = MeasuredTrial.from_csv(trial, learner)
                    j = 0 if trial_index is None else trial_index
                ro = learner.rollout(tr)
                w = learner.update(ro, j, tr.source)
            cert = learner.certify(tr, ro) if (certify_ and tr is not None) else None
        except KeyboardInterrupt as stop:
            err_console.print(Text("interrupted: nothing was written"), soft_wrap=True)
            raise typer.Exit(exit_code(stop)) from None
        except RelativeDegreeError as exc:  # D(x) singular at the measured states: a verdict on the law, as in `run`
            fail(exc, 1)
            return
        except IlcrunError as exc:
            fail(exc, 2)
            return
        text = feedforward_csv(exp.t, w, learner.actuated)
        place_text(output, text, "feedforward file", force, protect)
        if tr is not None:
            step = float(np.max(np.abs(w - np.asarray(tr.u_ff, dtype=float))))
            say(f"trial {j} ({tr.source}): RMS {ro.rms:.4g} rad; next feedforward: max |w_{j + 1}| = "
                f"{float(np.max(np.abs(w))):.4g}, max |w_{j + 1} - w_{j}| = {step:.4g}")
            if not quiet:
                say(logged_input_line(learner, tr))
        else:
            say(f"w_0 (u0 = {exp.cfg.u0 if isinstance(exp.cfg.u0, str) else list(exp.cfg.u0)}): max |w_0| = "
                f"{float(np.max(np.abs(w))):.4g}")
        say(f"wrote {output} ({len(exp.t)} samples, dt = {exp.dt:g} s, columns t, "
            f"{', '.join('u_ff_' + a for a in learner.actuated)})")
        if cert is not None:
            assert tr is not None  # certified only about a measured trial
            console.print(Text(f"certificate about {tr.source}: {cert.summary()} ({cert.explanation()})"),
                              soft_wrap=True)
            if not cert.verdict.startswith("converges"):
                raise typer.Exit(1)
