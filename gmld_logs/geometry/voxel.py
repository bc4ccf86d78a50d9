"""Voxel-grid downsampling: the mean of the points (and of their attributes) in each voxel."""

from __future__ import annotations

import numpy as np
from numba import njit
from numpy.typing import NDArray


@njit(cache=True, nogil=True)
def _first_appearance(keys: NDArray[np.int64]) -> tuple[NDArray[np.int64], int]:
    """Number the distinct rows of ``keys (n, 3)`` in order of first appearance, with an
    open-addressing hash table (linear probing, at most half full): O(n), no sort."""
    n = keys.shape[0]
    size = 1
    while size < 2 * n:
        size *= 2
    mask = size - 1
    slot_row = np.full(size, -1, np.int64)  # first row of the voxel in each slot
    slot_id = np.empty(size, np.int64)
    inverse = np.empty(n, np.int64)
    count = 0
    for i in range(n):
        x, y, z = keys[i, 0], keys[i, 1], keys[i, 2]
        h = (x * 73856093) ^ (y * 19349663) ^ (z * 83492791)
        h = (h ^ (h >> 29)) * 0x27D4EB2F165667C5  # mix the high bits into the slot
        j = (h ^ (h >> 32)) & mask
        while True:
            r = slot_row[j]
            if r < 0:
                slot_row[j] = i
                slot_id[j] = count
                inverse[i] = count
                count += 1
                break
            if keys[r, 0] == x and keys[r, 1] == y and keys[r, 2] == z:
                inverse[i] = slot_id[j]
                break
            j = (j + 1) & mask
    return inverse, count


def voxel_indices(points: NDArray[np.floating], voxel: float) -> tuple[NDArray[np.int64], int]:
    """``(inverse, n_voxels)``: the voxel of each point, numbered in order of first appearance."""
    keys = np.floor(np.asarray(points, dtype=np.float64).reshape(-1, 3) / voxel).astype(np.int64)
    inverse, count = _first_appearance(keys)
    return inverse, int(count)


def voxel_downsample(
    points: NDArray[np.floating], voxel: float, *attributes: NDArray[np.floating]
) -> tuple[NDArray[np.float32], ...]:
    """Mean point per occupied voxel of size ``voxel`` (m), and the mean of each attribute.

    Returns ``(points (M, 3) float32, attribute_1 (M,), ...)`` ordered by each voxel's first point.
    """
    if voxel <= 0:
        raise ValueError(f"voxel size must be > 0, got {voxel}")
    pts = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    if len(pts) == 0:
        return (np.zeros((0, 3), np.float32), *(np.zeros(0, np.float32) for _ in attributes))
    inverse, n = voxel_indices(pts, voxel)
    counts = np.bincount(inverse, minlength=n).astype(np.float64)
    mean = (
        np.stack([np.bincount(inverse, pts[:, k], n) for k in range(3)], axis=1) / counts[:, None]
    )
    means = [
        np.bincount(inverse, np.asarray(a, np.float64).reshape(-1), n) / counts for a in attributes
    ]
    return (mean.astype(np.float32), *(m.astype(np.float32) for m in means))
