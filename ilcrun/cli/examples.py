"""``ilcrun examples``: list the shipped example configs, or copy them into a folder to start from."""

from __future__ import annotations

from pathlib import Path
from typing import Optional

import typer

from ilcrun.cli.common import console, fail, say
from ilcrun.errors import IlcrunError


def examples(
    copy: Optional[Path] = typer.Option(None, "--copy", help="Copy every example config (and the data files they "
                                        "use) into this folder, keeping subfolders; refuses to overwrite anything."),
) -> None:
    """List the example configs installed with ilcrun (name, first comment line, installed path), or copy them
    with --copy DIR; a copy runs from any folder: `ilcrun run DIR/two_link.yaml`."""
    from ilcrun.config.examples import copy_examples
    from ilcrun.config.examples import examples as shipped

    if copy is not None:
        try:
            written = copy_examples(copy)
        except IlcrunError as exc:
            fail(exc, 2)
        except OSError as exc:
            fail(IlcrunError(f"{copy}: cannot copy the examples ({exc.strerror or exc})"), 2)
        say(f"copied {len(written)} files into {copy}")
        return
    items = shipped()
    if not items:
        fail(IlcrunError("no example configs are installed with this ilcrun"), 1)
    from rich.table import Table
    from rich.text import Text

    t = Table(title=f"example configs ({len(items)})")
    t.add_column("config")
    t.add_column("what")
    for ex in items:
        t.add_row(Text(ex.name), Text(ex.summary))
    console.print(t)
    say(f"installed in {items[0].path.parent if '/' not in items[0].name else items[0].path.parents[1]}")


def register(app: typer.Typer) -> None:
    """Add ``examples`` to the ilcrun app."""
    app.command()(examples)
