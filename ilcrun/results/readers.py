"""Typed readers of run and sweep files (schema versions 1-3), and the one ranking of sweep points.

``with RunFile(path) as run:`` opens a run file (root attr ``kind = run``) read-only; its properties read what the
README's layout lists (config, model names, reference, trials, summary, stability, diagnostics), each on first use,
from the h5py file underneath (``run.h5``). ``with SweepFile(path) as sweep:`` does the same for a sweep file; its
text columns come back as ``str`` whether the file stored them as fixed-length bytes (schemas 1-2) or UTF-8 strings
(schema 3). A file that is not of the asked kind, not HDF5, or of a newer schema is one :class:`ResultFileError`
line naming the file and what was found.

Ranking (:func:`rank_points`): the rows that finished (status ``complete``, finite final RMS) first, among them the
feasible ones (closed loop stable and ||K - K_fb||_2 <= kappa of *that point*: a swept ``controller.kappa`` counts
per point) first, then by final RMS. The sweep console and ``ilcrun report`` both rank through it.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import h5py
import numpy as np

from ilcrun.errors import IlcrunError
from ilcrun.results import names as N
from ilcrun.results.rollout import RolloutData

__all__ = ["ResultFileError", "RolloutData", "RunFile", "SweepFile", "attr", "best_points", "dataset", "feasible",
           "finished", "json_attr", "json_dataset", "member", "open_h5", "open_result", "rank_points", "read_result",
           "read_rollout", "read_rollout_data", "read_table", "rollout_fields", "root_kind", "strings", "text"]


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
    """The root attribute ``kind`` as stored, bytes decoded (``None`` when missing; raises when unreadable)."""
    kind = f.attrs.get(N.ATTR_KIND)
    return kind.decode("utf-8", "replace") if isinstance(kind, bytes) else kind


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


def rollout_fields(g: h5py.Group, y_d: np.ndarray | None = None) -> dict[str, Any]:
    """The rollout group ``g`` (written by :func:`ilcrun.results.run_writer.write_rollout_group`) as the keyword
    arguments of the simulation's :class:`ilcrun.loop.closed_loop.Rollout`, bit for bit (resume, continue):
    ``Rollout(**rollout_fields(g, y_d))``."""
    arr: dict[str, Any] = {k: g[k][()] for k in N.ROLLOUT_KEYS}
    at = g.attrs
    t_div = float(at["diverged_at"])
    return dict(**arr, y_d=y_d, rms=float(at["rms"]), diverged=bool(at["diverged"]),
                diverged_at=None if np.isnan(t_div) else t_div, reason=str(at["reason"]),
                disturbances=[tuple(d) for d in json.loads(at["disturbances"])],
                D_plant=g["D_plant"][()] if "D_plant" in g else None, noise=g["noise"][()] if "noise" in g else None)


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


class _File:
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


class RunFile(_File):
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
        """Trial ``j`` as the keyword arguments of the simulation's :class:`ilcrun.loop.closed_loop.Rollout`, bit for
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
        if not np.isfinite(ro["u_ff"]).all() and not ro["diverged"]:
            raise ResultFileError(f"{self.path}: damaged result file: {g.name}/u_ff: not finite in a trial that did "
                                  "not diverge")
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


# ---------------------------------------------------------------------------------------------- sweeps


def _decode_table(rows: np.ndarray) -> np.ndarray:
    """The table with every text column (bytes, fixed or variable length) as an object column of ``str``."""
    if rows.dtype.names is None:
        return rows
    fields = []
    for name in rows.dtype.names:
        kind = rows.dtype[name].kind
        fields.append((name, object if kind in "OSU" else rows.dtype[name]))
    out = np.empty(rows.shape, dtype=fields)
    for name in rows.dtype.names:
        col = rows[name]
        out[name] = [_str(v) for v in col] if rows.dtype[name].kind in "OSU" else col
    return out


class SweepFile(_File):
    """A sweep file (``ilcrun sweep``), read-only; use as a context manager."""

    kind = N.KIND_SWEEP

    @property
    def sweep_text(self) -> str:
        return _str(self.h5[N.SWEEP_TEXT][()]) if N.SWEEP_TEXT in self.h5 else ""

    @property
    def table_attrs(self) -> dict[str, Any]:
        t = self.h5.get(N.TABLE)
        return {k: t.attrs[k] for k in t.attrs.keys()} if isinstance(t, h5py.Dataset) else {}

    @property
    def table(self) -> np.ndarray:
        """The /table rows (structured array; text columns as ``str``)."""
        t = self.h5.get(N.TABLE)
        if not isinstance(t, h5py.Dataset):
            raise ResultFileError(f"{self.path}: no dataset /table")
        return _decode_table(t[()])

    @property
    def axes(self) -> list[str]:
        try:
            a = json.loads(_str(self.table_attrs.get("axes", "[]")))
        except (TypeError, ValueError):
            return []
        return [str(x) for x in a] if isinstance(a, list) else []

    @property
    def tol(self) -> float:
        return float(self.table_attrs.get("tol", np.nan))

    @property
    def base_kappa(self) -> float:
        """The base config's kappa (attr ``kappa`` of /table)."""
        return float(self.table_attrs.get("kappa", 2.0))

    def point_ids(self) -> list[str]:
        g = self.h5.get(N.POINTS)
        return sorted(g.keys()) if isinstance(g, h5py.Group) else []

    def point(self, gid: str) -> h5py.Group:
        return self.h5[N.POINTS][gid]

    @property
    def kappa(self) -> np.ndarray:
        """Each row's own kappa: the ``kappa`` column (schema 3), else the points' attr ``kappa`` (schemas 1-2, one
        per row in table order), else the base config's for every row."""
        table = self.table
        if table.dtype.names and "kappa" in table.dtype.names:
            return np.asarray(table["kappa"], float)
        ids = self.point_ids()
        if len(ids) == len(table) and all("kappa" in self.point(i).attrs for i in ids):
            return np.array([float(self.point(i).attrs["kappa"]) for i in ids])
        return np.full(len(table), self.base_kappa)

    @property
    def notes(self) -> list[str]:
        """The points' distinct stability notes (a stability report that could not be made)."""
        return sorted({_str(self.point(i).attrs.get("stability_note", "")) for i in self.point_ids()} - {""})

    def ranking(self) -> np.ndarray:
        """Row indices best first (:func:`rank_points` with each row's own kappa)."""
        return rank_points(self.table, self.kappa)

    def best(self, n: int = 10, require_stable: bool = True) -> np.ndarray:
        return best_points(self.table, self.kappa, n=n, require_stable=require_stable)


def _col(table: np.ndarray, name: str) -> np.ndarray:
    return table[name] if table.dtype.names and name in table.dtype.names else np.full(len(table), np.nan)


def _status(table: np.ndarray) -> np.ndarray:
    return np.array([_str(v) for v in _col(table, "status")], dtype=object)


def feasible(table: np.ndarray, kappa: np.ndarray | float) -> np.ndarray:
    """Rows whose closed loop is stable and whose ||K - K_fb||_2 is within that row's kappa."""
    stable = np.asarray(_col(table, "stable")).astype(bool) if "stable" in (table.dtype.names or ()) else \
        np.zeros(len(table), bool)
    d = np.asarray(_col(table, "stiffness_distance"), float)
    with np.errstate(invalid="ignore"):
        return stable & (d <= np.broadcast_to(np.asarray(kappa, float), d.shape))


def finished(table: np.ndarray) -> np.ndarray:
    """Rows with status ``complete`` and a finite final RMS."""
    return (_status(table) == N.STATUS_COMPLETE) & np.isfinite(np.asarray(_col(table, "final_rms"), float))


def rank_points(table: np.ndarray, kappa: np.ndarray | float) -> np.ndarray:
    """Every row index, best first: finished rows before the others, feasible ones (stable, within their own kappa)
    before the infeasible ones, then the lowest final RMS (ties keep the table order)."""
    rms = np.asarray(_col(table, "final_rms"), float)
    return np.lexsort((np.where(np.isfinite(rms), rms, np.inf), ~feasible(table, kappa), ~finished(table)))


def best_points(table: np.ndarray, kappa: np.ndarray | float, n: int = 10, require_stable: bool = True) -> np.ndarray:
    """The first ``n`` rows of :func:`rank_points` that finished (and, with ``require_stable``, are feasible)."""
    order = rank_points(table, kappa)
    ok = finished(table) & (feasible(table, kappa) if require_stable else True)
    return np.array([i for i in order if ok[i]][:n], dtype=int)


# ---------------------------------------------------------------------------------------------- sweep pieces


def read_table(path: str | Path) -> tuple[np.ndarray, dict]:
    """The /table rows (structured array, as stored) and its attributes."""
    with open_h5(path) as f:
        t = f["table"]
        return t[()], {k: t.attrs[k] for k in t.attrs}


def finished_points(path: Path) -> int:
    """The number of finished points (``done``) of the sweep file ``path``; -1 when it is not a readable sweep file
    (e.g. killed mid-write)."""
    try:
        with open_h5(path, locking=False) as f:
            if f.attrs.get("kind") != "sweep" or "points" not in f:
                return -1
            return sum(1 for g in f["points"].values() if g.attrs.get("done", False))
    except Exception:  # unreadable (e.g. killed mid-write): not a candidate
        return -1


def check_sweep_resumable(path: Path) -> None:
    """The finished points of the sweep file ``path`` are readable and complete: a
    :class:`~ilcrun.results.check.DamagedFileError` naming the damaged member, or ``OSError``."""
    from ilcrun.results.check import check_sweep_file

    with open_h5(path, locking=False) as f:
        check_sweep_file(f, str(path), finished_only=True)


@dataclass
class StoredPoint:
    """A point group ``/points/<id>`` of a sweep file as a resume sees it."""

    gid: str
    done: bool
    key: str | None       # attr params_key (None when missing)
    params: Any           # attr params as stored (None when missing)


@dataclass
class StoredSweep:
    """What a resume compares of an earlier sweep file: base config text, reference hash, creation time, points."""

    config: str | None
    reference_sha256: Any
    created_utc: str
    points: list[StoredPoint]


def read_stored_sweep(path: Path) -> StoredSweep:
    """The sweep file ``path`` (checked by :func:`check_sweep_resumable`) as a resume compares it."""
    with open_h5(path, locking=False) as f:
        pts = []
        for gid, g in f["points"].items():
            done = bool(g.attrs.get("done", False))
            whole = done and "params_key" in g.attrs and "params" in g.attrs
            pts.append(StoredPoint(gid, done, str(g.attrs["params_key"]) if whole else None,
                                   g.attrs["params"] if whole else None))
        return StoredSweep(f["config"][()].decode() if "config" in f else None, f.attrs.get("reference_sha256"),
                           str(f.attrs.get("created_utc", "")), pts)


def read_point_piece(path: Path) -> tuple[str, Any]:
    """(params key, attr params) of a finished point's piece ``point_<index>.h5`` (raises when unreadable)."""
    with open_h5(path) as f:
        return str(f["point"].attrs["params_key"]), f["point"].attrs["params"]


def read_trial_piece(path: Path) -> tuple[str, int]:
    """(params key, trial j) of an unfinished point's trial piece ``trial_<index>_<jjjj>.h5`` (raises when
    unreadable)."""
    with open_h5(path) as f:
        return str(f.attrs["params_key"]), int(f.attrs["j"])


def read_trial_piece_rollout(path: Path) -> tuple[dict[str, Any], np.ndarray]:
    """The rollout of a trial piece as :func:`rollout_fields` and the RMS of trials 0 .. j stored with it."""
    with open_h5(path) as f:
        return rollout_fields(f["rollout"]), f["rms"][()]


def read_trial_piece_fields(path: Path) -> dict[str, Any]:
    """The rollout of a trial piece as :func:`rollout_fields`."""
    with open_h5(path) as f:
        return rollout_fields(f["rollout"])
