"""`ilcrun codegen`: the real-arm controller as C, built with the system compiler and replayed on simulated trials.

The logged inputs the C controller is compared with come from trials simulated on the Pinocchio backend (the core's
numpy step with Pinocchio's ABA and kinematics), so the C code generated from the CasADi transcription is checked
against an independent computation of law (4), including the input limits; the C API's checks are exercised from a
C program of the test linked against the library as the docs say.
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import yaml
from conftest import ROOT, short_raw

from ilcrun.real_arm.codegen import FILES

CC = shutil.which("cc")
MAKE = shutil.which("make")
needs_cc = pytest.mark.skipif(CC is None or MAKE is None,
                              reason=f"no {'C compiler (cc)' if CC is None else 'make'} on PATH: the generated C "
                                     "controller cannot be built on this machine")
ENV = {**os.environ, "PYTHONPATH": str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", "")}
SHORT = {"horizon": 0.5, "dt": 0.01, "reference.tf": 0.4, "simulation.backend": "pinocchio"}
ARIMOTO = {"controller.feedforward.rule": "arimoto", "controller.feedforward.upsilon": [1.0, 0.1]}
CASES = {
    "paper_model": {"controller.feedback.loop": "model"},
    "paper_previous_step": {"controller.feedback.loop": "previous_step"},
    # the tip's angle as a frame output, the CSV without y columns: y''_{k-1} from q''_{k-1} (ilc_controller_step_ddq)
    "paper_previous_step_frame_ddq": {"controller.feedback.loop": "previous_step",
                                      "output": {"kind": "frame_angle", "frame": "tip"}},
    # a pd feedback whose input limit binds (trial inputs reach 11 N m without it)
    "pd_limited": {"controller.feedback.kind": "pd", "controller.feedback.kp": 1.5, "controller.feedback.kd": 0.3,
                   "robot.effort_limits": [2.0], **ARIMOTO},
}
LIMIT = 2.0


def ilcrun(*args, check: bool = True) -> subprocess.CompletedProcess:
    proc = subprocess.run([sys.executable, "-m", "ilcrun", *map(str, args)], capture_output=True, text=True,
                          timeout=600, env=ENV)
    if check:
        assert proc.returncode == 0, proc.stderr
    return proc


def make(folder: Path) -> None:
    proc = subprocess.run([MAKE, "-s", "-C", str(folder)], capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stdout + proc.stderr


def replay(folder: Path, csv: Path, *opts) -> subprocess.CompletedProcess:
    return subprocess.run([str(folder / "replay"), *opts, str(csv)], capture_output=True, text=True, timeout=600)


def parse(proc, note: bool = False) -> tuple[float, float]:
    """(X, Y) of replay's two lines `max_abs_diff X` and `us_per_call Y`; ``note``: stderr holds the one note of a
    difference above 1e-6 max(1, max|u|) (else nothing)."""
    assert proc.returncode == 0, proc.stderr
    lines = proc.stdout.splitlines()
    assert len(lines) == 2, proc.stdout + proc.stderr
    if note:
        assert len(proc.stderr.splitlines()) == 1 and "replay: note:" in proc.stderr, proc.stderr
        assert "this trial was not run by this controller" in proc.stderr, proc.stderr
    else:
        assert proc.stderr == "", proc.stderr
    k0, x = lines[0].split()
    k1, y = lines[1].split()
    assert (k0, k1) == ("max_abs_diff", "us_per_call")
    return float(x), float(y)


def read_csv(path: Path) -> tuple[list[str], np.ndarray]:
    lines = path.read_text().splitlines()
    return lines[0].split(","), np.array([[float(v) for v in ln.split(",")] for ln in lines[1:]])


def build(tmp: Path, name: str, changes: dict, trial: int = 1, no_y: bool = False) -> tuple[Path, Path, Path]:
    """Run the short case, export trial ``trial`` to CSV, generate and build its C controller: (run, csv, folder)."""
    raw = short_raw(**{**SHORT, **changes})
    raw["disturbances"] = []
    raw["evaluation"] = False
    cfg = tmp / f"{name}.yaml"
    cfg.write_text(yaml.safe_dump(raw, sort_keys=False))
    run, csv, folder = tmp / f"{name}.h5", tmp / f"{name}.csv", tmp / f"{name}_c"
    proc = ilcrun("run", cfg, "-o", run, "-q", check=False)
    # a limit below the holding input (pd_limited: 2 N m < 2.27 N m) is a verdict on the target, exit 1, trials written
    assert proc.returncode == 0 or (proc.returncode == 1 and "no law can hold the target" in proc.stderr
                                    and run.is_file()), proc.stderr
    ilcrun("export", run, "--trial", trial, "-o", csv, "-q", *(["--no-y"] if no_y else []))
    proc = ilcrun("codegen", run, "--trial", trial, "-o", folder)
    assert f"the C controller of learning trial {trial} of {run.name}" in proc.stdout, proc.stdout
    make(folder)
    return run, csv, folder


@pytest.fixture(scope="module")
def lab(tmp_path_factory):
    """get(case) -> (tmp, run, csv, folder), each case built once per module."""
    tmp = tmp_path_factory.mktemp("codegen")
    done: dict = {}

    def get(case: str):
        if case not in done:
            done[case] = (tmp, *build(tmp, case, CASES[case], no_y=case.endswith("_ddq")))
        return done[case]

    return get


@pytest.fixture(scope="module")
def paper_model(lab):
    return lab("paper_model")


# ------------------------------------------------------------------------------------------------ replay
@pytest.mark.process
@needs_cc
@pytest.mark.parametrize("case", list(CASES))
def test_replay_of_a_simulated_trial_reproduces_the_logged_input(case, lab):
    """The C controller's u at every sample of a simulated trial (Pinocchio backend) equals the logged u to 1e-9 of
    max |u|: the paper's feedback with both loop resolutions (y''_{k-1} from the ddy columns, or from q''_{k-1}
    through the generated J q'' + J' q'), and a pd feedback whose input limit binds."""
    _, _, csv, folder = lab(case)
    head, data = read_csv(csv)
    assert ("ddy_0" in head) != case.endswith("_ddq")
    u = data[:, [i for i, h in enumerate(head) if h.startswith("u_") and not h.startswith("u_ff_")]]
    x, y = parse(replay(folder, csv))
    assert x <= 1e-9 * np.abs(u).max(), (case, x)
    assert 0 < y < 1e6
    config = (folder / "ilc_config.h").read_text()
    if case == "pd_limited":
        assert np.isclose(np.abs(u).max(), LIMIT) and (np.abs(u) >= LIMIT - 1e-12).sum() >= 3   # the limit binds
        assert "#define ILC_HAS_U_LIMIT 1" in config and '#define ILC_FEEDBACK_KIND "pd"' in config
    else:
        loop = "model" if case == "paper_model" else "previous_step"
        assert f'#define ILC_LOOP "{loop}"' in config
        assert f"#define ILC_NEEDS_DDY {int(loop == 'previous_step')}" in config


@pytest.mark.process
@needs_cc
def test_replay_measures_a_difference_and_takes_a_table(paper_model):
    """The reported difference is the logged u's: a logged u moved by 1e-3 at one sample is reported as 1e-3; the
    CSV of another trial is refused against the table built in, and replayed with --csv-feedforward (the table
    given to ilc_controller_init) it reproduces that trial too."""
    tmp, run, csv, folder = paper_model
    head, data = read_csv(csv)
    iu = head.index("u_shoulder")
    text = csv.read_text().splitlines()
    row = text[11].split(",")
    row[iu] = repr(float(row[iu]) + 1e-3)
    moved = tmp / "moved.csv"
    moved.write_text("\n".join(text[:11] + [",".join(row)] + text[12:]) + "\n")
    x, _ = parse(replay(folder, moved), note=True)
    assert abs(x - 1e-3) <= 1e-9
    other = tmp / "trial0.csv"
    ilcrun("export", run, "--trial", 0, "-o", other, "-q")
    proc = replay(folder, other)
    assert proc.returncode == 2 and proc.stdout == "" and len(proc.stderr.splitlines()) == 1, proc.stderr
    assert "differs from the feedforward built in" in proc.stderr and "--csv-feedforward" in proc.stderr
    x, _ = parse(replay(folder, other, "--csv-feedforward"))
    assert x <= 1e-9 * np.abs(read_csv(other)[1][:, iu]).max()


@pytest.mark.process
@needs_cc
def test_replay_of_another_controllers_trial_is_noted(paper_model, tmp_path):
    """Trial 0 of a run under other gains has the same feedforward u0, so it passes the table check; its logged u is
    another controller's and replay printed the difference with nothing else, exit 0. Now one note on stderr says
    the trial was not run by this controller (the two lines and exit 0 stay: the difference is the measurement)."""
    tmp, run, _, _ = paper_model
    folder = tmp_path / "c0"
    ilcrun("codegen", run, "--trial", 0, "-o", folder)
    make(folder)
    own = tmp_path / "own0.csv"
    ilcrun("export", run, "--trial", 0, "-o", own, "-q")
    x0, _ = parse(replay(folder, own))
    raw = short_raw(**{**SHORT, **CASES["paper_model"], "controller.feedback.scale": -0.3})
    raw["disturbances"] = []
    raw["evaluation"] = False
    cfg = tmp_path / "other.yaml"
    cfg.write_text(yaml.safe_dump(raw, sort_keys=False))
    other_run, other = tmp_path / "other.h5", tmp_path / "other0.csv"
    ilcrun("run", cfg, "-o", other_run, "-q")
    ilcrun("export", other_run, "--trial", 0, "-o", other, "-q")
    x, _ = parse(replay(folder, other), note=True)
    assert x > 1e3 * max(x0, 1e-12), (x, x0)


def _edited(tmp: Path, good: Path, name: str, fn) -> Path:
    lines = good.read_text().splitlines()
    p = tmp / name
    p.write_text("\n".join(fn(lines)) + "\n")
    return p


def _cell(lines: list[str], row: int, col: int, value: str) -> list[str]:
    cells = lines[row].split(",")
    cells[col] = value
    return lines[:row] + [",".join(cells)] + lines[row + 1:]


@pytest.mark.process
@needs_cc
def test_hostile_csvs_are_one_line_and_a_nonzero_exit(paper_model):
    """A trial of another arm (other joint names), another length, a cell that is not a plain decimal number, a
    missing column, another time grid, a missing file: replay prints one line on stderr, nothing on stdout, exit 2."""
    tmp, _, csv, folder = paper_model
    cases = {
        "other_arm.csv": (lambda L: [L[0].replace("elbow", "wrist")] + L[1:], "'q_wrist' is not a column"),
        "three_joints.csv": (lambda L: [L[0] + ",q_wrist"] + [ln + ",0.0" for ln in L[1:]], "'q_wrist'"),
        "short.csv": (lambda L: L[:-5], "46 samples; this controller's trial has 51"),
        "long.csv": (lambda L: L + L[-1:], "52 samples"),
        "underscore.csv": (lambda L: _cell(L, 3, 1, "1_0"), "line 4: column 'q_shoulder': '1_0' is not a finite"),
        "hex.csv": (lambda L: _cell(L, 3, 2, "0x1p-3"), "'0x1p-3' is not a finite decimal number"),
        "nan.csv": (lambda L: _cell(L, 5, 0, "nan"), "'nan' is not a finite decimal"),
        "overflow.csv": (lambda L: _cell(L, 5, 3, "1e999"), "'1e999' is not a finite decimal"),
        "missing.csv": (lambda L: [",".join(c for c in L[0].split(",") if c != "dq_elbow")]
                        + [",".join(v for i, v in enumerate(ln.split(",")) if L[0].split(",")[i] != "dq_elbow")
                           for ln in L[1:]], "column 'dq_elbow' is missing"),
        "grid.csv": (lambda L: [L[0]] + [",".join([repr(2 * float(ln.split(",")[0]))] + ln.split(",")[1:])
                                          for ln in L[1:]], "column 't'"),
    }
    for name, (fn, msg) in cases.items():
        proc = replay(folder, _edited(tmp, csv, name, fn))
        assert proc.returncode == 2, (name, proc.stdout, proc.stderr)
        assert proc.stdout == "" and len(proc.stderr.splitlines()) == 1, (name, proc.stderr)
        assert msg in proc.stderr and name in proc.stderr, (name, proc.stderr)
    for args in ([str(tmp / "none.csv")], [], ["--bogus", str(csv)]):
        proc = subprocess.run([str(folder / "replay"), *args], capture_output=True, text=True, timeout=60)
        assert proc.returncode == 2 and proc.stdout == "" and len(proc.stderr.splitlines()) == 1, proc.stderr


API_PROGRAM = r"""
#include "ilc_controller.h"
#include <math.h>
#include <stdio.h>
int main(void) {
    ilc_controller_state s;
    double q[ILC_NQ] = {0}, dq[ILC_NQ] = {0}, ddy[ILC_P] = {0}, ddq[ILC_NQ] = {0}, u[ILC_M] = {0}, w[ILC_N * ILC_M];
    int i, rc[8];
    for (i = 0; i < ILC_N * ILC_M; ++i) w[i] = 0.0;
    ilc_controller_init(&s, NULL);
    rc[0] = ilc_controller_step(&s, ILC_N, q, dq, ddy, u);           /* sample out of range */
    q[0] = NAN;
    rc[1] = ilc_controller_step(&s, 0, q, dq, ddy, u);               /* not finite */
    q[0] = 0.0;
    rc[2] = ilc_controller_step_ddq(&s, 0, q, dq, ddq, u);           /* no previous sample */
    rc[3] = ilc_controller_step(&s, 0, q, dq, NULL, u);              /* first call: y''_{-1} = 0 */
    rc[4] = ilc_controller_step(&s, 1, q, dq, NULL, u);              /* previous_step: y''_0 missing */
    w[0] = INFINITY;
    rc[5] = ilc_controller_init(&s, w);                              /* a table with inf */
    rc[6] = ilc_sample_of_time(1.4 * ILC_DT);
    rc[7] = ilc_sample_of_time(-ILC_DT);
    for (i = 0; i < 8; ++i) printf("%d\n", rc[i]);
    return 0;
}
"""


@pytest.mark.process
@needs_cc
def test_the_c_api_from_a_program_linked_as_documented(lab, tmp_path):
    """A loop program compiled with -I DIR and linked with DIR/libilc_controller.a -lm (the docs' line): the step
    refuses a sample outside the trial, a NaN state, q'' before any sample, a missing y''_{k-1} with previous_step,
    and a non-finite table, with the header's return codes; the sample of a time is the nearest one."""
    folder2 = lab("paper_previous_step")[3]
    (tmp_path / "loop.c").write_text(API_PROGRAM)
    exe = tmp_path / "loop"
    for cmd in ([CC, "-O2", "-I", str(folder2), "-c", str(tmp_path / "loop.c"), "-o", str(tmp_path / "loop.o")],
                [CC, str(tmp_path / "loop.o"), str(folder2 / "libilc_controller.a"), "-lm", "-o", str(exe)]):
        proc = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
        assert proc.returncode == 0, proc.stderr
    proc = subprocess.run([str(exe)], capture_output=True, text=True, timeout=60)
    got = [int(v) for v in proc.stdout.split()]
    # ILC_E_SAMPLE, ILC_E_NOT_FINITE, ILC_E_NO_PREVIOUS, ILC_OK, ILC_E_NEED_DDY, ILC_E_NOT_FINITE, sample 1, -1
    assert got == [2, 3, 5, 0, 4, 3, 1, -1], proc.stdout


# ------------------------------------------------------------------------------------------------ the command
@pytest.mark.process
@needs_cc
def test_bad_command_input_is_one_line_exit_2_and_nothing_is_overwritten(paper_model, tmp_path):
    _, run, _, folder = paper_model
    kept = tmp_path / "kept"
    kept.mkdir()
    (kept / "ilc_table.c").write_text("mine\n")
    (kept / "notes.txt").write_text("notes\n")
    afile = tmp_path / "afile"
    afile.write_text("x\n")
    cases = [
        ([tmp_path / "none.h5", "-o", tmp_path / "a"], "none.h5: file not found"),
        ([run, "--trial", 9, "-o", tmp_path / "a"], "--trial 9: out of range; the file has learning trials 0 .. 2"),
        ([run, "--trial", -1, "-o", tmp_path / "a"], "a trial index is >= 0"),
        ([run, "-o", kept], "exists and is not empty; use --force"),
        ([run, "-o", afile], "exists and is not a folder"),
        ([run, "-o", tmp_path / "no" / "a"], "does not exist"),
        ([run, "-o", afile / "sub"], f"{afile / 'sub'}: {afile} is a file, not a folder"),
        ([tmp_path / "kept" / "notes.txt", "-o", tmp_path / "a"], "not a readable HDF5 file"),
    ]
    for args, msg in cases:
        proc = ilcrun("codegen", *args, check=False)
        assert proc.returncode == 2, (args, proc.stdout, proc.stderr)
        assert proc.stdout == "" and len(proc.stderr.splitlines()) == 1 and msg in proc.stderr, (args, proc.stderr)
        assert "Traceback" not in proc.stderr
    assert (kept / "ilc_table.c").read_text() == "mine\n" and not (tmp_path / "a").exists()
    assert afile.read_text() == "x\n"
    # --force writes the generated files into the folder and leaves the others alone
    proc = ilcrun("codegen", run, "-o", kept, "--force", "-q")
    assert proc.stdout == "" and (kept / "notes.txt").read_text() == "notes\n"
    assert (kept / "ilc_table.c").read_text() != "mine\n" and (kept / "Makefile").is_file()
    # an empty folder is written into; --force never replaces what is not a regular file
    empty = tmp_path / "empty"
    empty.mkdir()
    ilcrun("codegen", run, "-o", empty, "-q")
    assert sorted(p.name for p in empty.iterdir()) == sorted(FILES)
    (kept / "Makefile").unlink()
    (kept / "Makefile").mkdir()
    proc = ilcrun("codegen", run, "-o", kept, "--force", check=False)
    assert proc.returncode == 2 and len(proc.stderr.splitlines()) == 1 and "is a directory" in proc.stderr, proc.stderr
    assert (kept / "Makefile").is_dir() and (kept / "notes.txt").read_text() == "notes\n"
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")]   # no staging folder left behind
    proc = ilcrun("codegen", "--help")
    for word in ("--trial", "--force", "replay", "max_abs_diff", "us_per_call", "Makefile", "previous_step"):
        assert word in proc.stdout, word


# ------------------------------------------------------------------------------------------------ no compiler needed
def _controller(changes: dict):
    from ilcrun.config import config_from_dict
    from ilcrun.experiment.experiment import Experiment
    from ilcrun.real_arm import FeedbackController

    raw = short_raw(**{**SHORT, **changes})
    raw["disturbances"] = []
    raw["evaluation"] = False
    exp = Experiment(config_from_dict(raw))
    rng = np.random.default_rng(7)
    w = rng.uniform(-1, 1, (exp.N, exp.ctrl.m))
    return exp, w, FeedbackController(exp, w), rng


@pytest.mark.slow  # a CasADi build and self-check per case: seconds on a loaded machine
@pytest.mark.parametrize("case", ["paper_model", "paper_previous_step_frame_ddq", "pd_limited"])
def test_the_generated_functions_are_the_python_controller(case):
    """ilc_input at random states, y''_{k-1} and samples equals FeedbackController.compute_input (the core's Pinocchio
    step) to 1e-12 of |u|, the limit included; ilc_output_acc equals J q'' + J' q' of the output's own evaluate."""
    from ilcrun.real_arm.codegen import controller_functions

    exp, w, ctrl, rng = _controller(CASES[case])
    f_u, f_a = controller_functions(ctrl)
    c = ctrl.loop.reference_terms(0)
    n, p = exp.ctrl.n, exp.output.p
    clipped = 0
    for k in rng.integers(0, exp.N, 12):
        q = exp.q0 + rng.uniform(-0.4, 0.4, n)
        dq, y2, ddq = rng.uniform(-1, 1, n), rng.uniform(-1, 1, p), rng.uniform(-2, 2, n)
        ctrl.reset()
        want = ctrl.compute_input(k * exp.dt, q, dq, ddy_prev=y2)
        got = np.asarray(f_u(q, dq, y2, w[k], c[k])).ravel()
        assert np.abs(got - want).max() <= 1e-12 * max(1.0, np.abs(want).max()), (case, k, got, want)
        clipped += bool(np.isclose(np.abs(want), LIMIT).any())
        _, J, Jdv = exp.output.evaluate(exp.ctrl, q, dq)
        ref = np.asarray(J) @ ddq + (0.0 if Jdv is None else np.asarray(Jdv))
        assert np.allclose(np.asarray(f_a(q, dq, ddq)).ravel(), ref, rtol=1e-12, atol=1e-12)
    if case == "pd_limited":
        assert clipped  # some of the random states saturate the input


def test_c_string_literals_read_back():
    """Joint names become C string literals whose escapes decode to the same UTF-8 text (read back with Python's
    own parser of the same octal escapes)."""
    import ast

    from ilcrun.real_arm.codegen import c_string

    for name in ['shoulder', 'a"b', "back\\slash", "tri??/graph", "comma,name", "é-joint", "new\nline", "*/"]:
        lit = c_string(name)
        assert lit.startswith('"') and lit.endswith('"') and all(32 <= ord(ch) < 127 for ch in lit)
        assert "??" not in lit   # no trigraph
        assert ast.literal_eval("b" + lit).decode("utf-8") == name
