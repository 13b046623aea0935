"""What an existing sweep file, and what dead sweeps of the same target left, may be resumed from (``ilcrun sweep
--resume``), and the sweep's writer built from a :class:`~ilcrun.sweep.spec.Sweep`.

The policy is the sweep's: a file or run folder is taken over only when its base config text is the sweep's (and
its reference and URDF files have the same content), every finished point of it is a point of this
sweep, and its finished points are readable and whole (else one ConfigError line saying why and what to do). The
writer (:class:`ilcrun.results.sweep_writer.SweepWriter`) receives the outcome as plain data
(:class:`~ilcrun.results.sweep_writer.Resumable`) and the sweep as a :class:`~ilcrun.results.sweep_writer.SweepPlan`;
the files are read through :mod:`ilcrun.results.readers`.
"""

from __future__ import annotations

import hashlib
from pathlib import Path

from ilcrun.config import FileReference
from ilcrun.errors import ConfigError
from ilcrun.loop.rollout import Rollout
from ilcrun.reference.base import resolve_reference_path
from ilcrun.results import durable as journal
from ilcrun.results import sweep_writer as results_sweep
from ilcrun.results.check import DamagedFileError
from ilcrun.results.sweep_readers import (
    check_sweep_resumable,
    finished_points,
    read_point_piece,
    read_stored_sweep,
    read_trial_piece,
)
from ilcrun.results.sweep_writer import Resumable, SweepPlan
from ilcrun.sweep.spec import Sweep


def reference_sha256(sweep: Sweep) -> str:
    """sha256 of the base config's reference file (``kind: file``; '' otherwise or when it cannot be read: the
    run itself then says why). When the points read other reference files (an axis reference.path), the sha256 of
    the lines ``<path> <sha256>`` of every one, sorted, so that an edit of any of them is seen by --resume."""
    ref = sweep.base.config.reference
    others = dict(sweep.reference_files)
    if ref.kind == "file":
        assert isinstance(ref, FileReference)
        others.pop(str(resolve_reference_path(ref.path, sweep.base.base_dir)), None)
    if others:
        return _digest(sweep.reference_files)
    if ref.kind != "file":
        return ""
    assert isinstance(ref, FileReference)  # the kind tag selects the member
    try:
        path = resolve_reference_path(ref.path, sweep.base.base_dir)
        return hashlib.sha256(path.read_bytes()).hexdigest()
    except OSError:
        return ""


def urdf_sha256(sweep: Sweep) -> str:
    """sha256 of the lines ``<path> <sha256>`` of every URDF file the points read (resolved path, sorted): an edit
    of any of them is seen by --resume ('' when none could be read)."""
    return _digest(sweep.urdf_files) if sweep.urdf_files else ""


def _digest(files: dict[str, str]) -> str:
    """sha256 of the lines ``<path> <sha256>`` of ``files`` (path -> sha256), sorted by path."""
    return hashlib.sha256("".join(f"{p} {h}\n" for p, h in sorted(files.items())).encode()).hexdigest()


def plan_of(sweep: Sweep) -> SweepPlan:
    """What the sweep writer needs of ``sweep``, as plain data."""
    assert sweep.base.path is not None  # the base config is loaded from its file
    return SweepPlan(name=sweep.name, text=sweep.text, base_text=sweep.base.text, sweep_path=sweep.path,
                     base_path=sweep.base.path, axis_names=list(sweep.axis_names), points=list(sweep.points),
                     store=sweep.spec.store, tol=float(sweep.spec.tol),
                     kappa=float(sweep.base.config.controller.kappa),
                     reference_sha256=lambda: reference_sha256(sweep), urdf_sha256=lambda: urdf_sha256(sweep))


def _not_in_sweep(sweep: Sweep, where, gid, params) -> ConfigError:
    return ConfigError(f"{where}: --resume: point {gid} ({params}) is not a point of {sweep.path.name}; "
                       "use --force to start over or -o for another file")


def _reference_changed(sweep: Sweep, where, stored) -> ConfigError | None:
    if stored is None or str(stored) == reference_sha256(sweep):
        return None  # a file of an older version has no reference_sha256: not checked
    ref = sweep.base.config.reference
    if sweep.reference_files and (ref.kind != "file" or len(sweep.reference_files) > 1):
        return ConfigError(f"{where}: --resume: one of the reference files the points read (reference.path: "
                           f"{', '.join(sorted(sweep.reference_files))}) has changed since this file was written (the "
                           "sha256 of their contents differs); use --force to start over or -o for another file")
    assert isinstance(ref, FileReference)  # a stored hash that differs: the same base, reading a file
    return ConfigError(f"{where}: --resume: the reference file reference.path = "
                       f"'{ref.path}' has changed since this file was written (its "
                       "content differs); use --force to start over or -o for another file")


def _urdf_changed(sweep: Sweep, where, stored) -> ConfigError | None:
    if stored is None or str(stored) == urdf_sha256(sweep):
        return None  # a file of an older version has no urdf_sha256: not checked
    return ConfigError(f"{where}: --resume: the URDF file{'s' if len(sweep.urdf_files) > 1 else ''} the points read "
                       f"(robot.urdf: {', '.join(sorted(sweep.urdf_files)) or 'none readable'}) "
                       f"{'have' if len(sweep.urdf_files) > 1 else 'has'} changed since this file was written (the "
                       "sha256 of the contents differs): its finished points are of another arm; use --force to start "
                       "over or -o for another file")


def _changed(sweep: Sweep, where) -> ConfigError:
    return ConfigError(f"{where}: --resume: the base config {sweep.base.path} has changed since this file was "
                       "written; use --force to start over or -o for another file")


def check_resumable(path: Path) -> None:
    """The finished points of a file to resume are readable and complete (one line naming the damaged member)."""
    try:
        check_sweep_resumable(path)
    except DamagedFileError as exc:
        raise ConfigError(
            f"{exc} (--resume cannot continue from it; use --force to start over or -o for another file)"
        ) from None
    except OSError as exc:
        raise ConfigError(
            f"{path}: --resume: not a readable sweep result file ({' '.join(str(exc).split())[:160]})"
        ) from None


def gather(sweep: Sweep, path: Path) -> Resumable:
    """Finished points and trials of the existing sweep file ``path`` and of what dead sweeps of this target left,
    that this sweep may take over; one ConfigError line when something there is of another sweep or damaged."""
    got = Resumable()
    keys = {pt.key for pt in sweep.points}
    files = []
    if path.exists():
        if finished_points(path) < 0:
            raise ConfigError(f"{path}: --resume: not a readable sweep result file")
        files.append(path)
        got.own = journal.identity(path)
    files += [p for p in journal.leftover_tmp_files(path) if finished_points(p) >= 0]
    for file in files:
        check_resumable(file)
        stored = read_stored_sweep(file)
        if stored.config != sweep.base.text:
            raise _changed(sweep, file)
        err = _reference_changed(sweep, file, stored.reference_sha256) or _urdf_changed(sweep, file,
                                                                                         stored.urdf_sha256)
        if err is not None:
            raise err
        got.created = got.created or stored.created_utc or None
        for pt in stored.points:
            if not pt.done:
                continue
            if pt.key is None:
                raise ConfigError(
                    f"{file}: --resume: /points/{pt.gid} has no attribute params_key (the point's "
                    "identity); the file is damaged: use --force to start over or -o for another file"
                )
            if pt.key not in keys:
                raise _not_in_sweep(sweep, file, pt.gid, pt.params)
            got.done.setdefault(pt.key, (file, f"points/{pt.gid}"))
        if file != path:
            got.merged_files.append(file)
        got.source = got.source or file
    for d in journal.useful_leftovers(path, "*_*.h5"):
        meta = journal.read_json(d / "meta.json")
        if not meta or meta.get("kind") != "sweep":
            continue
        if meta.get("base_text") != sweep.base.text:
            raise _changed(sweep, d)
        err = _reference_changed(sweep, d, meta.get("reference_sha256")) or _urdf_changed(sweep, d,
                                                                                           meta.get("urdf_sha256"))
        if err is not None:
            raise err
        got.created = got.created or meta.get("created_utc")
        for p in sorted(d.glob("point_*.h5")):
            try:
                key, params = read_point_piece(p)
            except Exception:  # pieces are whole or absent; anything else is not ours
                continue
            if key not in keys:
                raise _not_in_sweep(sweep, d, p.stem.removeprefix("point_"), params)
            got.done.setdefault(key, (p, "point"))
        for p in sorted(d.glob("trial_*.h5")):
            try:
                key, j = read_trial_piece(p)
            except Exception:
                continue
            got.partial.setdefault(key, {})[j] = p
        got.merged_folders.append(d)
        got.source = got.source or d
    for key in list(got.partial):
        if key in got.done or key not in keys:
            del got.partial[key]
    return got


def finished_keys(sweep: Sweep, path: str | Path) -> set[str]:
    """The keys of the points that ``--resume`` onto ``path`` would take over as finished (from the file and what
    dead sweeps of it left; read only, nothing is written or moved). ``sweep`` may be loaded without building its
    points; one ConfigError line when the file is of another sweep or damaged, as the writer would say."""
    return set(gather(sweep, Path(path)).done)


class SweepWriter(results_sweep.SweepWriter):
    """The sweep's result writer for ``sweep`` (:class:`ilcrun.results.sweep_writer.SweepWriter` with this sweep's
    plan, its resume policy (:func:`gather`) when ``resume``, and the simulation's rollouts for resumed trials)."""

    def __init__(self, path: str | Path, sweep: Sweep, force: bool = False, resume: bool = False, protect=()):
        self.sweep = sweep
        super().__init__(path, plan_of(sweep), force=force,
                         gather=(lambda target: gather(sweep, target)) if resume else None, protect=protect,
                         make_rollout=Rollout)
