"""HDF5 result files (h5py). The layout is documented in the README (schema version 1).

Safety: the file is written under a temporary name in the target folder
(``.<name>.<pid>.tmp``) and renamed into place with :func:`os.replace` only when the run
has finished; each finished rollout is flushed, so a killed run leaves a readable
temporary file with status ``incomplete``. An existing target is never replaced unless
``force`` is given, and then only by a finished file: an interrupted or failed run puts
its incomplete file in place only where no file exists, else leaves it under the temporary name.
"""

from __future__ import annotations

import datetime as _dt
import errno as _errno
import functools
import io
import json
import os
import shutil
import tempfile
from pathlib import Path

import h5py
import numpy as np
import pinocchio as pin

from . import SCHEMA_VERSION, __version__
from .errors import IlcrunError, OutputExistsError

_COMP = dict(compression="gzip", compression_opts=4, shuffle=True)
#: HDF5 files whose writes failed for want of space: kept open, never flushed (see AtomicH5.abort)
_BROKEN: list = []


def _ds(group: h5py.Group, name: str, data, compress: bool = True) -> None:
    arr = np.asarray(data)
    if compress and arr.size >= 256:
        group.create_dataset(name, data=arr, chunks=True, **_COMP)
    else:
        group.create_dataset(name, data=arr)


def _text(group: h5py.Group, name: str, text: str) -> None:
    group.create_dataset(name, data=text, dtype=h5py.string_dtype("utf-8"))


class OutputError(IlcrunError):
    """The result file cannot be written where asked (folder not creatable or not writable)."""


class DiskFullError(OutputError):
    """No space left on the device of the result file; the rollouts flushed before are kept (status incomplete)."""


#: a rollout is written only when the folder has room for its arrays (uncompressed) plus this much
SPACE_MARGIN = 1 << 20


def is_enospc(exc: BaseException) -> bool:
    """An OSError with errno ENOSPC, or HDF5's wrapped form of one (its message quotes errno = 28)."""
    if isinstance(exc, DiskFullError):
        return True
    if isinstance(exc, OSError) and exc.errno == _errno.ENOSPC:
        return True
    text = str(exc)
    return f"errno = {_errno.ENOSPC}," in text or "No space left on device" in text


def _full(self, where) -> DiskFullError:
    self.broken = True  # the HDF5 file must not be flushed or closed again (HDF5 can crash on it)
    exc = DiskFullError(f"{getattr(self, 'path', where)}: no space left on device ({where})")
    exc.hard = True
    return exc


def guard_space(fn):
    """Turn a failed write for want of space into one DiskFullError and mark the writer ``broken``.

    HDF5 writes buffered chunks when a dataset is closed, and h5py reports a failure there only as an "exception
    ignored" (it cannot raise from a destructor): those are caught by a temporary ``sys.unraisablehook``."""

    @functools.wraps(fn)
    def wrapper(self, *a, **k):
        import sys

        hit: list[BaseException] = []
        old = sys.unraisablehook

        def hook(u):
            if u.exc_value is not None and is_enospc(u.exc_value):
                hit.append(u.exc_value)
            else:
                old(u)

        sys.unraisablehook = hook
        old_err, sys.stderr = sys.stderr, io.StringIO()  # h5py also prints those tracebacks itself
        tmp = getattr(self, "tmp", None)
        where = tmp.parent if tmp is not None else "the result file's folder"
        try:
            out = fn(self, *a, **k)
        except DiskFullError as exc:
            if getattr(exc, "hard", False):
                self.broken = True
            raise
        except (OSError, RuntimeError, ValueError, KeyError) as exc:
            if not (hit or is_enospc(exc)):
                raise
            raise _full(self, where) from None
        finally:
            sys.unraisablehook = old
            said, sys.stderr = sys.stderr.getvalue(), old_err
            if said and not (hit or "No space left on device" in said):
                sys.stderr.write(said)
        if hit or "No space left on device" in said:
            raise _full(self, where)
        return out

    return wrapper


def check_space(self, nbytes: int) -> None:
    """Refuse to start writing ``nbytes`` (plus a margin) into a folder that has not that much room left."""
    tmp = getattr(self, "tmp", None)
    if tmp is None:
        return
    try:
        free = shutil.disk_usage(tmp.parent).free
    except OSError:
        return
    if free < nbytes + SPACE_MARGIN:
        raise DiskFullError(f"{self.path}: no space left on device ({tmp.parent}: {free} bytes free, the next rollout "
                            f"needs up to {nbytes + SPACE_MARGIN})")


def prepare_folder(path: Path) -> None:
    """The result file's folder exists (or is created) and takes a new file, else one OutputError line."""
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        why = " ".join(str(exc.strerror or exc.__class__.__name__).split())
        raise OutputError(f"{path}: cannot write a result file there ({why}: {exc.filename or path.parent})") from None
    try:
        tempfile.TemporaryFile(dir=path.parent).close()
    except OSError as exc:  # the probe's own name says nothing: name the folder
        why = " ".join(str(exc.strerror or exc.__class__.__name__).split())
        raise OutputError(f"{path}: cannot write a result file there ({why}: {path.parent})") from None


def check_target(path: Path, force: bool) -> None:
    if path.exists() and not force:
        raise OutputExistsError(f"{path}: result file exists; use --force to replace it or -o to choose another file")
    if path.exists() and path.is_dir():
        raise OutputExistsError(f"{path}: is a directory, not a result file")


class AtomicH5:
    """Closing rules shared by the run and sweep writers (``self.f`` open on ``self.tmp``, target ``self.path``).

    An exception inside the ``with`` block closes the file as ``incomplete`` (``abort``); a finished file is renamed
    into place by the writer's ``finish``; an aborted one only where no file exists yet.
    """

    f: h5py.File | None
    tmp: Path
    path: Path
    final_path: Path | None

    def __exit__(self, exc_type, exc, tb) -> None:
        if self.f is not None and exc_type is not None:
            self.abort("interrupted" if exc_type is KeyboardInterrupt else f"{exc_type.__name__}: {exc}")

    def _close(self, status: str, message: str = "") -> None:
        self.f.attrs["status"] = status
        self.f.attrs["message"] = message
        self.f.close()
        self.f = None

    def abort(self, reason: str) -> Path:
        """Close as ``incomplete``; put it in place only if no file is there (even with --force)."""
        if self.f is None:
            return self.final_path or self.tmp
        if getattr(self, "broken", False):  # a write failed for want of space: the file holds what was flushed
            _BROKEN.append(self.f)  # never closed (closing would write again); the process ends without flushing it
            self.f = None
            self.final_path = self.tmp
            return self.tmp
        self._close("incomplete", reason)
        if not self.path.exists():
            os.replace(self.tmp, self.path)
            self.final_path = self.path
        else:
            self.final_path = self.tmp
        return self.final_path


class ResultWriter(AtomicH5):
    """Write one run's result file; use as a context manager around the run."""

    def __init__(self, path: str | Path, force: bool = False):
        self.path = Path(path)
        self.force = force
        check_target(self.path, force)
        prepare_folder(self.path)  # the folder must exist (or be creatable) and take a new file: fail here, before any work
        self.tmp = self.path.parent / f".{self.path.name}.{os.getpid()}.tmp"
        self.f: h5py.File | None = None
        self.final_path: Path | None = None

    @guard_space
    def __enter__(self) -> "ResultWriter":
        self.f = h5py.File(self.tmp, "w")
        a = self.f.attrs
        a["ilcrun_version"] = __version__
        a["schema_version"] = SCHEMA_VERSION
        a["created_utc"] = _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds")
        a["pinocchio_version"] = pin.__version__
        a["casadi_version"] = _casadi_version()
        a["status"] = "incomplete"
        a["kind"] = "run"
        self.f.flush()
        return self

    # ------------------------------------------------------------------ content
    @guard_space
    def write_header(self, exp) -> None:
        f = self.f
        lc = exp.loaded
        f.attrs["name"] = lc.name
        _text(f, "config", lc.text)
        _text(f, "config_resolved", lc.resolved_json())
        g = f.create_group("model")
        for mdl, grp in ((exp.plant, g),) + (() if exp.ctrl is exp.plant else ((exp.ctrl, f.create_group("controller_model")),)):
            _text(grp, "urdf", mdl.urdf_text)
            grp.create_dataset("joint_names", data=np.array(mdl.joint_names, dtype=object), dtype=h5py.string_dtype())
            grp.create_dataset("actuated", data=np.array(mdl.actuated, dtype=object), dtype=h5py.string_dtype())
            _ds(grp, "K", mdl.K)
            _ds(grp, "H", mdl.H)
            _ds(grp, "q_rest", mdl.q_rest)
            _ds(grp, "S", mdl.S)
            _ds(grp, "gravity", mdl.gravity)
            for key, val in mdl.link_parameters().items():
                _ds(grp, key, val)
            grp.attrs["urdf_source"] = mdl.source
            if getattr(mdl, "factors", None) is not None:
                grp.attrs["factors"] = json.dumps(mdl.factors)
        if exp.output.linear:
            _ds(g, "C", exp.output.C)
        g.attrs["output"] = json.dumps(exp.output.describe())
        g.attrs["relative_degree"] = exp.r
        g.attrs["controller_model_is_plant"] = exp.ctrl is exp.plant
        law = f.create_group("law")
        law.attrs["description"] = json.dumps(exp.law.describe())
        law.attrs["gain_rule"] = exp.law.gain_rule
        law.attrs["feedback_scale"] = exp.law.scale_fb
        law.attrs["loop_resolution"] = exp.law.loop
        law.attrs["backend"] = exp.backend  # simulation.backend as resolved (casadi | pinocchio); /config_resolved has what was asked
        _ds(law, "ups_fb", exp.law.ups_fb)
        _ds(law, "ups_ff", exp.law.ups_ff)
        ref = f.create_group("reference")
        _ds(ref, "t", exp.t)
        _ds(ref, "y_d", exp.y_d)
        f.flush()

    @guard_space
    def write_rollout(self, name: str, ro) -> None:
        check_space(self, sum(np.asarray(getattr(ro, k)).nbytes for k in ("t", "q", "dq", "ddq", "u", "u_ff", "u_fb", "y",
                                                                          "e", "e_fb", "D") if getattr(ro, k, None) is not None))
        g = self.f.require_group(os.path.dirname(name) or "/").create_group(os.path.basename(name))
        for key in ("t", "q", "dq", "ddq", "u", "u_ff", "u_fb", "y", "e", "e_fb", "D"):
            _ds(g, key, getattr(ro, key))
        for key in ("D_plant", "noise"):
            if getattr(ro, key, None) is not None:
                _ds(g, key, getattr(ro, key))
        g.attrs["rms"] = ro.rms
        g.attrs["diverged"] = ro.diverged
        g.attrs["diverged_at"] = np.nan if ro.diverged_at is None else ro.diverged_at
        g.attrs["reason"] = ro.reason
        g.attrs["disturbances"] = json.dumps(ro.disturbances)
        self.f.flush()

    def write_iteration(self, j: int, ro) -> None:
        self.write_rollout(f"iterations/{j:04d}", ro)

    def on_rollout(self, kind: str, j: int | None, ro) -> None:
        """The ``Experiment.run`` callback: a learning iteration or the evaluation rollout, flushed."""
        if kind == "iteration":
            self.write_iteration(j, ro)
        else:
            self.write_rollout("evaluation", ro)

    @guard_space
    def write_summary(self, result) -> None:
        s = self.f.require_group("summary")
        _ds(s, "rms", result.rms, compress=False)
        s.attrs["iterations_done"] = len(result.iterations)
        if result.evaluation is not None:
            s.attrs["evaluation_rms"] = result.evaluation.rms

    @guard_space
    def write_analysis(self, an) -> None:
        """/stability (when the equilibrium was found) and /diagnostics."""
        f = self.f
        if an.stability is not None:
            g = f.create_group("stability")
            for k, v in an.stability.datasets().items():
                g.create_dataset(k, data=np.asarray(v))
            g.attrs["guess_source"] = an.stability.guess_source
            g.attrs["notes"] = json.dumps(an.stability.notes)
            g.attrs["definition_K_closed"] = ("K_fb = K - S du/dq at the rest point (the core's step linearised as "
                                              "implemented, q' and y''_prev held)")
            g.attrs["loop"] = an.stability.loop
            g.attrs["linearised"] = "discrete step map of the closed-loop core; eig_closed = log(eig_closed_discrete)/dt"
        d = f.create_group("diagnostics")
        d.attrs["problems"] = json.dumps(an.problems)
        if an.diagnostics:
            for key in an.diagnostics[0]:
                d.create_dataset(key, data=np.array([x[key] for x in an.diagnostics]))
        c = an.certificate
        if c is not None:
            d.attrs["verdict"] = c.verdict
            d.attrs["certificate"] = c.summary()
            d.attrs["about"] = c.about
            d.attrs["notes"] = json.dumps(c.notes)
            d.attrs["explanation"] = c.explanation()
            for k in ("spectral_radius", "sigma_max", "growth", "growth_iterations", "samples", "dt"):
                d.create_dataset(k, data=getattr(c, k))
            if c.growth_curve is not None:
                d.create_dataset("growth_curve", data=c.growth_curve)
        f.flush()

    # ------------------------------------------------------------------ closing
    @guard_space
    def finish(self, result) -> Path:
        self.write_summary(result)
        self._close(result.status, result.message)
        os.replace(self.tmp, self.path)
        self.final_path = self.path
        return self.path


# ---------------------------------------------------------------------- reading

def read_rollout(g: h5py.Group) -> dict:
    out = {k: g[k][()] for k in g.keys()}
    out.update({k: g.attrs[k] for k in g.attrs.keys()})
    return out


def read_result(path: str | Path) -> dict:
    """The whole file as nested dicts of numpy arrays (for tests, reports and scripts)."""
    with h5py.File(path, "r") as f:
        res = {"attrs": dict(f.attrs), "config": f["config"][()].decode(), "config_resolved": json.loads(f["config_resolved"][()])}
        res["model"] = {k: f["model"][k][()] for k in f["model"].keys()}
        res["reference"] = {k: f["reference"][k][()] for k in f["reference"].keys()}
        res["iterations"] = [read_rollout(f["iterations"][k]) for k in sorted(f["iterations"].keys())] if "iterations" in f else []
        res["evaluation"] = read_rollout(f["evaluation"]) if "evaluation" in f else None
        res["summary"] = {k: f["summary"][k][()] for k in f["summary"].keys()} if "summary" in f else {}
        for grp in ("stability", "diagnostics"):
            res[grp] = ({k: f[grp][k][()] for k in f[grp].keys()} | dict(f[grp].attrs)) if grp in f else None
    return res


def _casadi_version() -> str:
    try:
        import casadi

        return str(casadi.__version__)
    except Exception:  # pragma: no cover - casadi is a dependency
        return "not installed"
