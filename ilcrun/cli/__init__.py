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
    """A docstring as help text: the lines of each paragraph joined, so that the formatter wraps each paragraph at
    the terminal's width (a help text kept with its 120-column source line breaks showed them mid-line)."""
    import inspect

    paragraphs = inspect.cleandoc(doc).split("\n\n")
    return "\n\n".join(" ".join(line.strip() for line in par.splitlines()) for par in paragraphs)


#: the one-line summaries `ilcrun --help` lists (the help is printed by click's formatter, which cuts a command's
#: first sentence at the terminal's width; typer's rich formatter costs the import of rich, ~0.1 s of every --help)
SUMMARIES = {
    "run": "Run the ILC trials of one experiment; every trial and the analysis to HDF5.",
    "certify": "Will learning converge, and to what error? (before a run, or about a run's last trial)",
    "report": "The figures of a result file (run or sweep) and an index.md that embeds them.",
    "sweep": "A grid or zip of experiment variants, locally or on a Dask cluster, to one HDF5 file.",
    "rerun": "Run a result file's stored experiment again and compare (bit for bit, or to a tolerance).",
    "continue": "Add N learning trials to a finished run.",
    "tune": "Tune the controller of an experiment (the problem kept) to a law that learns, certified.",
    "learn": "The next trial's feedforward from a measured trial (the real-arm loop).",
    "export": "One rollout of a run file as a measured-trial CSV.",
    "codegen": "C sources of the real-arm controller for one trial, with a Makefile and a replay program.",
    "info": "Describe an arm (joints, limits) or an experiment (output, D, final equilibrium, diagnosis).",
    "examples": "List (or copy) the example configs installed with ilcrun.",
}

for _info in app.registered_commands:
    if _info.help is None and _info.callback is not None and _info.callback.__doc__:
        _info.help = _flowed(_info.callback.__doc__)
    _name = _info.name or (_info.callback.__name__ if _info.callback is not None else None)
    if _name in SUMMARIES:
        _info.short_help = SUMMARIES[_name]

__all__ = ["app", "entrypoint", "main_process"]
