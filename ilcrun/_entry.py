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


def _early(signum, _frame) -> None:
    _received.append(signum)
    raise KeyboardInterrupt


def main() -> None:
    """Import the CLI with the early handlers in place, then run it (:func:`ilcrun.cli.app.main_process`, which
    replaces them)."""
    try:
        previous = signal.signal(signal.SIGTERM, _early)
    except (ValueError, OSError):  # not the main thread (an embedding program): nothing to hold
        previous = None
    try:
        from ilcrun.cli import main_process
    except KeyboardInterrupt:
        term = bool(_received) and _received[-1] == signal.SIGTERM
        sys.stderr.write(f"interrupted: {'SIGTERM' if term else 'Ctrl-C'} before the command started; nothing "
                         "was done\n")
        sys.stderr.flush()
        raise SystemExit(143 if term else 130) from None
    if previous is not None and signal.getsignal(signal.SIGTERM) is _early:
        signal.signal(signal.SIGTERM, previous)
    main_process()
