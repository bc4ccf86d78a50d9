"""The grid neighbour search of the KPConv pyramid against scipy's cKDTree."""

from __future__ import annotations

import numpy as np
import pytest

from gmld_logs.model import grid_neighbors
from gmld_logs.model.grid_neighbors import SupportGrid
from gmld_logs.model.pyramid import radius_neighbors


def _distances(queries: np.ndarray, support: np.ndarray, idx: np.ndarray) -> np.ndarray:
    padded = np.vstack([support, np.full((1, 3), np.inf)])
    return np.linalg.norm(padded[idx] - queries[:, None, :], axis=-1)


@pytest.mark.parametrize(("radius", "limit"), [(0.8, 12), (2.5, 40), (1.0, 1)])
def test_grid_matches_kdtree(radius: float, limit: int) -> None:
    rng = np.random.default_rng(7)
    support = np.vstack(
        [
            np.c_[rng.uniform(-20, 20, (3000, 2)), rng.normal(0, 0.05, 3000)],  # ground
            np.c_[rng.uniform(-20, 20, 800), np.full(800, 9.0), rng.uniform(0, 5, 800)],
        ]
    ).astype(np.float32)
    # queries: the support itself, points between, and points outside its bounding box
    queries = np.vstack([support[:500], support[:500] + 0.37, [[60.0, 0, 0], [-24.0, 0, 0]]])
    want = radius_neighbors(queries, support, radius, limit)
    got = SupportGrid(support, radius * (1 + 1e-6)).neighbors(queries, radius * (1 + 1e-6), limit)
    assert got.shape == want.shape == (len(queries), limit)
    # the same neighbours, nearest first (random floats: no two distances are equal)
    np.testing.assert_array_equal(got, want)
    d = np.minimum(_distances(queries, support, got), 1e9)  # padding: far
    assert (np.diff(d, axis=1) >= 0).all()
    assert (d[got < len(support)] < radius * (1 + 1e-6)).all()
    assert (got[-2:] == len(support)).all()  # far outside: no neighbour at all


def test_grid_keeps_equal_distances_in_the_order_met_and_pads() -> None:
    support = np.array([[1, 0, 0], [-1, 0, 0], [0, 1, 0], [5, 5, 5]], np.float64)
    got = SupportGrid(support, 1.5).neighbors(np.zeros((1, 3)), 1.5, 5)
    assert sorted(got[0, :3].tolist()) == [0, 1, 2]
    assert got[0, 3:].tolist() == [4, 4]  # padding: len(support)
    assert SupportGrid(support, 1.5).neighbors(np.zeros((1, 3)), 1.0, 2).tolist() == [[4, 4]]


def test_grid_edge_cases(monkeypatch: pytest.MonkeyPatch) -> None:
    empty = SupportGrid(np.zeros((0, 3)), 1.0)
    assert empty.neighbors(np.zeros((2, 3)), 1.0, 3).tolist() == [[0, 0, 0]] * 2
    grid = SupportGrid(np.eye(3), 1.0)
    assert grid.neighbors(np.zeros((0, 3)), 1.0, 3).shape == (0, 3)
    with pytest.raises(ValueError, match="radius"):
        grid.neighbors(np.zeros((1, 3)), 1.5, 3)
    with pytest.raises(ValueError, match="finite"):
        grid.neighbors(np.full((1, 3), np.nan), 1.0, 3)
    # a cloud too wide for the cell index gets larger cells, with the same neighbours
    far = np.vstack([np.eye(3), [[1e5, 0, 0]]])
    monkeypatch.setattr(grid_neighbors, "MAX_CELLS", 1000)
    wide = SupportGrid(far, 1.5)
    assert wide.cell > 1.5
    want = radius_neighbors(far, far, 1.5, 4)  # the unit points are sqrt(2) apart
    got = wide.neighbors(far, 1.5, 4)
    np.testing.assert_array_equal(got[:, 0], want[:, 0])  # each point itself
    assert [sorted(r) for r in got.tolist()] == [sorted(r) for r in want.tolist()]
