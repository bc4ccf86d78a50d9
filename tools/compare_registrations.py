"""Two weights files' registrations of the same pairs, compared pair by pair.

Usage: .venv/bin/python tools/compare_registrations.py A.parquet B.parquet
A and B are `tools/eval_registration.py --pairs-out` tables of the same pairs (the same data,
`--max-pairs` and seed). Prints per data set, method and estimator the pairs, each file's recall,
the pairs only A registers and those only B registers, and the exact two-sided McNemar p-value
(a binomial test on those discordant pairs): how likely a split at least that uneven would be if
the two files registered equally well. A pair registers when RE < 5 deg and TE < 2 m. Pairs that
share a keyframe are not independent, so the p-value is optimistic: read small ones only.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import polars as pl
from scipy.stats import binomtest

KEYS = ["data", "method", "estimator", "i", "j"]


def mcnemar_p(only_a: int, only_b: int) -> float:
    """Exact two-sided McNemar p-value of the discordant counts (1.0 when there are none)."""
    n = only_a + only_b
    return 1.0 if n == 0 else float(binomtest(only_a, n, 0.5).pvalue)


def compare(a: pl.DataFrame, b: pl.DataFrame) -> pl.DataFrame:
    """One row per data set, method and estimator; ``ValueError`` when the pairs differ."""
    left = a.select([*KEYS, "registered"])
    right = b.select([*KEYS, "registered"])
    joined = left.join(right, on=KEYS, how="full", suffix="_b", coalesce=True)
    unmatched = joined.filter(pl.col("registered").is_null() | pl.col("registered_b").is_null())
    if unmatched.height:
        raise ValueError(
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


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("a", type=Path)
    parser.add_argument("b", type=Path)
    args = parser.parse_args()
    try:
        tables = [pl.read_parquet(path) for path in (args.a, args.b)]
        result = compare(*tables)
    except (OSError, pl.exceptions.PolarsError, ValueError) as error:
        sys.exit(f"compare_registrations: {error}")
    print(
        f"| data | method | estimator | pairs | recall A ({args.a.name}) | "
        f"recall B ({args.b.name}) | only A | only B | McNemar p |"
    )
    print("|---|---|---|---|---|---|---|---|---|")
    for row in result.iter_rows(named=True):
        print(
            f"| {row['data']} | {row['method']} | {row['estimator']} | {row['pairs']} | "
            f"{row['recall_a'] * 100:.1f} % | {row['recall_b'] * 100:.1f} % | "
            f"{row['only_a']} | {row['only_b']} | {row['p_value']:.2g} |"
        )


if __name__ == "__main__":
    main()
