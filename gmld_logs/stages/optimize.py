"""The optimize stage: one factor graph over the keyframes of all sessions (paper III-G).

Nodes are the keyframe poses ``T_map_sensor`` of every session connected to the reference session.
Factors: a prior fixing the first keyframe of the reference session at its odometry pose; each
session's pose-graph edges (``WORK/edges/<session>.parquet``); the verified loop closures (noise
from their information, optionally under a robust kernel); then, in ``scan_rounds`` rounds,
GICP scan-matching factors (:mod:`gmld_logs.stages.scan_factor`) between inter-session keyframes
that overlap under the current estimate. Everything is optimised with Levenberg-Marquardt.

Connectivity: sessions are nodes and loop closures edges. The component of the reference session
is optimised together. A session outside it is reported (``connected=False``) and keeps its
odometry poses untouched: it is never forced into the map.

Reads ``WORK/keyframes/<session>.parquet`` and ``WORK/edges/<session>.parquet``; writes
``WORK/optimize/poses.parquet`` (table ``merged_poses``), ``WORK/optimize/
poses_without_scan_matching.parquet`` (same table, the first optimisation) and
``WORK/optimize/scan_factors.parquet`` (one row per scan-matching factor and round).
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import gtsam
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
from numpy.typing import NDArray
from pydantic import BaseModel, ConfigDict, Field
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

from gmld_logs.errors import ConfigError, SchemaError, StageError
from gmld_logs.geometry.se3 import inverse, to_translation_quaternion
from gmld_logs.geometry.voxel import voxel_downsample
from gmld_logs.stages.scan_factor import GicpCloud, ScanMatchingFactor, nearest_neighbors
from gmld_logs.tables import (
    PARQUET_COMPRESSION,
    atomic_path,
    matrices_from_column,
    read_table,
    table_schema,
    write_table,
)

F64 = NDArray[np.float64]
F32 = NDArray[np.float32]
I64 = NDArray[np.int64]
Progress = Callable[[int, int], None]

# [tx, ty, tz, rx, ry, rz] (tables, ROS) -> [rx, ry, rz, tx, ty, tz] (gtsam Pose3 tangent).
TO_GTSAM = np.array([3, 4, 5, 0, 1, 2])

SCAN_FACTORS_SCHEMA = pa.schema(
    [
        pa.field("session_a", pa.string(), nullable=False),
        pa.field("keyframe_a", pa.int32(), nullable=False),
        pa.field("session_b", pa.string(), nullable=False),
        pa.field("keyframe_b", pa.int32(), nullable=False),
        pa.field("round", pa.int32(), nullable=False),
        pa.field("overlap", pa.float64(), nullable=False),
        pa.field("overlap_ab", pa.float64(), nullable=False),
        pa.field("overlap_ba", pa.float64(), nullable=False),
        pa.field("inliers", pa.int32(), nullable=False),
    ],
    metadata={"gmld.table": "scan_factors"},
)
"""Scan-matching factors: target keyframe a, source keyframe b (cost of b's points against a's);
``overlap_ab`` = share of a's points with a neighbour in b (``overlap_ba`` the reverse),
``overlap`` = the smaller; ``inliers`` = correspondences at the end of that round."""


class OptimizeConfig(BaseModel):
    """Options of the optimize stage."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    reference_session: str | None = Field(
        None,
        description="Session whose odometry frame becomes the map frame; null = the session in "
        "most loop closures (ties and no loop closures: the first session given).",
    )
    prior_sigma: float = Field(
        1e-4, gt=0, description="Sigma (m and rad) of the prior on the reference's first keyframe."
    )
    robust: Literal["gnc", "none"] = Field(
        "gnc",
        description="gnc: graduated non-convexity with a truncated least squares loss on the "
        "loop closures (odometry and the prior known inliers); loop closures it weighs below "
        "min_weight are rejected (status back_end) and the graph is solved again without them. "
        "none: every loop closure is used.",
    )
    gnc_probability: float = Field(
        0.99,
        gt=0,
        lt=1,
        description="A loop closure is an inlier while its whitened error is below the "
        "chi-square quantile of this probability (6 dof).",
    )
    min_weight: float = Field(
        0.5,
        ge=0,
        le=1,
        description="Loop closures the robust optimisation weighs below this are rejected.",
    )
    bend_t: float = Field(
        0.5,
        gt=0,
        description="Flag a session whose relative motion between two consecutive keyframes "
        "the merge changed by more than this (m).",
    )
    bend_r_deg: float = Field(2.0, gt=0, description="The same for the rotation (deg).")
    loop_kernel: Literal["none", "huber", "cauchy"] = Field(
        "huber", description="Robust kernel on loop-closure factors in the final solves."
    )
    loop_kernel_width: float = Field(
        3.0, gt=0, description="Kernel width in whitened units (sigmas)."
    )
    scan_matching: bool = Field(True, description="Add GICP scan-matching cost factors.")
    scan_rounds: int = Field(
        2, ge=1, description="Overlap search + optimisation rounds with scan-matching factors."
    )
    scan_overlap_min: float = Field(
        0.2, ge=0, le=1, description="Keyframe pairs overlapping at least this share."
    )
    n_k: int = Field(5, ge=1, description="Best-overlapping partners kept per keyframe.")
    scan_scale: float = Field(0.01, gt=0, description="Scale of the GICP cost (H, b, error).")
    scan_voxel: float = Field(0.5, gt=0, description="Voxel of the scan-matching clouds (m).")
    scan_covariance_neighbors: int = Field(20, ge=5, description="Neighbours per covariance.")
    max_correspondence_distance: float = Field(
        1.0, gt=0, description="GICP correspondences at most this far (m)."
    )
    overlap_voxel: float = Field(
        1.0, gt=0, description="Voxel of the overlap clouds (m; used when above scan_voxel)."
    )
    overlap_distance: float = Field(
        1.0,
        gt=0,
        description="A point overlaps when the other cloud has a point this close (m); about "
        "overlap_voxel, since both clouds are sampled on that grid.",
    )
    overlap_radius: float = Field(
        30.0, gt=0, description="Overlap is computed for keyframes at most this far apart (m)."
    )
    overlap_candidates: int = Field(
        20,
        ge=1,
        description="Nearest other-session keyframes per keyframe whose overlap is computed.",
    )
    lm_max_iterations: int = Field(100, ge=1, description="Levenberg-Marquardt iterations.")
    lm_relative_tolerance: float = Field(1e-5, gt=0, description="LM relative error decrease.")
    num_threads: int = Field(
        2,
        ge=1,
        description="Threads for kd-tree searches and covariances (OpenMP); the stage runs "
        "alone, so as many as the machine's cores.",
    )


@dataclass(frozen=True)
class SessionResult:
    """Optimised poses of one session."""

    session: str
    keyframes: I64  # (n,)
    stamps_ns: I64  # (n,)
    poses: F64  # (n, 4, 4) T_map_sensor (T_odom_sensor when not connected)
    poses_without_scan_matching: F64  # (n, 4, 4) after the first optimisation
    initial_poses: F64  # (n, 4, 4) the initial values: odometry placed by the loop closures
    connected: bool
    bend_t_max: float = 0.0  # largest change of a consecutive relative motion (m) ...
    bend_r_max: float = 0.0  # ... and of its rotation (deg), merged map against odometry
    bent: bool = False  # above bend_t / bend_r_deg


@dataclass
class OptimizeResult:
    """What the optimize stage did, with the poses of every session."""

    reference_session: str
    sessions: dict[str, SessionResult]
    unconnected: list[str]
    num_keyframes: int  # in the optimised graph
    num_loop_closures: int  # used as factors
    loop_closures_ignored: int  # naming a session not given, or outside the reference component
    initial_error: float  # pose graph (no scan factors) at the initial values
    error_without_scan_matching: float  # pose graph after the first optimisation
    final_error: float  # last graph (with scan factors when any) at the final values
    pose_graph_error_final: float  # pose graph alone at the final values
    iterations_without_scan_matching: int
    iterations: int  # LM iterations over all optimisations
    scan_factors_per_round: list[int]
    seconds: dict[str, float]
    notes: list[str] = field(default_factory=list)
    loop_weights: F64 = field(default_factory=lambda: np.zeros(0))  # per input loop closure
    loop_status: list[str] = field(default_factory=list)  # used, back_end or unconnected
    poses_path: Path | None = None
    scan_factors_path: Path | None = None

    @property
    def poses(self) -> dict[str, F64]:
        """``session -> (n, 4, 4)`` T_map_sensor after all rounds."""
        return {s: r.poses for s, r in self.sessions.items()}

    @property
    def poses_without_scan_matching(self) -> dict[str, F64]:
        """``session -> (n, 4, 4)`` after the first optimisation (no scan-matching factors)."""
        return {s: r.poses_without_scan_matching for s, r in self.sessions.items()}

    @property
    def num_scan_factors(self) -> int:
        """Scan-matching factors in the last round (0 without scan matching)."""
        return self.scan_factors_per_round[-1] if self.scan_factors_per_round else 0


@dataclass
class _Session:
    name: str
    keyframes: I64
    stamps: I64
    T_odom: F64  # (n, 4, 4), rotations projected onto SO(3) for gtsam
    T_odom_raw: F64  # (n, 4, 4) as stored (what an unconnected session keeps)
    edge_from: I64  # rows
    edge_to: I64
    edge_pose: F64  # (m, 4, 4)
    edge_info: F64  # (m, 6, 6) [tx..rz]
    offset: int = 0  # first gtsam key


@dataclass(frozen=True)
class _Closures:
    sa: I64  # session index
    ka: I64  # row in the session
    sb: I64
    kb: I64
    T: F64  # (n, 4, 4) T_a_b
    info: F64  # (n, 6, 6) [tx..rz]
    ignored: int
    rows: I64 = field(default_factory=lambda: np.zeros(0, np.int64))  # rows of the input table


def _orthonormal(T: F64) -> F64:
    """Transforms with their rotation projected onto SO(3) (gtsam wants exact rotations)."""
    out = np.array(T, dtype=np.float64, copy=True)
    if len(out):
        out[:, :3, :3] = Rotation.from_matrix(out[:, :3, :3]).as_matrix()
    out[:, 3, :] = (0.0, 0.0, 0.0, 1.0)
    return out


def _read_columns(name: str, path: Path, columns: list[str]) -> pa.Table:
    """Some columns of a work table, checked against the schema of ``name``."""
    if not path.exists():
        raise StageError(f"{path}: no such {name} table; run `gmld ingest` for this session first")
    try:
        table = pq.read_table(path, columns=columns)
    except (OSError, pa.ArrowInvalid) as err:
        raise SchemaError(f"{path}: cannot read Parquet ({err})") from err
    schema = table_schema(name)
    for col in columns:
        want = schema.field(col).type
        if col not in table.column_names or not table.schema.field(col).type.equals(want):
            raise SchemaError(f"{path}: column {col!r} missing or not {want}; re-run `gmld ingest`")
    return table


def _rows_of(keyframes: I64, wanted: I64, where: str) -> I64:
    """Row of each keyframe id in ``wanted`` (``keyframes`` sorted); StageError if unknown."""
    rows = np.searchsorted(keyframes, wanted)
    bad = (rows >= len(keyframes)) | (keyframes[np.minimum(rows, len(keyframes) - 1)] != wanted)
    if np.any(bad):
        raise StageError(
            f"{where}: keyframe {int(wanted[np.argmax(bad)])} is not in the keyframes table; "
            "re-run the stages that produced it"
        )
    return rows.astype(np.int64)


def _load_session(work: Path, name: str) -> _Session:
    kf_path = work / "keyframes" / f"{name}.parquet"
    kf = _read_columns("keyframes", kf_path, ["keyframe", "stamp_ns", "T_odom_sensor"])
    ids = kf["keyframe"].to_numpy().astype(np.int64)
    if len(ids) == 0:
        raise StageError(f"{kf_path}: no keyframes; re-run `gmld ingest` on this session's log")
    order = np.argsort(ids, kind="stable")
    ids = ids[order]
    if np.any(np.diff(ids) == 0):
        raise StageError(f"{kf_path}: duplicate keyframe ids; re-run `gmld ingest`")
    stamps = kf["stamp_ns"].to_numpy().astype(np.int64)[order]
    T_raw = matrices_from_column(kf["T_odom_sensor"])[order]

    edge_path = work / "edges" / f"{name}.parquet"
    if not edge_path.exists():
        raise StageError(f"{edge_path}: no such edges table; run `gmld ingest` first")
    edges = read_table("edges", edge_path)
    e_from = _rows_of(ids, edges["from_keyframe"].to_numpy().astype(np.int64), str(edge_path))
    e_to = _rows_of(ids, edges["to_keyframe"].to_numpy().astype(np.int64), str(edge_path))
    e_T = _orthonormal(matrices_from_column(edges["T_from_to"]))
    e_info = matrices_from_column(edges["information"], 6)
    _check_information(e_info, str(edge_path))
    n = len(ids)
    if n > 1:
        graph = coo_matrix((np.ones(len(e_from)), (e_from, e_to)), shape=(n, n))
        pieces, _ = connected_components(graph, directed=False)
        if pieces > 1:
            raise StageError(
                f"{edge_path}: the pose graph of session {name!r} falls into {pieces} pieces; "
                "every keyframe needs an edge path to the others (re-run `gmld ingest`)"
            )
    return _Session(name, ids, stamps, _orthonormal(T_raw), T_raw, e_from, e_to, e_T, e_info)


def _check_information(info: F64, where: str) -> None:
    if len(info) == 0:
        return
    sym = 0.5 * (info + np.swapaxes(info, -1, -2))
    bad = ~np.all(np.isfinite(info), axis=(1, 2))
    bad[~bad] = np.linalg.eigvalsh(sym[~bad])[:, 0] <= 0
    if np.any(bad):
        raise StageError(
            f"{where}: row {int(np.argmax(bad))} has an information matrix that is not positive "
            "definite; fix the producer of these edges or loop closures"
        )


def _load_points(work: Path, session: _Session, voxel: float) -> list[F32]:
    """Each keyframe's points voxelised at ``voxel``, read in batches (row order = keyframes)."""
    path = work / "keyframes" / f"{session.name}.parquet"
    by_id: dict[int, F32] = {}
    try:
        parquet = pq.ParquetFile(path)
        for batch in parquet.iter_batches(columns=["keyframe", "points"], batch_size=16):
            col = batch.column(1)
            offsets = col.offsets.to_numpy()
            flat = col.values.flatten().to_numpy(zero_copy_only=False)
            xyz = np.asarray(flat, np.float32).reshape(-1, 3)
            for i, kf in enumerate(batch.column(0).to_pylist()):
                (down,) = voxel_downsample(xyz[offsets[i] : offsets[i + 1]], voxel)
                by_id[int(kf)] = down
    except (OSError, pa.ArrowInvalid, KeyError) as err:
        raise SchemaError(f"{path}: cannot read the points column ({err})") from err
    return [by_id[int(k)] for k in session.keyframes]


_LOOP_COLUMNS = ("session_a", "keyframe_a", "session_b", "keyframe_b", "T_a_b", "information")


def _loop_closures(
    table: pa.Table | None, sessions: list[_Session], index: dict[str, int]
) -> _Closures:
    empty = np.zeros(0, np.int64)
    if table is None or table.num_rows == 0:
        return _Closures(
            empty, empty, empty, empty, np.zeros((0, 4, 4)), np.zeros((0, 6, 6)), 0, empty
        )
    schema = table_schema("loop_closures")
    for col in _LOOP_COLUMNS:  # weight and status are the stage's output, not its input
        if col not in table.column_names:
            raise SchemaError(
                f"loop closures: no column {col!r}; build them with the loop_closures schema"
            )
    table = table.select(list(_LOOP_COLUMNS)).cast(
        pa.schema([schema.field(c) for c in _LOOP_COLUMNS])
    )
    names_a = table["session_a"].to_pylist()
    names_b = table["session_b"].to_pylist()
    known = np.array([a in index and b in index for a, b in zip(names_a, names_b, strict=True)])
    kept = table.filter(pa.array(known))
    sa = np.array([index[s] for s in kept["session_a"].to_pylist()], dtype=np.int64)
    sb = np.array([index[s] for s in kept["session_b"].to_pylist()], dtype=np.int64)
    ka = np.zeros(len(sa), np.int64)
    kb = np.zeros(len(sb), np.int64)
    ids_a = kept["keyframe_a"].to_numpy().astype(np.int64)
    ids_b = kept["keyframe_b"].to_numpy().astype(np.int64)
    for s, sess in enumerate(sessions):
        where = f"loop closures with session {sess.name!r}"
        ka[sa == s] = _rows_of(sess.keyframes, ids_a[sa == s], where)
        kb[sb == s] = _rows_of(sess.keyframes, ids_b[sb == s], where)
    T = _orthonormal(matrices_from_column(kept["T_a_b"]))
    info = matrices_from_column(kept["information"], 6)
    _check_information(info, "loop closures")
    return _Closures(sa, ka, sb, kb, T, info, int(np.sum(~known)), np.flatnonzero(known))


def gtsam_information(info_txyz: F64) -> F64:
    """A 6x6 information in ``[tx, ty, tz, rx, ry, rz]`` -> gtsam Pose3 order (rotation first)."""
    info = np.asarray(info_txyz, dtype=np.float64)[np.ix_(TO_GTSAM, TO_GTSAM)]
    return np.asarray(0.5 * (info + info.T))


def _gaussian(info_txyz: F64) -> Any:
    return gtsam.noiseModel.Gaussian.Information(gtsam_information(info_txyz))


def _robust(base: Any, cfg: OptimizeConfig) -> Any:
    if cfg.loop_kernel == "huber":
        return gtsam.noiseModel.Robust.Create(
            gtsam.noiseModel.mEstimator.Huber.Create(cfg.loop_kernel_width), base
        )
    if cfg.loop_kernel == "cauchy":
        return gtsam.noiseModel.Robust.Create(
            gtsam.noiseModel.mEstimator.Cauchy.Create(cfg.loop_kernel_width), base
        )
    return base


def _choose_reference(names: list[str], closures: _Closures, cfg: OptimizeConfig) -> int:
    if cfg.reference_session is not None:
        if cfg.reference_session not in names:
            raise ConfigError(
                f"optimize: reference_session {cfg.reference_session!r} is not among the sessions "
                f"{names}; give one of them or null"
            )
        return names.index(cfg.reference_session)
    inter = closures.sa != closures.sb
    counts = np.bincount(
        np.concatenate([closures.sa[inter], closures.sb[inter]]), minlength=len(names)
    )
    return int(np.argmax(counts))  # first session on ties and without loop closures


def _alignment_candidates(
    parent: int, child: int, sessions: list[_Session], align: dict[int, F64], c: _Closures
) -> tuple[F64, F64]:
    """Alignments ``T_map_odom(child)`` implied by each closure between parent and child, and
    the child keyframe positions they involve (for the medoid choice)."""
    fwd = (c.sa == parent) & (c.sb == child)
    bwd = (c.sa == child) & (c.sb == parent)
    P, C = sessions[parent], sessions[child]
    T_map_p = align[parent]
    # b = child: T_map_odomC = T_map_odomP T_odomP_a Z T_odomC_b^-1
    A_f = T_map_p @ P.T_odom[c.ka[fwd]] @ c.T[fwd] @ inverse(C.T_odom[c.kb[fwd]])
    # a = child: T_map_odomC = T_map_odomP T_odomP_b Z^-1 T_odomC_a^-1
    A_b = T_map_p @ P.T_odom[c.kb[bwd]] @ inverse(c.T[bwd]) @ inverse(C.T_odom[c.ka[bwd]])
    pos = np.concatenate([C.T_odom[c.kb[fwd], :3, 3], C.T_odom[c.ka[bwd], :3, 3]])
    return np.concatenate([A_f, A_b]), pos


def _medoid(candidates: F64, positions: F64, limit: int = 200) -> F64:
    """The candidate alignment with the smallest median disagreement with the others."""
    if len(candidates) > limit:
        pick = np.linspace(0, len(candidates) - 1, limit).astype(np.int64)
        candidates, positions = candidates[pick], positions[pick]
    moved = np.einsum("kij,mj->kmi", candidates[:, :3, :3], positions) + candidates[:, None, :3, 3]
    gaps = np.linalg.norm(moved[:, None] - moved[None], axis=-1).mean(axis=-1)  # (K, K)
    return np.asarray(candidates[int(np.argmin(np.median(gaps, axis=1)))])


def _initial_alignments(
    sessions: list[_Session], component: list[int], ref: int, c: _Closures
) -> dict[int, F64]:
    """``T_map_odom`` per connected session: a maximum spanning tree over loop-closure counts."""
    n = len(sessions)
    counts = np.zeros((n, n), np.int64)
    inter = c.sa != c.sb
    np.add.at(counts, (c.sa[inter], c.sb[inter]), 1)
    counts = counts + counts.T
    align = {ref: np.eye(4)}
    todo = set(component) - {ref}
    while todo:
        known = sorted(align)
        sub = counts[np.ix_(known, sorted(todo))]
        i, j = np.unravel_index(int(np.argmax(sub)), sub.shape)
        parent, child = known[i], sorted(todo)[j]
        cand, pos = _alignment_candidates(parent, child, sessions, align, c)
        align[child] = _medoid(cand, pos)
        todo.discard(child)
    return align


def _lm(graph: Any, initial: Any, cfg: OptimizeConfig, what: str) -> tuple[Any, int]:
    params = gtsam.LevenbergMarquardtParams()
    params.setMaxIterations(cfg.lm_max_iterations)
    params.setRelativeErrorTol(cfg.lm_relative_tolerance)
    params.setVerbosityLM("SILENT")
    try:
        optimizer = gtsam.LevenbergMarquardtOptimizer(graph, initial, params)
        result = optimizer.optimize()
    except RuntimeError as err:
        raise StageError(
            f"optimize: Levenberg-Marquardt failed in the {what} ({' '.join(str(err).split())}); "
            "check the edges' and loop closures' information matrices"
        ) from err
    return result, int(optimizer.iterations())


def _poses_of(values: Any, count: int) -> F64:
    flat = np.asarray(gtsam.utilities.extractPose3(values), dtype=np.float64).reshape(count, 12)
    out = np.zeros((count, 4, 4))
    out[:, :3, :3] = flat[:, :9].reshape(count, 3, 3)
    out[:, :3, 3] = flat[:, 9:]
    out[:, 3, 3] = 1.0
    return out


def _values_of(poses: F64) -> Any:
    values = gtsam.Values()
    for key, T in enumerate(poses):
        values.insert(key, gtsam.Pose3(T))
    return values


def _ranked(groups: I64, score: F64, limit: int) -> NDArray[np.bool_]:
    """Rows whose ``score`` is among the ``limit`` largest of their group (ties: first row)."""
    order = np.lexsort((-score, groups))
    g = groups[order]
    first = np.r_[0, np.flatnonzero(np.diff(g)) + 1]
    start = np.repeat(first, np.diff(np.r_[first, len(g)]))
    keep = np.zeros(len(groups), bool)
    keep[order] = (np.arange(len(g)) - start) < limit
    return keep


def candidate_pairs(
    positions: F64, session_of: I64, radius: float, per_keyframe: int
) -> tuple[I64, I64]:
    """Inter-session keyframe pairs ``(i < j)`` within ``radius``; each keyframe keeps its
    ``per_keyframe`` nearest partners (a pair stays when either end keeps it)."""
    tree = cKDTree(positions)
    pairs = np.asarray(tree.query_pairs(radius, output_type="ndarray"), dtype=np.int64)
    if len(pairs) == 0:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    pairs = pairs[session_of[pairs[:, 0]] != session_of[pairs[:, 1]]]
    if len(pairs) == 0:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    dist = np.linalg.norm(positions[pairs[:, 0]] - positions[pairs[:, 1]], axis=1)
    both = np.concatenate([pairs[:, 0], pairs[:, 1]])
    keep = _ranked(both, -np.concatenate([dist, dist]), per_keyframe)
    keep = keep[: len(pairs)] | keep[len(pairs) :]
    i, j = pairs[keep, 0], pairs[keep, 1]
    order = np.lexsort((j, i))
    return np.minimum(i, j)[order], np.maximum(i, j)[order]


class _OverlapClouds:
    """Overlap clouds (coarser voxel) and their kd-trees, built on first use."""

    def __init__(self, clouds: list[F32], cfg: OptimizeConfig) -> None:
        self.cfg = cfg
        self.raw = clouds
        self._points: dict[int, F64] = {}
        self._trees: dict[int, Any] = {}

    def points(self, k: int) -> F64:
        if k not in self._points:
            pts = self.raw[k]
            if self.cfg.overlap_voxel > self.cfg.scan_voxel:
                (pts,) = voxel_downsample(pts, self.cfg.overlap_voxel)
            self._points[k] = np.asarray(pts, np.float64)
        return self._points[k]

    def tree(self, k: int) -> Any:
        import small_gicp

        if k not in self._trees:
            self._trees[k] = small_gicp.KdTree(self.points(k), num_threads=self.cfg.num_threads)
        return self._trees[k]


def pair_overlaps(
    clouds: _OverlapClouds, poses: F64, i: I64, j: I64, distance: float, num_threads: int = 1
) -> tuple[F64, F64]:
    """``(o_ij, o_ji)``: share of i's points with a point of j within ``distance`` under
    ``poses`` (T_map_sensor), and the reverse. One batched kd-tree query per keyframe."""
    src = np.concatenate([i, j])
    dst = np.concatenate([j, i])
    share = np.zeros(len(src))
    for owner in np.unique(dst):
        if len(clouds.points(int(owner))) == 0:
            continue
        rows = np.flatnonzero(dst == owner)
        into_owner = inverse(poses[owner]) @ poses[src[rows]]  # (r, 4, 4)
        parts = [
            clouds.points(int(s)) @ T[:3, :3].T + T[:3, 3]
            for s, T in zip(src[rows], into_owner, strict=True)
        ]
        sizes = np.array([len(p) for p in parts])
        if sizes.sum() == 0:
            continue
        index, _ = nearest_neighbors(
            clouds.tree(int(owner)), np.concatenate(parts), distance, num_threads
        )
        segment = np.repeat(np.arange(len(parts)), sizes)
        hits = np.bincount(segment, weights=(index >= 0).astype(np.float64), minlength=len(parts))
        share[rows] = hits / np.maximum(sizes, 1)
    return share[: len(i)], share[len(i) :]


def select_pairs(i: I64, j: I64, overlap: F64, minimum: float, n_k: int) -> NDArray[np.bool_]:
    """Pairs with ``overlap >= minimum`` that are among the ``n_k`` best of either keyframe."""
    ok = overlap >= minimum
    keep = np.zeros(len(i), bool)
    if not np.any(ok):
        return keep
    idx = np.flatnonzero(ok)
    both = np.concatenate([i[idx], j[idx]])
    ranked = _ranked(both, np.concatenate([overlap[idx], overlap[idx]]), n_k)
    keep[idx] = ranked[: len(idx)] | ranked[len(idx) :]
    return keep


def _merged_poses_table(
    sessions: list[_Session], poses: list[F64], connected: list[bool]
) -> pa.Table:
    all_T = np.concatenate(poses) if poses else np.zeros((0, 4, 4))
    t, q = to_translation_quaternion(all_T)
    return pa.table(
        {
            "session": pa.array(
                np.repeat(
                    [s.name for s in sessions], [len(s.keyframes) for s in sessions]
                ).tolist(),
                pa.string(),
            ),
            "keyframe": pa.array(np.concatenate([s.keyframes for s in sessions]), pa.int32()),
            "stamp_ns": pa.array(np.concatenate([s.stamps for s in sessions]), pa.int64()),
            "x": t[:, 0],
            "y": t[:, 1],
            "z": t[:, 2],
            "qx": q[:, 0],
            "qy": q[:, 1],
            "qz": q[:, 2],
            "qw": q[:, 3],
            "connected": pa.array(
                np.repeat(connected, [len(s.keyframes) for s in sessions]).tolist(), pa.bool_()
            ),
        }
    )


def _reference_component(
    c: _Closures, active: NDArray[np.bool_], ref: int, count: int
) -> tuple[list[int], I64]:
    """Sessions joined to ``ref`` by the ``active`` loop closures, and those closures' rows."""
    inter = active & (c.sa != c.sb)
    link = coo_matrix((np.ones(int(inter.sum())), (c.sa[inter], c.sb[inter])), shape=(count, count))
    _, label = connected_components(link, directed=False)
    component = [k for k in range(count) if label[k] == label[ref]]
    inside = active & np.isin(c.sa, component) & np.isin(c.sb, component)
    return component, np.flatnonzero(inside)


def _pose_graph(
    data: list[_Session],
    component: list[int],
    ref: int,
    c: _Closures,
    sel: I64,
    cfg: OptimizeConfig,
    kernel: bool,
) -> tuple[Any, F64, int, list[int]]:
    """The pose graph of ``component``: prior, odometry, the loop closures ``sel`` (under
    ``loop_kernel`` when ``kernel``); its initial poses, key count and the odometry and prior
    factors' indices (known inliers)."""
    offset = 0
    for k in component:
        data[k].offset = offset
        offset += len(data[k].keyframes)
    align = _initial_alignments(data, component, ref, _subset(c, sel))
    initial = np.concatenate([align[k] @ data[k].T_odom for k in component])
    graph = gtsam.NonlinearFactorGraph()
    ref_s = data[ref]
    graph.add(
        gtsam.PriorFactorPose3(
            ref_s.offset,
            gtsam.Pose3(initial[ref_s.offset]),
            gtsam.noiseModel.Isotropic.Sigma(6, cfg.prior_sigma),
        )
    )
    for k in component:
        s = data[k]
        for a, b, T, info in zip(s.edge_from, s.edge_to, s.edge_pose, s.edge_info, strict=True):
            graph.add(
                gtsam.BetweenFactorPose3(
                    s.offset + int(a), s.offset + int(b), gtsam.Pose3(T), _gaussian(info)
                )
            )
    known = list(range(int(graph.size())))
    for row in sel.tolist():
        key_a = data[int(c.sa[row])].offset + int(c.ka[row])
        key_b = data[int(c.sb[row])].offset + int(c.kb[row])
        noise = _gaussian(c.info[row])
        graph.add(
            gtsam.BetweenFactorPose3(
                key_a, key_b, gtsam.Pose3(c.T[row]), _robust(noise, cfg) if kernel else noise
            )
        )
    return graph, initial, offset, known


def _subset(c: _Closures, rows: I64) -> _Closures:
    return _Closures(
        c.sa[rows], c.ka[rows], c.sb[rows], c.kb[rows], c.T[rows], c.info[rows], 0, c.rows[rows]
    )


def _gnc_weights(graph: Any, initial: Any, known: list[int], cfg: OptimizeConfig) -> F64:
    """Weights that GNC with a truncated least squares loss gives the non-``known`` factors."""
    params = gtsam.GncLMParams(gtsam.LevenbergMarquardtParams())
    params.setLossType(gtsam.GncLossType.TLS)
    params.setKnownInliers(gtsam.KeyVector(known))
    try:
        gnc = gtsam.GncLMOptimizer(graph, initial, params)
        gnc.setInlierCostThresholdsAtProbability(cfg.gnc_probability)
        gnc.optimize()
    except RuntimeError as err:
        raise StageError(
            f"optimize: the robust optimisation failed ({' '.join(str(err).split())}); "
            "check the edges' and loop closures' information matrices, or set optimize.robust "
            "to none"
        ) from err
    return np.asarray(gnc.getWeights(), np.float64)[len(known) :]


def _per_row(rows: I64, values: NDArray[Any], count: int, fill: Any) -> NDArray[Any]:
    out = np.full(count, fill, dtype=values.dtype)
    out[rows] = values
    return out


def odometry_bend(T_odom: F64, T_map: F64) -> tuple[float, float]:
    """Largest change (m, deg) of the motion between consecutive keyframes, map vs odometry."""
    if len(T_odom) < 2:
        return 0.0, 0.0
    rel_in = inverse(T_odom[:-1]) @ T_odom[1:]
    rel_out = inverse(T_map[:-1]) @ T_map[1:]
    D = inverse(rel_in) @ rel_out
    t = np.linalg.norm(D[:, :3, 3], axis=1)
    r = np.degrees(Rotation.from_matrix(_orthonormal(D)[:, :3, :3]).magnitude())
    return float(t.max()), float(r.max())


def optimize(
    work: Path,
    sessions: Sequence[str],
    loop_closures: pa.Table | None,
    cfg: OptimizeConfig | None = None,
    progress: Progress | None = None,
) -> OptimizeResult:
    """Optimise the keyframe poses of ``sessions`` into one map; writes ``WORK/optimize/``.

    ``loop_closures`` is a table of the ``loop_closures`` schema (rows naming a session not in
    ``sessions`` are ignored). ``progress(done, total)`` is called after each phase.
    """
    cfg = cfg or OptimizeConfig()
    names = list(sessions)
    if not names:
        raise ConfigError("optimize: no sessions given")
    if len(set(names)) != len(names):
        raise ConfigError(f"optimize: sessions {names} name one session twice")
    seconds: dict[str, float] = {}
    notes: list[str] = []
    steps = len(names) + 1 + (2 * cfg.scan_rounds if cfg.scan_matching else 0)
    step = 0

    def tick() -> None:
        nonlocal step
        step += 1
        if progress is not None:
            progress(step, steps)

    t0 = time.perf_counter()
    data: list[_Session] = []
    for name in names:
        data.append(_load_session(work, name))
        tick()
    index = {n: k for k, n in enumerate(names)}
    closures = _loop_closures(loop_closures, data, index)
    n_rows = 0 if loop_closures is None else loop_closures.num_rows
    ref = _choose_reference(names, closures, cfg)

    seconds["load"] = time.perf_counter() - t0

    t0 = time.perf_counter()
    active = np.ones(len(closures.sa), bool)
    weights = np.ones(len(closures.sa))
    component, sel = _reference_component(closures, active, ref, len(names))
    if cfg.robust == "gnc" and len(sel):
        graph, initial, _, known = _pose_graph(data, component, ref, closures, sel, cfg, False)
        w = _gnc_weights(graph, _values_of(initial), known, cfg)
        weights[sel] = w
        active[sel[w < cfg.min_weight]] = False
        component, sel = _reference_component(closures, active, ref, len(names))
    seconds["robust"] = time.perf_counter() - t0
    status = np.where(active, "used", "back_end").astype(object)
    status[active & ~np.isin(np.arange(len(active)), sel)] = "unconnected"
    unconnected = [names[k] for k in range(len(names)) if k not in component]
    if unconnected:
        notes.append(
            f"not connected to the reference session {names[ref]!r} by any loop closure, left in "
            f"their own odometry frames: {', '.join(unconnected)}"
        )
    ignored = closures.ignored + int(np.sum(status == "unconnected"))

    t0 = time.perf_counter()
    base, initial, num_keys, _ = _pose_graph(data, component, ref, closures, sel, cfg, True)
    values0 = _values_of(initial)
    initial_error = float(base.error(values0))
    seconds["build"] = time.perf_counter() - t0

    t0 = time.perf_counter()
    values, iters0 = _lm(base, values0, cfg, "first optimisation (pose graph)")
    first = _poses_of(values, num_keys)
    error0 = float(base.error(values))
    seconds["optimize"] = time.perf_counter() - t0
    tick()

    current = first
    final_error = error0
    iterations = iters0
    per_round: list[int] = []
    factor_rows: list[pa.Table] = []
    seconds["overlap"] = 0.0
    seconds["scan_matching"] = 0.0
    if cfg.scan_matching and len(component) > 1:
        t0 = time.perf_counter()
        clouds: list[F32] = []
        for k in component:
            clouds.extend(_load_points(work, data[k], cfg.scan_voxel))
        session_of = np.concatenate([np.full(len(data[k].keyframes), k) for k in component])
        keyframe_ids = np.concatenate([data[k].keyframes for k in component])
        overlap_clouds = _OverlapClouds(clouds, cfg)
        gicp: dict[int, GicpCloud] = {}
        seconds["load"] += time.perf_counter() - t0
        for rnd in range(1, cfg.scan_rounds + 1):
            t0 = time.perf_counter()
            ci, cj = candidate_pairs(
                current[:, :3, 3], session_of, cfg.overlap_radius, cfg.overlap_candidates
            )
            o_ij, o_ji = pair_overlaps(
                overlap_clouds, current, ci, cj, cfg.overlap_distance, cfg.num_threads
            )
            overlap = np.minimum(o_ij, o_ji)
            keep = select_pairs(ci, cj, overlap, cfg.scan_overlap_min, cfg.n_k)
            pi, pj = ci[keep], cj[keep]
            for k in np.unique(np.concatenate([pi, pj])).tolist():
                if k not in gicp:
                    gicp[k] = GicpCloud.from_points(
                        clouds[k], None, cfg.scan_covariance_neighbors, cfg.num_threads
                    )
            seconds["overlap"] += time.perf_counter() - t0
            tick()
            if len(pi) == 0:
                per_round.append(0)
                notes.append(f"scan-matching round {rnd}: no keyframe pair overlaps enough")
                break

            t0 = time.perf_counter()
            graph = gtsam.NonlinearFactorGraph(base)
            states = [
                ScanMatchingFactor(
                    a,
                    b,
                    gicp[a],
                    gicp[b],
                    cfg.max_correspondence_distance,
                    cfg.scan_scale,
                    cfg.num_threads,
                )
                for a, b in zip(pi.tolist(), pj.tolist(), strict=True)
            ]
            for state in states:
                graph.add(state.factor())
            values, iters = _lm(graph, _values_of(current), cfg, f"scan-matching round {rnd}")
            iterations += iters
            current = _poses_of(values, num_keys)
            final_error = float(graph.error(values))
            per_round.append(len(states))
            sess_a, sess_b = session_of[pi], session_of[pj]
            factor_rows.append(
                pa.table(
                    {
                        "session_a": [names[k] for k in sess_a.tolist()],
                        "keyframe_a": pa.array(keyframe_ids[pi], pa.int32()),
                        "session_b": [names[k] for k in sess_b.tolist()],
                        "keyframe_b": pa.array(keyframe_ids[pj], pa.int32()),
                        "round": pa.array(np.full(len(pi), rnd), pa.int32()),
                        "overlap": overlap[keep],
                        "overlap_ab": o_ij[keep],
                        "overlap_ba": o_ji[keep],
                        "inliers": pa.array([st.inliers for st in states], pa.int32()),
                    },
                    schema=SCAN_FACTORS_SCHEMA,
                )
            )
            seconds["scan_matching"] += time.perf_counter() - t0
            tick()
    elif cfg.scan_matching:
        notes.append("scan matching skipped: only one session is connected")
    pose_graph_final = float(base.error(_values_of(current)))
    if progress is not None and step < steps:  # rounds skipped or stopped early
        progress(steps, steps)

    t0 = time.perf_counter()
    results: dict[str, SessionResult] = {}
    final_list: list[F64] = []
    first_list: list[F64] = []
    connected_flags: list[bool] = []
    for k, s in enumerate(data):
        inside = k in component
        sl = slice(s.offset, s.offset + len(s.keyframes))
        poses = current[sl] if inside else s.T_odom_raw.copy()
        poses0 = first[sl] if inside else s.T_odom_raw.copy()
        start = initial[sl] if inside else s.T_odom_raw.copy()
        bend_t, bend_r = odometry_bend(s.T_odom, poses) if inside else (0.0, 0.0)
        bent = bend_t > cfg.bend_t or bend_r > cfg.bend_r_deg
        if bent:
            notes.append(
                f"session {s.name}: the merge changed its motion between consecutive keyframes "
                f"by up to {bend_t:.2f} m / {bend_r:.2f} deg (optimize.bend_t {cfg.bend_t} m, "
                f"bend_r_deg {cfg.bend_r_deg} deg): its odometry was bent, check the merge"
            )
        results[s.name] = SessionResult(
            s.name, s.keyframes, s.stamps, poses, poses0, start, inside, bend_t, bend_r, bent
        )
        final_list.append(poses)
        first_list.append(poses0)
        connected_flags.append(inside)
    out = work / "optimize"
    poses_path = out / "poses.parquet"
    write_table("merged_poses", _merged_poses_table(data, final_list, connected_flags), poses_path)
    write_table(
        "merged_poses",
        _merged_poses_table(data, first_list, connected_flags),
        out / "poses_without_scan_matching.parquet",
    )
    scan_path = out / "scan_factors.parquet"
    factors = pa.concat_tables(factor_rows) if factor_rows else SCAN_FACTORS_SCHEMA.empty_table()
    with atomic_path(scan_path) as tmp:
        pq.write_table(factors, tmp, compression=PARQUET_COMPRESSION)
    seconds["write"] = time.perf_counter() - t0

    return OptimizeResult(
        reference_session=names[ref],
        sessions=results,
        unconnected=unconnected,
        num_keyframes=num_keys,
        num_loop_closures=len(sel),
        loop_closures_ignored=ignored,
        initial_error=initial_error,
        error_without_scan_matching=error0,
        final_error=final_error,
        pose_graph_error_final=pose_graph_final,
        iterations_without_scan_matching=iters0,
        iterations=iterations,
        scan_factors_per_round=per_round,
        seconds=seconds,
        notes=notes,
        loop_weights=_per_row(closures.rows, weights, n_rows, 0.0),
        loop_status=_per_row(closures.rows, status, n_rows, "unconnected").tolist(),
        poses_path=poses_path,
        scan_factors_path=scan_path,
    )


__all__ = [
    "SCAN_FACTORS_SCHEMA",
    "OptimizeConfig",
    "OptimizeResult",
    "SessionResult",
    "candidate_pairs",
    "gtsam_information",
    "optimize",
    "pair_overlaps",
    "select_pairs",
]
