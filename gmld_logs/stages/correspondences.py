"""Keypoint correspondences from descriptors: the ``s`` smallest descriptor distances."""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from gmld_logs.stages.describe import KeyframeDescription

F64 = NDArray[np.float64]


def best_correspondences(
    desc_a: KeyframeDescription, desc_b: KeyframeDescription, s: int
) -> tuple[F64, F64]:
    """Keypoints ``(src in b, dst in a)`` of the ``s`` smallest descriptor distances."""
    fa = np.asarray(desc_a.descriptors, np.float32)
    fb = np.asarray(desc_b.descriptors, np.float32)
    if len(fa) == 0 or len(fb) == 0:
        return np.zeros((0, 3)), np.zeros((0, 3))
    d2 = (fa * fa).sum(1)[:, None] + (fb * fb).sum(1)[None] - 2.0 * (fa @ fb.T)
    flat = d2.reshape(-1)
    k = min(s, flat.size)
    top = np.argpartition(flat, k - 1)[:k] if k < flat.size else np.arange(flat.size)
    top = top[np.argsort(flat[top], kind="stable")]
    ia, ib = np.divmod(top, len(fb))
    return (
        np.asarray(desc_b.keypoints, np.float64)[ib],
        np.asarray(desc_a.keypoints, np.float64)[ia],
    )
