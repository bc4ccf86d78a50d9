"""tables.read_rows: the rows of some keys, reading only the row groups that can hold them."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from gmld_logs.tables import read_rows


@pytest.fixture
def table_path(tmp_path: Path) -> Path:
    rng = np.random.default_rng(3)
    keys = rng.permutation(100).astype(np.int32)  # unsorted: statistics ranges overlap
    table = pa.table(
        {
            "keyframe": keys,
            "points": [rng.random((int(k) % 7 + 1) * 3).astype(np.float32) for k in keys],
        }
    )
    path = tmp_path / "t.parquet"
    pq.write_table(table, path, row_group_size=8)
    return path


@pytest.mark.parametrize("wanted", [[5], [0, 99, 42, 42, 7], list(range(0, 100, 3)), []])
def test_same_rows_as_a_filtered_read(table_path: Path, wanted: list[int]) -> None:
    got = read_rows(table_path, "keyframe", wanted, ["keyframe", "points"])
    if not wanted:
        assert got.num_rows == 0 and got.column_names == ["keyframe", "points"]
        return
    expected = pq.read_table(table_path, filters=[("keyframe", "in", wanted)])
    assert got.equals(expected)


def test_unknown_keys_give_no_rows_and_the_key_must_be_read(table_path: Path) -> None:
    assert read_rows(table_path, "keyframe", [1000, -4]).num_rows == 0
    with pytest.raises(ValueError, match="must include the key"):
        read_rows(table_path, "keyframe", [1], ["points"])
    with pytest.raises(pa.ArrowInvalid):
        read_rows(table_path, "frame", [1])
