"""``gmld eval``: a merge's outputs against ground truth with the paper's protocols."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Annotated, Any

import typer
from rich.console import Console
from rich.table import Table

from gmld_logs.cli.progress import labelled_reporter, progress_bar


def _format(value: float, unit: str) -> str:
    if math.isnan(value):
        return "-"
    if unit == "count":
        return f"{value:.0f}"
    if unit == "ratio":
        return f"{value:.3f}"
    return f"{value:.3f} {unit}"


def evaluate(
    out: Annotated[Path, typer.Argument(help="Output directory of gmld merge.")],
    truth: Annotated[
        Path,
        typer.Option(
            help="Ground truth: simulator ground_truth.parquet, BALM ground_truth.csv or a "
            "directory of <session>.tum files."
        ),
    ],
    truth_format: Annotated[str, typer.Option(help="auto, sim, balm or tum.")] = "auto",
    baselines: Annotated[
        bool,
        typer.Option(
            help="Also Scan Context (place recognition), FPFH + RANSAC and KISS-Matcher "
            "(registration)."
        ),
    ] = False,
    max_pairs: Annotated[
        int, typer.Option(help="Registration pairs sampled (fixed seed); 0 skips registration.")
    ] = 200,
    method: Annotated[
        str, typer.Option(help="Descriptors the merge used (gmld or fpfh).")
    ] = "gmld",
) -> int:
    """ATE, loop-closure errors, stitching, session pairs, PR, registration -> OUT/eval/.

    Example: gmld eval out --truth sim/ground_truth/ground_truth.parquet --baselines
    """
    from gmld_logs.errors import ConfigError
    from gmld_logs.stages.evaluate import TruthFormat
    from gmld_logs.stages.evaluate import evaluate as run_evaluation

    formats: dict[str, TruthFormat] = {"auto": "auto", "sim": "sim", "balm": "balm", "tum": "tum"}
    if truth_format not in formats:
        raise ConfigError(f"--truth-format {truth_format}: choose auto, sim, balm or tum")
    console = Console(highlight=False)
    with progress_bar(console) as bar:
        report = labelled_reporter(bar)
        summary = run_evaluation(
            out,
            truth,
            truth_format=formats[truth_format],
            baselines=baselines,
            max_pairs=max_pairs,
            method=method,
            progress=report,
        )
    print_eval_summary(console, summary, out)
    console.print(f"wrote {out / 'eval'} ({summary.seconds:.1f} s)", markup=False)
    return 0


def print_eval_summary(console: Console, summary: Any, out: Path) -> None:
    """The run-wide figures of an evaluation and its notes."""
    table = Table(title=f"gmld eval {out}")
    table.add_column("metric")
    table.add_column("value", justify="right")
    for name, value, unit in summary.summary_rows():
        table.add_row(name, _format(value, unit))
    console.print(table)
    pairs = summary.pair_rows()
    if pairs:
        console.print(pair_table(pairs))
    for note in summary.notes:
        console.print(f"note: {note}", markup=False)


def _yes_no(flag: bool) -> str:
    return "yes" if flag else "no"


def pair_table(rows: list[tuple[str, bool, bool, bool, float, float]]) -> Table:
    """Session pairs that overlap in truth or were merged: the verdict and its p95 errors."""
    table = Table(title="session pairs (overlapping in truth or merged)")
    for name in ("pair", "overlap", "merged", "correct", "TE p95", "RE p95"):
        table.add_column(name, justify="left" if name == "pair" else "right")
    for pair, overlaps, merged, correct, te, re in rows:
        table.add_row(
            pair,
            _yes_no(overlaps),
            _yes_no(merged),
            _yes_no(correct),
            _format(te, "m"),
            _format(re, "deg"),
        )
    return table
