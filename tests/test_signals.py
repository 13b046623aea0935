"""SIGTERM (timeout, Slurm, systemd, container runtimes) is Ctrl-C: the same one-line message, the same pieces kept,
exit 143 (128 + 15, as 130 is 128 + SIGINT), workers ended without warnings, repeated signals without a traceback.

The process tests start real `python -m ilcrun` processes and send them real signals; the fast ones check
:mod:`ilcrun.cli.signals` in this process.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import h5py
import pytest
import yaml
from conftest import ROOT, short_raw
from typer.testing import CliRunner

from ilcrun.cli import app
from ilcrun.cli import signals as sig
from ilcrun.experiment.replay import compare_files
from ilcrun.results.sweep_readers import read_table

runner = CliRunner()
ENV = dict(os.environ, PYTHONPATH=str(ROOT))
TWO_LINK = ROOT / "configs" / "two_link.yaml"
N_RUN = 12  # iterations of the interrupted run: the compiled step takes a fraction of a second per trial


# ------------------------------------------------------------------ in this process


def test_sigterm_raises_terminated_a_keyboard_interrupt_and_the_handlers_come_back():
    # the dispositions a command starts with (a test before it in this process may have left SIGINT changed at the
    # C level, underneath what signal.getsignal reports)
    signal.signal(signal.SIGINT, signal.default_int_handler)
    signal.signal(signal.SIGTERM, signal.SIG_DFL)
    before = {s: signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM)}
    with pytest.raises(KeyboardInterrupt) as got:
        with sig.handled():
            os.kill(os.getpid(), signal.SIGTERM)
            time.sleep(5)  # the handler raises before this ends
    assert isinstance(got.value, sig.Terminated) and sig.exit_code(got.value) == 143
    assert {s: signal.getsignal(s) for s in before} == before
    with pytest.raises(KeyboardInterrupt) as got:
        with sig.handled():
            os.kill(os.getpid(), signal.SIGINT)
            time.sleep(5)
    assert not isinstance(got.value, sig.Terminated) and sig.exit_code(got.value) == 130


def test_a_second_signal_during_the_cleanup_is_ignored():
    cleaned = []
    with pytest.raises(sig.Terminated):
        with sig.handled():
            try:
                os.kill(os.getpid(), signal.SIGTERM)
                time.sleep(5)
            finally:  # the cleanup: more signals arrive, it still finishes
                os.kill(os.getpid(), signal.SIGINT)
                os.kill(os.getpid(), signal.SIGTERM)
                time.sleep(0.05)
                cleaned.append(True)
    assert cleaned and sig.received()


def test_abort_caused_by_sigterm_is_143():
    class Abort(RuntimeError):
        pass

    try:
        try:
            raise sig.Terminated()
        except KeyboardInterrupt as e:
            raise Abort() from e
    except Abort as a:
        assert sig.exit_code(a) == 143


# ------------------------------------------------------------------ real processes


def _start(args: list[str], cwd: Path, **kw) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "ilcrun", *args], cwd=cwd, env=ENV, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True,
                            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL), **kw)


def _wait_for(proc: subprocess.Popen, ready, what: str, limit: float = 120.0) -> None:
    t0 = time.monotonic()
    while time.monotonic() - t0 < limit and proc.poll() is None and not ready():
        time.sleep(0.01)
    assert proc.poll() is None and ready(), f"{what}: the command ended before it could be stopped"


def _catches(proc: subprocess.Popen, signum: int) -> bool:
    """Whether the process has a handler for ``signum`` installed (Linux: the SigCgt mask of /proc/PID/status)."""
    try:
        status = Path(f"/proc/{proc.pid}/status").read_text()
    except OSError:
        return False
    mask = next((int(ln.split()[1], 16) for ln in status.splitlines() if ln.startswith("SigCgt:")), 0)
    return bool(mask >> (int(signum) - 1) & 1)


def _one_clean_line(stderr: str) -> str:
    lines = [ln for ln in stderr.splitlines() if ln.strip()]
    assert "Traceback" not in stderr and "resource_tracker" not in stderr and "leaked" not in stderr, stderr
    assert len(lines) == 1 and lines[0].startswith("interrupted: "), stderr
    return lines[0]


def _run_args(out: Path, *extra: str) -> list[str]:
    return ["run", str(TWO_LINK), "-q", "-o", str(out), "--set", f"iterations={N_RUN}", *extra]


@pytest.mark.process
def test_sigterm_mid_run_is_ctrl_c_exit_143_pieces_kept_and_resume_equals_the_uninterrupted_run(tmp_path):
    out = tmp_path / "r.h5"
    proc = _start(_run_args(out), tmp_path)
    folder = tmp_path / f".r.h5.{proc.pid}.run"
    _wait_for(proc, lambda: (folder / "iter_0000.h5").exists(), "run")
    proc.send_signal(signal.SIGTERM)  # mid-trial (the compiled step: SIGTERM held through a CasADi call)
    _, stderr = proc.communicate(timeout=60)
    assert proc.returncode == sig.SIGTERM_EXIT == 143, stderr
    line = _one_clean_line(stderr)
    pieces = sorted(p.name for p in folder.glob("iter_*.h5"))
    assert 1 <= len(pieces) < N_RUN and f"{len(pieces)} finished trial" in line and "--resume" in line, line
    assert f"saved in {out}" in line and str(folder) in line
    with h5py.File(out, "r") as f:  # exactly what Ctrl-C leaves: an incomplete file and the run folder
        assert f.attrs["status"] == "incomplete" and f.attrs["message"] == "interrupted"
        assert len(f["iterations"]) == len(pieces)
    r = runner.invoke(app, _run_args(out, "--resume"))
    assert r.exit_code == 0, r.output
    assert f"{len(pieces)} of {N_RUN} trials already done" in " ".join(r.output.split()), r.output
    ref = tmp_path / "ref.h5"
    assert runner.invoke(app, _run_args(ref)).exit_code == 0
    cmp = compare_files(ref, out)
    assert cmp.identical, cmp.lines()
    assert not folder.exists() and not list(tmp_path.glob(".r.h5.*"))


@pytest.mark.process
@pytest.mark.parametrize("delays", [(0.0, 0.0), (0.01, 0.03), (0.05, 0.15)], ids=["at-once", "10ms", "50ms"])
def test_more_signals_during_the_cleanup_give_no_traceback(tmp_path, delays):
    """SIGTERM, then (after the delays) SIGTERM and SIGINT again while the run places what it kept."""
    out = tmp_path / "r.h5"
    proc = _start(_run_args(out), tmp_path)
    folder = tmp_path / f".r.h5.{proc.pid}.run"
    _wait_for(proc, lambda: (folder / "iter_0000.h5").exists(), "run")
    proc.send_signal(signal.SIGTERM)
    for d, s in zip(delays, (signal.SIGTERM, signal.SIGINT)):
        time.sleep(d)
        if proc.poll() is None:
            proc.send_signal(s)
    _, stderr = proc.communicate(timeout=60)
    # sent at once, SIGTERM and SIGINT are pending together and the kernel (and Python) take SIGINT first: 130
    assert proc.returncode == 143 or (delays == (0.0, 0.0) and proc.returncode == 130), stderr
    line = _one_clean_line(stderr)
    assert "--resume" in line and out.exists() and list(folder.glob("iter_*.h5"))


def _sweep_files(tmp_path: Path) -> Path:
    raw = short_raw(**{"controller.feedforward.upsilon": [0, 0, 1], "iterations": 6, "horizon": 4.0, "dt": 0.001,
                       "reference.tf": 2.0, "disturbances.0.t": 3.0})
    (tmp_path / "base.yaml").write_text(yaml.safe_dump(raw, sort_keys=False))
    sw = tmp_path / "sw.yaml"
    sw.write_text(yaml.safe_dump({"base": "base.yaml", "axes": {"controller.feedback.scale": [-0.7, -0.6, -0.5, -0.4]},
                                  "store": "all"}))
    return sw


def _children(pid: int) -> list[int]:
    got = subprocess.run(["pgrep", "-P", str(pid)], capture_output=True, text=True).stdout.split()
    return [int(x) for x in got]


def _running(pid: int) -> bool:
    try:
        with open(f"/proc/{pid}/stat") as fh:
            return fh.read().rsplit(")", 1)[1].split()[0] not in ("Z", "X")
    except OSError:
        return False


@pytest.mark.process
@pytest.mark.parametrize("to", ["main", "group"])
def test_sigterm_mid_sweep_ends_the_workers_quietly_and_resume_matches(tmp_path, to):
    """SIGTERM to the sweep's main process alone (docker stop) or to its whole process group (timeout, Slurm,
    systemd): one line, exit 143, the workers end without a resource-tracker warning, --resume completes it."""
    sw = _sweep_files(tmp_path)
    out = tmp_path / "s.h5"
    proc = _start(["sweep", str(sw), "-o", str(out), "--workers", "2", "--chunk", "2", "-q"], tmp_path,
                  start_new_session=True)
    folder = tmp_path / f".s.h5.{proc.pid}.run"
    _wait_for(proc, lambda: bool(list(folder.glob("trial_*.h5"))), "sweep")
    children = _children(proc.pid)
    assert len(children) >= 2  # the workers (and the resource tracker)
    t0 = time.monotonic()
    if to == "group":
        os.killpg(proc.pid, signal.SIGTERM)
    else:
        proc.send_signal(signal.SIGTERM)
    _, stderr = proc.communicate(timeout=60)
    took = time.monotonic() - t0
    assert proc.returncode == 143 and took < 5.0, (proc.returncode, took, stderr)
    line = _one_clean_line(stderr)
    assert "finished learning trial" in line and "--resume" in line, line
    t0 = time.monotonic()
    while time.monotonic() - t0 < 10 and any(_running(c) for c in children):
        time.sleep(0.05)
    assert not any(_running(c) for c in children), "a worker outlived the terminated sweep"
    pieces = sorted(folder.glob("trial_*.h5"))
    time.sleep(0.3)
    assert sorted(folder.glob("trial_*.h5")) == pieces  # nothing writes any more
    res = runner.invoke(app, ["sweep", str(sw), "-o", str(out), "--resume", "-q", "--workers", "1"])
    assert res.exit_code == 0, res.output
    assert "finished trials of" in res.output or "points already done" in res.output, res.output
    ref = tmp_path / "ref.h5"
    assert runner.invoke(app, ["sweep", str(sw), "-o", str(ref), "-q", "--workers", "1"]).exit_code == 0
    a, b = read_table(out)[0], read_table(ref)[0]
    assert list(a["status"]) == list(b["status"]) and list(a["final_rms"]) == list(b["final_rms"])
    assert not list(tmp_path.glob(".s.h5.*"))


@pytest.mark.process
def test_sigterm_during_continue_keeps_the_original_and_the_new_trials(tmp_path):
    first = tmp_path / "r.h5"
    assert runner.invoke(app, ["run", str(TWO_LINK), "-q", "-o", str(first), "--set", "iterations=2"]).exit_code == 0
    before = first.read_bytes()
    out = tmp_path / "r.continued.h5"
    proc = _start(["continue", str(first), "-n", str(N_RUN), "-q"], tmp_path)
    folder = tmp_path / f".{out.name}.{proc.pid}.run"
    _wait_for(proc, lambda: (folder / "iter_0002.h5").exists(), "continue")
    proc.send_signal(signal.SIGTERM)
    _, stderr = proc.communicate(timeout=60)
    assert proc.returncode == 143, stderr
    line = _one_clean_line(stderr)
    assert "the original is unchanged" in line and str(out) in line, line
    assert first.read_bytes() == before
    with h5py.File(out, "r") as f:
        assert f.attrs["status"] == "incomplete" and len(f["iterations"]) >= 3


@pytest.mark.process
def test_sigterm_during_tune_writes_no_yaml(tmp_path):
    cfg = tmp_path / "exp.yaml"
    # a search that cannot end within the wait (40 learning trials per candidate), so the signal meets it searching
    cfg.write_text(yaml.safe_dump(short_raw(iterations=40), sort_keys=False))
    out = tmp_path / "tuned.yaml"
    proc = _start(["tune", str(cfg), "-o", str(out), "-q"], tmp_path)
    # as soon as the command catches SIGTERM (its handler is in place): the signal then meets the CasADi build or
    # the search, and must not be swallowed in either
    _wait_for(proc, lambda: _catches(proc, signal.SIGTERM), "tune", limit=60)
    time.sleep(1.0)  # past typer's parsing: the command's work (the CasADi build, then the search) has begun
    proc.send_signal(signal.SIGTERM)
    _, stderr = proc.communicate(timeout=60)
    assert proc.returncode == 143, stderr
    assert "no YAML was written" in _one_clean_line(stderr)
    assert not out.exists() and not list(tmp_path.glob(".tuned.yaml*"))
