"""The sweep writer: a sweep's HDF5 result file, assembled from the durable pieces of its run folder.

Layout: the README's "Sweep file layout" (schema version 3; names in :mod:`ilcrun.results.names`). While the sweep
runs, every finished point (``point_<index>.h5``) and the latest finished trial of every unfinished point
(``trial_<index>_<jjjj>.h5``) is a piece of the run folder (see :mod:`ilcrun.results.durable`);
:meth:`SweepWriter.finish`
assembles ``/points/<id>`` from them, writes ``/table`` (one row per point, text columns as UTF-8 strings, each
point's own ``kappa``), makes the file describe itself (:func:`ilcrun.results.describe.describe_point`) and places it.
"""

from __future__ import annotations

import datetime as _dt
import json
import math
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Protocol

import h5py
import numpy as np

from ilcrun import SCHEMA_VERSION, __version__
from ilcrun.errors import OutputExistsError
from ilcrun.loop.hold import signals_held
from ilcrun.results import durable as journal
from ilcrun.results import names as N
from ilcrun.results.describe import describe_point, describe_sweep, strip_scales
from ilcrun.results.readers import open_h5
from ilcrun.results.run_writer import (
    environment_json,
    guard_space,
    prepare_folder,
    write_rollout_group,
    write_summary,
)
from ilcrun.results.sweep_readers import (
    read_point_piece,
    read_trial_piece,
    read_trial_piece_fields,
    read_trial_piece_rollout,
)


class PlanPoint(Protocol):
    """A point as the writer needs it (:class:`ilcrun.sweep.Point` is one): its index, identity and parameters."""

    @property
    def index(self) -> int: ...

    @property
    def key(self) -> str: ...

    @property
    def params(self) -> dict[str, Any]: ...


@dataclass
class SweepPlan:
    """What the sweep writer needs of a sweep, as plain data (made by :func:`ilcrun.sweep.resume.plan_of`)."""

    name: str
    text: str                          # the sweep file's YAML text (/sweep)
    base_text: str                     # the base config's YAML text (/config)
    sweep_path: Path                   # the sweep file (protected: never replaced)
    base_path: Path                    # the base config file (protected)
    axis_names: list[str]
    points: list[Any]                  # PlanPoint: every point of the sweep, in order
    store: str                         # summary | last | all
    tol: float                         # attr tol of /table
    kappa: float                       # the base config's kappa (attr kappa of /table)
    #: sha256 of the base config's reference file ('' unless it reads one), computed when asked (each write of it)
    reference_sha256: Callable[[], str] = field(default=lambda: "")
    #: sha256 over the URDF files the points read ('' when none), computed when asked
    urdf_sha256: Callable[[], str] = field(default=lambda: "")


@dataclass
class Resumable:
    """What a resume takes over (decided by :func:`ilcrun.sweep.resume.gather`): the finished points, the finished
    trials of unfinished points, and where they came from."""

    done: dict[str, tuple[Path, str]] = field(default_factory=dict)   # params key -> (file, group)
    partial: dict[str, dict[int, Path]] = field(default_factory=dict)  # params key -> {trial j: piece}
    source: Path | None = None
    merged_files: list[Path] = field(default_factory=list)
    merged_folders: list[Path] = field(default_factory=list)
    own: tuple[int, int] | None = None
    created: str | None = None

# --------------------------------------------------------------------------- pieces of the run folder


def write_trial_pieces(folder: Path, items: list[tuple], keep_previous: bool) -> list[Path]:
    """The latest finished learning trials of unfinished points (``items``: (point, j, rollout, RMS of trials 0 .. j)),
    durable, one piece each (``trial_<index>_<jjjj>.h5``), written together (one round of a lockstep chunk). Without
    ``keep_previous`` (store summary / last) each point's earlier piece goes."""
    def filler(pt, j, ro, rms):
        def fill(f):
            write_rollout_group(f, "rollout", ro, compress=False)  # only a resume reads it: plain is 6x faster
            f.attrs["params_key"] = pt.key
            f.attrs["index"] = pt.index
            f.attrs["j"] = j
            f.create_dataset("rms", data=np.asarray(rms, dtype=float))
        return fill

    paths = journal.atomic_h5_many([(folder / f"trial_{pt.index:06d}_{j:04d}.h5", filler(pt, j, ro, rms))
                                    for pt, j, ro, rms in items])
    if not keep_previous:
        for pt, j, _, _ in items:
            if j > 0:
                (folder / f"trial_{pt.index:06d}_{j - 1:04d}.h5").unlink(missing_ok=True)
    return paths


def write_point_piece(folder: Path, rec: dict) -> Path:
    """A finished point, durable (``point_<index>.h5``, group ``/point`` as ``/points/<id>`` of the sweep file)."""
    return journal.atomic_h5(
        folder / f"point_{rec['index']:06d}.h5", lambda f: write_point_group(f.create_group("point"), rec)
    )


def write_point_group(g: h5py.Group, rec: dict) -> None:
    """The members of ``/points/<id>`` for a point record (see the README's sweep file layout)."""
    for a, v in rec["params"].items():
        g.attrs[a] = _attr_value(v)
    g.attrs["params"] = json.dumps(rec["params"], default=str)
    g.attrs["params_key"] = rec["key"]
    g.attrs["index"] = rec["index"]
    for name in ROW_ATTRS + ["message", "evaluation_rms", "stability_note", "kappa"]:
        g.attrs[name] = rec[name]
    _text(g, "config_resolved", rec["config_resolved"])
    write_summary(g, rec["rms"], rec["iterations_done"],
                  None if math.isnan(rec["evaluation_rms"]) else rec["evaluation_rms"])
    # the point's coordinates (schema 3): joint and input names, output names; units of q and y
    for dim, key in (("joint", "joint_names"), ("input", "actuated"), ("output", "output_names")):
        if rec.get(key) is not None:
            g.create_dataset(dim, data=np.array([str(x) for x in rec[key]], dtype=object), dtype=h5py.string_dtype())
    for key in ("output", "joint_units"):
        if rec.get(key) is not None:
            g.attrs[key] = rec[key]
    for name, ro in rec.get("rollouts", ()):
        write_rollout_group(g, name, ro)
    g.attrs["done"] = True


# --------------------------------------------------------------------------- the result file


def _column_dtype(values: list[Any]):
    if all(isinstance(v, bool) for v in values):
        return np.bool_
    if all(isinstance(v, int) and not isinstance(v, bool) for v in values):
        return np.int64
    if all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in values):
        return np.float64
    return _UTF8


#: text columns of /table: variable-length UTF-8 strings (read back as bytes by h5py; str by the readers)
_UTF8 = h5py.string_dtype("utf-8")


def _cell_text(v: Any) -> str:
    return v if isinstance(v, str) else json.dumps(v)


def _attr_value(v: Any):
    if isinstance(v, bool) or isinstance(v, (int, float)):
        return v
    return v if isinstance(v, str) else json.dumps(v)


TABLE_FIELDS = [("status", _UTF8), ("final_rms", np.float64), ("iterations_done", np.int64),
                ("iterations_to_tol", np.int64), ("stable", np.bool_), ("stiffness_distance", np.float64),
                ("wall_s", np.float64), ("kappa", np.float64)]
ROW_ATTRS = [name for name, _ in TABLE_FIELDS]
#: units of the result columns of /table (attr ``units`` of /table, JSON; the swept columns carry their config's units)
TABLE_UNITS = {"status": "", "final_rms": "rad", "iterations_done": "1", "iterations_to_tol": "1", "stable": "1",
               "stiffness_distance": "N m/rad", "wall_s": "s", "kappa": "N m/rad"}


class _Done:
    """A finished learning trial of a resumed point of which only the RMS is needed (store summary / last)."""

    def __init__(self, rms: float):
        self.rms = rms
        self.diverged = False


class SweepWriter:
    """The sweep's result; use as a context manager around :func:`run_sweep`.

    While the sweep runs, every finished point and the latest finished trial of every unfinished point are pieces of
    the run folder ``.<name>.<pid>.run/`` (see :mod:`ilcrun.results.durable`); :meth:`finish` assembles the sweep
    file under
    ``.<name>.<pid>.tmp`` and places it (never over a file that appeared meanwhile, unless ``force``). A fresh sweep
    never replaces an existing file without ``force``. With ``gather`` (a resume) the finished points of the existing
    file, of temporary files and run folders that dead sweeps of the same target left behind are kept, as that policy
    (:func:`ilcrun.sweep.resume.gather`) decided, and the finished trials of their unfinished points are continued
    (:meth:`starts_for`). The sweep itself comes in as plain data (:class:`SweepPlan`); this module imports nothing
    of :mod:`ilcrun.sweep`, :mod:`ilcrun.config` or :mod:`ilcrun.reference`.
    """

    def __init__(self, path: str | Path, plan: SweepPlan, force: bool = False,
                 gather: Callable[[Path], Resumable] | None = None, protect=(),
                 make_rollout: Callable[..., Any] | None = None):
        """``gather``: the resume (``--resume``), called with the target once it is known not to be protected: what
        may be taken over (:func:`ilcrun.sweep.resume.gather`). ``make_rollout(**fields)``: the simulation's
        rollout from a stored trial (:meth:`starts_for`)."""
        self.path = Path(path)
        self.plan = plan
        self.force = force
        self.resume = gather is not None
        self.make_rollout = make_rollout
        self.protect = [Path(p) for p in (plan.sweep_path, plan.base_path, *protect) if p is not None]
        journal.protect_as(plan.sweep_path, "sweep file")
        assert plan.base_path is not None  # the base config is loaded from its file
        journal.protect_as(plan.base_path, "base config")
        if self.path.exists() and self.path.is_dir():
            raise OutputExistsError(f"{self.path}: is a directory, not a result file")
        for p in self.protect:
            if self.path.exists() and p.exists() and os.path.samefile(self.path, p):
                journal.check_replaceable(self.path, protect=[p])
        self.leftovers: list[Path] = []
        if gather is not None:
            got = gather(self.path)
        else:
            got = Resumable()
            self.leftovers = journal.useful_leftovers(self.path, "*_*.h5") + journal.leftover_tmp_files(self.path)
        self.done: dict[str, tuple[Path, str]] = got.done          # params key -> (file, group) of the finished point
        self.partial: dict[str, dict[int, Path]] = got.partial     # params key -> {trial j: piece} of unfinished points
        self.source: Path | None = got.source
        self.merged_files: list[Path] = got.merged_files
        self.merged_folders: list[Path] = got.merged_folders
        self.own: tuple[int, int] | None = got.own
        self.created: str | None = got.created
        if gather is None and (self.path.exists() or self.path.is_symlink()) and not force:
            raise OutputExistsError(
                f"{self.path}: result file exists; use --resume to complete it, --force to replace it "
                "or -o to choose another file"
            )
        if force:
            journal.check_replaceable(self.path, protect=self.protect)
        journal.check_sole_writer(self.path, None, force)  # before any work; again once its folder exists
        prepare_folder(self.path)
        self.folder = journal.run_folder(self.path)
        self.tmp = journal.tmp_for(self.folder)
        self.f = None
        self.final_path: Path | None = None
        self.refused = False
        names = plan.axis_names
        vals = {a: [pt.params[a] for pt in plan.points] for a in names}
        self.dtype = np.dtype([(a, _column_dtype(vals[a])) for a in names] + TABLE_FIELDS)
        self.width = max(4, len(str(max(0, len(plan.points) - 1))))

    # ------------------------------------------------------------------ resume
    def partial_trials(self) -> int:
        """Finished learning trials of unfinished points taken over by this resume."""
        n = 0
        for js in self.partial.values():
            n += (max(js) + 1) if self.plan.store != "all" else prefix_length(js)
        return n

    def starts_for(self, points: list[Any]) -> dict[int, list]:
        """Point index -> its finished trials to continue from (store all: every rollout; else the last one, the
        earlier ones by their RMS), each made by ``make_rollout(**fields)`` (fields:
        :func:`ilcrun.results.readers.rollout_fields`)."""
        out = {}
        for pt in points:
            js = self.partial.get(pt.key)
            if not js:
                continue
            assert self.make_rollout is not None, "a writer that resumes trials is given make_rollout"
            if self.plan.store == "all":
                n = prefix_length(js)
                if n == 0:
                    continue
                ros = []
                for j in range(n):
                    ros.append(self.make_rollout(**read_trial_piece_fields(js[j])))
            else:
                last = max(js)
                fields, rms = read_trial_piece_rollout(js[last])
                ro = self.make_rollout(**fields)
                ros = [_Done(float(r)) for r in rms[:last]] + [ro]
            out[pt.index] = ros
        return out

    # ------------------------------------------------------------------ open
    def __enter__(self) -> "SweepWriter":
        self.folder.mkdir()
        journal.fsync_dir(self.folder.parent)
        try:
            journal.check_sole_writer(self.path, self.folder, self.force)
        except journal.TargetBusy:
            journal.remove_tree(self.folder)
            journal.release(self.folder)
            raise
        journal.atomic_json(
            self.folder / "meta.json",
            {
                "kind": "sweep",
                "target": str(self.path),
                "created_utc": self.created or _now(),
                "base_text": self.plan.base_text,
                "sweep_text": self.plan.text,
                "reference_sha256": self.plan.reference_sha256(),
                "urdf_sha256": self.plan.urdf_sha256(),
            },
        )
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is not None and self.final_path is None and self.folder.exists():
            self.abort("interrupted" if issubclass(exc_type, KeyboardInterrupt) else f"{exc_type.__name__}: {exc}")
        journal.release(self.folder)

    # ------------------------------------------------------------------ table
    def _id(self, index: int) -> str:
        return f"{index:0{self.width}d}"

    def _row(self, g: h5py.Group) -> np.ndarray:
        row = np.zeros(1, dtype=self.dtype)
        params = json.loads(g.attrs["params"])
        for a in self.plan.axis_names:
            v = params[a]
            row[a] = _cell_text(v) if self.dtype[a].kind == "O" else v
        for name in ROW_ATTRS:
            v = g.attrs[name]
            row[name] = v.decode() if isinstance(v, bytes) else v
        return row

    def _new_table(self, f: h5py.File, ids: list[str]) -> None:
        rows = np.concatenate([self._row(f["points"][i]) for i in ids]) if ids else np.zeros(0, dtype=self.dtype)
        t = f.create_dataset("table", data=rows, maxshape=(None,), chunks=(64,), dtype=self.dtype)
        t.attrs["axes"] = json.dumps(self.plan.axis_names)
        t.attrs["kappa"] = float(self.plan.kappa)
        t.attrs["tol"] = float(self.plan.tol)
        t.attrs["columns"] = json.dumps(list(self.dtype.names or ()))
        t.attrs["units"] = json.dumps(TABLE_UNITS)
        t.attrs["description"] = N.DATASETS[("root", N.TABLE)][2]
        idx = f.create_dataset("point", data=np.array([int(i) for i in ids], dtype=np.int64))
        idx.make_scale("point")
        idx.attrs["units"] = "1"
        idx.attrs["description"] = "point index (the /points/<id> group of each row)"
        t.dims[0].attach_scale(idx)
        t.dims[0].label = "point"

    # ------------------------------------------------------------------ points
    @guard_space
    def add(self, rec: dict) -> None:
        """A finished point: its piece (written by the worker, or here when the worker could not reach the folder)."""
        if rec.get("piece"):
            piece = Path(rec["piece"])
        else:
            piece = write_point_piece(self.folder, rec)
        self.done[rec["key"]] = (piece, "point")
        self.partial.pop(rec["key"], None)

    def _own_points(self) -> None:
        """Points the local workers finished and wrote as pieces before their chunk came back (interrupted)."""
        keys = {pt.key for pt in self.plan.points}
        for p in sorted(self.folder.glob("point_*.h5")) if self.folder.exists() else ():
            try:
                key, _ = read_point_piece(p)
            except Exception:
                continue
            if key in keys and key not in self.done:
                self.done[key] = (p, "point")
                self.partial.pop(key, None)

    def kept(self) -> tuple[int, int, int]:
        """(finished points, finished trials of unfinished points, unfinished points with trials) kept so far."""
        self._own_points()
        trials: dict[str, int] = {}
        for key, js in self.partial.items():
            trials[key] = (max(js) + 1) if self.plan.store != "all" else prefix_length(js)
        for p in self.folder.glob("trial_*.h5") if self.folder.exists() else ():
            try:
                key, j = read_trial_piece(p)
            except Exception:
                continue
            if key not in self.done:
                trials[key] = max(trials.get(key, 0), j + 1)
        trials = {k: v for k, v in trials.items() if k not in self.done and v > 0}
        return len(self.done), sum(trials.values()), len(trials)

    # ------------------------------------------------------------------ closing
    def _assemble(self, status: str, message: str) -> None:
        sw = self.plan
        opened: dict[Path, h5py.File] = {}
        try:
            self.tmp.unlink(missing_ok=True)  # never truncate through a link left to a placed result
            with h5py.File(self.tmp, "w", libver=N.LIBVER) as f:
                a = f.attrs
                a["kind"] = "sweep"
                a["name"] = sw.name
                a["ilcrun_version"] = __version__
                a["schema_version"] = SCHEMA_VERSION
                a["created_utc"] = self.created or _now()
                import pinocchio as pin

                a["pinocchio_version"] = pin.__version__
                a[N.ATTR_ENVIRONMENT] = environment_json()
                if self.source is not None:
                    a["resumed_utc"] = _now()
                _text(f, "config", sw.base_text)
                a["reference_sha256"] = sw.reference_sha256()  # '' unless the base reads a reference file
                a["urdf_sha256"] = sw.urdf_sha256()
                _text(f, "sweep", sw.text)
                pts = f.create_group("points")
                ids = []
                for pt in sw.points:
                    if pt.key not in self.done:
                        continue
                    file, grp = self.done[pt.key]
                    gid = self._id(pt.index)
                    if grp == "point":  # a piece: opened, copied, closed (a sweep may have many thousands)
                        with open_h5(file) as src:
                            src.copy(src[grp], pts, name=gid)
                    else:  # a point of an earlier sweep file: that file stays open for its other points
                        if file not in opened:
                            opened[file] = open_h5(file, locking=False)
                        opened[file].copy(opened[file][grp], pts, name=gid)
                    pts[gid].attrs["index"] = pt.index
                    strip_scales(pts[gid])  # a point of an earlier file: its scales pointed into that file
                    describe_point(pts[gid])
                    ids.append(gid)
                self._new_table(f, ids)
                describe_sweep(f)
                a["points_total"] = len(sw.points)
                a["status"] = status
                a["message"] = message
        finally:
            for h in opened.values():
                h.close()
        journal.fsync_path(self.tmp)

    def _cleanup(self, merged: bool) -> None:
        journal.remove_tree(self.folder)
        if merged:
            for d in self.merged_folders:  # and the sweep file it may have been assembling when it was killed
                journal.remove_tree(d)
                journal.tmp_for(d).unlink(missing_ok=True)
            for p in self.merged_files:
                p.unlink(missing_ok=True)
        journal.fsync_dir(self.path.parent)

    def abort(self, reason: str) -> Path | None:
        """Interrupted or failed: the finished points assembled as ``incomplete`` (put in place only where no file is,
        or over this sweep's own earlier file), the run folder kept for ``--resume`` when it holds anything."""
        if self.final_path is not None:
            return self.final_path
        points, trials, _ = self.kept()
        if getattr(self, "broken", False):  # no space left: the pieces (each whole) are what is kept
            self.final_path = self.folder
        elif points:
            try:
                self._assemble("incomplete", reason)
                placed = journal.place(self.tmp, self.path, own=self.own)
                self.final_path = self.path if placed else self.tmp
            except Exception:  # e.g. no space left: the pieces are what is kept
                self.final_path = self.folder
        has_pieces = any(self.folder.glob("*_*.h5")) if self.folder.exists() else False
        if not has_pieces:
            journal.remove_tree(self.folder)
        return self.final_path

    @guard_space
    def finish(self) -> Path:
        missing = len(self.plan.points) - len(self.done)
        self._assemble(
            "complete" if missing == 0 else "incomplete", "" if missing == 0 else f"{missing} points missing"
        )
        with signals_held():  # an interrupt is delivered after the placement, final_path saying where the file is
            ok = journal.place(self.tmp, self.path, force=self.force, own=self.own, protect=self.protect)
            self.final_path = self.path if ok else self.tmp
            self.refused = not ok
            self._cleanup(merged=ok)
        if not ok:
            raise journal.PlacementRefused(journal.refused_message(self.path, self.tmp, "sweep"), self.tmp)
        return self.path


def prefix_length(js: dict) -> int:
    """The number of trials 0, 1, ... in ``js`` without a gap."""
    n = 0
    while n in js:
        n += 1
    return n


def _text(group: h5py.Group, name: str, text: str) -> None:
    group.create_dataset(name, data=text, dtype=h5py.string_dtype("utf-8"))


def _now() -> str:
    return _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds")
