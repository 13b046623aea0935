"""The package's layout: no import cycle, every module importable on its own, the README's layout section in step
with the tree."""

from __future__ import annotations

import ast
import re
import subprocess
import sys
from pathlib import Path

import ilcrun

PKG = Path(ilcrun.__file__).resolve().parent
README = PKG.parent / "README.md"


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


def _import_time_edges(module: str) -> set[str]:
    """Modules of the package that ``module`` imports when it is imported (top level, outside TYPE_CHECKING)."""
    path = PKG.parent / Path(*module.split("."))
    is_pkg = path.is_dir()
    src = (path / "__init__.py" if is_pkg else path.with_suffix(".py")).read_text()
    tree = ast.parse(src)
    mods = set(_modules())
    edges: set[str] = set()

    def visit(stmts):
        for node in stmts:
            if isinstance(node, ast.If) and "TYPE_CHECKING" in ast.unparse(node.test):
                continue
            if isinstance(node, (ast.If, ast.Try)):
                visit(node.body)
                visit(getattr(node, "orelse", []))
                for h in getattr(node, "handlers", []):
                    visit(h.body)
                continue
            if isinstance(node, ast.Import):
                for a in node.names:
                    if a.name.startswith("ilcrun"):
                        edges.add(a.name)
            elif isinstance(node, ast.ImportFrom):
                target = _resolve(module, is_pkg, node.level, node.module) if node.level else node.module or ""
                if not target.startswith("ilcrun"):
                    continue
                for a in node.names:
                    sub = f"{target}.{a.name}"
                    edges.add(sub if sub in mods else target)

    visit(tree.body)
    # importing a.b.c first imports its parent packages
    return {e for e in edges if e in mods and e != module}


def test_the_import_graph_has_no_cycle():
    graph = {m: _import_time_edges(m) for m in _modules()}
    state: dict[str, int] = {}
    stack: list[str] = []

    def dfs(m: str) -> None:
        state[m] = 1
        stack.append(m)
        for n in sorted(graph.get(m, ())):
            if state.get(n) == 1:
                cycle = stack[stack.index(n):] + [n]
                raise AssertionError("import cycle: " + " -> ".join(cycle))
            if n not in state:
                dfs(n)
        stack.pop()
        state[m] = 2

    for m in graph:
        if m not in state:
            dfs(m)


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


def test_the_readme_layout_lists_every_module():
    text = README.read_text()
    section = text.split("\n## Layout", 1)[1].split("\n## ", 1)[0]
    listed = set(re.findall(r"`(ilcrun(?:\.[a-z_0-9]+)*)`", section))
    missing = [m for m in _modules() if m not in listed]
    assert not missing, f"README 'Layout' does not list {missing}"
    stale = [m for m in listed if m not in set(_modules())]
    assert not stale, f"README 'Layout' lists modules that do not exist: {stale}"
