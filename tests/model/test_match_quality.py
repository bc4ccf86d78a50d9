"""Repeatability and descriptor precision separate keypoint failures from descriptor failures."""

from __future__ import annotations

import math

import numpy as np
from scipy.spatial.transform import Rotation

from gmld_logs.model.match_quality import keypoint_outcomes, match_quality, squared_distances


def _pose(rng: np.random.Generator) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = Rotation.from_euler("z", rng.uniform(-180, 180), degrees=True).as_matrix()
    T[:3, 3] = rng.uniform(-3, 3, 3)
    return T


def _cloud_b(kp_a: np.ndarray, T_b_a: np.ndarray, order: np.ndarray) -> np.ndarray:
    return (kp_a @ T_b_a[:3, :3].T + T_b_a[:3, 3])[order]


def _same_keypoints(seed: int, n: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """``kp_a, desc, T_b_a, kp_b``: n keypoints seen again by b, in order, with 16-d descriptors."""
    rng = np.random.default_rng(seed)
    kp_a = rng.uniform(-20, 20, (n, 3))
    desc = rng.normal(size=(n, 16))
    T = _pose(rng)
    return kp_a, desc, T, _cloud_b(kp_a, T, np.arange(n))


def test_distinct_descriptors_of_the_same_keypoints_match_every_one() -> None:
    rng = np.random.default_rng(0)
    kp_a = rng.uniform(-20, 20, (200, 3))
    desc = rng.normal(size=(200, 32))
    T = _pose(rng)
    order = rng.permutation(200)
    q = match_quality(kp_a, desc, _cloud_b(kp_a, T, order), desc[order], T)
    assert q.repeatability == 1.0
    assert q.precision == 1.0
    assert q.mutual == 200 and q.mutual_precision == 1.0


def test_descriptors_unrelated_to_the_keypoints_match_about_by_chance() -> None:
    rng = np.random.default_rng(1)
    kp_a = rng.uniform(-20, 20, (300, 3))
    T = _pose(rng)
    order = rng.permutation(300)
    q = match_quality(
        kp_a, rng.normal(size=(300, 32)), _cloud_b(kp_a, T, order), rng.normal(size=(300, 32)), T
    )
    assert q.repeatability == 1.0  # the keypoints are all there ...
    assert q.precision < 0.05  # ... but the descriptors cannot find them


def test_repeatability_counts_only_keypoints_with_a_counterpart() -> None:
    kp_a, desc, T, kp_b = _same_keypoints(2, 100)
    kp_b[60:] += 5.0  # 40 keypoints of b moved far from their counterparts in a
    q = match_quality(kp_a, desc, kp_b, desc, T)
    assert q.repeatability <= 0.65 and q.repeatability >= 0.6
    assert q.precision == 1.0  # the 60 repeatable keypoints still match by descriptor


def test_empty_clouds_give_nan_not_an_error() -> None:
    q = match_quality(
        np.zeros((0, 3)), np.zeros((0, 8)), np.ones((3, 3)), np.ones((3, 8)), np.eye(4)
    )
    assert math.isnan(q.repeatability) and q.mutual == 0


def test_squared_distances_match_the_direct_formula() -> None:
    rng = np.random.default_rng(3)
    a, b = rng.normal(size=(7, 5)), rng.normal(size=(4, 5))
    direct = ((a[:, None] - b[None]) ** 2).sum(-1)
    np.testing.assert_allclose(squared_distances(a, b), direct, atol=1e-12)


def test_keypoint_outcomes_name_the_wrong_matches_and_how_far_off_they_land() -> None:
    kp_a, desc, T, kp_b = _same_keypoints(4, 50)
    desc_b = desc.copy()
    desc_b[[0, 1]] = desc_b[[1, 0]]  # keypoints 0 and 1 swap descriptors
    k = keypoint_outcomes(kp_a, desc, kp_b, desc_b, T)
    assert k.repeatable.all()
    assert not k.correct[0] and not k.correct[1] and k.correct[2:].all()
    assert k.nearest[0] == 1 and k.nearest[1] == 0
    assert k.mutual.all()  # a0 <-> b1 and a1 <-> b0 are each other's nearest
    np.testing.assert_allclose(k.error[0], np.linalg.norm(kp_a[0] - kp_a[1]), rtol=1e-9)
    assert np.all(k.error[2:] < 1e-9)
    q = match_quality(kp_a, desc, kp_b, desc_b, T)
    assert q.precision == float(k.correct[k.repeatable].mean())
