"""Wall time per keyframe of the whole describe stage for several ``--batch`` values.

Usage: .venv/bin/python tools/bench_describe_stage.py [--keyframes 24] [--batches 1,2,4]
    [--rounds 2] [--threads 2] [--crop-radius 40]
Simulates one session of HDL-64E keyframes (as tools/bench_describe.py), ingests it, then runs
`describe_session` (cloud decoding, Scan Context, model, Parquet) on a fresh copy of the work
directory for each batch in turn, ``--rounds`` times alternating, after one warm-up keyframe.
Prints the median seconds per keyframe of each batch value and checks that every batch wrote
the same descriptors as the first.
"""

from __future__ import annotations

import argparse
import shutil
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from gmld_logs.ingest.session import ingest_log
from gmld_logs.model.describer import GmldDescriber
from gmld_logs.sim.simulate import SimulateOptions, simulate
from gmld_logs.stages.describe import describe_session, descriptors_path, read_descriptions
from gmld_logs.stages.scan_contexts import keyframe_clouds
from gmld_logs.tables import points_of


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--keyframes", type=int, default=24)
    parser.add_argument("--batches", default="1,2,4")
    parser.add_argument("--rounds", type=int, default=2)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--crop-radius", type=float, default=40.0, help="0: all points.")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    batches = [int(b) for b in args.batches.split(",")]
    describer = GmldDescriber(crop_radius=args.crop_radius or None)
    with tempfile.TemporaryDirectory() as tmp:
        options = SimulateOptions(
            trajectory="procedural",
            seed=5,
            procedural_length_m=600,
            sessions=1,
            max_keyframes=args.keyframes,
            keyframe_spacing_m=10.0,
            sensor="hdl64",
            workers=1,
        )
        (out,) = simulate(options, Path(tmp) / "sim")
        base = Path(tmp) / "base"
        ingest_log(out.log, base)
        _, _, first = next(iter(keyframe_clouds(base / "keyframes" / "session_0.parquet")))
        describer.describe(points_of(first))  # warm-up: the kernel's compile, the buffers
        seconds: dict[int, list[float]] = {b: [] for b in batches}
        reference = None
        for r in range(args.rounds):
            for b in batches:
                work = Path(tmp) / f"w{r}-{b}"
                shutil.copytree(base, work)
                t0 = time.perf_counter()
                describe_session(work, "session_0", describer, batch=b)
                seconds[b].append((time.perf_counter() - t0) / args.keyframes)
                found = read_descriptions(descriptors_path(work, "session_0", "gmld"))
                if reference is None:
                    reference = found
                for (_, x), (_, y) in zip(reference, found, strict=True):
                    if not np.allclose(x.descriptors, y.descriptors, atol=1e-5):
                        raise SystemExit(f"batch {b}: descriptors differ from the first batch's")
                shutil.rmtree(work)
    print("| batch | threads | keyframes | rounds | seconds per keyframe (median) | each round |")
    print("|---|---|---|---|---|---|")
    for b in batches:
        each = ", ".join(f"{s:.3f}" for s in seconds[b])
        print(
            f"| {b} | {args.threads} | {args.keyframes} | {args.rounds} | "
            f"{np.median(seconds[b]):.3f} | {each} |"
        )


if __name__ == "__main__":
    main()
