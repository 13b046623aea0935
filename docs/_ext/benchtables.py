"""Sphinx extension: the ``benchmark-tables`` directive renders a results file of ``benchmarks/results/`` as tables.

    ```{benchmark-tables} bench_run.json
    ```

Every number on the benchmarks page comes from these files when the docs are built (no number typed by hand; a
rerun of a benchmark script updates the page). The JSON is walked once: scalars (and short lists of scalars) become
one ``quantity | value`` table with dotted names; every list of objects, and every object of similar objects, becomes
a table of its own (one row per object or name, nested objects as dotted columns, long lists summarised by their
length, first and last value). The rendering is plain Markdown parsed by MyST: no network, no other extension.
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[2]
RESULTS = ROOT / "benchmarks" / "results"
MAX_ROWS = 60
MAX_COLS = 16
MAX_TEXT = 100


def fmt(v: Any) -> str:
    """One cell: numbers to 4 significant digits, lists summarised, text shortened, '|' escaped."""
    if v is None:
        return "-"
    if isinstance(v, bool):
        return "yes" if v else "no"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        return f"{v:.4g}" if math.isfinite(v) else str(v)
    if isinstance(v, list):
        if not v:
            return "[]"
        if all(not isinstance(x, (dict, list)) for x in v):
            if len(v) <= 6:
                return ", ".join(fmt(x) for x in v)
            return f"{len(v)} values: {fmt(v[0])}, {fmt(v[1])}, ..., {fmt(v[-1])}"
        return f"{len(v)} items"
    if isinstance(v, dict):
        return ", ".join(f"{k} {fmt(x)}" for k, x in v.items()) if len(v) <= 4 else f"{len(v)} fields"
    s = " ".join(str(v).split())
    if len(s) > MAX_TEXT:
        s = s[:MAX_TEXT - 3] + "..."
    return s.replace("|", "\\|")


def _flat(obj: dict, prefix: str = "", depth: int = 0) -> dict[str, Any]:
    """An object's fields with nested objects (up to two levels) as dotted names."""
    out: dict[str, Any] = {}
    for k, v in obj.items():
        key = f"{prefix}{k}"
        if isinstance(v, dict) and depth < 2 and v and all(not isinstance(x, (dict, list)) or
                                                             (isinstance(x, list) and not any(isinstance(y, dict)
                                                                                              for y in x))
                                                             for x in v.values()):
            out.update(_flat(v, key + ".", depth + 1))
        else:
            out[key] = v
    return out


def _row_table(name: str, rows: list[dict]) -> list[str]:
    flat = [_flat(r) for r in rows]
    cols: list[str] = []
    for r in flat:
        cols += [c for c in r if c not in cols]
    more_cols = len(cols) - MAX_COLS
    cols = cols[:MAX_COLS]
    lines = [f"**{name}**" + (f" ({len(rows)} rows)" if len(rows) > 1 else ""), "",
             "| " + " | ".join(fmt(c) for c in cols) + " |", "|" + "---|" * len(cols)]
    for r in flat[:MAX_ROWS]:
        lines.append("| " + " | ".join(fmt(r.get(c)) for c in cols) + " |")
    notes = []
    if len(flat) > MAX_ROWS:
        notes.append(f"the first {MAX_ROWS} of {len(flat)} rows")
    if more_cols > 0:
        notes.append(f"the first {MAX_COLS} of {MAX_COLS + more_cols} columns")
    if notes:
        lines += ["", f"Shown: {' and '.join(notes)}; all of them are in the file."]
    return lines + [""]


def _records(obj: dict) -> bool:
    """An object of two or more objects that are flat once nested objects are dotted: a table keyed by name."""
    return len(obj) >= 2 and all(isinstance(v, dict) and v and not any(isinstance(x, dict) for x in _flat(v).values())
                                 for v in obj.values())


def _walk(obj: Any, path: str, scalars: list[tuple[str, Any]], tables: list[tuple[str, list[dict]]]) -> None:
    if isinstance(obj, dict) and path and _records(obj):
        tables.append((path, [{"name": k, **v} for k, v in obj.items()]))
    elif isinstance(obj, dict):
        for k, v in obj.items():
            _walk(v, f"{path}.{k}" if path else str(k), scalars, tables)
    elif isinstance(obj, list) and obj and all(isinstance(x, dict) for x in obj):
        tables.append((path or "rows", obj))
    elif isinstance(obj, list) and any(isinstance(x, (dict, list)) for x in obj):
        for i, x in enumerate(obj):
            _walk(x, f"{path}[{i}]", scalars, tables)
    else:
        scalars.append((path, obj))


def render(path: Path) -> str:
    """The Markdown of one results file: its scalars as one table, then one table per list of objects."""
    data = json.loads(path.read_text())
    scalars: list[tuple[str, Any]] = []
    tables: list[tuple[str, list[dict]]] = []
    _walk(data, "", scalars, tables)
    lines = [f"From `benchmarks/results/{path.name}`.", ""]
    if scalars:
        lines += ["| quantity | value |", "|---|---|"] + [f"| {fmt(k)} | {fmt(v)} |" for k, v in scalars] + [""]
    for name, rows in tables:
        lines += _row_table(name, rows)
    return "\n".join(lines)


def setup(app):  # noqa: ANN001, ANN201
    from docutils import nodes
    from docutils.statemachine import StringList
    from sphinx.util.docutils import SphinxDirective

    class BenchmarkTables(SphinxDirective):
        required_arguments = 1
        has_content = False

        def run(self):  # noqa: ANN202
            path = RESULTS / self.arguments[0]
            if not path.is_file():
                raise self.error(f"benchmark-tables: {path} does not exist")
            self.env.note_dependency(str(path))
            box = nodes.container(classes=["benchmark-tables"])
            self.state.nested_parse(StringList(render(path).splitlines(), source=str(path)), self.content_offset, box)
            return [box]

    app.add_directive("benchmark-tables", BenchmarkTables)
    return {"parallel_read_safe": True}
