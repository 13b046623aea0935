"""The report driver: what to draw for a file (or several), drawing it, and placing the files without clobbering.

A report is a list of :class:`Job` s (figure key, caption, how to render it, its tables); the driver renders each,
records the ones skipped with their reason, writes ``fig_<key>.<ext>`` and ``index.md`` into the output folder, and
touches nothing else there. Every name written is checked first (a regular file or free: never a symlink, FIFO,
device or folder) and each file is written under a temporary name and put in place only over what was there when
the report started.
"""

from __future__ import annotations

import functools
import os
import re
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Protocol

from matplotlib.figure import Figure

from ilcrun.report.animate import ArmAnimation, make_animation
from ilcrun.report.compare import COMPARE_FIGURES, compare_header, compare_table, run_labels
from ilcrun.report.index import Section, index_text, run_header, sweep_header, write_index
from ilcrun.report.run_figures import FIG1, RUN_FIGURES
from ilcrun.report.style import DPI, FORMATS, STYLES, Context, SkipFigure, Style
from ilcrun.report.sweep_figures import sweep_figures, sweep_table
from ilcrun.results.views import ReportError, RunData, SweepData, check_file, load_run, load_sweep

INDEX = "index.md"
ANIMATION_KEY = "arm"
_OWN = re.compile(r"^fig_[A-Za-z0-9_.\-]+\.(png|pdf|gif)$")


class Rendered(Protocol):
    """A drawn figure or animation: ``figure`` to inspect it, ``save`` to write it."""

    @property
    def figure(self) -> Figure: ...

    def save(self, path: Path) -> None: ...


@dataclass
class FigureFile:
    figure: Figure
    fmt: str

    def save(self, path: Path) -> None:
        self.figure.savefig(path, dpi=DPI, format=self.fmt)


@dataclass
class AnimationFile:
    animation: ArmAnimation

    @property
    def figure(self) -> Figure:
        fig = self.animation.fig
        assert isinstance(fig, Figure)
        return fig

    def save(self, path: Path) -> None:
        part = path.with_name(path.name + ".gif")  # the writer takes the image format from the name
        try:
            self.animation.save(part)
            os.replace(part, path)
        finally:
            part.unlink(missing_ok=True)


@dataclass(frozen=True)
class Job:
    """One file of the report: ``render(ctx)`` draws it (or raises SkipFigure), ``table()`` its Markdown."""

    key: str
    caption: str
    ext: str
    render: Callable[[Context], Rendered]
    table: Callable[[], str]


def _no_table() -> str:
    return ""


@dataclass
class ReportResult:
    """What :func:`make_report` produced."""

    source: Path
    kind: str  # run, sweep or comparison
    name: str
    out_dir: Path
    fmt: str
    index: Path
    figures: dict[str, Path] = field(default_factory=dict)  # key -> written file, in report order
    skipped: dict[str, str] = field(default_factory=dict)  # key -> reason
    notes: list[str] = field(default_factory=list)  # drawn, but with something left out or clipped
    stale: list[Path] = field(default_factory=list)  # files named like ours in out_dir from an earlier report
    objects: dict[str, Figure] = field(default_factory=dict)  # only with keep_figures=True
    animation: ArmAnimation | None = None  # only with keep_figures=True and animate=True
    sources: list[Path] = field(default_factory=list)  # every file reported on
    found: dict[Path, tuple | None] = field(default_factory=dict, repr=False)  # our names: (dev, inode) at the start

    @property
    def files(self) -> list[Path]:
        return list(self.figures.values()) + [self.index]


# ----------------------------------------------------------------------------------------------- jobs


def _figure_job(key: str, caption: str, fmt: str, draw: Callable[[Context], Figure],
                table: Callable[[], str] = _no_table) -> Job:
    def render(ctx: Context) -> Rendered:
        return FigureFile(draw(ctx), fmt)
    return Job(key, caption, fmt, render, table)


def _animation_job(run: RunData) -> Job:
    def render(ctx: Context) -> Rendered:
        anim = make_animation(run, ctx)
        for n in anim.notes:
            ctx.note(n)
        return AnimationFile(anim)
    return Job(ANIMATION_KEY, "the arm moving: last trial and evaluation (Pinocchio forward kinematics)", "gif",
               render, _no_table)


def run_jobs(run: RunData, fmt: str, combined: bool = False, animate: bool = False) -> list[Job]:
    specs = RUN_FIGURES + ([FIG1] if combined else [])
    jobs = [_figure_job(s.key, s.caption, fmt, functools.partial(s.figure, run), functools.partial(s.table, run))
            for s in specs]
    return jobs + ([_animation_job(run)] if animate else [])


def sweep_jobs(sw: SweepData, fmt: str) -> list[Job]:
    return [_figure_job(s.key, s.caption, fmt, functools.partial(s.draw, sw)) for s in sweep_figures(sw)]


def compare_jobs(runs: Sequence[RunData], labels: Sequence[str], fmt: str) -> list[Job]:
    return [_figure_job(s.key, s.caption, fmt, functools.partial(s.figure, runs, labels)) for s in COMPARE_FIGURES]


# ----------------------------------------------------------------------------------------------- files


def default_out_dir(paths: str | Path | Sequence[str | Path]) -> Path:
    """``results/<stem>/`` for one file, ``results/compare_<stem>_<stem>.../`` for several."""
    if isinstance(paths, (str, Path)):
        return Path("results") / Path(paths).stem
    stems = [Path(p).stem for p in paths]
    if len(stems) == 1:
        return Path("results") / stems[0]
    name = "compare_" + "_".join(stems)
    return Path("results") / (name if len(name) <= 80 else f"compare_{stems[0]}_and_{len(stems) - 1}_more")


def _prepare_out(out_dir: Path) -> None:
    if out_dir.exists() and not out_dir.is_dir():
        raise ReportError(f"{out_dir}: exists and is not a directory")
    try:
        out_dir.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise ReportError(f"{out_dir}: cannot create the output folder ({exc.strerror or exc})") from None


def _check_targets(targets: list[Path]) -> dict[Path, tuple | None]:
    """Every name the report will write must be a regular file or free (never a symlink, FIFO, device or folder);
    returns what each name is now, so that a file that appears or is replaced meanwhile is not overwritten."""
    from ilcrun.errors import OutputExistsError
    from ilcrun.results import durable as journal

    found = {}
    for t in targets:
        try:
            journal.check_replaceable(t, what="report file")
        except OutputExistsError as exc:
            raise ReportError(f"{exc}".replace("--force replaces only regular files",
                                               "report writes only regular files in its output folder")) from None
        found[t] = journal.identity(t)
    return found


def _place_in(found: tuple | None, path: Path, write: Callable[[Path], None]) -> None:
    _place_file(path, found, write)


def _place_file(path: Path, found: tuple | None, write: Callable[[Path], None]) -> None:
    """Write ``path`` under a temporary name and put it in place: over the file that was there when the report
    started, or where nothing is; never over anything that appeared meanwhile."""
    from ilcrun.loop.hold import signals_held
    from ilcrun.results import durable as journal

    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    try:
        write(tmp)
        with signals_held():  # a figure is placed whole, its temporary name gone, before an interrupt is raised
            placed = journal.place(tmp, path, own=found)
    except OSError as exc:
        tmp.unlink(missing_ok=True)
        raise ReportError(f"{path}: cannot write ({exc.strerror or exc})") from None
    except BaseException:  # interrupted (Ctrl-C, SIGTERM) while drawing: no half-written temporary file stays
        tmp.unlink(missing_ok=True)
        raise
    if not placed:
        raise ReportError(journal.refused_message(path, tmp, "report file").replace(
            " (rename it yourself, or use --force)", ""))


# ----------------------------------------------------------------------------------------------- driver


def _style(style: Style | str, size: tuple[float, float] | None) -> Style:
    name = style.name if isinstance(style, Style) else style
    if name not in STYLES:
        raise ReportError(f"--style {name!r}: must be one of {', '.join(STYLES)}")
    size = size if size is not None else (style.size if isinstance(style, Style) else None)
    if size is not None:
        w, h = size
        if not (0.5 <= w <= 30 and 0.5 <= h <= 30):
            raise ReportError(f"--size {w:g},{h:g}: width and height must be between 0.5 and 30 inches")
    return Style(name, size)


#: the lock file of a report folder: one report writes a folder at a time
LOCK_NAME = ".ilcrun-report.lock"


def _claim_folder(out: Path) -> Path:
    """Claim ``out`` for this process (``out/.ilcrun-report.lock`` with its pid, made exclusively): two reports
    writing one folder at once mixed their figures (the later one replaced the earlier's as if they had been there
    before it started) and the earlier one still exited 0. A lock whose process is gone (killed) is taken over."""
    from ilcrun.results.durable import alive

    lock = out / LOCK_NAME
    for _ in range(3):
        try:
            fd = os.open(lock, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o644)
        except FileExistsError:
            try:
                pid = int(lock.read_text().strip() or "0")
            except (OSError, ValueError):
                pid = 0
            if pid and pid != os.getpid() and alive(pid):
                raise ReportError(f"{out}: another ilcrun report (pid {pid}) is writing this folder; wait for it to "
                                  "finish or choose another -o") from None
            lock.unlink(missing_ok=True)   # its writer is gone: take the folder over
            continue
        except OSError as exc:
            raise ReportError(f"{out}: cannot write in the output folder ({exc.strerror or exc})") from None
        with os.fdopen(fd, "w") as fh:
            fh.write(str(os.getpid()))
        return lock
    raise ReportError(f"{out}: could not claim the output folder (its lock {LOCK_NAME} keeps changing)")


def _execute(res: ReportResult, jobs: list[Job], header: str, extra: list[Section], style: Style,
             keep_figures: bool, first: Sequence[Section] = ()) -> ReportResult:
    out = res.out_dir
    _prepare_out(out)
    lock = _claim_folder(out)
    try:
        return _execute_claimed(res, jobs, header, extra, style, keep_figures, first)
    finally:
        lock.unlink(missing_ok=True)


def _execute_claimed(res: ReportResult, jobs: list[Job], header: str, extra: list[Section], style: Style,
                     keep_figures: bool, first: Sequence[Section] = ()) -> ReportResult:
    out = res.out_dir
    res.found = _check_targets([out / f"fig_{j.key}.{j.ext}" for j in jobs] + [res.index])
    sections = list(first)
    for job in jobs:
        ctx = Context(style=style, notes=res.notes)
        try:
            drawn = job.render(ctx)
        except SkipFigure as exc:
            res.skipped[job.key] = str(exc)
            sections.append(Section(job.key, job.caption))
            continue
        target = out / f"fig_{job.key}.{job.ext}"
        with ctx.rc():
            _place_file(target, res.found.get(target), drawn.save)
        res.figures[job.key] = target
        if keep_figures:
            res.objects[job.key] = drawn.figure
            if isinstance(drawn, AnimationFile):
                res.animation = drawn.animation
        sections.append(Section(job.key, job.caption, job.table()))
    sections += extra
    res.notes[:] = list(dict.fromkeys(res.notes))  # each note once
    produced = {p.name for p in res.figures.values()}
    res.stale = sorted(p for p in out.iterdir() if _OWN.match(p.name) and p.name not in produced)
    if res.stale:
        res.notes.append("left from an earlier report in this folder (not part of this one): "
                         + ", ".join(p.name for p in res.stale))
    text = index_text(header, sections, res.figures, res.skipped, res.notes, res.fmt)
    write_index(res.index, text, functools.partial(_place_in, res.found.get(res.index)))
    return res


def make_report(path: str | Path, out_dir: str | Path | None = None, fmt: str = "png", keep_figures: bool = False,
                style: Style | str = "default", size: tuple[float, float] | None = None, combined: bool = False,
                animate: bool = False) -> ReportResult:
    """Write the figures and ``index.md`` for the result file ``path`` into ``out_dir`` (default
    ``results/<stem>/``). Only files named ``fig_*.<ext>`` and ``index.md`` are written; nothing is deleted.
    ``combined`` adds Fig. 1 (a)-(d) in one file (``fig_fig1``), ``animate`` the GIF of the arm (``fig_arm.gif``)."""
    path = Path(path)
    if fmt not in FORMATS:
        raise ReportError(f"--format {fmt!r}: must be one of {', '.join(FORMATS)}")
    st = _style(style, size)
    kind = check_file(path)
    out = Path(out_dir) if out_dir is not None else default_out_dir(path)
    if kind == "run":
        run = load_run(path)
        res = ReportResult(path, kind, run.name, out, fmt, out / INDEX, sources=[path])
        return _execute(res, run_jobs(run, fmt, combined, animate), run_header(run), [], st, keep_figures)
    if combined or animate:
        raise ReportError(f"{path}: a sweep file; --combined and --animate take a run file")
    sw = load_sweep(path)
    res = ReportResult(path, kind, sw.name, out, fmt, out / INDEX, sources=[path])
    return _execute(res, sweep_jobs(sw, fmt), sweep_header(sw), [Section("best", "Best points", sweep_table(sw))],
                    st, keep_figures)


def make_comparison(paths: Sequence[str | Path], out_dir: str | Path | None = None, fmt: str = "png",
                    keep_figures: bool = False, style: Style | str = "default",
                    size: tuple[float, float] | None = None) -> ReportResult:
    """The comparison report of several run files: figures labelled by run name and the comparison table."""
    ps = [Path(p) for p in paths]
    if len(ps) < 2:
        raise ReportError("a comparison needs at least two run files")
    if fmt not in FORMATS:
        raise ReportError(f"--format {fmt!r}: must be one of {', '.join(FORMATS)}")
    st = _style(style, size)
    seen: dict[Path, Path] = {}
    for p in ps:
        key = p.resolve()
        if key in seen:
            raise ReportError(f"{p}: given twice (as {seen[key]}); compare different run files")
        seen[key] = p
    for p in ps:
        if check_file(p) != "run":
            raise ReportError(f"{p}: a sweep file; a comparison takes run files only (report a sweep on its own)")
    runs = [load_run(p) for p in ps]
    labels = run_labels(runs)
    out = Path(out_dir) if out_dir is not None else default_out_dir(ps)
    res = ReportResult(ps[0], "comparison", f"comparison of {len(runs)} runs", out, fmt, out / INDEX, sources=ps)
    first = [Section("table", "Comparison", compare_table(runs, labels))]
    return _execute(res, compare_jobs(runs, labels, fmt), compare_header(runs, labels), [], st, keep_figures, first)
