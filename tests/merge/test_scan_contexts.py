"""The Scan Context table: written by the describe stage, reused, refreshed, read in order."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pyarrow as pa
import pytest

from gmld_logs.baselines.scan_context import ScanContext
from gmld_logs.errors import StageError
from gmld_logs.stages.describe import KeyframeDescription, describe_session
from gmld_logs.stages.scan_contexts import (
    ensure_scan_contexts,
    read_scan_contexts,
    scan_context_path,
)
from gmld_logs.tables import points_column, read_table, write_table


class _Counting:
    """A describer that returns one fixed keypoint and counts its calls."""

    method = "fake"
    model_id = "fake-1"

    def __init__(self) -> None:
        self.calls = 0

    def describe(self, points: np.ndarray) -> KeyframeDescription:
        self.calls += 1
        one = np.zeros((1, 3), np.float32)
        return KeyframeDescription(
            one, np.ones((1, 4), np.float32), np.eye(3, dtype=np.float32)[None], one
        )


def _clouds(rng: np.random.Generator, n: int) -> list[np.ndarray]:
    return [
        np.c_[rng.uniform(-60, 60, (2000, 2)), rng.uniform(-2, 8, 2000)].astype(np.float32)
        for _ in range(n)
    ]


def _write_keyframes(work: Path, clouds: list[np.ndarray], stamps: list[int]) -> None:
    n = len(clouds)
    table = pa.table(
        {
            "session": ["s"] * n,
            "keyframe": pa.array(range(n), pa.int32()),
            "stamp_ns": pa.array(stamps, pa.int64()),
            "sensor_frame": ["lidar"] * n,
            "T_odom_sensor": pa.array(
                list(np.tile(np.eye(4).reshape(-1), (n, 1))), pa.list_(pa.float64(), 16)
            ),
            "num_points": pa.array([len(c) for c in clouds], pa.int32()),
            "points": points_column(clouds),
            "intensity": pa.nulls(n, pa.list_(pa.float32())),
        }
    )
    write_table("keyframes", table, work / "keyframes" / "s.parquet")


def test_describe_writes_reuses_and_refreshes(tmp_path: Path) -> None:
    rng = np.random.default_rng(0)
    clouds = _clouds(rng, 5)
    stamps = [10**9 * (k + 1) for k in range(5)]
    _write_keyframes(tmp_path, clouds, stamps)
    describer = _Counting()
    describe_session(tmp_path, "s", describer)
    table = read_table("scan_context", scan_context_path(tmp_path, "s"))
    assert table["keyframe"].to_pylist() == list(range(5))
    got = read_scan_contexts(tmp_path, "s", np.array([3, 0]))
    want = [ScanContext().describe(clouds[k])[0] for k in (3, 0)]
    np.testing.assert_allclose(got, np.stack(want), rtol=0, atol=1e-6)
    assert ensure_scan_contexts(tmp_path, "s") == 0  # in step: nothing recomputed

    # keyframe 2 re-ingested with a new cloud and stamp: only it is recomputed
    clouds[2] = _clouds(rng, 1)[0]
    stamps[2] += 1
    _write_keyframes(tmp_path, clouds, stamps)
    assert ensure_scan_contexts(tmp_path, "s") == 1
    np.testing.assert_allclose(
        read_scan_contexts(tmp_path, "s", np.array([2]))[0],
        ScanContext().describe(clouds[2])[0],
        rtol=0,
        atol=1e-6,
    )


def test_describe_alone_fills_a_missing_table(tmp_path: Path) -> None:
    """A work directory described before the table existed: reading fills it from the clouds."""
    clouds = _clouds(np.random.default_rng(1), 3)
    _write_keyframes(tmp_path, clouds, [1, 2, 3])
    assert not scan_context_path(tmp_path, "s").exists()
    assert read_scan_contexts(tmp_path, "s", np.array([0, 1, 2])).shape == (3, 20, 60)
    assert scan_context_path(tmp_path, "s").exists()


def test_missing_keyframes_are_stage_errors(tmp_path: Path) -> None:
    with pytest.raises(StageError, match=r"keyframes/s\.parquet.*gmld ingest"):
        read_scan_contexts(tmp_path, "s", np.array([0]))
    _write_keyframes(tmp_path, _clouds(np.random.default_rng(2), 2), [1, 2])
    with pytest.raises(StageError, match=r"keyframe 7 has no cloud"):
        read_scan_contexts(tmp_path, "s", np.array([0, 7]))
