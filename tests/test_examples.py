"""The shipped example configs: listed, copied without clobbering, and runnable from any folder."""

from __future__ import annotations

import re
from pathlib import Path

import yaml
from typer.testing import CliRunner

from ilcrun.cli import app
from ilcrun.config import load_config
from ilcrun.config.examples import EXAMPLES_DIR, copy_examples, examples

ROOT = Path(__file__).resolve().parent.parent

runner = CliRunner()


def test_every_example_is_listed_and_loads():
    names = {ex.name for ex in examples()}
    assert {"two_link.yaml", "three_link.yaml", "compare/paper_law.yaml"} <= names
    for ex in examples():
        if ex.name.startswith("sweeps/"):
            continue
        load_config(ex.path)  # validates, and resolves the URDF it names
        # what an example names is shipped with it: beside it or a shipped arm, never a path out of the package
        # (``../../robots/two_link.urdf`` resolved only in a checkout, whose robots/ links to ilcrun/robots)
        raw = yaml.safe_load(ex.path.read_text())
        named = [raw["robot"]["urdf"], (raw.get("reference") or {}).get("path")]
        assert not [x for x in named if x and (".." in Path(x).parts or Path(x).is_absolute())], (ex.name, named)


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


# ------------------------------------------------------------------------------------------- no stale numbers
# A measured figure typed into a config comment goes stale (issue 23, item 6): the comments state what to run.
_MEASURED = re.compile(
    r"(\bRMS|spectral radius|\bgrowth|\brho\b|\|\|K - K_fb\|\|(_2)?|det D|condition number|singular value|"
    r"\bpoles?\b|\bsags\b|bends to|levels off at|Gamma_fb\s*=\s*-)"
    r"\s*(=|of|at|is|in|to|from|:|\()?\s*[-+]?\[?\d", re.I)


def _comment_text(path: Path) -> str:
    """The comments of a YAML file (the header and the end-of-line ones) as one line of text."""
    out = []
    for line in path.read_text().splitlines():
        if "#" in line:
            out.append(line.split("#", 1)[1].strip())
    return " ".join(out)


def _shipped_configs() -> list[Path]:
    return sorted(p for p in (ROOT / "configs").rglob("*.yaml"))


def test_no_measured_figure_is_typed_into_a_config_comment():
    bad = {p.relative_to(ROOT).as_posix(): m.group(0) for p in _shipped_configs()
           for m in [_MEASURED.search(_comment_text(p))] if m}
    assert bad == {}, f"measured figures typed into config comments (state the command instead): {bad}"


def test_the_check_catches_the_figures_it_is_for():
    for text in ("certificate converges (spectral radius 0.83, growth 1.3)", "Result: RMS 0.0149 -> 0.0034 rad",
                 "the kappa rule picks Gamma_fb = -0.146 (||K - K_fb|| = 1.98 <= 2)", "a closed-loop pole at -215 1/s"):
        assert _MEASURED.search(text), text
    assert not _MEASURED.search("RMS <= 0.002 rad at the 10th iteration (the paper's claim)")


def test_every_config_that_explains_its_figures_names_the_command_that_measures_them():
    for p in _shipped_configs():
        header = [ln for ln in p.read_text().splitlines() if ln.startswith("#")]
        if len(header) < 8:  # a short header states no figure
            continue
        rel = p.relative_to(ROOT).as_posix()
        assert f"ilcrun certify {rel}" in "\n".join(header) or f"ilcrun run {rel}" in "\n".join(header), rel
