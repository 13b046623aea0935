"""The paper's law and the baselines on the paper's case, without and with a +-20 % random plant error (issue 6).

For each config in configs/compare/ (paper_law = configs/two_link.yaml, paper_law_model_loop, feedforward_only, arimoto,
feedback_only):
one run with the plant equal to the controller's model, and one per seed 0..4 with `plant: {random: 0.2, seed: s}`
(every link mass, inertia, CoM distance and joint stiffness and damping of the simulated arm scaled by an
independent factor in [0.8, 1.2]; the controller keeps the nominal model). Reports the final RMS (last of the 10
iterations) and whether the run completed. Writes benchmarks/results/model_error.json and prints a Markdown table.

    python benchmarks/model_error.py                    # every law
    python benchmarks/model_error.py feedforward_only   # rerun these laws, keep the stored runs of the others
    python benchmarks/model_error.py --table            # the table of the stored results
"""

from __future__ import annotations

import json
import sys
from multiprocessing import Pool
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))


LAWS = ["paper_law", "paper_law_model_loop", "feedforward_only", "arimoto", "feedback_only"]
SEEDS = [0, 1, 2, 3, 4]


def one(job):
    from ilcrun.config import load_config
    from ilcrun.experiment.experiment import Experiment
    from ilcrun.experiment.trials import run_trials

    law, seed = job
    sets = [] if seed is None else [f"plant={{random: 0.2, seed: {seed}}}"]
    exp = Experiment(load_config(ROOT / "configs" / "compare" / f"{law}.yaml", sets))
    res = run_trials([exp], catch=True)[0]  # a runaway may stop with lost relative degree (status error)
    final = float(res.rms[-1]) if res.status == "complete" else float("nan")
    dev = float("nan")
    if res.evaluation is not None and res.status == "complete":
        dev = float(abs(res.evaluation.y[-1, 0, 0] - exp.y_d[-1, 0, 0]))
    return {"law": law, "seed": seed, "status": res.status, "final_rms": final, "rms": [float(x) for x in res.rms],
            "eval_final_dev": dev, "message": res.message}


def cell(r) -> str:
    if r["status"] == "error" and "between t = " in r["message"]:
        # lost relative degree: "iteration j: relative degree lost between t = a and b s: ..."
        head = r["message"].split(":")[0]
        t = r["message"].split("between t = ")[1].split(" and")[0]
        return f"relative degree lost ({head}, t = {float(t):.3f} s)"
    if r["status"] == "unsafe":  # "trial j left the safety envelope: joint J at t = a s, ..."
        return f"left the safety envelope ({r['message'].split(' left')[0]}, {r['message'].split(': ', 1)[-1]})"
    if r["status"] != "complete":
        return f"{r['status']} ({r['message'].split(' (')[0]})"
    return f"{r['final_rms']:.2g}"


def table(rows) -> str:
    out = ["| law | no model error | " + " | ".join(f"+-20 %, seed {s}" for s in SEEDS) + " | median with error |",
           "|---|---|" + "---|" * len(SEEDS) + "---|"]
    for law in LAWS:
        rs = [r for r in rows if r["law"] == law]
        nominal = [r for r in rs if r["seed"] is None][0]
        err = [r for r in rs if r["seed"] is not None]
        finals = [r["final_rms"] if r["status"] == "complete" else np.inf for r in err]
        med = float(np.median(finals))
        out.append(f"| {law} | {cell(nominal)} | " + " | ".join(cell(r) for r in err) + f" | {med:.2g} |")
    return "\n".join(out)


def main() -> None:
    out = ROOT / "benchmarks" / "results"
    laws = [a for a in sys.argv[1:] if a in LAWS]
    if "--table" in sys.argv:  # the table from the stored results, without running again
        rows = json.loads((out / "model_error.json").read_text())
    else:
        jobs = [(law, s) for law in (laws or LAWS) for s in [None] + SEEDS]
        with Pool(2) as p:
            rows = p.map(one, jobs)
        if laws:  # a partial rerun keeps the stored runs of the other laws
            rows += [r for r in json.loads((out / "model_error.json").read_text()) if r["law"] not in laws]
            rows.sort(key=lambda r: (LAWS.index(r["law"]), -1 if r["seed"] is None else r["seed"]))
        out.mkdir(parents=True, exist_ok=True)
        (out / "model_error.json").write_text(json.dumps(rows, indent=1))
    print(table(rows))


if __name__ == "__main__":
    main()
