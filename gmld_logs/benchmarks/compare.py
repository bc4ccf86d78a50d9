"""Two registration runs of the same pairs, compared pair by pair.

The runs are per-pair tables of :func:`gmld_logs.benchmarks.registration.pair_table` (``gmld eval
registration --pairs-out``) of the same pairs (the same data, ``--max-pairs`` and seed). Per data
set, method and estimator: the pairs, each run's recall, the pairs only A registers and those
only B registers, and the exact two-sided McNemar p-value (a binomial test on those discordant
pairs): how likely a split at least that uneven would be if the two registered equally well.
Pairs that share a keyframe are not independent, so the p-value is optimistic: read small ones
only.
"""

from __future__ import annotations

import polars as pl
from scipy.stats import binomtest

from gmld_logs.errors import ConfigError

KEYS = ["data", "method", "estimator", "i", "j"]


def mcnemar_p(only_a: int, only_b: int) -> float:
    """Exact two-sided McNemar p-value of the discordant counts (1.0 when there are none)."""
    n = only_a + only_b
    return 1.0 if n == 0 else float(binomtest(only_a, n, 0.5).pvalue)


def compare(a: pl.DataFrame, b: pl.DataFrame) -> pl.DataFrame:
    """One row per data set, method and estimator; ``ConfigError`` when the pairs differ."""
    left = a.select([*KEYS, "registered"])
    right = b.select([*KEYS, "registered"])
    joined = left.join(right, on=KEYS, how="full", suffix="_b", coalesce=True)
    unmatched = joined.filter(pl.col("registered").is_null() | pl.col("registered_b").is_null())
    if unmatched.height:
        raise ConfigError(
            f"{unmatched.height} pairs are in only one table: run both with the same data, "
            "--max-pairs and methods"
        )
    summary = (
        joined.group_by(["data", "method", "estimator"], maintain_order=True)
        .agg(
            pairs=pl.len(),
            recall_a=pl.col("registered").mean(),
            recall_b=pl.col("registered_b").mean(),
            only_a=(pl.col("registered") & ~pl.col("registered_b")).sum(),
            only_b=(~pl.col("registered") & pl.col("registered_b")).sum(),
        )
    )
    p = [mcnemar_p(x, y) for x, y in summary.select("only_a", "only_b").iter_rows()]
    return summary.with_columns(p_value=pl.Series(p, dtype=pl.Float64))
