"""The run writer: one run's HDF5 result file (h5py). The layout is the README's (schema version 3); the names are
:mod:`ilcrun.results.names`.

Safety (see :mod:`ilcrun.results.durable`): while a run is going nothing is written into the result file. The header and
every finished rollout are small files of the run folder ``.<name>.<pid>.run/`` next to the result (temporary name,
fsync, rename; the folder is fsynced after the header, not after each rollout: a power loss may lose the last
rollouts' names, a kill loses nothing renamed), so a kill at any write loses at most the rollout being written;
``ilcrun run --resume`` continues from them. At the end the result is assembled under ``.<name>.<pid>.tmp``
(the pieces' objects copied as stored, not recompressed), fsynced and placed with
:func:`ilcrun.results.durable.place`: a name that appeared while the run was going is never replaced (unless
``force``); an interrupted or failed run puts its incomplete file in place only where no file exists, else leaves it
under the temporary name.

Size: over 500 lines because the writer's crash-consistent pieces, their assembly into the final file and the
one rollout-group layout are one format and must change together.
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
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, Callable

import h5py
import numpy as np
import pinocchio as pin

from ilcrun import SCHEMA_VERSION, __version__
from ilcrun.errors import ConfigError, IlcrunError, OutputExistsError
from ilcrun.results import durable as journal
from ilcrun.results import names as N
from ilcrun.results.describe import describe_run
from ilcrun.results.readers import open_h5, rollout_fields

if TYPE_CHECKING:
    from ilcrun.loop.problem import ILCProblem


@dataclass(frozen=True)
class Provenance:
    """Where a run came from, as the file stores it: the run's name, its config file's text as written and the
    resolved config as JSON (``/config``, ``/config_resolved``; the resume check compares the latter)."""

    name: str
    text: str
    resolved_json: str

#: gzip (deflate, in every HDF5 build) after the byte shuffle, level 1: on the 11 rollouts of configs/two_link.yaml
#: (14.2 MB of float64) it takes 0.9x the CPU time of level 4 at 1.004x the size; without the shuffle the pieces are
#: 1.19x larger and no faster, plain ones 1.6x larger (``python benchmarks/bench_writer.py``). Almost all of the cost
#: is deflate itself, whatever the level.
_COMP = dict(compression="gzip", compression_opts=1, shuffle=True)
ROLLOUT_KEYS = N.ROLLOUT_KEYS
#: HDF5 files whose writes failed for want of space: kept open, never flushed (see ResultWriter.abort)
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
    setattr(exc, "hard", True)  # noqa: B010 - read with getattr by the CLI's error printer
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


def check_target(path: Path, force: bool, protect=()) -> None:
    for p in protect:
        if p is not None and path.exists() and Path(p).exists() and os.path.samefile(path, p):
            journal.check_replaceable(path, protect=[p])
    if path.exists() and path.is_dir():
        raise OutputExistsError(f"{path}: is a directory, not a result file")
    if (path.exists() or path.is_symlink()) and not force:
        raise OutputExistsError(f"{path}: result file exists; use --force to replace it or -o to choose another file")
    if force:
        journal.check_replaceable(path, protect=protect)


def write_rule_summary(s: h5py.Group, result, saturation: Callable[[Any, Any], Any] | None = None) -> None:
    """The learning rules' and input limits' part of /summary (README, file format), written only when used:
    ``extra_rollouts`` (J,) the extra plant rollouts of the update after each learning trial (model_free: 2) and attr
    ``rollouts`` = learning trials + extra rollouts + evaluation; ``saturation`` (J x m) per learning trial and
    ``saturation_evaluation`` (m) the fraction of samples at which input i was saturated, attr ``effort_limits``.
    ``saturation(rollout, limits)`` computes that fraction (the caller's, :func:`ilcrun.rules.base.saturation`);
    it is needed when the result has input limits."""
    extra = list(getattr(result, "extra_rollouts", []) or [])
    if any(extra):
        per = np.zeros(len(result.iterations), dtype=np.int64)
        per[:len(extra)] = extra[:len(per)]
        _ds(s, "extra_rollouts", per, compress=False)
        s.attrs["rollouts"] = int(len(result.iterations) + per.sum() + (result.evaluation is not None))
    lim = getattr(result, "u_lim", None)
    if lim is not None:
        if saturation is None:
            raise ValueError("write_rule_summary: the result has input limits; pass saturation (the fraction of "
                             "saturated samples, ilcrun.rules.base.saturation)")
        s.attrs["effort_limits"] = np.asarray(lim, dtype=float)
        if result.iterations:
            _ds(s, "saturation", np.array([saturation(ro, lim) for ro in result.iterations]), compress=False)
        if result.evaluation is not None:
            _ds(s, "saturation_evaluation", saturation(result.evaluation, lim), compress=False)


def write_reference_source(ref: h5py.Group, exp) -> None:
    """``kind: file``: the reference file's bytes as ``/reference/source`` (uint8) with attrs ``path`` (as
    configured), ``sha256``, ``derivatives`` (how they were obtained), so that ``ilcrun rerun`` replays it."""
    src = getattr(getattr(exp, "reference", None), "source", None)
    if src is None:
        return
    ds = ref.create_dataset("source", data=np.frombuffer(src["bytes"], dtype=np.uint8))
    for k in ("path", "sha256", "derivatives"):
        ds.attrs[k] = src[k]
    ds.attrs["units"] = "byte"
    ds.attrs["description"] = "bytes of the reference file (reference.path) the run read"


def write_rollout_group(parent: h5py.Group, name: str, ro, compress: bool = True,
                        t: h5py.Dataset | None = None, plain: tuple[str, ...] = ()) -> h5py.Group:
    """One rollout (a :class:`ilcrun.loop.rollout.Rollout`) as the group ``parent/name``: the datasets and
    attributes of
    the README's /iterations/<jjjj>. Without ``compress`` the arrays are stored plain (6x faster than gzip, 1.6x the
    size: pieces only a resume reads); the members named in ``plain`` are stored plain in any case. With ``t`` (a
    dataset holding the same samples, bit for bit) the group's ``t`` is a hard link to it instead of a copy."""
    sub = os.path.dirname(name)
    g = (parent.require_group(sub) if sub else parent).create_group(os.path.basename(name))
    for key in ROLLOUT_KEYS:
        if key == "t" and t is not None and _same_bytes(t[()], ro.t):
            g["t"] = t
            continue
        _ds(g, key, getattr(ro, key), compress=compress and key not in plain)
    for key in N.ROLLOUT_OPTIONAL:
        if getattr(ro, key, None) is not None:
            _ds(g, key, getattr(ro, key), compress=compress)
    g.attrs["rms"] = ro.rms
    g.attrs["diverged"] = ro.diverged
    g.attrs["diverged_at"] = np.nan if ro.diverged_at is None else ro.diverged_at
    g.attrs["reason"] = ro.reason
    g.attrs["disturbances"] = json.dumps(ro.disturbances)
    if getattr(ro, "d_crossings", None):  # a law without D^-1 crossed D(x) = 0: [[k, t_k], ...] (JSON)
        g.attrs[N.ROLLOUT_D_CROSSINGS] = json.dumps([[int(k), float(tk)] for k, tk in ro.d_crossings])
    if getattr(ro, "violation", None) is not None:  # the trial stopped at the safety envelope
        g.attrs[N.ATTR_ENVELOPE_VIOLATION] = json.dumps(ro.violation.as_dict())
    return g


def _same_bytes(a, b) -> bool:
    a, b = np.asarray(a), np.asarray(b)
    return (
        a.dtype == b.dtype
        and a.shape == b.shape
        and np.ascontiguousarray(a).tobytes() == np.ascontiguousarray(b).tobytes()
    )


def copy_rollout(src: h5py.Group, parent: h5py.Group, name: str, t: h5py.Dataset | None = None,
                 t_bytes: np.ndarray | None = None) -> h5py.Group:
    """The rollout group ``src`` (of a piece) as ``parent/name``, its ``t`` a hard link to ``t`` when the samples
    are the same bytes (the stored bytes of every other member unchanged). ``t_bytes``: ``t[()]`` when the caller
    has read it already (the assembly copies many rollouts against one ``t``)."""
    g = parent.create_group(name)
    for k, v in src.attrs.items():
        g.attrs[k] = v
    same_t = t is not None and "t" in src and _same_bytes(src["t"][()], t[()] if t_bytes is None else t_bytes)
    for k in src.keys():
        if k == "t" and same_t:
            g["t"] = t
        else:
            _copy_object(src, k, g)
    return g


_LCPL = h5py.h5p.create(h5py.h5p.LINK_CREATE)  # h5py's own (Group.copy's): intermediate groups created
_LCPL.set_create_intermediate_group(True)


def _copy_object(src: h5py.Group, name: str, dst: h5py.Group) -> None:
    """``src[name]`` into ``dst`` under the same name: one HDF5 object copy (H5Ocopy: the stored, compressed bytes
    and the attributes as they are), h5py's ``Group.copy`` without its Python-level overhead."""
    key = name.encode()
    h5py.h5o.copy(src.id, key, dst.id, key, None, _LCPL)


def write_summary(g: h5py.Group, rms, iterations_done: int, evaluation_rms: float | None) -> h5py.Group:
    """``g/summary``: ``rms`` (one value per learning trial), attrs ``iterations_done`` and ``evaluation_rms`` (when
    there was an evaluation rollout)."""
    s = g.require_group(N.SUMMARY)
    _ds(s, "rms", np.asarray(rms, dtype=float), compress=False)
    s.attrs["iterations_done"] = int(iterations_done)
    if evaluation_rms is not None:
        s.attrs["evaluation_rms"] = float(evaluation_rms)
    return s


def joint_units(mdl) -> list[str]:
    """Unit of each movable joint's coordinate: ``m`` for prismatic joints, else ``rad``."""
    out = []
    for jm in list(mdl.model.joints)[1:]:
        name = jm.shortname()
        out.append("m" if "Prismatic" in name or name in ("JointModelPX", "JointModelPY", "JointModelPZ") else "rad")
    return out


def copy_members(src: h5py.Group, dst: h5py.Group) -> None:
    """Every member and attribute of ``src`` into ``dst`` (h5py object copy: the stored bytes, unchanged)."""
    for k, v in src.attrs.items():
        dst.attrs[k] = v
    for k in src.keys():
        _copy_object(src, k, dst)


class ResultWriter:
    """Write one run's result; use as a context manager around the run.

    ``write_header`` and ``write_rollout`` store pieces in the run folder (``self.folder``); ``write_analysis``
    keeps the analysis for the end; ``finish`` assembles the result file and places it. With ``resume`` the
    finished trials of an interrupted run of the same target and config are taken over (:meth:`resume_trials`).
    An exception inside the ``with`` block ends the run as ``incomplete`` (:meth:`abort`).
    """

    def __init__(self, path: str | Path, force: bool = False, protect=(), resume: bool = False):
        self.path = Path(path)
        self.force = force
        self.protect = [Path(p) for p in protect if p is not None]
        self.resume = resume
        self.own: tuple[int, int] | None = None   # an earlier incomplete result of a resumed run: may be replaced
        self.replace_if: tuple[int, int] | None = None  # finished: replace the target only if it is still this file
        self.placed_complete = False  # finish() placed the finished result under its name
        self.leftovers = journal.useful_leftovers(self.path, "iter_*.h5")
        if not resume or not self._placed_by_leftover():
            check_target(self.path, force, self.protect)
        journal.check_sole_writer(self.path, None, force)  # before any work; again once its folder exists
        prepare_folder(
            self.path
        )  # the folder must exist (or be creatable) and take a new file: fail here, before any work
        self.folder = journal.run_folder(self.path)
        self.tmp = journal.tmp_for(self.folder)
        self.f: h5py.File | None = None          # the header piece while it is being written
        self.final_path: Path | None = None
        self.refused = False
        self.trials = 0                           # learning trials in the run folder
        self.resumed_from: Path | None = None
        self.merged: list[Path] = []              # folders of interrupted runs taken over (removed at the end)
        self._header_done = False
        self._analysis = None
        self._ref_t: np.ndarray | None = None     # /reference/t as written into the header piece
        self._takeover: list[Path] = []           # pieces of the resumed run, linked into this run's folder

    def _placed_by_leftover(self) -> bool:
        """The target is the incomplete result an interrupted run of it put in place (a resume may replace it)."""
        ident = journal.identity(self.path)
        for d in self.leftovers:
            info = journal.read_json(d / "placed.json")
            if ident is not None and info and tuple(info.get("identity", ())) == ident:
                return True
        return False

    def __enter__(self) -> "ResultWriter":
        self.folder.mkdir()
        journal.fsync_dir(self.folder.parent)
        try:
            journal.check_sole_writer(self.path, self.folder, self.force)
        except journal.TargetBusy:
            journal.remove_tree(self.folder)
            journal.release(self.folder)
            raise
        for p in self._takeover:
            journal.link_or_copy(p, self.folder / p.name)
        journal.fsync_dir(self.folder)
        self.trials = len(self._takeover)
        self.f = h5py.File(self.folder / ".header.h5.tmp", "w")
        a = self.f.attrs
        a["ilcrun_version"] = __version__
        a["schema_version"] = SCHEMA_VERSION
        a["created_utc"] = _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds")
        a["pinocchio_version"] = pin.__version__
        a["casadi_version"] = _casadi_version()
        a[N.ATTR_ENVIRONMENT] = environment_json()
        a["status"] = "incomplete"
        a["kind"] = "run"
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is not None and self.final_path is None:
            from ilcrun.errors import RelativeDegreeError

            reason = "interrupted" if issubclass(exc_type, KeyboardInterrupt) else f"{exc_type.__name__}: {exc}"
            # a stopped run (relative degree lost) is a result: a resume would stop the same way
            self.abort(reason, keep=not issubclass(exc_type, (RelativeDegreeError, journal.PlacementRefused)))
        journal.release(self.folder)

    # ------------------------------------------------------------------ content
    @guard_space
    def write_header(self, exp: ILCProblem, provenance: Provenance, diagnosis=None) -> None:
        """The file's header: the run's name, its config as written and resolved (``provenance``), the models, the
        output map, the law and the grid of the problem ``exp``, and its ``diagnosis`` along the path when given
        (:func:`write_diagnosis_into`)."""
        f = self.f
        assert f is not None, "write_header inside the writer's with block, once"
        f.attrs["name"] = provenance.name
        _text(f, "config", provenance.text)
        _text(f, "config_resolved", provenance.resolved_json)
        g = f.create_group("model")
        for mdl, grp in ((exp.plant, g),) + (
            () if exp.ctrl is exp.plant else ((exp.ctrl, f.create_group("controller_model")),)
        ):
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
            grp.attrs["joint_units"] = json.dumps(joint_units(mdl))
            if getattr(mdl, "factors", None) is not None:
                grp.attrs["factors"] = json.dumps(mdl.factors)
        if exp.output.linear:
            _ds(g, "C", exp.output.C)
        g.attrs["output"] = json.dumps(exp.output.describe())
        g.attrs["relative_degree"] = exp.r
        g.attrs["controller_model_is_plant"] = exp.ctrl is exp.plant
        env = getattr(exp, "envelope", None)
        if env is not None:  # the safety envelope of every trial (files without it: none was checked)
            g.attrs[N.ATTR_SAFETY_ENVELOPE] = json.dumps(env.describe())
        law = f.create_group("law")
        law.attrs["description"] = json.dumps(exp.law.describe())
        law.attrs["gain_rule"] = exp.law.gain_rule
        law.attrs["feedback_scale"] = exp.law.scale_fb
        law.attrs["loop_resolution"] = exp.law.loop
        law.attrs["backend"] = (
            exp.backend
        )  # simulation.backend as resolved (casadi | pinocchio); /config_resolved has what was asked
        _ds(law, "ups_fb", exp.law.ups_fb)
        _ds(law, "ups_ff", exp.law.ups_ff)
        basis = getattr(exp, "basis", None)
        if basis is not None:  # controller.learning.basis (ilcrun.law.basis): w = Phi theta
            bg = law.create_group("basis")
            for k, v in basis.describe().items():
                bg.attrs[k] = v
            bg.attrs["knots"] = np.asarray(basis.knots, dtype=float)
            res = exp.initial_projection_residual()
            bg.attrs["u0_projection_residual"] = np.asarray(res, dtype=float)
            bg.attrs["u0_projection"] = ("w_0 = Phi theta_0, theta_0 = argmin ||Phi theta - u_0||^2 (least squares); "
                                         "u0_projection_residual: per input max_k |u_0(t_k) - w_0(t_k)| [N m]")
        ref = f.create_group("reference")
        _ds(ref, "t", exp.t)
        self._ref_t = np.asarray(exp.t)
        _ds(ref, "y_d", exp.y_d)
        write_reference_source(ref, exp)
        if diagnosis is not None:
            write_diagnosis_into(f, diagnosis)
        self._commit_header()

    def _commit_header(self) -> None:
        if self._header_done:
            return
        if self.f is not None:
            self.f.close()
        self.f = None
        tmp = self.folder / ".header.h5.tmp"
        journal.fsync_path(tmp)
        os.rename(tmp, self.folder / "header.h5")
        journal.fsync_dir(self.folder)
        self._header_done = True

    @guard_space
    def write_rollout(self, name: str, ro) -> None:
        """A finished rollout (``iterations/<jjjj>`` or ``evaluation``) as its own durable piece of the run folder."""
        self._commit_header()
        check_space(
            self, sum(np.asarray(getattr(ro, k)).nbytes for k in ROLLOUT_KEYS if getattr(ro, k, None) is not None)
        )
        piece = "evaluation.h5" if name == "evaluation" else f"iter_{int(os.path.basename(name)):04d}.h5"
        # no folder fsync per trial: a kill keeps every renamed piece (page cache); a power loss may lose the names
        # of the last few trials, never a named piece's data (:mod:`ilcrun.results.durable`, what each fsync is for)
        # a t equal to /reference/t becomes a hard link to it in the result file: compressing it here would be lost
        plain = ("t",) if self._ref_t is not None and _same_bytes(ro.t, self._ref_t) else ()
        journal.atomic_h5(self.folder / piece, lambda f: write_rollout_group(f, "rollout", ro, plain=plain),
                          sync_folder=False)
        if name != "evaluation":
            self.trials += 1

    def write_iteration(self, j: int, ro) -> None:
        self.write_rollout(f"iterations/{j:04d}", ro)

    def on_rollout(self, kind: str, j: int | None, ro) -> None:
        """The ``Experiment.run`` callback: a learning iteration or the evaluation rollout, made durable."""
        if kind == "iteration":
            assert j is not None
            self.write_iteration(j, ro)
        else:
            self.write_rollout("evaluation", ro)

    def write_analysis(self, an) -> None:
        """/stability and /diagnostics, written into the result file when it is assembled."""
        self._analysis = an

    # ------------------------------------------------------------------ resume
    def resume_trials(self, exp: ILCProblem, provenance: Provenance, make_rollout: Callable[..., Any]) -> list:
        """Take over the finished learning trials of the interrupted run of this target with the same config (the one
        with the most); returns them as rollouts made by ``make_rollout(**fields)`` (the simulation's
        :class:`ilcrun.loop.rollout.Rollout`; fields: :func:`ilcrun.results.readers.rollout_fields`), empty:
        nothing to resume. Raises ConfigError when interrupted runs are there but none is of this config."""
        want = provenance.resolved_json
        urdf = exp.plant.urdf_text
        y_d = np.ascontiguousarray(exp.y_d)
        src = exp.reference.source
        best, best_n, other, same_config, ref_changed = None, -1, None, [], None
        for d in self.leftovers:
            try:
                with open_h5(d / "header.h5") as h:
                    same = (
                        h["config_resolved"][()].decode() == want
                        and h["model/urdf"][()].decode() == urdf
                        and h.attrs["ilcrun_version"] == __version__
                        and h.attrs["pinocchio_version"] == pin.__version__
                    )
                    # the reference itself (a file reference's content may change under the same config text)
                    old = h["reference/y_d"][()] if "reference/y_d" in h else None
                    old_sha = h["reference/source"].attrs.get("sha256") if "reference/source" in h else None
            except Exception:  # no header yet (killed at the start) or unreadable: nothing to take over
                continue
            if not same:
                other = d
                continue
            same_ref = old is not None and _same_bytes(old, y_d)
            if src is not None and old_sha != src["sha256"]:
                same_ref = False
            if not same_ref:
                ref_changed = d
                continue
            same_config.append(d)
            n = len(_trial_pieces(d))
            if n > best_n:
                best, best_n = d, n
        if best is None:
            if ref_changed is not None:
                what = (f"the reference file {src['resolved']} (reference.path = '{src['path']}')" if src is not None
                        else "the reference y_d")
                raise ConfigError(f"{self.path}: --resume: {what} has changed since the interrupted run in "
                                  f"{ref_changed} (its content differs); run without --resume, or use -o for another "
                                  "file")
            if other is not None:
                raise ConfigError(f"{self.path}: --resume: the interrupted run in {other} is of a different config "
                                  "(its /config_resolved, URDF, ilcrun or Pinocchio version differs); run without "
                                  "--resume, or use -o for another file")
            return []
        self.resumed_from = best
        self.merged = same_config  # the others of this config hold fewer trials: removed at the end too
        info = journal.read_json(best / "placed.json")
        if info and tuple(info.get("identity", ())) == journal.identity(self.path):
            self.own = journal.identity(self.path)
        pieces = _trial_pieces(best)
        ros = []
        for p in pieces:
            with open_h5(p) as f:
                ro = make_rollout(**rollout_fields(f["rollout"], exp.y_d))
            if ro.diverged:  # the run ended there: simulated again (same result), so that the run ends as it did
                break
            ros.append(ro)
            self._takeover.append(p)
        return ros

    # ------------------------------------------------------------------ closing
    def _assemble(self, status: str, message: str, result=None, saturation=None) -> None:
        """The result file ``self.tmp`` from the pieces (+ summary and analysis when finished), fsynced."""
        if not self._header_done:
            if self.f is not None:
                self._commit_header()
        # a name of its own: a temporary name left linked to a placed result (an interrupt between link and unlink)
        # is unlinked, never truncated through the link
        self.tmp.unlink(missing_ok=True)
        with h5py.File(self.tmp, "w", libver=N.LIBVER) as out:
            hdr = self.folder / "header.h5"
            if hdr.exists():
                with open_h5(hdr) as h:
                    copy_members(h, out)
            pieces = _trial_pieces(self.folder)
            if result is not None:
                pieces = pieces[:len(result.iterations)]
            ref_t = out[N.REFERENCE]["t"] if N.REFERENCE in out and "t" in out[N.REFERENCE] else None
            ref_tb = None if ref_t is None else ref_t[()]
            if pieces:
                its = out.create_group(N.ITERATIONS)
                for p in pieces:
                    with open_h5(p) as t:
                        copy_rollout(t["rollout"], its, p.stem.removeprefix("iter_"), ref_t, ref_tb)
            ev = self.folder / "evaluation.h5"
            if ev.exists() and (result is None or result.evaluation is not None):
                with open_h5(ev) as t:
                    copy_rollout(t["rollout"], out, N.EVALUATION, ref_t, ref_tb)
            if result is not None:
                self.write_summary_into(out, result, saturation)
                if self._analysis is not None:
                    write_analysis_into(out, self._analysis)
            describe_run(out)
            out.attrs["status"] = status
            out.attrs["message"] = message
        journal.fsync_path(self.tmp)

    @staticmethod
    def write_summary_into(f, result, saturation: Callable[[Any, Any], Any] | None = None) -> None:
        s = write_summary(f, result.rms, len(result.iterations),
                          None if result.evaluation is None else result.evaluation.rms)
        write_rule_summary(s, result, saturation)

    def _place(self, allow_force: bool) -> bool:
        if allow_force and self.replace_if is not None:
            ok = journal.place(self.tmp, self.path, own=self.replace_if, protect=self.protect)
        else:
            ok = journal.place(self.tmp, self.path, force=self.force and allow_force, own=self.own,
                               protect=self.protect)
        self.final_path = self.path if ok else self.tmp
        self.refused = not ok
        return ok

    def _cleanup(self) -> None:
        journal.remove_tree(self.folder)
        for d in self.merged:  # the interrupted run taken over, and its result if it was being assembled
            journal.remove_tree(d)
            journal.tmp_for(d).unlink(missing_ok=True)
        journal.fsync_dir(self.path.parent)

    def abort(self, reason: str, keep: bool = True) -> Path:
        """Close as ``incomplete``; put it in place only if no file is there (even with --force). With ``keep`` the run
        folder stays, so that ``--resume`` can continue the run (``placed.json`` names the file put in place)."""
        if self.final_path is not None:
            return self.final_path
        if self.folder.exists():  # a trial whose piece was renamed into place just before the interrupt counts too
            self.trials = max(self.trials, len(_trial_pieces(self.folder)))
        if getattr(self, "broken", False):  # no space left: the pieces (each whole) are what is kept
            if self.f is not None:
                _BROKEN.append(self.f)  # a header piece that could not be written: never closed (closing writes)
                self.f = None
            self.final_path = self.folder
            return self.final_path
        if keep and _pieces_bytes(self.folder) > ABORT_ASSEMBLY_BYTES:
            # an interrupted large run: assembling its incomplete file would take as long as its whole write (minutes,
            # while further signals wait for the cleanup); the pieces in the run folder are what is kept (--resume)
            self.final_path = self.folder
            return self.final_path
        try:
            self._assemble("incomplete", reason)
        except Exception:  # e.g. no space left: the pieces in the run folder are what is kept
            self.final_path = self.folder
            return self.final_path
        placed = journal.place(self.tmp, self.path, own=self.own)
        self.final_path = self.path if placed else self.tmp
        if keep:
            if placed:
                journal.atomic_json(self.folder / "placed.json", {"identity": list(journal.identity(self.path) or ())})
        else:
            self._cleanup()
        return self.final_path

    @guard_space
    def finish(self, result, saturation: Callable[[Any, Any], Any] | None = None) -> Path:
        """Assemble the finished result and place it; raises :class:`ilcrun.results.durable.PlacementRefused` (the
        result
        kept under ``self.tmp``) when its name was taken while the run was going. ``saturation``: see
        :func:`write_rule_summary` (needed when the result has input limits)."""
        self._assemble(result.status, result.message, result, saturation)
        from ilcrun.loop.hold import signals_held

        # an interrupt during the placement is delivered after it, with final_path saying where the result is (between
        # the hard link and the removal of the temporary name it made abort() re-assemble through that link, over the
        # placed result; after the link it made the command say nothing had been written)
        with signals_held():
            placed = self._place(allow_force=True)
            self.placed_complete = placed
            self._cleanup()
        if not placed:
            if self.replace_if is not None:  # continue onto the file it read: that file changed meanwhile
                raise journal.PlacementRefused(
                    f"{self.path}: was replaced by another process after this run read it (another `ilcrun continue "
                    f"... -o {self.path.name} --force`?); not replaced again: this result is kept in {self.tmp} "
                    "(rename it yourself, or continue the file now there)", self.tmp)
            raise journal.PlacementRefused(journal.refused_message(self.path, self.tmp), self.tmp)
        return self.path


#: an interrupted run whose pieces hold more than this many bytes is not assembled into an incomplete result file:
#: its run folder is what is kept (a 20000-trial run's incomplete file took minutes, and a second SIGTERM waited)
ABORT_ASSEMBLY_BYTES = 256e6


def _pieces_bytes(folder: Path) -> int:
    """Bytes of the run folder's files (0 when it is gone)."""
    try:
        return sum(p.stat().st_size for p in folder.iterdir() if p.is_file())
    except OSError:
        return 0


def _trial_pieces(folder: Path) -> list[Path]:
    """The run folder's learning-trial pieces iter_0000.h5, iter_0001.h5, ... (the leading run without gaps)."""
    out = []
    j = 0
    while (folder / f"iter_{j:04d}.h5").exists():
        out.append(folder / f"iter_{j:04d}.h5")
        j += 1
    return out


def write_diagnosis_into(f: h5py.Group, d) -> None:
    """/diagnosis: the arrays of :meth:`ilcrun.analysis.diagnosis.Diagnosis.datasets` and, as attributes, its lines,
    findings and blocking findings (JSON lists of one-line strings), the configured feedback kind, the kinds in the
    order of the ``feedback_kind`` axis, and why the path could not be computed (``error``, "" when it was)."""
    g = f.create_group(N.DIAGNOSIS)
    for k, v in d.datasets().items():
        _ds(g, k, v)
    g.attrs["lines"] = json.dumps(list(d.lines))
    g.attrs["findings"] = json.dumps(list(d.findings))
    g.attrs["blocking"] = json.dumps(list(d.blocking))
    g.attrs["configured_kind"] = d.configured
    g.attrs["kinds"] = json.dumps(list(d.kinds))
    g.attrs["error"] = d.error


def write_analysis_into(f: h5py.File, an) -> None:
    """/stability (when the equilibrium was found) and /diagnostics."""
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
    d.attrs[N.ATTR_CERTIFICATE_VERSION] = N.CERTIFICATE_VERSION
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
        d.attrs["rule"] = c.rule
        d.attrs["likely_causes"] = json.dumps(c.causes)
        d.create_dataset("tolerance", data=float(c.tolerance))
        if c.fixed_point is not None:
            fp = c.fixed_point
            for k, v in (("predicted_rms_final", fp.rms_final), ("predicted_rms_after", fp.rms_after),
                         ("predicted_after_updates", fp.updates), ("fixed_point_residual", fp.residual)):
                d.create_dataset(k, data=v)
    ev = getattr(an, "evaluation_stiffness", None)
    if ev is not None:
        d.create_dataset("stiffness_max_evaluation", data=float(ev["stiffness_max"]))
        d.create_dataset("stiffness_max_t_evaluation", data=float(ev["stiffness_max_t"]))
    if hasattr(an, "stiffness_exceeded"):
        exceeded = an.stiffness_exceeded()
        d.attrs["stiffness_exceeded"] = json.dumps(exceeded)
        d.create_dataset("stiffness_ok", data=not exceeded)


def _blas(cfg: Any, which: str) -> str:
    """``name version`` of numpy's BLAS or LAPACK from ``numpy.show_config(mode="dicts")``, "" when not known."""
    dep = cfg.get("Build Dependencies", {}).get(which, {}) if isinstance(cfg, dict) else {}
    if not isinstance(dep, dict):
        return ""
    return " ".join(str(dep[k]) for k in ("name", "version") if dep.get(k))


def _cpu_features(cfg: Any) -> str:
    """The SIMD extensions numpy uses on this CPU (``numpy.show_config(mode="dicts")["SIMD Extensions"]``: its
    baseline and the dispatch targets found, e.g. ``X86_V2 X86_V3``): two CPUs of one model name may differ in them
    (AVX-512 on or off in a virtual machine), and numpy's kernels, so the last bits of a result, with them."""
    simd = cfg.get("SIMD Extensions", {}) if isinstance(cfg, dict) else {}
    if not isinstance(simd, dict):
        return ""
    return " ".join(str(x) for k in ("baseline", "found") for x in (simd.get(k) or []))


def _cpu_model() -> str:
    """The CPU model: /proc/cpuinfo ``model name`` on Linux, else platform.processor(), else platform.machine()."""
    import platform

    try:
        with open("/proc/cpuinfo", encoding="utf-8", errors="replace") as fh:
            for line in fh:
                key, _, value = line.partition(":")
                if key.strip() in ("model name", "Processor", "cpu model") and value.strip():
                    return value.strip()
    except OSError:
        pass
    return platform.processor() or platform.machine() or "unknown"


@functools.lru_cache(maxsize=1)
def environment() -> dict[str, str]:
    """What bitwise identity of a rerun depends on besides ilcrun's own code: the numerical libraries' versions,
    the BLAS/LAPACK numpy uses, the CPU model and the SIMD extensions numpy uses on it, the OS (with its C library,
    whose libm the math functions use) and Python. Written as JSON into the root attribute ``environment`` of every
    run and sweep file (:data:`ilcrun.results.names.ENVIRONMENT_KEYS`); values not found are ``""``."""
    import io as _io
    import platform
    from contextlib import redirect_stdout

    cfg: Any = {}
    try:
        with redirect_stdout(_io.StringIO()):  # older numpy prints as well
            cfg = np.show_config(mode="dicts")
    except Exception:  # noqa: BLE001 - numpy < 1.26 has no mode=; the BLAS stays unknown
        cfg = {}
    env = {
        "ilcrun": __version__,
        "numpy": np.__version__,
        "scipy": _version("scipy"),
        "pinocchio": str(pin.__version__),
        "casadi": _casadi_version(),
        "blas": _blas(cfg, "blas"),
        "lapack": _blas(cfg, "lapack"),
        "cpu": _cpu_model(),
        "cpu_features": _cpu_features(cfg),
        "machine": platform.machine(),
        "os": platform.platform(),
        "python": f"{platform.python_implementation()} {platform.python_version()}",
    }
    assert tuple(env) == N.ENVIRONMENT_KEYS
    return env


def environment_json() -> str:
    """:func:`environment` as the JSON text of the root attribute ``environment`` (keys sorted)."""
    return json.dumps(environment(), sort_keys=True)


def _version(module: str) -> str:
    """The version of the installed package ``module`` without importing it when the run did not (``import casadi``
    alone costs ~30 ms CPU, ``import scipy`` ~20 ms, ``import importlib.metadata`` as much): its ``__version__`` when it
    is imported already, else the version in the name of its wheel's ``<module>-<version>.dist-info`` folder beside
    the package (the same string), else imported after all; "not installed" when it is not there."""
    import importlib.util
    import sys

    mod = sys.modules.get(module)
    if mod is None:
        try:
            spec = importlib.util.find_spec(module)
        except (ImportError, ValueError):
            spec = None
        if spec is None:
            return "not installed"
        if spec.origin:
            site = Path(spec.origin).parent.parent
            found = sorted(site.glob(f"{module}-*.dist-info"))
            if len(found) == 1:
                return found[0].name[len(module) + 1:-len(".dist-info")]
        try:
            mod = __import__(module)
        except Exception:  # noqa: BLE001 - found but broken: no version to record
            return "not installed"
    return str(getattr(mod, "__version__", "unknown"))


def _casadi_version() -> str:
    return _version("casadi")
