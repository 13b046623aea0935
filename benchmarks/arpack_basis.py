"""How many Arnoldi vectors the certificate's spectral radius needs (ARPACK ``eigs`` on the Q-filtered trial map).

For each example config with a Q-filter (the maps whose spectral radius ARPACK computes): simulate trial 0, build
its :class:`ilcrun.loop.tangent.TrialMap`, and compute the largest |eigenvalue| with a reference basis of 100 vectors
(tol 1e-12, six Ritz values) and with the certificate's settings at several basis sizes ``ncv`` (k = 4, tol 1e-6, at
most 12 restarts, the same start vector): the value, its relative distance to the reference and the number of map
applications. The certificate uses ``ARPACK_NCV`` of :mod:`ilcrun.analysis.certificate`. Writes
benchmarks/results/arpack_basis.json.

    python benchmarks/arpack_basis.py
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from scipy.sparse.linalg import LinearOperator, eigs  # noqa: E402

from ilcrun.analysis.certificate import ARPACK_NCV  # noqa: E402
from ilcrun.config import load_config  # noqa: E402
from ilcrun.experiment.experiment import Experiment  # noqa: E402
from ilcrun.loop.tangent import TrialMap  # noqa: E402

CASES = [("two_link.yaml", []), ("beyond/soft_two_link.yaml", []), ("beyond/soft_two_link.yaml",
                                                                    ["controller.epsilon=0.2"]),
         ("compare/paper_law_model_loop.yaml", []), ("three_link_two_motors.yaml", []), ("periodic.yaml", []),
         ("beyond/input_limits.yaml", []), ("three_link.yaml", [])]
SIZES = sorted({40, 50, ARPACK_NCV})


def study(name: str, sets: list[str]) -> dict:
    exp = Experiment(load_config(ROOT / "configs" / name, sets))
    pb = exp.problem
    w = pb.initial_feedforward()
    ro = pb.simulate(w, pb.disturbances_for(0), "trial 0", 0)
    tm = TrialMap(pb, ro, w, ro.noise, pb.disturbances_for(0))
    n = tm.N * tm.m
    count = [0]

    def mv(x):
        count[0] += 1
        return tm.apply(np.asarray(x, dtype=float).reshape(tm.N, tm.m)).reshape(n)

    op = LinearOperator((n, n), matvec=mv, dtype=float)
    v0 = np.random.default_rng(0).standard_normal(n)   # the certificate's start vector

    def rho(k, ncv, tol, maxiter):
        count[0] = 0
        vals = eigs(op, k=k, which="LM", tol=tol, ncv=ncv, maxiter=maxiter, v0=v0, return_eigenvectors=False)
        return float(np.max(np.abs(vals))), count[0]

    ref, ref_n = rho(6, 100, 1e-12, 50)
    out = {"config": name, "set": sets, "unknowns": n, "reference": ref, "reference_applications": ref_n, "ncv": {}}
    for ncv in SIZES:
        try:
            val, used = rho(4, ncv, 1e-6, 12)
        except Exception as exc:  # noqa: BLE001 - recorded (ArpackNoConvergence)
            out["ncv"][str(ncv)] = {"error": type(exc).__name__}
            continue
        out["ncv"][str(ncv)] = {"rho": val, "rel_error": abs(val - ref) / ref, "applications": used}
    return out


def main() -> None:
    rows = []
    for name, sets in CASES:
        r = study(name, sets)
        rows.append(r)
        cells = ", ".join(f"ncv {k}: {v.get('rel_error', float('nan')):.1e} rel. in {v.get('applications')} products"
                          for k, v in r["ncv"].items())
        print(f"{name} {' '.join(sets)}: rho {r['reference']:.10g}; {cells}", flush=True)
    dest = ROOT / "benchmarks" / "results" / "arpack_basis.json"
    dest.write_text(json.dumps({"ARPACK_NCV": ARPACK_NCV, "cases": rows}, indent=1) + "\n")
    print(f"wrote {dest}")


if __name__ == "__main__":
    main()
