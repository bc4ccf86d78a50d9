"""The registration each verify candidate gets (``verify.registration``).

- ``gmld``: :func:`gmld_logs.stages.verify.register_candidate` (the learned descriptors' SVD
  start, and the other ``initial_guesses``, then coarse and fine GICP and the per-candidate
  checks);
- ``kiss-matcher``: KISS-Matcher's global registration of the two keyframe clouds
  (:func:`gmld_logs.baselines.kiss_matcher.kiss_matcher`, on the fine GICP clouds, voxel
  ``verify.voxel``) is the start of the same coarse and fine GICP and the same checks; the row
  has ``initial_guess`` ``kiss_matcher``; its ``correspondences`` and ``T_a_b_svd`` are still
  the learned descriptors' clique SVD, for the record (it does not steer the registration);
- ``both``: the learned path first; a candidate it does not accept is registered again from
  KISS-Matcher's start, and keeps that result when it passes the checks (the learned path's
  ``correspondences`` and ``T_a_b_svd`` stay), else the learned path's result.

The functions here take :func:`~gmld_logs.stages.verify.register_candidate`'s arguments, so
verify calls whichever :func:`backend` returns.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import replace

import numpy as np
from numpy.typing import NDArray

from gmld_logs.baselines.kiss_matcher import kiss_matcher
from gmld_logs.stages.correspondences import best_correspondences
from gmld_logs.stages.describe import KeyframeDescription
from gmld_logs.stages.verify import (
    CandidateCloud,
    Registration,
    VerifyConfig,
    coarse_over_yaws,
    coarse_pose,
    refine,
    register_candidate,
)
from gmld_logs.stages.yaw_search import correspondences_per_yaw

F64 = NDArray[np.float64]
Places = tuple[NDArray[np.floating], NDArray[np.floating]] | None
Backend = Callable[
    [
        KeyframeDescription,
        KeyframeDescription,
        CandidateCloud,
        CandidateCloud,
        VerifyConfig,
        Places,
        Sequence[KeyframeDescription],
    ],
    Registration,
]
GUESS = "kiss_matcher"


def kiss_matcher_start(
    cloud_a: CandidateCloud, cloud_b: CandidateCloud, cfg: VerifyConfig
) -> tuple[F64, int]:
    """KISS-Matcher's ``T_a_b`` (cloud b onto cloud a; identity when it failed) and its final
    inlier count, from the fine GICP clouds."""
    T, inliers, _ = kiss_matcher(cloud_b.fine.points(), cloud_a.fine.points(), cfg.voxel)
    return (T if np.isfinite(T).all() else np.eye(4)), inliers


def descriptor_svd(
    desc_a: KeyframeDescription,
    desc_b: KeyframeDescription,
    cfg: VerifyConfig,
    turned_b: Sequence[KeyframeDescription] = (),
) -> tuple[F64, int]:
    """The learned path's coarse ``T_a_b`` (NaN when too few correspondences) and how many
    correspondences it used, as :func:`~gmld_logs.stages.verify.register_candidate` finds it."""
    if turned_b:
        fit = coarse_over_yaws(correspondences_per_yaw([desc_b, *turned_b], desc_a, cfg.s), cfg)
        T, used = fit.T, fit.support
    else:
        T, used = coarse_pose(*best_correspondences(desc_a, desc_b, cfg.s), cfg)
    return (np.full((4, 4), np.nan) if T is None else T), used


def register_kiss_matcher(
    desc_a: KeyframeDescription,
    desc_b: KeyframeDescription,
    cloud_a: CandidateCloud,
    cloud_b: CandidateCloud,
    cfg: VerifyConfig,
    places: Places = None,
    turned_b: Sequence[KeyframeDescription] = (),
) -> Registration:
    """One candidate from KISS-Matcher's start alone (the descriptions give only the record's
    ``T_svd`` and ``correspondences``)."""
    T_svd, used = descriptor_svd(desc_a, desc_b, cfg, turned_b)
    T_init, _ = kiss_matcher_start(cloud_a, cloud_b, cfg)
    T, error, ratio, info, reason = refine(T_init, cloud_a, cloud_b, cfg)
    return Registration(used, T_svd, GUESS, T, error, ratio, info, reason)


def register_both(
    desc_a: KeyframeDescription,
    desc_b: KeyframeDescription,
    cloud_a: CandidateCloud,
    cloud_b: CandidateCloud,
    cfg: VerifyConfig,
    places: Places = None,
    turned_b: Sequence[KeyframeDescription] = (),
) -> Registration:
    """The learned path; KISS-Matcher's start where it does not accept the candidate."""
    learned = register_candidate(desc_a, desc_b, cloud_a, cloud_b, cfg, places, turned_b)
    if learned.reason == "accepted":
        return learned
    T_init, _ = kiss_matcher_start(cloud_a, cloud_b, cfg)
    T, error, ratio, info, reason = refine(T_init, cloud_a, cloud_b, cfg)
    if reason != "accepted":
        return learned
    return replace(
        learned,
        initial_guess=GUESS,
        T=T,
        gicp_error=error,
        inlier_ratio=ratio,
        information=info,
        reason=reason,
    )


BACKENDS: dict[str, Backend] = {
    "gmld": register_candidate,
    "kiss-matcher": register_kiss_matcher,
    "both": register_both,
}


def backend(name: str) -> Backend:
    """The per-candidate registration ``verify.registration`` names."""
    try:
        return BACKENDS[name]
    except KeyError:
        raise ValueError(
            f"verify.registration {name!r}: choose {', '.join(sorted(BACKENDS))}"
        ) from None
