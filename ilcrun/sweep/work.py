"""Work units of a sweep: chunks of points (with the URDF text, so that a remote worker needs only ilcrun), and
:func:`run_chunk`, which simulates one chunk as lockstep lanes (:mod:`ilcrun.experiment.batch`) and returns point
records."""

from __future__ import annotations

import copy
import hashlib
import json
import math
import os
import tempfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

import numpy as np

from ilcrun.config import LoadedConfig, apply_override, validate_raw
from ilcrun.errors import IlcrunError
from ilcrun.results.sweep_writer import write_point_piece, write_trial_pieces
from ilcrun.sweep.spec import Point, Sweep

# --------------------------------------------------------------------------- work units


@dataclass
class Chunk:
    """A picklable unit of work: points that share one lockstep batch. Needs only ilcrun where it runs."""

    base_raw: dict
    base_text: str
    base_path: str
    urdf: dict[str, str]
    points: list[Point]
    store: str
    tol: float
    threads: int = 1
    journal: str | None = None          # run folder the worker writes its pieces into (None: the client does)
    owner: int = 0                      # pid of the sweep that owns the run folder (a worker stops when it is gone)
    starts: dict = field(default_factory=dict)  # point index -> finished trials of an interrupted sweep to continue
    files: dict = field(default_factory=dict)   # the URDFs and reference files: see Sweep.files


def make_chunks(sweep: Sweep, points: list[Point], size: int, threads: int = 1, journal_dir: str | None = None,
                starts: dict | None = None) -> list[Chunk]:
    """Split ``points`` (grouped by batch key, in sweep order within a group) into chunks of at most ``size``."""
    groups: dict[str, list[Point]] = {}
    for pt in points:
        groups.setdefault(pt.batch_key, []).append(pt)
    out = []
    for pts in groups.values():
        n = max(1, math.ceil(len(pts) / max(1, size)))
        k = math.ceil(len(pts) / n)  # even chunk sizes
        for s in range(0, len(pts), k):
            part = pts[s:s + k]
            out.append(Chunk(sweep.base_raw, sweep.base.text, str(sweep.base.path), sweep.urdf, part,
                             sweep.spec.store, float(sweep.spec.tol), threads, journal=journal_dir,
                             owner=os.getpid() if journal_dir else 0,
                             starts={pt.index: starts[pt.index] for pt in part if starts and pt.index in starts},
                             files=dict(sweep.files)))
    return out


def _shipped(chunk: Chunk, key: str, what: str) -> Path | None:
    """The file of ``key`` (``robot.urdf=<name>``, ``reference.path=<path>``) as this worker should read it: the
    client's path when it is here with the client's bytes (by sha256), else the bytes shipped with the chunk, checked
    against their sha256 and written once to a temp file named by the hash; None when the chunk carries no such file
    (the point's own error then names it)."""
    got = chunk.files.get(key)
    if got is None:
        return None
    digest, data, where = got
    try:
        if hashlib.sha256(Path(where).read_bytes()).hexdigest() == digest:
            return Path(where)
    except OSError:
        pass
    if hashlib.sha256(data).hexdigest() != digest:
        raise IlcrunError(f"{where}: the {what} bytes shipped to this worker do not match their sha256 {digest}")
    target = Path(tempfile.gettempdir()) / f"ilcrun-{what}-{digest[:16]}{Path(where).suffix}"
    try:
        ok = hashlib.sha256(target.read_bytes()).hexdigest() == digest
    except OSError:
        ok = False
    if not ok:
        tmp = target.with_name(f".{target.name}.{os.getpid()}.tmp")
        tmp.write_bytes(data)
        os.replace(tmp, target)
    return target


def _materialize_files(raw: dict, chunk: Chunk, base_dir: Path) -> None:
    """A point's robot.urdf and file reference.path on a worker that may not see the client's disk: the client's
    bytes, checked by sha256 (:func:`_shipped`)."""
    from ilcrun.reference.base import resolve_reference_path

    robot = raw.get("robot")
    if isinstance(robot, dict) and isinstance(robot.get("urdf"), str):
        p = _shipped(chunk, f"robot.urdf={robot['urdf']}", "urdf")
        if p is not None:
            robot["urdf"] = str(p)
    ref = raw.get("reference")
    if isinstance(ref, dict) and ref.get("kind") == "file" and isinstance(ref.get("path"), str):
        p = _shipped(chunk, f"reference.path={resolve_reference_path(ref['path'], base_dir)}", "reference")
        if p is not None:
            ref["path"] = str(p)


def _materialize_urdf(raw: dict, chunk: Chunk, base_dir: Path) -> None:
    """On a worker that does not see the URDF file where the client did, write the shipped text to a temp file."""
    from ilcrun.model.arm import resolve_urdf

    spec = raw.get("robot", {}).get("urdf")
    if not isinstance(spec, str):
        return
    try:
        p = str(resolve_urdf(spec, base_dir))
        if p in chunk.urdf and Path(p).read_text() == chunk.urdf[p]:
            return
    except (IlcrunError, OSError):
        pass
    texts = list(chunk.urdf.values())
    if len(texts) != 1:
        return  # several robots: leave the paths as they are (the error will name the missing file)
    h = hashlib.sha1(texts[0].encode()).hexdigest()[:16]
    target = Path(tempfile.gettempdir()) / f"ilcrun-urdf-{h}.urdf"
    if not target.exists():
        tmp = target.with_suffix(f".{os.getpid()}.tmp")
        tmp.write_text(texts[0])
        os.replace(tmp, target)
    raw["robot"]["urdf"] = str(target)


def point_summary(exp, result, tol: float) -> dict:
    """The table fields of one finished point (stability from ilcrun.analysis.stability when it is there)."""
    rms = np.array([r.rms for r in result.iterations], dtype=float)
    below = np.flatnonzero(rms <= tol)
    rec = dict(status=result.status if result.status in ("complete", "diverged", "unsafe") else "error",
               message=result.message, rms=rms, iterations_done=len(result.iterations),
               final_rms=float(rms[-1]) if len(rms) else float("nan"),
               evaluation_rms=float(result.evaluation.rms) if result.evaluation is not None else float("nan"),
               iterations_to_tol=int(below[0]) if len(below) else -1,
               stable=False, stiffness_distance=float("nan"), stability_note="")
    try:
        from ilcrun.analysis.stability import analyze
    except ImportError as exc:
        rec["stability_note"] = f"ilcrun.analysis.stability not available ({exc.__class__.__name__}: {exc})"
        return rec
    try:
        rep = analyze(exp.problem, result)
        rec["stable"] = bool(rep.stable_closed)
        rec["stiffness_distance"] = float(rep.stiffness_distance)
    except Exception as exc:  # a report that cannot be made is recorded, not fatal for the sweep
        rec["stability_note"] = f"stability report failed: {exc.__class__.__name__}: {exc}"
    return rec


def point_coordinates(exp) -> dict:
    """The names a point group of the sweep file carries as coordinates (joints, inputs, outputs) and the units of q
    and y (attrs ``joint_units``, ``output``)."""
    from ilcrun.results.describe import output_names
    from ilcrun.results.run_writer import joint_units

    desc = exp.output.describe()
    return dict(joint_names=list(exp.plant.joint_names), actuated=list(exp.plant.actuated),
                output_names=output_names(desc, int(exp.y_d.shape[1])), output=json.dumps(desc),
                joint_units=json.dumps(joint_units(exp.plant)))


def run_chunk(chunk: Chunk, progress: Callable[[float], None] | None = None) -> list[dict]:
    """Simulate the chunk's points in lockstep and return one record per point (what the writer stores)."""
    from ilcrun.experiment.batch import run_batch
    from ilcrun.experiment.experiment import Experiment

    base_path = Path(chunk.base_path)
    exps = []
    for pt in chunk.points:
        raw = copy.deepcopy(chunk.base_raw)
        for ov in pt.overrides:
            apply_override(raw, ov, f"point {pt.index}")
        if chunk.files:
            _materialize_files(raw, chunk, base_path.parent)
        else:  # a chunk of an older client: the URDF text only
            _materialize_urdf(raw, chunk, base_path.parent)
        cfg = validate_raw(raw, f"point {pt.index}")
        exps.append(Experiment(LoadedConfig(cfg, base_path, chunk.base_text, raw)))
    records: list[dict | None] = [None] * len(exps)
    total = [e.cfg.iterations + (1 if e.cfg.evaluation else 0) for e in exps]
    starts = [chunk.starts.get(pt.index) for pt in chunk.points]
    for st, e in zip(starts, exps):
        for ro in st or ():
            if getattr(ro, "y_d", False) is None:
                ro.y_d = e.y_d
    done_frac = [min(1.0, len(st or ()) / max(1, t)) for st, t in zip(starts, total)]
    folder = Path(chunk.journal) if chunk.journal else None
    rms_hist = [[float(r.rms) for r in st or ()] for st in starts]

    def owner_gone() -> bool:
        return bool(chunk.owner) and os.getpid() != chunk.owner and os.getppid() != chunk.owner

    pending: dict[int, tuple] = {}  # this round's finished trials, written together at the end of the round

    def on_rollout(i, kind, j, ro):
        if owner_gone():  # the sweep was killed: a worker of a dead sweep must not write into its folder any more
            os._exit(3)
        if kind != "iteration":
            return
        rms_hist[i].append(float(ro.rms))
        if folder is None or ro.diverged:
            return
        pending[i] = (chunk.points[i], j, ro, list(rms_hist[i]))

    def on_done(i, result, wall):
        pt = chunk.points[i]
        rec = point_summary(exps[i], result, chunk.tol)
        rec.update(index=pt.index, params=pt.params, key=pt.key, wall_s=float(wall),
                   config_resolved=exps[i].loaded.resolved_json(), kappa=float(exps[i].cfg.controller.kappa))
        rec.update(point_coordinates(exps[i]))
        ros: list[tuple[str, Any]] = []
        if chunk.store in ("last", "all") and result.iterations:
            its = list(enumerate(result.iterations))
            for j, ro in (its if chunk.store == "all" else its[-1:]):
                ros.append((f"iterations/{j:04d}", ro))
        if chunk.store in ("last", "all") and result.evaluation is not None:
            ros.append(("evaluation", result.evaluation))
        rec["rollouts"] = ros
        if folder is not None:
            if owner_gone():
                os._exit(3)
            pending.pop(i, None)  # the point's piece holds it
            rec["piece"] = str(write_point_piece(folder, rec))
            rec["rollouts"] = []  # they are in the piece
            for p in folder.glob(f"trial_{pt.index:06d}_*.h5"):
                p.unlink(missing_ok=True)
        records[i] = rec

    def on_round(active, finished):
        if pending:
            assert folder is not None  # trials are only kept pending with a folder to write them to
            write_trial_pieces(folder, list(pending.values()), keep_previous=chunk.store == "all")
            pending.clear()
        if progress is None:
            return
        delta = 0.0
        for i in active:
            step = 1.0 if i in finished else 1.0 / total[i]
            new = min(1.0, done_frac[i] + step) if i not in finished else 1.0
            delta += new - done_frac[i]
            done_frac[i] = new
        progress(delta)

    run_batch(exps, threads=chunk.threads, on_done=on_done, on_round=on_round, on_rollout=on_rollout,
              start=starts if any(starts) else None)
    return [r for r in records if r is not None]
