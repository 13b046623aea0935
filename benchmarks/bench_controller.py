"""Benchmark of the feedback term as a real-time controller (issue 12, item 3): the per-call time of
:meth:`ilcrun.real_arm.controller.FeedbackController.compute_input` (the core's step, items 1-3, ``integrate=False``, on its 1-D
single-lane path) for a 1 kHz loop.

For each shipped arm (configs/two_link.yaml, configs/three_link.yaml) and both loop resolutions (``model``,
``previous_step``): simulate trial 0 (w_0, Pinocchio backend), then call ``compute_input`` at the trial's measured
states in time order, cycling through the trial until at least ``CALLS`` (default 20,000) calls, each timed with
``time.perf_counter_ns``; report median, p99, p99.9 and max per call, and check that the inputs equal the trial's
stored u (largest difference), and record the machine's load average. For comparison: the floor of this path, one ``pinocchio.aba`` plus one
``pinocchio.computeMinverse`` call from Python at the same states, and one call of the compiled CasADi step
(``ilcrun.loop.casadi_step``, virtual machine; it also integrates the RK4 step the controller does not need).
Writes benchmarks/results/bench_controller.json and prints the README table.

    python benchmarks/bench_controller.py
"""

from __future__ import annotations

import gc
import json
import os
import platform
import sys
import time
from pathlib import Path

import numpy as np
import pinocchio as pin

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from ilcrun.real_arm.learner import Learner  # noqa: E402

CALLS = int(os.environ.get("BENCH_CALLS", "20000"))
ARMS = ("two_link", "three_link")


def timed(fn, args_seq, calls):
    """Per-call times [us] of fn(*args) over ``calls`` calls cycling through args_seq (after 500 warm-up calls)."""
    L = len(args_seq)
    for i in range(500):
        fn(*args_seq[i % L])
    ts = np.empty(calls)
    gc.disable()
    try:
        pc = time.perf_counter_ns
        for i in range(calls):
            a = args_seq[i % L]
            t0 = pc()
            fn(*a)
            ts[i] = pc() - t0
    finally:
        gc.enable()
    return ts / 1e3


def stats(ts):
    return {"median_us": float(np.median(ts)), "p99_us": float(np.percentile(ts, 99)),
            "p999_us": float(np.percentile(ts, 99.9)), "max_us": float(ts.max()), "calls": int(len(ts))}


def bench_arm(name: str, loop: str) -> dict:
    learner = Learner.from_config(ROOT / "configs" / f"{name}.yaml",
                                  [f"controller.feedback.loop={loop}", "simulation.backend=pinocchio", "evaluation=false"])
    exp = learner.exp
    w = learner.initial_feedforward()
    ro = exp.simulate(w, exp.disturbances_for(0), "trial 0", 0)
    ctrl = learner.controller(w)
    N = len(ro.t)
    prev = [None] + [ro.y[k - 1, :, 2].copy() for k in range(1, N)]
    args = [(float(ro.t[k]), ro.q[k].copy(), ro.dq[k].copy(), prev[k]) for k in range(N)]
    def call(t, q, dq, ddy):
        if ddy is None:   # sample 0: a new trial (reset is part of the timed call, once per trial)
            ctrl.reset()
        return ctrl.compute_input(t, q, dq, ddy_prev=ddy)

    ts = timed(call, args, CALLS)
    ctrl.reset()
    u = np.array([ctrl.compute_input(*a[:3], ddy_prev=a[3]) for a in args])
    du = float(np.abs(u - ro.u).max())
    model, data = exp.ctrl.model, exp.ctrl.model.createData()
    tau = np.zeros(exp.ctrl.n)

    def floor(q, dq):
        pin.aba(model, data, q, dq, tau)
        pin.computeMinverse(model, data, q)

    fl = timed(floor, [(a[1], a[2]) for a in args], CALLS)
    out = {"arm": name, "n": exp.ctrl.n, "m": exp.ctrl.m, "loop": loop, "dt": exp.dt, "samples": N,
           "compute_input": stats(ts), "floor_aba_minverse": stats(fl), "max_abs_u_minus_stored": du}
    try:
        from ilcrun.loop.casadi_step import compiled_for, lane_params
        from ilcrun.loop.closed_loop import ClosedLoop

        lane = exp.problem.lane()
        comp = compiled_for(lane, False, reference=ClosedLoop.pinocchio_twin)
        if not isinstance(comp, str):
            par = lane_params(lane)
            c = exp.closed_loop().reference_terms(0)
            ns = comp.layout.ns
            f = comp.step
            cargs = [(np.concatenate([ro.q[k], ro.dq[k], np.zeros(ns - 2 * exp.ctrl.n)]), w[k], c[k], par)
                     for k in range(N)]
            out["compiled_step"] = stats(timed(lambda *a: f(*a), cargs, CALLS))
    except Exception as exc:  # noqa: BLE001 - the comparison is optional
        out["compiled_step"] = f"not measured: {exc.__class__.__name__}"
    return out


def main() -> None:
    load0 = os.getloadavg()[0]
    rows = [bench_arm(a, loop) for a in ARMS for loop in ("model", "previous_step")]
    load1 = os.getloadavg()[0]
    res = {"machine": {"python": platform.python_version(), "pinocchio": pin.__version__, "cpus": os.cpu_count(),
                       "platform": platform.platform(), "load_average_1min": [load0, load1]},
           "calls": CALLS, "rows": rows}
    out = ROOT / "benchmarks" / "results" / "bench_controller.json"
    out.write_text(json.dumps(res, indent=2))
    print("| arm | n | loop | compute_input median / p99 / p99.9 / max [us] | floor aba + computeMinverse median [us] "
          "| compiled step (with RK4) median [us] | max abs(u - stored u) |")
    print("|---|---|---|---|---|---|---|")
    for r in rows:
        s, fl = r["compute_input"], r["floor_aba_minverse"]
        cs = r.get("compiled_step")
        cs = f"{cs['median_us']:.1f}" if isinstance(cs, dict) else "-"
        print(f"| {r['arm']} | {r['n']} | {r['loop']} | {s['median_us']:.1f} / {s['p99_us']:.1f} / {s['p999_us']:.1f} / "
              f"{s['max_us']:.0f} | {fl['median_us']:.1f} | {cs} | {r['max_abs_u_minus_stored']:.1e} |")
    print(f"({CALLS} calls each; 1-minute load average {load0:.1f} before, {load1:.1f} after, on {os.cpu_count()} "
          f"cores; wrote {out.relative_to(ROOT)})")


if __name__ == "__main__":
    main()
