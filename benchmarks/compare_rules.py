"""Every learning rule on every shipped arm, nominal and with a +-20 % random plant error (issue 12).

Rules (each applied to an arm's own config, ``configs/<arm>.yaml``, by --set-style overrides, 10 learning
iterations, no evaluation rollout):

* ``paper_law``: the arm's config as shipped (law (4)-(6), its kappa rule, Q-filter and quasi-static u0);
* ``paper_law_model_loop``: the same with ``controller.feedback.loop: model``;
* ``feedforward_only``: ``controller.feedback.enabled: false``; ``feedback_only``: ``controller.feedforward.enabled:
  false``; ``arimoto``: ``rule: arimoto`` with ``upsilon: [0.5, 0.1]`` (configs/compare/arimoto.yaml's gains);
* ``norm_optimal``, ``gradient``, ``model_free``, ``constrained`` (ilcrun.rules.base) on the position error
  (``upsilon: [1, 0, 0]``), without the Q-filter, with the weights of configs/compare/<rule>.yaml (Q = 1, S = 0.01,
  R = 0; gradient beta auto; model_free beta 1.5, alpha 0.05 N m, the same on every arm); ``constrained`` with
  ``robot.effort_limits`` = 1.01 x the largest quasi-static input of the arm, per input (binding wherever the motion
  needs more than the static input).

The feedback term (4)-(6) with the arm's kappa rule is the same for all rules but feedforward_only. Conditions: the
nominal plant, and ``plant: {random: 0.2, seed: s}`` for s = 0..4 (every link mass, inertia, CoM distance, joint
stiffness and damping of the simulated arm scaled by a factor in [0.8, 1.2]; the controller and the model-based
rules keep the nominal model). Measured per run: RMS of y_d - y after the 10th trial, the first trial count with
RMS <= 2e-3 rad, the plant rollouts used up to then and in all (learning trials + model_free's extra rollouts),
the stiffness distance ||K - K_fb||_2 of the stability report, and the wall time of the trials and updates
(building the experiment and the stability report not counted). Writes benchmarks/results/compare_rules.json and
compare_rules.md (the README tables).

    python benchmarks/compare_rules.py [--workers 2] [--seeds 5] [--arms two_link,three_link] [--table] [--out NAME]

(``--workers 1 --seeds 0 --out compare_rules_wall``: the nominal runs only, one process, for wall times. With
``--rules`` or ``--arms`` a subset is rerun and merged into the stored file: the other pairs' runs are kept, the
rerun listed under ``partial_reruns``.)
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from multiprocessing import Pool
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))


ARMS = ["two_link", "three_link", "three_link_two_motors", "double_pendulum"]
RULES = ["paper_law", "norm_optimal", "gradient", "model_free", "constrained", "arimoto", "paper_law_model_loop",
         "feedforward_only", "feedback_only"]
TOL = 2e-3
OPT = ["controller.feedforward.upsilon=[1, 0, 0]", "controller.qfilter=null"]
SETS = {
    "paper_law": [],
    "paper_law_model_loop": ["controller.feedback.loop=model"],
    "feedforward_only": ["controller.feedback.enabled=false"],
    "feedback_only": ["controller.feedforward.enabled=false"],
    "arimoto": ["controller.feedforward.rule=arimoto", "controller.feedforward.upsilon=[0.5, 0.1]"],
    "norm_optimal": ["controller.feedforward.rule=norm_optimal", *OPT, "controller.learning={Q: 1, S: 0.01, R: 0}"],
    "gradient": ["controller.feedforward.rule=gradient", *OPT, "controller.learning={Q: 1, R: 0, beta: auto}"],
    "model_free": ["controller.feedforward.rule=model_free", *OPT,
                   "controller.learning={Q: 1, R: 0, beta: 1.5, alpha: 0.05}"],
    "constrained": ["controller.feedforward.rule=constrained", *OPT, "controller.learning={Q: 1, S: 0.01, R: 0}"],
}


def _limits(arm: str) -> list[float]:
    """1.01 x the largest |quasi-static input| per input of the arm's nominal model."""
    from ilcrun.config import load_config
    from ilcrun.experiment.experiment import Experiment

    exp = Experiment(load_config(ROOT / "configs" / f"{arm}.yaml", ["u0=quasi_static"]))
    return (1.01 * np.abs(exp.initial_feedforward()).max(axis=0)).round(4).tolist()


def one(job):
    arm, rule, seed, lim = job
    from ilcrun.analysis.stability import analyze
    from ilcrun.config import load_config
    from ilcrun.errors import IlcrunError
    from ilcrun.experiment.experiment import Experiment
    from ilcrun.experiment.trials import run_trials

    sets = ["iterations=10", "evaluation=false", *SETS[rule]]
    if rule == "constrained":
        sets.append(f"robot.effort_limits={lim}")
    if seed is not None:
        sets.append(f"plant={{random: 0.2, seed: {seed}}}")
    row = {"arm": arm, "rule": rule, "seed": seed, "status": "error", "message": "", "rms": [], "final_rms": None,
           "trials_to_tol": None, "rollouts_to_tol": None, "rollouts": None, "stiffness_distance": None, "wall_s": None}
    try:
        exp = Experiment(load_config(ROOT / "configs" / f"{arm}.yaml", sets))
        t0 = time.perf_counter()
        res = run_trials([exp], catch=True)[0]
        row["wall_s"] = time.perf_counter() - t0
    except IlcrunError as exc:  # e.g. a model_free probe rollout diverged, the kappa rule found no scale
        row["message"] = " ".join(str(exc).split())[:300]
        return row
    row.update(status=res.status, message=res.message, rms=[float(x) for x in res.rms])
    extra = list(res.extra_rollouts) + [0] * (len(res.iterations) - len(res.extra_rollouts))
    used = np.cumsum(1 + np.array(extra[:len(res.iterations)], dtype=int)) - np.array(extra[:len(res.iterations)])
    # rollouts up to and including trial j: trials 0..j and the extra rollouts of the updates before trial j
    row["rollouts"] = int(len(res.iterations) + sum(extra))
    if res.status == "complete":
        row["final_rms"] = float(res.rms[-1])
        hit = np.flatnonzero(res.rms <= TOL)
        if hit.size:
            row["trials_to_tol"] = int(hit[0] + 1)
            row["rollouts_to_tol"] = int(used[hit[0]])
        try:
            row["stiffness_distance"] = float(analyze(exp, res).stiffness_distance)
        except Exception as exc:  # noqa: BLE001 - no equilibrium found: the distance is unknown
            row["message"] = f"stability report: {' '.join(str(exc).split())[:200]}"
    return row


def _fmt(x, f="{:.2g}"):
    return "-" if x is None else f.format(x)


def tables(rows: list[dict], seeds: list[int]) -> str:
    out = []
    for arm in [a for a in ARMS if any(r["arm"] == a for r in rows)]:
        out.append(f"**{arm}** (RMS [rad] after 10 trials; trials and rollouts to RMS <= 2e-3 rad, '-' never; "
                   + (f"+-20 %: median over seeds {seeds[0]}..{seeds[-1]}, worst in brackets, seeds that reach 2e-3)\n"
                    if seeds else "nominal only)\n"))
        out.append("| rule | RMS nominal | trials to 2e-3 | rollouts to 2e-3 (all) | RMS +-20 % median (worst) | "
                   "seeds to 2e-3 | median trials to 2e-3 +-20 % | \\|\\|K - K_fb\\|\\| | wall [s] |")
        out.append("|---|---|---|---|---|---|---|---|---|")
        for rule in RULES:
            rs = [r for r in rows if r["arm"] == arm and r["rule"] == rule]
            if not rs:
                continue
            nom = next((r for r in rs if r["seed"] is None), None)
            err = [r for r in rs if r["seed"] is not None]

            def rms_cell(r):
                if r is None:
                    return "-"
                if r["status"] != "complete":
                    return "stopped" if r["status"] == "error" else r["status"]
                return _fmt(r["final_rms"])
            finals = [r["final_rms"] if r["status"] == "complete" else np.inf for r in err]
            med = _fmt(float(np.median(finals))) if finals else "-"
            worst = max(finals) if finals else None
            worst_s = "-" if worst is None else ("not finished" if not np.isfinite(worst) else _fmt(worst))
            n_tol = sum(r["trials_to_tol"] is not None for r in err)
            tt = [r["trials_to_tol"] for r in err if r["trials_to_tol"] is not None]
            walls = [r["wall_s"] for r in rs if r["wall_s"] is not None]
            roll = "-" if nom is None else f"{_fmt(nom['rollouts_to_tol'], '{}')} ({_fmt(nom['rollouts'], '{}')})"
            out.append(f"| {rule} | {rms_cell(nom)} | {_fmt(None if nom is None else nom['trials_to_tol'], '{}')} | "
                       f"{roll} | {med} ({worst_s}) | {n_tol}/{len(err)} | "
                       f"{_fmt(float(np.median(tt)) if tt else None, '{:g}')} | "
                       f"{_fmt(None if nom is None else nom['stiffness_distance'], '{:.3g}')} | "
                       f"{_fmt(float(np.median(walls)) if walls else None, '{:.2f}')} |")
        out.append("")
    stopped = [r for r in rows if r["status"] != "complete"]
    if stopped:
        out.append("Runs that did not finish:\n")
        for r in stopped:
            out.append(f"* {r['arm']} / {r['rule']} / {'nominal' if r['seed'] is None else 'seed ' + str(r['seed'])}: "
                       f"{r['status']}: {r['message'][:160]}")
        out.append("")
    return "\n".join(out)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--seeds", type=int, default=5)
    ap.add_argument("--arms", default=",".join(ARMS))
    ap.add_argument("--rules", default=",".join(RULES))
    ap.add_argument("--table", action="store_true", help="the tables from the stored results, without running")
    ap.add_argument("--out", default="compare_rules", help="results file stem in benchmarks/results/")
    a = ap.parse_args()
    out = ROOT / "benchmarks" / "results"
    out.mkdir(parents=True, exist_ok=True)
    seeds = list(range(a.seeds))
    if a.table:
        data = json.loads((out / f"{a.out}.json").read_text())
        rows, seeds = data["rows"], data["seeds"]
    else:
        arms = a.arms.split(",")
        rules = a.rules.split(",")
        lims = {arm: _limits(arm) for arm in arms}
        jobs = [(arm, rule, s, lims[arm]) for arm in arms for rule in rules for s in [None] + seeds]
        # the slow jobs first, so that the two workers finish together
        jobs.sort(key=lambda j: (j[1] not in ("constrained", "norm_optimal"), j[0] != "two_link"))
        t0 = time.time()
        load0 = os.getloadavg()
        with Pool(a.workers) as p:
            rows = p.map(one, jobs, chunksize=1)
        data = {"rows": rows, "seeds": seeds, "limits": lims, "workers": a.workers, "total_wall_s": time.time() - t0,
                "load_before": load0, "load_after": os.getloadavg(), "cpus": os.cpu_count()}
        old = out / f"{a.out}.json"
        if (a.rules != ",".join(RULES) or a.arms != ",".join(ARMS)) and old.is_file():
            # a partial rerun: the stored runs of the other (arm, rule) pairs are kept, the rerun pairs recorded
            prev = json.loads(old.read_text())
            done = {(r["arm"], r["rule"]) for r in rows}
            kept = [r for r in prev["rows"] if (r["arm"], r["rule"]) not in done]
            order = {(arm, rule): i for i, (arm, rule) in enumerate((x, y) for x in ARMS for y in RULES)}
            merged = sorted(kept + rows, key=lambda r: order.get((r["arm"], r["rule"]), len(order)))
            reruns = prev.get("partial_reruns", []) + [{"arms": arms, "rules": rules, "runs": len(rows),
                                                        "total_wall_s": data["total_wall_s"]}]
            data = {**prev, "rows": merged, "partial_reruns": reruns, "limits": {**prev.get("limits", {}), **lims}}
        (out / f"{a.out}.json").write_text(json.dumps(data, indent=1))
    md = tables(data["rows"], data["seeds"])
    (out / f"{a.out}.md").write_text(md)
    print(md)


if __name__ == "__main__":
    main()
