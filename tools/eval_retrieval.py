"""How often each candidate prefilter, then the exact GMLD re-ranking, ranks a true match first.

Usage: .venv/bin/python tools/eval_retrieval.py OUT --truth GROUND_TRUTH.parquet [--top-k 10]
OUT is a finished `gmld merge` output (its work/ holds keyframes and gmld descriptors), the
truth the simulator's ground_truth.parquet. A query is a keyframe of one session with a keyframe
of another session within 5 m in the truth. For each query and other session it ranks that
session's keyframes by the inter-scan distance (mean of the s = 256 smallest descriptor
distances) among the keyframes a strategy retrieves: every keyframe (exhaustive), the top_k by
Scan Context ring key (scan_context), the top_k by pooled GeM descriptors (global). Prints, per
strategy, the share of queries whose first-ranked keyframe is a true match, within the top 3,
and whose true match was retrieved at all.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import polars as pl

from gmld_logs.stages.candidates import dense_inter_scan_distance, pool_descriptors, ring_keys
from gmld_logs.stages.describe import descriptors_path, read_descriptions

RADIUS_M = 5.0


def positions(out: Path, truth: Path) -> pl.DataFrame:
    """Ground-truth position of every merged keyframe (matched by session and stamp)."""
    merged = pl.read_parquet(out / "merged_poses.parquet").select(
        ["session", "keyframe", "stamp_ns"]
    )
    gt = pl.read_parquet(truth).select(["session", "stamp_ns", "x", "y", "z"])
    return merged.join(gt, on=["session", "stamp_ns"], how="inner")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("out", type=Path)
    parser.add_argument("--truth", type=Path, required=True)
    parser.add_argument("--top-k", type=int, default=10)
    args = parser.parse_args()
    work = args.out / "work"
    pos = positions(args.out, args.truth)
    sessions = sorted(set(pos["session"].to_list()))
    data = {}
    for s in sessions:
        rows = pos.filter(pl.col("session") == s).sort("keyframe")
        kf = rows["keyframe"].to_numpy().astype(np.int64)
        desc = dict(read_descriptions(descriptors_path(work, s, "gmld")))
        kf = np.array([k for k in kf if k in desc], np.int64)
        xyz = rows.filter(pl.col("keyframe").is_in(kf.tolist()))[["x", "y", "z"]].to_numpy()
        data[s] = {
            "kf": kf,
            "xyz": xyz,
            "desc": [desc[int(k)].descriptors for k in kf],
            "ring": ring_keys(work, s, kf),
            "gem": np.stack([pool_descriptors(desc[int(k)].descriptors, "gem") for k in kf]),
        }
    ranks: dict[str, list[int]] = {"exhaustive": [], "scan_context": [], "global": []}
    for sa in sessions:
        a = data[sa]
        for sb in sessions:
            if sb == sa:
                continue
            b = data[sb]
            dist = np.linalg.norm(a["xyz"][:, None] - b["xyz"][None], axis=2)
            for i in np.flatnonzero(dist.min(axis=1) < RADIUS_M):
                true = dist[i] < RADIUS_M
                score = np.array(
                    [dense_inter_scan_distance(a["desc"][i], g, 256) for g in b["desc"]]
                )
                k = min(args.top_k, len(score))
                retrieved = {
                    "exhaustive": np.arange(len(score)),
                    "scan_context": np.argsort(np.linalg.norm(b["ring"] - a["ring"][i], axis=1))[
                        :k
                    ],
                    "global": np.argsort(np.linalg.norm(b["gem"] - a["gem"][i], axis=1))[:k],
                }
                for name, idx in retrieved.items():
                    order = idx[np.argsort(score[idx], kind="stable")]
                    hits = np.flatnonzero(true[order])
                    ranks[name].append(int(hits[0]) + 1 if len(hits) else 0)  # 0: not retrieved
    print(
        f"| strategy (top_k {args.top_k}) | queries | true match first | in the top 3 | retrieved |"
    )
    print("|---|---|---|---|---|")
    for name, r in ranks.items():
        v = np.array(r)
        print(
            f"| {name} | {len(v)} | {np.mean(v == 1):.1%} | {np.mean((v >= 1) & (v <= 3)):.1%} "
            f"| {np.mean(v >= 1):.1%} |"
        )


if __name__ == "__main__":
    main()
