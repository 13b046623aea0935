"""Fixed costs that a user pays before any work: ``ilcrun --help`` and a one-line bad-input error must not import
the numerical stack (numpy, scipy, Pinocchio, CasADi, h5py, matplotlib, Dask). An import-graph check in a fresh
interpreter, not a timed test: the timings are measured by ``benchmarks/bench_fixed_costs.py``."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest
from conftest import cli_probe

ROOT = Path(__file__).resolve().parents[1]
HEAVY = ("numpy", "scipy", "pinocchio", "casadi", "h5py", "matplotlib", "dask")

# after the command: which heavy top-level packages, and which modules, the process imported
_REPORT = f"""
probe = {{"imported": sorted(m for m in {HEAVY!r} if m in sys.modules), "modules": sorted(sys.modules)}}
"""
# the variables with which rich writes styles to a stream that is not a terminal
RICH_ENV = ("FORCE_COLOR", "TTY_COMPATIBLE", "TTY_INTERACTIVE", "JUPYTER_COLUMNS", "JUPYTER_LINES")


def _probe(args: list[str], cwd: Path, **extra_env: str) -> dict:
    env = {k: v for k, v in os.environ.items() if k not in RICH_ENV}
    env.update(extra_env)
    out, proc = cli_probe(args, cwd, _REPORT, env=env, timeout=120)
    out["stderr"] = proc.stderr
    out["stdout"] = "\n".join(ln for ln in proc.stdout.splitlines() if not ln.startswith("PROBE "))
    return out


@pytest.mark.process
@pytest.mark.parametrize("args, code, message", [
    (["--help"], 0, ""),
    (["run", "--help"], 0, ""),
    (["run", "bad.yaml"], 2, "bad.yaml: robot.actuated: required field is missing"),
    (["certify", "bad.yaml"], 2, "robot.actuated"),
    (["tune", "bad.yaml"], 2, "robot.actuated"),
    (["info", "bad.yaml"], 2, "robot.actuated"),
    (["learn", "bad.yaml", "t.csv", "-o", "n.csv"], 2, "robot.actuated"),
    (["run", "missing.yaml"], 2, "missing.yaml: file not found"),
    (["run", "two_link.yaml", "--set", "dt=-1"], 2, "dt"),
    (["sweep", "bad.yaml"], 2, "base"),
    (["continue", "missing.h5", "-n", "2"], 2, "missing.h5: file not found"),
    (["rerun", "missing.h5"], 2, "missing.h5: file not found"),
    (["report", "missing.h5"], 2, "missing.h5: file not found"),
    (["export", "missing.h5", "--trial", "0", "-o", "x.csv"], 2, "missing.h5: file not found"),
])
def test_help_and_bad_input_do_not_import_the_numerical_stack(tmp_path, args, code, message):
    (tmp_path / "bad.yaml").write_text("robot:\n  urdf: two_link.urdf\nhorizon: 1.0\n")
    (tmp_path / "two_link.yaml").write_text((ROOT / "configs" / "two_link.yaml").read_text())
    got = _probe(args, tmp_path)
    assert got["code"] == code, got["stderr"]
    if message:
        assert message in got["stderr"]
        assert len(got["stderr"].strip().splitlines()) == 1, got["stderr"]  # one line, no traceback
    assert got["imported"] == [], f"ilcrun {' '.join(args)} imported {got['imported']}"


@pytest.mark.process
def test_the_probe_sees_the_numerical_stack_when_a_command_needs_it(tmp_path):
    """The check above can fail: a command past validation (info of a good config builds the model) imports it."""
    (tmp_path / "two_link.yaml").write_text((ROOT / "configs" / "two_link.yaml").read_text())
    got = _probe(["info", "two_link.yaml", "--json"], tmp_path)
    assert got["code"] == 0, got["stderr"]
    assert "numpy" in got["imported"] and "pinocchio" in got["imported"]


@pytest.mark.process
def test_help_does_not_build_the_config_models(tmp_path):
    """``ilcrun --help`` lists the commands: neither pydantic (typer builds its parameter types only for the command
    it runs) nor the config models nor a YAML reader is imported for it."""
    got = _probe(["--help"], tmp_path)
    assert got["code"] == 0, got["stderr"]
    loaded = {m for m in got["modules"] if m.split(".")[0] in ("pydantic", "yaml") or m.startswith("ilcrun.config")}
    assert loaded == set()
    assert "ilcrun.cli.run" in got["modules"]  # the probe sees the modules the command did import


@pytest.mark.process
@pytest.mark.parametrize("args", [["--help"], ["run", "--help"], ["sweep", "--help"], ["certify", "--help"], []])
def test_help_is_printed_without_rich(tmp_path, args):
    """The process prints its help with click's plain formatter: typer's rich formatter imported rich (~0.1 s of
    every --help, a third of `ilcrun run --help`). Every command is listed with its one-line summary, whole; `ilcrun`
    alone prints the same help (in plain mode click leaves it in its NoArgsIsHelp error, which printed nothing)."""
    from ilcrun.cli import SUMMARIES

    got = _probe(args, tmp_path)
    assert got["code"] == (0 if args else 2), got["stderr"]
    assert not [m for m in got["modules"] if m.split(".")[0] == "rich"], args
    if args in (["--help"], []):
        out = " ".join(got["stdout"].split())
        for name, line in SUMMARIES.items():
            assert f"{name} {line}" in out, (name, out)


@pytest.mark.process
@pytest.mark.parametrize("args", [["run", "bad.yaml"], ["certify", "bad.yaml"], ["tune", "bad.yaml"],
                                  ["run", "x.yaml", "--no-such-option"], ["continue", "missing.h5", "-n", "2"],
                                  ["sweep", "badsweep.yaml"]])
def test_a_one_line_error_to_a_pipe_does_not_import_rich(tmp_path, args):
    """A command that ends on its one-line error, stderr not a terminal: the line is written without rich (a sweep
    whose base config is bad input fails before its validation bar is made)."""
    (tmp_path / "bad.yaml").write_text("robot:\n  urdf: two_link.urdf\nhorizon: 1.0\n")
    (tmp_path / "badsweep.yaml").write_text("base: bad.yaml\naxes:\n  controller.epsilon: [0.1, 0.2]\n")
    got = _probe(args, tmp_path)
    assert got["code"] == 2, got["stderr"]
    assert got["stderr"].startswith("error: ") and len(got["stderr"].splitlines()) == 1, got["stderr"]
    assert not [m for m in got["modules"] if m.split(".")[0] == "rich"]


@pytest.mark.process
def test_a_missing_config_is_reported_before_the_config_models_are_built(tmp_path):
    for args in (["run", "missing.yaml"], ["certify", "missing.yaml"]):
        got = _probe(args, tmp_path)
        assert got["code"] == 2 and "missing.yaml: file not found" in got["stderr"], got["stderr"]
        assert not [m for m in got["modules"] if m.startswith("ilcrun.config")], args


@pytest.mark.process
@pytest.mark.parametrize("args", [["run", "bad\a\b.yaml"], ["run", "x.yaml", "--no-such-option"]])
def test_the_error_line_written_without_rich_is_the_line_rich_writes(tmp_path, args):
    """FORCE_COLOR set to the empty string: rich writes no style (not a terminal) and the command prints the line
    through rich; unset: the command writes it itself. The same bytes (rich drops BEL and BS from its Text)."""
    (tmp_path / "bad\a\b.yaml").write_text("robot:\n  urdf: two_link.urdf\nhorizon: 1.0\n")
    own = _probe(args, tmp_path)
    through_rich = _probe(args, tmp_path, FORCE_COLOR="")
    assert "rich.console" in through_rich["modules"] and "rich.console" not in own["modules"]
    assert own["code"] == through_rich["code"] == 2
    assert own["stderr"] == through_rich["stderr"]
    assert own["stderr"].startswith("error: ") and "\a" not in own["stderr"] and "\b" not in own["stderr"]


@pytest.mark.process
@pytest.mark.slow
def test_certify_of_a_config_does_not_import_the_result_files(tmp_path):
    """certify of a config writes no result file: neither h5py nor the result-file modules are imported (the probe
    sees the numerical stack the certificate does need)."""
    (tmp_path / "two_link.yaml").write_text((ROOT / "configs" / "two_link.yaml").read_text())
    got = _probe(["certify", "two_link.yaml"], tmp_path)
    assert got["code"] == 0, got["stderr"]
    assert "scipy" in got["imported"] and "pinocchio" in got["imported"]
    assert "h5py" not in got["imported"]
    assert not [m for m in got["modules"] if m.startswith("ilcrun.results")]


@pytest.mark.process
@pytest.mark.parametrize("before", [None, "some_plugin"])
def test_the_config_models_are_built_without_pydantic_plugins_and_the_environment_is_put_back(tmp_path, before):
    """Importing the config switches pydantic's plugin lookup off while its models are built, and restores the
    variable as it was (unset, or the user's value) for everything after."""
    code = ("import os, pydantic.plugin._loader as L, ilcrun.config\n"
            "print(repr(os.environ.get('PYDANTIC_DISABLE_PLUGINS')), L._plugins is None)")
    env = {k: v for k, v in os.environ.items() if k != "PYDANTIC_DISABLE_PLUGINS"}
    env["PYTHONPATH"] = str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", "")
    if before is not None:
        env["PYDANTIC_DISABLE_PLUGINS"] = before
    proc = subprocess.run([sys.executable, "-c", code], cwd=tmp_path, env=env, capture_output=True, text=True,
                          timeout=120)
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.split() == [repr(before), "True"]  # put back; the plugins were never looked up
