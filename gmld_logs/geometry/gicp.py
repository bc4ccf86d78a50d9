"""A thin wrapper over small_gicp's GICP: preprocess a cloud once, align, convert its Hessian.

Conventions of small_gicp (v1.0.1), read in its sources (``factors/gicp_factor.hpp``,
``registration/optimizer.hpp``, ``util/lie.hpp``, ``util/normal_estimation.hpp``) and checked
numerically (``tests/merge/test_gicp_consistency.py``):

* Tangent order ``[rx, ry, rz, tx, ty, tz]`` (rotation first), right perturbation: each step
  is ``T_target_source <- T_target_source * se3_exp(delta)``, so the tangent lives in the
  *source* frame (the same local convention as gtsam's ``Pose3`` retraction).
* Per correspondence the residual is ``r = p_target - T p_source`` with the fused precision
  ``M = (C_target + R C_source R^T)^-1``; the cost is ``e = sum 0.5 r^T M r`` (note the 0.5),
  ``b = sum J^T M r`` and ``H = sum J^T M J`` with ``J = [R [p_source]x, -R]``. ``H`` is thus
  the Gauss-Newton Hessian of ``e`` itself, i.e. the information of ``delta`` when ``M`` is a
  true point precision: no factor 2 to apply.
* ``H``, ``b`` and ``error`` are those of the last linearisation (the pose before the final
  step), ``error`` is the *sum* over inliers, ``num_inliers`` counts source points with a target
  neighbour closer than ``max_correspondence_distance`` at that linearisation.
* Point covariances are regularised to eigenvalues ``(1e-3, 1, 1)`` (plane-like, unit scale),
  so ``M`` — and with it ``H`` — has an arbitrary absolute scale and treats the points as
  independent: the information is far too confident (sub-millimetre standard deviations for
  thousands of points). Scale it before trusting it as a loop-closure noise model.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import small_gicp
from numpy.typing import NDArray

F64 = NDArray[np.float64]

#: Permutation from small_gicp's ``[rx, ry, rz, tx, ty, tz]`` to the project's ``[t, r]``.
_TO_TR = np.array([3, 4, 5, 0, 1, 2])


@dataclass(frozen=True)
class GicpCloud:
    """A voxel-downsampled cloud with per-point covariances and its KD-tree (reuse it freely)."""

    cloud: small_gicp.PointCloud
    tree: small_gicp.KdTree

    @property
    def size(self) -> int:
        """Number of points after downsampling."""
        return int(self.cloud.size())

    def points(self) -> F64:
        """``(n, 3)`` downsampled points."""
        return np.asarray(self.cloud.points(), dtype=np.float64)[:, :3]


@dataclass(frozen=True)
class GicpResult:
    """The outcome of one GICP alignment; ``H``/``b`` in small_gicp's ``[r, t]`` order."""

    T_target_source: F64  # (4, 4)
    H: F64  # (6, 6)
    b: F64  # (6,)
    error: float  # sum of 0.5 r^T M r over inliers
    num_inliers: int
    inlier_ratio: float  # num_inliers / source points
    converged: bool
    iterations: int

    @property
    def error_per_inlier(self) -> float:
        """``error / num_inliers`` (NaN without inliers)."""
        return self.error / self.num_inliers if self.num_inliers > 0 else float("nan")

    @property
    def information(self) -> F64:
        """6x6 information in the project's ``[tx, ty, tz, rx, ry, rz]`` order."""
        return information_from_hessian(self.H)


def preprocess(
    points: NDArray[np.floating], voxel: float, num_neighbors: int = 20, num_threads: int = 1
) -> GicpCloud:
    """Voxel-downsample ``(n, 3)`` points, estimate covariances, build the KD-tree."""
    pts = np.ascontiguousarray(np.asarray(points, dtype=np.float64)[:, :3])
    cloud, tree = small_gicp.preprocess_points(
        pts, downsampling_resolution=voxel, num_neighbors=num_neighbors, num_threads=num_threads
    )
    return GicpCloud(cloud, tree)


def gicp_align(
    target: GicpCloud,
    source: GicpCloud,
    T_init: F64,
    max_correspondence_distance: float = 1.0,
    max_iterations: int = 30,
    num_threads: int = 1,
) -> GicpResult:
    """GICP of ``source`` onto ``target`` from ``T_init`` (a ``T_target_source`` guess)."""
    result = small_gicp.align(
        target.cloud,
        source.cloud,
        target.tree,
        init_T_target_source=np.asarray(T_init, dtype=np.float64),
        registration_type="GICP",
        max_correspondence_distance=max_correspondence_distance,
        num_threads=num_threads,
        max_iterations=max_iterations,
    )
    n_src = max(source.size, 1)
    return GicpResult(
        T_target_source=np.asarray(result.T_target_source, dtype=np.float64).copy(),
        H=np.asarray(result.H, dtype=np.float64).copy(),
        b=np.asarray(result.b, dtype=np.float64).reshape(6).copy(),
        error=float(result.error),
        num_inliers=int(result.num_inliers),
        inlier_ratio=float(result.num_inliers) / n_src,
        converged=bool(result.converged),
        iterations=int(result.iterations),
    )


def information_from_hessian(H: F64, scale: float = 1.0) -> F64:
    """small_gicp's Hessian ``[r, t]`` -> ``scale`` x information in ``[t, r]`` order.

    The cost being ``0.5 r^T M r`` per point, ``H`` already is the information of the tangent
    (no factor 2); only the blocks are swapped. Symmetrised. ``scale`` lets callers deflate
    small_gicp's over-confident, unit-scale precision (see the module docstring).
    """
    H = np.asarray(H, dtype=np.float64)
    info = H[np.ix_(_TO_TR, _TO_TR)]
    return scale * 0.5 * (info + info.T)
