"""The verify stage of ``gmld merge``: register every loop-closure candidate and decide its fate.

Per selected candidate (keyframe a of session A, keyframe b of session B):

1. the ``s`` smallest local-descriptor distances give keypoint correspondences (b -> a);
2. ``correspondence_filter: clique`` keeps the largest set whose pairwise lengths agree within
   ``consistency_tau`` (max clique; needed since only 5-55 % of the s best are inliers with
   today's descriptors), ``none`` keeps all s (the paper's plain SVD);
3. Kabsch SVD on them -> ``T_a_b_svd`` (reason ``svd`` when fewer than ``min_correspondences``
   or degenerate);
4. each of ``initial_guesses`` in turn, until one passes every check below: ``svd`` starts
   from ``T_a_b_svd``, ``scan_context`` from the yaw of the two clouds' Scan Context match
   (:mod:`.scan_contexts`; no translation: loop-closure keyframes lie within ``max_distance``),
   which needs no descriptor correspondences at all. The row keeps the first guess that passed,
   else the first one tried (column ``initial_guess``). ``registration: kiss-matcher`` starts
   from KISS-Matcher's global registration instead, ``both`` from it where these starts fail
   (:mod:`.verify_backends`). From that start, a coarse GICP
   (``coarse_voxel`` clouds, ``coarse_max_correspondence_distance``) rejects the hopeless
   cheaply: out of iterations (``gicp_failed``), farther than ``max_distance`` plus that
   correspondence distance (``distance``) or fewer than ``coarse_min_inlier_ratio`` inliers
   (``inlier_ratio``); ``coarse_voxel: null`` skips it;
5. GICP (small_gicp, target = cloud a, source = cloud b, ``voxel`` clouds) from the coarse
   pose -> ``T_a_b`` (``gicp_failed``: non-finite, no inliers or out of iterations), then
   ``max_distance`` (``distance``), ``min_inlier_ratio`` (``inlier_ratio``) and
   ``max_gicp_error`` (``gicp_error``);
6. PCM over the survivors of one session pair: consistency through both sessions' odometry,
   maximum clique; the others get ``consistency``. Survivors of the clique are ``accepted``.

Reads ``WORK/candidates/<a>__<b>-<method>.parquet``, ``WORK/keyframes/<session>.parquet`` and
``WORK/descriptors/<session>-<method>.parquet``; writes ``WORK/verification/<a>__<b>-<method>
.parquet`` (table ``verification``), recomputed only when its key (schema metadata
``gmld.key``: config, selected candidates, the candidates file's own key, keyframe poses)
changes.
"""

from __future__ import annotations

import hashlib
import json
import time
from collections import Counter
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from itertools import combinations
from pathlib import Path
from typing import Literal, TypeVar

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq
from numpy.typing import NDArray
from pydantic import BaseModel, ConfigDict, Field

from gmld_logs.errors import StageError
from gmld_logs.geometry import consistency as cons
from gmld_logs.geometry.gicp import (
    GicpCloud,
    GicpResult,
    gicp_align,
    information_from_hessian,
    preprocess,
)
from gmld_logs.memory import release_freed_memory
from gmld_logs.stages.correspondences import best_correspondences
from gmld_logs.stages.describe import KeyframeDescription, descriptors_path, read_descriptions
from gmld_logs.stages.scan_contexts import SCAN_CONTEXT, keyframes_path, read_scan_contexts
from gmld_logs.stages.yaw_search import (
    Correspondences,
    YawFit,
    correspondences_per_yaw,
    turned_method,
)
from gmld_logs.tables import (
    atomic_path,
    check_table,
    matrices_from_column,
    points_of,
    read_table,
    schema_version,
    table_schema,
    transforms_column,
    writer_options,
)

F64 = NDArray[np.float64]
InitialGuess = Literal["svd", "scan_context"]
Progress = Callable[[int, int], None]
REASONS = (
    "accepted",
    "svd",
    "gicp_failed",
    "distance",
    "inlier_ratio",
    "gicp_error",
    "consistency",
    "support",
    "cross_session",
    "ambiguous",
    "back_end",
)
_KEY_VERSION = "verify/4"
_V = TypeVar("_V")


class VerifyConfig(BaseModel):
    """Settings of the verify stage.

    ``min_inlier_ratio`` and ``max_gicp_error`` must be calibrated on simulated data (true and
    false pairs). Starting values from ``data/val/urban-101`` and ``suburban-102`` (hdl64,
    0.3 m voxel; GICP from the ground truth perturbed by 0.5 m / 2 deg for keyframes < 10 m
    apart, from a random yaw for keyframes > 80 m apart; 5-95 % ranges): true pairs had inlier
    ratio 0.75-0.92 and error per inlier 0.12-0.21 (max 0.22), false ones 0.23-0.46 and
    0.42-2.3 (the ground plane alone matches ~30 % of the points whatever the pose). Error
    units: small_gicp's ``0.5 r^T M r`` with unit-scale plane covariances, so the value depends
    on the voxel and the sensor noise: recalibrate when either changes.
    """

    model_config = ConfigDict(extra="forbid", frozen=True)

    s: int = Field(256, ge=3, description="Keypoint correspondences: the s best descriptor pairs.")
    correspondence_filter: Literal["none", "clique"] = Field(
        "clique", description="clique: max clique of length-consistent pairs; none: plain SVD."
    )
    consistency_tau: float = Field(
        1.0, gt=0, description="Length consistency tolerance |d_a - d_b| (m)."
    )
    clique_exact_limit: int = Field(
        100, ge=1, description="Max clique: exact search up to this many vertices after pruning."
    )
    min_correspondences: int = Field(
        6, ge=3, description="Fewer consistent correspondences: rejected (svd)."
    )
    max_loaded_keyframes: int = Field(
        160,
        ge=2,
        description="Keyframes of a session pair held prepared at once (GICP clouds, "
        "descriptors); bounds memory, not results.",
    )
    yaw_hypotheses: int = Field(
        1,
        ge=1,
        le=36,
        description="Describe each keyframe at this many headings about its sensor and start "
        "GICP from the hypothesis whose clique is largest (the describe stage then describes "
        "every keyframe this many times).",
    )
    initial_guesses: tuple[InitialGuess, ...] = Field(
        ("svd", "scan_context"),
        min_length=1,
        description="GICP starts tried in turn until one passes: svd (descriptor "
        "correspondences, the paper) and scan_context (the Scan Context yaw, no translation).",
    )
    registration: Literal["gmld", "kiss-matcher", "both"] = Field(
        "gmld",
        description="Registration of each candidate: gmld (the starts of initial_guesses, then "
        "GICP and the checks below), kiss-matcher (KISS-Matcher's global registration of the "
        "two GICP clouds, no descriptors, as the start of the same GICP and checks), both (gmld "
        "first, then kiss-matcher for the candidates gmld does not accept).",
    )
    coarse_voxel: float | None = Field(
        1.0, gt=0, description="Voxel of the coarse GICP (m); null: no coarse stage."
    )
    coarse_max_correspondence_distance: float = Field(
        2.0, gt=0, description="Coarse GICP correspondence distance (m)."
    )
    coarse_min_inlier_ratio: float = Field(
        0.7,
        ge=0,
        le=1,
        description="Share of coarse source points with a match below which a candidate is "
        "rejected before the fine GICP: it saves time, and the fine checks still decide.",
    )
    voxel: float = Field(0.3, gt=0, description="GICP downsampling voxel (m).")
    covariance_neighbors: int = Field(20, ge=5, description="Neighbours per point covariance.")
    max_correspondence_distance: float = Field(1.0, gt=0, description="GICP (m).")
    max_iterations: int = Field(30, ge=1, description="GICP iterations.")
    num_threads: int = Field(2, ge=1, description="small_gicp threads.")
    max_distance: float = Field(
        5.0,
        gt=0,
        description="Farthest keyframes a loop closure may join (m, from the registration): "
        "the evaluation's revisit radius.",
    )
    min_inlier_ratio: float = Field(
        0.6,
        ge=0,
        le=1,
        description="Share of source points with a GICP match (calibrate).",
    )
    max_gicp_error: float = Field(
        0.35, gt=0, description="GICP error (0.5 r^T M r) per inlier (calibrate)."
    )
    pcm: bool = Field(True, description="Run pairwise consistency maximisation.")
    pcm_sigma_t: float = Field(0.02, ge=0, description="Odometry translation std per metre.")
    pcm_sigma_r_deg: float = Field(0.02, ge=0, description="Odometry rotation std per metre (deg).")
    pcm_floor_t: float = Field(0.2, gt=0, description="Std of every loop closure (m).")
    pcm_floor_r_deg: float = Field(0.5, gt=0, description="Std of every loop closure (deg).")
    pcm_use_gicp_covariance: bool = Field(
        True, description="Add each loop closure's inverse GICP information to its floor."
    )
    pcm_quantile: float = Field(0.99, gt=0, lt=1, description="Chi-square quantile (6 dof).")
    pcm_min_clique: int = Field(
        1, ge=1, description="Consistent sets smaller than this are no placement of a pair."
    )
    pcm_hypotheses: int = Field(
        3,
        ge=1,
        le=10,
        description="Consistent sets kept per session pair, largest first: the placements the "
        "cross-session check (section consistency) chooses among.",
    )

    def pcm_noise(self) -> cons.PcmNoise:
        """The PCM noise model in SI units."""
        return cons.PcmNoise(
            sigma_t=self.pcm_sigma_t,
            sigma_r=float(np.radians(self.pcm_sigma_r_deg)),
            floor_t=self.pcm_floor_t,
            floor_r=float(np.radians(self.pcm_floor_r_deg)),
        )


class CandidateCloud:
    """A keyframe cloud for verify: the coarse GICP cloud (made at once, when configured) and
    the fine one, made from the points on first use. Most candidates of a weak descriptor
    fail the coarse check, so many keyframes never need a fine cloud; until then the cloud
    holds its raw points (12 bytes a point against about 200 for a fine GICP cloud).
    """

    def __init__(self, points: NDArray[np.floating], cfg: VerifyConfig) -> None:
        self._points: NDArray[np.floating] | None = points
        self._fine: GicpCloud | None = None
        self._voxel, self._neighbors, self._threads = (
            cfg.voxel,
            cfg.covariance_neighbors,
            cfg.num_threads,
        )
        self.coarse = (
            preprocess(points, cfg.coarse_voxel, cfg.covariance_neighbors, cfg.num_threads)
            if cfg.coarse_voxel is not None
            else None
        )

    @property
    def fine(self) -> GicpCloud:
        """The fine GICP cloud (``cfg.voxel``), made on first use."""
        if self._fine is None:
            assert self._points is not None
            self._fine = preprocess(self._points, self._voxel, self._neighbors, self._threads)
            self._points = None
        return self._fine


def prepare_cloud(points: NDArray[np.floating], cfg: VerifyConfig) -> CandidateCloud:
    """A keyframe's GICP clouds as ``cfg`` asks for them (the fine one made on first use)."""
    return CandidateCloud(points, cfg)


@dataclass
class SessionInputs:
    """What verify needs of one session: odometry poses, descriptions, preprocessed clouds."""

    session: str
    keyframes: NDArray[np.int64]  # (n,) sorted
    T_odom_sensor: F64  # (n, 4, 4)
    path_m: F64  # (n,) distance travelled along the keyframes
    descriptions: Mapping[int, KeyframeDescription]
    clouds: Mapping[int, CandidateCloud]
    places: Mapping[int, NDArray[np.float32]] = field(default_factory=dict)  # Scan Contexts
    turned: Mapping[int, Sequence[KeyframeDescription]] = field(
        default_factory=dict
    )  # yaw hypotheses 1 .. K-1 of each keyframe (``VerifyConfig.yaw_hypotheses``)

    def rows(self, keyframes: Iterable[int]) -> NDArray[np.int64]:
        """Row of every keyframe in ``keyframes``/``T_odom_sensor``/``path_m``."""
        k = np.asarray(list(keyframes), np.int64)
        if len(k) == 0:
            return k
        idx = np.searchsorted(self.keyframes, k)
        last = max(len(self.keyframes) - 1, 0)
        bad = (idx > last) if len(self.keyframes) else np.ones(len(k), bool)
        if len(self.keyframes):
            bad |= self.keyframes[np.minimum(idx, last)] != k
        if bad.any():
            raise StageError(
                f"session {self.session}: keyframe {int(k[bad][0])} not in its keyframes "
                "table; re-run `gmld merge` from the candidates stage"
            )
        return idx


@dataclass(frozen=True)
class Registration:
    """One candidate after SVD and GICP, before PCM."""

    correspondences: int
    T_svd: F64
    initial_guess: str
    T: F64
    gicp_error: float
    inlier_ratio: float
    information: F64
    reason: str  # "accepted" = passed every per-candidate check


@dataclass
class VerifySummary:
    """Counts and seconds of one ``run_verify``."""

    pairs: int = 0
    pairs_computed: int = 0
    pairs_reused: int = 0
    candidates: int = 0
    accepted: int = 0
    reasons: dict[str, int] = field(default_factory=dict)
    accepted_by: dict[str, int] = field(default_factory=dict)  # accepted rows by initial guess
    seconds: float = 0.0  # everything, loading and preprocessing the clouds included
    seconds_registration: float = 0.0  # correspondences, SVD, GICP and PCM only


_NAN4 = np.full((4, 4), np.nan)
_NAN6 = np.full((6, 6), np.nan)


# --------------------------------------------------------------------------- per candidate
def coarse_pose(src: F64, dst: F64, cfg: VerifyConfig) -> tuple[F64 | None, int]:
    """SVD pose ``T_a_b`` on the (filtered) correspondences and how many it used."""
    if cfg.correspondence_filter == "clique" and len(src) >= cfg.min_correspondences:
        members = cons.consistent_correspondences(
            src, dst, cfg.consistency_tau, cfg.clique_exact_limit
        ).members
        src, dst = src[members], dst[members]
    if len(src) < cfg.min_correspondences:
        return None, len(src)
    return cons.kabsch(src, dst), len(src)


def coarse_over_yaws(pairs: Correspondences, cfg: VerifyConfig) -> YawFit:
    """:func:`coarse_pose` of each yaw hypothesis' correspondences (``correspondences_per_yaw``
    of the source keyframe's hypotheses and the target, :mod:`.yaw_search`): ``T_target_source``
    of the one that kept the most correspondences (the first on a tie)."""
    best = YawFit(None, 0, 0)
    for h, (src, dst) in enumerate(pairs):
        T, used = coarse_pose(src, dst, cfg)
        if T is not None and used > best.support:
            best = YawFit(T, h, used)
    return best


def yaw_guess(place_a: NDArray[np.floating], place_b: NDArray[np.floating]) -> F64:
    """``T_a_b`` start from two Scan Context descriptors: their best yaw shift, no translation."""
    yaw = np.radians(SCAN_CONTEXT.distance(place_a, place_b)[1])
    T = np.eye(4)
    T[:2, :2] = [[np.cos(yaw), -np.sin(yaw)], [np.sin(yaw), np.cos(yaw)]]
    return T


def refine(
    T_init: F64, cloud_a: CandidateCloud, cloud_b: CandidateCloud, cfg: VerifyConfig
) -> tuple[F64, float, float, F64, str]:
    """Coarse then fine GICP from ``T_init``: ``(T_a_b, error per inlier, inlier ratio,
    information, reason)``."""
    if cloud_a.coarse is not None and cloud_b.coarse is not None:
        rough = gicp_align(
            cloud_a.coarse,
            cloud_b.coarse,
            T_init,
            max_correspondence_distance=cfg.coarse_max_correspondence_distance,
            max_iterations=cfg.max_iterations,
            num_threads=cfg.num_threads,
        )
        reason = _coarse_verdict(rough, cfg)
        if reason is not None:
            T_rough = rough.T_target_source if np.isfinite(rough.T_target_source).all() else _NAN4
            return T_rough, rough.error_per_inlier, rough.inlier_ratio, _NAN6, reason
        T_init = rough.T_target_source
    res = gicp_align(
        cloud_a.fine,
        cloud_b.fine,
        T_init,
        max_correspondence_distance=cfg.max_correspondence_distance,
        max_iterations=cfg.max_iterations,
        num_threads=cfg.num_threads,
    )
    T = res.T_target_source
    finite = _finite(res)
    info = information_from_hessian(res.H) if finite else _NAN6
    if _failed(res, cfg):
        reason = "gicp_failed"
    elif float(np.linalg.norm(T[:3, 3])) > cfg.max_distance:
        reason = "distance"
    elif res.inlier_ratio < cfg.min_inlier_ratio:
        reason = "inlier_ratio"
    elif res.error_per_inlier > cfg.max_gicp_error:
        reason = "gicp_error"
    else:
        reason = "accepted"
    return T if finite else _NAN4, res.error_per_inlier, res.inlier_ratio, info, reason


def register_candidate(
    desc_a: KeyframeDescription,
    desc_b: KeyframeDescription,
    cloud_a: CandidateCloud,
    cloud_b: CandidateCloud,
    cfg: VerifyConfig,
    places: tuple[NDArray[np.floating], NDArray[np.floating]] | None = None,
    turned_b: Sequence[KeyframeDescription] = (),
) -> Registration:
    """Register one candidate from each of ``cfg.initial_guesses`` in turn (``places``: both
    keyframes' Scan Context descriptors, needed by the ``scan_context`` guess) until one passes
    the per-candidate checks; returns that one, else the first tried. ``turned_b``: further
    yaw hypotheses of ``b`` (:mod:`.yaw_search`); the svd guess is then the best of them all."""
    if turned_b:
        fit = coarse_over_yaws(correspondences_per_yaw([desc_b, *turned_b], desc_a, cfg.s), cfg)
        T_svd, used = fit.T, fit.support
    else:
        T_svd, used = coarse_pose(*best_correspondences(desc_a, desc_b, cfg.s), cfg)
    first: Registration | None = None
    for guess in cfg.initial_guesses:
        if guess == "svd":
            if T_svd is None:
                continue
            T_init = T_svd
        else:
            if places is None:
                raise ValueError("the scan_context initial guess needs both Scan Contexts")
            T_init = yaw_guess(*places)
        T, error, ratio, info, reason = refine(T_init, cloud_a, cloud_b, cfg)
        found = Registration(
            used, T_svd if T_svd is not None else _NAN4, guess, T, error, ratio, info, reason
        )
        if reason == "accepted":
            return found
        first = first or found
    if first is None:  # only the svd guess was asked for, and it had too few correspondences
        return Registration(used, _NAN4, "svd", _NAN4, np.nan, np.nan, _NAN6, "svd")
    return first


def _finite(res: GicpResult) -> bool:
    return bool(
        np.isfinite(res.T_target_source).all()
        and np.isfinite(res.H).all()
        and np.isfinite(res.error)
    )


def _failed(res: GicpResult, cfg: VerifyConfig) -> bool:
    """Non-finite, without inliers or out of iterations: the ``gicp_failed`` verdict."""
    out_of_iterations = not res.converged and res.iterations >= cfg.max_iterations - 1
    return not _finite(res) or res.num_inliers == 0 or out_of_iterations


def _coarse_verdict(rough: GicpResult, cfg: VerifyConfig) -> str | None:
    """Why the coarse GICP rejects a candidate (None: go on to the fine GICP)."""
    if _failed(rough, cfg):
        return "gicp_failed"
    T = rough.T_target_source
    if float(np.linalg.norm(T[:3, 3])) > cfg.max_distance + cfg.coarse_max_correspondence_distance:
        return "distance"
    if rough.inlier_ratio < cfg.coarse_min_inlier_ratio:
        return "inlier_ratio"
    return None


# --------------------------------------------------------------------------- per pair
def _covariances(info: F64) -> F64:
    """Inverses of ``(m, 6, 6)`` informations, regularised (singular directions: huge variance)."""
    lam = 1e-9 * np.maximum(np.trace(info, axis1=1, axis2=2) / 6.0, 1e-12)
    return np.asarray(np.linalg.inv(info + lam[:, None, None] * np.eye(6)), np.float64)


def pcm_hypotheses(
    a: SessionInputs,
    b: SessionInputs,
    keyframes_a: NDArray[np.int64],
    keyframes_b: NDArray[np.int64],
    T_a_b: F64,
    information: F64 | None,
    cfg: VerifyConfig,
) -> NDArray[np.int64]:
    """PCM over loop closures of one session pair: each one's consistent set, ``-1`` for none.

    Set 0 is the maximum clique of the consistency graph, set 1 the maximum clique of what is
    left, and so on for ``pcm_hypotheses`` sets; sets smaller than ``pcm_min_clique`` are left
    out. Each set is one placement of session b in session a.
    """
    m = len(T_a_b)
    rank = np.full(m, -1, np.int64)
    if m == 0:
        return rank
    ra, rb = a.rows(keyframes_a), b.rows(keyframes_b)
    cov = _covariances(information) if information is not None else None
    d2 = cons.pcm_mahalanobis(
        T_a_b,
        a.T_odom_sensor[ra],
        b.T_odom_sensor[rb],
        a.path_m[ra],
        b.path_m[rb],
        cfg.pcm_noise(),
        Z_cov=cov,
    )
    adj = cons.pcm_adjacency(d2, cfg.pcm_quantile)
    left = np.arange(m)
    for h in range(cfg.pcm_hypotheses):
        if len(left) == 0:
            break
        clique = cons.max_clique(adj[np.ix_(left, left)], cfg.clique_exact_limit)
        members = left[np.asarray(clique.members, np.int64)]
        if len(members) < cfg.pcm_min_clique:
            break
        rank[members] = h
        left = np.setdiff1d(left, members)
    return rank


def verify_pair(
    a: SessionInputs,
    b: SessionInputs,
    candidates: pa.Table,
    cfg: VerifyConfig,
    progress: Progress | None = None,
) -> pa.Table:
    """The ``verification`` table of one session pair's selected ``candidates`` rows."""
    sel = candidates.filter(pc.equal(candidates["selected"], True))
    kf_a = np.asarray(sel["keyframe_a"].to_numpy(), np.int64)
    kf_b = np.asarray(sel["keyframe_b"].to_numpy(), np.int64)
    regs = register_rows(a, b, kf_a, kf_b, cfg, progress)
    return verification_table(a, b, sel, regs, cfg)


def register_rows(
    a: SessionInputs,
    b: SessionInputs,
    kf_a: NDArray[np.int64],
    kf_b: NDArray[np.int64],
    cfg: VerifyConfig,
    progress: Progress | None = None,
    offset: int = 0,
    total: int | None = None,
) -> list[Registration]:
    """The registration of ``cfg.registration`` (:func:`registration_backend`) for the keyframe
    pairs ``(kf_a[i], kf_b[i])``."""
    regs: list[Registration] = []
    register = registration_backend(cfg)
    for n, (ka, kb) in enumerate(zip(kf_a.tolist(), kf_b.tolist(), strict=True)):
        regs.append(
            register(
                _get(a.descriptions, ka, a, "descriptions"),
                _get(b.descriptions, kb, b, "descriptions"),
                _get(a.clouds, ka, a, "clouds"),
                _get(b.clouds, kb, b, "clouds"),
                cfg,
                (_get(a.places, ka, a, "Scan Contexts"), _get(b.places, kb, b, "Scan Contexts"))
                if "scan_context" in cfg.initial_guesses
                else None,
                _get(b.turned, kb, b, "yaw hypotheses") if cfg.yaw_hypotheses > 1 else (),
            )
        )
        if progress is not None:
            progress(offset + n + 1, total if total is not None else len(kf_a))
    return regs


def registration_backend(cfg: VerifyConfig) -> Callable[..., Registration]:
    """The per-candidate registration ``cfg.registration`` names (:mod:`.verify_backends`)."""
    if cfg.registration == "gmld":
        return register_candidate
    from gmld_logs.stages.verify_backends import backend  # built on this module

    return backend(cfg.registration)


def verification_table(
    a: SessionInputs,
    b: SessionInputs,
    sel: pa.Table,
    regs: list[Registration],
    cfg: VerifyConfig,
) -> pa.Table:
    """PCM over the registrations ``regs`` of the selected rows ``sel``, then their table
    (``a``/``b`` need only their odometry here)."""
    kf_a = np.asarray(sel["keyframe_a"].to_numpy(), np.int64)
    kf_b = np.asarray(sel["keyframe_b"].to_numpy(), np.int64)
    reasons = np.array([r.reason for r in regs], dtype=object)
    T = np.stack([r.T for r in regs]) if regs else np.zeros((0, 4, 4))
    info = np.stack([r.information for r in regs]) if regs else np.zeros((0, 6, 6))
    passed = np.flatnonzero(reasons == "accepted")
    hypothesis = np.full(len(regs), -1, np.int64)
    hypothesis[passed] = 0
    if cfg.pcm and len(passed):
        hypothesis[passed] = pcm_hypotheses(
            a,
            b,
            kf_a[passed],
            kf_b[passed],
            T[passed],
            info[passed] if cfg.pcm_use_gicp_covariance else None,
            cfg,
        )
        reasons[passed[hypothesis[passed] != 0]] = "consistency"
    accepted = reasons == "accepted"
    table = pa.table(
        {
            "session_a": pa.array([a.session] * len(regs), pa.string()),
            "keyframe_a": pa.array(kf_a, pa.int32()),
            "session_b": pa.array([b.session] * len(regs), pa.string()),
            "keyframe_b": pa.array(kf_b, pa.int32()),
            "inter_scan_distance": sel["inter_scan_distance"].combine_chunks(),
            "correspondences": pa.array([r.correspondences for r in regs], pa.int32()),
            "T_a_b_svd": transforms_column(
                np.stack([r.T_svd for r in regs]) if regs else np.zeros((0, 4, 4))
            ),
            "initial_guess": pa.array([r.initial_guess for r in regs], pa.string()),
            "T_a_b": transforms_column(T),
            "gicp_error": pa.array([r.gicp_error for r in regs], pa.float64()),
            "inlier_ratio": pa.array([r.inlier_ratio for r in regs], pa.float64()),
            "information": pa.FixedSizeListArray.from_arrays(
                pa.array(np.ascontiguousarray(info, np.float64).reshape(-1)), 36
            ),
            "hypothesis": pa.array(hypothesis, pa.int32()),
            "accepted": pa.array(accepted, pa.bool_()),
            "reason": pa.array(reasons.tolist(), pa.string()),
        }
    )
    return check_table("verification", table)


def _get(mapping: Mapping[int, _V], key: int, inputs: SessionInputs, what: str) -> _V:
    try:
        return mapping[key]
    except KeyError:
        raise StageError(
            f"session {inputs.session}: keyframe {key} has no {what} (stale work directory); "
            "re-run `gmld merge` from the describe stage"
        ) from None


# --------------------------------------------------------------------------- work directory
def candidates_path(work: Path, session_a: str, session_b: str, method: str) -> Path:
    """The candidates table of a session pair (``session_a < session_b``)."""
    return work / "candidates" / f"{session_a}__{session_b}-{method}.parquet"


def verification_path(work: Path, session_a: str, session_b: str, method: str) -> Path:
    """The verification table of a session pair (``session_a < session_b``)."""
    return work / "verification" / f"{session_a}__{session_b}-{method}.parquet"


def _odometry(work: Path, session: str) -> tuple[NDArray[np.int64], F64, NDArray[np.int64]]:
    """Sorted keyframes, their ``T_odom_sensor`` and stamps."""
    path = keyframes_path(work, session)
    try:
        table = pq.read_table(path, columns=["keyframe", "stamp_ns", "T_odom_sensor"])
    except (OSError, pa.ArrowInvalid, KeyError) as err:
        raise StageError(f"{path}: cannot read keyframes ({err}); re-run `gmld ingest`") from err
    kf = np.asarray(table["keyframe"].to_numpy(), np.int64)
    order = np.argsort(kf, kind="stable")
    T = matrices_from_column(table["T_odom_sensor"])[order]
    return kf[order], T, np.asarray(table["stamp_ns"].to_numpy(), np.int64)[order]


def load_session_inputs(
    work: Path, session: str, method: str, keyframes: Iterable[int], cfg: VerifyConfig
) -> SessionInputs:
    """Odometry of every keyframe; descriptions and preprocessed clouds of ``keyframes`` only."""
    needed = sorted({int(k) for k in keyframes})
    kf, T, _ = _odometry(work, session)
    steps = np.linalg.norm(np.diff(T[:, :3, 3], axis=0), axis=1)
    path_m = np.concatenate([[0.0], np.cumsum(steps)])
    desc_path = descriptors_path(work, session, method)
    if not desc_path.exists():
        raise StageError(
            f"{desc_path}: no such descriptors table; run `gmld merge` (describe stage) first"
        )
    wanted = set(needed)
    descriptions = {k: d for k, d in read_descriptions(desc_path, needed) if k in wanted}
    clouds: dict[int, CandidateCloud] = {}
    if needed:
        path = keyframes_path(work, session)
        try:
            table = pq.read_table(
                path, columns=["keyframe", "points"], filters=[("keyframe", "in", needed)]
            )
        except (OSError, pa.ArrowInvalid) as err:
            raise StageError(
                f"{path}: cannot read keyframes ({err}); re-run `gmld ingest`"
            ) from err
        for k, pts in zip(table["keyframe"].to_pylist(), table["points"], strict=True):
            clouds[int(k)] = prepare_cloud(points_of(pts), cfg)
    places: dict[int, NDArray[np.float32]] = {}
    if needed and "scan_context" in cfg.initial_guesses:
        ids = np.asarray(needed, np.int64)
        places = dict(zip(needed, read_scan_contexts(work, session, ids), strict=True))
    turned = _turned_descriptions(work, session, method, needed, cfg.yaw_hypotheses)
    return SessionInputs(session, kf, T, path_m, descriptions, clouds, places, turned)


def _turned_descriptions(
    work: Path, session: str, method: str, keyframes: list[int], count: int
) -> dict[int, list[KeyframeDescription]]:
    """Yaw hypotheses 1 .. count-1 of every keyframe in ``keyframes`` (empty when count is 1)."""
    if count == 1 or not keyframes:
        return {}
    turned: dict[int, list[KeyframeDescription]] = {k: [] for k in keyframes}
    for h in range(1, count):
        path = descriptors_path(work, session, turned_method(method, h, count))
        if not path.exists():
            raise StageError(
                f"{path}: no such descriptors table; verify.yaw_hypotheses {count} needs every "
                f"keyframe described at {count} yaws: run `gmld merge` with the same setting, "
                f"or `gmld describe WORK --yaws {count}`"
            )
        for k, d in read_descriptions(path, keyframes):
            if k in turned:
                turned[k].append(d)
    return {k: d for k, d in turned.items() if len(d) == count - 1}


def _selected(table: pa.Table) -> pa.Table:
    return table.filter(pc.equal(table["selected"], True))


def _digest(*arrays: NDArray[np.generic]) -> str:
    h = hashlib.sha256()
    for arr in arrays:
        h.update(np.ascontiguousarray(arr).tobytes())
    return h.hexdigest()


def pair_key(
    work: Path, session_a: str, session_b: str, candidates: pa.Table, path: Path, cfg: VerifyConfig
) -> str:
    """Cache key of a pair's verification: config, selected candidates, keyframe poses."""
    meta = pq.read_schema(path).metadata or {}
    sel = _selected(candidates)
    odom = {}
    for session in (session_a, session_b):
        kf, T, stamps = _odometry(work, session)
        odom[session] = _digest(kf, T, stamps)
    text = json.dumps(
        {
            "stage": _KEY_VERSION,
            "schema": schema_version(),
            "config": cfg.model_dump(mode="json", exclude={"max_loaded_keyframes"}),
            "candidates_key": meta.get(b"gmld.key", b"").decode(),
            "candidates": _digest(
                np.asarray(sel["keyframe_a"].to_numpy(), np.int64),
                np.asarray(sel["keyframe_b"].to_numpy(), np.int64),
                np.asarray(sel["inter_scan_distance"].to_numpy(), np.float32),
                np.asarray(sel["model_id"].to_pylist(), dtype=str),
            ),
            "odometry": odom,
        },
        sort_keys=True,
    )
    return hashlib.sha256(text.encode()).hexdigest()


def stored_key(path: Path) -> str | None:
    """``gmld.key`` of an existing Parquet file (None when absent or unreadable)."""
    try:
        meta = pq.read_schema(path).metadata or {}
    except (OSError, pa.ArrowInvalid):
        return None
    key = meta.get(b"gmld.key")
    return key.decode() if key is not None else None


def write_verification(table: pa.Table, path: Path, key: str) -> None:
    """Write a verification table atomically with ``gmld.key`` in its schema metadata."""
    table = check_table("verification", table)
    meta = dict(table_schema("verification").metadata or {})
    meta[b"gmld.key"] = key.encode()
    with atomic_path(path) as tmp:
        pq.write_table(table.replace_schema_metadata(meta), tmp, **writer_options("verification"))


def _blocks(
    kf_a: NDArray[np.int64], kf_b: NDArray[np.int64], intra: bool, limit: int
) -> list[tuple[int, int]]:
    """Consecutive row ranges whose keyframes (of both sessions together; one session when
    ``intra``) number at most ``limit`` (a single row always fits)."""
    blocks: list[tuple[int, int]] = []
    lo = 0
    held_a: set[int] = set()
    held_b: set[int] = set()
    for i, (ka, kb) in enumerate(zip(kf_a.tolist(), kf_b.tolist(), strict=True)):
        side_b = held_a if intra else held_b
        grow = int(ka not in held_a) + int(kb not in side_b and not (intra and kb == ka))
        size = len(held_a) + (0 if intra else len(held_b))
        if i > lo and size + grow > limit:
            blocks.append((lo, i))
            lo = i
            held_a, held_b = set(), set()
            side_b = held_a if intra else held_b
        held_a.add(ka)
        side_b.add(kb)
    if len(kf_a) > lo:
        blocks.append((lo, len(kf_a)))
    return blocks


class _Held:
    """The prepared keyframes (descriptions, clouds, Scan Contexts) of one session pair's
    current block of candidates; those the next block does not need are dropped, only the
    missing ones are loaded."""

    def __init__(self, work: Path, method: str, cfg: VerifyConfig) -> None:
        self.work, self.method, self.cfg = work, method, cfg
        self._base: dict[str, SessionInputs] = {}
        self._desc: dict[str, dict[int, KeyframeDescription]] = {}
        self._clouds: dict[str, dict[int, CandidateCloud]] = {}
        self._places: dict[str, dict[int, NDArray[np.float32]]] = {}
        self._turned: dict[str, dict[int, Sequence[KeyframeDescription]]] = {}

    def odometry(self, session: str) -> SessionInputs:
        """The session's odometry (and whatever it holds now)."""
        if session not in self._base:
            self._base[session] = load_session_inputs(self.work, session, self.method, [], self.cfg)
            self._desc[session], self._clouds[session], self._places[session] = {}, {}, {}
            self._turned[session] = {}
        base = self._base[session]
        return SessionInputs(
            session,
            base.keyframes,
            base.T_odom_sensor,
            base.path_m,
            self._desc[session],
            self._clouds[session],
            self._places[session],
            self._turned[session],
        )

    def hold(
        self, sa: str, kf_a: NDArray[np.int64], sb: str, kf_b: NDArray[np.int64]
    ) -> tuple[SessionInputs, SessionInputs]:
        """Inputs holding exactly the keyframes of one block."""
        need: dict[str, set[int]] = {sa: set(kf_a.tolist())}
        need.setdefault(sb, set()).update(kf_b.tolist())
        for session, keys in need.items():
            self.odometry(session)
            dropped = False
            stores = (self._desc, self._clouds, self._places, self._turned)
            for store in (kind[session] for kind in stores):
                for k in [k for k in store if k not in keys]:
                    del store[k]
                    dropped = True
            if dropped:
                release_freed_memory()  # else the heap grows block after block
            missing = sorted(keys - set(self._clouds[session]))
            if missing:
                got = load_session_inputs(self.work, session, self.method, missing, self.cfg)
                self._desc[session].update(got.descriptions)
                self._clouds[session].update(got.clouds)
                self._places[session].update(got.places)
                self._turned[session].update(got.turned)
        return self.odometry(sa), self.odometry(sb)


def _accepted_guesses(table: pa.Table) -> list[str]:
    """Initial guess of every accepted row of a verification table."""
    return [
        g
        for g, ok in zip(
            table["initial_guess"].to_pylist(), table["accepted"].to_pylist(), strict=True
        )
        if ok
    ]


def run_verify(
    work: Path,
    sessions: Iterable[str],
    cfg: VerifyConfig,
    method: str,
    progress: Progress | None = None,
    intra_session: bool = False,
    pairs: Iterable[tuple[str, str]] | None = None,
) -> VerifySummary:
    """Verify the candidates of every session pair; reuse pairs whose key is unchanged.

    ``intra_session``: also the pairs ``(s, s)`` (when the candidates stage made them; PCM then
    treats both ends' odometry as independent, an approximation).
    ``pairs``: only these session pairs (of ``sessions``; ``intra_session`` is then ignored),
    e.g. one block of a distributed run.
    """
    start = time.perf_counter()
    names = sorted(set(sessions))
    if pairs is None:
        chosen = list(combinations(names, 2))
        if intra_session:
            chosen = sorted(chosen + [(s, s) for s in names])
    else:
        chosen = sorted({(min(a, b), max(a, b)) for a, b in pairs})
        strangers = sorted({s for pair in chosen for s in pair} - set(names))
        if strangers:
            raise StageError(f"verify: pairs of sessions {strangers} not among {names}")
    summary = VerifySummary(pairs=len(chosen))
    reasons: Counter[str] = Counter()
    guesses: Counter[str] = Counter()
    todo: list[tuple[str, str, pa.Table, str, Path]] = []
    for sa, sb in chosen:
        cpath = candidates_path(work, sa, sb, method)
        if not cpath.exists():
            raise StageError(
                f"{cpath}: no such candidates table; run `gmld merge` (candidates stage) first"
            )
        cands = read_table("candidates", cpath)
        key = pair_key(work, sa, sb, cands, cpath, cfg)
        out = verification_path(work, sa, sb, method)
        if out.exists() and stored_key(out) == key:
            done = read_table("verification", out)
            summary.pairs_reused += 1
            summary.candidates += done.num_rows
            reasons.update(done["reason"].to_pylist())
            guesses.update(_accepted_guesses(done))
            continue
        todo.append((sa, sb, _selected(cands), key, out))
    total = sum(t[2].num_rows for t in todo)
    done_rows = 0
    for sa, sb, sel, key, out in todo:
        held = _Held(work, method, cfg)
        kf_a = np.asarray(sel["keyframe_a"].to_numpy(), np.int64)
        kf_b = np.asarray(sel["keyframe_b"].to_numpy(), np.int64)
        regs: list[Registration] = []
        for lo, hi in _blocks(kf_a, kf_b, sa == sb, cfg.max_loaded_keyframes):
            a, b = held.hold(sa, kf_a[lo:hi], sb, kf_b[lo:hi])  # loading is not registration
            t0 = time.perf_counter()
            regs += register_rows(
                a, b, kf_a[lo:hi], kf_b[lo:hi], cfg, progress, done_rows + lo, total
            )
            summary.seconds_registration += time.perf_counter() - t0
        t0 = time.perf_counter()
        table = verification_table(held.odometry(sa), held.odometry(sb), sel, regs, cfg)
        summary.seconds_registration += time.perf_counter() - t0
        done_rows += sel.num_rows
        write_verification(table, out, key)
        del held
        release_freed_memory()
        summary.pairs_computed += 1
        summary.candidates += table.num_rows
        reasons.update(table["reason"].to_pylist())
        guesses.update(_accepted_guesses(table))
    summary.reasons = {r: reasons.get(r, 0) for r in REASONS}
    summary.accepted = summary.reasons["accepted"]
    summary.accepted_by = {g: guesses.get(g, 0) for g in ("svd", "scan_context", "kiss_matcher")}
    summary.seconds = time.perf_counter() - start
    return summary
