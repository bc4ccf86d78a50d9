"""Benchmark the LiDAR simulator: world build time and HDL-64E scans per second.

Usage: .venv/bin/python tools/bench_scan.py [--kind urban] [--scans 50] [--sensor hdl64]
Builds the world around a ~1 km procedural loop road (plus a crossing street), times scans at
poses along the loop (sensor 1.73 m above the road), then times the build for a ~3.7 km street
network in a ~600 m x 550 m box (KITTI-00-like extent).
"""

from __future__ import annotations

import argparse
import math
import os
import time

import numpy as np
from numpy.typing import NDArray

from gmld_logs.sim.lidar import scan
from gmld_logs.sim.sensors import SENSORS
from gmld_logs.sim.world import WORLD_KINDS, World, build_world


def loop_road(n: int = 600) -> NDArray[np.float64]:
    """A closed three-lobed loop of about 1 km."""
    phi = np.linspace(0.0, 2.0 * np.pi, n)
    radius = 155.0 * (1.0 + 0.12 * np.sin(3.0 * phi))
    return np.column_stack([radius * np.cos(phi), radius * np.sin(phi)])


def kitti_like_network() -> list[NDArray[np.float64]]:
    """A serpentine through 5 east-west streets (600 m x 550 m box), gently wavy: ~3.7 km."""
    pts = []
    for k, y in enumerate(np.linspace(0.0, 550.0, 5)):
        x = np.linspace(0.0, 600.0, 121)
        x = x if k % 2 == 0 else x[::-1]
        pts.append(np.column_stack([x, y + 12.0 * np.sin(x / 28.0 + k)]))
    return [np.vstack(pts)]


def length(roads: list[NDArray[np.float64]]) -> float:
    """Total polyline length in metres."""
    return float(sum(np.hypot(*np.diff(r, axis=0).T).sum() for r in roads))


def poses(world: World, road: NDArray[np.float64], count: int) -> list[NDArray[np.float64]]:
    """Sensor poses along ``road``, heading along it, 1.73 m above the ground."""
    out = []
    for i in np.linspace(0, len(road) - 2, count).astype(int):
        d = road[i + 1] - road[i]
        yaw = math.atan2(d[1], d[0])
        T = np.eye(4)
        T[:2, :2] = [[math.cos(yaw), -math.sin(yaw)], [math.sin(yaw), math.cos(yaw)]]
        T[:2, 3] = road[i]
        T[2, 3] = world.ground_height(road[i : i + 1])[0] + 1.73
        out.append(T)
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--kind", default="urban", choices=WORLD_KINDS)
    parser.add_argument("--sensor", default="hdl64", choices=sorted(SENSORS))
    parser.add_argument("--scans", type=int, default=50)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    sensor = SENSORS[args.sensor]
    loop = loop_road()
    cross = np.array([[-200.0, 10.0], [200.0, -10.0]])
    t0 = time.perf_counter()
    world = build_world(args.kind, [loop, cross], args.seed)
    build_s = time.perf_counter() - t0
    rng = np.random.default_rng(args.seed)
    todo = poses(world, loop, args.scans)
    scan(world, todo[0], sensor, rng)  # warm-up
    counts, times = [], []
    for T in todo:
        t = time.perf_counter()
        counts.append(scan(world, T, sensor, rng).n_points)
        times.append(time.perf_counter() - t)
    print(
        f"cpus={os.cpu_count()} kind={args.kind} sensor={sensor.name} "
        f"rays/scan={sensor.beams * sensor.columns}"
    )
    print(
        f"~1 km loop: road {length([loop, cross]):.0f} m, build {build_s:.2f} s, "
        f"{len(world.triangles)} triangles, stats {world.stats()}"
    )
    print(
        f"scan: mean {1e3 * np.mean(times):.1f} ms, median {1e3 * np.median(times):.1f} ms, "
        f"{len(times) / sum(times):.1f} scans/s, points/scan mean {np.mean(counts):.0f} "
        f"(min {min(counts)}, max {max(counts)})"
    )
    net = kitti_like_network()
    t0 = time.perf_counter()
    big = build_world(args.kind, net, args.seed)
    build_s = time.perf_counter() - t0
    span = np.ptp(np.vstack(net), axis=0)
    print(
        f"~3.7 km network: road {length(net):.0f} m, box {span[0]:.0f} x {span[1]:.0f} m, "
        f"build {build_s:.2f} s, {len(big.triangles)} triangles"
    )


if __name__ == "__main__":
    main()
