"""The ``ilcrun`` Typer app: its global options, and the process entry point that turns usage errors into one line."""

from __future__ import annotations

import signal
import sys

import typer
from rich.text import Text

from ilcrun import __version__
from ilcrun.cli import signals
from ilcrun.cli.common import err_console, state

app = typer.Typer(
    add_completion=False,
    no_args_is_help=True,
    help="Iterative learning control experiments for underactuated compliant arms (Pinocchio dynamics, HDF5 results).",
    pretty_exceptions_enable=False,
)


def _version(value: bool) -> None:
    if value:
        typer.echo(f"ilcrun {__version__}")
        raise typer.Exit()


@app.callback()
def main(
    version: bool = typer.Option(False, "--version", callback=_version, is_eager=True,
                                 help="Print the version and exit."),
    debug: bool = typer.Option(False, "--debug", help="Show full tracebacks instead of one-line errors."),
) -> None:
    """ilcrun: run, sweep and report ILC experiments."""
    state["debug"] = debug


def main_process(argv: list[str] | None = None) -> None:
    """The console script and ``python -m ilcrun``: a command-line usage error (unknown option, bad option value,
    missing argument) is one line ``error: ilcrun run: ...`` with exit code 2, like every other bad input.

    SIGTERM is Ctrl-C for the whole command (:mod:`ilcrun.cli.signals`): same message, same pieces kept, exit 143
    (130 for Ctrl-C). Once an interrupt has ended the command, further SIGINT/SIGTERM are ignored until the process
    exits (the interpreter's own clean-up, closing files, must not be cut short)."""
    try:
        with signals.handled():
            code = app(args=argv, prog_name="ilcrun", standalone_mode=False)
            sys.stdout.flush()   # what click's echo left in the buffer: a closed pipe shows here, not at exit
    except BrokenPipeError:  # `ilcrun info CONFIG | head`: the reader has gone; end quietly as Unix tools do
        _quiet_stdout()
        sys.exit(0)
    except SystemExit as done:  # typer's and rich's answer to a closed stdout is exit 1: 0, as Unix tools do
        if done.code == 1 and isinstance(done.__context__, BrokenPipeError):
            _quiet_stdout()
            sys.exit(0)
        raise
    except Exception as exc:  # click's (typer's) UsageError family, matched by name: typer ships its own copy
        names = {c.__name__ for c in type(exc).__mro__}
        message = getattr(exc, "format_message", lambda: "")
        if "NoArgsIsHelpError" in names or ("UsageError" in names and not message().strip()):
            sys.exit(2)  # the help was printed
        if "UsageError" in names and not state["debug"]:
            ctx = getattr(exc, "ctx", None)
            where = getattr(ctx, "command_path", None) or "ilcrun"
            msg = " ".join(message().split())
            err_console.print(Text.assemble(("error:", "bold red"), f" {where}: {msg} (see {where} --help)"),
                              soft_wrap=True)
            sys.exit(2)
        if "Abort" in names:  # click's answer to an interrupt no command caught (e.g. while typer parses)
            _hold_signals()
            err_console.print(Text("interrupted: the command stopped before it finished"), soft_wrap=True)
            sys.exit(signals.exit_code(exc))
        raise
    except KeyboardInterrupt as stop:  # an interrupt outside every command's own handling (e.g. while typer parses)
        _hold_signals()
        err_console.print(Text("interrupted: the command stopped before its work began; nothing was written"),
                          soft_wrap=True)
        sys.exit(signals.exit_code(stop))
    if signals.received():
        _hold_signals()
    sys.exit(code if isinstance(code, int) else 0)


def _quiet_stdout() -> None:
    """Point stdout at /dev/null, so that the interpreter's final flush of the closed pipe raises nothing."""
    import os

    try:
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
    except (OSError, ValueError):
        pass


def _hold_signals() -> None:
    """The command was interrupted and is ending: ignore further SIGINT/SIGTERM while the process exits."""
    for s in (signal.SIGINT, signal.SIGTERM):
        if signal.getsignal(s) != signal.SIG_IGN:
            signal.signal(s, signal.SIG_IGN)


def entrypoint() -> None:  # pragma: no cover - console script
    main_process()
