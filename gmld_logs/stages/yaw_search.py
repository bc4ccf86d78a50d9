"""Registration over yaw hypotheses, and descriptors averaged over yaws.

The learned descriptors are only roughly invariant to a turn about the sensor's z axis (trained
with a random yaw, they still match best when two clouds face the same way: docs/model.md,
"Session 21"). Describing the source cloud turned by ``2 pi h / K`` (``h = 0 .. K-1``) and
turning its keypoints back into the sensor frame gives ``K`` descriptions of the same points;
one of them faces the target within ``180 / K`` deg. Each is registered from its ``s`` best
correspondences, and the data choose among them, never the ground truth: the SVD pose with the
most of its ``s`` correspondences within ``radius`` of their partners, or the largest clique of
length-consistent correspondences (``verify.coarse_over_yaws``, the verify stage's coarse pose).

:class:`YawAveragedDescriber` uses the same turned descriptions the other way: every keypoint of
the cloud as logged takes the mean of its descriptor and of the nearest keypoint's descriptor
in each turned description (within ``radius``), so each cloud's descriptors depend less on
where it points and no choice among poses is left (``describe.yaw_average``).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from numpy.typing import NDArray
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

from gmld_logs.geometry import consistency as cons
from gmld_logs.stages.correspondences import best_correspondences
from gmld_logs.stages.describe import Describer, KeyframeDescription, Progress, describe_session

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


def turned_method(method: str, hypothesis: int, count: int) -> str:
    """Name under which the describe stage stores hypothesis ``hypothesis`` of ``count``."""
    return f"{method}-yaw{hypothesis}of{count}"


class TurnedDescriber:
    """``base`` describing the cloud turned by hypothesis ``hypothesis`` of ``count`` about the
    sensor's z, its keypoints, normals and covariances turned back into the sensor frame; a
    describer of its own (``method``, ``model_id``), so the describe stage stores and reuses
    its table like any other."""

    def __init__(self, base: Describer, hypothesis: int, count: int) -> None:
        if not 0 < hypothesis < count:
            raise ValueError(f"yaw hypothesis {hypothesis} of {count}: need 0 < h < count")
        self.base = base
        self.R = yaw_rotations(count)[hypothesis]
        self.method = turned_method(base.method, hypothesis, count)
        self.model_id = f"{base.model_id}|yaw {hypothesis}/{count}"

    def describe(self, points: NDArray[np.float32]) -> KeyframeDescription:
        """The turned cloud's description, in the sensor frame."""
        pts = np.asarray(points, np.float64).reshape(-1, 3)
        return turned_back(self.base.describe((pts @ self.R.T).astype(np.float32)), self.R)


def describe_session_turned(
    work: Path,
    session: str,
    describer: Describer,
    count: int,
    progress: Callable[[int], Progress | None] | None = None,
) -> tuple[int, int]:
    """The describe stage for hypotheses 1 .. count-1 of every keyframe of ``session`` (one
    table each, reused like the plain one); ``progress(h)`` gives each pass its callback.
    Returns ``(described now, reused)`` over all passes."""
    new = kept = 0
    for h in range(1, count):
        turned = TurnedDescriber(describer, h, count)
        n, k = describe_session(work, session, turned, progress(h) if progress else None)
        new, kept = new + n, kept + k
    return new, kept


def describe_at_yaws(
    describer: Describer, points: NDArray[np.floating], count: int
) -> list[KeyframeDescription]:
    """``count`` descriptions of ``points`` (sensor frame): as logged, then by
    :class:`TurnedDescriber` for each further hypothesis."""
    pts = np.asarray(points, np.float32).reshape(-1, 3)
    found = [describer.describe(pts)]  # as logged: exactly the plain description
    found += [TurnedDescriber(describer, h, count).describe(pts) for h in range(1, count)]
    return found


def average_over_yaws(
    found: Sequence[KeyframeDescription], radius: float = 0.6
) -> KeyframeDescription:
    """The first description's keypoints, normals and covariances; each keypoint's descriptor
    the L2-normalised mean of its own and of the nearest keypoint's in every further
    description (all in one frame), where that lies within ``radius``."""
    if not found:
        raise ValueError("average_over_yaws: no descriptions")
    first = found[0]
    kp = np.asarray(first.keypoints, np.float64).reshape(-1, 3)
    total = np.asarray(first.descriptors, np.float64).copy()
    for other in found[1:]:
        if len(kp) == 0 or len(other.keypoints) == 0:
            continue
        dist, idx = cKDTree(np.asarray(other.keypoints, np.float64)).query(kp)
        near = dist < radius
        total[near] += np.asarray(other.descriptors, np.float64)[idx[near]]
    norm = np.linalg.norm(total, axis=1, keepdims=True)
    total = total / np.where(norm > 0, norm, 1.0)
    return KeyframeDescription(
        first.keypoints, total.astype(np.float32), first.covariances, first.normals
    )


class YawAveragedDescriber:
    """``base`` with every keypoint's descriptor averaged over ``count`` yaws of the cloud
    (:func:`describe_at_yaws`, :func:`average_over_yaws`): the keypoints stay those of the
    cloud as logged. The same ``method`` (its tables are the method's), another ``model_id``,
    so the describe stage redescribes what ``base`` alone described."""

    def __init__(self, base: Describer, count: int, radius: float = 0.6) -> None:
        if count < 2:
            raise ValueError(f"yaw average: need at least 2 yaws, got {count}")
        self.base, self.count, self.radius = base, count, radius
        self.method = base.method
        self.model_id = f"{base.model_id}|yaw average {count} within {radius:g} m"

    def describe(self, points: NDArray[np.float32]) -> KeyframeDescription:
        """The cloud's keypoints with descriptors averaged over the yaws."""
        return average_over_yaws(describe_at_yaws(self.base, points, self.count), self.radius)


def averaged_over_yaws(base: Describer, count: int) -> Describer:
    """``base`` itself for ``count`` 1, else :class:`YawAveragedDescriber`."""
    return base if count == 1 else YawAveragedDescriber(base, count)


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


Correspondences = list[tuple[F64, F64]]


def correspondences_per_yaw(
    sources: Sequence[KeyframeDescription], target: KeyframeDescription, s: int
) -> Correspondences:
    """Per hypothesis the keypoints ``(in source, in target)`` of its ``s`` best descriptor
    pairs, computed once for every estimator that chooses among them."""
    return [best_correspondences(target, source, s) for source in sources]


def svd_over_yaws(pairs: Correspondences, radius: float = 0.6) -> YawFit:
    """SVD on each hypothesis' correspondences (:func:`correspondences_per_yaw`); the pose that
    the most of them support (within ``radius``) wins, the first on a tie."""
    best = YawFit(None, 0, -1)
    for h, (src, dst) in enumerate(pairs):
        T = cons.kabsch(src, dst)
        if T is None:
            continue
        count = support(src, dst, T, radius)
        if count > best.support:
            best = YawFit(T, h, count)
    return best if best.T is not None else YawFit(None, 0, 0)
