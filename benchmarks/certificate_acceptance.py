"""Does the convergence certificate predict what learning does? (issue 13, item 3)

For each case: run J trials of the shipped config (evaluation off) through the library, record the feedforward
updates dw_j = w_{j+1} - w_j, and compute the observed contraction ratio ||dw_{j+1}|| / ||dw_j|| over the trials
where ||dw_j|| / ||w_j|| lies in [1e-10, 1e-6] (the linear regime, above the rounding floor). The certificate
(``ilcrun.analysis.certificate.certify``) is computed about the last trial, as ``ilcrun run`` does, and about trial 0, as
``ilcrun certify`` does, and its spectral radius compared with the observed late ratio (median over the window).
Cases: two_link (200 trials), three_link (100 trials), two_link without its Q-filter (50 trials, expected not to
converge). Writes benchmarks/results/certificate_acceptance.json and prints a Markdown table for the README.

    python benchmarks/certificate_acceptance.py
"""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from ilcrun.analysis.certificate import certify
from ilcrun.analysis.stability import analyze  # noqa: E402
from ilcrun.config import load_config  # noqa: E402
from ilcrun.experiment.experiment import Experiment  # noqa: E402
from ilcrun.experiment.trials import run_trials  # noqa: E402
from ilcrun.loop.tangent import TrialMap  # noqa: E402

CASES = [("two_link", 200, []), ("three_link", 100, []), ("two_link", 50, ["controller.qfilter=null"])]


def observe(exp):
    res = run_trials([exp], catch=True)[0]  # catch: a runaway may end with lost relative degree (status error)
    ws = [exp.initial_feedforward()]
    for ro in res.iterations:
        ws.append(exp.law.next_feedforward(ro.u, ws[-1], ro.e, ro.D))
    dws = [np.linalg.norm(ws[j + 1] - ws[j]) for j in range(len(ws) - 1)]
    rel = [dws[j] / np.linalg.norm(ws[j + 1]) for j in range(len(dws))]
    ratios = [(j, dws[j + 1] / dws[j]) for j in range(len(dws) - 1) if 1e-10 <= rel[j] <= 1e-6 and dws[j] > 0]
    return res, ratios, rel, dws


def main():
    rows = []
    for name, J, sets in CASES:
        exp = Experiment(load_config(ROOT / "configs" / f"{name}.yaml",
                                     sets + [f"iterations={J}", "evaluation=false"]))
        t0 = time.perf_counter()
        res, ratios, rel, dws = observe(exp)
        t_run = time.perf_counter() - t0
        rep = None
        try:
            rep = analyze(exp.problem, res)
        except Exception as exc:  # noqa: BLE001 - reported
            print(f"{name}: stability report failed: {exc}")
        last = res.iterations[-1]
        w_last = np.nan_to_num(last.u_ff)
        t0 = time.perf_counter()
        c_last = certify(exp.problem, last, w_last, rep, iterations=10, about=f"iteration {len(res.iterations) - 1}",
                         j=len(res.iterations) - 1, rms_reference=float(res.rms[0]) if len(res.rms) else None)
        t_cert = time.perf_counter() - t0
        exp0 = Experiment(load_config(ROOT / "configs" / f"{name}.yaml", sets))
        w0 = exp0.initial_feedforward()
        ro0 = exp0.simulate(w0, exp0.disturbances_for(0), "trial 0", 0)
        c0 = certify(exp0.problem, ro0, w0, analyze(exp0.problem), about="trial 0")
        # per-trial rate over the window: the ratios oscillate (a complex pair), so the geometric mean, not the median
        late = float((dws[ratios[-1][0] + 1] / dws[ratios[0][0]]) ** (1.0 / (ratios[-1][0] + 1 - ratios[0][0]))) \
            if ratios else float("nan")
        late_median = float(np.median([r for _, r in ratios])) if ratios else float("nan")
        # the certificate's linear map itself iterated 600 times from a random start: its per-trial rate approaches
        # rho only slowly (a non-normal map), which is what the learning run shows in its window too
        rates = {}
        if not last.diverged:
            tm = TrialMap(exp.problem, last, w_last)
            v = np.random.default_rng(0).standard_normal(w_last.shape)
            logs = []
            for _ in range(600):
                v = tm.apply(v)
                nv = np.linalg.norm(v)
                logs.append(np.log(nv))
                v = v / nv
            for a, b in ((50, 100), (100, 200), (200, 300), (400, 600)):
                rates[f"{a}-{b}"] = float(np.exp(np.mean(logs[a:b])))
        row = dict(case=name + (" " + " ".join(sets) if sets else ""), trials=J, status=res.status, message=res.message,
                   trials_done=len(res.iterations), window=[ratios[0][0], ratios[-1][0]] if ratios else None,
                   observed_late_ratio=late, observed_median_ratio=late_median, linear_map_rates=rates, rho_last=c_last.spectral_radius, verdict_last=c_last.verdict,
                   rho_trial0=c0.spectral_radius, verdict_trial0=c0.verdict, growth_trial0=c0.growth,
                   rel_diff_last=abs(c_last.spectral_radius - late) / late if ratios else float("nan"),
                   run_s=t_run, certify_last_s=t_cert, final_rel_update=rel[-1] if rel else float("nan"))
        rows.append(row)
        print(json.dumps(row))
    out = ROOT / "benchmarks" / "results" / "certificate_acceptance.json"
    out.write_text(json.dumps(rows, indent=1))
    print("\n| case | trials | observed rate of \\|\\|dw_j\\|\\| where \\|\\|dw_j\\|\\|/\\|\\|w\\|\\| in [1e-10, 1e-6] (trials) | "
          "the certificate's map iterated: rate over j = 50-100, 100-200, 400-600 | rho about the last trial | difference (first window) | verdict (last trial) | "
          "rho, verdict about trial 0 (`ilcrun certify`) |")
    print("|---|---|---|---|---|---|---|---|")
    for r in rows:
        win = f"{r['observed_late_ratio']:.4f} ({r['window'][0]}-{r['window'][1]})" if r["window"] else \
            f"no linear regime ({r['status']} after {r['trials_done']})"
        diff = f"{100 * r['rel_diff_last']:.1f} %" if r["window"] else "-"
        lr = r["linear_map_rates"]
        tl = ", ".join(f"{lr[k]:.4f}" for k in ("50-100", "100-200", "400-600")) if lr else "-"
        print(f"| {r['case']} | {r['trials']} | {win} | {tl} | {r['rho_last']:.4f} | {diff} | {r['verdict_last']} | "
              f"{r['rho_trial0']:.4f}, {r['verdict_trial0']} |")


if __name__ == "__main__":
    main()
