"""Command-line interface: a thin layer over the library.

:mod:`.app` holds the Typer app and the entry point, :mod:`.common` what every command shares (consoles, the debug
switch, :func:`~.common.fail`); each other module holds one command (or a pair working on one experiment) and adds it
to the app with ``register(app)``. This file only registers them, in the order ``ilcrun --help`` lists them.
"""

from __future__ import annotations

import os

# One OpenBLAS thread for the command's own process unless the user set it (before numpy loads its BLAS). The
# analysis works on vectors of N m ~ 1e4 entries (GMRES's and ARPACK's dot products and updates, the power iterations'
# QR): OpenBLAS splits level-1 operations of that size over threads, whose start and spin-wait cost several times the
# operation itself (benchmarks/bench_fixed_costs.py measures the commands). Sweep workers get one thread each too.
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

from ilcrun.cli import codegen, examples, export, info, learn, report, rerun, run, sweep, tune
from ilcrun.cli import continue_cmd as extend
from ilcrun.cli.app import app, entrypoint, main_process

for _module in (run, report, sweep, rerun, extend, tune, learn, export, codegen, info, examples):
    _module.register(app)


def _flowed(doc: str) -> str:
    """A docstring as help text: the lines of each paragraph joined (rich prints a docstring's line breaks as they
    are, so a help text wrapped at 80 columns showed a 120-column source line's breaks in the middle of its lines)."""
    import inspect

    paragraphs = inspect.cleandoc(doc).split("\n\n")
    return "\n\n".join(" ".join(line.strip() for line in par.splitlines()) for par in paragraphs)


for _info in app.registered_commands:
    if _info.help is None and _info.callback is not None and _info.callback.__doc__:
        _info.help = _flowed(_info.callback.__doc__)

__all__ = ["app", "entrypoint", "main_process"]
