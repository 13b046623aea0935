"""The feedback kinds on the soft two-link arm (configs/two_link.yaml with robot.stiffness [0.2, 0.2] and
y_f = pi/4, whose quasi-static path crosses D(x) = 0): RMS per trial over 10 trials of each law, the D crossings
the trials record, the largest input, and whether the relative-degree stop ended the run.

Run from the repository root: ``python benchmarks/feedback_kinds.py`` writes benchmarks/results/feedback_kinds.json
(a few minutes on 2 cores; the compiled backend).
"""

from __future__ import annotations

import copy
import json
import time
from pathlib import Path

import numpy as np
import yaml

ROOT = Path(__file__).resolve().parent.parent

CASES = {
    # the paper's feedback, scale chosen by the kappa rule as in configs/two_link.yaml
    "paper feedback, gain_rule kappa, paper rule": {"controller.gain_rule": "kappa"},
    # the paper's feedback with a fixed positive scale: it meets the D crossing
    "paper feedback scale 0.5, paper rule": {"controller.feedback.scale": 0.5},
    "pd kp 1.5 kd 0.1, norm_optimal on e = y_d - y": {
        "controller.feedback": {"kind": "pd", "kp": 1.5, "kd": 0.1, "loop": "model"},
        "controller.feedforward": {"rule": "norm_optimal", "upsilon": [1, 0, 0]}},
    "pd kp 1.5 kd 0.01, norm_optimal on e = y_d - y": {
        "controller.feedback": {"kind": "pd", "kp": 1.5, "kd": 0.01, "loop": "model"},
        "controller.feedforward": {"rule": "norm_optimal", "upsilon": [1, 0, 0]}},
    "pd kp 1.5 kd 0.1, norm_optimal on e = y_d'' - y'' (the config's upsilon [0, 0, 1])": {
        "controller.feedback": {"kind": "pd", "kp": 1.5, "kd": 0.1, "loop": "model"},
        "controller.feedforward": {"rule": "norm_optimal"}},
    "state (LQR q = 1, r = 1), norm_optimal on e = y_d - y": {
        "controller.feedback": {"kind": "state", "loop": "model"},
        "controller.feedforward": {"rule": "norm_optimal", "upsilon": [1, 0, 0]}},
}


def soft_raw() -> dict:
    raw = yaml.safe_load((ROOT / "configs" / "two_link.yaml").read_text())
    raw["robot"]["urdf"] = str(ROOT / "ilcrun" / "robots" / "two_link.urdf")
    raw["robot"]["stiffness"] = [0.2, 0.2]
    raw["reference"]["yf"] = ["pi/4"]
    raw.pop("disturbances")
    raw["evaluation"] = False
    raw["controller"]["gain_rule"] = "paper"
    raw["controller"]["qfilter"] = None
    raw["simulation"] = {"backend": "casadi"}
    return raw


def apply(raw: dict, changes: dict) -> dict:
    raw = copy.deepcopy(raw)
    for key, val in changes.items():
        *head, last = key.split(".")
        cur = raw
        for h in head:
            cur = cur[h]
        if isinstance(val, dict):
            cur[last].update(val)
        else:
            cur[last] = val
    return raw


def main() -> None:
    from ilcrun.config.loaded import config_from_dict
    from ilcrun.errors import RelativeDegreeError
    from ilcrun.experiment.experiment import Experiment

    out = {}
    for name, changes in CASES.items():
        raw = apply(soft_raw(), changes)
        t0 = time.perf_counter()
        row: dict = {"changes": changes}
        try:
            exp = Experiment(config_from_dict(raw, ROOT / "configs"))
            row["feedback_scale"] = exp.law.scale_fb
            res = exp.run()
            row["status"], row["message"] = res.status, res.message
            row["rms"] = [float(r.rms) for r in res.iterations]
            row["max_abs_u"] = float(max(np.nanmax(np.abs(r.u)) for r in res.iterations))
            row["first_D_crossing_per_trial"] = [r.d_crossings[0] if r.d_crossings else None
                                                 for r in res.iterations]
        except RelativeDegreeError as exc:
            row["status"], row["message"] = "relative-degree stop", str(exc)
        row["wall_s"] = round(time.perf_counter() - t0, 1)
        out[name] = row
        print(name, row.get("status"), [f"{x:.3g}" for x in row.get("rms", [])], flush=True)
    path = ROOT / "benchmarks" / "results" / "feedback_kinds.json"
    path.write_text(json.dumps(out, indent=2) + "\n")
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
