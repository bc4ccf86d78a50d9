"""How well a merge stitched its sessions together, measured against ground truth.

The *stitching error* of two sessions is the error of the merged relative pose
``T_map_a⁻¹ T_map_b`` against the ground truth's ``T_world_a⁻¹ T_world_b``
(:func:`gmld_logs.eval.registration.registration_errors`) at keyframe pairs of the two sessions
that truly overlap: ground-truth sensor positions less than :data:`OVERLAP_RADIUS_M` apart. The
pairs are each keyframe with its nearest keyframe of every other session
(:func:`nearest_partners`), which bounds their number by keyframes x (sessions - 1) and keeps
the pairs where the two maps meet.

A session pair is *merged* when both sessions are connected (in the one merged map), and merged
*correctly* when, in addition, the 95th percentiles of its errors are within
:data:`POSE_TE_TOLERANCE_M` and :data:`POSE_RE_TOLERANCE_DEG` (1 m, 2 deg): at its overlapping
pairs when the two overlap in truth, else (its *placement*) at every nearest-partner pair of the
two, however far apart.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray
from scipy.spatial import cKDTree

from gmld_logs.eval.registration import PAIR_RADIUS_M, registration_errors, relative_ground_truth
from gmld_logs.geometry import se3

F64 = NDArray[np.float64]
I64 = NDArray[np.int64]
BOOL = NDArray[np.bool_]

#: Keyframes of two sessions this close in ground truth (strictly) overlap.
OVERLAP_RADIUS_M = PAIR_RADIUS_M
#: A relative pose off the truth by more than these is wrong: a loop closure's, or the 95th
#: percentile of a merged session pair's errors.
POSE_TE_TOLERANCE_M = 1.0
POSE_RE_TOLERANCE_DEG = 2.0


def pair_label(a: str, b: str) -> str:
    """The ``session`` value of a session pair's figures: ``"a+b"`` with ``a < b``."""
    return "+".join(sorted((a, b)))


def nearest_partners(positions: NDArray[np.floating], sessions: NDArray[np.str_]) -> I64:
    """Each row with its nearest row of every other session, ``(M, 2)``, deduplicated.

    Rows ``(i, j)`` have ``sessions[i] < sessions[j]``; sorted by ``(i, j)``.
    """
    pos = np.asarray(positions, np.float64)
    labels = np.asarray(sessions).astype(str)
    found: list[I64] = []
    for s in np.unique(labels):
        mine, others = np.flatnonzero(labels == s), np.flatnonzero(labels != s)
        if len(others) == 0:
            continue
        _, nearest = cKDTree(pos[mine]).query(pos[others], k=1)
        found.append(np.column_stack([others, mine[np.asarray(nearest, np.int64)]]))
    if not found:
        return np.zeros((0, 2), np.int64)
    pairs = np.concatenate(found)
    swap = labels[pairs[:, 0]] > labels[pairs[:, 1]]
    pairs = np.where(swap[:, None], pairs[:, ::-1], pairs)
    return np.ascontiguousarray(np.unique(pairs, axis=0), np.int64)


@dataclass(frozen=True)
class PoseErrors:
    """Relative-pose errors of some keyframe pairs: medians and 95th percentiles."""

    pairs: int
    te_median_m: float
    te_p95_m: float
    re_median_deg: float
    re_p95_deg: float

    @classmethod
    def of(cls, re_deg: F64, te_m: F64) -> PoseErrors:
        """Statistics of ``registration_errors`` output (NaN when there is no pair)."""
        if len(te_m) == 0:
            return cls(0, np.nan, np.nan, np.nan, np.nan)
        return cls(
            len(te_m),
            float(np.median(te_m)),
            float(np.percentile(te_m, 95)),
            float(np.median(re_deg)),
            float(np.percentile(re_deg, 95)),
        )

    def within_bounds(self) -> bool:
        """Both 95th percentiles within the tolerances (1 m, 2 deg)."""
        te_ok = self.te_p95_m <= POSE_TE_TOLERANCE_M
        return bool(te_ok and self.re_p95_deg <= POSE_RE_TOLERANCE_DEG)


def relative_pose_errors(
    T_map: NDArray[np.floating], T_world: NDArray[np.floating], pairs: I64
) -> tuple[F64, F64]:
    """``(RE_deg, TE_m)`` of the merged ``T_a_b`` against the truth's at rows ``(a, b)``."""
    a, b = pairs[:, 0], pairs[:, 1]
    T_est = se3.inverse(np.asarray(T_map, np.float64)[a]) @ np.asarray(T_map, np.float64)[b]
    return registration_errors(T_est, relative_ground_truth(T_world[a], T_world[b]))


@dataclass(frozen=True)
class SessionPair:
    """The verdict on one pair of sessions (``a < b``)."""

    a: str
    b: str
    overlaps_in_truth: bool
    merged: bool
    #: At the truly overlapping pairs (only when merged and overlapping).
    stitching: PoseErrors | None
    #: At every nearest-partner pair (only when merged and not overlapping).
    placement: PoseErrors | None

    @property
    def label(self) -> str:
        """``"a+b"``."""
        return pair_label(self.a, self.b)

    @property
    def merged_correctly(self) -> bool:
        """Merged, and its stitching (or, without overlap, its placement) within the bounds."""
        errors = self.stitching if self.overlaps_in_truth else self.placement
        return self.merged and errors is not None and errors.within_bounds()


@dataclass(frozen=True)
class StitchingResult:
    """Every session pair's verdict, the sessions' overlap and links, and all stitching errors."""

    pairs: list[SessionPair]
    overlapping: dict[str, bool]
    linked: dict[str, bool]
    stitching: PoseErrors

    @property
    def linked_without_overlap(self) -> list[str]:
        """Sessions that overlap no other in truth yet share the merged map with another."""
        return [s for s, linked in self.linked.items() if linked and not self.overlapping[s]]


def evaluate_stitching(
    sessions: NDArray[np.str_],
    T_world: NDArray[np.floating],
    T_map: NDArray[np.floating],
    connected: dict[str, bool],
    radius_m: float = OVERLAP_RADIUS_M,
) -> StitchingResult:
    """Session-pair verdicts of keyframes with ground truth ``T_world`` and merged ``T_map``.

    ``sessions``: one label per keyframe; ``connected``: per session of the merge (with ground
    truth or not), whether it is in the merged map. A session is *linked* when it is connected
    and another session is too.
    """
    labels = np.asarray(sessions).astype(str)
    names = sorted(set(labels.tolist()))
    pairs = nearest_partners(np.asarray(T_world)[:, :3, 3], labels)
    gap = np.linalg.norm(T_world[pairs[:, 0], :3, 3] - T_world[pairs[:, 1], :3, 3], axis=1)
    close = gap < radius_m
    sa, sb = labels[pairs[:, 0]], labels[pairs[:, 1]]
    verdicts: list[SessionPair] = []
    stitched: list[I64] = []
    for i, a in enumerate(names):
        for b in names[i + 1 :]:
            of_pair = (sa == a) & (sb == b)
            overlaps = bool((of_pair & close).any())
            merged = connected.get(a, False) and connected.get(b, False)
            stitching = placement = None
            if merged:
                chosen = pairs[of_pair & close] if overlaps else pairs[of_pair]
                errors = PoseErrors.of(*relative_pose_errors(T_map, T_world, chosen))
                if overlaps:
                    stitching = errors
                    stitched.append(chosen)
                else:
                    placement = errors
            verdicts.append(SessionPair(a, b, overlaps, merged, stitching, placement))
    overlapping = {s: any(p.overlaps_in_truth for p in verdicts if s in (p.a, p.b)) for s in names}
    in_map = [s for s, is_connected in connected.items() if is_connected]
    linked = {s: s in in_map and len(in_map) > 1 for s in names}
    all_stitched = np.concatenate(stitched) if stitched else np.zeros((0, 2), np.int64)
    overall = PoseErrors.of(*relative_pose_errors(T_map, T_world, all_stitched))
    return StitchingResult(verdicts, overlapping, linked, overall)
