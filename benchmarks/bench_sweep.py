"""Benchmark of `ilcrun sweep` (issue 4) on this machine.

(a) a 64-point sweep of the paper's case (configs/two_link.yaml: horizon 10 s, dt 1 ms, 10 iterations + the
    evaluation rollout), feedback scale Gamma_fb in [-0.8, -0.2] (16 values) x epsilon in [0.2, 0.4] (4 values;
    a range where no point diverges, so every point does all its rollouts), feedforward
    upsilon [0, 0, 1] (the literal Table I law diverges in trial 0), gain_rule paper (the base's kappa rule would
    pick the scale itself), the base's other settings (feedback [40, 10, 1], u0 quasi_static), run with the library's sweep machinery
    (validation, chunks, local process pool of 2 workers, HDF5 writing), and the same with 1 worker;
(b) the same points as separate single runs (`Experiment.run()`), 4 of them timed and extrapolated per point;
(c) the raw cost of the ABA evaluations the sweep needs (per point and rollout: (1 + m) per sample + 3 per
    RK4 step), timed as one large batched `abaInParallel` call on random states (1 and 2 threads; 8 points'
    worth of evaluations in one call, scaled per point);
(d) wall time for 16, 64 and 256 points and against the horizon, with a shorter set-up (3 iterations + the
    evaluation; horizon 2 s for the point scaling; horizons 2, 5, 10 s for 64 points), dt 1 ms.

The machine is shared with other sessions: (a)-(c) are measured in `BENCH_REPEAT` (default 2) interleaved passes,
each with a CPU probe (a CPU-bound loop in 2 processes vs 1: 2.0 = both cores free), and reported as the best time
of each quantity plus every pass's own ratios; (d) takes the best of `BENCH_REPEAT + 1` passes over its cases. Writes benchmarks/results/bench_sweep.json
and prints the README table.

    python benchmarks/bench_sweep.py
"""

from __future__ import annotations

import json
import os
import platform
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import pinocchio as pin
import yaml

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from ilcrun.config import load_config  # noqa: E402
from ilcrun.experiment.experiment import Experiment  # noqa: E402
from ilcrun.results.sweep_readers import read_table  # noqa: E402
from ilcrun.sweep import SweepWriter, load_sweep_spec, run_sweep  # noqa: E402
from ilcrun.sweep.executors import LocalExecutor  # noqa: E402

REPEAT = int(os.environ.get("BENCH_REPEAT", "2"))
BASE = ROOT / "configs" / "two_link.yaml"


def sweep_file(d: Path, axes: dict, name: str) -> Path:
    p = d / f"{name}.yaml"
    p.write_text(yaml.safe_dump({"base": str(BASE), "axes": axes, "store": "summary"}, sort_keys=False))
    return p


def paper_axes(n_scale: int, n_eps: int, extra: dict | None = None) -> dict:
    axes = {"controller.feedback.scale": {"start": -0.8, "stop": -0.2, "num": n_scale},
            "controller.epsilon": list(np.linspace(0.2, 0.4, n_eps).round(6).tolist()) if n_eps > 1 else [0.2],
            "controller.feedforward.upsilon": [[0, 0, 1]], "controller.gain_rule": ["paper"]}
    axes.update(extra or {})
    return axes


def time_sweep(path: Path, workers: int, repeat: int = REPEAT) -> tuple[float, np.ndarray]:
    best, table = float("inf"), None
    for _ in range(repeat):
        with tempfile.TemporaryDirectory() as d:
            t0 = time.perf_counter()
            sw = load_sweep_spec(path)
            with SweepWriter(Path(d) / "s.h5", sw) as w:
                out = run_sweep(sw, w, LocalExecutor(workers))
            dt = time.perf_counter() - t0
            table = read_table(out)[0]
        best = min(best, dt)
    return best, table


def _burn(n: int) -> float:
    t0 = time.perf_counter()
    s = 0
    for i in range(n):
        s += i * i
    return time.perf_counter() - t0


def cpu_probe(n: int = 10_000_000) -> dict:
    """How much of 2 cores this (shared) machine gives: the same CPU-bound loop alone and in 2 processes at once."""
    import multiprocessing as mp

    alone = _burn(n)
    with mp.get_context("spawn").Pool(2) as pool:
        pool.map(_burn, [1000, 1000])
        both = pool.map(_burn, [n, n])
    return dict(alone_s=alone, two_at_once_s=both, parallel_speedup=2 * alone / max(both))


def main() -> None:
    res: dict = {"machine": platform.platform(), "cpus": os.cpu_count(), "python": platform.python_version(),
                 "pinocchio": pin.__version__, "repeat": REPEAT, "load_average_start": os.getloadavg()}
    d = Path(tempfile.mkdtemp())
    res["cpu_probe_start"] = cpu_probe()

    # (a) 64 points, full paper case
    p64 = sweep_file(d, paper_axes(16, 4), "paper64")
    sw = load_sweep_spec(p64)
    cfg0 = sw.base.config
    n_roll = cfg0.iterations + 1
    N = cfg0.n_steps + 1
    pick = [sw.points[i] for i in np.linspace(0, len(sw.points) - 1, 4).astype(int)]
    singles_exps = [Experiment(load_config(BASE, pt.overrides)) for pt in pick]
    m = 1
    per_point_evals = n_roll * (N * (1 + m) + 3 * (N - 1))
    model = singles_exps[0].plant.model
    B = 8 * per_point_evals
    rng = np.random.default_rng(0)
    q = np.asfortranarray(rng.uniform(-3, 3, (model.nq, B)))
    v = np.asfortranarray(rng.uniform(-5, 5, (model.nv, B)))
    tau = np.asfortranarray(rng.uniform(-1, 1, (model.nv, B)))
    a = np.zeros((model.nv, B), order="F")
    pools = {th: pin.ModelPool(model, th) for th in (1, 2)}

    # (a), (b), (c) measured in interleaved passes (the machine is shared: a pass sees one load, the ratios of a
    # pass compare like with like); reported: the best time of each quantity, and each pass's ratios
    passes = []
    for _ in range(REPEAT):
        ps: dict = {"cpu_probe_speedup": cpu_probe(4_000_000)["parallel_speedup"]}
        ps["sweep_2workers_s"], table = time_sweep(p64, 2, repeat=1)
        ps["sweep_1worker_s"], _ = time_sweep(p64, 1, repeat=1)
        ts = []
        for exp in singles_exps:
            t0 = time.perf_counter()
            exp.run()
            ts.append(time.perf_counter() - t0)
        ps["single_runs_s"] = ts
        for th in (1, 2):
            t0 = time.perf_counter()
            pin.abaInParallel(th, pools[th], q, v, tau, a)
            ps[f"raw_aba_{th}thread_per_point_s"] = (time.perf_counter() - t0) / 8
        n = len(sw.points)
        sp = float(np.mean(ts))
        ps["ratios"] = dict(sweep_2workers_over_raw_aba_2threads=ps["sweep_2workers_s"] / n / ps["raw_aba_2thread_per_point_s"],
                            sweep_1worker_over_raw_aba_1thread=ps["sweep_1worker_s"] / n / ps["raw_aba_1thread_per_point_s"],
                            separate_runs_over_sweep_2workers=sp / (ps["sweep_2workers_s"] / n),
                            separate_runs_over_sweep_1worker=sp / (ps["sweep_1worker_s"] / n))
        passes.append(ps)
    n = len(sw.points)
    t2 = min(p["sweep_2workers_s"] for p in passes)
    t1 = min(p["sweep_1worker_s"] for p in passes)
    singles = [min(p["single_runs_s"][i] for p in passes) for i in range(len(pick))]
    per_single = float(np.mean(singles))
    raw = {th: min(p[f"raw_aba_{th}thread_per_point_s"] for p in passes) for th in (1, 2)}
    res["passes"] = passes
    res["a"] = dict(points=n, rollouts_per_point=n_roll, steps_per_rollout=N - 1, horizon=cfg0.horizon,
                    dt=cfg0.dt, wall_s_2workers=t2, per_point_s_2workers=t2 / n, wall_s_1worker=t1,
                    per_point_s_1worker=t1 / n,
                    status_counts={s.decode(): int((table["status"] == s).sum()) for s in set(table["status"])},
                    final_rms_min=float(np.nanmin(table["final_rms"])), final_rms_max=float(np.nanmax(table["final_rms"])),
                    stable_points=int(table["stable"].sum()))
    res["b"] = dict(points_timed=len(pick), per_point_s=per_single, times_s=singles, extrapolated_64_s=per_single * n)
    res["c"] = dict(aba_evaluations_per_point=per_point_evals, per_point_s_1thread=raw[1], per_point_s_2threads=raw[2],
                    ns_per_aba_1thread=raw[1] / per_point_evals * 1e9, ns_per_aba_2threads=raw[2] / per_point_evals * 1e9,
                    batch="8 points' evaluations in one call, random states")
    res["ratios"] = dict(
        sweep_2workers_over_raw_aba_2threads=(t2 / n) / raw[2],
        sweep_1worker_over_raw_aba_1thread=(t1 / n) / raw[1],
        separate_runs_over_sweep_2workers=per_single / (t2 / n),
        separate_runs_over_sweep_1worker=per_single / (t1 / n),
    )

    # (d) scaling: points (horizon 2 s) and horizon (64 points), 3 iterations + evaluation
    short = {"iterations": [3], "disturbances.0.t": [1.5], "reference.tf": [1.0]}
    cases = []
    for n_scale, n_eps in ((4, 4), (16, 4), (32, 8)):
        cases.append(("points", n_scale * n_eps, 2.0,
                      sweep_file(d, paper_axes(n_scale, n_eps, {**short, "horizon": [2.0]}), f"pts{n_scale * n_eps}")))
    for T in (2.0, 5.0, 10.0):
        cases.append(("horizon", 64, T, sweep_file(d, paper_axes(16, 4, {**short, "horizon": [T]}), f"h{int(T)}")))
    best = [float("inf")] * len(cases)
    for _ in range(REPEAT + 1):  # passes over all cases: a burst of load on the shared machine hits one pass, not a case
        for i, (_, npts, T, p) in enumerate(cases):
            best[i] = min(best[i], time_sweep(p, 2, repeat=1)[0])
    scaling = [dict(points=c[1], horizon=c[2], wall_s=t, per_point_s=t / c[1]) for c, t in zip(cases, best) if c[0] == "points"]
    horizon = [dict(points=c[1], horizon=c[2], wall_s=t, per_point_s=t / c[1]) for c, t in zip(cases, best) if c[0] == "horizon"]
    res["d"] = dict(iterations=3, evaluation=True, dt=0.001, workers=2, points=scaling, horizon=horizon)
    res["load_average_end"] = os.getloadavg()
    res["cpu_probe_end"] = cpu_probe()

    out = ROOT / "benchmarks" / "results"
    out.mkdir(parents=True, exist_ok=True)
    (out / "bench_sweep.json").write_text(json.dumps(res, indent=2))
    print(json.dumps(res, indent=2))
    r, A, Bb, C = res["ratios"], res["a"], res["b"], res["c"]
    print()
    print(f"CPU probe (2 processes vs 1, ideal 2.0): start {res['cpu_probe_start']['parallel_speedup']:.2f}, "
          f"passes {[round(p['cpu_probe_speedup'], 2) for p in passes]}, end {res['cpu_probe_end']['parallel_speedup']:.2f}")
    for i, p in enumerate(passes):
        print(f"pass {i}: " + ", ".join(f"{k} {v:.2f}x" for k, v in p["ratios"].items()))
    print("| quantity | value (best of the passes) |\n|---|---|")
    print(f"| (a) 64-point sweep, {A['rollouts_per_point']} rollouts x {A['steps_per_rollout']} steps each, 2 local workers | "
          f"{A['wall_s_2workers']:.1f} s ({A['per_point_s_2workers'] * 1e3:.0f} ms/point) |")
    print(f"| (a) the same, 1 worker | {A['wall_s_1worker']:.1f} s ({A['per_point_s_1worker'] * 1e3:.0f} ms/point) |")
    print(f"| (b) separate single runs (4 timed) | {Bb['per_point_s'] * 1e3:.0f} ms/point (64 points: {Bb['extrapolated_64_s']:.0f} s) |")
    print(f"| (c) raw ABA, {C['aba_evaluations_per_point']} evaluations/point, 1 / 2 threads | "
          f"{C['per_point_s_1thread'] * 1e3:.0f} / {C['per_point_s_2threads'] * 1e3:.0f} ms/point |")
    print(f"| sweep / raw ABA per point (2 workers vs 2 threads; 1 worker vs 1 thread) | "
          f"{r['sweep_2workers_over_raw_aba_2threads']:.2f}x; {r['sweep_1worker_over_raw_aba_1thread']:.2f}x |")
    print(f"| separate runs / sweep per point (2 workers; 1 worker) | {r['separate_runs_over_sweep_2workers']:.1f}x; "
          f"{r['separate_runs_over_sweep_1worker']:.1f}x |")
    for s in res["d"]["points"]:
        print(f"| (d) {s['points']} points, horizon 2 s, 3 iterations + evaluation | {s['wall_s']:.2f} s ({s['per_point_s'] * 1e3:.1f} ms/point) |")
    for s in res["d"]["horizon"]:
        print(f"| (d) 64 points, horizon {s['horizon']:g} s, 3 iterations + evaluation | {s['wall_s']:.2f} s |")


if __name__ == "__main__":
    main()
