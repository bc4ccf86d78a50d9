"""How far a merge's loop closures, and GICP on its scan-matching pairs, lie from the truth.

Usage: .venv/bin/python tools/scan_pair_errors.py OUT --truth TRUTH [--pairs 60] [--voxel 0.5]

OUT is a finished ``gmld merge`` output (``loop_closures.parquet``, ``work/``); TRUTH any ground
truth ``gmld eval`` reads. Prints each loop closure's translation (cm) and rotation (deg) error
against the true relative pose, then, for ``--pairs`` scan-matching factor pairs of the last
round (a fixed random sample), where GICP (``--voxel`` clouds, 1 m correspondences) started at
the true relative pose converges: median error and the median distance between the keyframes.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq

from gmld_logs.geometry.gicp import gicp_align, preprocess
from gmld_logs.geometry.se3 import inverse, rotation_angle
from gmld_logs.stages.evaluate import load_truth
from gmld_logs.tables import matrices_from_column, points_of


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("out", type=Path)
    parser.add_argument("--truth", type=Path, required=True)
    parser.add_argument("--pairs", type=int, default=60)
    parser.add_argument("--voxel", type=float, default=0.5)
    args = parser.parse_args()
    work = args.out / "work"
    lc = pq.read_table(args.out / "loop_closures.parquet")
    names = sorted(set(lc["session_a"].to_pylist()) | set(lc["session_b"].to_pylist()))
    truth = load_truth(args.truth, sessions=names)

    def true_pose(session: str, stamp: int) -> np.ndarray:
        stamps, T = truth[session]
        return T[np.searchsorted(stamps, stamp)]

    T_lc = matrices_from_column(lc["T_a_b"])
    for k in range(lc.num_rows):
        row = {c: lc[c][k].as_py() for c in ("session_a", "stamp_ns_a", "session_b", "stamp_ns_b")}
        gt = inverse(true_pose(row["session_a"], row["stamp_ns_a"])) @ true_pose(
            row["session_b"], row["stamp_ns_b"]
        )
        err = inverse(gt) @ T_lc[k]
        print(
            f"loop closure {k}: {np.linalg.norm(gt[:3, 3]):.2f} m apart, error "
            f"{np.linalg.norm(err[:3, 3]) * 100:.1f} cm, {np.degrees(rotation_angle(err)):.2f} deg"
        )

    factors = pq.read_table(work / "optimize" / "scan_factors.parquet").to_pandas()
    factors = factors[factors["round"] == factors["round"].max()]
    sample = factors.sample(min(args.pairs, len(factors)), random_state=0)
    clouds = {
        s: pq.read_table(
            work / "keyframes" / f"{s}.parquet", columns=["keyframe", "stamp_ns", "points"]
        )
        for s in set(sample["session_a"]) | set(sample["session_b"])
    }

    def keyframe(session: str, k: int) -> tuple[np.ndarray, np.ndarray]:
        table = clouds[session]
        i = table["keyframe"].to_pylist().index(k)
        return points_of(table["points"][i]), true_pose(session, table["stamp_ns"][i].as_py())

    errors, apart = [], []
    for r in sample.itertuples():
        pts_a, T_a = keyframe(r.session_a, int(r.keyframe_a))
        pts_b, T_b = keyframe(r.session_b, int(r.keyframe_b))
        gt = inverse(T_a) @ T_b
        res = gicp_align(preprocess(pts_a, args.voxel), preprocess(pts_b, args.voxel), gt, 1.0)
        errors.append(np.linalg.norm((inverse(gt) @ res.T_target_source)[:3, 3]))
        apart.append(np.linalg.norm(gt[:3, 3]))
    e, d = np.array(errors), np.array(apart)
    near = d < 4.0
    near_cm = np.median(e[near]) * 100 if near.any() else float("nan")
    print(
        f"GICP from the truth on {len(e)} scan-matching pairs ({args.voxel} m voxels): median "
        f"error {np.median(e) * 100:.1f} cm; pairs a median {np.median(d):.1f} m apart; "
        f"within 4 m ({near.sum()}): {near_cm:.1f} cm"
    )


if __name__ == "__main__":
    main()
