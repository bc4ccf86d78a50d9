"""A training run's progress as a Markdown table: loss means per window, validation figures.

Usage: .venv/bin/python tools/training_progress.py runs/cpu-default [--window 250]
One row per window of steps: the mean circle, transformation and Chamfer losses, the median
seconds per step, and the validation figures logged at the window's last step (recall on the
held-out pairs, mean TE / RE of the recalled ones, inlier ratio of the s best correspondences
where the run logged it).
"""

from __future__ import annotations

import argparse
import math
from pathlib import Path

import polars as pl

from gmld_logs.errors import GmldError


def progress_table(run: Path, window: int) -> pl.DataFrame:
    """Per-window losses and the validation figures of a run's ``metrics/*.parquet``."""
    files = sorted((run / "metrics").glob("*.parquet"))
    if not files:
        raise GmldError(f"{run}: no metrics/*.parquet; is this a `gmld train --out` directory?")
    metrics = pl.read_parquet(files)
    train = metrics.filter(pl.col("split") == "train").pivot(
        on="metric", index="step", values="value", aggregate_function="last"
    )
    losses = (
        train.with_columns(((pl.col("step") - 1) // window * window + window).alias("until"))
        .group_by("until")
        .agg(
            pl.len().alias("steps"),
            *(pl.col(c).mean() for c in ("circle", "transformation", "chamfer")),
            pl.col("seconds").median().alias("s_per_step"),
        )
    )
    val = metrics.filter(pl.col("split") == "val").pivot(
        on="metric", index="step", values="value", aggregate_function="last"
    )
    return losses.join(val, left_on="until", right_on="step", how="left").sort("until")


def _cell(value: object, fmt: str) -> str:
    if value is None or (isinstance(value, float) and math.isnan(value)):
        return "-"
    return format(value, fmt)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("run", type=Path)
    parser.add_argument("--window", type=int, default=250)
    args = parser.parse_args()
    try:
        table = progress_table(args.run, args.window)
    except GmldError as err:
        raise SystemExit(f"error: {err}") from None
    print(
        "| steps up to | steps logged | circle | transformation | Chamfer | s / step "
        "| val recall | val TE (m) | val RE (deg) | val inlier ratio |"
    )
    print("|---|---|---|---|---|---|---|---|---|---|")
    for row in table.iter_rows(named=True):
        recall, inliers = row.get("recall"), row.get("inlier_ratio")
        print(
            f"| {row['until']} | {row['steps']} | {_cell(row['circle'], '.2f')} | "
            f"{_cell(row['transformation'], '.0f')} | {_cell(row['chamfer'], '.2f')} | "
            f"{_cell(row['s_per_step'], '.2f')} | "
            f"{_cell(None if recall is None else 100 * recall, '.1f')} | "
            f"{_cell(row.get('te_m_mean'), '.2f')} | {_cell(row.get('re_deg_mean'), '.2f')} | "
            f"{_cell(None if inliers is None else 100 * inliers, '.1f')} |"
        )


if __name__ == "__main__":
    main()
