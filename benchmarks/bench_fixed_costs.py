"""Fixed costs of the CLI (issue 25, item 1): what a user pays besides the simulation, on this machine.

Measures, best of ``BENCH_REPEAT`` (default 3) passes each:
  (1) whole processes: ``python -c pass``, ``python -c 'import numpy'``, ``ilcrun --help``, one-line bad-input
      errors (a config missing a required field, a missing config file, a missing result file), ``ilcrun run
      configs/two_link.yaml`` and ``ilcrun certify configs/two_link.yaml`` end to end;
  (2) the breakdown of ``ilcrun run configs/two_link.yaml`` in a fresh interpreter that does what the command does
      (:func:`ilcrun.experiment.record.record`) with timers around its phases: start-up (the imports the command
      needs, each heavy package timed as it is first imported), config validation, build (URDF, kappa rule,
      quasi-static guess), rollouts (the simulated trials), learning updates (the rule and its Q-filter), analysis
      (stability report + certificate), writing (header, crash-consistent pieces of every trial, assembly, placement);
  (4) a resumed sweep (6 of 10 points finished) against a sweep of the 4 points it has left and the whole sweep;
  (3) the floor: the ABA evaluations of the run's rollouts (4 ABA per RK4 step + one computeMinverse per sample,
      counted as ABA-equivalents) in one ``pinocchio.abaInParallel`` call on random states (1 thread), in the same
      run, and the ratio of the whole command to it (the issue's target: at most 3x).
Writes benchmarks/results/fixed_costs.json (rendered on the docs' benchmarks page).

    python benchmarks/bench_fixed_costs.py
"""

from __future__ import annotations

import json
import os
import platform
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
CFG = ROOT / "configs" / "two_link.yaml"
REPEAT = int(os.environ.get("BENCH_REPEAT", "3"))
ENV = dict(os.environ, PYTHONPATH=str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""))

# The phases of `ilcrun run`, timed in a fresh interpreter (printed as one JSON line).
_PHASES = r'''
import json, sys, time
T0 = time.perf_counter()
marks = {}
def timed_import(name):
    t = time.perf_counter(); __import__(name); marks["import " + name] = time.perf_counter() - t
for name in ("typer", "pydantic", "numpy", "h5py", "pinocchio", "casadi", "scipy.optimize", "scipy.sparse.linalg",
             "scipy.signal"):
    timed_import(name)
t = time.perf_counter()
import ilcrun.cli, ilcrun.config, ilcrun.experiment.experiment, ilcrun.experiment.record, ilcrun.results
import ilcrun.analysis.run
marks["import ilcrun (the rest)"] = time.perf_counter() - t
startup = time.perf_counter() - T0
startup_cpu = time.process_time()
from ilcrun.config import load_config
from ilcrun.experiment.experiment import Experiment
from ilcrun.experiment.record import record
from ilcrun.results import ResultWriter
import ilcrun.analysis.run as an_mod

acc = {"writing": 0.0, "learning updates": 0.0, "analysis": 0.0}
cpu = {k: 0.0 for k in acc}
def wrap(owner, name, key):
    real = getattr(owner, name)
    def w(*a, **k):
        t, c = time.perf_counter(), time.process_time()
        try:
            return real(*a, **k)
        finally:
            acc[key] += time.perf_counter() - t
            cpu[key] += time.process_time() - c
    setattr(owner, name, w)

c0 = time.process_time()
t = time.perf_counter(); loaded = load_config(sys.argv[1]); t_cfg = time.perf_counter() - t
t = time.perf_counter(); exp = Experiment(loaded); t_build = time.perf_counter() - t
c_build = time.process_time() - c0
writer = ResultWriter(__import__("pathlib").Path(sys.argv[2]), force=True)
for name in ("write_header", "on_rollout", "write_analysis", "finish"):
    wrap(writer, name, "writing")
wrap(exp, "next_feedforward", "learning updates")
wrap(an_mod, "analyze_run", "analysis")
t = time.perf_counter(); c = time.process_time(); rec = record(exp, writer); t_rec = time.perf_counter() - t
c_rec = time.process_time() - c
n_roll = len(rec.result.iterations) + (rec.result.evaluation is not None)
rollouts = t_rec - sum(acc.values())
print("PHASES " + json.dumps({"startup_imports_s": startup, "imports_s": marks, "config_s": t_cfg,
                              "build_s": t_build, "rollouts_s": rollouts, **{k.replace(" ", "_") + "_s": v
                                                                            for k, v in acc.items()},
                              "record_s": t_rec, "n_rollouts": n_roll, "steps": exp.N - 1, "samples": exp.N,
                              "cpu_s": {"startup_imports": startup_cpu, "config_and_build": c_build,
                                        "rollouts": c_rec - sum(cpu.values()),
                                        **{k.replace(" ", "_"): v for k, v in cpu.items()}}}))
'''


def best(fn, repeat=REPEAT, cpu: list | None = None):
    """Best wall time of ``repeat`` calls; ``cpu`` collects the CPU time (user + system) of the child processes
    of each call, which the machine's load changes much less than the wall time."""
    times, out = [], None
    for _ in range(repeat):
        r0 = resource.getrusage(resource.RUSAGE_CHILDREN)
        t = time.perf_counter()
        out = fn()
        times.append(time.perf_counter() - t)
        r1 = resource.getrusage(resource.RUSAGE_CHILDREN)
        if cpu is not None:
            cpu.append(r1.ru_utime - r0.ru_utime + r1.ru_stime - r0.ru_stime)
    return min(times), times, out


def proc(args: list[str], cwd: Path | None = None) -> subprocess.CompletedProcess:
    return subprocess.run(args, capture_output=True, text=True, env=ENV, cwd=cwd)


def main() -> None:
    py = sys.executable
    res: dict = {"machine": platform.platform(), "cpus": os.cpu_count(), "python": platform.python_version(),
                 "repeat": REPEAT, "config": "configs/two_link.yaml", "load_average_start": list(os.getloadavg())}
    with tempfile.TemporaryDirectory() as d:
        tmp = Path(d)
        (tmp / "bad.yaml").write_text("robot:\n  urdf: two_link.urdf\nhorizon: 1.0\n")
        wall: dict = {}
        cases = {
            "python -c pass": [py, "-c", "pass"],
            "python -c 'import numpy'": [py, "-c", "import numpy"],
            "ilcrun --help": [py, "-m", "ilcrun", "--help"],
            "ilcrun run --help": [py, "-m", "ilcrun", "run", "--help"],
            "ilcrun run BAD.yaml (a required field missing)": [py, "-m", "ilcrun", "run", "bad.yaml"],
            "ilcrun run MISSING.yaml": [py, "-m", "ilcrun", "run", "missing.yaml"],
            "ilcrun certify BAD.yaml": [py, "-m", "ilcrun", "certify", "bad.yaml"],
            "ilcrun continue MISSING.h5 -n 2": [py, "-m", "ilcrun", "continue", "missing.h5", "-n", "2"],
            "ilcrun run configs/two_link.yaml": [py, "-m", "ilcrun", "run", str(CFG), "-o", str(tmp / "r.h5"),
                                                 "--force", "-q"],
            "ilcrun certify configs/two_link.yaml": [py, "-m", "ilcrun", "certify", str(CFG)],
        }
        for label, args in cases.items():
            cpus: list = []
            t, ts, p = best(lambda a=args: proc(a, cwd=tmp), cpu=cpus)
            wall[label] = {"best_s": t, "all_s": ts, "cpu_best_s": min(cpus), "exit": p.returncode}
        res["wall"] = wall

        # (2) the breakdown, best pass by total
        passes = []
        for _ in range(REPEAT):
            p = proc([py, "-c", _PHASES, str(CFG), str(tmp / "phases.h5")], cwd=tmp)
            line = next((ln for ln in p.stdout.splitlines() if ln.startswith("PHASES ")), None)
            if line is None:
                raise SystemExit(p.stderr)
            passes.append(json.loads(line[len("PHASES "):]))
        ph = min(passes, key=lambda x: x["startup_imports_s"] + x["config_s"] + x["build_s"] + x["record_s"])
        res["breakdown"] = ph
        res["breakdown_passes"] = passes

        # (4) a resumed sweep against the work it has left: 10 points of the paper's case (horizon 4 s, 3 trials +
        # evaluation, gain_rule paper), 6 of them finished in the file; the resume should cost what the 4 left cost
        # as a sweep of their own (both with the same fixed costs: start-up, validation, the process pool)
        import yaml

        base = yaml.safe_load(CFG.read_text())
        base.update(horizon=4.0, iterations=3)
        base["disturbances"][0]["t"] = 3.0
        (tmp / "base.yaml").write_text(yaml.safe_dump(base, sort_keys=False))
        (tmp / "two_link.urdf").write_text((ROOT / "robots" / "two_link.urdf").read_text())
        scales = [-0.9, -0.8, -0.7, -0.6, -0.5, -0.4, -0.3, -0.2, -0.15, -0.1]

        def sweep_file(name: str, values: list[float]) -> Path:
            doc = {"base": "base.yaml", "axes": {"controller.feedback.scale": values,
                                                 "controller.gain_rule": ["paper"]}}
            (tmp / name).write_text(yaml.safe_dump(doc, sort_keys=False))
            return tmp / name

        def sweep(spec: Path, out: Path, *extra: str) -> subprocess.CompletedProcess:
            return proc([py, "-m", "ilcrun", "sweep", str(spec), "-o", str(out), "--workers", "1", "-q", *extra],
                        cwd=tmp)

        full, part, rest = sweep_file("full.yaml", scales), sweep_file("part.yaml", scales[:6]), \
            sweep_file("rest.yaml", scales[6:])
        t_full, ts_full, _ = best(lambda: sweep(full, tmp / "full.h5", "--force"))
        t_rest, ts_rest, _ = best(lambda: sweep(rest, tmp / "rest.h5", "--force"))
        ts_resume = []
        for _ in range(REPEAT):
            (tmp / "resume.h5").unlink(missing_ok=True)
            p0 = sweep(part, tmp / "resume.h5")
            t = time.perf_counter()
            p1 = sweep(full, tmp / "resume.h5", "--resume")
            ts_resume.append(time.perf_counter() - t)
            if p0.returncode or p1.returncode:
                raise SystemExit(p0.stderr + p1.stderr)
        res["resumed_sweep"] = {"points": len(scales), "finished_before": 6, "full_sweep_s": t_full,
                                "full_all_s": ts_full, "sweep_of_the_4_left_s": t_rest, "left_all_s": ts_rest,
                                "resume_s": min(ts_resume), "resume_all_s": ts_resume,
                                "resume_over_sweep_of_the_left": min(ts_resume) / t_rest}

    # (3) the ABA floor of the run's rollouts, 1 thread
    import numpy as np
    import pinocchio as pin

    from ilcrun.config import load_config
    from ilcrun.experiment.experiment import Experiment

    exp = Experiment(load_config(CFG))
    model = exp.plant.model
    n_eval = ph["n_rollouts"] * (4 * ph["steps"] + ph["samples"])
    rng = np.random.default_rng(0)
    q = np.asfortranarray(rng.uniform(-3, 3, (model.nq, n_eval)))
    v = np.asfortranarray(rng.uniform(-5, 5, (model.nv, n_eval)))
    tau = np.asfortranarray(rng.uniform(-1, 1, (model.nv, n_eval)))
    a = np.zeros((model.nv, n_eval), order="F")
    pool = pin.ModelPool(model, 1)
    floor, floors, _ = best(lambda: pin.abaInParallel(1, pool, q, v, tau, a))
    floor_cpu = []
    for _ in range(REPEAT):
        c = time.process_time()
        pin.abaInParallel(1, pool, q, v, tau, a)
        floor_cpu.append(time.process_time() - c)
    res["aba_floor"] = {"evaluations": n_eval, "best_s": floor, "all_s": floors, "cpu_best_s": min(floor_cpu),
                        "threads": 1}
    run_wall = wall["ilcrun run configs/two_link.yaml"]["best_s"]
    res["ratio_run_over_floor"] = run_wall / floor
    res["ratio_rollouts_over_floor"] = ph["rollouts_s"] / floor
    res["target_ratio"] = 3.0
    res["load_average_end"] = list(os.getloadavg())
    bad = [k for k in wall if wall[k]["exit"] == 2]
    res["summary"] = {
        "python -c pass [s]": wall["python -c pass"]["best_s"],
        "ilcrun --help [s] (target 0.3)": wall["ilcrun --help"]["best_s"],
        "ilcrun --help, CPU time [s]": wall["ilcrun --help"]["cpu_best_s"],
        "slowest one-line bad-input error [s] (target 0.3)": max(wall[k]["best_s"] for k in bad),
        "slowest one-line bad-input error, CPU time [s]": max(wall[k]["cpu_best_s"] for k in bad),
        "python -c pass, CPU time [s]": wall["python -c pass"]["cpu_best_s"],
        "ilcrun run configs/two_link.yaml, CPU time [s]": wall["ilcrun run configs/two_link.yaml"]["cpu_best_s"],
        "ilcrun run configs/two_link.yaml [s]": run_wall,
        "ilcrun certify configs/two_link.yaml [s]": wall["ilcrun certify configs/two_link.yaml"]["best_s"],
        "run: start-up imports (after the interpreter) [s]": ph["startup_imports_s"],
        "run: config validation [s]": ph["config_s"],
        "run: build (URDF, kappa rule, quasi-static guess) [s]": ph["build_s"],
        "run: rollouts [s]": ph["rollouts_s"],
        "run: learning updates (rule, Q-filter) [s]": ph["learning_updates_s"],
        "run: analysis (stability report, certificate) [s]": ph["analysis_s"],
        "run: writing (header, trial pieces, assembly, placement) [s]": ph["writing_s"],
        "ABA floor of the run's rollouts, 1 thread [s]": floor,
        "run / ABA floor (target 3)": res["ratio_run_over_floor"],
        "rollouts / ABA floor": res["ratio_rollouts_over_floor"],
        "ABA floor, CPU time [s]": min(floor_cpu),
        "run CPU time / ABA floor CPU time (target 3)":
            wall["ilcrun run configs/two_link.yaml"]["cpu_best_s"] / min(floor_cpu),
        "resumed sweep (6 of 10 points done) [s]": res["resumed_sweep"]["resume_s"],
        "sweep of the 4 points left alone [s]": res["resumed_sweep"]["sweep_of_the_4_left_s"],
        "whole 10-point sweep [s]": res["resumed_sweep"]["full_sweep_s"],
    }
    res = {"summary": res.pop("summary"), **res}

    out = ROOT / "benchmarks" / "results"
    out.mkdir(parents=True, exist_ok=True)
    (out / "fixed_costs.json").write_text(json.dumps(res, indent=2) + "\n")
    print(json.dumps(res["summary"], indent=2))


if __name__ == "__main__":
    main()
