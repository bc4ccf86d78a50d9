"""Baselines: Scan Context (descriptor, yaw, retrieval) and FPFH + RANSAC on synthetic scenes."""

from __future__ import annotations

import numpy as np
import pytest
from numpy.typing import NDArray

from gmld_logs.baselines.fpfh_ransac import fpfh_ransac
from gmld_logs.baselines.scan_context import ScanContext
from gmld_logs.errors import StageError
from gmld_logs.eval.registration import (
    evaluate_registration,
    pairs_within,
    registration_errors,
    relative_ground_truth,
)

SENSOR_HEIGHT = 2.0


def _rz(yaw_deg: float) -> NDArray:
    c, s = np.cos(np.radians(yaw_deg)), np.sin(np.radians(yaw_deg))
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _sc_scene(seed: int, n_boxes: int = 60) -> NDArray:
    """Ground out to 80 m plus boxes of 1-10 m height, in a sensor frame 2 m above the ground."""
    rng = np.random.default_rng(seed)
    r = 80 * np.sqrt(rng.uniform(0, 1, 30_000))
    a = rng.uniform(0, 2 * np.pi, len(r))
    ground = np.column_stack(
        [r * np.cos(a), r * np.sin(a), rng.normal(-SENSOR_HEIGHT, 0.02, len(r))]
    )
    boxes = []
    for _ in range(n_boxes):
        centre = rng.uniform(-60, 60, 2)
        size = np.array([*rng.uniform(1, 6, 2), rng.uniform(1, 10)])
        u = rng.uniform(0, 1, (300, 3)) * size
        boxes.append(np.column_stack([centre + u[:, :2] - size[:2] / 2, u[:, 2] - SENSOR_HEIGHT]))
    return np.concatenate([ground, *boxes])


def test_scan_context_descriptor_matches_a_reference_loop() -> None:
    sc = ScanContext()
    pts = _sc_scene(0, n_boxes=5)[::20]
    desc, key = sc.describe(pts)
    ref = np.full((20, 60), -np.inf)
    for x, y, z in pts:  # the textbook definition, one point at a time (test reference only)
        r = np.hypot(x, y)
        if r >= 80:
            continue
        ring = min(int(r / 80 * 20), 19)
        sector = min(int(np.mod(np.arctan2(y, x), 2 * np.pi) / (2 * np.pi) * 60), 59)
        ref[ring, sector] = max(ref[ring, sector], z + 2.0)
    ref[np.isneginf(ref)] = 0.0
    np.testing.assert_allclose(desc, ref)
    np.testing.assert_allclose(key, ref.mean(axis=1))
    assert desc.shape == (20, 60) and key.shape == (20,)


@pytest.mark.parametrize("yaw", [30.0, 37.0, -100.0, 178.0])
def test_scan_context_rotated_scene_gives_small_distance_and_yaw(yaw: float) -> None:
    sc = ScanContext()
    a = _sc_scene(1)
    b = a @ _rz(yaw)  # the same place seen by a sensor turned by +yaw: p_b = Rz(yaw)^T p_a
    da, _ = sc.describe(a)
    db, _ = sc.describe(b)
    d, est_yaw = sc.distance(da, db)
    err = abs((est_yaw - yaw + 180.0) % 360.0 - 180.0)
    assert err <= 6.0
    if yaw % 6 == 0:  # whole sectors: the same descriptor, rolled
        assert d < 1e-6 and err < 1e-9
    else:  # cells straddle sector borders: ~0.05-0.22 on this scene
        assert d < 0.25
    unrelated, _ = sc.describe(_sc_scene(2))
    d_other, _ = sc.distance(da, unrelated)
    assert d_other > 0.5  # ~0.6-0.7 for unrelated scenes
    assert d_other > 2.5 * d


def test_scan_context_query_retrieves_the_place_and_honours_the_mask() -> None:
    sc = ScanContext(n_candidates=3)
    db_clouds = [_sc_scene(10 + i, n_boxes=30) for i in range(8)]
    rng = np.random.default_rng(5)
    yaws = rng.uniform(-180, 180, 8)
    queries = [
        c @ _rz(y) + rng.normal(0, 0.05, c.shape) for c, y in zip(db_clouds, yaws, strict=True)
    ]
    dd, dk = sc.describe_many(db_clouds)
    qd, qk = sc.describe_many(queries)
    idx, dist, est_yaw = sc.query(qd, qk, dd, dk)
    assert idx.tolist() == list(range(8))
    assert np.all(dist < 0.3)
    err = np.abs((est_yaw + yaws + 180.0) % 360.0 - 180.0)  # the database scan in the query's frame
    assert np.all(err <= 6.0)
    # excluding the true place for query 0, and everything for query 1
    allowed = np.ones((8, 8), bool)
    allowed[0, 0] = False
    allowed[1] = False
    idx_m, dist_m, _ = sc.query(qd, qk, dd, dk, allowed)
    assert idx_m[0] not in (0, -1) and dist_m[0] > 0.4
    assert idx_m[1] == -1 and dist_m[1] == np.inf
    assert idx_m[2:].tolist() == list(range(2, 8))
    cand = sc.candidates(qk, dk, allowed)
    assert cand.shape == (8, 3) and np.all(cand[1] == -1)
    assert np.all(allowed[np.arange(8)[:, None].repeat(3, 1)[cand >= 0], cand[cand >= 0]])


def _structured_scene(seed: int) -> NDArray:
    """Ground, two walls and boxes (surface samples) in a 20 m square."""
    rng = np.random.default_rng(seed)
    half = 10.0
    parts = [np.column_stack([rng.uniform(-half, half, (6000, 2)), np.full(6000, -1.8)])]
    for _ in range(12):
        centre = np.array([*rng.uniform(-half + 2, half - 2, 2), 0.0])
        size = np.array([*rng.uniform(1, 4, 2), rng.uniform(1, 4)])
        centre[2] = -1.8 + size[2] / 2
        for axis in range(3):
            n = int(150 * size.sum())
            u = rng.uniform(-0.5, 0.5, (n, 3)) * size
            u[:, axis] = size[axis] / 2 * rng.choice([-1.0, 1.0], n)
            parts.append(centre + u)
    parts.append(
        np.column_stack(
            [rng.uniform(-half, half, 2000), np.full(2000, half), rng.uniform(-1.8, 2.0, 2000)]
        )
    )
    parts.append(
        np.column_stack(
            [np.full(2000, -half), rng.uniform(-half, half, 2000), rng.uniform(-1.8, 2.0, 2000)]
        )
    )
    return np.concatenate(parts)


def test_fpfh_ransac_recovers_a_known_transform() -> None:
    rng = np.random.default_rng(0)
    a = _structured_scene(0)
    T_b_a = np.eye(4)
    T_b_a[:3, :3] = _rz(10.0)
    T_b_a[:3, 3] = [2.0, 0.0, 0.0]
    b = a @ T_b_a[:3, :3].T + T_b_a[:3, 3]
    b = b[rng.permutation(len(b))] + rng.normal(0, 0.01, b.shape)
    T, fitness, seconds = fpfh_ransac(a, b, seed=0)
    assert T.shape == (4, 4) and T.dtype == np.float64
    re, te = registration_errors(T, T_b_a)
    assert re[0] < 2.0 and te[0] < 0.3
    assert fitness > 0.5 and seconds > 0
    res = evaluate_registration(np.stack([T, np.full((4, 4), np.nan)]), np.stack([T_b_a] * 2))
    assert res.recall == 0.5 and res.mean_te_m == pytest.approx(te[0])
    with pytest.raises(StageError, match="points_a"):
        fpfh_ransac(a[:2], b)


def test_scan_context_candidates_widen_the_search_past_excluded_neighbours() -> None:
    rng = np.random.default_rng(9)
    sc = ScanContext(n_candidates=10)
    db_keys = rng.normal(size=(600, 20))
    q_keys = rng.normal(size=(40, 20))
    d = np.linalg.norm(q_keys[:, None] - db_keys[None], axis=2)
    order = np.argsort(d, axis=1)
    allowed = np.ones(d.shape, bool)
    np.put_along_axis(allowed, order[:, :150], False, axis=1)  # the 150 nearest are excluded
    allowed[5] = False
    allowed[5, order[5, -3:]] = True  # query 5: only its 3 farthest keys remain
    cand = sc.candidates(q_keys, db_keys, allowed)
    expected = order[:, 150:160]
    rows = np.arange(40) != 5
    np.testing.assert_array_equal(cand[rows], expected[rows])
    assert cand[5, :3].tolist() == order[5, -3:].tolist() and np.all(cand[5, 3:] == -1)


def test_scan_context_distance_equals_the_shift_by_shift_definition() -> None:
    rng = np.random.default_rng(11)
    sc = ScanContext()
    pairs = []
    for _ in range(5):
        a, b = np.abs(rng.normal(size=(2, 20, 60)))
        a[:, rng.uniform(size=60) < 0.3] = 0.0  # empty columns
        b[:, rng.uniform(size=60) < 0.3] = 0.0
        pairs.append((a, b))
    for a, b in pairs:
        best = (np.inf, 0)
        for s in range(60):  # textbook: roll b, mean cosine over columns both occupied
            bs = np.roll(b, -s, axis=1)
            both = (np.linalg.norm(a, axis=0) > 0) & (np.linalg.norm(bs, axis=0) > 0)
            cos = (a * bs).sum(0)[both] / (
                np.linalg.norm(a, axis=0)[both] * np.linalg.norm(bs, axis=0)[both]
            )
            d = 1.0 - cos.mean()
            if d < best[0]:
                best = (d, s)
        d, yaw = sc.distance(a, b)
        assert d == pytest.approx(best[0], abs=1e-12)
        assert abs((yaw + best[1] * 6.0 + 180.0) % 360.0 - 180.0) < 1e-9
    empty = np.zeros((20, 60))
    assert sc.distance(empty, pairs[0][1])[0] == 1.0


def test_registration_pairs_and_relative_ground_truth() -> None:
    x = np.array([0.0, 1.0, 100.0, 4.0, 0.5, 30.0])
    pos = np.column_stack([x, np.zeros(6), np.zeros(6)])
    assert pairs_within(pos, min_index_gap=2).tolist() == [[3, 0], [4, 0], [4, 1]]
    everything = [[1, 0], [3, 0], [3, 1], [4, 0], [4, 1], [4, 3]]
    assert pairs_within(pos, min_index_gap=0).tolist() == everything
    sessions = ["a", "a", "b", "b", "b", "a"]
    assert pairs_within(pos, sessions=sessions).tolist() == [[3, 0], [3, 1], [4, 0], [4, 1]]
    Ta = np.eye(4)
    Ta[:3, :3] = _rz(90.0)
    Ta[:3, 3] = [1.0, 0.0, 0.0]
    Tb = np.eye(4)
    Tb[:3, 3] = [1.0, 2.0, 0.0]
    T_a_b = relative_ground_truth(Ta, Tb)
    np.testing.assert_allclose(T_a_b[:3, 3], [2.0, 0.0, 0.0], atol=1e-12)  # b is 2 m ahead of a
    re, te = registration_errors(T_a_b, np.eye(4))
    assert te[0] == pytest.approx(2.0) and re[0] == pytest.approx(90.0)
