"""Benchmark ``simulate``: HDL-64E keyframes per second end to end (world, ray casting, writing).

Usage: .venv/bin/python tools/bench_simulate.py [--trajectory kitti00] [--keyframes 60]
"""

from __future__ import annotations

import argparse
import os
import platform
import shutil
import subprocess
import tempfile
import time
from pathlib import Path

from gmld_logs.sim.simulate import SimulateOptions, simulate


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--trajectory", default="kitti00")
    parser.add_argument("--sessions", type=int, default=4)
    parser.add_argument("--keyframes", type=int, default=60, help="per session")
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--format", default="mcap")
    args = parser.parse_args()
    commit = subprocess.run(
        ["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True, check=False
    ).stdout.strip()
    out = Path(tempfile.mkdtemp(prefix="gmld-bench-sim-")) / "sim"
    options = SimulateOptions(
        trajectory=args.trajectory,
        sessions=args.sessions,
        max_keyframes=args.keyframes,
        workers=args.workers,
        format=args.format,
    )  # type: ignore[arg-type]
    t0 = time.perf_counter()
    outputs = simulate(options, out)
    wall = time.perf_counter() - t0
    n = sum(o.clouds for o in outputs)
    pts = sum(o.points for o in outputs) / n
    size = sum(p.stat().st_size for p in out.rglob("*") if p.is_file())
    shutil.rmtree(out.parent)
    print(f"machine: {platform.machine()}, {os.cpu_count()} cores, commit {commit}")
    print(
        "| trajectory | sessions | workers | format | keyframes | wall (s) | keyframes/s | "
        "points/keyframe | MB written |"
    )
    print("|---|---|---|---|---|---|---|---|---|")
    print(
        f"| {args.trajectory} | {args.sessions} | {args.workers} | {args.format} | {n} | "
        f"{wall:.1f} | {n / wall:.1f} | {pts:.0f} | {size / 1e6:.0f} |"
    )


if __name__ == "__main__":
    main()
