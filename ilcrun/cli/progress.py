"""Progress for the console: rich's live bar on a terminal, plain periodic lines when stdout is not one.

A live bar redraws one line in place, which a log file or a pipe cannot show (rich then prints nothing until the
end). :func:`make_progress` returns a :class:`rich.progress.Progress` when the console is a terminal and a
:class:`PlainProgress` otherwise: the same calls (``add_task``, ``update``, ``advance``, ``tasks``, used as a
context manager), printing one line such as::

    progress: two_link: rollouts 4/11 (36 %), rms 0.0123, elapsed 20 s, ETA 35 s

at most every ``ILCRUN_PROGRESS_INTERVAL`` seconds (default 10) while something advances, and nothing for a
command that finishes sooner.
"""

from __future__ import annotations

import os
import time
from dataclasses import dataclass, field
from typing import Any

#: seconds between two plain progress lines (environment variable ILCRUN_PROGRESS_INTERVAL overrides)
DEFAULT_INTERVAL = 10.0


def interval() -> float:
    try:
        return max(0.0, float(os.environ.get("ILCRUN_PROGRESS_INTERVAL", DEFAULT_INTERVAL)))
    except ValueError:
        return DEFAULT_INTERVAL


@dataclass
class _Task:
    id: int
    description: str
    total: float | None
    completed: float = 0.0
    fields: dict[str, Any] = field(default_factory=dict)
    start: float = field(default_factory=time.monotonic)


class PlainProgress:
    """Periodic plain lines on ``console`` (no markup, no cursor movement); ``disable=True`` prints nothing."""

    def __init__(self, console, disable: bool = False, every: float | None = None):
        self.console = console
        self.disable = disable
        self.every = interval() if every is None else every
        self.tasks: list[_Task] = []
        self._last = time.monotonic()

    def __enter__(self) -> "PlainProgress":
        self._last = time.monotonic()
        return self

    def __exit__(self, *exc) -> None:
        return None

    def add_task(self, description: str, total: float | None = None, **fields) -> int:
        self.tasks.append(_Task(len(self.tasks), str(description), total, fields=dict(fields)))
        return len(self.tasks) - 1

    def update(self, task_id: int, *, advance: float | None = None, completed: float | None = None,
               total: float | None = None, description: str | None = None, **fields) -> None:
        t = self.tasks[task_id]
        if completed is not None:
            t.completed = float(completed)
        if advance is not None:
            t.completed += float(advance)
        if total is not None:
            t.total = total
        if description is not None:
            t.description = str(description)
        t.fields.update(fields)
        self._maybe_print(t)

    def advance(self, task_id: int, advance: float = 1.0) -> None:
        self.update(task_id, advance=advance)

    def line(self, t: _Task) -> str:
        el = time.monotonic() - t.start
        done = f"{t.completed:.3g}"
        parts = [f"{t.description} {done}" + (f"/{t.total:g}" if t.total else "")]
        if t.total:
            parts[0] += f" ({100.0 * t.completed / t.total:.0f} %)"
        for k, v in t.fields.items():
            if v not in ("", None, "-"):
                parts.append(f"{k} {v}")
        parts.append(f"elapsed {el:.0f} s")
        if t.total and 0 < t.completed < t.total:
            parts.append(f"ETA {el * (t.total - t.completed) / t.completed:.0f} s")
        return "progress: " + ", ".join(parts)

    def _maybe_print(self, t: _Task) -> None:
        if self.disable:
            return
        now = time.monotonic()
        if now - self._last >= self.every:
            self._last = now
            self.console.print(self.line(t), markup=False, highlight=False, soft_wrap=True)


def make_progress(*columns, console, disable: bool = False, transient: bool = False, **kw):
    """rich's Progress on a terminal, :class:`PlainProgress` otherwise (same calls)."""
    if console.is_terminal:
        from rich.progress import Progress

        # ilcrun.cli.common's LazyConsole hands out the rich Console it wraps (a rich Console has no ``get``); not
        # imported here: common imports this module
        get = getattr(console, "get", None)
        real = get() if callable(get) else console
        return Progress(*columns, console=real, disable=disable, transient=transient, **kw)
    return PlainProgress(console, disable=disable)
