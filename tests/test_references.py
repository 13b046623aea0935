"""References: periodic (point to point, sines) and from a file (CSV, NPZ), their validation, output_path."""

from __future__ import annotations

import hashlib

import h5py
import numpy as np
import pytest
import yaml
from conftest import ROOT, short_raw
from typer.testing import CliRunner

from ilcrun.cli import app
from ilcrun.config import load_config
from ilcrun.errors import ConfigError
from ilcrun.experiment.build import build
from ilcrun.experiment.experiment import Experiment
from ilcrun.reference.base import find_jump, periodic_point_to_point, periodic_sines, resample
from ilcrun.reference.min_jerk import min_jerk

runner = CliRunner()


def _write(tmp_path, raw, name="exp.yaml"):
    p = tmp_path / name
    p.write_text(yaml.safe_dump(raw, sort_keys=False))
    return p


def _recipe_raw(**changes) -> dict:
    """configs/two_link.yaml (the shipped law: kappa rule, previous-step loop, Q-filter, quasi-static u0) on a short
    horizon with a 5 ms step, 4 trials, no evaluation rollout."""
    raw = yaml.safe_load((ROOT / "configs" / "two_link.yaml").read_text())
    raw["robot"]["urdf"] = str(ROOT / "robots" / "two_link.urdf")
    raw.update(horizon=2.0, dt=0.005, iterations=4, evaluation=False, disturbances=[])
    raw["reference"]["tf"] = 1.0
    raw.update(changes)
    return raw


def _periodic_raw(**ref):
    raw = short_raw()
    raw.pop("horizon")
    raw["reference"] = {"kind": "periodic", "y0": [0], "yf": [0.6], "period": 1.0, "repetitions": 2, **ref}
    raw["disturbances"] = []
    return raw


# ------------------------------------------------------------------------------------------------ periodic

def test_point_to_point_is_min_jerk_out_and_back():
    P, hold = 2.0, 0.25
    t = np.linspace(0, 3 * P, 6001)
    y = periodic_point_to_point(t, [0.1], [0.9], P, hold, order=3)
    m = P / 2 - hold
    tau = np.mod(t, P)
    out = min_jerk(tau, [0.1], [0.9], m, order=3)
    back = min_jerk(tau - P / 2, [0.9], [0.1], m, order=3)
    ref = np.where((tau >= P / 2)[:, None, None], back, out)
    assert np.max(np.abs(y - ref)) < 1e-12
    # periodic: y(t + P) = y(t); rests at both ends; ends at rest at y0
    k = 2000  # samples per period
    assert np.max(np.abs(y[:-k] - y[k:])) < 1e-9
    assert np.allclose(y[-1, 0, :3], [0.1, 0, 0], atol=1e-12)  # (the jerk jumps at a move start)
    i = np.searchsorted(t, m + 0.1)
    assert np.allclose(y[i, 0, :3], [0.9, 0, 0], atol=1e-12)


def test_point_to_point_is_c2_with_consistent_derivatives():
    P = 1.0
    t = np.arange(0, 2 * P + 1e-12, 1e-4)
    y = periodic_point_to_point(t, [0.0, -0.2], [0.5, 0.3], P, 0.1, order=2)
    for i in range(2):  # each derivative is the numerical derivative of the one below (no jump anywhere)
        num = np.gradient(y[:, :, i], t, axis=0)
        assert np.max(np.abs(num[1:-1] - y[1:-1, :, i + 1])) < 2e-3 * np.max(np.abs(y[:, :, i + 1]))
    for i in range(3):
        assert np.max(np.abs(np.diff(y[:, :, i], axis=0))) < 0.02 * (np.ptp(y[:, :, i]) + 1e-12)


def test_sines_match_analytic_derivatives():
    P = 1.5
    a = np.array([[0.3, 0.1]])
    ph = np.array([[0.2, -1.0]])
    t = np.linspace(0, 3 * P, 901)
    y = periodic_sines(t, [0.4], a, ph, P, order=3)
    w1, w2 = 2 * np.pi / P, 4 * np.pi / P
    exact = [0.4 + 0.3 * np.sin(w1 * t + 0.2) + 0.1 * np.sin(w2 * t - 1.0),
             0.3 * w1 * np.cos(w1 * t + 0.2) + 0.1 * w2 * np.cos(w2 * t - 1.0),
             -0.3 * w1**2 * np.sin(w1 * t + 0.2) - 0.1 * w2**2 * np.sin(w2 * t - 1.0),
             -0.3 * w1**3 * np.cos(w1 * t + 0.2) - 0.1 * w2**3 * np.cos(w2 * t - 1.0)]
    for i in range(4):
        assert np.max(np.abs(y[:, 0, i] - exact[i])) < 1e-10 * max(1.0, np.max(np.abs(exact[i])))


def test_periodic_horizon_derived_or_checked(tmp_path):
    lc = load_config(_write(tmp_path, _periodic_raw(repetitions=3)))
    assert lc.config.horizon == 3.0 and lc.config.reference.kind == "periodic"
    raw = _periodic_raw()
    raw["horizon"] = 2.0
    assert load_config(_write(tmp_path, raw)).config.horizon == 2.0
    raw["horizon"] = 2.5
    with pytest.raises(ConfigError, match=r"horizon = 2.5 must equal reference.repetitions x reference.period = 2 x 1 = 2 s"):
        load_config(_write(tmp_path, raw))


def test_min_jerk_reference_unchanged(tmp_path):
    """kind: min_jerk (the default, also when kind is left out) gives the same bytes as the min_jerk function."""
    raw = short_raw()
    raw["reference"].pop("kind")
    exp = Experiment(load_config(_write(tmp_path, raw)))
    ref = min_jerk(np.arange(401) * 0.005, [0.0], [np.pi / 2], 1.0, order=2)
    assert exp.y_d.tobytes() == ref.tobytes()
    assert exp.reference.kind == "min_jerk" and exp.reference.ends_at_rest


# ------------------------------------------------------------------------------------------------ file

def _csv(path, t, cols: dict):
    names = ["t"] + list(cols)
    rows = np.column_stack([t] + list(cols.values()))
    path.write_text("# a comment line\n" + ",".join(names) + "\n"
                    + "\n".join(",".join(f"{x:.17g}" for x in r) for r in rows) + "\n")


def _file_raw(path, **ref):
    raw = short_raw()
    raw["reference"] = {"kind": "file", "path": path, **ref}
    return raw


def test_csv_values_only_reproduce_min_jerk(tmp_path):
    """Min-jerk (0 -> pi/2 in 1 s, held to 2 s) sampled every 10 ms, values only: the interpolating cubic spline
    gives y_d, y_d', y_d'' on the 5 ms grid within 1e-7, 1e-5, 1e-3 of each one's largest magnitude (measured 1.6e-8,
    4.4e-6, 6.3e-4: the jerk of min_jerk jumps at 0 and at tf, which a C^2 spline can only follow to O(h^2) in y'')."""
    ts = np.round(np.arange(201) * 0.01, 12)
    y = min_jerk(ts, [0.0], [np.pi / 2], 1.0, order=0)[:, 0, 0]
    _csv(tmp_path / "ref.csv", ts, {"y": y})
    exp = Experiment(load_config(_write(tmp_path, _file_raw("ref.csv"))))
    exact = min_jerk(exp.t, [0.0], [np.pi / 2], 1.0, order=2)
    err = np.abs(exp.y_d - exact).max(axis=(0, 1)) / np.abs(exact).max(axis=(0, 1))
    assert err[0] < 1e-7 and err[1] < 1e-5 and err[2] < 1e-3, err
    assert exp.reference.source["sha256"] == hashlib.sha256((tmp_path / "ref.csv").read_bytes()).hexdigest()


def test_npz_with_derivatives_reproduces_min_jerk(tmp_path):
    """Derivatives given (NPZ y_d (N, p, 3), the result file's layout): the quintic Hermite interpolant is exact at
    the samples and within 1e-9 between them."""
    ts = np.arange(101) * 0.02
    yd = min_jerk(ts, [0.0, 0.2], [0.5, -0.3], 1.0, order=2)
    np.savez(tmp_path / "ref.npz", t=ts, y_d=yd)
    grid = np.arange(401) * 0.005
    exact = min_jerk(grid, [0.0, 0.2], [0.5, -0.3], 1.0, order=2)
    got, how = resample(ts, [yd[:, :, i] for i in range(3)], grid, 2)
    assert "given" in how and np.max(np.abs(got - exact)) < 1e-9
    # through a config of a 2-output arm (y = [q1, q1 + q2], both joints driven)
    raw = _file_raw("ref.npz")
    raw["robot"]["actuated"] = ["shoulder", "elbow"]
    raw["output"] = {"C": [[1, 0], [1, 1]]}
    exp = Experiment(load_config(_write(tmp_path, raw)))
    assert exp.y_d.shape == (401, 2, 3) and np.max(np.abs(exp.y_d - exact)) < 1e-9


def test_gcv_smoothing_of_noisy_samples(tmp_path):
    """Noisy samples (1e-4 rad): the GCV spline's y_d' stays within 0.05 rad/s of the exact one; interpolating
    them (smoothing 0) is much worse in y_d''."""
    rng = np.random.default_rng(0)
    ts = np.arange(201) * 0.01
    y = min_jerk(ts, [0.0], [np.pi / 2], 1.0, order=0)[:, 0, 0] + 1e-4 * rng.standard_normal(ts.size)
    grid = np.arange(401) * 0.005
    exact = min_jerk(grid, [0.0], [np.pi / 2], 1.0, order=2)
    gcv, _ = resample(ts, [y[:, None], None, None], grid, 2, "gcv")
    interp, _ = resample(ts, [y[:, None], None, None], grid, 2, 0.0)
    e_gcv = np.abs(gcv - exact).max(axis=(0, 1))
    e_int = np.abs(interp - exact).max(axis=(0, 1))
    assert e_gcv[1] < 0.05 and e_gcv[2] < 0.5 * e_int[2], (e_gcv, e_int)


def test_jump_detector():
    t = np.linspace(0, 1, 101)
    assert find_jump(np.sin(3 * t), t) is None
    assert find_jump(np.where(t < 0.5, 0.0, 1.0), t) == 49
    kink = np.abs(t - 0.5)
    assert find_jump(kink, t) is None and find_jump(np.diff(kink) / np.diff(t), 0.5 * (t[1:] + t[:-1])) is not None


def _run_bad(tmp_path, raw, name="bad.yaml"):
    cfg = _write(tmp_path, raw, name)
    r = runner.invoke(app, ["run", str(cfg), "-q", "-o", str(tmp_path / "x.h5")])
    return r


@pytest.mark.parametrize("case,pattern", [
    ("missing", "reference.path = 'nope.csv': file not found"),
    ("few", "too few samples: 3; at least 5"),
    ("decreasing", "t is not strictly increasing: sample 3 has t = 0.2 after t = 0.3"),
    ("short", "the samples cover t = [0, 1] s, not the horizon [0, 2] s"),
    ("nan", "sample 2 (t = 1): a y column is not finite"),
    ("outputs", "output columns ['y0', 'y1']: the output has p = 1 component, expected y"),
    ("step", "y jumps from 0 to 1 between t = 0.98 and 1 s: the reference must be continuous"),
    ("kink", "y' (the divided differences of y) jumps"),
    ("partial", "derivatives given up to order 1 but not ddy"),
    ("inconsistent", "dy is not the derivative of y"),
    ("suffix", "must be a .csv or .npz file (got '.txt')"),
    ("text", "data line 2: 'abc' is not a number"),
    ("smoothing", "reference.smoothing = -1: must be >= 0 or 'gcv'"),
])
def test_bad_file_references_one_line_exit_2(tmp_path, case, pattern):
    t = np.linspace(0, 2, 101)
    path, ref = "ref.csv", {}
    if case == "missing":
        path = "nope.csv"
    elif case == "few":
        _csv(tmp_path / path, np.array([0, 1.0, 2.0]), {"y": np.zeros(3)})
    elif case == "decreasing":
        _csv(tmp_path / path, np.array([0, 0.1, 0.3, 0.2, 2.0]), {"y": np.zeros(5)})
    elif case == "short":
        _csv(tmp_path / path, np.linspace(0, 1, 11), {"y": np.zeros(11)})
    elif case == "nan":
        _csv(tmp_path / path, np.linspace(0, 2, 5), {"y": [0, 0, np.nan, 0, 0]})
    elif case == "outputs":
        _csv(tmp_path / path, t, {"y0": np.zeros(101), "y1": np.zeros(101)})
    elif case == "step":
        _csv(tmp_path / path, t, {"y": (t > 0.99).astype(float)})
    elif case == "kink":
        _csv(tmp_path / path, t, {"y": np.abs(t - 1.0)})
    elif case == "partial":
        _csv(tmp_path / path, t, {"y": np.sin(t), "dy": np.cos(t)})
    elif case == "inconsistent":
        _csv(tmp_path / path, t, {"y": np.sin(t), "dy": 2 * np.cos(t), "ddy": -2 * np.sin(t)})
    elif case == "suffix":
        path = "ref.txt"
        (tmp_path / path).write_text("t,y\n0,0\n")
    elif case == "text":
        path = "ref.csv"
        (tmp_path / path).write_text("t,y\n0,0\n0.5,abc\n")
    elif case == "smoothing":
        _csv(tmp_path / path, t, {"y": np.sin(t)})
        ref = {"smoothing": -1}
    r = _run_bad(tmp_path, _file_raw(path, **ref))
    assert r.exit_code == 2, r.output
    assert pattern in r.output, r.output
    assert "bad.yaml" in r.output and len(r.output.strip().splitlines()) == 1, r.output


@pytest.mark.parametrize("ref,horizon,pattern", [
    (dict(period=0.0013), None, "reference.period = 0.0013: dt = 0.005 does not divide it"),
    (dict(yf=None), None, "shape point_to_point needs yf"),
    (dict(hold=0.5), None, "reference.hold = 0.5: two rests must leave time for the moves: 2 hold < period = 1 s"),
    (dict(shape="sines", yf=None), None, "shape sines needs amplitude"),
    (dict(shape="sines", yf=None, amplitude=[[0.1, 0.2], [0.3]]), None,
     "reference.amplitude = [[0.1, 0.2], [0.3]]: every row needs the same number K >= 1"),
    (dict(shape="sines", amplitude=[0.1]), None, "reference.yf = [0.6]: only used with shape: point_to_point"),
    (dict(amplitude=[0.1]), None, "reference.amplitude = [0.1]: only used with shape: sines"),
    (dict(shape="sines", yf=None, amplitude=[0.1, 0.2], phase=[0.1]), None, "reference.phase = [0.1]: needs 2 value(s) per row"),
    (dict(repetitions=0), None, "reference.repetitions = 0: Input should be greater than or equal to 1"),
    (dict(periods=3), None, "reference.periods: unknown key; did you mean 'period'?"),
    (dict(), 3.0, "horizon = 3 must equal reference.repetitions x reference.period"),
    (dict(kind="sine"), None, "reference.kind = 'sine': Input should be 'min_jerk', 'periodic' or 'file'"),
])
def test_bad_periodic_references_one_line_exit_2(tmp_path, ref, horizon, pattern):
    raw = _periodic_raw(**ref)
    raw["reference"] = {k: v for k, v in raw["reference"].items() if v is not None}
    if horizon is not None:
        raw["horizon"] = horizon
    r = _run_bad(tmp_path, raw)
    assert r.exit_code == 2, r.output
    assert pattern in r.output, r.output
    assert len(r.output.strip().splitlines()) == 1, r.output


def test_sines_output_count_checked(tmp_path):
    raw = _periodic_raw(shape="sines", amplitude=[[0.1], [0.2]])
    raw["reference"].pop("yf")
    r = _run_bad(tmp_path, raw)
    assert r.exit_code == 2 and "reference.amplitude = [[0.1], [0.2]]: has 2 rows for p = 1 outputs" in r.output, r.output


# ------------------------------------------------------------------------------------------------ end to end

def _rms(path):
    with h5py.File(path, "r") as f:
        return f["summary/rms"][()], f["reference/y_d"][()], f.attrs["status"]


def test_periodic_run_learns_and_reruns(tmp_path):
    """ilcrun run on a periodic reference (point to point, 2 periods): complete, learns, the stored y_d is the
    analytic one, the final equilibrium is the hanging rest y0 = 0, and rerun reproduces it bit for bit."""
    raw = _recipe_raw()
    raw.pop("horizon")
    raw["reference"] = _periodic_raw(hold=0.1)["reference"]
    cfg = _write(tmp_path, raw, "periodic.yaml")
    out = tmp_path / "p.h5"
    r = runner.invoke(app, ["run", str(cfg), "-q", "-o", str(out)])
    assert r.exit_code == 0, r.output
    rms, y_d, status = _rms(out)
    assert status == "complete" and rms[-1] < 0.5 * rms[0], rms
    t = np.arange(401) * 0.005
    assert np.max(np.abs(y_d - periodic_point_to_point(t, [0.0], [0.6], 1.0, 0.1))) < 1e-12
    with h5py.File(out, "r") as f:
        assert np.allclose(f["stability/q_eq"][()], 0.0, atol=1e-9)
    r = runner.invoke(app, ["rerun", str(out), "-o", str(tmp_path / "p2.h5")])
    assert r.exit_code == 0 and "identical" in r.output, r.output


def test_sines_run_notes_the_end_in_motion(tmp_path):
    raw = _periodic_raw(shape="sines", amplitude=[0.3], phase=[0.5])
    raw["reference"].pop("yf")
    raw["iterations"] = 2
    cfg = _write(tmp_path, raw, "sines.yaml")
    out = tmp_path / "s.h5"
    r = runner.invoke(app, ["run", str(cfg), "-o", str(out)])
    assert r.exit_code == 0, r.output
    assert "does not end at rest" in " ".join(r.output.split()), r.output
    with h5py.File(out, "r") as f:
        yf = 0.3 * np.sin(0.5)
        assert abs(f["reference/y_d"][-1, 0, 0] - yf) < 1e-12
        eq = f["stability/q_eq"][()]
        assert abs(eq.sum() - yf) < 1e-9  # the equilibrium holds y_d(T): q1 + q2 = y_d(T)


def test_file_run_learns_and_rerun_replays_the_recorded_file(tmp_path):
    """ilcrun run on a CSV reference; the file's bytes are in /reference/source (sha256 checked); rerun reproduces
    the run bit for bit after the CSV has been deleted; a damaged stored copy is refused."""
    ts = np.round(np.arange(101) * 0.02, 12)
    _csv(tmp_path / "ref.csv", ts, {"y": min_jerk(ts, [0.0], [np.pi / 2], 1.0, order=0)[:, 0, 0]})
    sub = tmp_path / "cfgs"
    sub.mkdir()
    (sub / "ref.csv").write_bytes((tmp_path / "ref.csv").read_bytes())
    cfg = _write(sub, _recipe_raw(reference={"kind": "file", "path": "ref.csv"}), "file.yaml")
    out = tmp_path / "f.h5"
    r = runner.invoke(app, ["run", str(cfg), "-q", "-o", str(out)])
    assert r.exit_code == 0, r.output
    rms, y_d, status = _rms(out)
    assert status == "complete" and rms[-1] < 0.5 * rms[0], rms
    # the same run on the min_jerk reference the CSV was sampled from (every 20 ms): the same RMS to 1e-4 relative
    mj = _write(sub, _recipe_raw(), "mj.yaml")
    r = runner.invoke(app, ["run", str(mj), "-q", "-o", str(tmp_path / "mj.h5")])
    assert r.exit_code == 0, r.output
    rms_mj = _rms(tmp_path / "mj.h5")[0]
    assert np.max(np.abs(rms - rms_mj) / rms_mj) < 1e-4, (rms, rms_mj)  # measured 2e-5
    with h5py.File(out, "r") as f:
        src = f["reference/source"]
        assert src[()].tobytes() == (sub / "ref.csv").read_bytes() and src.attrs["path"] == "ref.csv"
        assert src.attrs["units"] == "byte" and src.dims[0].label == "byte"  # described like every other dataset
        assert src.attrs["description"].startswith("bytes of the reference file (reference.path) the run read")
    (sub / "ref.csv").unlink()
    r = runner.invoke(app, ["rerun", str(out), "-o", str(tmp_path / "f2.h5")])
    assert r.exit_code == 0 and "identical" in r.output, r.output
    with h5py.File(tmp_path / "f2.h5", "r") as f:  # the rerun read the stored bytes; it names the original file
        assert f["reference/source"].attrs["path"] == "ref.csv"
    with h5py.File(out, "r+") as f:
        f["reference/source"][0] ^= 1
    r = runner.invoke(app, ["rerun", str(out), "-o", str(tmp_path / "f3.h5")])
    assert r.exit_code == 2 and "does not match its sha256" in r.output, r.output


@pytest.mark.parametrize("name", ["periodic.yaml", "from_file.yaml"])
def test_shipped_reference_configs_build(name):
    exp = Experiment(load_config(ROOT / "configs" / name))
    assert np.all(np.isfinite(exp.y_d)) and exp.reference.kind == {"periodic.yaml": "periodic", "from_file.yaml": "file"}[name]
    assert exp.reference.ends_at_rest
    u = exp.initial_feedforward()  # quasi-static input: finite, holding y_d
    assert u.shape == (exp.N, 1) and np.all(np.isfinite(u))


def test_quasi_static_input_of_a_periodic_reference_repeats(tmp_path):
    exp = Experiment(load_config(_write(tmp_path, _periodic_raw(repetitions=3))))
    u = exp.quasi_static_input(points=101)
    k = exp.reference.period_samples
    assert np.max(np.abs(u[:-k] - u[k:])) < 1e-12
    # at the far point the input holds the arm at yf = 0.6 (the equilibrium's input)
    from ilcrun.model.equilibrium import find_equilibrium
    i = int(np.argmax(exp.y_d[:k, 0, 0]))
    eq = find_equilibrium(exp.ctrl, exp.output, exp.y_d[i, :, 0], exp.q0, "test")
    assert abs(u[i, 0] - eq.u[0]) < 1e-3


def test_kappa_rule_and_sweep_on_a_periodic_reference(tmp_path):
    """gain_rule kappa picks its scale at the final equilibrium of the periodic reference (the hanging rest); a
    sweep over the period (horizon derived per point) validates and runs."""
    raw = _periodic_raw()
    raw["controller"]["gain_rule"] = "kappa"
    raw["controller"]["kappa_search"] = {"scale_min": -0.99, "scale_max": 0.0, "num": 12}
    cfg = _write(tmp_path, raw, "base.yaml")
    built = build(load_config(cfg))
    assert built.kappa_table is not None and built.problem.law.scale_fb < 0
    sw = tmp_path / "sw.yaml"
    sw.write_text(yaml.safe_dump({"base": "base.yaml", "axes": {"reference.period": [0.5, 1.0]}}))
    r = runner.invoke(app, ["sweep", str(sw), "-q", "-o", str(tmp_path / "sw.h5")])
    assert r.exit_code == 0, r.output
    with h5py.File(tmp_path / "sw.h5", "r") as f:
        assert f.attrs["status"] == "complete"


# ------------------------------------------------------------------------------------------------ output_path

def test_output_path_is_relative_to_the_config_folder(tmp_path, monkeypatch):
    """output_path in the config: relative to the config's folder; -o: relative to the working directory; neither:
    results/<stem>.h5 in the working directory."""
    sub = tmp_path / "cfgs"
    sub.mkdir()
    work = tmp_path / "work"
    work.mkdir()
    monkeypatch.chdir(work)
    raw = short_raw(iterations=1, evaluation=False)
    raw["output_path"] = "out/res.h5"
    (sub / "out").mkdir()
    cfg = _write(sub, raw, "exp.yaml")
    r = runner.invoke(app, ["run", str(cfg), "-q"])
    assert r.exit_code == 0, r.output
    assert (sub / "out" / "res.h5").is_file() and not (work / "out").exists()
    r = runner.invoke(app, ["run", str(cfg), "-q", "-o", "here.h5"])
    assert r.exit_code == 0 and (work / "here.h5").is_file(), r.output
    r = runner.invoke(app, ["run", str(cfg), "-q", "--set", "output_path=null"])
    assert r.exit_code == 0 and (work / "results" / "exp.h5").is_file(), r.output
    assert load_config(cfg).output_file() == sub.resolve() / "out" / "res.h5"


def test_tune_output_keeps_naming_the_same_files(tmp_path):
    """The tuned YAML written into another folder: reference.path and output_path (relative to the config's folder)
    are rewritten relative to the new file, so that they name the same files."""
    from ilcrun.cli.tune import _relocate_paths

    sub, out = tmp_path / "cfgs", tmp_path / "elsewhere"
    sub.mkdir()
    out.mkdir()
    (sub / "ref.csv").write_text("t,y\n")
    raw = _file_raw("ref.csv")
    raw["output_path"] = "res/x.h5"
    lc = load_config(_write(sub, raw))
    new = yaml.safe_load(yaml.safe_dump(raw))
    notes = _relocate_paths(new, lc, out)
    assert (out / new["reference"]["path"]).resolve() == (sub / "ref.csv").resolve()
    assert (out / new["output_path"]).resolve() == (sub / "res" / "x.h5").resolve()
    assert len(notes) == 2 and "reference.path 'ref.csv'" in notes[0]


def test_resume_refuses_a_changed_reference_file(tmp_path, monkeypatch):
    """An interrupted run on a CSV reference; the CSV changes (same config text): --resume refuses in one line naming
    the file (exit 2); with the original bytes back it resumes."""
    from ilcrun.loop.closed_loop import ClosedLoop

    monkeypatch.chdir(tmp_path)
    ts = np.round(np.arange(101) * 0.02, 12)
    y = min_jerk(ts, [0.0], [np.pi / 2], 1.0, order=0)[:, 0, 0]
    _csv(tmp_path / "ref.csv", ts, {"y": y})
    original = (tmp_path / "ref.csv").read_bytes()
    cfg = _write(tmp_path, _recipe_raw(reference={"kind": "file", "path": "ref.csv"}), "file.yaml")
    calls = {"n": 0}
    real = ClosedLoop.trial

    def interrupt_third(self, *a, **k):
        calls["n"] += 1
        if calls["n"] == 3:
            raise KeyboardInterrupt
        return real(self, *a, **k)

    monkeypatch.setattr(ClosedLoop, "trial", interrupt_third)
    assert runner.invoke(app, ["run", str(cfg), "-q", "-o", "r.h5"]).exit_code == 130
    monkeypatch.setattr(ClosedLoop, "trial", real)
    _csv(tmp_path / "ref.csv", ts, {"y": 0.9 * y})
    r = runner.invoke(app, ["run", str(cfg), "-q", "-o", "r.h5", "--resume"])
    msg = " ".join(r.output.split())
    assert r.exit_code == 2 and len(r.output.strip().splitlines()) == 1, r.output
    assert "ref.csv" in msg and "changed since the interrupted run" in msg and "Traceback" not in msg, msg
    (tmp_path / "ref.csv").write_bytes(original)
    r = runner.invoke(app, ["run", str(cfg), "-q", "-o", "r.h5", "--resume"])
    assert r.exit_code == 0 and "2 of 4 trials already done" in " ".join(r.output.split()), r.output
    assert h5py.File("r.h5", "r").attrs["status"] == "complete"


@pytest.mark.parametrize("sets,pattern", [
    (["reference.period=1e308"], "the derived horizon is not a finite number"),
    (["dt=1e-320"], "reference.period / dt = 1 / 9.99989e-321 = inf steps per period; at most 1e+07"),
    (["reference.period=1e300"], "reference.period / dt = 1e+300 / 0.005 = 2e+302 steps per period; at most 1e+07"),
    (["reference.hold=0.48"], "each move lasts period / 2 - hold = 0.02 s; at least 10 steps of dt = 0.005"),
    (["reference.shape=sines", "reference.yf=null", "reference.amplitude=[" + ",".join(["0.001"] * 100) + "]"],
     "reference.amplitude: harmonic 100 has 100 Hz, not below the Nyquist frequency 1/(2 dt) = 100 Hz; at most "
     "harmonic 99"),
])
def test_extreme_periodic_values_one_line_exit_2(tmp_path, sets, pattern):
    """Overflowing period / dt ratios, moves the grid cannot resolve and harmonics at Nyquist: one line, exit 2."""
    cfg = _write(tmp_path, _periodic_raw(), "bad.yaml")
    args = ["run", str(cfg), "-q", "-o", str(tmp_path / "x.h5")]
    for s in sets:
        args += ["--set", s]
    r = runner.invoke(app, args)
    msg = " ".join(r.output.split())
    assert r.exit_code == 2 and pattern in msg and len(r.output.strip().splitlines()) == 1, r.output


def test_many_harmonics_bounded_and_chunked(tmp_path):
    """500 harmonics x 1000 repetitions would be 1e9 terms: refused in one line; the chunked sum equals the
    closed form."""
    raw = _periodic_raw(shape="sines", amplitude=[1e-4] * 500, period=20.0, repetitions=1000)
    raw["reference"].pop("yf")
    raw["dt"] = 0.01
    with pytest.raises(ConfigError, match=r"reference.amplitude: 500 harmonics x 1 row\(s\) x .* terms; at most "
                                          r"5e\+07"):
        load_config(_write(tmp_path, raw))
    t = np.arange(3001) * 0.001
    a, ph = np.full((1, 400), 1e-3), np.linspace(0, 1, 400)[None]
    got = periodic_sines(t, [0.2], a, ph, 3.0, order=1)
    w = 2 * np.pi * np.arange(1, 401) / 3.0
    assert np.allclose(got[:, 0, 0], 0.2 + np.sin(np.outer(t, w) + ph).dot(a[0]), atol=1e-12)


@pytest.mark.parametrize("reps", [2.0, "2", 2])
def test_integral_repetitions_derive_the_horizon(tmp_path, reps):
    assert load_config(_write(tmp_path, _periodic_raw(repetitions=reps))).config.horizon == 2.0


def test_gcv_failure_and_npz_bombs_one_line_exit_2(tmp_path):
    """GCV on 20001 exact samples (scipy: ill-posed) names the smoothing and what to use instead; an NPZ whose arrays
    expand beyond the size limit, or of complex numbers, is refused from its headers."""
    import zipfile

    ts = np.linspace(0, 2, 20001)
    _csv(tmp_path / "dense.csv", ts, {"y": min_jerk(ts, [0.0], [1.5], 1.0, order=0)[:, 0, 0]})
    r = _run_bad(tmp_path, _file_raw("dense.csv", smoothing="gcv"))
    msg = " ".join(r.output.split())
    assert r.exit_code == 2 and len(r.output.strip().splitlines()) == 1, r.output
    assert "the smoothing spline (reference.smoothing = gcv) failed on these 20001 samples" in msg, msg
    assert "use reference.smoothing: 0 (interpolation) or a number lam > 0" in msg, msg
    big = tmp_path / "bomb.npz"
    with zipfile.ZipFile(big, "w", zipfile.ZIP_DEFLATED) as zf:
        with zf.open("t.npy", "w", force_zip64=True) as fh:
            np.lib.format.write_array_header_1_0(fh, {"descr": "<f8", "fortran_order": False, "shape": (10 ** 8,)})
            chunk = bytes(1 << 20)
            for _ in range(80):
                fh.write(chunk)
    assert big.stat().st_size < 1 << 20
    r = _run_bad(tmp_path, _file_raw("bomb.npz"))
    assert r.exit_code == 2 and "the arrays expand to more than 67108864 bytes (at 't')" in " ".join(r.output.split())
    with zipfile.ZipFile(big, "w", zipfile.ZIP_DEFLATED) as zf:  # a header claiming 8 GB over a few bytes
        with zf.open("t.npy", "w") as fh:
            np.lib.format.write_array_header_1_0(fh, {"descr": "<f8", "fortran_order": False, "shape": (10 ** 9,)})
            fh.write(bytes(64))
    r = _run_bad(tmp_path, _file_raw("bomb.npz"))
    assert r.exit_code == 2 and len(r.output.strip().splitlines()) == 1, r.output
    assert "array 't' has shape [1000000000] (float64): more than 67108864 bytes" in " ".join(r.output.split())
    t = np.linspace(0, 2, 101)
    np.savez_compressed(tmp_path / "cplx.npz", t=t, y=np.sin(t) + 0j)
    r = _run_bad(tmp_path, _file_raw("cplx.npz"))
    assert r.exit_code == 2 and "array 'y' has dtype complex128; real numbers" in r.output, r.output


def test_outliers_underscores_and_near_duplicate_times_refused(tmp_path):
    """A +1 rad spike at one sample, '1_0' (Python's float() reads 10) and two samples 1e-12 s apart: one line each;
    the same data without them (and 1 mrad noise on it) pass the outlier check."""
    ts = np.round(np.arange(201) * 0.01, 12)
    y = min_jerk(ts, [0.0], [np.pi / 2], 1.0, order=0)[:, 0, 0]
    spiky = y.copy()
    spiky[80] += 1.0
    _csv(tmp_path / "spike.csv", ts, {"y": spiky})
    r = _run_bad(tmp_path, _file_raw("spike.csv"))
    msg = " ".join(r.output.split())
    assert r.exit_code == 2 and len(r.output.strip().splitlines()) == 1, r.output
    assert "y = 2.47982 at t = 0.8 s is an outlier: far from its neighbours 1.4673 and 1.49143" in msg, msg
    from ilcrun.reference.base import find_spike
    noisy = y + 1e-3 * np.random.default_rng(1).standard_normal(y.size)
    assert find_spike(y, ts) is None and find_spike(noisy, ts) is None and find_spike(spiky, ts) == 80
    coarse = np.linspace(0, 3, 31)  # a sine sampled 10 times a period: its peaks are not outliers
    assert find_spike(np.sin(2 * np.pi * coarse), coarse) is None
    text = (tmp_path / "spike.csv").read_text().replace(f"\n{ts[5]:.17g},", "\n5_0e-3,", 1)
    (tmp_path / "under.csv").write_text(text)
    r = _run_bad(tmp_path, _file_raw("under.csv"))
    assert r.exit_code == 2 and "data line 6: '5_0e-3' is not a number" in r.output, r.output
    close = ts.copy()
    close[100] = close[99] + 1e-12
    _csv(tmp_path / "close.csv", close, {"y": y})
    r = _run_bad(tmp_path, _file_raw("close.csv"))
    msg = " ".join(r.output.split())
    assert r.exit_code == 2 and "samples 99 and 100 are 1e-12 s apart" in msg and "of the median spacing" in msg, msg


@pytest.mark.slow  # GCV on 1 kHz logs; the fast slice: test_gcv_smoothing_of_noisy_samples
def test_gcv_on_a_noisy_1khz_log_passes_a_step_does_not(tmp_path):
    """Min-jerk sampled at 1 kHz with 1 mrad noise: the raw divided differences are noise (about 1.4 rad/s), the
    kink check runs on the smoothed values with smoothing: gcv, and the run's y_d' is close to the exact one; a
    real step in the same log is still refused."""
    ts = np.round(np.arange(2001) * 0.001, 12)
    noise = 1e-3 * np.random.default_rng(2).standard_normal(ts.size)
    y = min_jerk(ts, [0.0], [np.pi / 2], 1.0, order=0)[:, 0, 0] + noise
    _csv(tmp_path / "log.csv", ts, {"y": y})
    exp = Experiment(load_config(_write(tmp_path, _file_raw("log.csv", smoothing="gcv"))))
    exact = min_jerk(exp.t, [0.0], [np.pi / 2], 1.0, order=2)
    assert np.max(np.abs(exp.y_d[:, :, 1] - exact[:, :, 1])) < 0.1, np.max(np.abs(exp.y_d - exact), axis=(0, 1))
    stepped = y + np.where(ts >= 1.5, 0.3, 0.0)
    _csv(tmp_path / "step.csv", ts, {"y": stepped})
    r = _run_bad(tmp_path, _file_raw("step.csv", smoothing="gcv"))
    assert r.exit_code == 2 and "y jumps from" in r.output and "between t = 1.499 and 1.5 s" in r.output, r.output


def test_csv_bom_unknown_columns_empty_output_path_and_file_at_rest(tmp_path):
    """A UTF-8 byte order mark before the header is read; an unknown column ('yd') is refused with the allowed
    names; output_path: '' is an error; a min-jerk file (end slope about 1e-5 of its peak) ends at rest."""
    from ilcrun.analysis.stability import analyze

    ts = np.round(np.arange(101) * 0.02, 12)
    y = min_jerk(ts, [0.0], [np.pi / 2], 1.0, order=0)[:, 0, 0]
    _csv(tmp_path / "ref.csv", ts, {"y": y})
    (tmp_path / "bom.csv").write_bytes(b"\xef\xbb\xbf" + (tmp_path / "ref.csv").read_bytes().split(b"\n", 1)[1])
    exp = Experiment(load_config(_write(tmp_path, _file_raw("bom.csv"))))
    assert exp.reference.ends_at_rest and not any("end at rest" in n for n in analyze(exp).notes)
    _csv(tmp_path / "typo.csv", ts, {"y": y, "yd": y})
    r = _run_bad(tmp_path, _file_raw("typo.csv"))
    msg = " ".join(r.output.split())
    assert r.exit_code == 2 and "unknown column 'yd' in the header; the columns are t, y, dy, ddy" in msg, msg
    raw = _file_raw("ref.csv")
    raw["output_path"] = ""
    r = _run_bad(tmp_path, raw)
    assert r.exit_code == 2 and "output_path = '': an empty path" in r.output, r.output
    # a file ending in motion: the note does not speak of a periodic motion
    moving = np.sin(ts)
    _csv(tmp_path / "moving.csv", ts, {"y": moving})
    exp = Experiment(load_config(_write(tmp_path, _file_raw("moving.csv"))))
    note = [n for n in analyze(exp).notes if "does not end at rest" in n]
    assert not exp.reference.ends_at_rest and note and "periodic" not in note[0], note


def test_sweep_resume_refuses_a_changed_reference_file(tmp_path):
    """A sweep on a CSV reference records the file's sha256; --resume after the CSV changed is refused in one line,
    with the original bytes back it completes the added point."""
    ts = np.round(np.arange(101) * 0.02, 12)
    y = min_jerk(ts, [0.0], [np.pi / 2], 1.0, order=0)[:, 0, 0]
    _csv(tmp_path / "ref.csv", ts, {"y": y})
    original = (tmp_path / "ref.csv").read_bytes()
    raw = _file_raw("ref.csv")
    raw["iterations"] = 2
    _write(tmp_path, raw, "base.yaml")
    sw, out = tmp_path / "sw.yaml", tmp_path / "sw.h5"
    sw.write_text(yaml.safe_dump({"base": "base.yaml", "axes": {"controller.epsilon": [0.3]}}))
    assert runner.invoke(app, ["sweep", str(sw), "-q", "-o", str(out), "--workers", "1"]).exit_code == 0
    with h5py.File(out, "r") as f:
        assert f.attrs["reference_sha256"] == hashlib.sha256(original).hexdigest()
    _csv(tmp_path / "ref.csv", ts, {"y": 0.9 * y})
    sw.write_text(yaml.safe_dump({"base": "base.yaml", "axes": {"controller.epsilon": [0.3, 0.4]}}))
    r = runner.invoke(app, ["sweep", str(sw), "-q", "-o", str(out), "--resume", "--workers", "1"])
    msg = " ".join(r.output.split())
    assert r.exit_code == 2 and len(r.output.strip().splitlines()) == 1, r.output
    assert "reference.path = 'ref.csv' has changed since this file was written" in msg, msg
    (tmp_path / "ref.csv").write_bytes(original)
    r = runner.invoke(app, ["sweep", str(sw), "-q", "-o", str(out), "--resume", "--workers", "1"])
    assert r.exit_code == 0, r.output
    with h5py.File(out, "r") as f:
        assert f.attrs["status"] == "complete" and len(f["points"]) == 2
