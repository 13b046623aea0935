"""Reproduce a run from its result file alone, and compare the two files array by array.

:func:`rerun` reads ``/config_resolved`` (the validated config with defaults and ``--set`` applied)
and the URDF text of ``/model/urdf``, writes that text to a temporary file and points
``robot.urdf`` at it, so the original URDF on disk is never needed. The experiment is then run
exactly as ``ilcrun run`` does (same writer, same analysis) into a new file, by default
``<stem>.rerun.h5`` beside the original, and :func:`compare_files` checks every dataset of the
original against the new file bit for bit (dtype, shape and bytes; NaN payloads included).

What the new file says about itself: ``/config`` is the original YAML text, ``/config_resolved``
is the re-validated config with ``robot.urdf`` set back to the original's value (the text used
is in ``/model/urdf`` either way), ``/model`` attr ``urdf_source`` is the original's, and the
root attribute ``rerun_of`` names the original file. Attributes are compared too, except
``created_utc``, ``rerun_of``, ``continued_from`` and ``environment``; different ``ilcrun_version`` /
``pinocchio_version`` / ``casadi_version`` are reported as differences (they explain array differences, if any).

Portable reproducibility (:func:`judge`): bitwise identity holds only on one CPU and library build. Every file
records where it was written (root attribute ``environment``, JSON: library versions, numpy's BLAS/LAPACK, CPU model,
OS, Python). A replay that is bit for bit is "identical"; one that is not, where the environments differ (or the
original's is unknown: older files), passes as "equal to rtol X" when every float is within
``rtol * max(1, |a|, |b|)`` (default :data:`DEFAULT_RTOL`; the version attributes are then listed as the
environment's); in the same recorded environment any difference is a difference.

An original that did not finish (status ``incomplete``: interrupted or killed) holds fewer
trials than the config asks for; its arrays are still compared, trials the rerun has in addition
are listed but do not count as a mismatch.

The trials are rerun on the backend the original ran on (``/law`` attribute ``backend``: ``casadi`` or ``pinocchio``),
whatever ``simulation.backend`` resolves to today; files without the attribute run as their config says.

Size: about 640 lines because rebuilding a run from its file, comparing the replay (value by value, with the
tolerance of :func:`compare_files`) and judging it against the recorded environments (:func:`judge`) share the
stored-run reading; splitting them would pass that state across modules.
"""

from __future__ import annotations

import json
import tempfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import h5py
import numpy as np

from ilcrun.config import LoadedConfig, validate_raw
from ilcrun.errors import IlcrunError

#: root attributes that differ between any two runs (``environment``: where the file was written, not what it holds)
VOLATILE_ATTRS = {"/": {"created_utc", "rerun_of", "continued_from", "environment"}}
#: root attributes that are part of the environment: with a tolerance (``rtol > 0``, a replay elsewhere) a different
#: value is listed as explained by the environment, not counted as a difference
PROVENANCE_ATTRS = {"/": {"ilcrun_version", "pinocchio_version", "casadi_version"}}

#: the default relative tolerance of ``ilcrun rerun`` when the replay is not bit for bit and the environment differs
#: (or the original's is unknown). The largest cross-build differences measured (the schema 2 fixture, written on
#: another machine and library build, replayed here) were 2.8e-14 relative (``/stability/linear_counterpart``) and
#: 1.4e-16 in an RMS: 1e-9 leaves five orders of magnitude for longer runs and other BLAS kernels, and is still far
#: below any change a config edit or a code change makes (the smallest such, one gain step, moves values by ~1e-6).
DEFAULT_RTOL = 1e-9


class RerunError(IlcrunError):
    """The file cannot be rerun (missing, not an ilcrun run file, no config or URDF stored)."""


@dataclass
class GroupDiff:
    """What differs in one group (datasets and attributes directly in it)."""

    group: str
    differ: list[str] = field(default_factory=list)     # "name: why"
    missing: list[str] = field(default_factory=list)    # in the original, not in the rerun
    extra: list[str] = field(default_factory=list)      # in the rerun, not in the original
    expected: list[str] = field(default_factory=list)   # differences explained (unfinished original, older schema)

    def line(self, tolerate_extra: bool = False) -> str:
        parts = list(self.differ)
        parts += [f"{m}: missing in the rerun" for m in self.missing]
        parts += [
            f"{x}: only in the rerun" + (" (the original did not finish)" if tolerate_extra else "") for x in self.extra
        ]
        parts += list(self.expected)
        return f"{self.group}: " + "; ".join(parts)


@dataclass
class Comparison:
    original: Path
    rerun: Path
    datasets: int = 0                      # datasets of the original compared
    groups: int = 0                        # groups of the original
    diffs: list[GroupDiff] = field(default_factory=list)
    original_status: str = ""
    rerun_status: str = ""
    rtol: float = 0.0                      # the tolerance of the comparison (0: bit for bit)
    tolerated: int = 0                     # datasets/attributes equal only within rtol (not bit for bit)
    environment: str = ""                  # why bits may differ: "environment differs: ..." (set by rerun)

    @property
    def tolerate_extra(self) -> bool:
        return self.original_status == "incomplete"

    @property
    def mismatches(self) -> list[GroupDiff]:
        """Groups with a real difference (extra trials of a rerun of an unfinished original do not count)."""
        return [d for d in self.diffs if d.differ or d.missing or (d.extra and not self.tolerate_extra)]

    @property
    def identical(self) -> bool:
        return not self.mismatches

    @property
    def n_differ(self) -> int:
        """Datasets/attributes that differ, are missing in the rerun or (original finished) only in the rerun."""
        return sum(len(d.differ) + len(d.missing) + (0 if self.tolerate_extra else len(d.extra))
                   for d in self.mismatches)

    def lines(self) -> list[str]:
        """One line per group with a difference (or extra content), then the verdict."""
        out = [d.line(self.tolerate_extra) for d in self.diffs]
        if self.identical:
            extra = (" (the original is incomplete; the rerun's further trials are not compared)"
                     if self.tolerate_extra and any(d.extra or d.expected for d in self.diffs) else "")
            if any("added by schema" in x for d in self.diffs for x in d.expected):
                extra += " (the rerun is written in the current schema; what it adds is listed above)"
            if self.tolerated:
                why = f" ({self.environment})" if self.environment else ""
                out.append(f"equal to rtol {_num(self.rtol)}{why}: all {self.datasets} datasets in {self.groups} "
                           f"groups of {self.original} match {self.rerun}, {self.tolerated} of them within the "
                           f"tolerance, not bit for bit{extra}")
            else:
                out.append(f"identical: all {self.datasets} datasets in {self.groups} groups of {self.original} "
                           f"match {self.rerun} bit for bit{extra}")
        else:
            if self.rtol > 0:
                how = f" beyond rtol {_num(self.rtol)}" + (f" ({self.environment})" if self.environment else "")
            elif self.environment:
                how = f" ({self.environment})"
            else:
                how = ""
            out.append(f"DIFFERENT: {self.n_differ} of {self.datasets} datasets/attributes differ or are on one side "
                       f"only{how}, in {len(self.mismatches)} of {self.groups} groups ({self.original} vs "
                       f"{self.rerun})")
        return out

    @property
    def bitwise(self) -> bool:
        """Identical bit for bit (no value passed only by the tolerance)."""
        return self.identical and not self.tolerated


def _num(x: float) -> str:
    """A tolerance as people write it: 1e-9, 0.001."""
    import re

    return re.sub(r"e([+-])0*(\d)", r"e\1\2", f"{x:g}").replace("e+", "e")


# ---------------------------------------------------------------------- comparison

#: the ``why`` of :func:`_same` for values equal only within the tolerance
WITHIN_RTOL = "within rtol"

def _same(a, b, rtol: float = 0.0) -> tuple[bool, str]:
    """Bit-for-bit equality of two values; with ``rtol > 0`` floating-point values may also differ by at most
    ``rtol * max(1, |a|, |b|)`` element by element (non-finite samples must still match exactly). Returns
    (equal, why): why is "" when bit for bit, ``WITHIN_RTOL`` when equal only within the tolerance."""
    a, b = np.asarray(a), np.asarray(b)
    if a.dtype.kind in "OSU" or b.dtype.kind in "OSU":
        ok = a.shape == b.shape and a.tolist() == b.tolist()
        return ok, "" if ok else "text differs"
    if a.dtype != b.dtype:
        return False, f"dtype {a.dtype} vs {b.dtype}"
    if a.shape != b.shape:
        return False, f"shape {list(a.shape)} vs {list(b.shape)}"
    if np.ascontiguousarray(a).tobytes() == np.ascontiguousarray(b).tobytes():
        return True, ""
    why = "values differ"
    if a.dtype.kind in "fc" and a.size:
        fa, fb = np.isfinite(a), np.isfinite(b)
        differ = ~((a == b) | (~fa & ~fb))
        n = int(np.count_nonzero(differ))
        both = fa & fb
        finite_differ = differ & both
        if finite_differ.any():
            dmax = float(np.max(np.abs(a[finite_differ] - b[finite_differ])))
            why = f"{n} of {a.size} values differ (max |diff| {dmax:.3g} where both are finite)"
        else:
            why = f"{n} of {a.size} values differ"
        if not np.array_equal(fa, fb):
            k = int(np.count_nonzero(fa != fb))
            why += f", {k} finite in one file and not in the other"
        elif rtol > 0:
            nonfinite_same = bool(np.all((a == b)[~both])) if (~both).any() else True
            scale = np.maximum(1.0, np.maximum(np.abs(a[both]), np.abs(b[both])))
            if nonfinite_same and bool(np.all(np.abs(a[both] - b[both]) <= rtol * scale)):
                return True, WITHIN_RTOL
    elif a.size:
        why = f"{int(np.count_nonzero(a != b))} of {a.size} values differ"
    return False, why


def json_paths(a, b, prefix: str = "") -> list[str]:
    """Dotted paths where two JSON values differ."""
    if isinstance(a, dict) and isinstance(b, dict):
        out = []
        for k in sorted(set(a) | set(b)):
            p = f"{prefix}.{k}" if prefix else str(k)
            out += [p] if (k in a) != (k in b) else json_paths(a[k], b[k], p)
        return out
    if isinstance(a, list) and isinstance(b, list) and len(a) == len(b):
        return [
            x for i, (u, v) in enumerate(zip(a, b)) for x in json_paths(u, v, f"{prefix}.{i}" if prefix else str(i))
        ]
    return [] if a == b else [prefix or "(the whole value)"]


def _config_diff(a, b) -> str:
    try:
        paths = json_paths(json.loads(a), json.loads(b))
    except (TypeError, ValueError):
        return "text differs"
    more = f" (+{len(paths) - 5} more)" if len(paths) > 5 else ""
    return "fields differ: " + ", ".join(paths[:5]) + more if paths else "text differs (same fields)"


def _attrs_diff(name: str, ga, gb, d: GroupDiff, rtol: float = 0.0) -> int:
    """The attributes of ``ga`` against ``gb`` into ``d``; returns how many are equal only within ``rtol`` (or, with
    ``rtol > 0``, are versions that differ: :data:`PROVENANCE_ATTRS`, listed as explained)."""
    skip = VOLATILE_ATTRS.get(name, set())
    provenance = PROVENANCE_ATTRS.get(name, set()) if rtol > 0 else set()
    tolerated = 0
    for k in sorted(set(ga.attrs) - skip):
        if k not in gb.attrs:
            d.missing.append(f"@{k}")
            continue
        ok, why = _same(ga.attrs[k], gb.attrs[k], rtol)
        if not ok and k in provenance:
            d.expected.append(f"@{k}: {ga.attrs[k]} -> {gb.attrs[k]} (the environment)")
            tolerated += 1
        elif not ok:
            d.differ.append(f"@{k}: {why}")
        elif why == WITHIN_RTOL:
            tolerated += 1
    d.extra += [f"@{k}" for k in sorted(set(gb.attrs) - set(ga.attrs) - skip)]
    return tolerated


def _link(g: h5py.Group, name: str):
    """('soft', target) / ('external', file:path) / ('hard', None) without following the link."""
    link = g.get(name, getlink=True)
    if isinstance(link, h5py.SoftLink):
        return "soft", link.path
    if isinstance(link, h5py.ExternalLink):
        return "external", f"{link.filename}:{link.path}"
    return "hard", None


def compare_files(original: str | Path, new: str | Path, rtol: float = 0.0) -> Comparison:
    """Every member (dataset, group, soft or external link) and attribute of ``original`` against ``new``, bit for
    bit. Links are compared as links (their kind and target), never followed: members behind a link the rerun does
    not have are differences, not skipped. With ``rtol > 0`` floating-point values may differ by at most
    ``rtol * max(1, |value|)`` (bitwise identity holds only on one CPU and library build; a file written on another
    machine can differ by an ulp); the values equal only within it are counted (:attr:`Comparison.tolerated`), and
    different library versions (:data:`PROVENANCE_ATTRS`) are listed as explained. The root attribute
    ``environment`` is never compared (:data:`VOLATILE_ATTRS`)."""
    res = Comparison(Path(original), Path(new), rtol=rtol)
    from ilcrun.results import names as N
    from ilcrun.results.readers import open_h5

    with open_h5(original) as fa, open_h5(new) as fb:
        res.original_status = str(fa.attrs.get("status", ""))
        res.rerun_status = str(fb.attrs.get("status", ""))
        new_schema = int(fb.attrs.get("schema_version", 1))
        old_schema = int(fa.attrs.get("schema_version", 1))
        old_schema = old_schema if old_schema < new_schema else 0
        from ilcrun.results.check import object_address

        groups: list[tuple[str, h5py.Group]] = []
        stack: list[tuple[str, h5py.Group]] = [("/", fa)]
        seen = {object_address(fa): "/"}
        aliases: dict[str, set[str]] = {}  # group -> members that are second hard links to a group seen before
        while stack:  # the groups reached by hard links, in file order (no link followed; each group once)
            name, g = stack.pop(0)
            groups.append((name, g))
            for k in g.keys():
                if _link(g, k)[0] == "hard" and isinstance(g[k], h5py.Group):
                    if object_address(g[k]) in seen:
                        aliases.setdefault(name, set()).add(k)
                        continue
                    seen[object_address(g[k])] = name.rstrip("/") + "/" + k
                    stack.append((name.rstrip("/") + "/" + k, g[k]))
        res.groups = len(groups)
        seen_ds: set = set()
        for name, ga in groups:
            d = GroupDiff(name)
            gb = None
            if name == "/":
                gb = fb
            else:
                parent, _, leaf = name.rpartition("/")
                pb = fb[parent or "/"] if (parent or "/") in fb and _all_hard(fb, parent or "/") else None
                if (
                    isinstance(pb, h5py.Group)
                    and leaf in pb
                    and _link(pb, leaf)[0] == "hard"
                    and isinstance(pb[leaf], h5py.Group)
                ):
                    gb = pb[leaf]
            if gb is None:
                d.missing.append("(the whole group)")
                res.datasets += sum(
                    1 for k in ga.keys() if _link(ga, k)[0] != "hard" or isinstance(ga[k], h5py.Dataset)
                )
                res.diffs.append(d)
                continue
            for k in ga.keys():
                kind, target = _link(ga, k)
                if kind != "hard":
                    res.datasets += 1
                    if k not in gb.keys():
                        d.missing.append(f"{k} ({kind} link to {target})")
                    elif _link(gb, k) != (kind, target):
                        other = _link(gb, k)
                        d.differ.append(
                            f"{k}: {kind} link to {target} vs "
                            + (f"{other[0]} link to {other[1]}" if other[0] != "hard" else "a member")
                        )
                    continue
                obj = ga[k]
                if k in aliases.get(name, ()):  # another hard link to a group compared elsewhere
                    res.datasets += 1
                    if k not in gb.keys() or _link(gb, k)[0] != "hard" or not isinstance(gb[k], h5py.Group):
                        d.missing.append(f"{k} (a second link to the group {seen[object_address(obj)]})")
                    continue
                if not isinstance(obj, h5py.Dataset):
                    continue
                addr = object_address(obj)
                if (
                    addr not in seen_ds
                ):  # a dataset hard-linked into several groups (t) counts once; each link is compared
                    seen_ds.add(addr)
                    res.datasets += 1
                if k not in gb.keys() or _link(gb, k)[0] != "hard" or not isinstance(gb[k], h5py.Dataset):
                    d.missing.append(k)
                    continue
                ok, why = _same(obj[()], gb[k][()], rtol)
                if not ok and k == "config_resolved" and why == "text differs":
                    why = _config_diff(obj[()], gb[k][()])
                if not ok:
                    d.differ.append(f"{k}: {why}")
                elif why == WITHIN_RTOL:
                    res.tolerated += 1
            for k in gb.keys():
                if k in ga.keys():
                    continue
                kind, target = _link(gb, k)
                d.extra.append(k if kind == "hard" else f"{k} ({kind} link to {target})")
            res.tolerated += _attrs_diff(name, ga, gb, d, rtol)
            if old_schema:  # what the newer layout adds is expected in the rerun of an older file
                _schema_expected(name, d, old_schema, new_schema)
            if name == "/diagnostics":
                _certificate_expected(d, ga, gb)
            if name == "/":  # the path diagnosis (issue 22) is newer than some files of this schema
                hit = [x for x in d.extra if x in N.ADDED_DIAGNOSIS_ROOT]
                for x in hit:
                    d.extra.remove(x)
                if hit:
                    d.expected.append(f"added by the path diagnosis: {', '.join(hit)}")
            if name == "/" and res.tolerate_extra and res.rerun_status != res.original_status:
                # an interrupted original: its status and message say so, the rerun's do not
                for k in ("status", "message"):
                    hit = [x for x in d.differ if x.startswith(f"@{k}: ")]
                    for x in hit:
                        d.differ.remove(x)
                        d.expected.append((f"@{k}: {res.original_status}, the rerun {res.rerun_status}" if k == "status"
                                           else f"@{k}: {ga.attrs[k]!r}") + " (the original did not finish)")
            if d.differ or d.missing or d.extra or d.expected:
                res.diffs.append(d)
    return res


def _schema_expected(name: str, d: GroupDiff, old: int, new: int) -> None:
    """Move the differences a newer schema explains (its schema_version, the members and attributes it adds) from
    ``d.differ`` / ``d.extra`` to ``d.expected``."""
    from ilcrun.results import names as N

    added = set(N.ADDED_IN_3_ROOT) if name == "/" and old < 3 <= new else set()
    added_attrs = set(N.ADDED_IN_3_ATTRS.get(name, ())) if old < 3 <= new else set()
    hit = [x for x in d.extra if x in added or (x.startswith("@") and x[1:] in added_attrs)]
    for x in hit:
        d.extra.remove(x)
    if hit:
        d.expected.append(f"added by schema {new}: {', '.join(hit)}")
    if name == "/":
        for x in [x for x in d.differ if x.startswith("@schema_version: ")]:
            d.differ.remove(x)
            d.expected.append(f"@schema_version: {old} (the rerun is written in schema {new})")


def _certificate_expected(d: GroupDiff, ga: h5py.Group, gb: h5py.Group) -> None:
    """The analysis of a rerun by a newer certificate (its attr ``certificate_version`` above the original's, absent
    = 1) is recomputed by another method: its differences in /diagnostics are explained, not differences of the
    replay (the trials are compared as ever)."""
    from ilcrun.results import names as N

    old = int(ga.attrs.get(N.ATTR_CERTIFICATE_VERSION, 1))
    new = int(gb.attrs.get(N.ATTR_CERTIFICATE_VERSION, 1))
    if old >= new or not (d.differ or d.extra or d.missing):
        return
    what = d.differ + [f"{x}: only in the rerun" for x in d.extra] + [f"{x}: missing in the rerun" for x in d.missing]
    d.differ, d.extra, d.missing = [], [], []
    d.expected.append(f"recomputed by certificate version {new} (the original's is {old}): {'; '.join(what)}")


def _all_hard(f: h5py.File, path: str) -> bool:
    """Every step of ``path`` in ``f`` is a hard link (so looking it up follows no link)."""
    g = f
    for part in [x for x in path.split("/") if x]:
        if not isinstance(g, h5py.Group) or part not in g.keys() or _link(g, part)[0] != "hard":
            return False
        g = g[part]
    return True


# ---------------------------------------------------------------------- rerun

def default_rerun_path(path: str | Path) -> Path:
    p = Path(path)
    return p.with_name(f"{p.stem}.rerun.h5")


class _StoredConfig(LoadedConfig):
    """A config rebuilt from a result file: /config_resolved reports the original robot.urdf."""

    def __init__(self, *args, urdf_spec: str, backend_requested: str | None = None, reference_path: str | None = None,
                 drop: tuple[str, ...] = (), **kw):
        super().__init__(*args, **kw)
        self._urdf_spec = urdf_spec
        self._backend_requested = backend_requested
        self._reference_path = reference_path
        self._drop = drop

    def resolved_json(self) -> str:
        from ilcrun.config import dump_config

        d = dump_config(self.config)
        d["robot"]["urdf"] = self._urdf_spec
        if self._reference_path is not None:
            d["reference"]["path"] = self._reference_path
        if self._backend_requested is not None:
            d["simulation"]["backend"] = self._backend_requested
        for key in self._drop:  # fields the original's version did not have (set to its behaviour): not reported
            d.pop(key, None)
        return json.dumps(d, indent=2, sort_keys=True)


#: top-level config fields added after files were first written, with the value that gives the behaviour of a file
#: written before them (a stored config without the field is replayed with this value)
ADDED_FIELDS: dict[str, object] = {"evaluation_feedforward": "last_trial", "safety": {"enabled": False}}


def complete_stored(resolved: dict) -> tuple[dict, tuple[str, ...]]:
    """The stored config with the fields of :data:`ADDED_FIELDS` it lacks filled in with the old behaviour; returns
    (config, the names filled in)."""
    raw = json.loads(json.dumps(resolved))
    added = tuple(k for k in ADDED_FIELDS if k not in raw)
    for k in added:
        raw[k] = ADDED_FIELDS[k]
    return raw, added


def _read_stored(path: Path) -> tuple[dict, str, str, str, dict]:
    """(resolved config, YAML text, URDF text, name, {group: urdf_source}) of a run file."""
    from ilcrun.results.readers import RunFile, open_h5, root_kind

    if not path.is_file():
        raise RerunError(f"{path}: file not found")
    try:
        f = open_h5(path)
    except OSError as exc:
        raise RerunError(f"{path}: not an HDF5 file ({' '.join(str(exc).split())})") from None
    with f:
        try:
            kind = root_kind(f)
        except Exception as exc:  # noqa: BLE001 - damaged root attributes
            raise RerunError(
                f"{path}: damaged result file: /@kind: unreadable attribute ({exc.__class__.__name__})"
            ) from None
        if not isinstance(kind, str):  # a number or an array where ilcrun writes text
            kind = None if kind is None else f"kind = {type(kind).__name__}"
        if kind != "run":
            what = f"a {kind} file" if kind else "not a file written by ilcrun run"
            raise RerunError(f"{path}: {what}; rerun needs the result file of one `ilcrun run` (root attr kind = run)")
        from ilcrun.results.check import DamagedFileError, check_run_file

        try:  # every member readable, no external link, the layout's members of the right type and shape
            check_run_file(f, str(path))
        except DamagedFileError as exc:
            raise RerunError(str(exc)) from None
        for need in ("config_resolved", "config", "model/urdf"):
            if need not in f:
                raise RerunError(f"{path}: /{need} is missing; the experiment cannot be rebuilt from this file")
        run = RunFile(path, f)  # the typed reader over the file checked above
        try:
            resolved = json.loads(run.config_resolved_text)
        except (ValueError, TypeError) as exc:
            raise RerunError(f"{path}: /config_resolved is not valid JSON ({exc.__class__.__name__})") from None
        text, urdf, name, backend = run.config_text, run.urdf, run.name, run.backend
        source = run.urdf_sources
    if not isinstance(resolved, dict) or not isinstance(resolved.get("robot"), dict):
        raise RerunError(f"{path}: /config_resolved is not an experiment config")
    source["backend"] = backend if backend in ("casadi", "pinocchio") else ""
    return resolved, text, urdf, name, source


def stored_experiment(path: str | Path, tmpdir: Path, changes: dict | None = None):
    """The experiment stored in the run file ``path`` rebuilt from ``/config_resolved`` and ``/model/urdf`` alone
    (the URDF text written into ``tmpdir``, which must outlive the experiment's use), with the top-level config
    fields of ``changes`` replaced (e.g. ``{"iterations": 20}``). The trials run on the backend the original ran on.
    Returns the :class:`~ilcrun.experiment.experiment.Experiment`; raises :class:`RerunError` (one line) when the
    file cannot
    be rebuilt."""
    from ilcrun.experiment.experiment import Experiment

    path = Path(path)
    resolved, text, urdf_text, name, urdf_source = _read_stored(path)
    urdf_spec = resolved["robot"].get("urdf")
    urdf_file = tmpdir / (Path(str(urdf_spec)).name if urdf_spec else "model.urdf")
    if urdf_file.suffix != ".urdf":
        urdf_file = tmpdir / "model.urdf"
    urdf_file.write_text(urdf_text)
    raw, added = complete_stored(resolved)
    raw.update(changes or {})
    raw["robot"]["urdf"] = str(urdf_file)
    ref_path = _materialize_reference(path, raw, tmpdir)
    cfg = validate_raw(raw, f"{path}:/config_resolved")
    # name: the config's, else the original config file's stem (kept in the root attribute)
    # the trials run on the backend the original ran on (/law attr backend); the config still says what it asked
    requested = cfg.simulation.backend
    if urdf_source.get("backend"):
        cfg.simulation.backend = urdf_source["backend"]
    lc = _StoredConfig(cfg, tmpdir / f"{name}.yaml", text, raw, source=f"{path}:/config_resolved",
                       urdf_spec=urdf_spec, backend_requested=requested, reference_path=ref_path, drop=added)
    try:
        exp = Experiment(lc)
    except IlcrunError as exc:  # the stored URDF is written to a temporary file: name the member it came from
        msg = str(exc.args[0]) if exc.args else str(exc)
        if str(urdf_file) in msg:
            msg = msg.replace(f"robot.urdf = '{urdf_file}'", f"/model/urdf (robot.urdf = '{urdf_spec}')")
            msg = msg.replace(str(urdf_file), f"{path}:/model/urdf")
            msg = msg.replace(f"{path}:/config_resolved: /model/urdf", f"{path}:/model/urdf")
            exc.args = (msg,) + tuple(exc.args[1:])
        raise
    src = getattr(getattr(exp, "reference", None), "source", None)
    if ref_path is not None and src is not None:  # read from the stored bytes; /reference/source@path the original's
        src["path"] = ref_path
    # the models were built from the stored text; they report the original's source, as the original did
    exp.plant.source = urdf_source.get("model", str(urdf_spec))
    if exp.ctrl is not exp.plant:
        exp.ctrl.source = urdf_source.get("controller_model", str(urdf_spec))
    return exp


#: what :func:`stored_environment` returns for an attribute ``environment`` that is there but not a JSON object
UNREADABLE_ENVIRONMENT = {"__unreadable__": True}


def stored_environment(path: str | Path) -> dict | None:
    """The root attribute ``environment`` of a result file as a dict; None when the file has none (written before it
    was recorded), :data:`UNREADABLE_ENVIRONMENT` when it is there but not a JSON object (a damaged or edited file)."""
    from ilcrun.results import names as N
    from ilcrun.results.readers import open_h5

    try:
        with open_h5(path) as f:
            text = f.attrs.get(N.ATTR_ENVIRONMENT)
    except (OSError, ValueError, TypeError):
        return None
    if text is None:
        return None
    try:
        env = json.loads(text.decode() if isinstance(text, bytes) else str(text))
    except (ValueError, TypeError, UnicodeDecodeError):
        return UNREADABLE_ENVIRONMENT
    return env if isinstance(env, dict) else UNREADABLE_ENVIRONMENT


_ENV_LABELS = {"cpu": "CPU", "cpu_features": "CPU features",
               "os": "OS", "python": "Python", "blas": "BLAS", "lapack": "LAPACK", "ilcrun": "ilcrun"}


def environment_change(old: dict | None, new: dict | None) -> str:
    """What differs between two recorded environments, e.g. ``environment differs: numpy 1.26.4 -> 2.1.0, CPU 'X'
    -> 'Y'``; ``environment of the original unknown ...`` when ``old`` is None; "" when they are the same."""
    from ilcrun.results import names as N

    if old is None:
        return "environment of the original unknown: written before ilcrun recorded it"
    if old is UNREADABLE_ENVIRONMENT or old == UNREADABLE_ENVIRONMENT:
        return "environment of the original unknown: its attribute environment is not a JSON object (damaged?)"
    if new is UNREADABLE_ENVIRONMENT or new == UNREADABLE_ENVIRONMENT:
        return "environment of the rerun unknown: its attribute environment is not a JSON object"
    new = new or {}
    keys = [k for k in N.ENVIRONMENT_KEYS if k in old or k in new]
    keys += sorted((set(old) | set(new)) - set(keys))
    parts = []
    for k in keys:
        a, b = old.get(k, "?"), new.get(k, "?")
        if a == b:
            continue
        if k in ("cpu", "cpu_features", "os", "blas", "lapack"):
            a, b = f"'{a}'", f"'{b}'"
        parts.append(f"{_ENV_LABELS.get(k, k)} {a} -> {b}")
    return "environment differs: " + ", ".join(parts) if parts else ""


def judge(path: str | Path, new: str | Path, rtol: float = DEFAULT_RTOL) -> Comparison:
    """The verdict of a rerun: bit for bit first; if not, and the environments differ (or the original's is unknown),
    equal within ``rtol`` passes; in the same recorded environment any difference is one (bitwise is promised)."""
    bitwise = compare_files(path, new)
    if bitwise.identical:
        return bitwise
    change = environment_change(stored_environment(path), stored_environment(new))
    if not change:
        bitwise.environment = "same environment: bit for bit is promised"
        return bitwise
    if rtol <= 0:
        bitwise.environment = f"{change}; --rtol 0 asks for bit for bit"
        return bitwise
    tol = compare_files(path, new, rtol=rtol)
    tol.environment = change
    return tol


def rerun(path: str | Path, output: str | Path | None = None, force: bool = False,
          on_rollout: Callable[[str, int | None, object], None] | None = None,
          rtol: float = DEFAULT_RTOL) -> tuple[Path, Comparison]:
    """Run the experiment stored in ``path`` into ``output`` and compare (:func:`judge`: bit for bit, or within
    ``rtol`` when the environment differs). Returns (new file, comparison).

    Raises :class:`~ilcrun.errors.IlcrunError` when the file cannot be rerun or the new file cannot be
    written (it exists and ``force`` is not given). A run that fails the same way as the original
    (relative degree lost) is written as ``incomplete`` like the original and compared.
    """
    from ilcrun.experiment.record import record
    from ilcrun.results import ResultWriter
    from ilcrun.results.durable import PlacementRefused

    path = Path(path)
    if not (isinstance(rtol, (int, float)) and 0 <= rtol < 1):
        raise RerunError(f"--rtol = {rtol!r}: must be a number with 0 <= rtol < 1 (0: bit for bit only)")
    out = Path(output) if output is not None else default_rerun_path(path)
    if out.resolve() == path.resolve():
        raise RerunError(f"{out}: is the file being rerun; choose another output with -o")
    with tempfile.TemporaryDirectory(prefix="ilcrun-rerun-") as tmp:
        exp = stored_experiment(path, Path(tmp))
        writer = ResultWriter(out, force=force, protect=[path])
        try:
            new = record(exp, writer, on_rollout, root_attrs={"rerun_of": str(path)}).path
        except PlacementRefused:  # the new file's name was taken meanwhile: one line, exit 2 (result kept)
            raise
        except IlcrunError:  # failed during the run (as the original may have): compare what was written
            new = writer.final_path or writer.tmp
    return new, judge(path, new, rtol)


def _materialize_reference(path: Path, raw: dict, tmpdir: Path) -> str | None:
    """``reference.kind: file``: write the bytes the original read (``/reference/source``, checked against its
    ``sha256``) into ``tmpdir`` and point ``reference.path`` at them; returns the original ``reference.path``."""
    import hashlib

    ref = raw.get("reference")
    if not isinstance(ref, dict) or ref.get("kind") != "file":
        return None
    from ilcrun.results.readers import RunFile, open_h5

    with RunFile(path, open_h5(path)) as run:
        stored = run.reference_source
    if stored is None:
        raise RerunError(f"{path}: /reference/source is missing; the file reference '{ref.get('path')}' cannot be "
                         "replayed from this file")
    data, digest = stored
    if hashlib.sha256(data).hexdigest() != digest:
        raise RerunError(f"{path}: /reference/source does not match its sha256 attribute: the stored reference file is "
                         "damaged")
    original = str(ref["path"])
    suffix = Path(original).suffix.lower() if Path(original).suffix.lower() in (".csv", ".npz") else ".csv"
    target = tmpdir / f"reference{suffix}"
    target.write_bytes(data)
    ref["path"] = str(target)
    return original
