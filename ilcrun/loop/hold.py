"""Holding SIGINT and SIGTERM over a few statements that must not be cut in the middle, then delivering them.

Two kinds of code need it: calls into CasADi (a KeyboardInterrupt raised by a Python handler inside CasADi's SWIG
code is swallowed or turned into another error) and the placement of a finished result under its name (an
interrupt between the hard link of the finished file and the removal of its temporary name made the interrupted
path re-assemble an "incomplete" file through that link, over the placed result; after the placement it made the
command say nothing was written). With the signals held, the interrupt is raised right after the block, when the
caller's state says what happened.
"""

from __future__ import annotations

import contextlib
import signal
import threading
from typing import Iterator

_HELD = (signal.SIGINT, signal.SIGTERM, signal.SIGHUP)


@contextlib.contextmanager
def signals_held() -> Iterator[list[int]]:
    """Hold SIGINT and SIGTERM while CasADi runs (in the main thread), then deliver them: inside CasADi a
    KeyboardInterrupt raised by a Python handler is swallowed (CasADi turns it into a RuntimeError, or a call returns
    no outputs). Yields the list of signals held so far. Delivered means: the handler that was in place is called (the
    CLI's raises KeyboardInterrupt, or its subclass for SIGTERM, unless the command is already ending); a default
    signal is raised again with that default in place (the process ends as it would have); an ignored signal, or one
    whose handler was not set from Python, is not held.

    The handlers are swapped inside the ``try``: a signal that the CLI's handler raises between two swaps (Python runs
    handlers between statements) cannot leave the holding handler in place."""
    got: list[int] = []
    old: dict = {}
    try:
        if threading.current_thread() is threading.main_thread():
            for s in _HELD:
                if signal.getsignal(s) not in (signal.SIG_IGN, None):
                    old[s] = signal.signal(s, lambda signum, frame: got.append(signum))
        yield got
    finally:
        for s, h in old.items():
            signal.signal(s, h)
    for signum in dict.fromkeys(got):  # each signal once, in the order they came
        h = old[signal.Signals(signum)]
        if callable(h):
            h(signum, None)   # the handler that was in place (the default SIGINT handler raises KeyboardInterrupt)
        elif h == signal.SIG_DFL:
            signal.raise_signal(signum)  # the default (SIGTERM's: the process ends now), as without the hold
