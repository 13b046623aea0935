"""The second hostile corpus (issue 25): each class of misuse fails in one line naming the file, the field, the
value and what is allowed (exit 2 for bad input, 1 for a verdict), or works; nothing finished is dropped."""

from __future__ import annotations

import re

import h5py
import numpy as np
import pytest
import yaml
from conftest import ROOT, short_raw
from typer.testing import CliRunner

from ilcrun.cli import app
from ilcrun.real_arm import write_trial_csv

runner = CliRunner()


def _raw(**changes) -> dict:
    """The paper's arm on a 0.5 s horizon, dt 0.01 s, three trials, no disturbance (as tests/test_learning.py)."""
    raw = short_raw(**{"horizon": 0.5, "dt": 0.01, "reference.tf": 0.4, **changes})
    raw["disturbances"] = []
    raw["evaluation"] = False
    return raw


def _config(tmp, raw, name="exp.yaml"):
    p = tmp / name
    p.write_text(yaml.safe_dump(raw, sort_keys=False))
    return p


def one_line(r, code: int) -> str:
    assert r.exit_code == code, r.output
    assert r.exception is None or isinstance(r.exception, SystemExit), repr(r.exception)
    text = " ".join(r.output.split())
    assert "Traceback" not in r.output and text.startswith("error:"), r.output
    return text


@pytest.fixture(scope="module")
def setup(tmp_path_factory):
    """A config, its run file (3 trials) and trial 0 as a measured-trial CSV."""
    tmp = tmp_path_factory.mktemp("corpus2")
    raw = _raw()
    cfg = _config(tmp, raw, "run.yaml")
    out = tmp / "run.h5"
    r = runner.invoke(app, ["run", str(cfg), "-o", str(out), "-q"])
    assert r.exit_code == 0, r.output
    from ilcrun.config import config_from_dict
    from ilcrun.experiment.experiment import Experiment
    from ilcrun.loop.rollout import Rollout
    from ilcrun.results.readers import rollout_fields

    exp = Experiment(config_from_dict(raw))
    with h5py.File(out, "r") as f:
        ro = Rollout(**rollout_fields(f["iterations/0000"]))
    good = tmp / "good.csv"
    write_trial_csv(good, ro, exp.ctrl.joint_names, exp.ctrl.actuated, with_y=False)
    return tmp, cfg, out, good


def _edit_cell(good, dst, row: int, col: str, text: str):
    lines = good.read_text().splitlines()
    header = lines[0].split(",")
    cells = lines[row].split(",")
    cells[header.index(col)] = text
    lines[row] = ",".join(cells)
    dst.write_text("\n".join(lines) + "\n")
    return dst


# ------------------------------------------------------------------------------------------------ numerical failures
@pytest.mark.parametrize("value", ["1e10", "150", "-101"])
def test_a_measured_trial_beyond_the_divergence_bound_is_refused(setup, tmp_path, value):
    """A trial CSV whose q_elbow is 1e10 was learned from (the logged-u check's "noise effect" was 1e10 too, so it
    said the logged u was the law's input) and certified as "not computable". A position beyond divergence.q_max
    (100 rad) is where the simulation stops a trial as diverged: one line names the column, the joint, the sample
    and the bound, and nothing is written."""
    tmp, cfg, out, good = setup
    bad = tmp_path / "huge.csv"
    lines = good.read_text().splitlines()
    k = lines[0].split(",").index("q_elbow")
    bad.write_text("\n".join([lines[0]] + [",".join(c if i != k or j < 5 else value
                                                     for i, c in enumerate(ln.split(",")))
                                          for j, ln in enumerate(lines[1:])]) + "\n")
    r = runner.invoke(app, ["learn", str(cfg), str(bad), "--certify", "-o", str(tmp_path / "n.csv")])
    text = one_line(r, 2)
    assert (f"{bad}: columns q_*: |q| = {abs(float(value)):g} of joint elbow at sample 5 (t = 0.05 s), beyond "
            "divergence.q_max = 100: the trial diverged there (or the log is damaged)") in text, text
    assert not (tmp_path / "n.csv").exists()


@pytest.mark.parametrize("member,value", [("q", 1e10), ("q", np.nan), ("dq", np.inf), ("u", np.nan), ("y", np.nan),
                                          ("dq", -5e4)])
def test_a_stored_trial_with_impossible_states_is_a_damaged_file(setup, tmp_path, member, value):
    """A run file whose last trial (not diverged) holds q = 1e10 or NaN from sample 20 on: learn, continue, codegen,
    certify and export used it with exit 0 (certify printed LAPACK's "DLASCL parameter number 4" lines and blamed
    the gains). Every reader of a stored trial refuses it in one line naming the member, the sample and why."""
    import shutil

    tmp, cfg, out, good = setup
    bad = tmp_path / "bad.h5"
    shutil.copy(out, bad)
    with h5py.File(bad, "r+") as f:
        last = sorted(f["iterations"])[-1]
        ds = f["iterations"][last][member]
        a = ds[()]
        a[20:] = value
        ds[...] = a
    why = (f"/iterations/{last}/{member}: |value| {abs(value):g} at sample 20" if np.isfinite(value) else
           f"/iterations/{last}/{member}: value {value!r} at sample 20 in a trial that did not diverge")
    for args in (["learn", str(cfg), str(bad), "-o", str(tmp_path / "n.csv")],
                 ["continue", str(bad), "-n", "1", "-o", str(tmp_path / "c.h5")],
                 ["certify", str(bad)],
                 ["codegen", str(bad), "-o", str(tmp_path / "cg")],
                 ["export", str(bad), "-o", str(tmp_path / "e.csv")]):
        r = runner.invoke(app, args)
        text = one_line(r, 2)
        assert f"{bad}: damaged result file: {why}" in text, (args, text)
    assert not any((tmp_path / n).exists() for n in ("n.csv", "c.h5", "e.csv", "cg"))


@pytest.mark.slow
def test_input_limits_saturating_every_sample_certify_without_a_traceback(tmp_path, monkeypatch):
    """ARPACK's "starting vector is zero" (T v0 = 0 when every sample is saturated) is not a traceback: the spectral
    radius is estimated from the growth of ||T^j||, and `run` writes its result (then ends on the verdict that the
    limit cannot hold the target, exit 1)."""
    monkeypatch.chdir(tmp_path)
    raw = _raw(**{"robot.effort_limits": [1e-3], "controller.qfilter": {"order": 2, "cutoff": 5.0, "apply": "input"}})
    cfg = _config(tmp_path, raw)
    r = runner.invoke(app, ["run", str(cfg), "-o", "out.h5", "-q"])
    assert r.exit_code == 1 and "Traceback" not in r.output, (r.output, repr(r.exception))
    assert "no law can hold the target" in r.output
    with h5py.File(tmp_path / "out.h5", "r") as f:
        assert f.attrs["status"] == "complete"


# ---------------------------------------------------------------------------------------------- one target, two writers
def test_a_second_writer_of_a_live_writers_target_is_refused(setup, tmp_path, monkeypatch):
    """run, continue and sweep refuse to replace (--force) a target another live process is writing (its run folder
    names its pid); without --force two writers are safe (one places its file, the other keeps its result under its
    temporary name: tests/test_nothing_lost.py)."""
    import os

    tmp, cfg, out, good = setup
    monkeypatch.chdir(tmp_path)
    other = os.getppid()   # a live process that is not this one
    for name in ("R.h5", "S.h5"):
        (tmp_path / f".{name}.{other}.run").mkdir()
    src = tmp_path / "R.h5"
    src.write_bytes(out.read_bytes())
    before = src.read_bytes()
    for args in (["run", str(cfg), "-o", "R.h5", "--force", "-q"],
                 ["continue", "R.h5", "-n", "1", "-o", "R.h5", "--force", "-q"]):
        text = one_line(runner.invoke(app, args), 2)
        assert f"R.h5: another ilcrun process (pid {other}) is writing this result file" in text, text
        assert src.read_bytes() == before
    sw = tmp_path / "sw.yaml"
    sw.write_text(yaml.safe_dump({"base": str(cfg), "axes": {"controller.epsilon": [0.3, 0.5]}, "store": "summary"}))
    text = one_line(runner.invoke(app, ["sweep", str(sw), "-o", "S.h5", "--force", "-q"]), 2)
    assert f"S.h5: another ilcrun process (pid {other}) is writing this result file" in text, text
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted([".R.h5.%d.run" % other, ".S.h5.%d.run" % other,
                                                                 "R.h5", "sw.yaml"])


def test_continue_onto_its_source_keeps_a_result_that_replaced_the_source_meanwhile(setup, tmp_path):
    """Two `continue R.h5 -o R.h5 --force` at once: the one that finishes second read the original, so it must not
    replace the other's finished result; its own is kept under its temporary name, named in one line."""
    from ilcrun.experiment.extend import continue_run
    from ilcrun.results.durable import PlacementRefused

    tmp, cfg, out, good = setup
    src = tmp_path / "R.h5"
    src.write_bytes(out.read_bytes())
    theirs = tmp_path / "theirs.h5"
    theirs.write_bytes(out.read_bytes() + b"")   # another process's finished result, placed while ours runs
    done = []

    def meanwhile(kind, j, ro):
        if not done:
            os_replace(theirs, src)
            done.append(1)

    import os
    os_replace = os.replace
    with pytest.raises(PlacementRefused) as exc:
        continue_run(src, 1, src, force=True, on_rollout=meanwhile)
    assert exc.value.kept.is_file() and exc.value.kept != src
    assert not theirs.exists() and src.is_file()      # theirs is in place, not replaced
    assert str(src) in str(exc.value)
    # the line said "appeared while this result was being made ... or use --force" of a file that existed and was
    # given with --force: it says the file was replaced after this run read it
    assert (f"{src}: was replaced by another process after this run read it (another `ilcrun continue ... -o R.h5 "
            f"--force`?); not replaced again: this result is kept in {exc.value.kept}") in str(exc.value)
    assert "use --force" not in str(exc.value)


@pytest.mark.process
def test_two_concurrent_continues_onto_one_file_never_drop_the_longer_result(tmp_path):
    """The corpus's data loss: `continue R.h5 -n 200 -o R.h5 --force` and, while it runs, `-n 1` onto the same file.
    The second is refused (exit 2, one line); R.h5 ends with the 200 new trials."""
    import subprocess
    import sys
    import time

    from conftest import ROOT

    raw = _raw(**{"controller.feedforward.enabled": False})
    raw["robot"]["urdf"] = str(ROOT / "robots" / "two_link.urdf")
    cfg = _config(tmp_path, raw)
    cmd = [sys.executable, "-m", "ilcrun"]
    subprocess.run(cmd + ["run", str(cfg), "-o", "R.h5", "-q"], cwd=tmp_path, check=True)
    first = subprocess.Popen(cmd + ["continue", "R.h5", "-n", "200", "-o", "R.h5", "--force", "-q"], cwd=tmp_path,
                             stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    deadline = time.monotonic() + 60
    while not list(tmp_path.glob(".R.h5.*.run")) and time.monotonic() < deadline:
        time.sleep(0.05)
    second = subprocess.run(cmd + ["continue", "R.h5", "-n", "1", "-o", "R.h5", "--force", "-q"], cwd=tmp_path,
                            capture_output=True, text=True)
    out, err = first.communicate(timeout=600)
    assert first.returncode == 0, err
    assert second.returncode == 2, second.stderr
    assert len(second.stderr.strip().splitlines()) == 1 and "is writing this result file" in second.stderr
    with h5py.File(tmp_path / "R.h5", "r") as f:
        assert len(f["iterations"]) == 203 and f.attrs["status"] == "complete"


# ------------------------------------------------------------------------------------------------ CSV readers
def _ref_csv(path, t, cols: dict, t_scale=1.0):
    names = ["t"] + list(cols)
    rows = np.column_stack([t * t_scale] + list(cols.values()))
    path.write_text(",".join(names) + "\n" + "\n".join(",".join(f"{x:.17g}" for x in r) for r in rows) + "\n")


def _ref_raw(tmp, path="ref.csv"):
    raw = short_raw()
    raw["reference"] = {"kind": "file", "path": path}
    return raw


@pytest.mark.parametrize("cell", ["1_0", "\u0661", "\u0661.5", "0x1", "\uff11", "\u00a01", "1\u00a0", "\u20071"])
def test_one_number_format_for_references_and_measured_trials(setup, tmp_path, cell):
    """`1_0` (Python's float reads 10), Arabic-Indic and full-width digits (float reads 1), a no-break or figure
    space around the digits (str.strip() dropped them, so the cell read as 1): refused by the measured-trial reader
    exactly as by the reference reader (one parser), naming the file, the line and the column."""
    tmp, cfg, out, good = setup
    bad = _edit_cell(good, tmp_path / "trial.csv", 3, "q_shoulder", cell)
    text = one_line(runner.invoke(app, ["learn", str(cfg), str(bad), "-o", str(tmp_path / "n.csv")]), 2)
    assert f"{bad}: line 4: column 'q_shoulder': {cell!r} is not a number (ASCII digits" in text, text
    assert not (tmp_path / "n.csv").exists()
    t = np.linspace(0, 2, 101)
    _ref_csv(tmp_path / "ref.csv", t, {"y": 0.1 * np.sin(t) ** 2})
    lines = (tmp_path / "ref.csv").read_text().splitlines()
    lines[3] = lines[3].split(",")[0] + "," + cell
    (tmp_path / "ref.csv").write_text("\n".join(lines) + "\n")
    cfgr = _config(tmp_path, _ref_raw(tmp_path), "ref.yaml")
    text = one_line(runner.invoke(app, ["run", str(cfgr), "-q", "-o", str(tmp_path / "x.h5")]), 2)
    assert f"data line 3: {cell!r} is not a number (ASCII digits" in text, text


def test_a_measured_trial_cut_off_inside_its_last_row_is_refused_as_truncated(setup, tmp_path):
    """A trial CSV cut inside its last value (7.9970902788772955e-08 cut to 7.9970902788 is still a number, and no
    line end follows): `learn` refused nothing and read the cut value as measurement noise, which
    widened its input check 1e8-fold; now one line names the file and the row. The same rows with the line end are
    read (a CRLF file too)."""
    tmp, cfg, out, good = setup
    data = good.read_bytes()
    assert data.endswith(b"\n")
    cut = tmp_path / "cut.csv"
    body = data.rstrip(b"\n")
    start = body.rfind(b"\n") + 1
    cells = body[start:].split(b",")
    i = max(j for j, c in enumerate(cells) if len(c) > 6)   # a long value of the last row
    end = start + len(b",".join(cells[:i + 1])) - 2         # cut inside it: what is left is still a number
    cut.write_bytes(body[:end])
    rows = len(data.decode().splitlines())
    text = one_line(runner.invoke(app, ["learn", str(cfg), str(cut), "-o", str(tmp_path / "n.csv")]), 2)
    assert f"{cut}: line {rows}: the file ends inside this row (no line end after it): a truncated file?" in text, text
    assert not (tmp_path / "n.csv").exists()
    whole = tmp_path / "whole.csv"
    whole.write_bytes(body[:end] + b"\n")  # the same cut, ended: a row with too few values, said as such
    r = runner.invoke(app, ["learn", str(cfg), str(whole), "-o", str(tmp_path / "n.csv")])
    assert "truncated" not in r.output and (i == len(cells) - 1 or "values; the header has" in r.output), r.output
    crlf = tmp_path / "crlf.csv"
    crlf.write_bytes(data.replace(b"\n", b"\r\n"))
    r = runner.invoke(app, ["learn", str(cfg), str(crlf), "-o", str(tmp_path / "n2.csv")])
    assert r.exit_code == 0, r.output


def test_joint_names_with_commas_and_quotes_round_trip_through_the_csv_header(tmp_path):
    from types import SimpleNamespace

    from ilcrun.real_arm.trial import read_csv, trial_csv_text

    joints, act = ["sh,oulder", 'el"bow'], ["sh,oulder"]
    N = 4
    ro = SimpleNamespace(t=np.arange(N) * 0.1, q=np.ones((N, 2)), dq=np.zeros((N, 2)), ddq=np.zeros((N, 2)),
                         u=np.full((N, 1), 2.0), u_ff=np.full((N, 1), 3.0), y=None)
    p = tmp_path / "t.csv"
    p.write_text(trial_csv_text(ro, joints, act, with_y=False))
    cols, data = read_csv(p)
    assert cols == ["t", "q_sh,oulder", 'q_el"bow', "dq_sh,oulder", 'dq_el"bow', "ddq_sh,oulder", 'ddq_el"bow',
                    "u_sh,oulder", "u_ff_sh,oulder"]
    assert data.shape == (N, 9) and np.all(data[:, 1] == 1.0) and np.all(data[:, 8] == 3.0)


def _two_actuated(tmp, name_b="ff_shoulder"):
    from conftest import ROOT

    urdf = (ROOT / "robots" / "two_link.urdf").read_text().replace('"elbow"', f'"{name_b}"')
    (tmp / "amb.urdf").write_text(urdf)
    raw = _raw(**{"robot.actuated": ["shoulder", name_b], "output.C": [[1, 1], [0, 1]]})
    raw["robot"]["urdf"] = "amb.urdf"
    return _config(tmp, raw, "amb.yaml")


def test_joint_names_whose_columns_collide_are_refused(setup, tmp_path):
    """Joints `shoulder` and `ff_shoulder`, both actuated: `u_ff_shoulder` is u of one and u_ff of the other; the
    reader read the wrong column. Refused in one line naming the column and the joints."""
    tmp, cfg, out, good = setup
    cfg2 = _two_actuated(tmp_path)
    header = "t,q_shoulder,q_ff_shoulder,dq_shoulder,dq_ff_shoulder,u_shoulder,u_ff_shoulder,u_ff_ff_shoulder\n"
    trial = tmp_path / "trial.csv"
    trial.write_text(header + "".join(",".join(["0.0"] * 8) + "\n" for _ in range(51)))
    text = one_line(runner.invoke(app, ["learn", str(cfg2), str(trial), "-o", str(tmp_path / "n.csv")]), 2)
    assert "the CSV column 'u_ff_shoulder' would name two signals" in text and "'ff_shoulder'" in text, text


def test_readers_refuse_the_wrong_kind_of_csv(setup, tmp_path):
    """A measured-trial CSV as a feedforward, a feedforward as a measured trial, a measured trial as a reference:
    one line naming the column and the kind the file is."""
    from ilcrun.real_arm import Learner, TrialError

    tmp, cfg, out, good = setup
    learner = Learner.from_config(cfg)
    with pytest.raises(TrialError, match="column 'q_shoulder' is not a column of a feedforward file .*the one of a "
                                         "measured trial CSV"):
        learner.read_feedforward(good)
    ff = tmp_path / "ff.csv"
    r = runner.invoke(app, ["learn", str(cfg), str(good), "-o", str(ff)])
    assert r.exit_code == 0, r.output
    assert learner.read_feedforward(ff).shape == (51, 1)
    text = one_line(runner.invoke(app, ["learn", str(cfg), str(ff), "-o", str(tmp_path / "n.csv")]), 2)
    assert "column 'q_shoulder' [rad] is missing" in text and "the one of a feedforward CSV" in text, text
    raw = _ref_raw(tmp_path, str(good))
    raw.update(horizon=0.5, dt=0.01)
    raw["disturbances"] = []
    text = one_line(runner.invoke(app, ["run", str(_config(tmp_path, raw, "r.yaml")), "-q", "-o",
                                        str(tmp_path / "x.h5")]), 2)
    assert "unknown column 'q_shoulder'" in text and "the one of a measured trial CSV" in text, text


@pytest.mark.parametrize("case,pattern", [
    ("y and y0", "columns 'y' and 'y0' both given; for p = 1 they are the same output, give one of them"),
    ("t in ms", "column t runs to 2000 but the horizon is 2 s: a time column in milliseconds?"),
    ("all in ms", "median step 20 s over 2000 s (horizon 2000 s): a time column in milliseconds?"),
])
def test_ambiguous_or_unit_suspicious_reference_columns_are_named(tmp_path, case, pattern):
    t = np.linspace(0, 2, 101)
    y = 0.1 * np.sin(np.pi * t / 2) ** 2
    raw = _ref_raw(tmp_path)
    if case == "y and y0":
        _ref_csv(tmp_path / "ref.csv", t, {"y": y, "y0": y})
    elif case == "t in ms":
        _ref_csv(tmp_path / "ref.csv", t, {"y": y}, t_scale=1000.0)
    else:
        _ref_csv(tmp_path / "ref.csv", t, {"y": y}, t_scale=1000.0)
        raw.update(horizon=2000.0, dt=1.0)
        raw["disturbances"] = []
    text = one_line(runner.invoke(app, ["run", str(_config(tmp_path, raw, "r.yaml")), "-q", "-o",
                                        str(tmp_path / "x.h5")]), 2)
    assert pattern in text, text


@pytest.mark.parametrize("last", [2.0, 2.5, 6.0, 150.0])
def test_a_reference_file_longer_than_the_horizon_is_named(tmp_path, last):
    """A file whose samples run past the horizon was cropped to [0, horizon] without a word (a file of seconds
    running to 100 horizons, or a horizon shorter than meant): `run` and `info` say how far the file runs and what
    is used; a file that ends at the horizon gets no note."""
    t = np.linspace(0, last, int(50 * last) + 1)
    y = 0.1 * np.sin(np.pi * np.minimum(t, 1.0) / 2) ** 2
    _ref_csv(tmp_path / "ref.csv", t, {"y": y})
    raw = _ref_raw(tmp_path)
    raw.update(iterations=1, evaluation=False)
    raw["disturbances"] = []
    cfg = _config(tmp_path, raw, "r.yaml")
    r = runner.invoke(app, ["run", str(cfg), "-q", "-o", str(tmp_path / "x.h5")])
    assert r.exit_code == 0, r.output
    info = runner.invoke(app, ["info", str(cfg)])
    assert info.exit_code == 0, info.output
    note = f"its samples run to t = {last:g} s, past the horizon 2 s; only t in [0, 2] s is used"
    if last == 2.0:
        assert "past the horizon" not in r.output and "past the horizon" not in info.output
    else:
        assert f"note: reference.path = 'ref.csv': {note}" in " ".join(r.output.split()), r.output
        assert note in " ".join(info.output.replace("│", " ").split()), info.output


def test_compute_input_refuses_absurd_accelerations_two_of_them_and_masked_states():
    """ddy_prev = 1e308 gave u = -2e306 N m for the motors; ddy_prev and ddq_prev together were accepted (one was
    used, silently); a masked q passed (numpy uses the masked entry's data). Each is one ValueError line."""
    from ilcrun.config import config_from_dict
    from ilcrun.experiment.experiment import Experiment
    from ilcrun.real_arm import Learner

    exp = Experiment(config_from_dict(_raw(**{"controller.feedback.loop": "previous_step"})))
    learner = Learner(exp)
    ctrl = learner.controller(learner.initial_feedforward())
    q, v = np.asarray(exp.q0, dtype=float), np.zeros(exp.ctrl.n)
    ctrl.compute_input(0.0, q, v)
    bound = exp.cfg.divergence.dq_max / exp.dt
    for kw, what in (({"ddy_prev": [1e308]}, f"ddy_prev = [1e+308] is beyond divergence.dq_max / dt = {bound:g}"),
                     ({"ddq_prev": [0.0, 2 * bound]}, "ddq_prev = [0.0, 2000000.0] is beyond divergence.dq_max / dt"),
                     ({"ddy_prev": [0.0], "ddq_prev": [0.0, 0.0]}, "ddy_prev and ddq_prev both given")):
        with pytest.raises(ValueError, match=re.escape(what)) as exc:
            ctrl.compute_input(0.01, q, v, **kw)
        assert "\n" not in str(exc.value)
    with pytest.raises(ValueError, match="got a masked array with 1 masked entries"):
        ctrl.compute_input(0.01, np.ma.masked_array(q, mask=[True, False]), v, ddy_prev=[0.0])
    assert np.isfinite(ctrl.compute_input(0.01, np.ma.masked_array(q, mask=[False, False]), v, ddy_prev=[1.0])).all()


@pytest.mark.parametrize("case,pattern", [
    ("no header", "no header line: the first line '0,0' holds numbers; a reference CSV starts with a line naming"),
    ("trailing comma", "header ['t', 'y', '']: an empty column name (a trailing comma?)"),
])
def test_a_reference_csv_without_a_header_or_with_a_trailing_comma_is_named(tmp_path, case, pattern):
    """A header-less file was "header ['0.0', '0.0']: a column name appears twice", a trailing comma on every line
    "data line 1: '' is not a number": each now says what is wrong with the header."""
    t = np.linspace(0, 2, 101)
    y = 0.1 * np.sin(np.pi * t / 2) ** 2
    rows = [f"{a!r},{b!r}" for a, b in zip(t, y)]
    if case == "no header":
        text = "0,0\n" + "\n".join(rows[1:]) + "\n"
    else:
        text = "t,y,\n" + "\n".join(r + "," for r in rows) + "\n"
    (tmp_path / "ref.csv").write_text(text)
    raw = _ref_raw(tmp_path)
    out = one_line(runner.invoke(app, ["run", str(_config(tmp_path, raw, "r.yaml")), "-q", "-o",
                                       str(tmp_path / "x.h5")]), 2)
    assert pattern in out, out


# ---------------------------------------------------------------------------------------------- the real-arm controller
def test_compute_input_refuses_non_finite_and_wrongly_sized_inputs():
    """NaN in ddy_prev or ddq_prev returned NaN inputs; q of n+1 and dq of n-1 numbers passed the joint size check."""
    from ilcrun.config import config_from_dict
    from ilcrun.experiment.experiment import Experiment
    from ilcrun.real_arm import Learner

    exp = Experiment(config_from_dict(_raw(**{"controller.feedback.loop": "previous_step"})))
    learner = Learner(exp)
    ctrl = learner.controller(learner.initial_feedforward())
    q, v = np.asarray(exp.q0, dtype=float), np.zeros(exp.ctrl.n)
    u0 = ctrl.compute_input(0.0, q, v)
    assert np.isfinite(u0).all()
    for kw, what in (({"ddy_prev": [np.nan]}, "ddy_prev must be 1 finite real numbers"),
                     ({"ddy_prev": [0.0, 0.0]}, "ddy_prev must be 1 finite real numbers"),
                     ({"ddy_prev": [0.1 + 1j]}, "ddy_prev must be 1 finite real numbers"),
                     ({"ddq_prev": [0.0, np.inf]}, "ddq_prev must be 2 finite real numbers"),
                     ({"ddq_prev": [0.0]}, "ddq_prev must be 2 finite real numbers")):
        with pytest.raises(ValueError, match=what) as exc:
            ctrl.compute_input(0.01, q, v, **kw)
        assert "\n" not in str(exc.value)
    # the second corpus pass: a complex q (its imaginary part was dropped), None or a scalar q (raw numpy errors), a
    # time given as text, and a state so large that the input overflowed to -inf (returned as it was)
    for args, what in (((0.01, np.append(q, 0.0), v), "q must be 2 finite real numbers"),
                       ((0.01, q, v[:1]), "dq must be 2 finite real numbers"),
                       ((0.01, q + 1j, v), "q must be 2 finite real numbers"),
                       ((0.01, None, v), "q must be 2 finite real numbers"),
                       ((0.01, 0.0, v), "q must be 2 finite real numbers"),
                       (("0.1", q, v), "must be a time in s"),
                       ((0.01, np.array([1e308, 0.0]), v), "beyond divergence.q_max = 100 rad"),
                       ((0.01, q, np.array([1e308, 1e308])), "beyond divergence.q_max")):
        with pytest.raises(ValueError, match=what) as exc:
            ctrl.compute_input(*args, ddy_prev=[0.0])
        assert "\n" not in str(exc.value)
    assert np.isfinite(ctrl.compute_input(0.01, q, v, ddq_prev=np.zeros(2))).all()   # still works after refusals


# ------------------------------------------------------------------------------------------------ work bound
def test_the_work_bound_applies_to_continue(setup, tmp_path):
    tmp, cfg, out, good = setup
    dest = tmp_path / "c.h5"
    text = one_line(runner.invoke(app, ["continue", str(out), "-n", "2000000", "-o", str(dest)]), 2)
    assert f"{out}: continue -n 2000000: (new iterations + evaluation) x samples = 2000000 x 51 = 1.02e+08 simulated " \
           "samples; at most 1e+08 (raise the bound with --max-work N)" in text, text
    text = one_line(runner.invoke(app, ["continue", str(out), "-n", "20", "-o", str(dest), "--max-work", "1000"]), 2)
    assert "20 x 51 = 1.02e+03 simulated samples; at most 1e+03" in text, text
    assert not dest.exists()
    r = runner.invoke(app, ["continue", str(out), "-n", "1", "-o", str(dest), "--max-work", "1000", "-q"])
    assert r.exit_code == 0 and dest.is_file(), r.output


# ------------------------------------------------------------------------------------------------ huge URDFs
def _chain(n: int) -> str:
    inertia = '<inertia ixx="0.001" iyy="0.001" izz="0.001" ixy="0" ixz="0" iyz="0"/>'
    parts = ['<robot name="chain">', f'<link name="l0"><inertial><mass value="1"/>{inertia}</inertial></link>']
    for i in range(1, n + 1):
        parts.append(f'<link name="l{i}"><inertial><mass value="0.1"/>{inertia}</inertial></link>')
        parts.append(f'<joint name="j{i}" type="revolute"><parent link="l{i - 1}"/><child link="l{i}"/>'
                     '<origin xyz="0 0 -0.1"/><axis xyz="0 1 0"/></joint>')
    return "\n".join(parts + ["</robot>"])


@pytest.mark.parametrize("n", [101, pytest.param(5000, marks=pytest.mark.slow)])
def test_huge_urdfs_are_refused_before_pinocchio_builds_them(tmp_path, monkeypatch, n):
    """A 500-joint chain ran out of 4 GB in `info --urdf`, a 5000-joint one crashed: a bound on the joints and links,
    checked on the XML before urdfdom and Pinocchio see it (for `info --urdf` and a config's robot.urdf)."""
    import pinocchio

    monkeypatch.chdir(tmp_path)
    (tmp_path / "chain.urdf").write_text(_chain(n))
    built = []
    monkeypatch.setattr(pinocchio, "buildModelFromXML", lambda *a, **k: built.append(1))
    want = f"robot.urdf = 'chain.urdf': {n} moving joints and {n + 1} links; at most 100 moving joints and 200 links"
    text = one_line(runner.invoke(app, ["info", "--urdf", "chain.urdf"]), 2)
    assert want in text, text
    raw = _raw()
    raw["robot"]["urdf"] = "chain.urdf"
    text = one_line(runner.invoke(app, ["run", str(_config(tmp_path, raw)), "-q", "-o", "x.h5"]), 2)
    assert want in text, text
    assert not built and not (tmp_path / "x.h5").exists()


def test_an_element_with_too_many_attributes_is_refused_before_pinocchio_builds_it(tmp_path, monkeypatch):
    """200 000 attributes on one <link> (2.3 MB, within the byte bound) kept urdfdom's attribute lookups busy for
    minutes inside Pinocchio's build, where no signal is acted on: a bound per element, checked on the XML first."""
    import pinocchio

    monkeypatch.chdir(tmp_path)
    text = _chain(2).replace('<link name="l1">', '<link name="l1" ' + " ".join(f'a{i}="1"' for i in range(200000))
                             + ">", 1)
    (tmp_path / "attrs.urdf").write_text(text)
    built = []
    monkeypatch.setattr(pinocchio, "buildModelFromXML", lambda *a, **k: built.append(1))
    out = one_line(runner.invoke(app, ["info", "--urdf", "attrs.urdf"]), 2)
    assert "robot.urdf = 'attrs.urdf': line 3: <link> has 200001 attributes; at most 64 per element are read" in out, out
    assert not built


@pytest.mark.parametrize("name", ["sh\noulder", " shoulder", "shoulder\t", "sho\x7fulder"])
def test_a_joint_name_that_cannot_name_a_csv_column_is_refused_when_the_model_is_built(tmp_path, name):
    """A moving joint's name names CSV columns (q_<joint>, u_<joint>): with a line break `export` wrote a header split
    over two lines that `learn` could not read back, and `learn FROM.h5` wrote such a feedforward; with spaces around
    it, only one reader refused it. Refused in one line when the arm is built (run, info alike)."""
    from xml.sax.saxutils import quoteattr

    src = (ROOT / "robots" / "two_link.urdf").read_text()
    attr = quoteattr(name).replace("\n", "&#10;").replace("\t", "&#9;")
    (tmp_path / "arm.urdf").write_text(src.replace('<joint name="shoulder"', f"<joint name={attr}", 1))
    out = one_line(runner.invoke(app, ["info", "--urdf", str(tmp_path / "arm.urdf")]), 2)
    assert f"joint name {name!r}: a moving joint's name names the CSV columns" in out, out
    raw = _raw()
    raw["robot"]["urdf"] = str(tmp_path / "arm.urdf")
    raw["robot"]["actuated"] = [name]
    out = one_line(runner.invoke(app, ["run", str(_config(tmp_path, raw)), "-q", "-o", str(tmp_path / "x.h5")]), 2)
    assert f"joint name {name!r}" in out and not (tmp_path / "x.h5").exists(), out


@pytest.mark.parametrize("attr, value, expect", [
    ("schema_version", "x", "attribute schema_version = 'x' is not an integer"),
    ("schema_version", 99, "schema_version = 99; this ilcrun reads versions 1, 2, 3"),
    ("kind", np.array([b"run", b"run"]), ("not a file written by ilcrun run", "root attribute kind = ")),
])
@pytest.mark.parametrize("command", ["rerun", "export", "learn", "codegen", "report"])
def test_root_attributes_of_the_wrong_type_or_version_are_one_line(setup, tmp_path, attr, value, expect, command):
    """schema_version 'x' gave rerun a traceback (int('x')), an array kind gave export, learn and codegen one (its
    truth value), schema 99 was read by export, learn, codegen and report: one line, exit 2, for each."""
    tmp, cfg, out, good = setup
    bad = tmp_path / "bad.h5"
    bad.write_bytes(out.read_bytes())
    with h5py.File(bad, "a") as f:
        f.attrs[attr] = value
    args = {"rerun": ["rerun", str(bad), "-o", str(tmp_path / "o.h5")],
            "export": ["export", str(bad), "-o", str(tmp_path / "x.csv")],
            "learn": ["learn", str(cfg), str(bad), "-o", str(tmp_path / "n.csv")],
            "codegen": ["codegen", str(bad), "-o", str(tmp_path / "c")],
            "report": ["report", str(bad), "-o", str(tmp_path / "rep")]}[command]
    text = one_line(runner.invoke(app, args), 2)
    assert any(e in text for e in ((expect,) if isinstance(expect, str) else expect)), text


# ------------------------------------------------------------------------------------------------ damaged run files
@pytest.mark.parametrize("member", ["q"] + [pytest.param(m, marks=pytest.mark.slow)
                                            for m in ("dq", "ddq", "u", "u_ff", "y")])
def test_a_run_file_with_a_deleted_member_as_the_learn_input_is_one_line(setup, tmp_path, member):
    tmp, cfg, out, good = setup
    bad = tmp_path / "damaged.h5"
    bad.write_bytes(out.read_bytes())
    with h5py.File(bad, "a") as f:
        del f[f"iterations/0002/{member}"]
    text = one_line(runner.invoke(app, ["learn", str(cfg), str(bad), "-o", str(tmp_path / "n.csv")]), 2)
    assert f"{bad}: /iterations/0002/{member}: missing (a trial of a run file holds q, dq, ddq, u, u_ff, y); the " \
           "file is damaged" in text, text
    assert not (tmp_path / "n.csv").exists()


# ------------------------------------------------------------------------------------------------ the run's reference
@pytest.mark.slow
def test_a_reference_file_edited_after_the_run_is_named_by_its_sha256(tmp_path, monkeypatch):
    """`learn CONFIG RUN.h5` measured the run's trial against the edited reference file (an RMS of 0.31 instead of
    0.055): the run's /reference/source sha256 is checked against the file the config reads now."""
    monkeypatch.chdir(tmp_path)
    t = np.linspace(0, 0.5, 51)
    _ref_csv(tmp_path / "ref.csv", t, {"y": 0.2 * np.sin(np.pi * t) ** 2})
    raw = _raw()
    raw["reference"] = {"kind": "file", "path": "ref.csv"}
    cfg = _config(tmp_path, raw)
    assert runner.invoke(app, ["run", str(cfg), "-o", "R.h5", "-q"]).exit_code == 0
    r = runner.invoke(app, ["learn", str(cfg), "R.h5", "-o", "a.csv", "-q"])
    assert r.exit_code == 0, r.output
    _ref_csv(tmp_path / "ref.csv", t, {"y": 0.4 * np.sin(np.pi * t) ** 2})
    text = one_line(runner.invoke(app, ["learn", str(cfg), "R.h5", "-o", "b.csv"]), 2)
    assert f"{cfg}: reference.path = 'ref.csv' has sha256" in text and "but R.h5 was run with a reference file of " \
           "sha256" in text and "the file changed after the run" in text, text
    assert not (tmp_path / "b.csv").exists()


# ------------------------------------------------------------------------------------------------ closed pipe
@pytest.mark.process
@pytest.mark.parametrize("args", [["info", "CONFIG"], ["info", "--urdf", "URDF"], ["info", "--urdf", "URDF", "--json"]])
def test_a_closed_stdout_pipe_ends_quietly_with_exit_0(tmp_path, args):
    """`ilcrun info CONFIG | head`: the reader goes away before ilcrun writes; exit 0 and nothing on stderr."""
    import subprocess
    import sys

    from conftest import ROOT

    raw = _raw()
    raw["robot"]["urdf"] = str(ROOT / "robots" / "two_link.urdf")
    cfg = _config(tmp_path, raw)
    args = [str(cfg) if a == "CONFIG" else str(ROOT / "robots" / "two_link.urdf") if a == "URDF" else a for a in args]
    p = subprocess.Popen([sys.executable, "-m", "ilcrun", *args], stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    p.stdout.close()   # no reader: every write to stdout fails with EPIPE
    err = p.stderr.read().decode()
    assert p.wait(timeout=120) == 0, err
    assert err == ""


# ---------------------------------------------------------------------------------------------- cluster, no shared disk
@pytest.fixture
def cluster(tmp_path):
    """`dask scheduler` and `dask worker` as separate processes, each in its own empty working folder."""
    import os
    import socket
    import subprocess
    import sys

    from conftest import ROOT

    distributed = pytest.importorskip("distributed")
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    addr = f"tcp://127.0.0.1:{port}"
    env = dict(os.environ, PYTHONPATH=str(ROOT), OMP_NUM_THREADS="1")
    procs, logs = [], []
    try:
        for name, args in (("scheduler", ["scheduler", "--host", "127.0.0.1", "--port", str(port)]),
                           ("worker", ["worker", addr, "--host", "127.0.0.1", "--nworkers", "2", "--nthreads", "1",
                                       "--memory-limit", "0"])):
            cwd = tmp_path / f"{name}_cwd"
            cwd.mkdir()
            logs.append(open(tmp_path / f"{name}.log", "w"))
            procs.append(subprocess.Popen([sys.executable, "-m", "dask", *args, "--no-dashboard"], cwd=cwd, env=env,
                                          stdout=logs[-1], stderr=subprocess.STDOUT))
        client = distributed.Client(addr, timeout=60)
        try:
            client.wait_for_workers(2, timeout=60)
        finally:
            client.close()
        yield addr
    finally:
        for p in reversed(procs):
            if p.poll() is None:
                p.terminate()
                try:
                    p.wait(10)
                except subprocess.TimeoutExpired:
                    p.kill()
                    p.wait()
        for f in logs:
            f.close()


def _file_sweep(folder):
    """A sweep whose points read two reference files (axis reference.path) and a URDF, all next to the base config."""
    from conftest import ROOT

    folder.mkdir()
    (folder / "arm.urdf").write_text((ROOT / "robots" / "two_link.urdf").read_text())
    t = np.linspace(0, 0.5, 51)
    _ref_csv(folder / "a.csv", t, {"y": 0.2 * np.sin(np.pi * t) ** 2})
    _ref_csv(folder / "b.csv", t, {"y": 0.3 * np.sin(np.pi * t) ** 2})
    raw = _raw()
    raw["robot"]["urdf"] = "arm.urdf"
    raw["reference"] = {"kind": "file", "path": "a.csv"}
    _config(folder, raw, "base.yaml")
    (folder / "sw.yaml").write_text(yaml.safe_dump({"base": "base.yaml", "axes": {
        "reference.path": ["a.csv", "b.csv"], "controller.epsilon": [0.3, 0.5]}}))
    return folder / "sw.yaml"


def test_dask_workers_without_the_clients_disk_get_every_file_a_point_needs(cluster, tmp_path):
    """Chunks carry the URDF and the reference files' bytes (checked by sha256): the client's folder is deleted before
    the chunks reach workers started in their own empty folders, and the records equal the local run's."""
    import shutil

    import distributed

    from ilcrun.sweep import load_sweep_spec, make_chunks, run_chunk

    sw = load_sweep_spec(_file_sweep(tmp_path / "client"))
    chunks = make_chunks(sw, sw.points, 1)
    local = [rec for ch in chunks for rec in run_chunk(ch)]
    shutil.rmtree(tmp_path / "client")   # "another machine": nothing of the client's disk is there
    client = distributed.Client(cluster, timeout=60)
    try:
        remote = [rec for recs in client.gather(client.map(run_chunk, chunks, pure=False)) for rec in recs]
    finally:
        client.close()
    assert len(remote) == len(local) == 4
    by_index = {r["index"]: r for r in remote}
    for rec in local:
        got = by_index[rec["index"]]
        assert got["status"] == rec["status"] == "complete", (got["message"], rec["message"])
        np.testing.assert_allclose(got["rms"], rec["rms"], rtol=1e-9, atol=0)
    assert by_index[0]["rms"][0] != by_index[1]["rms"][0]   # a.csv and b.csv (same epsilon) really differ


def test_shipped_file_bytes_are_checked_by_their_sha256(tmp_path):
    import shutil

    from ilcrun.errors import IlcrunError
    from ilcrun.sweep import load_sweep_spec, make_chunks, run_chunk

    sw = load_sweep_spec(_file_sweep(tmp_path / "client"))
    (chunk,) = make_chunks(sw, sw.points[:1], 1)
    key = next(k for k in chunk.files if k.endswith("a.csv"))
    digest, data, where = chunk.files[key]
    chunk.files[key] = (digest, data.replace(b"0.", b"1.", 1), where)
    shutil.rmtree(tmp_path / "client")
    with pytest.raises(IlcrunError, match=f"{where}: the reference bytes shipped to this worker do not match their "
                                          f"sha256 {digest}"):
        run_chunk(chunk)


@pytest.mark.slow
def test_resume_sees_an_edit_of_any_reference_file_the_points_read(tmp_path, monkeypatch):
    """An axis reference.path: editing the second file (not the base config's) is refused by --resume."""
    monkeypatch.chdir(tmp_path)
    sw = _file_sweep(tmp_path / "client")
    out = tmp_path / "S.h5"
    r = runner.invoke(app, ["sweep", str(sw), "-o", str(out), "-q"])
    assert r.exit_code == 0, r.output
    r = runner.invoke(app, ["sweep", str(sw), "-o", str(out), "-q", "--resume"])
    assert r.exit_code == 0, r.output
    b = tmp_path / "client" / "b.csv"
    b.write_text(b.read_text().replace("0.3", "0.31", 1) if "0.3" in b.read_text() else b.read_text() + "# edited\n")
    t = np.linspace(0, 0.5, 51)
    _ref_csv(b, t, {"y": 0.35 * np.sin(np.pi * t) ** 2})
    text = one_line(runner.invoke(app, ["sweep", str(sw), "-o", str(out), "-q", "--resume"]), 2)
    assert "--resume: one of the reference files the points read" in text and "b.csv" in text, text


def test_sweep_on_a_cluster_of_other_folders_gives_the_local_table(cluster, tmp_path, monkeypatch):
    """`ilcrun sweep sw.yaml --scheduler ...` from the client's folder (relative names: base.yaml, arm.urdf, a.csv,
    b.csv), workers in their own folders where none of these names exist: the table equals the local one."""
    from ilcrun.results.sweep_readers import read_table

    _file_sweep(tmp_path / "client")
    monkeypatch.chdir(tmp_path / "client")
    r = runner.invoke(app, ["sweep", "sw.yaml", "-o", "local.h5", "--workers", "1", "-q"])
    assert r.exit_code == 0, r.output
    r = runner.invoke(app, ["sweep", "sw.yaml", "-o", "dask.h5", "--scheduler", cluster, "--chunk", "1", "-q"])
    assert r.exit_code == 0, r.output
    a, _ = read_table(tmp_path / "client" / "local.h5")
    b, _ = read_table(tmp_path / "client" / "dask.h5")
    assert list(a["status"]) == list(b["status"]) == [b"complete"] * 4
    np.testing.assert_allclose(b["final_rms"], a["final_rms"], rtol=1e-9, atol=0)


@pytest.mark.parametrize("value", ["1e300", "1.0e+300", "2**900"])
def test_finite_but_extreme_gain_names_its_field(tmp_path, value):
    """A pd gain of 1e300 (finite, positive: valid by its own rule) breaks the build's linear algebra on the soft
    two-link arm (its quasi-static path under the pd law): the one line names the field and the value, exit 2, no
    traceback, no file."""
    from pathlib import Path

    cfg = Path(__file__).resolve().parents[1] / "configs" / "beyond" / "soft_two_link.yaml"
    r = runner.invoke(app, ["run", str(cfg), "-q", "-o", str(tmp_path / "r.h5"), "--set", "controller.feedback.kind=pd",
                            "--set", f"controller.feedback.kp={value}"])
    out = " ".join(r.output.split())
    assert r.exit_code == 2 and "Traceback" not in r.output, r.output
    assert "the most extreme: controller.feedback.kp = " in out and ("e+300" in out or "e+270" in out), r.output
    assert not (tmp_path / "r.h5").exists()


@pytest.mark.parametrize("path,value", [("safety.enabled", "yes"), ("evaluation", "no"),
                                        ("controller.feedback.enabled", "true"), ("simulation.jit", "1")])
def test_quoted_booleans_are_refused_in_one_line(tmp_path, path, value):
    """A quoted 'yes' is a string: a boolean field refuses it (pydantic's lax mode read 'yes' and '1' as true)."""
    raw = short_raw()
    cur = raw
    *head, last = path.split(".")
    for k in head:
        cur = cur.setdefault(k, {})
    cur[last] = value
    cfg = tmp_path / "c.yaml"
    cfg.write_text(yaml.safe_dump(raw, sort_keys=False))
    assert f"{last}: '{value}'" in cfg.read_text()  # written quoted: a string in the file
    r = runner.invoke(app, ["run", str(cfg), "-q", "-o", str(tmp_path / "r.h5")])
    assert r.exit_code == 2 and len(r.output.strip().splitlines()) == 1, r.output
    assert f"{path} = '{value}': must be true or false" in r.output, r.output
    assert not (tmp_path / "r.h5").exists()


def test_tune_refuses_an_initial_state_beyond_the_divergence_bound_as_certify_does(tmp_path):
    """q0 = [1e10, 0]: certify and info say it is bad input (exit 2); tune searched and ended naming no feedback
    scale that stabilises (exit 1). The same line as certify's now, and no YAML."""
    raw = _raw(q0=[1e10, 0.0])
    cfg = _config(tmp_path, raw)
    want = "|q0| of joint 'shoulder' exceeds divergence.q_max = 100: every trial would diverge at t = 0"
    for args in (["certify", str(cfg)], ["tune", str(cfg), "-q", "-o", str(tmp_path / "t.yaml")]):
        text = one_line(runner.invoke(app, args), 2)
        assert want in text, (args[0], text)
    assert not (tmp_path / "t.yaml").exists()


def test_tune_names_an_effort_limit_below_the_holding_input_at_once(tmp_path):
    """robot.effort_limits = [0.5] below the 2.27 N m that holds y_f: no law of any kind can hold the target. tune
    searched the whole family (73 s with --budget 5) and ended naming other causes (with -q the limit was not named);
    it ends at once on the diagnosis's line, exit 1, no YAML."""
    cfg = ROOT / "configs" / "two_link.yaml"
    out = tmp_path / "t.yaml"
    text = one_line(runner.invoke(app, ["tune", str(cfg), "--set", "robot.effort_limits=[0.5]", "-q", "-o", str(out)]),
                    1)
    assert "no law can do it: the static input holding y_f = 1.57 is 2.27 N m but the input limit " \
        "(robot.effort_limits) is 0.5 N m" in text, text
    assert not out.exists()


def test_continue_of_a_file_whose_config_does_not_describe_its_trials_is_one_line(setup, tmp_path):
    """/config_resolved edited (horizon doubled) under trials of the original grid: continue ended in a broadcast
    traceback inside the compiled step and left a run folder; one line now, nothing left."""
    import json

    tmp, cfg, out, good = setup
    bad = tmp_path / "edited.h5"
    bad.write_bytes(out.read_bytes())
    with h5py.File(bad, "a") as f:
        resolved = json.loads(f["config_resolved"][()])
        resolved["horizon"] = 2 * float(resolved["horizon"])
        del f["config_resolved"]
        f["config_resolved"] = json.dumps(resolved)
    text = one_line(runner.invoke(app, ["continue", str(bad), "-n", "1", "-o", str(tmp_path / "c.h5")]), 2)
    assert "damaged result file: /iterations/0000 has" in text and "the stored config does not describe" in text, text
    assert sorted(p.name for p in tmp_path.iterdir()) == ["edited.h5"]


@pytest.mark.parametrize("damage, expect", [
    (lambda f: f.__delitem__("iterations"), "/iterations: missing in a complete run"),
    (lambda f: f.move("iterations/0001", "iterations/abc"), "/iterations: holds 0000, 0002, abc; ilcrun writes"),
    (lambda f: f.move("iterations/0001", "iterations/0007"), "/iterations: holds 0000, 0002, 0007; ilcrun writes"),
], ids=["no-iterations", "renamed", "gap"])
def test_a_run_file_without_its_trials_or_with_renamed_trials_is_damaged_for_every_reader(setup, tmp_path, damage,
                                                                                          expect):
    """report of a complete run with /iterations deleted wrote five figures (exit 0); /iterations/0002 renamed to
    abc or 0007 was read as 'trial 2': the layout check every reader uses names the member."""
    tmp, cfg, out, good = setup
    bad = tmp_path / "bad.h5"
    bad.write_bytes(out.read_bytes())
    with h5py.File(bad, "a") as f:
        damage(f)
    for args in (["report", str(bad), "-o", str(tmp_path / "rep")], ["export", str(bad), "-o", str(tmp_path / "x.csv")],
                 ["learn", str(cfg), str(bad), "-o", str(tmp_path / "n.csv")]):
        text = one_line(runner.invoke(app, args), 2)
        assert f"{bad}: damaged result file: {expect}" in text, (args[0], text)
    assert not (tmp_path / "rep").exists()


@pytest.mark.parametrize("command", [["run"], ["info"], ["tune"], ["info", "--urdf"], ["run", "urdf"]])
def test_a_binary_file_where_a_text_file_is_read_is_named(setup, tmp_path, command):
    """An HDF5 result file given as the config (or as --urdf, or as robot.urdf) was 'cannot read:
    UnicodeDecodeError'; it is named as an HDF5 file, and another binary file as not UTF-8 text with the offset."""
    tmp, cfg, out, good = setup
    if command == ["run", "urdf"]:
        raw = _raw()
        raw["robot"]["urdf"] = str(out)
        args = ["run", str(_config(tmp_path, raw, "u.yaml")), "-q", "-o", str(tmp_path / "x.h5")]
    else:
        args = [*command, str(out)]
    text = one_line(runner.invoke(app, args), 2)
    assert "is an HDF5 file (an ilcrun result or sweep file?), not a text file" in text, text
    junk = tmp_path / "junk.yaml"
    junk.write_bytes(b"a: 1\n\xff\xfe")
    text = one_line(runner.invoke(app, ["run", str(junk)]), 2)
    assert f"{junk}: is not UTF-8 text (byte 0xff at offset 5): a binary file?" in text, text


def test_a_run_whose_arrays_would_not_fit_is_refused_up_front(setup, tmp_path):
    """20000 trials of the two-link arm at 2001 samples are 4e7 samples, under the 1e8 work bound: the run held 5.5
    GB of arrays and wrote over 7 GB. The arrays a run keeps are bounded too (4 GB by default): `run` and
    `continue` refuse in one line naming the estimate, before any trial; an explicit --max-work lifts it."""
    from ilcrun.config import check_memory, rollout_bytes_per_sample
    from ilcrun.errors import ConfigError

    tmp, cfg, out, good = setup
    raw = _raw(iterations=20000, horizon=20.0)
    big = _config(tmp_path, raw, "big.yaml")
    text = one_line(runner.invoke(app, ["run", str(big), "-q", "-o", str(tmp_path / "b.h5")]), 2)
    need = 20000 * 2001 * rollout_bytes_per_sample(2, 1, 1) / 1e9
    assert (f"(iterations + evaluation) x samples = 4e+07 simulated samples of 2 joints, 1 inputs, 1 outputs keep "
            f"about {need:.3g} GB of arrays in memory") in text, text
    assert "at most 4 GB by default" in text and "--max-work N" in text
    assert not (tmp_path / "b.h5").exists() and not list(tmp_path.glob(".b.h5.*"))
    raw = _raw(iterations=1, horizon=20.0)
    raw["evaluation"] = False
    one = tmp_path / "one.h5"
    r = runner.invoke(app, ["run", str(_config(tmp_path, raw, "one.yaml")), "-q", "-o", str(one)])
    assert r.exit_code == 0, r.output
    text = one_line(runner.invoke(app, ["continue", str(one), "-n", "20000", "-o", str(tmp_path / "c.h5")]), 2)
    assert "continue -n 20000: (stored + new iterations + evaluation) x samples = 1 + 20000 + 0 x 2001" in text, text
    assert "GB of arrays in memory" in text and not (tmp_path / "c.h5").exists(), text
    check_memory(4e7, 2, 1, 1, 1e9, "x", "y")   # the user sized the run: no memory bound
    with pytest.raises(ConfigError):
        check_memory(4e7, 2, 1, 1, None, "x", "y")


@pytest.mark.parametrize("damage,why", [
    ("garbage", "/config_resolved: is not valid JSON"),
    ("list", "/config_resolved: holds JSON list, not an object"),
    ("missing", "/config_resolved: missing"),
])
def test_continue_and_certify_of_a_file_without_a_readable_config_name_it(setup, tmp_path, damage, why):
    """A missing or unreadable /config_resolved was reported as "/config_resolved iterations = None but /iterations
    holds 3 trials" by continue and certify; now as the damaged member, as export, rerun and codegen say."""
    import shutil

    tmp, cfg, out, good = setup
    bad = tmp_path / "bad.h5"
    shutil.copy(out, bad)
    with h5py.File(bad, "r+") as f:
        del f["config_resolved"]
        if damage != "missing":
            f["config_resolved"] = "{not json" if damage == "garbage" else "[1, 2]"
    for command, args in (("continue", ["continue", str(bad), "-n", "1", "-o", str(tmp_path / "c.h5")]),
                          ("certify", ["certify", str(bad)])):
        text = one_line(runner.invoke(app, args), 2)
        assert f"{bad}: damaged result file: {why} ({command} rebuilds the experiment from the stored config)" \
            in text, text


def test_certify_of_a_file_with_an_absurd_grid_speaks_of_certify(setup, tmp_path):
    """certify RESULT.h5 whose stored horizon is 1e9 s said "continue -n 1: ... --max-work N" (certify has no such
    option, and nothing was continued); now the grid against the bound on one rollout's steps."""
    import json
    import shutil

    tmp, cfg, out, good = setup
    bad = tmp_path / "bad.h5"
    shutil.copy(out, bad)
    with h5py.File(bad, "r+") as f:
        d = json.loads(f["config_resolved"][()])
        d["horizon"] = 1e9
        del f["config_resolved"]
        f["config_resolved"] = json.dumps(d)
    text = one_line(runner.invoke(app, ["certify", str(bad)]), 2)
    assert f"{bad}: /config_resolved: horizon / dt = 1000000000.0 / 0.01 = 1e+11 steps; at most 1e+07" in text, text
    assert "continue" not in text and "--max-work" not in text


def _prismatic_pair(tmp_path):
    """Two prismatic joints in series along y (gravity along z), the first actuated, the output y = q1 + q2: the
    input reaches y only through the spring, D = J M^-1 S = [1 1] M^-1 [1 0]^T = 0 at every state."""
    parts = ['<?xml version="1.0"?>', '<robot name="pair">', '<link name="base"/>']
    for i in range(2):
        parts.append(f'<link name="l{i}"><inertial><origin xyz="0 0 -0.05"/><mass value="0.55"/><inertia ixx="0.01" '
                     'iyy="0.01" izz="0.01" ixy="0" ixz="0" iyz="0"/></inertial></link>')
        parts.append(f'<joint name="j{i}" type="prismatic"><parent link="{"base" if i == 0 else "l0"}"/><child '
                     f'link="l{i}"/><origin xyz="0 0 -0.1"/><axis xyz="0 1 0"/><limit lower="-10" upper="10" '
                     'effort="100" velocity="100"/></joint>')
    (tmp_path / "pair.urdf").write_text("\n".join(parts + ["</robot>"]) + "\n")
    raw = _raw()
    raw["robot"].update(urdf=str(tmp_path / "pair.urdf"), actuated=["j0"])
    raw["robot"].pop("effort_limits", None)
    return raw


@pytest.mark.parametrize("gain_rule", ["kappa", "paper"])
def test_an_output_the_input_does_not_reach_is_a_verdict_naming_assumption_1(tmp_path, gain_rule):
    """D(x) = 0 at every state (prismatic pair, output their sum): certify and run with the kappa rule said "the
    experiment cannot be built, its linear algebra fails ... numbers too extreme" (exit 2) and info raised no
    problem. Now certify and run end on the verdict (exit 1) naming Assumption 1 and D(x0)'s singular values, and
    info lists it as a problem (exit 0)."""
    raw = _prismatic_pair(tmp_path)
    raw["controller"]["gain_rule"] = gain_rule
    cfg = _config(tmp_path, raw, "pair.yaml")
    want = "Assumption 1 fails at the start: D(x0) = J M^-1 S at q0 = [0.0, 0.0] is singular (singular values 0)"
    r = runner.invoke(app, ["certify", str(cfg)])
    assert r.exit_code == 1 and want in " ".join(r.output.split()), r.output
    assert "too extreme" not in r.output and "Traceback" not in r.output
    r = runner.invoke(app, ["info", str(cfg)])
    assert r.exit_code == 0 and f"problem: {want}" in " ".join(r.output.split()), r.output
    if gain_rule == "kappa":
        r = runner.invoke(app, ["run", str(cfg), "-q", "-o", str(tmp_path / "x.h5")])
        assert r.exit_code == 1 and want in " ".join(r.output.split()), r.output


@pytest.mark.parametrize("value,want", [("[1e-3]", "needs exactly 3 values, 1 given"),
                                        ("[1e-3, 1e-3, 1e-3, 1e-3]", "needs exactly 3 values, 4 given")])
def test_a_list_of_the_wrong_length_says_what_its_items_are(tmp_path, value, want):
    """--set noise.std=[1e200] was pydantic's "List should have at least 3 items after validation, not 1": the line
    says how many values the field takes and what they are (its schema description)."""
    cfg = _config(tmp_path, _raw(), "n.yaml")
    text = one_line(runner.invoke(app, ["run", str(cfg), "--set", f"noise.std={value}"]), 2)
    assert f"noise.std = " in text and want in text and "Standard deviations for [y, y', y'']" in text, text
    assert "List should have" not in text


def _two_joint_chain(tmp_path, name, joint_type="revolute", cycle=False):
    parts = ['<?xml version="1.0"?>', '<robot name="c">', '<link name="base"/>']
    for i in range(2):
        parts.append(f'<link name="l{i}"><inertial><origin xyz="0 0 -0.05"/><mass value="0.5"/><inertia ixx="0.01" '
                     'iyy="0.01" izz="0.01" ixy="0" ixz="0" iyz="0"/></inertial></link>')
        jt = joint_type if i == 0 else "revolute"
        parts.append(f'<joint name="j{i}" type="{jt}"><parent link="{"base" if i == 0 else "l0"}"/><child '
                     f'link="l{i}"/><origin xyz="0 0 -0.1"/><axis xyz="0 1 0"/><limit lower="-3" upper="3" '
                     'effort="10" velocity="10"/></joint>')
    if cycle:  # a second parent for l0
        parts.append('<joint name="jx" type="revolute"><parent link="l1"/><child link="l0"/><axis xyz="0 1 0"/>'
                     '<limit lower="-3" upper="3" effort="10" velocity="10"/></joint>')
    (tmp_path / name).write_text("\n".join(parts + ["</robot>"]) + "\n")
    raw = _raw()
    raw["robot"].update(urdf=str(tmp_path / name), actuated=["j0"])
    return _config(tmp_path, raw, name.replace(".urdf", ".yaml"))


@pytest.mark.parametrize("joint_type,pattern", [
    ("floating", "is JointModelFreeFlyer with nq=7, nv=6; only 1-dof joints are supported (a floating or planar"),
    ("planar", "is JointModelPlanar with nq=4, nv=3; only 1-dof joints are supported (a floating or planar"),
    ("continuous", "nq=2, nv=1; only 1-dof joints are supported (use 'revolute' with wide limits instead of "
                   "'continuous')"),
])
def test_a_joint_of_more_than_one_dof_gets_the_hint_of_its_kind(tmp_path, joint_type, pattern):
    """A floating or planar joint got the hint about 'continuous' joints."""
    cfg = _two_joint_chain(tmp_path, f"{joint_type}.urdf", joint_type)
    text = one_line(runner.invoke(app, ["info", str(cfg)]), 2)
    assert pattern in text, text


def test_a_link_with_two_parent_joints_is_named(tmp_path):
    """A closed chain (a link the child of two joints) was Pinocchio's "Model does not have any body named l0"."""
    cfg = _two_joint_chain(tmp_path, "cycle.urdf", cycle=True)
    for args in (["info", str(cfg)], ["info", "--urdf", str(tmp_path / "cycle.urdf")]):
        text = one_line(runner.invoke(app, args), 2)
        assert "link 'l0' is the child of joints 'j0' and 'jx': a URDF is a tree" in text, text


@pytest.mark.parametrize("limit", [1e300, 1e10])
def test_a_huge_input_limit_keeps_the_compiled_step(tmp_path, limit):
    """robot.effort_limits = [1e300] with simulation.backend = casadi: the compiled step's check drew inputs of
    1.5 x the limit, overflowed, and fell back to Pinocchio ("differs from the Pinocchio step by inf"); [1e10] gave
    a difference of 1e-5 from inputs of 1e10 N m. The check's inputs are capped: the compiled step is used."""
    raw = _raw(**{"simulation.backend": "casadi", "robot.effort_limits": [limit], "iterations": 1})
    cfg = _config(tmp_path, raw, "lim.yaml")
    r = runner.invoke(app, ["run", str(cfg), "-q", "-o", str(tmp_path / "x.h5")])
    assert r.exit_code == 0 and "compiled step" not in r.output, r.output
    with h5py.File(tmp_path / "x.h5", "r") as f:
        assert f["law"].attrs["backend"] == "casadi"
