"""The real BALM sessions: keyframe counts, clouds reproduced, odometry against ground truth."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import polars as pl
import pytest
from mcap.reader import make_reader
from mcap_ros2.decoder import DecoderFactory
from rosbags.highlevel import AnyReader

from gmld_logs.geometry.se3 import from_translation_quaternion, inverse, rotation_angle
from gmld_logs.ingest.session import ingest_log
from gmld_logs.io.typestore import ros2_typestore

STAMP = 1_000_000_000


def _published_mcap(path: Path, topic: str) -> dict[int, np.ndarray]:
    """Clouds as mcap's own ROS 2 decoder sees them (independent of gmld's readers)."""
    out = {}
    with path.open("rb") as f:
        for _, _, _, msg in make_reader(
            f, decoder_factories=[DecoderFactory()]
        ).iter_decoded_messages(topics=[topic]):
            assert [fl.name for fl in msg.fields][:3] == ["x", "y", "z"]
            raw = np.frombuffer(bytes(msg.data), dtype=np.uint8).reshape(-1, msg.point_step)
            xyz = raw[:, :12].copy().view(np.float32).reshape(-1, 3)
            out[msg.header.stamp.sec * STAMP + msg.header.stamp.nanosec] = xyz
    return out


def _published_rosbag2(path: Path, topic: str) -> dict[int, np.ndarray]:
    """Clouds as rosbags' own reader sees them."""
    out = {}
    with AnyReader([path], default_typestore=ros2_typestore()) as reader:
        conns = [c for c in reader.connections if c.topic == topic]
        for conn, _, data in reader.messages(connections=conns):
            msg = reader.deserialize(data, conn.msgtype)
            raw = np.asarray(msg.data).reshape(-1, msg.point_step)
            out[msg.header.stamp.sec * STAMP + msg.header.stamp.nanosec] = (
                raw[:, :12].copy().view(np.float32).reshape(-1, 3)
            )
    return out


@pytest.fixture(scope="module")
def balm_work(tmp_path_factory: pytest.TempPathFactory) -> Path:
    from tests.conftest import SHARED_DATA

    if not SHARED_DATA.is_dir():
        pytest.skip(f"real test data not found at {SHARED_DATA}")
    work = tmp_path_factory.mktemp("balm")
    root = SHARED_DATA / "balm_realworld"
    ingest_log(root / "session_a.mcap", work)
    ingest_log(root / "session_b", work)
    return work


@pytest.mark.parametrize(("session", "count"), [("session_a", 89), ("session_b", 88)])
def test_keyframe_counts(balm_work: Path, session: str, count: int) -> None:
    sessions = pl.read_parquet(balm_work / "sessions" / f"{session}.parquet")
    assert sessions["keyframes"].item() == count
    kf = pl.read_parquet(balm_work / "keyframes" / f"{session}.parquet")
    assert kf.height == count
    assert kf["keyframe"].to_list() == list(range(count))
    edges = pl.read_parquet(balm_work / "edges" / f"{session}.parquet")
    assert edges.height == count - 1


@pytest.mark.parametrize(
    ("session", "log", "topic", "reader"),
    [
        ("session_a", "session_a.mcap", "/lidar/keyframes", _published_mcap),
        ("session_b", "session_b", "/keyframe_cloud", _published_rosbag2),
    ],
)
def test_pose_applied_to_stored_points_reproduces_published_cloud(
    balm_work: Path, session: str, log: str, topic: str, reader: object
) -> None:
    from tests.conftest import SHARED_DATA

    published = reader(SHARED_DATA / "balm_realworld" / log, topic)  # type: ignore[operator]
    info = pl.read_parquet(balm_work / "sessions" / f"{session}.parquet")
    registered = info["registered_clouds"].item()
    assert registered == (session == "session_b")  # B publishes clouds in its odom frame
    kf = pl.read_parquet(balm_work / "keyframes" / f"{session}.parquet")
    worst = 0.0
    for stamp, T_flat, pts in kf.select("stamp_ns", "T_odom_sensor", "points").iter_rows():
        T = np.asarray(T_flat).reshape(4, 4)
        stored = np.asarray(pts, dtype=np.float64)
        expect = published[stamp].astype(np.float64)
        # session A publishes in the sensor frame, B in odom: bring both to odom to compare
        if not registered:
            expect = expect @ T[:3, :3].T + T[:3, 3]
        got = stored @ T[:3, :3].T + T[:3, 3]
        assert got.shape == expect.shape
        worst = max(worst, float(np.abs(got - expect).max()))
    assert worst < 1e-4  # float32 storage of sensor-frame points


def test_consecutive_relative_poses_match_ground_truth(balm_work: Path) -> None:
    from tests.conftest import SHARED_DATA

    gt = pl.read_csv(SHARED_DATA / "balm_realworld" / "ground_truth.csv")
    kf = pl.read_parquet(balm_work / "keyframes" / "*.parquet")
    for session, key in (("session_a", "a"), ("session_b", "b")):
        rows = (
            kf.filter(pl.col("session") == session)
            .sort("keyframe")
            .join(gt.filter(pl.col("session") == key), on="stamp_ns", how="left")
        )
        assert rows["x"].null_count() == 0
        T = np.asarray(rows["T_odom_sensor"].to_list()).reshape(-1, 4, 4)
        T_gt = from_translation_quaternion(
            rows.select("x", "y", "z").to_numpy(), rows.select("qx", "qy", "qz", "qw").to_numpy()
        )
        step = inverse(T[:-1]) @ T[1:]
        step_gt = inverse(T_gt[:-1]) @ T_gt[1:]
        err = inverse(step_gt) @ step
        assert np.linalg.norm(err[:, :3, 3], axis=1).max() < 1e-3
        assert np.rad2deg(rotation_angle(err)).max() < 0.01
