"""A fork server for the fault-injection tests (tests/test_nothing_lost.py).

Run as ``python tests/faultinject.py``: it imports ilcrun once (no simulation: OpenMP, which Pinocchio's parallel
calls start, is not fork-safe, so the forking process must never have used it), then reads one JSON request per line
on stdin, forks a child per request and answers one JSON line ``{"rc": exit status or -signal, "calls": n}``.

The child runs the CLI in-process with the file-writing calls wrapped (HDF5 file creation, group and dataset
creation, attribute writes, object copies and moves, also those the writers make with h5py's low-level calls
(``describe.set_text_attr``, ``run_writer._copy_object``), flush, close of a writable file; ``open`` for writing,
``os.fsync``, ``os.mkdir``, ``os.rename``, ``os.replace``, ``os.link``, ``os.unlink``, ``os.rmdir``,
``shutil.rmtree``): it counts them and sends itself SIGKILL before the ``kill_at``-th. Through a raw file descriptor
(not counted) it logs each run rollout, sweep trial piece and sweep point whose writing call returned: the finished
ones, which must survive. ``barrier``: a folder; before placing its result each child waits until ``parties``
children have reached that point (two writers of one output placing at once).
"""

from __future__ import annotations

import builtins
import json
import os
import shutil
import signal
import sys
import time


def _wrap_writes(kill_at, counter_fd):
    import h5py

    count = [0]

    def tick():
        count[0] += 1
        if kill_at is not None and count[0] >= kill_at:
            os.kill(os.getpid(), signal.SIGKILL)
        os.write(counter_fd, b".")

    def wrap(owner, name, pred=None):
        real = getattr(owner, name)

        def w(*a, **k):
            if pred is None or pred(*a, **k):
                tick()
            return real(*a, **k)

        setattr(owner, name, w)

    wrap(h5py.File, "__init__", lambda self, name, mode="r", *a, **k: mode != "r")
    for name in ("create_dataset", "create_group", "copy", "move"):
        wrap(h5py.Group, name)
    # the writers' own attribute writes and object copies through h5py's low-level calls (one each, as above)
    from ilcrun.results import describe, run_writer

    wrap(describe, "set_text_attr")
    wrap(run_writer, "_copy_object")
    wrap(h5py.AttributeManager, "__setitem__")
    wrap(h5py.File, "flush")
    wrap(h5py.File, "close", lambda self: bool(self.id) and self.mode == "r+")
    wrap(builtins, "open", lambda file, mode="r", *a, **k: isinstance(mode, str) and any(c in mode for c in "wax+"))
    for name in ("fsync", "rename", "replace", "link", "unlink", "mkdir", "rmdir"):
        wrap(os, name)
    wrap(shutil, "rmtree")


def _child(req: dict, counter_fd: int) -> int:
    os.chdir(req["cwd"])
    if req.get("stderr"):
        err = os.open(req["stderr"], os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o644)
        os.dup2(err, 2)
    devnull = os.open(os.devnull, os.O_WRONLY)
    os.dup2(devnull, 1)
    sys.stdout = open(1, "w", buffering=1, closefd=False)
    sys.stderr = open(2, "w", buffering=1, closefd=False)
    from ilcrun.cli import app
    from ilcrun.results import durable as journal
    from ilcrun.results import run_writer as storage
    from ilcrun.sweep import work as sweep  # where run_chunk looks up the piece writers

    logfd = os.open(req["log"], os.O_WRONLY | os.O_CREAT | os.O_APPEND, 0o644) if req.get("log") else None

    def logged(owner, name, line):
        real = getattr(owner, name)

        def w(*a, **k):
            out = real(*a, **k)
            if logfd is not None:
                os.write(logfd, (line(*a, **k) + "\n").encode())
            return out

        setattr(owner, name, w)

    logged(storage.ResultWriter, "write_rollout", lambda self, name, ro: f"run {name}")
    logged(sweep, "write_trial_pieces", lambda folder, items, *a, **k: "\n".join(f"trial {it[0].index} {it[1]}"
                                                                             for it in items))
    logged(sweep, "write_point_piece", lambda folder, rec: f"point {rec['index']}")
    if req.get("barrier"):
        bar, parties = req["barrier"], int(req.get("parties", 2))
        real_place = journal.place

        def place(*a, **k):
            with open(os.path.join(bar, str(os.getpid())), "w"):
                pass
            t0 = time.monotonic()
            while len(os.listdir(bar)) < parties and time.monotonic() - t0 < 60:
                time.sleep(0.005)
            return real_place(*a, **k)

        journal.place = place
    _wrap_writes(req.get("kill_at"), counter_fd)
    try:
        return int(app(req["args"], standalone_mode=False, prog_name="ilcrun") or 0)
    except SystemExit as exc:
        return int(exc.code or 0)


def _start(req: dict) -> tuple[int, int]:
    rfd, wfd = os.pipe()
    pid = os.fork()
    if pid == 0:
        code = 98
        try:
            os.close(rfd)
            code = _child(req, wfd)
        except BaseException:  # noqa: BLE001 - the child must never return into the server loop
            import traceback

            traceback.print_exc()
        finally:
            os._exit(code)
    os.close(wfd)
    return pid, rfd


def _finish(pid: int, rfd: int) -> dict:
    n = 0
    while True:
        chunk = os.read(rfd, 65536)
        if not chunk:
            break
        n += len(chunk)
    os.close(rfd)
    _, status = os.waitpid(pid, 0)
    rc = -os.WTERMSIG(status) if os.WIFSIGNALED(status) else os.WEXITSTATUS(status)
    return {"rc": rc, "calls": n, "pid": pid}


def main() -> None:
    import h5py  # noqa: F401 - imported once here, shared by every child

    import ilcrun.analysis.run  # noqa: F401 - the commands import these inside (after validating their input)
    import ilcrun.cli  # noqa: F401
    import ilcrun.experiment.experiment  # noqa: F401
    import ilcrun.loop.closed_loop  # noqa: F401
    import ilcrun.results  # noqa: F401
    import ilcrun.sweep.run  # noqa: F401
    import ilcrun.sweep.work  # noqa: F401

    out = sys.stdout
    out.write("ready\n")
    out.flush()
    for line in sys.stdin:
        reqs = json.loads(line)
        if isinstance(reqs, dict):
            reqs = [reqs]
        started = [_start(r) for r in reqs]  # several at once: concurrent writers
        out.write(json.dumps([_finish(pid, rfd) for pid, rfd in started]) + "\n")
        out.flush()


if __name__ == "__main__":
    main()
