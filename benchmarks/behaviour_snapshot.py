"""Record what ilcrun does from the outside, and compare two such records.

A redesign that only moves code must not change what a user sees. This script records, for the checkout it is run
from:

* the result file of every shipped config (``configs/*.yaml``, ``configs/compare/*.yaml``) and of the shipped sweep,
  written by ``python -m ilcrun run`` / ``sweep`` in a fresh process;
* the console text and exit code of those runs, of ``certify`` and ``info`` on every config;
* ``ilcrun --help`` and every command's ``--help``;
* the one-line errors of a set of hostile inputs (bad ``--set`` values, missing files, wrong kinds of file).

Usage::

    python benchmarks/behaviour_snapshot.py record OUT_DIR [--root CHECKOUT] [--quick]
    python benchmarks/behaviour_snapshot.py compare BEFORE_DIR AFTER_DIR

``compare`` reads the two records with h5py alone (no ilcrun import, so it does not depend on the layout it checks):
every dataset must hold the same values (bitwise; NaN equals NaN) and the same attributes, except the volatile ones
(creation time, host, process, versions, absolute paths of the checkout; object references, as in the dimension
scales' attributes, are compared by the path they point to), and every text must be the same after the
checkout's path and wall-clock figures are masked. It exits 0 when nothing differs and 1 with one line per
difference otherwise. Both records must come from the same machine and library build (bitwise identity holds only
there).
"""

from __future__ import annotations

import argparse
import json
import os
import re
import subprocess
import sys
from pathlib import Path

import h5py
import numpy as np

COMMANDS = ["run", "certify", "report", "sweep", "rerun", "continue", "tune", "learn", "info", "examples"]
# hostile inputs on the paper's config: (name, extra arguments of `ilcrun run`)
BAD = [
    ("epsilon", ["--set", "controller.epsilon=1.5"]),
    ("unknown-key", ["--set", "controller.epsilonn=0.5"]),
    ("dt-divides", ["--set", "dt=0.0003"]),
    ("stiffness", ["--set", "robot.stiffness=[-1,0.5]"]),
    ("urdf-missing", ["--set", "robot.urdf=nope.urdf"]),
    ("upsilon-count", ["--set", "controller.feedback.upsilon=[1,2]"]),
    ("tf-horizon", ["--set", "reference.tf=50"]),
    ("iterations", ["--set", "iterations=many"]),
]
VOLATILE_ATTRS = {"created_utc", "ilcrun_version", "hostname", "pid", "python_version", "host", "started_utc",
                  "finished_utc", "wall_time_s", "elapsed_s", "versions", "wall_s"}
_TIME = re.compile(r"\d+(\.\d+)?\s?(s|ms|min)\b")


def _cli(root: Path, args: list[str], cwd: Path, timeout: float = 900) -> dict:
    env = dict(os.environ, PYTHONPATH=str(root), COLUMNS="100", NO_COLOR="1", TERM="dumb")
    p = subprocess.run([sys.executable, "-m", "ilcrun", *args], cwd=cwd, env=env, capture_output=True, text=True,
                       timeout=timeout)
    return {"args": args, "rc": p.returncode, "stdout": p.stdout, "stderr": p.stderr}


def configs(root: Path) -> list[Path]:
    return sorted((root / "configs").glob("*.yaml")) + sorted((root / "configs" / "compare").glob("*.yaml"))


def record(out: Path, root: Path, quick: bool) -> None:
    out.mkdir(parents=True, exist_ok=True)
    (out / "runs").mkdir(exist_ok=True)
    texts: dict[str, dict] = {}
    texts["--help"] = _cli(root, ["--help"], root)
    for c in COMMANDS:
        texts[f"{c} --help"] = _cli(root, [c, "--help"], root)
    two = str(root / "configs" / "two_link.yaml")
    for name, extra in BAD:
        texts[f"bad {name}"] = _cli(root, ["run", two, "-q", "-o", str(out / "never.h5"), *extra], root)
    texts["bad missing-config"] = _cli(root, ["run", "nope.yaml"], root)
    texts["bad report-not-h5"] = _cli(root, ["report", two, "-o", str(out / "rep")], root)
    extra = ["--set", "iterations=2"] if quick else []
    for cfg in configs(root):
        rel = cfg.relative_to(root / "configs").with_suffix("").as_posix().replace("/", "__")
        print(f"run {rel}", flush=True)
        texts[f"run {rel}"] = _cli(root, ["run", str(cfg), "-o", str(out / "runs" / f"{rel}.h5"), "--force", *extra],
                                   root)
        texts[f"certify {rel}"] = _cli(root, ["certify", str(cfg), *extra], root)
        texts[f"info {rel}"] = _cli(root, ["info", str(cfg)], root)
    if not quick:
        sweep = root / "configs" / "sweeps" / "two_link_gains.yaml"
        print("sweep", flush=True)
        texts["sweep two_link_gains"] = _cli(root, ["sweep", str(sweep), "-o", str(out / "runs" / "sweep.h5"),
                                                    "--force", "-q"], root)
    (out / "texts.json").write_text(json.dumps({"root": str(root), "texts": texts}, indent=1))


def _mask(s: str, root: str, out: str) -> str:
    """The text with the checkout's and the record's paths and every wall-clock figure masked; the periodic
    ``progress:`` lines (one every few seconds when not on a terminal, so their number depends on the machine's
    speed) are left out, and runs of blanks count as one (a centred title moves with the width of its time)."""
    s = s.replace(root, "<ROOT>").replace(out, "<OUT>")
    s = "\n".join(line for line in s.split("\n") if not line.lstrip().startswith("progress:"))
    return re.sub(r"[ \t]+", " ", _TIME.sub("<T>", s))


def _attrs(obj, prefix: str, diffs: list[str], a, b, roots) -> None:
    keys = (set(a.attrs) | set(b.attrs)) - VOLATILE_ATTRS
    for k in sorted(keys):
        if k not in a.attrs or k not in b.attrs:
            diffs.append(f"{prefix}@{k}: only in one file")
            continue
        va, vb = a.attrs[k], b.attrs[k]
        if isinstance(va, (bytes, str)) or isinstance(vb, (bytes, str)):
            sa = va.decode() if isinstance(va, bytes) else str(va)
            sb = vb.decode() if isinstance(vb, bytes) else str(vb)
            if _mask(sa, *roots[0]) != _mask(sb, *roots[1]):
                diffs.append(f"{prefix}@{k}: {sa[:60]!r} != {sb[:60]!r}")
        elif _has_refs(va) or _has_refs(vb):  # dimension scales (DIMENSION_LIST, REFERENCE_LIST): compare targets
            pa, pb = _plain(va, a.file), _plain(vb, b.file)
            if repr(pa) != repr(pb):
                diffs.append(f"{prefix}@{k}: references {pa!r} != {pb!r}")
        elif not np.array_equal(np.asarray(va), np.asarray(vb), equal_nan=np.asarray(va).dtype.kind == "f"):
            diffs.append(f"{prefix}@{k}: {va!r} != {vb!r}")


def _has_refs(v) -> bool:
    """Whether an attribute value holds HDF5 object references (object or compound arrays)."""
    arr = np.asarray(v)
    return arr.dtype.kind == "O" or arr.dtype.names is not None or isinstance(v, h5py.Reference)


def _plain(v, f):
    """An attribute value with every object reference replaced by the path of the object it points to (references
    are file addresses, which differ between two files with the same content)."""
    if isinstance(v, h5py.Reference):
        return f[v].name if v else None
    if isinstance(v, np.void) and v.dtype.names:
        return tuple(_plain(v[n], f) for n in v.dtype.names)
    if isinstance(v, np.ndarray) and (v.dtype.kind == "O" or v.dtype.names):
        return [_plain(x, f) for x in v]
    if isinstance(v, np.ndarray):
        return v.tolist()
    return v


def compare_h5(fa: Path, fb: Path, roots) -> list[str]:
    diffs: list[str] = []
    with h5py.File(fa, "r") as a, h5py.File(fb, "r") as b:
        names_a: list[str] = []
        names_b: list[str] = []
        a.visit(names_a.append)
        b.visit(names_b.append)
        if sorted(names_a) != sorted(names_b):
            diffs.append(f"{fa.name}: members differ: {sorted(set(names_a) ^ set(names_b))[:8]}")
        _attrs(None, f"{fa.name}:/", diffs, a, b, roots)
        for n in sorted(set(names_a) & set(names_b)):
            oa, ob = a[n], b[n]
            _attrs(None, f"{fa.name}:/{n}", diffs, oa, ob, roots)
            if isinstance(oa, h5py.Dataset) and isinstance(ob, h5py.Dataset):
                va, vb = oa[()], ob[()]
                if isinstance(va, bytes) or isinstance(vb, bytes) or (hasattr(va, "dtype") and va.dtype.kind in "OSU"):
                    sa = va.decode() if isinstance(va, bytes) else str(va)
                    sb = vb.decode() if isinstance(vb, bytes) else str(vb)
                    if _mask(sa, *roots[0]) != _mask(sb, *roots[1]):
                        diffs.append(f"{fa.name}:/{n}: text differs")
                else:
                    va, vb = np.asarray(va), np.asarray(vb)
                    if va.shape != vb.shape or va.dtype != vb.dtype:
                        diffs.append(f"{fa.name}:/{n}: shape/dtype {va.shape}{va.dtype} != {vb.shape}{vb.dtype}")
                    elif va.dtype.names is None and not np.array_equal(va, vb, equal_nan=va.dtype.kind in "fc"):
                        diffs.append(f"{fa.name}:/{n}: values differ (max |d| "
                                     f"{np.nanmax(np.abs(va.astype(float) - vb.astype(float))):.3g})")
                    elif va.dtype.names is not None:  # a table: field by field (text fields are pointers in memory)
                        for fld in va.dtype.names:
                            if fld in VOLATILE_ATTRS:  # the table's wall-clock column
                                continue
                            xa, xb = va[fld], vb[fld]
                            same = (_plain(xa, a) == _plain(xb, b)) if xa.dtype.kind == "O" else np.array_equal(
                                xa, xb, equal_nan=xa.dtype.kind in "fc")
                            if not same:
                                diffs.append(f"{fa.name}:/{n}: table column {fld!r} differs")
    return diffs


def compare(a: Path, b: Path) -> int:
    ta, tb = json.loads((a / "texts.json").read_text()), json.loads((b / "texts.json").read_text())
    roots = ((ta["root"], str(a)), (tb["root"], str(b)))
    diffs: list[str] = []
    for k in sorted(set(ta["texts"]) | set(tb["texts"])):
        if k not in ta["texts"] or k not in tb["texts"]:
            diffs.append(f"text {k!r}: only in one record")
            continue
        xa, xb = ta["texts"][k], tb["texts"][k]
        if xa["rc"] != xb["rc"]:
            diffs.append(f"text {k!r}: exit {xa['rc']} != {xb['rc']}")
        for stream in ("stdout", "stderr"):
            if _mask(xa[stream], *roots[0]) != _mask(xb[stream], *roots[1]):
                diffs.append(f"text {k!r}: {stream} differs")
    fa = sorted(p.name for p in (a / "runs").glob("*.h5"))
    fb = sorted(p.name for p in (b / "runs").glob("*.h5"))
    if fa != fb:
        diffs.append(f"result files differ: {sorted(set(fa) ^ set(fb))}")
    for n in sorted(set(fa) & set(fb)):
        diffs += compare_h5(a / "runs" / n, b / "runs" / n, roots)
    for d in diffs:
        print(d)
    print(f"{len(ta['texts'])} texts, {len(set(fa) & set(fb))} result files compared: "
          f"{'no difference' if not diffs else f'{len(diffs)} differences'}")
    return 1 if diffs else 0


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    sub = ap.add_subparsers(dest="cmd", required=True)
    r = sub.add_parser("record")
    r.add_argument("out", type=Path)
    r.add_argument("--root", type=Path, default=Path(__file__).resolve().parents[1])
    r.add_argument("--quick", action="store_true", help="2 iterations per config and no sweep")
    c = sub.add_parser("compare")
    c.add_argument("a", type=Path)
    c.add_argument("b", type=Path)
    ns = ap.parse_args()
    if ns.cmd == "record":
        record(ns.out.resolve(), ns.root.resolve(), ns.quick)
        return 0
    return compare(ns.a.resolve(), ns.b.resolve())


if __name__ == "__main__":
    sys.exit(main())
