"""Data roots: a user's logs plus a ground-truth file, for training and evaluation."""

from __future__ import annotations

import hashlib
from pathlib import Path

import numpy as np
import polars as pl
import pytest

from gmld_logs.errors import StageError
from gmld_logs.geometry.se3 import to_translation_quaternion
from gmld_logs.model.data_roots import (
    Region,
    find_roots,
    make_log_root,
    root_keyframes,
    truth_file,
)
from gmld_logs.model.pairs import transforms_of
from gmld_logs.model.train import load_pairs
from tests.ingest.synthetic_logs import log_path, odom_log


def _log_and_truth(tmp_path: Path, session_name: str = "run1") -> tuple[Path, Path, np.ndarray]:
    """An 8-keyframe MCAP log and a csv of its sensor poses (world = odom) as ``session_name``."""
    log = odom_log(np.random.default_rng(5), n=8, points=300)
    path = log.builder.write(log_path(tmp_path, "mcap", "drive"), "mcap")
    T = log.T_odom_lidar
    t, q = to_translation_quaternion(T)
    truth = tmp_path / "poses.csv"
    pl.DataFrame(
        {
            "session": [session_name] * len(T),
            "stamp_ns": log.stamps,
            **{k: t[:, i] for i, k in enumerate("xyz")},
            **{k: q[:, i] for i, k in enumerate(("qx", "qy", "qz", "qw"))},
        }
    ).write_csv(truth)
    return path, truth, T


def _digest(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def test_log_root_keeps_the_region_and_reads_back(tmp_path: Path) -> None:
    log, truth, T = _log_and_truth(tmp_path)
    before = (_digest(log), _digest(truth))
    y_cut = float(np.median(T[:, 1, 3]))
    inside = T[:, 1, 3] >= y_cut
    out = tmp_path / "data" / "north"
    ingested, matched = make_log_root(
        [log], truth, out, session_map={"run1": "drive"}, region=Region(y_min=y_cut)
    )
    assert (ingested, matched) == (8, int(inside.sum()))
    assert truth_file(out) == out / "ground_truth.parquet"
    frames = root_keyframes(out)
    np.testing.assert_allclose(transforms_of(frames["T_world_sensor"]), T[inside], atol=1e-6)
    assert (_digest(log), _digest(truth)) == before  # inputs only read
    assert [p.name for p in (tmp_path / "data").iterdir()] == ["north"]  # no temporary left


def test_log_root_errors_leave_nothing_behind(tmp_path: Path) -> None:
    log, truth, _ = _log_and_truth(tmp_path)
    out = tmp_path / "data" / "r"
    with pytest.raises(StageError, match="--truth-sessions"):
        make_log_root([log], truth, out)  # the csv says run1, the log's session is drive
    assert not out.exists() and list((tmp_path / "data").iterdir()) == []
    with pytest.raises(StageError, match="no sensor pose lies in Region"):
        make_log_root([log], truth, out, session_map={"run1": "drive"}, region=Region(x_min=1e6))
    late = tmp_path / "late.csv"  # stamps 1 s after every keyframe: beyond the tolerance
    pl.read_csv(truth).with_columns(pl.col("stamp_ns") + 1_000_000_000).write_csv(late)
    with pytest.raises(StageError, match="no keyframe has a ground-truth pose"):
        make_log_root([log], late, out, session_map={"run1": "drive"}, region=Region(x_max=1e6))
    assert list((tmp_path / "data").iterdir()) == []
    make_log_root([log], truth, out, session_map={"run1": "drive"})
    with pytest.raises(StageError, match="exists already"):
        make_log_root([log], truth, out, session_map={"run1": "drive"})


def test_roots_and_truth_files(tmp_path: Path) -> None:
    with pytest.raises(StageError, match="gmld dataset logs"):
        find_roots([tmp_path])
    for name in ("b", "a"):
        (tmp_path / name / "work").mkdir(parents=True)
    (tmp_path / "notes").mkdir()
    assert find_roots([tmp_path]) == [tmp_path / "a", tmp_path / "b"]
    assert find_roots([tmp_path / "b"]) == [tmp_path / "b"]
    with pytest.raises(StageError, match="no ground truth"):
        truth_file(tmp_path / "a")
    (tmp_path / "a" / "ground_truth.csv").write_text("")
    assert truth_file(tmp_path / "a") == tmp_path / "a" / "ground_truth.csv"
    sim = tmp_path / "a" / "sim" / "ground_truth" / "ground_truth.parquet"
    sim.parent.mkdir(parents=True)
    sim.write_bytes(b"")
    assert truth_file(tmp_path / "a") == sim  # the simulator's file comes first


def test_training_pairs_come_from_a_log_root(tmp_path: Path) -> None:
    log, truth, T = _log_and_truth(tmp_path)
    out = tmp_path / "root"
    make_log_root([log], truth, out, session_map={"run1": "drive"})
    pairs = load_pairs([out], evaluation=False, max_distance=50.0, min_overlap=0.0)
    assert len(pairs.clouds) == 8 and pairs.pairs.height == 28  # every pair of 8 keyframes
    i, j, T_flat = pairs.pairs.row(0)
    np.testing.assert_allclose(
        np.asarray(T_flat).reshape(4, 4), np.linalg.inv(T[j]) @ T[i], atol=1e-5
    )
    assert (out / "pairs-train-50.0m-0.0.parquet").is_file()  # cached beside the data


def test_region_bounds_are_inclusive() -> None:
    xy = np.array([[0.0, 0.0], [1.0, 1.0], [2.0, -1.0]])
    assert Region(x_max=1.0, y_min=0.0).contains(xy).tolist() == [True, True, False]
    assert Region().contains(xy).all()
