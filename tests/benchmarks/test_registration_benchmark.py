"""The registration benchmark: per-pair rows agree with the summaries and are written whole."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import polars as pl
import pyarrow as pa
import pytest
from numpy.typing import NDArray
from scipy.spatial.transform import Rotation

from gmld_logs.benchmarks import real_scan_pairs
from gmld_logs.benchmarks.registration import evaluate, evaluate_global, write_pair_rows
from gmld_logs.benchmarks.registration_data import reorient
from gmld_logs.stages.describe import KeyframeDescription
from gmld_logs.tables import points_column, transforms_column

SHARED = Path(__file__).resolve().parents[2].parent / "shared"


class _ByIndex:
    """Every cloud sees the same world points in the same order: descriptor = the point's index
    (one-hot), so the s = n best correspondences are all right."""

    method, model_id = "by-index", "by-index"

    def __init__(self, scramble: bool = False) -> None:
        self.scramble = scramble
        self.calls = 0

    def describe(self, cloud: NDArray[np.float32]) -> KeyframeDescription:
        eye = np.eye(len(cloud), dtype=np.float32)
        if self.scramble:  # each cloud's own random labels: the matches are wrong
            self.calls += 1
            eye = eye[np.random.default_rng(self.calls).permutation(len(cloud))]
        n = len(cloud)
        return KeyframeDescription(
            cloud.copy(), eye, np.zeros((n, 3, 3), np.float32), np.zeros((n, 3), np.float32)
        )


def _keyframes() -> pl.DataFrame:
    rng = np.random.default_rng(3)
    world = rng.uniform(-15.0, 15.0, (40, 3))
    poses, clouds = [], []
    for k, (x, yaw) in enumerate([(0.0, 0.0), (1.0, 20.0), (0.5, -30.0), (2.0, 45.0)]):
        T = np.eye(4)
        T[:3, :3] = Rotation.from_euler("z", yaw, degrees=True).as_matrix()
        T[:3, 3] = [x, 0.2 * k, 0.0]
        poses.append(T)
        clouds.append(((world - T[:3, 3]) @ T[:3, :3]).astype(np.float32))
    table = pa.table(
        {
            "session": ["a", "a", "b", "b"],
            "points": points_column(clouds),
            "T_world_sensor": transforms_column(np.stack(poses)),
        }
    )
    frame = pl.from_arrow(table)
    assert isinstance(frame, pl.DataFrame)
    return frame


def test_rows_match_the_summary_and_round_trip(tmp_path: Path) -> None:
    summaries, rows = evaluate(_keyframes(), _ByIndex(), max_pairs=10, s=40)
    assert rows.height == 2 * 4  # 4 inter-session pairs (a-a is under 30 apart), 2 estimators
    assert summaries["svd"]["pairs"] == 4
    svd = rows.filter(pl.col("estimator") == "svd")
    assert svd["registered"].all() and svd["te_m"].max() < 1e-3
    assert set(zip(svd["session_i"], svd["session_j"], strict=True)) == {("a", "b")}
    turns = [30.0, 45.0, 50.0, 25.0]  # the yaws' differences, pairs 0-2, 0-3, 1-2, 1-3
    assert svd.sort("i", "j")["turn_deg"].to_list() == pytest.approx(turns)
    gaps = [(0.5, 0.4), (2.0, 0.6), (0.5, 0.2), (1.0, 0.4)]  # pairs 0-2, 0-3, 1-2, 1-3
    assert svd.sort("i", "j")["distance_m"].to_list() == pytest.approx(
        [float(np.hypot(*g)) for g in gaps]
    )
    assert svd["inlier_ratio"].to_list() == pytest.approx([1.0] * 4)
    assert rows.filter(pl.col("estimator") == "svd+clique")["inlier_ratio"].is_null().all()
    write_pair_rows(rows, tmp_path / "pairs.parquet")
    assert pl.read_parquet(tmp_path / "pairs.parquet").equals(rows)


def test_yaw_hypotheses_keep_a_yaw_blind_describer_right() -> None:
    _, plain = evaluate(_keyframes(), _ByIndex(), max_pairs=10, s=40)
    summaries, rows = evaluate(_keyframes(), _ByIndex(), max_pairs=10, s=40, yaws=4)
    assert summaries["svd"]["recall"] == 1.0 and summaries["svd+clique"]["recall"] == 1.0
    assert rows["yaw_deg"].to_list() == [0.0] * rows.height  # every hypothesis fits: the first
    assert plain["yaw_deg"].to_list() == [0.0] * plain.height
    assert rows["te_m"].to_numpy() == pytest.approx(plain["te_m"].to_numpy(), abs=1e-4)


def test_wrong_matches_are_rows_that_did_not_register() -> None:
    summaries, rows = evaluate(_keyframes(), _ByIndex(scramble=True), max_pairs=10, s=40)
    svd = rows.filter(pl.col("estimator") == "svd")
    assert svd["registered"].mean() == pytest.approx(summaries["svd"]["recall"])
    assert not svd["registered"].all()


@pytest.mark.parametrize("orientation", ["random-yaw", "true-yaw", "true-level", "true-world"])
def test_reorient_turns_the_clouds_but_not_the_world(orientation: str) -> None:
    from gmld_logs.model.pairs import clouds_of, transforms_of

    keyframes = _keyframes()
    tilt = np.eye(4)
    tilt[:3, :3] = Rotation.from_euler("x", 12.0, degrees=True).as_matrix()
    poses = transforms_of(keyframes["T_world_sensor"]) @ tilt  # tilted sensors
    clouds = [c @ tilt[:3, :3] for c in clouds_of(keyframes["points"])]
    keyframes = keyframes.with_columns(
        points=pl.Series(points_column(clouds)),
        T_world_sensor=pl.Series(transforms_column(poses)),
    )
    turned = reorient(keyframes, orientation, seed=4)
    new_poses = transforms_of(turned["T_world_sensor"])
    for T, cloud, T_new, new in zip(
        poses, clouds, new_poses, clouds_of(turned["points"]), strict=True
    ):
        world = cloud @ T[:3, :3].T + T[:3, 3]
        assert np.allclose(new @ T_new[:3, :3].T + T_new[:3, 3], world, atol=1e-4)
        assert np.allclose(T_new[:3, 3], T[:3, 3])
        up = T_new[:3, :3].T @ [0.0, 0.0, 1.0]  # the world's up, seen from the turned sensor
        heading = np.degrees(np.arctan2(T_new[1, 0], T_new[0, 0]))
        if orientation in ("true-level", "true-world"):
            assert np.allclose(up, [0.0, 0.0, 1.0], atol=1e-9)
        else:  # a turn about the sensor's z keeps its tilt
            assert np.degrees(np.arccos(up[2])) == pytest.approx(12.0)
        if orientation in ("true-yaw", "true-world"):
            assert heading == pytest.approx(0.0, abs=1e-6)
    summaries, rows = evaluate(turned, _ByIndex(), max_pairs=10, s=40)
    assert summaries["svd"]["recall"] == 1.0
    turns = rows.filter(pl.col("estimator") == "svd")["turn_deg"].to_numpy()
    if orientation == "true-world":
        assert np.allclose(turns, 0.0, atol=1e-4)
    with pytest.raises(ValueError, match="use one of sensor"):
        reorient(keyframes, "upside-down")


def _kabsch(source: NDArray[np.float32], target: NDArray[np.float32]) -> NDArray[np.float64]:
    """The exact ``T_target_source`` of two clouds that list the same world points in order."""
    from gmld_logs.geometry.consistency import kabsch

    return kabsch(source.astype(np.float64), target.astype(np.float64))


def test_global_registrations_are_rows_of_the_same_pairs() -> None:
    _, learned = evaluate(_keyframes(), _ByIndex(), max_pairs=10, s=40)
    summaries, rows = evaluate_global(_keyframes(), _kabsch, max_pairs=10)
    assert summaries["global"]["recall"] == 1.0 and summaries["global"]["pairs"] == 4
    assert set(rows["estimator"]) == {"global"} and rows["te_m"].max() < 1e-4
    svd = learned.filter(pl.col("estimator") == "svd")
    assert rows.select("i", "j", "turn_deg").equals(svd.select("i", "j", "turn_deg"))
    assert rows.columns == learned.columns

    def fails(source: np.ndarray, target: np.ndarray) -> np.ndarray:
        return np.full((4, 4), np.nan)

    summaries, rows = evaluate_global(_keyframes(), fails, max_pairs=10)
    assert summaries["global"]["recall"] == 0.0 and not rows["registered"].any()


def test_given_pairs_replace_the_benchmark_pairs() -> None:
    from gmld_logs.model.pairs import mine_pairs, transforms_of

    keyframes = _keyframes()
    pairs = mine_pairs(
        transforms_of(keyframes["T_world_sensor"]), keyframes["session"], clouds=None
    ).filter((pl.col("i") == 0) & (pl.col("j") == 1))  # one intra-session pair
    for summaries, rows in (
        evaluate(keyframes, _ByIndex(), max_pairs=10, s=40, pairs=pairs),
        evaluate_global(keyframes, _kabsch, max_pairs=10, pairs=pairs),
    ):
        assert rows.select("i", "j").unique().rows() == [(0, 1)]
        assert all(r["recall"] == 1.0 for r in summaries.values())


REAL = SHARED / "data" / "real_scans" / "kitti_raw_a.mcap"


@pytest.mark.skipif(not REAL.is_file(), reason=f"{REAL} absent (the shared real recordings)")
def test_real_recording_pairs_have_a_refined_reference() -> None:
    from gmld_logs.model.pairs import transforms_of

    keyframes, pairs, dropped = real_scan_pairs.recording_pairs(REAL, min_distance=16.0)
    assert keyframes.height == 22 and set(keyframes["session"]) == {"kitti_raw_a"}
    assert pairs.height >= 1 and dropped == 0  # a 17 m straight drive: its two ends
    assert (pairs["distance"] >= 16.0).all() and (pairs["j"] > pairs["i"]).all()
    T = transforms_of(pairs["T_j_i"])
    odom = transforms_of(keyframes["T_world_sensor"])
    for (i, j), T_j_i in zip(pairs.select("i", "j").rows(), T, strict=True):
        T_odom = np.linalg.inv(odom[j]) @ odom[i]
        assert np.linalg.norm(T_j_i[:3, 3] - T_odom[:3, 3]) <= real_scan_pairs.MAX_SHIFT_M
        assert np.linalg.norm(T_j_i[:3, 3]) > 15.0  # the car drove forward, not nowhere
