"""How hard the registration benchmark's pairs are: distance, heading change and cloud overlap.

Usage: .venv/bin/python tools/pair_difficulty.py [--sim data/val ...] [--balm DIR] [--max-pairs 30]
Takes the same pairs as `tools/eval_registration.py` (within 5 m, the same sample) and prints per
data set the median distance between the sensors, the median heading change, the share turned by
more than 90 deg, the median and 10th percentile of the cloud overlap (share of the first cloud's
0.3 m voxels within 0.5 m of the second's under the true pose, both cropped to 40 m) and the
share of inter-session pairs, as a Markdown table.
"""

from __future__ import annotations

import argparse

import numpy as np
from eval_registration import add_data_options, benchmark_pairs, data_sets, sample_pairs
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

from gmld_logs.geometry.voxel import voxel_downsample
from gmld_logs.model.pairs import clouds_of, crop_cloud, transforms_of


def overlap(a: np.ndarray, b: np.ndarray, T_b_a: np.ndarray) -> float:
    """Share of ``a``'s points within 0.5 m of ``b`` after moving them by ``T_b_a``."""
    moved = a @ T_b_a[:3, :3].T + T_b_a[:3, 3]
    dist, _ = cKDTree(b).query(moved, k=1, distance_upper_bound=0.5)
    return float(np.isfinite(dist).mean())


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    add_data_options(parser, max_pairs=30)
    args = parser.parse_args()
    print(
        "| data | pairs within 5 m | sampled | distance (m) | heading change (deg) "
        "| turned > 90 deg | overlap median | overlap p10 | inter-session |"
    )
    print("|---|---|---|---|---|---|---|---|---|")
    for name, keyframes in data_sets(args.sim, args.balm if args.balm.is_dir() else None):
        sessions = keyframes["session"].to_numpy()
        pairs = benchmark_pairs(keyframes)
        total = pairs.height
        pairs = sample_pairs(pairs, args.max_pairs)
        clouds = clouds_of(keyframes["points"])
        i, j = pairs["i"].to_numpy(), pairs["j"].to_numpy()
        T = transforms_of(pairs["T_j_i"])
        vox = {
            k: voxel_downsample(crop_cloud(clouds[k], None, 40.0), 0.3)[0]
            for k in np.unique(np.r_[i, j])
        }
        heading = np.abs(Rotation.from_matrix(T[:, :3, :3]).as_euler("zyx", degrees=True)[:, 0])
        shares = np.array([overlap(vox[a], vox[b], t) for a, b, t in zip(i, j, T, strict=True)])
        print(
            f"| {name} | {total} | {len(i)} | {np.median(np.linalg.norm(T[:, :3, 3], axis=1)):.2f} "
            f"| {np.median(heading):.0f} | {np.mean(heading > 90):.2f} | {np.median(shares):.2f} "
            f"| {np.percentile(shares, 10):.2f} | {np.mean(sessions[i] != sessions[j]):.2f} |"
        )


if __name__ == "__main__":
    main()
