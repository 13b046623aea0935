"""The sweep file (YAML): its schema, its points (every point a validated config and experiment), and
:func:`load_sweep_spec`. See :mod:`ilcrun.sweep` for the format."""

from __future__ import annotations

import copy
import difflib
import hashlib
import itertools
import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Collection, Literal

import yaml
from pydantic import Field, ValidationError

from ilcrun.config import (
    ExperimentConfig,
    LoadedConfig,
    Num,
    Strict,
    apply_override,
    field_names,
    format_validation_error,
    load_config,
    parse_yaml,
    read_text_file,
    reference_member,
)
from ilcrun.errors import ConfigError, IlcrunError

# --------------------------------------------------------------------------- the sweep file


class RangeAxis(Strict):
    """``num`` values from ``start`` to ``stop`` (both included), evenly spaced (linear) or geometrically (log)."""

    start: Num
    stop: Num
    num: int = Field(ge=1, le=100000)
    scale: Literal["linear", "log"] = "linear"

    def values(self) -> list[float]:
        import numpy as np

        if self.scale == "log":
            if not (self.start > 0 and self.stop > 0) and not (self.start < 0 and self.stop < 0):
                raise ValueError(
                    f"scale: log needs start and stop of the same sign and non-zero, got {self.start:g}, {self.stop:g}"
                )
            v = np.geomspace(self.start, self.stop, self.num)
        else:
            v = np.linspace(self.start, self.stop, self.num)
        return [float(x) for x in v]


class SweepSpec(Strict):
    base: str = Field(description="Experiment config: a path relative to the sweep file, or absolute.")
    axes: dict[str, Any] = Field(
        min_length=1, description="Dotted config path -> list of values or {start, stop, num, scale}."
    )
    mode: Literal["grid", "zip"] = Field(
        default="grid", description="grid: full product (first axis slowest); zip: axes side by side."
    )
    store: Literal["summary", "last", "all"] = Field(
        default="summary",
        description="What each point keeps: rms per iteration; + last iteration and evaluation; + every iteration.",
    )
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
    #: 'robot.urdf=<as configured>' or 'reference.path=<resolved>' -> (sha256, bytes, the client's path) of every file a
    #: point reads: shipped to workers that may not see the client's disk
    files: dict[str, tuple[str, bytes, str]] = field(default_factory=dict)
    #: resolved path -> sha256 of every reference file a point reads (the resume check covers each)
    reference_files: dict[str, str] = field(default_factory=dict)
    #: resolved path -> sha256 of every URDF file a point reads (the resume check covers each)
    urdf_files: dict[str, str] = field(default_factory=dict)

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
        names = field_names(ExperimentConfig, loc, reference_member(err))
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


def load_sweep_spec(path: str | Path, build: bool = True, max_work: float | None = None,
               on_validated: Callable[[int, int], None] | None = None, skip_build: Collection[str] = ()) -> Sweep:
    """Read and validate a sweep file and EVERY point of it (ConfigError with one line on the first problem).

    ``build``: also construct each point's experiment (URDF, kappa rule, quasi-static guess: most of the cost), which
    checks what only the model can check and gives the point its batch key; ``skip_build``: keys of points that are
    validated but not built (the finished points a ``--resume`` takes over: they are not simulated again, so a
    resumed sweep pays only for the points it has left; :func:`ilcrun.sweep.resume.finished_keys`).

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
                    raise ConfigError(
                        f"{source}: axes.{name}.{loc}: unknown key of a range (allowed: start, stop, num, scale)"
                    ) from None
                if e["type"] == "missing":
                    raise ConfigError(
                        f"{source}: axes.{name}.{loc}: required field of a range is missing (start, stop, num)"
                    ) from None
                raise ConfigError(
                    f"{source}: axes.{name}.{loc} = {_fmt(e.get('input'))}: {e['msg'].removeprefix('Value error, ')}"
                ) from None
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
    from ilcrun.config import MIN_POINT_WORK, check_work, run_work
    from ilcrun.experiment.batch import batch_key
    from ilcrun.experiment.experiment import Experiment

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
            raise ConfigError(
                f"{source}: axes.controller.feedback.scale = {_fmt(params['controller.feedback.scale'])}: "
                "has no effect, this point uses controller.gain_rule: kappa (which chooses the scale); "
                "add the axis controller.gain_rule: [paper] to sweep the scale"
            )
        built = build and pt.key not in skip_build
        if built:
            try:
                exp = Experiment(lc)
            except IlcrunError as exc:
                raise ConfigError(_point_exc(exc, source, params, where, i)) from None
        pt.config_resolved = lc.resolved_json()
        pt.kappa = float(lc.config.controller.kappa)
        pt.work = run_work(lc.config)
        total_work += max(MIN_POINT_WORK, pt.work)
        check_work(total_work, max_work, source, f"the work of points 0 .. {i} (of {n_points})")
        if built:
            pt.batch_key = hashlib.sha1(repr(batch_key(exp)).encode()).hexdigest()
            sw.urdf.setdefault(_urdf_path(lc), exp.plant.urdf_text)
            data = exp.plant.urdf_text.encode("utf-8")
            # keyed by the configured name (every point resolves it against the base config's folder)
            sw.files.setdefault(f"robot.urdf={lc.config.robot.urdf}", (hashlib.sha256(data).hexdigest(), data,
                                                                       _urdf_path(lc)))
            src = getattr(exp.reference, "source", None)
            if src is not None:  # keyed as a worker resolves the point's reference.path (no symlinks followed)
                from ilcrun.reference.base import resolve_reference_path

                key = str(resolve_reference_path(src["path"], lc.base_dir))
                sw.files.setdefault(f"reference.path={key}", (src["sha256"], src["bytes"], key))
                sw.reference_files.setdefault(key, src["sha256"])
        elif lc.config.reference.kind == "file":  # a point not built (finished, --resume): its file still counts
            from ilcrun.reference.base import resolve_reference_path

            key = str(resolve_reference_path(lc.config.reference.path, lc.base_dir))  # type: ignore[union-attr]
            try:
                sw.reference_files.setdefault(key, hashlib.sha256(Path(key).read_bytes()).hexdigest())
            except OSError:
                pass  # unreadable: the resume check then sees a change, and says so
        _add_urdf_file(sw, lc)
        sw.points.append(pt)
        if on_validated is not None:
            on_validated(i + 1, n_points)
    return sw


def _add_urdf_file(sw: Sweep, lc: LoadedConfig) -> None:
    """Record the sha256 of the URDF file the point reads (built or not: a finished point taken over by --resume
    still counts); an unreadable file is left out (the point's build, or the resume check, then says why)."""
    try:
        path = _urdf_path(lc)
        if path not in sw.urdf_files:
            sw.urdf_files[path] = hashlib.sha256(Path(path).read_bytes()).hexdigest()
    except (IlcrunError, OSError):
        pass


def _urdf_path(lc: LoadedConfig) -> str:
    from ilcrun.model.arm import resolve_urdf

    return str(resolve_urdf(lc.config.robot.urdf, lc.base_dir))
