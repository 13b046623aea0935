"""What every command shares: the consoles, the debug switch and the one way an error ends a command.

Each command module imports this at its top; none imports another command module or :mod:`ilcrun.cli`.
"""

from __future__ import annotations

import math
import os
import sys
from pathlib import Path
from typing import TYPE_CHECKING, Any, NoReturn, Sequence

import typer

if TYPE_CHECKING:
    from rich.console import Console


class LazyConsole:
    """A rich ``Console(stderr=..., highlight=False)`` made when it is first used: a command that ends on a one-line
    error before it prints anything else does not import rich (:func:`fail` writes that line itself when rich would
    write it plain). Every attribute is the console's; :meth:`get` is the console itself (for rich's own classes)."""

    def __init__(self, stderr: bool):
        self._stderr = stderr
        self._console: Console | None = None

    def get(self) -> "Console":
        if self._console is None:
            from rich.console import Console

            self._console = Console(stderr=self._stderr, highlight=False)
            # a pipe or a log file: a line is not broken at the 80 columns rich assumes there (a script reading
            # "wall 6.21 s" found it split inside the number); tables keep their width
            self._console.soft_wrap = not self._console.is_terminal
        return self._console

    @property
    def made(self) -> bool:
        return self._console is not None

    def __getattr__(self, name: str) -> Any:
        return getattr(self.get(), name)


console = LazyConsole(stderr=False)
err_console = LazyConsole(stderr=True)
state = {"debug": False}  # set by the app's --debug option

# rich's Console decides from these (and from the stream being a terminal) whether it writes colours and styles
_RICH_TERMINAL_ENV = ("FORCE_COLOR", "TTY_COMPATIBLE", "TTY_INTERACTIVE", "JUPYTER_COLUMNS", "JUPYTER_LINES")


def _plain_stderr() -> Any:
    """The stream rich would write ``err_console``'s output to without any style (not a terminal, and no variable
    or notebook says otherwise), else None."""
    if err_console.made or "IPython" in sys.modules or any(os.environ.get(k) is not None for k in _RICH_TERMINAL_ENV):
        return None
    stream = getattr(sys.stderr, "rich_proxied_file", sys.stderr)  # as rich's Console.file
    isatty = getattr(stream, "isatty", None)
    try:
        return stream if isatty is not None and not isatty() else None
    except ValueError:  # a closed stream: not a terminal for rich either
        return stream


def error_line(text: str) -> None:
    """``error: <text>`` on stderr, ``error:`` in bold red on a terminal (rich), on one line (no wrapping). When rich
    would write it plain (stderr is not a terminal), it is written here without importing rich: the same
    characters (a rich Text drops the control characters BEL, BS, VT, FF and CR)."""
    stream = _plain_stderr()
    if stream is not None:
        stream.write("error: " + text.translate(_RICH_STRIPPED) + "\n")
        stream.flush()
        return
    from rich.text import Text

    err_console.print(Text.assemble(("error:", "bold red"), " ", text), soft_wrap=True)


_RICH_STRIPPED = {7: None, 8: None, 11: None, 12: None, 13: None}  # rich.control.strip_control_codes


def fail(exc: BaseException, code: int) -> NoReturn:
    """End the command with ``error: <one line>`` on stderr and exit ``code`` (with ``--debug``: raise ``exc``).

    The message is printed without markup (messages quote user values such as ``[pi/4]`` that rich would read as
    tags) and on one line. An error marked ``hard`` (a write failed for want of space) ends the process at once."""
    if state["debug"]:
        raise exc
    error_line(" ".join(str(exc).split()))
    if getattr(exc, "hard", False):
        hard_exit(code)
    raise typer.Exit(code)


def result_status(path: Path) -> str | None:
    """The root attribute ``status`` of a result file (run or sweep), None when it cannot be read: what an
    interrupted command says when its result was placed before the interrupt."""
    try:
        import h5py

        with h5py.File(path, "r") as f:
            return str(f.attrs.get("status", ""))
    except (OSError, KeyError):
        return None


def require_existing(path: Path, hint: str = "") -> None:
    """A missing input file ends the command at once with ``PATH: file not found<hint>`` (exit 2), before the
    command imports the numerical stack to read it (the readers say the same, and more for a damaged file)."""
    if not os.path.lexists(path):
        from ilcrun.errors import IlcrunError

        fail(IlcrunError(f"{path}: file not found{hint}"), 2)


def hard_exit(code: int) -> NoReturn:
    """End the process now, without the interpreter's clean-up: after a write failed for want of space, closing the
    HDF5 file (which the library does at exit) would write again and can crash; what was flushed stays on disk."""
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(code)


def place_text(out: Path, text: str, what: str, force: bool, protect: Sequence[Path | str]) -> None:
    """Write ``text`` to ``out`` without ever clobbering: a temporary file beside it, then the project's no-clobber
    placement (:func:`ilcrun.results.durable.place`; ``--force`` replaces only a regular file that is not protected).
    Interrupted: nothing is written, exit 130 (143 for SIGTERM); refused or failed: one line, exit 2."""
    from ilcrun.cli.signals import exit_code
    from ilcrun.errors import IlcrunError
    from ilcrun.loop.hold import signals_held
    from ilcrun.results import durable as journal

    tmp = out.parent / f".{out.name}.{os.getpid()}.tmp"
    placed = False
    try:
        tmp.write_text(text)
        with signals_held():  # an interrupt during the placement is delivered after it: the line then says so
            placed = journal.place(tmp, out, force=force, protect=[Path(p) for p in protect])
    except KeyboardInterrupt as stop:
        if placed:
            from rich.text import Text

            err_console.print(Text(f"interrupted after the {what} was written: {out}"), soft_wrap=True)
            raise typer.Exit(exit_code(stop)) from None
        tmp.unlink(missing_ok=True)
        from rich.text import Text

        err_console.print(Text(f"interrupted while writing: no {what} was written"), soft_wrap=True)
        raise typer.Exit(exit_code(stop)) from None
    except IlcrunError as exc:
        tmp.unlink(missing_ok=True)
        fail(exc, 2)
    except OSError as exc:
        tmp.unlink(missing_ok=True)
        fail(IlcrunError(f"{out}: cannot write ({exc.strerror or exc})"), 2)
    if not placed:
        fail(IlcrunError(journal.refused_message(out, tmp, what)), 2)


def task_progress(quiet: bool) -> Any:
    """The progress display of a command that counts rollouts of unknown total: description, bar, count, elapsed
    time; a live bar on a terminal, plain periodic lines otherwise (:func:`ilcrun.cli.progress.make_progress`); it
    disappears when done."""
    from rich.progress import BarColumn, MofNCompleteColumn, TextColumn, TimeElapsedColumn

    from ilcrun.cli.progress import make_progress

    return make_progress(TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn(),
                         console=console, disable=quiet, transient=True)


def say(text: str) -> None:
    """One plain line on stdout (no markup, no wrapping)."""
    console.print(text, markup=False, soft_wrap=True)


def warn(text: str) -> None:
    """One plain line on stderr (no markup, no wrapping)."""
    err_console.print(text, markup=False, soft_wrap=True)


def esc(text: object) -> str:
    """``text`` with rich markup escaped (for names printed inside markup)."""
    from rich.markup import escape

    return escape(str(text))


def finite_or_null(x: Any) -> Any:
    """JSON for scripts: non-finite numbers (a diverged trial's spectral radius, a deadbeat mode's -inf) become null."""
    if isinstance(x, dict):
        return {k: finite_or_null(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [finite_or_null(v) for v in x]
    np = sys.modules.get("numpy")  # a numpy value exists only once numpy is imported: not imported here for it
    if isinstance(x, float) or (np is not None and isinstance(x, np.floating)):
        return float(x) if math.isfinite(x) else None
    if np is not None and isinstance(x, (np.integer, np.bool_)):
        return x.item()
    return x
