"""The ``ilcrun`` Typer app: its global options, and the process entry point that turns usage errors into one line."""

from __future__ import annotations

import sys
from typing import NoReturn

import typer

from ilcrun import __version__
from ilcrun.cli import signals
from ilcrun.cli.common import err_console, error_line, state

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


_started: list[bool] = []  # the app's callback ran: a command's own work may have begun


@app.callback()
def main(
    version: bool = typer.Option(False, "--version", callback=_version, is_eager=True,
                                 help="Print the version and exit."),
    debug: bool = typer.Option(False, "--debug", help="Show full tracebacks instead of one-line errors."),
) -> None:
    """ilcrun: run, sweep and report ILC experiments."""
    state["debug"] = debug
    _started.append(True)


def main_process(argv: list[str] | None = None) -> None:
    """The console script and ``python -m ilcrun``: a command-line usage error (unknown option, bad option value,
    missing argument) is one line ``error: ilcrun run: ...`` with exit code 2, like every other bad input.

    SIGTERM is Ctrl-C for the whole command (:mod:`ilcrun.cli.signals`, installed before the command line is read):
    same message, same pieces kept, exit 143 (130 for Ctrl-C). An interrupt that no command reported (it came while
    typer read the command line, or in a part of a command outside its own interrupted path; typer turns it into a
    silent exit 130) is one line here, with the status of the first signal. Once the command has ended, further
    SIGINT/SIGTERM are ignored until the process exits (the interpreter's own clean-up, closing files, must not be
    cut short). This function ends the process (it always raises SystemExit)."""
    code: object = None
    if "--debug" not in (sys.argv[1:] if argv is None else argv):
        import warnings

        # numpy's overflow and invalid-value warnings from extreme inputs: the command says what they lead to (a
        # verdict, a one-line error) and the warning's file:line and code line are noise to a user (--debug shows them)
        warnings.filterwarnings("ignore", category=RuntimeWarning)
    try:
        try:
            signals.install()
            # the process prints its help with click's plain formatter: typer's rich one costs the import of rich
            # (about 0.1 s of every --help; the commands import rich only for their tables and progress bars). The
            # app object keeps typer's default for the docs (sphinxcontrib-typer renders the help through rich).
            app.rich_markup_mode = None
            code = app(args=argv, prog_name="ilcrun", standalone_mode=False)
            sys.stdout.flush()   # what click's echo left in the buffer: a closed pipe shows here, not at exit
        finally:
            signals.hold()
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
        if "NoArgsIsHelpError" in names:  # `ilcrun` alone: the help (click's plain formatter leaves it in the error)
            text = message()
            if text.strip():
                sys.stdout.write(text.rstrip("\n") + "\n")
                sys.stdout.flush()
            sys.exit(2)   # no command given: click's usage-error status, with the help on stdout
        if "UsageError" in names and not message().strip():
            sys.exit(2)  # the help was printed
        if "UsageError" in names and not state["debug"]:
            ctx = getattr(exc, "ctx", None)
            where = getattr(ctx, "command_path", None) or "ilcrun"
            msg = " ".join(message().split())
            error_line(f"{where}: {msg} (see {where} --help)")
            sys.exit(2)
        if "Abort" in names:  # click's answer to an interrupt no command caught (typer's prompts)
            _interrupted(exc)
        raise
    except KeyboardInterrupt as stop:  # outside typer's own catching: while it builds the command or installing
        if code is None:
            _interrupted(stop)
        # else: the command had returned (its work done) before the signal, which the handler took just before
        # hold(): the command's status stands
    if code == signals.SIGINT_EXIT and not signals.reported():  # typer's silent exit 130 for an interrupt
        _interrupted(None)
    _exit(code if isinstance(code, int) else 0)


def _interrupted(exc: BaseException | None) -> NoReturn:
    """The one line and exit status of an interrupt no command reported."""
    what = "before it finished" if _started else "before its work began; nothing was written"
    from rich.text import Text

    err_console.print(Text(f"interrupted: the command stopped {what}"), soft_wrap=True)
    _exit(signals.exit_code(exc))


def _exit(code: int) -> NoReturn:
    if signals.received():
        signals.forget_escaped_interrupt()  # else CPython may end the process by SIGINT, not with ``code``
    sys.exit(code)


def _quiet_stdout() -> None:
    """Point stdout at /dev/null, so that the interpreter's final flush of the closed pipe raises nothing."""
    import os

    try:
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
    except (OSError, ValueError):
        pass


def entrypoint() -> None:  # pragma: no cover - console script
    main_process()
