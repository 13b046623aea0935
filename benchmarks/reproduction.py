"""The paper's reported quantities next to ilcrun's, for the literal and the shipped configuration (issue 3).

Runs configs/two_link_literal.yaml and configs/two_link.yaml (full horizon), computes their stability
reports and certificates, evaluates the paper's quoted equilibrium in this model (static residuals), and
prints the Markdown reproduction table for the README; writes benchmarks/results/reproduction.json.

    python benchmarks/reproduction.py
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))


# Quoted from the paper (Sec. IV-A); these are the paper's claims, not ilcrun's results.
PAPER = {
    "q_eq": [2.72, -1.14],
    "u_eq": 4.76,
    "eig_open": "-{2.33 +- 2.88i, 12.02, -2.5} (one unstable: +2.5)",
    "eig_closed": "-{1.98, 72.19, 5.75 +- 2.67i}",
    "final_rms": "~0.002 rad",
    "stiffness": "||K - K_fb|| <= kappa = 2 ('minimal')",
}


def fmt_eigs(e) -> str:
    return ", ".join(f"{z.real:.3g}{z.imag:+.3g}i" if abs(z.imag) > 1e-9 else f"{z.real:.4g}" for z in e)


def recovery(ro, yf, t_dist=6.0, tol=0.01):
    err = np.abs(ro.y[:, 0, 0] - yf)
    if not np.all(np.isfinite(err)) or err[-1] > tol:
        return float("inf"), float(err[-1])
    bad = np.flatnonzero((err > tol) & (ro.t >= t_dist))
    return (float(ro.t[bad[-1]] - t_dist) if len(bad) else 0.0), float(err[-1])


def study(name: str) -> dict:
    from ilcrun.analysis.run import analyze_run
    from ilcrun.config import load_config
    from ilcrun.experiment.experiment import Experiment
    from ilcrun.experiment.trials import run_trials

    path = Path(name) if Path(name).is_absolute() else ROOT / "configs" / name
    exp = Experiment(load_config(path))
    res = run_trials([exp], catch=True)[0]  # catch: the literal case stops with lost relative degree (status error)
    an = analyze_run(exp.problem, res, rule=exp.rule)
    rep, cert = an.stability, an.certificate
    out = {"config": name, "status": res.status, "message": res.message, "rms": [float(x) for x in res.rms]}
    if rep is not None:
        out.update(q_eq=rep.q_eq.tolist(), u_eq=rep.u_eq.tolist(), residual=rep.residual,
                   eig_open=fmt_eigs(rep.eig_open), n_unstable=rep.n_unstable, eig_closed=fmt_eigs(rep.eig_closed),
                   eig_closed_discrete=fmt_eigs(rep.eig_closed_discrete), loop=rep.loop,
                   stable_closed=rep.stable_closed, stiffness_distance=rep.stiffness_distance,
                   feedback_scale=rep.feedback_scale)
    out["certificate"] = cert.summary() if cert else "not computed: no finished trial to linearise about"
    if res.evaluation is not None and res.status == "complete":
        out["recovery_s"], out["final_dev"] = recovery(res.evaluation, exp.y_d[-1, 0, 0])
        ev, last = res.evaluation, res.iterations[-1]
        before = ev.t < 6.0  # before the evaluation's kick: what the feedforward alone decides
        out["evaluation_feedforward"] = exp.cfg.evaluation_feedforward
        out["evaluation_rms"] = float(ev.rms)
        out["evaluation_rms_before_kick"] = float(np.sqrt(np.mean((ev.y_d[before, 0, 0] - ev.y[before, 0, 0]) ** 2)))
        out["last_trial_rms_before_kick"] = float(np.sqrt(np.mean((last.y_d[before, 0, 0] - last.y[before, 0, 0]) ** 2)))
    return out


def paper_equilibrium_in_model() -> dict:
    from ilcrun.config import load_config
    from ilcrun.experiment.experiment import Experiment
    from ilcrun.model.equilibrium import open_loop, static_torque

    exp = Experiment(load_config(ROOT / "configs" / "two_link_literal.yaml"))
    q = np.array(PAPER["q_eq"])
    tau = static_torque(exp.plant, q)
    A, _, _ = open_loop(exp.plant, exp.output.C, q)
    return {"passive_torque_residual_Nm": float(tau[1]), "u_needed_Nm": float(tau[0]),
            "eig_open_at_paper_q": fmt_eigs(np.sort_complex(np.linalg.eigvals(A)))}


def main() -> None:
    lit, ship = study("two_link_literal.yaml"), study("two_link.yaml")
    tuned_path = ROOT / "benchmarks" / "results" / "two_link_literal.tuned.yaml"  # written by tune_acceptance.py
    tun = study(str(tuned_path)) if tuned_path.is_file() else {"status": "not tuned", "message": "run "
                                                                "benchmarks/tune_acceptance.py first", "rms": [float("nan")],
                                                                "certificate": "-"}
    peq = paper_equilibrium_in_model()
    (ROOT / "benchmarks" / "results").mkdir(exist_ok=True, parents=True)
    data = {"literal": lit, "shipped": ship, "tuned_from_literal": tun, "paper_equilibrium_in_model": peq,
            "paper": PAPER}
    (ROOT / "benchmarks" / "results" / "reproduction.json").write_text(json.dumps(data, indent=1))
    print(table(data))


def table(data: dict) -> str:
    """The Markdown reproduction table and the line on the paper's equilibrium, from reproduction.json's contents."""
    lit, ship, tun = data["literal"], data["shipped"], data["tuned_from_literal"]
    paper, peq = data["paper"], data["paper_equilibrium_in_model"]

    def vec(d, k):
        return "[" + ", ".join(f"{x:.4f}" for x in d[k]) + "]" if k in d else "n/a"

    def g(d, k, f="{}"):
        return f.format(d[k]) if k in d else "n/a"

    def rms(d):
        return f"{d['rms'][-1]:.4g} ({d['status']})" if d["status"] == "complete" else f"{d['status']}: {d['message'] or d['rms'][-1]}"

    def rec(d):
        if "recovery_s" not in d:
            return f"n/a ({d['status']})"
        return (f"{d['recovery_s']:.2f} s after the kick (|y - y_f| = {d.get('final_dev', float('nan')):.2g} at 10 s)")

    cols = (lit, ship, tun)
    rows = [
        ("final equilibrium q [rad]", str(paper["q_eq"])) + tuple(vec(d, "q_eq") for d in cols),
        ("final input u [N m]", str(paper["u_eq"])) + tuple(vec(d, "u_eq") for d in cols),
        ("open-loop eigenvalues [1/s]", paper["eig_open"]) + tuple(g(d, "eig_open") for d in cols),
        ("closed-loop eigenvalues [1/s] (as implemented: log(z)/dt of the core's step)", paper["eig_closed"])
        + tuple(g(d, "eig_closed") + f" (loop {d.get('loop')})" for d in cols),
        ("closed-loop eigenvalues z per 1 ms step", "-") + tuple(g(d, "eig_closed_discrete") for d in cols),
        ("closed loop stable", "yes") + tuple(g(d, "stable_closed") for d in cols),
        ("feedback scale Gamma_fb", "1") + tuple(g(d, "feedback_scale", "{:.4g}") for d in cols),
        ("final RMS [rad]", paper["final_rms"]) + tuple(rms(d) for d in cols),
        ("||K - K_fb||_2 [N m/rad] (kappa = 2)", paper["stiffness"]) + tuple(g(d, "stiffness_distance", "{:.3g}") for d in cols),
        ("back within 0.01 rad of y_f after the 0.8 rad kick", "yes (Fig. 1b)") + tuple(rec(d) for d in cols),
        ("evaluation rollout (applies w_J, the last update): RMS before the kick at 6 s / whole rollout [rad]", "-")
        + tuple(f"{d['evaluation_rms_before_kick']:.4g} / {d['evaluation_rms']:.4g} (last trial J-1 before the "
                f"kick: {d['last_trial_rms_before_kick']:.4g})" if "evaluation_rms" in d else f"n/a ({d['status']})"
                for d in cols),
        ("certificate", "-") + tuple(" ".join(str(d["certificate"]).split()) for d in cols),
    ]
    out = ["| quantity | paper | ilcrun, literal (`two_link_literal.yaml`) | ilcrun, shipped (`two_link.yaml`) | "
           "ilcrun, tuned from the literal case (`ilcrun tune two_link_literal.yaml`) |", "|---|---|---|---|---|"]
    out += ["| " + " | ".join(str(x).replace("|", "\\|") for x in r) + " |" for r in rows]
    out += ["", f"The paper's equilibrium q = {paper['q_eq']} in this model: the passive elbow would need "
                f"{peq['passive_torque_residual_Nm']:+.3f} N m to stay there (it has no actuator), the shoulder "
                f"{peq['u_needed_Nm']:.3f} N m; A of (10) at that q has eigenvalues {peq['eig_open_at_paper_q']}."]
    return "\n".join(out)

if __name__ == "__main__":
    main()
