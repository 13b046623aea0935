"""Make an assembled result file describe itself (schema 3): units, descriptions and named axes.

:func:`describe_run` and :func:`describe_point` run on the assembled file (not on the run folder's pieces: an HDF5
object copy between files does not carry dimension-scale references). Every dataset listed in
:data:`ilcrun.results.names.DATASETS` gets the attributes ``units`` and ``description``; every axis of an array is
attached to the dimension scale named in that table. A scale is a coordinate dataset named like its dimension, created
once per scope (the root of a run file, a ``/points/<id>`` group of a sweep file): ``time`` = t [s], ``joint`` /
``input`` = joint names, ``output`` = output names, ``derivative`` = 0 .. r, others the indices 0 .. n-1.
A dataset the table does not know gets ``<name>_<axis>`` index scales and the description "(not described)", so that
no axis is ever left unnamed.
"""

from __future__ import annotations

import json
from typing import Callable

import h5py
import numpy as np

from ilcrun.results import names as N

Values = Callable[[int], np.ndarray]


def _text_array(items: list[str]) -> np.ndarray:
    return np.array([str(s) for s in items], dtype=object)


class _Scope:
    """The coordinate datasets of one scope group, created on first use with the right length."""

    def __init__(self, group: h5py.Group, values: dict[str, Values]):
        self.group = group
        self.values = values
        self._made: dict[tuple[str, int], h5py.Dataset] = {}  # h5py lookups are what costs: each scale found once

    def scale(self, dim: str, n: int) -> h5py.Dataset:
        key = (dim, n)
        if key not in self._made:
            self._made[key] = self._scale(dim, n)
        return self._made[key]

    def _scale(self, dim: str, n: int) -> h5py.Dataset:
        g = self.group
        if dim in g and isinstance(g[dim], h5py.Dataset):
            ds = g[dim]
            if ds.shape == (n,):
                if not ds.is_scale:  # written by the point's worker (names): made the scale here
                    ds.make_scale(dim)
                    ds.attrs["units"] = ""
                    ds.attrs["description"] = N.DIMS.get(dim, f"index along {dim}")
                return ds
            dim = f"{dim}_{n}"  # two lengths of one dimension in a scope (should not happen): keep both, named apart
            if dim in g:
                return g[dim]
        make = self.values.get(dim.split("_")[0] if dim not in self.values else dim)
        data = make(n) if make is not None else np.arange(n)
        if len(data) != n:
            data = np.arange(n)
        if np.asarray(data).dtype.kind in "OUS":
            ds = g.create_dataset(dim, data=_text_array(list(np.asarray(data).tolist())), dtype=h5py.string_dtype())
            ds.attrs["units"] = ""
        else:
            arr = np.asarray(data)
            comp = dict(chunks=True, compression="gzip", compression_opts=1, shuffle=True) if arr.size >= 256 else {}
            ds = g.create_dataset(dim, data=arr, **comp)
            ds.attrs["units"] = "s" if dim == "time" else "1"
        ds.make_scale(dim)
        ds.attrs["description"] = N.DIMS.get(dim, f"index along {dim}")
        return ds


_SCALE_ATTRS = ("DIMENSION_LIST", "REFERENCE_LIST", "CLASS", "NAME")


def strip_scales(g: h5py.Group) -> None:
    """Remove the dimension-scale bookkeeping of every dataset under ``g`` (after an object copy from another file,
    whose references would point into that file); :func:`describe_point` attaches them anew."""
    def visit(_name: str, obj) -> None:
        if isinstance(obj, h5py.Dataset):
            for a in _SCALE_ATTRS:
                if a in obj.attrs:
                    del obj.attrs[a]
    g.visititems(visit)


def fill_units(units: str, subst: dict[str, str]) -> str:
    for k, v in subst.items():
        units = units.replace(k, v)
    return units


_TEXT = h5py.string_dtype("utf-8")
_TEXT_TYPE = h5py.h5t.py_create(_TEXT, logical=True)
_SCALAR = h5py.h5s.create(h5py.h5s.SCALAR)


def set_text_attr(obj: h5py.HLObject, name: str, text: str) -> None:
    """``obj.attrs[name] = text`` (a scalar variable-length UTF-8 string, replacing one there), with h5py's low-level
    calls: the same attribute at a fraction of the cost of h5py's generic attribute path (type guessing, array
    conversion), which is most of what describing a file with hundreds of datasets costs."""
    key = name.encode()
    if h5py.h5a.exists(obj.id, key):
        h5py.h5a.delete(obj.id, key)
    h5py.h5a.create(obj.id, key, _TEXT_TYPE, _SCALAR).write(np.array(text, dtype=_TEXT))


def _annotate(ds: h5py.Dataset, kind: str, name: str, scope: _Scope, subst: dict[str, str]) -> None:
    spec = N.DATASETS.get((kind, name))
    shape = ds.shape
    if spec is None:
        units, dims, desc = "", tuple(f"{name}_{i}" for i in range(len(shape))), "(not described)"
    else:
        units, dims, desc = spec
    set_text_attr(ds, "units", fill_units(units, subst))
    set_text_attr(ds, "description", desc)
    if len(shape) != len(dims):  # an unexpected shape: name the axes after the dataset rather than guess
        dims = tuple(f"{name}_{i}" for i in range(len(shape)))
    did = ds.id
    for axis, dim in enumerate(dims):  # (h5py's ds.dims[axis] calls, without building a proxy per call)
        if h5py.h5ds.get_num_scales(did, axis):
            continue
        sc = scope.scale(dim, shape[axis])
        if sc.id == did:
            continue
        h5py.h5ds.attach_scale(did, sc.id, axis)
        h5py.h5ds.set_label(did, axis, dim.encode())


def _annotate_group(g: h5py.Group, kind: str, scope: _Scope, subst: dict[str, str]) -> None:
    for name in list(g):
        if kind in ("root", "point") and name in N.DIMS:  # a coordinate (made a scale when first used)
            continue
        if g.get(name, getclass=True) is not h5py.Dataset:
            continue
        obj = g[name]
        if not h5py.h5ds.is_scale(obj.id):
            _annotate(obj, kind, name, scope, subst)


def unit_substitutions(f: h5py.Group, model_path: str) -> dict[str, str]:
    """{q}: rad (or m for prismatic joints), {y}: the output's unit, {u}: N m (N for prismatic inputs)."""
    joint_u, out_u, in_u = "rad", "rad", "N m"
    model = f if model_path in ("", ".") else f.get(model_path)
    if isinstance(model, h5py.Group) and "joint_units" in model.attrs:
        ju = json.loads(model.attrs["joint_units"])
        joint_u = ju[0] if len(set(ju)) == 1 else "rad|m"
        in_u = "N m" if joint_u == "rad" else "N" if joint_u == "m" else "N m|N"
    out = {}
    if isinstance(model, h5py.Group) and "output" in model.attrs:
        try:
            out = json.loads(model.attrs["output"])
        except (TypeError, ValueError):
            out = {}
    kind = out.get("kind", "linear")
    out_u = "m" if kind == "frame_position" else "rad" if kind == "frame_angle" else joint_u
    return {N.JOINT_U: joint_u, N.OUTPUT_U: out_u, N.INPUT_U: in_u}


def output_names(describe: dict, p: int) -> list[str]:
    """Names of the p outputs: a frame position's components (``x``, ``y``, ``z``), else ``y1`` .. ``yp``."""
    if describe.get("kind") == "frame_position" and len(describe.get("components", [])) == p:
        return [str(c) for c in describe["components"]]
    return [f"y{i + 1}" for i in range(p)]


def _coord_values(f: h5py.Group, model_path: str, t: np.ndarray | None) -> dict[str, Values]:
    model = f if model_path in ("", ".") else f.get(model_path)

    def strings(key: str) -> Values:
        def get(n: int) -> np.ndarray:
            if isinstance(model, h5py.Group) and key in model:
                v = [x.decode() if isinstance(x, bytes) else str(x) for x in model[key][()]]
                if len(v) == n:
                    return np.array(v, dtype=object)
            return np.arange(n)
        return get

    def outputs(n: int) -> np.ndarray:
        d = {}
        if isinstance(model, h5py.Group) and "output" in model.attrs:
            try:
                d = json.loads(model.attrs["output"])
            except (TypeError, ValueError):
                d = {}
        return np.array(output_names(d, n), dtype=object)

    vals: dict[str, Values] = {"joint": strings("joint_names"), "joint_col": strings("joint_names"),
                               "input": strings("actuated"), "output": outputs, "output_col": outputs,
                               "xyz": lambda n: np.array(["x", "y", "z"][:n], dtype=object),
                               "xyz_col": lambda n: np.array(["x", "y", "z"][:n], dtype=object)}
    if t is not None:
        vals["time"] = lambda n: t if len(t) == n else np.arange(n)
    return vals


def describe_run(f: h5py.File) -> None:
    """Units, descriptions and dimension scales for every dataset of an assembled run file (coordinates at the
    root)."""
    t = f[N.REFERENCE]["t"][()] if N.REFERENCE in f and "t" in f[N.REFERENCE] else None
    scope = _Scope(f, _coord_values(f, N.MODEL, t))
    subst = unit_substitutions(f, N.MODEL)
    _describe_tree(f, scope, subst, root_kind="root")


def describe_point(g: h5py.Group, model: h5py.Group | None = None) -> None:
    """The same for one ``/points/<id>`` group of a sweep file (its coordinates in the point group)."""
    t = None
    for path in (N.EVALUATION, N.ITERATIONS):
        if path in g:
            sub = g[path]
            if isinstance(sub, h5py.Group) and N.ITERATIONS == path and len(sub):
                sub = sub[sorted(sub.keys())[0]]
            if isinstance(sub, h5py.Group) and "t" in sub:
                t = sub["t"][()]
                break
    src = model if model is not None else g
    scope = _Scope(g, _coord_values(src, "" if model is None else N.MODEL, t))
    subst = unit_substitutions(src, "" if model is None else N.MODEL)
    _describe_tree(g, scope, subst, root_kind="point")
    for name, obj in list(g.items()):  # coordinates no array used (no rollout stored): scales all the same
        if name in N.DIMS and isinstance(obj, h5py.Dataset) and obj.ndim == 1 and not obj.is_scale:
            scope.scale(name, obj.shape[0])


def describe_sweep(f: h5py.File) -> None:
    """Units and descriptions of a sweep file's root datasets (the points are :func:`describe_point`'s)."""
    for name, obj in f.items():
        if isinstance(obj, h5py.Dataset) and name not in (N.TABLE, "point") and ("root", name) in N.DATASETS:
            obj.attrs["units"], _, obj.attrs["description"] = N.DATASETS[("root", name)]


def _describe_tree(top: h5py.Group, scope: _Scope, subst: dict[str, str], root_kind: str) -> None:
    _annotate_group(top, root_kind, scope, subst)
    for key, obj in list(top.items()):
        if not isinstance(obj, h5py.Group):
            continue
        if key == N.ITERATIONS:
            for sub in obj.values():
                if isinstance(sub, h5py.Group):
                    _annotate_group(sub, "rollout", scope, subst)
        elif key in N.GROUP_KIND:
            _annotate_group(obj, N.GROUP_KIND[key], scope, subst)
