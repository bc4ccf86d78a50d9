"""Voxel-grid downsampling: the mean of the points (and of their attributes) in each voxel."""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray


def voxel_indices(points: NDArray[np.floating], voxel: float) -> tuple[NDArray[np.int64], int]:
    """``(inverse, n_voxels)``: the voxel of each point, numbered in order of first appearance."""
    keys = np.floor(np.asarray(points, dtype=np.float64) / voxel).astype(np.int64)
    keys -= keys.min(axis=0)
    dims = keys.max(axis=0) + 1  # one int64 key per voxel: sorting 1-D is much faster than rows
    if float(np.prod(dims.astype(np.float64))) < 2.0**62:
        linear = (keys[:, 0] * dims[1] + keys[:, 1]) * dims[2] + keys[:, 2]
        _, first, inverse = np.unique(linear, return_index=True, return_inverse=True)
    else:  # a grid too large for one int64 key: unique rows (slower, same result)
        _, first, inverse = np.unique(keys, axis=0, return_index=True, return_inverse=True)
    order = np.argsort(first, kind="stable")  # renumber voxels by their first point
    rank = np.empty_like(order)
    rank[order] = np.arange(len(order))
    return rank[inverse.reshape(-1)], len(order)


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
