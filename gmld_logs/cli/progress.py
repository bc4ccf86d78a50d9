"""The progress bar every long-running command shows (rich), or progress lines in a log."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

from rich.console import Console
from rich.progress import (
    BarColumn,
    MofNCompleteColumn,
    Progress,
    ProgressColumn,
    TaskID,
    TextColumn,
    TimeRemainingColumn,
)

#: Without a terminal, a line is written each time a task passes another tenth of its total.
LINE_EVERY = 0.1


class ProgressLines(Progress):
    """A ``Progress`` for output that is not a terminal (a log file, CI, ``nohup``).

    A live bar is only drawn on a terminal, so a redirected run would show nothing until it
    ends. This one draws no bar: it writes ``label done/total (pct) elapsed [fields]`` to
    ``lines`` (standard error by default) at each tenth of a task's total and when it
    completes."""

    def __init__(self, *columns: ProgressColumn, lines: Console | None = None, **kwargs: Any):
        super().__init__(*columns, disable=True, **kwargs)
        self.lines = lines if lines is not None else Console(stderr=True, highlight=False)
        self._written: dict[TaskID, int] = {}

    def add_task(self, description: str, *args: Any, **kwargs: Any) -> TaskID:
        task_id = super().add_task(description, *args, **kwargs)
        self._written[task_id] = self._tenth(task_id)  # a resumed task starts where it is
        return task_id

    def update(self, task_id: TaskID, **kwargs: Any) -> None:
        super().update(task_id, **kwargs)
        self._write(task_id)

    def advance(self, task_id: TaskID, advance: float = 1) -> None:
        super().advance(task_id, advance)
        self._write(task_id)

    def _tenth(self, task_id: TaskID) -> int:
        task = self._tasks[task_id]
        if not task.total:
            return 0
        return min(int(task.completed / task.total / LINE_EVERY + 1e-9), round(1 / LINE_EVERY))

    def _write(self, task_id: TaskID) -> None:
        task = self._tasks[task_id]
        tenth = self._tenth(task_id)
        if not task.total or tenth <= self._written.get(task_id, 0):
            return
        self._written[task_id] = tenth
        fields = " ".join(str(v) for v in task.fields.values() if str(v))
        elapsed = task.elapsed or 0.0
        self.lines.print(
            f"{task.description} {task.completed:g}/{task.total:g} "
            f"({task.completed / task.total:.0%}) {elapsed:.0f} s {fields}".rstrip()
        )


def progress_bar(console: Console, *extra: ProgressColumn, transient: bool = True) -> Progress:
    """Description, bar, done/total, time left (and ``extra`` columns) on a terminal; else
    ``ProgressLines``."""
    columns = (
        TextColumn("{task.description}"),
        BarColumn(),
        MofNCompleteColumn(),
        TimeRemainingColumn(),
        *extra,
    )
    if not console.is_terminal:
        return ProgressLines(*columns, console=console)
    return Progress(*columns, console=console, transient=transient)


def labelled_reporter(bar: Progress) -> Callable[[str, int, int | None], None]:
    """A ``(label, done, total)`` callback that keeps one task of ``bar`` per label."""
    tasks: dict[str, TaskID] = {}

    def report(label: str, done: int, total: int | None) -> None:
        if label not in tasks:
            tasks[label] = bar.add_task(label, total=total)
        bar.update(tasks[label], completed=done, total=total)

    return report
