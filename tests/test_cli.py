"""The CLI end to end: real subprocesses for the console script, CliRunner for the rest."""

import re
import subprocess
import sys

import numpy as np
import pytest
import yaml
from conftest import ROOT, short_raw
from typer.testing import CliRunner

from ilcrun import __version__
from ilcrun.cli import app
from ilcrun.results.readers import read_result

runner = CliRunner()


def _cfg(tmp_path, **changes):
    p = tmp_path / "exp.yaml"
    p.write_text(yaml.safe_dump(short_raw(**changes), sort_keys=False))
    return p


@pytest.mark.process
def test_console_script_end_to_end(tmp_path):
    cfg = _cfg(tmp_path)
    out = tmp_path / "out.h5"
    proc = subprocess.run([sys.executable, "-m", "ilcrun", "run", str(cfg), "-o", str(out)],
                          capture_output=True, text=True, cwd=tmp_path, timeout=300)
    assert proc.returncode == 0, proc.stderr
    assert "wrote" in proc.stdout and "RMS" in proc.stdout
    data = read_result(out)
    assert data["attrs"]["status"] == "complete" and len(data["iterations"]) == 3
    assert data["evaluation"] is not None
    # the evaluation rollout carries the disturbance at t = 1.5 s: q1 jumps by 0.8 rad there
    k = int(round(1.5 / 0.005))
    dq1 = data["evaluation"]["q"][k, 0] - data["evaluation"]["q"][k - 1, 0]
    assert dq1 > 0.7
    # the last learning iteration was not disturbed
    assert abs(data["iterations"][-1]["q"][k, 0] - data["iterations"][-1]["q"][k - 1, 0]) < 0.05


def test_default_output_path_and_overwrite_refusal(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    cfg = _cfg(tmp_path)
    r = runner.invoke(app, ["run", str(cfg), "-q"])
    assert r.exit_code == 0, r.output
    out = tmp_path / "results" / "exp.h5"
    before = out.read_bytes()
    r = runner.invoke(app, ["run", str(cfg), "-q"])
    assert r.exit_code == 2 and "result file exists; use --force" in r.output
    assert out.read_bytes() == before
    r = runner.invoke(app, ["run", str(cfg), "-q", "--force", "--set", "iterations=2"])
    assert r.exit_code == 0, r.output
    assert len(read_result(out)["iterations"]) == 2


def test_set_override_changes_the_run(tmp_path):
    cfg = _cfg(tmp_path)
    r = runner.invoke(app, ["run", str(cfg), "-q", "-o", str(tmp_path / "a.h5"), "--set", "controller.epsilon=0.3",
                            "--set", "controller.feedforward.upsilon.0=2"])
    assert r.exit_code == 0, r.output
    resolved = read_result(tmp_path / "a.h5")["config_resolved"]
    assert resolved["controller"]["epsilon"] == 0.3 and resolved["controller"]["feedforward"]["upsilon"][0] == 2


@pytest.mark.parametrize("args,pattern", [
    (["--set", "controller.epsilon=1.2"], "controller.epsilon = 1.2: must be in the open interval (0, 1)"),
    (["--set", "robot.actuated=[wrist]"], "robot.actuated = ['wrist']: joint(s) ['wrist'] not in the URDF"),
    (["--set", "robot.urdf=missing.urdf"], "robot.urdf = 'missing.urdf': file not found"),
    (["--set", "output.C=[[1, 1], [0, 1]]"], "output.C has p = 2 rows but robot.actuated has m = 1"),
    (["--set", "controller.feedback.upsilon=[1, 2]"], "controller.feedback.upsilon = [1, 2]: needs r + 1 = 3 gains"),
])
def test_bad_input_one_line_exit_2(tmp_path, args, pattern):
    cfg = _cfg(tmp_path)
    out = tmp_path / "x.h5"
    r = runner.invoke(app, ["run", str(cfg), "-q", "-o", str(out)] + args)
    assert r.exit_code == 2
    assert pattern in r.output, r.output
    assert "Traceback" not in r.output and len(r.output.strip().splitlines()) == 1
    assert not out.exists()


def test_debug_shows_traceback(tmp_path):
    cfg = _cfg(tmp_path)
    r = runner.invoke(app, ["--debug", "run", str(cfg), "-q", "--set", "controller.epsilon=1.2"])
    assert r.exit_code != 0 and r.exception is not None


def test_diverged_run_exits_0_and_says_where(tmp_path):
    cfg = _cfg(tmp_path, **{"controller.feedback.scale": 1.0, "dt": 0.001, "divergence.q_max": 1.4, "safety.enabled": False})
    r = runner.invoke(app, ["run", str(cfg), "-o", str(tmp_path / "d.h5")])
    assert r.exit_code == 0, r.output
    assert "diverged in iteration 0 at t =" in r.output
    assert read_result(tmp_path / "d.h5")["attrs"]["status"] == "diverged"


def test_version_and_help():
    r = runner.invoke(app, ["--version"])
    assert r.exit_code == 0 and __version__ in r.output
    r = runner.invoke(app, ["run", "--help"])
    assert r.exit_code == 0
    for opt in ("--output", "--force", "--set", "--quiet"):
        assert opt in r.output


@pytest.mark.slow
def test_literal_paper_case_end_to_end(tmp_path):
    """The paper's literal config, full horizon, via the CLI: in trial 0 the runaway takes D(x) through zero between
    samples near t = 0.59 s (more sign changes follow in the runaway before |q'| leaves its bound; their number is
    the rollout's own): lost relative degree, exit 1, the header kept in a file marked incomplete. That is without
    the safety envelope; with it (the default) the runaway leaves it first: |q'| passes 30 rad/s at 0.58 s."""
    import re

    from ilcrun.config import load_config
    from ilcrun.experiment.experiment import Experiment

    safe = tmp_path / "safe.h5"
    r = runner.invoke(app, ["run", str(ROOT / "configs" / "two_link_literal.yaml"), "-o", str(safe)])
    assert r.exit_code == 1, r.output
    msg = " ".join(r.output.split())
    assert re.search(r"error: trial 0 left the safety envelope: joint \w+ at t = 0\.58\d s, \|q'\| = [0-9.]+ rad/s > "
                     r"dq_max = 30 rad/s", msg), msg
    assert read_result(safe)["attrs"]["status"] == "unsafe"
    out = tmp_path / "paper.h5"
    r = runner.invoke(app, ["run", str(ROOT / "configs" / "two_link_literal.yaml"), "-o", str(out), "--set",
                            "safety.enabled=false"])
    assert r.exit_code == 1, r.output
    msg = " ".join(r.output.split())
    assert "relative degree lost between t = 0.5900 and 0.5910 s" in msg, msg
    exp = Experiment(load_config(ROOT / "configs" / "two_link_literal.yaml", ["safety.enabled=false"]))
    ro = exp.simulate(exp.initial_feedforward(), exp.disturbances_for(0), "trial 0", 0, check=False)
    det = ro.D[np.isfinite(ro.D[:, 0, 0]), 0, 0]
    flips = int(np.sum(np.sign(det[:-1]) * np.sign(det[1:]) < 0))
    assert flips > 1 and re.search(rf"\b{flips} sign changes in the trial", msg), (flips, msg)
    assert "Traceback" not in r.output
    saved = [p for p in tmp_path.iterdir() if p.name.startswith((".paper.h5", "paper.h5"))]
    assert len(saved) == 1
    data = read_result(saved[0])
    assert data["attrs"]["status"] == "incomplete"
    assert data["reference"]["t"].shape == (10001,)
    assert np.isclose(data["reference"]["y_d"][-1, 0, 0], np.pi / 2)


@pytest.mark.slow
def test_shipped_paper_case_meets_the_four_claims(tmp_path):
    """configs/two_link.yaml, full horizon (10 s, dt 1 ms, 10 iterations), end to end through the CLI.

    The four claims of the paper (issue 3): RMS <= 0.002 rad at the last iteration, final equilibrium stable
    under the implemented feedback, ||K - K_fb|| <= kappa, back within 0.01 rad of y_f after the 0.8 rad kick;
    and the convergence certificate about the last trial passes.
    """
    out = tmp_path / "shipped.h5"
    r = runner.invoke(app, ["run", str(ROOT / "configs" / "two_link.yaml"), "-o", str(out), "-q"])
    assert r.exit_code == 0, r.output
    data = read_result(out)
    assert data["attrs"]["status"] == "complete"
    rms = data["summary"]["rms"]
    assert len(rms) == 10 and rms[-1] <= 0.002
    st, dg = data["stability"], data["diagnostics"]
    assert bool(st["stable_closed"]) and float(st["stiffness_distance"]) <= float(st["kappa"]) == 2.0
    ev = data["evaluation"]
    yf = data["reference"]["y_d"][-1, 0, 0]
    k6 = int(round(6.0 / 0.001))
    assert ev["q"][k6, 0] - ev["q"][k6 - 1, 0] > 0.75  # the kick happened
    assert abs(ev["y"][-1, 0, 0] - yf) <= 0.01
    assert str(dg["verdict"]).startswith("converges") and float(dg["spectral_radius"]) < 1


# ------------------------------------------------------------------ console of issue 24
def test_run_console_names_the_disturbance_glossary_and_urdf_damping(tmp_path):
    import re as _re

    import yaml as _yaml
    from conftest import short_raw
    from typer.testing import CliRunner as _Runner

    from ilcrun.cli import app as _app

    urdf = (ROOT / "robots" / "two_link.urdf").read_text()
    urdf = _re.sub(r'(<joint name="shoulder"[^>]*>)', r'\1<dynamics damping="0.3"/>', urdf, count=1)
    (tmp_path / "damped.urdf").write_text(urdf)
    raw = short_raw(iterations=2)
    raw["robot"]["urdf"] = str(tmp_path / "damped.urdf")
    cfg = tmp_path / "c.yaml"
    cfg.write_text(_yaml.safe_dump(raw, sort_keys=False))
    r = _Runner().invoke(_app, ["run", str(cfg), "-o", str(tmp_path / "r.h5")], terminal_width=200)
    assert r.exit_code == 0, r.output
    assert "eval (kick 0.8" in r.output   # the table wraps the label at 80 columns
    from ilcrun.cli.tables import disturbance_text
    from ilcrun.config import load_config
    from ilcrun.experiment.experiment import Experiment

    exp = Experiment(load_config(cfg, []))
    assert disturbance_text(exp.problem.disturbances_for(None), exp) == "kick 0.8 rad on shoulder at 1.5 s"
    assert (f"warning: {tmp_path / 'damped.urdf'}: <dynamics damping> of joint shoulder 0.3 is ignored; "
            "robot.damping sets the damping H") in r.output
    h = _Runner().invoke(_app, ["run", "--help"], terminal_width=200)
    assert "r m = relative degree r times actuated joints m" in " ".join(h.output.split())
    h = _Runner().invoke(_app, ["certify", "--help"], terminal_width=200)
    assert "rho = the spectral radius" in " ".join(h.output.split())



def test_a_failed_run_and_a_continued_run_print_their_trial_tables(tmp_path):
    """A run that fails in trial 13 (Table I's feedforward weights anti-learn in the short case: the relative degree
    is lost) prints the table of its 13 finished trials before the error; `continue` prints the longer run's table."""
    raw = short_raw(iterations=15, **{"safety.enabled": False})  # trial 12 would leave the envelope first
    raw.pop("evaluation_feedforward")
    cfg = tmp_path / "c.yaml"
    cfg.write_text(yaml.safe_dump(raw, sort_keys=False))
    r = CliRunner().invoke(app, ["run", str(cfg), "-o", str(tmp_path / "r.h5")])
    assert r.exit_code == 1, r.output
    assert "failed after 13 trials" in r.output and "RMS y_d - y" in r.output
    assert re.search(r"│\s+12 │", r.output) and "error: iteration 13: relative degree lost" in r.output
    # the C controller of a trial of that incomplete run says where it comes from
    r = CliRunner().invoke(app, ["codegen", str(tmp_path / "r.h5"), "--trial", "12", "-o", str(tmp_path / "c")])
    assert r.exit_code == 0, r.output
    assert "note: the run's status is incomplete (" in " ".join(r.output.split()) and "relative degree" in r.output
    raw = short_raw(iterations=2)
    cfg.write_text(yaml.safe_dump(raw, sort_keys=False))
    r = CliRunner().invoke(app, ["run", str(cfg), "-o", str(tmp_path / "s.h5"), "-q"])
    assert r.exit_code == 0, r.output
    r = CliRunner().invoke(app, ["continue", str(tmp_path / "s.h5"), "-n", "1", "-o", str(tmp_path / "s2.h5")])
    assert r.exit_code == 0, r.output
    assert "s2.h5: trials 0 .. 2 (2 from s.h5, 1 new)" in r.output and re.search(r"│\s+2 │", r.output)
    assert "eval (kick 0.8" in r.output


@pytest.mark.process
def test_numpy_warnings_of_extreme_inputs_do_not_reach_stderr_unless_debug(tmp_path):
    """A feedforward scale of 1e300 overflows numpy's products in the certificate: the command ends on its verdict,
    and stderr carries no 'RuntimeWarning: overflow encountered' with its file:line and code line (--debug does)."""
    cfg = tmp_path / "x.yaml"
    cfg.write_text(yaml.safe_dump(short_raw(**{"controller.feedforward.scale": 1e300}), sort_keys=False))
    plain = subprocess.run([sys.executable, "-m", "ilcrun", "certify", str(cfg)], capture_output=True, text=True,
                           timeout=300, cwd=tmp_path)
    assert "verdict:" in plain.stdout + plain.stderr, plain.stderr
    assert "RuntimeWarning" not in plain.stderr, plain.stderr
    debug = subprocess.run([sys.executable, "-m", "ilcrun", "--debug", "certify", str(cfg)], capture_output=True,
                           text=True, timeout=300, cwd=tmp_path)
    assert "RuntimeWarning" in debug.stderr, debug.stderr
