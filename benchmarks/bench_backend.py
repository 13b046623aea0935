"""Benchmark of the closed-loop core's backends (issue 14): Pinocchio from Python per step, the compiled CasADi step
in its virtual machine, and the same compiled to machine code (``simulation.jit``).

Measures, on this machine, best of ``BENCH_REPEAT`` (default 3) passes:
  (1) per arm (the 2-link and 3-link arms of configs/, and UR5 from example-robot-data with 6 revolute joints,
      springs on every joint, one motor): cost of one RK4 step of a whole single-lane trial (feedback on,
      ``previous_step`` loop as shipped), the compiled step's instruction count and SX node count, and the build
      time (self-check against Pinocchio + build + the step check + the first trial);
  (2) a sweep's lockstep batch: 32 lanes of the paper's case (feedback scales in [-0.8, -0.2]) in one trial call,
      per lane and step, against the raw ABA floor of a lane-step (4 ABA + 1 computeMinverse, timed as one large
      batched ``abaInParallel`` call on random states, 1 thread);
  (3) the CLI: ``ilcrun run configs/two_link.yaml`` and ``ilcrun certify configs/two_link.yaml`` end to end per
      backend, against the raw ABA floor of the run's 11 rollouts; and what the process pays before any work
      (``import ilcrun.cli``, of which ``import scipy.signal`` alone).
Writes benchmarks/results/bench_backend.json and prints the README tables.

    python benchmarks/bench_backend.py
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

from ilcrun.config import config_from_dict, load_config  # noqa: E402
from ilcrun.experiment.experiment import Experiment  # noqa: E402
from ilcrun.loop import casadi_step as compiled  # noqa: E402
from ilcrun.loop.closed_loop import ClosedLoop  # noqa: E402
from ilcrun.model.arm import example_robot_data_dir  # noqa: E402

REPEAT = int(os.environ.get("BENCH_REPEAT", "3"))


def best(fn, repeat=REPEAT):
    ts = []
    out = None
    for _ in range(repeat):
        t0 = time.perf_counter()
        out = fn()
        ts.append(time.perf_counter() - t0)
    return min(ts), out


def ur5_raw() -> dict:
    urdf = example_robot_data_dir() / "ur_description" / "urdf" / "ur5_robot.urdf"
    return {"name": "ur5_compliant", "robot": {"urdf": str(urdf), "actuated": ["shoulder_lift_joint"],
                                                "stiffness": [300.0], "damping": [1.0]},
            "output": {"C": [[0, 1, 0, 0, 0, 0]]}, "u0": "quasi_static",
            "reference": {"y0": [0.0], "yf": [0.3], "tf": 1.0}, "horizon": 2.0, "dt": 0.001,
            "controller": {"feedback": {"upsilon": [40, 10, 1], "scale": -0.3, "loop": "previous_step"},
                           "feedforward": {"upsilon": [0, 0, 1]}, "gain_rule": "paper", "epsilon": 0.3},
            "iterations": 1, "evaluation": False}


def arms():
    yield "two_link (n = 2)", lambda ov: load_config(ROOT / "configs" / "two_link.yaml", ov)
    yield "three_link (n = 3)", lambda ov: load_config(ROOT / "configs" / "three_link.yaml", ov)

    def ur5(ov):
        raw = ur5_raw()
        for o in ov:
            k, v = o.split("=")
            raw.setdefault("simulation", {})[k.split(".")[1]] = v == "true" if v in ("true", "false") else v
        return config_from_dict(raw)

    yield "UR5, example-robot-data (n = 6)", ur5


def per_step(make) -> dict:
    out = {}
    for label, ov in (("pinocchio", ["simulation.backend=pinocchio"]), ("casadi", ["simulation.backend=casadi"]),
                      ("casadi_jit", ["simulation.backend=casadi", "simulation.jit=true"])):
        compiled._CACHE.clear()
        exp = Experiment(make(ov))
        w = exp.initial_feedforward()
        t0 = time.perf_counter()
        loop = ClosedLoop([exp.problem.lane()])
        ro = loop.trial([w], [[]], [None])[0]
        build = time.perf_counter() - t0
        steps = exp.N - 1
        assert ro.valid == exp.N, f"{exp.cfg.name}: the timed trial stops early ({ro.reason})"
        t, _ = best(lambda: loop.trial([w], [[]], [None]))
        out[label] = {"us_per_step": t / steps * 1e6, "steps": steps, "first_trial_s": build,
                      "backend": loop.backend}
        if label != "pinocchio":
            c = next(iter(loop.compiled(False).values()))[0]
            out[label].update(instructions=int(c.step.n_instructions()), nodes=int(c.step.n_nodes()), jit=c.jit)
    return out


def aba_floor_per_eval(model, evals=200_000) -> float:
    rng = np.random.default_rng(0)
    q = np.asfortranarray(rng.uniform(-3, 3, (model.nq, evals)))
    v = np.asfortranarray(rng.uniform(-5, 5, (model.nv, evals)))
    tau = np.asfortranarray(rng.uniform(-1, 1, (model.nv, evals)))
    a = np.zeros((model.nv, evals), order="F")
    pool = pin.ModelPool(model, 1)
    t, _ = best(lambda: pin.abaInParallel(1, pool, q, v, tau, a))
    return t / evals


def lanes_bench(floor_eval: float) -> dict:
    scales = np.linspace(-0.8, -0.2, 32)
    res = {}
    for label, ov, threads in (("pinocchio", ["simulation.backend=pinocchio"], 1),
                               ("casadi", ["simulation.backend=casadi"], 1),
                               ("casadi_2threads", ["simulation.backend=casadi"], 2),
                               ("casadi_jit", ["simulation.backend=casadi", "simulation.jit=true"], 1)):
        exps = [Experiment(load_config(ROOT / "configs" / "two_link.yaml",
                                       ov + [f"controller.feedback.scale={s}", "controller.gain_rule=paper",
                                             "controller.feedforward.upsilon=[0, 0, 1]"])) for s in scales]
        loop = ClosedLoop([e.problem.lane() for e in exps], threads)
        W = [e.initial_feedforward() for e in exps]
        loop.trial(W, None, None)
        t, ros = best(lambda: loop.trial(W, None, None))
        lane_steps = sum(r.valid - 1 for r in ros)
        res[label] = {"us_per_lane_step": t / lane_steps * 1e6, "lanes": len(exps), "backend": loop.backend}
    res["floor_us_per_lane_step"] = 5 * floor_eval * 1e6
    for k in ("pinocchio", "casadi", "casadi_2threads", "casadi_jit"):
        res[k]["ratio_to_floor"] = res[k]["us_per_lane_step"] / res["floor_us_per_lane_step"]
    return res


def cli_bench(floor_eval: float) -> dict:
    cfg = ROOT / "configs" / "two_link.yaml"
    res = {}
    with tempfile.TemporaryDirectory() as d:
        for label, ov in (("pinocchio", ["--set", "simulation.backend=pinocchio"]), ("casadi", []),
                          ("casadi_jit", ["--set", "simulation.jit=true"])):
            t_run, _ = best(lambda: subprocess.run([sys.executable, "-m", "ilcrun", "run", str(cfg), "-o",
                                                    str(Path(d) / "r.h5"), "--force", "-q"] + ov,
                                                   capture_output=True, text=True, check=True))
            t_cert, proc = best(lambda: subprocess.run([sys.executable, "-m", "ilcrun", "certify", str(cfg)] + ov,
                                                       capture_output=True, text=True))
            res[label] = {"run_s": t_run, "certify_s": t_cert, "certify_exit": proc.returncode}
    t_imp, _ = best(lambda: subprocess.run([sys.executable, "-c", "import ilcrun.cli"], check=True))
    t_sig, _ = best(lambda: subprocess.run([sys.executable, "-c", "import scipy.signal"], check=True))
    t_py, _ = best(lambda: subprocess.run([sys.executable, "-c", "pass"], check=True))
    exp = Experiment(load_config(cfg))
    rollouts = exp.cfg.iterations + 1
    floor = rollouts * (4 * (exp.N - 1) + exp.N) * floor_eval
    res.update(import_cli_s=t_imp, import_scipy_signal_s=t_sig, python_start_s=t_py, aba_floor_s=floor,
               rollouts=rollouts, steps=exp.N - 1)
    for k in ("pinocchio", "casadi", "casadi_jit"):
        res[k]["run_over_floor"] = res[k]["run_s"] / floor
    return res


def main() -> None:
    results: dict = {"machine": platform.platform(), "cpus": os.cpu_count(), "python": platform.python_version(),
                     "pinocchio": pin.__version__, "casadi": compiled.ca.__version__}
    results["per_step"] = {name: per_step(make) for name, make in arms()}
    floor_eval = aba_floor_per_eval(Experiment(load_config(ROOT / "configs" / "two_link.yaml")).plant.model)
    results["aba_ns_per_eval_two_link"] = floor_eval * 1e9
    results["lanes"] = lanes_bench(floor_eval)
    results["cli"] = cli_bench(floor_eval)
    out = ROOT / "benchmarks" / "results"
    out.mkdir(parents=True, exist_ok=True)
    (out / "bench_backend.json").write_text(json.dumps(results, indent=2))
    print(json.dumps(results, indent=2))
    print()
    print("| arm | pinocchio [us/step] | casadi [us/step] | casadi + jit [us/step] | instructions / step | SX nodes | "
          "first trial incl. build: casadi / jit [s] |\n|---|---|---|---|---|---|---|")
    for name, r in results["per_step"].items():
        print(f"| {name} | {r['pinocchio']['us_per_step']:.1f} | {r['casadi']['us_per_step']:.2f} | "
              f"{r['casadi_jit']['us_per_step']:.2f} | {r['casadi']['instructions']} | {r['casadi']['nodes']} | "
              f"{r['casadi']['first_trial_s']:.2f} / {r['casadi_jit']['first_trial_s']:.2f} |")
    L = results["lanes"]
    print()
    cols = ("pinocchio", "casadi", "casadi_2threads", "casadi_jit")
    print("| 32 lanes of the paper's case in one trial call | pinocchio | casadi (map, serial) | casadi (map, 2 threads) "
          "| casadi + jit |\n|---|---|---|---|---|")
    print("| us per lane-step | " + " | ".join(f"{L[k]['us_per_lane_step']:.2f}" for k in cols) + " |")
    print(f"| / raw ABA floor ({L['floor_us_per_lane_step']:.2f} us: 4 ABA + 1 computeMinverse, 1 thread) | "
          + " | ".join(f"{L[k]['ratio_to_floor']:.2f}x" for k in cols) + " |")
    C = results["cli"]
    print()
    print("| configs/two_link.yaml, end to end | pinocchio | casadi (default) | casadi + jit |\n|---|---|---|---|")
    print(f"| `ilcrun run` [s] | {C['pinocchio']['run_s']:.2f} | {C['casadi']['run_s']:.2f} | {C['casadi_jit']['run_s']:.2f} |")
    print(f"| / raw ABA floor of its {C['rollouts']} rollouts ({C['aba_floor_s']:.3f} s) | "
          f"{C['pinocchio']['run_over_floor']:.1f}x | {C['casadi']['run_over_floor']:.1f}x | {C['casadi_jit']['run_over_floor']:.1f}x |")
    print(f"| `ilcrun certify` [s] | {C['pinocchio']['certify_s']:.2f} | {C['casadi']['certify_s']:.2f} | {C['casadi_jit']['certify_s']:.2f} |")
    print(f"\nprocess start-up (whole processes): `python -c 'import ilcrun.cli'` {C['import_cli_s']:.2f} s (the commands "
          f"import the rest inside), `python -c 'import scipy.signal'` {C['import_scipy_signal_s']:.2f} s (numpy and "
          f"scipy.linalg included; the law's Q-filter needs it), `python -c pass` {C['python_start_s']:.2f} s")


if __name__ == "__main__":
    main()
