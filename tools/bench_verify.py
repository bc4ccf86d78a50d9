"""Time and memory of verify on one session pair of a finished work directory.

Usage: .venv/bin/python tools/bench_verify.py WORK [--pair session_0 session_1]
    [--config pipelines/bench/kitti00-all.yaml] [--mode pair|blocks|read] [--no-trim]

``pair``: ``run_verify`` on that pair alone, in a scratch work directory whose tables link to
WORK's (nothing in WORK is written): seconds, registration seconds, accepted, resident size.
``blocks``: load and drop verify's blocks of the pair's first session six times (160 keyframes
each), printing the resident size while a block is held and after it is dropped (``--no-trim``:
without handing freed memory back). ``read``: ms a keyframe to read 80 scattered keyframe clouds
(pyarrow's filtered read, as verify does; it costs what the row groups it must decode hold).
"""

from __future__ import annotations

import argparse
import gc
import tempfile
import time
from pathlib import Path

import pyarrow.parquet as pq

from gmld_logs.cli.merge_cmd import load_merge_config
from gmld_logs.memory import release_freed_memory, resident_bytes
from gmld_logs.stages.verify import load_session_inputs, run_verify

LINKED = ("keyframes", "descriptors", "scan_context", "edges", "sessions", "tf", "config")


def bench_pair(work: Path, a: str, b: str, config: Path) -> None:
    cfg = load_merge_config(config, {}).verify
    with tempfile.TemporaryDirectory(prefix="gmld-bench-verify-") as tmp:
        scratch = Path(tmp)
        for name in LINKED:
            (scratch / name).symlink_to((work / name).resolve())
        (scratch / "candidates").mkdir()
        for f in (work / "candidates").glob(f"{a}__{b}-*.parquet"):
            (scratch / "candidates" / f.name).symlink_to(f.resolve())
        t0 = time.perf_counter()
        s = run_verify(scratch, [a, b], cfg, "gmld")
        print(
            f"verify {a}/{b}: {time.perf_counter() - t0:.1f} s, {s.candidates} candidates, "
            f"{s.accepted} accepted, registration {s.seconds_registration:.1f} s, "
            f"resident {resident_bytes() / 1e9:.2f} GB"
        )


def bench_blocks(work: Path, session: str, config: Path, trim: bool) -> None:
    cfg = load_merge_config(config, {}).verify
    for rep in range(2):
        for lo in range(0, 480, 160):
            held = load_session_inputs(work, session, "gmld", range(lo, lo + 160), cfg)
            during = resident_bytes()
            del held
            if trim:
                release_freed_memory()
            else:
                gc.collect()
            print(
                f"pass {rep} keyframes {lo}-{lo + 159}: held {during / 1e9:.2f} GB, "
                f"dropped {resident_bytes() / 1e9:.2f} GB"
            )


def bench_read(work: Path, session: str) -> None:
    path = work / "keyframes" / f"{session}.parquet"
    wanted = list(range(0, 160, 2))
    cols = ["keyframe", "points"]
    t0 = time.perf_counter()
    pq.read_table(path, columns=cols, filters=[("keyframe", "in", wanted)])
    seconds = time.perf_counter() - t0
    groups = pq.ParquetFile(path).metadata.num_row_groups
    print(f"{path} ({groups} row groups): {seconds / len(wanted) * 1e3:.1f} ms a keyframe")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("work", type=Path)
    parser.add_argument("--pair", nargs=2, default=["session_0", "session_1"])
    parser.add_argument("--config", type=Path, default=Path("pipelines/bench/kitti00-all.yaml"))
    parser.add_argument("--mode", choices=["pair", "blocks", "read"], default="pair")
    parser.add_argument("--no-trim", action="store_true")
    args = parser.parse_args()
    if args.mode == "pair":
        bench_pair(args.work, *args.pair, args.config)
    elif args.mode == "blocks":
        bench_blocks(args.work, args.pair[0], args.config, not args.no_trim)
    else:
        bench_read(args.work, args.pair[0])


if __name__ == "__main__":
    main()
