"""Why descriptor-only registration fails: keypoint repeatability against descriptor precision.

Usage: .venv/bin/python tools/descriptor_diagnostics.py [--model PATH] [--sim data/val ...]
       [--balm DIR] [--max-pairs 30] [--level none|truth] [--features descriptors|backbone]
       [--by range|variation|turn] [--gap D]
Takes `gmld eval registration`'s pairs (within 5 m, the same sample) and prints per data set,
as a Markdown table: keypoints per cloud; repeatability (share of the first cloud's keypoints
with a keypoint of the second within 0.6 m under the true pose); precision (of those, the share
whose descriptor nearest neighbour lies within 0.6 m of the true position); mutual nearest
neighbours per pair and their precision; the inlier ratio of the s = 256 best; the share of
keypoints more than 1 m above the sensor and of ceiling points (0.3 m voxels more than 1 m
above the sensor on a surface within 25 deg of horizontal, from 20-neighbour normals); and the same
repeatability and precision for a "self pair": each cloud against a random half of its own
points turned by a random yaw and shifted 2 m, which keeps the scene and changes only the
sampling and the frame. `--level truth` turns every cloud into the ground truth's world
orientation before describing (no relative rotation is left, nor any sensor tilt);
`--features backbone` matches the keypoint features before the geometric transformer.
`--by` prints instead, per data set and band, the share of the repeatable keypoints in the band,
their precision and the median distance from a keypoint's true position to its descriptor
nearest neighbour: bands of the keypoint's range from its sensor (m), of the surface variation
of its 20 nearest 0.3 m voxels (smallest covariance eigenvalue over their sum: 0 on a plane,
1/3 for scattered points such as foliage), or of the pair's relative rotation (deg).
`--gap D` takes, instead of the benchmark pairs, pairs of keyframes D apart in one session
(sampled the same way): scans taken seconds apart, against revisits.
"""

from __future__ import annotations

import argparse
from collections.abc import Iterator
from itertools import pairwise
from pathlib import Path

import numpy as np
import polars as pl
import torch
from data_options import add_data_options
from scipy.spatial import cKDTree
from torch.nn import functional

from gmld_logs.benchmarks.registration_data import benchmark_pairs, data_sets, sample_pairs
from gmld_logs.geometry.se3 import transform_points
from gmld_logs.geometry.voxel import voxel_downsample
from gmld_logs.model.describer import GmldDescriber
from gmld_logs.model.match_quality import keypoint_outcomes, match_quality
from gmld_logs.model.pairs import clouds_of, crop_cloud, transforms_of
from gmld_logs.model.registration import correspondence_inlier_ratio, top_correspondences

RADIUS = 0.6
ABOVE = 1.0  # m above the sensor: overhead structure
BANDS = {  # --by: band edges
    "range": [0.0, 5.0, 10.0, 20.0, 40.0],
    "variation": [0.0, 0.002, 0.02, 0.05, 0.34],
    "turn": [0.0, 30.0, 90.0, 150.0, 180.0],
}


def local_eigen(voxels: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Ascending eigenvalues and eigenvectors of each voxel's 20 nearest voxels' scatter."""
    _, idx = cKDTree(voxels).query(voxels, 20)
    local = voxels[idx] - voxels[idx].mean(axis=1, keepdims=True)
    values, vectors = np.linalg.eigh(np.einsum("nki,nkj->nij", local, local))
    return values, vectors


def surface_variation(points: np.ndarray, at: np.ndarray) -> np.ndarray:
    """Surface variation (smallest eigenvalue over the sum) of the 0.3 m voxel nearest each of
    ``at``, from its 20 nearest voxels."""
    voxels = voxel_downsample(np.asarray(points, np.float32), 0.3)[0].astype(np.float64)
    values, _ = local_eigen(voxels)
    _, nearest = cKDTree(voxels).query(at)
    return values[nearest, 0] / np.maximum(values[nearest].sum(1), 1e-12)


def turn_deg(T: np.ndarray) -> float:
    """Rotation angle of a rigid transform, in degrees."""
    return float(np.degrees(np.arccos(np.clip((np.trace(T[:3, :3]) - 1.0) / 2.0, -1.0, 1.0))))


def banded(values: np.ndarray, outcomes: np.ndarray, edges: list[float]) -> list[tuple]:
    """Per band ``[lo, hi)`` (the last one closed): share of the rows, precision, median error.

    ``outcomes`` rows are ``(correct, error)`` of repeatable keypoints only.
    """
    rows = []
    for n, (lo, hi) in enumerate(pairwise(edges)):
        last = n == len(edges) - 2
        m = (values >= lo) & ((values <= hi) if last else (values < hi))
        share = float(m.mean()) if len(m) else float("nan")
        precision = float(outcomes[m, 0].mean()) if m.any() else float("nan")
        error = float(np.median(outcomes[m, 1])) if m.any() else float("nan")
        rows.append((lo, hi, share, precision, error))
    return rows


def ceiling_share(points: np.ndarray, crop_radius: float | None) -> float:
    """Share of a cloud's 0.3 m voxels above the sensor on near-horizontal surfaces."""
    voxels = voxel_downsample(np.asarray(points, np.float32), 0.3)[0]
    if crop_radius:
        voxels = crop_cloud(voxels, None, crop_radius)
    if len(voxels) < 20:
        return float("nan")
    _, vectors = local_eigen(voxels)
    vertical_normal = np.abs(vectors[:, 2, 0]) > np.cos(np.radians(25.0))
    return float(np.mean(vertical_normal & (voxels[:, 2] > ABOVE)))


class Features:
    """Keypoints and descriptors (or backbone features) of clouds, in each cloud's own frame."""

    def __init__(self, describer: GmldDescriber, backbone: bool) -> None:
        self.describer, self.backbone = describer, backbone

    @torch.no_grad()
    def __call__(
        self, points: np.ndarray, R: np.ndarray | None = None
    ) -> tuple[np.ndarray, np.ndarray]:
        """``(keypoints, features)``; with ``R`` the model sees the cloud turned by ``R``."""
        if R is not None:
            points = (points @ R.T).astype(np.float32)
        if self.backbone:
            model = self.describer.model
            radius = self.describer.crop_radius
            pyramid = model.prepare(crop_cloud(points, None, radius) if radius else points)
            feats = torch.ones((pyramid.points[0].shape[0], 1))
            kp = model.keypoints(model.backbone(feats, pyramid))
            keypoints = kp.points.numpy()
            features = functional.normalize(kp.feats, dim=1).numpy()
        else:
            out = self.describer.describe(points)
            keypoints, features = out.keypoints, out.descriptors
        if R is not None:
            keypoints = keypoints @ R  # back into the cloud's own frame
        return keypoints.astype(np.float64), features


def best_inlier_ratio(
    kp_a: np.ndarray, f_a: np.ndarray, kp_b: np.ndarray, f_b: np.ndarray, T_b_a: np.ndarray
) -> float:
    """Inlier ratio (0.6 m) of the 256 smallest descriptor distances."""
    ia, ib, _ = top_correspondences(torch.from_numpy(f_a), torch.from_numpy(f_b), 256)
    src, dst = torch.from_numpy(kp_a)[ia], torch.from_numpy(kp_b)[ib]
    return correspondence_inlier_ratio(src, dst, torch.from_numpy(T_b_a), RADIUS)


Described = tuple[np.ndarray, np.ndarray]


def self_pair_described(
    features: Features, points: np.ndarray, rng: np.random.Generator
) -> tuple[np.ndarray, Described, Described]:
    """``(T_b_a, a, b)``: a cloud and a random half of it turned by a random yaw, shifted 2 m."""
    yaw = rng.uniform(-np.pi, np.pi)
    T = np.eye(4)
    T[:2, :2] = [[np.cos(yaw), -np.sin(yaw)], [np.sin(yaw), np.cos(yaw)]]
    T[:2, 3] = 2.0 * np.array([np.cos(yaw), np.sin(yaw)])
    half = points[rng.random(len(points)) < 0.5]
    return T, features(points), features(transform_points(T, half).astype(np.float32))


def self_pair(
    features: Features, points: np.ndarray, rng: np.random.Generator
) -> tuple[float, float]:
    """Repeatability and precision of a cloud against a yawed, shifted random half of itself."""
    T, (kp_a, f_a), (kp_b, f_b) = self_pair_described(features, points, rng)
    q = match_quality(kp_a, f_a, kp_b, f_b, T, RADIUS)
    return q.repeatability, q.precision


def sequential_pairs(keyframes: pl.DataFrame, gap: int) -> pl.DataFrame:
    """``i, j, T_j_i`` of every keyframe ``i`` and the one ``gap`` later in its session."""
    T = transforms_of(keyframes["T_world_sensor"])
    order = keyframes.with_row_index("row").sort("session", "stamp_ns")
    rows = order["row"].to_numpy().astype(np.int64)
    sessions = order["session"].to_numpy()
    same = sessions[gap:] == sessions[:-gap]
    i, j = rows[:-gap][same], rows[gap:][same]
    T_j_i = np.linalg.inv(T[j]) @ T[i]
    return pl.DataFrame(
        {"i": i, "j": j, "T_j_i": T_j_i.reshape(-1, 16)},
        schema={"i": pl.Int64, "j": pl.Int64, "T_j_i": pl.Array(pl.Float64, 16)},
    )


def described_pairs(
    keyframes: pl.DataFrame, features: Features, max_pairs: int, level: bool, gap: int = 0
) -> Iterator[tuple[int, int, np.ndarray, Described, Described]]:
    """``(i, j, T_j_i, (keypoints, features) of i, ... of j)`` for the data set's sampled
    pairs; each keyframe is described once."""
    T_world = transforms_of(keyframes["T_world_sensor"])
    candidates = sequential_pairs(keyframes, gap) if gap else benchmark_pairs(keyframes)
    pairs = sample_pairs(candidates, max_pairs)
    clouds = clouds_of(keyframes["points"])
    cache: dict[int, Described] = {}
    for i, j, T_flat in pairs.select("i", "j", "T_j_i").iter_rows():
        for k in (i, j):
            if k not in cache:
                cache[k] = features(clouds[k], T_world[k][:3, :3] if level else None)
        yield i, j, np.asarray(T_flat).reshape(4, 4), cache[i], cache[j]


def diagnose(
    keyframes: pl.DataFrame,
    features: Features,
    max_pairs: int,
    level: bool,
    crop_radius: float | None,
    gap: int = 0,
) -> dict[str, float]:
    """Mean figures over the data set's sampled pairs."""
    clouds = clouds_of(keyframes["points"])
    described: dict[int, Described] = {}
    rng = np.random.default_rng(0)
    rows, selfs = [], []
    pairs = described_pairs(keyframes, features, max_pairs, level, gap)
    for i, j, T, (kp_a, f_a), (kp_b, f_b) in pairs:
        described[i], described[j] = (kp_a, f_a), (kp_b, f_b)
        q = match_quality(kp_a, f_a, kp_b, f_b, T, RADIUS)
        inliers = best_inlier_ratio(kp_a, f_a, kp_b, f_b, T)
        rows.append(
            (len(kp_a), q.repeatability, q.precision, q.mutual, q.mutual_precision, inliers)
        )
    high = [float(np.mean(kp[:, 2] > ABOVE)) for kp, _ in described.values()]
    for k in sorted(described)[:: max(1, len(described) // 8)]:
        selfs.append((*self_pair(features, clouds[k], rng), ceiling_share(clouds[k], crop_radius)))
    r, s = np.asarray(rows, float), np.asarray(selfs, float)
    names = ["keypoints", "repeatability", "precision", "mutual", "mutual_precision", "inliers"]
    out = {n: float(np.nanmean(r[:, c])) for c, n in enumerate(names)}
    out |= {"pairs": len(r), "self_repeatability": float(s[:, 0].mean())}
    out |= {"self_precision": float(np.nanmean(s[:, 1])), "ceiling": float(np.nanmean(s[:, 2]))}
    out |= {"high": float(np.mean(high))}
    return out


def band_values(by: str, points: np.ndarray, keypoints: np.ndarray, T: np.ndarray) -> np.ndarray:
    """What ``--by`` bands each keypoint by: its range, its surface variation, the pair's turn."""
    if by == "range":
        return np.linalg.norm(keypoints, axis=1)
    if by == "variation":
        return surface_variation(points, keypoints)
    return np.full(len(keypoints), turn_deg(T))


def keypoint_bands(
    keyframes: pl.DataFrame, features: Features, max_pairs: int, level: bool, by: str, gap: int = 0
) -> tuple[list[tuple], list[tuple]]:
    """:func:`banded` rows of the repeatable keypoints of the first cloud of every pair, and of
    the self pairs of every 8th of the described keyframes (as in :func:`diagnose`)."""
    clouds = clouds_of(keyframes["points"])
    rows: dict[str, tuple[list, list]] = {"pairs": ([], []), "self": ([], [])}

    def add(kind: str, i: int, T: np.ndarray, a: Described, b: Described) -> None:
        k = keypoint_outcomes(a[0], a[1], b[0], b[1], T, RADIUS)
        rows[kind][0].append(band_values(by, clouds[i], a[0], T)[k.repeatable])
        rows[kind][1].append(np.column_stack([k.correct, k.error])[k.repeatable])

    described = set()
    for i, j, T, a, b in described_pairs(keyframes, features, max_pairs, level, gap):
        described |= {i, j}
        add("pairs", i, T, a, b)
    rng = np.random.default_rng(0)
    for k in sorted(described)[:: max(1, len(described) // 8)]:
        add("self", k, *self_pair_described(features, clouds[k], rng))
    pairs, own = (banded(np.concatenate(v), np.concatenate(o), BANDS[by]) for v, o in rows.values())
    return pairs, own


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--model", type=Path, default=None)
    add_data_options(parser, max_pairs=30)
    parser.add_argument("--crop-radius", type=float, default=40.0)
    parser.add_argument("--level", choices=["none", "truth"], default="none")
    parser.add_argument("--features", choices=["descriptors", "backbone"], default="descriptors")
    parser.add_argument("--by", choices=sorted(BANDS), default=None)
    parser.add_argument("--gap", type=int, default=0, help="pairs D keyframes apart")
    args = parser.parse_args()
    describer = GmldDescriber(args.model, crop_radius=args.crop_radius or None)
    features = Features(describer, backbone=args.features == "backbone")
    sets = data_sets(args.sim, args.balm if args.balm.is_dir() else None)
    if args.by:
        print(
            f"| data | {args.by} band | share of repeatable keypoints | precision "
            "| median error of the nearest neighbour (m) | self pair: share / precision |"
        )
        print("|---|---|---|---|---|---|")
        for name, keyframes in sets:
            bands, selfs = keypoint_bands(
                keyframes, features, args.max_pairs, args.level == "truth", args.by, args.gap
            )
            for (lo, hi, share, precision, error), own in zip(bands, selfs, strict=True):
                print(
                    f"| {name} | {lo:g}-{hi:g} | {share:.2f} | {precision:.3f} | {error:.2f} "
                    f"| {own[2]:.2f} / {own[3]:.3f} |",
                    flush=True,
                )
        return
    print(
        "| data | pairs | keypoints | repeatability | precision | mutual matches "
        "| mutual precision | inlier ratio of the 256 best | keypoints > 1 m above the sensor "
        "| ceiling points | self-pair repeatability | self-pair precision |"
    )
    print("|---|---|---|---|---|---|---|---|---|---|---|---|")
    for name, keyframes in sets:
        level, crop = args.level == "truth", args.crop_radius or None
        r = diagnose(keyframes, features, args.max_pairs, level, crop, args.gap)
        print(
            f"| {name} | {r['pairs']} | {r['keypoints']:.0f} | {r['repeatability']:.3f} "
            f"| {r['precision']:.3f} | {r['mutual']:.0f} | {r['mutual_precision']:.3f} "
            f"| {r['inliers']:.3f} | {r['high']:.3f} | {r['ceiling']:.3f} "
            f"| {r['self_repeatability']:.3f} | {r['self_precision']:.3f} |",
            flush=True,
        )


if __name__ == "__main__":
    main()
