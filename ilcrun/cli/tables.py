"""The per-trial console table that ``run`` and ``continue`` print (:func:`print_trials`) and the evaluation
rollout's disturbances in words (:func:`disturbance_text`). Not a command: the command modules import it."""

from __future__ import annotations

import numpy as np
from rich.table import Table

from ilcrun.cli.common import console


def disturbance_text(ds, exp) -> str:
    """The disturbances of a rollout in words: "kick 0.8 rad at 6 s" (displacement), "impulse 0.5 N m s at 2 s",
    "torque 1 N m from 2 to 2.5 s"; the joint is named when the arm has more than one actuated or moved joint."""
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
    from rich.markup import escape

    table = Table(title=title)
    for col in ("iteration", "RMS y_d - y [rad]", "max |y_d - y| [rad]", "max |u| [N m]", "status"):
        table.add_column(col, justify="right")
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
