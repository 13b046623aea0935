"""Issue 22's acceptance, measured: every config of configs/beyond/ through the user's path, ``ilcrun tune CONFIG``
(default budget), then ``ilcrun certify`` and ``ilcrun run`` of the tuned file.

Per config: tune's exit code, wall time and last line (the chosen law, or the verdict naming the binding
constraint); the tuned header's chosen law, certificate and stiffness distance; certify's verdict, spectral radius,
closed-loop stability and ||K - K_fb|| (--json); the run's status, RMS per trial, the largest |q| per joint, |q'| and
|u| over every trial, and whether every trial stayed inside the safety envelope (status not ``unsafe``).

Run from the repository root: ``python benchmarks/beyond_acceptance.py [NAME ...]`` writes
benchmarks/results/beyond_acceptance.json (NAME: config stems to measure, default all; the others keep their
entries) and the Markdown table benchmarks/results/beyond_acceptance.md (``--table``: only the table, from the
stored JSON). Several minutes per config on 2 shared cores.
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

import h5py
import numpy as np

ROOT = Path(__file__).resolve().parent.parent
CONFIGS = ROOT / "configs" / "beyond"
OUT = ROOT / "benchmarks" / "results" / "beyond_acceptance.json"
TOLERANCE = 2e-3  # rad: the acceptance's target after 10 trials


def ilcrun(*args: str) -> tuple[int, str, str, float]:
    env = dict(os.environ, PYTHONPATH=str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    t0 = time.perf_counter()
    p = subprocess.run([sys.executable, "-m", "ilcrun", *args], capture_output=True, text=True, env=env, cwd=ROOT)
    return p.returncode, p.stdout, p.stderr, time.perf_counter() - t0


def header(text: str, key: str) -> str | None:
    for ln in text.splitlines():
        s = ln.lstrip("# ").strip()
        if s.startswith(key):
            return s[len(key):].strip()
    return None


def measure(cfg: Path, tmp: Path) -> dict:
    tuned = tmp / f"{cfg.stem}.tuned.yaml"
    code, out, err, wall = ilcrun("tune", str(cfg), "-o", str(tuned), "-q", "--force")
    lines = [ln for ln in (out + err).strip().splitlines() if ln.strip()]
    rec: dict = {"config": str(cfg.relative_to(ROOT)), "tune_exit": code, "tune_wall_s": round(wall, 1),
                 "tune_last_line": lines[-1] if lines else ""}
    if code != 0:
        rec["verdict"] = next((ln for ln in lines if ln.startswith("error:")), rec["tune_last_line"])
        return rec
    text = tuned.read_text()
    keys = ("chosen", "certificate", "stiffness distance ||K - K_fb||", "RMS per trial [rad]")
    rec["tuned_header"] = {k: header(text, k + ":") for k in keys}
    code, out, err, wall = ilcrun("certify", str(tuned), "--json")
    try:
        c = json.loads(out)
    except json.JSONDecodeError:
        c = {"error": (err or out).strip().splitlines()[-1:]}
    rec["certify"] = {"exit": code, "wall_s": round(wall, 1), "verdict": c.get("verdict"),
                      "spectral_radius": c.get("spectral_radius"), "stable_closed": c.get("stable_closed"),
                      "stiffness_distance": c.get("stiffness_distance"), "error": c.get("error")}
    h5 = tmp / f"{cfg.stem}.h5"
    code, out, err, wall = ilcrun("run", str(tuned), "-o", str(h5), "-q", "--force")
    rec["run"] = {"exit": code, "wall_s": round(wall, 1)}
    if h5.exists():
        with h5py.File(h5, "r") as f:
            status = str(f.attrs.get("status", ""))
            rms = [float(x) for x in f["summary/rms"][()]] if "summary/rms" in f else []
            qmax, dqmax, umax = None, None, None
            if "iterations" in f:
                qs = [np.nanmax(np.abs(g["q"][()]), axis=0) for g in f["iterations"].values()]
                dqs = [np.nanmax(np.abs(g["dq"][()]), axis=0) for g in f["iterations"].values()]
                us = [np.nanmax(np.abs(g["u"][()])) for g in f["iterations"].values()]
                qmax = np.max(qs, axis=0).round(4).tolist()
                dqmax = np.max(dqs, axis=0).round(3).tolist()
                umax = round(float(np.max(us)), 4)
        rec["run"].update(status=status, rms=rms, final_rms=rms[-1] if rms else None,
                          reaches_tolerance=bool(rms and rms[-1] <= TOLERANCE), max_abs_q=qmax, max_abs_dq=dqmax,
                          max_abs_u=umax, inside_envelope=status != "unsafe")
    return rec


TABLE = ROOT / "benchmarks" / "results" / "beyond_acceptance.md"


def table(data: dict) -> str:
    """The results as a Markdown table (docs/how-to/beyond-the-paper.md includes it)."""
    rows = ["| config | `ilcrun tune` | chosen law | certify | RMS trial 0 -> last [rad; m for a position] | "
            "max abs q [rad] | "
            "max abs u [N m] | in envelope |", "|---|---|---|---|---|---|---|---|"]
    for name, r in sorted(data["results"].items()):
        if r["tune_exit"] != 0:
            v = r.get("verdict", "").removeprefix("error: ").replace("|", "\\|")
            rows.append(f"| `{name}` | exit {r['tune_exit']} after {r['tune_wall_s']:g} s: {v} | - | - | - | - | - "
                        "| - |")
            continue
        c, run = r.get("certify", {}), r.get("run", {})
        rms = run.get("rms") or []
        chosen = (r.get("tuned_header", {}).get("chosen") or "").replace("|", "\\|")
        rho = c.get("spectral_radius")
        rho_s = "n/a" if rho is None else (f"1 - {1 - rho:.1e}" if 0.9999 < rho < 1 else f"{rho:.4g}")
        dist = c.get("stiffness_distance") or float("nan")
        cert = f"{c.get('verdict')} (rho {rho_s}), \\|\\|K - K_fb\\|\\| = {dist:.3g}"
        rms_s = f"{rms[0]:.3g} -> {rms[-1]:.3g} ({len(rms)} trials)" if rms else run.get("status", "")
        rows.append(f"| `{name}` | exit 0 in {r['tune_wall_s']:g} s | {chosen} | {cert} | {rms_s} | "
                    f"{run.get('max_abs_q')} | {run.get('max_abs_u')} | {run.get('inside_envelope')} |")
    head = (f"Measured by `{data['command']}` on {data['machine']['cpu_count']} cores "
            f"(Python {data['machine']['python']}); tolerance {data['tolerance_rad']:g} rad.\n\n")
    return head + "\n".join(rows) + "\n"


def main(names: list[str]) -> None:
    if names == ["--table"]:  # only the Markdown table, from the stored results
        TABLE.write_text(table(json.loads(OUT.read_text())))
        print(f"wrote {TABLE}")
        return
    cfgs = sorted(CONFIGS.glob("*.yaml"))
    if names:
        cfgs = [c for c in cfgs if c.stem in names]
    old = json.loads(OUT.read_text()) if OUT.exists() else {}
    results = dict(old.get("results", {}))
    with tempfile.TemporaryDirectory() as d:
        for cfg in cfgs:
            print(f"{cfg.stem} ...", flush=True)
            results[cfg.stem] = measure(cfg, Path(d))
            print(json.dumps(results[cfg.stem], indent=1)[:1500], flush=True)
    OUT.write_text(json.dumps({
        "command": "python benchmarks/beyond_acceptance.py",
        "tolerance_rad": TOLERANCE,
        "machine": {"python": platform.python_version(), "cpu_count": os.cpu_count(), "platform": platform.platform()},
        "results": results}, indent=1) + "\n")
    TABLE.write_text(table(json.loads(OUT.read_text())))
    print(f"wrote {OUT} and {TABLE}")


if __name__ == "__main__":
    main(sys.argv[1:])
