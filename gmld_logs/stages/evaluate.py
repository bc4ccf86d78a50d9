"""``gmld eval``: the outputs of a merge against ground truth, with the paper's protocols (IV).

Inputs: a merge output directory ``OUT`` (``OUT/merged_poses.parquet``, ``OUT/loop_closures
.parquet`` and the work directory ``OUT/work``) and ground truth: the simulator's
``ground_truth.parquet``, the BALM ``ground_truth.csv`` (sessions ``a``/``b`` renamed by
:data:`gmld_logs.model.pairs.BALM_SESSIONS` when the merge does not name them so) or a directory
of ``<session>.tum`` files. Keyframes are matched to ground-truth poses per session by stamp,
nearest within :data:`TIME_TOLERANCE_NS` (10 ms, evo's ``t_max_diff``), as the ATE associates.

Writes ``OUT/eval/metrics.parquet`` (table ``metrics``, ``stage = "eval"``) and the plots
``OUT/eval/pr_curves.png``, ``trajectories.png`` (odometry frames before, merged map aligned to
the ground truth after, ground truth) and ``ate_along_trajectory.png``.

What is measured (unsuffixed names are the system as ``gmld merge`` runs it; a ``/variant``
suffix names another method or estimate; ``session`` is null for run-wide figures):

* Merged map (sessions with ``connected = True`` and ground truth): one rigid Umeyama alignment of
  all of them together (:func:`gmld_logs.eval.trajectory.multi_session_ate`): ``ate_rmse``,
  ``ate_mean``, ``ate_max``, ``ate_poses``; per session ``ate_joint_*`` (under the joint
  alignment) and ``ate_own_*`` (aligned alone). The same for the pose-graph estimate before the
  scan-matching factors (``WORK/optimize/poses_without_scan_matching.parquet``), suffix
  ``/without_scan_matching``. Input odometry (``T_odom_sensor`` of ``WORK/keyframes``, each
  session aligned alone): ``ate_rmse_odometry`` per session and ``ate_rmse_odometry_best`` (the
  smallest; its ``session`` names the session).
* Loop closures (``OUT/loop_closures.parquet``): ground-truth distance between both keyframes
  and the error of ``T_a_b`` against the ground truth's. Only the rows the back end used count
  (``status = "used"``; every row when the table has no ``status``): ``loop_closures``,
  ``loop_closures_evaluated`` (both keyframes with ground truth), ``loop_closures_false``
  (distance > 5 m), ``loop_closures_false_ratio``, ``loop_closures_wrong`` (TE > 1 m or RE >
  2 deg, or false), ``loop_closures_wrong_ratio`` (of the evaluated), ``loop_closures_recalled``
  (RE < 5 deg and TE < 2 m), ``lc_te_mean``/``_median``/``_max`` and ``lc_re_*`` over all
  evaluated ones, ``lc_te_mean_true``/``lc_re_mean_true`` over those within 5 m. Rows the back
  end rejected: ``loop_closures_rejected``, and ``loop_closures_wrong_rejected`` the wrong ones
  among them.
* Stitching and session pairs (:mod:`gmld_logs.eval.stitching`): keyframe pairs of different
  sessions are each keyframe with its nearest keyframe of every other session (ground-truth
  positions); they *overlap* when < 5 m apart. A session pair is *merged* when both sessions
  are connected, and merged *correctly* when its errors (of the merged ``T_map_a⁻¹ T_map_b``
  against the truth's) have a 95th percentile within 1 m and 2 deg: at its overlapping pairs,
  or, for two sessions that do not overlap in truth, at all their nearest pairs (their
  placement). Run-wide: ``stitching_pairs``, ``stitching_te_median``, ``stitching_te_p95`` (m),
  ``stitching_re_median``, ``stitching_re_p95`` (deg) over the overlapping pairs of every merged
  session pair; ``session_pairs``, ``session_pairs_overlapping`` (in truth),
  ``session_pairs_merged``, ``session_pairs_merged_wrongly`` (merged, not correctly) and
  ``sessions_linked_without_overlap`` (sessions that overlap no other in truth yet share the
  merged map with another session). Per session pair, ``session`` ``"a+b"`` (names sorted):
  ``pair_overlaps_in_truth``, ``pair_merged``, ``pair_merged_correctly`` (unit ``bool``, 1 or
  0), ``stitching_*`` when it overlaps and is merged, ``placement_*`` (the same five figures)
  when it is merged without overlap. Per session: ``session_overlaps_in_truth`` and
  ``session_linked`` (connected, and another session is too).
* Place recognition across sessions: every keyframe with ground truth is a query against the
  keyframes of the other sessions; its top-1 is the pair with the smallest inter-scan distance
  among the pairs the candidates stage *retrieved* (``WORK/candidates/*-<method>.parquet``), i.e.
  the prefiltered search the system runs (a query the prefilter gave nothing retrieves nothing
  and can only lower the recall); true positive when the ground-truth distance is < 5 m; recall
  over the queries that have any other-session keyframe within 5 m
  (:mod:`gmld_logs.eval.place_recognition`, convention ``positives``): ``pr_f1_max``, ``pr_ap``,
  ``pr_queries``, ``pr_positives``, overall and per query session; with baselines the same for
  Scan Context on all other-session keyframes (``/scan_context``). Also ``candidates_pairs``,
  ``candidates_selected``, ``candidates_selected_true`` and ``candidates_selected_precision``.
* Registration: all cross-session keyframe pairs within 5 m in ground truth
  (``reg_pairs_within``), sampled to ``max_pairs`` with a fixed seed (``reg_pairs``); ``reg_*``
  is the system's registration (the one :func:`gmld_logs.stages.verify.registration_backend`
  gives for the merge's :class:`~gmld_logs.stages.verify.VerifyConfig`: by default max-clique
  filtered SVD on the s = 256 best correspondences, then GICP, and the Scan Context yaw start
  when that fails), ``/svd`` plain SVD on the s best correspondences
  (:func:`gmld_logs.model.registration.register_from_descriptors`, the paper's descriptor-only
  figure), ``/svd_clique`` the clique-filtered SVD alone, ``/fpfh_ransac`` and
  ``/kiss_matcher`` the baselines (with baselines; FPFH + RANSAC and KISS-Matcher on the
  keyframe clouds as logged, no GICP after them): ``reg_recall`` (RE < 5 deg and TE < 2 m, over
  all pairs), ``reg_te_mean``, ``reg_re_mean``, ``reg_te_median``, ``reg_re_median`` (over the
  recalled pairs), ``reg_seconds`` (mean per pair); ``reg_accepted``: share of pairs passing
  verify's own checks.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq
from numpy.typing import NDArray

from gmld_logs.errors import ConfigError, GmldError, SchemaError, StageError
from gmld_logs.eval.place_recognition import POSITIVE_RADIUS_M, PrResult, evaluate_cross_session
from gmld_logs.eval.registration import (
    RE_THRESHOLD_DEG,
    TE_THRESHOLD_M,
    evaluate_registration,
    pairs_within,
    registration_errors,
    relative_ground_truth,
)
from gmld_logs.eval.stitching import (
    POSE_RE_TOLERANCE_DEG,
    POSE_TE_TOLERANCE_M,
    PoseErrors,
    StitchingResult,
    evaluate_stitching,
)
from gmld_logs.eval.trajectory import (
    DegenerateAlignmentError,
    MultiSessionAte,
    associate,
    ate,
    multi_session_ate,
)
from gmld_logs.geometry import se3
from gmld_logs.stages.describe import KeyframeDescription, descriptors_path, read_descriptions
from gmld_logs.stages.metrics import Metrics
from gmld_logs.tables import matrices_from_column, points_of, read_table

F64 = NDArray[np.float64]
F32 = NDArray[np.float32]
I64 = NDArray[np.int64]
#: ``progress(label, done, total)``.
Progress = Callable[[str, int, int], None]
TruthFormat = Literal["auto", "sim", "balm", "tum"]
SessionPoses = dict[str, tuple[I64, F64]]

STAGE = "eval"
#: Keyframe-to-truth association: nearest stamp within 10 ms (evo's ``t_max_diff``).
TIME_TOLERANCE_NS = 10_000_000
#: A loop closure whose keyframes are farther apart than this in ground truth is false.
FALSE_LOOP_CLOSURE_M = 5.0
#: Registration pairs are loaded and processed this many at a time (bounded memory).
PAIR_CHUNK = 32
SEED = 0

#: Figures the command prints (run-wide rows whose name before ``/`` is one of these).
SUMMARY_METRICS = (
    "ate_rmse",
    "ate_rmse_odometry_best",
    "pr_f1_max",
    "pr_ap",
    "reg_recall",
    "reg_te_mean",
    "reg_re_mean",
    "loop_closures",
    "loop_closures_false",
    "loop_closures_wrong",
    "loop_closures_wrong_rejected",
    "lc_te_mean",
    "stitching_te_median",
    "stitching_te_p95",
    "stitching_re_median",
    "stitching_re_p95",
    "session_pairs_overlapping",
    "session_pairs_merged",
    "session_pairs_merged_wrongly",
    "sessions_linked_without_overlap",
)


@dataclass
class EvalSummary:
    """What :func:`evaluate` measured and wrote."""

    metrics: Metrics
    notes: list[str] = field(default_factory=list)
    files: list[Path] = field(default_factory=list)
    seconds: float = 0.0

    def value(self, metric: str, session: str | None = None) -> float:
        """The value of one figure (``KeyError`` when it was not measured)."""
        for _, name, sess, value, _ in self.metrics.rows:
            if name == metric and sess == session:
                return value
        raise KeyError(f"{metric} (session {session}) was not measured")

    def summary_rows(self) -> list[tuple[str, float, str]]:
        """``(metric, value, unit)`` of the run-wide figures worth printing."""
        return [
            (name, value, unit)
            for _, name, sess, value, unit in self.metrics.rows
            if sess is None and name.split("/")[0] in SUMMARY_METRICS
        ]

    def pair_rows(self) -> list[tuple[str, bool, bool, bool, float, float]]:
        """``(pair, overlaps in truth, merged, merged correctly, TE p95, RE p95)`` of every
        session pair that overlaps in truth or was merged; the p95s are the stitching error's,
        or the placement error's for a pair without overlap (NaN when not merged)."""
        of: dict[tuple[str, str], float] = {
            (name, sess): value for _, name, sess, value, _ in self.metrics.rows if sess
        }
        rows = []
        for (name, pair), overlaps in of.items():
            if name != "pair_overlaps_in_truth":
                continue
            merged = of[("pair_merged", pair)]
            if not (overlaps or merged):
                continue
            kind = "stitching" if overlaps else "placement"
            rows.append(
                (
                    pair,
                    bool(overlaps),
                    bool(merged),
                    bool(of[("pair_merged_correctly", pair)]),
                    of.get((f"{kind}_te_p95", pair), np.nan),
                    of.get((f"{kind}_re_p95", pair), np.nan),
                )
            )
        return rows


# --------------------------------------------------------------------------- ground truth
def _truth_error(path: Path, err: Exception) -> ConfigError:
    return ConfigError(
        f"{err}; pass --truth a simulator ground_truth.parquet, a BALM ground_truth.csv or a "
        f"directory of <session>.tum files (given: {path})"
    )


def _poses_of_frame(frame: Any) -> SessionPoses:
    """``session -> (stamps, T)`` of a ``load_ground_truth`` frame, sorted by stamp."""
    sessions = np.asarray(frame["session"].to_numpy()).astype(str)
    stamps = np.asarray(frame["stamp_ns"].to_numpy(), np.int64)
    T = matrices_from_column(frame["T_world_sensor"].to_arrow())
    out: SessionPoses = {}
    for s in np.unique(sessions):
        idx = np.flatnonzero(sessions == s)
        idx = idx[np.argsort(stamps[idx], kind="stable")]
        out[str(s)] = (stamps[idx], T[idx])
    return out


def load_truth(
    path: Path, truth_format: TruthFormat = "auto", sessions: Sequence[str] = ()
) -> SessionPoses:
    """Ground-truth sensor poses in one world frame, ``session -> (stamps_ns, T_world_sensor)``.

    ``auto``: a directory is ``tum``, a ``.csv`` is ``balm``, anything else ``sim``. For ``balm``
    the csv's ``a``/``b`` become ``session_a``/``session_b`` unless ``sessions`` (the merge's)
    already use the csv's names. ``ConfigError`` naming the path when it is missing or unreadable.
    """
    from gmld_logs.model.pairs import BALM_SESSIONS, load_ground_truth

    path = Path(path)
    if not path.exists():
        raise ConfigError(
            f"{path}: no such ground truth; pass --truth the simulator's "
            "ground_truth/ground_truth.parquet, a BALM ground_truth.csv or a TUM directory"
        )
    fmt = truth_format
    if fmt == "auto":
        fmt = "tum" if path.is_dir() else "balm" if path.suffix.lower() == ".csv" else "sim"
    if fmt == "tum":
        return _load_tum_dir(path)
    if path.is_dir():
        raise ConfigError(f"{path}: a directory; pass --truth-format tum or the truth file")
    try:
        truth = _poses_of_frame(load_ground_truth(path))
    except GmldError as err:
        raise _truth_error(path, err) from err
    if fmt == "balm" and not set(truth) & set(sessions):
        truth = {BALM_SESSIONS.get(s, s): v for s, v in truth.items()}
    return truth


def _load_tum_dir(path: Path) -> SessionPoses:
    from gmld_logs.sim.trajectory import load_tum

    if not path.is_dir():
        raise ConfigError(f"{path}: --truth-format tum needs a directory of <session>.tum files")
    files = sorted(path.glob("*.tum"))
    if not files:
        raise ConfigError(f"{path}: no <session>.tum files; pass the directory that holds them")
    out: SessionPoses = {}
    for f in files:
        try:
            traj = load_tum(f)
        except (GmldError, ValueError) as err:
            raise _truth_error(f, err) from err
        out[f.stem] = (traj.stamps_ns, traj.T_world_base)
    return out


# --------------------------------------------------------------------------- keyframes
@dataclass(frozen=True)
class KeyframeTruth:
    """Keyframes with a ground-truth pose, sorted by ``(session, keyframe)``."""

    sessions: NDArray[np.str_]
    keyframes: I64
    stamps_ns: I64
    T_world_sensor: F64

    def __len__(self) -> int:
        return len(self.keyframes)

    @property
    def positions(self) -> F64:
        """``(N, 3)`` ground-truth sensor positions."""
        return np.ascontiguousarray(self.T_world_sensor[:, :3, 3])

    def index(self, sessions: NDArray[Any], keyframes: NDArray[np.integer]) -> I64:
        """Row of every ``(session, keyframe)``; -1 for a keyframe without ground truth."""
        s = np.asarray(sessions).astype(str)
        k = np.asarray(keyframes, np.int64)
        out = np.full(len(k), -1, np.int64)
        for name in np.unique(s):
            rows = np.flatnonzero(self.sessions == name)
            if len(rows) == 0:
                continue
            kf = self.keyframes[rows]
            q = np.flatnonzero(s == name)
            pos = np.clip(np.searchsorted(kf, k[q]), 0, len(kf) - 1)
            hit = kf[pos] == k[q]
            out[q[hit]] = rows[pos[hit]]
        return out

    def of_session(self, session: str) -> I64:
        """Rows of ``session``."""
        return np.flatnonzero(self.sessions == session)


@dataclass(frozen=True)
class MergedPoses:
    """``merged_poses`` as arrays, sorted by ``(session, keyframe)``."""

    sessions: NDArray[np.str_]
    keyframes: I64
    stamps_ns: I64
    T_map_sensor: F64
    connected: NDArray[np.bool_]

    def names(self) -> list[str]:
        """Session names."""
        return sorted(set(self.sessions.tolist()))

    def session_poses(self, only_connected: bool = True) -> SessionPoses:
        """``session -> (stamps_ns, T_map_sensor)`` (connected sessions only by default)."""
        out: SessionPoses = {}
        for s in self.names():
            rows = np.flatnonzero(self.sessions == s)
            if only_connected and not self.connected[rows].all():
                continue
            out[s] = (self.stamps_ns[rows], self.T_map_sensor[rows])
        return out


def read_merged_poses(path: Path) -> MergedPoses:
    """Read a ``merged_poses`` table (``StageError`` naming the file when absent)."""
    if not path.is_file():
        raise StageError(
            f"{path}: no merged poses; run `gmld merge ... -o {path.parent}` first, or pass the "
            "merge's output directory"
        )
    table = read_table("merged_poses", path)
    sessions = np.asarray(table["session"].to_numpy(zero_copy_only=False)).astype(str)
    keyframes = np.asarray(table["keyframe"].to_numpy(), np.int64)
    order = np.lexsort((keyframes, sessions))

    def col(name: str) -> F64:
        return np.asarray(table[name].to_numpy(), np.float64)[order]

    t = np.column_stack([col(c) for c in ("x", "y", "z")])
    q = np.column_stack([col(c) for c in ("qx", "qy", "qz", "qw")])
    return MergedPoses(
        sessions=sessions[order],
        keyframes=keyframes[order],
        stamps_ns=np.asarray(table["stamp_ns"].to_numpy(), np.int64)[order],
        T_map_sensor=se3.from_translation_quaternion(t, q),
        connected=np.asarray(table["connected"].to_numpy(zero_copy_only=False), bool)[order],
    )


def keyframe_truth(
    merged: MergedPoses, truth: SessionPoses, max_diff_ns: int = TIME_TOLERANCE_NS
) -> KeyframeTruth:
    """Ground truth of every keyframe of ``merged``: per session the nearest truth stamp."""
    rows: list[I64] = []
    poses: list[F64] = []
    for s in merged.names():
        if s not in truth:
            continue
        kf_rows = np.flatnonzero(merged.sessions == s)
        gt_stamps, gt_T = truth[s]
        ig, ie = associate(gt_stamps, merged.stamps_ns[kf_rows], max_diff_ns=max_diff_ns)
        rows.append(kf_rows[ie])
        poses.append(gt_T[ig])
    idx = np.concatenate(rows) if rows else np.zeros(0, np.int64)
    T = np.concatenate(poses) if poses else np.zeros((0, 4, 4))
    order = np.argsort(idx, kind="stable")  # merged is sorted by (session, keyframe)
    idx = idx[order]
    return KeyframeTruth(
        merged.sessions[idx], merged.keyframes[idx], merged.stamps_ns[idx], T[order]
    )


def _read_columns(path: Path, columns: list[str]) -> pa.Table:
    try:
        return pq.read_table(path, columns=columns)
    except (OSError, pa.ArrowInvalid, KeyError) as err:
        raise SchemaError(f"{path}: cannot read Parquet ({err}); re-run `gmld merge`") from err


def read_odometry(work: Path, session: str) -> tuple[I64, I64, F64]:
    """``(keyframes, stamps_ns, T_odom_sensor)`` of ``WORK/keyframes/<session>.parquet``."""
    path = work / "keyframes" / f"{session}.parquet"
    table = _read_columns(path, ["keyframe", "stamp_ns", "T_odom_sensor"])
    kf = np.asarray(table["keyframe"].to_numpy(), np.int64)
    order = np.argsort(kf, kind="stable")
    T = matrices_from_column(table["T_odom_sensor"])
    return kf[order], np.asarray(table["stamp_ns"].to_numpy(), np.int64)[order], T[order]


def read_clouds(work: Path, session: str, keyframes: Sequence[int] | None = None) -> dict[int, F32]:
    """Sensor-frame points of some (``None``: all) keyframes of a session."""
    path = work / "keyframes" / f"{session}.parquet"
    if keyframes is None:
        table = _read_columns(path, ["keyframe", "points"])
    elif not len(keyframes):
        return {}
    else:
        try:
            table = pq.read_table(
                path,
                columns=["keyframe", "points"],
                filters=[("keyframe", "in", [int(k) for k in keyframes])],
            )
        except (OSError, pa.ArrowInvalid, KeyError) as err:
            raise SchemaError(f"{path}: cannot read Parquet ({err}); re-run `gmld merge`") from err
    out: dict[int, F32] = {}
    for k, pts in zip(table["keyframe"].to_pylist(), table["points"], strict=True):
        out[int(k)] = points_of(pts)
    return out


def iter_clouds(work: Path, session: str) -> Iterator[tuple[int, F32]]:
    """``(keyframe, points)`` of every keyframe of a session, streamed in small batches."""
    path = work / "keyframes" / f"{session}.parquet"
    try:
        reader = pq.ParquetFile(path)
        for batch in reader.iter_batches(columns=["keyframe", "points"], batch_size=16):
            for k, pts in zip(batch["keyframe"].to_pylist(), batch["points"], strict=True):
                yield int(k), points_of(pts)
    except (OSError, pa.ArrowInvalid) as err:
        raise SchemaError(f"{path}: cannot read keyframes ({err}); re-run `gmld ingest`") from err


def read_descriptions_of(
    work: Path, session: str, method: str, keyframes: Sequence[int]
) -> dict[int, KeyframeDescription]:
    """Descriptions of some keyframes (only their rows are read)."""
    return dict(read_descriptions(descriptors_path(work, session, method), keyframes))


def _add_rows(metrics: Metrics, rows: Sequence[Mapping[str, Any]], suffix: str = "") -> None:
    for r in rows:
        metrics.add(
            STAGE, f"{r['metric']}{suffix}", float(r["value"]), str(r["unit"]), r["session"]
        )


# --------------------------------------------------------------------------- trajectories
def evaluate_trajectories(
    metrics: Metrics,
    merged: MergedPoses,
    truth: SessionPoses,
    work: Path,
    notes: list[str],
) -> tuple[MultiSessionAte | None, dict[str, tuple[I64, F64]]]:
    """Merged-map ATE (joint and per session), before scan matching, and odometry ATE (the
    merged ATE is None, with a note, when the connected keyframes cannot fix an alignment)."""
    est = {s: v for s, v in merged.session_poses(only_connected=True).items() if s in truth}
    unconnected = sorted(set(merged.names()) - set(merged.session_poses(True)))
    if unconnected:
        notes.append(f"not connected, left out of the merged ATE: {', '.join(unconnected)}")
    if not est:
        raise StageError(
            f"no connected session of the merge ({', '.join(merged.names())}) has ground truth; "
            "pass the ground truth of the merged sessions"
        )
    metrics.add(STAGE, "sessions", len(merged.names()), "count")
    metrics.add(STAGE, "sessions_evaluated", len(est), "count")
    result: MultiSessionAte | None
    try:
        result = multi_session_ate(truth, est, max_diff_ns=TIME_TOLERANCE_NS)
    except DegenerateAlignmentError as err:  # e.g. one straight session left in the map
        notes.append(f"merged ATE not defined: {err}")
        result = None
    if result is not None:
        _add_rows(metrics, result.metrics(STAGE))
    before = work / "optimize" / "poses_without_scan_matching.parquet"
    if result is None:
        pass
    elif before.is_file():
        first = read_merged_poses(before).session_poses(only_connected=True)
        first = {s: v for s, v in first.items() if s in est}
        if first:
            res0 = multi_session_ate(truth, first, max_diff_ns=TIME_TOLERANCE_NS)
            _add_rows(metrics, res0.metrics(STAGE), "/without_scan_matching")
    else:
        notes.append(f"{before}: absent, no ATE without scan matching")
    odometry: dict[str, tuple[I64, F64]] = {}
    best: tuple[float, str] | None = None
    for s in merged.names():
        if s not in truth or not (work / "keyframes" / f"{s}.parquet").is_file():
            continue
        kf, stamps, T = read_odometry(work, s)
        odometry[s] = (kf, T)
        try:
            res = ate(*truth[s], stamps, T, max_diff_ns=TIME_TOLERANCE_NS, session=s)
        except (DegenerateAlignmentError, StageError) as err:
            notes.append(f"odometry ATE of {s} skipped: {err}")
            continue
        metrics.add(STAGE, "ate_rmse_odometry", res.rmse_m, "m", s)
        if best is None or res.rmse_m < best[0]:
            best = (res.rmse_m, s)
    if best is not None:
        metrics.add(STAGE, "ate_rmse_odometry_best", best[0], "m", best[1])
    elif merged.names():
        notes.append(f"{work / 'keyframes'}: no keyframes tables, no odometry ATE")
    return result, odometry


# --------------------------------------------------------------------------- loop closures
@dataclass(frozen=True)
class LoopClosures:
    """Rows of ``loop_closures``; ``used``: the back end kept the row (all when no ``status``)."""

    sessions_a: NDArray[np.str_]
    keyframes_a: I64
    sessions_b: NDArray[np.str_]
    keyframes_b: I64
    T_a_b: F64
    used: NDArray[np.bool_]

    def __len__(self) -> int:
        return len(self.keyframes_a)

    def keyframe_pairs(self, rows: NDArray[np.bool_]) -> list[tuple[str, int, str, int]]:
        """``(session_a, keyframe_a, session_b, keyframe_b)`` of the chosen rows."""
        return list(
            zip(
                self.sessions_a[rows].tolist(),
                self.keyframes_a[rows].tolist(),
                self.sessions_b[rows].tolist(),
                self.keyframes_b[rows].tolist(),
                strict=True,
            )
        )


def read_loop_closures(path: Path) -> LoopClosures:
    """The columns eval needs; a ``status`` column (``'used'`` or a rejection reason) if any.

    Read by column, so a table with or without the back end's ``weight`` / ``status`` reads.
    """
    try:
        names = set(pq.read_schema(path).names)
    except (OSError, pa.ArrowInvalid) as err:
        raise SchemaError(f"{path}: cannot read Parquet ({err}); re-run `gmld merge`") from err
    columns = ["session_a", "keyframe_a", "session_b", "keyframe_b", "T_a_b"]
    missing = [c for c in columns if c not in names]
    if missing:
        raise SchemaError(f"{path}: no column {', '.join(missing)}; re-run `gmld merge`")
    has_status = "status" in names
    table = _read_columns(path, columns + (["status"] if has_status else []))

    def labels(name: str) -> NDArray[np.str_]:
        return np.asarray(table[name].to_numpy(zero_copy_only=False)).astype(str)

    used = (
        np.asarray(pc.fill_null(pc.equal(table["status"], "used"), False).to_numpy(), bool)
        if has_status
        else np.ones(table.num_rows, bool)
    )
    return LoopClosures(
        labels("session_a"),
        np.asarray(table["keyframe_a"].to_numpy(), np.int64),
        labels("session_b"),
        np.asarray(table["keyframe_b"].to_numpy(), np.int64),
        matrices_from_column(table["T_a_b"]),
        used,
    )


def wrong_loop_closures(re_deg: F64, te_m: F64, gt_distance_m: F64) -> NDArray[np.bool_]:
    """Off the truth by more than 1 m or 2 deg, or keyframes farther apart than 5 m."""
    return np.asarray(
        (te_m > POSE_TE_TOLERANCE_M)
        | (re_deg > POSE_RE_TOLERANCE_DEG)
        | (gt_distance_m > FALSE_LOOP_CLOSURE_M),
        bool,
    )


def evaluate_loop_closures(
    metrics: Metrics, path: Path, truth: KeyframeTruth, notes: list[str]
) -> list[tuple[str, int, str, int]]:
    """Ground-truth distance and error of every used loop closure; returns their keyframes.

    ``loop_closures_wrong_rejected`` counts the wrong ones among the rows the back end rejected.
    """
    if not path.is_file():
        notes.append(f"{path}: absent, loop closures not evaluated")
        return []
    lcs = read_loop_closures(path)
    ia, ib = (
        truth.index(lcs.sessions_a, lcs.keyframes_a),
        truth.index(lcs.sessions_b, lcs.keyframes_b),
    )
    with_truth = (ia >= 0) & (ib >= 0)
    Ta, Tb = truth.T_world_sensor[ia[with_truth]], truth.T_world_sensor[ib[with_truth]]
    re_all, te_all = registration_errors(lcs.T_a_b[with_truth], relative_ground_truth(Ta, Tb))
    gt_all = np.linalg.norm(Ta[:, :3, 3] - Tb[:, :3, 3], axis=1)
    wrong_all = wrong_loop_closures(re_all, te_all, gt_all)
    used_all = lcs.used[with_truth]
    ok = with_truth[lcs.used]
    n_used = int(lcs.used.sum())
    metrics.add(STAGE, "loop_closures", n_used, "count")
    metrics.add(STAGE, "loop_closures_evaluated", int(ok.sum()), "count")
    re, te, gt_dist = re_all[used_all], te_all[used_all], gt_all[used_all]
    false = gt_dist > FALSE_LOOP_CLOSURE_M
    n = int(ok.sum())
    metrics.add(STAGE, "loop_closures_false", int(false.sum()), "count")
    metrics.add(STAGE, "loop_closures_false_ratio", false.sum() / n if n else np.nan, "ratio")
    n_wrong = int(wrong_all[used_all].sum())
    metrics.add(STAGE, "loop_closures_wrong", n_wrong, "count")
    metrics.add(STAGE, "loop_closures_wrong_ratio", n_wrong / n if n else np.nan, "ratio")
    metrics.add(STAGE, "loop_closures_rejected", int((~lcs.used).sum()), "count")
    metrics.add(STAGE, "loop_closures_wrong_rejected", int((wrong_all & ~used_all).sum()), "count")
    if n:
        recalled = (re < RE_THRESHOLD_DEG) & (te < TE_THRESHOLD_M)
        metrics.add(STAGE, "loop_closures_recalled", int(recalled.sum()), "count")
        metrics.add(STAGE, "lc_gt_distance_max", float(gt_dist.max()), "m")
        for name, v, unit in (("te", te, "m"), ("re", re, "deg")):
            metrics.add(STAGE, f"lc_{name}_mean", float(np.mean(v)), unit)
            metrics.add(STAGE, f"lc_{name}_median", float(np.median(v)), unit)
            metrics.add(STAGE, f"lc_{name}_max", float(np.max(v)), unit)
            true_v = v[~false]
            metrics.add(
                STAGE,
                f"lc_{name}_mean_true",
                float(np.mean(true_v)) if len(true_v) else np.nan,
                unit,
            )
    if n < n_used:
        notes.append(f"{n_used - n} loop closures have a keyframe without ground truth")
    return lcs.keyframe_pairs(lcs.used)


# --------------------------------------------------------------------------- session pairs
def merged_poses_of(merged: MergedPoses, truth: KeyframeTruth) -> F64:
    """``T_map_sensor`` of every keyframe of ``truth`` (all come from ``merged``)."""
    truth_row = truth.index(merged.sessions, merged.keyframes)
    out = np.full((len(truth), 4, 4), np.nan)
    out[truth_row[truth_row >= 0]] = merged.T_map_sensor[truth_row >= 0]
    return out


def connected_sessions(merged: MergedPoses) -> dict[str, bool]:
    """Per session of the merge: connected (in the merged map)."""
    return {s: bool(merged.connected[merged.sessions == s].all()) for s in merged.names()}


def _add_pose_errors(
    metrics: Metrics, prefix: str, errors: PoseErrors, session: str | None
) -> None:
    metrics.add(STAGE, f"{prefix}_pairs", errors.pairs, "count", session)
    metrics.add(STAGE, f"{prefix}_te_median", errors.te_median_m, "m", session)
    metrics.add(STAGE, f"{prefix}_te_p95", errors.te_p95_m, "m", session)
    metrics.add(STAGE, f"{prefix}_re_median", errors.re_median_deg, "deg", session)
    metrics.add(STAGE, f"{prefix}_re_p95", errors.re_p95_deg, "deg", session)


def evaluate_session_pairs(
    metrics: Metrics, merged: MergedPoses, truth: KeyframeTruth, notes: list[str]
) -> StitchingResult:
    """Stitching error and, per session pair, overlap in truth against merged (correctly)."""
    result = evaluate_stitching(
        truth.sessions,
        truth.T_world_sensor,
        merged_poses_of(merged, truth),
        connected_sessions(merged),
    )
    _add_pose_errors(metrics, "stitching", result.stitching, None)
    pairs = result.pairs
    metrics.add(STAGE, "session_pairs", len(pairs), "count")
    metrics.add(
        STAGE, "session_pairs_overlapping", sum(p.overlaps_in_truth for p in pairs), "count"
    )
    metrics.add(STAGE, "session_pairs_merged", sum(p.merged for p in pairs), "count")
    wrongly = [p.label for p in pairs if p.merged and not p.merged_correctly]
    metrics.add(STAGE, "session_pairs_merged_wrongly", len(wrongly), "count")
    lonely = result.linked_without_overlap
    metrics.add(STAGE, "sessions_linked_without_overlap", len(lonely), "count")
    for p in pairs:
        metrics.add(STAGE, "pair_overlaps_in_truth", p.overlaps_in_truth, "bool", p.label)
        metrics.add(STAGE, "pair_merged", p.merged, "bool", p.label)
        metrics.add(STAGE, "pair_merged_correctly", p.merged_correctly, "bool", p.label)
        if p.stitching is not None:
            _add_pose_errors(metrics, "stitching", p.stitching, p.label)
        if p.placement is not None:
            _add_pose_errors(metrics, "placement", p.placement, p.label)
    for s, overlaps in result.overlapping.items():
        metrics.add(STAGE, "session_overlaps_in_truth", overlaps, "bool", s)
        metrics.add(STAGE, "session_linked", result.linked[s], "bool", s)
    if wrongly:
        notes.append(f"session pairs merged wrongly: {', '.join(wrongly)}")
    if lonely:
        notes.append(f"linked to the map without any overlap in truth: {', '.join(lonely)}")
    return result


# --------------------------------------------------------------------------- place recognition
def read_candidates(work: Path, method: str) -> pa.Table | None:
    """Cross-session rows of every ``WORK/candidates/*-<method>.parquet`` (None: no file)."""
    files = sorted((work / "candidates").glob(f"*-{method}.parquet"))
    if not files:
        return None
    cols = ["session_a", "keyframe_a", "session_b", "keyframe_b", "inter_scan_distance", "selected"]
    tables = [read_table("candidates", f).select(cols) for f in files]
    table = pa.concat_tables(tables)
    return table.filter(pc.not_equal(table["session_a"], table["session_b"]))


def prefiltered_top1(
    truth: KeyframeTruth, candidates: pa.Table
) -> tuple[I64, F64, I64, I64, NDArray[np.bool_]]:
    """Top-1 per keyframe of ``truth`` among its retrieved cross-session pairs.

    Returns ``(top1_index (N,), top1_distance (N,), pair_a, pair_b, selected)``: -1 / inf for a
    keyframe without a retrieved pair; ``pair_*`` are the rows of the pairs with ground truth.
    """
    sa = np.asarray(candidates["session_a"].to_numpy(zero_copy_only=False)).astype(str)
    sb = np.asarray(candidates["session_b"].to_numpy(zero_copy_only=False)).astype(str)
    ia = truth.index(sa, np.asarray(candidates["keyframe_a"].to_numpy(), np.int64))
    ib = truth.index(sb, np.asarray(candidates["keyframe_b"].to_numpy(), np.int64))
    dist = np.asarray(candidates["inter_scan_distance"].to_numpy(), np.float64)
    selected = np.asarray(candidates["selected"].to_numpy(zero_copy_only=False), bool)
    ok = (ia >= 0) & (ib >= 0) & np.isfinite(dist)
    ia, ib, dist, selected = ia[ok], ib[ok], dist[ok], selected[ok]
    query = np.concatenate([ia, ib])
    match = np.concatenate([ib, ia])
    d = np.concatenate([dist, dist])
    order = np.lexsort((match, d, query))  # per query: smallest distance first
    first = np.ones(len(order), bool)
    first[1:] = query[order][1:] != query[order][:-1]
    best = order[first]
    top_i = np.full(len(truth), -1, np.int64)
    top_d = np.full(len(truth), np.inf)
    top_i[query[best]] = match[best]
    top_d[query[best]] = d[best]
    return top_i, top_d, ia, ib, selected


def scan_context_top1(
    work: Path, truth: KeyframeTruth, progress: Progress | None = None
) -> tuple[I64, F64]:
    """Scan Context top-1 of every keyframe of ``truth`` among the other sessions' keyframes."""
    from gmld_logs.baselines.scan_context import ScanContext

    sc = ScanContext()
    descs = np.zeros((len(truth), sc.rings, sc.sectors))
    keys = np.zeros((len(truth), sc.rings))
    seen = np.zeros(len(truth), bool)
    done = 0
    names = sorted(set(truth.sessions.tolist()))
    for s in names:
        rows = truth.of_session(s)
        row_of = dict(zip(truth.keyframes[rows].tolist(), rows.tolist(), strict=True))
        for k, pts in iter_clouds(work, s):
            r = row_of.get(k)
            if r is None:
                continue
            descs[r], keys[r] = sc.describe(pts)
            seen[r] = True
            done += 1
            if progress is not None:
                progress("scan context", done, len(truth))
    top_i = np.full(len(truth), -1, np.int64)
    top_d = np.full(len(truth), np.inf)
    for s in names:
        q = np.flatnonzero((truth.sessions == s) & seen)
        db = np.flatnonzero((truth.sessions != s) & seen)
        if len(q) == 0 or len(db) == 0:
            continue
        idx, dist, _ = sc.query(descs[q], keys[q], descs[db], keys[db])
        valid = idx >= 0
        top_i[q[valid]] = db[idx[valid]]
        top_d[q[valid]] = dist[valid]
    return top_i, top_d


def evaluate_place_recognition(
    metrics: Metrics,
    work: Path,
    truth: KeyframeTruth,
    method: str,
    baselines: bool,
    notes: list[str],
    progress: Progress | None = None,
) -> dict[str, PrResult]:
    """Cross-session PR of the prefiltered search (and Scan Context); the overall curves."""
    curves: dict[str, PrResult] = {}
    labels = truth.sessions
    pos = truth.positions
    candidates = read_candidates(work, method)
    if candidates is None:
        notes.append(
            f"{work / 'candidates'}: no *-{method}.parquet, place recognition of {method} skipped"
        )
    else:
        top_i, top_d, ia, ib, selected = prefiltered_top1(truth, candidates)
        pr = evaluate_cross_session(top_i, top_d, pos, labels)
        _add_rows(metrics, pr.metrics(STAGE, "pr"))
        curves[f"{method} (prefiltered)"] = pr.overall
        near = np.linalg.norm(pos[ia] - pos[ib], axis=1) < POSITIVE_RADIUS_M
        n_sel = int(selected.sum())
        n_true = int((near & selected).sum())
        metrics.add(STAGE, "candidates_pairs", len(ia), "count")
        metrics.add(STAGE, "candidates_selected", n_sel, "count")
        metrics.add(STAGE, "candidates_selected_true", n_true, "count")
        metrics.add(
            STAGE, "candidates_selected_precision", n_true / n_sel if n_sel else np.nan, "ratio"
        )
    if baselines:
        if not (work / "keyframes").is_dir():
            notes.append(f"{work / 'keyframes'}: absent, Scan Context skipped")
        else:
            sc_i, sc_d = scan_context_top1(work, truth, progress)
            sc = evaluate_cross_session(sc_i, sc_d, pos, labels)
            _add_rows(metrics, sc.metrics(STAGE, "pr"), "/scan_context")
            curves["scan_context"] = sc.overall
    return curves


# --------------------------------------------------------------------------- registration
def sample_pairs(
    truth: KeyframeTruth, usable: NDArray[np.bool_], max_pairs: int, seed: int
) -> tuple[I64, int]:
    """``(pairs (M, 2) as rows (a, b) with session_a < session_b, pairs within 5 m)``."""
    rows = np.flatnonzero(usable)
    local = pairs_within(truth.positions[rows], sessions=truth.sessions[rows])
    pairs = rows[local] if len(local) else np.zeros((0, 2), np.int64)
    total = len(pairs)
    if total > max_pairs:
        pick = np.random.default_rng(seed).choice(total, max_pairs, replace=False)
        pairs = pairs[np.sort(pick)]
    swap = truth.sessions[pairs[:, 0]] > truth.sessions[pairs[:, 1]]
    pairs = np.where(swap[:, None], pairs[:, ::-1], pairs)
    return np.ascontiguousarray(pairs, np.int64), total


def _has_descriptors(work: Path, truth: KeyframeTruth, method: str) -> NDArray[np.bool_]:
    usable = np.zeros(len(truth), bool)
    for s in sorted(set(truth.sessions.tolist())):
        path = descriptors_path(work, s, method)
        if not path.is_file():
            continue
        kf = np.asarray(_read_columns(path, ["keyframe"])["keyframe"].to_numpy(), np.int64)
        idx = truth.index(np.full(len(kf), s), kf)
        usable[idx[idx >= 0]] = True
    return usable


def _register_chunk(
    work: Path,
    truth: KeyframeTruth,
    pairs: I64,
    method: str,
    baselines: bool,
    estimates: dict[str, list[F64]],
    seconds: dict[str, float],
    accepted: list[bool],
) -> None:
    import torch

    from gmld_logs.baselines.fpfh_ransac import fpfh_ransac
    from gmld_logs.baselines.kiss_matcher import kiss_matcher
    from gmld_logs.model.registration import register_from_descriptors
    from gmld_logs.stages.scan_contexts import read_scan_contexts
    from gmld_logs.stages.verify import prepare_cloud, registration_backend

    cfg = merge_verify_config(work.parent)
    register = registration_backend(cfg)
    need: dict[str, set[int]] = {}
    for r in pairs.reshape(-1).tolist():
        need.setdefault(str(truth.sessions[r]), set()).add(int(truth.keyframes[r]))
    desc = {s: read_descriptions_of(work, s, method, sorted(k)) for s, k in need.items()}
    clouds = {s: read_clouds(work, s, sorted(k)) for s, k in need.items()}
    places: dict[str, dict[int, Any]] = {}
    if "scan_context" in cfg.initial_guesses:
        for s, k in need.items():
            ids = sorted(k)
            places[s] = dict(zip(ids, read_scan_contexts(work, s, np.asarray(ids)), strict=True))
    gicp_clouds: dict[tuple[str, int], Any] = {}

    def gicp_cloud(s: str, k: int) -> Any:
        if (s, k) not in gicp_clouds:
            gicp_clouds[s, k] = prepare_cloud(clouds[s][k], cfg)
        return gicp_clouds[s, k]

    nan = np.full((4, 4), np.nan)
    for a, b in pairs.tolist():
        sa, ka = str(truth.sessions[a]), int(truth.keyframes[a])
        sb, kb = str(truth.sessions[b]), int(truth.keyframes[b])
        da, db = desc[sa].get(ka), desc[sb].get(kb)
        if da is None or db is None or ka not in clouds[sa] or kb not in clouds[sb]:
            for values in estimates.values():
                values.append(nan)
            accepted.append(False)
            continue
        t0 = time.perf_counter()
        T_svd, _ = register_from_descriptors(  # b -> a: T_a_b
            torch.from_numpy(np.asarray(db.keypoints, np.float64)),
            torch.from_numpy(np.array(db.descriptors, np.float32)),  # writable copy
            torch.from_numpy(np.asarray(da.keypoints, np.float64)),
            torch.from_numpy(np.array(da.descriptors, np.float32)),
            s=cfg.s,
        )
        t1 = time.perf_counter()
        both = (places[sa][ka], places[sb][kb]) if places else None
        reg = register(da, db, gicp_cloud(sa, ka), gicp_cloud(sb, kb), cfg, both)
        t2 = time.perf_counter()
        estimates["svd"].append(T_svd.numpy().astype(np.float64))
        estimates["svd_clique"].append(reg.T_svd)
        estimates["system"].append(reg.T)
        accepted.append(reg.reason == "accepted")
        seconds["svd"] += t1 - t0
        seconds["system"] += t2 - t1
        if baselines:
            t3 = time.perf_counter()
            try:
                T_fr, _, _ = fpfh_ransac(clouds[sb][kb], clouds[sa][ka])  # b onto a: T_a_b
            except StageError:
                T_fr = nan
            seconds["fpfh_ransac"] += time.perf_counter() - t3
            estimates["fpfh_ransac"].append(T_fr)
            t4 = time.perf_counter()
            try:
                T_km = kiss_matcher(clouds[sb][kb], clouds[sa][ka]).T_b_a  # b onto a: T_a_b
            except StageError:
                T_km = nan
            seconds["kiss_matcher"] += time.perf_counter() - t4
            estimates["kiss_matcher"].append(T_km)


def evaluate_registrations(
    metrics: Metrics,
    work: Path,
    truth: KeyframeTruth,
    method: str,
    max_pairs: int,
    baselines: bool,
    notes: list[str],
    seed: int = SEED,
    progress: Progress | None = None,
) -> None:
    """Registration recall and errors on cross-session pairs within 5 m (sampled)."""
    if max_pairs <= 0:
        notes.append("registration skipped (--max-pairs 0)")
        return
    if not (work / "keyframes").is_dir():
        notes.append(f"{work / 'keyframes'}: absent, registration skipped")
        return
    usable = _has_descriptors(work, truth, method)
    if not usable.any():
        notes.append(f"{work / 'descriptors'}: no *-{method}.parquet, registration skipped")
        return
    pairs, total = sample_pairs(truth, usable, max_pairs, seed)
    metrics.add(STAGE, "reg_pairs_within", total, "count")
    metrics.add(STAGE, "reg_pairs", len(pairs), "count")
    if len(pairs) == 0:
        notes.append("no cross-session keyframe pair within 5 m: registration not evaluated")
        return
    names = ["system", "svd", "svd_clique"] + (["fpfh_ransac", "kiss_matcher"] if baselines else [])
    estimates: dict[str, list[F64]] = {n: [] for n in names}
    seconds = dict.fromkeys(names, 0.0)
    accepted: list[bool] = []
    for lo in range(0, len(pairs), PAIR_CHUNK):
        chunk = pairs[lo : lo + PAIR_CHUNK]
        _register_chunk(work, truth, chunk, method, baselines, estimates, seconds, accepted)
        if progress is not None:
            progress("registration", min(lo + PAIR_CHUNK, len(pairs)), len(pairs))
    T_gt = relative_ground_truth(
        truth.T_world_sensor[pairs[:, 0]], truth.T_world_sensor[pairs[:, 1]]
    )
    for name in names:
        suffix = "" if name == "system" else f"/{name}"
        res = evaluate_registration(np.stack(estimates[name]), T_gt)
        for metric, value, unit in (
            ("reg_recall", res.recall, "ratio"),
            ("reg_te_mean", res.mean_te_m, "m"),
            ("reg_re_mean", res.mean_re_deg, "deg"),
            ("reg_te_median", res.median_te_m, "m"),
            ("reg_re_median", res.median_re_deg, "deg"),
        ):
            metrics.add(STAGE, f"{metric}{suffix}", value, unit)
        if name != "svd_clique":  # timed inside the system's registration
            metrics.add(STAGE, f"reg_seconds{suffix}", seconds[name] / len(pairs), "s")
    metrics.add(STAGE, "reg_accepted", float(np.mean(accepted)), "ratio")


# --------------------------------------------------------------------------- plots
def _dense(keyframes: I64, values: F64) -> F64:
    """Rows indexed by keyframe (NaN where a keyframe is missing), positions ``(K, 3)``."""
    out = np.full((int(keyframes.max()) + 1 if len(keyframes) else 0, 3), np.nan)
    out[keyframes] = values
    return out


def write_plots(
    out_dir: Path,
    curves: Mapping[str, PrResult],
    merged: MergedPoses,
    truth: KeyframeTruth,
    ate_result: MultiSessionAte | None,
    odometry: Mapping[str, tuple[I64, F64]],
    loop_closures: Sequence[tuple[str, int, str, int]],
) -> list[Path]:
    """The three PNGs (the PR plot only when a curve was measured, the trajectory plots only
    when the merged ATE is defined)."""
    from gmld_logs.eval.plots import (
        plot_error_along_trajectory,
        plot_pr_curves,
        plot_trajectories,
    )

    files: list[Path] = []
    if curves:
        files.append(plot_pr_curves(curves, out_dir / "pr_curves.png"))
    if ate_result is None:
        return files
    T = ate_result.joint.T_gt_est
    before = {s: _dense(kf, P[:, :3, 3]) for s, (kf, P) in odometry.items()}
    after: dict[str, F64] = {}
    for s in ate_result.per_session_joint:
        rows = np.flatnonzero(merged.sessions == s)
        p = merged.T_map_sensor[rows, :3, 3] @ T[:3, :3].T + T[:3, 3]
        after[s] = _dense(merged.keyframes[rows], p)
    gt = {
        s: _dense(truth.keyframes[truth.of_session(s)], truth.positions[truth.of_session(s)])
        for s in sorted(set(truth.sessions.tolist()))
    }
    files.append(
        plot_trajectories(
            before,
            after,
            out_dir / "trajectories.png",
            loop_closures=loop_closures,
            ground_truth=gt,
            title="Sessions before (odometry) and after merging (aligned to ground truth)",
        )
    )
    series = {s: (r.gt_positions, r.errors_m) for s, r in ate_result.per_session_joint.items()}
    files.append(
        plot_error_along_trajectory(
            series, out_dir / "ate_along_trajectory.png", title="ATE of the merged map"
        )
    )
    return files


# --------------------------------------------------------------------------- entry point
def evaluate(
    out: Path,
    truth_path: Path,
    *,
    truth_format: TruthFormat = "auto",
    baselines: bool = False,
    max_pairs: int = 200,
    method: str = "gmld",
    seed: int = SEED,
    plots: bool = True,
    progress: Progress | None = None,
) -> EvalSummary:
    """Evaluate the merge in ``out`` against ``truth_path``; writes ``out/eval/``.

    ``StageError`` when ``out`` holds no merge output or no session of the truth matches;
    ``ConfigError`` for a missing or unreadable ground truth or a bad option.
    """
    t0 = time.perf_counter()
    out = Path(out)
    if truth_format not in ("auto", "sim", "balm", "tum"):
        raise ConfigError(f"--truth-format {truth_format}: choose auto, sim, balm or tum")
    if max_pairs < 0:
        raise ConfigError(f"--max-pairs {max_pairs}: pass 0 (skip) or more")
    merged = read_merged_poses(out / "merged_poses.parquet")
    work = out / "work"
    truth = load_truth(Path(truth_path), truth_format, merged.names())
    common = sorted(set(truth) & set(merged.names()))
    if not common:
        raise StageError(
            f"{truth_path}: none of its sessions ({', '.join(sorted(truth)[:5])}) is a session of "
            f"{out / 'merged_poses.parquet'} ({', '.join(merged.names()[:5])}); pass the ground "
            "truth of these logs (or --truth-format balm for a BALM csv)"
        )
    summary = EvalSummary(Metrics())
    notes = summary.notes
    missing = sorted(set(merged.names()) - set(truth))
    if missing:
        notes.append(f"no ground truth for session(s) {', '.join(missing)}: left out")
    if not work.is_dir():
        notes.append(f"{work}: absent, only the merged poses and loop closures are evaluated")
    kf_truth = keyframe_truth(merged, truth)
    if len(kf_truth) == 0:
        raise StageError(
            f"{truth_path}: no keyframe stamp of {out / 'merged_poses.parquet'} within "
            f"{TIME_TOLERANCE_NS / 1e6:g} ms of a ground-truth stamp; pass the truth of these logs"
        )
    metrics = summary.metrics
    metrics.add(STAGE, "keyframes_with_truth", len(kf_truth), "count")
    ate_result, odometry = evaluate_trajectories(metrics, merged, truth, work, notes)
    closures = evaluate_loop_closures(metrics, out / "loop_closures.parquet", kf_truth, notes)
    evaluate_session_pairs(metrics, merged, kf_truth, notes)
    curves: dict[str, PrResult] = {}
    if work.is_dir():
        curves = evaluate_place_recognition(
            metrics, work, kf_truth, method, baselines, notes, progress
        )
        evaluate_registrations(
            metrics, work, kf_truth, method, max_pairs, baselines, notes, seed, progress
        )
    summary.seconds = time.perf_counter() - t0
    metrics.add(STAGE, "seconds", summary.seconds, "s")
    eval_dir = out / "eval"
    metrics_path = eval_dir / "metrics.parquet"
    metrics.write(metrics_path)
    summary.files.append(metrics_path)
    if plots:
        summary.files += write_plots(
            eval_dir, curves, merged, kf_truth, ate_result, odometry, closures
        )
    return summary


def merge_verify_config(out: Path) -> Any:
    """The verify settings the merge in ``out`` ran with (``OUT/config.json``), else defaults."""
    import json

    from gmld_logs.stages.verify import VerifyConfig

    path = out / "config.json"
    try:
        return VerifyConfig(**json.loads(path.read_text())["merge"]["verify"])
    except (OSError, KeyError, ValueError, TypeError):
        return VerifyConfig()
