"""GICP wrapper (small_gicp conventions), Kabsch, maximum clique, correspondence filter, PCM."""

from __future__ import annotations

import itertools

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from gmld_logs.geometry import se3
from gmld_logs.geometry.consistency import (
    PcmNoise,
    adjoint,
    consistent_correspondences,
    kabsch,
    length_consistency_graph,
    max_clique,
    pcm_adjacency,
    pcm_mahalanobis,
    pcm_threshold,
)
from gmld_logs.geometry.gicp import gicp_align, information_from_hessian, preprocess


def pose(t: list[float], euler_deg: list[float]) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = Rotation.from_euler("zyx", euler_deg, degrees=True).as_matrix()
    T[:3, 3] = t
    return T


def city(seed: int, n_boxes: int = 30, extent: float = 45.0) -> tuple[np.ndarray, np.ndarray]:
    """Box centres (x, y) and sizes (sx, sy, sz)."""
    rng = np.random.default_rng(seed)
    centres = rng.uniform(-extent, extent, (n_boxes, 2))
    sizes = rng.uniform([3.0, 3.0, 4.0], [9.0, 9.0, 14.0], (n_boxes, 3))
    return centres, sizes


def sample(
    rng: np.random.Generator,
    boxes: tuple[np.ndarray, np.ndarray],
    T_world_sensor: np.ndarray,
    radius: float = 35.0,
    density: float = 3.0,
    noise: float = 0.01,
) -> np.ndarray:
    """Ground + box walls, uniformly sampled, cropped around the sensor, in the sensor frame."""
    centres, sizes = boxes
    c = T_world_sensor[:3, 3]
    xy = rng.uniform(-radius, radius, (int(density * radius**2), 2)) + c[:2]  # sparse ground
    ground = np.c_[xy, np.zeros(len(xy))]
    # 4 walls per box (faces x-, x+, y-, y+), drawn in proportion to their areas
    face_w = (sizes[:, [1, 1, 0, 0]] * sizes[:, [2]]).reshape(-1)
    n = rng.poisson(density * face_w.sum())
    face = rng.choice(len(face_w), n, p=face_w / face_w.sum())
    box, side = np.divmod(face, 4)
    u, v = rng.uniform(-0.5, 0.5, n), rng.uniform(0, 1, n)
    sign = np.where(side % 2 == 0, -0.5, 0.5)
    x = np.where(
        side < 2, centres[box, 0] + sign * sizes[box, 0], centres[box, 0] + u * sizes[box, 0]
    )
    y = np.where(
        side < 2, centres[box, 1] + u * sizes[box, 1], centres[box, 1] + sign * sizes[box, 1]
    )
    walls = np.c_[x, y, v * sizes[box, 2]]
    pts = np.concatenate([ground, walls])
    pts = pts[np.linalg.norm(pts[:, :2] - c[:2], axis=1) < radius]
    pts = pts + rng.normal(0, noise, pts.shape)
    return se3.transform_points(se3.inverse(T_world_sensor), pts)


def angle_deg(T: np.ndarray) -> float:
    return float(np.degrees(se3.rotation_angle(T)))


# --------------------------------------------------------------------------- GICP
def test_information_from_hessian_reorders_blocks() -> None:
    H = np.arange(36, dtype=float).reshape(6, 6)
    H = H + H.T
    info = information_from_hessian(H)
    np.testing.assert_array_equal(info[:3, :3], H[3:, 3:])  # translation block
    np.testing.assert_array_equal(info[3:, 3:], H[:3, :3])  # rotation block
    np.testing.assert_array_equal(info[:3, 3:], H[3:, :3])
    np.testing.assert_array_equal(information_from_hessian(H, 0.5), 0.5 * info)


def test_gicp_recovers_known_offset_and_conventions() -> None:
    rng = np.random.default_rng(0)
    boxes = city(1)
    W_a = pose([0, 0, 1.8], [0, 0, 0])
    W_b = pose([3.0, -2.0, 1.8], [25, 1, -1])
    T_ab = se3.inverse(W_a) @ W_b
    a = preprocess(sample(rng, boxes, W_a), 0.3)
    b = preprocess(sample(rng, boxes, W_b), 0.3)
    init = T_ab @ pose([0.4, -0.3, 0.1], [1.0, 0.3, -0.3])
    res = gicp_align(a, b, init, max_correspondence_distance=1.0)
    E = se3.inverse(T_ab) @ res.T_target_source
    assert res.converged
    assert np.linalg.norm(E[:3, 3]) < 0.01
    assert angle_deg(E) < 0.1
    assert res.inlier_ratio > 0.7
    # small_gicp conventions: H is [r, t]; its t-block is R^T (sum of fused precisions M) R;
    # the error is sum 0.5 r^T M r over correspondences within max_correspondence_distance
    T = res.T_target_source
    src = b.points() @ T[:3, :3].T + T[:3, 3]
    idx, d2 = a.tree.batch_nearest_neighbor_search(src)
    idx, ok = np.asarray(idx), np.asarray(d2) < 1.0
    ct = np.asarray(a.cloud.covs())[idx[ok], :3, :3]
    cs = np.asarray(b.cloud.covs())[ok, :3, :3]
    M = np.linalg.inv(ct + T[:3, :3] @ cs @ T[:3, :3].T)
    r = a.points()[idx[ok]] - src[ok]
    # translation Jacobian -R: the tangent lives in the source frame (right perturbation)
    H_tt = T[:3, :3].T @ M.sum(0) @ T[:3, :3]
    np.testing.assert_allclose(res.H[3:, 3:], H_tt, atol=0.02 * np.abs(H_tt).max())
    assert abs(res.error - 0.5 * np.einsum("ni,nij,nj->", r, M, r)) < 0.02 * res.error
    assert abs(res.num_inliers - ok.sum()) <= 0.01 * ok.sum()
    info = res.information
    np.testing.assert_allclose(info[:3, :3], res.H[3:, 3:])
    assert np.all(np.linalg.eigvalsh(info) > 0)


def test_gicp_inlier_ratio_identical_vs_unrelated() -> None:
    rng = np.random.default_rng(2)
    W = pose([0, 0, 1.8], [0, 0, 0])
    pts = sample(rng, city(3), W)
    a = preprocess(pts, 0.3)
    same = gicp_align(a, preprocess(pts, 0.3), np.eye(4))
    assert same.inlier_ratio > 0.99
    assert same.error_per_inlier < 0.1
    other = preprocess(sample(rng, city(4), W), 0.3)
    unrelated = gicp_align(a, other, pose([2.0, 1.0, 0.0], [30, 0, 0]))
    assert unrelated.inlier_ratio < 0.5
    assert unrelated.error_per_inlier > 2 * same.error_per_inlier


# --------------------------------------------------------------------------- Kabsch, cliques
def test_kabsch_exact_and_degenerate() -> None:
    rng = np.random.default_rng(5)
    T = pose([1.0, -2.0, 0.5], [40, 10, -5])
    src = rng.normal(0, 5, (20, 3))
    est = kabsch(src, se3.transform_points(T, src))
    assert est is not None
    np.testing.assert_allclose(est, T, atol=1e-9)
    line = np.c_[np.arange(10.0), np.zeros(10), np.zeros(10)]
    assert kabsch(line, line + 1.0) is None
    assert kabsch(src[:2], src[:2]) is None


def _brute_force_clique_size(adj: np.ndarray) -> int:
    n = len(adj)
    for k in range(n, 0, -1):
        for c in itertools.combinations(range(n), k):
            if all(adj[i, j] for i, j in itertools.combinations(c, 2)):
                return k
    return 0


def test_max_clique_exact_vs_brute_force() -> None:
    rng = np.random.default_rng(7)
    for _ in range(25):
        n = int(rng.integers(1, 13))
        adj = np.triu(rng.random((n, n)) < rng.uniform(0.2, 0.9), 1)
        adj = adj | adj.T
        found = max_clique(adj)
        assert found.exact
        m = found.members
        assert all(adj[i, j] for i, j in itertools.combinations(m, 2))
        assert len(m) == _brute_force_clique_size(adj)
    assert len(max_clique(np.zeros((0, 0), bool)).members) == 0
    assert len(max_clique(np.zeros((4, 4), bool)).members) == 1


def test_max_clique_planted_in_large_sparse_graph() -> None:
    rng = np.random.default_rng(8)
    n = 400
    adj = np.triu(rng.random((n, n)) < 0.05, 1)
    planted = rng.choice(n, 30, replace=False)
    adj[np.ix_(planted, planted)] = True
    adj = np.triu(adj, 1)
    adj = adj | adj.T
    found = max_clique(adj, exact_limit=50)
    assert set(found.members.tolist()) == set(planted.tolist())
    assert found.exact  # pruning by core number leaves only the planted clique


def _correspondences(
    rng: np.random.Generator, T: np.ndarray, n: int = 256, share: float = 0.2
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``src`` (b), ``dst`` (a) with ``share`` inliers (0.2 m noise), the rest random."""
    n_in = int(share * n)
    src = rng.uniform([-40, -40, 0], [40, 40, 10], (n, 3))
    dst = se3.transform_points(T, src) + rng.normal(0, 0.2, (n, 3))
    dst[n_in:] = rng.uniform([-40, -40, 0], [40, 40, 10], (n - n_in, 3))
    inlier = np.arange(n) < n_in
    perm = rng.permutation(n)
    return src[perm], dst[perm], inlier[perm]


@pytest.mark.parametrize("share", [0.2, 0.06])
def test_clique_filter_recovers_pose_plain_svd_does_not(share: float) -> None:
    rng = np.random.default_rng(11)
    T = pose([5.0, -3.0, 0.2], [70, 1, -2])
    src, dst, inlier = _correspondences(rng, T, share=share)
    clique = consistent_correspondences(src, dst, tau=1.0)
    members = clique.members
    assert inlier[members].mean() > 0.9
    assert len(members) >= 0.9 * inlier.sum()
    est = kabsch(src[members], dst[members])
    assert est is not None
    E = se3.inverse(T) @ est
    assert np.linalg.norm(E[:3, 3]) < 0.3
    assert angle_deg(E) < 1.0
    plain = kabsch(src, dst)
    assert plain is not None
    E = se3.inverse(T) @ plain
    assert np.linalg.norm(E[:3, 3]) > 3.0 or angle_deg(E) > 10.0


def test_length_consistency_graph() -> None:
    src = np.array([[0.0, 0, 0], [10, 0, 0], [0, 5, 0]])
    dst = np.array([[1.0, 1, 1], [1, 11, 1], [20, 0, 0]])
    adj = length_consistency_graph(src, dst, tau=0.5)
    assert adj[0, 1] and adj[1, 0]
    assert not adj[0, 2] and not adj[1, 2]
    assert not adj.diagonal().any()


# --------------------------------------------------------------------------- PCM
def _exp_tr(x: np.ndarray) -> np.ndarray:
    T = np.tile(np.eye(4), (len(x), 1, 1))
    T[:, :3, :3] = Rotation.from_rotvec(x[:, 3:]).as_matrix()
    T[:, :3, 3] = x[:, :3]
    return T


def test_adjoint_identity() -> None:
    T = pose([1.0, 2.0, -1.0], [30, 10, 5])
    x = np.array([[0.01, -0.02, 0.03, 0.002, -0.001, 0.003]])
    lhs = T @ _exp_tr(x)[0]
    rhs = _exp_tr((adjoint(T) @ x[0])[None])[0] @ T
    np.testing.assert_allclose(lhs, rhs, atol=1e-4)  # _exp_tr is exp to first order


def test_pcm_chi_square_calibrated_on_the_noise_model() -> None:
    """Residuals drawn from the model itself pass at the chosen quantile (inverse covariance)."""
    rng = np.random.default_rng(3)
    noise = PcmNoise(sigma_t=0.02, sigma_r=np.radians(0.1), floor_t=0.1, floor_r=np.radians(0.5))
    WA = np.stack([np.eye(4), pose([30.0, 5.0, 0.0], [40, 0, 0])])
    WB = np.stack([WA[0] @ pose([3, -2, 0.1], [20, 1, 0]), WA[1] @ pose([-2, 4, 0], [-30, 0, 1])])
    dA, dB = 40.0, 60.0
    Z = se3.inverse(WA) @ WB
    TA, TB = se3.inverse(WA[0]) @ WA[1], se3.inverse(WB[0]) @ WB[1]
    n = 600
    s_z = np.array([noise.floor_t] * 3 + [noise.floor_r] * 3)
    s_a = np.array([noise.sigma_t] * 3 + [noise.sigma_r] * 3) * dA
    s_b = np.array([noise.sigma_t] * 3 + [noise.sigma_r] * 3) * dB
    Zk = Z[0] @ _exp_tr(rng.normal(0, 1, (n, 6)) * s_z)
    Zl = Z[1] @ _exp_tr(rng.normal(0, 1, (n, 6)) * s_z)
    TAn = TA @ _exp_tr(rng.normal(0, 1, (n, 6)) * s_a)
    TBn = TB @ _exp_tr(rng.normal(0, 1, (n, 6)) * s_b)
    d2 = np.array(
        [
            pcm_mahalanobis(
                np.stack([Zk[i], Zl[i]]),
                np.stack([np.eye(4), TAn[i]]),
                np.stack([np.eye(4), TBn[i]]),
                np.array([0.0, dA]),
                np.array([0.0, dB]),
                noise,
            )[0, 1]
            for i in range(n)
        ]
    )
    assert 5.0 < d2.mean() < 7.0  # chi-square, 6 dof
    assert 0.97 < np.mean(d2 < pcm_threshold(0.99)) <= 1.0
    # the covariance (not its inverse) would make every one of these pass trivially
    assert np.mean(d2 < pcm_threshold(0.5)) < 0.7


def test_pcm_rejects_the_inconsistent_loop_closure() -> None:
    rng = np.random.default_rng(4)
    # session A drives along x; session B along the same road, offset, in its own odom frame
    WA = np.stack([pose([10.0 * k, 0, 0], [0, 0, 0]) for k in range(8)])
    WB = np.stack([pose([10.0 * k + 2, 1.5, 0], [8, 0, 0]) for k in range(8)])
    odom_b = se3.inverse(pose([50, 20, 0], [70, 0, 0])) @ WB  # B's own frame
    Z = se3.inverse(WA) @ WB
    Z = Z @ _exp_tr(rng.normal(0, 1, (8, 6)) * np.array([0.03] * 3 + [0.002] * 3))
    Z[5] = Z[5] @ pose([0.0, 3.0, 0.0], [0, 0, 0])  # a wrong loop closure (3 m off)
    path = 10.0 * np.arange(8)
    d2 = pcm_mahalanobis(Z, WA, odom_b, path, path, PcmNoise())
    np.testing.assert_allclose(d2, d2.T)
    adj = pcm_adjacency(d2, 0.99)
    clique = max_clique(adj)
    assert clique.members.tolist() == [0, 1, 2, 3, 4, 6, 7]
    assert clique.exact
