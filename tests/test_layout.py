"""The package's layout: no import cycle, every module importable on its own, the docs' layout page
(docs/explanation/layout.md) in step with the tree."""

from __future__ import annotations

import ast
import re
import subprocess
import sys
from pathlib import Path

import pytest

import ilcrun

PKG = Path(ilcrun.__file__).resolve().parent
LAYOUT_PAGE = PKG.parent / "docs" / "explanation" / "layout.md"


def _modules() -> list[str]:
    out = []
    for p in sorted(PKG.rglob("*.py")):
        if p.relative_to(PKG).parts[0] in ("example_configs", "robots"):
            continue
        rel = p.relative_to(PKG.parent).with_suffix("")
        parts = list(rel.parts)
        if parts[-1] == "__init__":
            parts = parts[:-1]
        out.append(".".join(parts))
    return out


def _resolve(module: str, is_pkg: bool, level: int, name: str | None) -> str:
    base = module.split(".")
    if not is_pkg:
        base = base[:-1]
    if level > 1:
        base = base[: len(base) - (level - 1)]
    return ".".join(base + ([name] if name else []))


def _source(module: str) -> str:
    """The text of a module of the package (a package's ``__init__.py``)."""
    path = PKG.parent / Path(*module.split("."))
    return (path / "__init__.py" if path.is_dir() else path.with_suffix(".py")).read_text()


def _all_edges(module: str) -> set[str]:
    """Modules of the package that ``module`` imports anywhere: top level, inside functions and under
    ``TYPE_CHECKING`` alike (a type-only or deferred import still ties the two modules together)."""
    is_pkg = (PKG.parent / Path(*module.split("."))).is_dir()
    src = _source(module)
    mods = set(_modules())
    edges: set[str] = set()
    for node in ast.walk(ast.parse(src)):
        if isinstance(node, ast.Import):
            edges.update(a.name for a in node.names if a.name.startswith("ilcrun"))
        elif isinstance(node, ast.ImportFrom):
            target = _resolve(module, is_pkg, node.level, node.module) if node.level else node.module or ""
            if not target.startswith("ilcrun"):
                continue
            for a in node.names:
                sub = f"{target}.{a.name}"
                edges.add(sub if sub in mods else target)
    out = set()
    for e in edges:
        while e and e not in mods:  # ilcrun.x.name -> the module ilcrun.x
            e = e.rpartition(".")[0]
        if e and e != module:
            out.add(e)
    return out


def strongly_connected(graph: dict[str, set[str]]) -> list[list[str]]:
    """The strongly connected components of more than one module (Tarjan), each sorted: the import cycles."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on: set[str] = set()
    out: list[list[str]] = []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on.add(v)
        for w in sorted(graph.get(v, ())):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                out.append(sorted(comp))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return out


def test_the_cycle_finder_finds_a_cycle_through_a_deferred_import():
    graph = {"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}
    assert strongly_connected(graph) == [["a", "b", "c"]]
    assert strongly_connected({"a": {"b"}, "b": set()}) == []
    src_edges = _all_edges("ilcrun.experiment.trials")  # its imports inside functions and for types count too
    assert "ilcrun.loop.closed_loop" in src_edges


def test_no_import_closes_a_cycle_counting_every_import():
    graph = {m: _all_edges(m) for m in _modules()}
    cycles = strongly_connected(graph)
    assert not cycles, "import cycles (every import counted, function-level and TYPE_CHECKING included): " + "; ".join(
        " <-> ".join(c) for c in cycles)


# one child interpreter imports each module with every ilcrun module dropped from sys.modules first, so that each
# import starts from nothing of the package (what a fresh interpreter per module showed, without ~60 start-ups)
_IMPORT_EACH = """
import importlib, json, sys, traceback
bad = []
for m in json.loads(sys.argv[1]):
    for name in [k for k in sys.modules if k == "ilcrun" or k.startswith("ilcrun.")]:
        del sys.modules[name]
    try:
        importlib.import_module(m)
    except BaseException as exc:  # noqa: BLE001 (a SystemExit or KeyboardInterrupt at import is a failure too)
        bad.append([m, traceback.format_exception_only(type(exc), exc)[-1].strip()])
print(json.dumps(bad))
"""


@pytest.mark.process  # a fresh interpreter importing each module alone
def test_every_module_imports_on_its_own_in_a_fresh_interpreter():
    import json

    # ilcrun.__main__ runs the CLI when imported
    mods = [m for m in _modules() if m != "ilcrun.__main__"]
    assert len(mods) > 10 and "ilcrun.cli" in mods
    r = subprocess.run([sys.executable, "-c", _IMPORT_EACH, json.dumps(mods)], capture_output=True, text=True,
                       timeout=300)
    assert r.returncode == 0, r.stderr[-2000:]
    bad = json.loads(r.stdout.strip().splitlines()[-1])
    assert not bad, bad


def test_the_docs_layout_page_lists_every_module():
    section = LAYOUT_PAGE.read_text()
    listed = set(re.findall(r"`(ilcrun(?:\.[a-z_0-9]+)*)`", section))
    missing = [m for m in _modules() if m not in listed]
    assert not missing, f"docs/explanation/layout.md does not list {missing}"
    stale = [m for m in listed if m not in set(_modules())]
    assert not stale, f"docs/explanation/layout.md lists modules that do not exist: {stale}"


def test_no_module_imports_another_modules_private_names():
    bad = []
    for m in _modules():
        src = _source(m)
        for node in ast.walk(ast.parse(src)):
            if isinstance(node, ast.ImportFrom) and (node.module or "").startswith("ilcrun") and node.module != m:
                bad += [f"{m} imports {node.module}.{a.name}" for a in node.names
                        if a.name.startswith("_") and not a.name.startswith("__")]
    assert not bad, bad


def test_a_module_over_500_lines_says_why_in_its_docstring():
    long = []
    for m in _modules():
        src = _source(m)
        if src.count("\n") > 500 and "Size:" not in (ast.get_docstring(ast.parse(src)) or ""):
            long.append(f"{m} ({src.count(chr(10))} lines)")
    assert not long, f"over 500 lines without a 'Size:' reason in the module docstring: {long}"
