"""``gmld demo``: the main job on embedded default data, in one command."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer
from rich.console import Console

from gmld_logs.cli.eval_cmd import print_eval_summary
from gmld_logs.cli.merge_cmd import print_merge_summary
from gmld_logs.cli.progress import labelled_reporter, progress_bar


def demo(
    out: Annotated[
        Path, typer.Option("--out", "-o", help="Directory for the logs and every output.")
    ] = Path("gmld-demo"),
) -> int:
    """Simulate three overlapping LiDAR sessions, merge them and evaluate the merge.

    Writes OUT/logs (the simulated MCAP logs and their ground truth), OUT/merged.mcap, the
    Parquet tables, OUT/report.png and OUT/eval/. Example: gmld demo -o gmld-demo
    """
    from gmld_logs.stages.demo import run_demo

    console = Console(highlight=False)
    console.print(f"gmld demo: simulating, merging and evaluating into {out}/ ...")
    with progress_bar(console) as bar:
        report = labelled_reporter(bar)
        result = run_demo(out, progress=report)
    print_merge_summary(console, result.merge, out)
    print_eval_summary(console, result.evaluation, out)
    times = ", ".join(f"{k} {v:.0f} s" for k, v in result.seconds.items())
    console.print(f"demo done ({times}); open {out / 'report.png'} or {out / 'merged.mcap'}")
    return 0
