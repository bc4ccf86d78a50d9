"""The progress bar every long-running command shows (rich)."""

from __future__ import annotations

from collections.abc import Callable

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


def progress_bar(console: Console, *extra: ProgressColumn, transient: bool = True) -> Progress:
    """Description, bar, done/total, time left (and ``extra`` columns)."""
    return Progress(
        TextColumn("{task.description}"),
        BarColumn(),
        MofNCompleteColumn(),
        TimeRemainingColumn(),
        *extra,
        console=console,
        transient=transient,
    )


def labelled_reporter(bar: Progress) -> Callable[[str, int, int | None], None]:
    """A ``(label, done, total)`` callback that keeps one task of ``bar`` per label."""
    tasks: dict[str, TaskID] = {}

    def report(label: str, done: int, total: int | None) -> None:
        if label not in tasks:
            tasks[label] = bar.add_task(label, total=total)
        bar.update(tasks[label], completed=done, total=total)

    return report
