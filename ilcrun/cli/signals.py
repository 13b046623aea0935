"""Process signals of a command: SIGTERM ends a command exactly as Ctrl-C does.

``timeout``, Slurm, systemd and container runtimes stop a process with SIGTERM, whose default action kills it at
once (no message, the writers get no chance to place what was finished). While :func:`handled` is active (the
process entry point, :func:`ilcrun.cli.app.main_process`, wraps every command in it) SIGTERM raises
:class:`Terminated` in the main thread: a :class:`KeyboardInterrupt`, so every ``except KeyboardInterrupt`` of the
commands and the writers' interrupted paths run as for Ctrl-C (same one-line message, same pieces kept). The exit
status follows the convention of the Ctrl-C path, 128 + the signal's number: 130 for SIGINT, 143 for SIGTERM (what a
shell reports for a process that SIGTERM killed, so callers see the same status as before, now after a clean stop).

Repeated signals: the first SIGINT or SIGTERM raises; any further one while the command cleans up (writers placing
an incomplete file, the sweep stopping its workers) is ignored, so the cleanup finishes and no traceback appears.
Handlers someone else installed (or SIG_IGN, e.g. SIGINT of a background job) are left alone.
"""

from __future__ import annotations

import contextlib
import signal
import threading
from typing import Any, Iterator

#: the exit status of an interrupted command: 128 + the signal's number
SIGINT_EXIT = 128 + int(signal.SIGINT)
SIGTERM_EXIT = 128 + int(signal.SIGTERM)


class Terminated(KeyboardInterrupt):
    """SIGTERM arrived: handled as Ctrl-C (a :class:`KeyboardInterrupt`), exit status 143."""


_received: list[int] = []  # the signals received while handled() is active, in order


def _handler(signum: int, frame: Any) -> None:
    first = not _received
    _received.append(signum)
    if not first:
        return  # the command is already ending: let its cleanup finish
    if signum == signal.SIGTERM:
        raise Terminated()
    raise KeyboardInterrupt


def _ours(signum: int, current: Any) -> bool:
    """Whether ``current`` (the handler in place) is the interpreter's default, which :func:`handled` replaces."""
    if signum == signal.SIGINT:
        return current is signal.default_int_handler
    return current == signal.SIG_DFL


@contextlib.contextmanager
def handled() -> Iterator[None]:
    """SIGTERM (and SIGINT, when it has Python's default handler) raise :class:`Terminated` / KeyboardInterrupt in
    the main thread for the duration of the block; the previous handlers are restored afterwards. Outside the main
    thread (signals cannot be handled there) it does nothing."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    old = {s: signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM)}
    mine = [s for s, h in old.items() if _ours(s, h)]
    _received.clear()
    for s in mine:
        signal.signal(s, _handler)
    try:
        yield
    finally:
        for s in mine:
            signal.signal(s, old[s])


def received() -> bool:
    """Whether a SIGINT or SIGTERM arrived during the last :func:`handled` block."""
    return bool(_received)


def exit_code(exc: BaseException | None = None) -> int:
    """The exit status of a command ended by ``exc`` (a KeyboardInterrupt): 143 for SIGTERM, else 130 (Ctrl-C)."""
    seen: BaseException | None = exc
    interrupt = False
    while seen is not None:  # click's Abort wraps the interrupt: look at what caused it
        if isinstance(seen, Terminated):
            return SIGTERM_EXIT
        interrupt = interrupt or isinstance(seen, KeyboardInterrupt)
        seen = seen.__cause__ or seen.__context__
    # no interrupt in the chain (an Abort that lost its cause, or no exception): the command's first signal decides
    if not interrupt and _received and _received[0] == signal.SIGTERM:
        return SIGTERM_EXIT
    return SIGINT_EXIT
