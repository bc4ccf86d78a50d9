"""Registration, losses, augmentation and training pairs (gmld_logs.model)."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import polars as pl
import pytest
import torch
from scipy.spatial.transform import Rotation

from gmld_logs.geometry.se3 import from_translation_quaternion, inverse
from gmld_logs.model.augment import augment_cloud, augment_pair, random_rigid
from gmld_logs.model.interfaces import Descriptors
from gmld_logs.model.losses import (
    GmldLoss,
    chamfer_loss,
    keypoint_patch_overlap,
    overlap_aware_circle_loss,
    transform,
    transformation_loss,
)
from gmld_logs.model.pairs import (
    BALM_SESSIONS,
    PairDataset,
    attach_ground_truth,
    clouds_of,
    evaluation_pairs,
    load_ground_truth,
    load_keyframes,
    mine_pairs,
    transforms_of,
)
from gmld_logs.model.registration import (
    correspondence_inlier_ratio,
    inter_scan_distance,
    register_from_descriptors,
    top_correspondences,
    weighted_kabsch,
)
from gmld_logs.tables import points_column, transforms_column, write_table

SHARED_DATA = Path(__file__).resolve().parents[2].parent / "shared" / "data"


def _rigid(seed: int, scale: float = 3.0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    T = np.eye(4)
    T[:3, :3] = Rotation.random(random_state=seed).as_matrix()
    T[:3, 3] = rng.uniform(-scale, scale, 3)
    return T


# --- registration -------------------------------------------------------------------------------


def test_weighted_kabsch_recovers_known_transform() -> None:
    rng = np.random.default_rng(0)
    src = rng.normal(size=(50, 3)) * 5
    T = _rigid(1)
    dst = src @ T[:3, :3].T + T[:3, 3]
    w = torch.from_numpy(rng.uniform(0.1, 1.0, 50))
    for weights in (None, w):
        got = weighted_kabsch(torch.from_numpy(src), torch.from_numpy(dst), weights)
        np.testing.assert_allclose(got.numpy(), T, atol=1e-5)


def test_weighted_kabsch_ignores_zero_weight_outliers_and_batches() -> None:
    rng = np.random.default_rng(2)
    src = torch.from_numpy(rng.normal(size=(2, 30, 3)))
    T = torch.from_numpy(np.stack([_rigid(3), _rigid(4)]))
    dst = transform(T, src)
    dst[:, :5] += 10.0  # outliers
    w = torch.ones(2, 30, dtype=torch.float64)
    w[:, :5] = 0.0
    got = weighted_kabsch(src, dst, w)
    assert got.shape == (2, 4, 4)
    torch.testing.assert_close(got, T, atol=1e-6, rtol=0)


def test_weighted_kabsch_reflection_gives_rotation() -> None:
    rng = np.random.default_rng(5)
    src = rng.normal(size=(40, 3))
    mirror = np.diag([1.0, 1.0, -1.0])  # the least-squares orthogonal fit is a reflection
    dst = src @ mirror.T
    got = weighted_kabsch(torch.from_numpy(src), torch.from_numpy(dst)).numpy()
    R = got[:3, :3]
    assert np.linalg.det(R) == pytest.approx(1.0, abs=1e-9)
    np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-9)
    # planar points mirrored across their own plane: the exact answer is the identity
    planar = np.c_[rng.normal(size=(40, 2)), np.zeros(40)]
    got = weighted_kabsch(torch.from_numpy(planar), torch.from_numpy(planar @ mirror.T)).numpy()
    np.testing.assert_allclose(got, np.eye(4), atol=1e-9)


def test_weighted_kabsch_gradcheck() -> None:
    rng = np.random.default_rng(6)
    src = torch.from_numpy(rng.normal(size=(6, 3)) * np.array([3.0, 2.0, 1.0]))
    dst = transform(torch.from_numpy(_rigid(7)), src) + 0.05 * torch.from_numpy(
        rng.normal(size=(6, 3))
    )
    w = torch.from_numpy(rng.uniform(0.5, 1.5, 6))
    inputs = tuple(x.clone().requires_grad_(True) for x in (src, dst, w))
    assert torch.autograd.gradcheck(weighted_kabsch, inputs, eps=1e-6, atol=1e-5)


def test_top_correspondences_matches_brute_force() -> None:
    rng = np.random.default_rng(8)
    a, b = rng.normal(size=(17, 8)), rng.normal(size=(23, 8))
    D = np.linalg.norm(a[:, None] - b[None], axis=-1)
    order = np.argsort(D, axis=None)[:40]
    ia, ib = np.unravel_index(order, D.shape)
    got_a, got_b, dist = top_correspondences(torch.from_numpy(a), torch.from_numpy(b), s=40)
    np.testing.assert_array_equal(got_a.numpy(), ia)
    np.testing.assert_array_equal(got_b.numpy(), ib)
    np.testing.assert_allclose(dist.numpy(), D[ia, ib], atol=1e-9)
    s_all = top_correspondences(torch.from_numpy(a), torch.from_numpy(b), s=10_000)[2]
    assert s_all.shape == (17 * 23,)
    isd = inter_scan_distance(torch.from_numpy(a), torch.from_numpy(b), s=40)
    assert float(isd) == pytest.approx(D[ia, ib].mean())


def test_register_from_descriptors_recovers_transform() -> None:
    rng = np.random.default_rng(9)
    kp_a = torch.from_numpy(rng.normal(size=(64, 3)) * 5)
    T = torch.from_numpy(_rigid(10))
    kp_b = transform(T, kp_a)
    desc = torch.nn.functional.normalize(torch.from_numpy(rng.normal(size=(64, 16))), dim=1)
    perm = torch.from_numpy(rng.permutation(64))
    T_b_a, dist = register_from_descriptors(kp_a, desc, kp_b[perm], desc[perm], s=32)
    torch.testing.assert_close(T_b_a, T, atol=1e-6, rtol=0)
    assert float(dist) == pytest.approx(0.0, abs=1e-6)
    T_soft, _ = register_from_descriptors(kp_a, desc, kp_b[perm], desc[perm], s=32, temperature=0.1)
    torch.testing.assert_close(T_soft, T, atol=1e-6, rtol=0)


def test_correspondence_inlier_ratio_counts_matches_within_the_radius() -> None:
    rng = np.random.default_rng(4)
    src = torch.from_numpy(rng.normal(size=(40, 3)) * 10)
    T = torch.from_numpy(_rigid(3))
    dst = transform(T, src)
    offsets = torch.zeros_like(dst)
    offsets[:10, 0] = 0.59  # still inliers at 0.6 m
    offsets[10:25, 1] = 0.61  # just outside
    assert correspondence_inlier_ratio(src, dst + offsets, T) == pytest.approx(25 / 40)
    assert correspondence_inlier_ratio(src, dst + offsets, T, radius=1.0) == 1.0
    assert correspondence_inlier_ratio(src, dst, torch.eye(4, dtype=src.dtype)) < 0.1
    assert np.isnan(correspondence_inlier_ratio(src[:0], dst[:0], T))


# --- losses -------------------------------------------------------------------------------------


def _brute_overlap(kp_a, dense_a, kp_b, dense_b, T, radius, thr):  # type: ignore[no-untyped-def]
    ka = kp_a @ T[:3, :3].T + T[:3, 3]
    da = dense_a @ T[:3, :3].T + T[:3, 3]
    out = np.zeros((len(kp_a), len(kp_b)))
    for i in range(len(kp_a)):
        patch_i = da[np.linalg.norm(da - ka[i], axis=1) <= radius]
        for j in range(len(kp_b)):
            if np.linalg.norm(ka[i] - kp_b[j]) > 2 * radius or len(patch_i) == 0:
                continue
            patch_j = dense_b[np.linalg.norm(dense_b - kp_b[j], axis=1) <= radius]
            if len(patch_j) == 0:
                continue
            d = np.linalg.norm(patch_i[:, None] - patch_j[None], axis=-1).min(axis=1)
            out[i, j] = np.mean(d <= thr)
    return out


def test_keypoint_patch_overlap_identical_far_and_brute_force() -> None:
    rng = np.random.default_rng(11)
    dense = rng.uniform(-3, 3, size=(300, 3))
    kp = dense[rng.choice(300, 12, replace=False)]
    t = torch.from_numpy
    eye = torch.eye(4, dtype=torch.float64)
    same = keypoint_patch_overlap(t(kp), t(dense), t(kp), t(dense), eye, 1.0, 0.05)
    np.testing.assert_allclose(torch.diagonal(same).numpy(), 1.0)
    far = torch.eye(4, dtype=torch.float64)
    far[0, 3] = 100.0
    assert (
        float(keypoint_patch_overlap(t(kp), t(dense), t(kp), t(dense), far, 1.0, 0.05).max()) == 0
    )

    dense_b = rng.uniform(-3, 3, size=(250, 3))
    kp_b = dense_b[rng.choice(250, 9, replace=False)]
    T = _rigid(12, scale=0.5)
    T[:3, :3] = Rotation.from_euler("z", 20, degrees=True).as_matrix()
    got = keypoint_patch_overlap(t(kp), t(dense), t(kp_b), t(dense_b), t(T), 1.2, 0.4)
    want = _brute_overlap(kp, dense, kp_b, dense_b, T, 1.2, 0.4)
    np.testing.assert_allclose(got.numpy(), want, atol=1e-12)
    assert 0 < (want > 0).sum() < want.size  # a non-trivial case
    assert got.dtype == torch.float64 and got.shape == (12, 9)


def _separated_descriptors(n: int, dim: int, seed: int) -> torch.Tensor:
    """n orthonormal descriptors: distances sqrt(2) > 1.4 between different ones."""
    q, _ = np.linalg.qr(np.random.default_rng(seed).normal(size=(dim, n)))
    return torch.from_numpy(q.T.copy())


def test_circle_loss_prefers_aligned_descriptors() -> None:
    n = 16
    overlap = torch.zeros(n, n, dtype=torch.float64)
    overlap.fill_diagonal_(0.5)
    overlap[0, 1] = 0.05  # ignored (between 0 and the positive threshold)
    aligned = _separated_descriptors(n, 32, 0)
    rand_a = torch.nn.functional.normalize(torch.randn(n, 32, dtype=torch.float64), dim=1)
    rand_b = torch.nn.functional.normalize(torch.randn(n, 32, dtype=torch.float64), dim=1)
    good = overlap_aware_circle_loss(aligned, aligned, overlap)
    bad = overlap_aware_circle_loss(rand_a, rand_b, overlap)
    assert float(good) < float(bad)
    # perfect separation: every pair past its optimum, the loss is its floor with zero gradient
    # log(1 + n_pos * n_neg) per anchor; anchor a0 (and b1) has n - 2 negatives, the others n - 1
    floor = ((n - 1) * math.log(1.0 + (n - 1)) + math.log(1.0 + (n - 2))) / n
    assert float(good) == pytest.approx(floor, rel=1e-6)
    a = aligned.clone().requires_grad_(True)
    loss = overlap_aware_circle_loss(a, aligned, overlap, normalize=True)
    loss.backward()
    assert a.grad is not None and float(a.grad.abs().max()) < 1e-9
    assert float(loss.detach()) == pytest.approx(float(good) / 24.0, rel=1e-6)


def test_circle_loss_skips_anchors_and_stays_finite() -> None:
    overlap = torch.zeros(4, 5)
    zero = overlap_aware_circle_loss(torch.randn(4, 8), torch.randn(5, 8), overlap)
    assert float(zero) == 0.0  # no positive anywhere: every anchor skipped
    overlap[0, 0] = 1.0
    gen = torch.Generator().manual_seed(0)
    desc_a = (0.2 * torch.randn(4, 8, generator=gen, dtype=torch.float64)).requires_grad_(True)
    desc_b = 0.2 * torch.randn(5, 8, generator=gen, dtype=torch.float64)
    # one valid anchor each way: a0 (positive b0, negatives b1..b4) and b0 (positive a0,
    # negatives a1..a3); the other anchors have no positive and must not count
    loss = overlap_aware_circle_loss(desc_a, desc_b, overlap)
    D = torch.cdist(desc_a, desc_b).detach().numpy()

    def anchor(d_pos: float, d_negs: np.ndarray) -> float:
        logit_p = 24.0 * max(0.0, d_pos - 0.1) * (d_pos - 0.1)
        logit_n = 24.0 * np.maximum(0.0, 1.4 - d_negs) * (1.4 - d_negs)
        return float(np.log1p(np.exp(logit_p) * np.exp(logit_n).sum()))

    want = 0.5 * (anchor(D[0, 0], D[0, 1:]) + anchor(D[0, 0], D[1:, 0]))
    assert loss.item() == pytest.approx(want, rel=1e-9)
    alone = overlap_aware_circle_loss(desc_a[:1], desc_b[:1], overlap[:1, :1])
    assert alone.item() == 0.0  # a0-b0 alone: no negatives, skipped
    loss.backward()
    assert desc_a.grad is not None
    assert float(desc_a.grad[1:].abs().sum()) > 0  # a1..a3 act as negatives of b0
    # extreme values: huge descriptors and a huge scale stay finite, gradients too
    big = (torch.randn(4, 8) * 1e4).requires_grad_(True)
    huge = overlap_aware_circle_loss(big, torch.randn(5, 8) * 1e4, overlap, log_scale=1e3)
    huge.backward()
    assert torch.isfinite(huge) and big.grad is not None and torch.isfinite(big.grad).all()
    same = torch.zeros(4, 8, requires_grad=True)  # zero distances everywhere
    z = overlap_aware_circle_loss(same, torch.zeros(5, 8), overlap)
    z.backward()
    assert torch.isfinite(z) and same.grad is not None and torch.isfinite(same.grad).all()


def test_circle_loss_sqrt_overlap_weighting() -> None:
    desc_a = torch.tensor([[1.0, 0.0]], dtype=torch.float64)
    desc_b = torch.tensor([[0.0, 1.0], [-1.0, 0.0]], dtype=torch.float64)
    d_pos, d_neg = math.sqrt(2.0), 2.0
    for lam in (0.25, 1.0):
        overlap = torch.tensor([[lam, 0.0]], dtype=torch.float64)
        got = overlap_aware_circle_loss(desc_a, desc_b, overlap, log_scale=2.0)
        logit_p = 2.0 * (d_pos - 0.1) ** 2 * math.sqrt(lam)
        logit_n = 2.0 * max(0.0, 1.4 - d_neg) * (1.4 - d_neg)
        row = math.log1p(math.exp(logit_p + logit_n))
        # the column direction: b0 has the positive a0 but no negative, b1 no positive: skipped
        assert float(got) == pytest.approx(row, rel=1e-9)


def test_transformation_loss() -> None:
    pts = torch.randn(100, 3, dtype=torch.float64)
    T = torch.from_numpy(_rigid(13))
    assert float(transformation_loss(T, T, pts)) == pytest.approx(0.0, abs=1e-20)
    shifted = T.clone()
    shifted[:3, 3] += torch.tensor([0.3, 0.0, 0.4], dtype=torch.float64)
    assert float(transformation_loss(shifted, T, pts)) == pytest.approx(0.25)
    rotated = torch.from_numpy(_rigid(14))
    assert float(transformation_loss(rotated, T, pts)) > 0


def test_chamfer_loss() -> None:
    kp_a = torch.randn(30, 3, dtype=torch.float64)
    T = torch.from_numpy(_rigid(15))
    kp_b = transform(T, kp_a)[torch.randperm(30)]
    assert float(chamfer_loss(kp_a, kp_b, T)) == pytest.approx(0.0, abs=1e-20)
    moved = kp_b + torch.tensor([0.0, 0.0, 1e-3], dtype=torch.float64)
    assert float(chamfer_loss(kp_a, moved, T)) == pytest.approx(1e-6, rel=1e-6)
    one = torch.zeros(1, 3, dtype=torch.float64)
    two = torch.tensor([[1.0, 0, 0], [3.0, 0, 0]], dtype=torch.float64)
    # a->b: 1; b->a: (1 + 9) / 2; loss = 0.5 * 1 + 0.5 * 5
    assert float(chamfer_loss(one, two, torch.eye(4, dtype=torch.float64))) == pytest.approx(3.0)


def test_gmld_loss_terms_and_gradients() -> None:
    rng = np.random.default_rng(16)
    dense = torch.from_numpy(rng.uniform(-6, 6, size=(400, 3)).astype(np.float32))
    kp = dense[torch.from_numpy(rng.choice(400, 40, replace=False))]
    T = torch.from_numpy(_rigid(17, scale=1.0).astype(np.float32))
    feats = torch.nn.functional.normalize(torch.randn(40, 16), dim=1).requires_grad_(True)
    kp_a = kp.clone().requires_grad_(True)

    def out(points: torch.Tensor, keypoints: torch.Tensor, desc: torch.Tensor) -> Descriptors:
        n = len(keypoints)
        return Descriptors(keypoints, desc, torch.eye(3).expand(n, 3, 3), torch.zeros(n, 3), points)

    terms = GmldLoss(patch_radius=1.5, overlap_threshold_m=0.3, s=32, svd_temperature=0.1)(
        out(dense, kp_a, feats), out(transform(T, dense), transform(T, kp), feats.detach()), T
    )
    assert set(terms) >= {"circle", "transformation", "chamfer", "total"}
    total = terms["circle"] + terms["transformation"] + terms["chamfer"]
    assert terms["total"].item() == pytest.approx(total.item(), rel=1e-6)
    assert terms["chamfer"].item() == pytest.approx(0.0, abs=1e-9)
    assert float(terms["positives"]) >= 40
    terms["total"].backward()
    assert feats.grad is not None and torch.isfinite(feats.grad).all()
    assert kp_a.grad is not None and torch.isfinite(kp_a.grad).all()


# --- augmentation -------------------------------------------------------------------------------


def test_augmentation_is_deterministic_and_bounded() -> None:
    T1 = random_rigid(np.random.default_rng(3))
    T2 = random_rigid(np.random.default_rng(3))
    np.testing.assert_array_equal(T1, T2)
    assert not np.allclose(T1, random_rigid(np.random.default_rng(4)))
    for seed in range(20):
        T = random_rigid(np.random.default_rng(seed))
        np.testing.assert_allclose(T[:3, :3] @ T[:3, :3].T, np.eye(3), atol=1e-12)
        assert np.all(np.abs(T[:3, 3]) <= [2, 2, 1])
        tilt = np.degrees(np.arccos(np.clip(T[2, 2], -1, 1)))  # angle of the z axis
        assert tilt <= 3 * math.sqrt(2) + 1e-9
    pts = np.random.default_rng(0).normal(size=(1000, 3)).astype(np.float32)
    a = augment_cloud(pts, np.random.default_rng(5))
    b = augment_cloud(pts, np.random.default_rng(5))
    np.testing.assert_array_equal(a, b)
    assert a.shape == (900, 3) and a.dtype == np.float32
    assert 0.005 < float(np.std(a - pts[_kept(pts, a)])) < 0.02


def _kept(pts: np.ndarray, aug: np.ndarray) -> np.ndarray:
    from scipy.spatial import cKDTree

    return cKDTree(pts).query(aug)[1]


def test_augment_pair_keeps_ground_truth() -> None:
    rng = np.random.default_rng(21)
    a = rng.normal(size=(500, 3)) * 4
    T_b_a = _rigid(22)
    b = a @ T_b_a[:3, :3].T + T_b_a[:3, 3]
    a2, b2, T2 = augment_pair(a, b, T_b_a, np.random.default_rng(1), drop=0.0, jitter_sigma=0.0)
    np.testing.assert_allclose(a2 @ T2[:3, :3].T + T2[:3, 3], b2, atol=1e-4)
    assert not np.allclose(T2, T_b_a)


# --- pairs --------------------------------------------------------------------------------------


def _straight_world(n: int, step: float, seed: int = 0) -> tuple[np.ndarray, list[np.ndarray]]:
    """Sensors every ``step`` m along x in a fixed random scene; clouds in the sensor frame."""
    rng = np.random.default_rng(seed)
    scene = np.c_[
        rng.uniform(-10, 10 + n * step, 6000), rng.uniform(-8, 8, 6000), rng.uniform(-1, 3, 6000)
    ]
    T = np.tile(np.eye(4), (n, 1, 1))
    T[:, 0, 3] = np.arange(n) * step
    clouds = []
    for k in range(n):
        local = scene - T[k, :3, 3]
        clouds.append(local[np.linalg.norm(local[:, :2], axis=1) < 8].astype(np.float32))
    return T, clouds


def test_mine_pairs_straight_trajectory() -> None:
    T, clouds = _straight_world(8, 2.0)
    sessions = ["s0"] * 4 + ["s1"] * 4
    pairs = mine_pairs(T, sessions, max_distance=4.5, min_overlap=0.3, clouds=clouds)
    got = set(zip(pairs["i"].to_list(), pairs["j"].to_list(), strict=True))
    want = {(i, j) for i in range(8) for j in range(i + 1, 8) if j - i <= 2}
    assert got == want
    T_j_i = transforms_of(pairs["T_j_i"])
    for (i, j), Tji in zip(zip(pairs["i"], pairs["j"], strict=True), T_j_i, strict=True):
        np.testing.assert_allclose(Tji, inverse(T[j]) @ T[i], atol=1e-12)
    assert pairs["overlap"].min() >= 0.3
    np.testing.assert_allclose(pairs["distance"].to_numpy(), 2.0 * (pairs["j"] - pairs["i"]))
    inter = mine_pairs(T, sessions, max_distance=4.5, clouds=clouds, include_intra_session=False)
    assert set(zip(inter["i"], inter["j"], strict=True)) == {(2, 4), (3, 4), (3, 5)}
    gap = mine_pairs(T, sessions, max_distance=4.5, clouds=clouds, min_index_gap=2)
    assert (0, 1) not in set(zip(gap["i"], gap["j"], strict=True))
    strict = mine_pairs(T, sessions, max_distance=4.5, clouds=clouds, min_overlap=0.99)
    assert strict.height == 0 and "T_j_i" in strict.columns
    ev = evaluation_pairs(T, sessions, max_distance=2.5)
    assert set(zip(ev["i"], ev["j"], strict=True)) == {(3, 4)}
    assert ev["overlap"].null_count() == 1


def test_pair_dataset_crops_and_augments() -> None:
    T, clouds = _straight_world(3, 2.0)
    pairs = mine_pairs(T, ["s"] * 3, max_distance=3.0, clouds=clouds)
    plain = PairDataset(clouds, pairs, crop_radius=5.0, max_points=500)
    a, b, T_b_a = plain[0]
    assert a.shape == (500, 3) and b.shape[0] <= 500 and T_b_a.shape == (4, 4)
    assert float(a.norm(dim=1).max()) <= 5.0 + 1e-5
    aug = PairDataset(clouds, pairs, augment=True, seed=3, max_points=2000)
    a1, b1, T1 = aug[1]
    a2, _, T2 = aug[1]
    torch.testing.assert_close(a1, a2)
    torch.testing.assert_close(T1, T2)
    aug.set_epoch(1)
    assert not torch.allclose(aug[1][2], T1)
    # the augmented ground truth still aligns the clouds: most of a lands near b
    from scipy.spatial import cKDTree

    moved = transform(T1.double(), a1.double()).numpy()
    d, _ = cKDTree(b1.numpy()).query(moved)
    assert np.mean(d < 0.5) > 0.5
    with pytest.raises(IndexError):
        aug[len(aug)]


def test_pair_dataset_random_crop_radius() -> None:
    T, clouds = _straight_world(3, 2.0)
    pairs = mine_pairs(T, ["s"] * 3, max_distance=3.0, clouds=clouds)
    data = PairDataset(clouds, pairs, crop_radius=8.0, crop_radius_min=1.0)
    radii = []
    for epoch in range(40):
        data.set_epoch(epoch)
        a, b, _ = data[0]
        radii.append(max(float(a.norm(dim=1).max()), float(b.norm(dim=1).max())))
    # drawn in [1, 8] but never below 1.5 x the 2 m between the sensors of pair 0
    assert 2.9 < min(radii) < 4.5 and 6.5 < max(radii) <= 8.0 + 1e-5
    fixed = PairDataset(clouds, pairs, crop_radius=5.0)
    assert float(fixed[0][0].norm(dim=1).max()) <= 5.0 + 1e-5
    with pytest.raises(ValueError, match="crop_radius_min"):
        PairDataset(clouds, pairs, crop_radius=5.0, crop_radius_min=6.0)


def _tilt_deg(T: torch.Tensor) -> float:
    """Angle between the z axes of the two augmented frames of a pair's ``T_b_a``."""
    return math.degrees(math.acos(max(-1.0, min(1.0, float(T[2, 2])))))


def test_pair_dataset_tilt_range_is_configurable() -> None:
    T, clouds = _straight_world(3, 2.0)
    pairs = mine_pairs(T, ["s"] * 3, max_distance=3.0, clouds=clouds)

    def tilts(deg: float) -> list[float]:
        data = PairDataset(clouds, pairs, augment=True, seed=1, roll_pitch_deg=deg)
        out = []
        for epoch in range(60):
            data.set_epoch(epoch)
            out.append(_tilt_deg(data[0][2]))
        return out

    small, large = tilts(3.0), tilts(15.0)
    # two independent tilts of at most sqrt(2) x the bound each
    assert max(small) <= 2 * 3 * math.sqrt(2) + 1e-3
    assert max(large) <= 2 * 15 * math.sqrt(2) + 1e-3 and max(large) > 2 * 3 * math.sqrt(2)
    assert np.median(large) > 3 * np.median(small)


def test_load_keyframes_and_ground_truth_roundtrip(tmp_path: Path) -> None:
    T, clouds = _straight_world(4, 2.0)
    stamps = np.arange(4, dtype=np.int64) * 100_000_000 + 1_000
    work = tmp_path / "work"
    for name, rows in (("s0", [0, 1]), ("s1", [2, 3])):
        table = {
            "session": [name] * 2,
            "keyframe": np.arange(2, dtype=np.int32),
            "stamp_ns": stamps[rows],
            "sensor_frame": ["lidar"] * 2,
            "T_odom_sensor": transforms_column(T[rows]),
            "num_points": np.array([len(clouds[r]) for r in rows], np.int32),
            "points": points_column([clouds[r] for r in rows]),
            "intensity": [None, None],
        }
        import pyarrow as pa

        arrow = pa.table(
            {k: v if isinstance(v, pa.Array) else pa.array(v) for k, v in table.items()}
        )
        arrow = arrow.set_column(7, "intensity", pa.array([None, None], pa.list_(pa.float32())))
        write_table("keyframes", arrow, work / "keyframes" / f"{name}.parquet")
    frames = load_keyframes(work)
    assert frames.height == 4 and frames.columns[:3] == ["session", "keyframe", "stamp_ns"]
    np.testing.assert_array_equal(clouds_of(frames["points"])[3], clouds[3])
    assert load_keyframes(work, ["s1"]).height == 2

    t = T[:, :3, 3]
    gt = pl.DataFrame(
        {
            "session": ["s0", "s0", "s1", "s1"],
            "keyframe": [0, 1, 0, 1],
            "stamp_ns": stamps,
            "x": t[:, 0],
            "y": t[:, 1],
            "z": t[:, 2],
            "qx": np.zeros(4),
            "qy": np.zeros(4),
            "qz": np.zeros(4),
            "qw": np.ones(4),
        }
    )
    gt.write_parquet(tmp_path / "ground_truth.parquet")
    truth = load_ground_truth(tmp_path / "ground_truth.parquet")
    joined = attach_ground_truth(frames, truth)
    np.testing.assert_allclose(transforms_of(joined["T_world_sensor"]), T, atol=1e-12)
    late = truth.with_columns(pl.col("stamp_ns") + 5)
    assert attach_ground_truth(frames, late, tolerance_ns=10).height == 4


def test_load_ground_truth_balm_csv() -> None:
    path = SHARED_DATA / "balm_realworld" / "ground_truth.csv"
    if not path.is_file():
        pytest.skip(f"BALM ground truth not found at {path} (../shared/data)")
    truth = load_ground_truth(path, BALM_SESSIONS)
    assert set(truth["session"].unique()) == {"session_a", "session_b"}
    assert truth["stamp_ns"].dtype == pl.Int64
    T = transforms_of(truth["T_world_sensor"])
    np.testing.assert_allclose(
        T[:, :3, :3] @ np.swapaxes(T[:, :3, :3], 1, 2),
        np.broadcast_to(np.eye(3), (len(T), 3, 3)),
        atol=1e-6,
    )
    raw = pl.read_csv(path).row(0, named=True)
    want = from_translation_quaternion(
        np.array([raw["x"], raw["y"], raw["z"]]),
        np.array([raw["qx"], raw["qy"], raw["qz"], raw["qw"]]),
    )
    first = truth.filter(pl.col("session") == BALM_SESSIONS[raw["session"]]).sort("stamp_ns")
    np.testing.assert_allclose(transforms_of(first["T_world_sensor"])[0], want, atol=1e-12)
