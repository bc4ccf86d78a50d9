"""Absolute trajectory error (ATE) as ``evo_ape tum GT EST -a``, for one session or a merged map.

Protocol (paper IV): associate estimate and ground-truth poses by stamp, align the estimate to the
ground truth with one rigid SE(3) Umeyama fit on the positions (no scale), then the ATE is the RMSE
of the translation differences. Association is evo's: each estimate stamp is matched to the
nearest ground-truth stamp within ``max_diff_ns`` (10 ms, evo's default ``--t_max_diff 0.01``);
a ground-truth pose claimed twice keeps its closest estimate.

For multi-session merging (:func:`multi_session_ate`) the poses of all sessions are associated per
session (by ``(session, stamp_ns)``), concatenated, and aligned with **one** transform: the joint
figure says whether the sessions sit right relative to each other. Per-session figures come in
two flavours: ``joint`` (that session's errors under the joint alignment) and ``own`` (the session
aligned on its own, which only measures its internal shape).

TUM files are read and written with :func:`gmld_logs.sim.trajectory.load_tum` /
:func:`gmld_logs.sim.trajectory.write_tum` (``stamp_s x y z qx qy qz qw`` a line, exact
nanosecond stamps); :func:`ate_tum` evaluates two such files.
"""

from __future__ import annotations

import os
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from gmld_logs.errors import StageError
from gmld_logs.geometry import se3
from gmld_logs.sim.trajectory import load_tum

F64 = NDArray[np.float64]
I64 = NDArray[np.int64]

#: evo's default ``t_max_diff`` (0.01 s) in nanoseconds.
DEFAULT_MAX_DIFF_NS = 10_000_000

#: ``session -> (stamps_ns (N,), poses (N, 4, 4) or positions (N, 3))``.
SessionPoses = Mapping[str, tuple[NDArray[np.integer], NDArray[np.floating]]]


class DegenerateAlignmentError(StageError):
    """Too few or collinear positions for a rigid alignment."""


def _positions(poses: NDArray[np.floating], what: str) -> F64:
    arr = np.asarray(poses, dtype=np.float64)
    if arr.ndim == 3 and arr.shape[1:] == (4, 4):
        return np.ascontiguousarray(arr[:, :3, 3])
    if arr.ndim == 2 and arr.shape[1] == 3:
        return arr
    raise ValueError(f"{what}: poses must be (N, 4, 4) or positions (N, 3), got {arr.shape}")


def umeyama_se3(source: NDArray[np.floating], target: NDArray[np.floating]) -> F64:
    """Rigid ``T_target_source`` (4x4, no scale) minimising ``sum |T source_i - target_i|²``.

    Umeyama (1991) without scale, as evo's ``geometry.umeyama_alignment``; raises
    :class:`DegenerateAlignmentError` for fewer than 3 points or a rank < 2 covariance (second
    singular value below 1e-10 of the first: collinear points).
    """
    x = np.asarray(source, dtype=np.float64)
    y = np.asarray(target, dtype=np.float64)
    if x.shape != y.shape or x.ndim != 2 or x.shape[1] != 3:
        raise ValueError(f"source {x.shape} and target {y.shape} must both be (N, 3)")
    if len(x) < 3:
        raise DegenerateAlignmentError(
            f"{len(x)} associated poses: a rigid alignment needs at least 3; "
            "check that estimate and ground-truth stamps match"
        )
    mx, my = x.mean(axis=0), y.mean(axis=0)
    cov = (y - my).T @ (x - mx) / len(x)
    u, d, vt = np.linalg.svd(cov)
    tol = max(float(d[0]) * 1e-10, float(np.finfo(d.dtype).eps))
    if np.count_nonzero(d > tol) < 2:
        raise DegenerateAlignmentError(
            f"{len(x)} associated positions are (nearly) collinear: the alignment is undefined; "
            "evaluate a longer trajectory"
        )
    s = np.eye(3)
    if np.linalg.det(u) * np.linalg.det(vt) < 0.0:
        s[2, 2] = -1.0
    R = u @ s @ vt
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = my - R @ mx
    return T


def associate(
    ref_stamps_ns: NDArray[np.integer],
    est_stamps_ns: NDArray[np.integer],
    *,
    max_diff_ns: int = DEFAULT_MAX_DIFF_NS,
) -> tuple[I64, I64]:
    """``(ref_index, est_index)`` of matched poses, sorted by estimate index.

    Each estimate stamp takes the nearest reference stamp within ``max_diff_ns``; a reference
    pose matched by several estimates keeps the closest (the first on a tie).
    """
    ref = np.asarray(ref_stamps_ns, dtype=np.int64)
    est = np.asarray(est_stamps_ns, dtype=np.int64)
    if len(ref) == 0 or len(est) == 0:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    order = np.argsort(ref, kind="stable")
    ref_sorted = ref[order]
    pos = np.searchsorted(ref_sorted, est)
    lo = np.clip(pos - 1, 0, len(ref) - 1)
    hi = np.clip(pos, 0, len(ref) - 1)
    d_lo = np.abs(est - ref_sorted[lo])
    d_hi = np.abs(ref_sorted[hi] - est)
    take_hi = d_hi < d_lo
    nearest = np.where(take_hi, hi, lo)
    diff = np.where(take_hi, d_hi, d_lo)
    est_idx = np.flatnonzero(diff <= max_diff_ns)
    ref_idx = order[nearest[est_idx]]
    diff = diff[est_idx]
    # one estimate per reference pose: the closest in time, then the first
    rank = np.lexsort((est_idx, diff, ref_idx))
    first = np.ones(len(rank), dtype=bool)
    first[1:] = ref_idx[rank][1:] != ref_idx[rank][:-1]
    keep = np.sort(rank[first])
    return ref_idx[keep].astype(np.int64), est_idx[keep].astype(np.int64)


@dataclass(frozen=True)
class AteResult:
    """ATE of associated poses after the alignment ``T_gt_est`` (errors in metres)."""

    rmse_m: float
    mean_m: float
    median_m: float
    max_m: float
    poses: int
    T_gt_est: F64
    stamps_ns: I64
    errors_m: F64
    gt_positions: F64
    est_positions_aligned: F64
    session: str | None = None

    def metrics(self, stage: str = "eval", metric: str = "ate") -> list[dict[str, Any]]:
        """Rows for the ``metrics`` table: ``{metric}_rmse``, ``_mean``, ``_max``, ``_poses``."""
        figures = [
            ("rmse", self.rmse_m, "m"),
            ("mean", self.mean_m, "m"),
            ("max", self.max_m, "m"),
            ("poses", float(self.poses), "count"),
        ]
        return [
            {
                "stage": stage,
                "metric": f"{metric}_{m}",
                "session": self.session,
                "value": v,
                "unit": u,
            }
            for m, v, u in figures
        ]


def _result(T: F64, gt: F64, est: F64, stamps: I64, session: str | None) -> AteResult:
    aligned = est @ T[:3, :3].T + T[:3, 3]
    err = np.linalg.norm(aligned - gt, axis=1)
    return AteResult(
        rmse_m=float(np.sqrt(np.mean(err**2))),
        mean_m=float(np.mean(err)),
        median_m=float(np.median(err)),
        max_m=float(np.max(err)),
        poses=len(err),
        T_gt_est=T,
        stamps_ns=stamps,
        errors_m=err,
        gt_positions=gt,
        est_positions_aligned=aligned,
        session=session,
    )


def _associated(
    gt_stamps: NDArray[np.integer],
    gt_poses: NDArray[np.floating],
    est_stamps: NDArray[np.integer],
    est_poses: NDArray[np.floating],
    max_diff_ns: int,
    what: str,
) -> tuple[F64, F64, I64]:
    gt_pos = _positions(gt_poses, f"{what} ground truth")
    est_pos = _positions(est_poses, f"{what} estimate")
    gs, es = np.asarray(gt_stamps, np.int64), np.asarray(est_stamps, np.int64)
    if len(gs) != len(gt_pos) or len(es) != len(est_pos):
        raise ValueError(f"{what}: stamps and poses differ in length")
    ig, ie = associate(gs, es, max_diff_ns=max_diff_ns)
    if len(ig) == 0:
        raise StageError(
            f"{what}: no estimate stamp within {max_diff_ns / 1e6:g} ms of a ground-truth stamp; "
            "check that both trajectories use the same clock"
        )
    return gt_pos[ig], est_pos[ie], es[ie]


def ate(
    gt_stamps_ns: NDArray[np.integer],
    gt_poses: NDArray[np.floating],
    est_stamps_ns: NDArray[np.integer],
    est_poses: NDArray[np.floating],
    *,
    max_diff_ns: int = DEFAULT_MAX_DIFF_NS,
    align: bool = True,
    session: str | None = None,
) -> AteResult:
    """ATE of one trajectory (poses ``(N, 4, 4)`` or positions ``(N, 3)``), as ``evo_ape -a``.

    ``align=False`` evaluates in the estimate's frame as given (``T_gt_est`` = identity).
    """
    what = f"session {session}" if session else "trajectory"
    gt, est, stamps = _associated(
        gt_stamps_ns, gt_poses, est_stamps_ns, est_poses, max_diff_ns, what
    )
    T = umeyama_se3(est, gt) if align else np.eye(4)
    return _result(T, gt, est, stamps, session)


def ate_tum(
    gt_path: str | os.PathLike[str],
    est_path: str | os.PathLike[str],
    *,
    max_diff_ns: int = DEFAULT_MAX_DIFF_NS,
    align: bool = True,
) -> AteResult:
    """:func:`ate` of two TUM files (``evo_ape tum GT EST -a``)."""
    gt = load_tum(gt_path)
    est = load_tum(est_path)
    return ate(
        gt.stamps_ns,
        gt.T_world_base,
        est.stamps_ns,
        est.T_world_base,
        max_diff_ns=max_diff_ns,
        align=align,
    )


@dataclass(frozen=True)
class MultiSessionAte:
    """Joint ATE of a merged map and per-session figures (``joint`` and ``own`` alignment).

    ``own`` holds ``None`` for a session whose own alignment is degenerate (< 3 poses, a line).
    """

    joint: AteResult
    per_session_joint: dict[str, AteResult]
    per_session_own: dict[str, AteResult | None] = field(default_factory=dict)

    def metrics(self, stage: str = "eval") -> list[dict[str, Any]]:
        """Rows for the ``metrics`` table: ``ate_*`` (run), ``ate_joint_*`` / ``ate_own_*``."""
        rows = self.joint.metrics(stage, "ate")
        for res in self.per_session_joint.values():
            rows += res.metrics(stage, "ate_joint")
        for res_own in self.per_session_own.values():
            if res_own is not None:
                rows += res_own.metrics(stage, "ate_own")
        return rows


def multi_session_ate(
    gt: SessionPoses,
    est: SessionPoses,
    *,
    max_diff_ns: int = DEFAULT_MAX_DIFF_NS,
) -> MultiSessionAte:
    """ATE of every session of ``est`` against ``gt`` under one joint rigid alignment.

    Both map ``session -> (stamps_ns, poses or positions)``; ``est`` is in the merged map frame,
    ``gt`` in the ground-truth world. Leave out sessions that the merge did not connect (they
    stay in their own odometry frame and would spoil the joint alignment).
    """
    if not est:
        raise StageError("no estimated session to evaluate; pass at least one merged session")
    missing = sorted(set(est) - set(gt))
    if missing:
        raise StageError(
            f"session {missing[0]}: no ground truth for it; pass the ground truth of every "
            "evaluated session"
        )
    names = sorted(est)
    parts = {
        s: _associated(*gt[s], *est[s], max_diff_ns=max_diff_ns, what=f"session {s}") for s in names
    }
    gt_all = np.concatenate([parts[s][0] for s in names])
    est_all = np.concatenate([parts[s][1] for s in names])
    stamps_all = np.concatenate([parts[s][2] for s in names])
    T = umeyama_se3(est_all, gt_all)
    joint = _result(T, gt_all, est_all, stamps_all, None)
    per_joint = {s: _result(T, *parts[s][:2], parts[s][2], s) for s in names}
    per_own: dict[str, AteResult | None] = {}
    for s in names:
        g, e, st = parts[s]
        try:
            per_own[s] = _result(umeyama_se3(e, g), g, e, st, s)
        except DegenerateAlignmentError:
            per_own[s] = None
    return MultiSessionAte(joint, per_joint, per_own)


def poses_by_session(table: Any) -> dict[str, tuple[I64, F64]]:
    """``session -> (stamps_ns, T (N, 4, 4))`` from a pose table (Arrow or polars).

    Reads the columns ``session, stamp_ns, x, y, z, qx, qy, qz, qw`` that ``merged_poses`` and the
    simulator's ``ground_truth.parquet`` share; rows are sorted by stamp within each session.
    """
    cols = ["session", "stamp_ns", "x", "y", "z", "qx", "qy", "qz", "qw"]
    names = list(getattr(table, "column_names", None) or getattr(table, "columns", []))
    absent = [c for c in cols if c not in names]
    if absent:
        raise StageError(
            f"pose table lacks column {absent[0]!r}; pass merged_poses or ground truth"
        )

    def col(name: str) -> NDArray[Any]:
        c = table[name]
        return np.asarray(c.to_numpy() if hasattr(c, "to_numpy") else c)

    session = col("session").astype(str)
    stamps = col("stamp_ns").astype(np.int64)
    t = np.column_stack([col(c).astype(np.float64) for c in ("x", "y", "z")])
    q = np.column_stack([col(c).astype(np.float64) for c in ("qx", "qy", "qz", "qw")])
    T = se3.from_translation_quaternion(t, q)
    out: dict[str, tuple[I64, F64]] = {}
    for s in np.unique(session):
        idx = np.flatnonzero(session == s)
        idx = idx[np.argsort(stamps[idx], kind="stable")]
        out[str(s)] = (stamps[idx], T[idx])
    return out
