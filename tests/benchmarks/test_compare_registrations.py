"""Pair-by-pair comparison of two registration runs, and ``gmld eval compare``."""

from __future__ import annotations

from pathlib import Path

import polars as pl
import pytest

from gmld_logs.benchmarks.compare import compare, mcnemar_p
from gmld_logs.cli.main import main
from gmld_logs.errors import ConfigError


def _rows(registered: list[bool], data: str = "BALM (real)") -> pl.DataFrame:
    n = len(registered)
    return pl.DataFrame(
        {
            "data": [data] * n,
            "method": ["gmld"] * n,
            "estimator": ["svd"] * n,
            "i": list(range(n)),
            "j": [k + 40 for k in range(n)],
            "re_deg": [1.0 if r else 9.0 for r in registered],
            "te_m": [0.5 if r else 3.0 for r in registered],
            "registered": registered,
        }
    )


def test_counts_the_discordant_pairs_and_their_exact_p_value() -> None:
    a = _rows([True] * 8 + [False] * 2)
    b = _rows([True, True] + [False] * 7 + [True])
    row = compare(a, b).row(0, named=True)
    assert (row["pairs"], row["only_a"], row["only_b"]) == (10, 6, 1)
    assert row["recall_a"] == pytest.approx(0.8) and row["recall_b"] == pytest.approx(0.3)
    assert row["p_value"] == pytest.approx(16 / 128)  # 2 * P(X <= 1), X ~ Bin(7, 1/2)


def test_no_discordant_pairs_is_no_evidence() -> None:
    same = _rows([True, False, True])
    assert compare(same, same)["p_value"].to_list() == [1.0]
    assert mcnemar_p(0, 0) == 1.0
    assert mcnemar_p(5, 5) == 1.0


def test_groups_are_kept_apart() -> None:
    a = pl.concat([_rows([True] * 4, "sim a"), _rows([False] * 4, "sim b")])
    b = pl.concat([_rows([False] * 4, "sim a"), _rows([False] * 4, "sim b")])
    out = compare(a, b)
    assert out["data"].to_list() == ["sim a", "sim b"]
    assert out["only_a"].to_list() == [4, 0]


def test_different_pairs_are_refused() -> None:
    a = _rows([True] * 4)
    b = _rows([True] * 4).with_columns(pl.col("j") + 1)
    with pytest.raises(ConfigError, match="only one table"):
        compare(a, b)


def test_cli_prints_a_table_and_names_a_missing_file(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    a, b, missing = (str(tmp_path / name) for name in ("a.parquet", "b.parquet", "no.parquet"))
    _rows([True, False]).write_parquet(a)
    _rows([True, True]).write_parquet(b)
    assert main(["eval", "compare", a, b]) == 0
    out = capsys.readouterr().out
    assert "| BALM (real) | gmld | svd | 2 | 50.0 % | 100.0 % | 0 | 1 | 1 |" in out
    assert main(["eval", "compare", a, missing]) == 2
    err = capsys.readouterr().err
    assert "no.parquet" in err and "--pairs-out" in err and err.count("\n") == 1
    _rows([True]).drop("registered").write_parquet(missing)
    assert main(["eval", "compare", a, missing]) == 2
    assert "column is missing" in capsys.readouterr().err
