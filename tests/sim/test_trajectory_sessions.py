"""Tests for simulator trajectories, session splitting and drifting odometry."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from scipy.spatial import cKDTree

from gmld_logs.errors import ConfigError, LogReadError
from gmld_logs.geometry import se3
from gmld_logs.sim.odometry import (
    DriftModel,
    relative_drift,
    relative_rotation_drift,
    simulate_odometry,
)
from gmld_logs.sim.sessions import (
    overlap_graph_connected,
    session_overlaps,
    split_sessions,
)
from gmld_logs.sim.trajectory import (
    Trajectory,
    load_kitti_poses,
    load_pose_file,
    load_tum,
    procedural_road_network,
    resample_by_distance,
    resample_by_time,
    road_polylines,
    write_kitti_poses,
    write_tum,
)

KITTI = Path(__file__).resolve().parents[2].parent / "shared" / "data" / "kitti"


@pytest.fixture(scope="module")
def kitti00() -> Trajectory:
    poses, times = KITTI / "KITTI_00_gt.txt", KITTI / "KITTI_00_gt_times.txt"
    if not (poses.is_file() and times.is_file()):
        pytest.skip(f"KITTI 00 ground truth not present in {KITTI}")
    return load_kitti_poses(poses, times)


@pytest.fixture(scope="module")
def network() -> Trajectory:
    return procedural_road_network(3)


def _straight(n: int, step_m: float = 1.0) -> Trajectory:
    T = np.tile(np.eye(4), (n, 1, 1))
    T[:, 0, 3] = np.arange(n) * step_m
    return Trajectory(np.arange(n, dtype=np.int64) * 100_000_000, T, "line")


def _heading_deg(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return np.degrees(np.abs(np.angle(np.exp(1j * (a - b)))))


def _revisits(traj: Trajectory, radius_m: float = 3.0, gap_m: float = 200.0) -> np.ndarray:
    """Heading differences (deg) of pose pairs within ``radius_m`` but ``gap_m`` of path apart."""
    s = traj.distances()
    pairs = cKDTree(traj.positions[:, :2]).query_pairs(radius_m, output_type="ndarray")
    pairs = pairs[np.abs(s[pairs[:, 0]] - s[pairs[:, 1]]) >= gap_m]
    return _heading_deg(traj.yaw[pairs[:, 0]], traj.yaw[pairs[:, 1]])


# ---------------------------------------------------------------------------------- loaders


def test_kitti00_converts_to_a_forward_driving_z_up_base(kitti00: Trajectory) -> None:
    assert len(kitti00) == 4541
    assert kitti00.length_m == pytest.approx(3724.0, rel=0.05)
    np.testing.assert_allclose(kitti00.T_world_base[0], np.eye(4), atol=1e-6)
    # times from the times file (about 10 Hz), not the fallback rate
    assert kitti00.stamps_ns[1] == 103_735_900
    assert np.median(np.diff(kitti00.stamps_ns)) == pytest.approx(1.036e8, rel=0.01)
    extent = np.ptp(kitti00.positions, axis=0)
    assert extent[2] < 0.1 * min(extent[0], extent[1])  # planar in x/y, z is up
    rel = se3.inverse(kitti00.T_world_base[:-1]) @ kitti00.T_world_base[1:]
    moving = np.linalg.norm(rel[:, :3, 3], axis=1) > 0.1
    step = rel[moving, :3, 3]
    assert np.mean(step[:, 0] > 0.95 * np.linalg.norm(step, axis=1)) > 0.99  # along base +x
    # base z stays close to world up
    assert np.all(kitti00.T_world_base[:, 2, 2] > 0.99)


def test_kitti_without_times_uses_10_hz(tmp_path: Path, network: Trajectory) -> None:
    path = tmp_path / "poses.txt"
    write_kitti_poses(network, path)
    traj = load_kitti_poses(path)
    np.testing.assert_array_equal(traj.stamps_ns, np.arange(len(network)) * 100_000_000)


def test_tum_and_kitti_round_trip(tmp_path: Path, network: Trajectory) -> None:
    traj = Trajectory(network.stamps_ns + 1_700_000_000_123_456_789, network.T_world_base, "x")
    tum, kitti, times = tmp_path / "a.tum", tmp_path / "a.txt", tmp_path / "a_times.txt"
    write_tum(traj, tum)
    write_kitti_poses(traj, kitti, times)
    for loaded in (load_tum(tum), load_pose_file(tum), load_pose_file(kitti, times)):
        np.testing.assert_array_equal(loaded.stamps_ns, traj.stamps_ns)
        np.testing.assert_allclose(loaded.T_world_base, traj.T_world_base, atol=1e-9)
    # KITTI files hold camera poses: driving along base +x is along camera +z
    write_kitti_poses(_straight(20), kitti)
    last = np.array(kitti.read_text().splitlines()[-1].split(), dtype=float)
    np.testing.assert_allclose(last[[3, 7, 11]], [0.0, 0.0, 19.0], atol=1e-12)


@pytest.mark.parametrize(
    ("text", "lineno", "what"),
    [
        ("# t x y z qx qy qz qw\n0 0 0 0 0 0 0 1\n1 0 0 0 0 0 1\n", 3, "7 values"),
        ("0 0 0 0 0 0 0 1\n1 0 0 zero 0 0 0 1\n", 2, "'zero' is not a number"),
        ("0 0 0 0 0 0 0 1\n1 0 0 0 0 0 0 0\n", 2, "zero quaternion"),
        ("0 0 0 0 0 0 0 1\n0 1 0 0 0 0 0 1\n", 2, "not after"),
        ("0 0 0 0 0 0 0 1\n1 nan 0 0 0 0 0 1\n", 2, "NaN"),
    ],
)
def test_bad_tum_lines_name_file_and_line(
    tmp_path: Path, text: str, lineno: int, what: str
) -> None:
    path = tmp_path / "bad.tum"
    path.write_text(text)
    with pytest.raises(LogReadError, match=rf"bad\.tum:{lineno}: .*{what}.*; "):
        load_pose_file(path)


def test_bad_kitti_lines_name_file_and_line(tmp_path: Path) -> None:
    good = "1 0 0 0 0 1 0 0 0 0 1 0"
    path = tmp_path / "bad.txt"
    path.write_text(f"{good}\n{good}\n2 0 0 0 0 1 0 0 0 0 1 0\n")
    with pytest.raises(LogReadError, match=r"bad\.txt:3: the 3x3 block is not a rotation"):
        load_kitti_poses(path)
    path.write_text(f"{good}\n{good} 5\n")
    with pytest.raises(LogReadError, match=r"bad\.txt:2: 13 values"):
        load_kitti_poses(path)
    times = tmp_path / "times.txt"
    path.write_text(f"{good}\n{good}\n")
    times.write_text("0.0\n")
    with pytest.raises(LogReadError, match=r"times\.txt: 1 times for 2 poses"):
        load_kitti_poses(path, times)
    path.write_text("1 2 3 4 5\n")
    with pytest.raises(LogReadError, match=r"bad\.txt:1: 5 values, expected 8 .* or 12"):
        load_pose_file(path)
    with pytest.raises(LogReadError, match="file not found"):
        load_pose_file(tmp_path / "missing.txt")


# ------------------------------------------------------------------------ procedural drives


def test_procedural_network_is_deterministic(network: Trajectory) -> None:
    again = procedural_road_network(3)
    np.testing.assert_array_equal(again.stamps_ns, network.stamps_ns)
    np.testing.assert_array_equal(again.T_world_base, network.T_world_base)
    other = procedural_road_network(4)
    assert len(other) != len(network) or not np.allclose(other.positions, network.positions)


def test_procedural_network_drives_smoothly_at_city_speed(network: Trajectory) -> None:
    assert 2500 < network.length_m < 4000
    dt = np.diff(network.stamps_ns) / 1e9
    np.testing.assert_allclose(dt, 0.1)
    steps = np.linalg.norm(np.diff(network.positions, axis=0), axis=1)
    speed = steps / dt
    assert speed.min() > 7.5 and speed.max() < 12.5
    yaw = np.unwrap(network.yaw)
    assert np.max(np.abs(np.diff(yaw)) / steps) < 1 / 8.0  # turn radius >= 8 m
    # the base heads where it goes
    rel = se3.inverse(network.T_world_base[:-1]) @ network.T_world_base[1:]
    assert np.all(rel[:, 0, 3] > 0.99 * steps)


def test_procedural_network_revisits_both_ways(network: Trajectory) -> None:
    dh = _revisits(network)
    assert np.any(dh < 30)  # same direction, much later
    assert np.any(dh > 150)  # opposite direction


def test_resample_by_distance_spaces_poses_along_the_path(network: Trajectory) -> None:
    keys = resample_by_distance(network, 1.5)
    spacing = np.linalg.norm(np.diff(keys.positions, axis=0), axis=1)
    assert np.median(spacing) == pytest.approx(1.5, rel=0.01)
    assert spacing.max() < 1.5 + 1e-6
    assert len(keys) == pytest.approx(network.length_m / 1.5, abs=2)
    assert np.all(np.diff(keys.stamps_ns) > 0)
    back = se3.interpolate(network.stamps_ns, network.T_world_base, keys.stamps_ns)
    np.testing.assert_allclose(keys.T_world_base, back, atol=1e-6)
    scans = resample_by_time(keys, 10.0)
    assert np.all(np.diff(scans.stamps_ns) == 100_000_000)
    with pytest.raises(ConfigError):
        resample_by_distance(network, 0.0)


def test_road_polylines_follow_the_drive(network: Trajectory) -> None:
    (line,) = road_polylines(network, spacing_m=1.0)
    dist, _ = cKDTree(line).query(network.positions[:, :2])
    assert dist.max() < 0.55
    assert np.linalg.norm(np.diff(line, axis=0), axis=1).max() <= 1.0 + 1e-6
    # a jump in the path splits the centre line
    T = network.T_world_base.copy()
    T[len(T) // 2 :, 0, 3] += 500.0
    assert len(road_polylines(Trajectory(network.stamps_ns, T))) == 2


# ---------------------------------------------------------------------------------- sessions


def test_split_sessions_overlap_reverse_and_shift_lanes(network: Trajectory) -> None:
    plans = split_sessions(network, 4, seed=1)
    assert [p.name for p in plans] == [f"session_{k}" for k in range(4)]
    covered = np.unique(np.concatenate([p.indices for p in plans]))
    np.testing.assert_array_equal(covered, np.arange(len(network)))
    overlaps = session_overlaps(plans, radius_m=5.0)
    assert overlap_graph_connected(overlaps)
    for k in range(4):
        assert max(overlaps[k, j] for j in range(4) if j != k) > 0
    assert any(p.reversed for p in plans) and not plans[0].reversed
    assert session_overlaps(plans, opposite=True).sum() > 0  # shared road driven both ways
    assert plans[0].lateral_offset_m == 0.0
    assert all(1.5 <= abs(p.lateral_offset_m) <= 3.5 for p in plans[1:])
    for plan in plans:
        flip, shift = np.eye(4), np.eye(4)
        if plan.reversed:
            flip[0, 0] = flip[1, 1] = -1.0
            assert np.all(np.diff(plan.indices) < 0)
        shift[1, 3] = plan.lateral_offset_m
        expect = flip @ shift
        local = se3.inverse(network.T_world_base[plan.indices]) @ plan.trajectory.T_world_base
        np.testing.assert_allclose(local, np.broadcast_to(expect, local.shape), atol=1e-9)
        # each session still drives forward along its base +x
        rel = se3.inverse(plan.trajectory.T_world_base[:-1]) @ plan.trajectory.T_world_base[1:]
        assert np.all(rel[:, 0, 3] > 0)
        assert np.all(np.diff(plan.trajectory.stamps_ns) > 0)
    again = split_sessions(network, 4, seed=1)
    for a, b in zip(plans, again, strict=True):
        np.testing.assert_array_equal(a.trajectory.T_world_base, b.trajectory.T_world_base)


def test_split_sessions_without_reversal_or_offset(network: Trajectory) -> None:
    plans = split_sessions(network, 3, seed=0, reverse_some=False, lateral_offset_m=(0.0, 0.0))
    assert not any(p.reversed for p in plans)
    assert all(p.lateral_offset_m == 0.0 for p in plans)
    assert overlap_graph_connected(session_overlaps(plans, radius_m=1.0))


def test_overlap_graph_connected_detects_islands() -> None:
    chain = np.array([[5, 2, 0], [0, 5, 3], [0, 0, 5]])
    assert overlap_graph_connected(chain)
    island = np.array([[5, 2, 0], [2, 5, 0], [0, 0, 5]])
    assert not overlap_graph_connected(island)


def test_split_sessions_rejects_impossible_settings(network: Trajectory) -> None:
    with pytest.raises(ConfigError, match="too short"):
        split_sessions(network, 200, seed=0)
    with pytest.raises(ConfigError, match="overlap_m"):
        split_sessions(network, 3, seed=0, overlap_m=0.0)
    with pytest.raises(ConfigError, match="n_sessions"):
        split_sessions(network, 0, seed=0)


# ---------------------------------------------------------------------------------- odometry


def test_odometry_starts_at_identity_with_honest_covariances(network: Trajectory) -> None:
    model = DriftModel()
    odo = simulate_odometry(network.T_world_base, model, np.random.default_rng(0))
    n = len(network)
    assert odo.T_odom_base.shape == (n, 4, 4)
    assert odo.T_rel.shape == (n - 1, 4, 4) and odo.covariance.shape == (n - 1, 6, 6)
    np.testing.assert_array_equal(odo.T_odom_base[0], np.eye(4))
    # covariances match the drawn noise: whitened noise is standard normal per axis
    sigma = np.sqrt(np.diagonal(odo.covariance, axis1=1, axis2=2))
    z = odo.noise / sigma
    np.testing.assert_allclose(z.std(axis=0), 1.0, atol=0.05)
    assert sigma[:, 5].mean() > 3 * sigma[:, 3].mean()  # yaw drifts most
    gt_step = se3.inverse(network.T_world_base[:-1]) @ network.T_world_base[1:]
    noise_t = (se3.inverse(gt_step) @ odo.T_rel)[:, :3, 3]
    np.testing.assert_allclose(noise_t, odo.noise[:, :3], atol=1e-12)
    again = simulate_odometry(network.T_world_base, model, np.random.default_rng(0))
    np.testing.assert_array_equal(again.T_odom_base, odo.T_odom_base)


def test_noiseless_odometry_reproduces_relative_motion(network: Trajectory) -> None:
    moved = se3.inverse(network.T_world_base[0]) @ network.T_world_base
    odo = simulate_odometry(network.T_world_base, DriftModel.noiseless(), np.random.default_rng(0))
    gt_step = se3.inverse(network.T_world_base[:-1]) @ network.T_world_base[1:]
    np.testing.assert_array_equal(odo.T_rel, gt_step)
    np.testing.assert_allclose(odo.T_odom_base, moved, atol=1e-8)
    assert relative_drift(network.T_world_base, odo.T_odom_base) < 1e-9


def test_drift_matches_configuration_on_a_straight_drive() -> None:
    line = _straight(3001).T_world_base
    for target in (0.005, 0.01):
        model = DriftModel.for_relative_drift(target)
        assert model.predicted_relative_drift() == pytest.approx(target, rel=1e-3)
        measured = [
            relative_drift(
                line, simulate_odometry(line, model, np.random.default_rng(s)).T_odom_base
            )
            for s in range(6)
        ]
        assert 0.8 * target < np.mean(measured) < 1.2 * target


def test_default_drift_is_that_of_good_lidar_odometry(kitti00: Trajectory) -> None:
    T = kitti00.T_world_base
    runs = [simulate_odometry(T, DriftModel(), np.random.default_rng(s)) for s in range(6)]
    t_err = np.mean([relative_drift(T, r.T_odom_base) for r in runs])
    r_err = np.mean([relative_rotation_drift(T, r.T_odom_base) for r in runs])
    assert 0.005 < t_err < 0.01  # 0.5-1 % of distance
    assert 0.001 < r_err < 0.005  # deg / m
    # the odometry frame is the session's own: the first pose is identity, not the GT pose
    np.testing.assert_array_equal(runs[0].T_odom_base[0], np.eye(4))


def test_relative_drift_needs_a_long_enough_drive() -> None:
    line = _straight(50).T_world_base
    with pytest.raises(ConfigError, match="shorter than every segment"):
        relative_drift(line, line)
    assert relative_drift(line, line, 20.0) == 0.0
