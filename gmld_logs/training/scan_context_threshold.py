"""Calibrate the candidates stage's ``scan_context_threshold`` on simulated training worlds.

For each training world (two simulated sessions, ingested under ``<world>/work``, ground truth
under ``<world>/sim/ground_truth``), every ``every``-th keyframe of each session is matched to
the other session as the candidates stage does it: the ``top_k`` (10) nearest ring keys, then
the smallest full Scan Context distance. A keyframe whose best match lies within 5 m in the
ground truth is a true match, one farther than 20 m a false one (in between: neither). The
recommended threshold is the 95 % quantile of the true best matches' distances, rounded up to
0.05: a selected pair still has to pass verify, so the threshold trades verification time for
recall, and keeps nearly all true matches.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import polars as pl
import pyarrow.parquet as pq
from numpy.typing import NDArray

from gmld_logs.errors import ConfigError
from gmld_logs.stages.scan_contexts import SCAN_CONTEXT, ring_keys
from gmld_logs.tables import points_of

TRUE_M, FALSE_M, TOP_K = 5.0, 20.0, 10
SESSIONS = ("session_0", "session_1")
QUANTILES = (0.05, 0.25, 0.5, 0.75, 0.95)
THRESHOLDS = tuple(round(0.25 + 0.05 * k, 2) for k in range(10))  # 0.25 ... 0.70

F64 = NDArray[np.float64]


def _truth_path(world: Path) -> Path:
    return world / "sim" / "ground_truth" / "ground_truth.parquet"


def session_places(world: Path, session: str, every: int) -> tuple[F64, F64]:
    """Scan Context descriptors and ground-truth positions of every ``every``-th keyframe."""
    path = world / "work" / "keyframes" / f"{session}.parquet"
    if not path.is_file() or not _truth_path(world).is_file():
        raise ConfigError(
            f"{world}: no work/keyframes/{session}.parquet or sim/ground_truth; make the "
            "training worlds with `gmld dataset sim --out DIR`"
        )
    truth = pl.read_parquet(_truth_path(world)).filter(pl.col("session") == session)
    pos = {t: (x, y, z) for t, x, y, z in truth.select("stamp_ns", "x", "y", "z").iter_rows()}
    descs, where = [], []
    for batch in pq.ParquetFile(path).iter_batches(columns=["keyframe", "stamp_ns", "points"]):
        for k, t, pts in zip(
            batch["keyframe"].to_pylist(),
            batch["stamp_ns"].to_pylist(),
            batch["points"],
            strict=True,
        ):
            if k % every == 0 and t in pos:
                descs.append(SCAN_CONTEXT.describe(points_of(pts))[0])
                where.append(pos[t])
    if not descs:
        raise ConfigError(f"{path}: no keyframe with ground truth; check {_truth_path(world)}")
    return np.stack(descs), np.asarray(where)


def best_matches(qd: F64, qp: F64, dd: F64, dp: F64) -> pl.DataFrame:
    """Best Scan Context match of every query among its ring-key top_k, with its true distance."""
    qk, dk = ring_keys(qd), ring_keys(dd)
    near = np.argsort(((qk[:, None] - dk[None]) ** 2).sum(-1), axis=1)[:, :TOP_K]
    qi = np.repeat(np.arange(len(qd)), near.shape[1])
    di = near.reshape(-1)
    dist = SCAN_CONTEXT.paired_distances(qd[qi], dd[di])[0].reshape(len(qd), -1)
    pick = dist.argmin(axis=1)
    best = near[np.arange(len(qd)), pick]
    return pl.DataFrame(
        {
            "sc_distance": dist[np.arange(len(qd)), pick],
            "true_m": np.linalg.norm(qp - dp[best], axis=1),
        }
    )


@dataclass(frozen=True)
class Calibration:
    """Best-match distances of the true and the false matches, and the recommended threshold."""

    queries: int
    true: F64
    false: F64
    recommended: float

    def below(self, threshold: float) -> tuple[int, int]:
        """How many true and how many false best matches lie below ``threshold``."""
        return int((self.true < threshold).sum()), int((self.false < threshold).sum())


def calibrate(data: Path, worlds: list[str], every: int) -> Calibration:
    """Match both ways between the two sessions of every world of ``data``."""
    rows = []
    for name in worlds:
        world = data / name
        (d0, p0), (d1, p1) = (session_places(world, s, every) for s in SESSIONS)
        for qd, qp, dd, dp in ((d0, p0, d1, p1), (d1, p1, d0, p0)):
            rows.append(best_matches(qd, qp, dd, dp))
    found = pl.concat(rows)
    true = found.filter(pl.col("true_m") < TRUE_M)["sc_distance"].to_numpy().astype(np.float64)
    false = found.filter(pl.col("true_m") > FALSE_M)["sc_distance"].to_numpy().astype(np.float64)
    if not len(true):
        raise ConfigError(f"{data}: no true best match among {found.height} queries")
    recommended = float(np.ceil(np.quantile(true, 0.95) / 0.05) * 0.05)
    return Calibration(found.height, true, false, recommended)
