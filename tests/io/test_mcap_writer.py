"""Ros2McapWriter: files read back with rosbags and mcap's ROS 2 decoder; atomic output."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import numpy as np
import pytest
from mcap.reader import make_reader
from mcap_ros2.decoder import DecoderFactory
from rosbags.highlevel import AnyReader

from gmld_logs.errors import OutputError
from gmld_logs.geometry.se3 import from_translation_quaternion
from gmld_logs.io.channel_schemas import KNOWN_CHANNEL_TYPES, channel_schema
from gmld_logs.io.mcap_writer import Ros2McapWriter
from gmld_logs.io.messages import (
    line_markers,
    odometry_message,
    path_message,
    pose_stamped,
    pose_with_covariance_stamped,
    tf_message,
    transform_stamped,
)
from gmld_logs.io.pointcloud2 import decode_pointcloud2, encode_pointcloud2, header_stamp_ns
from gmld_logs.io.typestore import ros2_typestore

ROOT = Path(__file__).resolve().parents[2]
RNG = np.random.default_rng(7)
XYZ32 = RNG.normal(size=(12, 3)).astype(np.float32)
INTENSITY = RNG.uniform(0, 100, size=12).astype(np.float32)
XYZ64 = RNG.normal(size=(8, 3))
ORGANIZED = RNG.normal(size=(3 * 4, 3)).astype(np.float32)
POSES = from_translation_quaternion(
    RNG.normal(size=(5, 3)), np.tile([0.1, -0.2, 0.3, 0.9], (5, 1)) + RNG.normal(0, 0.01, (5, 4))
)
PATH_STAMPS = np.arange(5, dtype=np.int64) * 100_000_000 + 1_700_000_000_000_000_000
SEGMENTS = RNG.normal(size=(4, 2, 3))
COV = np.diag([0.1, 0.2, 0.3, 0.01, 0.02, 0.03])
T0 = 1_700_000_000_123_456_789


def _write_all(path: Path, **kwargs: Any) -> None:
    with Ros2McapWriter(path, **kwargs) as w:
        w.write(
            "/cloud32",
            "sensor_msgs/msg/PointCloud2",
            encode_pointcloud2(XYZ32, stamp_ns=T0, frame_id="lidar", intensity=INTENSITY),
            T0,
        )
        w.write(
            "/cloud64",
            "sensor_msgs/msg/PointCloud2",
            encode_pointcloud2(XYZ64, stamp_ns=T0 + 1, frame_id="lidar"),
            T0 + 1,
            publish_time_ns=T0 + 5,
        )
        w.write(
            "/organized",
            "sensor_msgs/msg/PointCloud2",
            encode_pointcloud2(ORGANIZED, stamp_ns=T0 + 2, frame_id="os", height=3),
            T0 + 2,
        )
        w.write(
            "/path", "nav_msgs/msg/Path", path_message(PATH_STAMPS, POSES, "map", T0 + 3), T0 + 3
        )
        tf = tf_message(
            [
                transform_stamped(T0 + 4, "map", "base", POSES[0]),
                transform_stamped(T0 + 4, "base", "lidar", POSES[1]),
            ]
        )
        w.write("/tf", "tf2_msgs/msg/TFMessage", tf, T0 + 4)
        markers = line_markers(
            T0 + 5, "map", SEGMENTS, "loops", color=(1.0, 0.5, 0.0, 1.0), width=0.2
        )
        w.write("/markers", "visualization_msgs/msg/MarkerArray", markers, T0 + 5)
        odom = odometry_message(T0 + 6, "odom", "base", POSES[2], COV)
        w.write("/odom", "nav_msgs/msg/Odometry", odom, T0 + 6)
        w.write(
            "/pose", "geometry_msgs/msg/PoseStamped", pose_stamped(T0 + 7, "map", POSES[3]), T0 + 7
        )
        pwc = pose_with_covariance_stamped(T0 + 8, "map", POSES[4], COV)
        w.write("/pose_cov", "geometry_msgs/msg/PoseWithCovarianceStamped", pwc, T0 + 8)


def _pose_T(pose: Any) -> np.ndarray:
    p, q = pose.position, pose.orientation
    return from_translation_quaternion(np.array([p.x, p.y, p.z]), np.array([q.x, q.y, q.z, q.w]))


def _transform_T(tr: Any) -> np.ndarray:
    t, q = tr.translation, tr.rotation
    return from_translation_quaternion(np.array([t.x, t.y, t.z]), np.array([q.x, q.y, q.z, q.w]))


def _stamp(stamp: Any) -> int:
    return int(stamp.sec) * 1_000_000_000 + int(stamp.nanosec)


def _check_messages(msgs: dict[str, Any]) -> None:
    """Shared value checks for messages decoded by either reader."""
    c32 = decode_pointcloud2(msgs["/cloud32"])
    assert c32.xyz.dtype == np.float32
    np.testing.assert_array_equal(c32.xyz, XYZ32)
    assert c32.intensity is not None
    np.testing.assert_array_equal(c32.intensity, INTENSITY)
    c64 = decode_pointcloud2(msgs["/cloud64"])
    assert c64.xyz.dtype == np.float64
    np.testing.assert_array_equal(c64.xyz, XYZ64)
    assert c64.intensity is None
    org = msgs["/organized"]
    assert (org.height, org.width) == (3, 4)
    np.testing.assert_array_equal(decode_pointcloud2(org).xyz, ORGANIZED)
    assert msgs["/cloud32"].header.frame_id == "lidar"
    assert header_stamp_ns(msgs["/cloud32"]) == T0

    path = msgs["/path"]
    assert path.header.frame_id == "map"
    assert header_stamp_ns(path) == T0 + 3
    assert [_stamp(p.header.stamp) for p in path.poses] == PATH_STAMPS.tolist()
    got = np.stack([_pose_T(p.pose) for p in path.poses])
    np.testing.assert_allclose(got, POSES, atol=1e-12)

    tf = msgs["/tf"].transforms
    assert [(t.header.frame_id, t.child_frame_id) for t in tf] == [
        ("map", "base"),
        ("base", "lidar"),
    ]
    np.testing.assert_allclose(_transform_T(tf[1].transform), POSES[1], atol=1e-12)
    assert _stamp(tf[0].header.stamp) == T0 + 4

    (marker,) = msgs["/markers"].markers
    assert (marker.type, marker.action, marker.ns) == (5, 0, "loops")
    assert marker.header.frame_id == "map"
    assert marker.scale.x == pytest.approx(0.2)
    assert (marker.color.r, marker.color.g, marker.color.a) == (1.0, 0.5, 1.0)
    pts = np.array([[p.x, p.y, p.z] for p in marker.points])
    np.testing.assert_array_equal(pts, SEGMENTS.reshape(-1, 3))

    odom = msgs["/odom"]
    assert (odom.header.frame_id, odom.child_frame_id) == ("odom", "base")
    np.testing.assert_allclose(_pose_T(odom.pose.pose), POSES[2], atol=1e-12)
    np.testing.assert_array_equal(np.asarray(odom.pose.covariance).reshape(6, 6), COV)
    np.testing.assert_allclose(_pose_T(msgs["/pose"].pose), POSES[3], atol=1e-12)
    pwc = msgs["/pose_cov"]
    np.testing.assert_allclose(_pose_T(pwc.pose.pose), POSES[4], atol=1e-12)
    np.testing.assert_array_equal(np.asarray(pwc.pose.covariance).reshape(6, 6), COV)


def _read_rosbags(path: Path) -> tuple[dict[str, Any], dict[str, str], dict[str, int]]:
    msgs, types, times = {}, {}, {}
    with AnyReader([path], default_typestore=ros2_typestore()) as reader:
        for conn, t, raw in reader.messages():
            msgs[conn.topic] = reader.deserialize(raw, conn.msgtype)
            types[conn.topic] = conn.msgtype
            times[conn.topic] = t
    return msgs, types, times


def _as_bytes_cloud(msg: Any) -> Any:
    """mcap_ros2 gives ``data`` as bytes; expose it as a uint8 array for the decoder."""
    return SimpleNamespace(
        fields=msg.fields,
        height=msg.height,
        width=msg.width,
        point_step=msg.point_step,
        row_step=msg.row_step,
        is_bigendian=msg.is_bigendian,
        data=np.frombuffer(msg.data, dtype=np.uint8),
        header=msg.header,
    )


@pytest.mark.parametrize("compression", ["zstd", "lz4", "none"])
def test_roundtrip_rosbags(tmp_path: Path, compression: Any) -> None:
    out = tmp_path / "out.mcap"
    _write_all(out, compression=compression)
    msgs, types, times = _read_rosbags(out)
    assert types["/cloud32"] == "sensor_msgs/msg/PointCloud2"
    assert types["/markers"] == "visualization_msgs/msg/MarkerArray"
    assert times["/cloud32"] == T0
    assert times["/pose_cov"] == T0 + 8
    _check_messages(msgs)


def test_roundtrip_mcap_ros2_decoder(tmp_path: Path) -> None:
    out = tmp_path / "out.mcap"
    _write_all(out)
    msgs: dict[str, Any] = {}
    with out.open("rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        assert reader.get_header().profile == "ros2"
        for schema, channel, message, decoded in reader.iter_decoded_messages():
            assert schema is not None
            assert schema.encoding == "ros2msg"
            assert channel.message_encoding == "cdr"
            msgs[channel.topic] = decoded
            if channel.topic == "/cloud64":
                assert message.publish_time == T0 + 5
                assert message.log_time == T0 + 1
        summary = reader.get_summary()
    assert summary is not None
    assert summary.statistics is not None
    assert summary.statistics.message_count == 9
    assert summary.statistics.channel_count == 9
    assert summary.statistics.schema_count == 7  # one per message type
    assert summary.chunk_indexes
    assert {c.compression for c in summary.chunk_indexes} == {"zstd"}
    assert {s.name for s in summary.schemas.values()} == set(KNOWN_CHANNEL_TYPES)
    for name in ("/cloud32", "/cloud64", "/organized"):
        msgs[name] = _as_bytes_cloud(msgs[name])
    _check_messages(msgs)


def test_schema_text_is_packaged_definition(tmp_path: Path) -> None:
    out = tmp_path / "out.mcap"
    _write_all(out)
    with out.open("rb") as f:
        summary = make_reader(f).get_summary()
    assert summary is not None
    for schema in summary.schemas.values():
        assert schema.data.decode() == channel_schema(schema.name)
        assert schema.data.decode() == ros2_typestore().generate_msgdef(schema.name, 2)[0]


def test_write_raw_copies_bytes_with_custom_schema(tmp_path: Path) -> None:
    store = ros2_typestore()
    msg = pose_stamped(T0, "map", POSES[0])
    raw = bytes(store.serialize_cdr(msg, "geometry_msgs/msg/PoseStamped"))
    custom = store.generate_msgdef("geometry_msgs/msg/PoseStamped", ros_version=2)[0]
    out = tmp_path / "copy.mcap"
    with Ros2McapWriter(out) as w:
        w.write_raw("/in/pose", "geometry_msgs/msg/PoseStamped", raw, T0, custom)
        w.write_raw("/in/pose", "geometry_msgs/msg/PoseStamped", raw, T0 + 1)
        w.register("/empty", "nav_msgs/msg/Path")
        assert w.topics == {
            "/in/pose": "geometry_msgs/msg/PoseStamped",
            "/empty": "nav_msgs/msg/Path",
        }
    with out.open("rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        decoded = [(m.log_time, m.data, d) for _, _, m, d in reader.iter_decoded_messages()]
    assert [t for t, _, _ in decoded] == [T0, T0 + 1]
    assert all(data == raw for _, data, _ in decoded)
    np.testing.assert_allclose(_pose_T(decoded[0][2].pose), POSES[0], atol=1e-12)


def test_topic_reused_with_other_type_is_refused(tmp_path: Path) -> None:
    out = tmp_path / "out.mcap"
    with Ros2McapWriter(out) as w:
        w.write("/p", "geometry_msgs/msg/PoseStamped", pose_stamped(T0, "map", POSES[0]), T0)
        with pytest.raises(OutputError, match="already carries"):
            w.write("/p", "nav_msgs/msg/Path", path_message(PATH_STAMPS, POSES, "map", T0), T0)
    assert out.exists()


def test_exception_inside_with_leaves_nothing(tmp_path: Path) -> None:
    out = tmp_path / "out.mcap"
    with pytest.raises(RuntimeError, match="boom"), Ros2McapWriter(out) as w:
        w.write("/p", "geometry_msgs/msg/PoseStamped", pose_stamped(T0, "map", POSES[0]), T0)
        assert list(tmp_path.iterdir())  # the temporary file exists while writing
        assert not out.exists()
        raise RuntimeError("boom")
    assert list(tmp_path.iterdir()) == []


def test_temp_file_is_hidden_sibling(tmp_path: Path) -> None:
    out = tmp_path / "out.mcap"
    with Ros2McapWriter(out):
        (tmp,) = tmp_path.iterdir()
        assert tmp.name.startswith(".out.mcap.tmp-")
    assert [p.name for p in tmp_path.iterdir()] == ["out.mcap"]


def test_overwrite_refused_unless_asked(tmp_path: Path) -> None:
    out = tmp_path / "out.mcap"
    out.write_bytes(b"keep me")
    with pytest.raises(OutputError, match="exists already"):
        Ros2McapWriter(out)
    assert out.read_bytes() == b"keep me"
    assert [p.name for p in tmp_path.iterdir()] == ["out.mcap"]
    with Ros2McapWriter(out, overwrite=True) as w:
        w.write("/p", "geometry_msgs/msg/PoseStamped", pose_stamped(T0, "map", POSES[0]), T0)
    assert out.read_bytes()[:8] == b"\x89MCAP0\r\n"


def test_bad_targets_are_output_errors(tmp_path: Path) -> None:
    with pytest.raises(OutputError, match="does not exist"):
        Ros2McapWriter(tmp_path / "missing" / "out.mcap")
    with pytest.raises(OutputError, match="is a directory"):
        Ros2McapWriter(tmp_path, overwrite=True)
    with pytest.raises(OutputError, match="compression"):
        Ros2McapWriter(tmp_path / "x.mcap", compression="gzip")  # type: ignore[arg-type]


def test_write_after_close_refused(tmp_path: Path) -> None:
    w = Ros2McapWriter(tmp_path / "out.mcap")
    w.close()
    with pytest.raises(OutputError, match="closed"):
        w.write("/p", "geometry_msgs/msg/PoseStamped", pose_stamped(T0, "map", POSES[0]), T0)


def test_unknown_schema_type() -> None:
    with pytest.raises(OutputError, match="known types"):
        channel_schema("sensor_msgs/msg/Image")


def test_schema_files_are_current() -> None:
    result = subprocess.run(
        [sys.executable, str(ROOT / "tools" / "gen_channel_schemas.py"), "--check"],
        capture_output=True,
        text=True,
        check=False,
    )
    assert result.returncode == 0, result.stderr


def test_schema_check_reports_stale(tmp_path: Path) -> None:
    (tmp_path / "nav_msgs__Path.msg").write_text("stale", encoding="utf-8")
    script = str(ROOT / "tools" / "gen_channel_schemas.py")
    result = subprocess.run(
        [sys.executable, script, "--check", "--out", str(tmp_path)],
        capture_output=True,
        text=True,
        check=False,
    )
    assert result.returncode == 1
    assert "nav_msgs__Path.msg" in result.stderr
