"""KISS-Matcher global registration (``kiss-matcher`` on PyPI): the strongest training-free peer.

KISS-Matcher (Lim et al., ICRA 2025) voxelises both clouds (``voxel``), computes its Faster-PFH
features (normal radius 3 x voxel, feature radius 5 x voxel), matches them (mutual, ratio
test), prunes the matches by a graph-theoretic max core (ROBIN) and solves the pose with a
graduated non-convexity solver: no initial guess, no training, no descriptor of this project.
Its C++ core uses every core TBB gives it.

The evidence is the solver's final (translation) inlier count. KISS-Matcher marks a solution
valid whenever any inlier is left, so, as its authors' examples do, a result with fewer than
``min_inliers`` final inliers is taken as a failure here (a NaN transform, which the
registration evaluation counts as not registered).
"""

from __future__ import annotations

import time
from typing import NamedTuple

import numpy as np
from numpy.typing import NDArray

from gmld_logs.errors import StageError

F64 = NDArray[np.float64]

_MIN_POINTS = 3
#: Final inliers below which a solution counts as failed (KISS-Matcher's examples use 5).
MIN_INLIERS = 5


class KissMatcherResult(NamedTuple):
    """``(T_b_a, inliers, seconds)``, unpacked like :func:`~.fpfh_ransac.fpfh_ransac`'s result.

    ``T_b_a`` maps points of a into b's frame (all NaN when the registration failed),
    ``inliers`` is the solver's final inlier count, ``seconds`` the wall time of the whole call.
    """

    T_b_a: F64
    inliers: int
    seconds: float


def _points(points: NDArray[np.floating], name: str) -> NDArray[np.float32]:
    pts = np.asarray(points)
    if pts.ndim != 2 or pts.shape[1] != 3:
        raise ValueError(f"{name} must be (n, 3), got {pts.shape}")
    pts = pts[np.isfinite(pts).all(axis=1)]
    if len(pts) < _MIN_POINTS:
        raise StageError(f"{name}: {len(pts)} finite points, KISS-Matcher needs at least 3")
    return np.ascontiguousarray(pts, dtype=np.float32)


def kiss_matcher(
    points_a: NDArray[np.floating],
    points_b: NDArray[np.floating],
    voxel: float = 0.3,
    *,
    min_inliers: int = MIN_INLIERS,
) -> KissMatcherResult:
    """Global registration of cloud a onto cloud b (each ``(n, 3)`` in its sensor frame).

    KISS-Matcher's source is a, its target b. ``StageError`` when a cloud has fewer than 3
    finite points.
    """
    import kiss_matcher as km

    if not voxel > 0:
        raise ValueError(f"voxel must be > 0, got {voxel}")
    start = time.perf_counter()
    src = _points(points_a, "points_a")
    tgt = _points(points_b, "points_b")
    matcher = km.KISSMatcher(km.KISSMatcherConfig(voxel_size=float(voxel)))
    solution = matcher.estimate(src, tgt)
    inliers = int(matcher.get_num_final_inliers())
    T = np.full((4, 4), np.nan)
    if solution.valid and inliers >= min_inliers:
        T = np.eye(4)
        T[:3, :3] = np.asarray(solution.rotation, dtype=np.float64)
        T[:3, 3] = np.asarray(solution.translation, dtype=np.float64).reshape(3)
    return KissMatcherResult(T, inliers, time.perf_counter() - start)
