"""The docs cannot drift: the Sphinx site builds with warnings as errors, and every ``ilcrun`` command of the
tutorials runs (in order, per page, in a fresh folder) and exits 0."""

from __future__ import annotations

import re
import shlex
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
from typer.testing import CliRunner

from ilcrun.cli import app

ROOT = Path(__file__).resolve().parent.parent
DOCS = ROOT / "docs"
TUTORIALS = DOCS / "tutorials"

# Short horizons for the paper's case (10 s at 1 ms, ten trials in the pages): fewer trials on a coarser grid.
# The own-arm tutorial's config is short already. Added to every command that takes --set.
SHORT = {"first-run.md": ["--set", "iterations=2", "--set", "dt=0.005"],
         "paper-case.md": ["--set", "iterations=2", "--set", "dt=0.005"],
         "own-arm.md": []}
TAKES_SET = {"run", "certify", "tune", "learn", "info"}


def tutorial_commands(page: Path) -> list[list[str]]:
    """The argument lists of every line starting with ``ilcrun `` in the page's ```bash blocks, in order."""
    blocks = re.findall(r"^```bash\n(.*?)^```", page.read_text(), flags=re.S | re.M)
    return [shlex.split(line, comments=True)[1:] for block in blocks for line in block.splitlines()
            if line.startswith("ilcrun ")]


def test_every_tutorial_has_commands_and_short_settings():
    pages = sorted(p.name for p in TUTORIALS.glob("*.md"))
    assert pages == sorted(SHORT), pages
    for name in pages:
        assert tutorial_commands(TUTORIALS / name), f"{name}: no ```bash block with an ilcrun command"
    steps = [c[0] for c in tutorial_commands(TUTORIALS / "own-arm.md")]
    assert [s for s in ("info", "certify", "tune", "run", "report", "learn") if s not in steps] == [], steps


@pytest.mark.slow
@pytest.mark.parametrize("name", sorted(SHORT))
def test_tutorial_commands_run(name, tmp_path, monkeypatch):
    """Every ilcrun command of the tutorial page, in order, in a fresh folder holding what the page starts from
    (the own-arm URDF and config; the shipped configs for the paper's case), exits 0."""
    if name == "own-arm.md":
        for f in ("my_arm.urdf", "my_arm.yaml"):
            shutil.copy(TUTORIALS / f, tmp_path / f)
    elif name == "paper-case.md":
        shutil.copytree(ROOT / "configs", tmp_path / "configs")
    monkeypatch.chdir(tmp_path)
    runner = CliRunner()
    for args in tutorial_commands(TUTORIALS / name):
        extra = SHORT[name] if args[0] in TAKES_SET and "--urdf" not in args else []
        r = runner.invoke(app, args + extra)
        assert r.exit_code == 0, f"{name}: ilcrun {shlex.join(args + extra)} -> exit {r.exit_code}\n{r.output[-3000:]}"


@pytest.mark.slow
@pytest.mark.process
def test_docs_build_with_warnings_as_errors(tmp_path):
    """``sphinx-build -W`` (warnings are errors) of docs/, offline, into a temporary folder."""
    for mod in ("sphinx", "myst_parser", "furo", "sphinxcontrib.typer", "sphinxcontrib.autodoc_pydantic"):
        pytest.importorskip(mod)
    r = subprocess.run([sys.executable, "-m", "sphinx", "-W", "--keep-going", "-q", "-b", "html", str(DOCS),
                        str(tmp_path / "html"), "-d", str(tmp_path / "doctrees")],
                       capture_output=True, text=True, timeout=900, cwd=ROOT)
    assert r.returncode == 0, (r.stdout + r.stderr)[-4000:]
    assert (tmp_path / "html" / "tutorials" / "own-arm.html").is_file()
    assert "max-work" in (tmp_path / "html" / "reference" / "cli.html").read_text()


def _bench_module(name: str):
    import importlib.util

    spec = importlib.util.spec_from_file_location(name, ROOT / "benchmarks" / f"{name}.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


@pytest.mark.slow
@pytest.mark.process
def test_console_excerpts_of_readme_and_first_run_are_current():
    """The console output shown in the README's quick start and the first-run tutorial is what ``ilcrun certify`` and
    ``ilcrun run configs/two_link.yaml`` print now (benchmarks/console_excerpts.py; wall times aside)."""
    mod = _bench_module("console_excerpts")
    new = mod.outputs()
    for rel, names in mod.FILES.items():
        text = (ROOT / rel).read_text()
        for n in names:
            assert mod.comparable(mod._blocks(text, n), n) == mod.comparable(new[n], n), (
                f"{rel}: console block {n} is out of date; run python benchmarks/console_excerpts.py")


def test_result_tables_of_readme_and_docs_are_current():
    """Every results table of the README and the docs pages (the certificate's predicted vs observed final RMS, the
    rules compared, the reproduction of the paper, the controller's timing) is what benchmarks/doc_tables.py renders
    from benchmarks/results/*.json now (it reads JSON only: no run)."""
    mod = _bench_module("doc_tables")
    assert mod.stale() == [], "run python benchmarks/doc_tables.py"
    readme = (ROOT / "README.md").read_text()
    table = mod.block(readme, "certificate-prediction").splitlines()
    assert len(table) >= 2 + 6, "the README's certificate table has fewer than six cases"


def test_result_tables_check_detects_an_edited_cell(tmp_path, monkeypatch):
    """The check fails when a rendered table is edited by hand (one number changed) or its markers are lost."""
    mod = _bench_module("doc_tables")
    page = tmp_path / "README.md"
    text = (ROOT / "README.md").read_text()
    block = mod.block(text, "certificate-prediction")
    row = block.splitlines()[2]
    cell = row.split("|")[3]
    edited = row.replace(cell, cell.replace(cell.strip(), cell.strip() + "1"), 1)
    page.write_text(text.replace(row, edited))
    monkeypatch.setattr(mod, "ROOT", tmp_path)
    monkeypatch.setattr(mod, "FILES", {"README.md": ("certificate-prediction",)})
    assert mod.stale() == ["README.md: certificate-prediction"]
    page.write_text(text.replace(mod.end_marker("certificate-prediction"), ""))
    assert mod.stale() == ["README.md: certificate-prediction (no markers)"]
