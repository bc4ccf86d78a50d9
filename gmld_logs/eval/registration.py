"""Registration accuracy with the paper protocol (IV): RE, TE, recall, mean errors of the recalled.

For a pair with estimate ``T`` and ground truth ``T_gt`` (both ``T_target_source``, 4x4):

- rotation error ``RE = arccos((tr(R_gtᵀ R) - 1) / 2)`` in degrees,
- translation error ``TE = |t - t_gt|`` in metres,
- a pair is *recalled* when ``RE < 5 deg`` and ``TE < 2 m``; recall is the share of recalled pairs
  over **all** evaluated pairs (a failed registration, given as a NaN transform, counts as not
  recalled), and mean/median TE and RE are taken over the recalled pairs only.

The pairs to evaluate are "all pairs within 5 m" (ground-truth sensor positions);
:func:`pairs_within` builds them for one sequence (skipping temporally close scans) or across
sessions, and :func:`relative_ground_truth` turns ground-truth poses into ``T_a_b``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray
from scipy.spatial import cKDTree

from gmld_logs.geometry import se3

F64 = NDArray[np.float64]
I64 = NDArray[np.int64]
BOOL = NDArray[np.bool_]

RE_THRESHOLD_DEG = 5.0
TE_THRESHOLD_M = 2.0
PAIR_RADIUS_M = 5.0


def _as_transforms(T: NDArray[np.floating], name: str) -> F64:
    arr = np.asarray(T, dtype=np.float64)
    if arr.ndim == 2:
        arr = arr[None]
    if arr.ndim != 3 or arr.shape[1:] != (4, 4):
        raise ValueError(f"{name} must be (4, 4) or (N, 4, 4) transforms, got {arr.shape}")
    return arr


def rotation_error_deg(R_est: NDArray[np.floating], R_gt: NDArray[np.floating]) -> F64:
    """``arccos((tr(R_gtᵀ R_est) - 1) / 2)`` in degrees for ``(..., 3, 3)`` (or 4x4) rotations."""
    A = np.asarray(R_est, dtype=np.float64)[..., :3, :3]
    B = np.asarray(R_gt, dtype=np.float64)[..., :3, :3]
    trace = np.einsum("...ij,...ij->...", B, A)  # tr(Bᵀ A)
    return np.degrees(np.arccos(np.clip((trace - 1.0) / 2.0, -1.0, 1.0)))


def translation_error(t_est: NDArray[np.floating], t_gt: NDArray[np.floating]) -> F64:
    """``|t_est - t_gt|`` for ``(..., 3)`` translations."""
    diff = np.asarray(t_est, dtype=np.float64) - np.asarray(t_gt, dtype=np.float64)
    return np.asarray(np.linalg.norm(diff, axis=-1), dtype=np.float64)


def registration_errors(T_est: NDArray[np.floating], T_gt: NDArray[np.floating]) -> tuple[F64, F64]:
    """``(RE_deg (N,), TE_m (N,))`` of estimates against ground truth, both ``(N, 4, 4)``.

    A non-finite estimate (a failed registration) gets ``inf`` errors.
    """
    est = _as_transforms(T_est, "T_est")
    gt = _as_transforms(T_gt, "T_gt")
    if est.shape != gt.shape:
        raise ValueError(f"T_est {est.shape} and T_gt {gt.shape} must have the same shape")
    failed: BOOL = np.asarray(~np.isfinite(est).all(axis=(1, 2)))
    safe = np.where(failed[:, None, None], np.eye(4), est)
    re = np.where(failed, np.inf, rotation_error_deg(safe, gt))
    te = np.where(failed, np.inf, translation_error(safe[:, :3, 3], gt[:, :3, 3]))
    return re, te


@dataclass(frozen=True)
class RegistrationResult:
    """Figures of one registration evaluation (``mean_*``/``median_*`` over recalled pairs)."""

    pairs: int
    recalled: int
    recall: float
    mean_te_m: float
    mean_re_deg: float
    median_te_m: float
    median_re_deg: float
    rotation_errors_deg: F64
    translation_errors_m: F64
    success: BOOL

    def metrics(self, stage: str = "eval", prefix: str = "registration") -> list[dict[str, object]]:
        """Rows for the ``metrics`` table (``stage, metric, session, value, unit``)."""
        figures = [
            ("pairs", float(self.pairs), "count"),
            ("recall", self.recall, "ratio"),
            ("mean_te", self.mean_te_m, "m"),
            ("mean_re", self.mean_re_deg, "deg"),
            ("median_te", self.median_te_m, "m"),
            ("median_re", self.median_re_deg, "deg"),
        ]
        return [
            {"stage": stage, "metric": f"{prefix}_{m}", "session": None, "value": v, "unit": u}
            for m, v, u in figures
        ]


def evaluate_registration(
    T_est: NDArray[np.floating],
    T_gt: NDArray[np.floating],
    *,
    re_threshold_deg: float = RE_THRESHOLD_DEG,
    te_threshold_m: float = TE_THRESHOLD_M,
) -> RegistrationResult:
    """Recall (RE < 5 deg and TE < 2 m) and the mean/median errors of the recalled pairs.

    ``T_est`` rows that are not finite count as failures. With no recalled pair the means are NaN.
    """
    re, te = registration_errors(T_est, T_gt)
    ok = (re < re_threshold_deg) & (te < te_threshold_m)
    n, k = len(re), int(ok.sum())

    def _stat(values: F64, fn: str) -> float:
        if k == 0:
            return float("nan")
        return float(np.mean(values[ok]) if fn == "mean" else np.median(values[ok]))

    return RegistrationResult(
        pairs=n,
        recalled=k,
        recall=k / n if n else float("nan"),
        mean_te_m=_stat(te, "mean"),
        mean_re_deg=_stat(re, "mean"),
        median_te_m=_stat(te, "median"),
        median_re_deg=_stat(re, "median"),
        rotation_errors_deg=re,
        translation_errors_m=te,
        success=ok,
    )


def relative_ground_truth(T_world_a: NDArray[np.floating], T_world_b: NDArray[np.floating]) -> F64:
    """``T_a_b = T_world_a⁻¹ T_world_b`` (pose of b's sensor in a's frame), broadcast over pairs."""
    Ta = np.asarray(T_world_a, dtype=np.float64)
    Tb = np.asarray(T_world_b, dtype=np.float64)
    return np.asarray(se3.inverse(Ta) @ Tb, dtype=np.float64)


def pairs_within(
    positions: NDArray[np.floating],
    *,
    radius_m: float = PAIR_RADIUS_M,
    sessions: NDArray[np.str_] | NDArray[np.object_] | list[str] | None = None,
    min_index_gap: int = 50,
) -> I64:
    """Index pairs ``(M, 2)`` with ``i > j`` whose ground-truth positions are < ``radius_m`` apart.

    Without ``sessions`` (one sequence), pairs closer than ``min_index_gap`` in index are dropped
    (the place-recognition rule: not one of the 50 most recent scans). With ``sessions`` (one
    label per row), only pairs of *different* sessions are kept and the gap rule is not applied.
    Rows are sorted by ``(i, j)``.
    """
    pos = np.asarray(positions, dtype=np.float64)
    if pos.ndim != 2 or pos.shape[1] != 3:
        raise ValueError(f"positions must be (N, 3), got {pos.shape}")
    if len(pos) < 2:
        return np.zeros((0, 2), dtype=np.int64)
    pairs = cKDTree(pos).query_pairs(radius_m, output_type="ndarray").astype(np.int64)
    pairs = np.sort(pairs, axis=1)[:, ::-1]  # (i, j) with i > j
    dist = np.linalg.norm(pos[pairs[:, 0]] - pos[pairs[:, 1]], axis=1)
    keep = dist < radius_m  # query_pairs is <= r; the protocol is strict
    if sessions is None:
        keep &= pairs[:, 0] - pairs[:, 1] > min_index_gap
    else:
        labels = np.asarray(sessions)
        if labels.shape != (len(pos),):
            raise ValueError(f"sessions must be one label per position, got {labels.shape}")
        keep &= labels[pairs[:, 0]] != labels[pairs[:, 1]]
    out = pairs[keep]
    order = np.lexsort((out[:, 1], out[:, 0]))
    return np.ascontiguousarray(out[order])
