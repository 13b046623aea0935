"""What every command shares: the consoles, the debug switch and the one way an error ends a command.

Each command module imports this at its top; none imports another command module or :mod:`ilcrun.cli`.
"""

from __future__ import annotations

import os
import sys
from typing import Any, NoReturn

import numpy as np
import typer
from rich.console import Console
from rich.markup import escape
from rich.text import Text

console = Console(stderr=False, highlight=False)
err_console = Console(stderr=True, highlight=False)
state = {"debug": False}  # set by the app's --debug option


def fail(exc: BaseException, code: int) -> NoReturn:
    """End the command with ``error: <one line>`` on stderr and exit ``code`` (with ``--debug``: raise ``exc``).

    The message is printed without markup (messages quote user values such as ``[pi/4]`` that rich would read as
    tags) and on one line. An error marked ``hard`` (a write failed for want of space) ends the process at once."""
    if state["debug"]:
        raise exc
    err_console.print(Text.assemble(("error:", "bold red"), " ", " ".join(str(exc).split())), soft_wrap=True)
    if getattr(exc, "hard", False):
        hard_exit(code)
    raise typer.Exit(code)


def hard_exit(code: int) -> NoReturn:
    """End the process now, without the interpreter's clean-up: after a write failed for want of space, closing the
    HDF5 file (which the library does at exit) would write again and can crash; what was flushed stays on disk."""
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(code)


def say(text: str) -> None:
    """One plain line on stdout (no markup, no wrapping)."""
    console.print(text, markup=False, soft_wrap=True)


def warn(text: str) -> None:
    """One plain line on stderr (no markup, no wrapping)."""
    err_console.print(text, markup=False, soft_wrap=True)


def esc(text: object) -> str:
    """``text`` with rich markup escaped (for names printed inside markup)."""
    return escape(str(text))


def finite_or_null(x: Any) -> Any:
    """JSON for scripts: non-finite numbers (a diverged trial's spectral radius, a deadbeat mode's -inf) become null."""
    if isinstance(x, dict):
        return {k: finite_or_null(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [finite_or_null(v) for v in x]
    if isinstance(x, (float, np.floating)):
        return float(x) if np.isfinite(x) else None
    if isinstance(x, (np.integer, np.bool_)):
        return x.item()
    return x
