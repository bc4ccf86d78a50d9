"""The KISS-Matcher baseline on a synthetic scene: a known transform found, bad input refused."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from numpy.typing import NDArray
from scipy.spatial.transform import Rotation

from gmld_logs.baselines.kiss_matcher import kiss_matcher
from gmld_logs.errors import StageError
from gmld_logs.eval.registration import registration_errors


def _scene(seed: int) -> NDArray[np.float32]:
    """Ground out to 30 m and 14 walls of random length, height and heading (a sensor frame)."""
    rng = np.random.default_rng(seed)
    parts = [np.c_[rng.uniform(-30, 30, (20_000, 2)), rng.normal(-1.8, 0.02, 20_000)]]
    for _ in range(14):
        centre, length = rng.uniform(-25, 25, 2), rng.uniform(3, 10)
        height, heading = rng.uniform(2, 6), rng.uniform(0, np.pi)
        s, z = rng.uniform(0, length, 2_000), rng.uniform(-1.8, height, 2_000)
        parts.append(np.c_[centre[0] + s * np.cos(heading), centre[1] + s * np.sin(heading), z])
    return np.concatenate(parts).astype(np.float32)


def test_recovers_a_known_transform(tmp_path: Path) -> None:
    T_b_a = np.eye(4)
    T_b_a[:3, :3] = Rotation.from_euler("zyx", [40.0, 1.0, -0.5], degrees=True).as_matrix()
    T_b_a[:3, 3] = [3.0, -2.0, 0.2]
    a = _scene(0)
    noise = np.random.default_rng(1).normal(0, 0.01, a.shape)
    b = (a @ T_b_a[:3, :3].T + T_b_a[:3, 3] + noise).astype(np.float32)
    np.save(tmp_path / "a.npy", a)  # the pair as a user would hand it over: files read back
    np.save(tmp_path / "b.npy", b)
    result = kiss_matcher(np.load(tmp_path / "a.npy"), np.load(tmp_path / "b.npy"))
    re, te = registration_errors(result.T_b_a, T_b_a)
    assert te[0] < 0.1 and re[0] < 0.5  # metres, degrees
    assert result.inliers >= 5 and result.seconds > 0
    T, inliers, seconds = result  # unpacks like fpfh_ransac's (T, evidence, seconds)
    assert (inliers, seconds) == (result.inliers, result.seconds)
    assert np.array_equal(T, result.T_b_a)


def test_too_few_inliers_is_a_failed_registration() -> None:
    a = _scene(0)
    result = kiss_matcher(a, a, min_inliers=10**9)  # no solution has that many inliers
    assert np.isnan(result.T_b_a).all()


def test_bad_clouds_are_refused() -> None:
    with pytest.raises(StageError, match="points_a: 2 finite points"):
        kiss_matcher(np.array([[0.0, 0, 0], [1, 0, 0], [np.nan, 0, 0]]), _scene(0))
    with pytest.raises(ValueError, match=r"points_b must be \(n, 3\)"):
        kiss_matcher(_scene(0), np.zeros((10, 4)))
