"""Command-line interface: a thin layer over the library.

:mod:`.app` holds the Typer app and the entry point, :mod:`.common` what every command shares (consoles, the debug
switch, :func:`~.common.fail`); each other module holds one command (or a pair working on one experiment) and adds it
to the app with ``register(app)``. This file only registers them, in the order ``ilcrun --help`` lists them.
"""

from __future__ import annotations

from ilcrun.cli import codegen, examples, export, info, learn, report, rerun, run, sweep, tune
from ilcrun.cli import continue_cmd as extend
from ilcrun.cli.app import app, entrypoint, main_process

for _module in (run, report, sweep, rerun, extend, tune, learn, export, codegen, info, examples):
    _module.register(app)

__all__ = ["app", "entrypoint", "main_process"]
