"""Search the law family for the configuration that best meets the paper's four claims (issue 3).

Claims, on the paper's robot, trajectory, horizon (10 s) and disturbance (0.8 rad at t = 6 s):
  1. RMS <= 0.002 rad at the last of the 10 learning iterations;
  2. the final equilibrium stable under the implemented feedback;
  3. ||K - K_fb||_2 <= kappa = 2;
  4. in the evaluation rollout, |y - y_f| <= 0.01 rad by the end of the horizon (recovery).

Grid: feedback scale Gamma_fb, feedforward weights, Q-filter cut-off (see GRID). Every point is a
full `Experiment.run()` plus the stability report. Writes benchmarks/results/paper_case_search.json
and a Pareto plot (stiffness distance vs recovery time of the points with RMS <= 0.002).

    python benchmarks/paper_case_search.py [broad|focused] [--quick]
"""

from __future__ import annotations

import itertools
import json
import sys
import time
from multiprocessing import Pool
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from ilcrun.analysis.run import analyze_run  # noqa: E402
from ilcrun.config import load_config  # noqa: E402
from ilcrun.experiment.experiment import Experiment  # noqa: E402
from ilcrun.experiment.trials import run_trials  # noqa: E402

BASE = ROOT / "configs" / "two_link_literal.yaml"
GRIDS = {
    # first pass: initial guess, Table I vs stronger feedback weights, feedback scale, learning rate, Q-filter
    "broad": {
        "u0": ["[0]", "quasi_static"],
        "controller.feedback.upsilon": ["[20, 10, 1]", "[40, 10, 1]"],
        "controller.feedback.scale": [-0.2, -0.3, -0.35, -0.4],
        "controller.epsilon": [0.3, 0.5, 0.7, 0.9],
        "controller.feedforward.upsilon": ["[0, 0, 1]"],
        "controller.qfilter": ["null", "{cutoff: 1.0}"],
    },
    # third pass: learning rates and Q-filters that keep the lifted trial map's spectral radius below 1
    "certified": {
        "u0": ["quasi_static"],
        "controller.gain_rule": ["kappa"],
        "controller.feedback.upsilon": ["[40, 10, 1]", "[40, 15, 1]", "[60, 15, 1]"],
        "controller.epsilon": [0.4, 0.5, 0.6],
        "controller.feedforward.upsilon": ["[0, 0, 1]"],
        "controller.qfilter": ["null", "{cutoff: 1.0}", "{cutoff: 2.0}", "{cutoff: 3.0}", "{cutoff: 5.0}"],
    },
    # the stiffness / recovery trade-off around the shipped configuration (fixed feedback scales)
    "tradeoff": {
        "u0": ["quasi_static"],
        "controller.feedback.upsilon": ["[20, 10, 1]", "[40, 10, 1]", "[40, 15, 1]", "[60, 15, 1]"],
        "controller.feedback.scale": [-0.25, -0.3, -0.35, -0.4, -0.45, -0.5],
        "controller.epsilon": [0.4],
        "controller.feedforward.upsilon": ["[0, 0, 1]"],
        "controller.qfilter": ["{cutoff: 2.0}"],
    },
    # second pass: feedback weights with the largest feedback scale that keeps ||K - K_fb|| <= kappa (gain_rule kappa)
    "focused": {
        "u0": ["quasi_static"],
        "controller.gain_rule": ["kappa"],
        "controller.feedback.upsilon": ["[40, 10, 1]", "[60, 10, 1]", "[80, 10, 1]", "[40, 15, 1]", "[60, 15, 1]",
                                        "[80, 20, 1]"],
        "controller.epsilon": [0.2, 0.3, 0.5],
        "controller.feedforward.upsilon": ["[0, 0, 1]"],
        "controller.qfilter": ["null", "{cutoff: 1.0}"],
    },
}
TOL_RMS, TOL_REC, KAPPA = 0.002, 0.01, 2.0


def recovery_time(ro, t_dist: float, yf: float, tol: float) -> float:
    """Seconds after the disturbance until |y - y_f| stays <= tol to the end (inf if never)."""
    err = np.abs(ro.y[:, 0, 0] - yf)
    if not np.all(np.isfinite(err)) or err[-1] > tol:
        return float("inf")
    bad = np.flatnonzero((err > tol) & (ro.t >= t_dist))
    return float(ro.t[bad[-1]] - t_dist) if len(bad) else 0.0


def evaluate(point: dict) -> dict:
    sets = [f"{k}={v}" for k, v in point.items()]
    t0 = time.perf_counter()
    out = dict(point)
    try:
        exp = Experiment(load_config(BASE, sets))
        res = run_trials([exp], catch=True)[0]  # lost relative degree: status error
        out["status"] = res.status
        out["rms"] = [float(x) for x in res.rms]
        out["final_rms"] = float(res.rms[-1]) if res.status == "complete" else float("inf")
        if res.evaluation is not None and res.status == "complete":
            out["recovery_s"] = recovery_time(res.evaluation, 6.0, exp.y_d[-1, 0, 0], TOL_REC)
            out["final_dev"] = float(abs(res.evaluation.y[-1, 0, 0] - exp.y_d[-1, 0, 0]))
        else:
            out["recovery_s"], out["final_dev"] = float("inf"), float("inf")
        an = analyze_run(exp.problem, res, rule=exp.rule)
        rep = an.stability
        if an.certificate is not None:
            c = an.certificate
            out.update(verdict=c.verdict, spectral_radius=c.spectral_radius, growth=c.growth, sigma_max=c.sigma_max)
        out["feedback_scale"] = float(exp.law.scale_fb)
        out["stable"] = bool(rep.stable_closed)
        out["stiffness_distance"] = float(rep.stiffness_distance)
        out["max_re_closed"] = float(rep.eig_closed.real.max())
    except Exception as exc:  # a search must go on; the error is recorded
        out["status"] = f"error: {exc}"
    out["wall_s"] = time.perf_counter() - t0
    out["certified"] = str(out.get("verdict", "")).startswith("converges")
    out["claims"] = [out.get("final_rms", np.inf) <= TOL_RMS, out.get("stable", False),
                     out.get("stiffness_distance", np.inf) <= KAPPA, out.get("recovery_s", np.inf) < np.inf]
    return out


def main() -> None:
    name = next((a for a in sys.argv[1:] if a in GRIDS), "focused")
    grid = GRIDS[name]
    if "--quick" in sys.argv:
        grid = {k: v[:2] for k, v in grid.items()}
    points = [dict(zip(grid, vals)) for vals in itertools.product(*grid.values())]
    t0 = time.perf_counter()
    with Pool(2) as pool:
        rows = []
        for i, r in enumerate(pool.imap_unordered(evaluate, points)):
            rows.append(r)
            print(f"[{i + 1}/{len(points)}] {r.get('status')} rms={r.get('final_rms', np.nan):.4g} "
                  f"stable={r.get('stable')} dist={r.get('stiffness_distance', np.nan):.3g} rec={r.get('recovery_s', np.nan):.3g} "
                  f"claims={sum(r['claims'])} {r.get('verdict')} rho={r.get('spectral_radius', np.nan):.3g} growth={r.get('growth', np.nan):.3g} {[r[k] for k in grid]}", flush=True)
    rows.sort(key=lambda r: (-sum(r["claims"]), -r["certified"], r.get("final_rms", np.inf)))
    out = ROOT / "benchmarks" / "results"
    out.mkdir(parents=True, exist_ok=True)
    (out / f"paper_case_search_{name}.json").write_text(json.dumps({"grid": grid, "wall_s": time.perf_counter() - t0,
                                                            "rows": rows}, indent=1, default=str))
    print("best:", json.dumps(rows[:5], indent=1, default=str))
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        stable = [r for r in rows if r.get("stable")]
        fig, ax = plt.subplots(figsize=(3.5, 2.8), dpi=150)
        top = max([r["recovery_s"] for r in stable if np.isfinite(r.get("recovery_s", np.inf))] + [1.0]) * 1.15
        for r in stable:
            rec = r["recovery_s"] if np.isfinite(r.get("recovery_s", np.inf)) else top
            good = r.get("final_rms", np.inf) <= TOL_RMS
            ax.plot(r["stiffness_distance"], rec, "o" if np.isfinite(r.get("recovery_s", np.inf)) else "x", ms=4,
                    mfc="C0" if good else "none", mec="C0" if good else "C1")
        ax.plot([], [], "o", color="C0", ms=4, label="RMS <= 0.002 rad")
        ax.plot([], [], "o", mfc="none", mec="C1", ms=4, label="RMS > 0.002 rad")
        ax.plot([], [], "x", color="C1", ms=4, label="not back within 0.01 rad")
        ax.axvline(KAPPA, color="k", ls="--", lw=0.8, label=r"$\kappa = 2$")
        ax.set_xlabel(r"$\|K - K_{fb}\|_2$ [N m/rad]", fontsize=8)
        ax.set_ylabel("recovery after the 6 s kick [s]", fontsize=8)
        ax.set_title(f"two-link, stable points of the '{name}' grid", fontsize=8)
        ax.tick_params(labelsize=7)
        ax.legend(fontsize=6)
        fig.tight_layout()
        fig.savefig(out / f"paper_case_pareto_{name}.png")
    except Exception as exc:  # pragma: no cover
        print("no plot:", exc)


if __name__ == "__main__":
    main()
