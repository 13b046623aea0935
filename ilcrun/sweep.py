"""Parameter sweeps: a sweep file -> validated points -> lockstep batches -> one HDF5 file with a result table.

Sweep file (YAML, unknown keys rejected)::

    base: ../two_link.yaml                 # experiment config, relative to this file (or absolute)
    axes:                                  # dotted paths, as `ilcrun run --set` takes them
      controller.feedback.scale: {start: -0.9, stop: -0.1, num: 5}          # linear (default) or scale: log
      controller.epsilon: [0.5, 0.9]
    mode: grid                             # grid (full product, first axis slowest) or zip
    store: summary                         # summary | last | all
    tol: 0.002                             # RMS tolerance [rad] for iterations_to_tol

Every point is built (config validated, :class:`~ilcrun.experiment.Experiment` constructed) before
any simulation starts; a bad axis value is reported as ``FILE: axes.<path> = VALUE: what is allowed``.

Points are simulated by :func:`run_chunk` (one lockstep batch of :mod:`ilcrun.batch` per chunk), locally
or on Dask workers (:mod:`ilcrun.executors`); every finished point, and the latest finished trial of every
unfinished point, is a durable piece of the sweep's run folder as soon as it is done (:class:`SweepWriter`,
:mod:`ilcrun.journal`), so an interrupted sweep keeps every finished trial and ``--resume`` completes it.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from .executors import Executor

import copy
import datetime as _dt
import difflib
import hashlib
import itertools
import json
import math
import os
import tempfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Iterable, Literal

import h5py
import numpy as np
import yaml
from pydantic import BaseModel, ConfigDict, Field, ValidationError

from . import SCHEMA_VERSION, __version__
from .config import (ExperimentConfig, LoadedConfig, Num, _REFERENCE_KIND_OF, _field_names, apply_override, format_validation_error,
                     load_config, parse_yaml, read_text_file, validate_raw)
from .errors import ConfigError, IlcrunError, OutputExistsError
from . import journal
from .results.names import STATUS_LEN


# --------------------------------------------------------------------------- the sweep file


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", validate_default=True)


class RangeAxis(_Strict):
    """``num`` values from ``start`` to ``stop`` (both included), evenly spaced (linear) or geometrically (log)."""

    start: Num
    stop: Num
    num: int = Field(ge=1, le=100000)
    scale: Literal["linear", "log"] = "linear"

    def values(self) -> list[float]:
        if self.scale == "log":
            if not (self.start > 0 and self.stop > 0) and not (self.start < 0 and self.stop < 0):
                raise ValueError(f"scale: log needs start and stop of the same sign and non-zero, got {self.start:g}, {self.stop:g}")
            v = np.geomspace(self.start, self.stop, self.num)
        else:
            v = np.linspace(self.start, self.stop, self.num)
        return [float(x) for x in v]


class SweepSpec(_Strict):
    base: str = Field(description="Experiment config: a path relative to the sweep file, or absolute.")
    axes: dict[str, Any] = Field(min_length=1, description="Dotted config path -> list of values or {start, stop, num, scale}.")
    mode: Literal["grid", "zip"] = Field(default="grid", description="grid: full product (first axis slowest); zip: axes side by side.")
    store: Literal["summary", "last", "all"] = Field(default="summary", description="What each point keeps: rms per iteration; "
                                                     "+ last iteration and evaluation; + every iteration.")
    tol: Num = Field(default=0.002, gt=0, description="RMS tolerance [rad] for iterations_to_tol.")


@dataclass
class Point:
    index: int
    params: dict[str, Any]                 # axis path -> value, in axis order
    overrides: list[str]                   # `key.path=value` assignments (apply_override)
    config_resolved: str = ""
    kappa: float = float("nan")
    batch_key: str = ""
    work: int = 0                          # point-samples to simulate: rollouts x samples per rollout

    @property
    def key(self) -> str:
        return params_key(self.params)


def params_key(params: dict) -> str:
    """Canonical text of a point's parameter values (floats exactly, via repr): the identity used by --resume."""
    return json.dumps(params, sort_keys=True, default=str)


def _value_text(v: Any) -> str:
    """YAML text that parses back to exactly ``v`` (floats included)."""
    return yaml.safe_dump(v, default_flow_style=True, width=10**9).strip().removesuffix("...").strip()


def _fmt(v: Any) -> str:
    s = json.dumps(v, default=str)
    return s if len(s) <= 80 else s[:77] + "..."


@dataclass
class Sweep:
    path: Path
    text: str
    spec: SweepSpec
    base: LoadedConfig
    base_raw: dict
    axes: dict[str, list[Any]]
    points: list[Point] = field(default_factory=list)
    urdf: dict[str, str] = field(default_factory=dict)  # resolved URDF path -> text, for workers elsewhere

    @property
    def name(self) -> str:
        return self.path.stem

    @property
    def axis_names(self) -> list[str]:
        return list(self.axes)


def _first_error(err: ValidationError, source: str, axis: str, value: Any) -> str:
    """``FILE: axes.<axis> = VALUE: what is allowed`` for a validation error caused by one axis value."""
    e = err.errors()[0]
    loc = tuple(x for x in e["loc"] if not (isinstance(x, str) and x.startswith("function-")))
    path = ".".join(str(x) for x in loc)
    msg = e["msg"].removeprefix("Value error, ")
    if e["type"] == "extra_forbidden":
        names = _field_names(ExperimentConfig, loc, _REFERENCE_KIND_OF.get(id(err)))
        close = difflib.get_close_matches(str(loc[-1]), names, n=1)
        hint = f"; did you mean '{close[0]}'?" if close else ""
        msg = f"'{path}' is not a config field{hint} (allowed at that level: {', '.join(names)})"
    elif e["type"] == "missing":
        msg = f"{path}: required field is missing"
    elif path and path != axis:
        msg = f"{path} = {_fmt(e.get('input'))}: {msg}"
    return f"{source}: axes.{axis} = {_fmt(value)}: {msg}"


def _build(base_raw: dict, base: LoadedConfig, overrides: list[str], source: str):
    raw = copy.deepcopy(base_raw)
    for ov in overrides:
        apply_override(raw, ov, source)
    cfg = ExperimentConfig.model_validate(raw)
    return LoadedConfig(cfg, base.path, base.text, raw)


def _build_override_only(base_raw: dict, ov: str, source: str) -> None:
    apply_override(copy.deepcopy(base_raw), ov, source)


def _point_error(err: ValidationError, source: str, params: dict, where: str, i: int, base_raw: dict, base) -> str:
    """Name the axis responsible for a point's validation error when one can be found."""
    e = err.errors()[0]
    path = ".".join(str(x) for x in e["loc"] if not (isinstance(x, str) and x.startswith("function-")))
    for a, v in params.items():  # the error is at (or inside, or above) an axis path
        if path and (path == a or path.startswith(a + ".") or a.startswith(path + ".")):
            return _first_error(err, source, a, v)
    for a, v in params.items():  # one value alone on the base fails in the same way
        try:
            _build(base_raw, base, [f"{a}={_value_text(v)}"], source)
        except ValidationError as err1:
            e1 = err1.errors()[0]
            if e1["msg"] == e["msg"] and e1["loc"] == e["loc"]:
                return _first_error(err1, source, a, v)
    return format_validation_error(err, f"{source}: point {i} ({where})")


def _point_exc(exc: Exception, source: str, params: dict, where: str, i: int) -> str:
    msg = str(exc)
    hits = [a for a in params if msg.startswith(a) or f" {a}" in msg or f"{a}." in msg or f"{a} " in msg]
    if len(hits) == 1:
        return f"{source}: axes.{hits[0]} = {_fmt(params[hits[0]])}: {msg}"
    return f"{source}: point {i} ({where}): {msg}"


def load_sweep(path: str | Path, build: bool = True, max_work: float | None = None,
               on_validated: Callable[[int, int], None] | None = None) -> Sweep:
    """Read and validate a sweep file and EVERY point of it (ConfigError with one line on the first problem).

    The total work (simulated samples of every point, each counted at least ``MIN_POINT_WORK``) is bounded by
    ``max_work`` (default ``ilcrun.config.MAX_WORK``), checked before the points are built when the axes leave the
    work per point unchanged, else as they are built. ``on_validated(done, total)`` is called after each point."""
    p = Path(path)
    source = str(path)
    text = read_text_file(p)
    raw = parse_yaml(text, source)
    if not isinstance(raw, dict):
        raise ConfigError(f"{source}: a sweep file must be a YAML mapping with base, axes (and mode, store, tol)")
    try:
        spec = SweepSpec.model_validate(raw)
    except ValidationError as err:
        raise ConfigError(format_validation_error(err, source, SweepSpec)) from None
    base_path = Path(spec.base)
    if not base_path.is_absolute():
        base_path = p.resolve().parent / base_path
    if not base_path.is_file():
        raise ConfigError(f"{source}: base = {spec.base!r}: file not found ({base_path})")
    base = load_config(base_path)
    base_raw = copy.deepcopy(parse_yaml(base.text, str(base_path)) or {})

    axes: dict[str, list[Any]] = {}
    for name, val in spec.axes.items():
        parts = str(name).split(".")
        if not name or any(not x.strip() for x in parts) or "=" in name:
            raise ConfigError(f"{source}: axes.{name}: not a dotted config path (e.g. controller.feedback.scale)")
        if isinstance(val, list):
            if not val:
                raise ConfigError(f"{source}: axes.{name} = []: needs at least one value")
            axes[name] = list(val)
        elif isinstance(val, dict):
            try:
                rng = RangeAxis.model_validate(val)
                axes[name] = rng.values()
            except ValidationError as err:
                e = err.errors()[0]
                loc = ".".join(str(x) for x in e["loc"])
                if e["type"] == "extra_forbidden":
                    raise ConfigError(f"{source}: axes.{name}.{loc}: unknown key of a range (allowed: start, stop, num, scale)") from None
                if e["type"] == "missing":
                    raise ConfigError(f"{source}: axes.{name}.{loc}: required field of a range is missing (start, stop, num)") from None
                raise ConfigError(f"{source}: axes.{name}.{loc} = {_fmt(e.get('input'))}: {e['msg'].removeprefix('Value error, ')}") from None
            except ValueError as exc:
                raise ConfigError(f"{source}: axes.{name} = {_fmt(val)}: {exc}") from None
        else:
            raise ConfigError(f"{source}: axes.{name} = {_fmt(val)}: must be a list of values or a range "
                              "{start, stop, num, scale: linear|log}")
    names = list(axes)
    for a in names:
        for b in names:
            if a != b and b.startswith(a + "."):
                raise ConfigError(f"{source}: axes.{b}: overlaps axes.{a} (one path inside the other)")
    if spec.mode == "zip":
        lens = {a: len(v) for a, v in axes.items()}
        if len(set(lens.values())) > 1:
            raise ConfigError(f"{source}: axes: mode zip needs axes of equal length, got "
                              + ", ".join(f"{a}: {n}" for a, n in lens.items()))

    sw = Sweep(path=p.resolve(), text=text, spec=spec, base=base, base_raw=base_raw, axes=axes)
    from .batch import batch_key
    from .config import MIN_POINT_WORK, check_work, run_work
    from .experiment import Experiment

    n_points = math.prod(len(v) for v in axes.values()) if spec.mode == "grid" else len(next(iter(axes.values())))
    work_axes = [a for a in names if a.split(".")[0] in ("iterations", "horizon", "dt", "evaluation")]
    per_point = MIN_POINT_WORK if work_axes else max(MIN_POINT_WORK, run_work(base.config))
    check_work(n_points * per_point, max_work, source,
               f"{n_points} points x {per_point} samples" + (" (at least)" if work_axes else ""))
    total_work = 0

    combos = itertools.product(*axes.values()) if spec.mode == "grid" else zip(*axes.values())
    seen: dict[str, int] = {}
    for i, combo in enumerate(combos):
        params = dict(zip(names, combo))
        ovs = [f"{a}={_value_text(v)}" for a, v in params.items()]
        where = ", ".join(f"{a}={_fmt(v)}" for a, v in params.items())
        pt = Point(index=i, params=params, overrides=ovs)
        if pt.key in seen:
            raise ConfigError(f"{source}: axes: point {i} ({where}) repeats point {seen[pt.key]}")
        seen[pt.key] = i
        try:
            for a, ov in zip(names, ovs):
                _build_override_only(base_raw, ov, f"{source}: axes.{a} = {_fmt(params[a])}")
            lc = _build(base_raw, base, ovs, f"{source}: point {i}")
        except ValidationError as err:
            raise ConfigError(_point_error(err, source, params, where, i, base_raw, base)) from None
        if lc.config.controller.gain_rule == "kappa" and "controller.feedback.scale" in params:
            raise ConfigError(f"{source}: axes.controller.feedback.scale = {_fmt(params['controller.feedback.scale'])}: "
                              "has no effect, this point uses controller.gain_rule: kappa (which chooses the scale); "
                              "add the axis controller.gain_rule: [paper] to sweep the scale")
        if build:
            try:
                exp = Experiment(lc)
            except IlcrunError as exc:
                raise ConfigError(_point_exc(exc, source, params, where, i)) from None
        pt.config_resolved = lc.resolved_json()
        pt.kappa = float(lc.config.controller.kappa)
        pt.work = run_work(lc.config)
        total_work += max(MIN_POINT_WORK, pt.work)
        check_work(total_work, max_work, source, f"the work of points 0 .. {i} (of {n_points})")
        if build:
            pt.batch_key = hashlib.sha1(repr(batch_key(exp)).encode()).hexdigest()
            sw.urdf.setdefault(_urdf_path(lc), exp.plant.urdf_text)
        sw.points.append(pt)
        if on_validated is not None:
            on_validated(i + 1, n_points)
    return sw


def _urdf_path(lc: LoadedConfig) -> str:
    from .model import resolve_urdf

    return str(resolve_urdf(lc.config.robot.urdf, lc.base_dir))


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
                             starts={pt.index: starts[pt.index] for pt in part if starts and pt.index in starts}))
    return out


def _materialize_urdf(raw: dict, chunk: Chunk, base_dir: Path) -> None:
    """On a worker that does not see the URDF file where the client did, write the shipped text to a temp file."""
    from .model import resolve_urdf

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
    """The table fields of one finished point (stability from ilcrun.stability when it is there)."""
    rms = np.array([r.rms for r in result.iterations], dtype=float)
    below = np.flatnonzero(rms <= tol)
    rec = dict(status=result.status if result.status in ("complete", "diverged") else "error",
               message=result.message, rms=rms, iterations_done=len(result.iterations),
               final_rms=float(rms[-1]) if len(rms) else float("nan"),
               evaluation_rms=float(result.evaluation.rms) if result.evaluation is not None else float("nan"),
               iterations_to_tol=int(below[0]) if len(below) else -1,
               stable=False, stiffness_distance=float("nan"), stability_note="")
    try:
        from .stability import analyze
    except ImportError as exc:
        rec["stability_note"] = f"ilcrun.stability not available ({exc.__class__.__name__}: {exc})"
        return rec
    try:
        rep = analyze(exp, result)
        rec["stable"] = bool(rep.stable_closed)
        rec["stiffness_distance"] = float(rep.stiffness_distance)
    except Exception as exc:  # a report that cannot be made is recorded, not fatal for the sweep
        rec["stability_note"] = f"stability report failed: {exc.__class__.__name__}: {exc}"
    return rec


def point_coordinates(exp) -> dict:
    """The names a point group of the sweep file carries as coordinates (joints, inputs, outputs) and the units of q
    and y (attrs ``joint_units``, ``output``)."""
    from .results.describe import output_names
    from .results.run_writer import joint_units

    desc = exp.output.describe()
    return dict(joint_names=list(exp.plant.joint_names), actuated=list(exp.plant.actuated),
                output_names=output_names(desc, int(exp.y_d.shape[1])), output=json.dumps(desc),
                joint_units=json.dumps(joint_units(exp.plant)))


def run_chunk(chunk: Chunk, progress: Callable[[float], None] | None = None) -> list[dict]:
    """Simulate the chunk's points in lockstep and return one record per point (what the writer stores)."""
    from .batch import run_batch
    from .experiment import Experiment

    base_path = Path(chunk.base_path)
    exps = []
    for pt in chunk.points:
        raw = copy.deepcopy(chunk.base_raw)
        for ov in pt.overrides:
            apply_override(raw, ov, f"point {pt.index}")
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


# --------------------------------------------------------------------------- the sweep file's writer
# (moved to ilcrun.results.sweep_writer, the file format's owner; the names stay importable from here)
from .results.sweep_writer import (  # noqa: E402,F401
    ROW_ATTRS, TABLE_FIELDS, SweepWriter, read_table, write_point_group, write_point_piece, write_trial_pieces)
from .results.readers import best_points  # noqa: E402,F401


# --------------------------------------------------------------------------- orchestration


def default_chunk_size(n_points: int, workers: int) -> int:
    """One chunk per worker (the widest batches amortise the per-step Python best), at most 64 points each."""
    return max(1, min(64, math.ceil(n_points / max(1, workers))))


def run_sweep(sweep: Sweep, writer: SweepWriter, executor: Executor, chunk_size: int | None = None, threads: int = 1,
              on_point: Callable[[dict], None] | None = None, on_progress: Callable[[float], None] | None = None) -> Path:
    """Simulate every point not yet in the writer's file and write them as they finish."""
    todo = [pt for pt in sweep.points if pt.key not in writer.done]
    workers = executor.workers_for(sum(pt.work for pt in todo))
    size = chunk_size or default_chunk_size(len(todo), workers)
    shares_disk = executor.shares_disk  # local workers write their pieces into the run folder
    chunks = make_chunks(sweep, todo, size, threads, journal_dir=str(writer.folder) if shares_disk else None,
                         starts=writer.starts_for(todo))
    for rec in executor.run(chunks, on_progress):
        writer.add(rec)
        if on_point:
            on_point(rec)
    return writer.finish()
