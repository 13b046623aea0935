"""The per-trial console table that ``run`` and ``continue`` print (:func:`print_trials`), the stability and
certificate tables of ``run`` and ``certify`` (:func:`print_analysis`) and the evaluation rollout's disturbances in
words (:func:`disturbance_text`). Not a command: the command modules import it."""

from __future__ import annotations

from ilcrun.cli.common import console, esc


def disturbance_text(ds, exp) -> str:
    """The disturbances of a rollout in words: "kick 0.8 rad at 6 s" (displacement), "impulse 0.5 N m s at 2 s",
    "torque 1 N m from 2 to 2.5 s"; the joint is named when the arm has more than one actuated or moved joint."""
    import numpy as np

    from ilcrun.real_arm.trial import prismatic

    names = list(exp.plant.joint_names)
    many = len(names) > 1
    parts = []
    for d in ds:
        idx = [int(i) for i in np.atleast_1d(d.idx)]
        delta = [float(x) for x in np.atleast_1d(d.delta)]
        t0 = float(exp.t[min(int(d.k), len(exp.t) - 1)])
        vals = []
        for i, x in zip(idx, delta):
            lin = prismatic(exp.plant, names[i])
            unit = {"displacement": "m" if lin else "rad", "impulse": "N s" if lin else "N m s"}.get(
                d.kind, "N" if lin else "N m")
            vals.append(f"{x:g} {unit}" + (f" on {names[i]}" if many and len(idx) == 1 else f" {names[i]}"
                                           if many else ""))
        what = {"displacement": "kick", "impulse": "impulse", "torque": "torque"}.get(d.kind, d.kind)
        when = f"at {t0:g} s"
        if d.kind == "torque" and d.k_end is not None:
            when = f"from {t0:g} to {int(d.k_end) * float(exp.dt):g} s"
        parts.append(f"{what} {', '.join(vals)} {when}")
    return "; ".join(parts)


def print_trials(title: str, iterations, evaluation, exp, first: int = 0) -> None:
    """The per-trial table: RMS and max tracking error, max |u| and status per learning trial, then the evaluation
    rollout, its label naming the disturbances it includes ("eval (kick 0.8 rad on shoulder at 6 s)"); the learning
    trials are numbered from ``first``."""
    import numpy as np
    from rich.markup import escape
    from rich.table import Table

    table = Table(title=title)
    for col in ("iteration", "RMS y_d - y [rad]", "max |y_d - y| [rad]", "max |u| [N m]", "status"):
        table.add_column(escape(col), justify="right")  # "[rad]" is not a markup tag
    rows = [(str(j), ro) for j, ro in enumerate(iterations, first)]
    if evaluation is not None:
        ds = exp.problem.disturbances_for(None)
        rows.append((f"eval ({disturbance_text(ds, exp)})" if ds else "eval (no disturbance)", evaluation))
    for label, ro in rows:
        ok = np.isfinite(ro.q).all(axis=1)
        emax = float(np.max(np.abs(ro.y_d[ok, :, 0] - ro.y[ok, :, 0]))) if ok.any() else float("nan")
        umax = float(np.max(np.abs(ro.u[ok]))) if ok.any() else float("nan")
        status = f"diverged at {ro.diverged_at:.3f} s" if ro.diverged else "ok"
        if getattr(ro, "violation", None) is not None:
            status = f"left the safety envelope at {ro.diverged_at:.3f} s"
        table.add_row(escape(label), f"{ro.rms:.4g}", f"{emax:.4g}", f"{umax:.4g}", status)
    console.print(table)


def _fmt_eigs(e) -> str:
    return ", ".join(f"{z.real:.3g}{z.imag:+.3g}i" if abs(z.imag) > 1e-12 else f"{z.real:.4g}" for z in e)


def _path_rows(t, an) -> None:
    """||K - K_fb|| along the trials and the evaluation rollout, beside the equilibrium value."""
    import numpy as np

    k = an.kappa
    vals = [(j, d) for j, d in enumerate(an.diagnostics) if "stiffness_max" in d]
    if vals:
        j, d = max(vals, key=lambda x: x[1]["stiffness_max"] if np.isfinite(x[1]["stiffness_max"]) else -1.0)
        every = f", every {d['stiffness_every']}th sample and around the peak" if d["stiffness_every"] > 1 else ""
        where = f"trial {j}" if len(vals) > 1 else "the trial"
        ok = "ok" if not d["stiffness_max"] > k else "[red]exceeds kappa[/]"
        t.add_row("||K - K_fb||_2 along the path, max", f"{d['stiffness_max']:.4g} vs {k:g} in {where} at t = "
                  f"{d['stiffness_max_t']:.3f} s{every}: {ok}")
    ev = an.evaluation_stiffness
    if ev is not None:
        ok = "ok" if not ev["stiffness_max"] > k else "[red]exceeds kappa[/]"
        t.add_row("  same, evaluation rollout", f"{ev['stiffness_max']:.4g} vs {k:g} at t = "
                  f"{ev['stiffness_max_t']:.3f} s: {ok}")


def print_analysis(an, exp, show_stiffness: bool = True) -> None:
    """Stability and certificate tables."""
    import numpy as np
    from rich.table import Table
    from rich.text import Text

    rep = an.stability
    t = Table(title="final equilibrium and stability (eq. 10)", show_header=True)
    t.add_column("quantity")
    t.add_column("value")
    if rep is not None:
        t.add_row("q_eq [rad]", ", ".join(f"{x:.4f}" for x in rep.q_eq))
        t.add_row("u_eq [N m]", ", ".join(f"{x:.4f}" for x in rep.u_eq))
        t.add_row("residual", f"{rep.residual:.2e} (solver started from {rep.guess_source})")
        t.add_row("open-loop eigenvalues [1/s]", _fmt_eigs(rep.eig_open))
        t.add_row("unstable / r m", f"{rep.n_unstable} / {exp.r * exp.plant.m} (Prop. 1's count "
                  + ("allows" if rep.stabilizable else "rules out") + " stabilisation by some feedback)")
        t.add_row(f"closed-loop eigenvalues, as implemented (loop {rep.loop}) [1/s]", _fmt_eigs(rep.eig_closed))
        if rep.eig_closed_discrete is not None:
            t.add_row(f"  same, per step z (dt = {rep.dt:g} s)", _fmt_eigs(rep.eig_closed_discrete))
        agree = rep.closed_loop_agreement
        t.add_row("closed-loop eigenvalues, linear counterpart (Prop. 1)", _fmt_eigs(rep.eig_closed_linear_counterpart)
                  + (f" (max eigenvalue distance {agree:.2g} 1/s)" if np.isfinite(agree) else ""))
        t.add_row("closed loop", "[green]stable[/]" if rep.stable_closed else "[red]UNSTABLE[/]")
        t.add_row("||K - K_fb||_2 vs kappa (final equilibrium)", f"{rep.stiffness_distance:.4g} vs {rep.kappa:g}: "
                  + ("ok" if rep.stiffness_ok else "[red]exceeds kappa[/]"))
        t.add_row(
            "feedback scale Gamma_fb",
            f"{rep.feedback_scale:g}" + (" (gain_rule kappa)" if exp.law.gain_rule == "kappa" else ""),
        )
    _path_rows(t, an)
    for p in an.problems:
        t.add_row("[red]not computed[/]", esc(p))
    c = an.certificate
    if c is not None:
        t.add_row("D(x) range / sign", f"[{an.diagnostics[-1]['D_min']:.4g}, {an.diagnostics[-1]['D_max']:.4g}] / "
                  f"{ {1: 'positive', -1: 'negative', 0: 'changes sign'}[an.diagnostics[-1]['D_sign']] }")
        t.add_row(
            "pointwise |I - Lff Ups D|, 1/|I + Lfb Ups D|",
            f"{an.diagnostics[-1]['rho_ff_max']:.3g}, {an.diagnostics[-1]['rho_fb_max']:.3g}",
        )
        colour = "green" if c.verdict.startswith("converges") else "red"
        t.add_row(f"certificate (rule {c.rule}, about {c.about})", f"[{colour}]{esc(c.summary())}[/]")
        fp = c.fixed_point
        if fp is not None and np.isfinite(fp.rms_final):
            t.add_row("  predicted RMS y_d - y", f"{fp.rms_after:.4g} after {fp.updates} more update"
                      f"{'s' if fp.updates != 1 else ''}, {fp.rms_final:.4g} at convergence (this trial "
                      f"{fp.rms_about:.4g}, trial 0 {c.rms_reference:.4g}, tolerance {c.tolerance:g})")
        t.add_row("  why", esc(c.explanation()))
    console.print(t)
    notes = (list(rep.notes) if rep is not None else []) + (list(c.notes) if c is not None else [])
    notes.append("the certificate linearises the trial map about one trial (the core's tangent at dt); it cannot see "
                 "effects beyond that linearisation (other equilibria, large updates, a different plant)")
    if c is not None and exp.law.gain_rule == "kappa" and not c.verdict.startswith("converges") \
            and np.isfinite(c.spectral_radius):
        notes.insert(
            0,
            f"gain_rule kappa chose Gamma_fb = {exp.law.scale_fb:.4g} (stable final equilibrium within "
            f"kappa), but the learning certificate says '{c.verdict}': the rule does not make learning converge",
        )
    basis = getattr(exp.problem, "basis", None)
    if basis is not None:  # controller.learning.basis: what the feedforward is (ilcrun.law.basis)
        res = exp.problem.initial_projection_residual()
        notes.append(f"feedforward w = Phi theta over {basis.size} cubic B-splines per input" if basis.degree == 3
                     else f"feedforward w = Phi theta over {basis.size} B-splines of degree {basis.degree} per input")
        notes[-1] += (f" (knots every {basis.spacing:.4g} s); u0 projected onto them by least squares, largest "
                      f"change {float(np.max(res)):.2g} N m")
    for note in notes:
        console.print(f"note: {note}", markup=False, soft_wrap=True)
    for line in an.stiffness_exceeded() if show_stiffness else []:
        console.print(Text(f"stiffness bound exceeded: {line}", style="red"), soft_wrap=True)
