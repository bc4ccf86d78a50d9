"""A training run's progress: loss means per window of steps and the validation figures.

One row per window of steps: the mean circle, transformation and Chamfer losses, the median
seconds per step, and the validation figures logged at the window's last step (recall on the
held-out pairs, mean TE / RE of the recalled ones, inlier ratio of the s best correspondences
where the run logged it).
"""

from __future__ import annotations

from pathlib import Path

import polars as pl

from gmld_logs.errors import ConfigError


def progress_table(run: Path, window: int) -> pl.DataFrame:
    """Per-window losses and the validation figures of a run's ``metrics/*.parquet``."""
    files = sorted((run / "metrics").glob("*.parquet"))
    if not files:
        raise ConfigError(f"{run}: no metrics/*.parquet; is this a `gmld train --out` directory?")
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
