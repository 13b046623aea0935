"""Process signals of a command: SIGTERM ends a command exactly as Ctrl-C does, and no interrupt is lost.

``timeout``, Slurm, systemd and container runtimes stop a process with SIGTERM, whose default action kills it at
once (no message, the writers get no chance to place what was finished). The process entry point
(:func:`ilcrun.cli.app.main_process`) calls :func:`install` before it reads the command line: from then on SIGTERM
raises :class:`Terminated` in the main thread, a :class:`KeyboardInterrupt`, so every ``except KeyboardInterrupt``
of the commands and the writers' interrupted paths run as for Ctrl-C (same one-line message, same pieces kept). The
exit status follows the convention of the Ctrl-C path, 128 + the number of the command's first signal: 130 for
SIGINT, 143 for SIGTERM (what a shell reports for a process that SIGTERM killed, so callers see the same status as
before, now after a clean stop). Before :func:`install` (the interpreter's start and ilcrun's imports) a signal has
its default effect: the process ends at once, before it has read its command line or written anything.

Repeated signals: the first SIGINT or SIGTERM raises; any further one while the command cleans up (writers placing
an incomplete file, the sweep stopping its workers) is ignored, so the cleanup finishes and no traceback appears.
Handlers someone else installed (or SIG_IGN, e.g. SIGINT of a background job) are left alone.

Swallowed interrupts: Python runs a signal's handler in whatever Python code the main thread executes at that
moment, which can be a ``__del__``, a weakref callback (e.g. a ``WeakValueDictionary``'s) or another finaliser. An
exception raised there cannot propagate: the interpreter passes it to :func:`sys.unraisablehook` (which prints
"Exception ignored in ...") and the code that was interrupted goes on, as if no signal had come. While the handler
is installed the hook is :func:`_unraisable`: an interrupt that reaches it is not printed but delivered again
:data:`REDELIVER_AFTER` seconds later (the same signal, sent to the main thread), and again, until it lands in
code that can raise it, so a Ctrl-C or SIGTERM always ends the command.
"""

from __future__ import annotations

import _thread
import contextlib
import signal
import sys
import threading
from typing import Any, Callable, Iterator

#: the exit status of an interrupted command: 128 + the signal's number
SIGINT_EXIT = 128 + int(signal.SIGINT)
SIGTERM_EXIT = 128 + int(signal.SIGTERM)
#: seconds after which an interrupt that a finaliser swallowed is delivered again
REDELIVER_AFTER = 0.05

#: SIGHUP (the terminal closed, an ssh connection dropped) ends a command as SIGTERM does, exit status 129
_SIGNALS = (signal.SIGTERM, signal.SIGINT, signal.SIGHUP)


class Terminated(KeyboardInterrupt):
    """SIGTERM (or SIGHUP) arrived: handled as Ctrl-C (a :class:`KeyboardInterrupt`), exit status 128 + the signal's
    number (143, 129)."""

    def __init__(self, signum: int = int(signal.SIGTERM)) -> None:
        super().__init__()
        self.signum = int(signum)


class _State:
    """What the handler has seen since :func:`install`."""

    def __init__(self) -> None:
        self.previous_hook: Callable[[Any], Any] | None = None
        self.reset()

    def reset(self) -> None:
        self.received: list[int] = []              # the signals received, in order
        self.raised: BaseException | None = None   # the interrupt raised (on its way to the command, or caught)
        self.swallowed = False                     # ... and a finaliser swallowed it: it is delivered again
        self.reported = False                      # a command's interrupted path asked for its exit status
        self.active = False                        # between install() and the end of handled()


_state = _State()


def _handler(signum: int, frame: Any) -> None:
    _state.received.append(signum)
    if _state.raised is not None and not _state.swallowed:
        return  # the command is already ending: let its cleanup finish
    _state.swallowed = False
    # the command's first signal names the interrupt (and the exit status), also when it is delivered again
    first = _state.received[0]
    exc = KeyboardInterrupt() if first == signal.SIGINT else Terminated(first)
    _state.raised = exc
    raise exc


def _from_interrupt(exc: BaseException | None) -> bool:
    seen = exc
    for _ in range(20):  # an exception chain (a finaliser that turned the interrupt into another error)
        if seen is None:
            return False
        if seen is _state.raised or isinstance(seen, KeyboardInterrupt):
            return True
        seen = seen.__cause__ or seen.__context__
    return False


def _unraisable(unraisable: Any) -> None:
    """sys.unraisablehook while the handler is installed: an interrupt raised inside a finaliser is delivered again
    (not printed); anything else goes to the hook that was in place."""
    if _state.raised is not None and _from_interrupt(unraisable.exc_value):
        if not _state.reported and not _state.swallowed:
            _state.swallowed = True
            timer = threading.Timer(REDELIVER_AFTER, _redeliver)
            timer.daemon = True
            timer.start()
        return
    (_state.previous_hook or sys.__unraisablehook__)(unraisable)


def _redeliver() -> None:
    """Deliver the swallowed interrupt again: as a real signal to the main thread when the handler is in place (it
    also ends a blocking call such as a sleep), else simulated (``interrupt_main`` runs the Python handler in place,
    e.g. the CasADi hold's, and does nothing for SIG_IGN or SIG_DFL)."""
    if not (_state.active and _state.swallowed and not _state.reported and _state.received):
        return
    signum = _state.received[0]
    with contextlib.suppress(Exception):
        if signal.getsignal(signum) is _handler:
            signal.pthread_kill(threading.main_thread().ident or 0, signum)
        else:
            _thread.interrupt_main(signal.Signals(signum))


def _ours(signum: int, current: Any) -> bool:
    """Whether ``current`` (the handler in place) is the interpreter's default, or the early handler the process's
    entry point (:mod:`ilcrun._entry`) holds it with during the imports, which :func:`install` replaces."""
    if getattr(current, "__module__", None) == "ilcrun._entry":
        return True
    if signum == signal.SIGINT:
        return current is signal.default_int_handler
    return current == signal.SIG_DFL


def install() -> None:
    """From now on SIGTERM (and SIGINT, where it has Python's default handler) raise :class:`Terminated` /
    KeyboardInterrupt in the main thread, and interrupts swallowed by finalisers are delivered again (the module's
    docstring). Forgets the signals of an earlier :func:`install`. Outside the main thread it does nothing."""
    if threading.current_thread() is not threading.main_thread():
        return
    _state.reset()
    _state.active = True
    if sys.unraisablehook is not _unraisable:
        _state.previous_hook = sys.unraisablehook
        sys.unraisablehook = _unraisable
    for s in _SIGNALS:
        if _ours(s, signal.getsignal(s)):
            signal.signal(s, _handler)


def hold() -> None:
    """The command is over (finished or interrupted) and the process ends: ignore SIGINT and SIGTERM from now on,
    so the interpreter's own clean-up (closing files) is not cut short."""
    for s in _SIGNALS:
        if signal.getsignal(s) != signal.SIG_IGN:
            signal.signal(s, signal.SIG_IGN)


@contextlib.contextmanager
def handled() -> Iterator[None]:
    """:func:`install` for the duration of the block; the previous handlers (and unraisable hook) are restored
    afterwards. Outside the main thread it does nothing."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    old = {s: signal.getsignal(s) for s in _SIGNALS}
    hook = sys.unraisablehook
    try:
        install()
        yield
    finally:
        _state.active = False  # no interrupt is delivered again after the block
        for s, h in old.items():
            if h is not None and signal.getsignal(s) is not h:
                signal.signal(s, h)
        sys.unraisablehook = hook


def forget_escaped_interrupt() -> None:
    """CPython remembers a KeyboardInterrupt that escaped code it ran through ``PyRun_*`` (as C extensions do, e.g.
    boost.python's ``exec``) and then ends the process by SIGINT at exit, whatever exit status was asked for: status
    -2 instead of 130 (seen with two Ctrl-C 0.2-0.5 s into ``ilcrun run``, while it loads the config and builds the
    model; resetting the record below made those runs exit 130). Running an empty string through
    ``PyRun_SimpleString`` resets it (CPython clears it at the start of every such run)."""
    with contextlib.suppress(Exception):
        import ctypes

        ctypes.pythonapi.PyRun_SimpleString(b"")


def received() -> bool:
    """Whether a SIGINT or SIGTERM arrived since the last :func:`install`."""
    return bool(_state.received)


def reported() -> bool:
    """Whether a command's interrupted path asked :func:`exit_code` for its exit status (it printed its line)."""
    return _state.reported


def exit_code(exc: BaseException | None = None) -> int:
    """The exit status of a command ended by ``exc`` (a KeyboardInterrupt): 143 for SIGTERM, else 130 (Ctrl-C).

    Calling it means the command reports its interruption (its one line is printed or about to be): the interrupt
    has arrived, a finaliser that swallows a late copy of it no longer makes it be delivered again."""
    _state.reported = True
    seen: BaseException | None = exc
    interrupt = False
    while seen is not None:  # click's Abort wraps the interrupt: look at what caused it
        num = getattr(seen, "signum", None) if isinstance(seen, KeyboardInterrupt) else None
        if num is not None and num != int(signal.SIGINT):
            return 128 + int(num)   # Terminated, or the entry point's early interrupt (SIGTERM, SIGHUP)
        interrupt = interrupt or isinstance(seen, KeyboardInterrupt)
        seen = seen.__cause__ or seen.__context__
    # no interrupt in the chain (an Abort that lost its cause, or no exception): the command's first signal decides
    if not interrupt and _state.received and _state.received[0] != signal.SIGINT:
        return 128 + int(_state.received[0])
    return SIGINT_EXIT
