"""ilcrun sweep --scheduler: a real `dask scheduler` and `dask worker` on 127.0.0.1, same table as the local run."""

from __future__ import annotations

import os
import socket
import subprocess
import sys

import numpy as np
import pytest
import yaml
from conftest import ROOT, short_raw
from typer.testing import CliRunner

from ilcrun.cli import app
from ilcrun.results.sweep_readers import read_table
from ilcrun.sweep import load_sweep_spec, make_chunks, run_chunk

distributed = pytest.importorskip("distributed")
runner = CliRunner()


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _stop(proc: subprocess.Popen) -> None:
    if proc.poll() is None:
        proc.terminate()
        try:
            proc.wait(10)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()


@pytest.fixture
def cluster(tmp_path):
    port = _free_port()
    addr = f"tcp://127.0.0.1:{port}"
    env = dict(os.environ, PYTHONPATH=str(ROOT), OMP_NUM_THREADS="1")
    logs = [open(tmp_path / "scheduler.log", "w"), open(tmp_path / "worker.log", "w")]
    procs = []
    try:
        procs.append(subprocess.Popen([sys.executable, "-m", "dask", "scheduler", "--host", "127.0.0.1", "--port", str(port),
                                       "--no-dashboard"], stdout=logs[0], stderr=subprocess.STDOUT, env=env, cwd=tmp_path))
        procs.append(subprocess.Popen([sys.executable, "-m", "dask", "worker", addr, "--host", "127.0.0.1", "--nworkers", "2",
                                       "--nthreads", "1", "--no-dashboard", "--memory-limit", "0"],
                                      stdout=logs[1], stderr=subprocess.STDOUT, env=env, cwd=tmp_path))
        client = distributed.Client(addr, timeout=60)
        try:
            client.wait_for_workers(2, timeout=60)
        finally:
            client.close()
        yield addr
    finally:
        for p in reversed(procs):
            _stop(p)
        for f in logs:
            f.close()


def test_dask_cluster_gives_the_local_table(cluster, tmp_path):
    raw = short_raw(**{"controller.feedforward.upsilon": [0, 0, 1]})
    (tmp_path / "base.yaml").write_text(yaml.safe_dump(raw, sort_keys=False))
    sw = tmp_path / "sw.yaml"
    sw.write_text(yaml.safe_dump({"base": "base.yaml", "axes": {"controller.feedback.scale": [-0.7, -0.4, 1.0],
                                                                 "controller.epsilon": [0.5, 0.9]}}))
    r_loc = runner.invoke(app, ["sweep", str(sw), "-o", str(tmp_path / "local.h5"), "--workers", "1", "-q"])
    assert r_loc.exit_code == 0, r_loc.output
    r_dask = runner.invoke(app, ["sweep", str(sw), "-o", str(tmp_path / "dask.h5"), "--scheduler", cluster, "--chunk", "2"])
    assert r_dask.exit_code == 0, r_dask.output
    assert cluster in r_dask.output
    a, _ = read_table(tmp_path / "local.h5")
    b, _ = read_table(tmp_path / "dask.h5")
    assert a.dtype == b.dtype and len(a) == 6
    for name in a.dtype.names:
        if name != "wall_s":
            if a[name].dtype.kind in "fc":  # batch composition: rounding only (FD linearisations amplify it)
                np.testing.assert_allclose(a[name], b[name], rtol=1e-8, atol=0, err_msg=name)
            else:
                np.testing.assert_array_equal(a[name], b[name], err_msg=name)
    assert b"unsafe" in list(b["status"])  # the literal point (Gamma_fb = 1): a runaway the safety envelope stops


def test_unreachable_scheduler_is_one_line_and_exit_2(tmp_path):
    raw = short_raw()
    (tmp_path / "base.yaml").write_text(yaml.safe_dump(raw, sort_keys=False))
    sw = tmp_path / "sw.yaml"
    sw.write_text(yaml.safe_dump({"base": "base.yaml", "axes": {"controller.epsilon": [0.5]}}))
    from ilcrun.sweep import executors

    orig = executors.DaskExecutor.__init__.__defaults__
    executors.DaskExecutor.__init__.__defaults__ = (2.0,)  # short connect timeout for the test
    try:
        res = runner.invoke(app, ["sweep", str(sw), "-o", str(tmp_path / "x.h5"), "--scheduler", f"tcp://127.0.0.1:{_free_port()}"])
    finally:
        executors.DaskExecutor.__init__.__defaults__ = orig
    assert res.exit_code == 2 and "cannot connect to the Dask scheduler" in res.output
    assert not (tmp_path / "x.h5").exists()


def test_chunks_carry_the_urdf_for_workers_that_do_not_see_it(tmp_path):
    """A worker where the config's URDF path does not exist writes the shipped text to a temp file and uses it."""
    urdf = tmp_path / "arm.urdf"
    urdf.write_text((ROOT / "robots" / "two_link.urdf").read_text())
    raw = short_raw()
    raw["robot"]["urdf"] = "arm.urdf"  # relative to the base config's folder
    (tmp_path / "base.yaml").write_text(yaml.safe_dump(raw, sort_keys=False))
    (tmp_path / "sw.yaml").write_text(yaml.safe_dump({"base": "base.yaml", "axes": {"controller.epsilon": [0.5]}}))
    sw = load_sweep_spec(tmp_path / "sw.yaml")
    (chunk,) = make_chunks(sw, sw.points, 8)
    ref = run_chunk(chunk)
    urdf.unlink()  # now "on another machine"
    got = run_chunk(chunk)
    np.testing.assert_array_equal(got[0]["rms"], ref[0]["rms"])
    assert "ilcrun-urdf-" in got[0]["config_resolved"]
