"""The command's own process runs OpenBLAS on one thread unless the user chose otherwise (ilcrun/cli/__init__.py):
the variable must be set before numpy loads its BLAS, so the check runs in a fresh interpreter and counts the
process's threads after numpy is imported through the CLI package (OpenBLAS starts its pool when it loads)."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]

_PROBE = """
import os
import ilcrun.cli  # noqa: F401 - sets the default before the numerical stack loads
import numpy  # noqa: F401
print(os.environ.get("OPENBLAS_NUM_THREADS"), len(os.listdir("/proc/self/task")))
"""


def _probe(value: str | None) -> tuple[str, int]:
    env = {k: v for k, v in os.environ.items() if k not in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS")}
    env["PYTHONPATH"] = str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", "")
    if value is not None:
        env["OPENBLAS_NUM_THREADS"] = value
    out = subprocess.run([sys.executable, "-c", _PROBE], env=env, capture_output=True, text=True, timeout=120,
                         check=True).stdout.split()
    return out[0], int(out[1])


@pytest.mark.process
@pytest.mark.skipif(not Path("/proc/self/task").is_dir() or (os.cpu_count() or 1) < 2,
                    reason="counts threads in /proc on a machine with more than one core")
def test_the_cli_runs_blas_on_one_thread_unless_the_user_set_it():
    var, threads = _probe(None)
    assert var == "1" and threads == 1
    var, threads = _probe("2")   # the user's choice is kept, and OpenBLAS then starts its second thread
    assert var == "2" and threads == 2
