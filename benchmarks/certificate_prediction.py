"""Does the certificate predict where learning ends? (issue 23, item 1)

For each case: a long run of the config (evaluation off, L trials) through the library; its observed RMS of y_d - y at
the configured last trial J - 1 and at the end (trial L - 1, taken as converged: the last column gives the relative
change over the last 10 % of the trials). Beside it the certificate's predictions
(:func:`ilcrun.analysis.certificate.certify`):

* about trial 0 (what ``ilcrun certify CONFIG`` says): the RMS after the configured J - 1 updates and at convergence;
* about trial J - 1 (what the result file of a J-trial run says, and ``ilcrun certify RESULT.h5``): the RMS at
  convergence.

Writes benchmarks/results/certificate_prediction.json and prints a Markdown table (for the docs and the README).

    python benchmarks/certificate_prediction.py            # all cases
    python benchmarks/certificate_prediction.py two_link   # cases whose label starts with it
    python benchmarks/certificate_prediction.py --table    # the Markdown table of the stored results
"""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

MODEL_ERROR = ["plant.random=0.2", "controller.feedback.loop=model"]

#: (label, config, --set overrides, long-run trials L)
CASES = [
    ("two_link", "two_link.yaml", [], 100),
    ("two_link +-20 % seed 2, loop model", "two_link.yaml", MODEL_ERROR + ["plant.seed=2"], 100),
    ("three_link", "three_link.yaml", [], 100),
    ("three_link +-20 % seed 0", "three_link.yaml", ["plant.random=0.2", "plant.seed=0"], 100),
    ("three_link_two_motors", "three_link_two_motors.yaml", [], 100),
    ("double_pendulum", "double_pendulum.yaml", [], 100),
    ("periodic", "periodic.yaml", [], 60),
    ("from_file", "from_file.yaml", [], 100),
]


def case(label, cfg, sets, L):
    from ilcrun.analysis.certificate import certify
    from ilcrun.analysis.run import certify_config
    from ilcrun.config import load_config
    from ilcrun.experiment.experiment import Experiment
    from ilcrun.experiment.trials import run_trials

    path = ROOT / "configs" / cfg
    exp0 = Experiment(load_config(path, sets))
    J = exp0.problem.iterations
    t0 = time.perf_counter()
    an0, _ = certify_config(exp0.problem, rule=exp0.rule)
    t_cert = time.perf_counter() - t0
    c0 = an0.certificate
    exp = Experiment(load_config(path, sets + [f"iterations={L}", "evaluation=false"]))
    t0 = time.perf_counter()
    res = run_trials([exp], catch=True)[0]
    t_run = time.perf_counter() - t0
    rms = [float(ro.rms) for ro in res.iterations]
    row = dict(case=label, config=f"configs/{cfg}", set=sets, J=J, L=len(rms), run_s=round(t_run, 1),
               certify_s=round(t_cert, 2), verdict_trial0=c0.verdict, rule=c0.rule,
               rms_trial0=rms[0] if rms else None,
               observed_rms_J=rms[J - 1] if len(rms) >= J else None,
               observed_rms_final=rms[-1] if rms else None,
               observed_late_change=(abs(rms[-1] - rms[-1 - L // 10]) / rms[-1]) if len(rms) == L and rms[-1] else None,
               predicted_trial0_rms_J=c0.predicted_rms_after, predicted_trial0_rms_final=c0.predicted_rms_final,
               trial0_fixed_point_step=None if c0.fixed_point is None else c0.fixed_point.step,
               causes_trial0=c0.causes)
    if len(rms) >= J and not res.iterations[J - 1].diverged:
        ro = res.iterations[J - 1]
        cJ = certify(exp.problem, ro, ro.u_ff, None, iterations=J, about=f"iteration {J - 1}", noise=ro.noise,
                     disturbances=exp.problem.disturbances_for(J - 1), rule=exp.rule, j=J - 1, updates=L - J,
                     rms_reference=rms[0])
        row.update(verdict_trialJ=cJ.verdict, predicted_trialJ_rms_final=cJ.predicted_rms_final,
                   predicted_trialJ_rms_L=cJ.predicted_rms_after,
                   trialJ_fixed_point_step=None if cJ.fixed_point is None else cJ.fixed_point.step)
    obs = row["observed_rms_final"]
    for k in ("predicted_trial0_rms_final", "predicted_trialJ_rms_final", "predicted_trialJ_rms_L"):
        p = row.get(k)
        row[k.replace("predicted", "error")] = (p - obs) / obs if p is not None and obs and np.isfinite(p) else None
    return row


def fmt(x, pct=False):
    if x is None or (isinstance(x, float) and not np.isfinite(x)):
        return "-"
    return f"{100 * x:+.1f} %" if pct else f"{x:.3g}"


def table(rows) -> str:
    head = ("| case | J / L | RMS trial 0 | observed trial J-1 | observed final (trial L-1) | predicted from trial 0: "
            "trial J-1 (error) | predicted from trial 0: at convergence (error vs final) | predicted from trial J-1: "
            "at convergence (error vs final) | verdict from trial 0 |")
    lines = [head, "|" + "---|" * 9]
    for r in rows:
        obs_J = r["observed_rms_J"]
        err_J = (r["predicted_trial0_rms_J"] - obs_J) / obs_J if obs_J else None
        lines.append(f"| {r['case']} | {r['J']} / {r['L']} | {fmt(r['rms_trial0'])} | {fmt(obs_J)} | "
                     f"{fmt(r['observed_rms_final'])} | {fmt(r['predicted_trial0_rms_J'])} ({fmt(err_J, True)}) | "
                     f"{fmt(r['predicted_trial0_rms_final'])} ({fmt(r.get('error_trial0_rms_final'), True)}) | "
                     f"{fmt(r.get('predicted_trialJ_rms_final'))} ({fmt(r.get('error_trialJ_rms_final'), True)}) | "
                     f"{r['verdict_trial0']} |")
    return "\n".join(lines)


def main(argv):
    out = ROOT / "benchmarks" / "results" / "certificate_prediction.json"
    if argv == ["--table"]:  # the table of the stored results only
        print(table(json.loads(out.read_text())["rows"]))
        return
    rows = []
    if argv and out.exists():  # a partial rerun keeps the other cases
        rows = [r for r in json.loads(out.read_text())["rows"] if not r["case"].startswith(tuple(argv))]
    for label, cfg, sets, L in CASES:
        if argv and not label.startswith(tuple(argv)):
            continue
        r = case(label, cfg, sets, L)
        print(json.dumps(r), flush=True)
        rows.append(r)
    order = [c[0] for c in CASES]
    rows.sort(key=lambda r: order.index(r["case"]) if r["case"] in order else len(order))
    out.write_text(json.dumps({"command": "python benchmarks/certificate_prediction.py", "rows": rows}, indent=1)
                   + "\n")
    print(table(rows))


if __name__ == "__main__":
    main(sys.argv[1:])
