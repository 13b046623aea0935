"""Result files as xarray and pandas objects (optional extra ``pip install ilcrun[xarray]``).

:func:`trial_dataset` gives one rollout as an :class:`xarray.Dataset` with the dimensions of
:data:`ilcrun.results.names.DIMS` (``time``, ``joint``, ``input``, ``output``, ``derivative``) and their coordinates,
each variable with its ``units`` and ``description``; it reads schemas 1-3 alike (the names and units come from the
layout table, not from the file). :func:`sweep_table` gives a sweep's /table as a :class:`pandas.DataFrame`, one row
per point (index ``point``), text columns as ``str``.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from ilcrun.results import names as N
from ilcrun.results.readers import RunFile
from ilcrun.results.sweep_readers import SweepFile

if TYPE_CHECKING:
    import pandas
    import xarray


def _need(module: str):
    import importlib

    try:
        return importlib.import_module(module)
    except ImportError:
        from ilcrun.errors import IlcrunError

        raise IlcrunError(f"{module} is not installed; install the optional extra: "
                          "pip install 'ilcrun[xarray]'") from None


def trial_dataset(path: str | Path, trial: int | str | None) -> "xarray.Dataset":
    """Learning trial ``trial`` (an int j) or the evaluation rollout (``"evaluation"`` or ``None``) of a run file as
    an ``xarray.Dataset``; the rollout's attributes (rms, diverged, ...) are the Dataset's attributes."""
    xr = _need("xarray")
    from ilcrun.results.describe import fill_units, output_names, unit_substitutions

    j = None if trial is None or trial == N.EVALUATION else int(trial)
    with RunFile(path) as run:
        g = run.trial_group(j)
        subst = unit_substitutions(run.h5, N.MODEL)
        try:
            out_desc = json.loads(run.h5[N.MODEL].attrs.get("output", "{}")) if N.MODEL in run.h5 else {}
        except (TypeError, ValueError):
            out_desc = {}
        data_vars = {}
        for key in list(N.ROLLOUT_KEYS) + list(N.ROLLOUT_OPTIONAL):
            if key == "t" or key not in g:
                continue
            units, dims, desc = N.DATASETS[("rollout", key)]
            arr = g[key][()]
            if arr.ndim != len(dims):
                dims = tuple(f"{key}_{i}" for i in range(arr.ndim))
            data_vars[key] = (dims, arr, {"units": fill_units(units, subst), "description": desc})
        t = g["t"][()]
        shapes = {d: s for v in data_vars.values() for d, s in zip(v[0], v[1].shape, strict=True)}
        coords: dict[str, tuple] = {"time": ("time", t, {"units": "s", "description": N.DIMS["time"]})}
        names = {"joint": run.joint_names, "input": run.actuated,
                 "output": output_names(out_desc, shapes.get("output", 0)),
                 "derivative": list(range(shapes.get("derivative", 0)))}
        for dim, values in names.items():
            if dim in shapes:
                vals = values if len(values) == shapes[dim] else list(range(shapes[dim]))
                coords[dim] = (dim, np.asarray(vals), {"description": N.DIMS[dim]})
        attrs = {k: (v.decode() if isinstance(v, bytes) else v) for k, v in g.attrs.items()}
        attrs.update(run=run.name, trial="evaluation" if j is None else j, file=str(path))
    return xr.Dataset(data_vars, coords=coords, attrs=attrs)


def sweep_table(path: str | Path) -> "pandas.DataFrame":
    """The /table of a sweep file as a ``pandas.DataFrame`` (one row per finished point, index ``point``; text as
    ``str``; a ``kappa`` column with each point's own kappa also for files written before it was a column)."""
    pd = _need("pandas")
    with SweepFile(path) as sw:
        table = sw.table
        kappa = sw.kappa
        ids = sw.point_ids()
        attrs = sw.table_attrs
    df = pd.DataFrame({name: table[name] for name in table.dtype.names})
    if "kappa" not in df.columns:
        df["kappa"] = kappa
    if len(ids) == len(df) and all(i.isdigit() for i in ids):
        df.index = pd.Index([int(i) for i in ids], name="point")
    else:
        df.index.name = "point"
    for col in df.columns:
        if df[col].dtype == object:
            df[col] = df[col].astype(str)
    try:
        df.attrs["units"] = json.loads(attrs["units"]) if "units" in attrs else {}
    except (TypeError, ValueError):
        df.attrs["units"] = {}
    return df
