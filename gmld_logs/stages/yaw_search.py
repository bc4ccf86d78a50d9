"""Registration over yaw hypotheses: describe one cloud at several headings, keep the best fit.

The learned descriptors are only roughly invariant to a turn about the sensor's z axis (trained
with a random yaw, they still match best when two clouds face the same way: docs/model.md,
"Session 21"). Describing the source cloud turned by ``2 pi h / K`` (``h = 0 .. K-1``) and
turning its keypoints back into the sensor frame gives ``K`` descriptions of the same points;
one of them faces the target within ``180 / K`` deg. Each is registered from its ``s`` best
correspondences, and the data choose among them, never the ground truth: the SVD pose with the
most of its ``s`` correspondences within ``radius`` of their partners, or the largest clique of
length-consistent correspondences.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray
from scipy.spatial.transform import Rotation

from gmld_logs.geometry import consistency as cons
from gmld_logs.stages.describe import Describer, KeyframeDescription
from gmld_logs.stages.verify import VerifyConfig, best_correspondences, coarse_pose

F64 = NDArray[np.float64]


def yaw_rotations(count: int) -> NDArray[np.float64]:
    """``(count, 3, 3)`` turns about z by ``2 pi h / count``; the first is the identity."""
    if count < 1:
        raise ValueError(f"yaw hypotheses: need at least 1, got {count}")
    yaws = 2.0 * np.pi * np.arange(count) / count
    return np.asarray(Rotation.from_euler("z", yaws[:, None]).as_matrix()).reshape(count, 3, 3)


def turned_back(found: KeyframeDescription, R: F64) -> KeyframeDescription:
    """A description of the cloud turned by ``R``, its geometry turned back by ``R^T``."""
    kp = np.asarray(found.keypoints, np.float64) @ R
    normals = np.asarray(found.normals, np.float64) @ R
    cov = np.asarray(found.covariances, np.float64)
    cov = np.einsum("ji,njk,kl->nil", R, cov, R) if len(cov) else cov
    return KeyframeDescription(
        kp.astype(np.float32),
        found.descriptors,
        cov.astype(np.float32),
        normals.astype(np.float32),
    )


def describe_at_yaws(
    describer: Describer, points: NDArray[np.floating], count: int
) -> list[KeyframeDescription]:
    """``count`` descriptions of ``points`` (sensor frame), the cloud turned by each of
    ``yaw_rotations(count)`` before the describer sees it, every keypoint in the sensor frame."""
    pts = np.asarray(points, np.float32).reshape(-1, 3)
    found = [describer.describe(pts)]  # as logged: exactly the plain description
    for R in yaw_rotations(count)[1:]:
        turned = (pts.astype(np.float64) @ R.T).astype(np.float32)
        found.append(turned_back(describer.describe(turned), R))
    return found


@dataclass(frozen=True)
class YawFit:
    """The chosen hypothesis: ``T_dst_src``, its index ``h`` and its support (the count that
    chose it); ``T`` is None when no hypothesis gave a pose."""

    T: F64 | None
    hypothesis: int
    support: int


def support(src: F64, dst: F64, T: F64, radius: float) -> int:
    """How many correspondences ``src_i -> dst_i`` the pose ``T`` maps within ``radius``."""
    moved = src @ T[:3, :3].T + T[:3, 3]
    return int((np.linalg.norm(moved - dst, axis=1) < radius).sum())


def svd_over_yaws(
    sources: Sequence[KeyframeDescription],
    target: KeyframeDescription,
    s: int = 256,
    radius: float = 0.6,
) -> YawFit:
    """SVD on each hypothesis' ``s`` best correspondences; the pose that the most of them
    support (within ``radius``) wins, the first on a tie."""
    best = YawFit(None, 0, -1)
    for h, source in enumerate(sources):
        src, dst = best_correspondences(target, source, s)
        T = cons.kabsch(src, dst)
        if T is None:
            continue
        count = support(src, dst, T, radius)
        if count > best.support:
            best = YawFit(T, h, count)
    return best if best.T is not None else YawFit(None, 0, 0)


def coarse_over_yaws(
    sources: Sequence[KeyframeDescription], target: KeyframeDescription, cfg: VerifyConfig
) -> YawFit:
    """The verify stage's coarse pose (max clique of length-consistent correspondences among
    the ``cfg.s`` best, then SVD) per hypothesis; the one with the largest clique wins (the
    first on a tie)."""
    best = YawFit(None, 0, 0)
    for h, source in enumerate(sources):
        src, dst = best_correspondences(target, source, cfg.s)
        T, used = coarse_pose(src, dst, cfg)
        if T is not None and used > best.support:
            best = YawFit(T, h, used)
    return best
