"""Ingest of logs without a pose source: KISS-ICP LiDAR odometry, its refusals, real recordings.

The simulated log is ``gmld simulate``'s (10 Hz scans of an HDL-64E on a procedural drive) with its
odometry and tf left out; the simulator's ground truth is never given to ingest.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import polars as pl
import pytest
from scipy.spatial.transform import Rotation

from gmld_logs.cli.main import main
from gmld_logs.errors import ConfigError, LogContentError
from gmld_logs.ingest.lidar_odometry import KISS_ICP, ODOM_FRAME
from gmld_logs.ingest.options import IngestOptions
from gmld_logs.ingest.session import SessionResult, ingest_log
from gmld_logs.io.log_writer import LogWriter
from gmld_logs.io.pointcloud2 import encode_pointcloud2
from gmld_logs.sim.simulate import SimulateOptions, simulate
from tests.ingest.synthetic_logs import PC2, PERIOD, T0, LogBuilder, clouds_only, odom_log

TABLES = ("sessions", "keyframes", "edges")
# gmld simulate: 40 scans at 10 Hz of an HDL-64E, 37.8 m of a procedural drive (seed 3).
SIM = {
    "trajectory": "procedural",
    "procedural_length_m": 300,
    "sessions": 1,
    "max_keyframes": 40,
    "all_scans": True,
    "sensor": "hdl64",
    "seed": 3,
    "workers": 1,
}
# Stated bounds for that log, against the simulator's truth (measured on this log: 0.05 m, 0.19 deg
# and 0.05 m; seeds 0-3 of the same drive give 0.05-0.30 m, 0.07-0.19 deg and 0.04-0.16 m).
MAX_POSITION_ERROR_M = (
    0.35  # any scan's position, the first scan's frame held fixed (< 1 % of path)
)
MAX_ROTATION_ERROR_DEG = 0.5  # any scan's orientation
MAX_STEP_ERROR_M = 0.2  # any scan-to-scan motion

REAL = "real_scans"
# The real recordings: (file, figure the data README gives, what the scans say, tolerance).
# kitti_raw_b: the data README says "about 6.6 m"; the scans say 8.0 m: KISS-ICP gives 8.0 m and
# a direct GICP registration of the last scan to the first, from either length, fits best at
# 8.05 m (test_real_recording_agrees_with_a_direct_registration). See the report of issue 31.
REAL_CASES = [
    ("kitti_raw_a.mcap", 22, 17.0, 17.0, 1.0),
    ("kitti_raw_b.mcap", 39, 6.6, 8.0, 0.6),
]


def _read(work: Path, session: str) -> dict[str, pl.DataFrame]:
    return {t: pl.read_parquet(work / t / f"{session}.parquet") for t in TABLES}


def _mats(column: pl.Series, size: int = 4) -> np.ndarray:
    return np.asarray(column.to_list(), dtype=np.float64).reshape(-1, size, size)


def _length(T: np.ndarray) -> float:
    return float(np.linalg.norm(np.diff(T[:, :3, 3], axis=0), axis=1).sum())


@pytest.fixture(scope="module")
def simulated(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, np.ndarray, np.ndarray]:
    """A raw simulated log (clouds only) and the truth: stamps and sensor poses in the world."""
    root = tmp_path_factory.mktemp("raw-sim")
    (out,) = simulate(SimulateOptions(**SIM), root / "sim")  # type: ignore[arg-type]
    raw = clouds_only(out.log, root / "raw_drive.mcap")
    truth = pl.read_parquet(root / "sim" / "ground_truth" / "ground_truth.parquet").sort("stamp_ns")
    T = np.tile(np.eye(4), (truth.height, 1, 1))
    T[:, :3, 3] = truth.select("x", "y", "z").to_numpy()
    T[:, :3, :3] = Rotation.from_quat(truth.select("qx", "qy", "qz", "qw").to_numpy()).as_matrix()
    return raw, truth["stamp_ns"].to_numpy(), T


@pytest.fixture(scope="module")
def ingested(
    simulated: tuple[Path, np.ndarray, np.ndarray], tmp_path_factory: pytest.TempPathFactory
) -> tuple[Path, SessionResult, list[str]]:
    """The raw simulated log ingested with the default options (every scan a keyframe)."""
    work = tmp_path_factory.mktemp("raw-work")
    said: list[str] = []
    result = ingest_log(simulated[0], work, announce=said.append)
    return work, result, said


def test_raw_simulated_log_gets_kiss_icp_poses_close_to_the_truth(
    simulated: tuple[Path, np.ndarray, np.ndarray],
    ingested: tuple[Path, SessionResult, list[str]],
) -> None:
    _, stamps, T_world = simulated
    work, result, said = ingested
    assert len(said) == 1
    assert "/lidar/points" in said[0] and "no pose source" in said[0] and "KISS-ICP" in said[0]
    t = _read(work, "raw_drive")

    s = t["sessions"].row(0, named=True)
    assert s["pose_source"] == KISS_ICP == "lidar odometry (kiss-icp)"
    assert s["edges_source"] == KISS_ICP
    assert (s["pose_topic"], s["pose_type"], s["tf_topics"]) == ("", "", [])
    assert (s["odom_frame"], s["body_frame"], s["sensor_frame"]) == (ODOM_FRAME, "lidar", "lidar")
    assert (s["clouds_read"], s["keyframes"], s["exact_poses"]) == (40, 40, 40)
    assert s["pose_messages"] == 40
    assert any("KISS-ICP" in n and "ms a scan" in n for n in s["notes"]), s["notes"]
    assert result.notes == s["notes"]

    kf = t["keyframes"]
    assert kf["stamp_ns"].to_list() == stamps.tolist()
    T = _mats(kf["T_odom_sensor"])
    truth = np.linalg.inv(T_world[0]) @ T_world  # the truth in the first scan's sensor frame
    np.testing.assert_allclose(T[0], np.eye(4), atol=1e-9)  # the odometry starts at the origin
    position = np.linalg.norm(T[:, :3, 3] - truth[:, :3, 3], axis=1)
    assert position.max() < MAX_POSITION_ERROR_M, position
    turn = Rotation.from_matrix((np.linalg.inv(truth) @ T)[:, :3, :3]).magnitude()
    assert np.rad2deg(turn).max() < MAX_ROTATION_ERROR_DEG
    steps = np.linalg.inv(T[:-1]) @ T[1:]
    true_steps = np.linalg.inv(truth[:-1]) @ truth[1:]
    step_error = np.linalg.norm((np.linalg.inv(true_steps) @ steps)[:, :3, 3], axis=1)
    assert step_error.max() < MAX_STEP_ERROR_M, step_error
    assert abs(_length(T) - _length(truth)) < 0.02 * _length(truth)

    edges = t["edges"]
    assert edges.height == 39
    assert set(edges["source"].to_list()) == {"kiss-icp"}
    info = _mats(edges["information"], 6)
    sr = np.deg2rad(0.5)
    np.testing.assert_allclose(info[0], np.diag([0.05**-2] * 3 + [sr**-2] * 3))
    np.testing.assert_allclose(_mats(edges["T_from_to"]), steps, atol=1e-9)


def test_keyframes_from_lidar_odometry_are_selected_by_distance_and_angle(
    simulated: tuple[Path, np.ndarray, np.ndarray],
    ingested: tuple[Path, SessionResult, list[str]],
    tmp_path: Path,
) -> None:
    raw, _, _ = simulated
    every = ingested[0]
    all_T = _mats(pl.read_parquet(every / "keyframes" / "raw_drive.parquet")["T_odom_sensor"])
    work = tmp_path / "work"
    options = IngestOptions(
        keyframe_distance=2.0,
        keyframe_angle=10.0,
        lidar_odometry_sigma_translation=0.02,
        lidar_odometry_sigma_rotation_deg=0.2,
    )
    ingest_log(raw, work, options)
    t = _read(work, "raw_drive")
    s = t["sessions"].row(0, named=True)
    kf = t["keyframes"]
    assert s["keyframes"] + s["skipped_by_selection"] == 40
    assert 12 <= s["keyframes"] <= 19  # 37.8 m, a keyframe once 2 m are passed (0.97 m a scan)
    T = _mats(kf["T_odom_sensor"])
    steps = np.linalg.norm(np.diff(T[:, :3, 3], axis=0), axis=1)
    assert steps.min() > 2.0
    # the poses are the odometry's own at the kept scans: selection changes nothing else
    chosen = [int(k) for k in np.flatnonzero(np.isin(np.arange(40), _kept(all_T, T)))]
    np.testing.assert_allclose(all_T[chosen], T, atol=1e-6)
    info = _mats(t["edges"]["information"], 6)
    np.testing.assert_allclose(np.diag(info[0])[:3], [0.02**-2] * 3)
    np.testing.assert_allclose(np.diag(info[0])[3:], [np.deg2rad(0.2) ** -2] * 3)


def _kept(all_T: np.ndarray, kept: np.ndarray) -> list[int]:
    """Indices of ``all_T`` whose pose is one of ``kept``."""
    d = np.linalg.norm(all_T[:, None, :3, 3] - kept[None, :, :3, 3], axis=2)
    return [int(i) for i in np.argmin(d, axis=0)]


def test_cli_says_in_one_line_that_lidar_odometry_is_used(
    simulated: tuple[Path, np.ndarray, np.ndarray],
    tmp_path: Path,
    capsys: pytest.CaptureFixture[str],
) -> None:
    raw, _, _ = simulated
    capsys.readouterr()
    code = main(["ingest", str(raw), "-o", str(tmp_path / "work"), "--keyframe-distance", "4"])
    out, err = capsys.readouterr()
    assert code == 0, err
    lines = [line for line in out.splitlines() if "no pose source" in line]
    assert len(lines) == 1, out
    assert str(raw) in lines[0] and "/lidar/points" in lines[0] and "KISS-ICP" in lines[0]


def _write_clouds(path: Path, n: int, points: int = 2000) -> Path:
    rng = np.random.default_rng(7)
    with LogWriter(path, "mcap") as w:
        for k in range(n):
            xyz = rng.uniform(-20, 20, size=(points, 3)).astype(np.float32)
            stamp = T0 + k * PERIOD
            w.write(
                "/velodyne_points",
                PC2,
                encode_pointcloud2(xyz, stamp_ns=stamp, frame_id="velodyne"),
                stamp,
            )
    return path


def test_three_scans_are_refused_in_one_line_with_a_nonzero_exit(
    simulated: tuple[Path, np.ndarray, np.ndarray],
    tmp_path: Path,
    capsys: pytest.CaptureFixture[str],
) -> None:
    log = clouds_only(simulated[0], tmp_path / "short.mcap", keep=slice(0, 3))
    with pytest.raises(LogContentError, match=r"short.mcap: /lidar/points: 3 scans, too few"):
        ingest_log(log, tmp_path / "w0")
    capsys.readouterr()
    code = main(["ingest", str(log), "-o", str(tmp_path / "work")])
    out, err = capsys.readouterr()
    assert code == 2
    assert "Traceback" not in out + err
    (line,) = err.splitlines()
    assert line.startswith("gmld: error: ") and str(log) in line and "/lidar/points" in line
    assert "3 scans, too few for LiDAR odometry (at least 10" in line
    assert not list((tmp_path / "work").rglob("*.parquet"))
    # the minimum is an option
    ingest_log(log, tmp_path / "w1", IngestOptions(lidar_odometry_min_scans=3))
    assert (tmp_path / "w1" / "keyframes" / "short.parquet").is_file()


def test_scans_odometry_cannot_follow_are_refused(
    simulated: tuple[Path, np.ndarray, np.ndarray], tmp_path: Path
) -> None:
    raw, _, _ = simulated
    # scans with nothing in common: random points
    noise = _write_clouds(tmp_path / "noise.mcap", 12)
    with pytest.raises(LogContentError, match=r"noise.mcap: /velodyne_points: LiDAR odometry "
                       r"\(KISS-ICP\) cannot follow scan 1 .*too few correspondences"):  # fmt: skip
        ingest_log(noise, tmp_path / "w0")
    # a gap: one second of the drive (10 m) missing
    gap = tmp_path / "gap.mcap"
    _splice(raw, gap, [*range(15), *range(25, 40)])
    with pytest.raises(LogContentError, match=r"gap.mcap: /lidar/points: .*cannot follow scan 15"):
        ingest_log(gap, tmp_path / "w1")
    # too few points after the voxel filter
    with pytest.raises(LogContentError, match=r"points left after KISS-ICP's voxel filter"):
        ingest_log(raw, tmp_path / "w2", IngestOptions(lidar_odometry_voxel=20.0))
    assert not list((tmp_path / "w0").rglob("*.parquet"))
    assert not list((tmp_path / "w1").rglob("*.parquet"))


def _splice(log: Path, out: Path, keep: list[int]) -> None:
    """The clouds ``keep`` of ``log`` at their own stamps (a recording with a gap)."""
    from gmld_logs.io.formats import open_log

    with open_log(log) as source, LogWriter(out, "mcap") as w:
        raws = list(source.messages(["/lidar/points"]))
        for k in keep:
            w.write("/lidar/points", PC2, source.decode(raws[k]), raws[k].log_time_ns)


def test_odometry_modes(tmp_path: Path) -> None:
    log = odom_log(np.random.default_rng(3), n=4)
    path = log.builder.write(tmp_path / "sess.mcap", "mcap")
    ingest_log(path, tmp_path / "a")
    s = pl.read_parquet(tmp_path / "a" / "sessions" / "sess.parquet").row(0, named=True)
    assert (s["pose_source"], s["edges_source"]) == ("pose topic /odom", "odometry")
    # none: a log without poses is refused as before
    clouds = _write_clouds(tmp_path / "clouds.mcap", 12)
    with pytest.raises(LogContentError, match=r"no pose .*messages"):
        ingest_log(clouds, tmp_path / "b", IngestOptions(odometry="none"))
    # kiss-icp ignores the pose topic (here: random clouds it cannot follow, so it refuses them)
    with pytest.raises(LogContentError, match=r"sess.mcap: /lidar/points: 4 scans, too few"):
        ingest_log(path, tmp_path / "c", IngestOptions(odometry="kiss-icp"))
    with pytest.raises(ValueError, match=r"--pose-topic belongs to poses from a topic"):
        IngestOptions(odometry="kiss-icp", pose_topic="/odom")


def test_cli_odometry_flag_is_checked(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    clouds = _write_clouds(tmp_path / "clouds.mcap", 3)
    for argv, match in (
        (["--odometry", "icp"], "--odometry icp: input should be 'auto', 'kiss-icp' or 'none'"),
        (["--odometry", "kiss-icp", "--pose-topic", "/odom"], "--pose-topic belongs to poses"),
    ):
        capsys.readouterr()
        code = main(["ingest", str(clouds), "-o", str(tmp_path / "w"), *argv])
        _, err = capsys.readouterr()
        assert code == ConfigError.exit_code
        assert match in err, err


def test_moving_tf_without_a_pose_topic_is_not_silently_replaced(tmp_path: Path) -> None:
    from gmld_logs.io.messages import tf_message, transform_stamped

    b = LogBuilder()
    rng = np.random.default_rng(9)
    b.static_tf(T0 - 1)  # base_link -> lidar
    for k in range(12):
        stamp = T0 + k * PERIOD
        T = np.eye(4)
        T[0, 3] = 0.5 * k
        b.add("/tf", "tf2_msgs/msg/TFMessage", tf_message([transform_stamped(stamp, "odom",
              "base_link", T)]), stamp)  # fmt: skip
        b.cloud("/lidar/points", rng.uniform(-20, 20, (2000, 3)), stamp, "lidar")
    path = b.write(tmp_path / "tf_only.mcap", "mcap")
    with pytest.raises(
        LogContentError, match=r"/tf moves the clouds' frame lidar.*--odometry kiss"
    ):
        ingest_log(path, tmp_path / "w")


_REAL_WORK: dict[str, tuple[Path, np.ndarray]] = {}


def _real(shared_data: Path, name: str) -> Path:
    log = shared_data / REAL / name
    if not log.is_file():
        pytest.skip(f"{log} not found (real raw recordings of ../shared/data/{REAL})")
    return log


def _real_poses(log: Path, tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, np.ndarray]:
    """``(work directory, keyframe poses)`` of the real recording, ingested once per run."""
    if log.name not in _REAL_WORK:
        work = tmp_path_factory.mktemp("real")
        result = ingest_log(log, work)
        T = _mats(_read(work, result.session)["keyframes"]["T_odom_sensor"])
        _REAL_WORK[log.name] = (work / "sessions" / f"{result.session}.parquet", T)
    return _REAL_WORK[log.name]


@pytest.mark.parametrize(("name", "scans", "readme_m", "expected_m", "tolerance_m"), REAL_CASES)
def test_real_raw_recording(
    shared_data: Path,
    tmp_path_factory: pytest.TempPathFactory,
    name: str,
    scans: int,
    readme_m: float,
    expected_m: float,
    tolerance_m: float,
) -> None:
    log = _real(shared_data, name)
    sessions, T = _real_poses(log, tmp_path_factory)
    s = pl.read_parquet(sessions).row(0, named=True)
    assert s["pose_source"] == KISS_ICP
    assert (s["points_topic"], s["sensor_frame"]) == ("/velodyne_points", "velodyne")
    assert s["keyframes"] == len(T) == scans
    assert abs(_length(T) - expected_m) < tolerance_m, (_length(T), readme_m)
    # a straight road: the end lies ahead of the start, within a few decimetres of the path
    assert np.linalg.norm(T[-1, :3, 3]) > 0.97 * _length(T)


@pytest.mark.parametrize(("name", "scans", "readme_m", "expected_m", "tolerance_m"), REAL_CASES)
def test_real_recording_agrees_with_a_direct_registration(
    shared_data: Path,
    tmp_path_factory: pytest.TempPathFactory,
    name: str,
    scans: int,
    readme_m: float,
    expected_m: float,
    tolerance_m: float,
) -> None:
    """The last scan registered straight to the first by GICP (small_gicp), started once from
    the odometry's end pose and once from the data README's length along the same line: the
    better fit lies within 0.3 m of the odometry's end."""
    import small_gicp

    from gmld_logs.io.formats import open_log
    from gmld_logs.io.pointcloud2 import decode_pointcloud2

    log = _real(shared_data, name)
    _, T = _real_poses(log, tmp_path_factory)
    end = np.linalg.inv(T[0]) @ T[-1]
    with open_log(log) as source:
        raws = list(source.messages(["/velodyne_points"]))
        first, last = (
            np.asarray(decode_pointcloud2(source.decode(raws[i])).xyz, np.float64) for i in (0, -1)
        )
    fits = []
    for start_m in (float(np.linalg.norm(end[:3, 3])), readme_m):
        init = end.copy()
        init[:3, 3] *= start_m / np.linalg.norm(end[:3, 3])
        fit = small_gicp.align(
            first, last, init_T_target_source=init, registration_type="GICP",
            downsampling_resolution=0.3, max_correspondence_distance=1.0, num_threads=2,
        )  # fmt: skip
        fits.append((fit.error / max(fit.num_inliers, 1), fit.T_target_source))
    best = min(fits, key=lambda f: f[0])
    assert np.linalg.norm(best[1][:3, 3] - end[:3, 3]) < 0.3, [f[0] for f in fits]
