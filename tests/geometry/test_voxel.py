"""Voxel grouping: numbering by first appearance, and the per-voxel means."""

from __future__ import annotations

import numpy as np
import pytest

from gmld_logs.geometry.voxel import cell_sums, voxel_downsample, voxel_indices


def _reference(points: np.ndarray, voxel: float) -> list[int]:
    """The voxel number of each point by a plain dictionary of integer cells."""
    seen: dict[tuple[int, ...], int] = {}
    cells = np.floor(points.astype(np.float64) / voxel).astype(np.int64)
    return [seen.setdefault(tuple(c), len(seen)) for c in cells.tolist()]


@pytest.mark.parametrize("scale", [0.5, 20.0, 1e9])
def test_voxel_indices_number_cells_by_first_appearance(scale: float) -> None:
    rng = np.random.default_rng(3)
    points = rng.normal(0.0, scale, (3000, 3))
    points = np.concatenate([points, points[::7] + 1e-3 * scale])  # repeated cells
    inverse, count = voxel_indices(points, 0.3 * max(scale / 20.0, 1.0))
    expected = _reference(points, 0.3 * max(scale / 20.0, 1.0))
    assert inverse.tolist() == expected
    assert count == max(expected) + 1 < len(points)


def test_voxel_downsample_means_each_cell_in_order() -> None:
    points = np.array(
        [[0.1, 0.1, 0.1], [-0.2, 0.0, 0.0], [0.3, 0.2, 0.1], [-0.4, 0.1, 0.0], [5.0, 5.0, 5.0]]
    )
    intensity = np.array([1.0, 2.0, 3.0, 4.0, 5.0])
    down, mean_intensity = voxel_downsample(points, 1.0, intensity)
    np.testing.assert_allclose(
        down, [[0.2, 0.15, 0.1], [-0.3, 0.05, 0.0], [5.0, 5.0, 5.0]], rtol=1e-6
    )
    np.testing.assert_allclose(mean_intensity, [2.0, 3.0, 5.0])
    assert voxel_indices(np.zeros((0, 3)), 1.0)[1] == 0


def test_cell_sums_skip_non_finite_points_and_match_the_voxel_means() -> None:
    rng = np.random.default_rng(4)
    points = rng.normal(0.0, 10.0, (5000, 3))
    points[::50, 1] = np.nan
    points[7::50, 2] = np.inf
    cells, sums, counts = cell_sums(points, 0.5)
    finite = points[np.isfinite(points).all(axis=1)]
    assert counts.sum() == len(finite)
    (means,) = voxel_downsample(finite, 0.5)
    np.testing.assert_allclose(sums / counts[:, None], means, rtol=1e-5, atol=1e-5)
    np.testing.assert_array_equal(cells, np.floor(means / 0.5).astype(np.int64))
    with pytest.raises(ValueError, match="voxels"):
        cell_sums(np.array([[0.0, 0.0, 0.0], [1e6, 0.0, 0.0]]), 1.0, limit=1e5)
