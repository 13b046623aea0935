"""Benchmark of `ilcrun run` on the paper's case (issue 2).

Measures, on this machine:
  (1) wall time of the CLI on configs/two_link.yaml (process start to exit: imports, kappa rule,
      quasi-static guess, 11 rollouts, stability report, certificate, HDF5), and on the literal
      configs/two_link_literal.yaml (diverges in trial 0);
  (2) wall time of the library run of 10 learning iterations + 1 evaluation rollout of
      10 s at dt = 1 ms of configs/two_link.yaml (all 11 rollouts run to the end), and of the
      analysis after it (stability report + certificate);
  (3) the floor: the Pinocchio ABA evaluations those 11 rollouts need (4 ABA per RK4
      step + 1 computeMinverse per step, counted as ABA-equivalents), timed as one large
      batched `abaInParallel` call on random states (1 thread and 2 threads).
Writes benchmarks/results/bench_run.json and prints a Markdown table for the README.

    python benchmarks/bench_run.py
"""

from __future__ import annotations

import json
import os
import platform
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import pinocchio as pin

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from ilcrun.config import load_config  # noqa: E402
from ilcrun.experiment.experiment import Experiment  # noqa: E402


def best_of(fn, repeat=3):
    ts = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        out = fn()
        ts.append(time.perf_counter() - t0)
    return min(ts), out


def main() -> None:
    cfg = ROOT / "configs" / "two_link.yaml"
    literal = ROOT / "configs" / "two_link_literal.yaml"
    results: dict = {"machine": platform.platform(), "cpus": os.cpu_count(), "python": platform.python_version(),
                     "pinocchio": pin.__version__}

    # (1) CLI wall time, literal paper config
    with tempfile.TemporaryDirectory() as d:
        t_cli, proc = best_of(lambda: subprocess.run(
            [sys.executable, "-m", "ilcrun", "run", str(literal), "-o", str(Path(d) / "r.h5"), "--force", "-q"],
            capture_output=True, text=True), repeat=3)
    results["cli_wall_s_literal"] = t_cli
    results["cli_literal_output"] = proc.stdout.strip().splitlines()[-2:]

    # (2) library run, 11 full rollouts
    t_build, exp = best_of(lambda: Experiment(load_config(cfg)), repeat=1)
    exp.initial_feedforward()  # quasi-static guess, cached
    t_run, res = best_of(exp.run, repeat=3)
    from ilcrun.analysis.run import analyze_run

    t_an, _ = best_of(lambda: analyze_run(exp.problem, res, rule=exp.rule), repeat=3)
    results.update(build_s=t_build, analysis_s=t_an)
    n_roll = len(res.iterations) + (res.evaluation is not None)
    steps = exp.N - 1
    results.update(run_wall_s=t_run, rollouts=n_roll, steps_per_rollout=steps, status=res.status,
                   final_rms=float(res.iterations[-1].rms), us_per_step=t_run / (n_roll * exp.N) * 1e6)

    # (2b) CLI wall time with the same non-diverging law (includes imports and HDF5 writing)
    with tempfile.TemporaryDirectory() as d:
        t_cli2, _ = best_of(lambda: subprocess.run(
            [sys.executable, "-m", "ilcrun", "run", str(cfg), "-o", str(Path(d) / "r.h5"), "--force", "-q"],
            capture_output=True, text=True, check=True), repeat=3)
    results["cli_wall_s_11_rollouts"] = t_cli2
    results["cli_over_rollouts"] = t_cli2 / t_run

    # (2c) ilcrun certify (trial 0, stability report, matrix-free certificate) and ilcrun --help
    t_cert, proc = best_of(lambda: subprocess.run([sys.executable, "-m", "ilcrun", "certify", str(cfg)],
                                                  capture_output=True, text=True), repeat=3)
    results["cli_wall_s_certify"] = t_cert
    results["certify_exit_code"] = proc.returncode
    t_help, _ = best_of(lambda: subprocess.run([sys.executable, "-m", "ilcrun", "--help"], capture_output=True,
                                               text=True, check=True), repeat=5)
    results["cli_wall_s_help"] = t_help

    # (3) ABA floor
    model = exp.plant.model
    n_eval = n_roll * (4 * steps + exp.N)  # 4 ABA per step + one computeMinverse per sample
    rng = np.random.default_rng(0)
    B = n_eval
    q = np.asfortranarray(rng.uniform(-3, 3, (model.nq, B)))
    v = np.asfortranarray(rng.uniform(-5, 5, (model.nv, B)))
    tau = np.asfortranarray(rng.uniform(-1, 1, (model.nv, B)))
    a = np.zeros((model.nv, B), order="F")
    floors = {}
    for threads in (1, 2):
        pool = pin.ModelPool(model, threads)
        t, _ = best_of(lambda: pin.abaInParallel(threads, pool, q, v, tau, a), repeat=3)
        floors[threads] = t
    results["aba_evaluations"] = n_eval
    results["aba_floor_s_1thread"] = floors[1]
    results["aba_floor_s_2threads"] = floors[2]
    results["ns_per_aba_1thread"] = floors[1] / n_eval * 1e9
    results["ratio_run_over_floor_1thread"] = t_run / floors[1]
    results["ratio_run_over_floor_2threads"] = t_run / floors[2]

    out = ROOT / "benchmarks" / "results"
    out.mkdir(parents=True, exist_ok=True)
    (out / "bench_run.json").write_text(json.dumps(results, indent=2))
    print(json.dumps(results, indent=2))
    print()
    print("| quantity | value |\n|---|---|")
    print(f"| `ilcrun run configs/two_link.yaml` wall time (CLI: start-up, kappa rule, 11 rollouts, analysis, HDF5) | {t_cli2:.2f} s |")
    print(f"| the same / the library's 11 rollouts alone | {t_cli2 / t_run:.2f}x |")
    print(f"| `ilcrun certify configs/two_link.yaml` wall time (trial 0, stability report, certificate) | {t_cert:.2f} s |")
    print(f"| `ilcrun --help` wall time | {t_help:.2f} s |")
    print(f"| `ilcrun run configs/two_link_literal.yaml` wall time (stops in trial 0) | {t_cli:.2f} s |")
    print(f"| building the experiment (URDF, kappa rule over 199 scales) | {t_build:.2f} s |")
    print(f"| library run, 11 rollouts x {steps} RK4 steps | {t_run:.2f} s ({results['us_per_step']:.1f} us/step) |")
    print(f"| stability report + certificate (matrix-free, on the trial's 1 ms grid) | {t_an:.2f} s |")
    print(f"| ABA floor: {n_eval} evaluations in one `abaInParallel` call, 1 thread / 2 threads | {floors[1]:.3f} s / {floors[2]:.3f} s |")
    print(f"| ratio run / floor (1 thread / 2 threads) | {t_run / floors[1]:.1f}x / {t_run / floors[2]:.1f}x |")


if __name__ == "__main__":
    main()
