"""Acceptance of `ilcrun tune` (issue 15), measured on this machine.

(1) Shipped problems (two_link, three_link, three_link_two_motors, double_pendulum: their robot, output, reference,
    horizon, dt, iterations, kappa): the hand-tuned shipped config's RMS after its trials against `tune` started
    from the paper's literal Table I gains (eps 0.9, Ups_fb [20, 10, 1], Ups_ff [10, 1, 1], Gamma = 1, model loop,
    u0 = 0); the ratio must be <= 1.2.
(2) configs/two_link_literal.yaml tuned: the paper's four claims on a full run with the evaluation kick.
(3) Problems of our own making, not used to develop the tuner: other targets and speeds, stiffer and softer springs,
    three links to pi/3 in 2 s, a double pendulum to another target, UR5 from example-robot-data: `tune` against a
    grid search the way the shipped configs were tuned (Q cut-off x eps x feedback weights x loop, the kappa rule's
    scale, Ups_ff [0, 0, 1], quasi-static u0: 72 learning runs), and the tuned RMS against trial 0's (<= 0.3).
Writes benchmarks/results/tune_acceptance.json and prints the README tables.

    python benchmarks/tune_acceptance.py
"""

from __future__ import annotations

import copy
import json
import sys
import time
from pathlib import Path

import numpy as np
import yaml

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))

from ilcrun.config import LoadedConfig, load_config, validate_raw  # noqa: E402
from ilcrun.experiment.batch import run_batch  # noqa: E402
from ilcrun.experiment.experiment import Experiment  # noqa: E402
from ilcrun.model.arm import example_robot_data_dir  # noqa: E402
from ilcrun.tuning.search import FB_LAMBDAS, LOOPS, TuneError, _verdict, tune  # noqa: E402

LITERAL = {"epsilon": 0.9, "gain_rule": "paper",
           "feedback": {"enabled": True, "upsilon": [20, 10, 1], "scale": 1.0, "loop": "model"},
           "feedforward": {"enabled": True, "upsilon": [10, 1, 1], "scale": 1.0}}


def literal_of(raw: dict) -> dict:
    r = copy.deepcopy(raw)
    kappa = r.get("controller", {}).get("kappa", 2.0)
    r["controller"] = dict(copy.deepcopy(LITERAL), kappa=kappa)
    m = len(r["robot"]["actuated"])
    r["u0"] = [0.0] * m
    return r


def loaded(raw: dict, base: Path) -> LoadedConfig:
    return LoadedConfig(validate_raw(copy.deepcopy(raw), "benchmark"), base / "problem.yaml", yaml.safe_dump(raw), raw)


def run_rms(lc: LoadedConfig) -> list[float]:
    r = copy.deepcopy(lc.raw)
    r["evaluation"] = False
    res = Experiment(loaded(r, lc.path.parent)).run()
    return [float(x) for x in res.rms] if res.status == "complete" else [float("nan")]


def tune_row(lc: LoadedConfig) -> dict:
    t0 = time.perf_counter()
    try:
        res = tune(lc, budget=300)
    except TuneError as exc:
        return {"error": str(exc), "time_s": time.perf_counter() - t0}
    c = res.chosen
    return {"time_s": time.perf_counter() - t0, "rms": c.rms, "final": c.final, "trial0": c.rms[0],
            "verdict": c.verdict, "spectral_radius": c.spectral_radius, "stiffness_distance": c.stiffness_distance,
            "label": c.label, "runs": res.runs, "raw": res.raw}


def grid_search(raw: dict, base: Path) -> dict:
    """The shipped configs' way: Q cut-off x eps x feedback weights x loop with the kappa rule's scale."""
    t0 = time.perf_counter()
    exps, labels = [], []
    ny = 0.5 / float(raw["dt"])
    for loop in LOOPS:
        for lam in FB_LAMBDAS:
            for eps in (0.2, 0.4, 0.7):
                for q in (1.0, 2.0, 4.0):
                    if q >= 0.9 * ny:
                        continue
                    r = copy.deepcopy(raw)
                    r["controller"] = {"kappa": raw["controller"].get("kappa", 2.0), "epsilon": eps, "gain_rule": "kappa",
                                       "kappa_search": {"scale_min": -0.99, "scale_max": 1.0, "num": 200},
                                       "feedback": {"upsilon": [lam * lam, 2 * lam, 1], "loop": loop},
                                       "feedforward": {"upsilon": [0, 0, 1]},
                                       "qfilter": {"order": 2, "cutoff": q, "apply": "input"}}
                    r["u0"] = "quasi_static"
                    r["evaluation"] = False
                    try:
                        exps.append(Experiment(loaded(r, base)))
                        labels.append((loop, lam, eps, q, r))
                    except Exception:
                        pass
    learners = []
    for k in range(0, len(exps), 24):
        for lab, res in zip(labels[k:k + 24], run_batch(exps[k:k + 24])):
            if res.status == "complete" and res.rms[-1] <= 0.5 * res.rms[0]:
                learners.append((float(res.rms[-1]), lab, float(res.rms[0])))
    learners.sort(key=lambda t: t[0])
    out = {"runs": len(exps), "learning": len(learners), "final": float("inf"),
           "best_uncertified": learners[0][0] if learners else float("inf")}
    for fin, lab, r0 in learners[:40]:  # the best learning grid point that certifies, as tune requires
        v = _verdict(loaded(lab[4], base), lab[4])
        if v[0].startswith("converges"):
            out.update(final=fin, trial0=r0, label=f"{lab[0]}, lam {lab[1]:g}, eps {lab[2]:g}, Q {lab[3]:g} Hz",
                       verdict=v[0])
            break
    out["time_s"] = time.perf_counter() - t0
    return out


def held_out() -> dict:
    base = yaml.safe_load((ROOT / "configs" / "two_link.yaml").read_text())
    three = yaml.safe_load((ROOT / "configs" / "three_link.yaml").read_text())
    dp = yaml.safe_load((ROOT / "configs" / "double_pendulum.yaml").read_text())
    probs = {}
    r = copy.deepcopy(base)
    r.update(horizon=6.0, dt=0.002)
    r["reference"].update(yf=["pi/3"], tf=1.5)
    r["disturbances"] = []
    probs["two_link to pi/3 in 1.5 s (6 s, dt 2 ms)"] = r
    r = copy.deepcopy(base)
    r.update(horizon=6.0, dt=0.002)
    r["robot"]["stiffness"] = [2.0, 2.0]
    r["disturbances"] = []
    probs["two_link, springs 4x stiffer (K = 2)"] = r
    r = copy.deepcopy(base)
    r.update(horizon=6.0, dt=0.002)
    r["robot"]["stiffness"] = [0.2, 0.2]
    r["reference"].update(yf=["pi/4"])
    r["disturbances"] = []
    probs["two_link, springs 2.5x softer (K = 0.2), to pi/4"] = r
    r = copy.deepcopy(three)
    r.update(horizon=4.0)
    r["reference"].update(yf=["pi/3"], tf=2.0)
    r["disturbances"] = []
    probs["three_link to pi/3 in 2 s"] = r
    r = copy.deepcopy(dp)
    r["reference"].update(yf=["pi/3"], tf=2.0)
    r["disturbances"] = []
    probs["double pendulum (example-robot-data) to pi/3 in 2 s"] = r
    urdf = example_robot_data_dir() / "ur_description" / "urdf" / "ur5_robot.urdf"
    probs["UR5 (example-robot-data, 6 joints, 1 motor)"] = {
        "name": "ur5", "robot": {"urdf": str(urdf), "actuated": ["shoulder_lift_joint"], "stiffness": [300.0],
                                 "damping": [1.0]},
        "output": {"C": [[0, 1, 0, 0, 0, 0]]}, "reference": {"y0": [0.0], "yf": [0.3], "tf": 1.0},
        "horizon": 3.0, "dt": 0.002, "controller": {"kappa": 2.0}, "iterations": 10, "evaluation": False}
    return {k: literal_of(v) for k, v in probs.items()}


def main() -> None:
    out = {"shipped": {}, "held_out": {}}
    for name in ("two_link", "three_link", "three_link_two_motors", "double_pendulum"):
        path = ROOT / "configs" / f"{name}.yaml"
        ship = load_config(path)
        hand = run_rms(ship)
        lit = literal_of(ship.raw)
        row = tune_row(loaded(lit, path.parent))
        row.update(hand_final=hand[-1], ratio=row.get("final", float("inf")) / hand[-1])
        row.pop("raw", None)
        out["shipped"][name] = row
        print(name, {k: v for k, v in row.items() if k != "rms"}, flush=True)
    # (2) the literal case tuned: the paper's claims on a full run with the evaluation kick
    from reproduction import recovery

    lit = load_config(ROOT / "configs" / "two_link_literal.yaml")
    row = tune_row(lit)
    if "raw" in row:
        tuned_path = ROOT / "benchmarks" / "results" / "two_link_literal.tuned.yaml"
        tuned_path.parent.mkdir(parents=True, exist_ok=True)
        exp = Experiment(loaded(row["raw"], ROOT / "configs"))
        res = exp.run()
        from ilcrun.analysis.run import analyze_run

        an = analyze_run(exp.problem, res, rule=exp.rule)
        rec, dev = recovery(res.evaluation, exp.y_d[-1, 0, 0])
        row.update(claims={"rms_after_10": float(res.rms[-1]), "stable_closed": bool(an.stability.stable_closed),
                           "stiffness_distance": float(an.stability.stiffness_distance), "recovery_s": rec,
                           "final_dev": dev, "certificate": an.certificate.summary()})
        tuned_path.write_text(yaml.safe_dump(row.pop("raw"), sort_keys=False))
    out["literal_tuned"] = row
    print("literal", row.get("claims"), flush=True)
    # (3) held-out problems
    for name, raw in held_out().items():
        lc = loaded(raw, ROOT / "configs")
        row = tune_row(lc)
        row.pop("raw", None)
        g = grid_search(raw, ROOT / "configs")
        row["grid"] = g
        out["held_out"][name] = row
        print(name, {k: v for k, v in row.items() if k != "rms"}, flush=True)
    (ROOT / "benchmarks" / "results").mkdir(exist_ok=True, parents=True)
    (ROOT / "benchmarks" / "results" / "tune_acceptance.json").write_text(json.dumps(out, indent=1, default=str))

    def f(x, fmt="{:.3g}"):
        return fmt.format(x) if isinstance(x, (int, float)) and np.isfinite(x) else "-"
    print("\n| shipped problem | hand-tuned RMS after 10 trials [rad] | tuned from Table I [rad] | ratio | certificate | "
          "\\|\\|K - K_fb\\|\\| | time [s] | chosen |\n|---|---|---|---|---|---|---|---|")
    for name, r in out["shipped"].items():
        print(f"| {name} | {f(r['hand_final'], '{:.4g}')} | {f(r.get('final'), '{:.4g}')} | {f(r.get('ratio'), '{:.2f}')} | "
              f"{r.get('verdict', r.get('error', ''))} (rho {f(r.get('spectral_radius'))}) | {f(r.get('stiffness_distance'))} | "
              f"{r['time_s']:.0f} | {r.get('label', '')} |")
    c = out["literal_tuned"].get("claims")
    if c:
        print(f"\ntwo_link_literal tuned: RMS after 10 trials {c['rms_after_10']:.4g} rad, closed loop stable "
              f"{c['stable_closed']}, ||K - K_fb|| = {c['stiffness_distance']:.3g}, back within 0.01 rad "
              f"{c['recovery_s']:.2f} s after the kick; {c['certificate']}")
    print("\n| held-out problem | trial 0 [rad] | tuned after 10 [rad] | / trial 0 | grid search: best certified "
          "(best learning) [rad] | tuned / grid | certificate | time tune / grid [s] |\n|---|---|---|---|---|---|---|---|")
    for name, r in out["held_out"].items():
        g = r["grid"]
        print(f"| {name} | {f(r.get('trial0'), '{:.4g}')} | {f(r.get('final'), '{:.4g}')} | "
              f"{f(r.get('final', float('nan')) / r['trial0'] if 'trial0' in r else float('nan'), '{:.3f}')} | "
              f"{f(g.get('final'), '{:.4g}')} ({f(g.get('best_uncertified'), '{:.4g}')}) | {f(r.get('final', float('nan')) / g['final'] if np.isfinite(g.get('final', float('inf'))) else float('nan'), '{:.2f}')} | "
              f"{r.get('verdict', r.get('error', ''))} | {r['time_s']:.0f} / {g['time_s']:.0f} |")


if __name__ == "__main__":
    main()
