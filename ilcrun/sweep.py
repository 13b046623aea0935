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
from types import SimpleNamespace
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
from .storage import guard_space, prepare_folder

STATUS_LEN = 8  # complete / diverged / error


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


# --------------------------------------------------------------------------- pieces of the run folder


def write_trial_pieces(folder: Path, items: list[tuple], keep_previous: bool) -> list[Path]:
    """The latest finished learning trials of unfinished points (``items``: (point, j, rollout, RMS of trials 0 .. j)),
    durable, one piece each (``trial_<index>_<jjjj>.h5``), written together (one round of a lockstep chunk). Without
    ``keep_previous`` (store summary / last) each point's earlier piece goes."""
    from .storage import write_rollout_group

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
    return journal.atomic_h5(folder / f"point_{rec['index']:06d}.h5", lambda f: write_point_group(f.create_group("point"), rec))


def write_point_group(g: h5py.Group, rec: dict) -> None:
    """The members of ``/points/<id>`` for a point record (see the README's sweep file layout)."""
    from .storage import ResultWriter, write_rollout_group

    for a, v in rec["params"].items():
        g.attrs[a] = _attr_value(v)
    g.attrs["params"] = json.dumps(rec["params"], default=str)
    g.attrs["params_key"] = rec["key"]
    g.attrs["index"] = rec["index"]
    for name in ROW_ATTRS + ["message", "evaluation_rms", "stability_note", "kappa"]:
        g.attrs[name] = rec[name]
    _text(g, "config_resolved", rec["config_resolved"])
    n_it = rec["iterations_done"]
    ev = None if math.isnan(rec["evaluation_rms"]) else SimpleNamespace(rms=rec["evaluation_rms"])
    ResultWriter.write_summary_into(g, SimpleNamespace(rms=rec["rms"], iterations=[None] * n_it, evaluation=ev))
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
    return f"S{max(1, max(len(_cell_text(v)) for v in values))}"


def _cell_text(v: Any) -> bytes:
    return (v if isinstance(v, str) else json.dumps(v)).encode()


def _attr_value(v: Any):
    if isinstance(v, bool) or isinstance(v, (int, float)):
        return v
    return v if isinstance(v, str) else json.dumps(v)


TABLE_FIELDS = [("status", f"S{STATUS_LEN}"), ("final_rms", np.float64), ("iterations_done", np.int64),
                ("iterations_to_tol", np.int64), ("stable", np.bool_), ("stiffness_distance", np.float64),
                ("wall_s", np.float64)]
ROW_ATTRS = [name for name, _ in TABLE_FIELDS]


class _Done:
    """A finished learning trial of a resumed point of which only the RMS is needed (store summary / last)."""

    def __init__(self, rms: float):
        self.rms = rms
        self.diverged = False


class SweepWriter:
    """The sweep's result; use as a context manager around :func:`run_sweep`.

    While the sweep runs, every finished point and the latest finished trial of every unfinished point are pieces of
    the run folder ``.<name>.<pid>.run/`` (see :mod:`ilcrun.journal`); :meth:`finish` assembles the sweep file under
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
            raise OutputExistsError(f"{self.path}: result file exists; use --resume to complete it, --force to replace it "
                                    "or -o to choose another file")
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
                self.created = self.created or str(f.attrs.get("created_utc", "")) or None
                for gid, g in f["points"].items():
                    if not g.attrs.get("done", False):
                        continue
                    if "params_key" not in g.attrs or "params" not in g.attrs:
                        raise ConfigError(f"{file}: --resume: /points/{gid} has no attribute params_key (the point's "
                                          "identity); the file is damaged: use --force to start over or -o for another file")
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
        from .storage import rollout_from_group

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
                        ros.append(rollout_from_group(f["rollout"]))
            else:
                last = max(js)
                with h5py.File(js[last], "r") as f:
                    ro = rollout_from_group(f["rollout"])
                    rms = f["rms"][()]
                ros = [_Done(float(r)) for r in rms[:last]] + [ro]
            out[pt.index] = ros
        return out

    # ------------------------------------------------------------------ open
    def __enter__(self) -> "SweepWriter":
        self.folder.mkdir()
        journal.fsync_dir(self.folder.parent)
        journal.atomic_json(self.folder / "meta.json", {"kind": "sweep", "target": str(self.path),
                                                        "created_utc": self.created or _now(),
                                                        "base_text": self.sweep.base.text, "sweep_text": self.sweep.text})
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
            row[a] = _cell_text(v) if self.dtype[a].kind == "S" else v
        for name in ROW_ATTRS:
            v = g.attrs[name]
            row[name] = v.encode() if isinstance(v, str) else v
        return row

    def _new_table(self, f: h5py.File, ids: list[str]) -> None:
        rows = np.concatenate([self._row(f["points"][i]) for i in ids]) if ids else np.zeros(0, dtype=self.dtype)
        t = f.create_dataset("table", data=rows, maxshape=(None,), chunks=(64,), dtype=self.dtype)
        t.attrs["axes"] = json.dumps(self.sweep.axis_names)
        t.attrs["kappa"] = float(self.sweep.base.config.controller.kappa)
        t.attrs["tol"] = float(self.sweep.spec.tol)
        t.attrs["columns"] = json.dumps(list(self.dtype.names))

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
                    ids.append(gid)
                self._new_table(f, ids)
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
        self._assemble("complete" if missing == 0 else "incomplete", "" if missing == 0 else f"{missing} points missing")
        ok = journal.place(self.tmp, self.path, force=self.force, own=self.own, protect=self.protect)
        self.final_path = self.path if ok else self.tmp
        self.refused = not ok
        self._cleanup(merged=ok)
        if not ok:
            raise journal.PlacementRefused(journal.refused_message(self.path, self.tmp, "sweep"), self.tmp)
        return self.path


def _prefix(js: dict) -> int:
    n = 0
    while n in js:
        n += 1
    return n


def _check_resumable(path: Path) -> None:
    """The finished points of a file to resume are readable and complete (one line naming the damaged member)."""
    from .h5check import DamagedFileError, check_sweep_file

    try:
        with h5py.File(path, "r", locking=False) as f:
            check_sweep_file(f, str(path), finished_only=True)
    except DamagedFileError as exc:
        raise ConfigError(f"{exc} (--resume cannot continue from it; use --force to start over or -o for another file)") from None
    except OSError as exc:
        raise ConfigError(f"{path}: --resume: not a readable sweep result file ({' '.join(str(exc).split())[:160]})") from None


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


def best_points(table: np.ndarray, kappa: np.ndarray | float, n: int = 10, require_stable: bool = True) -> np.ndarray:
    """Indices of the rows with the lowest final RMS among the complete ones that are stable and within kappa."""
    ok = (table["status"] == b"complete") & np.isfinite(table["final_rms"])
    if require_stable:
        ok &= table["stable"] & (table["stiffness_distance"] <= kappa)
    idx = np.flatnonzero(ok)
    return idx[np.argsort(table["final_rms"][idx], kind="stable")][:n]
