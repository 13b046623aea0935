"""ilcrun rerun: the experiment in a result file runs again from the file alone and matches it bit for bit."""

from __future__ import annotations

import json
import shutil

import h5py
import numpy as np
import pytest
import yaml
from conftest import ROOT, short_raw
from typer.testing import CliRunner

from ilcrun.cli import app
from ilcrun.errors import IlcrunError
from ilcrun.experiment.replay import compare_files, rerun
from ilcrun.results.readers import read_result

runner = CliRunner()


def _run(tmp_path, name="exp", args=(), **changes):
    """A short run whose config and URDF live in a folder that is deleted afterwards."""
    src = tmp_path / f"src_{name}"
    src.mkdir()
    shutil.copy(ROOT / "robots" / "two_link.urdf", src / "arm.urdf")
    raw = short_raw(**changes)
    raw["robot"]["urdf"] = "arm.urdf"
    cfg = src / f"{name}.yaml"
    cfg.write_text(yaml.safe_dump(raw, sort_keys=False))
    out = tmp_path / f"{name}.h5"
    r = runner.invoke(app, ["run", str(cfg), "-q", "-o", str(out), *args])
    shutil.rmtree(src)  # the rerun must not need the config or the URDF on disk
    return r, out


@pytest.fixture(scope="module")
def plain_run(tmp_path_factory):
    """The run of ``_run`` without changes, made once for the tests that edit copies of it."""
    r, out = _run(tmp_path_factory.mktemp("plain"))
    assert r.exit_code == 0, r.output
    return out


@pytest.fixture
def exp_file(plain_run, tmp_path):
    """A copy of :func:`plain_run` in the test's own folder (``exp.h5``, where ``_run(tmp_path)`` writes it)."""
    out = tmp_path / "exp.h5"
    shutil.copyfile(plain_run, out)
    return out


def test_rerun_matches_bit_for_bit_from_the_file_alone(tmp_path):
    r, out = _run(tmp_path, args=["--set", "controller.epsilon=0.7"])
    assert r.exit_code == 0, r.output
    res = runner.invoke(app, ["rerun", str(out), "-q"])
    assert res.exit_code == 0, res.output
    new = tmp_path / "exp.rerun.h5"
    assert new.exists() and f"wrote {new} (status complete)" in res.output
    assert "identical: all" in res.output and "bit for bit" in res.output
    assert len(res.output.strip().splitlines()) == 2  # no group lines when nothing differs
    a, b = read_result(out), read_result(new)
    assert b["config"] == a["config"] and b["config_resolved"] == a["config_resolved"]
    assert b["config_resolved"]["controller"]["epsilon"] == 0.7 and b["config_resolved"]["robot"]["urdf"] == "arm.urdf"
    assert len(b["iterations"]) == 3 and b["attrs"]["name"] == a["attrs"]["name"]
    for ra, rb in zip(a["iterations"] + [a["evaluation"]], b["iterations"] + [b["evaluation"]]):
        for k in ("q", "u", "e", "D"):
            assert ra[k].tobytes() == rb[k].tobytes()
    with h5py.File(new) as f:
        assert f.attrs["rerun_of"] == str(out) and f["model"].attrs["urdf_source"] == "arm.urdf"
    # the library answer agrees, and counts every dataset (iterations, evaluation, model, law, stability, ...)
    cmp = compare_files(out, new)
    assert cmp.identical and cmp.datasets >= 4 * 11 + 16 and cmp.diffs == []  # 4 rollouts, /model, /law, ...
    # the rerun file is itself rerunnable, again identical; an existing output is refused without --force
    refused = runner.invoke(app, ["rerun", str(out), "-q"])
    assert refused.exit_code == 2 and "result file exists; use --force" in refused.output
    shutil.copy(out, tmp_path / "again.h5")
    again = runner.invoke(app, ["rerun", str(new), "-q", "-o", str(tmp_path / "again.h5"), "--force"])
    assert again.exit_code == 0, again.output
    assert compare_files(out, tmp_path / "again.h5").identical


def test_edited_copy_is_reported_and_exits_1(tmp_path, exp_file):
    out = exp_file
    copy = tmp_path / "copy.h5"
    shutil.copy(out, copy)
    with h5py.File(copy, "r+") as f:
        u = f["iterations/0001/u"]
        vals = u[()]
        vals[100, 0] = np.nextafter(vals[100, 0], np.inf)  # one ulp in one sample
        u[...] = vals
        f["evaluation"].attrs["rms"] = f["evaluation"].attrs["rms"] * 2
    res = runner.invoke(app, ["rerun", str(copy), "-q"])
    assert res.exit_code == 1, res.output
    lines = res.output.strip().splitlines()
    assert "/iterations/0001: u: 1 of 401 values differ (max |diff| " in res.output
    assert any(ln.startswith("/evaluation: @rms: ") for ln in lines)
    assert lines[-1].startswith("DIFFERENT: 2 of ") and "in 2 of " in lines[-1]
    assert not any(ln.startswith("/iterations/0000") or ln.startswith("/iterations/0002") for ln in lines)
    # the original was not touched and still matches its own rerun
    assert compare_files(out, tmp_path / "copy.rerun.h5").identical  # the edit is in the copy only
    with h5py.File(out) as f:
        assert f["iterations/0001/u"][100, 0] != vals[100, 0]


def test_diverged_and_failed_runs_rerun_identically(tmp_path):
    # diverges in trial 0: NaN after the divergence, status diverged
    r, out = _run(tmp_path, name="div", **{"controller.feedback.scale": 1.0, "dt": 0.001, "divergence.q_max": 1.4, "safety.enabled": False})
    assert r.exit_code == 0 and read_result(out)["attrs"]["status"] == "diverged"
    new, cmp = rerun(out)
    assert cmp.identical, cmp.lines()
    assert cmp.rerun_status == "diverged" and np.isnan(read_result(new)["iterations"][0]["q"][-1]).all()
    # relative degree lost in trial 0 (exit 1 for the run): incomplete, with the same message, both times
    r, out = _run(tmp_path, name="rd", args=["--set", "divergence.d_min=1000"])
    assert r.exit_code == 1
    out = next(tmp_path.glob(".rd.h5.*")) if not out.exists() else out
    new, cmp = rerun(out, tmp_path / "rd.rerun.h5")
    assert cmp.identical and cmp.rerun_status == "incomplete", cmp.lines()
    with h5py.File(new) as f:
        assert f.attrs["message"].startswith("RelativeDegreeError: iteration 0: relative degree lost")


def test_incomplete_original_compares_what_it_holds(tmp_path, monkeypatch):
    from ilcrun.loop.closed_loop import ClosedLoop

    real = ClosedLoop.trial
    calls = {"n": 0}

    def interrupt_third(self, *a, **k):
        calls["n"] += 1
        if calls["n"] == 3:
            raise KeyboardInterrupt
        return real(self, *a, **k)

    monkeypatch.setattr(ClosedLoop, "trial", interrupt_third)
    r, out = _run(tmp_path)
    assert r.exit_code == 130 and len(read_result(out)["iterations"]) == 2
    monkeypatch.setattr(ClosedLoop, "trial", real)
    res = runner.invoke(app, ["rerun", str(out), "-q"])
    assert res.exit_code == 0, res.output
    assert "only in the rerun (the original did not finish)" in res.output and "0002" in res.output
    assert "@status: incomplete, the rerun complete (the original did not finish)" in res.output
    assert "identical: all" in res.output and "the original is incomplete" in res.output


@pytest.mark.parametrize("make,pattern", [
    (lambda p: None, "file not found"),
    (lambda p: p.write_text("not hdf5"), "not an HDF5 file"),
    (lambda p: h5py.File(p, "w").close(), "not a file written by ilcrun run"),
    (lambda p: h5py.File(p, "w").attrs.__setitem__("kind", "sweep"), "a sweep file; rerun needs"),
])
def test_files_that_cannot_be_rerun_are_one_line_exit_2(tmp_path, make, pattern):
    p = tmp_path / "x.h5"
    make(p)
    res = runner.invoke(app, ["rerun", str(p), "-q"])
    assert res.exit_code == 2, res.output
    assert res.output.startswith(f"error: {p}: ") and pattern in res.output
    assert len(res.output.strip().splitlines()) == 1
    assert not (tmp_path / "x.rerun.h5").exists()
    with pytest.raises(IlcrunError):
        rerun(p)


def test_stored_config_is_validated_like_a_file(tmp_path):
    r, out = _run(tmp_path, iterations=1)
    with h5py.File(out, "r+") as f:
        d = json.loads(f["config_resolved"][()])
        d["controller"]["epsilon"] = 1.5
        del f["config_resolved"]
        f.create_dataset("config_resolved", data=json.dumps(d), dtype=h5py.string_dtype())
    res = runner.invoke(app, ["rerun", str(out), "-q"])
    assert res.exit_code == 2
    assert f"error: {out}:/config_resolved: controller.epsilon = 1.5: must be in the open interval" in res.output


def test_model_error_and_noise_rerun_identically(tmp_path):
    """A perturbed plant (seeded) and measurement noise (seeded) are rebuilt from /config_resolved alone."""
    r, out = _run(tmp_path, name="pn", iterations=2, args=["--set", "plant={random: 0.2, seed: 3}",
                                             "--set", "noise={std: [0.001, 0.01, 0.1], seed: 5}"])
    assert r.exit_code == 0, r.output
    with h5py.File(out) as f:
        assert "controller_model" in f and not f["model"].attrs["controller_model_is_plant"]
    new, cmp = rerun(out)
    assert cmp.identical, cmp.lines()
    names = []
    with h5py.File(out) as f:
        f.visititems(lambda n, o: names.append(n) if isinstance(o, h5py.Dataset) else None)
    assert cmp.datasets == len(names) and "controller_model/urdf" in names and "iterations/0001/u" in names


def test_compare_names_the_config_fields_that_differ(tmp_path):
    r, out = _run(tmp_path, iterations=1)
    other = tmp_path / "other.h5"
    shutil.copy(out, other)
    with h5py.File(other, "r+") as f:
        d = json.loads(f["config_resolved"][()])
        d["controller"]["epsilon"] = 0.8
        d["robot"]["stiffness"] = [0.5, 0.6]
        del f["config_resolved"]
        f.create_dataset("config_resolved", data=json.dumps(d), dtype=h5py.string_dtype())
        del f["model/K"]
    cmp = compare_files(out, other)
    assert not cmp.identical
    assert cmp.lines()[:2] == ["/: config_resolved: fields differ: controller.epsilon, robot.stiffness.1",
                               "/model: K: missing in the rerun"]


# ------------------------------------------------------------------------------ portable reproducibility (issue 25)

def _edited(src, dst, rel, environment=None):
    """A copy of ``src`` with the largest |u| of trial 1 (|u| >= 1) scaled by 1 + rel, and the root attribute
    environment changed by ``environment`` (keys -> values) when given."""
    shutil.copy(src, dst)
    with h5py.File(dst, "r+") as f:
        u = f["iterations/0001/u"]
        vals = u[()]
        k = np.unravel_index(np.argmax(np.abs(vals)), vals.shape)
        assert abs(vals[k]) >= 1.0  # the tolerance is relative to max(1, |a|, |b|): an absolute one below 1
        vals[k] *= 1.0 + rel
        u[...] = vals
        if environment is not None:
            env = json.loads(f.attrs["environment"])
            env.update(environment)
            f.attrs["environment"] = json.dumps(env, sort_keys=True)
    return dst


@pytest.mark.slow  # five reruns; the fast slice of the tolerance: the same-environment and environment tests
def test_another_environment_passes_within_rtol_and_fails_beyond_it(tmp_path, exp_file):
    out = exp_file
    with h5py.File(out) as f:
        here = json.loads(f.attrs["environment"])
    other = {"numpy": "1.26.4", "cpu": "Other CPU 9000"}
    near = _edited(out, tmp_path / "near.h5", 1e-13, other)
    res = runner.invoke(app, ["rerun", str(near), "-q"])
    assert res.exit_code == 0, res.output
    verdict = res.output.strip().splitlines()[-1]
    assert verdict.startswith(f"equal to rtol 1e-9 (environment differs: numpy 1.26.4 -> {here['numpy']}, CPU "
                              f"'Other CPU 9000' -> '{here['cpu']}'): all ")
    assert "1 of them within the tolerance, not bit for bit" in verdict and "identical" not in res.output
    # --rtol 0: bit for bit only, whatever the environment
    res = runner.invoke(app, ["rerun", str(near), "-q", "-o", str(tmp_path / "b.h5"), "--rtol", "0"])
    assert res.exit_code == 1, res.output
    assert "DIFFERENT: 1 of " in res.output and "--rtol 0 asks for bit for bit" in res.output
    # beyond the tolerance it is a difference, in another environment too
    far = _edited(out, tmp_path / "far.h5", 1e-6, other)
    res = runner.invoke(app, ["rerun", str(far), "-q"])
    assert res.exit_code == 1, res.output
    lines = res.output.strip().splitlines()
    assert lines[-1].startswith("DIFFERENT: 1 of ") and "beyond rtol 1e-9 (environment differs: numpy" in lines[-1]
    assert any(ln.startswith("/iterations/0001: u: 1 of ") for ln in lines)
    # a looser tolerance takes it
    res = runner.invoke(app, ["rerun", str(far), "-q", "-o", str(tmp_path / "c.h5"), "--rtol", "1e-5"])
    assert res.exit_code == 0 and "equal to rtol 1e-5 (environment differs" in res.output, res.output
    bad = runner.invoke(app, ["rerun", str(far), "-q", "-o", str(tmp_path / "d.h5"), "--rtol", "-1"])
    assert bad.exit_code == 2 and "--rtol = -1.0: must be a number with 0 <= rtol < 1" in bad.output, bad.output


def test_cpus_of_one_model_name_with_other_simd_extensions_are_other_environments():
    """Two machines whose CPU model name is the same (a virtual machine's 'AMD EPYC') but whose SIMD extensions
    differ (AVX-512 on one) run other numpy kernels: the environments differ, and the rerun says by what."""
    from ilcrun.experiment.replay import environment_change
    from ilcrun.results.run_writer import environment

    here = dict(environment())
    there = dict(here, cpu_features=here["cpu_features"] + " AVX512_SKX")
    assert environment_change(here, dict(here)) == ""
    assert "written before ilcrun recorded it" in environment_change(None, here)
    assert environment_change(there, here) == (f"environment differs: CPU features '{there['cpu_features']}' -> "
                                               f"'{here['cpu_features']}'")


def test_an_environment_attribute_that_is_not_json_is_named_as_such(tmp_path, exp_file):
    """A damaged or edited attribute environment is not 'written before ilcrun recorded it'."""
    import shutil

    from ilcrun.experiment.replay import environment_change, stored_environment

    bad = tmp_path / "bad_env.h5"
    shutil.copy(exp_file, bad)
    with h5py.File(bad, "r+") as f:
        f.attrs["environment"] = "{not json"
    change = environment_change(stored_environment(bad), stored_environment(exp_file))
    assert change == "environment of the original unknown: its attribute environment is not a JSON object (damaged?)"


def test_in_the_same_environment_any_difference_counts(tmp_path, exp_file):
    """Bitwise is promised where the file was written: 1e-13 relative is a difference, though within rtol."""
    out = exp_file
    near = _edited(out, tmp_path / "near.h5", 1e-13)
    res = runner.invoke(app, ["rerun", str(near), "-q"])
    assert res.exit_code == 1, res.output
    verdict = res.output.strip().splitlines()[-1]
    assert verdict.startswith("DIFFERENT: 1 of ") and "(same environment: bit for bit is promised)" in verdict
    assert "/iterations/0001: u: 1 of 401 values differ" in res.output


def test_the_environment_is_not_compared_and_versions_are_its_own_under_a_tolerance(tmp_path, exp_file):
    from ilcrun.experiment.replay import DEFAULT_RTOL, environment_change, judge

    out = exp_file
    res = runner.invoke(app, ["rerun", str(out), "-q"])
    new = tmp_path / "exp.rerun.h5"
    assert res.exit_code == 0 and "identical: all" in res.output, res.output
    # an unreadable or missing environment is unknown; a changed one is not a difference by itself
    copy = tmp_path / "copy.h5"
    shutil.copy(out, copy)
    with h5py.File(copy, "r+") as f:
        f.attrs["environment"] = "not json"
        f.attrs["pinocchio_version"] = "0.0.1"
    assert compare_files(copy, new, rtol=DEFAULT_RTOL).identical
    cmp = judge(copy, new)
    assert cmp.identical and not cmp.bitwise, cmp.lines()
    assert "/: @pinocchio_version: 0.0.1 -> " in cmp.lines()[0] and "(the environment)" in cmp.lines()[0]
    assert "(environment of the original unknown" in cmp.lines()[-1]
    assert not compare_files(copy, new).identical  # bit for bit, a different version is a difference (as before)
    assert environment_change({"numpy": "1", "os": "A"}, {"numpy": "2", "os": "A"}) == \
        "environment differs: numpy 1 -> 2"
    assert environment_change({"numpy": "1"}, {"numpy": "1"}) == ""


def test_the_comparison_counts_what_it_calls_different(tmp_path, exp_file):
    """NaN put into a stored q was "3002 of 4002 values differ (max |diff| 0)" (the max over the finite samples,
    which agree); a trial deleted from the original was "DIFFERENT: 0 of 123 datasets/attributes differ ... in 1 of
    11 groups". Each line now counts and names what differs."""
    orig = exp_file
    nan = tmp_path / "nan.h5"
    shutil.copy(orig, nan)
    with h5py.File(nan, "r+") as f:
        a = f["iterations/0001/q"][()]
        a[10:] = np.nan
        f["iterations/0001/q"][...] = a
    text = " ".join(compare_files(orig, nan).lines())
    k = int(np.isfinite(h5py.File(orig, "r")["iterations/0001/q"][()][10:]).sum())
    assert f"q: {k} of " in text and f"values differ, {k} finite in one file and not in the other" in text, text
    assert "max |diff| 0" not in text
    fewer = tmp_path / "fewer.h5"
    shutil.copy(orig, fewer)
    with h5py.File(fewer, "r+") as f:
        last = sorted(f["iterations"])[-1]
        del f["iterations"][last]
    verdict = compare_files(fewer, orig).lines()[-1]
    assert verdict.startswith("DIFFERENT: ") and not verdict.startswith("DIFFERENT: 0 of"), verdict


def test_a_damaged_stored_urdf_is_named_as_the_files_member(tmp_path, exp_file):
    """rerun, codegen, continue and certify of a file whose /model/urdf is not XML named the temporary copy
    (robot.urdf = '/tmp/ilcrun-rerun-.../two_link.urdf'); they name the file's member /model/urdf."""
    with h5py.File(exp_file, "r+") as f:
        del f["model/urdf"]
        f["model/urdf"] = "<robot><<<"
    for args in (["rerun", str(exp_file), "-o", str(tmp_path / "r.h5")], ["certify", str(exp_file)],
                 ["continue", str(exp_file), "-n", "1", "-o", str(tmp_path / "c.h5")],
                 ["codegen", str(exp_file), "-o", str(tmp_path / "cg")]):
        r = runner.invoke(app, args)
        text = " ".join(r.output.split())
        assert r.exit_code == 2 and f"{exp_file}:/model/urdf" in text and "does not parse as a URDF" in text, (args, text)
        assert "ilcrun-" not in text, text
