"""Multi-stage grid subsampling and padded neighbour lists for the KPConv-FPN backbone.

Built once per cloud with numpy and numba (no gradients; the neighbour lists from a uniform grid
per stage, :mod:`gmld_logs.model.grid_neighbors`), then handed to the network as a
:class:`~gmld_logs.model.interfaces.Pyramid` of torch tensors. :func:`radius_neighbors` is the
same search on scipy's cKDTree.

Conventions (as in GeoTransformer's KITTI setup, ``geotransformer/utils/data.py``):

- stage ``l`` has voxel ``voxel * 2**l``; stage 0 is the input cloud itself (already voxelised
  at ``voxel``), stage ``l + 1`` is the per-voxel mean of the stage-``l`` points
  (:func:`grid_subsample`);
- the search radius of stage ``l`` is ``radius_factor * voxel * 2**l`` (``radius_factor`` 4.25,
  the KPConv convolution radius; the kernel extent sigma is chosen by the network, 2.0 x voxel);
- ``neighbors[l]``: stage-``l`` points within the stage-``l`` radius of each stage-``l`` point;
  ``subsampling[l]``: stage-``l`` points within the stage-``l`` radius of each stage-``l+1`` point;
  ``upsampling[l]``: the ``upsampling_limit`` nearest stage-``l+1`` points of each stage-``l`` point
  within twice the stage-``l`` radius (the decoder uses the nearest one, column 0);
- every list is sorted nearest first (of equal distances, the first met by the grid search),
  truncated at its limit (``neighbor_limits[l]`` for ``neighbors[l]`` and ``subsampling[l]``) and
  padded with the support size ``N`` (one past the last index; the consumer appends a shadow row
  before gathering). A query point is its own first neighbour in ``neighbors[l]``.

Shape:
    points[l] (N_l, 3) float32; neighbors[l] (N_l, K_l) int64; subsampling[l] (N_{l+1}, K_l)
    int64; upsampling[l] (N_l, U) int64 for l < num_stages - 1.
"""

from __future__ import annotations

import math

import numpy as np
import torch
from numpy.typing import NDArray
from scipy.spatial import cKDTree

from gmld_logs.geometry.voxel import voxel_downsample
from gmld_logs.model.grid_neighbors import SupportGrid
from gmld_logs.model.interfaces import Pyramid

RADIUS_FACTOR = 4.25  # KPConv convolution radius / voxel (method notes)
RADIUS_SLACK = 1e-6  # relative: keeps points at exactly the radius (the bounds are strict)


def grid_subsample(points: NDArray[np.floating], voxel: float) -> NDArray[np.float32]:
    """Mean of the points in each occupied voxel of size ``voxel``: ``(N, 3) -> (M, 3)`` float32,
    ordered by each voxel's first point."""
    pts = np.asarray(points)
    if pts.ndim != 2 or pts.shape[1] != 3:
        raise ValueError(f"points must be (N, 3), got {pts.shape}")
    return voxel_downsample(pts, voxel)[0]


def radius_neighbors(
    queries: NDArray[np.floating],
    support: NDArray[np.floating],
    radius: float,
    limit: int,
    *,
    tree: cKDTree | None = None,
) -> NDArray[np.int64]:
    """Indices ``(Q, limit)`` int64 of the at most ``limit`` nearest ``support`` points within
    ``radius`` of each query, nearest first, padded with ``len(support)``.

    ``tree`` may pass a prebuilt ``cKDTree(support)``.
    """
    q = np.asarray(queries, dtype=np.float64).reshape(-1, 3)
    s = np.asarray(support, dtype=np.float64).reshape(-1, 3)
    if limit < 1:
        raise ValueError(f"neighbour limit must be >= 1, got {limit}")
    if len(q) == 0 or len(s) == 0:
        return np.full((len(q), limit), len(s), dtype=np.int64)
    kd = cKDTree(s) if tree is None else tree
    # Missing neighbours come back as index len(s) (distance inf): exactly the padding convention.
    _, idx = kd.query(q, k=limit, distance_upper_bound=radius * (1 + RADIUS_SLACK), workers=-1)
    return np.asarray(idx, dtype=np.int64).reshape(len(q), limit)


def _stage_points(points: NDArray[np.floating], voxel: float, num_stages: int) -> list[NDArray]:
    """Points of every stage: the input, then grid subsampling with voxel ``voxel * 2**l``."""
    stages = [np.ascontiguousarray(points, dtype=np.float32)]
    for level in range(1, num_stages):
        stages.append(grid_subsample(stages[-1], voxel * 2**level))
    return stages


def _check_cloud(points: NDArray[np.floating], voxel: float, num_stages: int) -> NDArray:
    pts = np.asarray(points)
    if pts.ndim != 2 or pts.shape[1] != 3 or len(pts) == 0:
        raise ValueError(f"points must be a non-empty (N, 3) array, got {pts.shape}")
    if voxel <= 0 or num_stages < 1:
        raise ValueError(f"need voxel > 0 and num_stages >= 1, got {voxel}, {num_stages}")
    return pts


def build_pyramid(
    points: NDArray[np.floating],
    *,
    voxel: float,
    num_stages: int,
    neighbor_limits: list[int],
    radius_factor: float = RADIUS_FACTOR,
    upsampling_limit: int = 1,
) -> Pyramid:
    """Stage points and padded neighbour lists of ``points (N, 3)`` (already voxelised at
    ``voxel``); see the module docstring for the conventions. CPU tensors."""
    pts = _check_cloud(points, voxel, num_stages)
    if len(neighbor_limits) != num_stages:
        raise ValueError(f"need {num_stages} neighbour limits, got {len(neighbor_limits)}")
    stages = _stage_points(pts, voxel, num_stages)
    # one grid per stage, its cells as large as the stage's largest search radius (the
    # upsampling lists of the stage below search twice that stage's radius: this one's)
    bound = [radius_factor * voxel * 2**level * (1 + RADIUS_SLACK) for level in range(num_stages)]
    grids = [SupportGrid(s, b) for s, b in zip(stages, bound, strict=True)]
    neighbors, subsampling, upsampling = [], [], []
    for level in range(num_stages):
        limit = int(neighbor_limits[level])
        neighbors.append(grids[level].neighbors(stages[level], bound[level], limit))
        if level + 1 < num_stages:
            subsampling.append(grids[level].neighbors(stages[level + 1], bound[level], limit))
            upsampling.append(
                grids[level + 1].neighbors(stages[level], 2 * bound[level], upsampling_limit)
            )
    return Pyramid(
        points=[torch.from_numpy(s) for s in stages],
        neighbors=[torch.from_numpy(n) for n in neighbors],
        subsampling=[torch.from_numpy(n) for n in subsampling],
        upsampling=[torch.from_numpy(n) for n in upsampling],
    )


def calibrate_neighbor_limits(
    clouds: list[NDArray[np.floating]],
    *,
    voxel: float,
    num_stages: int,
    quantile: float = 0.8,
    radius_factor: float = RADIUS_FACTOR,
) -> list[int]:
    """Per-stage neighbour limits: the ``quantile`` of the radius-neighbourhood sizes (self
    included) over all points of all ``clouds`` at that stage, rounded up, at least 1."""
    if not clouds:
        raise ValueError("need at least one cloud to calibrate neighbour limits")
    if not 0.0 < quantile <= 1.0:
        raise ValueError(f"quantile must be in (0, 1], got {quantile}")
    counts: list[list[NDArray]] = [[] for _ in range(num_stages)]
    for cloud in clouds:
        stages = _stage_points(_check_cloud(cloud, voxel, num_stages), voxel, num_stages)
        for level, s in enumerate(stages):
            radius = radius_factor * voxel * 2**level
            s64 = s.astype(np.float64)
            n = cKDTree(s64).query_ball_point(s64, radius, return_length=True, workers=-1)
            counts[level].append(np.asarray(n))
    return [max(1, math.ceil(float(np.quantile(np.concatenate(c), quantile)))) for c in counts]
