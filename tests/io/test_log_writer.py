"""LogWriter: every log format round-trips through rosbags' AnyReader; outputs are atomic."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pytest
from mcap.reader import make_reader
from rosbags.highlevel import AnyReader
from rosbags.rosbag1 import Reader as Bag1Reader
from rosbags.rosbag2 import Reader as Bag2Reader
from rosbags.typesys import Stores, get_typestore

from gmld_logs.errors import OutputError
from gmld_logs.geometry.se3 import from_translation_quaternion
from gmld_logs.io.log_writer import COMPRESSIONS, LOG_FORMATS, LogWriter
from gmld_logs.io.messages import (
    line_markers,
    odometry_message,
    path_message,
    tf_message,
    transform_stamped,
)
from gmld_logs.io.pointcloud2 import decode_pointcloud2, encode_pointcloud2, header_stamp_ns
from gmld_logs.io.typestore import ros2_typestore

T0 = 1_700_000_000_000_000_000
N_CLOUDS = 6
RNG = np.random.default_rng(3)
CLOUDS = [RNG.normal(size=(50, 3)).astype(np.float32) for _ in range(N_CLOUDS)]
POSES = from_translation_quaternion(RNG.normal(size=(N_CLOUDS, 3)), RNG.normal(size=(N_CLOUDS, 4)))
STAMPS = T0 + np.arange(N_CLOUDS, dtype=np.int64) * 100_000_000
PC2 = "sensor_msgs/msg/PointCloud2"
ODOM = "nav_msgs/msg/Odometry"
EXPECTED_TYPES = {
    "/lidar/points": PC2,
    "/odom": ODOM,
    "/tf": "tf2_msgs/msg/TFMessage",
    "/path": "nav_msgs/msg/Path",
    "/markers": "visualization_msgs/msg/MarkerArray",
}


def _target(tmp_path: Path, fmt: str) -> Path:
    return tmp_path / {"mcap": "log.mcap", "ros1": "log.bag"}.get(fmt, "log_bag")


def _write(path: Path, fmt: str, **kwargs: Any) -> None:
    with LogWriter(path, fmt, **kwargs) as w:
        for i, stamp in enumerate(STAMPS.tolist()):
            w.write(
                "/lidar/points",
                PC2,
                encode_pointcloud2(CLOUDS[i], stamp_ns=stamp, frame_id="lidar"),
                stamp,
            )
            w.write("/odom", ODOM, odometry_message(stamp, "odom", "base", POSES[i]), stamp)
            tf = tf_message([transform_stamped(stamp, "odom", "base", POSES[i])])
            w.write("/tf", "tf2_msgs/msg/TFMessage", tf, stamp)
        end = int(STAMPS[-1]) + 1
        w.write("/path", "nav_msgs/msg/Path", path_message(STAMPS, POSES, "odom", end), end)
        segs = np.stack([POSES[:-1, :3, 3], POSES[1:, :3, 3]], axis=1)
        markers = line_markers(end, "odom", segs, "trajectory")
        w.write("/markers", "visualization_msgs/msg/MarkerArray", markers, end)


def _read(path: Path) -> list[tuple[str, str, int, Any]]:
    with AnyReader([path], default_typestore=ros2_typestore()) as reader:
        return [
            (c.topic, c.msgtype, t, reader.deserialize(raw, c.msgtype))
            for c, t, raw in reader.messages()
        ]


def _check(path: Path) -> None:
    msgs = _read(path)
    assert {topic: msgtype for topic, msgtype, _, _ in msgs} == EXPECTED_TYPES
    counts: dict[str, int] = {}
    for topic, _, _, _ in msgs:
        counts[topic] = counts.get(topic, 0) + 1
    assert counts == {
        "/lidar/points": N_CLOUDS,
        "/odom": N_CLOUDS,
        "/tf": N_CLOUDS,
        "/path": 1,
        "/markers": 1,
    }
    clouds = [(t, m) for topic, _, t, m in msgs if topic == "/lidar/points"]
    assert [t for t, _ in clouds] == STAMPS.tolist()
    for i, (_, msg) in enumerate(clouds):
        assert msg.header.frame_id == "lidar"
        assert header_stamp_ns(msg) == STAMPS[i]
        np.testing.assert_array_equal(decode_pointcloud2(msg).xyz, CLOUDS[i])
    odoms = [m for topic, _, _, m in msgs if topic == "/odom"]
    for i, odom in enumerate(odoms):
        assert (odom.header.frame_id, odom.child_frame_id) == ("odom", "base")
        p = odom.pose.pose.position
        np.testing.assert_allclose([p.x, p.y, p.z], POSES[i, :3, 3])
    tfs = [m for topic, _, _, m in msgs if topic == "/tf"]
    assert tfs[2].transforms[0].child_frame_id == "base"
    t = tfs[2].transforms[0].transform.translation
    np.testing.assert_allclose([t.x, t.y, t.z], POSES[2, :3, 3])
    (path_msg,) = [m for topic, _, _, m in msgs if topic == "/path"]
    got = [[p.pose.position.x, p.pose.position.y, p.pose.position.z] for p in path_msg.poses]
    np.testing.assert_allclose(got, POSES[:, :3, 3])
    (markers,) = [m for topic, _, _, m in msgs if topic == "/markers"]
    assert len(markers.markers[0].points) == 2 * (N_CLOUDS - 1)


CASES = [(fmt, None) for fmt in LOG_FORMATS] + [
    ("mcap", "lz4"),
    ("mcap", "none"),
    ("ros2-sqlite3", "zstd-message"),
    ("ros2-sqlite3", "zstd-file"),
    ("ros2-mcap", "zstd-storage"),
    ("ros2-mcap", "zstd-message"),
    ("ros1", "lz4"),
    ("ros1", "bz2"),
]


@pytest.mark.parametrize(("fmt", "compression"), CASES)
def test_roundtrip(tmp_path: Path, fmt: str, compression: str | None) -> None:
    path = _target(tmp_path, fmt)
    _write(path, fmt, compression=compression)
    assert [p.name for p in tmp_path.iterdir()] == [path.name]
    _check(path)


def test_ros2_bag_layout(tmp_path: Path) -> None:
    for fmt, suffix in (("ros2-sqlite3", ".db3"), ("ros2-mcap", ".mcap")):
        path = tmp_path / f"bag_{suffix[1:]}"
        _write(path, fmt)
        assert sorted(p.name for p in path.iterdir()) == sorted(
            ["metadata.yaml", f"{path.name}{suffix}"]
        )
        with Bag2Reader(path) as reader:
            assert reader.message_count == 3 * N_CLOUDS + 2


@pytest.mark.parametrize("compression", ["lz4", "bz2", None])
def test_ros1_multi_chunk_and_ros1_definitions(tmp_path: Path, compression: str | None) -> None:
    path = tmp_path / "multi.bag"
    _write(path, "ros1", compression=compression, chunk_threshold=2000)
    with Bag1Reader(path) as reader:
        assert len(reader.chunk_infos) > 3
        conns = {c.topic: c for c in reader.connections}
    noetic = get_typestore(Stores.ROS1_NOETIC)
    for msgtype in (PC2, ODOM, "nav_msgs/msg/Path"):
        topic = next(t for t, m in EXPECTED_TYPES.items() if m == msgtype)
        assert conns[topic].digest == noetic.generate_msgdef(msgtype)[1]
        assert "uint32 seq" in conns[topic].msgdef.data
    _check(path)


@pytest.mark.parametrize("fmt", LOG_FORMATS)
def test_exception_leaves_nothing(tmp_path: Path, fmt: str) -> None:
    path = _target(tmp_path, fmt)
    with pytest.raises(RuntimeError, match="boom"), LogWriter(path, fmt) as w:
        w.write("/odom", ODOM, odometry_message(T0, "odom", "base", POSES[0]), T0)
        assert not path.exists()
        raise RuntimeError("boom")
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize("fmt", LOG_FORMATS)
def test_overwrite(tmp_path: Path, fmt: str) -> None:
    path = _target(tmp_path, fmt)
    _write(path, fmt)
    with pytest.raises(OutputError, match="exists already"):
        LogWriter(path, fmt)
    assert sorted(p.name for p in tmp_path.iterdir()) == [path.name]
    with LogWriter(path, fmt, overwrite=True) as w:
        w.write("/odom", ODOM, odometry_message(T0, "odom", "base", POSES[0]), T0)
    assert [(topic, t) for topic, _, t, _ in _read(path)] == [("/odom", T0)]
    assert sorted(p.name for p in tmp_path.iterdir()) == [path.name]


def test_topic_type_conflict(tmp_path: Path) -> None:
    with LogWriter(tmp_path / "a.bag", "ros1") as w:
        w.write("/odom", ODOM, odometry_message(T0, "odom", "base", POSES[0]), T0)
        with pytest.raises(OutputError, match="already carries"):
            w.write("/odom", PC2, encode_pointcloud2(CLOUDS[0], stamp_ns=T0, frame_id="l"), T0)


def test_bad_arguments(tmp_path: Path) -> None:
    with pytest.raises(OutputError, match="unknown log format"):
        LogWriter(tmp_path / "x", "rosbag3")
    with pytest.raises(OutputError, match="compression"):
        LogWriter(tmp_path / "x.bag", "ros1", compression="zstd")
    with pytest.raises(OutputError, match=r"\.bag suffix"):
        LogWriter(tmp_path / "x.bin", "ros1")
    with pytest.raises(OutputError, match="does not exist"):
        LogWriter(tmp_path / "no" / "bag", "ros2-sqlite3")
    assert set(COMPRESSIONS) == set(LOG_FORMATS)
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize("fmt", LOG_FORMATS)
def test_dropped_writer_leaves_nothing(tmp_path: Path, fmt: str) -> None:
    w = LogWriter(_target(tmp_path, fmt), fmt)
    w.write("/odom", ODOM, odometry_message(T0, "odom", "base", POSES[0]), T0)
    del w
    assert list(tmp_path.iterdir()) == []


def test_mcap_chunk_threshold(tmp_path: Path) -> None:
    path = tmp_path / "chunks.mcap"
    _write(path, "mcap", chunk_threshold=2000)
    with path.open("rb") as f:
        summary = make_reader(f).get_summary()
    assert summary is not None
    assert len(summary.chunk_indexes) > 3
    _check(path)
