"""How the commands show the diagnosis along the path (:mod:`ilcrun.analysis.diagnosis`) and end with a verdict.

A :class:`ilcrun.errors.VerdictError` (no law of the configured kind can solve the problem, e.g. the kappa rule finds
no feedback scale) ends ``run``, ``certify`` and ``tune`` with exit 1: the kappa table (the scales grouped into runs
of one outcome), the diagnosis lines and the one-line cause. Not a command module: the commands import it.
"""

from __future__ import annotations

from typing import Any, NoReturn

from rich.table import Table
from rich.text import Text

from ilcrun.cli.common import console, fail, say


def diagnosis_of(loaded, problem=None, table=None) -> Any:
    """The diagnosis of a config's problem (``problem``: one already built, e.g. the one a verdict carries), or
    None when it cannot be built (the command reports that error itself)."""
    from ilcrun.errors import IlcrunError
    from ilcrun.experiment.experiment import Experiment, config_diagnosis

    try:
        if problem is None:
            exp = Experiment(loaded)
            return exp.diagnosis()
        return config_diagnosis(loaded, problem, table)
    except IlcrunError:
        return None


def print_diagnosis(d, context: bool = True) -> None:
    """``problem: <line>`` for every finding, after ``diagnosis: <line>`` for every context line (with ``context``)."""
    if d is None:
        return
    if context:
        for line in d.lines:
            say(f"diagnosis: {line}")
    for line in d.findings:
        say(f"problem: {line}")


def diagnosis_json(d) -> dict | None:
    """The diagnosis for ``--json`` output: its lines, findings and blocking findings."""
    if d is None:
        return None
    return {"lines": list(d.lines), "findings": list(d.findings), "blocking": list(d.blocking),
            "configured_kind": d.configured, "stabilizable": d.stabilizable,
            "D_crossings": d.crossings.tolist(), "zeros_final": [[z.real, z.imag] for z in d.zeros_final],
            "kinds": {k: {"final": v.final, "path": v.path, "gain": v.gain, "min_distance": v.min_distance}
                      for k, v in d.kinds.items()}}


def print_kappa_table(rows, kappa: float) -> None:
    """The kappa rule's table, consecutive scales of one outcome (stable or not, within kappa or not) on one row."""
    if not rows:
        return
    t = Table(title=Text(f"feedback scales tried by the kappa rule (final equilibrium, kappa = {kappa:g})"))
    for c in ("Gamma_fb from", "to", "points", "closed loop", "||K - K_fb||_2"):
        t.add_column(c)
    groups: list[list] = []
    for g, st, d in rows:
        key = (bool(st), bool(d <= kappa))
        if groups and groups[-1][0] == key:
            groups[-1][1].append((g, d))
        else:
            groups.append([key, [(g, d)]])
    for (st, ok), pts in groups:
        ds = [d for _, d in pts]
        t.add_row(f"{pts[0][0]:.4g}", f"{pts[-1][0]:.4g}", str(len(pts)), "stable" if st else "UNSTABLE",
                  f"{min(ds):.3g} .. {max(ds):.3g}" + ("" if ok else " (> kappa)"))
    console.print(t)


def verdict_exit(exc, loaded, json_: bool = False) -> NoReturn:
    """End a command on a :class:`ilcrun.errors.VerdictError`: its table, the diagnosis, the cause; exit 1."""
    d = diagnosis_of(loaded, getattr(exc, "problem", None), getattr(exc, "table", None)) if loaded is not None \
        else None
    if json_:
        import json

        import typer

        from ilcrun.cli.common import finite_or_null

        typer.echo(json.dumps(finite_or_null({"verdict": "no law of the configured kind",
                                              "explanation": " ".join(str(exc).split()),
                                              "diagnosis": diagnosis_json(d)}), allow_nan=False))
    else:
        table = getattr(exc, "table", None)
        if table and loaded is not None:
            print_kappa_table(table, float(loaded.config.controller.kappa))
        print_diagnosis(d)
    fail(exc, 1)
