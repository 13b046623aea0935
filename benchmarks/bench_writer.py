"""What writing a run's result costs (issue 25, item 1), and what the pieces' compression costs.

Runs ``configs/two_link.yaml`` once as ``ilcrun run`` does (:func:`ilcrun.experiment.record.record`) with timers
(CPU: ``time.process_time``; wall: ``time.perf_counter``) around the writer's parts: opening the run folder, the
header piece, the rollout pieces (their HDF5 writing, read-back and fsyncs), the assembly (copying the pieces'
objects, describing the file: units, descriptions, dimension scales) and the placement and clean-up; then writes
that run's rollouts again, ``BENCH_REPEAT`` (default 5) times each, with every compression setting compared (gzip
levels, with and without the byte shuffle, plain), and records the CPU time (best and median) and the bytes on disk.
Writes benchmarks/results/writer_costs.json.

    python benchmarks/bench_writer.py
"""

from __future__ import annotations

import json
import os
import sys
import tempfile
import time
from pathlib import Path

import h5py
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
REPEAT = int(os.environ.get("BENCH_REPEAT", "5"))

from ilcrun.config import load_config  # noqa: E402
from ilcrun.experiment.experiment import Experiment  # noqa: E402
from ilcrun.experiment.record import record  # noqa: E402
from ilcrun.results import ResultWriter  # noqa: E402
from ilcrun.results import durable as journal  # noqa: E402
from ilcrun.results import run_writer as rw  # noqa: E402
from ilcrun.results.names import ROLLOUT_KEYS  # noqa: E402

PARTS: dict[str, list[float]] = {}


def timed(owner, name: str, label: str) -> None:
    real = getattr(owner, name)

    def w(*a, **k):
        t, c = time.perf_counter(), time.process_time()
        try:
            return real(*a, **k)
        finally:
            d = PARTS.setdefault(label, [0.0, 0.0, 0])
            d[0] += time.process_time() - c
            d[1] += time.perf_counter() - t
            d[2] += 1

    setattr(owner, name, w)


def writer_parts(out: Path) -> tuple[dict, list]:
    exp = Experiment(load_config(ROOT / "configs" / "two_link.yaml"))
    for name in ("__enter__", "write_header", "on_rollout", "finish", "_assemble", "_cleanup"):
        timed(ResultWriter, name, f"writer.{name}")
    for name in ("describe_run", "copy_rollout", "copy_members", "write_rollout_group"):
        timed(rw, name, name)
    for name in ("fsync_path", "place"):
        timed(journal, name, f"durable.{name}")
    writer = ResultWriter(out, force=True)
    rec = record(exp, writer)
    top = ("writer.__enter__", "writer.write_header", "writer.on_rollout", "writer.finish")
    parts = {k: {"cpu_s": v[0], "wall_s": v[1], "calls": v[2]} for k, v in PARTS.items()}
    parts["writing (the four above)"] = {"cpu_s": sum(PARTS[k][0] for k in top),
                                         "wall_s": sum(PARTS[k][1] for k in top), "calls": 0}
    res = rec.result
    ros = list(res.iterations) + ([res.evaluation] if res.evaluation is not None else [])
    return {"parts": parts, "result_bytes": out.stat().st_size, "rollouts": len(ros)}, ros


SETTINGS = {
    "gzip 1 + shuffle (the writer's)": dict(compression="gzip", compression_opts=1, shuffle=True),
    "gzip 2 + shuffle": dict(compression="gzip", compression_opts=2, shuffle=True),
    "gzip 4 + shuffle (before)": dict(compression="gzip", compression_opts=4, shuffle=True),
    "gzip 6 + shuffle": dict(compression="gzip", compression_opts=6, shuffle=True),
    "gzip 1, no shuffle": dict(compression="gzip", compression_opts=1),
    "plain": {},
}


def compression(ros: list, folder: Path) -> dict:
    times: dict[str, list[float]] = {k: [] for k in SETTINGS}
    size: dict[str, int] = {}
    raw = sum(np.asarray(getattr(ro, k)).nbytes for ro in ros for k in ROLLOUT_KEYS)
    for _ in range(REPEAT):
        for label, opts in SETTINGS.items():  # interleaved: the machine's load falls on all settings alike
            c, n = time.process_time(), 0
            for i, ro in enumerate(ros):
                p = folder / f"piece_{i}.h5"
                with h5py.File(p, "w") as f:
                    g = f.create_group("rollout")
                    for key in ROLLOUT_KEYS:
                        arr = np.asarray(getattr(ro, key))
                        g.create_dataset(key, data=arr, **(dict(chunks=True, **opts) if opts else {}))
                n += p.stat().st_size
            times[label].append(time.process_time() - c)
            size[label] = n
    ref = "gzip 4 + shuffle (before)"
    out = {}
    for label in SETTINGS:
        t = sorted(times[label])
        out[label] = {"cpu_best_s": t[0], "cpu_median_s": t[len(t) // 2], "bytes": size[label],
                      "cpu_vs_gzip4": t[len(t) // 2] / sorted(times[ref])[len(t) // 2],
                      "bytes_vs_gzip4": size[label] / size[ref]}
    return {"raw_bytes": raw, "repeat": REPEAT, "settings": out}


def main() -> None:
    with tempfile.TemporaryDirectory() as tmp:
        run, ros = writer_parts(Path(tmp) / "r.h5")
        comp = compression(ros, Path(tmp))
    res = {"config": "configs/two_link.yaml", "run": run, "compression of the run's rollouts": comp}
    out = ROOT / "benchmarks" / "results" / "writer_costs.json"
    out.write_text(json.dumps(res, indent=2) + "\n")
    for k, v in run["parts"].items():
        print(f"{k:32s} cpu {v['cpu_s'] * 1e3:7.1f} ms  wall {v['wall_s'] * 1e3:7.1f} ms  ({v['calls']} calls)")
    print(f"result file {run['result_bytes']} bytes")
    for k, v in comp["settings"].items():
        print(f"{k:34s} cpu {v['cpu_median_s'] * 1e3:6.1f} ms (x{v['cpu_vs_gzip4']:.2f})  {v['bytes']} bytes "
              f"(x{v['bytes_vs_gzip4']:.3f})")
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
