"""The shipped example configs: listed, copied without clobbering, and runnable from any folder."""

from __future__ import annotations

import yaml
from typer.testing import CliRunner

from ilcrun.cli import app
from ilcrun.config import load_config
from ilcrun.config.examples import EXAMPLES_DIR, copy_examples, examples

runner = CliRunner()


def test_every_example_is_listed_and_loads():
    names = {ex.name for ex in examples()}
    assert {"two_link.yaml", "three_link.yaml", "compare/paper_law.yaml"} <= names
    for ex in examples():
        if ex.name.startswith("sweeps/"):
            continue
        load_config(ex.path)  # validates, and resolves the URDF it names


def test_examples_command_lists_them():
    res = runner.invoke(app, ["examples"])
    assert res.exit_code == 0, res.output
    assert "compare/paper_law.yaml" in res.output and str(EXAMPLES_DIR) in res.output


def test_a_copy_runs_from_another_folder_and_a_second_copy_clobbers_nothing(tmp_path, monkeypatch):
    dest = tmp_path / "mine"
    res = runner.invoke(app, ["examples", "--copy", str(dest)])
    assert res.exit_code == 0, res.output
    cfg = dest / "compare" / "paper_law.yaml"
    assert yaml.safe_load(cfg.read_text())["robot"]["urdf"] == "two_link.urdf"  # a shipped arm, not a checkout path
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    monkeypatch.chdir(elsewhere)
    res = runner.invoke(app, ["run", str(cfg), "-q", "-o", "r.h5", "--set", "horizon=0.4", "--set", "dt=0.01",
                              "--set", "iterations=1", "--set", "reference.tf=0.3", "--set", "disturbances=[]"])
    assert res.exit_code == 0, res.output
    assert (elsewhere / "r.h5").is_file()
    before = cfg.read_text()
    cfg.write_text(before + "# my edit\n")
    res = runner.invoke(app, ["examples", "--copy", str(dest)])
    assert res.exit_code == 2 and "exists" in res.output and "nothing was copied" in res.output
    assert cfg.read_text().endswith("# my edit\n")


def test_copy_into_a_file_is_one_line(tmp_path):
    f = tmp_path / "file"
    f.write_text("x")
    try:
        copy_examples(f)
    except Exception as exc:  # noqa: BLE001
        assert "not a folder" in str(exc)
    else:
        raise AssertionError("copied into a file")
