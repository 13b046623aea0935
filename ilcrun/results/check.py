"""Is a result file what ilcrun wrote? One-line errors naming the damaged member, before anything uses it.

``report``, ``rerun`` and ``sweep --resume`` read files that may have been damaged (flipped bytes, a cut write),
edited (wrong shapes or types, a number where text belongs) or built to attack (external links that make HDF5 open
other files, soft links that hide members). :func:`check_run_file` and :func:`check_sweep_file` walk every member
without following links (ilcrun writes none), read every dataset and attribute, and check the members ilcrun's
readers rely on against the documented layout; the first problem is a :class:`DamagedFileError` such as::

    r.h5: damaged result file: /iterations/0003/q: shape [401, 3] does not match [401, 2] (samples x joints)
"""

from __future__ import annotations

import json
from typing import Any, Collection, Iterator

import h5py
import numpy as np

from ilcrun.errors import IlcrunError

#: members visited at most (a file ilcrun writes has a few hundred; a sweep of 100000 points a few million)
MAX_MEMBERS = 5_000_000

ROLLOUT_SHAPES = {  # dataset -> dims in terms of N (samples), n (joints), m (inputs), p (outputs), k (derivatives)
    "t": ("N",), "q": ("N", "n"), "dq": ("N", "n"), "ddq": ("N", "n"), "u": ("N", "m"), "u_ff": ("N", "m"),
    "u_fb": ("N", "m"), "y": ("N", "p", "k"), "e": ("N", "p"), "e_fb": ("N", "p"),
}
STABILITY_SHAPES = {  # what report and rerun read of /stability; d = the closed-loop step's state (2n, or 2n + p)
    **{
        k: ()
        for k in (
            "closed_loop_agreement",
            "feedback_scale",
            "kappa",
            "n_unstable",
            "n_unstable_closed",
            "residual",
            "stabilizable",
            "stable_closed",
            "stiffness_distance",
            "stiffness_ok",
        )
    },
    "q_eq": ("n",),
    "u_eq": ("m",),
    "eig_open": ("2n",),
    "eig_closed_linear_counterpart": ("2n",),
    "eig_closed": ("d",),
    "eig_closed_discrete": ("d",),
    "A_closed": ("d", "d"),
    "K_open": ("n", "n"),
    "K_closed": ("n", "n"),
    "A": ("2n", "2n"),
    "B": ("2n", "m"),
    "C": ("p", "2n"),
}
DIM_NAMES = {"N": "samples", "n": "joints", "m": "inputs", "p": "outputs", "k": "derivatives"}


class DamagedFileError(IlcrunError):
    """A result file is unreadable or not laid out as ilcrun writes it (the message names the member)."""


def _why(exc: BaseException) -> str:
    text = " ".join(str(exc).split())
    for cut in (" (file ", ", filename = ", "; "):
        text = text.split(cut)[0]
    return f"{exc.__class__.__name__}: {text[:160]}"


class Checker:
    def __init__(self, f: h5py.File, source: str):
        self.f = f
        self.source = source

    def fail(self, member: str, what: str) -> None:
        raise DamagedFileError(f"{self.source}: damaged result file: {member}: {what}")

    def schema(self) -> None:
        """The root attribute ``schema_version``: an integer this version reads (absent: schema 1)."""
        from ilcrun.results import names as N

        raw = self.f.attrs.get(N.ATTR_SCHEMA, 1)
        try:
            ok = not isinstance(raw, (bool, np.bool_)) and float(raw) == int(raw)
            version = int(raw)
        except (TypeError, ValueError, OverflowError):
            ok, version = False, 0
        if not ok:
            self.fail("/", f"attribute schema_version = {raw!r} is not an integer")
        if version not in N.READABLE_SCHEMAS:
            raise DamagedFileError(f"{self.source}: schema_version = {version}; this ilcrun reads versions "
                                   f"{', '.join(map(str, N.READABLE_SCHEMAS))}")

    # ------------------------------------------------------------------ every member, no link followed
    def walk(self, skip: Collection[str] = frozenset()) -> Iterator[tuple[str, str, Any]]:
        """(path, kind, object or link) for every member: kind 'group', 'dataset', 'soft', 'external' (not inside
        the groups listed in ``skip``)."""
        stack: list[tuple[str, h5py.Group]] = [("/", self.f)]
        seen = {object_address(self.f)}  # a group hard-linked twice (or into itself) is walked once
        count = 0
        while stack:
            path, g = stack.pop()
            try:
                names = list(g.keys())
            except Exception as exc:  # noqa: BLE001 - a damaged group index
                self.fail(path, f"its member list cannot be read ({_why(exc)})")
            for name in names:
                count += 1
                if count > MAX_MEMBERS:
                    self.fail(path, f"more than {MAX_MEMBERS} members")
                p = path.rstrip("/") + "/" + name
                if p in skip:
                    continue
                try:
                    link = g.get(name, getlink=True)
                except Exception as exc:  # noqa: BLE001
                    self.fail(p, f"unreadable link ({_why(exc)})")
                if isinstance(link, h5py.ExternalLink):
                    yield p, "external", link
                    continue
                if isinstance(link, h5py.SoftLink):
                    yield p, "soft", link
                    continue
                try:
                    obj = g[name]
                except Exception as exc:  # noqa: BLE001
                    self.fail(p, f"unreadable object ({_why(exc)})")
                if isinstance(obj, h5py.Group):
                    yield p, "group", obj
                    addr = object_address(obj)
                    if addr not in seen:
                        seen.add(addr)
                        stack.append((p, obj))
                elif isinstance(obj, h5py.Dataset):
                    yield p, "dataset", obj
                else:
                    yield p, "other", obj

    def readable(self, skip: Collection[str] = frozenset()) -> None:
        """Every dataset's data and every attribute can be read; no external link; soft links resolve. Members at or
        under a path in ``skip`` are not read (their links still are checked)."""
        self._attrs("/", self.f)
        for p, kind, obj in self.walk(skip):
            if kind == "external":
                self.fail(p, f"an external link to {obj.filename}:{obj.path} (ilcrun result files hold no links; it "
                             "would make HDF5 open another file)")
            if kind == "soft":
                try:
                    target = self.f.get(obj.path)
                except Exception:  # noqa: BLE001
                    target = None
                if target is None:
                    self.fail(p, f"a soft link to {obj.path}, which does not exist")
                continue
            if kind == "other":
                self.fail(p, f"a {type(obj).__name__}, not a group or dataset")
            self._attrs(p, obj)
            if kind == "dataset":
                try:
                    v = obj[()]
                except Exception as exc:  # noqa: BLE001 - flipped bytes in compressed chunks, a cut write
                    self.fail(p, f"its data cannot be read ({_why(exc)})")
                if not _utf8(v):
                    self.fail(p, "holds text that is not valid UTF-8")

    def _attrs(self, p: str, obj) -> None:
        try:
            keys = list(obj.attrs.keys())
        except Exception as exc:  # noqa: BLE001
            self.fail(p, f"its attributes cannot be read ({_why(exc)})")
        for k in keys:
            try:
                v = obj.attrs[k]
            except Exception as exc:  # noqa: BLE001
                self.fail(f"{p}@{k}", f"unreadable attribute ({_why(exc)})")
            if not _utf8(v):
                self.fail(f"{p}@{k}", "holds text that is not valid UTF-8")

    # ------------------------------------------------------------------ layout
    def hard(self, path: str):
        """The member at ``path`` when it is there as a hard link, else None (links were checked by readable())."""
        parts = [x for x in path.split("/") if x]
        g = self.f
        for i, name in enumerate(parts):
            if not isinstance(g, h5py.Group) or name not in g:
                return None
            link = g.get(name, getlink=True)
            if not isinstance(link, h5py.HardLink):
                self.fail("/" + "/".join(parts[: i + 1]), f"a {type(link).__name__} where ilcrun writes a member")
            g = g[name]
        return g

    def text(self, path: str, required: bool = False, json_dict: bool = False) -> str | None:
        ds = self.hard(path)
        if ds is None:
            if required:
                self.fail(path, "missing")
            return None
        if not isinstance(ds, h5py.Dataset):
            self.fail(path, "a group where ilcrun writes a text dataset")
        v = ds[()]
        if isinstance(v, np.ndarray) or not isinstance(v, (bytes, str)):
            self.fail(path, f"holds {_describe(ds)}, not text")
        s = v.decode("utf-8", "replace") if isinstance(v, bytes) else v
        if json_dict:
            try:
                d = json.loads(s)
            except ValueError:
                self.fail(path, "is not valid JSON")
            if not isinstance(d, dict):
                self.fail(path, f"holds JSON {type(d).__name__}, not an object")
        return s

    def array(self, path: str, dims: tuple, sizes: dict, kind: str = "fiub") -> np.ndarray | None:
        ds = self.hard(path)
        if ds is None:
            return None
        if not isinstance(ds, h5py.Dataset):
            self.fail(path, "a group where ilcrun writes a dataset")
        if ds.dtype.kind not in kind:
            self.fail(path, f"holds {_describe(ds)}, not numbers")
        shape = ds.shape
        if len(shape) != len(dims):
            self.fail(
                path,
                f"has {len(shape)} dimensions, expected {len(dims)} "
                f"({' x '.join(DIM_NAMES.get(d, str(d)) for d in dims)})",
            )
        for got, d in zip(shape, dims):
            if isinstance(d, int):
                if got != d:
                    self.fail(
                        path,
                        f"shape {list(shape)}, expected {[x if isinstance(x, int) else sizes.get(x, x) for x in dims]}",
                    )
            elif d in sizes:
                if got != sizes[d]:
                    want = [x if isinstance(x, int) else sizes.get(x, x) for x in dims]
                    self.fail(path, f"shape {list(shape)} does not match {want} "
                                    f"({' x '.join(DIM_NAMES.get(x, str(x)) for x in dims)})")
            else:
                sizes[d] = got
        return ds[()]

    def strings(self, path: str) -> list[str] | None:
        ds = self.hard(path)
        if ds is None:
            return None
        if not isinstance(ds, h5py.Dataset) or ds.ndim != 1 or ds.dtype.kind not in "OSU":
            self.fail(path, f"holds {_describe(ds)}, not a list of names")
        return [x.decode() if isinstance(x, bytes) else str(x) for x in ds[()]]

    def attr_num(self, path: str, obj, key: str, required: bool = False):
        if key not in obj.attrs:
            if required:
                self.fail(f"{path}@{key}", "missing")
            return None
        v = np.asarray(obj.attrs[key])
        if v.dtype.kind not in "fiub" or v.size != 1:
            self.fail(f"{path}@{key}", f"holds {v.dtype} {list(v.shape)}, not one number")
        return v.ravel()[0]

    def attr_text(self, path: str, obj, key: str, required: bool = False, as_json: bool = False):
        if key not in obj.attrs:
            if required:
                self.fail(f"{path}@{key}", "missing")
            return None
        v = obj.attrs[key]
        if isinstance(v, bytes):
            v = v.decode("utf-8", "replace")
        if not isinstance(v, str):
            self.fail(f"{path}@{key}", f"holds {type(v).__name__} {np.asarray(v).dtype}, not text")
        if as_json:
            try:
                return json.loads(v)
            except ValueError:
                self.fail(f"{path}@{key}", "is not valid JSON")
        return v


def object_address(obj) -> tuple:
    """Where an object lives in its file (the same for every hard link to it)."""
    info = h5py.h5o.get_info(obj.id)
    return (info.fileno, info.addr)


def _utf8(v) -> bool:
    """Text (bytes, str, or an array of them) that is valid UTF-8; anything else passes."""
    items = v.ravel().tolist() if isinstance(v, np.ndarray) and v.dtype.kind in "OSU" else [v]
    for x in items[:100000]:
        try:
            if isinstance(x, bytes):
                x.decode("utf-8")
            elif isinstance(x, str):
                x.encode("utf-8")
        except UnicodeError:
            return False
    return True


def _describe(ds) -> str:
    try:
        return f"{ds.dtype} of shape {list(ds.shape)}"
    except Exception:  # noqa: BLE001
        return type(ds).__name__


def check_run_file(f: h5py.File, source: str) -> None:
    """A run file (``kind = run``): every member readable, no external or dangling link, the layout's members of
    the right type and shape."""
    c = Checker(f, source)
    c.readable()
    root = {k: c.attr_text("/", f, k) for k in ("kind", "status", "name", "message")}
    c.schema()
    c.text("/config")
    c.text("/config_resolved", json_dict=True)
    sizes: dict = {}
    for mg in ("/model", "/controller_model"):
        g = c.hard(mg)
        if g is None:
            continue
        if not isinstance(g, h5py.Group):
            c.fail(mg, "a dataset where ilcrun writes a group")
        c.text(f"{mg}/urdf", required=True)
        names = c.strings(f"{mg}/joint_names")
        act = c.strings(f"{mg}/actuated")
        if names is not None:
            sizes["n"] = len(names)
        if act is not None:
            sizes["m"] = len(act)
        for key in ("K", "H", "q_rest"):
            c.array(f"{mg}/{key}", ("n",), sizes)
        c.array(f"{mg}/S", ("n", "m"), sizes)
        c.array(f"{mg}/gravity", (3,), sizes)
        c.array(f"{mg}/link_mass", ("n",), sizes)
    if c.hard("/model/C") is not None:
        c.array("/model/C", ("p", "n"), sizes)
    t = c.array("/reference/t", ("N",), sizes)
    c.array("/reference/y_d", ("N", "p", "k"), sizes)
    del t
    groups = []
    it = c.hard("/iterations")
    if it is None and root["status"] == "complete":
        c.fail("/iterations", "missing in a complete run (its learning trials)")
    if it is not None:
        if not isinstance(it, h5py.Group):
            c.fail("/iterations", "a dataset where ilcrun writes a group")
        names = list(it.keys())
        if names != [f"{j:04d}" for j in range(len(names))]:
            shown = ", ".join(names[:6]) + (" ..." if len(names) > 6 else "")
            c.fail("/iterations", f"holds {shown}; ilcrun writes the trials 0000 .. J-1 without a gap")
        groups += [f"/iterations/{k}" for k in names]
    if c.hard("/evaluation") is not None:
        groups.append("/evaluation")
    for gp in groups:
        g = c.hard(gp)
        if not isinstance(g, h5py.Group):
            c.fail(gp, "a dataset where ilcrun writes a rollout group")
        for key, dims in ROLLOUT_SHAPES.items():
            c.array(f"{gp}/{key}", dims, sizes)
        if c.hard(f"{gp}/D") is not None:
            c.array(f"{gp}/D", ("N", "p", "m"), sizes)
        for key in ("rms", "diverged", "diverged_at"):
            c.attr_num(gp, g, key)
        c.attr_text(gp, g, "reason")
        c.attr_text(gp, g, "disturbances", as_json=True)
    s = c.hard("/summary")
    if s is not None:
        c.array("/summary/rms", ("J",), sizes)
        c.attr_num("/summary", s, "iterations_done")
        c.attr_num("/summary", s, "evaluation_rms")
    st = c.hard("/stability")
    if st is not None:
        if not isinstance(st, h5py.Group):
            c.fail("/stability", "a dataset where ilcrun writes a group")
        for k in st.keys():
            ds = c.hard(f"/stability/{k}")
            if isinstance(ds, h5py.Dataset) and ds.dtype.kind not in "fiubc":
                c.fail(f"/stability/{k}", f"holds {_describe(ds)}, not numbers")
        if "n" in sizes:
            sizes["2n"] = 2 * sizes["n"]
        for k, dims in STABILITY_SHAPES.items():
            c.array(f"/stability/{k}", dims, sizes, kind="fiubc")
    dg = c.hard("/diagnostics")
    if isinstance(dg, h5py.Group):
        for k in ("D_min", "D_max", "D_sign", "rho_ff_max", "rho_fb_max"):
            c.array(f"/diagnostics/{k}", ("J",), sizes)
        for k in ("spectral_radius", "sigma_max", "growth", "growth_iterations", "samples", "dt"):
            c.array(f"/diagnostics/{k}", (), sizes)
        c.array("/diagnostics/growth_curve", ("G", 2), sizes)
    law = c.hard("/law")
    if law is not None:
        c.attr_text("/law", law, "description", as_json=True)


SWEEP_ROW = {"status": "SO",  # fixed-length bytes (schemas 1-2) or UTF-8 strings (3)
             "final_rms": "fiu", "iterations_done": "iu", "iterations_to_tol": "iu", "stable": "biu",
             "stiffness_distance": "fiu", "wall_s": "fiu", "kappa": "fiu"}


def _unfinished_points(c: Checker) -> set[str]:
    """The point groups not marked done (or whose attributes cannot be read): a killed sweep may have cut them."""
    out: set[str] = set()
    try:
        pts: Any = c.f["points"] if isinstance(c.f.get("points", getlink=True), h5py.HardLink) else None
        names = list(pts.keys()) if isinstance(pts, h5py.Group) else []
    except Exception:  # noqa: BLE001 - the points index itself: readable() will name it
        return out
    for gid in names:
        try:
            g = pts[gid]
            if isinstance(g, h5py.Group) and not bool(g.attrs.get("done", False)):
                out.add(f"/points/{gid}")
        except Exception:  # noqa: BLE001
            out.add(f"/points/{gid}")
    return out


def check_sweep_file(f: h5py.File, source: str, finished_only: bool = False) -> None:
    """A sweep file (``kind = sweep``). With ``finished_only`` (``--resume``) the point groups not marked done, which
    a killed sweep may have left cut, are not read: they are simulated again."""
    c = Checker(f, source)
    c.schema()
    if finished_only:
        c.readable(skip=_unfinished_points(c))
    else:
        c.readable()
    c.text("/config")
    c.text("/sweep")
    t = c.hard("/table")
    axes = None
    if t is None and not finished_only:  # every sweep file ilcrun places has its table (a resume rebuilds it)
        c.fail("/table", "missing (every sweep file holds its result table)")
    if t is not None and not finished_only:
        if not isinstance(t, h5py.Dataset) or t.dtype.names is None or t.ndim != 1:
            c.fail("/table", f"holds {_describe(t)}, not a one-dimensional table (compound dataset)")
        for col, kinds in SWEEP_ROW.items():
            if col in t.dtype.names and t.dtype[col].kind not in kinds:
                c.fail(f"/table column {col}", f"is {t.dtype[col]}")
        axes = c.attr_text("/table", t, "axes", as_json=True)
        if axes is not None and (not isinstance(axes, list) or not all(isinstance(a, str) for a in axes)):
            c.fail("/table@axes", "is not a JSON list of config paths")
        c.attr_num("/table", t, "kappa")
    pts = c.hard("/points")
    if pts is None:
        return
    if not isinstance(pts, h5py.Group):
        c.fail("/points", "a dataset where ilcrun writes a group")
    for gid in pts.keys():
        gp = f"/points/{gid}"
        link = pts.get(gid, getlink=True)
        if not isinstance(link, h5py.HardLink):
            c.fail(gp, f"a {type(link).__name__} where ilcrun writes a point group")
        try:
            g = pts[gid]
            done = bool(g.attrs.get("done", False)) if isinstance(g, h5py.Group) else True
        except Exception as exc:  # noqa: BLE001
            if finished_only:
                continue  # a cut point: simulated again
            c.fail(gp, f"unreadable ({_why(exc)})")
        if not isinstance(g, h5py.Group):
            c.fail(gp, "a dataset where ilcrun writes a point group")
        if finished_only and not done:
            continue
        if not done:
            continue
        c.attr_text(gp, g, "params_key", required=True)
        params = c.attr_text(gp, g, "params", required=True, as_json=True)
        if not isinstance(params, dict):
            c.fail(f"{gp}@params", "is not a JSON object of axis values")
        if axes:
            miss = [a for a in axes if a not in params]
            if miss:
                c.fail(f"{gp}@params", f"has no value for the axis {miss[0]}")
        c.attr_num(gp, g, "index", required=True)
        c.attr_text(gp, g, "status", required=True)
        for k in ("final_rms", "iterations_done", "iterations_to_tol", "stable", "stiffness_distance", "wall_s"):
            c.attr_num(gp, g, k, required=True)
