"""Calibrate the candidates stage's ``scan_context_threshold`` on the training worlds.

Usage: .venv/bin/python tools/calibrate_scan_context.py [--data data/train] [--every 6]
    [--worlds urban-1 urban-2 suburban-3 forest-4]

For each training world (two simulated sessions, ingested under ``<world>/work``, ground truth
under ``<world>/sim/ground_truth``), every ``--every``-th keyframe of each session is matched to
the other session as the candidates stage does it: the ``top_k`` (10) nearest ring keys, then the
smallest full Scan Context distance. A keyframe whose best match lies within 5 m in the ground
truth is a true match, one farther than 20 m a false one (in between: neither). Prints the
distance quantiles of both and, per threshold, how many true and false best matches fall below
it, and the recommended threshold: the 95 % quantile of the true best matches' distances,
rounded up to 0.05 (a selected pair still has to pass verify, so the threshold trades
verification time for recall, and keeps nearly all true matches). The benchmark worlds (KITTI 00
trajectory, BALM, aliasing) are never read.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import polars as pl
import pyarrow.parquet as pq

from gmld_logs.stages.scan_contexts import SCAN_CONTEXT, ring_keys
from gmld_logs.tables import points_of

TRUE_M, FALSE_M, TOP_K = 5.0, 20.0, 10


def session_places(world: Path, session: str, every: int) -> tuple[np.ndarray, np.ndarray]:
    """Scan Context descriptors and ground-truth positions of every ``every``-th keyframe."""
    truth = pl.read_parquet(world / "sim" / "ground_truth" / "ground_truth.parquet").filter(
        pl.col("session") == session
    )
    pos = {t: (x, y, z) for t, x, y, z in truth.select("stamp_ns", "x", "y", "z").iter_rows()}
    path = world / "work" / "keyframes" / f"{session}.parquet"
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
    return np.stack(descs), np.asarray(where)


def best_matches(qd: np.ndarray, qp: np.ndarray, dd: np.ndarray, dp: np.ndarray) -> pl.DataFrame:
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


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", type=Path, default=Path("data/train"))
    parser.add_argument("--every", type=int, default=6)
    parser.add_argument(
        "--worlds", nargs="+", default=["urban-1", "urban-2", "suburban-3", "forest-4"]
    )
    args = parser.parse_args()
    rows = []
    for name in args.worlds:
        world = args.data / name
        d0, p0 = session_places(world, "session_0", args.every)
        d1, p1 = session_places(world, "session_1", args.every)
        for qd, qp, dd, dp in ((d0, p0, d1, p1), (d1, p1, d0, p0)):
            rows.append(best_matches(qd, qp, dd, dp).with_columns(world=pl.lit(name)))
    found = pl.concat(rows)
    true = found.filter(pl.col("true_m") < TRUE_M)["sc_distance"]
    false = found.filter(pl.col("true_m") > FALSE_M)["sc_distance"]
    print(f"queries {found.height}: true best matches {len(true)}, false {len(false)}")
    for label, values in (("true", true), ("false", false)):
        q = np.quantile(values.to_numpy(), [0.05, 0.25, 0.5, 0.75, 0.95])
        print(f"{label:5s} quantiles 5/25/50/75/95 %: " + " ".join(f"{v:.3f}" for v in q))
    pick = np.ceil(np.quantile(true.to_numpy(), 0.95) / 0.05) * 0.05
    print(f"recommended scan_context_threshold: {pick:.2f}")
    print("| threshold | true below | false below | precision |")
    print("|---|---|---|---|")
    for thr in np.arange(0.25, 0.71, 0.05):
        t, f = int((true < thr).sum()), int((false < thr).sum())
        prec = t / (t + f) if t + f else float("nan")
        share_t, share_f = t / len(true), f / len(false)
        print(f"| {thr:.2f} | {t} ({share_t:.0%}) | {f} ({share_f:.0%}) | {prec:.2f} |")


if __name__ == "__main__":
    main()
