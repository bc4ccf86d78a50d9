"""Voxel-grid downsampling: the mean of the points (and of their attributes) in each voxel."""

from __future__ import annotations

import numpy as np
from numba import njit
from numpy.typing import NDArray


@njit(cache=True, nogil=True, inline="always")
def _slot(x: int, y: int, z: int, mask: int) -> int:
    """First hash-table slot of the cell ``(x, y, z)``."""
    h = (x * 73856093) ^ (y * 19349663) ^ (z * 83492791)
    h = (h ^ (h >> 29)) * 0x27D4EB2F165667C5  # mix the high bits into the slot
    return (h ^ (h >> 32)) & mask


@njit(cache=True, nogil=True)
def _table_size(n: int) -> int:
    size = 1
    while size < 2 * n:
        size *= 2
    return size


@njit(cache=True, nogil=True)
def _first_appearance(keys: NDArray[np.int64]) -> tuple[NDArray[np.int64], int]:
    """Number the distinct rows of ``keys (n, 3)`` in order of first appearance, with an
    open-addressing hash table (linear probing, at most half full): O(n), no sort."""
    n = keys.shape[0]
    mask = _table_size(n) - 1
    slot_row = np.full(mask + 1, -1, np.int64)  # first row of the voxel in each slot
    slot_id = np.empty(mask + 1, np.int64)
    inverse = np.empty(n, np.int64)
    count = 0
    for i in range(n):
        x, y, z = keys[i, 0], keys[i, 1], keys[i, 2]
        j = _slot(x, y, z, mask)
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


@njit(cache=True, nogil=True)
def _cell_sums(
    points: NDArray[np.float64], voxel: float, limit: float
) -> tuple[NDArray[np.int64], NDArray[np.float64], NDArray[np.float64], bool]:
    """Cells, point sums and counts of the finite points, in order of first appearance; the
    flag is False (and the rest empty) when a cell index reaches ``limit``."""
    n = points.shape[0]
    mask = _table_size(n) - 1
    slot_id = np.full(mask + 1, -1, np.int64)
    cells = np.empty((n, 3), np.int64)
    sums = np.zeros((n, 3))
    counts = np.zeros(n)
    count = 0
    for i in range(n):
        px, py, pz = points[i, 0], points[i, 1], points[i, 2]
        if not (np.isfinite(px) and np.isfinite(py) and np.isfinite(pz)):
            continue
        fx, fy, fz = np.floor(px / voxel), np.floor(py / voxel), np.floor(pz / voxel)
        if max(abs(fx), abs(fy), abs(fz)) >= limit:
            return cells[:0], sums[:0], counts[:0], False
        x, y, z = int(fx), int(fy), int(fz)
        j = _slot(x, y, z, mask)
        while True:
            c = slot_id[j]
            if c < 0:
                c = count
                slot_id[j] = c
                cells[c, 0], cells[c, 1], cells[c, 2] = x, y, z
                count += 1
                break
            if cells[c, 0] == x and cells[c, 1] == y and cells[c, 2] == z:
                break
            j = (j + 1) & mask
        sums[c, 0] += px
        sums[c, 1] += py
        sums[c, 2] += pz
        counts[c] += 1.0
    return cells[:count], sums[:count], counts[:count], True


def cell_sums(
    points: NDArray[np.floating], voxel: float, limit: float = 2.0**62
) -> tuple[NDArray[np.int64], NDArray[np.float64], NDArray[np.float64]]:
    """``(cells (M, 3) int64, sums (M, 3), counts (M,))`` of the finite points per voxel cell
    ``floor(p / voxel)``, cells in order of first appearance (one pass, no sort).

    ``ValueError`` when a cell index reaches ``limit`` in magnitude.
    """
    if not voxel > 0:
        raise ValueError(f"voxel size must be > 0, got {voxel}")
    pts = np.ascontiguousarray(np.asarray(points, dtype=np.float64).reshape(-1, 3))
    cells, sums, counts, ok = _cell_sums(pts, float(voxel), float(limit))
    if not ok:
        raise ValueError(f"a point lies {limit:.0f} voxels of {voxel} m or more from the origin")
    return cells, sums, counts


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
