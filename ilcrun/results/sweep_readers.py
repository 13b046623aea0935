"""The sweep file's reader (:class:`SweepFile`), the one ranking of sweep points, and the reads of a sweep's
durable pieces and earlier files that a resume needs; opened through :func:`ilcrun.results.readers.open_h5`.

``with SweepFile(path) as sweep:`` opens a sweep file (root attr ``kind = sweep``) read-only; its text columns come
back as ``str`` whether the file stored them as fixed-length bytes (schemas 1-2) or UTF-8 strings (schema 3).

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

from ilcrun.results import names as N
from ilcrun.results.readers import ResultFile, ResultFileError, open_h5, rollout_fields, text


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
        out[name] = [text(v) for v in col] if rows.dtype[name].kind in "OSU" else col
    return out


class SweepFile(ResultFile):
    """A sweep file (``ilcrun sweep``), read-only; use as a context manager."""

    kind = N.KIND_SWEEP

    @property
    def sweep_text(self) -> str:
        return text(self.h5[N.SWEEP_TEXT][()]) if N.SWEEP_TEXT in self.h5 else ""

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
            a = json.loads(text(self.table_attrs.get("axes", "[]")))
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
        return sorted({text(self.point(i).attrs.get("stability_note", "")) for i in self.point_ids()} - {""})

    def ranking(self) -> np.ndarray:
        """Row indices best first (:func:`rank_points` with each row's own kappa)."""
        return rank_points(self.table, self.kappa)

    def best(self, n: int = 10, require_stable: bool = True) -> np.ndarray:
        return best_points(self.table, self.kappa, n=n, require_stable=require_stable)


def _col(table: np.ndarray, name: str) -> np.ndarray:
    return table[name] if table.dtype.names and name in table.dtype.names else np.full(len(table), np.nan)


def _status(table: np.ndarray) -> np.ndarray:
    return np.array([text(v) for v in _col(table, "status")], dtype=object)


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
    urdf_sha256: Any = None   # None: written before it was recorded (not checked)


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
                           str(f.attrs.get("created_utc", "")), pts, f.attrs.get("urdf_sha256"))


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
