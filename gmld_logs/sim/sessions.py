"""Split one long drive into overlapping field sessions (as GMLD splits KITTI 00 and 02).

Each session is a stretch of the source trajectory; neighbouring stretches share ``overlap_m``
metres of road, so the overlap graph is connected. Some sessions drive their stretch backwards
(the base turned by 180° so it still drives forward) and sessions keep to different lanes: a
sideways shift of the base poses. All lane offsets lie on one side of the source route, so two
sessions on the same road are at most the largest offset apart.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray
from scipy.spatial import cKDTree

from gmld_logs.errors import ConfigError
from gmld_logs.sim.trajectory import Trajectory

F64 = NDArray[np.float64]
I64 = NDArray[np.int64]

#: Session ``k`` starts at ``SESSION_EPOCH_NS + k * session_gap_s`` (2023-11-14 22:13:20 UTC).
SESSION_EPOCH_NS = 1_700_000_000 * 10**9
_OPPOSITE_DEG = 150.0


@dataclass(frozen=True)
class SessionPlan:
    """One session: ground-truth base poses and where they come from in the source drive.

    ``indices`` are source pose indices in this session's driving order (descending when
    ``reversed``); ``trajectory`` holds the session's own poses (turned by 180° about z when
    reversed, then shifted ``lateral_offset_m`` along the base y axis) and re-based stamps.
    """

    name: str
    indices: I64
    trajectory: Trajectory
    reversed: bool
    lateral_offset_m: float
    source_range_m: tuple[float, float]


def _yaw_flip() -> F64:
    T = np.eye(4)
    T[0, 0] = T[1, 1] = -1.0
    return T


def split_sessions(
    traj: Trajectory,
    n_sessions: int,
    seed: int,
    *,
    overlap_m: float = 80.0,
    lateral_offset_m: tuple[float, float] = (1.5, 3.5),
    reverse_some: bool = True,
    reverse_alternate: bool = False,
    jitter: float = 0.2,
    session_gap_s: float = 86_400.0,
) -> list[SessionPlan]:
    """Partition ``traj`` into ``n_sessions`` overlapping sessions, deterministic from ``seed``.

    The path is cut into ``n_sessions`` stretches of about equal length (cut points moved by up
    to ``jitter`` of a stretch); each stretch is extended by ``overlap_m / 2`` at both ends, so
    neighbours share ``overlap_m`` metres of road. With ``reverse_some`` at least one session
    (never session 0) is driven backwards, so some shared stretch is driven both ways; with
    ``reverse_alternate`` every odd session is, so every shared stretch is. Session 0 keeps the
    source lane; the others shift by a magnitude drawn from ``lateral_offset_m`` (``(0, 0)`` for
    none). Raises :class:`ConfigError` for impossible settings.
    """
    if n_sessions < 1:
        raise ConfigError(f"n_sessions must be >= 1, got {n_sessions}")
    lo, hi = lateral_offset_m
    if not 0 <= lo <= hi:
        raise ConfigError(f"lateral_offset_m must be 0 <= low <= high, got {lateral_offset_m}")
    if n_sessions > 1 and not overlap_m > 0:
        raise ConfigError(f"overlap_m must be > 0 so sessions share road, got {overlap_m}")
    if not 0 <= jitter < 0.5:
        raise ConfigError(f"jitter must be in [0, 0.5), got {jitter}")
    rng = np.random.default_rng(seed)
    s = traj.distances()
    total = float(s[-1])
    chunk = total / n_sessions
    if n_sessions > 1 and chunk < max(overlap_m, 10.0):
        raise ConfigError(
            f"{traj.name}: {total:.0f} m of path is too short for {n_sessions} sessions "
            f"overlapping by {overlap_m} m; use fewer sessions or a smaller overlap_m"
        )
    cuts = np.linspace(0.0, total, n_sessions + 1)
    cuts[1:-1] += rng.uniform(-jitter, jitter, n_sessions - 1) * chunk
    flips = rng.random(n_sessions) < 0.4 if reverse_some else np.zeros(n_sessions, dtype=bool)
    flips[0] = False
    if reverse_some and n_sessions > 1 and not flips.any():
        flips[rng.integers(1, n_sessions)] = True
    if reverse_alternate:
        flips = np.arange(n_sessions) % 2 == 1
    side = rng.choice([-1.0, 1.0])
    magnitudes = rng.uniform(lo, hi, n_sessions)
    magnitudes[0] = 0.0

    plans: list[SessionPlan] = []
    for k in range(n_sessions):
        start = max(cuts[k] - (overlap_m / 2 if k > 0 else 0.0), 0.0)
        end = min(cuts[k + 1] + (overlap_m / 2 if k < n_sessions - 1 else 0.0), total)
        idx = np.flatnonzero((s >= start) & (s <= end)).astype(np.int64)
        if len(idx) < 2:
            raise ConfigError(
                f"{traj.name}: session {k} would hold {len(idx)} pose(s); use fewer sessions"
            )
        # one world side for every session: a reversed base has its y axis the other way round
        offset = float(side * magnitudes[k] * (-1.0 if flips[k] else 1.0)) + 0.0
        plans.append(
            make_plan(
                traj,
                k,
                idx,
                reversed_=bool(flips[k]),
                lateral_offset_m=offset,
                source_range_m=(float(start), float(end)),
                session_gap_s=session_gap_s,
            )
        )
    if n_sessions > 1:
        overlaps = session_overlaps(plans, radius_m=max(5.0, hi + 1.0))
        if not overlap_graph_connected(overlaps):
            raise ConfigError(
                f"{traj.name}: sessions do not all overlap; increase overlap_m ({overlap_m} m)"
            )
    return plans


def make_plan(
    traj: Trajectory,
    k: int,
    idx: I64,
    *,
    reversed_: bool = False,
    lateral_offset_m: float = 0.0,
    source_range_m: tuple[float, float] | None = None,
    session_gap_s: float = 86_400.0,
) -> SessionPlan:
    """Session ``k`` (``session_<k>``): the source poses ``idx`` (ascending) of ``traj``.

    Driven backwards when ``reversed_`` (the base turned by 180° about z), then shifted
    ``lateral_offset_m`` along its own y axis; stamps re-based to start at
    ``SESSION_EPOCH_NS + k * session_gap_s``. ``source_range_m`` defaults to the path
    distances of the first and last pose.
    """
    if source_range_m is None:
        s = traj.distances()
        source_range_m = (float(s[idx[0]]), float(s[idx[-1]]))
    stamps = traj.stamps_ns[idx]
    poses = traj.T_world_base[idx]
    if reversed_:
        idx = idx[::-1]
        stamps = stamps[-1] - stamps[::-1]
        poses = poses[::-1] @ _yaw_flip()
    else:
        stamps = stamps - stamps[0]
    shift = np.eye(4)
    shift[1, 3] = lateral_offset_m
    name = f"session_{k}"
    session_start = SESSION_EPOCH_NS + round(k * session_gap_s * 1e9)
    return SessionPlan(
        name=name,
        indices=idx,
        trajectory=Trajectory(stamps + session_start, poses @ shift, name),
        reversed=reversed_,
        lateral_offset_m=lateral_offset_m,
        source_range_m=source_range_m,
    )


def session_overlaps(
    plans: list[SessionPlan], radius_m: float = 5.0, *, opposite: bool = False
) -> I64:
    """``M[i, j]``: poses of session ``i`` within ``radius_m`` of some pose of session ``j``.

    With ``opposite`` only poses whose nearest pose of ``j`` heads the other way (heading
    difference over 150°) count. The diagonal is each session's own pose count (0 if
    ``opposite``).
    """
    n = len(plans)
    out = np.zeros((n, n), dtype=np.int64)
    trees = [cKDTree(p.trajectory.positions) for p in plans]
    for i, pi in enumerate(plans):
        for j, pj in enumerate(plans):
            if i == j:
                out[i, j] = 0 if opposite else len(pi.trajectory)
                continue
            dist, nearest = trees[j].query(pi.trajectory.positions, k=1)
            near = dist <= radius_m
            if opposite:
                dyaw = pi.trajectory.yaw - pj.trajectory.yaw[nearest]
                diff = np.degrees(np.abs(np.angle(np.exp(1j * dyaw))))
                near &= diff > _OPPOSITE_DEG
            out[i, j] = int(near.sum())
    return out


def overlap_graph_connected(overlaps: I64, min_poses: int = 1) -> bool:
    """Whether sessions linked by ``>= min_poses`` shared poses (either way) form one graph."""
    m = np.asarray(overlaps)
    n = len(m)
    if n == 0:
        return True
    adjacent = np.maximum(m, m.T) >= min_poses
    seen = np.zeros(n, dtype=bool)
    seen[0] = True
    frontier = seen.copy()
    while frontier.any():
        reached = adjacent[frontier].any(axis=0) & ~seen
        seen |= reached
        frontier = reached
    return bool(seen.all())
