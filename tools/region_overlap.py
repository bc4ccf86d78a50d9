"""How much of a held-out root's scenery its training root saw: the surface overlap of two roots.

Usage: .venv/bin/python tools/region_overlap.py TRAIN_ROOT HELD_OUT_ROOT [--crop-radius 40]
Both roots hold scans of one world frame (e.g. two regions of one log, from
`tools/make_log_training_data.py`). Every scan is cropped to the radius, moved into the world by
its ground truth and voxelised at 0.3 m. Prints the share of the held-out scans' voxels within
0.5 m of any training scan's voxel (median and 10th / 90th percentile over the held-out scans),
and the distance from each held-out sensor to the nearest training sensor (median and minimum).
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree

from gmld_logs.geometry.se3 import transform_points
from gmld_logs.geometry.voxel import voxel_downsample
from gmld_logs.model.data_roots import root_keyframes
from gmld_logs.model.pairs import clouds_of, crop_cloud, transforms_of


def world_voxels(root: Path, crop_radius: float) -> tuple[list[np.ndarray], np.ndarray]:
    """Per scan of the root: its 0.3 m voxels in the world frame; and the sensor positions."""
    keyframes = root_keyframes(root)
    T = transforms_of(keyframes["T_world_sensor"])
    clouds = clouds_of(keyframes["points"])
    scans = [
        voxel_downsample(transform_points(T[k], crop_cloud(c, None, crop_radius)), 0.3)[0]
        for k, c in enumerate(clouds)
    ]
    return scans, T[:, :3, 3]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("train", type=Path)
    parser.add_argument("held_out", type=Path)
    parser.add_argument("--crop-radius", type=float, default=40.0)
    args = parser.parse_args()
    seen_scans, seen_at = world_voxels(args.train, args.crop_radius)
    tree = cKDTree(voxel_downsample(np.concatenate(seen_scans), 0.3)[0])
    scans, at = world_voxels(args.held_out, args.crop_radius)
    shares = [
        float(np.isfinite(tree.query(s, k=1, distance_upper_bound=0.5)[0]).mean()) for s in scans
    ]
    gap = cKDTree(seen_at).query(at, k=1)[0]
    p10, p50, p90 = np.percentile(shares, [10, 50, 90])
    print(
        "| held-out scans | seen share median | p10 | p90 "
        "| nearest training sensor median (m) | min (m) |"
    )
    print("|---|---|---|---|---|---|")
    print(
        f"| {len(scans)} | {p50:.3f} | {p10:.3f} | {p90:.3f} "
        f"| {np.median(gap):.2f} | {gap.min():.2f} |"
    )


if __name__ == "__main__":
    main()
