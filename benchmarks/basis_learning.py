"""Norm-optimal ILC per sample and over a cubic B-spline basis (controller.learning.basis) on the two cases of
issue 22 that the paper's law cannot learn or that are non-minimum phase.

Cases (both from ``configs/two_link.yaml`` by ``--set`` overrides, no Q-filter, no evaluation rollout):

* ``soft``: stiffness [0.2, 0.2], y_f = pi/4: every rest-to-rest motion crosses D(q) = 0 (|q2| = pi/2); shoulder PD
  feedback ``kind: pd, kp: 1.5, kd: 0.1`` (no D^-1), norm-optimal on the position error;
* ``nmp``: the shipped arm (K = 0.5, y_f = pi/2, the paper's kappa-rule feedback), non-minimum phase along its path,
  norm-optimal on the position error.

For each: per sample and with ``basis: {knot_spacing: 0.05}`` (203 coefficients for 10 s), for weights S in
1e-2, 1e-5, 1e-7. Printed and written to ``benchmarks/results/basis_learning.json``: the RMS of y_d - y per trial,
max |u|, and the roughness of the learned feedforward, the RMS of its second difference (w_{k+1} - 2 w_k + w_{k-1})
per trial. Run from the repository root: ``python benchmarks/basis_learning.py`` (about 10 minutes on 2 cores).
"""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
COMMON = ["controller.qfilter=null", "evaluation=false", "disturbances=[]", "controller.feedforward.rule=norm_optimal",
          "controller.feedforward.upsilon=[1, 0, 0]", "controller.learning.Q=1.0", "controller.learning.R=0.0",
          "controller.learning.cg_iterations=1000", "controller.learning.cg_tol=1e-10"]
CASES = {
    "soft": ["robot.stiffness=[0.2, 0.2]", "reference.yf=[pi/4]", "controller.gain_rule=paper",
             "controller.feedback.kind=pd", "controller.feedback.kp=1.5", "controller.feedback.kd=0.1",
             "controller.feedback.scale=1.0"],
    "nmp": [],
}
WEIGHTS = (1e-2, 1e-5, 1e-7)
BASES = {"per_sample": "null", "bspline_0.05s": "{kind: bspline, knot_spacing: 0.05, degree: 3}"}


def one(case: str, S: float, basis: str) -> dict:
    from ilcrun.config import load_config
    from ilcrun.experiment.experiment import Experiment

    sets = COMMON + CASES[case] + [f"controller.learning.S={S:g}", f"controller.learning.basis={BASES[basis]}"]
    t0 = time.time()
    exp = Experiment(load_config(ROOT / "configs" / "two_link.yaml", sets))
    res = exp.run()
    return {"case": case, "S": S, "basis": basis, "status": res.status,
            "coefficients_per_input": None if exp.problem.basis is None else exp.problem.basis.size,
            "rms": [float(r) for r in res.rms],
            "max_abs_u": float(max(np.nanmax(np.abs(ro.u)) for ro in res.iterations)),
            "w_second_difference_rms": [float(np.sqrt(np.mean(np.diff(ro.u_ff, 2, axis=0) ** 2)))
                                        for ro in res.iterations],
            "d_crossings_trial0": [list(c) for c in getattr(res.iterations[0], "d_crossings", None) or []],
            "wall_s": round(time.time() - t0, 1)}


def main() -> int:
    rows = []
    for case in CASES:
        for S in WEIGHTS:
            for basis in BASES:
                r = one(case, S, basis)
                rows.append(r)
                print(f"{case:5s} S={S:<6g} {basis:14s} rms " + " ".join(f"{x:.3g}" for x in r["rms"])
                      + f" | max|u| {r['max_abs_u']:.3f} | w'' rms (last) {r['w_second_difference_rms'][-1]:.2g}"
                      + f" | {r['wall_s']:.0f} s", flush=True)
    out = ROOT / "benchmarks" / "results" / "basis_learning.json"
    out.write_text(json.dumps(rows, indent=1) + "\n")
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
