"""``ilcrun info``: what a config's arm (or a bare URDF) looks like to ilcrun (thin layer over
:mod:`ilcrun.experiment.inspect`)."""

from __future__ import annotations

from pathlib import Path
from typing import Optional

import typer

from ilcrun.cli.common import console, fail, finite_or_null

_HELP = (
    "Describe an arm for writing a config: joints (actuated, passive, stiffness, damping, rest angle), frames, link "
    "masses, the output and D(x) = J M^-1 S at q0 (value, det, condition number), the final equilibrium for y_d(T) "
    "(q, u) and its open-loop eigenvalues (the core's step with the feedback off, beside A of eq. 10). With --urdf "
    "and no config: the URDF's joints, frames and masses only. --json prints one JSON object (non-finite numbers as "
    "null). Exit code 0, or 2 on bad input."
)


def _fmt(x: float) -> str:
    return f"{x:.6g}"


def _vec(v) -> str:
    return "[" + ", ".join(_fmt(x) for x in v) + "]"


def _eig(rows) -> str:
    out = []
    for re, im in rows:
        out.append(f"{re:.4g}{im:+.4g}i" if abs(im) > 1e-12 else f"{re:.4g}")
    return ", ".join(out)


def _row(t, label: str, value) -> None:
    """A row of plain text (no console markup: units in brackets stay)."""
    from rich.text import Text

    t.add_row(Text(label), value if isinstance(value, Text) else Text(str(value)))


def print_info(d: dict, console) -> None:
    """The tables of ``ilcrun info`` (joints, frames, links, then the config's output, D(x0) and equilibrium)."""
    from rich.table import Table
    from rich.text import Text

    has_cfg = "actuated" in d
    t = Table(title=Text(f"joints of {d['source']} (nq = {d['nq']}, nv = {d['nv']})"))
    cols = ["#", "joint", "type", "axis", "child link"] + ([] if has_cfg else ["parent joint", "limits"])
    if has_cfg:
        cols += ["role", "K", "H", "rest"]
    for c in cols:
        t.add_column(Text(c))
    for j in d["joints"]:
        kind = j["type"].removeprefix("JointModel")
        kind = f"{j['urdf_type']} ({kind})" if j.get("urdf_type") else kind  # the URDF's name, Pinocchio's beside it
        row = [str(j["index"]), j["name"], kind, _vec(j["axis"]) if j["axis"] else "-",
               j["child_link"] or "-"]
        if not has_cfg:
            row += [j["parent"], f"[{_fmt(j['lower'])}, {_fmt(j['upper'])}]" if j["lower"] is not None else "-"]
        if has_cfg:
            row += [
                "actuated" if j["actuated"] else "passive",
                _fmt(j["stiffness"]),
                _fmt(j["damping"]),
                _fmt(j["rest"]),
            ]
        t.add_row(*[Text(x) for x in row])
    console.print(t)
    if has_cfg:
        console.print(
            Text("K [N m/rad], H [N m s/rad], rest [rad] (prismatic joints: N/m, N s/m, m); the limits are in --json")
        )
    t = Table(title=Text("frames (output.frame may name any of them)"))
    for c in ("frame", "type", "parent joint", "position at q = 0 [m]"):
        t.add_column(Text(c))
    for f in d["frames"]:
        t.add_row(Text(f["name"]), f["type"], Text(f["parent_joint"]), _vec(f["position_at_zero"]))
    console.print(t)
    merged = any(ln.get("merged_links") for ln in d["links"])
    t = Table(title=Text(f"links (total mass {_fmt(d['total_mass'])} kg)"))
    for c in ("joint", "link", "mass [kg]", "CoM in joint frame [m]", "inertia diag about CoM [kg m^2]"):
        t.add_column(Text(c))
    for ln in d["links"]:
        name = (ln["link"] or "-") + (f" + {', '.join(ln['merged_links'])}" if ln.get("merged_links") else "")
        t.add_row(Text(ln["joint"]), Text(name), _fmt(ln["mass"]), _vec(ln["com"]),
                  _vec([ln["inertia"][i][i] for i in range(3)]))
    console.print(t)
    if merged:
        console.print(Text("a joint body's mass and inertia include the links attached to it by fixed joints "
                           "(link + ...: Pinocchio merges them)"))
    if not has_cfg:
        return
    t = Table(title="output, decoupling matrix and final equilibrium")
    t.add_column("quantity")
    t.add_column("value")
    o = d["output"]
    _row(t, "actuated / passive", Text(f"{', '.join(d['actuated'])} / {', '.join(d['passive']) or '-'}"))
    _row(t, "output", Text(f"{o['description']} (p = {o['p']}, relative degree {o['relative_degree']})"))
    _row(t, "q0 [rad], y(q0)", f"{_vec(o['q0'])}, {_vec(o['y_q0'])}")
    D = d["D_q0"]
    _row(t, "D(x0) = J M^-1 S", "[" + "; ".join(_vec(r) for r in D["value"]) + "]")
    _row(t, "det D(x0), cond D(x0)", f"{_fmt(D['det'])}, {_fmt(D['cond'])}")
    r = d["reference"]
    _row(t, "y_f = y_d(T)", _vec(r["y_f"]) + ("" if r["ends_at_rest"] else " (the reference does not end at rest)"))
    if r.get("note"):
        _row(t, "reference file", Text(r["note"]))
    e = d["equilibrium"]
    if "error" in e:
        _row(t, "final equilibrium", Text(f"not found: {e['error']}"))
    else:
        _row(t, "final equilibrium q_eq [rad]", _vec(e["q"]))
        _row(t, "u_eq [N m]", _vec(e["u"]))
        _row(t, "residual", f"{e['residual']:.2e} (solver started from {e['guess_source']})")
        _row(
            t,
            f"open-loop eigenvalues [1/s] (core step, feedback off, log(z)/dt, dt = {e['dt']:g} s)",
            _eig(e["eig_open"]),
        )
        _row(t, "  eigenvalues of A of (10) [1/s]", _eig(e["eig_A10"]) + f" (max distance {e['agreement']:.2g})")
        _row(t, "unstable / r m", f"{e['n_unstable']} / {o['relative_degree'] * len(d['actuated'])} (Prop. 1's "
                  "count " + ("allows" if e["count_ok"] else "rules out") + " stabilisation by some feedback)")
    g = d.get("diagnosis")
    if g is not None:
        _row(t, f"configured law (feedback {g['configured_kind']})",
             Text(("stabilizes" if g["stabilizable"] else "CANNOT stabilize")
                  + f" the final equilibrium within kappa = {g['kappa']:g}"))
    console.print(t)
    if g is not None:
        for line in g["lines"]:
            console.print(Text(f"diagnosis: {line}"), soft_wrap=True)
        for line in g["findings"]:
            console.print(Text(f"problem: {line}"), soft_wrap=True)


def register(app: typer.Typer) -> None:
    """Add the ``info`` command to the ilcrun app."""

    @app.command(help=_HELP)
    def info(
        config: Optional[Path] = typer.Argument(None, help="Experiment YAML file."),
        urdf: Optional[str] = typer.Option(
            None,
            "--urdf",
            help="A URDF instead of a config (a path, a shipped arm "
            "such as two_link.urdf, or example-robot-data:<path>): joints, frames, masses.",
        ),
        set_: list[str] = typer.Option([], "--set", metavar="FIELD=VALUE",
                                      help="Override a config field (as for `run`)."),
        json_: bool = typer.Option(False, "--json", help="Print one JSON object (for scripts)."),
    ) -> None:
        import json

        from ilcrun.errors import IlcrunError

        try:
            if (config is None) == (urdf is None):
                raise IlcrunError("ilcrun info: give a config file or --urdf PATH (one of them)")
            if urdf is not None and set_:
                raise IlcrunError("ilcrun info: --set needs a config file, not --urdf")
            if config is not None and config.suffix.lower() == ".urdf":
                raise IlcrunError(f"ilcrun info: {config} is a URDF, not a config; use ilcrun info --urdf {config}")
            if config is not None:
                from ilcrun.config import load_config

                loaded = load_config(config, set_)  # validated before the numerical stack is imported
                from ilcrun.experiment.inspect import config_info

                d = config_info(loaded)
            else:
                assert urdf is not None  # exactly one of config and --urdf, checked above
                from ilcrun.experiment.inspect import urdf_file_info

                d = urdf_file_info(urdf)
        except IlcrunError as exc:
            fail(exc, 2)
            return
        if json_:
            typer.echo(json.dumps(finite_or_null(d), allow_nan=False))
        else:
            print_info(d, console)
