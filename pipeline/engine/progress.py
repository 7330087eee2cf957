"""Progress for a run: which stage, how long, and a bar for a stage's inner loop.

On a terminal this is a rich live display on stderr; elsewhere (CI, a pipe, a log file) it
prints one plain line as each stage starts and ends, and a line every half minute for a long
inner loop ("  training: 1200/5000 (24 %), 55 s").
"""

from __future__ import annotations

import os
import sys
import time
from typing import Any, Iterable, Iterator, TypeVar

T = TypeVar("T")

_IMPORTED = time.monotonic()


def process_seconds() -> float:
    """Seconds since this process started (Python's own start and imports included): from the
    kernel's record of the start on Linux, else since this module was imported."""
    try:
        fields = open("/proc/self/stat").read().rsplit(")", 1)[1].split()
        started = int(fields[19]) / os.sysconf("SC_CLK_TCK")  # starttime: clock ticks after boot
        return time.clock_gettime(time.CLOCK_BOOTTIME) - started
    except (OSError, ValueError, IndexError, AttributeError):
        return time.monotonic() - _IMPORTED


class Task:
    """A bar for a stage's inner loop (training iterations, views rendered)."""

    def __init__(self, progress: Any, task_id: Any):
        self._progress = progress
        self._id = task_id

    def advance(self, n: float = 1) -> None:
        if self._progress is not None:
            self._progress.advance(self._id, n)

    def update(self, completed: float | None = None, description: str | None = None, **fields: Any) -> None:
        if self._progress is not None:
            kw = {k: v for k, v in (("completed", completed), ("description", description)) if v is not None}
            self._progress.update(self._id, **kw, **fields)

    def close(self) -> None:
        if self._progress is not None:
            self._progress.remove_task(self._id)
            self._progress = None

    def __enter__(self) -> "Task":
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()


class PlainTask(Task):
    """An inner loop's progress as a line every `every` seconds, for logs and pipes."""

    def __init__(self, description: str, total: float | None, say, every: float = 30.0):
        super().__init__(None, None)
        self._description, self._total, self._say, self._every = description, total, say, every
        self._done = 0.0
        self._started = self._last = time.monotonic()

    def advance(self, n: float = 1) -> None:
        self._done += n
        self._maybe_say()

    def update(self, completed: float | None = None, description: str | None = None, **fields: Any) -> None:
        if completed is not None:
            self._done = completed
        if description is not None:
            self._description = description
        self._maybe_say()

    def _maybe_say(self) -> None:
        now = time.monotonic()
        if now - self._last < self._every:
            return
        self._last = now
        count = f"{self._done:g}" + (f"/{self._total:g} ({100 * self._done / self._total:.0f} %)" if self._total else "")
        self._say(f"  {self._description}: {count}, {now - self._started:.0f} s")


class RunProgress:
    def __init__(self, live: bool | None = None):
        self.live = sys.stderr.isatty() if live is None else live
        self._progress: Any = None
        self._stage_tasks: dict[str, Any] = {}
        self._started: dict[str, float] = {}
        """Per running stage: stages may run side by side (`--executor ray`)."""

    def __enter__(self) -> "RunProgress":
        if self.live:
            from rich.console import Console
            from rich.progress import (BarColumn, MofNCompleteColumn, Progress, SpinnerColumn,
                                       TextColumn, TimeElapsedColumn)

            class Counts(MofNCompleteColumn):  # "3/20" for loops of known length, nothing for stages
                def render(self, task):
                    return super().render(task) if task.total is not None else TextColumn("").render(task)

            self._progress = Progress(SpinnerColumn(), TextColumn("{task.description}"), BarColumn(),
                                      Counts(), TimeElapsedColumn(),
                                      console=Console(stderr=True), transient=True)
            self._progress.start()
        return self

    def __exit__(self, *exc: Any) -> None:
        if self._progress is not None:
            self._progress.stop()
            self._progress = None

    def say(self, message: str) -> None:
        """A line that stays (above the live display on a terminal)."""
        if self._progress is not None:
            self._progress.console.print(message, markup=False, highlight=False)
        else:
            print(message, file=sys.stderr, flush=True)

    def stage_started(self, name: str, index: int, total: int, why: str = "") -> None:
        self._started[name] = time.monotonic()
        label = f"[{index}/{total}] {name}"
        self.say(f"{label} ..." + (f" ({why})" if why else ""))
        if self._progress is not None:
            self._stage_tasks[name] = self._progress.add_task(label, total=None)

    def stage_finished(self, name: str, index: int, total: int, outcome: str) -> float:
        seconds = time.monotonic() - self._started.pop(name, time.monotonic())
        task = self._stage_tasks.pop(name, None)
        if self._progress is not None and task is not None:
            self._progress.remove_task(task)
        self.say(f"[{index}/{total}] {name} {outcome} in {seconds:.1f} s, {process_seconds():.1f} s after the process "
                 "started")
        return seconds

    def task(self, description: str, total: float | None = None) -> Task:
        if self._progress is None:
            return PlainTask(description, total, self.say)
        return Task(self._progress, self._progress.add_task("  " + description, total=total))

    def track(self, items: Iterable[T], description: str, total: float | None = None) -> Iterator[T]:
        if total is None and hasattr(items, "__len__"):
            total = len(items)  # type: ignore[arg-type]
        with self.task(description, total) as task:
            for item in items:
                yield item
                task.advance()
