"""SIGTERM (timeout, Slurm, systemd, container runtimes) is Ctrl-C: the same one-line message, the same pieces kept,
exit 143 (128 + 15, as 130 is 128 + SIGINT), workers ended without warnings, repeated signals without a traceback.

The process tests start real `python -m ilcrun` processes and send them real signals; the fast ones check
:mod:`ilcrun.cli.signals` in this process.
"""

from __future__ import annotations

import contextlib
import os
import random
import signal
import subprocess
import sys
import time
import weakref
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


@pytest.fixture
def defaults():
    """The dispositions a command starts with, owned by the test (a test before it in this process may have left
    SIGINT changed at the C level, underneath what signal.getsignal reports); put back afterwards."""
    old = {s: signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM)}
    signal.signal(signal.SIGINT, signal.default_int_handler)
    signal.signal(signal.SIGTERM, signal.SIG_DFL)
    yield
    for s, h in old.items():
        if h is not None:
            signal.signal(s, h)


def test_sigterm_raises_terminated_a_keyboard_interrupt_and_the_handlers_come_back(defaults):
    before = {s: signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM)}
    hook = sys.unraisablehook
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
    assert {s: signal.getsignal(s) for s in before} == before and sys.unraisablehook is hook


def test_a_second_signal_during_the_cleanup_is_ignored(defaults):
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


def _interrupted(signum: int, inside: list) -> None:
    """Send ourselves ``signum`` and wait: the handler runs here. Called in a finaliser, where an exception cannot
    propagate (the interpreter reports it as "Exception ignored in ..." and the interrupted code goes on)."""
    try:
        os.kill(os.getpid(), signum)
        time.sleep(2)  # the handler runs here (or as os.kill returns)
    except KeyboardInterrupt:
        inside.append(True)
        raise  # lost: a finaliser cannot raise


class _Dying:
    def __init__(self, signum: int, inside: list):
        self.signum, self.inside = signum, inside

    def __del__(self):
        _interrupted(self.signum, self.inside)


class _Value:
    pass


@pytest.mark.filterwarnings("error::pytest.PytestUnraisableExceptionWarning")  # "Exception ignored" fails the test
@pytest.mark.parametrize("where", ["finaliser", "weakref callback"])
@pytest.mark.parametrize("signum", [signal.SIGINT, signal.SIGTERM], ids=["SIGINT", "SIGTERM"])
def test_an_interrupt_swallowed_by_a_finaliser_is_delivered_again(defaults, where, signum):
    inside: list = []
    after: list = []
    with pytest.raises(KeyboardInterrupt) as got:
        with sig.handled():
            if where == "finaliser":
                _Dying(signum, inside)  # no reference kept: finalised at once
            else:  # a WeakValueDictionary removes a key in such a callback
                value = _Value()
                ref = weakref.ref(value, lambda r: _interrupted(signum, inside))
                del value  # the callback runs now
                assert ref() is None
            after.append(True)  # the interrupted finaliser did not stop this code ...
            for _ in range(400):  # ... the interrupt comes again while it goes on (20 s at most)
                time.sleep(0.05)
    assert inside == [True] and after == [True]  # raised inside the finaliser first, then delivered again
    assert isinstance(got.value, sig.Terminated) == (signum == signal.SIGTERM)
    assert sig.exit_code(got.value) == 128 + signum


def test_an_interrupt_is_not_delivered_again_once_the_command_reported_it(defaults):
    """After the command's interrupted path took its exit status (exit_code), a finaliser that swallows a signal
    is left alone: the cleanup is not interrupted a second time."""
    inside: list = []
    with pytest.raises(KeyboardInterrupt):
        with sig.handled():
            try:
                os.kill(os.getpid(), signal.SIGINT)
                time.sleep(5)
            except KeyboardInterrupt as stop:
                assert sig.exit_code(stop) == 130
                _Dying(signal.SIGINT, inside)  # a later signal inside a finaliser: ignored by the handler
                time.sleep(3 * sig.REDELIVER_AFTER)  # no second interrupt arrives here
                raise
    assert inside == []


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


def _defaults() -> None:
    """The child's SIGINT and SIGHUP at their defaults: a background job of a non-interactive shell inherits SIGINT
    ignored, and one started under nohup SIGHUP ignored (the CLI leaves ignored signals alone, as it should)."""
    signal.signal(signal.SIGINT, signal.SIG_DFL)
    signal.signal(signal.SIGHUP, signal.SIG_DFL)


def _start(args: list[str], cwd: Path, **kw) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "ilcrun", *args], cwd=cwd, env=ENV, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, preexec_fn=_defaults, **kw)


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


#: a long run: the shipped case with a 4 s horizon at 4 ms, many trials of a fraction of a second each
LONG_N = 30


def _long_args(out: Path, *extra: str) -> list[str]:
    return ["run", str(TWO_LINK), "-q", "-o", str(out), "--set", "horizon=4.0", "--set", "dt=0.004",
            "--set", "disturbances.0.t=3.5", "--set", f"iterations={LONG_N}", *extra]


def _until(proc: subprocess.Popen, ready, limit: float = 300.0) -> None:
    """Wait until ``ready()`` or the process ended (a loaded machine: no timing assumption but the limit)."""
    t0 = time.monotonic()
    while time.monotonic() - t0 < limit and proc.poll() is None and not ready():
        time.sleep(0.005)


def _interrupt_long_run(tmp_path: Path, seed: int, at: int | None, signals: list[int]) -> tuple[int, str]:
    """Start a long run, wait for the handler to be in place (``at`` None) or for trial ``at``'s piece, then a
    seeded random delay, then ``signals`` a few ms apart; returns (exit status, stderr)."""
    rng = random.Random(seed)
    out = tmp_path / "r.h5"
    proc = _start(_long_args(out), tmp_path)
    folder = tmp_path / f".r.h5.{proc.pid}.run"
    _until(proc, lambda: _catches(proc, signal.SIGTERM))
    if at is not None:
        _until(proc, lambda: (folder / f"iter_{at:04d}.h5").exists())
    time.sleep(rng.uniform(0.0, 0.5))
    for s in signals:
        if proc.poll() is None:
            proc.send_signal(s)
        time.sleep(rng.uniform(0.0, 0.05))
    _, stderr = proc.communicate(timeout=300)
    return proc.returncode, stderr


def _assert_ended_cleanly(tmp_path: Path, code: int, stderr: str, signals: list[int]) -> None:
    """Interrupted: one line, 128 + a signal's number, and what is on disk completes with --resume. Or the signals
    came after the run's work was done (they are then ignored): the result is complete."""
    out = tmp_path / "r.h5"
    assert "Traceback" not in stderr and "Exception ignored" not in stderr, stderr
    if out.exists():
        with h5py.File(out, "r") as f:
            if f.attrs["status"] == "complete":  # finished before the signal took effect: nothing to resume
                assert code == 0 and not stderr.strip() or code in (130, 143) and len(stderr.splitlines()) == 1, \
                    (code, stderr)
                assert len(f["iterations"]) == LONG_N
                return
    # the first signal decides; signals pending together are taken in the order of their numbers
    assert code == 128 + signals[0] or code in {128 + s for s in signals[1:]}, (code, stderr)
    _one_clean_line(stderr)
    r = runner.invoke(app, _long_args(out, "--resume"))
    assert r.exit_code == 0, r.output
    with h5py.File(out, "r") as f:
        assert f.attrs["status"] == "complete" and len(f["iterations"]) == LONG_N
    assert not list(tmp_path.glob(".r.h5.*"))


INT, TERM = int(signal.SIGINT), int(signal.SIGTERM)


@pytest.mark.process
@pytest.mark.parametrize("signum", [INT, TERM], ids=["SIGINT", "SIGTERM"])
def test_a_signal_the_instant_the_handler_is_in_place_is_one_line_and_128_plus_its_number(tmp_path, signum):
    """The signal meets typer reading the command line (or the command's first steps): one line, 130 / 143."""
    proc = _start(_long_args(tmp_path / "r.h5"), tmp_path)
    _until(proc, lambda: _catches(proc, signal.SIGTERM))  # installed first, SIGINT's handler right after it
    proc.send_signal(signum)
    _, stderr = proc.communicate(timeout=120)
    assert proc.returncode == 128 + signum, stderr
    _one_clean_line(stderr)
    if (tmp_path / "r.h5").exists():  # a fast machine: the signal met the trials
        _assert_ended_cleanly(tmp_path, proc.returncode, stderr, [signum])


@pytest.mark.process
def test_sigterm_before_the_handler_is_in_place_ends_the_process_and_writes_nothing(tmp_path):
    """The documented start-up behaviour: while the interpreter starts and imports ilcrun, SIGTERM has its default
    effect (the process ends at once, status -15, what a shell shows as 143), or, if the handler was already in
    place, the one line and 143. Nothing is written either way."""
    proc = _start(_long_args(tmp_path / "r.h5"), tmp_path)
    proc.send_signal(signal.SIGTERM)
    _, stderr = proc.communicate(timeout=120)
    assert proc.returncode == -TERM and not stderr or proc.returncode == 143 and _one_clean_line(stderr), stderr
    assert list(tmp_path.iterdir()) == []


@pytest.mark.process
@pytest.mark.parametrize("seed,at,signals", [
    (1, None, [TERM]), (2, None, [INT, INT]),          # start-up: typer, the config, the CasADi build
    (3, 0, [INT]), (4, 0, [TERM, TERM, INT]),          # the first trials
    (5, LONG_N // 2, [TERM]), (6, LONG_N // 2, [INT, TERM, INT]),
    (7, LONG_N - 1, [INT]), (8, LONG_N - 1, [TERM, INT]),  # the evaluation, the certificate, the writing
], ids=lambda v: str(v) if not isinstance(v, list) else "-".join(signal.Signals(s).name for s in v))
def test_signals_at_random_times_of_a_long_run_always_end_it_cleanly(tmp_path, seed, at, signals):
    """Ctrl-C and SIGTERM, once or several in quick succession, at seeded random times over start-up, the trials and
    the writing: never swallowed (no "Exception ignored", the run does not go on), one line, 130 / 143, and
    --resume completes what was kept."""
    code, stderr = _interrupt_long_run(tmp_path, seed, at, signals)
    _assert_ended_cleanly(tmp_path, code, stderr, signals)


def _sweep_files(tmp_path: Path) -> Path:
    raw = short_raw(**{"controller.feedforward.upsilon": [0, 0, 1], "iterations": 6, "horizon": 4.0, "dt": 0.001,
                       "reference.tf": 2.0, "disturbances.0.t": 3.0})
    (tmp_path / "base.yaml").write_text(yaml.safe_dump(raw, sort_keys=False))
    sw = tmp_path / "sw.yaml"
    sw.write_text(yaml.safe_dump({"base": "base.yaml", "axes": {"controller.feedback.scale": [-0.7, -0.6, -0.5, -0.4]},
                                  "store": "all"}))
    return sw


def _sweep_started(tmp_path: Path) -> tuple[Path, Path, subprocess.Popen, Path]:
    """The sweep of :func:`_sweep_files` on two workers in its own session, once a trial piece is written:
    (sweep file, result file, process, run folder)."""
    sw = _sweep_files(tmp_path)
    out = tmp_path / "s.h5"
    proc = _start(["sweep", str(sw), "-o", str(out), "--workers", "2", "--chunk", "2", "-q"], tmp_path,
                  start_new_session=True)
    folder = tmp_path / f".s.h5.{proc.pid}.run"
    _wait_for(proc, lambda: bool(list(folder.glob("trial_*.h5"))), "sweep")
    return sw, out, proc, folder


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
    sw, out, proc, folder = _sweep_started(tmp_path)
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
@pytest.mark.parametrize("seed", [1, 2, 3])
def test_ctrl_c_to_the_group_while_the_sweep_workers_start_gives_one_line_and_no_worker_traceback(tmp_path, seed):
    """Ctrl-C at a terminal signals the whole group: a worker that is still importing (before it ignores SIGINT)
    printed a KeyboardInterrupt traceback; the workers now start with the signals blocked."""
    sw = _sweep_files(tmp_path)
    proc = _start(["sweep", str(sw), "-o", str(tmp_path / "s.h5"), "--workers", "2", "--chunk", "2", "-q"], tmp_path,
                  start_new_session=True)
    _until(proc, lambda: _catches(proc, signal.SIGTERM))
    _until(proc, lambda: bool(_children(proc.pid)))  # the pool is starting its processes
    time.sleep(random.Random(seed).uniform(0.0, 1.0))
    with contextlib.suppress(ProcessLookupError):
        os.killpg(proc.pid, signal.SIGINT)
    _, stderr = proc.communicate(timeout=120)
    if proc.returncode == 0:  # a fast machine: the sweep finished first
        return
    assert proc.returncode == 130, stderr
    _one_clean_line(stderr)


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


_DURING_IMPORT = """
import os, signal, sys

MODE = sys.argv[1]


class Interrupting:  # the signal arrives while the CLI's modules are imported (before its handlers exist)
    def find_spec(self, name, path=None, target=None):
        if name == "ilcrun.cli":
            sys.meta_path.remove(self)
            if MODE in ("TERM", "HUP"):
                os.kill(os.getpid(), getattr(signal, "SIG" + MODE))
            else:
                raise KeyboardInterrupt
        return None

sys.meta_path.insert(0, Interrupting())
sys.argv = ["ilcrun", "run", "missing.yaml"]
from ilcrun._entry import main
main()
"""


@pytest.mark.process
@pytest.mark.parametrize("sig, code", [("INT", 130), ("TERM", 143), ("HUP", 129)])
def test_a_signal_while_the_cli_is_imported_is_one_line_with_its_status(tmp_path, sig, code):
    """Ctrl-C 0.1 s after start printed the import's KeyboardInterrupt traceback; SIGTERM then killed the process
    silently (-15). One line and the signal's status (nothing was done yet)."""
    env = dict(os.environ, PYTHONPATH=str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    p = subprocess.run([sys.executable, "-c", _DURING_IMPORT, sig], cwd=tmp_path, env=env, capture_output=True,
                       preexec_fn=_defaults,
                       text=True, timeout=120)
    assert p.returncode == code, (p.returncode, p.stderr)
    assert p.stderr.strip().splitlines() == [
        f"interrupted: {({'TERM': 'SIGTERM', 'HUP': 'SIGHUP'}).get(sig, 'Ctrl-C')} before the command started; "
        "nothing was done"]


@pytest.mark.process
@pytest.mark.parametrize("command", ["run", "sweep"])
def test_sighup_ends_a_command_as_sigterm_does(tmp_path, command):
    """SIGHUP (the terminal closed, an ssh connection dropped) killed a run silently (exit -1) and a sweep printed
    the multiprocessing resource tracker's "leaked semaphore objects" warning. It is handled as SIGTERM: one line
    naming what was kept, exit 129 (128 + 1), the workers ended, --resume completes it."""
    if command == "run":
        out = tmp_path / "r.h5"
        proc = _start(_run_args(out), tmp_path)
        folder = tmp_path / f".r.h5.{proc.pid}.run"
        _wait_for(proc, lambda: (folder / "iter_0000.h5").exists(), "run")
    else:
        sw, out, proc, folder = _sweep_started(tmp_path)
    proc.send_signal(signal.SIGHUP)   # to the main process alone, as a terminal's hang-up
    _, stderr = proc.communicate(timeout=60)
    assert proc.returncode == 129, (proc.returncode, stderr)
    line = _one_clean_line(stderr)
    assert "--resume" in line and "leaked" not in stderr, stderr
    args = _run_args(out, "--resume") if command == "run" else ["sweep", str(sw), "-o", str(out), "--resume", "-q",
                                                                  "--workers", "1"]
    r = runner.invoke(app, args)
    assert r.exit_code == 0, r.output
    with h5py.File(out, "r") as f:
        assert f.attrs["status"] == "complete"
