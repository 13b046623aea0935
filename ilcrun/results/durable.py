"""Crash-consistent result writing: the hidden run folder and no-clobber placement.

HDF5 is not crash-consistent: a process killed inside a write can leave a file that no longer opens (or whose
earlier groups no longer open), however often it was flushed. So nothing that must survive a kill is ever written
into a file that is open for writing at the moment of the kill. While ``ilcrun run`` or ``ilcrun sweep`` is going,
each finished piece (a run's header, a learning trial, a sweep point, the latest trial of an unfinished sweep point)
is its own small HDF5 file in the run folder ``.<result name>.<pid>.run/`` next to the result: written under a
dot-name, fsynced, renamed to its final name, then (except for a run's trial pieces, below) the folder fsynced. A
piece is therefore either there, whole, or not there at all; a kill at any write loses at most the piece being
written. At the end the result file is assembled from the pieces under ``.<result name>.<pid>.tmp``, fsynced, and
placed with :func:`place` (the folder fsynced after the placement); then the run folder goes.

What each fsync is for. A killed process (``kill -9``, an out-of-memory kill, a crash of Python) loses nothing that
it had handed to the kernel: every other process, and a later ``--resume``, sees the page cache, so the promise "a
kill loses at most the piece being written" rests on the rename alone (a piece gets its name only after it was
written, closed and read back). fsync is for a power loss or an operating-system crash, which lose what was not yet
on the disk:

* the piece's own fsync before its rename: its data reach the disk before its name can (without it a power loss
  could leave a named piece with missing data, which a resume would trust);
* the folder fsync after a rename makes the name itself durable. A run's trial pieces skip it
  (``atomic_h5(..., sync_folder=False)``, one fsync less per trial): after a power loss the renames of the last
  trials may be missing (the file system commits them on its own within seconds, ext4 every 5 s by default), so those
  trials count as not finished; every piece that is there is whole, and ``--resume`` takes the leading run of trials
  without gaps. The run folder itself, its header piece, a sweep's points and round pieces, and the placed result
  keep the folder fsync;
* the assembled result's fsync before :func:`place`, and the folder fsync after it: a placed name (which may replace
  the previous file with ``--force``) never points at a file whose data are not on the disk.

:func:`place` never replaces a name that appeared after the run started, unless ``--force``: it hard-links the
assembled file to the target name (``link`` fails when the name exists: atomic no-replace), falling back to
``renameat2(RENAME_NOREPLACE)`` where the file system has no hard links, and to claiming the name with
``O_CREAT | O_EXCL`` where neither exists.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import datetime as _dt
import errno
import json
import os
import shutil
import stat
from pathlib import Path
from typing import Callable, Iterable

import h5py

from ilcrun.errors import OutputExistsError

RUN_SUFFIX = ".run"


class PlacementRefused(OutputExistsError):
    """The result name was taken (by another process) while this run was going; the result stays under its temporary
    name (``kept``)."""

    def __init__(self, message: str, kept: Path):
        super().__init__(message)
        self.kept = kept


def now_utc() -> str:
    return _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds")


# --------------------------------------------------------------------------- durable small files


def fsync_path(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def fsync_dir(path: Path) -> None:
    try:
        fsync_path(path)
    except OSError:  # some file systems cannot fsync a directory: the renames are still atomic
        pass


def _read_back(path: Path) -> None:
    """The piece opens and lists its members (its data chunks were flushed, with errors raised, before it closed)."""
    with h5py.File(path, "r") as f:
        f.visit(lambda name: None)


def atomic_h5(path: Path, fill: Callable[[h5py.File], None], sync_folder: bool = True) -> Path:
    """Write ``path`` (an HDF5 file) so that it is either complete or absent: ``.<name>.tmp``, read back, fsync,
    rename, fsync the folder (unless ``sync_folder`` is False: the name may then be lost in a power loss, never the
    data of a name that is there; see the module docstring). A failed write removes the temporary piece and raises."""
    path = Path(path)
    tmp = path.with_name(f".{path.name}.tmp")
    try:
        with h5py.File(tmp, "w") as f:
            fill(f)
            # cached chunks are written here, where a failure (no space left) raises; at close, when the datasets
            # are freed, h5py could only report it as an ignored exception
            f.flush()
        _read_back(tmp)
        fsync_path(tmp)
    except BaseException:
        try:
            tmp.unlink()
        except OSError:
            pass
        raise
    os.rename(tmp, path)
    if sync_folder:
        fsync_dir(path.parent)
    return path


def atomic_h5_many(items: list[tuple[Path, Callable[[h5py.File], None]]]) -> list[Path]:
    """:func:`atomic_h5` for several pieces of one folder at once (a sweep round's trials): all written and read back,
    then fsynced, then renamed, then the folder fsynced once. Each piece is whole or absent."""
    tmps = []
    try:
        for path, fill in items:
            tmp = Path(path).with_name(f".{Path(path).name}.tmp")
            tmps.append(tmp)
            with h5py.File(tmp, "w") as f:
                fill(f)
                f.flush()
            _read_back(tmp)
        for tmp in tmps:
            fsync_path(tmp)
    except BaseException:
        for tmp in tmps:
            try:
                tmp.unlink()
            except OSError:
                pass
        raise
    for (path, _), tmp in zip(items, tmps):
        os.rename(tmp, path)
    if items:
        fsync_dir(Path(items[0][0]).parent)
    return [Path(p) for p, _ in items]


def atomic_json(path: Path, obj) -> Path:
    path = Path(path)
    tmp = path.with_name(f".{path.name}.tmp")
    with open(tmp, "w", encoding="utf-8") as fh:
        json.dump(obj, fh)
        fh.flush()
        os.fsync(fh.fileno())
    os.rename(tmp, path)
    fsync_dir(path.parent)
    return path


def read_json(path: Path) -> dict | None:
    try:
        with open(path, encoding="utf-8") as fh:
            d = json.load(fh)
        return d if isinstance(d, dict) else None
    except (OSError, ValueError):
        return None


def remove_tree(path: Path) -> None:
    shutil.rmtree(path, ignore_errors=True)


def link_or_copy(src: Path, dst: Path) -> None:
    """``dst`` becomes the (read-only) piece ``src``: a hard link, or a durable copy where links are not possible."""
    try:
        os.link(src, dst)
    except FileExistsError:
        return
    except OSError:
        tmp = dst.with_name(f".{dst.name}.tmp")
        shutil.copyfile(src, tmp)
        fsync_path(tmp)
        os.rename(tmp, dst)


# --------------------------------------------------------------------------- targets


def identity(path: Path) -> tuple[int, int] | None:
    """(device, inode) of the name ``path`` (not following a symlink), or None when nothing is there."""
    try:
        st = os.lstat(path)
    except FileNotFoundError:
        return None
    return (st.st_dev, st.st_ino)


def _same_file(a: Path, b: Path) -> bool:
    try:
        return os.path.samefile(a, b)
    except OSError:
        return os.path.abspath(a) == os.path.abspath(b)


def check_replaceable(path: Path, what: str = "result file", protect: Iterable[Path] = ()) -> None:
    """``--force`` may replace only a regular file, never a symlink, FIFO, device or folder, nor an input of the run."""
    for p in protect:
        if p is not None and Path(p).exists() and path.exists() and _same_file(path, Path(p)):
            raise OutputExistsError(f"{path}: is the {_protect_name(p)} being run, not a {what}; choose another -o")
    try:
        st = os.lstat(path)
    except FileNotFoundError:
        return
    if stat.S_ISREG(st.st_mode):
        return
    kind = (
        "a symlink"
        if stat.S_ISLNK(st.st_mode)
        else "a directory"
        if stat.S_ISDIR(st.st_mode)
        else "a FIFO"
        if stat.S_ISFIFO(st.st_mode)
        else "a device"
        if stat.S_ISCHR(st.st_mode) or stat.S_ISBLK(st.st_mode)
        else "a socket"
        if stat.S_ISSOCK(st.st_mode)
        else "not a regular file"
    )
    raise OutputExistsError(
        f"{path}: is {kind}, not a regular file; --force replaces only regular files (choose another -o)"
    )


_PROTECT_NAMES: dict[str, str] = {}


def protect_as(path: Path | str, name: str) -> Path:
    _PROTECT_NAMES[os.path.abspath(path)] = name
    return Path(path)


def _protect_name(p: Path) -> str:
    return _PROTECT_NAMES.get(os.path.abspath(p), "input file")


_RENAME_NOREPLACE = 1
_AT_FDCWD = -100


def _renameat2_noreplace(src: Path, dst: Path) -> None:
    libc = ctypes.CDLL(ctypes.util.find_library("c") or None, use_errno=True)
    fn = getattr(libc, "renameat2", None)
    if fn is None:
        raise OSError(errno.ENOSYS, "renameat2 not available")
    fn.argtypes = [ctypes.c_int, ctypes.c_char_p, ctypes.c_int, ctypes.c_char_p, ctypes.c_uint]
    if fn(_AT_FDCWD, os.fsencode(src), _AT_FDCWD, os.fsencode(dst), _RENAME_NOREPLACE) != 0:
        e = ctypes.get_errno()
        if e == errno.EEXIST:
            raise FileExistsError(e, os.strerror(e), str(dst))
        raise OSError(e, os.strerror(e), str(dst))


def move_noreplace(src: Path, dst: Path) -> None:
    """Move ``src`` to the name ``dst`` atomically, failing with FileExistsError when ``dst`` exists."""
    try:
        os.link(src, dst)
    except FileExistsError:
        raise
    except OSError as exc:
        if exc.errno not in (errno.EPERM, errno.EOPNOTSUPP, errno.ENOTSUP, errno.EMLINK, errno.ENOSYS, errno.EACCES):
            raise
        try:
            _renameat2_noreplace(src, dst)
            return
        except FileExistsError:
            raise
        except OSError as exc2:
            if exc2.errno not in (errno.EINVAL, errno.ENOSYS, errno.EOPNOTSUPP, errno.ENOTSUP):
                raise
        fd = os.open(dst, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o644)  # claim the name, then fill it by rename
        os.close(fd)
        os.replace(src, dst)
        return
    os.unlink(src)


def place(tmp: Path, path: Path, force: bool = False, own: tuple[int, int] | None = None,
          protect: Iterable[Path] = ()) -> bool:
    """Put the finished file ``tmp`` at ``path``. Returns False (``tmp`` left as it is) when ``path`` is taken.

    * ``force``: replace a regular file (never a symlink, FIFO, device, folder or a protected input);
    * ``own``: the (device, inode) ``path`` had when the run started (its own earlier incomplete result, a report's
      previous figure): replaced only if it is still that file;
    * otherwise the name must be free, checked and taken in one atomic step (:func:`move_noreplace`).
    """
    tmp, path = Path(tmp), Path(path)
    if force:
        check_replaceable(path, protect=protect)
        os.replace(tmp, path)
    elif own is not None and identity(path) == own:
        os.replace(tmp, path)
    else:
        try:
            move_noreplace(tmp, path)
        except FileExistsError:
            return False
    fsync_dir(path.parent)
    return True


# --------------------------------------------------------------------------- run folders


def alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    try:  # a zombie (killed, not yet reaped) is not running
        with open(f"/proc/{pid}/stat") as fh:
            return fh.read().rsplit(")", 1)[1].split()[0] != "Z"
    except OSError:
        return True


_ACTIVE: set[str] = set()  # run folders owned by writers of this process


def _owner(name: str, prefix: str, suffix: str) -> int | None:
    """The pid in ``.<target>.<pid>[-<n>]<suffix>`` (None: not one of our names)."""
    if not (name.startswith(prefix) and name.endswith(suffix)):
        return None
    tag = name[len(prefix):len(name) - len(suffix)]
    pid, _, n = tag.partition("-")
    return int(pid) if pid.isdigit() and (not n or n.isdigit()) else None


def run_folder(target: Path) -> Path:
    """A new run folder name ``.<target name>.<pid>.run`` next to the target (``.<pid>-<n>.run`` when this process
    already has one there, e.g. a library user running twice); the matching temporary file is :func:`tmp_for`."""
    target = Path(target)
    pid = os.getpid()
    n = 0
    while True:
        tag = f"{pid}" if n == 0 else f"{pid}-{n}"
        p = target.parent / f".{target.name}.{tag}{RUN_SUFFIX}"
        if str(p) not in _ACTIVE and not p.exists() and not p.with_suffix(".tmp").exists():
            _ACTIVE.add(str(p))
            return p
        n += 1


def tmp_for(folder: Path) -> Path:
    """The assembled result's temporary name of a run folder: ``.<target name>.<pid>.tmp``."""
    return folder.with_suffix(".tmp")


def release(folder: Path) -> None:
    _ACTIVE.discard(str(folder))


def _gone(path: Path, pid: int) -> bool:
    """The writer of ``path`` is gone: its process died, or (this process) no writer of ours holds it."""
    if pid == os.getpid():
        return str(path) not in _ACTIVE and str(path.with_suffix(RUN_SUFFIX)) not in _ACTIVE
    return not alive(pid)


def leftovers(target: Path) -> list[Path]:
    """Run folders of ``target`` whose writer is gone (killed, interrupted, or failed), oldest first."""
    target = Path(target)
    out = []
    prefix = f".{target.name}."
    try:
        entries = list(target.parent.iterdir())
    except OSError:
        return []
    for p in entries:
        pid = _owner(p.name, prefix, RUN_SUFFIX)
        if pid is None or not _gone(p, pid):
            continue
        if p.is_dir() and not p.is_symlink():
            out.append(p)
    return sorted(out, key=lambda p: os.lstat(p).st_mtime_ns)


class TargetBusy(OutputExistsError):
    """Another live process is writing the same result file (two ``continue R.h5 -o R.h5 --force`` at once)."""


def check_sole_writer(target: Path, folder: Path | None, replaces: bool = True) -> None:
    """Refuse when another live process has a run folder of ``target`` (it is writing the same file) and this writer
    may replace the file (``--force``, continue onto its source): the later of the two would silently replace the
    earlier's finished result. Without replacing, placement is an atomic no-clobber step and the later writer keeps
    its result under its temporary name, so nothing is refused. Called before any work (``folder`` None) and again
    once this writer's own ``folder`` exists; writers that started at once are ordered by their folders' (mtime, name),
    the same order for all of them, so that exactly one of them goes on."""
    if not replaces:
        return
    target = Path(target)
    prefix = f".{target.name}."
    try:
        entries = list(target.parent.iterdir())
        mine = (os.lstat(folder).st_mtime_ns, folder.name) if folder is not None else None
    except OSError:
        return
    for p in entries:
        pid = _owner(p.name, prefix, RUN_SUFFIX)
        if pid is None or pid == os.getpid() or p == folder or not p.is_dir() or not alive(pid):
            continue
        try:
            theirs = (os.lstat(p).st_mtime_ns, p.name)
        except OSError:
            continue
        if mine is not None and theirs > mine:
            continue  # it started after this writer: it refuses
        raise TargetBusy(f"{target}: another ilcrun process (pid {pid}) is writing this result file (its run folder "
                         f"{p.name}); wait for it to finish or choose another -o")


def useful_leftovers(target: Path, pattern: str) -> list[Path]:
    """:func:`leftovers` that hold pieces matching ``pattern`` (e.g. ``iter_*.h5``); the others held nothing that
    had finished (killed before the first piece) and are removed."""
    out = []
    for d in leftovers(target):
        if any(d.glob(pattern)) or (d / "placed.json").exists():
            out.append(d)
        elif not any(d.glob("*_*.h5")):  # (a folder with pieces of the other kind, run or sweep, is left alone)
            remove_tree(d)
    return out


def leftover_tmp_files(target: Path) -> list[Path]:
    """``.<name>.<pid>.tmp`` files of ``target`` whose writer is gone."""
    target = Path(target)
    out = []
    prefix = f".{target.name}."
    for p in target.parent.glob(f".{target.name}.*.tmp"):
        pid = _owner(p.name, prefix, ".tmp")
        if pid is not None and _gone(p, pid) and p.is_file() and not p.is_symlink():
            out.append(p)
    return sorted(out)


def refused_message(path: Path, tmp: Path, what: str = "result") -> str:
    return (f"{path}: appeared while this {what} was being made (another process wrote it); not replaced: the "
            f"{what} is kept in {tmp} (rename it yourself, or use --force)")
