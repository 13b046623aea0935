"""Fixed costs that a user pays before any work: ``ilcrun --help`` and a one-line bad-input error must not import
the numerical stack (numpy, scipy, Pinocchio, CasADi, h5py, matplotlib, Dask). An import-graph check in a fresh
interpreter, not a timed test: the timings are measured by ``benchmarks/bench_fixed_costs.py``."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
HEAVY = ("numpy", "scipy", "pinocchio", "casadi", "h5py", "matplotlib", "dask")

# runs the CLI in this interpreter, then prints the exit code and which heavy top-level packages were imported
_PROBE = """
import json, runpy, sys
sys.argv = ["ilcrun"] + sys.argv[1:]
code = 0
try:
    runpy.run_module("ilcrun", run_name="__main__")
except SystemExit as exc:
    code = exc.code
heavy = %r
print("PROBE " + json.dumps({"code": code, "imported": sorted(m for m in heavy if m in sys.modules)}))
""" % (HEAVY,)


def _probe(args: list[str], cwd: Path) -> dict:
    env = dict(os.environ, PYTHONPATH=str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    proc = subprocess.run([sys.executable, "-c", _PROBE, *args], cwd=cwd, env=env, capture_output=True, text=True,
                          timeout=120)
    line = next(ln for ln in proc.stdout.splitlines() if ln.startswith("PROBE "))
    out = json.loads(line[len("PROBE "):])
    out["stderr"] = proc.stderr
    return out


@pytest.mark.process
@pytest.mark.parametrize("args, code, message", [
    (["--help"], 0, ""),
    (["run", "--help"], 0, ""),
    (["run", "bad.yaml"], 2, "bad.yaml: robot.actuated: required field is missing"),
    (["certify", "bad.yaml"], 2, "robot.actuated"),
    (["tune", "bad.yaml"], 2, "robot.actuated"),
    (["info", "bad.yaml"], 2, "robot.actuated"),
    (["learn", "bad.yaml", "t.csv", "-o", "n.csv"], 2, "robot.actuated"),
    (["run", "missing.yaml"], 2, "missing.yaml: file not found"),
    (["run", "two_link.yaml", "--set", "dt=-1"], 2, "dt"),
    (["sweep", "bad.yaml"], 2, "base"),
    (["continue", "missing.h5", "-n", "2"], 2, "missing.h5: file not found"),
    (["rerun", "missing.h5"], 2, "missing.h5: file not found"),
    (["report", "missing.h5"], 2, "missing.h5: file not found"),
    (["export", "missing.h5", "--trial", "0", "-o", "x.csv"], 2, "missing.h5: file not found"),
])
def test_help_and_bad_input_do_not_import_the_numerical_stack(tmp_path, args, code, message):
    (tmp_path / "bad.yaml").write_text("robot:\n  urdf: two_link.urdf\nhorizon: 1.0\n")
    (tmp_path / "two_link.yaml").write_text((ROOT / "configs" / "two_link.yaml").read_text())
    got = _probe(args, tmp_path)
    assert got["code"] == code, got["stderr"]
    if message:
        assert message in got["stderr"]
        assert len(got["stderr"].strip().splitlines()) == 1, got["stderr"]  # one line, no traceback
    assert got["imported"] == [], f"ilcrun {' '.join(args)} imported {got['imported']}"


@pytest.mark.process
def test_the_probe_sees_the_numerical_stack_when_a_command_needs_it(tmp_path):
    """The check above can fail: a command past validation (info of a good config builds the model) imports it."""
    (tmp_path / "two_link.yaml").write_text((ROOT / "configs" / "two_link.yaml").read_text())
    got = _probe(["info", "two_link.yaml", "--json"], tmp_path)
    assert got["code"] == 0, got["stderr"]
    assert "numpy" in got["imported"] and "pinocchio" in got["imported"]
