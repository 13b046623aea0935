"""Nothing lost, nothing confusing: bad input is one line (exit 2), killed and interrupted runs keep their
finished trials, an existing result is never touched by a run that does not finish."""

from __future__ import annotations

import signal
import subprocess
import sys
import time

import h5py
import numpy as np
import pytest
import yaml
from conftest import ROOT, paper_raw, short_raw
from typer.testing import CliRunner

from ilcrun.cli import app
from ilcrun.config import load_config
from ilcrun.experiment.experiment import Experiment
from ilcrun.results.readers import read_result

runner = CliRunner()
URDF = (ROOT / "robots" / "two_link.urdf").read_text()
ROLLOUT_KEYS = ("t", "q", "dq", "ddq", "u", "u_ff", "u_fb", "y", "e", "e_fb", "D")


# ------------------------------------------------------------------ bad input: one line, exit 2

def _set(path, value):
    def f(raw):
        cur = raw
        parts = path.split(".")
        for p in parts[:-1]:
            cur = cur[int(p)] if isinstance(cur, list) else cur[p]
        cur[parts[-1]] = value
    return f


BAD = [  # (id, change of the raw config or of its text, extra CLI args, expected text after "error: exp.yaml")
    ("yaml-syntax", dict(text=lambda t: t + "reference:\n  tf: 1\n   yf: 2\n"),
     f": YAML syntax error at line {len(yaml.safe_dump(short_raw(), sort_keys=False).splitlines()) + 3}, column 6: "
     "mapping values are not allowed here"),
    ("yaml-bytes", dict(text=lambda t: "\x00"), ": YAML error: unacceptable character #x0000"),
    ("not-mapping", dict(text=lambda t: "- 1\n"), ": the file must be a YAML mapping of fields, got list"),
    ("unknown-key", dict(mut=_set("controller.epsilonn", 0.5)), ": controller.epsilonn: unknown key; did you mean 'epsilon'?"),
    ("unknown-top", dict(mut=_set("iteratons", 3)), ": iteratons: unknown key; did you mean 'iterations'?"),
    ("type-int", dict(mut=_set("iterations", "many")), ": iterations = 'many': Input should be a valid integer"),
    ("type-bool-int", dict(mut=_set("iterations", True)), ": iterations = true: must be an integer, not true"),
    ("type-bool-num", dict(mut=_set("controller.epsilon", True)), ": controller.epsilon = true: must be a number, not true"),
    ("type-section", dict(mut=_set("controller.feedback", 3)), ": controller.feedback = 3: Input should be a valid dictionary"),
    ("type-list", dict(mut=_set("robot.actuated", 5)), ": robot.actuated = 5: Input should be a valid list"),
    ("type-union", dict(mut=_set("u0", "abc")), ": u0 = 'abc': fits none of the allowed forms: Input should be 'quasi_static'; "
     "or not a number or an arithmetic expression of numbers and pi: 'abc' (at 0)"),
    ("not-finite", dict(mut=_set("q0", float("nan"))), ": q0.0 = NaN: must be a finite number"),
    ("epsilon", dict(mut=_set("controller.epsilon", 1.5)), ": controller.epsilon = 1.5: must be in the open interval (0, 1)"),
    ("stiffness<0", dict(mut=_set("robot.stiffness", [-0.5, 0.5])), ": robot.stiffness = [-0.5, 0.5]: must be >= 0"),
    ("damping<0", dict(mut=_set("robot.damping", -0.1)), ": robot.damping = -0.1: must be >= 0"),
    ("dt<=0", dict(mut=_set("dt", 0)), ": dt = 0: Input should be greater than 0"),
    ("dt-divides", dict(mut=_set("dt", 0.003)), ": dt = 0.003 does not divide horizon = 2"),
    ("too-many-steps", dict(mut=_set("horizon", 1e12)), ": horizon / dt = 1e+12 / 0.005 = 2e+14 steps; at most 1e+07"),
    ("tf>horizon", dict(mut=_set("reference.tf", 5.0)), ": reference.tf = 5 is longer than horizon = 2"),
    ("urdf-missing", dict(mut=_set("robot.urdf", "nope.urdf")), ": robot.urdf = 'nope.urdf': file not found"),
    ("urdf-xml", dict(urdf="<robot name='x'><link name='a'>"),
     ": robot.urdf = 'bad.urdf': does not parse as a URDF: not well-formed XML at line 1, column 32"),
    ("urdf-tree", dict(urdf=URDF.replace('<parent link="link1"/>', '<parent link="nolink"/>')),
     ": robot.urdf = 'bad.urdf': does not parse as a URDF: Failed to build tree"),
    ("urdf-root", dict(urdf="<foo/>"), ": robot.urdf = 'bad.urdf': does not parse as a URDF: the root element is <foo>"),
    ("joint-name", dict(mut=_set("robot.actuated", ["wrist"])), ": robot.actuated = ['wrist']: joint(s) ['wrist'] not in the URDF"),
    ("disturbance-joint", dict(mut=_set("disturbances.0.joints", ["wrist"])), ": disturbances.0.joints: 'wrist' is not a joint"),
    ("m!=p", dict(mut=_set("robot.actuated", ["shoulder", "elbow"])), ": output.C has p = 1 rows but robot.actuated has m = 2"),
    ("C-shape", dict(mut=_set("output.C", [[1, 1, 1]])), ": output.C has shape [1, 3]; must be p x n with n = 2"),
    ("C-ragged", dict(mut=_set("output.C", [[1], [1, 1]])), ": output.C = [[1.0], [1.0, 1.0]]: rows of different lengths"),
    ("C-rank", dict(mut=_set("output.C", [[0, 0]])), ": output.C = [[0.0, 0.0]]: rows must be finite and linearly independent"),
    ("upsilon-shape", dict(mut=_set("controller.feedback.upsilon", [20, [1, 2], 1])),
     ": controller.feedback.upsilon.1 = [1, 2]: shape [2] is not scalar"),
    ("upsilon-count", dict(mut=_set("controller.feedback.upsilon", [1, 2])), ": controller.feedback.upsilon = [1, 2]: needs r + 1 = 3"),
    ("upsilon-type", dict(mut=_set("controller.feedforward.upsilon", [10, None, 1])),
     ": controller.feedforward.upsilon.1 = None: must be a number"),
    ("stiffness-len", dict(mut=_set("robot.stiffness", [0.5, 0.5, 0.5])), ": robot.stiffness has 3 values; the arm has 2 joints"),
    ("damping-len", dict(mut=_set("robot.damping", [0.1, 0.1, 0.1])), ": robot.damping has 3 values; the arm has 2 joints"),
    ("q0-len", dict(mut=_set("q0", [0, 0, 0])), ": q0 = [0.0, 0.0, 0.0]: needs 2 values"),
    ("delta-len", dict(mut=_set("disturbances.0.delta", [1, 2])), ": disturbances.0.delta = [1, 2]: has 2 values for 1 joints"),
    ("set-no-field", dict(args=["--set", "controller.gain=1"]),
     " (--set controller.gain): controller.gain: unknown key; did you mean 'gain_rule'?"),
    ("set-inside-value", dict(args=["--set", "robot.urdf.path=x"]),
     " (--set robot.urdf.path=x): robot.urdf.path: cannot set a field inside a str value"),
    ("set-bad-value", dict(args=["--set", "controller.epsilon=2"]), " (--set controller.epsilon): controller.epsilon = 2: must be in"),
    ("set-model-error", dict(args=["--set", "robot.actuated=[wrist]"]),
     " (--set robot.actuated): robot.actuated = ['wrist']: joint(s) ['wrist'] not in the URDF"),
    ("set-list-length", dict(args=["--set", "robot.damping=[1, 2, 3]"]), " (--set robot.damping): robot.damping has 3 values"),
]


def write_case(tmp_path, mut=None, text=None, urdf=None):
    (tmp_path / "two_link.urdf").write_text(URDF)
    raw = short_raw()
    raw["robot"]["urdf"] = "two_link.urdf"
    if urdf is not None:
        (tmp_path / "bad.urdf").write_text(urdf)
        raw["robot"]["urdf"] = "bad.urdf"
    if mut is not None:
        mut(raw)
    t = yaml.safe_dump(raw, sort_keys=False)
    (tmp_path / "exp.yaml").write_text(text(t) if text else t)


@pytest.mark.parametrize("case,expected", [(c[1], c[2]) for c in BAD], ids=[c[0] for c in BAD])
def test_every_bad_input_is_one_line_naming_the_file(tmp_path, monkeypatch, case, expected):
    monkeypatch.chdir(tmp_path)
    case = dict(case)
    args = case.pop("args", [])
    write_case(tmp_path, **case)
    r = runner.invoke(app, ["run", "exp.yaml", "-q", "-o", "out.h5"] + args)
    assert r.exit_code == 2, r.output
    assert r.exception is None or isinstance(r.exception, SystemExit)
    line = r.output.strip()
    assert len(line.splitlines()) == 1 and "Traceback" not in line, line
    assert line.startswith("error: exp.yaml" + expected), line
    assert not (tmp_path / "out.h5").exists() and not list(tmp_path.glob(".out.h5.*"))


@pytest.mark.process
def test_urdf_parser_noise_does_not_reach_the_terminal(tmp_path):
    """urdfdom prints its errors on the C-level stderr; a real process must still show exactly one line."""
    write_case(tmp_path, urdf=URDF.replace('<parent link="link1"/>', '<parent link="nolink"/>'))
    p = subprocess.run([sys.executable, "-m", "ilcrun", "run", "exp.yaml", "-q", "-o", "out.h5"], cwd=tmp_path,
                       capture_output=True, text=True, timeout=120)
    assert p.returncode == 2 and p.stdout == ""
    assert len(p.stderr.strip().splitlines()) == 1, p.stderr
    assert "exp.yaml: robot.urdf = 'bad.urdf': does not parse as a URDF: Failed to build tree: parent link" in p.stderr
    assert "nolink" in p.stderr


# ------------------------------------------------------------------ killed and interrupted runs (real processes)

def _long_config(tmp_path):
    """The paper's arm at full length (10 s, dt 1 ms, 10 iterations): long enough to be stopped midway."""
    raw = paper_raw()
    raw["robot"]["urdf"] = str(ROOT / "robots" / "two_link.urdf")
    p = tmp_path / "long.yaml"
    p.write_text(yaml.safe_dump(raw, sort_keys=False))
    return p


# the Pinocchio backend: 10 s trials at dt 1 ms take seconds there, so the run is reliably stopped midway (the
# compiled step finishes the whole run in about two seconds); SIGINT inside a compiled call: tests/test_compiled.py
SET = ["--set", "controller.feedback.scale=-0.5", "--set", "simulation.backend=pinocchio"]


def _start_and_wait(tmp_path, cfg, out, extra=()):
    """Start `python -m ilcrun run`, wait until its run folder holds at least one finished iteration."""
    proc = subprocess.Popen([sys.executable, "-m", "ilcrun", "run", str(cfg), "-q", "-o", str(out), *SET, *extra],
                            cwd=tmp_path, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    folder = out.parent / f".{out.name}.{proc.pid}.run"
    t0 = time.monotonic()
    while time.monotonic() - t0 < 120 and proc.poll() is None and not (folder / "iter_0000.h5").exists():
        time.sleep(0.02)
    assert proc.poll() is None and (folder / "iter_0000.h5").exists(), "the run finished before it could be stopped"
    return proc, folder


def _reference_iterations(cfg, k):
    """The first k iterations of the same config, run in this process (a complete run of them)."""
    exp = Experiment(load_config(cfg, SET[1::2]))
    got = []

    class Enough(Exception):
        pass

    def keep(kind, j, ro):
        got.append(ro)
        if len(got) == k:
            raise Enough

    try:
        exp.run(keep)
    except Enough:
        pass
    return exp, got


def _assert_iterations_equal(f, ref, first=0):
    for j, ro in enumerate(ref, start=first):
        g = f["iterations"][f"{j:04d}"]
        for key in ROLLOUT_KEYS:
            a, b = g[key][()], getattr(ro, key)
            assert a.dtype == b.dtype and a.shape == b.shape, key
            assert a.tobytes() == np.ascontiguousarray(b).tobytes(), f"iteration {j} {key} differs"
        assert g.attrs["rms"] == ro.rms and bool(g.attrs["diverged"]) == ro.diverged


@pytest.mark.faults
def test_kill_9_midway_keeps_every_finished_trial_and_resume_completes_the_run(tmp_path):
    cfg = _long_config(tmp_path)
    out = tmp_path / "killed.h5"
    proc, folder = _start_and_wait(tmp_path, cfg, out)
    proc.kill()
    proc.communicate(timeout=30)
    assert proc.returncode == -signal.SIGKILL
    assert not out.exists()  # never placed
    pieces = sorted(folder.glob("iter_*.h5"))
    assert 1 <= len(pieces) < 10
    exp, ref = _reference_iterations(cfg, 10)
    for j, p in enumerate(pieces):  # every finished trial is a whole file, bit for bit the trial of a complete run
        assert p.name == f"iter_{j:04d}.h5"
        with h5py.File(p, "r") as f:
            _assert_iterations_equal({"iterations": {f"{j:04d}": f["rollout"]}}, ref[j:j + 1], first=j)
    with h5py.File(folder / "header.h5", "r") as f:
        assert f["reference/y_d"][()].tobytes() == exp.y_d.tobytes() and f["model/K"][()].tolist() == [0.5, 0.5]
    # the next run says what the killed one left; --resume continues from its last finished trial
    r = subprocess.run([sys.executable, "-m", "ilcrun", "run", str(cfg), "-q", "-o", str(out), *SET, "--resume"],
                       cwd=tmp_path, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    assert f"resuming {folder}: {len(pieces)} of 10 trials already done" in " ".join(r.stdout.split())
    assert not folder.exists()
    with h5py.File(out, "r") as f:
        assert f.attrs["status"] == "complete" and len(f["iterations"]) == 10
        _assert_iterations_equal(f, ref)


@pytest.mark.process
def test_sigint_exits_130_and_saves_the_finished_iterations(tmp_path):
    cfg = _long_config(tmp_path)
    out = tmp_path / "interrupted.h5"
    proc, folder = _start_and_wait(tmp_path, cfg, out)
    proc.send_signal(signal.SIGINT)
    stdout, stderr = proc.communicate(timeout=60)
    assert proc.returncode == 130, stderr
    assert "Traceback" not in stderr and f"saved in {out}" in stderr.replace("\n", "")
    assert out.exists() and not (out.parent / f".{out.name}.{proc.pid}.tmp").exists()  # no file was there: put in place
    assert folder.exists() and "--resume" in stderr  # kept for --resume
    with h5py.File(out, "r") as f:
        assert f.attrs["status"] == "incomplete" and f.attrs["message"] == "interrupted"
        n = len(f["iterations"])
        assert 1 <= n < 10 and f"{n} finished trial" in stderr
        _, ref = _reference_iterations(cfg, n)
        _assert_iterations_equal(f, ref)


# ------------------------------------------------------------------ an existing result is never touched by a failed run

def test_existing_result_untouched_by_failing_runs(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    cfg = tmp_path / "exp.yaml"
    cfg.write_text(yaml.safe_dump(short_raw(), sort_keys=False))
    out = tmp_path / "r.h5"
    assert runner.invoke(app, ["run", str(cfg), "-q", "-o", str(out)]).exit_code == 0
    before = out.read_bytes()
    mtime = out.stat().st_mtime_ns

    # bad input, with and without --force
    for force in ([], ["--force"]):
        r = runner.invoke(app, ["run", str(cfg), "-q", "-o", str(out), "--set", "controller.epsilon=3"] + force)
        assert r.exit_code == 2
    # without --force: refused before any work
    r = runner.invoke(app, ["run", str(cfg), "-q", "-o", str(out)])
    assert r.exit_code == 2 and "result file exists" in r.output
    # --force, the run fails in trial 0 (relative degree check): exit 1, the partial file stays under its temp name
    r = runner.invoke(app, ["run", str(cfg), "-q", "-o", str(out), "--force", "--set", "divergence.d_min=1000"])
    assert r.exit_code == 1 and "relative degree lost" in r.output and "Traceback" not in r.output
    left = list(tmp_path.glob(".r.h5.*.tmp"))
    assert len(left) == 1 and h5py.File(left[0], "r").attrs["status"] == "incomplete"
    left[0].unlink()
    # --force, interrupted (Ctrl-C) after the second trial: exit 130, the finished trials in the temp file
    from ilcrun.loop.closed_loop import ClosedLoop

    calls = {"n": 0}
    real = ClosedLoop.trial

    def interrupt_later(self, *a, **k):
        calls["n"] += 1
        if calls["n"] == 3:
            raise KeyboardInterrupt
        return real(self, *a, **k)

    monkeypatch.setattr(ClosedLoop, "trial", interrupt_later)
    r = runner.invoke(app, ["run", str(cfg), "-q", "-o", str(out), "--force"])
    assert r.exit_code == 130
    left = list(tmp_path.glob(".r.h5.*.tmp"))
    assert len(left) == 1 and str(left[0]) in r.output.replace("\n", "")
    with h5py.File(left[0], "r") as f:
        assert f.attrs["status"] == "incomplete" and sorted(f["iterations"]) == ["0000", "0001"]
    assert out.read_bytes() == before and out.stat().st_mtime_ns == mtime
    assert read_result(out)["attrs"]["status"] == "complete"


def test_output_that_cannot_be_written_is_one_line_exit_2(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    write_case(tmp_path)
    (tmp_path / "afile").write_text("x")
    for out, why in (("afile/r.h5", "File exists: afile"), ("afile", "result file exists; use --force")):
        r = runner.invoke(app, ["run", "exp.yaml", "-q", "-o", out])
        assert r.exit_code == 2 and r.output.startswith(f"error: {out}: ") and why in r.output, r.output
        assert len(r.output.strip().splitlines()) == 1
    assert (tmp_path / "afile").read_text() == "x"
