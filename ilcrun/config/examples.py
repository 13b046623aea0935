"""The example configs shipped with ilcrun (installed with the package, also by a non-editable ``pip install .``).

They live in ``ilcrun/example_configs/`` (in a checkout, a link to the top-level ``configs/``). Their ``robot.urdf``
names a
shipped arm (``two_link.urdf``, ``three_link.urdf``, found by :func:`ilcrun.model.arm.resolve_urdf`) or an
example-robot-data file, so a copy runs from any folder.
"""

from __future__ import annotations

import os
import shutil
from dataclasses import dataclass
from pathlib import Path

from ilcrun.errors import IlcrunError

EXAMPLES_DIR = Path(__file__).resolve().parent.parent / "example_configs"


@dataclass(frozen=True)
class Example:
    name: str          # path under the examples folder, e.g. "compare/paper_law.yaml"
    path: Path         # the installed file
    summary: str       # its first comment line


def _summary(path: Path) -> str:
    for line in path.read_text(encoding="utf-8").splitlines():
        s = line.strip()
        if s.startswith("#"):
            return s.lstrip("#").strip()
        if s:
            break
    return ""


def examples() -> list[Example]:
    """Every shipped example config (YAML), sorted by name; data files next to them are not listed."""
    root = EXAMPLES_DIR
    if not root.is_dir():
        return []
    out = []
    for p in sorted(root.rglob("*.yaml")):
        out.append(Example(p.relative_to(root).as_posix(), p, _summary(p)))
    return out


def copy_examples(dest: Path) -> list[Path]:
    """Copy the examples folder (configs and the data files they name) into ``dest``, keeping subfolders.

    Nothing is overwritten: if any target exists, nothing is copied and the error names it."""
    dest = Path(dest)
    if dest.exists() and not dest.is_dir():
        raise IlcrunError(f"{dest}: not a folder")
    files = [p for p in sorted(EXAMPLES_DIR.rglob("*")) if p.is_file()]
    targets = [dest / p.relative_to(EXAMPLES_DIR) for p in files]
    clash = [t for t in targets if os.path.lexists(t)]
    if clash:
        raise IlcrunError(f"{clash[0]}: exists ({len(clash)} of the {len(targets)} example files exist in {dest}); "
                          "nothing was copied: choose an empty folder")
    for src, dst in zip(files, targets):
        dst.parent.mkdir(parents=True, exist_ok=True)
        shutil.copyfile(src, dst)
    return targets
