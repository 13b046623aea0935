"""Peak |q|, |q'| and |u| of every shipped config's trials and evaluation rollout against its default safety envelope.

Each config of ``configs/`` (and ``docs/tutorials/my_arm.yaml``) runs as shipped with the envelope switched off
(``--set safety.enabled=false``, so that every trial runs to its end), and the peaks over all learning trials and over
the evaluation rollout (with its disturbances) are compared with the envelope the config gets by default
(:func:`ilcrun.experiment.build.safety_envelope`); a config that leaves it is run once more as shipped, for the
verdict. Writes ``benchmarks/results/envelope_margins.json`` and prints one line per config, then the Markdown table
of docs/benchmarks.md::

    PYTHONPATH=. python benchmarks/envelope_margins.py [config ...]
"""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path

import numpy as np

from ilcrun.config import load_config
from ilcrun.errors import IlcrunError
from ilcrun.experiment.build import safety_envelope
from ilcrun.experiment.experiment import Experiment

ROOT = Path(__file__).resolve().parent.parent


def shipped() -> list[Path]:
    cfgs = sorted((ROOT / "configs").glob("*.yaml")) + sorted((ROOT / "configs" / "compare").glob("*.yaml"))
    return cfgs + [ROOT / "docs" / "tutorials" / "my_arm.yaml"]


def peaks(ros) -> dict:
    q = np.concatenate([r.q for r in ros])
    dq = np.concatenate([r.dq for r in ros])
    u = np.concatenate([r.u for r in ros])
    ok = np.isfinite(q).all(axis=1)
    return {"max_abs_q": np.abs(q[ok]).max(axis=0).tolist(), "max_abs_dq": np.abs(dq[ok]).max(axis=0).tolist(),
            "max_abs_u": np.abs(u[ok]).max(axis=0).tolist(), "stopped": [r.reason for r in ros if r.diverged]}


def measure(path: Path) -> dict:
    loaded = load_config(path, ["safety.enabled=false"])
    exp = Experiment(loaded)
    env = safety_envelope(load_config(path, []).config.safety, exp.plant, exp.u_lim)
    t0 = time.perf_counter()
    seen: dict = {"iteration": [], "evaluation": []}
    try:
        res = exp.run(lambda kind, j, ro: seen[kind].append(ro))
        status, message = res.status, res.message
    except IlcrunError as exc:  # e.g. the literal law's relative-degree stop: the trials before it are measured
        status, message = "error", str(exc)
        if not seen["iteration"]:  # it stopped in trial 0: that trial up to where it stopped (check off)
            seen["iteration"].append(exp.simulate(exp.initial_feedforward(), exp.disturbances_for(0), "trial 0", 0,
                                                  check=False))
    out = {"config": str(path.relative_to(ROOT)), "status": status, "message": message,
           "wall_s": time.perf_counter() - t0, "envelope": env.describe() if env is not None else None,
           "trials": peaks(seen["iteration"]) if seen["iteration"] else {"max_abs_q": [], "max_abs_dq": [],
                                                                          "max_abs_u": [], "stopped": []}}
    if seen["evaluation"]:
        out["evaluation"] = peaks(seen["evaluation"])
    inside = True
    for part in ("trials", "evaluation"):
        if part in out and env is not None:
            p = out[part]
            if not p["max_abs_q"]:
                continue
            ok = (np.all(np.array(p["max_abs_q"]) <= np.minimum(-env.q_lo, env.q_hi))
                  and np.all(np.array(p["max_abs_dq"]) <= env.dq_max)
                  and np.all(np.array(p["max_abs_u"]) <= env.u_max))
            p["inside"] = bool(ok)
            inside &= bool(ok)
    out["inside"] = inside
    if not inside:  # what the default envelope does to it: the verdict of the run as shipped
        try:
            shipped_res = Experiment(load_config(path, [])).run()
            out["with_envelope"] = {"status": shipped_res.status, "message": shipped_res.message}
        except IlcrunError as exc:
            out["with_envelope"] = {"status": "error", "message": str(exc)}
    return out


def markdown(rows: list[dict]) -> str:
    """The table of docs/benchmarks.md."""
    def f(v):
        return "[" + ", ".join(f"{x:.3g}" for x in v) + "]" if v else "-"

    out = ["| config | trials: max \\|q\\| [rad] | trials: max \\|q'\\| [rad/s] | evaluation: max \\|q\\| | "
           "evaluation: max \\|q'\\| | default envelope \\|q\\|, \\|q'\\| | inside |", "|---|---|---|---|---|---|---|"]
    for r in rows:
        e, ev = r["envelope"], r.get("evaluation", {})
        env = f"{min(e['q_max']):.3g} rad, {min(e['dq_max']):.3g} rad/s"
        note = "yes" if r["inside"] else "no: " + r.get("with_envelope", {}).get("message", "").replace("|", "\\|")
        out.append(f"| `{r['config']}` | {f(r['trials']['max_abs_q'])} | {f(r['trials']['max_abs_dq'])} | "
                   f"{f(ev.get('max_abs_q'))} | {f(ev.get('max_abs_dq'))} | {env} | {note} |")
    return "\n".join(out)


def main(argv: list[str]) -> None:
    paths = [Path(a).resolve() for a in argv] or shipped()
    rows = []
    for p in paths:
        r = measure(p)
        rows.append(r)
        ev = r.get("evaluation", {})
        fmt = lambda v: "[" + ", ".join(f"{x:.3g}" for x in v) + "]"  # noqa: E731
        print(f"{r['config']}: trials max|q| {fmt(r['trials']['max_abs_q'])} rad, max|q'| "
              f"{fmt(r['trials']['max_abs_dq'])} rad/s; evaluation max|q| {fmt(ev.get('max_abs_q', []))}, max|q'| "
              f"{fmt(ev.get('max_abs_dq', []))}; envelope |q| <= {fmt(r['envelope']['q_max'])}, |q'| <= "
              f"{fmt(r['envelope']['dq_max'])}: {'inside' if r['inside'] else 'OUTSIDE'} ({r['status']}, "
              f"{r['wall_s']:.1f} s)", flush=True)
    if not argv:
        out = ROOT / "benchmarks" / "results" / "envelope_margins.json"
        out.write_text(json.dumps(rows, indent=1) + "\n")
        print(f"wrote {out}")
    print(markdown(rows))


if __name__ == "__main__":
    main(sys.argv[1:])
