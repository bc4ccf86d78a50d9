"""Ingest of small generated logs: every format, pose pairing, frames, faults, topics, edges."""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any

import numpy as np
import polars as pl
import pytest
from scipy.spatial.transform import Rotation, Slerp

from gmld_logs.errors import LogContentError, OutputError
from gmld_logs.ingest.options import IngestOptions
from gmld_logs.ingest.session import ingest_log
from gmld_logs.io.g2o import PoseGraph, write_g2o
from gmld_logs.io.log_writer import LOG_FORMATS
from gmld_logs.io.mcap_writer import Ros2McapWriter
from gmld_logs.io.messages import odometry_message
from gmld_logs.io.pointcloud2 import encode_pointcloud2
from gmld_logs.io.typestore import ros2_typestore
from tests.ingest.synthetic_logs import (
    ODOM,
    PC2,
    PERIOD,
    T0,
    T_BASE_LIDAR,
    LogBuilder,
    apply,
    cloud,
    inv,
    log_path,
    make_T,
    odom_log,
    spd,
    trajectory,
)

TABLES = ("sessions", "keyframes", "edges", "tf")
# The documented default information: sigma 0.05 m and 0.5 deg (IngestOptions defaults).
DEFAULT_INFO = np.diag([1 / 0.05**2] * 3 + [(180 / (0.5 * np.pi)) ** 2] * 3)


def _read(work: Path, session: str = "sess") -> dict[str, pl.DataFrame]:
    return {t: pl.read_parquet(work / t / f"{session}.parquet") for t in TABLES}


def _mats(column: pl.Series, size: int = 4) -> np.ndarray:
    return np.asarray(column.to_list(), dtype=np.float64).reshape(-1, size, size)


def _points(cell: Any) -> np.ndarray:
    return np.asarray(cell, dtype=np.float32).reshape(-1, 3)


def _files(work: Path) -> list[Path]:
    return sorted(p for p in work.rglob("*") if p.is_file())


def _ingest(tmp_path: Path, builder: LogBuilder, fmt: str = "mcap", **options: Any) -> Path:
    path = builder.write(log_path(tmp_path, fmt), fmt)
    work = tmp_path / "work"
    ingest_log(path, work, IngestOptions(**options))
    return work


# --- every format ------------------------------------------------------------------------------

FORMAT_CASES = [(fmt, None) for fmt in LOG_FORMATS] + [("ros1", "lz4"), ("ros1", "bz2")]


@pytest.mark.parametrize(("fmt", "compression"), FORMAT_CASES)
def test_every_format_odometry_tf_static_and_sensor_clouds(
    tmp_path: Path, fmt: str, compression: str | None
) -> None:
    log = odom_log(np.random.default_rng(1), n=8)
    path = log.builder.write(log_path(tmp_path, fmt), fmt, compression)
    work = tmp_path / "work"
    progress: list[tuple[int, int]] = []
    result = ingest_log(path, work, progress=lambda i, n: progress.append((i, n)))
    assert result.session == "sess"
    assert progress[-1] == (8, 8)
    t = _read(work)

    s = t["sessions"].row(0, named=True)
    assert s["format"] == {"ros2-sqlite3": "ros2", "ros2-mcap": "ros2"}.get(fmt, fmt)
    assert (s["points_topic"], s["pose_topic"]) == ("/lidar/points", "/odom")
    assert s["pose_type"] == "nav_msgs/msg/Odometry"
    assert s["tf_topics"] == ["/tf_static"]
    assert (s["odom_frame"], s["body_frame"], s["sensor_frame"]) == ("odom", "base_link", "lidar")
    assert s["registered_clouds"] is False
    np.testing.assert_allclose(np.reshape(s["T_body_sensor"], (4, 4)), T_BASE_LIDAR, atol=1e-12)
    assert (s["clouds_read"], s["keyframes"], s["exact_poses"]) == (8, 8, 8)
    assert s["interpolated_poses"] == s["skipped_no_pose"] == s["skipped_undecodable"] == 0
    assert s["skipped_empty"] == s["skipped_by_selection"] == s["nonfinite_points_dropped"] == 0
    assert s["pose_messages"] == 8
    assert s["edges_source"] == "odometry"

    kf = t["keyframes"]
    assert kf["keyframe"].to_list() == list(range(8))
    assert kf["stamp_ns"].to_list() == log.stamps.tolist()
    assert set(kf["sensor_frame"].to_list()) == {"lidar"}
    T = _mats(kf["T_odom_sensor"])
    np.testing.assert_allclose(T, log.T_odom_base @ T_BASE_LIDAR, atol=1e-9)
    assert kf["num_points"].to_list() == [150] * 8
    for k, (pts, inten) in enumerate(kf.select("points", "intensity").iter_rows()):
        np.testing.assert_array_equal(_points(pts), log.clouds[k])
        np.testing.assert_array_equal(np.asarray(inten, dtype=np.float32), log.intensities[k])

    tf = t["tf"]
    assert tf.height == 1
    row = tf.row(0, named=True)
    assert (row["parent_frame"], row["child_frame"], row["is_static"]) == (
        "base_link",
        "lidar",
        True,
    )
    assert row["stamp_ns"] == int(log.stamps[0]) - 1
    np.testing.assert_allclose(np.reshape(row["T_parent_child"], (4, 4)), T_BASE_LIDAR, atol=1e-12)

    edges = t["edges"]
    assert edges["from_keyframe"].to_list() == list(range(7))
    assert edges["to_keyframe"].to_list() == list(range(1, 8))
    assert set(edges["source"].to_list()) == {"odometry"}
    T_sensor = log.T_odom_base @ T_BASE_LIDAR
    expect = np.stack([inv(T_sensor[i]) @ T_sensor[i + 1] for i in range(7)])
    np.testing.assert_allclose(_mats(edges["T_from_to"]), expect, atol=1e-9)
    info = _mats(edges["information"], 6)
    for i in range(7):  # edge i -> i+1 takes the covariance of keyframe i+1's message
        cov = log.covariances[i + 1]
        if cov is None:
            np.testing.assert_allclose(info[i], DEFAULT_INFO, rtol=1e-12)
        else:
            np.testing.assert_allclose(info[i], np.linalg.inv(cov), rtol=1e-8, atol=1e-6)
            assert np.all(np.linalg.eigvalsh(info[i]) > 0)
    assert any("3 of 7 edges use the default information" in n for n in s["notes"])


def test_default_information_follows_the_sigma_options(tmp_path: Path) -> None:
    log = odom_log(np.random.default_rng(2), n=3)
    for k in range(3):
        log.covariances[k] = None
    log.builder = LogBuilder()
    log.builder.static_tf(T0 - 1)
    for k, s in enumerate(log.stamps.tolist()):
        log.builder.odometry("/odom", s, log.T_odom_base[k])
        log.builder.cloud("/lidar/points", log.clouds[k], s, "lidar")
    work = _ingest(tmp_path, log.builder, sigma_translation=0.2, sigma_rotation_deg=2.0)
    t = _read(work)
    info = _mats(t["edges"]["information"], 6)
    expect = np.diag([25.0] * 3 + [(180 / (2.0 * np.pi)) ** 2] * 3)
    np.testing.assert_allclose(info, np.stack([expect, expect]), rtol=1e-12)
    assert t["keyframes"]["intensity"].to_list() == [None, None, None]


@pytest.mark.parametrize(
    ("batch_keyframes", "write_keyframes", "groups"),
    [
        (1, 32, [1] * 7),  # the default: one keyframe a row group, all in one write
        (1, 2, [1] * 7),  # several writes of two keyframes each
        (3, 2, [3, 3, 1]),  # buffering rounds up to whole row groups
    ],
)
def test_keyframe_row_groups_follow_batch_keyframes(
    tmp_path: Path,
    monkeypatch: pytest.MonkeyPatch,
    batch_keyframes: int,
    write_keyframes: int,
    groups: list[int],
) -> None:
    import pyarrow.parquet as pq

    import gmld_logs.ingest.session as session_module

    monkeypatch.setattr(session_module, "WRITE_KEYFRAMES", write_keyframes)
    log = odom_log(np.random.default_rng(4), n=7)
    work = _ingest(tmp_path, log.builder, batch_keyframes=batch_keyframes)
    meta = pq.ParquetFile(work / "keyframes" / "sess.parquet").metadata
    assert [meta.row_group(g).num_rows for g in range(meta.num_row_groups)] == groups
    kf = _read(work)["keyframes"]
    assert kf["keyframe"].to_list() == list(range(7))
    for k in range(7):
        np.testing.assert_array_equal(_points(kf["points"][k]), log.clouds[k])


# --- interpolation ----------------------------------------------------------------------------


def test_interpolated_poses_are_slerp_and_linear(tmp_path: Path) -> None:
    rng = np.random.default_rng(3)
    n = 20
    pose_stamps = T0 + np.arange(n, dtype=np.int64) * PERIOD
    T = trajectory(n, rng, step=0.8, turn=0.3)
    keep = np.ones(n, bool)
    keep[[10, 11, 16]] = False  # gaps of 0.3 s (poses 9 and 12) and 0.2 s (poses 15 and 17)
    b = LogBuilder()
    b.static_tf(T0 - 5)
    for k in np.flatnonzero(keep).tolist():
        b.odometry("/odom", int(pose_stamps[k]), T[k])
    offsets = {  # cloud stamp -> expected (status, bracket index or None)
        T0 + 2 * PERIOD: ("exact", 2),
        T0 + 3 * PERIOD + 37_000_000: ("interp", 3),
        T0 + 5 * PERIOD + 1: ("interp", 5),
        T0 + 7 * PERIOD + 99_999_999: ("interp", 7),
        T0 + 9 * PERIOD: ("exact", 9),
        T0 + 10 * PERIOD + 50_000_000: ("none", None),  # 150 ms from both bracketing poses
        T0 + 14 * PERIOD + 50_000_000: ("interp", 14),
        T0 + 15 * PERIOD + 30_000_000: ("none", None),  # the next pose is 170 ms away
        T0 + 16 * PERIOD + 70_000_000: ("none", None),  # the previous pose is 170 ms away
        T0 - 10_000_000: ("none", None),  # before the first pose
        T0 + (n - 1) * PERIOD + 10_000_000: ("none", None),  # after the last pose
    }
    clouds = {}
    for stamp in sorted(offsets):
        xyz, _ = cloud(rng, 100)
        clouds[stamp] = xyz
        b.cloud("/lidar/points", xyz, stamp, "lidar")
    work = _ingest(tmp_path, b)
    t = _read(work)
    s = t["sessions"].row(0, named=True)
    assert (s["exact_poses"], s["interpolated_poses"], s["skipped_no_pose"]) == (2, 4, 5)
    assert s["keyframes"] == 6
    assert s["clouds_read"] == 11
    kf = t["keyframes"]
    kept = sorted(st for st, (status, _) in offsets.items() if status != "none")
    assert kf["stamp_ns"].to_list() == kept
    got = _mats(kf["T_odom_sensor"])
    for j, stamp in enumerate(kept):
        status, k = offsets[stamp]
        assert k is not None
        if status == "exact":
            T_base = T[k]
        else:
            s0, s1 = int(pose_stamps[k]), int(pose_stamps[k + 1])
            a = (stamp - s0) / (s1 - s0)
            slerp = Slerp([0.0, 1.0], Rotation.from_matrix(T[k : k + 2, :3, :3]))
            T_base = np.eye(4)
            T_base[:3, :3] = slerp([a]).as_matrix()[0]
            T_base[:3, 3] = (1 - a) * T[k, :3, 3] + a * T[k + 1, :3, 3]
        np.testing.assert_allclose(got[j], T_base @ T_BASE_LIDAR, atol=1e-9)
        np.testing.assert_array_equal(_points(kf["points"][j]), clouds[stamp])

    # a wider tolerance bridges both gaps
    ingest_log(log_path(tmp_path, "mcap"), work, IngestOptions(pose_tolerance_s=0.2))
    s = _read(work)["sessions"].row(0, named=True)
    assert (s["exact_poses"], s["interpolated_poses"], s["skipped_no_pose"]) == (2, 7, 2)


def test_repeated_pose_stamps_keep_the_first(tmp_path: Path) -> None:
    rng = np.random.default_rng(23)
    T = trajectory(3, rng)
    b = LogBuilder()
    for k in range(3):
        b.pose("/pose", T0 + k * PERIOD, T[k])
    b.pose("/pose", T0 + PERIOD, make_T([0, 0, 1], [5, 5, 5]))  # a later repeat of stamp 1
    for k in range(3):
        b.cloud("/points", cloud(rng, 20)[0], T0 + k * PERIOD, "lidar")
    t = _read(_ingest(tmp_path, b))
    np.testing.assert_allclose(_mats(t["keyframes"]["T_odom_sensor"]), T, atol=1e-9)
    s = t["sessions"].row(0, named=True)
    assert s["pose_messages"] == 4
    assert "1 pose messages repeat a stamp; first kept" in s["notes"]


# --- registered clouds and other pose sources -------------------------------------------------


def _registered_log(rng: np.random.Generator, source: str, n: int = 6) -> tuple[LogBuilder, Any]:
    stamps = T0 + np.arange(n, dtype=np.int64) * PERIOD
    T = trajectory(n, rng)
    covs = [spd(rng) for _ in range(n)]
    b = LogBuilder()
    clouds = []
    for k, s in enumerate(stamps.tolist()):
        xyz, _ = cloud(rng, 120)
        clouds.append(xyz)
        b.cloud("/keyframes", apply(T[k], xyz), s, "odom")  # already registered, float64
        if source == "pose":
            b.pose("/pose", s, T[k])
        elif source == "pose_cov":
            b.pose_cov("/pose", s, T[k], covs[k])
        else:  # a growing path; earlier messages hold stale (pre-correction) poses
            stale = np.stack([make_T([0, 0, 0.05], [0.3, 0, 0]) @ T[i] for i in range(k + 1)])
            b.path("/path", stamps[: k + 1], T[: k + 1] if k == n - 1 else stale, s)
    return b, (stamps, T, covs, clouds)


@pytest.mark.parametrize("source", ["pose", "pose_cov", "path"])
def test_registered_clouds_are_brought_back_to_the_sensor_frame(
    tmp_path: Path, source: str
) -> None:
    b, (stamps, T, covs, clouds) = _registered_log(np.random.default_rng(4), source)
    work = _ingest(tmp_path, b)
    t = _read(work)
    s = t["sessions"].row(0, named=True)
    assert s["registered_clouds"] is True
    assert s["odom_frame"] == "odom"
    assert s["sensor_frame"] == "sensor"
    assert s["body_frame"] == ""
    assert s["pose_topic"] == ("/path" if source == "path" else "/pose")
    assert s["keyframes"] == s["exact_poses"] == 6
    assert s["pose_messages"] == 6
    kf = t["keyframes"]
    assert kf["stamp_ns"].to_list() == stamps.tolist()
    assert set(kf["sensor_frame"].to_list()) == {"sensor"}
    np.testing.assert_allclose(_mats(kf["T_odom_sensor"]), T, atol=1e-9)
    for k, pts in enumerate(kf["points"].to_list()):
        np.testing.assert_allclose(_points(pts), clouds[k], atol=1e-4)
    info = _mats(t["edges"]["information"], 6)
    for i in range(5):
        expect = np.linalg.inv(covs[i + 1]) if source == "pose_cov" else DEFAULT_INFO
        np.testing.assert_allclose(info[i], expect, rtol=1e-8, atol=1e-6)


def test_registered_clouds_take_the_sensor_frame_option(tmp_path: Path) -> None:
    b, (_, _, _, clouds) = _registered_log(np.random.default_rng(5), "pose", n=3)
    work = _ingest(tmp_path, b, sensor_frame="velodyne")
    t = _read(work)
    assert t["sessions"]["sensor_frame"].item() == "velodyne"
    assert set(t["keyframes"]["sensor_frame"].to_list()) == {"velodyne"}
    np.testing.assert_allclose(_points(t["keyframes"]["points"][2]), clouds[2], atol=1e-4)


def test_registered_clouds_with_odometry_of_base_link_use_the_extrinsic(tmp_path: Path) -> None:
    """Odometry gives base_link, clouds are in odom: the sensor is the lidar via --sensor-frame."""
    rng = np.random.default_rng(6)
    stamps = T0 + np.arange(4, dtype=np.int64) * PERIOD
    T = trajectory(4, rng)
    b = LogBuilder()
    b.static_tf(T0 - 1)
    clouds = []
    for k, s in enumerate(stamps.tolist()):
        b.odometry("/odom", s, T[k])
        xyz, _ = cloud(rng, 80)
        clouds.append(xyz)
        b.cloud("/kf", apply(T[k] @ T_BASE_LIDAR, xyz), s, "odom")
    work = _ingest(tmp_path, b, sensor_frame="lidar")
    t = _read(work)
    assert t["sessions"]["registered_clouds"].item() is True
    assert t["sessions"]["sensor_frame"].item() == "lidar"
    T_body_sensor = np.reshape(t["sessions"]["T_body_sensor"].item().to_list(), (4, 4))
    np.testing.assert_allclose(T_body_sensor, T_BASE_LIDAR, atol=1e-12)
    np.testing.assert_allclose(_mats(t["keyframes"]["T_odom_sensor"]), T @ T_BASE_LIDAR, atol=1e-9)
    for k, pts in enumerate(t["keyframes"]["points"].to_list()):
        np.testing.assert_allclose(_points(pts), clouds[k], atol=1e-4)


# --- per-message faults -----------------------------------------------------------------------


def _pose_track(b: LogBuilder, n: int, rng: np.random.Generator) -> np.ndarray:
    T = trajectory(n, rng)
    for k in range(n):
        b.pose("/pose", T0 + k * PERIOD, T[k])
    return T


def test_nonfinite_points_dropped_and_counted(tmp_path: Path) -> None:
    rng = np.random.default_rng(7)
    b = LogBuilder()
    _pose_track(b, 3, rng)
    expect_pts, expect_int, bad = [], [], 0
    for k in range(3):
        xyz, inten = cloud(rng, 4 * 50)
        xyz[rng.choice(200, 17 + k, replace=False), rng.integers(0, 3)] = np.nan
        xyz[rng.choice(200, 3, replace=False), 1] = np.inf
        xyz[5, 2] = -np.inf
        finite = np.isfinite(xyz).all(axis=1)
        bad += int((~finite).sum())
        expect_pts.append(xyz[finite])
        expect_int.append(inten[finite])
        b.cloud("/organized", xyz, T0 + k * PERIOD, "lidar", intensity=inten, height=4)
    work = _ingest(tmp_path, b)
    t = _read(work)
    s = t["sessions"].row(0, named=True)
    assert s["nonfinite_points_dropped"] == bad > 3 * 20
    kf = t["keyframes"]
    assert kf["num_points"].to_list() == [len(p) for p in expect_pts]
    for k, (pts, inten) in enumerate(kf.select("points", "intensity").iter_rows()):
        np.testing.assert_array_equal(_points(pts), expect_pts[k])
        np.testing.assert_array_equal(np.asarray(inten, np.float32), expect_int[k])


def _truncated(msg: Any) -> Any:
    return dataclasses.replace(msg, data=np.asarray(msg.data)[: msg.row_step * msg.height - 7])


def _without_z(msg: Any) -> Any:
    return dataclasses.replace(msg, fields=[f for f in msg.fields if f.name != "z"])


@pytest.mark.parametrize("corrupt", [_truncated, _without_z])
def test_empty_and_undecodable_clouds_skipped_and_counted(tmp_path: Path, corrupt: Any) -> None:
    rng = np.random.default_rng(8)
    b = LogBuilder()
    _pose_track(b, 7, rng)
    good = {}
    for k in range(7):
        stamp = T0 + k * PERIOD
        if k == 2:
            b.cloud("/points", np.zeros((0, 3), np.float32), stamp, "lidar")
        elif k == 6:  # no finite point at all
            b.cloud("/points", np.full((10, 3), np.nan, np.float32), stamp, "lidar", height=2)
        elif k == 4:
            xyz, _ = cloud(rng, 60)
            b.add(
                "/points",
                PC2,
                corrupt(encode_pointcloud2(xyz, stamp_ns=stamp, frame_id="l")),
                stamp,
            )
        else:
            good[stamp], _ = cloud(rng, 60)
            b.cloud("/points", good[stamp], stamp, "lidar")
    work = _ingest(tmp_path, b)
    t = _read(work)
    s = t["sessions"].row(0, named=True)
    assert (s["clouds_read"], s["keyframes"]) == (7, 4)
    assert (s["skipped_empty"], s["skipped_undecodable"], s["skipped_no_pose"]) == (2, 1, 0)
    assert sum(n.startswith("undecodable:") for n in s["notes"]) == 1
    kf = t["keyframes"]
    assert kf["stamp_ns"].to_list() == sorted(good)
    assert kf["keyframe"].to_list() == [0, 1, 2, 3]
    for stamp, pts in kf.select("stamp_ns", "points").iter_rows():
        np.testing.assert_array_equal(_points(pts), good[stamp])
    assert t["edges"].height == 3


def test_undecodable_messages_are_skipped_and_counted(tmp_path: Path) -> None:
    """Cut CDR bytes: one cloud and one pose message cannot be deserialised at all."""
    rng = np.random.default_rng(24)
    store = ros2_typestore()
    T = trajectory(5, rng)
    clouds = [cloud(rng, 40)[0] for _ in range(5)]
    path = tmp_path / "sess.mcap"
    with Ros2McapWriter(path) as w:
        for k in range(5):
            stamp = T0 + k * PERIOD
            odom = odometry_message(stamp, "odom", "lidar", T[k])
            data = bytes(store.serialize_cdr(odom, ODOM))
            w.write_raw("/odom", ODOM, data[:40] if k == 3 else data, stamp)
            msg = encode_pointcloud2(clouds[k], stamp_ns=stamp, frame_id="lidar")
            data = bytes(store.serialize_cdr(msg, PC2))
            w.write_raw("/points", PC2, data[: len(data) // 2] if k == 1 else data, stamp)
    work = tmp_path / "work"
    ingest_log(path, work)
    t = _read(work)
    s = t["sessions"].row(0, named=True)
    assert (s["clouds_read"], s["skipped_undecodable"], s["pose_undecodable"]) == (5, 1, 1)
    assert (s["pose_messages"], s["exact_poses"], s["interpolated_poses"]) == (4, 3, 1)
    assert any(n.startswith("undecodable: cloud at log time") for n in s["notes"])
    assert any("1 pose/tf messages undecodable" in n for n in s["notes"])
    kf = t["keyframes"]
    assert kf["stamp_ns"].to_list() == [T0 + k * PERIOD for k in (0, 2, 3, 4)]
    for j, k in enumerate((0, 2, 3, 4)):
        np.testing.assert_array_equal(_points(kf["points"][j]), clouds[k])


def test_ros1_frames_with_leading_slashes(tmp_path: Path) -> None:
    rng = np.random.default_rng(25)
    T = trajectory(4, rng)
    b = LogBuilder()
    b.static_tf(T0 - 1, parent="/base_link", child="/lidar")
    clouds = []
    for k in range(4):
        b.odometry("/odom", T0 + k * PERIOD, T[k], frame="/odom", child="/base_link")
        clouds.append(cloud(rng, 30)[0])
        b.cloud("/points", clouds[-1], T0 + k * PERIOD, "/lidar")
    t = _read(_ingest(tmp_path, b, fmt="ros1"))
    s = t["sessions"].row(0, named=True)
    assert (s["odom_frame"], s["body_frame"], s["sensor_frame"]) == ("odom", "base_link", "lidar")
    np.testing.assert_allclose(_mats(t["keyframes"]["T_odom_sensor"]), T @ T_BASE_LIDAR, atol=1e-9)
    assert t["tf"].select("parent_frame", "child_frame").row(0) == ("base_link", "lidar")


@pytest.mark.parametrize(
    ("dtype", "big_endian", "pad"),
    [(np.float64, False, 0), (np.float32, True, 0), (np.float32, False, 7), (np.float64, True, 3)],
)
def test_cloud_layouts(tmp_path: Path, dtype: Any, big_endian: bool, pad: int) -> None:
    rng = np.random.default_rng(9)
    b = LogBuilder()
    _pose_track(b, 3, rng)
    expect = []
    for k in range(3):
        xyz = rng.uniform(-20, 20, size=(90, 3)).astype(dtype)
        inten = rng.uniform(0, 100, size=90).astype(np.float32)
        expect.append((xyz.astype(np.float32), inten))
        b.cloud(
            "/points",
            xyz,
            T0 + k * PERIOD,
            "lidar",
            intensity=inten,
            big_endian=big_endian,
            pad_bytes=pad,
        )
    t = _read(_ingest(tmp_path, b))
    assert t["sessions"]["skipped_undecodable"].item() == 0
    for k, (pts, inten) in enumerate(t["keyframes"].select("points", "intensity").iter_rows()):
        np.testing.assert_array_equal(_points(pts), expect[k][0])
        np.testing.assert_array_equal(np.asarray(inten, np.float32), expect[k][1])


# --- keyframe selection -----------------------------------------------------------------------


def _greedy(T: np.ndarray, distance: float | None, angle_deg: float | None) -> list[int]:
    kept = [0]
    for k in range(1, len(T)):
        last = T[kept[-1]]
        moved = np.linalg.norm(T[k, :3, 3] - last[:3, 3])
        turned = np.rad2deg(
            (
                Rotation.from_matrix(last[:3, :3]).inv() * Rotation.from_matrix(T[k, :3, :3])
            ).magnitude()
        )
        if (distance is not None and moved > distance) or (
            angle_deg is not None and turned > angle_deg
        ):
            kept.append(k)
    return kept


@pytest.mark.parametrize(("distance", "angle"), [(0.5, None), (None, 6.0), (0.8, 8.0)])
def test_keyframe_selection_on_raw_scans(
    tmp_path: Path, distance: float | None, angle: float | None
) -> None:
    rng = np.random.default_rng(10)
    n = 30
    T = trajectory(n, rng, step=0.25, turn=0.05)
    b = LogBuilder()
    b.static_tf(T0 - 1)
    for k in range(n):
        b.odometry("/odom", T0 + k * PERIOD, T[k])
        b.cloud("/scan", cloud(rng, 50)[0], T0 + k * PERIOD, "lidar")
    expect = _greedy(T @ T_BASE_LIDAR, distance, angle)
    assert 2 < len(expect) < n - 2
    work = _ingest(tmp_path, b, keyframe_distance=distance, keyframe_angle=angle)
    t = _read(work)
    assert t["keyframes"]["stamp_ns"].to_list() == [T0 + k * PERIOD for k in expect]
    s = t["sessions"].row(0, named=True)
    assert (s["keyframes"], s["skipped_by_selection"]) == (len(expect), n - len(expect))
    assert t["edges"].height == len(expect) - 1
    sel = T[expect] @ T_BASE_LIDAR
    np.testing.assert_allclose(
        _mats(t["edges"]["T_from_to"]),
        np.stack([inv(sel[i]) @ sel[i + 1] for i in range(len(expect) - 1)]),
        atol=1e-9,
    )


# --- topics -----------------------------------------------------------------------------------


def _two_topic_log(rng: np.random.Generator, n_a: int, n_b: int, n_pose: int = 8) -> LogBuilder:
    b = LogBuilder()
    _pose_track(b, n_pose, rng)
    for k in range(n_a):
        b.cloud("/a", cloud(rng, 30)[0], T0 + k * PERIOD, "lidar")
    for k in range(n_b):
        b.cloud("/b", cloud(rng, 30)[0], T0 + k * PERIOD, "lidar")
    return b


def test_auto_detection_takes_the_busiest_cloud_topic(tmp_path: Path) -> None:
    b = _two_topic_log(np.random.default_rng(11), 5, 3)
    t = _read(_ingest(tmp_path, b))
    assert t["sessions"]["points_topic"].item() == "/a"
    assert t["keyframes"].height == 5


def test_equal_cloud_topics_are_ambiguous(tmp_path: Path) -> None:
    b = _two_topic_log(np.random.default_rng(12), 4, 4)
    with pytest.raises(LogContentError, match=r"/a .*/b .*--points-topic"):
        _ingest(tmp_path, b)
    work = tmp_path / "work2"
    ingest_log(log_path(tmp_path, "mcap"), work, IngestOptions(points_topic="/b"))
    assert _read(work)["sessions"]["points_topic"].item() == "/b"


def test_pose_topic_override_and_ambiguity(tmp_path: Path) -> None:
    rng = np.random.default_rng(13)
    b = _two_topic_log(rng, 4, 0, n_pose=4)
    T_alt = trajectory(4, rng)
    for k in range(4):
        b.pose("/pose_alt", T0 + k * PERIOD, T_alt[k])
    with pytest.raises(LogContentError, match=r"/pose .*/pose_alt .*--pose-topic"):
        _ingest(tmp_path, b)
    work = tmp_path / "w"
    ingest_log(log_path(tmp_path, "mcap"), work, IngestOptions(pose_topic="/pose_alt"))
    t = _read(work)
    assert t["sessions"]["pose_topic"].item() == "/pose_alt"
    np.testing.assert_allclose(_mats(t["keyframes"]["T_odom_sensor"]), T_alt, atol=1e-9)


@pytest.mark.parametrize(
    ("option", "match"),
    [
        ({"points_topic": "/nope"}, r"--points-topic /nope is not in the log"),
        ({"pose_topic": "/gone"}, r"--pose-topic /gone is not in the log"),
        ({"points_topic": "/pose"}, r"--points-topic /pose has type"),
    ],
)
def test_missing_override_topic_is_named(
    tmp_path: Path, option: dict[str, str], match: str
) -> None:
    b = _two_topic_log(np.random.default_rng(14), 3, 0)
    with pytest.raises(LogContentError, match=match):
        _ingest(tmp_path, b, **option)


def test_no_pose_topic(tmp_path: Path) -> None:
    b = LogBuilder()
    b.static_tf(T0)
    b.cloud("/points", cloud(np.random.default_rng(15), 10)[0], T0, "lidar")
    with pytest.raises(LogContentError, match=r"no pose .*messages"):
        _ingest(tmp_path, b, odometry="none")
    # by default a log without poses gets LiDAR odometry, which one cloud cannot give
    (tmp_path / "default").mkdir()
    with pytest.raises(LogContentError, match=r"/points: 1 scans, too few for LiDAR odometry"):
        _ingest(tmp_path / "default", b)


def test_no_cloud_topic(tmp_path: Path) -> None:
    b = LogBuilder()
    _pose_track(b, 3, np.random.default_rng(16))
    with pytest.raises(LogContentError, match=r"no sensor_msgs/PointCloud2 messages"):
        _ingest(tmp_path, b)


def test_missing_extrinsic_names_pose_frame(tmp_path: Path) -> None:
    rng = np.random.default_rng(17)
    b = LogBuilder()
    T = trajectory(3, rng)
    for k in range(3):
        b.odometry("/odom", T0 + k * PERIOD, T[k])
        b.cloud("/points", cloud(rng, 20)[0], T0 + k * PERIOD, "lidar")
    with pytest.raises(LogContentError, match=r"base_link.*lidar.*--pose-frame lidar"):
        _ingest(tmp_path, b)
    assert _files(tmp_path / "work") == []
    # the poses are the lidar's: no extrinsic needed
    work = tmp_path / "w2"
    ingest_log(log_path(tmp_path, "mcap"), work, IngestOptions(pose_frame="lidar"))
    t = _read(work)
    np.testing.assert_allclose(_mats(t["keyframes"]["T_odom_sensor"]), T, atol=1e-9)
    assert t["sessions"]["body_frame"].item() == "lidar"


# --- g2o pose graph ---------------------------------------------------------------------------


def _graph(rng: np.random.Generator, n: int) -> PoseGraph:
    ids = np.arange(n, dtype=np.int64) * 10 + 100  # non-contiguous ids
    poses = trajectory(n, rng)
    pairs = [(i, i + 1) for i in range(n - 1)] + [(0, n - 1), (1, n - 2)]
    T = np.stack([make_T(rng.normal(scale=0.1, size=3), rng.normal(size=3)) for _ in pairs])
    info = np.stack([np.linalg.inv(spd(rng)) for _ in pairs])
    return PoseGraph(
        vertex_ids=ids,
        poses=poses,
        edges_from=ids[[i for i, _ in pairs]],
        edges_to=ids[[j for _, j in pairs]],
        T_from_to=T,
        information=info,
    )


def test_pose_graph_from_g2o(tmp_path: Path) -> None:
    rng = np.random.default_rng(18)
    log = odom_log(rng, n=5)
    graph = _graph(rng, 5)
    g2o = tmp_path / "graph.g2o"
    write_g2o(g2o, graph)
    work = _ingest(tmp_path, log.builder, pose_graph=g2o)
    t = _read(work)
    edges = t["edges"]
    assert edges.height == 6
    assert edges["from_keyframe"].to_list() == [0, 1, 2, 3, 0, 1]
    assert edges["to_keyframe"].to_list() == [1, 2, 3, 4, 4, 3]
    assert set(edges["source"].to_list()) == {"g2o"}
    np.testing.assert_allclose(_mats(edges["T_from_to"]), graph.T_from_to, atol=1e-12)
    np.testing.assert_allclose(_mats(edges["information"], 6), graph.information, rtol=1e-9)
    assert t["sessions"]["edges_source"].item() == str(g2o)


def test_pose_graph_with_wrong_vertex_count(tmp_path: Path) -> None:
    rng = np.random.default_rng(19)
    log = odom_log(rng, n=5)
    g2o = tmp_path / "graph.g2o"
    write_g2o(g2o, _graph(rng, 4))
    with pytest.raises(LogContentError, match=r"4 vertices but the log gave 5 keyframes"):
        _ingest(tmp_path, log.builder, pose_graph=g2o)
    assert _files(tmp_path / "work") == []


# --- atomicity --------------------------------------------------------------------------------


def test_failed_ingest_leaves_no_table(tmp_path: Path) -> None:
    rng = np.random.default_rng(20)
    b = LogBuilder()
    _pose_track(b, 3, rng)
    for k in range(4):  # every cloud long after the last pose
        b.cloud("/points", cloud(rng, 20)[0], T0 + (10 + k) * PERIOD, "lidar")
    with pytest.raises(LogContentError, match=r"no keyframe could be made \(4 clouds .*4 without"):
        _ingest(tmp_path, b)
    work = tmp_path / "work"
    for table in TABLES:
        assert not (work / table / "sess.parquet").exists()
    assert _files(work) == []


def test_reingest_replaces_the_session_tables(tmp_path: Path) -> None:
    rng = np.random.default_rng(21)
    first = odom_log(rng, n=6)
    (tmp_path / "a").mkdir()
    work = _ingest(tmp_path / "a", first.builder)
    assert _read(work)["keyframes"].height == 6
    second = odom_log(rng, n=3)
    path = second.builder.write(tmp_path / "sess.mcap", "mcap")
    ingest_log(path, work)
    t = _read(work)
    assert t["keyframes"].height == 3
    assert t["edges"].height == 2
    assert t["sessions"]["source_path"].item() == str(path.absolute())
    np.testing.assert_array_equal(_points(t["keyframes"]["points"][0]), second.clouds[0])
    names = sorted(p.relative_to(work).as_posix() for p in _files(work))
    assert names == [
        "config/ingest-sess.json",
        "edges/sess.parquet",
        "keyframes/sess.parquet",
        "sessions/sess.parquet",
        "tf/sess.parquet",
    ]


@pytest.mark.parametrize("failing", ["edges", "tf", "sessions"])
def test_a_table_write_failure_leaves_no_table_of_the_session(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, failing: str
) -> None:
    import gmld_logs.ingest.session as session_mod

    real = session_mod.write_table

    def write_table(name: str, table: Any, path: Path) -> None:
        if name == failing:
            raise OutputError(f"{path}: disk full")
        real(name, table, path)

    rng = np.random.default_rng(22)
    old = odom_log(rng, n=4).builder.write(tmp_path / "old.mcap", "mcap")
    path = odom_log(rng, n=3).builder.write(log_path(tmp_path, "mcap"), "mcap")
    work = tmp_path / "work"
    ingest_log(old, work, session="sess")
    before = {p: p.read_bytes() for p in _files(work)}
    monkeypatch.setattr(session_mod, "write_table", write_table)
    with pytest.raises(OutputError, match="disk full"):
        ingest_log(path, work)  # a failed re-ingest keeps the old tables, whole
    assert {p: p.read_bytes() for p in _files(work)} == before
    fresh = tmp_path / "fresh"
    with pytest.raises(OutputError, match="disk full"):
        ingest_log(path, fresh)
    assert _files(fresh) == []
