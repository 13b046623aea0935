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
Every command runs with ilcrun's byte code compiled first (``compileall``), as after ``pip install``.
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
# what a user's process sees: the package's byte code compiled (pip writes it at install; a checkout writes it on the
# first import unless PYTHONDONTWRITEBYTECODE is set, as it may be in a development shell), so no command pays for it
ENV = {k: v for k, v in os.environ.items() if k != "PYTHONDONTWRITEBYTECODE"}
ENV["PYTHONPATH"] = str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", "")

# The phases of `ilcrun run`, timed in a fresh interpreter (printed as one JSON line). Start-up imports exactly what
# the command imports before it builds the experiment (the CLI, then the modules ilcrun.cli.run imports in its
# function); a package imported later (lazily, by the phase that needs it) is paid inside that phase. Phases are
# timed exclusively (a phase called inside another is subtracted from it); "rollouts" is what record() spent outside
# every other phase.
_PHASES = r"""
import json, sys, time
T0 = time.perf_counter()
import ilcrun.cli.app
from ilcrun.config import load_config
from ilcrun.experiment.experiment import Experiment
from ilcrun.experiment.record import record
from ilcrun.results import ResultWriter
startup = time.perf_counter() - T0
startup_cpu = time.process_time()

acc, cpu, stack = {}, {}, []
def timed(real, key):
    def w(*a, **k):
        stack.append([time.perf_counter(), time.process_time(), 0.0, 0.0])
        try:
            return real(*a, **k)
        finally:
            t0, c0, ct, cc = stack.pop()
            dt, dc = time.perf_counter() - t0, time.process_time() - c0
            acc[key] = acc.get(key, 0.0) + dt - ct
            cpu[key] = cpu.get(key, 0.0) + dc - cc
            if stack:
                stack[-1][2] += dt
                stack[-1][3] += dc
    return w

def patch(module, name, key):
    # the function replaced everywhere it was imported by name, so every caller goes through the timer
    import importlib
    real = getattr(importlib.import_module(module), name)
    w = timed(real, key)
    for m in list(sys.modules.values()):
        if getattr(m, name, None) is real:
            setattr(m, name, w)

import ilcrun.analysis.certificate, ilcrun.analysis.diagnosis, ilcrun.analysis.stability, ilcrun.analysis.run
patch("ilcrun.analysis.diagnosis", "diagnose", "diagnosis")
patch("ilcrun.analysis.stability", "analyze", "stability report")
patch("ilcrun.analysis.stability", "path_stiffness", "stiffness along the path")
patch("ilcrun.analysis.certificate", "certify", "certificate")
patch("ilcrun.analysis.run", "analyze_run", "analysis (rest)")
loaded = timed(load_config, "config validation")(sys.argv[1])
exp = timed(Experiment, "build")(loaded)
writer = ResultWriter(__import__("pathlib").Path(sys.argv[2]), force=True)
for name in ("write_header", "on_rollout", "write_analysis", "finish"):
    setattr(writer, name, timed(getattr(writer, name), "writing"))
exp.next_feedforward = timed(exp.next_feedforward, "learning updates")
before, before_cpu = dict(acc), dict(cpu)
t = time.perf_counter(); c = time.process_time(); rec = record(exp, writer); t_rec = time.perf_counter() - t
c_rec = time.process_time() - c
inside = sum(acc.values()) - sum(before.values())
inside_cpu = sum(cpu.values()) - sum(before_cpu.values())
acc["rollouts"], cpu["rollouts"] = t_rec - inside, c_rec - inside_cpu
n_roll = len(rec.result.iterations) + (rec.result.evaluation is not None)
print("PHASES " + json.dumps({"startup_imports_s": startup, "startup_imports_cpu_s": startup_cpu, "phases_s": acc,
                              "phases_cpu_s": cpu, "record_s": t_rec, "n_rollouts": n_roll, "steps": exp.N - 1,
                              "samples": exp.N}))
"""

# The groups of modules whose import `python -X importtime` times inside the command itself: each module's own
# (self) time counts in the group of the longest prefix it starts with (scipy's submodules are groups of their own;
# scipy._lib, imported by all of them, is one too).
_GROUPS = ("typer", "click", "rich", "pydantic", "pydantic_core", "yaml", "numpy", "h5py", "pinocchio", "casadi",
           "scipy", "scipy._lib", "scipy.linalg", "scipy.sparse", "scipy.optimize", "scipy.signal", "scipy.stats",
           "scipy.special", "scipy.interpolate", "scipy.fft", "scipy.ndimage", "matplotlib", "dask", "ilcrun")


def import_breakdown(args: list[str], cwd: Path) -> dict:
    """The command's imports by ``-X importtime``: the total [s] (top-level imports' cumulative times), and per
    group of :data:`_GROUPS` the sum of its modules' self times [s] (everything else under "other")."""
    p = subprocess.run([sys.executable, "-X", "importtime", *args], capture_output=True, text=True, env=ENV,
                       cwd=cwd)
    groups: dict[str, float] = {}
    total = 0.0
    for ln in p.stderr.splitlines():
        if not ln.startswith("import time:") or "self [us]" in ln:
            continue
        self_us, cum_us, mod = ln[len("import time:"):].split("|")
        depth = (len(mod) - len(mod.lstrip(" ")) - 1) // 2
        mod = mod.strip()
        if depth == 0:
            total += int(cum_us) / 1e6
        hit = [g for g in _GROUPS if mod == g or mod.startswith(g + ".")]
        key = max(hit, key=len) if hit else "other"
        groups[key] = groups.get(key, 0.0) + int(self_us) / 1e6
    return {"imports_total_s": total, "self_s_by_group": dict(sorted(groups.items(), key=lambda kv: -kv[1])),
            "exit": p.returncode}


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
    subprocess.run([py, "-m", "compileall", "-q", str(ROOT / "ilcrun")], check=True, env=ENV)
    res: dict = {"machine": platform.platform(), "cpus": os.cpu_count(), "python": platform.python_version(),
                 "repeat": REPEAT, "config": "configs/two_link.yaml", "load_average_start": list(os.getloadavg())}
    with tempfile.TemporaryDirectory() as d:
        tmp = Path(d)
        (tmp / "bad.yaml").write_text("robot:\n  urdf: two_link.urdf\nhorizon: 1.0\n")
        (tmp / "badsweep.yaml").write_text("base: bad.yaml\naxes:\n  controller.epsilon: [0.1, 0.2]\n")
        wall: dict = {}
        cases = {
            "python -c pass": [py, "-c", "pass"],
            "python -c 'import numpy'": [py, "-c", "import numpy"],
            "ilcrun --help": [py, "-m", "ilcrun", "--help"],
            "ilcrun run --help": [py, "-m", "ilcrun", "run", "--help"],
            "ilcrun run BAD.yaml (a required field missing)": [py, "-m", "ilcrun", "run", "bad.yaml"],
            "ilcrun run MISSING.yaml": [py, "-m", "ilcrun", "run", "missing.yaml"],
            "ilcrun certify BAD.yaml": [py, "-m", "ilcrun", "certify", "bad.yaml"],
            "ilcrun sweep BAD.yaml (its base config lacks a field)": [py, "-m", "ilcrun", "sweep", "badsweep.yaml"],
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
        ph = min(passes, key=lambda x: x["startup_imports_s"] + sum(x["phases_s"].values()))
        res["breakdown"] = ph
        imports = import_breakdown(["-m", "ilcrun", "run", str(CFG), "-o", str(tmp / "imp.h5"), "--force", "-q"],
                                   cwd=tmp)
        res["imports"] = imports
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
    res["ratio_rollouts_over_floor"] = ph["phases_s"]["rollouts"] / floor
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
        **{f"run: {k} [s]": v for k, v in ph["phases_s"].items()},
        "run: imports in all, by -X importtime [s]": imports["imports_total_s"],
        **{f"run: imports of {k} (self times) [s]": v for k, v in imports["self_s_by_group"].items() if v >= 0.005},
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
