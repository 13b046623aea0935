"""Hostile input: duplicate keys, alias bombs, huge expressions, devices as configs, broken URDF numbers and extreme
models, unbounded work, damaged result files, disk full, unusable sweep targets and schedulers, a killed worker,
names with console markup. Each is one line (exit 2 for bad input, 1 for a failure during the run), nothing lost."""

from __future__ import annotations

import os
import re
import shutil
import signal
import stat
import subprocess
import sys
import time
from pathlib import Path

import h5py
import numpy as np
import pytest
import yaml
from conftest import ROOT, short_raw
from typer.testing import CliRunner

from ilcrun.cli import app
from ilcrun.config import load_config, parse_number
from ilcrun.errors import ConfigError

runner = CliRunner()
URDF = (ROOT / "robots" / "two_link.urdf").read_text()
MASS = '<mass value="0.55"/>'


def tiny_raw(**kw) -> dict:
    raw = short_raw(horizon=0.2, dt=0.005, iterations=2, **{"reference.tf": 0.1})
    raw["disturbances"][0]["t"] = 0.1
    raw["safety"] = {"dq_max": 200}  # y moves pi/2 in 0.1 s: its joints are faster than the default 30 rad/s
    raw.update(kw)
    return raw


N = 41  # samples of tiny_raw(): horizon 0.2 / dt 0.005 + 1


def write(tmp_path, raw=None, text=None, urdf=None, name="exp.yaml") -> Path:
    raw = tiny_raw() if raw is None else raw
    if urdf is not None:
        (tmp_path / "bad.urdf").write_text(urdf)
        raw["robot"]["urdf"] = "bad.urdf"
    p = tmp_path / name
    t = yaml.safe_dump(raw, sort_keys=False)
    p.write_text(text(t) if text else t)
    return p


def one_line(r, code=2) -> str:
    assert r.exit_code == code, r.output
    assert r.exception is None or isinstance(r.exception, SystemExit), repr(r.exception)
    line = r.output.strip()
    assert len(line.splitlines()) == 1 and "Traceback" not in line, line
    return line


def line_of(text: str, needle: str, start: int = 0) -> int:
    """1-based line number of the first line at or after line `start` (0-based) that contains needle."""
    lines = text.splitlines()
    return next(i for i in range(start, len(lines)) if needle in lines[i]) + 1


# ------------------------------------------------------------------ YAML: duplicate keys, aliases, size, files

def test_duplicate_keys_are_rejected_naming_both_lines(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    p = write(tmp_path, text=lambda t: t + "iterations: 7\n")
    text = p.read_text()
    first, second = line_of(text, "iterations:"), len(text.splitlines())
    line = one_line(runner.invoke(app, ["run", "exp.yaml", "-q", "-o", "out.h5"]))
    assert f"exp.yaml: iterations: duplicate key at line {second} (first at line {first})" in line
    # nested, and the same key spelled as a different scalar of equal value
    p = write(tmp_path, text=lambda t: t.replace("  epsilon: 0.9\n", "  epsilon: 0.9\n  kappa: 1.0\n  epsilon: 0.5\n"))
    text = p.read_text()
    a = line_of(text, "  epsilon: 0.9")
    line = one_line(runner.invoke(app, ["run", "exp.yaml", "-q", "-o", "out.h5"]))
    assert f"controller.epsilon: duplicate key at line {a + 2} (first at line {a})" in line
    # sweep files: a repeated axis
    (tmp_path / "sw.yaml").write_text("base: exp.yaml\naxes:\n  controller.epsilon: [0.3]\n  q0: [0]\n  controller.epsilon: [0.5]\n")
    write(tmp_path)
    line = one_line(runner.invoke(app, ["sweep", "sw.yaml", "-q", "-o", "out.h5"]))
    assert "sw.yaml: axes.controller.epsilon: duplicate key at line 5 (first at line 3)" in line
    assert not (tmp_path / "out.h5").exists()
    # merge keys are not duplicates: an explicit key overrides the merged one (YAML semantics)
    (tmp_path / "m.yaml").write_text("a: &x {b: 1, c: 2}\nd:\n  <<: *x\n  b: 3\n")
    from ilcrun.config import parse_yaml

    assert parse_yaml((tmp_path / "m.yaml").read_text(), "m.yaml")["d"] == {"b": 3, "c": 2}


def _bomb(levels=9):
    out = ["bombs:", "  b0: &b0 [1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0]"]
    out += [f"  b{i}: &b{i} [" + ", ".join([f"*b{i - 1}"] * 10) + "]" for i in range(1, levels)]
    return "\n".join(out) + "\n"


@pytest.mark.parametrize("field", ["robot.stiffness", "q0", "controller.feedback.upsilon"])
def test_alias_bomb_in_a_typed_field_fails_fast(tmp_path, monkeypatch, field):
    monkeypatch.chdir(tmp_path)
    raw = tiny_raw()
    cur = raw
    *head, last = field.split(".")
    for k in head:
        cur = cur[k]
    cur[last] = "BOMB"
    write(tmp_path, raw, text=lambda t: _bomb() + t.replace("BOMB", "*b8"))
    t0 = time.perf_counter()
    with pytest.raises(ConfigError) as ei:
        load_config(tmp_path / "exp.yaml")
    assert time.perf_counter() - t0 < 0.5  # 10^9 values if expanded
    assert f"{field}" in str(ei.value) and "expands (through aliases) to more than" in str(ei.value)
    one_line(runner.invoke(app, ["run", "exp.yaml", "-q", "-o", "out.h5"]))
    # a recursive alias, and nesting beyond the limit
    write(tmp_path, text=lambda t: t.replace("u0:", "u00:") + "u0: &a [*a]\n")
    assert "recursive alias" in one_line(runner.invoke(app, ["run", "exp.yaml", "-q", "-o", "out.h5"]))
    write(tmp_path, text=lambda t: t.replace("q0:", "q00:") + "q0: " + "[" * 80 + "0" + "]" * 80 + "\n")
    assert "nested more than 64 levels" in one_line(runner.invoke(app, ["run", "exp.yaml", "-q", "-o", "out.h5"]))


def test_long_and_deep_expressions_are_one_line_not_recursion_errors(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    write(tmp_path)
    for expr, why in (("+".join(["0.0005"] * 1000), "characters; at most 1000"),
                      ("+".join(["1"] * 300), "nested more than 200 levels"),
                      ("-" * 400 + "0.5", "nested more than 200 levels"),
                      ("(" * 300 + "0.5" + ")" * 300, "not a number or an arithmetic expression")):
        with pytest.raises(ValueError, match=re.escape(why)):
            parse_number(expr)
        line = one_line(runner.invoke(app, ["run", "exp.yaml", "-q", "-o", "out.h5", "--set", f"controller.epsilon={expr}"]))
        assert line.startswith("error: exp.yaml (--set controller.epsilon): controller.epsilon = ") and why in line
    assert parse_number("+".join(["0.01"] * 50)) == pytest.approx(0.5)  # moderate expressions still work


@pytest.mark.process
def test_devices_fifos_and_huge_files_are_refused_before_reading(tmp_path):
    fifo = tmp_path / "fifo.yaml"
    os.mkfifo(fifo)
    big = write(tmp_path, text=lambda t: t + "# " + "x" * (2 << 20) + "\n", name="big.yaml")
    cases = [(str(fifo), "is a FIFO, not a regular file"), (str(big), "bytes; at most 1048576 are read")]
    if Path("/dev/zero").exists():
        cases.append(("/dev/zero", "is a character device, not a regular file"))
    for path, why in cases:
        t0 = time.perf_counter()
        p = subprocess.run([sys.executable, "-m", "ilcrun", "run", path, "-q", "-o", str(tmp_path / "o.h5")],
                           capture_output=True, text=True, timeout=60)
        assert p.returncode == 2 and p.stdout == "" and len(p.stderr.strip().splitlines()) == 1, p.stderr
        assert p.stderr.startswith(f"error: {path}: ") and why in p.stderr
        assert time.perf_counter() - t0 < 30
    assert stat.S_ISFIFO(os.stat(fifo).st_mode)  # untouched
    # the URDF a config names: a FIFO is never opened either
    raw = tiny_raw()
    raw["robot"]["urdf"] = str(fifo)
    p = subprocess.run([sys.executable, "-m", "ilcrun", "run", str(write(tmp_path, raw, name="u.yaml")), "-q", "-o",
                        str(tmp_path / "o.h5")], capture_output=True, text=True, timeout=60)
    assert p.returncode == 2 and len(p.stderr.strip().splitlines()) == 1, p.stderr
    assert f"robot.urdf = '{fifo}': {fifo} is not a regular file" in p.stderr


@pytest.mark.parametrize("iters,apply,why", [
    ([5], "iterations", "index 5 is out of range; the learning iterations are 0 .. 1 (iterations = 2)"),
    ([0, -1], "iterations", "index -1 is out of range"),
    ([], "iterations", "apply: iterations needs the learning iterations"),
    ([1], "every", "only used with apply: iterations"),
    ([0, 0], "iterations", "an index is listed twice"),
])
def test_disturbance_iterations_out_of_range(tmp_path, monkeypatch, iters, apply, why):
    monkeypatch.chdir(tmp_path)
    raw = tiny_raw()
    raw["disturbances"][0].update(apply=apply, iterations=iters)
    write(tmp_path, raw)
    line = one_line(runner.invoke(app, ["run", "exp.yaml", "-q", "-o", "out.h5"]))
    assert line.startswith(f"error: exp.yaml: disturbances.0.iterations = {iters}: ") and why in line
    # and through --set on a valid file: the indices are checked against the changed iteration count
    raw["disturbances"][0].update(apply="iterations", iterations=[1])
    write(tmp_path, raw)
    assert runner.invoke(app, ["run", "exp.yaml", "-q", "-o", "ok.h5"]).exit_code == 0
    line = one_line(runner.invoke(app, ["run", "exp.yaml", "-q", "-o", "out.h5", "--set", "iterations=1"]))
    assert "disturbances.0.iterations = [1]: index 1 is out of range" in line


# ------------------------------------------------------------------ work bound, progress lines

def test_total_work_is_bounded_and_the_bound_can_be_raised(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    write(tmp_path)
    cfg = load_config(tmp_path / "exp.yaml").config
    work = (cfg.iterations + 1) * (cfg.n_steps + 1)
    line = one_line(runner.invoke(app, ["run", "exp.yaml", "-q", "-o", "out.h5", "--max-work", str(work - 1)]))
    assert f"= {work:.3g} simulated samples; at most {work - 1:.3g} (raise the bound with --max-work N)" in line
    assert runner.invoke(app, ["run", "exp.yaml", "-q", "-o", "out.h5", "--max-work", str(work)]).exit_code == 0
    # the default bound: 10^8 samples
    line = one_line(runner.invoke(app, ["run", "exp.yaml", "-q", "-o", "big.h5", "--set", "iterations=50000",
                                        "--set", "horizon=20", "--set", "reference.tf=1"]))
    assert "at most 1e+08" in line and not (tmp_path / "big.h5").exists()
    # a sweep of a million points is refused before any point is built
    (tmp_path / "sw.yaml").write_text("base: exp.yaml\naxes:\n  controller.epsilon: {start: 0.1, stop: 0.9, num: 1000}\n"
                                      "  controller.feedback.scale: {start: -0.9, stop: -0.1, num: 1000}\n")
    t0 = time.perf_counter()
    line = one_line(runner.invoke(app, ["sweep", "sw.yaml", "-q", "-o", "s.h5"]))
    assert time.perf_counter() - t0 < 5 and "1000000 points x" in line and "--max-work" in line
    # axes that change the work per point: counted as the points are built
    (tmp_path / "sw.yaml").write_text("base: exp.yaml\naxes:\n  iterations: [20, 40, 60]\n  evaluation: [false]\n")
    per = [max(1000, it * N) for it in (20, 40, 60)]
    line = one_line(runner.invoke(app, ["sweep", "sw.yaml", "-q", "-o", "s.h5", "--max-work", str(sum(per) - 1)]))
    assert f"the work of points 0 .. 2 (of 3) = {sum(per):.3g} simulated samples" in line
    assert not (tmp_path / "s.h5").exists()


@pytest.mark.process
def test_plain_progress_lines_when_stdout_is_not_a_terminal(tmp_path):
    write(tmp_path)
    (tmp_path / "sw.yaml").write_text("base: exp.yaml\naxes:\n  controller.epsilon: [0.3, 0.5]\n")
    env = dict(os.environ, ILCRUN_PROGRESS_INTERVAL="0")
    p = subprocess.run([sys.executable, "-m", "ilcrun", "run", "exp.yaml", "-o", "r.h5"], cwd=tmp_path, env=env,
                       capture_output=True, text=True, timeout=120)
    assert p.returncode == 0, p.stderr
    lines = [ln for ln in p.stdout.splitlines() if ln.startswith("progress: ")]
    assert len(lines) >= 3 and "\x1b" not in p.stdout  # one per rollout, no cursor movement or colour
    assert re.match(r"progress: two_link_literal: rollouts 1/3 \(33 %\), rms [0-9.e+-]+, elapsed \d+ s", lines[0]), lines[0]
    p = subprocess.run([sys.executable, "-m", "ilcrun", "sweep", "sw.yaml", "-o", "s.h5"], cwd=tmp_path, env=env,
                       capture_output=True, text=True, timeout=120)
    assert p.returncode == 0, p.stderr
    assert "progress: sw.yaml: validating points 2/2 (100 %)" in p.stdout
    assert any(re.match(r"progress: sw: points [0-9.]+/2 \(\d+ %\)", ln) for ln in p.stdout.splitlines()), p.stdout
    p = subprocess.run([sys.executable, "-m", "ilcrun", "run", "exp.yaml", "-q", "-o", "r2.h5"], cwd=tmp_path, env=env,
                       capture_output=True, text=True, timeout=120)
    assert p.returncode == 0 and "progress:" not in p.stdout
    p = subprocess.run([sys.executable, "-m", "ilcrun", "rerun", "r.h5", "-o", "r4.h5"], cwd=tmp_path, env=env,
                       capture_output=True, text=True, timeout=120)
    assert p.returncode == 0 and "progress: rerun of r.h5: rollouts 3, elapsed" in p.stdout, p.stdout
    # the default interval: a short run prints no progress line at all
    p = subprocess.run([sys.executable, "-m", "ilcrun", "run", "exp.yaml", "-o", "r3.h5"], cwd=tmp_path,
                       env={k: v for k, v in os.environ.items() if k != "ILCRUN_PROGRESS_INTERVAL"},
                       capture_output=True, text=True, timeout=120)
    assert p.returncode == 0 and "progress:" not in p.stdout


# ------------------------------------------------------------------ URDF numbers, model checks, extreme values

def _mimic(u):
    return u.replace('<child link="link2"/>', '<child link="link2"/>\n    <mimic joint="shoulder" multiplier="2"/>')


URDF_CASES = [  # (id, URDF, the line it names (a needle), expected text)
    ("mass-nan", URDF.replace(MASS, '<mass value="nan"/>', 1), 'value="nan"', "link 'link1' <mass value=\"nan\">: must be a finite number"),
    ("mass-abc", URDF.replace(MASS, '<mass value="abc"/>', 1), 'value="abc"', "<mass value=\"abc\">: must be a finite number"),
    ("mass-inf", URDF.replace(MASS, '<mass value="1e309"/>', 1), "1e309", "<mass value=\"1e309\">: must be a finite number"),
    ("inertia-inf", URDF.replace('izz="0.01"', 'izz="-1e999"', 1), "-1e999", "<inertia izz=\"-1e999\">: must be a finite number"),
    ("origin-count", URDF.replace('<origin xyz="0 0 -0.089" rpy="0 0 0"/>', '<origin xyz="0 0" rpy="0 0 0"/>', 1),
     'xyz="0 0"', "joint 'elbow' <origin xyz=\"0 0\">: must be 3 finite numbers"),
    ("rpy-nan", URDF.replace('<origin xyz="0 0 -0.085" rpy="0 0 0"/>', '<origin xyz="0 0 -0.085" rpy="0 nan 0"/>', 1),
     "0 nan 0", "link 'link1' <origin rpy=\"0 nan 0\">: must be 3 finite numbers"),
    ("limit-abc", URDF.replace('effort="1000"', 'effort="lots"', 1), "lots", "joint 'shoulder' <limit effort=\"lots\">"),
    ("mimic", _mimic(URDF), "<mimic", "joint 'elbow' has <mimic>: coupled (mimic) joints are not supported"),
    ("mass-negative", URDF.replace(MASS, '<mass value="-0.2"/>', 1), 'value="-0.2"', "link 'link1' <mass value=\"-0.2\">: a mass must be >= 0"),
    ("mass-zero-moving", URDF.replace(MASS, '<mass value="0"/>', 2).replace('<mass value="0"/>', MASS, 1), 'value="0"',
     "link 'link2' (moved by joint 'elbow') has mass 0: a link that a joint moves needs a positive mass"),
    ("inertia-negative", URDF.replace('iyy="0.01"', 'iyy="-0.01"', 1), 'iyy="-0.01"', "link 'link1' <inertia>: the inertia matrix must be positive definite"),
    ("inertia-not-pd", URDF.replace('ixz="0"', 'ixz="0.3"', 1), 'ixz="0.3"', "the inertia matrix must be positive definite, its eigenvalues are -0.29"),
    ("inertia-zero", URDF.replace('ixx="0.01" iyy="0.01" izz="0.01"', 'ixx="0" iyy="0" izz="0"', 1), 'ixx="0"', "must be positive definite"),
    ("axis-zero", URDF.replace('<axis xyz="0 1 0"/>', '<axis xyz="0 0 0"/>', 2).replace('<axis xyz="0 0 0"/>', '<axis xyz="0 1 0"/>', 1),
     '<axis xyz="0 0 0"', "joint 'elbow' <axis xyz=\"0 0 0\">: a moving joint needs a non-zero axis"),
]


@pytest.mark.parametrize("urdf,needle,expected", [c[1:] for c in URDF_CASES], ids=[c[0] for c in URDF_CASES])
def test_urdf_numbers_and_model_are_checked_before_urdfdom(tmp_path, monkeypatch, urdf, needle, expected):
    monkeypatch.chdir(tmp_path)
    write(tmp_path, urdf=urdf)
    line = one_line(runner.invoke(app, ["run", "exp.yaml", "-q", "-o", "out.h5"]))
    lines = urdf.splitlines()
    n = next(i for i, ln in enumerate(lines) if needle in ln and (needle != 'value="0"' or i > 25)) + 1
    assert line.startswith(f"error: exp.yaml: robot.urdf = 'bad.urdf': line {n}: "), line
    assert expected in line, line
    assert not (tmp_path / "out.h5").exists()


@pytest.mark.process
def test_urdfdom_error_output_of_a_model_it_still_builds_is_the_one_line(tmp_path):
    """urdfdom prints 'Error:' on the C-level stderr and builds the model without the element: a real process."""
    write(tmp_path, urdf=URDF.replace('<link name="tip"/>', '<link name="tip"><visual><geometry><mesh/></geometry></visual></link>'))
    p = subprocess.run([sys.executable, "-m", "ilcrun", "run", "exp.yaml", "-q", "-o", "out.h5"], cwd=tmp_path,
                       capture_output=True, text=True, timeout=120)
    assert p.returncode == 2 and p.stdout == "" and len(p.stderr.strip().splitlines()) == 1, p.stderr
    assert "robot.urdf = 'bad.urdf': does not parse as a URDF: Mesh must contain a filename attribute" in p.stderr
    assert "link.cpp" not in p.stderr and not (tmp_path / "out.h5").exists()


@pytest.mark.parametrize("change,expected", [
    (dict(urdf=re.sub(r"<inertial>.*?</inertial>", "", URDF, flags=re.S)), "the mass matrix M(q) at q = 0 is singular"),
    (dict(urdf=URDF.replace(MASS, '<mass value="1e300"/>')), "the mass matrix M(q) at q = 0 has entries of"),
    (dict(args=["--set", "robot.stiffness=1e308"]), "(--set robot.stiffness): robot.stiffness = [1e+308, 1e+308]: M(q)^-1 K reaches inf"),
    (dict(args=["--set", "robot.stiffness=[0.5, 1e200]"]), "robot.stiffness = [0.5, 1e+200]: M(q)^-1 K reaches"),
    (dict(args=["--set", "robot.damping=1e250"]), "robot.damping = [1e+250, 1e+250]: M(q)^-1 H reaches"),
    (dict(args=["--set", "robot.armature=1e308"]), "robot.armature = [1e+308, 1e+308]: M(q) would have entries"),
    (dict(args=["--set", "robot.armature=[0, 1e16]"]), "robot.armature = [0.0, 1e+16]: makes M(q) ill-conditioned"),
    (dict(args=["--set", "robot.gravity=[0, 0, -1e305]"]), "robot.gravity = [0.0, 0.0, -1e+305]: M(q)^-1 G(q) reaches"),
    (dict(args=["--set", "plant.scale.stiffness=[1e300]"]), "M(q)^-1 K reaches"),
    (dict(args=["--set", "robot.rest=[0, 1e308]"]), "(--set robot.rest): robot.rest = [0.0, 1e+308]: M(q)^-1 K q_rest reaches"),
    (dict(args=["--set", "output.C=[[1e200, 1e200]]"]), "(--set output.C): output.C: D(x0) = J M^-1 S at q0 reaches 1.7"),
    (dict(args=["--set", "q0=[1e300, 0]"]), "(--set q0): q0 = [1e+300, 0.0]: |q0| of joint 'shoulder' exceeds divergence.q_max = 100"),
    (dict(args=["--set", "reference.tf=1e-200"]), "(--set reference.tf): reference: the minimum-jerk reference from y0 = [0.0]"),
    (dict(args=["--set", "reference.yf=[1e300]"]), "has a derivative of order 0 beyond 1e+100"),
    (dict(args=["--set", "plant.scale.inertia=[1e-300]", "--set", "plant.scale.mass=[1e-300]"]), "M(q) at q = 0 is singular"),
])
def test_extreme_models_are_caught_where_they_first_matter(tmp_path, monkeypatch, change, expected):
    monkeypatch.chdir(tmp_path)
    write(tmp_path, urdf=change.get("urdf"))
    line = one_line(runner.invoke(app, ["run", "exp.yaml", "-q", "-o", "out.h5", *change.get("args", [])]))
    assert line.startswith("error: exp.yaml") and expected in line, line
    assert not (tmp_path / "out.h5").exists()


@pytest.mark.slow  # four runs and four certifications
def test_extreme_law_numbers_never_give_a_traceback(tmp_path, monkeypatch):
    """Finite but absurd gains or outputs: the run (a result, diverged) or one line; the analysis says what it could
    not compute instead of a LinAlgError."""
    monkeypatch.chdir(tmp_path)
    write(tmp_path)
    for args in (["--set", "robot.stiffness=1e30"], ["--set", "output.C=[[1e308, 1e308]]"],
                 ["--set", "controller.feedback.upsilon=[1e308, 1, 1]"],
                 ["--set", "robot.stiffness=1e30", "--set", "controller.gain_rule=kappa"]):
        r = runner.invoke(app, ["run", "exp.yaml", "-o", "out.h5", "--force", *args])
        assert r.exception is None or isinstance(r.exception, SystemExit), (args, repr(r.exception))
        assert "Traceback" not in r.output and r.exit_code in (0, 1, 2), (args, r.output)
        if r.exit_code:  # one line; a verdict (exit 1: no law of the configured kind) shows its table and diagnosis
            lines = r.output.strip().splitlines()
            assert len(lines) == 1 or (r.exit_code == 1 and lines[-1].startswith("error: ")
                                       and sum(ln.startswith("error: ") for ln in lines) == 1), r.output
        r = runner.invoke(app, ["certify", "exp.yaml", *args])
        assert r.exception is None or isinstance(r.exception, SystemExit), (args, repr(r.exception))


# ------------------------------------------------------------------ damaged result files

@pytest.fixture(scope="module")
def good_files(tmp_path_factory, short_run):
    d = tmp_path_factory.mktemp("good")
    write(d, short_raw())  # 401 samples: the larger arrays are compressed in chunks
    (d / "sw.yaml").write_text("base: exp.yaml\naxes:\n  controller.epsilon: [0.3, 0.5, 0.7]\n")
    shutil.copyfile(short_run, d / "run.h5")  # the run of exp.yaml (the session's short run)
    assert runner.invoke(app, ["sweep", str(d / "sw.yaml"), "-q", "-o", str(d / "sweep.h5")]).exit_code == 0
    return d


def _copy_edit(src, dst, fn):
    shutil.copyfile(src, dst)
    with h5py.File(dst, "r+") as f:
        fn(f)


def _flip(src, dst, member="iterations/0001/q"):
    with h5py.File(src, "r") as f:
        off = f[member].id.get_chunk_info(0).byte_offset
    b = bytearray(Path(src).read_bytes())
    for i in range(off + 8, off + 40):
        b[i] ^= 0x5A
    Path(dst).write_bytes(bytes(b))


def _replace(path, value):
    def f(h):
        del h[path]
        h[path] = value
    return f


DAMAGE = [  # (id, how, the member named, what is said)
    ("flipped-bytes", lambda s, d: _flip(s, d), "/iterations/0001/q", "its data cannot be read"),
    ("flipped-bytes-evaluation", lambda s, d: _flip(s, d, "evaluation/y"), "/evaluation/y", "its data cannot be read"),
    ("wrong-shape", lambda s, d: _copy_edit(s, d, _replace("iterations/0000/q", np.zeros((401, 3)))), "/iterations/0000/q",
     "shape [401, 3] does not match [401, 2]"),
    ("wrong-samples", lambda s, d: _copy_edit(s, d, _replace("iterations/0001/u", np.zeros((5, 1)))), "/iterations/0001/u",
     "shape [5, 1] does not match [401, 1]"),
    ("numeric-urdf", lambda s, d: _copy_edit(s, d, _replace("model/urdf", 3.0)), "/model/urdf", "holds float64 of shape [], not text"),
    ("text-array", lambda s, d: _copy_edit(s, d, _replace("reference/t", np.array([b"a", b"b"]))), "/reference/t", "not numbers"),
    ("external-link", lambda s, d: _copy_edit(s, d, lambda h: h.__setitem__("x", h5py.ExternalLink("/etc/hostname", "/a"))),
     "/x", "an external link to /etc/hostname:/a"),
    ("dangling-soft-link", lambda s, d: _copy_edit(s, d, lambda h: h.__setitem__("model/y", h5py.SoftLink("/nowhere"))),
     "/model/y", "a soft link to /nowhere, which does not exist"),
    ("config-not-json", lambda s, d: _copy_edit(s, d, _replace("config_resolved", "{not json")), "/config_resolved", "is not valid JSON"),
    ("stability-shape", lambda s, d: _copy_edit(s, d, _replace("stability/K_closed", np.zeros(3))), "/stability/K_closed",
     "has 1 dimensions, expected 2"),
    ("stability-flag-array", lambda s, d: _copy_edit(s, d, _replace("stability/stable_closed", np.zeros(2, bool))),
     "/stability/stable_closed", "has 1 dimensions, expected 0"),
    ("not-utf8", lambda s, d: _copy_edit(s, d, lambda h: h.attrs.__setitem__("name", np.bytes_(b"\xff\xfe"))), "/@name",
     "holds text that is not valid UTF-8"),
]


@pytest.mark.parametrize("how,member,what", [c[1:] for c in DAMAGE], ids=[c[0] for c in DAMAGE])
def test_damaged_run_files_are_one_line_naming_the_member(tmp_path, monkeypatch, good_files, how, member, what):
    monkeypatch.chdir(tmp_path)
    how(good_files / "run.h5", tmp_path / "bad.h5")
    for cmd in (["report", "bad.h5", "-q", "-o", "rep"], ["rerun", "bad.h5", "-q", "-o", "new.h5"]):
        line = one_line(runner.invoke(app, cmd))
        assert line.startswith(f"error: bad.h5: damaged result file: {member}: ") and what in line, line
    assert not (tmp_path / "new.h5").exists() and not (tmp_path / "rep" / "index.md").exists()


def test_rerun_compares_links_and_what_is_behind_them(tmp_path, monkeypatch, good_files):
    monkeypatch.chdir(tmp_path)

    def hide(h):
        h.create_group("hidden")
        h["hidden/payload"] = np.arange(4.0)
        h["extra"] = h5py.SoftLink("/hidden")
        h["model/alias"] = h5py.SoftLink("/model/K")

    _copy_edit(good_files / "run.h5", tmp_path / "orig.h5", hide)
    r = runner.invoke(app, ["rerun", "orig.h5", "-o", "new.h5"])
    assert r.exit_code == 1, r.output
    out = r.output.replace("\n", " ")
    assert "DIFFERENT" in out and "identical" not in out
    assert "extra (soft link to /hidden): missing in the rerun" in out
    assert "alias (soft link to /model/K): missing in the rerun" in out
    assert "/hidden: (the whole group): missing in the rerun" in out
    # the plain file reruns identical (links compared only where they are)
    r = runner.invoke(app, ["rerun", str(good_files / "run.h5"), "-o", "same.h5"])
    assert r.exit_code == 0 and "identical" in r.output


def test_resume_of_a_damaged_sweep_file_is_one_line(tmp_path, monkeypatch, good_files):
    monkeypatch.chdir(tmp_path)
    shutil.copyfile(good_files / "exp.yaml", tmp_path / "exp.yaml")
    shutil.copyfile(good_files / "sw.yaml", tmp_path / "sw.yaml")
    cases = [
        (lambda h: h["points/0001"].attrs.__delitem__("params_key"), "/points/0001@params_key: missing"),
        (lambda h: h["points/0002"].attrs.__setitem__("params", "{oops"), "/points/0002@params: is not valid JSON"),
        (lambda h: h["points/0000"].attrs.__setitem__("params_key", 7), "/points/0000@params_key: holds"),
        (lambda h: h.__setitem__("evil", h5py.ExternalLink("/etc/hostname", "/")), "/evil: an external link"),
    ]
    for fn, what in cases:
        _copy_edit(good_files / "sweep.h5", tmp_path / "s.h5", fn)
        before = (tmp_path / "s.h5").read_bytes()
        line = one_line(runner.invoke(app, ["sweep", "sw.yaml", "-q", "--resume", "-o", "s.h5"]))
        assert line.startswith(f"error: s.h5: damaged result file: {what}") and "--force to start over" in line, line
        assert (tmp_path / "s.h5").read_bytes() == before and not list(tmp_path.glob(".s.h5.*.tmp"))
    _copy_edit(good_files / "sweep.h5", tmp_path / "s.h5", cases[0][0])
    line = one_line(runner.invoke(app, ["report", "s.h5", "-q", "-o", "rep"]))
    assert "damaged result file: /points/0001@params_key: missing" in line


# ------------------------------------------------------------------ disk full

def test_disk_full_before_a_rollout_is_one_line_and_keeps_the_finished_trials(tmp_path, monkeypatch):
    """ENOSPC injected: the folder reports no room once two trials are written (checked before every rollout)."""
    monkeypatch.chdir(tmp_path)
    write(tmp_path, short_raw(iterations=4))
    import ilcrun.results.run_writer as storage

    calls = {"n": 0}
    real = shutil.disk_usage

    def usage(path):
        calls["n"] += 1
        u = real(path)
        return u if calls["n"] <= 2 else type(u)(u.total, u.total, 1000)

    monkeypatch.setattr(storage.shutil, "disk_usage", usage)
    r = runner.invoke(app, ["run", "exp.yaml", "-q", "-o", "out.h5"])
    line = one_line(r, code=1)
    assert line.startswith("error: out.h5: no space left on device (") and "1000 bytes free" in line
    assert "[2 finished trials saved in out.h5" in line and "status incomplete]" in line
    with h5py.File(tmp_path / "out.h5", "r") as f:
        assert f.attrs["status"] == "incomplete" and sorted(f["iterations"]) == ["0000", "0001"]
        assert "no space left on device" in f.attrs["message"]


def _can_mount() -> bool:
    if not (hasattr(os, "geteuid") and os.geteuid() == 0 and shutil.which("mount")):
        return False
    d = Path("/tmp") / f"ilcrun-mount-probe-{os.getpid()}"
    d.mkdir(exist_ok=True)
    ok = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=64k", "tmpfs", str(d)], capture_output=True).returncode == 0
    if ok:
        subprocess.run(["umount", str(d)], check=False)
    d.rmdir()
    return ok


@pytest.mark.process
@pytest.mark.skipif(not _can_mount(), reason="needs to mount a tmpfs (root)")
def test_disk_full_during_a_write_on_a_real_tiny_filesystem(tmp_path):
    """A real ENOSPC inside HDF5's write (the space check before the rollout disabled): one line, exit 1, no crash
    (HDF5 used to segfault closing the file), and the trials flushed before are readable."""
    full = tmp_path / "full"
    full.mkdir()
    write(tmp_path, tiny_raw(iterations=30, horizon=2.0, dt=0.005, **{"reference": {"kind": "min_jerk", "y0": [0], "yf": ["pi/2"], "tf": 1.0}}))
    subprocess.run(["mount", "-t", "tmpfs", "-o", "size=200k", "tmpfs", str(full)], check=True)
    try:
        code = ("import sys, ilcrun.results.run_writer as s; s.SPACE_MARGIN = -10**12; from ilcrun.cli import app; "
                "sys.argv = ['ilcrun'] + sys.argv[1:]; app()")
        p = subprocess.run([sys.executable, "-c", code, "run", "exp.yaml", "-q", "-o", str(full / "r.h5")],
                           cwd=tmp_path, capture_output=True, text=True, timeout=120)
        assert p.returncode == 1, (p.returncode, p.stderr[-2000:])
        assert len(p.stderr.strip().splitlines()) == 1 and "no space left on device" in p.stderr, p.stderr[-2000:]
        (folder,) = full.glob(".r.h5.*.run")  # the finished trials are the run folder's pieces, each whole
        pieces = sorted(folder.glob("iter_*.h5"))
        assert len(pieces) >= 1 and [p.name for p in pieces] == [f"iter_{j:04d}.h5" for j in range(len(pieces))]
        for piece in pieces:
            with h5py.File(piece, "r") as f:
                assert _readable(f, "rollout")
    finally:
        subprocess.run(["umount", str(full)], check=False)


def _readable(f, g):
    try:
        return "rms" in f[g].attrs and f[g]["q"][()].shape[0] > 0
    except Exception:  # noqa: BLE001 - the trial being written when the disk filled
        return False


# ------------------------------------------------------------------ sweeps: targets, schedulers, workers

def test_sweep_targets_and_schedulers_that_cannot_work_are_one_line(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    write(tmp_path)
    (tmp_path / "sw.yaml").write_text("base: exp.yaml\naxes:\n  controller.epsilon: [0.3, 0.5]\n")
    line = one_line(runner.invoke(app, ["sweep", "sw.yaml", "-q", "-o", "exp.yaml/s.h5"]))
    assert line == "error: exp.yaml/s.h5: cannot write a result file there (File exists: exp.yaml)"
    for bad in ("nonsense", "http://127.0.0.1:8786", "tcp://"):
        line = one_line(runner.invoke(app, ["sweep", "sw.yaml", "-q", "-o", "s.h5", "--scheduler", bad]))
        assert f"--scheduler {bad!r}: not a Dask scheduler address" in line
    assert not (tmp_path / "s.h5").exists() and not list(tmp_path.glob(".s.h5.*"))
    # a read-only folder (as root, permissions do not stop writes: the OS refusing is simulated)
    from types import SimpleNamespace

    import ilcrun.results.run_writer as run_writer

    def refuse(*a, **k):
        raise PermissionError(13, "Permission denied", str(tmp_path / "ro"))

    (tmp_path / "ro").mkdir()
    monkeypatch.setattr(run_writer, "tempfile", SimpleNamespace(TemporaryFile=refuse))
    line = one_line(runner.invoke(app, ["sweep", "sw.yaml", "-q", "-o", "ro/s.h5"]))
    assert line == "error: ro/s.h5: cannot write a result file there (Permission denied: ro)"


def _cpu_ticks(pid: int) -> int:
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
        return int(fields[11]) + int(fields[12])  # utime + stime
    except (OSError, IndexError, ValueError):
        return 0


def _children(pid: int) -> list[int]:
    out = []
    for d in Path("/proc").iterdir():
        if d.name.isdigit():
            try:
                fields = (d / "stat").read_text().rsplit(")", 1)[1].split()
            except OSError:
                continue
            if int(fields[1]) == pid:
                out.append(int(d.name))
    return out


@pytest.mark.faults
@pytest.mark.skipif(not Path("/proc").is_dir(), reason="needs /proc to find the worker processes")
def test_a_killed_sweep_worker_is_one_line(tmp_path):
    raw = short_raw(horizon=4.0, dt=0.002, iterations=4)
    raw["robot"]["urdf"] = str(ROOT / "robots" / "two_link.urdf")
    write(tmp_path, raw)
    (tmp_path / "sw.yaml").write_text("base: exp.yaml\naxes:\n  controller.epsilon: [0.2, 0.3, 0.4, 0.5]\n")
    proc = subprocess.Popen([sys.executable, "-m", "ilcrun", "sweep", "sw.yaml", "-q", "-o", "s.h5", "--workers", "2",
                             "--chunk", "1"], cwd=tmp_path, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    victim, t0 = None, time.monotonic()
    while victim is None and time.monotonic() - t0 < 60 and proc.poll() is None:
        busy = [k for k in _children(proc.pid) if _cpu_ticks(k) > 30]  # a pool worker simulating (not the manager)
        if busy:
            victim = busy[0]
        time.sleep(0.05)
    assert victim is not None, "no busy worker process seen"
    os.kill(victim, signal.SIGKILL)
    out, err = proc.communicate(timeout=120)
    assert proc.returncode == 1, (proc.returncode, err)
    assert len(err.strip().splitlines()) == 1 and "Traceback" not in err, err
    # what was kept is named (the finished trials of the run folder), or that nothing had finished yet
    assert "a sweep worker process died" in err and ("complete it with --resume" in err or "nothing saved" in err)


# ------------------------------------------------------------------ names with console markup

def test_names_with_markup_and_tex_are_printed_as_they_are(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    name = "arm [/] [bold]x $\\frac{a$"
    write(tmp_path, tiny_raw(name=name))
    r = runner.invoke(app, ["run", "exp.yaml", "-o", "out[/].h5"])
    assert r.exit_code == 0, r.output
    assert f"{name}: 2 iterations" in r.output.replace("\n", " ") and "wrote out[/].h5 (status complete" in r.output
    with h5py.File(tmp_path / "out[/].h5", "r") as f:
        assert f.attrs["name"] == name and len(f["iterations"]) == 2
    r = runner.invoke(app, ["report", "out[/].h5", "-o", "rep"])
    assert r.exit_code == 0 and "(6 figures, 0 skipped)" in r.output, r.output
    assert name in r.output
    (tmp_path / "s[x].yaml").write_text("base: exp.yaml\naxes:\n  controller.epsilon: [0.3, 0.5]\n")
    r = runner.invoke(app, ["sweep", "s[x].yaml", "-o", "s[/].h5"])
    assert r.exit_code == 0 and "sweep s[x]: 2 of 2 points" in r.output and "wrote s[/].h5: 2 points" in r.output


@pytest.mark.skipif(not _can_mount(), reason="needs to mount a tmpfs (root)")
def test_outputs_in_a_really_read_only_folder_are_one_line(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    write(tmp_path)
    (tmp_path / "sw.yaml").write_text("base: exp.yaml\naxes:\n  controller.epsilon: [0.3, 0.5]\n")
    ro = tmp_path / "ro"
    ro.mkdir()
    subprocess.run(["mount", "-t", "tmpfs", "-o", "size=64k,ro", "tmpfs", str(ro)], check=True)
    try:
        for cmd in (["run", "exp.yaml", "-q", "-o", "ro/r.h5"], ["sweep", "sw.yaml", "-q", "-o", "ro/s.h5"]):
            line = one_line(runner.invoke(app, cmd))
            assert line == f"error: {cmd[-1]}: cannot write a result file there (Read-only file system: ro)", line
        assert list(ro.iterdir()) == []
    finally:
        subprocess.run(["umount", str(ro)], check=False)


@pytest.mark.process
def test_an_overflowing_reference_is_one_line_in_a_real_process(tmp_path):
    """numpy's overflow warnings would be lines of their own on stderr: only the one error line is printed."""
    write(tmp_path)
    p = subprocess.run([sys.executable, "-m", "ilcrun", "run", "exp.yaml", "-q", "-o", "o.h5", "--set", "reference.tf=1e-300"],
                       cwd=tmp_path, capture_output=True, text=True, timeout=120)
    assert p.returncode == 2 and len(p.stderr.strip().splitlines()) == 1, p.stderr
    assert "reference: the minimum-jerk reference from y0 = [0.0]" in p.stderr and "Warning" not in p.stderr


@pytest.mark.process
def test_disk_full_in_a_sweep_is_one_line_and_keeps_the_finished_points(tmp_path):
    """ENOSPC injected into the second point's write (a real process: the failed file is never closed, the process
    ends at once): one line, exit 1, the first point readable in the kept file."""
    raw = tiny_raw()
    raw["safety"] = {"enabled": False}  # about the disk, not the envelope: a point of this fast tiny motion passes 200 rad/s
    write(tmp_path, raw)
    (tmp_path / "sw.yaml").write_text("base: exp.yaml\naxes:\n  controller.epsilon: [0.3, 0.5, 0.7]\n")
    code = ("import errno, sys, ilcrun.sweep as sw\n"
            "real = sw.SweepWriter._row\n"
            "n = [0]\n"
            "def row(self, g):\n"
            "    n[0] += 1\n"
            "    if n[0] == 2:\n"
            "        raise OSError(errno.ENOSPC, 'No space left on device')\n"
            "    return real(self, g)\n"
            "sw.SweepWriter._row = row\n"
            "from ilcrun.cli import app\n"
            "sys.argv = ['ilcrun'] + sys.argv[1:]\n"
            "app()\n")
    p = subprocess.run([sys.executable, "-c", code, "sweep", "sw.yaml", "-q", "-o", "s.h5"], cwd=tmp_path,
                       capture_output=True, text=True, timeout=120)
    assert p.returncode == 1, p.stderr
    assert len(p.stderr.strip().splitlines()) == 1 and p.stderr.startswith("error: s.h5: no space left on device"), p.stderr
    assert "3 finished points saved in" in p.stderr and "complete it with --resume" in p.stderr
    (folder,) = tmp_path.glob(".s.h5.*.run")  # the finished points are the run folder's pieces
    with h5py.File(folder / "point_000000.h5", "r") as f:
        g = f["point"]
        assert g.attrs["done"] and g.attrs["status"] == "complete" and len(g["summary/rms"][()]) == 2


@pytest.mark.slow  # a report of six figures and a rerun
def test_a_group_linked_into_itself_is_walked_once_and_compared(tmp_path, monkeypatch, good_files):
    monkeypatch.chdir(tmp_path)
    _copy_edit(good_files / "run.h5", tmp_path / "cyc.h5", lambda h: h.__setitem__("model/loop", h["model"]))
    t0 = time.perf_counter()
    r = runner.invoke(app, ["report", "cyc.h5", "-q", "-o", "rep"])
    assert r.exit_code == 0 and time.perf_counter() - t0 < 30, r.output
    r = runner.invoke(app, ["rerun", "cyc.h5", "-o", "new.h5"])
    assert r.exit_code == 1 and "identical" not in r.output, r.output
    assert "/model: loop (a second link to the group /model): missing in the rerun" in r.output.replace("\n", " ")


@pytest.mark.process
def test_command_line_usage_errors_are_one_line_exit_2(tmp_path):
    write(tmp_path)
    for args, text in ((["run", "exp.yaml", "--bogus"], "error: ilcrun run: No such option: --bogus (see ilcrun run --help)"),
                       (["run", "exp.yaml", "--max-work", "0"], "error: ilcrun run: Invalid value for '--max-work'"),
                       (["sweep", "sw.yaml", "--workers", "zero"], "error: ilcrun sweep: Invalid value for '--workers'"),
                       (["sweep"], "error: ilcrun sweep: Missing argument"),
                       (["nocmd"], "error: ilcrun: No such command 'nocmd'")):
        p = subprocess.run([sys.executable, "-m", "ilcrun", *args], cwd=tmp_path, capture_output=True, text=True, timeout=60)
        assert p.returncode == 2 and p.stdout == "" and len(p.stderr.strip().splitlines()) == 1, (args, p.stderr)
        assert p.stderr.startswith(text), (args, p.stderr)
    p = subprocess.run([sys.executable, "-m", "ilcrun"], cwd=tmp_path, capture_output=True, text=True, timeout=60)
    assert p.returncode == 2 and "Usage: ilcrun" in p.stdout and p.stderr == ""  # no command: the help
