"""Place-recognition precision/recall with the paper protocol (IV), single- and cross-session.

Each query keyframe retrieves its top-1 database keyframe by descriptor distance among the
*allowed* ones. Sweeping a threshold ``tau`` over the top-1 distances, a query is *accepted* when
its top-1 distance is ``<= tau``; an accepted query is a true positive when the ground-truth
distance between query and retrieved keyframe is ``< 5 m``, else a false positive.

- precision = TP / accepted,
- recall, convention ``"positives"`` (the default): TP / number of queries that *have* a true
  match, i.e. any allowed database keyframe within 5 m (queries without one can only produce false
  positives). This is the strict reading: a query with a true match whose top-1 is wrong counts
  as a false positive *and* stays in the recall denominator.
- recall, convention ``"tp_fn"`` (LCDNet's and Scan Context's evaluation code): TP / (TP + FN),
  where FN = queries with a true match that are *not accepted*; a wrong accepted top-1 is only
  a false positive. It gives higher recall than ``"positives"`` and is what several KITTI tables
  report.
- F1-max = max over the sweep of 2PR / (P + R); AP = sum_i (R_i - R_{i-1}) P_i over the sweep
  points in increasing threshold (so increasing recall), with R_0 = 0.

Allowed pairs:

- :func:`sequence_mask` - one sequence, every scan against all preceding scans except the 50 most
  recent (database index ``j < i - 50``);
- :func:`cross_session_mask` - multi-session merging: each keyframe against every keyframe of the
  *other* sessions; :func:`evaluate_cross_session` adds a per-session breakdown (by the query's
  session).

Inputs are a descriptor distance matrix (then :func:`top1` picks the best allowed entry) or the
top-1 index and distance per query straight from a retrieval (as the baselines give), plus
ground-truth positions in one common world frame.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np
from numpy.typing import NDArray
from scipy.spatial import cKDTree

F64 = NDArray[np.float64]
I64 = NDArray[np.int64]
BOOL = NDArray[np.bool_]
Convention = Literal["positives", "tp_fn"]

POSITIVE_RADIUS_M = 5.0
EXCLUDE_RECENT = 50


def sequence_mask(n: int, exclude_recent: int = EXCLUDE_RECENT) -> BOOL:
    """``(n, n)`` allowed pairs of a sequence: query ``i`` retrieves ``j < i - exclude_recent``."""
    i = np.arange(n)
    return np.asarray(i[None, :] < i[:, None] - exclude_recent)


def cross_session_mask(
    query_sessions: Sequence[str] | NDArray[Any], db_sessions: Sequence[str] | NDArray[Any]
) -> BOOL:
    """``(Q, N)`` allowed pairs: a query may retrieve only keyframes of another session."""
    q = np.asarray(query_sessions)
    d = np.asarray(db_sessions)
    return np.asarray(q[:, None] != d[None, :])


def top1(
    distances: NDArray[np.floating], allowed: NDArray[np.bool_] | None = None
) -> tuple[I64, F64]:
    """``(index (Q,), distance (Q,))`` of the smallest allowed entry per row of ``(Q, N)``.

    Rows without an allowed (finite) entry get index -1 and distance ``inf``.
    """
    D = np.asarray(distances, dtype=np.float64)
    if D.ndim != 2:
        raise ValueError(f"distances must be (Q, N), got {D.shape}")
    if allowed is not None:
        mask = np.asarray(allowed, dtype=bool)
        if mask.shape != D.shape:
            raise ValueError(f"allowed {mask.shape} must match distances {D.shape}")
        D = np.where(mask, D, np.inf)
    D = np.where(np.isnan(D), np.inf, D)
    if D.shape[1] == 0:
        return np.full(len(D), -1, np.int64), np.full(len(D), np.inf)
    idx = np.argmin(D, axis=1)
    dist = D[np.arange(len(D)), idx]
    idx = np.where(np.isfinite(dist), idx, -1)
    return idx.astype(np.int64), dist


def has_true_match(
    query_positions: NDArray[np.floating],
    db_positions: NDArray[np.floating],
    allowed: NDArray[np.bool_] | None = None,
    *,
    radius_m: float = POSITIVE_RADIUS_M,
) -> BOOL:
    """``(Q,)``: whether the query has an allowed database keyframe closer than ``radius_m``."""
    qp = np.asarray(query_positions, dtype=np.float64)
    dp = np.asarray(db_positions, dtype=np.float64)
    out = np.zeros(len(qp), dtype=bool)
    if len(qp) == 0 or len(dp) == 0:
        return out
    near = cKDTree(qp).sparse_distance_matrix(cKDTree(dp), radius_m, output_type="ndarray")
    qi = near["i"].astype(np.int64)
    dj = near["j"].astype(np.int64)
    ok = near["v"] < radius_m
    if allowed is not None:
        mask = np.asarray(allowed, dtype=bool)
        if mask.shape != (len(qp), len(dp)):
            raise ValueError(f"allowed {mask.shape} must be (Q, N) = {(len(qp), len(dp))}")
        ok &= mask[qi, dj]
    out[qi[ok]] = True
    return out


@dataclass(frozen=True)
class PrResult:
    """A precision-recall curve (one point per distinct top-1 distance) and its summary."""

    thresholds: F64
    precision: F64
    recall: F64
    f1_max: float
    threshold_at_f1_max: float
    ap: float
    queries: int
    positives: int
    convention: str
    true_positive: BOOL
    top1_distance: F64

    def metrics(
        self, stage: str = "eval", prefix: str = "pr", session: str | None = None
    ) -> list[dict[str, Any]]:
        """Rows for the ``metrics`` table (``stage, metric, session, value, unit``)."""
        figures = [
            ("f1_max", self.f1_max, "ratio"),
            ("ap", self.ap, "ratio"),
            ("queries", float(self.queries), "count"),
            ("positives", float(self.positives), "count"),
        ]
        return [
            {"stage": stage, "metric": f"{prefix}_{m}", "session": session, "value": v, "unit": u}
            for m, v, u in figures
        ]


def precision_recall(
    top1_distance: NDArray[np.floating],
    true_positive: NDArray[np.bool_],
    has_match: NDArray[np.bool_],
    *,
    convention: Convention = "positives",
) -> PrResult:
    """Sweep the threshold over the top-1 distances; see the module docstring for the rules.

    ``true_positive[q]``: the top-1 of query ``q`` is within 5 m; ``has_match[q]``: the query has
    a true match at all. Queries with an infinite distance (nothing retrieved) are never accepted.
    """
    dist = np.asarray(top1_distance, dtype=np.float64)
    tp_q = np.asarray(true_positive, dtype=bool)
    pos_q = np.asarray(has_match, dtype=bool)
    if not (dist.shape == tp_q.shape == pos_q.shape) or dist.ndim != 1:
        raise ValueError("top1_distance, true_positive and has_match must be (Q,) arrays")
    if convention not in ("positives", "tp_fn"):
        raise ValueError(f"convention must be 'positives' or 'tp_fn', got {convention!r}")
    n_pos = int(pos_q.sum())
    finite = np.isfinite(dist)
    order = np.argsort(dist[finite], kind="stable")
    d = dist[finite][order]
    tp = tp_q[finite][order]
    pos = pos_q[finite][order]
    # the sweep point of each distinct distance is after the last query of its tie group
    last = np.ones(len(d), dtype=bool)
    last[:-1] = d[1:] != d[:-1]
    cum_tp = np.cumsum(tp)[last].astype(np.float64)
    cum_acc = np.arange(1, len(d) + 1)[last].astype(np.float64)
    thresholds = d[last]
    precision = cum_tp / cum_acc
    if convention == "positives":
        denom = np.full(len(cum_tp), float(n_pos))
    else:  # TP + FN, FN = queries with a match that are not accepted
        cum_pos_acc = np.cumsum(pos)[last].astype(np.float64)
        denom = cum_tp + (n_pos - cum_pos_acc)
    recall = np.divide(cum_tp, denom, out=np.zeros_like(cum_tp), where=denom > 0)
    f1 = np.divide(
        2 * precision * recall,
        precision + recall,
        out=np.zeros_like(precision),
        where=(precision + recall) > 0,
    )
    k = int(np.argmax(f1)) if len(f1) else -1
    ap = float(np.sum(np.diff(recall, prepend=0.0) * precision)) if len(recall) else 0.0
    return PrResult(
        thresholds=thresholds,
        precision=precision,
        recall=recall,
        f1_max=float(f1[k]) if k >= 0 else 0.0,
        threshold_at_f1_max=float(thresholds[k]) if k >= 0 else float("nan"),
        ap=ap,
        queries=len(dist),
        positives=n_pos,
        convention=convention,
        true_positive=tp_q,
        top1_distance=dist,
    )


def evaluate_top1(
    top1_index: NDArray[np.integer],
    top1_distance: NDArray[np.floating],
    query_positions: NDArray[np.floating],
    db_positions: NDArray[np.floating],
    allowed: NDArray[np.bool_] | None = None,
    *,
    radius_m: float = POSITIVE_RADIUS_M,
    convention: Convention = "positives",
) -> PrResult:
    """PR of a retrieval given as top-1 index (-1: none) and distance per query.

    ``allowed (Q, N)`` is the database each query was searched in (``None``: all of it); it sets
    who *has* a true match, the recall denominator.
    """
    idx = np.asarray(top1_index, dtype=np.int64)
    dist = np.asarray(top1_distance, dtype=np.float64)
    qp = np.asarray(query_positions, dtype=np.float64)
    dp = np.asarray(db_positions, dtype=np.float64)
    if idx.shape != dist.shape or idx.shape != (len(qp),):
        raise ValueError(
            f"top1_index {idx.shape}, top1_distance {dist.shape} must be (Q,) with Q = {len(qp)}"
        )
    if np.any(idx >= len(dp)):
        raise ValueError(f"top1_index refers past the {len(dp)} database keyframes")
    valid = idx >= 0
    dist = np.where(valid, dist, np.inf)
    gt_dist = np.full(len(qp), np.inf)
    gt_dist[valid] = np.linalg.norm(qp[valid] - dp[idx[valid]], axis=1)
    tp = gt_dist < radius_m
    positives = has_true_match(qp, dp, allowed, radius_m=radius_m)
    return precision_recall(dist, tp, positives, convention=convention)


def evaluate_distance_matrix(
    distances: NDArray[np.floating],
    query_positions: NDArray[np.floating],
    db_positions: NDArray[np.floating],
    allowed: NDArray[np.bool_] | None = None,
    *,
    radius_m: float = POSITIVE_RADIUS_M,
    convention: Convention = "positives",
) -> PrResult:
    """PR of a full ``(Q, N)`` descriptor distance matrix (top-1 among the allowed entries)."""
    idx, dist = top1(distances, allowed)
    return evaluate_top1(
        idx,
        dist,
        query_positions,
        db_positions,
        allowed,
        radius_m=radius_m,
        convention=convention,
    )


def evaluate_sequence(
    distances: NDArray[np.floating],
    positions: NDArray[np.floating],
    *,
    exclude_recent: int = EXCLUDE_RECENT,
    radius_m: float = POSITIVE_RADIUS_M,
    convention: Convention = "positives",
) -> PrResult:
    """The KITTI protocol on one sequence: ``(N, N)`` distances, ``(N, 3)`` positions."""
    allowed = sequence_mask(len(positions), exclude_recent)
    return evaluate_distance_matrix(
        distances, positions, positions, allowed, radius_m=radius_m, convention=convention
    )


@dataclass(frozen=True)
class CrossSessionPr:
    """Cross-session PR over all queries and per query session."""

    overall: PrResult
    per_session: dict[str, PrResult]

    def metrics(self, stage: str = "eval", prefix: str = "pr_cross") -> list[dict[str, Any]]:
        """Rows for the ``metrics`` table: overall (session null), then one set per session."""
        rows = self.overall.metrics(stage, prefix)
        for s, res in self.per_session.items():
            rows += res.metrics(stage, prefix, s)
        return rows


def evaluate_cross_session(
    top1_index: NDArray[np.integer],
    top1_distance: NDArray[np.floating],
    positions: NDArray[np.floating],
    sessions: Sequence[str] | NDArray[Any],
    *,
    radius_m: float = POSITIVE_RADIUS_M,
    convention: Convention = "positives",
) -> CrossSessionPr:
    """Cross-session PR: queries and database are the same keyframes of several sessions.

    ``top1_index``/``top1_distance`` per keyframe must come from a search over the keyframes of
    the *other* sessions (:func:`cross_session_mask`; :func:`top1` makes them from a distance
    matrix); ``positions (N, 3)`` are ground truth in one world frame, ``sessions (N,)`` labels.
    Each session's curve uses its own keyframes as queries.
    """
    labels = np.asarray(sessions).astype(str)
    pos = np.asarray(positions, dtype=np.float64)
    if labels.shape != (len(pos),):
        raise ValueError(f"sessions {labels.shape} must be one label per position ({len(pos)})")
    idx = np.asarray(top1_index, dtype=np.int64)
    if np.any((idx >= 0) & (labels[np.clip(idx, 0, None)] == labels)):
        raise ValueError("a top-1 match lies in the query's own session; search other sessions")
    allowed = cross_session_mask(labels, labels)
    overall = evaluate_top1(
        idx, top1_distance, pos, pos, allowed, radius_m=radius_m, convention=convention
    )
    per: dict[str, PrResult] = {}
    for s in np.unique(labels):
        q = labels == s
        per[str(s)] = precision_recall(
            overall.top1_distance[q],
            overall.true_positive[q],
            has_true_match(pos[q], pos, allowed[q], radius_m=radius_m),
            convention=convention,
        )
    return CrossSessionPr(overall, per)
