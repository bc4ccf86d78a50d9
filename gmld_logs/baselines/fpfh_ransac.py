"""FPFH + RANSAC global registration (open3d): the classical registration baseline.

Both clouds are voxelised (mean per ``voxel``, as :func:`gmld_logs.geometry.voxel.voxel_downsample`
does for the learned model), normals come from open3d's hybrid KD-tree search (``normal_radius``,
30 neighbours) oriented toward the sensor, FPFH from ``feature_radius`` (100 neighbours); the
radii default to those of :class:`gmld_logs.stages.fpfh.FpfhDescriber` (1.0 m and 2.5 m at 0.3 m
voxels). RANSAC (``registration_ransac_based_on_feature_matching``) uses mutual feature matching,
3-point samples, an edge-length checker (0.9) and a distance checker (``max_correspondence``,
default 1.5 x voxel), point-to-point estimation, up to ``max_iteration`` hypotheses at
``confidence``.

Seed: ``open3d.utility.random.seed(seed)`` is set before RANSAC. Open3d draws the hypotheses in
parallel threads, so results are repeatable on one machine and thread count, not bit-identical
across them.
"""

from __future__ import annotations

import time
from typing import TYPE_CHECKING

import numpy as np
from numpy.typing import NDArray

from gmld_logs.errors import StageError
from gmld_logs.geometry.voxel import voxel_downsample

if TYPE_CHECKING:
    import open3d as o3d

F64 = NDArray[np.float64]

_MIN_POINTS = 3


def _prepare(
    points: NDArray[np.floating],
    voxel: float,
    normal_radius: float,
    feature_radius: float,
    name: str,
) -> tuple[o3d.geometry.PointCloud, o3d.pipelines.registration.Feature]:
    import open3d as o3d

    pts = np.asarray(points, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[1] != 3:
        raise ValueError(f"{name} must be (n, 3), got {pts.shape}")
    pts = pts[np.isfinite(pts).all(axis=1)]
    if len(pts) < _MIN_POINTS:
        raise StageError(f"{name}: {len(pts)} finite points, FPFH + RANSAC needs at least 3")
    down = voxel_downsample(pts, voxel)[0].astype(np.float64)
    if len(down) < _MIN_POINTS:
        raise StageError(f"{name}: {len(down)} voxels of {voxel} m; pass a larger cloud")
    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(down))
    cloud.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(normal_radius, 30))
    cloud.orient_normals_towards_camera_location(np.zeros(3))
    feature = o3d.pipelines.registration.compute_fpfh_feature(
        cloud, o3d.geometry.KDTreeSearchParamHybrid(feature_radius, 100), list(range(len(down)))
    )
    return cloud, feature


def fpfh_ransac(
    points_a: NDArray[np.floating],
    points_b: NDArray[np.floating],
    voxel: float = 0.3,
    *,
    normal_radius: float = 1.0,
    feature_radius: float = 2.5,
    max_correspondence: float | None = None,
    edge_length_similarity: float = 0.9,
    mutual_filter: bool = True,
    max_iteration: int = 100_000,
    confidence: float = 0.999,
    seed: int = 0,
) -> tuple[F64, float, float]:
    """Global registration of cloud a onto cloud b (each ``(n, 3)`` in its sensor frame).

    Returns ``(T_b_a (4, 4) float64, fitness, seconds)``: ``T_b_a`` maps points of a into b's
    frame (open3d's source = a, target = b), ``fitness`` is open3d's inlier share of a's voxels
    within ``max_correspondence`` of b, ``seconds`` the wall time of the whole call (voxels,
    normals, features and RANSAC).
    """
    import open3d as o3d

    if not voxel > 0:
        raise ValueError(f"voxel must be > 0, got {voxel}")
    start = time.perf_counter()
    dist = 1.5 * voxel if max_correspondence is None else float(max_correspondence)
    src, src_f = _prepare(points_a, voxel, normal_radius, feature_radius, "points_a")
    tgt, tgt_f = _prepare(points_b, voxel, normal_radius, feature_radius, "points_b")
    reg = o3d.pipelines.registration
    o3d.utility.random.seed(int(seed))
    result = reg.registration_ransac_based_on_feature_matching(
        src,
        tgt,
        src_f,
        tgt_f,
        mutual_filter,
        dist,
        reg.TransformationEstimationPointToPoint(False),
        3,
        [
            reg.CorrespondenceCheckerBasedOnEdgeLength(edge_length_similarity),
            reg.CorrespondenceCheckerBasedOnDistance(dist),
        ],
        reg.RANSACConvergenceCriteria(max_iteration, confidence),
    )
    T = np.array(result.transformation, dtype=np.float64, copy=True)
    return T, float(result.fitness), time.perf_counter() - start
