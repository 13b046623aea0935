"""ilcrun.results: readers of every schema, the self-describing layout (schema 3), one ranking, continue, and the
evaluation rollout's feedforward."""

from __future__ import annotations

import re
import shutil
import subprocess
import sys
import warnings
from pathlib import Path

import h5py
import numpy as np
import pytest
import yaml
from conftest import ROOT, short_raw
from typer.testing import CliRunner

from ilcrun.cli import app
from ilcrun.config import LoadedConfig, validate_raw
from ilcrun.experiment.experiment import Experiment
from ilcrun.experiment.replay import compare_files, rerun
from ilcrun.results import RunFile, SweepFile, best_points, rank_points, sweep_table, trial_dataset
from ilcrun.results import names as N

DATA = ROOT / "tests" / "data"
runner = CliRunner()


def _cli(*args: str):
    return runner.invoke(app, list(args))


@pytest.fixture(scope="module")
def new_files(tmp_path_factory) -> dict[str, Path]:
    """A run file (noise, Q-filter, evaluation with a kick) and a sweep file over kappa x feedback scale, written by
    today's code from the configs of the schema-2 fixtures."""
    d = tmp_path_factory.mktemp("schema3")
    for name in ("schema2_run.yaml", "schema2_base.yaml", "schema2_sweep.yaml"):
        shutil.copy(DATA / name, d / name)
    r = _cli("run", str(d / "schema2_run.yaml"), "-o", str(d / "run.h5"), "-q")
    assert r.exit_code == 0, r.output
    doc = yaml.safe_load((d / "schema2_sweep.yaml").read_text())
    doc["store"] = "last"  # the points keep their last trial and evaluation: rollouts in a sweep file too
    (d / "schema2_sweep.yaml").write_text(yaml.safe_dump(doc, sort_keys=False))
    r = _cli("sweep", str(d / "schema2_sweep.yaml"), "-o", str(d / "sweep.h5"), "-q")
    assert r.exit_code == 0, r.output
    return {"dir": d, "run": d / "run.h5", "sweep": d / "sweep.h5"}


# ------------------------------------------------------------------------------------------- readers, old files

def test_readers_read_the_schema2_fixtures():
    with RunFile(DATA / "schema2_run.h5") as run:
        assert run.schema_version == 2 and run.status == "complete" and run.name == "schema2_run"
        assert run.n_trials == 2 and run.joint_names == ["shoulder", "elbow"] and run.actuated == ["shoulder"]
        assert run.t.shape == (31,) and run.y_d.shape == (31, 1, 3)
        tr = run.trial(1)
        assert tr.q.shape == (31, 2) and tr.noise.shape == (31, 1, 3) and tr.D_plant is None
        assert np.isclose(tr.rms, run.summary_rms[1]) and run.evaluation.j is None
        assert run.stability["stiffness_distance"] > 0 and "verdict" in str(run.diagnostics)
        assert "evaluation_feedforward" not in run.config_resolved
    with SweepFile(DATA / "schema2_sweep.h5") as sw:
        assert sw.schema_version == 2 and sw.axes == ["controller.kappa", "controller.feedback.scale"]
        assert list(sw.table["status"]) == ["complete"] * 4  # fixed-length bytes in the file, str here
        np.testing.assert_array_equal(sw.kappa, [0.01, 0.01, 5.0, 5.0])  # per point (no column in schema 2)


def test_one_ranking_with_each_points_kappa():
    """The point (kappa 5, Gamma_fb -0.5) is feasible with its own kappa and best; with the base config's kappa (2)
    it would be over kappa. The console's table and the report's best point agree."""
    from ilcrun.report import load_sweep

    with SweepFile(DATA / "schema2_sweep.h5") as sw:
        table, kappa = sw.table, sw.kappa
        order = sw.ranking()
    best = int(order[0])
    assert (table["controller.kappa"][best], table["controller.feedback.scale"][best]) == (5.0, -0.5)
    assert list(best_points(table, kappa)) == [2, 3]
    assert int(rank_points(table, 2.0)[0]) != best  # the base kappa alone ranks another point first
    assert load_sweep(DATA / "schema2_sweep.h5").best() == best


def test_rerun_of_a_schema2_file_replays_it_identically(tmp_path):
    """No evaluation_feedforward in its config: replayed with the old w_{J-1}, /config_resolved as stored. The
    fixture was written on another machine and records no environment: ``ilcrun rerun`` accepts it within its
    tolerance (or bit for bit, on a build that happens to match), never by requiring bits."""
    new = tmp_path / "rr.h5"
    r = _cli("rerun", str(DATA / "schema2_run.h5"), "-o", str(new), "-q")
    assert r.exit_code == 0, r.output
    verdict = r.output.strip().splitlines()[-1]
    assert verdict.startswith(("identical: all 89 ", "equal to rtol 1e-9 (environment of the original unknown")), \
        verdict
    bitwise = compare_files(DATA / "schema2_run.h5", new)
    # the fixture was written on another machine: bit-for-bit identity holds only on one CPU and library build, so
    # the replay is compared to a relative 1e-9 (measured differences: ulps, up to 3e-14 in eigenvalues)
    cmp = compare_files(DATA / "schema2_run.h5", new, rtol=1e-9)
    assert cmp.identical, cmp.lines()
    assert bitwise.datasets == cmp.datasets
    assert "added by schema 3" in " ".join(cmp.lines()) and cmp.datasets == 89
    with RunFile(new) as run:
        assert run.schema_version == N.READABLE_SCHEMAS[-1] and "evaluation_feedforward" not in run.config_resolved


def test_readers_refuse_other_files_in_one_line(tmp_path):
    from ilcrun.results.readers import ResultFileError

    (tmp_path / "x.h5").write_bytes(b"not hdf5")
    with pytest.raises(ResultFileError, match=r"x.h5: not an HDF5 file"):
        RunFile(tmp_path / "x.h5")
    with pytest.raises(ResultFileError, match=r"a sweep file, not a run file"):
        RunFile(DATA / "schema2_sweep.h5")
    with pytest.raises(ResultFileError, match=r"a run file, not a sweep file"):
        SweepFile(DATA / "schema2_run.h5")
    shutil.copy(DATA / "schema2_run.h5", tmp_path / "v9.h5")
    with h5py.File(tmp_path / "v9.h5", "a") as f:
        f.attrs["schema_version"] = 9
    with pytest.raises(ResultFileError, match=r"v9.h5: schema_version = 9; this ilcrun reads versions 1, 2, 3"):
        RunFile(tmp_path / "v9.h5")


# ------------------------------------------------------------------------------------------- schema 3

def test_run_and_sweep_files_record_their_environment(new_files):
    """What bitwise identity depends on, as JSON in the root attribute environment (issue 25)."""
    import json

    from ilcrun import __version__

    for key in ("run", "sweep"):
        with h5py.File(new_files[key]) as f:
            env = json.loads(f.attrs[N.ATTR_ENVIRONMENT])
            assert tuple(sorted(env)) == tuple(sorted(N.ENVIRONMENT_KEYS)), key
            assert env["numpy"] == np.__version__ and env["ilcrun"] == __version__
            assert env["pinocchio"] == f.attrs["pinocchio_version"]
            assert all(isinstance(v, str) for v in env.values()) and env["cpu"] and env["python"] and env["os"]
            simd = np.show_config(mode="dicts")["SIMD Extensions"]  # as numpy reports what it uses on this CPU
            assert env["cpu_features"].split() == list(simd["baseline"]) + list(simd["found"]), env["cpu_features"]

@pytest.mark.process
def test_the_environment_names_package_versions_without_importing_them():
    """scipy and casadi are recorded by version without being imported for it (a run that did not need them does
    not pay their import), and the version is the one the imported package reports."""
    code = ("import sys, json; from ilcrun.results.run_writer import environment; e = environment(); "
            "before = sorted(m for m in ('scipy', 'casadi') if m in sys.modules); import scipy, casadi; "
            "print(json.dumps([before, e['scipy'], scipy.__version__, e['casadi'], casadi.__version__]))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT, check=True)
    before, env_scipy, scipy_v, env_casadi, casadi_v = __import__("json").loads(out.stdout)
    assert before == [] and env_scipy == scipy_v and env_casadi == casadi_v


def test_every_dataset_has_units_description_and_named_axes(new_files):
    for key in ("run", "sweep"):
        bad: list[str] = []

        def visit(name, obj, bad=bad):
            if not isinstance(obj, h5py.Dataset):
                return
            if "units" not in obj.attrs or not str(obj.attrs.get("description", "")).strip():
                bad.append(f"{name}: no units/description")
            elif obj.attrs["description"] == "(not described)":
                bad.append(f"{name}: not in the layout table")
            for axis in range(obj.ndim):
                if not obj.is_scale and len(obj.dims[axis]) == 0:
                    bad.append(f"{name}: axis {axis} unnamed")

        with h5py.File(new_files[key]) as f:
            assert f.attrs["schema_version"] == 3
            f.visititems(visit)
        assert not bad, (key, bad)
    with h5py.File(new_files["run"]) as f:
        q = f["iterations/0001/q"]
        assert [q.dims[i].label for i in range(2)] == ["time", "joint"]
        assert f["iterations/0000/y"].attrs["units"] == "rad/s^i" and f["model/link_mass"].attrs["units"] == "kg"
        assert [s.decode() if isinstance(s, bytes) else s for s in f["joint"][()]] == ["shoulder", "elbow"]
        # t stored once: every trial's t is the same dataset as /reference/t
        addr = h5py.h5o.get_info(f["reference/t"].id).addr
        for g in ("iterations/0000", "iterations/0001", "evaluation"):
            assert h5py.h5o.get_info(f[g]["t"].id).addr == addr
    with h5py.File(new_files["sweep"]) as f:
        assert h5py.check_string_dtype(f["table"].dtype.fields["status"][0]).encoding == "utf-8"
        assert "kappa" in f["table"].dtype.names


def test_xarray_opens_the_files_with_named_dimensions(new_files):
    xr = pytest.importorskip("xarray")
    for key in ("run", "sweep"):
        with warnings.catch_warnings():
            warnings.simplefilter("error")  # h5netcdf warns when it has to invent phony dimensions
            tree = xr.open_datatree(new_files[key], engine="h5netcdf")
        text = repr(tree)
        assert "phony_dim" not in text
        tree.close()
    with xr.open_datatree(new_files["run"], engine="h5netcdf") as tree:
        ds = tree["iterations/0001"].to_dataset()
        assert ds["q"].dims == ("time", "joint") and list(ds["joint"].values) == ["shoulder", "elbow"]
        assert ds["y"].dims == ("time", "output", "derivative") and list(ds["derivative"].values) == [0, 1, 2]
        np.testing.assert_array_equal(ds["time"].values, ds["t"].values)


def test_trial_dataset_and_sweep_table_read_old_and_new_files(new_files):
    pytest.importorskip("xarray")
    for path in (DATA / "schema2_run.h5", new_files["run"]):
        ds = trial_dataset(path, 1)
        assert ds["q"].dims == ("time", "joint") and ds["u"].attrs["units"] == "N m"
        assert ds.attrs["trial"] == 1 and np.isclose(ds.attrs["rms"], ds.attrs["rms"])
        ev = trial_dataset(path, "evaluation")
        assert ev.attrs["trial"] == "evaluation" and ev["y"].sel(derivative=0).shape == (31, 1)
        with RunFile(path) as run:
            np.testing.assert_array_equal(ds["q"].values, run.trial(1).q)
    for path in (DATA / "schema2_sweep.h5", new_files["sweep"]):
        df = sweep_table(path)
        assert list(df["status"]) == ["complete"] * 4 and isinstance(df["status"].iloc[0], str)
        assert list(df["kappa"]) == [0.01, 0.01, 5.0, 5.0] and df.index.name == "point"


def _readme_recipes() -> list[str]:
    """The Python blocks of the section "Quick recipes" of docs/how-to/read-results.md (moved there from the README)."""
    text = (ROOT / "docs" / "how-to" / "read-results.md").read_text()
    m = re.search(r"^## Quick recipes\n(.*?)(?=^## )", text, flags=re.S | re.M)
    assert m, "docs/how-to/read-results.md has no section 'Quick recipes'"
    blocks = re.findall(r"```python\n(.*?)```", m.group(1), flags=re.S)
    assert len(blocks) >= 3
    return blocks


@pytest.mark.process
def test_readme_reading_results_recipes_run(new_files, tmp_path):
    """Every Python block of the docs' "Quick recipes" for reading results runs, in order, on a run and a sweep file."""
    pytest.importorskip("xarray")
    (tmp_path / "results").mkdir()
    shutil.copy(new_files["run"], tmp_path / "results" / "two_link.h5")
    shutil.copy(new_files["sweep"], tmp_path / "results" / "two_link_gains.h5")
    script = "\n".join(_readme_recipes())
    (tmp_path / "recipes.py").write_text(script)
    r = subprocess.run([sys.executable, "recipes.py"], cwd=tmp_path, capture_output=True, text=True, timeout=120,
                       env={**__import__("os").environ, "PYTHONPATH": str(ROOT)})
    assert r.returncode == 0, r.stderr[-2000:]


# ------------------------------------------------------------------------------------------- evaluation rollout

@pytest.mark.parametrize("mode", ["last_update", "last_trial"])
def test_evaluation_rollout_applies_the_chosen_feedforward(mode):
    raw = short_raw(iterations=2, horizon=1.0, dt=0.01, evaluation_feedforward=mode)
    raw["reference"]["tf"] = 0.5
    raw["disturbances"][0]["t"] = 0.8
    exp = Experiment(LoadedConfig(validate_raw(raw, "t"), None, "", raw))
    res = exp.run()
    last = res.iterations[-1]
    want = exp.next_feedforward(last, 1) if mode == "last_update" else last.u_ff
    np.testing.assert_array_equal(res.evaluation.u_ff, want)
    assert not np.array_equal(exp.next_feedforward(last, 1), last.u_ff)


# ------------------------------------------------------------------------------------------- continue

def test_continue_equals_a_longer_run_bit_for_bit(new_files):
    """Noise (seeded per trial) and a Q-filter; the evaluation (with its kick) redone with the new w_J."""
    d = new_files["dir"]
    r = _cli("continue", str(new_files["run"]), "--iterations", "2", "-q")
    assert r.exit_code == 0, r.output
    cont = d / "run.continued.h5"
    assert "trials 0 .. 3 (2 from" in " ".join(r.output.split())
    r = _cli("run", str(d / "schema2_run.yaml"), "--set", "iterations=4", "-o", str(d / "direct4.h5"), "-q")
    assert r.exit_code == 0, r.output
    cmp = compare_files(cont, d / "direct4.h5")
    assert cmp.identical and cmp.datasets > 100, cmp.lines()
    with RunFile(cont) as run, RunFile(new_files["run"]) as orig:
        assert run.attrs["continued_from"] == str(new_files["run"]) and run.n_trials == 4
        assert run.attrs[N.ATTR_ENVIRONMENT] == orig.attrs[N.ATTR_ENVIRONMENT]  # written by the continue writer too
        for j in range(2):  # the original's trials carried over unchanged
            np.testing.assert_array_equal(run.trial(j).u, orig.trial(j).u)
        assert run.evaluation.rms != orig.evaluation.rms
    # a continued file reruns identically (its config says 4 iterations)
    _, cmp = rerun(cont, d / "cont.rerun.h5")
    assert cmp.bitwise, cmp.lines()


def test_continue_of_a_schema2_file_keeps_its_evaluation_rule(tmp_path):
    """A file without evaluation_feedforward continues with the old rule and equals its own longer rerun."""
    new, _, _, exp, J = __import__("ilcrun.experiment.extend", fromlist=["continue_run"]).continue_run(
        DATA / "schema2_run.h5", 1, tmp_path / "c.h5")
    assert J == 2 and exp.cfg.evaluation_feedforward == "last_trial"
    with RunFile(new) as run:
        np.testing.assert_array_equal(run.evaluation.u_ff, run.trial(2).u_ff)


def test_continue_bad_input_is_one_line_exit_2(new_files, tmp_path):
    run = new_files["run"]
    shutil.copy(run, tmp_path / "div.h5")
    with h5py.File(tmp_path / "div.h5", "a") as f:
        f.attrs["status"] = "diverged"
        f.attrs["message"] = "diverged in iteration 1 at t = 0.200 s (q_max)"
    (tmp_path / "broken.h5").write_bytes(run.read_bytes()[:5000])
    cases = [
        ([str(DATA / "schema2_sweep.h5"), "-n", "2"], "a sweep file, not a run file"),
        ([str(run), "-n", "0"], "--iterations = 0: must be a whole number >= 1"),
        ([str(tmp_path / "div.h5"), "-n", "2"], "status = diverged"),
        ([str(tmp_path / "broken.h5"), "-n", "2"], "broken.h5: not an HDF5 file"),
        ([str(tmp_path / "none.h5"), "-n", "2"], "none.h5: file not found"),
        ([str(run), "-n", "1", "-o", str(run)], "is the run being continued; use --force"),
    ]
    for args, msg in cases:
        r = _cli("continue", *args)
        lines = [x for x in r.output.splitlines() if x.strip()]
        assert r.exit_code == 2 and len(lines) == 1 and msg in lines[0], (args, r.output)
    before = run.read_bytes()
    r = _cli("continue", str(run), "-n", "1", "-o", str(tmp_path / "c1.h5"), "-q")
    assert r.exit_code == 0 and run.read_bytes() == before  # the original is never touched
    r = _cli("continue", str(run), "-n", "1", "-o", str(tmp_path / "c1.h5"), "-q")
    assert r.exit_code == 2 and "result file exists" in r.output
    shutil.copy(run, tmp_path / "own.h5")
    r = _cli("continue", str(tmp_path / "own.h5"), "-n", "1", "-o", str(tmp_path / "own.h5"), "--force", "-q")
    assert r.exit_code == 0, r.output
    with RunFile(tmp_path / "own.h5") as f:
        assert f.n_trials == 3


_SHORT = ["--set", "horizon=1", "--set", "dt=0.005", "--set", "reference.tf=0.6", "--set", "disturbances=[]"]


def test_continue_of_a_damaged_file_is_one_line_and_a_failed_new_trial_exits_1(tmp_path):
    """A trial member missing: one line naming it, exit 2, nothing written. A new trial that fails (here it leaves the
    safety envelope before it loses the relative degree) is a result (exit 1), not bad input."""
    cfg = str(ROOT / "configs" / "two_link.yaml")
    good = tmp_path / "a.h5"
    r = _cli("run", cfg, *_SHORT, "--set", "iterations=2", "-o", str(good), "-q")
    assert r.exit_code == 0, r.output
    bad = tmp_path / "d.h5"
    shutil.copyfile(good, bad)
    with h5py.File(bad, "a") as f:
        del f["iterations/0001/e"]
    r = _cli("continue", str(bad), "--iterations", "1", "-o", str(tmp_path / "dc.h5"))
    line = r.output.strip()
    assert r.exit_code == 2 and "\n" not in line and "/iterations/0001/e: missing" in line, r.output
    assert not (tmp_path / "dc.h5").exists()
    steep = tmp_path / "g.h5"
    r = _cli("run", cfg, *_SHORT, "--set", "iterations=3", "--set", "controller.feedforward.scale=8",
             "--set", "evaluation=false", "-o", str(steep), "-q")
    assert r.exit_code == 0, r.output
    r = _cli("continue", str(steep), "--iterations", "2", "-o", str(tmp_path / "g5.h5"))
    assert r.exit_code == 1 and "error: trial 3 left the safety envelope: joint" in r.output, r.output
    with h5py.File(tmp_path / "g5.h5", "r") as f:
        assert f.attrs["status"] == "unsafe" and len(f["iterations"]) == 4   # the 3 stored and the stopped one


def test_compare_files_tolerance_admits_ulps_and_refuses_real_differences(tmp_path):
    import shutil

    import h5py

    a = tmp_path / "a.h5"
    shutil.copy(DATA / "schema2_run.h5", a)
    for rel, expect_tol in ((1e-13, True), (1e-6, False)):
        b = tmp_path / f"b{rel}.h5"
        shutil.copy(a, b)
        with h5py.File(b, "r+") as f:
            ds = f["/iterations/0000/y"]
            v = ds[()]
            ds[...] = v * (1 + rel) + rel
        assert not compare_files(a, b).identical
        assert compare_files(a, b, rtol=1e-9).identical is expect_tol
    assert compare_files(a, a).identical


@pytest.mark.slow  # 450 short trials (8 s)
def test_a_run_of_450_trials_is_assembled_and_described(tmp_path):
    """Every dataset of every trial is attached to the /time dimension scale, whose list of attached datasets is one
    attribute: in HDF5's earliest file format an attribute is at most 64 KB, and past ~420 trials the finished run
    failed to be assembled (H5DSattach_scale) and was never placed. The result files use the 1.8 format
    (names.LIBVER), which stores a larger attribute densely: 450 trials are written, complete and described."""
    from conftest import short_raw

    from ilcrun.cli import app

    raw = short_raw(horizon=0.3, dt=0.01, iterations=450, disturbances=[], evaluation=False,
                    **{"reference.tf": 0.2, "reference.yf": [0.05], "controller.feedforward.enabled": False})
    cfg = tmp_path / "many.yaml"
    cfg.write_text(__import__("yaml").safe_dump(raw, sort_keys=False))
    out = tmp_path / "many.h5"
    r = CliRunner().invoke(app, ["run", str(cfg), "-q", "-o", str(out)])
    assert r.exit_code == 0, r.output
    with h5py.File(out) as f:
        assert f.attrs["status"] == "complete" and len(f["iterations"]) == 450
        assert f["iterations/0449/q"].dims[0].label == "time"
        assert f["iterations/0449/q"].dims[0][0] == f["time"]
    assert not list(tmp_path.glob(".many.h5.*"))
