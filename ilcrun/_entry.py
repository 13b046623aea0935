"""The console script ``ilcrun`` and ``python -m ilcrun``: the process's first code.

An interrupt (Ctrl-C, or SIGTERM from ``timeout``, Slurm, systemd or a container runtime) that arrives while the CLI's
modules are still being imported, before :func:`ilcrun.cli.app.main_process` installs the command's own handlers
(:mod:`ilcrun.cli.signals`), ends the process with one line and the exit status of that signal (130, 143), not a
traceback of the import (SIGINT) or a silent death by the signal (SIGTERM). Nothing has been done at that point.
This module imports only the standard library's ``signal`` and ``sys``.
"""

from __future__ import annotations

import signal
import sys

_received: list[int] = []


class EarlyInterrupt(KeyboardInterrupt):
    """A SIGTERM or SIGHUP before the command's own handlers are in place; ``signum`` gives its exit status."""

    def __init__(self, signum: int) -> None:
        super().__init__()
        self.signum = int(signum)


def _early(signum, _frame) -> None:
    _received.append(signum)
    raise EarlyInterrupt(signum)


def _say_early() -> None:
    last = _received[-1] if _received else int(signal.SIGINT)
    name = {int(signal.SIGTERM): "SIGTERM", int(signal.SIGHUP): "SIGHUP"}.get(last, "Ctrl-C")
    sys.stderr.write(f"interrupted: {name} before the command started; nothing was done\n")
    sys.stderr.flush()
    raise SystemExit(128 + int(last)) from None


def main() -> None:
    """Import the CLI with the early handlers in place, then run it (:func:`ilcrun.cli.app.main_process`, which
    replaces them)."""
    previous = {}
    for s in (signal.SIGTERM, signal.SIGHUP):
        try:
            if signal.getsignal(s) == signal.SIG_IGN:  # ignored by the caller (nohup): left ignored
                continue
            previous[s] = signal.signal(s, _early)
        except (ValueError, OSError):  # not the main thread (an embedding program): nothing to hold
            pass
    try:
        from ilcrun.cli import main_process
    except KeyboardInterrupt:
        _say_early()
    # the early handlers stay until main_process installs the command's (ilcrun.cli.signals takes _early for the
    # default it replaces): restoring the defaults first left a moment in which SIGTERM killed the process silently
    try:
        main_process()
    except KeyboardInterrupt:  # before main_process's own handling began (it ends in SystemExit otherwise)
        _say_early()
