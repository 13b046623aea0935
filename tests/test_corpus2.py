"""The second hostile corpus (issue 25): each class of misuse fails in one line naming the file, the field, the
value and what is allowed (exit 2 for bad input, 1 for a verdict), or works; nothing finished is dropped."""

from __future__ import annotations

import h5py
import numpy as np
import pytest
import yaml
from conftest import short_raw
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
def test_certifying_a_trial_with_huge_positions_is_a_one_line_verdict(setup, tmp_path):
    tmp, cfg, out, good = setup
    bad = tmp_path / "huge.csv"
    lines = good.read_text().splitlines()
    k = lines[0].split(",").index("q_elbow")
    bad.write_text("\n".join([lines[0]] + [",".join(c if i != k else "1e10" for i, c in enumerate(ln.split(",")))
                                          for ln in lines[1:]]) + "\n")
    r = runner.invoke(app, ["learn", str(cfg), str(bad), "--certify", "-o", str(tmp_path / "n.csv")])
    assert "Traceback" not in r.output and r.exception is None or isinstance(r.exception, SystemExit), repr(r.exception)
    assert r.exit_code == 1, r.output
    text = " ".join(r.output.split())
    assert f"certificate about {bad}: not certified: the trial map about {bad} is not computable (" in text, text
    assert (tmp_path / "n.csv").is_file()   # the update itself is written; the verdict is about learning


def test_input_limits_saturating_every_sample_certify_without_a_traceback(tmp_path, monkeypatch):
    """ARPACK's "starting vector is zero" (T v0 = 0 when every sample is saturated) is not a traceback: the spectral
    radius is estimated from the growth of ||T^j||, and `run` writes its result."""
    monkeypatch.chdir(tmp_path)
    raw = _raw(**{"robot.effort_limits": [1e-3], "controller.qfilter": {"order": 2, "cutoff": 5.0, "apply": "input"}})
    cfg = _config(tmp_path, raw)
    r = runner.invoke(app, ["run", str(cfg), "-o", "out.h5", "-q"])
    assert r.exit_code == 0 and r.exception is None, (r.output, repr(r.exception))
    with h5py.File(tmp_path / "out.h5", "r") as f:
        assert f.attrs["status"] == "complete"
