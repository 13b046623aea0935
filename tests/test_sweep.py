"""ilcrun sweep: sweep files, validation before any work, the result file, equality with single runs, resume."""

from __future__ import annotations

import hashlib
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import h5py
import numpy as np
import pytest
import yaml
from conftest import ROOT, short_raw
from typer.testing import CliRunner

from ilcrun.cli import app
from ilcrun.config import load_config
from ilcrun.errors import ConfigError, OutputExistsError
from ilcrun.experiment.experiment import Experiment
from ilcrun.experiment.trials import run_trials
from ilcrun.results import names as N
from ilcrun.results.readers import read_rollout
from ilcrun.results.sweep_readers import read_table
from ilcrun.sweep import SweepWriter, load_sweep_spec, run_sweep
from ilcrun.sweep.executors import LocalExecutor

runner = CliRunner()
KEYS = ("t", "q", "dq", "ddq", "u", "u_ff", "u_fb", "y", "e", "e_fb", "D")
COMPARED = ("status", "final_rms", "iterations_done", "iterations_to_tol", "stable", "stiffness_distance")


@pytest.fixture
def base(tmp_path) -> Path:
    raw = short_raw(**{"controller.feedforward.upsilon": [0, 0, 1]})
    p = tmp_path / "base.yaml"
    p.write_text(yaml.safe_dump(raw, sort_keys=False))
    return p


def write_sweep(tmp_path, axes, name="sw", **extra) -> Path:
    doc = {"base": "base.yaml", "axes": axes, **extra}
    p = tmp_path / f"{name}.yaml"
    p.write_text(yaml.safe_dump(doc, sort_keys=False))
    return p


def run_lib(path, out, workers=1, **kw):
    sw = load_sweep_spec(path)
    with SweepWriter(out, sw, **kw) as w:
        return run_sweep(sw, w, LocalExecutor(workers))


def same_table(a, b):
    assert a.dtype == b.dtype and len(a) == len(b)
    for name in a.dtype.names:
        if name == "wall_s":
            continue
        if a.dtype[name].kind == "f":
            np.testing.assert_allclose(a[name], b[name], rtol=1e-8, atol=0, err_msg=name)  # batch composition: rounding only (FD linearisations amplify it)  # NaN == NaN here
        else:
            assert list(a[name]) == list(b[name]), name


# ------------------------------------------------------------------ the sweep file


def test_grid_zip_and_ranges(base, tmp_path):
    sw = load_sweep_spec(write_sweep(tmp_path, {"controller.feedback.scale": {"start": -0.8, "stop": -0.2, "num": 3},
                                           "controller.epsilon": {"start": 0.1, "stop": 0.9, "num": 2, "scale": "log"}}))
    assert len(sw.points) == 6
    np.testing.assert_allclose(sw.axes["controller.feedback.scale"], [-0.8, -0.5, -0.2])
    np.testing.assert_allclose(sw.axes["controller.epsilon"], [0.1, 0.9])
    assert [p.params["controller.epsilon"] for p in sw.points[:2]] == sw.axes["controller.epsilon"]  # last axis fastest
    z = load_sweep_spec(write_sweep(tmp_path, {"controller.epsilon": [0.3, 0.6], "controller.feedback.loop": ["model", "previous_step"]},
                               name="z", mode="zip"))
    assert [p.params for p in z.points] == [{"controller.epsilon": 0.3, "controller.feedback.loop": "model"},
                                            {"controller.epsilon": 0.6, "controller.feedback.loop": "previous_step"}]
    assert z.spec.store == "summary" and z.spec.tol == 0.002


@pytest.mark.parametrize("axes, extra, expected", [
    ({"controller.epsilon": [0.5, 1.5]}, {}, "axes.controller.epsilon = 1.5: must be in the open interval (0, 1)"),
    ({"controller.gain": [0.5]}, {}, "axes.controller.gain = 0.5: 'controller.gain' is not a config field"),
    ({"controller.feedback.scal": [0.5]}, {}, "did you mean 'scale'?"),
    ({"controller.feedback.upsilon.7": [1]}, {}, "index 7 out of range"),
    ({"controller.feedback.scale": [-1.0]}, {}, "axes.controller.feedback.scale = -1.0: controller.feedback.scale = -1: I + scale"),
    ({"robot.stiffness": [[1, 2, 3]]}, {}, "axes.robot.stiffness = [1, 2, 3]: robot.stiffness has 3 values"),
    ({"controller.epsilon": 0.5}, {}, "axes.controller.epsilon = 0.5: must be a list of values or a range"),
    ({"controller.epsilon": {"start": 0.1, "stop": 0.5}}, {}, "axes.controller.epsilon.num: required field"),
    ({"controller.epsilon": {"start": 0.1, "stop": 0.5, "num": 2, "step": 1}}, {}, "axes.controller.epsilon.step: unknown key"),
    ({"controller.epsilon": {"start": -0.1, "stop": 0.5, "num": 2, "scale": "log"}}, {}, "scale: log needs"),
    ({"controller.epsilon": [0.3, 0.5], "dt": [0.005]}, {"mode": "zip"}, "mode zip needs axes of equal length"),
    ({"controller.epsilon": [0.3]}, {"stor": "all"}, "stor: unknown key; did you mean 'store'?"),
    ({"dt": [0.005, 0.3]}, {}, "axes.dt = 0.3: dt = 0.3 does not divide horizon = 2"),
    ({"controller.gain_rule": ["kappa"], "controller.feedback.scale": [-0.5]}, {}, "has no effect"),
])
def test_every_point_is_validated_before_any_work(base, tmp_path, axes, extra, expected):
    p = write_sweep(tmp_path, axes, **extra)
    out = tmp_path / "out.h5"
    res = runner.invoke(app, ["sweep", str(p), "-o", str(out)])
    assert res.exit_code == 2, res.output
    line = res.output.strip()
    assert len(line.splitlines()) == 1, line
    assert line.startswith(f"error: {p}: "), line
    assert expected in " ".join(line.split()), line
    assert not out.exists() and not list(tmp_path.glob(".out.h5.*"))


def test_combination_errors_name_the_point(base, tmp_path):
    # each value is fine on the base (horizon 2 s, tf 1 s); together horizon 0.5 < tf 1.5 is not
    p = write_sweep(tmp_path, {"horizon": [2.0, 0.5], "reference.tf": [1.0, 1.5]})
    with pytest.raises(ConfigError) as err:
        load_sweep_spec(p)
    assert "axes.horizon = 0.5" in str(err.value) and "longer than horizon" in str(err.value)
    p = write_sweep(tmp_path, {"horizon": [2.0, 1.8], "reference.tf": [1.0, 1.9]}, name="combo")
    with pytest.raises(ConfigError) as err:
        load_sweep_spec(p)
    assert "point 3 (horizon=1.8, reference.tf=1.9)" in str(err.value)


# ------------------------------------------------------------------ results


def test_sweep_points_equal_their_single_runs(base, tmp_path):
    scales = [-0.5, 0.0, 1.0]  # 1.0: Gamma_fb = 1, positive position feedback here -> diverges in trial 0
    p = write_sweep(tmp_path, {"controller.feedback.scale": scales, "controller.feedback.enabled": [True, False]},
                    store="all", tol=0.5)
    out = run_lib(p, tmp_path / "r.h5")
    table, attrs = read_table(out)
    assert json.loads(attrs["axes"]) == ["controller.feedback.scale", "controller.feedback.enabled"]
    assert list(table.dtype.names) == ["controller.feedback.scale", "controller.feedback.enabled", "status", "final_rms",
                                       "iterations_done", "iterations_to_tol", "stable", "stiffness_distance", "wall_s",
                                       "kappa"]
    assert attrs["kappa"] == 2.0
    assert [r.decode() for r in table["status"]] == ["complete", "complete", "complete", "complete", "unsafe", "complete"]
    with h5py.File(out) as f:
        assert f.attrs["kind"] == "sweep" and f.attrs["status"] == "complete" and f.attrs["name"] == "sw"
        assert f["config"][()].decode() == base.read_text() and f["sweep"][()].decode() == p.read_text()
        for i, row in enumerate(table):
            g = f["points"][f"{i:04d}"]
            sc, en = float(row["controller.feedback.scale"]), bool(row["controller.feedback.enabled"])
            assert g.attrs["controller.feedback.scale"] == sc and g.attrs["controller.feedback.enabled"] == en
            single = run_trials([Experiment(load_config(base, [f"controller.feedback.scale={sc}",
                                                               f"controller.feedback.enabled={str(en).lower()}"]))],
                                catch=True)[0]  # catch: the runaway point stopped by the safety envelope (unsafe)
            its = sorted(g["iterations"].keys()) if "iterations" in g else []
            assert len(its) == len(single.iterations) == row["iterations_done"]
            rms = g["summary/rms"][()]
            np.testing.assert_allclose(rms, single.rms, rtol=1e-9)
            for name, ro in zip(its, single.iterations):
                got = read_rollout(g["iterations"][name])
                for k in KEYS:
                    ref = getattr(ro, k)
                    fin = np.isfinite(ref)
                    assert np.array_equal(np.isfinite(got[k]), fin), k
                    # runaway: the last sample before the bound amplifies rounding (see test_batch); earlier ones 1e-9
                    upto = int(np.isfinite(ro.q[:, 0]).sum()) - 1 if ro.diverged else None
                    a, b = got[k][:upto], ref[:upto]
                    ok = np.isfinite(b)
                    assert np.abs(a[ok] - b[ok]).max(initial=0) <= 1e-9 * max(1.0, np.abs(b[ok]).max(initial=0)), k
            assert ("evaluation" in g) == (single.evaluation is not None)
            if single.status == "complete":
                assert row["final_rms"] == pytest.approx(single.rms[-1], rel=1e-9)
                below = np.flatnonzero(single.rms <= 0.5)
                assert row["iterations_to_tol"] == (below[0] if len(below) else -1)
                np.testing.assert_allclose(read_rollout(g["evaluation"])["u"], single.evaluation.u, rtol=1e-9, atol=1e-9)
            else:
                assert np.isnan(row["final_rms"]) and row["iterations_to_tol"] == -1
                assert g.attrs["message"] == single.message
    assert (table["iterations_to_tol"] >= 0).any()  # tol 0.5 is reached by some points


def test_store_modes_and_existing_files(base, tmp_path):
    p = write_sweep(tmp_path, {"controller.feedback.scale": [-0.5, -0.3]}, store="last")
    out = run_lib(p, tmp_path / "r.h5")
    with h5py.File(out) as f:
        g = f["points/0000"]
        assert list(g["iterations"].keys()) == ["0002"] and "evaluation" in g and "summary" in g
        assert g["summary"].attrs["iterations_done"] == 3
    with pytest.raises(OutputExistsError):
        run_lib(p, out)
    p2 = write_sweep(tmp_path, {"controller.feedback.scale": [-0.5, -0.3]}, store="summary", name="s2")
    out = run_lib(p2, out, force=True)
    with h5py.File(out) as f:
        # store summary: no rollouts (the point's coordinate datasets of schema 3 aside)
        assert sorted(set(f["points/0001"].keys()) - set(N.DIMS)) == ["config_resolved", "summary"]


@pytest.mark.process
def test_local_process_pool_gives_the_same_table(base, tmp_path):
    p = write_sweep(tmp_path, {"controller.feedback.scale": [-0.6, -0.4, 1.0], "controller.epsilon": [0.5, 0.9]})
    r1 = runner.invoke(app, ["sweep", str(p), "-o", str(tmp_path / "one.h5"), "--workers", "1"])
    assert r1.exit_code == 0, r1.output
    assert "best points by final RMS" in r1.output
    assert "…" not in r1.output and "columns: Gamma_fb = controller.feedback.scale, eps = controller.epsilon" in r1.output
    r2 = runner.invoke(app, ["sweep", str(p), "-o", str(tmp_path / "two.h5"), "--workers", "2", "--chunk", "2", "-q"])
    assert r2.exit_code == 0, r2.output
    same_table(read_table(tmp_path / "one.h5")[0], read_table(tmp_path / "two.h5")[0])
    r3 = runner.invoke(app, ["sweep", str(p), "-o", str(tmp_path / "one.h5")])
    assert r3.exit_code == 2 and "exists" in r3.output


# ------------------------------------------------------------------ resume


def _done_points(folder: Path) -> int:
    """Finished points of a running sweep: the durable point pieces of its run folder."""
    return len(list(folder.glob("point_*.h5")))


@pytest.mark.faults
def test_resume_after_kill_9_equals_an_uninterrupted_sweep(base, tmp_path):
    raw = yaml.safe_load(base.read_text())
    raw["iterations"] = 6
    base.write_text(yaml.safe_dump(raw, sort_keys=False))
    p = write_sweep(tmp_path, {"controller.feedback.scale": [-0.7, -0.6, -0.5, -0.4, -0.3, -0.2, 1.0, -0.1]})
    out = tmp_path / "res" / "sw.h5"
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    proc = subprocess.Popen([sys.executable, "-m", "ilcrun", "sweep", str(p), "-o", str(out), "--workers", "1", "--chunk", "1", "-q"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, env=env)
    folder = out.parent / f".sw.h5.{proc.pid}.run"
    try:
        deadline = time.time() + 60
        while time.time() < deadline and _done_points(folder) < 3 and proc.poll() is None:
            time.sleep(0.01)
        os.kill(proc.pid, signal.SIGKILL)
    finally:
        proc.wait()
    assert proc.returncode == -signal.SIGKILL, "the sweep ended before it was killed"
    assert not out.exists() and folder.exists()
    partial = _done_points(folder)
    assert 3 <= partial < 8
    res = runner.invoke(app, ["sweep", str(p), "-o", str(out), "--resume"])
    assert res.exit_code == 0, res.output
    assert f"{partial} of 8 points already done" in " ".join(res.output.split())
    assert not folder.exists() and not list(out.parent.glob(".sw.h5.*"))  # merged into the completed file
    ref = run_lib(p, tmp_path / "ref.h5")
    same_table(read_table(out)[0], read_table(ref)[0])
    with h5py.File(out) as f:
        assert f.attrs["status"] == "complete" and "resumed_utc" in f.attrs
        assert sorted(f["points"].keys()) == [f"{i:04d}" for i in range(8)]


def test_resume_matches_points_by_value_not_position(base, tmp_path):
    out = tmp_path / "r.h5"
    run_lib(write_sweep(tmp_path, {"controller.feedback.scale": [-0.5, -0.3]}), out)
    with h5py.File(out) as f:
        kept = f["points/0001/summary/rms"][()]
    p = write_sweep(tmp_path, {"controller.feedback.scale": [-0.7, -0.5, -0.6, -0.3]})
    sw = load_sweep_spec(p)
    seen = []
    with SweepWriter(out, sw, resume=True) as w:
        assert len(w.done) == 2
        run_sweep(sw, w, LocalExecutor(1), on_point=lambda r: seen.append(r["params"]["controller.feedback.scale"]))
    assert sorted(seen) == [-0.7, -0.6]  # only the new values were simulated
    ref = run_lib(p, tmp_path / "ref.h5")
    same_table(read_table(out)[0], read_table(ref)[0])
    with h5py.File(out) as f:
        np.testing.assert_array_equal(f["points/0003/summary/rms"][()], kept)  # -0.3 moved from id 1 to id 3
        assert f["points/0003"].attrs["controller.feedback.scale"] == -0.3
    # a changed base config is refused
    raw = yaml.safe_load(base.read_text())
    raw["iterations"] = 2
    base.write_text(yaml.safe_dump(raw, sort_keys=False))
    res = runner.invoke(app, ["sweep", str(p), "-o", str(out), "--resume"])
    assert res.exit_code == 2 and "base config" in res.output and "changed" in res.output


def test_a_resumed_sweep_builds_only_the_points_it_has_left(base, tmp_path, monkeypatch):
    """--resume validates every point but constructs the experiments (URDF, kappa rule, quasi-static guess: most of
    the validation's cost) only of the points not finished in the file, so a resume pays for what it has left."""
    from ilcrun.sweep.resume import finished_keys

    out = tmp_path / "r.h5"
    run_lib(write_sweep(tmp_path, {"controller.feedback.scale": [-0.5, -0.3]}), out)
    p = write_sweep(tmp_path, {"controller.feedback.scale": [-0.7, -0.5, -0.6, -0.3]})
    plain = load_sweep_spec(p, build=False)
    done = finished_keys(plain, out)
    assert done == {pt.key for pt in plain.points if pt.params["controller.feedback.scale"] in (-0.5, -0.3)}
    built = []
    real_init = Experiment.__init__

    def counting(self, loaded, *a, **k):
        built.append(loaded.config.controller.feedback.scale)
        real_init(self, loaded, *a, **k)

    monkeypatch.setattr(Experiment, "__init__", counting)
    sw = load_sweep_spec(p, skip_build=done)
    assert sorted(built) == [-0.7, -0.6]
    assert [bool(pt.batch_key) for pt in sw.points] == [True, False, True, False]
    monkeypatch.setattr(Experiment, "__init__", real_init)
    res = runner.invoke(app, ["sweep", str(p), "-o", str(out), "--resume"])
    assert res.exit_code == 0, res.output
    assert "2 of 4 points already done" in " ".join(res.output.split())
    ref = run_lib(p, tmp_path / "ref.h5")
    same_table(read_table(out)[0], read_table(ref)[0])


def test_shipped_gain_sweep_is_valid():
    sw = load_sweep_spec(ROOT / "configs" / "sweeps" / "two_link_gains.yaml")
    assert len(sw.points) == 30 and sw.base.path == (ROOT / "configs" / "two_link.yaml").resolve()
    assert sw.axes["controller.gain_rule"] == ["paper"] and sw.axes["controller.feedforward.upsilon"] == [[0, 0, 1]]
    np.testing.assert_allclose(sw.axes["controller.feedback.scale"], np.linspace(-0.9, 0.0, 10))
    cfg = json.loads(sw.points[0].config_resolved)
    assert cfg["horizon"] == 10.0 and cfg["dt"] == 0.001 and cfg["controller"]["gain_rule"] == "paper"


def test_sweep_console_lists_the_points_left_out_with_the_reason(base, tmp_path):
    """Points left out of the best-points list are named with the reason (over kappa, unstable, failed)."""
    from ilcrun.cli.sweep import left_out_reason

    p = write_sweep(tmp_path, {"controller.feedback.scale": [-0.5, 1.0]})
    r = runner.invoke(app, ["sweep", str(p), "-o", str(tmp_path / "lo.h5"), "--workers", "1"])
    assert r.exit_code in (0, 1), r.output
    table = read_table(tmp_path / "lo.h5")[0]
    bad = [i for i in range(len(table)) if left_out_reason(table[i], 2.0, True)]
    assert bad, table
    assert "left out of the best points (" in r.output
    assert "Gamma_fb = 1: " in r.output
    row = dict(zip(table.dtype.names, table[0]))
    assert left_out_reason({**row, "status": "diverged"}, 2.0, True) == "failed (diverged)"
    assert left_out_reason({**row, "status": "complete", "final_rms": 0.1, "stable": False,
                            "stiffness_distance": 3.0}, 2.0, True) == "unstable, over kappa (3 > 2)"
    assert left_out_reason({**row, "status": "complete", "final_rms": 0.1, "stable": True,
                            "stiffness_distance": 1.0}, 2.0, True) is None


def test_resume_refuses_a_changed_urdf_file_in_the_file_and_in_a_dead_sweeps_folder(base, tmp_path):
    """The URDF the points read is recorded by its sha256 (root attribute urdf_sha256 and the run folder's
    meta.json): after an edit of the arm (a link's mass), --resume refuses in one line, from a finished file and from
    the folder an interrupted sweep left, instead of keeping points of the old arm (or continuing their trials on the
    new one); with the original bytes back it resumes."""
    arm = tmp_path / "arm.urdf"
    original = (ROOT / "robots" / "two_link.urdf").read_bytes()
    arm.write_bytes(original)
    raw = yaml.safe_load(base.read_text())
    raw["robot"]["urdf"] = "arm.urdf"
    base.write_text(yaml.safe_dump(raw, sort_keys=False))
    p = write_sweep(tmp_path, {"controller.feedback.scale": [-0.5]})
    out = tmp_path / "sw.h5"
    run_lib(p, out)
    with h5py.File(out) as f:
        stored = f.attrs["urdf_sha256"]
    assert stored == hashlib.sha256(f"{arm.resolve()} {hashlib.sha256(original).hexdigest()}\n".encode()).hexdigest()
    heavier = original.replace(b'<mass value="', b'<mass value="1', 1)
    assert heavier != original
    arm.write_bytes(heavier)
    p = write_sweep(tmp_path, {"controller.feedback.scale": [-0.5, -0.3]})
    r = runner.invoke(app, ["sweep", str(p), "-q", "-o", str(out), "--resume", "--workers", "1"])
    msg = " ".join(r.output.split())
    assert r.exit_code == 2 and len(r.output.strip().splitlines()) == 1, r.output
    assert f"the URDF file the points read (robot.urdf: {arm.resolve()}) has changed since this file was written" \
        in msg, msg
    # a dead sweep's folder: interrupted after its first point, the arm edited, then --resume
    arm.write_bytes(original)
    out2 = tmp_path / "sw2.h5"
    sw = load_sweep_spec(p)

    def stop(*_a, **_k):
        raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        with SweepWriter(out2, sw) as w:
            run_sweep(sw, w, LocalExecutor(1), chunk_size=1, on_point=stop)
    folders = list(tmp_path.glob(".sw2.h5.*.run"))
    assert len(folders) == 1 and json.loads((folders[0] / "meta.json").read_text())["urdf_sha256"] == stored
    arm.write_bytes(heavier)
    r = runner.invoke(app, ["sweep", str(p), "-q", "-o", str(out2), "--resume", "--workers", "1"])
    assert r.exit_code == 2 and "the URDF file the points read" in " ".join(r.output.split()), r.output
    arm.write_bytes(original)
    for target in (out, out2):
        r = runner.invoke(app, ["sweep", str(p), "-q", "-o", str(target), "--resume", "--workers", "1"])
        assert r.exit_code == 0, r.output
        with h5py.File(target) as f:
            assert f.attrs["status"] == "complete" and len(f["points"]) == 2


def test_after_an_interrupt_the_pool_managers_cancelled_future_error_is_not_printed(monkeypatch):
    """The second corpus pass: two SIGINTs to a two-worker sweep printed, in 2 of 7 tries, the pool manager thread's
    'InvalidStateError: CANCELLED: <Future ...>' traceback before the one line. After an interrupt that exception
    of a thread is not printed; any other thread exception still is."""
    import concurrent.futures as cf
    import threading

    from ilcrun.sweep import executors

    seen: list = []
    monkeypatch.setattr(threading, "excepthook", lambda args: seen.append(args.exc_type))  # what prints them
    executors._quiet_pool_manager()
    executors._quiet_pool_manager()  # once is enough; a second call does not stack hooks

    def fail(exc):
        def body():
            raise exc
        t = threading.Thread(target=body)
        t.start()
        t.join()

    fail(cf.InvalidStateError("CANCELLED: <Future at 0x0 state=cancelled>"))
    assert seen == []
    fail(ValueError("a real failure"))
    assert seen == [ValueError]
