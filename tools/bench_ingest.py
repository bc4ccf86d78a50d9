"""Benchmark ingest on the real BALM sessions: keyframes/s and MB/s of cloud data.

Usage: .venv/bin/python tools/bench_ingest.py [--repeat 5] [--data ../shared/data]
Runs on one core (numpy/BLAS threads pinned to 1) and prints a Markdown table row per session.
"""

from __future__ import annotations

import os

for var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(var, "1")

import argparse  # noqa: E402
import platform  # noqa: E402
import shutil  # noqa: E402
import subprocess  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

from gmld_logs.ingest.session import ingest_log, table_path  # noqa: E402
from gmld_logs.io.formats import open_log  # noqa: E402
from gmld_logs.io.ros_poses import CLOUD_TYPE  # noqa: E402


def cloud_bytes(path: Path) -> tuple[int, int]:
    """(serialised bytes of all PointCloud2 messages, file or directory size on disk)."""
    with open_log(path) as log:
        topics = [t.name for t in log.info().topics if t.msgtype == CLOUD_TYPE]
        total = sum(len(m.data) for m in log.messages(topics))
    disk = sum(p.stat().st_size for p in path.rglob("*")) if path.is_dir() else path.stat().st_size
    return total, disk


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeat", type=int, default=5)
    parser.add_argument(
        "--data", type=Path, default=Path(__file__).resolve().parents[1].parent / "shared" / "data"
    )
    args = parser.parse_args()
    if hasattr(os, "sched_setaffinity"):
        os.sched_setaffinity(0, {sorted(os.sched_getaffinity(0))[0]})
    balm = args.data / "balm_realworld"
    logs = [balm / "session_a.mcap", balm / "session_b"]
    commit = subprocess.run(
        ["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True, check=False
    ).stdout.strip()
    print(
        f"machine: {platform.machine()}, {os.cpu_count()} cores, python "
        f"{platform.python_version()}, commit {commit}, 1 core pinned, best of {args.repeat}"
    )
    columns = [
        "session",
        "format",
        "keyframes",
        "cloud data (MB)",
        "on disk (MB)",
        "time (s)",
        "keyframes/s",
        "MB/s cloud data",
        "Parquet out (MB)",
    ]
    print("| " + " | ".join(columns) + " |")
    print("|" + "---|" * len(columns))
    for path in logs:
        data, disk = cloud_bytes(path)
        best = float("inf")
        for _ in range(args.repeat):
            work = Path(tempfile.mkdtemp(prefix="gmld-bench-"))
            t0 = time.perf_counter()
            result = ingest_log(path, work)
            best = min(best, time.perf_counter() - t0)
            out = table_path(work, "keyframes", result.session).stat().st_size
            shutil.rmtree(work)
        n = result.counts.keyframes
        print(
            f"| {result.session} | {result.format} | {n} | {data / 1e6:.1f} | {disk / 1e6:.1f} | "
            f"{best:.3f} | {n / best:.0f} | {data / 1e6 / best:.0f} | {out / 1e6:.1f} |"
        )


if __name__ == "__main__":
    main()
