"""The optimize stage on a synthetic street: sessions with drifting odometry, loop closures, GT."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import gtsam
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
import small_gicp
from numpy.typing import NDArray
from pydantic import ValidationError
from scipy.spatial.transform import Rotation

from gmld_logs.errors import ConfigError, StageError
from gmld_logs.geometry.se3 import inverse
from gmld_logs.stages.optimize import (
    OptimizeConfig,
    candidate_pairs,
    gtsam_information,
    optimize,
    select_pairs,
)
from gmld_logs.stages.scan_factor import (
    Correspondences,
    GicpCloud,
    find_correspondences,
    gicp_error,
    gicp_expansion,
    gicp_linearize,
    gicp_quadratic,
    scan_matching_factor,
    whitened_system,
)
from gmld_logs.tables import (
    matrices_from_column,
    points_column,
    read_table,
    transforms_column,
    write_table,
)

F64 = NDArray[np.float64]
SENSOR_RANGE = 25.0
FAST = {"scan_voxel": 1.0, "overlap_voxel": 1.0, "n_k": 2, "overlap_candidates": 6}


def _plane(origin: F64, u: F64, v: F64, nu: int, nv: int, step: float) -> F64:
    a, b = np.meshgrid(np.arange(nu) * step, np.arange(nv) * step, indexing="ij")
    return origin + a.reshape(-1, 1) * u + b.reshape(-1, 1) * v


def _world(seed: int = 0) -> F64:
    """A street along x: ground, stepped facades at y = +-10 (steps every 12 m), boxes."""
    rng = np.random.default_rng(seed)
    step = 0.5
    ex, ey, ez = np.eye(3)
    parts = [_plane(np.array([-30.0, -12.0, 0.0]), ex, ey, 320, 48, step)]
    for side in (-1.0, 1.0):
        for x0 in np.arange(-30.0, 130.0, 12.0):
            y0 = side * (10.0 + (1.0 if (x0 // 12) % 2 else 0.0))
            parts.append(_plane(np.array([x0, y0, 0.0]), ex, ez, 24, 16, step))
            parts.append(_plane(np.array([x0, side * 10.0, 0.0]), side * ey, ez, 3, 16, step))
    for _ in range(24):
        c = np.array([rng.uniform(-25, 125), rng.choice([-6.5, 6.5]), 0.0])
        size = rng.uniform([1.0, 1.0, 1.0], [4.0, 2.0, 3.0])
        lo = c - size / 2
        lo[2] = 0.0
        nx, ny, nz = np.maximum((size / 0.3).astype(int), 2)
        for axis, n1, n2, u, v in ((0, ny, nz, ey, ez), (1, nx, nz, ex, ez), (2, nx, ny, ex, ey)):
            for top in (0.0, 1.0) if axis < 2 else (1.0,):
                origin = lo + top * size * np.eye(3)[axis]
                parts.append(_plane(origin, u * 0.3, v * 0.3, n1, n2, 1.0))
    return np.concatenate(parts)


def _pose(x: float, y: float, yaw: float, z: float = 1.8) -> F64:
    T = np.eye(4)
    T[:3, :3] = Rotation.from_euler("z", yaw).as_matrix()
    T[:3, 3] = (x, y, z)
    return T


def _perturb(T: F64, rot: F64, trans: F64) -> F64:
    D = np.eye(4)
    D[:3, :3] = Rotation.from_rotvec(rot).as_matrix()
    D[:3, 3] = trans
    return T @ D


@dataclass
class Session:
    name: str
    gt: F64  # (n, 4, 4) T_world_sensor
    odom: F64  # (n, 4, 4) T_odom_sensor


def _write_session(
    work: Path,
    world: F64,
    name: str,
    gt: F64,
    rng: np.random.Generator,
    yaw_bias: float,
    noise: float,
) -> Session:
    """Keyframes (points within range, sensor frame) and drifting odometry edges."""
    n = len(gt)
    rel_gt = inverse(gt[:-1]) @ gt[1:]
    rel = np.stack(
        [
            _perturb(
                r,
                np.array([0.0, 0.0, yaw_bias]) + rng.normal(0, noise * 0.1, 3),
                rng.normal(0, noise, 3),
            )
            for r in rel_gt
        ]
    )
    odom = np.zeros((n, 4, 4))
    odom[0] = np.eye(4)
    for k in range(1, n):
        odom[k] = odom[k - 1] @ rel[k - 1]
    clouds = []
    for T in gt:
        near = world[np.linalg.norm(world - T[:3, 3], axis=1) < SENSOR_RANGE]
        local = (near - T[:3, 3]) @ T[:3, :3]
        clouds.append((local + rng.normal(0, 0.01, local.shape)).astype(np.float32))
    keyframes = pa.table(
        {
            "session": [name] * n,
            "keyframe": pa.array(np.arange(n), pa.int32()),
            "stamp_ns": pa.array(np.arange(n) * 1_000_000_000, pa.int64()),
            "sensor_frame": ["lidar"] * n,
            "T_odom_sensor": transforms_column(odom),
            "num_points": pa.array([len(c) for c in clouds], pa.int32()),
            "points": points_column(clouds),
            "intensity": pa.nulls(n, pa.list_(pa.float32())),
        }
    )
    write_table("keyframes", keyframes, work / "keyframes" / f"{name}.parquet")
    info = np.diag([400.0] * 3 + [40000.0] * 3)
    edges = pa.table(
        {
            "session": [name] * (n - 1),
            "from_keyframe": pa.array(np.arange(n - 1), pa.int32()),
            "to_keyframe": pa.array(np.arange(1, n), pa.int32()),
            "T_from_to": transforms_column(rel),
            "information": pa.FixedSizeListArray.from_arrays(
                pa.array(np.tile(info.reshape(-1), n - 1)), 36
            ),
            "source": ["odometry"] * (n - 1),
        }
    )
    write_table("edges", edges, work / "edges" / f"{name}.parquet")
    return Session(name, gt, odom)


def _closures(
    a: Session,
    b: Session,
    pairs: list[tuple[int, int]],
    rng: np.random.Generator,
    noise: float = 0.02,
    offset: tuple[float, float, float] = (0.0, 0.0, 0.0),
) -> pa.Table:
    Z = np.stack(
        [
            _perturb(
                inverse(a.gt[i]) @ b.gt[j], rng.normal(0, noise * 0.1, 3), rng.normal(0, noise, 3)
            )
            for i, j in pairs
        ]
    )
    Z[:, :3, 3] += offset
    info = np.diag([400.0] * 3 + [40000.0] * 3)
    m = len(pairs)
    return pa.table(
        {
            "session_a": [a.name] * m,
            "keyframe_a": pa.array([i for i, _ in pairs], pa.int32()),
            "stamp_ns_a": pa.array([i * 1_000_000_000 for i, _ in pairs], pa.int64()),
            "session_b": [b.name] * m,
            "keyframe_b": pa.array([j for _, j in pairs], pa.int32()),
            "stamp_ns_b": pa.array([j * 1_000_000_000 for _, j in pairs], pa.int64()),
            "T_a_b": transforms_column(Z),
            "information": pa.FixedSizeListArray.from_arrays(
                pa.array(np.tile(info.reshape(-1), m)), 36
            ),
            "inter_scan_distance": pa.array(np.full(m, 0.1), pa.float32()),
            "inlier_ratio": np.full(m, 0.9),
            "gicp_error": np.full(m, 0.01),
        }
    )


def _ate(est: F64, gt: F64) -> float:
    """RMSE of positions after a rigid (Umeyama, no scale) alignment of est onto gt."""
    mu_e, mu_g = est.mean(0), gt.mean(0)
    U, _, Vt = np.linalg.svd((gt - mu_g).T @ (est - mu_e))
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt))])
    R = U @ D @ Vt
    moved = (est - mu_e) @ R.T + mu_g
    return float(np.sqrt(np.mean(np.sum((moved - gt) ** 2, axis=1))))


def _street(
    work: Path, seed: int, yaw_bias: float, noise: float, with_c: bool = True, length: float = 90.0
) -> tuple[Session, Session, Session | None]:
    """Sessions a (eastwards, y = -2), b (westwards, y = +2) and c (y = 0, x 10..52)."""
    rng = np.random.default_rng(seed)
    world = _world(seed)
    xs = np.arange(0.0, length, 3.0)
    gt_a = np.stack([_pose(x, -2.0, 0.05 * np.sin(x / 9)) for x in xs])
    gt_b = np.stack([_pose(x + 1.0, 2.0, np.pi + 0.05 * np.cos(x / 7)) for x in xs[::-1]])
    a = _write_session(work, world, "a_street", gt_a, rng, yaw_bias, noise)
    b = _write_session(work, world, "b_street", gt_b, rng, yaw_bias, noise)
    c = None
    if with_c:
        gt_c = np.stack([_pose(x, 0.0, 0.0) for x in np.arange(10.0, 55.0, 3.0)])
        c = _write_session(work, world, "c_alone", gt_c, rng, yaw_bias, noise)
    return a, b, c


def _matching(a: Session, b: Session, every: int, within: float = 5.0) -> list[tuple[int, int]]:
    """Keyframe pairs (a, b) closest in ground truth (and within ``within`` m), every
    ``every``-th keyframe of a."""
    d = np.linalg.norm(a.gt[:, None, :3, 3] - b.gt[None, :, :3, 3], axis=-1)
    near = [(i, int(np.argmin(d[i]))) for i in range(len(a.gt)) if d[i].min() < within]
    return near[::every]


def test_pose_graph_beats_odometry_and_leaves_unconnected_alone(tmp_path: Path) -> None:
    a, b, c = _street(tmp_path, seed=1, yaw_bias=0.004, noise=0.02)
    assert c is not None
    lc = _closures(a, b, _matching(a, b, 3), np.random.default_rng(5))
    cfg = OptimizeConfig(scan_matching=False)
    result = optimize(tmp_path, [a.name, b.name, c.name], lc, cfg)

    assert result.reference_session == a.name  # tie on loop closures: the first session
    assert result.unconnected == [c.name]
    assert result.num_loop_closures == len(lc)
    assert not result.sessions[c.name].connected
    assert np.array_equal(result.sessions[c.name].poses, c.odom)
    assert result.sessions[a.name].connected and result.sessions[b.name].connected

    gt = np.concatenate([a.gt, b.gt])[:, :3, 3]
    start = np.concatenate([result.sessions[s].initial_poses for s in (a.name, b.name)])
    final = np.concatenate([result.poses[a.name], result.poses[b.name]])
    ate_start, ate_final = _ate(start[:, :3, 3], gt), _ate(final[:, :3, 3], gt)
    assert np.allclose(start[: len(a.gt)], a.odom)  # the reference starts at its odometry
    assert ate_final < 0.3 * ate_start, (ate_start, ate_final)
    for s in (a, b):  # each session alone beats its own odometry, too
        ate_odom = _ate(s.odom[:, :3, 3], s.gt[:, :3, 3])
        assert _ate(result.poses[s.name][:, :3, 3], s.gt[:, :3, 3]) < 0.5 * ate_odom
    assert result.final_error < 0.1 * result.initial_error
    assert result.num_scan_factors == 0

    table = read_table("merged_poses", tmp_path / "optimize" / "poses.parquet")
    assert table.num_rows == len(a.gt) + len(b.gt) + len(c.gt)
    flags = dict(zip(table["session"].to_pylist(), table["connected"].to_pylist(), strict=True))
    assert flags == {a.name: True, b.name: True, c.name: False}
    assert (tmp_path / "optimize" / "scan_factors.parquet").exists()


def test_initial_values_chain_through_loop_closures(tmp_path: Path) -> None:
    a, b, c = _street(tmp_path, seed=2, yaw_bias=0.0, noise=0.002)
    assert c is not None
    rng = np.random.default_rng(0)
    lc_ab = _closures(a, b, _matching(a, b, 5), rng, noise=0.002)
    outlier = _closures(a, b, [(3, 26)], rng, offset=(5.0, 0.0, 0.0))
    lc_bc = _closures(b, c, _matching(b, c, 4), rng, noise=0.002)  # c meets only b
    lc = pa.concat_tables([lc_ab, outlier, lc_bc])
    cfg = OptimizeConfig(scan_matching=False, reference_session=a.name)
    result = optimize(tmp_path, [a.name, b.name, c.name], lc, cfg)
    assert result.reference_session == a.name
    assert result.unconnected == []
    # a is the map frame; b is placed by the median of its loop closures with a (not the 5 m
    # outlier), c through b, each then follows its odometry: all land on their ground truth.
    T_map_world = a.odom[0] @ inverse(a.gt[0])
    assert np.allclose(result.sessions[a.name].initial_poses, a.odom)
    for s in (b, c):
        start = result.sessions[s.name].initial_poses
        err = np.linalg.norm(start[:, :3, 3] - (T_map_world @ s.gt)[:, :3, 3], axis=1)
        assert err.max() < 0.15, (s.name, err.max())
    # Without a choice, the reference is the session in most loop closures: b.
    auto = optimize(tmp_path, [a.name, b.name, c.name], lc, OptimizeConfig(scan_matching=False))
    assert auto.reference_session == b.name
    assert np.allclose(auto.sessions[b.name].initial_poses, b.odom)


def test_config_and_inputs_fail_loudly(tmp_path: Path) -> None:
    with pytest.raises(ValidationError):
        OptimizeConfig(n_kk=3)  # type: ignore[call-arg]
    a, b, _ = _street(tmp_path, seed=3, yaw_bias=0.0, noise=0.01, with_c=False)
    with pytest.raises(ConfigError, match="reference_session"):
        optimize(tmp_path, [a.name, b.name], None, OptimizeConfig(reference_session="nope"))
    with pytest.raises(StageError, match="no such keyframes"):
        optimize(tmp_path, [a.name, "missing"], None)
    lc = _closures(a, b, [(0, 29), (1, 28)], np.random.default_rng(0))
    lc = lc.set_column(1, "keyframe_a", pa.array([0, 40], pa.int32()))
    with pytest.raises(StageError, match="keyframe 40"):
        optimize(tmp_path, [a.name, b.name], lc, OptimizeConfig(scan_matching=False))


def test_unknown_sessions_in_loop_closures_are_ignored(tmp_path: Path) -> None:
    a, b, _ = _street(tmp_path, seed=4, yaw_bias=0.0, noise=0.01, with_c=False)
    lc = _closures(a, b, _matching(a, b, 10), np.random.default_rng(0))
    other = lc.set_column(3, "session_b", pa.array(["elsewhere"] * len(lc)))
    both = pa.concat_tables([lc, other])
    result = optimize(tmp_path, [a.name, b.name], both, OptimizeConfig(scan_matching=False))
    assert result.loop_closures_ignored == len(lc)
    assert result.num_loop_closures == len(lc)
    assert result.unconnected == []


def test_pair_selection_is_spatial_and_top_n() -> None:
    positions = np.array([[0.0, 0, 0], [1, 0, 0], [2, 0, 0], [100, 0, 0], [0.5, 0, 0]])
    session_of = np.array([0, 1, 1, 1, 0])
    i, j = candidate_pairs(positions, session_of, radius=5.0, per_keyframe=10)
    assert sorted(zip(i.tolist(), j.tolist(), strict=True)) == [(0, 1), (0, 2), (1, 4), (2, 4)]
    i1, j1 = candidate_pairs(positions, session_of, radius=5.0, per_keyframe=1)  # nearest only
    assert sorted(zip(i1.tolist(), j1.tolist(), strict=True)) == [(0, 1), (1, 4), (2, 4)]
    overlap = np.array([0.9, 0.5, 0.1, 0.3])
    keep = select_pairs(i, j, overlap, minimum=0.2, n_k=1)
    # 0 and 1 keep (0, 1); 2 keeps (0, 2), its best; 4 keeps (2, 4); (1, 4) is below the minimum.
    assert keep.tolist() == [True, True, False, True]
    assert not select_pairs(i, j, overlap, minimum=0.95, n_k=5).any()


def test_information_is_permuted_to_gtsam_order() -> None:
    info = np.diag([1.0, 2.0, 3.0, 4.0, 5.0, 6.0])  # tx, ty, tz, rx, ry, rz
    info[0, 3] = info[3, 0] = 0.5  # tx-rx coupling
    out = gtsam_information(info)
    assert np.diag(out).tolist() == [4.0, 5.0, 6.0, 1.0, 2.0, 3.0]
    assert out[3, 0] == out[0, 3] == 0.5
    model = gtsam.noiseModel.Gaussian.Information(out)
    np.testing.assert_allclose(model.information(), out)


def _two_clouds(voxel: float = 1.0) -> tuple[GicpCloud, GicpCloud, F64, F64]:
    world = _world(0)
    rng = np.random.default_rng(0)
    Ti, Tj = _pose(30.0, -2.0, 0.02), _pose(33.0, 2.0, np.pi - 0.03)
    clouds = []
    for T in (Ti, Tj):
        near = world[np.linalg.norm(world - T[:3, 3], axis=1) < SENSOR_RANGE]
        clouds.append((near - T[:3, 3]) @ T[:3, :3] + rng.normal(0, 0.01, (len(near), 3)))
    target = GicpCloud.from_points(clouds[0], voxel)
    source = GicpCloud.from_points(clouds[1], voxel)
    # Perturb the source pose: the factor is evaluated off the optimum.
    Tj_off = _perturb(Tj, np.array([0.01, -0.02, 0.03]), np.array([0.2, -0.1, 0.05]))
    return target, source, Ti, Tj_off


def test_fused_expansion_equals_the_numpy_path() -> None:
    """The one-pass kernel the factors use gives the numpy path's E0, G, Q and inliers."""
    target, source, Ti, Tj = _two_clouds()
    for delta in (
        inverse(Ti) @ Tj,
        _perturb(inverse(Ti) @ Tj, np.array([0.04, 0.02, -0.05]), np.array([0.4, 0.3, -0.2])),
    ):
        corr = find_correspondences(target, source, delta, 1.0)
        expected = gicp_quadratic(target, source, delta, corr)
        fused = gicp_expansion(target, source, delta, 1.0)
        assert fused.num_inliers == expected.num_inliers == len(corr.source) > 100
        assert pytest.approx(expected.E0, rel=1e-10) == fused.E0
        for mine, theirs in ((fused.G, expected.G), (fused.Q, expected.Q)):
            np.testing.assert_allclose(mine, theirs, rtol=1e-9, atol=1e-9 * abs(theirs).max())
        np.testing.assert_array_equal(fused.X0, expected.X0)


def test_scan_factor_matches_small_gicp_and_finite_differences() -> None:
    target, source, Ti, Tj = _two_clouds()
    scale = 0.01
    delta = inverse(Ti) @ Tj
    corr = find_correspondences(target, source, delta, 1.0)
    lin = gicp_linearize(target, source, delta, corr)
    assert lin.num_inliers > 0.5 * len(source)

    # H and b are small_gicp's at the same pose (its order rx, ry, rz, tx, ty, tz).
    tgt_pc, src_pc = small_gicp.PointCloud(target.points), small_gicp.PointCloud(source.points)
    small_gicp.estimate_covariances(tgt_pc, target.tree, 20)
    small_gicp.estimate_covariances(src_pc, source.tree, 20)
    ref = small_gicp.align(
        tgt_pc, src_pc, target.tree, init_T_target_source=delta, max_iterations=1,
        max_correspondence_distance=1.0,
    )  # fmt: skip
    np.testing.assert_allclose(lin.H, ref.H, rtol=1e-9, atol=1e-6 * np.abs(ref.H).max())
    np.testing.assert_allclose(lin.b, ref.b, rtol=1e-9, atol=1e-6 * np.abs(ref.b).max())
    # ... and the error is small_gicp's per-point 0.5 r^T M r, summed.
    rejector = small_gicp.DistanceRejector()
    rejector.set_max_distance(1.0)
    per_point = [
        small_gicp.GICPFactor().linearize(tgt_pc, src_pc, target.tree, delta, int(k), rejector)
        for k in corr.source[:: max(1, len(corr.source) // 50)]
    ]
    mine = [
        gicp_error(
            target,
            source,
            delta,
            Correspondences(corr.source[[n]], corr.target[[n]], corr.mahalanobis[[n]]),
        )
        for n in range(0, len(corr.source), max(1, len(corr.source) // 50))
    ]
    assert all(ok for ok, *_ in per_point)
    np.testing.assert_allclose([e for *_, e in per_point], mine, rtol=1e-9, atol=1e-12)

    # With the correspondences fixed the cost is an exact quadratic in T[:3, :4], far off too.
    quad = gicp_quadratic(target, source, delta, corr)
    far = _perturb(delta, np.array([0.05, -0.03, 0.04]), np.array([0.3, -0.2, 0.1]))
    assert quad.error(far) == pytest.approx(gicp_error(target, source, far, corr), rel=1e-9)

    # The 7-row whitened system reproduces s H, s b and s E.
    J, r = whitened_system(lin, scale)
    np.testing.assert_allclose(J.T @ J, scale * lin.H, rtol=1e-8, atol=1e-8 * np.abs(lin.H).max())
    np.testing.assert_allclose(J.T @ r, scale * lin.b, rtol=1e-8, atol=1e-8 * np.abs(lin.b).max())
    assert 0.5 * r @ r == pytest.approx(scale * lin.error, rel=1e-10)

    # The gtsam factor: error and gradient A^T (-b) against central finite differences of the
    # GICP cost of both poses, correspondences and Mahalanobis matrices held fixed.
    factor, state = scan_matching_factor(0, 1, target, source, 1.0, scale)
    values = gtsam.Values()
    values.insert(0, gtsam.Pose3(Ti))
    values.insert(1, gtsam.Pose3(Tj))
    assert factor.error(values) == pytest.approx(scale * lin.error, rel=1e-10)
    A, rhs = factor.linearize(values).jacobian()
    gradient = A.T @ (-rhs)

    def frozen(xi: F64) -> float:
        Pi = Ti @ gtsam.Pose3.Expmap(xi[:6]).matrix()
        Pj = Tj @ gtsam.Pose3.Expmap(xi[6:]).matrix()
        return scale * gicp_error(target, source, inverse(Pi) @ Pj, corr)

    eps = 1e-6
    fd = np.array(
        [(frozen(eps * e) - frozen(-eps * e)) / (2 * eps) for e in np.eye(12)]
    )  # fmt: skip
    np.testing.assert_allclose(gradient, fd, rtol=1e-5, atol=1e-6 * np.abs(fd).max())
    # Between linearisations the factor keeps its correspondences: its own error, differenced
    # through gtsam's retract, is that same cost.

    def own(xi: F64) -> float:
        v = gtsam.Values()
        v.insert(0, gtsam.Pose3(Ti).retract(xi[:6]))
        v.insert(1, gtsam.Pose3(Tj).retract(xi[6:]))
        return float(factor.error(v))

    fd_own = np.array([(own(eps * e) - own(-eps * e)) / (2 * eps) for e in np.eye(12)])
    np.testing.assert_allclose(gradient, fd_own, rtol=1e-5, atol=1e-6 * np.abs(fd).max())

    # A linearisation elsewhere searches the correspondences again, at that pose.
    moved = _perturb(Tj, np.zeros(3), np.array([0.4, 0.3, 0.0]))
    values.update(1, gtsam.Pose3(moved))
    factor.linearize(values)
    corr2 = find_correspondences(target, source, inverse(Ti) @ moved, 1.0)
    assert not np.array_equal(corr2.target[:100], corr.target[:100])
    assert state.inliers == len(corr2.source)
    expected = scale * gicp_error(target, source, inverse(Ti) @ moved, corr2)
    assert factor.error(values) == pytest.approx(expected, rel=1e-10)


def test_scan_matching_corrects_an_offset_loop_closure(tmp_path: Path) -> None:
    a, b, _ = _street(tmp_path, seed=6, yaw_bias=0.0, noise=0.003, with_c=False, length=60.0)
    pairs = _matching(a, b, 8)
    lc = _closures(a, b, pairs, np.random.default_rng(1), noise=0.002, offset=(0.0, 0.3, 0.0))
    cfg = OptimizeConfig(**FAST)
    calls: list[tuple[int, int]] = []
    result = optimize(
        tmp_path, [a.name, b.name], lc, cfg, progress=lambda d, t: calls.append((d, t))
    )
    assert calls[-1] == (2 + 1 + 2 * cfg.scan_rounds,) * 2

    gt = np.concatenate([a.gt, b.gt])[:, :3, 3]
    before = np.concatenate(list(result.poses_without_scan_matching.values()))[:, :3, 3]
    after = np.concatenate(list(result.poses.values()))[:, :3, 3]
    ate_before, ate_after = _ate(before, gt), _ate(after, gt)
    assert ate_before > 0.1, ate_before  # the offset loop closures pull b aside
    assert ate_after < 0.4 * ate_before, (ate_before, ate_after)
    assert result.num_scan_factors > 0
    assert len(result.scan_factors_per_round) == cfg.scan_rounds

    factors = pq.read_table(tmp_path / "optimize" / "scan_factors.parquet")
    last = factors.filter(pa.compute.equal(factors["round"], cfg.scan_rounds))
    assert last.num_rows == result.num_scan_factors
    assert min(last["overlap"].to_pylist()) >= cfg.scan_overlap_min
    assert set(last["session_a"].to_pylist()) == {a.name}
    assert min(last["inliers"].to_pylist()) > 0


def test_back_end_alone_rejects_an_outlier_loop_closure(tmp_path: Path) -> None:
    """An outlier that reached the back end (3 m and 10 deg off) is weighed out by GNC: the
    merge lands where the true loop closures put it; without the robust back end it does not."""
    a, b, _ = _street(tmp_path, seed=4, yaw_bias=0.0, noise=0.002, with_c=False)
    rng = np.random.default_rng(1)
    good = _closures(a, b, _matching(a, b, 4), rng, noise=0.002)
    bad = _closures(a, b, [(5, 20)], rng, offset=(3.0, 1.0, 0.0))
    Z = matrices_from_column(bad["T_a_b"]) @ _pose(0.0, 0.0, np.radians(10.0), 0.0)
    bad = bad.set_column(bad.schema.get_field_index("T_a_b"), "T_a_b", transforms_column(Z))
    lc = pa.concat_tables([good, bad])
    T_map_world = a.odom[0] @ inverse(a.gt[0])

    def b_error(result: Any) -> float:
        moved = result.poses[b.name][:, :3, 3] - (T_map_world @ b.gt)[:, :3, 3]
        return float(np.linalg.norm(moved, axis=1).max())

    robust = optimize(
        tmp_path, [a.name, b.name], lc, OptimizeConfig(scan_matching=False, loop_kernel="none")
    )
    assert robust.loop_status == ["used"] * good.num_rows + ["back_end"]
    assert robust.loop_weights[-1] < 0.5 and np.all(robust.loop_weights[:-1] > 0.5)
    assert robust.num_loop_closures == good.num_rows
    plain = optimize(
        tmp_path,
        [a.name, b.name],
        lc,
        OptimizeConfig(scan_matching=False, loop_kernel="none", robust="none"),
    )
    assert plain.loop_status == ["used"] * lc.num_rows
    assert b_error(robust) < 0.1 < b_error(plain), (b_error(robust), b_error(plain))
    assert not robust.sessions[b.name].bent


def test_bent_odometry_is_flagged(tmp_path: Path) -> None:
    """Loop closures that pull the far end of b 8 m sideways bend its odometry: flagged."""
    a, b, _ = _street(tmp_path, seed=5, yaw_bias=0.0, noise=0.002, with_c=False)
    rng = np.random.default_rng(2)
    pairs = _matching(a, b, 3)
    near, far = pairs[: len(pairs) // 2], pairs[len(pairs) // 2 :]
    lc = pa.concat_tables(
        [_closures(a, b, near, rng, 0.002), _closures(a, b, far, rng, 0.002, (0.0, 8.0, 0.0))]
    )
    cfg = OptimizeConfig(scan_matching=False, robust="none", loop_kernel="none")
    result = optimize(tmp_path, [a.name, b.name], lc, cfg)
    assert result.sessions[b.name].bent
    assert result.sessions[b.name].bend_t_max > cfg.bend_t
    assert any("bent" in note for note in result.notes)
    fine = optimize(tmp_path, [a.name, b.name], _closures(a, b, pairs, rng, 0.002), cfg)
    assert not fine.sessions[b.name].bent
    assert fine.sessions[b.name].bend_t_max < 0.05
