"""Progress without a terminal: a line per tenth of a task, to standard error."""

from __future__ import annotations

import io

import pytest
from rich.console import Console
from rich.progress import Progress

from gmld_logs.cli.progress import ProgressLines, progress_bar


def _plain(stream: io.StringIO) -> Console:
    return Console(file=stream, force_terminal=False, width=120)


def test_a_terminal_gets_the_live_bar() -> None:
    bar = progress_bar(Console(file=io.StringIO(), force_terminal=True))
    assert type(bar) is Progress


def test_a_log_gets_a_line_per_tenth(capsys: pytest.CaptureFixture[str]) -> None:
    out = io.StringIO()
    with progress_bar(_plain(out)) as bar:
        assert isinstance(bar, ProgressLines)
        task = bar.add_task("describe a", total=40)
        for _ in range(40):
            bar.advance(task)
    lines = capsys.readouterr().err.splitlines()
    assert [line.split()[2] for line in lines] == [f"{4 * k}/40" for k in range(1, 11)]
    assert lines[-1].startswith("describe a 40/40 (100%)")
    assert out.getvalue() == ""  # the command's own output stays clean


def test_a_resumed_task_writes_only_what_is_new_and_its_fields() -> None:
    lines = io.StringIO()
    with ProgressLines(lines=_plain(lines)) as bar:
        task = bar.add_task("train", total=1000, completed=750, loss="")
        for step in range(751, 1001):
            bar.update(task, completed=step, loss=f"loss {step / 1000:.3f}")
    written = lines.getvalue().splitlines()
    assert [w.split()[1] for w in written] == ["800/1000", "900/1000", "1000/1000"]
    assert written[-1].endswith("loss 1.000")


def test_a_task_done_in_one_update_is_written_once() -> None:
    lines = io.StringIO()
    with ProgressLines(lines=_plain(lines)) as bar:
        task = bar.add_task("verify", total=None)
        bar.update(task, completed=7, total=7)
    (written,) = lines.getvalue().splitlines()
    assert written.startswith("verify 7/7 (100%)")
