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
from pathlib import Path
from typing import TYPE_CHECKING, Any

import h5py
import numpy as np

from ilcrun import SCHEMA_VERSION, __version__
from ilcrun.errors import ConfigError, OutputExistsError
from ilcrun.results import durable as journal
from ilcrun.results import names as N
from ilcrun.results.describe import describe_point, describe_sweep, strip_scales
from ilcrun.results.readers import rollout_fields
from ilcrun.results.run_writer import (
    guard_space,
    prepare_folder,
    write_rollout_group,
    write_summary,
)

if TYPE_CHECKING:
    from ilcrun.sweep import Point, Sweep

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
    never replaces an existing file without ``force``. With ``resume`` the finished points of the existing file, of
    temporary files and run folders that dead sweeps of the same target left behind are kept (matched by their
    parameter values), and the finished trials of their unfinished points are continued (:meth:`starts_for`).
    """

    def __init__(self, path: str | Path, sweep: Sweep, force: bool = False, resume: bool = False, protect=()):
        self.path = Path(path)
        self.sweep = sweep
        self.force = force
        self.resume = resume
        self.protect = [Path(p) for p in (sweep.path, sweep.base.path, *protect) if p is not None]
        journal.protect_as(sweep.path, "sweep file")
        assert sweep.base.path is not None  # the base config is loaded from its file
        journal.protect_as(sweep.base.path, "base config")
        if self.path.exists() and self.path.is_dir():
            raise OutputExistsError(f"{self.path}: is a directory, not a result file")
        for p in self.protect:
            if self.path.exists() and p.exists() and os.path.samefile(self.path, p):
                journal.check_replaceable(self.path, protect=[p])
        self.done: dict[str, tuple[Path, str]] = {}        # params key -> (file, group) of the finished point
        self.partial: dict[str, dict[int, Path]] = {}       # params key -> {trial j: piece} of unfinished points
        self.source: Path | None = None
        self.merged_files: list[Path] = []
        self.merged_folders: list[Path] = []
        self.own: tuple[int, int] | None = None
        self.created: str | None = None
        self.leftovers: list[Path] = []
        if resume:
            self._gather()
        else:
            self.leftovers = journal.useful_leftovers(self.path, "*_*.h5") + journal.leftover_tmp_files(self.path)
        if resume:
            pass
        elif (self.path.exists() or self.path.is_symlink()) and not force:
            raise OutputExistsError(
                f"{self.path}: result file exists; use --resume to complete it, --force to replace it "
                "or -o to choose another file"
            )
        if force:
            journal.check_replaceable(self.path, protect=self.protect)
        prepare_folder(self.path)
        self.folder = journal.run_folder(self.path)
        self.tmp = journal.tmp_for(self.folder)
        self.f = None
        self.final_path: Path | None = None
        self.refused = False
        names = sweep.axis_names
        vals = {a: [pt.params[a] for pt in sweep.points] for a in names}
        self.dtype = np.dtype([(a, _column_dtype(vals[a])) for a in names] + TABLE_FIELDS)
        self.width = max(4, len(str(max(0, len(sweep.points) - 1))))

    # ------------------------------------------------------------------ resume
    @staticmethod
    def _finished(path: Path) -> int:
        try:
            with h5py.File(path, "r", locking=False) as f:
                if f.attrs.get("kind") != "sweep" or "points" not in f:
                    return -1
                return sum(1 for g in f["points"].values() if g.attrs.get("done", False))
        except Exception:  # unreadable (e.g. killed mid-write): not a candidate
            return -1

    def _not_in_sweep(self, where, gid, params) -> ConfigError:
        return ConfigError(f"{where}: --resume: point {gid} ({params}) is not a point of {self.sweep.path.name}; "
                           "use --force to start over or -o for another file")

    def _reference_sha256(self) -> str:
        """sha256 of the base config's reference file (``kind: file``; '' otherwise or when it cannot be read: the
        run itself then says why). Points that vary reference.path are not covered."""
        import hashlib

        from ilcrun.config import FileReference
        from ilcrun.reference.base import resolve_reference_path

        ref = self.sweep.base.config.reference
        if ref.kind != "file":
            return ""
        assert isinstance(ref, FileReference)  # the kind tag selects the member
        try:
            path = resolve_reference_path(ref.path, self.sweep.base.base_dir)
            return hashlib.sha256(path.read_bytes()).hexdigest()
        except OSError:
            return ""

    def _reference_changed(self, where, stored) -> ConfigError | None:
        if stored is None or str(stored) == self._reference_sha256():
            return None  # a file of an older version has no reference_sha256: not checked
        from ilcrun.config import FileReference

        ref = self.sweep.base.config.reference
        assert isinstance(ref, FileReference)  # a stored hash that differs: the same base, reading a file
        return ConfigError(f"{where}: --resume: the reference file reference.path = "
                           f"'{ref.path}' has changed since this file was written (its "
                           "content differs); use --force to start over or -o for another file")

    def _changed(self, where) -> ConfigError:
        return ConfigError(f"{where}: --resume: the base config {self.sweep.base.path} has changed since this file was "
                           "written; use --force to start over or -o for another file")

    def _gather(self) -> None:
        """Finished points and trials of the existing file and of what dead sweeps of this target left."""
        keys = {pt.key for pt in self.sweep.points}
        files = []
        if self.path.exists():
            if self._finished(self.path) < 0:
                raise ConfigError(f"{self.path}: --resume: not a readable sweep result file")
            files.append(self.path)
            self.own = journal.identity(self.path)
        files += [p for p in journal.leftover_tmp_files(self.path) if self._finished(p) >= 0]
        for file in files:
            _check_resumable(file)
            with h5py.File(file, "r", locking=False) as f:
                if (f["config"][()].decode() if "config" in f else None) != self.sweep.base.text:
                    raise self._changed(file)
                err = self._reference_changed(file, f.attrs.get("reference_sha256"))
                if err is not None:
                    raise err
                self.created = self.created or str(f.attrs.get("created_utc", "")) or None
                for gid, g in f["points"].items():
                    if not g.attrs.get("done", False):
                        continue
                    if "params_key" not in g.attrs or "params" not in g.attrs:
                        raise ConfigError(
                            f"{file}: --resume: /points/{gid} has no attribute params_key (the point's "
                            "identity); the file is damaged: use --force to start over or -o for another file"
                        )
                    key = str(g.attrs["params_key"])
                    if key not in keys:
                        raise self._not_in_sweep(file, gid, g.attrs["params"])
                    self.done.setdefault(key, (file, f"points/{gid}"))
            if file != self.path:
                self.merged_files.append(file)
            self.source = self.source or file
        for d in journal.useful_leftovers(self.path, "*_*.h5"):
            meta = journal.read_json(d / "meta.json")
            if not meta or meta.get("kind") != "sweep":
                continue
            if meta.get("base_text") != self.sweep.base.text:
                raise self._changed(d)
            err = self._reference_changed(d, meta.get("reference_sha256"))
            if err is not None:
                raise err
            self.created = self.created or meta.get("created_utc")
            for p in sorted(d.glob("point_*.h5")):
                try:
                    with h5py.File(p, "r") as f:
                        key, params = str(f["point"].attrs["params_key"]), f["point"].attrs["params"]
                except Exception:  # pieces are whole or absent; anything else is not ours
                    continue
                if key not in keys:
                    raise self._not_in_sweep(d, p.stem.removeprefix("point_"), params)
                self.done.setdefault(key, (p, "point"))
            for p in sorted(d.glob("trial_*.h5")):
                try:
                    with h5py.File(p, "r") as f:
                        key, j = str(f.attrs["params_key"]), int(f.attrs["j"])
                except Exception:
                    continue
                self.partial.setdefault(key, {})[j] = p
            self.merged_folders.append(d)
            self.source = self.source or d
        for key in list(self.partial):
            if key in self.done or key not in keys:
                del self.partial[key]

    def partial_trials(self) -> int:
        """Finished learning trials of unfinished points taken over by this resume."""
        n = 0
        for js in self.partial.values():
            n += (max(js) + 1) if self.sweep.spec.store != "all" else _prefix(js)
        return n

    def starts_for(self, points: list[Point]) -> dict[int, list]:
        """Point index -> its finished trials to continue from (store all: every rollout; else the last one, the
        earlier ones by their RMS)."""
        out = {}
        for pt in points:
            js = self.partial.get(pt.key)
            if not js:
                continue
            if self.sweep.spec.store == "all":
                n = _prefix(js)
                if n == 0:
                    continue
                ros = []
                for j in range(n):
                    with h5py.File(js[j], "r") as f:
                        ros.append(_rollout(f["rollout"]))
            else:
                last = max(js)
                with h5py.File(js[last], "r") as f:
                    ro = _rollout(f["rollout"])
                    rms = f["rms"][()]
                ros = [_Done(float(r)) for r in rms[:last]] + [ro]
            out[pt.index] = ros
        return out

    # ------------------------------------------------------------------ open
    def __enter__(self) -> "SweepWriter":
        self.folder.mkdir()
        journal.fsync_dir(self.folder.parent)
        journal.atomic_json(
            self.folder / "meta.json",
            {
                "kind": "sweep",
                "target": str(self.path),
                "created_utc": self.created or _now(),
                "base_text": self.sweep.base.text,
                "sweep_text": self.sweep.text,
                "reference_sha256": self._reference_sha256(),
            },
        )
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is not None and self.final_path is None and self.folder.exists():
            self.abort("interrupted" if exc_type is KeyboardInterrupt else f"{exc_type.__name__}: {exc}")
        journal.release(self.folder)

    # ------------------------------------------------------------------ table
    def _id(self, index: int) -> str:
        return f"{index:0{self.width}d}"

    def _row(self, g: h5py.Group) -> np.ndarray:
        row = np.zeros(1, dtype=self.dtype)
        params = json.loads(g.attrs["params"])
        for a in self.sweep.axis_names:
            v = params[a]
            row[a] = _cell_text(v) if self.dtype[a].kind == "O" else v
        for name in ROW_ATTRS:
            v = g.attrs[name]
            row[name] = v.decode() if isinstance(v, bytes) else v
        return row

    def _new_table(self, f: h5py.File, ids: list[str]) -> None:
        rows = np.concatenate([self._row(f["points"][i]) for i in ids]) if ids else np.zeros(0, dtype=self.dtype)
        t = f.create_dataset("table", data=rows, maxshape=(None,), chunks=(64,), dtype=self.dtype)
        t.attrs["axes"] = json.dumps(self.sweep.axis_names)
        t.attrs["kappa"] = float(self.sweep.base.config.controller.kappa)
        t.attrs["tol"] = float(self.sweep.spec.tol)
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
        keys = {pt.key for pt in self.sweep.points}
        for p in sorted(self.folder.glob("point_*.h5")) if self.folder.exists() else ():
            try:
                with h5py.File(p, "r") as f:
                    key = str(f["point"].attrs["params_key"])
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
            trials[key] = (max(js) + 1) if self.sweep.spec.store != "all" else _prefix(js)
        for p in self.folder.glob("trial_*.h5") if self.folder.exists() else ():
            try:
                with h5py.File(p, "r") as f:
                    key, j = str(f.attrs["params_key"]), int(f.attrs["j"])
            except Exception:
                continue
            if key not in self.done:
                trials[key] = max(trials.get(key, 0), j + 1)
        trials = {k: v for k, v in trials.items() if k not in self.done and v > 0}
        return len(self.done), sum(trials.values()), len(trials)

    # ------------------------------------------------------------------ closing
    def _assemble(self, status: str, message: str) -> None:
        sw = self.sweep
        opened: dict[Path, h5py.File] = {}
        try:
            with h5py.File(self.tmp, "w") as f:
                a = f.attrs
                a["kind"] = "sweep"
                a["name"] = sw.name
                a["ilcrun_version"] = __version__
                a["schema_version"] = SCHEMA_VERSION
                a["created_utc"] = self.created or _now()
                import pinocchio as pin

                a["pinocchio_version"] = pin.__version__
                if self.source is not None:
                    a["resumed_utc"] = _now()
                _text(f, "config", sw.base.text)
                a["reference_sha256"] = self._reference_sha256()  # '' unless the base reads a reference file
                _text(f, "sweep", sw.text)
                pts = f.create_group("points")
                ids = []
                for pt in sw.points:
                    if pt.key not in self.done:
                        continue
                    file, grp = self.done[pt.key]
                    gid = self._id(pt.index)
                    if grp == "point":  # a piece: opened, copied, closed (a sweep may have many thousands)
                        with h5py.File(file, "r") as src:
                            src.copy(src[grp], pts, name=gid)
                    else:  # a point of an earlier sweep file: that file stays open for its other points
                        if file not in opened:
                            opened[file] = h5py.File(file, "r", locking=False)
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
        missing = len(self.sweep.points) - len(self.done)
        self._assemble(
            "complete" if missing == 0 else "incomplete", "" if missing == 0 else f"{missing} points missing"
        )
        ok = journal.place(self.tmp, self.path, force=self.force, own=self.own, protect=self.protect)
        self.final_path = self.path if ok else self.tmp
        self.refused = not ok
        self._cleanup(merged=ok)
        if not ok:
            raise journal.PlacementRefused(journal.refused_message(self.path, self.tmp, "sweep"), self.tmp)
        return self.path


def _rollout(g: h5py.Group):
    """The simulation's rollout of a trial piece (the lazy import of the loop that the run writer's
    rollout_from_group made; the writer is given the rollout type instead in a later step)."""
    from ilcrun.loop.closed_loop import Rollout

    return Rollout(**rollout_fields(g))


def _prefix(js: dict) -> int:
    n = 0
    while n in js:
        n += 1
    return n


def _check_resumable(path: Path) -> None:
    """The finished points of a file to resume are readable and complete (one line naming the damaged member)."""
    from ilcrun.results.check import DamagedFileError, check_sweep_file

    try:
        with h5py.File(path, "r", locking=False) as f:
            check_sweep_file(f, str(path), finished_only=True)
    except DamagedFileError as exc:
        raise ConfigError(
            f"{exc} (--resume cannot continue from it; use --force to start over or -o for another file)"
        ) from None
    except OSError as exc:
        raise ConfigError(
            f"{path}: --resume: not a readable sweep result file ({' '.join(str(exc).split())[:160]})"
        ) from None


def _text(group: h5py.Group, name: str, text: str) -> None:
    group.create_dataset(name, data=text, dtype=h5py.string_dtype("utf-8"))


def _now() -> str:
    return _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds")


# --------------------------------------------------------------------------- reading


def read_table(path: str | Path) -> tuple[np.ndarray, dict]:
    """The /table rows (structured array) and its attributes."""
    with h5py.File(path, "r") as f:
        t = f["table"]
        return t[()], {k: t.attrs[k] for k in t.attrs}
