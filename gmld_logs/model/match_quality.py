"""Where descriptor matching fails: keypoint repeatability against descriptor precision.

A pair of keyframes with a known ``T_b_a`` can fail to register for two separate reasons: the
keypoints of the two clouds do not land on the same places (repeatability), or they do and the
descriptors do not find their counterparts (precision). These measures separate the two; all
take numpy arrays, keypoints ``(n, 3)`` in each cloud's own frame and descriptors ``(n, D)``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray
from scipy.spatial import cKDTree

from gmld_logs.geometry.se3 import transform_points

F = NDArray[np.floating]


def squared_distances(desc_a: F, desc_b: F) -> NDArray[np.float64]:
    """``(n_a, n_b)`` squared Euclidean distances between two descriptor sets."""
    a, b = np.asarray(desc_a, np.float64), np.asarray(desc_b, np.float64)
    return np.maximum((a * a).sum(1)[:, None] + (b * b).sum(1)[None] - 2.0 * a @ b.T, 0.0)


@dataclass(frozen=True)
class MatchQuality:
    """Per-pair figures; shares are NaN where their denominator is empty."""

    repeatability: float  # keypoints of a with a keypoint of b within the radius (true pose)
    precision: float  # of those, the share whose descriptor nearest neighbour is that close
    mutual: int  # mutual nearest-neighbour descriptor matches
    mutual_precision: float  # share of the mutual matches within the radius


def _share(mask: NDArray[np.bool_]) -> float:
    return float(mask.mean()) if mask.size else float("nan")


@dataclass(frozen=True)
class KeypointOutcomes:
    """Per keypoint of cloud a: its fate when matched against cloud b (arrays of length n_a)."""

    repeatable: NDArray[np.bool_]  # a keypoint of b lies within the radius (true pose)
    correct: NDArray[np.bool_]  # its descriptor nearest neighbour in b lies within the radius
    error: NDArray[np.float64]  # distance from its true position to that nearest neighbour (m)
    nearest: NDArray[np.intp]  # index of that nearest neighbour in b
    mutual: NDArray[np.bool_]  # that neighbour's own nearest neighbour in a is this keypoint


def keypoint_outcomes(
    kp_a: F, desc_a: F, kp_b: F, desc_b: F, T_b_a: F, radius: float = 0.6
) -> KeypointOutcomes:
    """Repeatability and descriptor match of each of cloud a's keypoints; b must not be empty."""
    moved = transform_points(np.asarray(T_b_a, np.float64), np.asarray(kp_a, np.float64))
    kp_b64 = np.asarray(kp_b, np.float64)
    counterpart, _ = cKDTree(kp_b64).query(moved)
    d2 = squared_distances(desc_a, desc_b)
    nn_b, nn_a = d2.argmin(1), d2.argmin(0)
    error = np.linalg.norm(moved - kp_b64[nn_b], axis=1)
    mutual = nn_a[nn_b] == np.arange(len(nn_b))
    return KeypointOutcomes(counterpart < radius, error < radius, error, nn_b, mutual)


def match_quality(
    kp_a: F, desc_a: F, kp_b: F, desc_b: F, T_b_a: F, radius: float = 0.6
) -> MatchQuality:
    """Repeatability and descriptor precision of cloud a's keypoints against cloud b's."""
    if len(kp_a) == 0 or len(kp_b) == 0:
        nan = float("nan")
        return MatchQuality(nan, nan, 0, nan)
    k = keypoint_outcomes(kp_a, desc_a, kp_b, desc_b, T_b_a, radius)
    return MatchQuality(
        repeatability=_share(k.repeatable),
        precision=_share(k.correct[k.repeatable]),
        mutual=int(k.mutual.sum()),
        mutual_precision=_share(k.correct[k.mutual]),
    )
