"""Nothing lost: kills at many write calls (real processes, SIGKILL), concurrent writers, --force targets, report
targets, interrupted sweeps (Ctrl-C) and --resume.

The fault injection runs in children forked by tests/faultinject.py (ilcrun imported once): each child runs the CLI
in-process with the file-writing calls wrapped, counts them and sends itself SIGKILL before the n-th; it logs,
through a file descriptor that is not counted, each trial, trial piece and sweep point whose writing call returned:
those are the "finished" ones that must survive.
"""

from __future__ import annotations

import json
import os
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
from ilcrun.config import load_config
from ilcrun.experiment.experiment import Experiment
from ilcrun.experiment.replay import compare_files
from ilcrun.results.sweep_readers import read_table
from ilcrun.sweep import SweepWriter, load_sweep_spec

runner = CliRunner()


# ------------------------------------------------------------------ fault injection in forked children


class Forker:
    """The fork server of tests/faultinject.py (a clean process: forking this pytest process is not safe once
    Pinocchio's OpenMP threads have run in it)."""

    def __init__(self):
        env = dict(os.environ, PYTHONPATH=str(ROOT))
        self.proc = subprocess.Popen([sys.executable, str(ROOT / "tests" / "faultinject.py")], stdin=subprocess.PIPE,
                                     stdout=subprocess.PIPE, text=True, env=env, cwd=ROOT)
        assert self.proc.stdout.readline().strip() == "ready"

    def run(self, reqs):
        self.proc.stdin.write(json.dumps(reqs) + "\n")
        self.proc.stdin.flush()
        return json.loads(self.proc.stdout.readline())

    def close(self):
        self.proc.stdin.close()
        self.proc.wait(timeout=30)


@pytest.fixture(scope="module")
def forker():
    f = Forker()
    yield f
    f.close()


def _fork_cli(forker, args: list[str], cwd: Path, kill_at: int | None = None, log: Path | None = None) -> tuple[int, int]:
    """Run ``ilcrun ARGS`` in a forked child; returns (exit status or -signal, number of write calls)."""
    (res,) = forker.run([{"args": args, "cwd": str(cwd), "kill_at": kill_at, "log": str(log) if log else None}])
    return res["rc"], res["calls"]


# kill-point density: a factor on each fault-injection test's number of kill points (today's: 36 of a run's write
# calls, 30 of a sweep's, 6 of a run's system calls); e.g. ILCRUN_TEST_KILL_DENSITY=0.25 for a quick look, 3 for a
# deeper search. The number of kill points the run test asserts scales with it; the sweep test's "at least 3 kills
# between trials" does not (a low density may miss them). At the default 1 everything is today's.
KILL_DENSITY = float(os.environ.get("ILCRUN_TEST_KILL_DENSITY", "1"))
assert KILL_DENSITY > 0, "ILCRUN_TEST_KILL_DENSITY must be positive"


def _dense(n: int) -> int:
    """``n`` (today's count) times the kill-point density, at least 3."""
    return max(3, round(n * KILL_DENSITY))


def _kill_points(total: int, want: int) -> list[int]:
    """``want`` kill points spread over 1 .. total (all of them when there are fewer)."""
    if total <= want:
        return list(range(1, total + 1))
    return sorted(set(int(round(x)) for x in np.linspace(1, total, want)))


def _log_lines(log: Path) -> list[str]:
    return log.read_text().splitlines() if log.exists() else []


def _write_short(tmp_path: Path, name: str = "exp.yaml", **changes) -> Path:
    p = tmp_path / name
    p.write_text(yaml.safe_dump(short_raw(**changes), sort_keys=False))
    return p


def test_kill_at_every_kind_of_write_of_a_run_loses_no_finished_trial(tmp_path, forker):
    cfg = _write_short(tmp_path)
    ref_dir = tmp_path / "ref"
    ref_dir.mkdir()
    shutil.copy(cfg, ref_dir / "exp.yaml")
    rc, total = _fork_cli(forker, ["run", "exp.yaml", "-q", "-o", "r.h5"], ref_dir)
    assert rc == 0 and total > 50, (rc, total)
    ref = ref_dir / "r.h5"
    exp = Experiment(load_config(cfg))
    points = _kill_points(total, _dense(36))
    survived = 0
    for n, k in enumerate(points):
        d = tmp_path / f"k{k}"
        d.mkdir()
        shutil.copy(cfg, d / "exp.yaml")
        log = d / "log"
        rc, _ = _fork_cli(forker, ["run", "exp.yaml", "-q", "-o", "r.h5"], d, kill_at=k, log=log)
        assert rc == -signal.SIGKILL, (k, rc)
        finished = sum(1 for ln in _log_lines(log) if ln.startswith("run iterations/"))
        out = d / "r.h5"
        folders = list(d.glob(".r.h5.*.run"))
        if out.exists():  # killed after the result was placed: it is complete
            with h5py.File(out, "r") as f:
                assert f.attrs["status"] == "complete" and len(f["iterations"]) == 3
            kept = 3
        else:
            assert len(folders) <= 1
            kept = 0
            if folders:
                from ilcrun.loop.rollout import Rollout
                from ilcrun.results.run_writer import ResultWriter

                w = ResultWriter(out, resume=True)
                kept = len(w.resume_trials(exp.problem, exp.provenance, Rollout))
        assert kept >= finished, f"kill at write {k}: {finished} finished, {kept} kept"
        survived += 1
        if not out.exists() and (n % 4 == 0 or kept == 3):  # --resume completes it, equal to the uninterrupted run
            rc, _ = _fork_cli(forker, ["run", "exp.yaml", "-q", "-o", "r.h5", "--resume"], d)
            assert rc == 0, k
            cmp = compare_files(ref, out)
            assert cmp.identical, (k, cmp.lines())
            assert not list(d.glob(".r.h5.*")), k  # nothing left behind
        shutil.rmtree(d)
    assert survived == len(points) >= _dense(30)
    print(f"run: {total} write calls, killed at {len(points)} of them, every finished trial kept")


def test_kill_at_every_kind_of_write_of_a_sweep_loses_no_finished_trial(tmp_path, forker):
    (tmp_path / "base.yaml").write_text(yaml.safe_dump(short_raw(**{"controller.feedforward.upsilon": [0, 0, 1]}),
                                                       sort_keys=False))
    sw = tmp_path / "sw.yaml"
    sw.write_text(yaml.safe_dump({"base": "base.yaml", "axes": {"controller.feedback.scale": [-0.6, -0.4, 1.0]},
                                  "store": "last"}, sort_keys=False))
    args = ["sweep", str(sw), "-q", "-o", "s.h5", "--workers", "1"]
    ref_dir = tmp_path / "ref"
    ref_dir.mkdir()
    rc, total = _fork_cli(forker, args, ref_dir)
    assert rc == 0 and total > 50, (rc, total)
    ref = read_table(ref_dir / "s.h5")[0]
    sweep = load_sweep_spec(sw)
    points = _kill_points(total, _dense(30))
    mid_point_kills = 0
    for n, k in enumerate(points):
        d = tmp_path / f"k{k}"
        d.mkdir()
        log = d / "log"
        rc, _ = _fork_cli(forker, args, d, kill_at=k, log=log)
        assert rc == -signal.SIGKILL, (k, rc)
        trials: dict[int, int] = {}
        done = set()
        for ln in _log_lines(log):
            kind, idx, *rest = ln.split()
            if kind == "trial":
                trials[int(idx)] = max(trials.get(int(idx), 0), int(rest[0]) + 1)
            elif kind == "point":
                done.add(int(idx))
        out = d / "s.h5"
        if out.exists():
            with h5py.File(out, "r") as f:
                assert f.attrs["status"] == "complete" and len(f["table"]) == 3
        else:
            w = SweepWriter(out, sweep, resume=True)
            kept_done = {pt.index for pt in sweep.points if pt.key in w.done}
            assert done <= kept_done, (k, done, kept_done)
            starts = w.starts_for(sweep.points)
            for idx, n_fin in trials.items():
                if idx in kept_done:
                    continue
                assert len(starts.get(idx, [])) >= n_fin, f"kill at write {k}: point {idx} had {n_fin} finished trials"
                mid_point_kills += 1
            if n % 3 == 0 or trials:
                rc, _ = _fork_cli(forker, args + ["--resume"], d)
                assert rc == 0, k
                _same_table(read_table(out)[0], ref)
                assert not list(d.glob(".s.h5.*")), k
        shutil.rmtree(d)
    assert mid_point_kills >= 3  # kills fell between trials of unfinished points, and their trials were kept
    print(f"sweep: {total} write calls, killed at {len(points)} of them ({mid_point_kills} between trials of "
          "unfinished points), every finished trial and point kept")


def _same_table(a, b):
    assert a.dtype == b.dtype and len(a) == len(b)
    for name in a.dtype.names:
        if name == "wall_s":
            continue
        if a.dtype[name].kind == "f":
            np.testing.assert_array_equal(a[name], b[name], err_msg=name)
        else:
            assert list(a[name]) == list(b[name]), name


@pytest.mark.faults
@pytest.mark.skipif(shutil.which("strace") is None, reason="strace not installed")
def test_kill_at_write_system_calls_of_a_run(tmp_path):
    """The same at the system-call level: SIGKILL at the n-th pwrite/write/rename of a real `python -m ilcrun run`."""
    cfg = _write_short(tmp_path, iterations=2)
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    probe = subprocess.run(["strace", "-f", "-qq", "-e", "trace=none", "true"], capture_output=True)
    if probe.returncode != 0:
        pytest.skip("strace cannot trace here (no ptrace permission)")
    calls = "pwrite64,write,rename,renameat,renameat2,link,linkat"
    count = subprocess.run(["strace", "-f", "-c", "-e", f"trace={calls}", sys.executable, "-m", "ilcrun", "run",
                            str(cfg), "-q", "-o", str(tmp_path / "count.h5")], capture_output=True, text=True, env=env)
    assert count.returncode == 0, count.stderr[-2000:]
    n_calls = sum(int(line.split()[3]) for line in count.stderr.splitlines()
                  if line.strip() and line.split()[-1] in calls.split(",") and line.split()[3].isdigit())
    assert n_calls > 20
    print(f"strace: {n_calls} write/rename/link system calls")
    for k in _kill_points(n_calls, _dense(6))[1:-1]:
        d = tmp_path / f"s{k}"
        d.mkdir()
        r = subprocess.run(["strace", "-f", "-qq", "-o", "/dev/null", "-e", f"trace={calls}", "-e",
                            f"inject={calls}:signal=KILL:when={k}", sys.executable, "-m", "ilcrun", "run", str(cfg),
                            "-q", "-o", str(d / "r.h5")], capture_output=True, text=True, env=env)
        out = d / "r.h5"
        if out.exists():
            with h5py.File(out, "r") as f:
                assert f.attrs["status"] == "complete"
            continue
        assert r.returncode != 0
        folders = list(d.glob(".r.h5.*.run"))
        for folder in folders:  # every trial piece there opens and is whole
            for p in folder.glob("iter_*.h5"):
                with h5py.File(p, "r") as f:
                    assert f["rollout"].attrs["rms"] > 0
        res = runner.invoke(app, ["run", str(cfg), "-q", "-o", str(out), "--resume"])
        assert res.exit_code == 0, res.output
        with h5py.File(out, "r") as f:
            assert f.attrs["status"] == "complete" and len(f["iterations"]) == 2


# ------------------------------------------------------------------ concurrent writers


@pytest.mark.parametrize("kind", ["run", "sweep"])
def test_two_writers_same_output_exactly_one_places_its_file(tmp_path, kind, forker):
    cfg = _write_short(tmp_path, "base.yaml", **{"controller.feedforward.upsilon": [0, 0, 1]})
    if kind == "run":
        args = ["run", str(cfg), "-q", "-o", "same.h5"]
    else:
        sw = tmp_path / "sw.yaml"
        sw.write_text(yaml.safe_dump({"base": "base.yaml", "axes": {"controller.feedback.scale": [-0.6, -0.4]}}))
        args = ["sweep", str(sw), "-q", "-o", "same.h5", "--workers", "1"]
    bar = tmp_path / "barrier"
    bar.mkdir()
    res = forker.run([{"args": args, "cwd": str(tmp_path), "barrier": str(bar), "stderr": str(tmp_path / f"err.{i}")}
                      for i in range(2)])
    codes = {r["pid"]: r["rc"] for r in res}
    for i, r in enumerate(res):
        (tmp_path / f"err.{i}").rename(tmp_path / f"err.{r['pid']}")
    assert sorted(codes.values()) == [0, 2], codes
    loser = next(p for p, c in codes.items() if c == 2)
    winner = next(p for p, c in codes.items() if c == 0)
    kept = tmp_path / f".same.h5.{loser}.tmp"
    err = (tmp_path / f"err.{loser}").read_text()
    assert len(err.strip().splitlines()) == 1 and "appeared while this" in err and kept.name in err.replace("\n", ""), err
    with h5py.File(tmp_path / "same.h5", "r") as a, h5py.File(kept, "r") as b:
        assert a.attrs["status"] == b.attrs["status"] == "complete"
        assert a.attrs["created_utc"] and b.attrs["kind"] == kind
    assert not (tmp_path / f".same.h5.{winner}.tmp").exists()
    assert not list(tmp_path.glob(".same.h5.*.run"))
    if kind == "run":
        assert compare_files(tmp_path / "same.h5", kept).identical


def test_a_file_that_appears_during_the_run_is_not_replaced(tmp_path, monkeypatch):
    """Another program creates the target while the run is going: the run keeps its result under its temporary name."""
    monkeypatch.chdir(tmp_path)
    cfg = _write_short(tmp_path)
    from ilcrun.loop.closed_loop import ClosedLoop

    real = ClosedLoop.trial

    def trial(self, *a, **k):
        if not Path("r.h5").exists():
            Path("r.h5").write_bytes(b"someone else's")
        return real(self, *a, **k)

    monkeypatch.setattr(ClosedLoop, "trial", trial)
    r = runner.invoke(app, ["run", str(cfg), "-q", "-o", "r.h5"])
    assert r.exit_code == 2 and "appeared while this result was being made" in r.output, r.output
    assert Path("r.h5").read_bytes() == b"someone else's"
    kept = list(tmp_path.glob(".r.h5.*.tmp"))
    assert len(kept) == 1 and str(kept[0].name) in r.output.replace("\n", "")
    assert h5py.File(kept[0], "r").attrs["status"] == "complete"


# ------------------------------------------------------------------ --force targets, report targets


def test_force_replaces_only_regular_files_never_the_config(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    cfg = _write_short(tmp_path)
    text = cfg.read_text()
    os.mkfifo(tmp_path / "fifo")
    (tmp_path / "precious.txt").write_text("precious")
    os.symlink(tmp_path / "precious.txt", tmp_path / "link.h5")
    cases = [("fifo", "is a FIFO, not a regular file"), ("link.h5", "is a symlink, not a regular file"),
             ("exp.yaml", "is the config being run"), (str(cfg), "is the config being run")]
    if os.path.exists("/dev/null"):
        cases.append(("/dev/null", "is a device, not a regular file"))
    for out, why in cases:
        r = runner.invoke(app, ["run", str(cfg), "-q", "-o", out, "--force"])
        assert r.exit_code == 2 and why in r.output and len(r.output.strip().splitlines()) == 1, (out, r.output)
    assert stat.S_ISFIFO(os.lstat("fifo").st_mode) and os.path.islink("link.h5") and cfg.read_text() == text
    assert (tmp_path / "precious.txt").read_text() == "precious" and stat.S_ISCHR(os.stat("/dev/null").st_mode)
    # the sweep file and its base config
    sw = tmp_path / "sw.yaml"
    sw.write_text(yaml.safe_dump({"base": "exp.yaml", "axes": {"controller.feedback.scale": [-0.5]}}))
    sw_text = sw.read_text()
    for out, why in (("sw.yaml", "is the sweep file being run"), ("exp.yaml", "is the base config being run"),
                     ("fifo", "is a FIFO")):
        r = runner.invoke(app, ["sweep", str(sw), "-q", "-o", out, "--force"])
        assert r.exit_code == 2 and why in r.output and len(r.output.strip().splitlines()) == 1, (out, r.output)
    assert sw.read_text() == sw_text and cfg.read_text() == text
    # rerun: the new file may not be a FIFO either; a regular file is replaced
    assert runner.invoke(app, ["run", str(cfg), "-q", "-o", "r.h5"]).exit_code == 0
    r = runner.invoke(app, ["rerun", "r.h5", "-q", "-o", "fifo", "--force"])
    assert r.exit_code == 2 and "is a FIFO" in r.output
    Path("other.h5").write_bytes(b"old")
    r = runner.invoke(app, ["rerun", "r.h5", "-q", "-o", "other.h5", "--force"])
    assert r.exit_code == 0 and h5py.is_hdf5("other.h5")


@pytest.mark.slow  # four full reports (the default tier: test_report_and_rerun_do_not_replace_a_file_that_appeared_...)
def test_report_refuses_symlinks_and_non_regular_files_in_its_folder(tmp_path, monkeypatch, short_run):
    monkeypatch.chdir(tmp_path)
    shutil.copyfile(short_run, tmp_path / "r.h5")  # a complete short run
    (tmp_path / "precious.txt").write_text("precious")
    rep = tmp_path / "rep"
    rep.mkdir()
    os.symlink("../precious.txt", rep / "index.md")
    r = runner.invoke(app, ["report", "r.h5", "-o", str(rep)])
    assert r.exit_code == 2 and "index.md: is a symlink" in r.output and len(r.output.strip().splitlines()) == 1
    assert (tmp_path / "precious.txt").read_text() == "precious" and not list(rep.glob("fig_*"))
    (rep / "index.md").unlink()
    os.mkfifo(rep / "fig_a_rms.png")
    r = runner.invoke(app, ["report", "r.h5", "-o", str(rep)])
    assert r.exit_code == 2 and "fig_a_rms.png: is a FIFO" in r.output
    (rep / "fig_a_rms.png").unlink()
    r = runner.invoke(app, ["report", "r.h5", "-o", str(rep), "-q"])
    assert r.exit_code == 0, r.output
    before = {p.name: p.stat().st_ino for p in rep.iterdir()}
    r = runner.invoke(app, ["report", "r.h5", "-o", str(rep), "-q"])  # its own earlier files are replaced
    assert r.exit_code == 0 and set(before) == {p.name for p in rep.iterdir()}
    assert all(p.stat().st_ino != before[p.name] for p in rep.iterdir())


# ------------------------------------------------------------------ interrupted sweeps


@pytest.mark.process
def test_sweep_ctrl_c_exits_fast_keeps_trials_of_every_point_and_resume_matches(tmp_path):
    """A lockstep chunk on local worker processes is interrupted: exit within 5 s, the finished trials of its
    unfinished points are kept, --resume continues each point from its last finished trial."""
    raw = short_raw(**{"controller.feedforward.upsilon": [0, 0, 1], "iterations": 6, "horizon": 4.0, "dt": 0.001,
                       "reference.tf": 2.0, "disturbances.0.t": 3.0})
    (tmp_path / "base.yaml").write_text(yaml.safe_dump(raw, sort_keys=False))
    sw = tmp_path / "sw.yaml"
    # 1.0: that point stops in trial 0 (relative degree lost) while the rest of its chunk goes on
    sw.write_text(yaml.safe_dump({"base": "base.yaml", "axes": {"controller.feedback.scale": [-0.7, -0.6, -0.5, 1.0]},
                                  "store": "all"}))
    out = tmp_path / "s.h5"
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    proc = subprocess.Popen([sys.executable, "-m", "ilcrun", "sweep", str(sw), "-o", str(out), "--workers", "2",
                             "--chunk", "2", "-q"], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env,
                            cwd=tmp_path, preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    folder = tmp_path / f".s.h5.{proc.pid}.run"
    t0 = time.monotonic()
    while time.monotonic() - t0 < 120 and proc.poll() is None and not (
            len(list(folder.glob("trial_*.h5"))) >= 2 and list(folder.glob("point_*.h5"))):
        time.sleep(0.01)
    assert proc.poll() is None, "the sweep ended before it could be interrupted"
    t_int = time.monotonic()
    proc.send_signal(signal.SIGINT)  # the main process only: it must stop its workers itself
    stdout, stderr = proc.communicate(timeout=60)
    took = time.monotonic() - t_int
    assert proc.returncode == 130 and took < 5.0, (proc.returncode, took, stderr)
    print(f"sweep Ctrl-C: exited {took:.2f} s after SIGINT with {len(list(folder.glob('trial_*.h5')))} trial pieces")
    assert "Traceback" not in stderr and "finished learning trial" in stderr and "--resume" in stderr, stderr
    pieces = list(folder.glob("trial_*.h5"))
    assert pieces and len(list(folder.glob("point_*.h5"))) == 1  # the stopped point; the others are unfinished
    assert "interrupted: 1 finished point and " in " ".join(stderr.split()) and out.exists(), stderr
    with h5py.File(out, "r") as f:  # no file was there: the finished point is put in place as an incomplete file
        # which point finished first depends on the workers' timing: usually the one stopped in trial 0 (by the
        # safety envelope: unsafe, or error), on a fast or quiet machine sometimes a whole point (complete); exactly
        # one either way
        status = [bytes(s) for s in f["table"]["status"]]
        assert f.attrs["status"] == "incomplete" and len(status) == 1
        assert status[0] in (b"unsafe", b"error", b"complete"), status
    time.sleep(0.5)
    assert len(list(folder.glob("trial_*.h5"))) == len(pieces)  # the workers are gone: nothing writes any more
    res = runner.invoke(app, ["sweep", str(sw), "-o", str(out), "--resume", "-q", "--workers", "1"])
    assert res.exit_code == 0, res.output
    assert "1 of 4 points already done" in " ".join(res.output.split()) and "finished trials of" in res.output
    ref = tmp_path / "ref.h5"
    assert runner.invoke(app, ["sweep", str(sw), "-o", str(ref), "-q", "--workers", "1"]).exit_code == 0
    _same_table(read_table(out)[0], read_table(ref)[0])
    with h5py.File(out, "r") as a, h5py.File(ref, "r") as b:  # store all: every trial, bit for bit
        for gid in b["points"]:
            for j in b["points"][gid].get("iterations", {}):
                for key in ("u", "q", "e"):
                    assert a[f"points/{gid}/iterations/{j}/{key}"][()].tobytes() == \
                        b[f"points/{gid}/iterations/{j}/{key}"][()].tobytes()
    assert not list(tmp_path.glob(".s.h5.*"))


def test_interrupted_sweep_with_nothing_finished_says_so(tmp_path, monkeypatch):
    (tmp_path / "base.yaml").write_text(yaml.safe_dump(short_raw(), sort_keys=False))
    sw = tmp_path / "sw.yaml"
    sw.write_text(yaml.safe_dump({"base": "base.yaml", "axes": {"controller.feedback.scale": [-0.6, -0.4]}}))
    from ilcrun.loop.closed_loop import ClosedLoop

    def trial(self, *a, **k):
        raise KeyboardInterrupt

    monkeypatch.setattr(ClosedLoop, "trial", trial)
    r = runner.invoke(app, ["sweep", str(sw), "-o", str(tmp_path / "s.h5"), "-q", "--workers", "1"])
    assert r.exit_code == 130 and "nothing saved" in r.output and "saved in" not in r.output, r.output
    assert not list(tmp_path.glob(".s.h5.*")) and not (tmp_path / "s.h5").exists()


def _interrupt_third_trial(monkeypatch):
    """Replace ClosedLoop.trial by one that raises KeyboardInterrupt at its third call (a fresh count each time this
    is called) and runs the real one otherwise; returns the real one, to put back."""
    from ilcrun.loop.closed_loop import ClosedLoop

    calls = {"n": 0}
    real = ClosedLoop.trial

    def interrupt_third(self, *a, **k):
        calls["n"] += 1
        if calls["n"] == 3:
            raise KeyboardInterrupt
        return real(self, *a, **k)

    monkeypatch.setattr(ClosedLoop, "trial", interrupt_third)
    return real


def test_an_interrupted_large_run_keeps_its_folder_without_assembling(tmp_path, monkeypatch):
    """Interrupted, a run assembled an incomplete result file from all its pieces while further signals waited: for
    a 20000-trial run that took minutes (a second SIGTERM was ignored for 35 s, then SIGKILL). Above
    ABORT_ASSEMBLY_BYTES of pieces the run folder is what is kept: no file is assembled, the line names the folder,
    and --resume finishes the run to the same result as an uninterrupted one."""
    import ilcrun.results.run_writer as rw
    from ilcrun.loop.closed_loop import ClosedLoop

    monkeypatch.chdir(tmp_path)
    monkeypatch.setattr(rw, "ABORT_ASSEMBLY_BYTES", 0)
    cfg = _write_short(tmp_path, iterations=4)
    real = _interrupt_third_trial(monkeypatch)
    r = runner.invoke(app, ["run", str(cfg), "-q", "-o", "r.h5"])
    text = " ".join(r.output.split())
    assert r.exit_code == 130 and "2 finished trials saved in .r.h5." in text and "continue with --resume" in text, \
        r.output
    assert not (tmp_path / "r.h5").exists() and not list(tmp_path.glob(".r.h5.*.tmp"))
    monkeypatch.setattr(ClosedLoop, "trial", real)
    r = runner.invoke(app, ["run", str(cfg), "-q", "-o", "r.h5", "--resume"])
    assert r.exit_code == 0 and "2 of 4 trials already done" in " ".join(r.output.split()), r.output
    assert runner.invoke(app, ["run", str(cfg), "-q", "-o", "ref.h5"]).exit_code == 0
    assert compare_files("ref.h5", "r.h5").identical and not list(tmp_path.glob(".r.h5.*"))


def test_run_interrupted_then_resumed_replaces_its_own_incomplete_file(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    cfg = _write_short(tmp_path, iterations=4)
    from ilcrun.loop.closed_loop import ClosedLoop

    real = _interrupt_third_trial(monkeypatch)
    r = runner.invoke(app, ["run", str(cfg), "-q", "-o", "r.h5"])
    assert r.exit_code == 130 and "2 finished trials saved in r.h5" in " ".join(r.output.split()), r.output
    monkeypatch.setattr(ClosedLoop, "trial", real)
    assert h5py.File("r.h5", "r").attrs["status"] == "incomplete"
    r = runner.invoke(app, ["run", str(cfg), "-q", "-o", "r.h5"])  # plain run: the file is there, the leftover named
    assert r.exit_code == 2 and "exists" in r.output
    r = runner.invoke(app, ["run", str(cfg), "-q", "-o", "r.h5", "--resume"])
    assert r.exit_code == 0 and "2 of 4 trials already done" in " ".join(r.output.split()), r.output
    assert runner.invoke(app, ["run", str(cfg), "-q", "-o", "ref.h5"]).exit_code == 0
    assert compare_files("ref.h5", "r.h5").identical and not list(tmp_path.glob(".r.h5.*"))
    # a config that differs from the interrupted run's is refused by --resume (one line, exit 2)
    _interrupt_third_trial(monkeypatch)
    assert runner.invoke(app, ["run", str(cfg), "-q", "-o", "x.h5"]).exit_code == 130
    monkeypatch.setattr(ClosedLoop, "trial", real)
    r = runner.invoke(app, ["run", str(cfg), "-q", "-o", "x.h5", "--resume", "--set", "controller.epsilon=0.5"])
    assert r.exit_code == 2 and "different config" in r.output and len(r.output.strip().splitlines()) == 1


def test_run_interrupted_after_its_result_was_placed_says_it_is_complete(tmp_path, monkeypatch):
    """An interrupt between the writer's placement of the finished file and the command's return: the file is the
    complete result, and the line says so (not "status incomplete; continue with --resume")."""
    monkeypatch.chdir(tmp_path)
    cfg = _write_short(tmp_path, iterations=2)
    from ilcrun.results.run_writer import ResultWriter

    real = ResultWriter.finish

    def finish_then_interrupt(self, *a, **k):
        real(self, *a, **k)
        raise KeyboardInterrupt

    monkeypatch.setattr(ResultWriter, "finish", finish_then_interrupt)
    r = runner.invoke(app, ["run", str(cfg), "-q", "-o", "r.h5"])
    out = " ".join(r.output.split())
    assert r.exit_code == 130 and "after the result was written: r.h5 (status complete" in out, r.output
    assert "continue with --resume" not in out
    monkeypatch.setattr(ResultWriter, "finish", real)
    assert h5py.File("r.h5", "r").attrs["status"] == "complete"
    r = runner.invoke(app, ["run", str(cfg), "-q", "-o", "ref.h5"])
    assert r.exit_code == 0 and compare_files("ref.h5", "r.h5").identical


def test_report_and_rerun_do_not_replace_a_file_that_appeared_meanwhile(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    cfg = _write_short(tmp_path)
    assert runner.invoke(app, ["run", str(cfg), "-q", "-o", "r.h5"]).exit_code == 0
    import ilcrun.report.driver as report

    real_check = report._check_targets

    def check_then_appear(targets):
        found = real_check(targets)
        Path("rep/fig_a_rms.png").write_bytes(b"someone else's")
        return found

    monkeypatch.setattr(report, "_check_targets", check_then_appear)
    r = runner.invoke(app, ["report", "r.h5", "-o", "rep", "-q"])
    assert r.exit_code == 2 and "fig_a_rms.png: appeared while this report file was being made" in r.output, r.output
    assert Path("rep/fig_a_rms.png").read_bytes() == b"someone else's" and len(list(Path("rep").glob(".fig_a_rms.png.*.tmp"))) == 1
    monkeypatch.setattr(report, "_check_targets", real_check)
    # rerun: the new file's name is taken while it runs
    from ilcrun.loop.closed_loop import ClosedLoop

    real = ClosedLoop.trial

    def trial(self, *a, **k):
        if not Path("new.h5").exists():
            Path("new.h5").write_bytes(b"someone else's")
        return real(self, *a, **k)

    monkeypatch.setattr(ClosedLoop, "trial", trial)
    r = runner.invoke(app, ["rerun", "r.h5", "-q", "-o", "new.h5"])
    assert r.exit_code == 2 and "new.h5: appeared while this result was being made" in r.output, r.output
    assert Path("new.h5").read_bytes() == b"someone else's"
    kept = list(tmp_path.glob(".new.h5.*.tmp"))
    assert len(kept) == 1 and compare_files("r.h5", kept[0]).identical


@pytest.mark.parametrize("changes", [
    {},
    {"noise": {"std": [0.001, 0.01, 0.1], "seed": 5}, "controller.qfilter": {"order": 2, "cutoff": 20.0}},
    {"controller.feedback.loop": "previous_step", "plant": {"random": 0.2, "seed": 1}},
], ids=["plain", "noise-qfilter", "previous-step-model-error"])
def test_resuming_from_any_trial_equals_the_uninterrupted_run(changes):
    """run_trials from the first k finished trials of a run gives trials k.. and the evaluation bit for bit."""
    from ilcrun.config import config_from_dict

    exp = Experiment(config_from_dict(short_raw(iterations=4, **changes)))
    full = exp.run()
    keys = ("q", "u", "u_ff", "e", "D", "y")
    for k in range(1, 5):
        res = Experiment(config_from_dict(short_raw(iterations=4, **changes))).run(start=full.iterations[:k])
        assert len(res.iterations) == 4 and res.status == full.status
        for a, b in zip(res.iterations[k:] + [res.evaluation], full.iterations[k:] + [full.evaluation]):
            for key in keys:
                assert getattr(a, key).tobytes() == getattr(b, key).tobytes(), (k, key)
            assert a.rms == b.rms


@pytest.mark.faults
def test_sweep_killed_with_sigkill_its_workers_stop_and_resume_matches(tmp_path):
    """kill -9 of a sweep on local worker processes: the workers notice and exit (they do not write into a dead
    sweep's folder), no helper process is left, and --resume continues every point."""
    raw = short_raw(**{"controller.feedforward.upsilon": [0, 0, 1], "iterations": 6, "horizon": 4.0, "dt": 0.001,
                       "reference.tf": 2.0, "disturbances.0.t": 3.0})
    (tmp_path / "base.yaml").write_text(yaml.safe_dump(raw, sort_keys=False))
    sw = tmp_path / "sw.yaml"
    sw.write_text(yaml.safe_dump({"base": "base.yaml", "axes": {"controller.feedback.scale": [-0.7, -0.6, -0.5, -0.4]}}))
    out = tmp_path / "s.h5"
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    proc = subprocess.Popen([sys.executable, "-m", "ilcrun", "sweep", str(sw), "-o", str(out), "--workers", "2",
                             "--chunk", "2", "-q"], stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, env=env,
                            cwd=tmp_path)
    folder = tmp_path / f".s.h5.{proc.pid}.run"
    t0 = time.monotonic()
    while time.monotonic() - t0 < 120 and proc.poll() is None and not list(folder.glob("trial_*.h5")):
        time.sleep(0.01)
    assert proc.poll() is None, "the sweep ended before it could be killed"
    children = [int(x) for x in subprocess.run(["pgrep", "-P", str(proc.pid)], capture_output=True,
                                               text=True).stdout.split()]
    assert len(children) >= 2
    proc.kill()
    proc.wait()
    t0 = time.monotonic()
    while time.monotonic() - t0 < 30 and any(_running(c) for c in children):
        time.sleep(0.05)
    assert not any(_running(c) for c in children), "worker or helper processes outlived the killed sweep"
    pieces = sorted(p.name for p in folder.glob("*.h5"))
    assert pieces and not out.exists()
    res = runner.invoke(app, ["sweep", str(sw), "-o", str(out), "--resume", "-q", "--workers", "1"])
    assert res.exit_code == 0, res.output
    ref = tmp_path / "ref.h5"
    assert runner.invoke(app, ["sweep", str(sw), "-o", str(ref), "-q", "--workers", "1"]).exit_code == 0
    _same_table(read_table(out)[0], read_table(ref)[0])


def _running(pid: int) -> bool:
    try:
        with open(f"/proc/{pid}/stat") as fh:
            return fh.read().rsplit(")", 1)[1].split()[0] not in ("Z", "X")
    except OSError:
        return False


@pytest.mark.parametrize("how", ["link", "renameat2", "exclusive-create"])
def test_no_replace_placement_on_every_path(tmp_path, monkeypatch, how):
    """The result is placed by a hard link; without hard links by renameat2(RENAME_NOREPLACE); without either by
    claiming the name with O_CREAT | O_EXCL. Each path refuses a taken name and leaves both files as they are."""
    import errno

    from ilcrun.results import durable as journal

    if how != "link":
        def no_link(src, dst, *a, **k):
            raise OSError(errno.EPERM, "Operation not permitted")

        monkeypatch.setattr(journal.os, "link", no_link)
    calls = []
    if how == "exclusive-create":
        def no_renameat2(src, dst):
            raise OSError(errno.EINVAL, "Invalid argument")

        monkeypatch.setattr(journal, "_renameat2_noreplace", no_renameat2)
    elif how == "renameat2":
        real = journal._renameat2_noreplace
        monkeypatch.setattr(journal, "_renameat2_noreplace", lambda src, dst: (calls.append(dst), real(src, dst))[1])
    tmp, final = tmp_path / ".r.h5.1.tmp", tmp_path / "r.h5"
    tmp.write_bytes(b"new result")
    final.write_bytes(b"someone else's")
    assert journal.place(tmp, final) is False
    assert final.read_bytes() == b"someone else's" and tmp.read_bytes() == b"new result"
    final.unlink()
    assert journal.place(tmp, final) is True
    assert final.read_bytes() == b"new result" and not tmp.exists()
    assert (len(calls) == 2) == (how == "renameat2")  # the system call itself refused, then placed
    # --force replaces a regular file, never a FIFO
    tmp.write_bytes(b"newer")
    assert journal.place(tmp, final, force=True) and final.read_bytes() == b"newer"
    os.mkfifo(tmp_path / "fifo")
    tmp.write_bytes(b"x")
    with pytest.raises(Exception, match="is a FIFO"):
        journal.place(tmp, tmp_path / "fifo", force=True)
    assert stat.S_ISFIFO(os.lstat(tmp_path / "fifo").st_mode)


@pytest.mark.parametrize("command", ["run", "run --force", "continue", "continue onto itself", "sweep", "tune"])
def test_an_interrupt_while_the_result_is_placed_waits_for_the_placement(tmp_path, monkeypatch, command):
    """A signal right after the hard link of the finished file (before its temporary name was removed) made the
    interrupted path re-assemble an "incomplete" file through that link, over the placed complete result; a signal
    just after the placement made the command say nothing was written (and point to --resume, which then refused).
    The signal is held during the placement: the result stays complete under its name, nothing else is left, and
    the one line says it was written. (The signal is raised from inside os.link, the placement's first step.)"""
    import signal as _signal

    import ilcrun.results.durable as durable

    monkeypatch.chdir(tmp_path)
    cfg = _write_short(tmp_path, iterations=2)
    if command in ("continue", "continue onto itself", "run --force"):
        assert runner.invoke(app, ["run", str(cfg), "-q", "-o", "r.h5"]).exit_code == 0
    real_link = os.link
    fired = []

    def link_then_signal(src, dst, *a, **k):
        real_link(src, dst, *a, **k)
        if not fired and Path(dst).name in ("r.h5", "out.h5", "c.h5", "s.h5", "t.yaml"):
            fired.append(dst)
            _signal.raise_signal(_signal.SIGINT)

    real_replace = os.replace

    def replace_then_signal(src, dst, *a, **k):
        real_replace(src, dst, *a, **k)
        if not fired and Path(dst).name in ("r.h5", "out.h5", "c.h5", "s.h5", "t.yaml"):
            fired.append(dst)
            _signal.raise_signal(_signal.SIGINT)

    monkeypatch.setattr(durable.os, "link", link_then_signal)
    monkeypatch.setattr(durable.os, "replace", replace_then_signal)
    # Python's own SIGINT handler for this test: an earlier test of the session may have left SIGINT ignored (the
    # CLI's entry point ignores it once a command has ended)
    previous = _signal.signal(_signal.SIGINT, _signal.default_int_handler)
    try:
        _placed_interrupt_case(tmp_path, cfg, command, fired)
    finally:
        _signal.signal(_signal.SIGINT, previous)


def _placed_interrupt_case(tmp_path, cfg, command, fired):
    """One command of the test above, run with the placement's first step raising SIGINT."""
    if command == "run":
        args, out = ["run", str(cfg), "-q", "-o", "out.h5"], tmp_path / "out.h5"
    elif command == "run --force":
        args, out = ["run", str(cfg), "-q", "-o", "r.h5", "--force"], tmp_path / "r.h5"
    elif command == "continue":
        args, out = ["continue", "r.h5", "-n", "1", "-o", "c.h5", "-q"], tmp_path / "c.h5"
    elif command == "continue onto itself":
        args, out = ["continue", "r.h5", "-n", "1", "-o", "r.h5", "--force", "-q"], tmp_path / "r.h5"
    elif command == "sweep":
        (tmp_path / "sw.yaml").write_text(yaml.safe_dump({"base": cfg.name,
                                                          "axes": {"controller.feedback.scale": [-0.6, -0.4]}}))
        args, out = ["sweep", "sw.yaml", "-o", "s.h5", "-q", "--workers", "1"], tmp_path / "s.h5"
    else:
        args, out = ["tune", str(cfg), "-q", "-o", "t.yaml", "--budget", "1"], tmp_path / "t.yaml"
    r = runner.invoke(app, args)
    assert fired, "the placement did not link"
    text = " ".join(r.output.split())
    assert r.exit_code == 130, r.output
    assert "Traceback" not in r.output and "no tuned config was written" not in text, r.output
    if command == "tune":
        assert f"interrupted after the tuned config was written: {out.name}" in text, text
        assert yaml.safe_load(out.read_text())
    else:
        with h5py.File(out, "r") as f:
            assert f.attrs["status"] == "complete", dict(f.attrs)
        assert "was written" in text and "nothing to resume" in text, text
    assert os.stat(out).st_nlink == 1
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")], list(tmp_path.iterdir())


def test_an_interrupted_run_with_force_says_to_resume_with_force(tmp_path, monkeypatch):
    """`run --force` over an existing file, interrupted: the old file is still in place, so the advised `--resume`
    refused ("result file exists; use --force"); the line says `--resume --force`, which completes the run."""
    from ilcrun.loop.closed_loop import ClosedLoop

    monkeypatch.chdir(tmp_path)
    cfg = _write_short(tmp_path, iterations=4)
    assert runner.invoke(app, ["run", str(cfg), "-q", "-o", "r.h5", "--set", "iterations=2"]).exit_code == 0
    real = _interrupt_third_trial(monkeypatch)
    r = runner.invoke(app, ["run", str(cfg), "-q", "-o", "r.h5", "--force"])
    assert r.exit_code == 130 and "continue with --resume --force)" in " ".join(r.output.split()), r.output
    monkeypatch.setattr(ClosedLoop, "trial", real)
    assert runner.invoke(app, ["run", str(cfg), "-q", "-o", "r.h5", "--resume"]).exit_code == 2
    r = runner.invoke(app, ["run", str(cfg), "-q", "-o", "r.h5", "--resume", "--force"])
    assert r.exit_code == 0, r.output
    with h5py.File("r.h5", "r") as f:
        assert f.attrs["status"] == "complete" and len(f["iterations"]) == 4
