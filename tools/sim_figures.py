"""Figures and scan statistics for docs/simulator.md: a simulated world beside the real BALM data.

Usage: .venv/bin/python tools/sim_figures.py [--data ../shared/data] [--world urban]
Writes docs/img/sim_topview.png and docs/img/scan_compare.png; prints a Markdown table comparing
simulated HDL-64E scans with the real BALM keyframes (points per scan, range histogram, ground
share from one RANSAC plane fit applied identically to both).
"""

from __future__ import annotations

import argparse
from pathlib import Path

import matplotlib as mpl

mpl.use("Agg")
import matplotlib.pyplot as plt
import numpy as np
import open3d as o3d
import polars as pl

from gmld_logs.geometry.voxel import voxel_downsample
from gmld_logs.ingest.session import ingest_log
from gmld_logs.sim.lidar import scan
from gmld_logs.sim.sensors import SENSORS
from gmld_logs.sim.sessions import split_sessions
from gmld_logs.sim.simulate import SimulateOptions, on_ground, sensor_extrinsic, source_trajectory
from gmld_logs.sim.trajectory import resample_by_distance, road_polylines
from gmld_logs.sim.world import build_world

ROOT = Path(__file__).resolve().parents[1]
BINS = [0, 5, 10, 20, 40, 80, 1000]


def height_map(world, res: float = 1.0) -> tuple[np.ndarray, tuple[float, float, float, float]]:
    """Height above ground of the first surface under vertical rays on a grid (a top view)."""
    xmin, ymin, xmax, ymax = world.bounds
    xs, ys = np.arange(xmin, xmax, res), np.arange(ymin, ymax, res)
    gx, gy = np.meshgrid(xs, ys)
    xy = np.stack([gx.ravel(), gy.ravel()], axis=1)
    rays = np.zeros((len(xy), 6), np.float32)
    rays[:, :2] = xy
    rays[:, 2] = 200.0
    rays[:, 5] = -1.0
    t = world.scene.cast_rays(o3d.core.Tensor(rays))["t_hit"].numpy()
    top = 200.0 - t
    above = top - world.ground_height(xy)
    return above.reshape(gy.shape), (xmin, xmax, ymin, ymax)


def ground_share(points: np.ndarray) -> float:
    """Share of points on the dominant plane (RANSAC, 0.15 m), the same estimator for both."""
    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points.astype(np.float64)))
    _, inliers = cloud.segment_plane(0.15, 3, 200)
    return len(inliers) / len(points)


def stats(clouds: list[np.ndarray]) -> dict[str, float]:
    """Points per scan, range histogram shares, ground share, share of points above the sensor."""
    ranges = np.concatenate([np.linalg.norm(c, axis=1) for c in clouds])
    hist = np.histogram(ranges, BINS)[0] / len(ranges)
    out = {
        "points": float(np.mean([len(c) for c in clouds])),
        "ground": float(np.mean([ground_share(c) for c in clouds])),
        "median range": float(np.median(ranges)),
        "above horizon": float(np.mean(np.concatenate([c[:, 2] > 0 for c in clouds]))),
    }
    out.update({f"{a}-{b} m": float(h) for a, b, h in zip(BINS[:-1], BINS[1:], hist, strict=True)})
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", type=Path, default=ROOT.parent / "shared" / "data")
    parser.add_argument("--world", default="urban")
    parser.add_argument("--trajectory", default="kitti00")
    args = parser.parse_args()
    options = SimulateOptions(world=args.world, trajectory=args.trajectory)
    source = source_trajectory(options)
    world = build_world(options.world, road_polylines(source), options.seed)
    plans = split_sessions(source, options.sessions, options.seed, overlap_m=options.overlap_m)

    above, extent = height_map(world)
    fig, ax = plt.subplots(figsize=(9, 8))
    ax.imshow(np.clip(above, 0, 20), origin="lower", extent=extent, cmap="Greys", vmin=0, vmax=20)
    for plan, color in zip(
        plans,
        ["tab:red", "tab:blue", "tab:green", "tab:orange", "tab:purple", "tab:cyan"],
        strict=False,
    ):
        xy = plan.trajectory.T_world_base[:, :2, 3]
        label = f"{plan.name}{' (reversed)' if plan.reversed else ''}"
        ax.plot(xy[:, 0], xy[:, 1], color=color, lw=1.6, label=label, alpha=0.85)
        ax.annotate(
            "",
            xy[min(40, len(xy) - 1)],
            xy[0],
            arrowprops={"arrowstyle": "->", "color": color, "lw": 2},
        )
    ax.set_title(
        f"{options.world} world around the {source.name} drive ({options.sessions} "
        "sessions); grey = height above ground"
    )
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.legend(loc="upper right")
    fig.tight_layout()
    fig.savefig(ROOT / "docs" / "img" / "sim_topview.png", dpi=110)

    # simulated HDL-64E and wide-field OS0-128 scans along session 0, in the sensor frame
    traj = resample_by_distance(plans[0].trajectory, 20.0)
    T = on_ground(world, traj.T_world_base) @ sensor_extrinsic(options.sensor_height_m)
    sims = {
        name: [
            scan(world, T[k], SENSORS[name], np.random.default_rng(k)).xyz for k in range(0, 40, 2)
        ]
        for name in ("hdl64", "os0_128")
    }
    sim = sims["hdl64"]

    work = Path("/tmp/gmld-sim-figures")
    ingest_log(args.data / "balm_realworld" / "session_a.mcap", work)
    real = [
        np.asarray(p, np.float32)
        for p in pl.read_parquet(work / "keyframes" / "session_a.parquet")["points"].to_list()[::4]
    ]

    fig, axes = plt.subplots(1, 2, figsize=(13, 6))
    for ax, cloud, title in (
        (axes[0], sim[0], f"simulated HDL-64E ({len(sim[0])} points)"),
        (axes[1], real[5], f"real BALM keyframe ({len(real[5])} points, 0.15 m voxels)"),
    ):
        lim = 60 if ax is axes[0] else 25
        sel = np.abs(cloud[:, :2]).max(axis=1) < lim
        ax.scatter(
            cloud[sel, 0],
            cloud[sel, 1],
            c=cloud[sel, 2],
            s=0.2,
            cmap="viridis",
            vmin=np.percentile(cloud[sel, 2], 2),
            vmax=np.percentile(cloud[sel, 2], 98),
        )
        ax.set_aspect("equal")
        ax.set_title(title)
        ax.set_xlabel("x (m)")
        ax.set_ylabel("y (m)")
    fig.tight_layout()
    fig.savefig(ROOT / "docs" / "img" / "scan_compare.png", dpi=110)

    rows = {}
    for name, label in (("hdl64", "HDL-64E"), ("os0_128", "OS0-128 (90 deg field)")):
        rows[f"simulated {label}, raw"] = stats(sims[name])
        rows[f"simulated {label}, 0.15 m voxels"] = stats(
            [voxel_downsample(c, 0.15)[0] for c in sims[name]]
        )
    rows["real BALM keyframes (0.15 m voxels)"] = stats(real)
    keys = list(next(iter(rows.values())))
    print("| scans | " + " | ".join(keys) + " |")
    print("|---|" + "---|" * len(keys))
    for name, row in rows.items():
        cells = [f"{row[k]:.0f}" if k == "points" else f"{row[k]:.2f}" for k in keys]
        print(f"| {name} | " + " | ".join(cells) + " |")
    print(f"world: {world.stats()}")


if __name__ == "__main__":
    main()
