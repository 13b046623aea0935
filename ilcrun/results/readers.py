"""The readers of the result files (schema versions 1-3): the one place that opens a result file for reading
(:func:`open_h5`, :func:`open_result`) and turns its groups, datasets and attributes into Python objects; the sweep
file's reader and the one ranking of sweep points are :mod:`ilcrun.results.sweep_readers`.

``with RunFile(path) as run:`` opens a run file (root attr ``kind = run``) read-only; its properties read what the
README's layout lists (config, model names, reference, trials, summary, stability, diagnostics), each on first use,
from the h5py file underneath (``run.h5``). A file that is not of the asked kind, not HDF5, or of a newer schema is
one :class:`ResultFileError` line naming the file and what was found. The rollouts come back as
:class:`~ilcrun.results.rollout.RolloutData` (:func:`read_rollout_data`) or as the simulation's keyword arguments
(:func:`rollout_fields`). The tolerant reads (:func:`attr`, :func:`dataset`, :func:`json_attr`: unreadable counts as
missing) are the report's; commands that word their own errors (rerun, learn) open with :func:`open_h5`.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import h5py
import numpy as np

from ilcrun.errors import IlcrunError
from ilcrun.results import names as N
from ilcrun.results.rollout import RolloutData

__all__ = ["ResultFile", "ResultFileError", "RolloutData", "RunFile", "attr", "dataset", "json_attr", "json_dataset",
           "member", "open_h5", "open_result", "read_result", "read_rollout", "read_rollout_data", "rollout_fields",
           "root_kind", "strings", "text"]


class ResultFileError(IlcrunError):
    """A result file cannot be read as asked (missing, not HDF5, another kind, a newer schema, damaged)."""


def _str(v: Any) -> str:
    if isinstance(v, bytes):
        return v.decode("utf-8", "replace")
    if isinstance(v, np.ndarray) and v.shape == ():
        return _str(v[()])
    return str(v)


def _strings(ds: h5py.Dataset | None) -> list[str]:
    return [] if ds is None else [_str(x) for x in np.atleast_1d(ds[()])]


def open_result(path: str | Path, kind: str | None = None) -> h5py.File:
    """``path`` opened read-only after checking that it is an ilcrun result file (of ``kind`` if given) of a schema
    this version reads; else one :class:`ResultFileError` line."""
    p = Path(path)
    if not p.is_file():
        raise ResultFileError(f"{p}: file not found" if not p.exists() else f"{p}: not a regular file")
    try:
        f = open_h5(p)
    except OSError as exc:
        raise ResultFileError(f"{p}: not an HDF5 file ({' '.join(str(exc).split())[:160]})") from None
    try:
        got = f.attrs.get(N.ATTR_KIND)
        got = _str(got) if got is not None else None
        if got not in (N.KIND_RUN, N.KIND_SWEEP):
            raise ResultFileError(f"{p}: not an ilcrun result file (root attr kind = {got!r}; "
                                  "expected 'run' or 'sweep')")
        if kind is not None and got != kind:
            raise ResultFileError(f"{p}: a {got} file, not a {kind} file")
        schema = f.attrs.get(N.ATTR_SCHEMA, 1)
        try:
            schema = int(schema)
        except (TypeError, ValueError):
            raise ResultFileError(f"{p}: root attr schema_version = {schema!r} is not a number") from None
        if schema not in N.READABLE_SCHEMAS:
            raise ResultFileError(f"{p}: schema_version = {schema}; this ilcrun reads versions "
                                  f"{', '.join(map(str, N.READABLE_SCHEMAS))}")
    except ResultFileError:
        f.close()
        raise
    except Exception as exc:  # noqa: BLE001 - damaged root attributes
        f.close()
        raise ResultFileError(f"{p}: damaged result file: root attributes unreadable "
                              f"({exc.__class__.__name__})") from None
    return f


def open_h5(path: str | Path, locking: bool | None = None) -> h5py.File:
    """``path`` opened read-only with h5py, nothing checked (``OSError`` when it is not HDF5): the one place that
    opens a result file for reading. Callers that word their own errors (rerun, learn, report) check the path and
    the root attributes themselves; :func:`open_result` is the checked open. ``locking=False``: without HDF5's file
    lock (a file another process may hold open: a sweep's earlier result, read by a resume)."""
    return h5py.File(path, "r") if locking is None else h5py.File(path, "r", locking=locking)


def text(v: Any) -> str:
    """A stored text value (bytes or str, scalar array or not) as ``str``."""
    return _str(v)


def strings(values: Any) -> list[str]:
    """A stored array of text values (or ``None``: ``[]``) as a list of ``str``."""
    if values is None:
        return []
    return [_str(x) for x in np.atleast_1d(values)]


def attr(obj: Any, key: str, default: Any = None) -> Any:
    """Attribute ``key`` of ``obj`` (a file, group or dataset; ``None``: ``default``), ``default`` when it is missing
    or cannot be read."""
    try:
        return obj.attrs[key] if obj is not None and key in obj.attrs else default
    except Exception:  # noqa: BLE001 - unreadable attribute: treat as missing
        return default


def root_kind(f: h5py.File) -> Any:
    """The root attribute ``kind`` as stored, bytes decoded (``None`` when missing or not one string, e.g. an
    array: no kind ilcrun writes; raises when unreadable)."""
    kind = f.attrs.get(N.ATTR_KIND)
    kind = kind.decode("utf-8", "replace") if isinstance(kind, bytes) else kind
    return str(kind) if isinstance(kind, str) else None


def member(group: Any, key: str) -> Any:
    """Member ``key`` of ``group`` (``None`` when ``group`` is ``None`` or has no such member)."""
    return group[key] if group is not None and key in group else None


def dataset(group: Any, key: str) -> np.ndarray | None:
    """Dataset ``key`` of ``group`` as an array, or ``None`` when missing, not a dataset or unreadable."""
    try:
        if group is None or key not in group or not isinstance(group[key], h5py.Dataset):
            return None
        return group[key][()]
    except Exception:  # noqa: BLE001
        return None


def json_attr(obj: Any, key: str, default: str, kind: type) -> Any:
    """Attribute ``key`` of ``obj`` parsed as JSON, the parsed ``default`` when missing; ``kind()`` when it is not
    JSON or not of type ``kind``."""
    try:
        v = json.loads(_str(attr(obj, key, default)))
    except (ValueError, TypeError):
        return kind()
    return v if isinstance(v, kind) else kind()


def json_dataset(group: Any, key: str) -> Any:
    """Dataset ``key`` of ``group`` parsed as JSON (``{}`` when missing or not JSON)."""
    try:
        return json.loads(_str(group[key][()])) if group is not None and key in group else {}
    except (ValueError, TypeError):
        return {}


def read_rollout_data(g: h5py.Group, j: int | None, keys: tuple[str, ...] | None = None,
                      tolerant: bool = False) -> RolloutData:
    """The rollout group ``g`` as :class:`RolloutData`: every dataset of it (or only ``keys``); with ``tolerant`` a
    member or attribute that cannot be read counts as missing (the report's reading)."""
    at = g.attrs
    if tolerant:
        got = {k: dataset(g, k) for k in (keys if keys is not None else tuple(g.keys()))}
        arrays = {k: v for k, v in got.items() if v is not None}

        def get(key, default):
            return attr(g, key, default)
    else:
        arrays = {k: g[k][()] for k in (keys if keys is not None else g.keys())
                  if k in g and isinstance(g[k], h5py.Dataset)}
        get = at.get
    try:
        dist = json.loads(_str(get("disturbances", "[]")))
    except (TypeError, ValueError):
        dist = []
    da = get("diverged_at", np.nan)
    return RolloutData(j, arrays, float(get("rms", np.nan)), bool(get("diverged", False)),
                       float(np.nan if da is None else da), _str(get("reason", "")),
                       dist if isinstance(dist, list) else [])


#: the stored signals of a trial that must be finite where the trial did not diverge
STATE_KEYS = ("q", "dq", "u", "u_ff", "y")


def trial_state_problem(arrays: dict, diverged: bool, q_max: float | None = None,
                        dq_max: float | None = None) -> str | None:
    """What makes a stored trial that did not diverge impossible, or None: a signal of :data:`STATE_KEYS` that is not
    finite, or a joint position or velocity beyond the run's divergence bounds (``divergence.q_max``, ``dq_max``:
    the simulation stops a trial there and marks it diverged). A diverged trial is not checked (NaN after the
    divergence is what it stores)."""
    if diverged:
        return None
    for key in STATE_KEYS:
        a = arrays.get(key)
        if a is None:
            continue
        a = np.asarray(a)
        if not np.issubdtype(a.dtype, np.number):
            return f"{key}: not numbers (dtype {a.dtype})"
        bad = np.argwhere(~np.isfinite(a))
        if bad.size:
            k = int(bad[0][0])
            return f"{key}: value {float(a[tuple(bad[0])])!r} at sample {k} in a trial that did not diverge"
    for key, bound, name in (("q", q_max, "divergence.q_max"), ("dq", dq_max, "divergence.dq_max")):
        a = arrays.get(key)
        if a is None or bound is None or not np.isfinite(bound):
            continue
        a = np.asarray(a, dtype=float)
        over = np.argwhere(np.abs(a) > bound)
        if over.size:
            k, i = (int(x) for x in over[0])
            return (f"{key}: |value| {abs(float(a[k, i])):.6g} at sample {k} (joint {i}) beyond {name} = {bound:g} in "
                    "a trial that did not diverge (the simulation stops a trial there)")
    return None


def divergence_bounds(config_resolved: dict) -> tuple[float | None, float | None]:
    """(q_max, dq_max) of a stored validated config's ``divergence`` section (None where it is missing)."""
    dv = config_resolved.get("divergence") if isinstance(config_resolved, dict) else None
    if not isinstance(dv, dict):
        return None, None
    out = []
    for key in ("q_max", "dq_max"):
        v = dv.get(key)
        out.append(float(v) if isinstance(v, (int, float)) and not isinstance(v, bool) else None)
    return out[0], out[1]


def rollout_fields(g: h5py.Group, y_d: np.ndarray | None = None) -> dict[str, Any]:
    """The rollout group ``g`` (written by :func:`ilcrun.results.run_writer.write_rollout_group`) as the keyword
    arguments of the simulation's :class:`ilcrun.loop.rollout.Rollout`, bit for bit (resume, continue):
    ``Rollout(**rollout_fields(g, y_d))``."""
    arr: dict[str, Any] = {k: g[k][()] for k in N.ROLLOUT_KEYS}
    at = g.attrs
    t_div = float(at["diverged_at"])
    return dict(**arr, y_d=y_d, rms=float(at["rms"]), diverged=bool(at["diverged"]),
                diverged_at=None if np.isnan(t_div) else t_div, reason=str(at["reason"]),
                disturbances=[tuple(d) for d in json.loads(at["disturbances"])],
                D_plant=g["D_plant"][()] if "D_plant" in g else None, noise=g["noise"][()] if "noise" in g else None,
                violation=_violation(at))


def _violation(at) -> Any:
    """The safety-envelope violation of a rollout group (:data:`ilcrun.results.names.ATTR_ENVELOPE_VIOLATION`), as the
    simulation's :class:`ilcrun.loop.checks.Violation`; None when the trial did not stop there."""
    if N.ATTR_ENVELOPE_VIOLATION not in at:
        return None
    from ilcrun.loop.checks import Violation

    return Violation(**json.loads(_str(at[N.ATTR_ENVELOPE_VIOLATION])))


def read_rollout(g: h5py.Group) -> dict:
    """Every dataset and attribute of the rollout group ``g`` in one dict (:func:`read_result`)."""
    out = {k: g[k][()] for k in g.keys()}
    out.update({k: g.attrs[k] for k in g.attrs.keys()})
    return out


def read_result(path: str | Path) -> dict:
    """The whole run file as nested dicts of numpy arrays (for tests, reports and scripts)."""
    with open_h5(path) as f:
        res = {
            "attrs": dict(f.attrs),
            "config": f["config"][()].decode(),
            "config_resolved": json.loads(f["config_resolved"][()]),
        }
        res["model"] = {k: f["model"][k][()] for k in f["model"].keys()}
        res["reference"] = {k: f["reference"][k][()] for k in f["reference"].keys()}
        res["iterations"] = (
            [read_rollout(f["iterations"][k]) for k in sorted(f["iterations"].keys())] if "iterations" in f
            else []
        )
        res["evaluation"] = read_rollout(f["evaluation"]) if "evaluation" in f else None
        res["summary"] = {k: f["summary"][k][()] for k in f["summary"].keys()} if "summary" in f else {}
        for grp in ("stability", "diagnostics"):
            res[grp] = ({k: f[grp][k][()] for k in f[grp].keys()} | dict(f[grp].attrs)) if grp in f else None
    return res


class ResultFile:
    kind = ""

    def __init__(self, path: str | Path, h5: h5py.File | None = None):
        """Open ``path`` (checked by :func:`open_result`), or read the already open and checked file ``h5``."""
        self.path = Path(path)
        self.h5: h5py.File = h5 if h5 is not None else open_result(self.path, self.kind)

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def close(self) -> None:
        self.h5.close()

    @property
    def attrs(self) -> dict[str, Any]:
        return {k: self.h5.attrs[k] for k in self.h5.attrs.keys()}

    @property
    def schema_version(self) -> int:
        return int(self.h5.attrs.get(N.ATTR_SCHEMA, 1))

    @property
    def name(self) -> str:
        return _str(self.h5.attrs.get(N.ATTR_NAME, self.path.stem))

    @property
    def status(self) -> str:
        return _str(self.h5.attrs.get(N.ATTR_STATUS, "unknown"))

    @property
    def message(self) -> str:
        return _str(self.h5.attrs.get(N.ATTR_MESSAGE, ""))

    @property
    def config_text(self) -> str:
        return _str(self.h5[N.CONFIG][()]) if N.CONFIG in self.h5 else ""


class RunFile(ResultFile):
    """A run file (``ilcrun run``, ``rerun``, ``continue``), read-only; use as a context manager."""

    kind = N.KIND_RUN

    # ------------------------------------------------------------------ config and model
    @property
    def config_resolved_text(self) -> str:
        return _str(self.h5[N.CONFIG_RESOLVED][()]) if N.CONFIG_RESOLVED in self.h5 else ""

    @property
    def config_resolved(self) -> dict:
        """The stored validated config (``{}`` when missing or not JSON)."""
        try:
            d = json.loads(self.config_resolved_text) if self.config_resolved_text else {}
        except ValueError:
            return {}
        return d if isinstance(d, dict) else {}

    def _model(self, key: str) -> h5py.Dataset | None:
        g = self.h5.get(N.MODEL)
        return g[key] if isinstance(g, h5py.Group) and key in g else None

    @property
    def joint_names(self) -> list[str]:
        return _strings(self._model("joint_names"))

    @property
    def actuated(self) -> list[str]:
        return _strings(self._model("actuated"))

    @property
    def C(self) -> np.ndarray | None:
        ds = self._model("C")
        return None if ds is None else ds[()]

    @property
    def urdf(self) -> str:
        ds = self._model("urdf")
        return "" if ds is None else _str(ds[()])

    @property
    def urdf_sources(self) -> dict[str, str]:
        """Attr ``urdf_source`` of /model and /controller_model, by group name (where stored)."""
        return {g: str(self.h5[g].attrs["urdf_source"]) for g in (N.MODEL, N.CONTROLLER_MODEL)
                if g in self.h5 and "urdf_source" in self.h5[g].attrs}

    @property
    def relative_degree(self) -> int | None:
        g = self.h5.get(N.MODEL)
        return int(g.attrs["relative_degree"]) if isinstance(g, h5py.Group) and "relative_degree" in g.attrs else None

    @property
    def law(self) -> dict:
        """``/law`` attr ``description`` (JSON: eps, scales, flags, Q-filter); ``{}`` when missing."""
        g = self.h5.get(N.LAW)
        if not isinstance(g, h5py.Group):
            return {}
        try:
            d = json.loads(_str(g.attrs.get("description", "{}")))
        except (TypeError, ValueError):
            return {}
        return d if isinstance(d, dict) else {}

    @property
    def backend(self) -> str:
        g = self.h5.get(N.LAW)
        return _str(g.attrs.get("backend", "")) if isinstance(g, h5py.Group) else ""

    # ------------------------------------------------------------------ reference and trials
    @property
    def t(self) -> np.ndarray | None:
        g = self.h5.get(N.REFERENCE)
        return g["t"][()] if isinstance(g, h5py.Group) and "t" in g else None

    @property
    def y_d(self) -> np.ndarray | None:
        g = self.h5.get(N.REFERENCE)
        return g["y_d"][()] if isinstance(g, h5py.Group) and "y_d" in g else None

    @property
    def reference_source(self) -> tuple[bytes, str] | None:
        """``/reference/source`` (the bytes of a file reference) and its attr ``sha256``; ``None`` when not stored."""
        if "reference/source" not in self.h5:
            return None
        ds = self.h5["reference/source"]
        data = np.asarray(ds[()], dtype=np.uint8).tobytes()
        raw_digest = ds.attrs.get("sha256", "")
        return data, raw_digest.decode("utf-8", "replace") if isinstance(raw_digest, bytes) else str(raw_digest)

    def trial_keys(self) -> list[str]:
        """The group names under /iterations in trial order."""
        g = self.h5.get(N.ITERATIONS)
        if not isinstance(g, h5py.Group):
            return []
        return sorted(g.keys(), key=lambda k: int(k) if k.isdigit() else 10**9)

    def diverged_trials(self) -> list[str]:
        """The group names under /iterations of the trials whose attr ``diverged`` is true, in trial order."""
        return [k for k in self.trial_keys() if bool(self.h5[N.ITERATIONS][k].attrs.get("diverged", False))]

    @property
    def n_trials(self) -> int:
        return len(self.trial_keys())

    def trial_group(self, j: int | None) -> h5py.Group:
        """The group of learning trial ``j`` (``None``: the evaluation); a KeyError line when it is not there."""
        path = N.trial_path(j)
        if path not in self.h5:
            have = ", ".join(self.trial_keys()) or "none"
            raise KeyError(f"{self.path}: no /{path} (trials stored: {have}; evaluation "
                           f"{'stored' if N.EVALUATION in self.h5 else 'not stored'})")
        return self.h5[path]

    def trial(self, j: int | None) -> RolloutData:
        return read_rollout_data(self.trial_group(j), j)

    @property
    def iterations(self) -> list[RolloutData]:
        return [read_rollout_data(self.h5[N.ITERATIONS][k], int(k) if k.isdigit() else i)
                for i, k in enumerate(self.trial_keys())]

    @property
    def evaluation(self) -> RolloutData | None:
        return self.trial(None) if N.EVALUATION in self.h5 else None

    def rollout_fields(self, j: int | None, y_d: np.ndarray | None = None) -> dict[str, Any]:
        """Trial ``j`` as the keyword arguments of the simulation's :class:`ilcrun.loop.rollout.Rollout`, bit for
        bit (resume, continue): ``Rollout(**run.rollout_fields(j, y_d))``; a damaged trial is one
        :class:`ResultFileError` line naming the member."""
        g = self.trial_group(j)
        for key in N.ROLLOUT_KEYS:
            if key not in g:
                raise ResultFileError(f"{self.path}: damaged result file: {g.name}/{key}: missing")
        try:
            ro = rollout_fields(g, y_d)
        except (KeyError, OSError, ValueError, TypeError) as exc:
            why = " ".join(f"{exc.__class__.__name__}: {exc}".split())[:200]
            raise ResultFileError(f"{self.path}: damaged result file: {g.name}: cannot be read ({why})") from None
        problem = trial_state_problem(ro, bool(ro["diverged"]), *divergence_bounds(self.config_resolved))
        if problem is not None:
            raise ResultFileError(f"{self.path}: damaged result file: {g.name}/{problem}")
        return ro

    # ------------------------------------------------------------------ summary and analysis
    @property
    def summary_rms(self) -> np.ndarray | None:
        g = self.h5.get(N.SUMMARY)
        return g["rms"][()] if isinstance(g, h5py.Group) and "rms" in g else None

    @property
    def evaluation_rms(self) -> float:
        g = self.h5.get(N.SUMMARY)
        return float(g.attrs.get("evaluation_rms", np.nan)) if isinstance(g, h5py.Group) else float("nan")

    def _group_dict(self, name: str) -> dict | None:
        g = self.h5.get(name)
        if not isinstance(g, h5py.Group):
            return None
        out: dict[str, Any] = {k: g[k][()] for k in g.keys() if isinstance(g[k], h5py.Dataset)}
        out.update({f"attr:{k}": g.attrs[k] for k in g.attrs.keys()})
        return out

    @property
    def stability(self) -> dict | None:
        """/stability datasets by name and its attributes as ``attr:<name>`` (None when no equilibrium was found)."""
        return self._group_dict(N.STABILITY)

    @property
    def diagnostics(self) -> dict | None:
        return self._group_dict(N.DIAGNOSTICS)
