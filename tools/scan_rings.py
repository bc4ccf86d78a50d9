"""How many beams a log's sensor has: the rings in the elevation angles of its far points.

Usage: .venv/bin/python tools/scan_rings.py [--sim ROOT ...] [--balm DIR] [--min-range 12]
       [--max-range 30] [--keyframes K ...]
A spinning LiDAR's points lie on one cone per beam, so in the sensor frame their elevation
angles cluster on the beams' elevations. Far points are used (a voxelised cloud blurs near
ones). Per data set: the number of rings (histogram peaks, 0.1 deg bins, summed over every
keyframe), their median spacing (deg) and the elevation span they cover. A cloud voxelised
coarser than the ring spacing at that range shows no rings (the simulated training data, at
0.3 m, blur rings 0.7 deg apart beyond 20 m), and so do the points of a keyframe taken in
motion if they were gathered over several sweeps or moved by de-skewing. `--keyframes` prints
one row per keyframe (row indices) instead of one per data set.
"""

from __future__ import annotations

import argparse

import numpy as np
from data_options import add_data_options
from scipy.signal import find_peaks

from gmld_logs.benchmarks.registration_data import data_sets
from gmld_logs.model.pairs import clouds_of

BIN_DEG = 0.1


def elevation_histogram(
    clouds: list[np.ndarray], min_range: float, max_range: float
) -> tuple[np.ndarray, np.ndarray]:
    """Counts and bin centres (deg) of the elevations of points between the two ranges."""
    edges = np.arange(-90.0, 90.0 + BIN_DEG, BIN_DEG)
    counts = np.zeros(len(edges) - 1)
    for cloud in clouds:
        p = np.asarray(cloud, np.float64)
        r = np.linalg.norm(p, axis=1)
        far = (r >= min_range) & (r < max_range)
        counts += np.histogram(np.degrees(np.arcsin(p[far, 2] / r[far])), edges)[0]
    return counts, 0.5 * (edges[1:] + edges[:-1])


def rings(counts: np.ndarray, centres: np.ndarray) -> np.ndarray:
    """Elevations (deg) of the histogram's peaks: at least 0.3 deg apart, each standing out by
    a tenth of the median non-empty bin's count."""
    floor = np.median(counts[counts > 0]) if (counts > 0).any() else 0.0
    peaks, _ = find_peaks(counts, distance=int(0.3 / BIN_DEG), prominence=max(0.1 * floor, 1.0))
    return centres[peaks]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    add_data_options(parser, max_pairs=0)
    parser.add_argument("--min-range", type=float, default=12.0)
    parser.add_argument("--max-range", type=float, default=30.0)
    parser.add_argument("--keyframes", type=int, nargs="*", default=None)
    args = parser.parse_args()
    print("| data | keyframes | far points | rings | median spacing (deg) | span (deg) |")
    print("|---|---|---|---|---|---|")
    for name, keyframes in data_sets(args.sim, args.balm if args.balm.is_dir() else None):
        clouds = clouds_of(keyframes["points"])
        sessions = keyframes["session"].to_list()
        groups = (
            [(f"{name}, {sessions[k]} row {k}", [clouds[k]]) for k in args.keyframes]
            if args.keyframes
            else [(name, clouds)]
        )
        for label, group in groups:
            counts, centres = elevation_histogram(group, args.min_range, args.max_range)
            found = rings(counts, centres)
            spacing = float(np.median(np.diff(found))) if len(found) > 1 else float("nan")
            span = f"{found.min():.1f} to {found.max():.1f}" if len(found) else "-"
            print(
                f"| {label} | {len(group)} | {int(counts.sum())} | {len(found)} "
                f"| {spacing:.2f} | {span} |",
                flush=True,
            )


if __name__ == "__main__":
    main()
