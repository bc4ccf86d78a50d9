"""The coarse GICP gate of verify against the fine-only verdict: the data behind its thresholds.

Usage: .venv/bin/python tools/coarse_gate.py OUT [--max-per-pair 60]
For every session pair of a finished `gmld merge` output OUT (at most --max-per-pair selected
candidates each), registers each candidate twice with the merge's own verify configuration:
fine GICP only (``coarse_voxel: null``), and the coarse GICP alone. Prints the coarse inlier
ratio of the candidates the fine-only path accepts and of those it rejects, and how many the
coarse gate (``coarse_min_inlier_ratio``) would wrongly reject.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import pyarrow.compute as pc

from gmld_logs.geometry.gicp import gicp_align
from gmld_logs.stages.candidates import candidates_path
from gmld_logs.stages.correspondences import best_correspondences
from gmld_logs.stages.verify import (
    VerifyConfig,
    coarse_pose,
    load_session_inputs,
    register_candidate,
)
from gmld_logs.tables import read_table


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("out", type=Path)
    parser.add_argument("--max-per-pair", type=int, default=60)
    args = parser.parse_args()
    work = args.out / "work"
    merged = json.loads((args.out / "config.json").read_text())
    cfg = VerifyConfig(**merged["merge"]["verify"])
    fine_only = cfg.model_copy(update={"coarse_voxel": None})
    method = merged["merge"]["describe"]["method"]
    ratios: dict[bool, list[float]] = {True: [], False: []}
    for path in sorted((work / "candidates").glob(f"*__*-{method}.parquet")):
        sa, sb = path.name.removesuffix(f"-{method}.parquet").split("__")
        table = read_table("candidates", candidates_path(work, sa, sb, method))
        sel = table.filter(pc.equal(table["selected"], True)).slice(0, args.max_per_pair)
        ka, kb = sel["keyframe_a"].to_pylist(), sel["keyframe_b"].to_pylist()
        a = load_session_inputs(work, sa, method, ka, cfg)
        b = load_session_inputs(work, sb, method, kb, cfg)
        for i, j in zip(ka, kb, strict=True):
            da, db, ca, cb = a.descriptions[i], b.descriptions[j], a.clouds[i], b.clouds[j]
            accepted = register_candidate(da, db, ca, cb, fine_only).reason == "accepted"
            T_svd, _ = coarse_pose(*best_correspondences(da, db, cfg.s), cfg)
            if T_svd is None or ca.coarse is None or cb.coarse is None:
                continue
            rough = gicp_align(
                ca.coarse,
                cb.coarse,
                T_svd,
                cfg.coarse_max_correspondence_distance,
                cfg.max_iterations,
                cfg.num_threads,
            )
            ratios[accepted].append(rough.inlier_ratio)
    for accepted, values in ratios.items():
        v = np.array(values)
        label = "accepted by the fine GICP" if accepted else "rejected by the fine GICP"
        if len(v) == 0:
            print(f"{label}: none")
            continue
        print(
            f"{label}: {len(v)} candidates, coarse inlier ratio min {v.min():.2f}, "
            f"median {np.median(v):.2f}, max {v.max():.2f}"
        )
    lost = int(np.sum(np.array(ratios[True]) < cfg.coarse_min_inlier_ratio))
    print(f"accepted ones the gate {cfg.coarse_min_inlier_ratio} would reject: {lost}")


if __name__ == "__main__":
    main()
