"""How far apart the circle loss's positive keypoint pairs lie, for a range of patch radii.

Usage: .venv/bin/python tools/positive_geometry.py WEIGHTS [--val data/val/urban-101]
    [--pairs 3] [--radii 2.4 1.2 0.6]
For a few held-out pairs within 5 m (fixed seed), runs the model on both clouds and, per patch
radius r, finds the positives as training does (keypoint patches overlapping >= 10 %, points
within 0.3 m): their number, the anchors that have one, the median and 90th-percentile distance
between the two keypoints of a positive under the true pose, and positives per anchor.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import torch

from gmld_logs.model.describer import GmldDescriber
from gmld_logs.model.losses import keypoint_patch_overlap, transform
from gmld_logs.model.train import load_pairs

ROOT = Path(__file__).resolve().parents[1]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("weights", type=Path)
    parser.add_argument("--val", type=Path, default=ROOT / "data" / "val" / "urban-101")
    parser.add_argument("--pairs", type=int, default=3)
    parser.add_argument("--radii", type=float, nargs="+", default=[2.4, 1.2, 0.6])
    args = parser.parse_args()
    model = GmldDescriber(args.weights).model
    data = load_pairs([args.val], evaluation=True, max_distance=5.0, min_overlap=0.0)
    print(
        "| pair | r (m) | positives | anchors with one | median distance (m) | 90 % (m) "
        "| per anchor |"
    )
    print("|---|---|---|---|---|---|---|")
    with torch.no_grad():
        rows = data.pairs.sample(min(args.pairs, data.pairs.height), seed=1)
        for n, (i, j, T_flat) in enumerate(rows.iter_rows()):
            a = model(model.prepare(data.clouds[i]))
            b = model(model.prepare(data.clouds[j]))
            T = torch.tensor(np.asarray(T_flat).reshape(4, 4), dtype=a.keypoints.dtype)
            dist = torch.cdist(transform(T, a.keypoints), b.keypoints)
            for r in args.radii:
                overlap = keypoint_patch_overlap(
                    a.keypoints, a.dense_points, b.keypoints, b.dense_points, T, r, 0.3
                )
                pos = overlap >= 0.1
                anchors = pos.any(dim=1)
                if not bool(anchors.any()):
                    print(f"| {n} | {r} | 0 | 0/{len(pos)} | - | - | - |")
                    continue
                d = dist[pos]
                print(
                    f"| {n} | {r} | {int(pos.sum())} | {int(anchors.sum())}/{len(pos)} | "
                    f"{float(d.median()):.2f} | {float(d.quantile(0.9)):.2f} | "
                    f"{float(pos.sum(dim=1)[anchors].float().mean()):.1f} |"
                )


if __name__ == "__main__":
    main()
