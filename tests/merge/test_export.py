"""The outputs of ``gmld merge``: merged.mcap (read by mcap's ROS 2 decoder and by rosbags),
merged_poses.parquet, TUM files, merged.g2o, report.png, atomicity and ``with_inputs``.

Expected values are built here with scipy/numpy from a known synthetic merge result (two
connected sessions related by a known ``T_map_odom``, one unconnected session, three exact loop
closures), not with the code under test.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import numpy as np
import pyarrow as pa
import pytest
from mcap.reader import make_reader
from mcap_ros2.decoder import DecoderFactory
from PIL import Image
from rosbags.highlevel import AnyReader
from scipy.spatial.transform import Rotation

from gmld_logs.errors import OutputError, StageError
from gmld_logs.geometry.voxel import voxel_downsample
from gmld_logs.io.g2o import read_g2o
from gmld_logs.io.pointcloud2 import decode_pointcloud2
from gmld_logs.io.typestore import ros2_typestore
from gmld_logs.sim.trajectory import load_tum
from gmld_logs.stages.export import (
    MergedSession,
    VoxelAccumulator,
    ros_token,
    session_tokens,
    write_merged_outputs,
)
from gmld_logs.tables import read_table, table_schema, transforms_column
from tests.ingest.synthetic_logs import log_path, odom_log

T0 = 1_700_000_000_000_000_000
PERIOD = 100_000_000
N_KF = 10
VOXEL = 0.5
F64 = np.ndarray


def make_T(rotvec: Any, translation: Any) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = Rotation.from_rotvec(np.asarray(rotvec, dtype=np.float64)).as_matrix()
    T[:3, 3] = translation
    return T


def apply(T: np.ndarray, p: np.ndarray) -> np.ndarray:
    return np.asarray(p, dtype=np.float64) @ T[:3, :3].T + T[:3, 3]


def walk(n: int, rng: np.random.Generator) -> np.ndarray:
    out = np.empty((n, 4, 4))
    T = make_T(rng.normal(scale=0.2, size=3), rng.normal(size=3))
    for k in range(n):
        out[k] = T
        T = T @ make_T(rng.uniform(-0.2, 0.2, 3), [rng.uniform(1.0, 2.0), rng.normal(0, 0.2), 0])
    return out


T_MAP_ODOM_A = make_T([0.0, 0.0, 0.0], [0.0, 0.0, 0.0])
T_MAP_ODOM_B = make_T([0.05, -0.02, 1.1], [12.0, -4.0, 0.5])
LOOPS = [(2, 1), (5, 4), (8, 7)]


@dataclass
class Fixture:
    sessions: list[MergedSession]
    loop_closures: pa.Table
    edges: dict[str, pa.Table]
    clouds: dict[tuple[str, int], np.ndarray]

    def cloud_source(self, session: str) -> Iterator[tuple[int, np.ndarray]]:
        for (name, kf), pts in self.clouds.items():
            if name == session:
                yield kf, pts


def _session(
    name: str,
    n: int,
    T_map_odom: np.ndarray | None,
    rng: np.random.Generator,
    t_start: int,
    source: Path | None = None,
) -> MergedSession:
    T_odom = walk(n, rng)
    T_map = T_odom if T_map_odom is None else np.einsum("ij,njk->nik", T_map_odom, T_odom)
    return MergedSession(
        name=name,
        odom_frame="odom",
        sensor_frame="lidar",
        keyframes=np.arange(n, dtype=np.int64),
        stamps_ns=t_start + np.arange(n, dtype=np.int64) * PERIOD,
        T_map_sensor=T_map,
        T_odom_sensor=T_odom,
        connected=T_map_odom is not None,
        source_path=source,
    )


def _edges(s: MergedSession) -> pa.Table:
    n = len(s.keyframes)
    rel = np.linalg.inv(s.T_odom_sensor[:-1]) @ s.T_odom_sensor[1:]
    info = np.tile(np.diag([100.0, 100.0, 100.0, 400.0, 400.0, 400.0]), (n - 1, 1, 1))
    return pa.table(
        {
            "session": [s.name] * (n - 1),
            "from_keyframe": pa.array(np.arange(n - 1), pa.int32()),
            "to_keyframe": pa.array(np.arange(1, n), pa.int32()),
            "T_from_to": transforms_column(rel),
            "information": pa.FixedSizeListArray.from_arrays(pa.array(info.reshape(-1)), 36),
            "source": ["odometry"] * (n - 1),
        },
        schema=table_schema("edges"),
    )


def _loop_closures(a: MergedSession, b: MergedSession, pairs: list[tuple[int, int]]) -> pa.Table:
    ka = np.array([p[0] for p in pairs])
    kb = np.array([p[1] for p in pairs])
    T = np.linalg.inv(a.T_map_sensor[ka]) @ b.T_map_sensor[kb]
    info = np.stack([np.diag([50.0 + k, 60, 70, 800, 900, 1000]) for k in range(len(pairs))])
    info[:, 0, 1] = info[:, 1, 0] = 3.0
    m = len(pairs)
    return pa.table(
        {
            "session_a": [a.name] * m,
            "keyframe_a": pa.array(ka, pa.int32()),
            "stamp_ns_a": pa.array(a.stamps_ns[ka]),
            "session_b": [b.name] * m,
            "keyframe_b": pa.array(kb, pa.int32()),
            "stamp_ns_b": pa.array(b.stamps_ns[kb]),
            "T_a_b": transforms_column(T.reshape(-1, 4, 4)),
            "information": pa.FixedSizeListArray.from_arrays(pa.array(info.reshape(-1)), 36),
            "inter_scan_distance": pa.array(np.linspace(0.2, 0.4, m), pa.float32()),
            "inlier_ratio": pa.array(np.linspace(0.7, 0.9, m)),
            "gicp_error": pa.array(np.linspace(0.01, 0.03, m)),
            "weight": pa.array(np.ones(m)),
            "status": ["used"] * m,
        },
        schema=table_schema("loop_closures"),
    )


@pytest.fixture
def merge() -> Fixture:
    rng = np.random.default_rng(11)
    a = _session("a", N_KF, T_MAP_ODOM_A, rng, T0)
    b = _session("b", N_KF, T_MAP_ODOM_B, rng, T0 + 5 * PERIOD + 7)
    c = _session("c", 5, None, rng, T0 - 3 * PERIOD)
    clouds = {
        (s.name, k): rng.uniform(-4.0, 4.0, size=(40, 3)).astype(np.float32)
        for s in (a, b, c)
        for k in range(len(s.keyframes))
    }
    return Fixture(
        [a, b, c], _loop_closures(a, b, LOOPS), {s.name: _edges(s) for s in (a, b, c)}, clouds
    )


def _write(out: Path, m: Fixture, **kwargs: Any) -> dict[str, Path]:
    return write_merged_outputs(
        out, m.sessions, m.loop_closures, m.cloud_source, m.edges, map_voxel=VOXEL, **kwargs
    )


def _expected_map(m: Fixture) -> np.ndarray:
    pts = [
        apply(s.T_map_sensor[k], m.clouds[(s.name, k)])
        for s in m.sessions
        if s.connected
        for k in range(len(s.keyframes))
    ]
    (down,) = voxel_downsample(np.concatenate(pts), VOXEL)
    return down


def _sorted_rows(p: np.ndarray) -> np.ndarray:
    p = np.asarray(p, dtype=np.float64)
    return p[np.lexsort(p.T[::-1])]


def _pose_T(pose: Any) -> np.ndarray:
    p, q = pose.position, pose.orientation
    T = np.eye(4)
    T[:3, :3] = Rotation.from_quat([q.x, q.y, q.z, q.w]).as_matrix()
    T[:3, 3] = [p.x, p.y, p.z]
    return T


def _transform_T(tr: Any) -> np.ndarray:
    t, q = tr.translation, tr.rotation
    T = np.eye(4)
    T[:3, :3] = Rotation.from_quat([q.x, q.y, q.z, q.w]).as_matrix()
    T[:3, 3] = [t.x, t.y, t.z]
    return T


def _read_mcap(path: Path) -> dict[str, list[Any]]:
    out: dict[str, list[Any]] = {}
    with path.open("rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        assert reader.get_header().profile == "ros2"
        for _, channel, _, decoded in reader.iter_decoded_messages():
            out.setdefault(channel.topic, []).append(decoded)
    return out


def _read_rosbags(path: Path) -> tuple[dict[str, list[Any]], dict[str, str]]:
    msgs: dict[str, list[Any]] = {}
    types: dict[str, str] = {}
    with AnyReader([path], default_typestore=ros2_typestore()) as reader:
        for conn, _, raw in reader.messages():
            msgs.setdefault(conn.topic, []).append(reader.deserialize(raw, conn.msgtype))
            types[conn.topic] = conn.msgtype
    return msgs, types


def _bytes_cloud(msg: Any) -> Any:
    """mcap_ros2 gives ``data`` as bytes; the decoder wants a uint8 array."""
    return SimpleNamespace(
        fields=msg.fields,
        height=msg.height,
        width=msg.width,
        point_step=msg.point_step,
        row_step=msg.row_step,
        is_bigendian=msg.is_bigendian,
        data=np.frombuffer(msg.data, dtype=np.uint8),
    )


MERGED_TOPICS = {
    "/gmld/a/path": "nav_msgs/msg/Path",
    "/gmld/b/path": "nav_msgs/msg/Path",
    "/gmld/c/path": "nav_msgs/msg/Path",
    "/tf_static": "tf2_msgs/msg/TFMessage",
    "/gmld/loop_closures": "visualization_msgs/msg/MarkerArray",
    "/gmld/map": "sensor_msgs/msg/PointCloud2",
}


def test_outputs_listed_and_written(tmp_path: Path, merge: Fixture) -> None:
    files = _write(tmp_path / "out", merge)
    assert set(files) == {
        "merged.mcap",
        "merged_poses.parquet",
        "loop_closures.parquet",
        "merged.g2o",
        "report.png",
        "tum/a.tum",
        "tum/b.tum",
        "tum/c.tum",
    }
    assert all(p.is_file() for p in files.values())
    leftovers = [p.name for p in (tmp_path / "out").iterdir() if p.name.startswith(".")]
    assert leftovers == []


def test_mcap_with_mcap_ros2_decoder(tmp_path: Path, merge: Fixture) -> None:
    files = _write(tmp_path / "out", merge)
    msgs = _read_mcap(files["merged.mcap"])
    assert {t: len(v) for t, v in msgs.items()} == dict.fromkeys(MERGED_TOPICS, 1)
    a, b, c = merge.sessions

    for s in (a, b, c):
        (path,) = msgs[f"/gmld/{s.name}/path"]
        assert path.header.frame_id == ("map" if s.connected else "c/odom")
        stamps = [p.header.stamp.sec * 10**9 + p.header.stamp.nanosec for p in path.poses]
        assert stamps == s.stamps_ns.tolist()
        got = np.stack([_pose_T(p.pose) for p in path.poses])
        np.testing.assert_allclose(got, s.T_map_sensor, atol=1e-9)

    (tf,) = msgs["/tf_static"]
    frames = [(t.header.frame_id, t.child_frame_id) for t in tf.transforms]
    assert frames == [("map", "a/odom"), ("map", "b/odom")]  # none for unconnected c
    for t, s, truth in zip(tf.transforms, (a, b), (T_MAP_ODOM_A, T_MAP_ODOM_B), strict=True):
        T_map_odom = _transform_T(t.transform)
        np.testing.assert_allclose(T_map_odom, truth, atol=1e-9)
        composed = np.einsum("ij,njk->nik", T_map_odom, s.T_odom_sensor)
        np.testing.assert_allclose(composed, s.T_map_sensor, atol=1e-6)

    (markers,) = msgs["/gmld/loop_closures"]
    (marker,) = markers.markers
    assert (marker.type, marker.action, marker.header.frame_id) == (5, 0, "map")
    pts = np.array([[p.x, p.y, p.z] for p in marker.points])
    want = np.stack(
        [np.stack([a.T_map_sensor[i, :3, 3], b.T_map_sensor[j, :3, 3]]) for i, j in LOOPS]
    ).reshape(-1, 3)
    np.testing.assert_allclose(pts, want, atol=1e-9)

    (cloud,) = msgs["/gmld/map"]
    assert cloud.header.frame_id == "map"
    xyz = decode_pointcloud2(_bytes_cloud(cloud)).xyz
    want_map = _expected_map(merge)
    assert len(xyz) == len(want_map) > 100
    np.testing.assert_allclose(_sorted_rows(xyz), _sorted_rows(want_map), atol=1e-4)


def test_mcap_with_rosbags(tmp_path: Path, merge: Fixture) -> None:
    files = _write(tmp_path / "out", merge)
    msgs, types = _read_rosbags(files["merged.mcap"])
    assert types == MERGED_TOPICS
    assert {t: len(v) for t, v in msgs.items()} == dict.fromkeys(MERGED_TOPICS, 1)
    a, b, _ = merge.sessions
    tf = msgs["/tf_static"][0].transforms
    composed = np.einsum("ij,njk->nik", _transform_T(tf[1].transform), b.T_odom_sensor)
    np.testing.assert_allclose(composed, b.T_map_sensor, atol=1e-6)
    path = msgs["/gmld/a/path"][0]
    np.testing.assert_allclose(
        np.stack([_pose_T(p.pose) for p in path.poses]), a.T_map_sensor, atol=1e-9
    )
    cloud = decode_pointcloud2(msgs["/gmld/map"][0])
    assert len(cloud.xyz) == len(_expected_map(merge))


def test_merged_poses_table(tmp_path: Path, merge: Fixture) -> None:
    files = _write(tmp_path / "out", merge)
    table = read_table("merged_poses", files["merged_poses.parquet"])
    assert table.schema.names == [
        "session", "keyframe", "stamp_ns", "x", "y", "z", "qx", "qy", "qz", "qw", "connected"
    ]  # fmt: skip
    assert table.num_rows == 25
    for s in merge.sessions:
        rows = table.filter(pa.compute.equal(table["session"], s.name))
        assert rows["keyframe"].to_pylist() == s.keyframes.tolist()
        assert rows["stamp_ns"].to_pylist() == s.stamps_ns.tolist()
        assert set(rows["connected"].to_pylist()) == {s.connected}
        xyz = np.column_stack([rows[c].to_numpy() for c in "xyz"])
        np.testing.assert_allclose(xyz, s.T_map_sensor[:, :3, 3], atol=1e-12)
        q = np.column_stack([rows[c].to_numpy() for c in ("qx", "qy", "qz", "qw")])
        R = Rotation.from_quat(q).as_matrix()
        np.testing.assert_allclose(R, s.T_map_sensor[:, :3, :3], atol=1e-9)
    loops = read_table("loop_closures", files["loop_closures.parquet"])
    assert loops.equals(merge.loop_closures)


def test_tum_files(tmp_path: Path, merge: Fixture) -> None:
    files = _write(tmp_path / "out", merge)
    for s in merge.sessions:
        traj = load_tum(files[f"tum/{s.name}.tum"])
        assert traj.stamps_ns.tolist() == s.stamps_ns.tolist()
        np.testing.assert_allclose(traj.T_world_base, s.T_map_sensor, atol=1e-9)


def test_g2o(tmp_path: Path, merge: Fixture) -> None:
    files = _write(tmp_path / "out", merge)
    graph = read_g2o(files["merged.g2o"])
    a, b, c = merge.sessions
    ids = [*range(10), *range(1_000_000, 1_000_010), *range(2_000_000, 2_000_005)]
    assert graph.vertex_ids.tolist() == ids
    np.testing.assert_allclose(
        graph.poses, np.concatenate([a.T_map_sensor, b.T_map_sensor, c.T_map_sensor]), atol=1e-9
    )
    assert len(graph.edges_from) == 9 + 9 + 4 + 3
    # a and b are joined by loop closures, c is alone: one gauge per component.
    assert graph.fixed == frozenset({0, 2_000_000})
    loop = np.flatnonzero(graph.edges_from // 1_000_000 != graph.edges_to // 1_000_000)
    assert graph.edges_from[loop].tolist() == [i for i, _ in LOOPS]
    assert graph.edges_to[loop].tolist() == [1_000_000 + j for _, j in LOOPS]
    want = np.stack([np.linalg.inv(a.T_map_sensor[i]) @ b.T_map_sensor[j] for i, j in LOOPS])
    np.testing.assert_allclose(graph.T_from_to[loop], want, atol=1e-9)
    info = np.asarray(merge.loop_closures["information"].to_pylist()).reshape(-1, 6, 6)
    np.testing.assert_allclose(graph.information[loop], info, rtol=1e-12)
    odo = np.flatnonzero((graph.edges_from // 1_000_000 == 1) & (graph.edges_to // 1_000_000 == 1))
    assert graph.edges_to[odo].tolist() == list(range(1_000_001, 1_000_010))
    rel = np.linalg.inv(b.T_odom_sensor[:-1]) @ b.T_odom_sensor[1:]
    np.testing.assert_allclose(graph.T_from_to[odo], rel, atol=1e-9)
    assert files["merged.g2o"].read_text().startswith("# gmld merge")


def test_report_png(tmp_path: Path, merge: Fixture) -> None:
    files = _write(tmp_path / "out", merge)
    data = files["report.png"].read_bytes()
    assert data.startswith(b"\x89PNG\r\n\x1a\n")
    with Image.open(files["report.png"]) as img:
        img.verify()
    with Image.open(files["report.png"]) as img:
        rgb = np.asarray(img.convert("RGB")).astype(int)
    assert rgb.shape[0] > 500 and rgb.shape[1] > 500
    # loop-closure red (#d62728) and the light-grey map points are drawn
    red = (rgb[..., 0] > 190) & (rgb[..., 1] < 70) & (rgb[..., 2] < 70)
    grey = np.abs(rgb - 200).max(axis=-1) < 12
    assert red.sum() > 20
    assert grey.sum() > 200


def _snapshot(folder: Path) -> dict[str, bytes]:
    return {
        str(p.relative_to(folder)): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()
    }


def test_failure_leaves_no_partial_output(tmp_path: Path, merge: Fixture) -> None:
    def broken(session: str) -> Iterator[tuple[int, np.ndarray]]:
        yield 0, merge.clouds[(session, 0)]
        raise RuntimeError("cloud store went away")

    out = tmp_path / "out"
    with pytest.raises(RuntimeError, match="went away"):
        write_merged_outputs(out, merge.sessions, merge.loop_closures, broken, merge.edges)
    assert list(out.rglob("*")) == []  # no merged.mcap, no temp file, no staging folder

    # an earlier run's outputs survive a failed rerun untouched
    _write(out, merge)
    before = _snapshot(out)
    with pytest.raises(RuntimeError, match="went away"):
        write_merged_outputs(
            out, merge.sessions, merge.loop_closures, broken, merge.edges, overwrite=True
        )
    assert _snapshot(out) == before


def test_existing_outputs_need_overwrite(tmp_path: Path, merge: Fixture) -> None:
    out = tmp_path / "out"
    _write(out, merge)
    with pytest.raises(OutputError, match="exist already"):
        _write(out, merge)
    assert _write(out, merge, overwrite=True)["merged.mcap"].is_file()


def test_bad_loop_closures_refused(tmp_path: Path, merge: Fixture) -> None:
    a, b, _ = merge.sessions
    wrong_kf = _loop_closures(a, b, [(2, 1)]).set_column(
        4, "keyframe_b", pa.array([42], pa.int32())
    )
    with pytest.raises(StageError, match=r"session b: keyframes \[42\]"):
        write_merged_outputs(tmp_path / "o", merge.sessions, wrong_kf, merge.cloud_source)
    wrong_stamp = _loop_closures(a, b, [(2, 1)]).set_column(
        2, "stamp_ns_a", pa.array([123], pa.int64())
    )
    with pytest.raises(StageError, match="stamp_ns_a of session a"):
        write_merged_outputs(tmp_path / "o", merge.sessions, wrong_stamp, merge.cloud_source)
    assert not (tmp_path / "o").exists()


def test_map_odom_fit_and_residual() -> None:
    rng = np.random.default_rng(3)
    s = _session("x", 30, T_MAP_ODOM_B, rng, T0)
    np.testing.assert_allclose(s.T_map_odom, T_MAP_ODOM_B, atol=1e-9)
    assert s.map_odom_residual_m < 1e-9
    # optimised poses drift away from the odometry: the fit is a compromise, its residual shows
    bent = s.T_map_sensor.copy()
    bent[:, :3, 3] += np.linspace(0.0, 1.0, 30)[:, None] * [0.0, 1.0, 0.0]
    s2 = MergedSession("x", "odom", "lidar", s.keyframes, s.stamps_ns, bent, s.T_odom_sensor, True)
    assert s2.T_map_odom is not None
    assert abs(s2.T_map_odom[1, 3] - (T_MAP_ODOM_B[1, 3] + 0.5)) < 0.05
    assert 0.3 < s2.map_odom_residual_m < 0.7
    unconnected = MergedSession(
        "u", "odom", "lidar", s.keyframes, s.stamps_ns, s.T_odom_sensor, s.T_odom_sensor, False
    )
    assert unconnected.T_map_odom is None


def test_voxel_accumulator_matches_voxel_downsample() -> None:
    rng = np.random.default_rng(5)
    chunks = [rng.normal(scale=20.0, size=(3000, 3)) for _ in range(6)]
    acc = VoxelAccumulator(1.0)
    for chunk in chunks:
        acc.add(chunk)
    (want,) = voxel_downsample(np.concatenate(chunks), 1.0)
    assert len(acc) == len(want)
    np.testing.assert_allclose(_sorted_rows(acc.points()), _sorted_rows(want), atol=1e-4)
    with pytest.raises(ValueError, match="beyond"):
        VoxelAccumulator(0.01).add(np.array([[20_000.0, 0.0, 0.0]]))


def test_topic_tokens() -> None:
    assert ros_token("2024-05-drive.a") == "s_2024_05_drive_a"
    assert ros_token("forest__north") == "forest_north"
    rng = np.random.default_rng(0)
    sessions = [_session(n, 2, None, rng, T0) for n in ("x-1", "x_1", "y")]
    assert session_tokens(sessions) == ["x_1", "x_1_2", "y"]


@pytest.mark.parametrize("fmt", ["mcap", "ros1", "ros2-sqlite3", "ros2-mcap"])
def test_with_inputs_copies_channels(tmp_path: Path, fmt: str) -> None:
    rng = np.random.default_rng(21)
    log = odom_log(rng, n=4, points=25)
    source = log.builder.write(log_path(tmp_path, fmt, "a"), fmt)
    T_odom = log.T_odom_lidar
    s = MergedSession(
        "a", "odom", "lidar", np.arange(4), log.stamps, T_odom, T_odom, True, source_path=source
    )
    clouds = {k: log.clouds[k] for k in range(4)}
    empty_loops = table_schema("loop_closures").empty_table()
    files = write_merged_outputs(
        tmp_path / "out", [s], empty_loops, lambda _: clouds.items(), {}, with_inputs=True
    )
    msgs = _read_mcap(files["merged.mcap"])
    counts = {t: len(v) for t, v in msgs.items()}
    assert counts == {
        "/gmld/a/path": 1,
        "/tf_static": 1,
        "/gmld/loop_closures": 1,
        "/gmld/map": 1,
        "/inputs/a/odom": 4,
        "/inputs/a/lidar/points": 4,
        "/inputs/a/tf_static": 1,
    }
    for k, cloud in enumerate(msgs["/inputs/a/lidar/points"]):
        assert cloud.header.frame_id == "lidar"
        assert cloud.header.stamp.sec * 10**9 + cloud.header.stamp.nanosec == log.stamps[k]
        np.testing.assert_array_equal(decode_pointcloud2(_bytes_cloud(cloud)).xyz, log.clouds[k])
    odom = msgs["/inputs/a/odom"][2]
    np.testing.assert_allclose(_pose_T(odom.pose.pose), log.T_odom_base[2], atol=1e-12)
    assert not msgs["/gmld/loop_closures"][0].markers
    rb_msgs, rb_types = _read_rosbags(files["merged.mcap"])
    assert rb_types["/inputs/a/odom"] == "nav_msgs/msg/Odometry"
    assert len(rb_msgs["/inputs/a/lidar/points"]) == 4


def test_with_inputs_missing_log(tmp_path: Path, merge: Fixture) -> None:
    with pytest.raises(StageError, match="session a: its input log None is missing"):
        _write(tmp_path / "out", merge, with_inputs=True)
    assert list((tmp_path / "out").rglob("*")) == []
