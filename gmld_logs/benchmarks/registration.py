"""Registration from descriptors alone on the benchmark pairs, and global registrations.

Per pair of :mod:`gmld_logs.benchmarks.registration_data`, a descriptor method (``gmld``, the
learned descriptors, or ``fpfh`` on the same keypoints) is scored with two estimators: ``svd``
(the paper's: SVD on the s best correspondences) and ``svd+clique`` (the maximum clique of
length-consistent correspondences first: the verify stage's coarse pose, still no GICP). A
global registration (``fpfh-ransac``, ``kiss-matcher``) registers the clouds as logged
(estimator ``global``). A pair registers when RE < 5 deg and TE < 2 m.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import polars as pl
import torch

from gmld_logs.baselines.fpfh_ransac import fpfh_ransac
from gmld_logs.baselines.kiss_matcher import kiss_matcher
from gmld_logs.benchmarks.registration_data import add_noise, benchmark_pairs, sample_pairs
from gmld_logs.errors import StageError
from gmld_logs.geometry.se3 import rotation_angle
from gmld_logs.model.pairs import clouds_of, transforms_of
from gmld_logs.model.registration import correspondence_inlier_ratio
from gmld_logs.model.train import registration_errors
from gmld_logs.stages.describe import Describer, KeyframeDescription
from gmld_logs.stages.verify import VerifyConfig, coarse_over_yaws
from gmld_logs.stages.yaw_search import (
    correspondences_per_yaw,
    describe_at_yaws,
    svd_over_yaws,
)
from gmld_logs.tables import atomic_path

RECALL_RE_DEG, RECALL_TE_M = 5.0, 2.0  # a pair registers below both
DESCRIPTORS = ("gmld", "fpfh")
GlobalRegistration = Callable[[np.ndarray, np.ndarray], np.ndarray]


def _fpfh_ransac(source: np.ndarray, target: np.ndarray) -> np.ndarray:
    return fpfh_ransac(source, target)[0]


def _kiss_matcher(source: np.ndarray, target: np.ndarray) -> np.ndarray:
    return kiss_matcher(source, target).T_b_a


#: Global registrations of a source cloud onto a target cloud: ``T_target_source``, NaN failed.
GLOBAL: dict[str, GlobalRegistration] = {
    "fpfh-ransac": _fpfh_ransac,
    "kiss-matcher": _kiss_matcher,
}


def _summary(rows: pl.DataFrame, seconds: float) -> dict[str, float]:
    """Recall, mean TE / RE of the registered pairs, mean inlier ratio: one estimator's rows."""
    ok = rows["registered"].to_numpy()
    re_a, te_a = rows["re_deg"].to_numpy(), rows["te_m"].to_numpy()
    inliers = rows["inlier_ratio"].drop_nulls().to_numpy()
    return {
        "pairs": rows.height,
        "inlier_ratio": float(np.nanmean(inliers)) if len(inliers) else float("nan"),
        "recall": float(ok.mean()) if len(ok) else float("nan"),
        "te": float(te_a[ok].mean()) if ok.any() else float("nan"),
        "re": float(re_a[ok].mean()) if ok.any() else float("nan"),
        "seconds": seconds,
        "seconds_per_pair": seconds / rows.height if rows.height else float("nan"),
    }


def evaluate(
    keyframes: pl.DataFrame,
    describer: Describer,
    max_pairs: int,
    s: int,
    seed: int = 0,
    noise: float = 0.0,
    yaws: int = 1,
    pairs: pl.DataFrame | None = None,
) -> tuple[dict[str, dict[str, float]], pl.DataFrame]:
    """Per estimator its summary, and one row per pair and estimator (``i``, ``j``, their
    sessions, ``distance_m`` between the sensors, ``turn_deg``: the true rotation between
    them, ``estimator``, ``re_deg``, ``te_m``, ``registered``, ``inlier_ratio``, ``yaw_deg``:
    the yaw hypothesis the estimator chose). With ``yaws`` > 1 the source cloud of every pair
    is described at that many yaws (:mod:`gmld_logs.stages.yaw_search`). ``pairs``: the pairs
    to sample from (default :func:`benchmark_pairs`)."""
    pairs = sample_pairs(benchmark_pairs(keyframes) if pairs is None else pairs, max_pairs, seed)
    clouds = clouds_of(keyframes["points"])
    if noise > 0:
        clouds = add_noise(clouds, noise, seed)
    cache: dict[int, list[KeyframeDescription]] = {}
    re, te, re_c, te_c, inliers, chosen, chosen_c = [], [], [], [], [], [], []
    cfg = VerifyConfig(s=s)
    t0 = time.perf_counter()
    for i, j, T_flat in pairs.select("i", "j", "T_j_i").iter_rows():
        if i not in cache or len(cache[i]) < yaws:  # the source at every yaw, the target as is
            cache[i] = describe_at_yaws(describer, clouds[i], yaws)
        if j not in cache:
            cache[j] = describe_at_yaws(describer, clouds[j], 1)
        sources, target = cache[i][:yaws], cache[j][0]
        T_gt = np.asarray(T_flat).reshape(4, 4)
        pairs_h = correspondences_per_yaw(sources, target, s)
        fit = svd_over_yaws(pairs_h)
        r, t = (np.inf, np.inf) if fit.T is None else registration_errors(fit.T, T_gt)
        src, dst = pairs_h[fit.hypothesis]
        inliers.append(
            correspondence_inlier_ratio(
                torch.from_numpy(src), torch.from_numpy(dst), torch.from_numpy(T_gt)
            )
        )
        re.append(r)
        te.append(t)
        chosen.append(fit.hypothesis)
        coarse = coarse_over_yaws(pairs_h, cfg)  # clique-filtered SVD, still no GICP
        r, t = (np.inf, np.inf) if coarse.T is None else registration_errors(coarse.T, T_gt)
        re_c.append(r)
        te_c.append(t)
        chosen_c.append(coarse.hypothesis)
    seconds = time.perf_counter() - t0
    n = pairs.height
    truths = transforms_of(pairs["T_j_i"]) if n else np.zeros((0, 4, 4))
    turns = np.degrees(rotation_angle(truths))
    rows = pl.DataFrame(
        {
            "i": np.tile(pairs["i"].to_numpy(), 2),
            "j": np.tile(pairs["j"].to_numpy(), 2),
            "session_i": pairs["session_i"].to_list() * 2,
            "session_j": pairs["session_j"].to_list() * 2,
            "distance_m": np.tile(pairs["distance"].to_numpy(), 2),
            "turn_deg": np.tile(turns, 2),
            "estimator": ["svd"] * n + ["svd+clique"] * n,
            "re_deg": np.asarray(re + re_c, dtype=np.float64),
            "te_m": np.asarray(te + te_c, dtype=np.float64),
            "inlier_ratio": inliers + [None] * n,
            "yaw_deg": 360.0 / yaws * np.asarray(chosen + chosen_c, dtype=np.float64),
        },
        schema_overrides={"i": pl.Int64, "j": pl.Int64, "inlier_ratio": pl.Float64},
    ).with_columns(registered=(pl.col("re_deg") < RECALL_RE_DEG) & (pl.col("te_m") < RECALL_TE_M))
    summaries = {
        estimator: _summary(rows.filter(pl.col("estimator") == estimator), seconds)
        for estimator in ("svd", "svd+clique")
    }
    return summaries, rows


def evaluate_global(
    keyframes: pl.DataFrame,
    register: GlobalRegistration,
    max_pairs: int,
    seed: int = 0,
    noise: float = 0.0,
    pairs: pl.DataFrame | None = None,
) -> tuple[dict[str, dict[str, float]], pl.DataFrame]:
    """:func:`evaluate` for a global registration of the clouds as logged (estimator
    ``global``; no inlier ratio, yaw 0): cloud i registered onto cloud j, against ``T_j_i``.
    A registration that raises ``StageError`` (too few points) counts as failed."""
    pairs = sample_pairs(benchmark_pairs(keyframes) if pairs is None else pairs, max_pairs, seed)
    clouds = clouds_of(keyframes["points"])
    if noise > 0:
        clouds = add_noise(clouds, noise, seed)
    re, te = [], []
    t0 = time.perf_counter()
    for i, j, T_flat in pairs.select("i", "j", "T_j_i").iter_rows():
        try:
            T = register(clouds[i], clouds[j])
        except StageError:
            T = np.full((4, 4), np.nan)
        r, t = (
            registration_errors(T, np.asarray(T_flat).reshape(4, 4))
            if np.isfinite(T).all()
            else (np.inf, np.inf)
        )
        re.append(r)
        te.append(t)
    seconds = time.perf_counter() - t0
    truths = transforms_of(pairs["T_j_i"]) if pairs.height else np.zeros((0, 4, 4))
    rows = pl.DataFrame(
        {
            "i": pairs["i"].to_numpy(),
            "j": pairs["j"].to_numpy(),
            "session_i": pairs["session_i"].to_list(),
            "session_j": pairs["session_j"].to_list(),
            "distance_m": pairs["distance"].to_numpy(),
            "turn_deg": np.degrees(rotation_angle(truths)),
            "estimator": ["global"] * pairs.height,
            "re_deg": np.asarray(re, dtype=np.float64),
            "te_m": np.asarray(te, dtype=np.float64),
            "inlier_ratio": [None] * pairs.height,
            "yaw_deg": np.zeros(pairs.height),
        },
        schema_overrides={"i": pl.Int64, "j": pl.Int64, "inlier_ratio": pl.Float64},
    ).with_columns(registered=(pl.col("re_deg") < RECALL_RE_DEG) & (pl.col("te_m") < RECALL_TE_M))
    return {"global": _summary(rows, seconds)}, rows


def pair_table(tables: list[pl.DataFrame]) -> pl.DataFrame:
    """The per-pair rows of several runs in one table, keyed by ``data, method, estimator, i,
    j`` first (each run's rows need ``data`` and ``method`` columns)."""
    table = pl.concat(tables)
    first = ["data", "method", "estimator", "i", "j"]
    return table.select(*first, *[c for c in table.columns if c not in first])


def write_pair_rows(rows: pl.DataFrame, path: Path) -> None:
    """The per-pair table as Parquet, written atomically."""
    with atomic_path(path) as tmp:
        rows.write_parquet(tmp)
