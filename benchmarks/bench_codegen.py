"""Benchmark of the generated C controller (``ilcrun codegen``, issue 25 item 2): how exactly it reproduces the
logged input of a simulated trial and how long one call takes, next to the Python controller on the same trial.

For each case (the shipped configs/two_link.yaml with both loop resolutions and with a pd feedback whose input limit
binds, configs/three_link.yaml with both loop resolutions; two trials each, Pinocchio backend, so the logged u is
the core's numpy/Pinocchio step, not the CasADi transcription the C code comes from): ``ilcrun run``, ``ilcrun export
--trial 1``, ``ilcrun codegen --trial 1``, ``make`` (the system ``cc -O2``), then ``replay trial.csv`` ``REPEATS``
times (default 5). Recorded: X = max_abs_diff (largest |u_C - u_logged|), max |u|, X / max |u|, Y = us_per_call (the
median of each replay, every replay at least 20,000 calls timed one by one with clock_gettime(CLOCK_MONOTONIC)), the
median and range of Y over the repeats, and, on the same trial and machine, the median time of
``FeedbackController.compute_input`` (``PY_CALLS`` calls, default 5,000, time.perf_counter_ns), and the machine's
load average. Writes benchmarks/results/codegen.json and prints the docs' table.

    python benchmarks/bench_codegen.py
"""

from __future__ import annotations

import gc
import json
import os
import platform
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

REPEATS = int(os.environ.get("BENCH_REPEATS", "5"))
PY_CALLS = int(os.environ.get("BENCH_PY_CALLS", "5000"))
COMMON = ["simulation.backend=pinocchio", "iterations=2", "evaluation=false", "disturbances=[]"]
PD = ["controller.feedback.kind=pd", "controller.feedback.kp=1.5", "controller.feedback.kd=0.3",
      "controller.feedforward.rule=arimoto", "controller.feedforward.upsilon=[1.0, 0.1]",
      "controller.qfilter=null", "robot.effort_limits=[2.0]"]
CASES = [
    ("two_link", "previous_step", []),
    ("two_link", "model", ["controller.feedback.loop=model"]),
    ("two_link", "pd, |u| <= 2 N m", PD),
    ("three_link", "previous_step", ["controller.feedback.loop=previous_step"]),
    ("three_link", "model", ["controller.feedback.loop=model"]),
]
ENV = {**os.environ, "PYTHONPATH": str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", "")}


def sh(*cmd) -> str:
    proc = subprocess.run([str(c) for c in cmd], capture_output=True, text=True, env=ENV)
    if proc.returncode != 0:
        raise RuntimeError(f"{' '.join(map(str, cmd))}: exit {proc.returncode}: {proc.stderr.strip()}")
    return proc.stdout


def ilcrun(*args) -> str:
    return sh(sys.executable, "-m", "ilcrun", *args)


def python_median_us(cfg: Path, sets: list[str], csv: Path) -> float:
    """Median time [us] of FeedbackController.compute_input at the trial's states (the Python controller)."""
    from ilcrun.real_arm import Learner, MeasuredTrial

    learner = Learner.from_config(cfg, sets)
    tr = MeasuredTrial.from_csv(csv, learner)
    ctrl = learner.controller(np.asarray(tr.u_ff))
    N = len(tr.t)
    y2 = np.asarray(tr.y)[:, :, 2] if tr.y is not None else None
    args = [(float(tr.t[k]), tr.q[k].copy(), tr.dq[k].copy(), None if (k == 0 or y2 is None) else y2[k - 1].copy())
            for k in range(N)]
    ts = np.empty(PY_CALLS)
    gc.disable()
    try:
        for i in range(PY_CALLS):
            t, q, dq, d = args[i % N]
            if i % N == 0:
                ctrl.reset()
            t0 = time.perf_counter_ns()
            ctrl.compute_input(t, q, dq, ddy_prev=d)
            ts[i] = time.perf_counter_ns() - t0
    finally:
        gc.enable()
    return float(np.median(ts) / 1e3)


def bench(tmp: Path, arm: str, label: str, extra: list[str]) -> dict:
    sets = COMMON + extra
    cfg = ROOT / "configs" / f"{arm}.yaml"
    tag = f"{arm}_{len(list(tmp.iterdir()))}"
    run, csv, folder = tmp / f"{tag}.h5", tmp / f"{tag}.csv", tmp / f"{tag}_c"
    set_args = [a for s in sets for a in ("--set", s)]
    proc = subprocess.run([sys.executable, "-m", "ilcrun", "run", str(cfg), "-o", str(run), "-q", *set_args],
                          capture_output=True, text=True, env=ENV)
    # the pd case's 2 N m is below the 2.27 N m that holds y_f: run writes the trials and exits 1 on that verdict
    if not (proc.returncode == 0 or (proc.returncode == 1 and "no law can hold the target" in proc.stderr
                                     and run.is_file())):
        raise RuntimeError(f"ilcrun run {cfg}: exit {proc.returncode}: {proc.stderr.strip()}")
    ilcrun("export", run, "--trial", "1", "-o", csv, "-q")
    t0 = time.perf_counter()
    ilcrun("codegen", run, "--trial", "1", "-o", folder, "-q")
    t_gen = time.perf_counter() - t0
    t0 = time.perf_counter()
    sh("make", "-s", "-C", folder)
    t_make = time.perf_counter() - t0
    xs, ys = [], []
    for _ in range(REPEATS):
        out = dict(line.split() for line in sh(folder / "replay", csv).splitlines())
        xs.append(float(out["max_abs_diff"]))
        ys.append(float(out["us_per_call"]))
    head = csv.read_text().split("\n", 1)[0].split(",")
    data = np.loadtxt(csv, delimiter=",", skiprows=1)
    iu = [i for i, h in enumerate(head) if h.startswith("u_") and not h.startswith("u_ff_")]
    umax = float(np.abs(data[:, iu]).max())
    py = python_median_us(cfg, sets, csv)
    return {"arm": arm, "case": label, "set": sets, "samples": int(len(data)), "max_abs_u": umax,
            "max_abs_diff": max(xs), "max_abs_diff_relative": max(xs) / umax,
            "us_per_call": float(np.median(ys)), "us_per_call_repeats": ys,
            "python_compute_input_median_us": py, "codegen_s": t_gen, "make_s": t_make}


def main() -> None:
    cc = shutil.which("cc")
    cc_version = sh(cc, "--version").splitlines()[0] if cc else None
    load0 = os.getloadavg()[0]
    with tempfile.TemporaryDirectory(prefix="bench-codegen-") as tmp:
        rows = [bench(Path(tmp), arm, label, extra) for arm, label, extra in CASES]
    load1 = os.getloadavg()[0]
    res = {"machine": {"python": platform.python_version(), "cc": cc_version, "cpus": os.cpu_count(),
                       "platform": platform.platform(), "load_average_1min": [load0, load1]},
           "repeats": REPEATS, "python_calls": PY_CALLS, "rows": rows,
           "worst": {"max_abs_diff_relative": max(r["max_abs_diff_relative"] for r in rows),
                     "us_per_call": max(r["us_per_call"] for r in rows)}}
    out = ROOT / "benchmarks" / "results" / "codegen.json"
    out.write_text(json.dumps(res, indent=2) + "\n")
    print("| arm | case | samples | X = max abs(u_C - u_logged) | X / max abs(u) | C: Y median [us] (range over "
          "repeats) | Python compute_input median [us] |")
    print("|---|---|---|---|---|---|---|")
    for r in rows:
        ys = r["us_per_call_repeats"]
        case = r["case"].replace("|", "\\|")   # a Markdown table cell
        print(f"| {r['arm']} | {case} | {r['samples']} | {r['max_abs_diff']:.1e} | "
              f"{r['max_abs_diff_relative']:.1e} | {r['us_per_call']:.2f} ({min(ys):.2f}-{max(ys):.2f}) | "
              f"{r['python_compute_input_median_us']:.1f} |")
    print(f"({REPEATS} replays each; {cc_version}; 1-minute load average {load0:.1f} before, {load1:.1f} after, on "
          f"{os.cpu_count()} cores; wrote {out.relative_to(ROOT)})")


if __name__ == "__main__":
    main()
