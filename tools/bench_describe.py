"""Speed and peak memory of `describe` on 0.3 m-voxelised HDL-64E keyframes (simulated).

Usage: .venv/bin/python tools/bench_describe.py [--model PATH] [--threads 2] [--device cpu]
    [--keyframes 8] [--repeat 1] [--embedding lookup|exact] [--profile 0] [--default-heap]
    [--crop-radius 40] [--stage-batches 1,2,4 [--rounds 2]] [--yaw-average K]
Prints per-keyframe time (median of the runs after one warm-up; ``--repeat`` passes over the
keyframes), points, keypoints and the process's peak resident memory. ``--embedding exact`` runs
the transformer's exact geometric embedding instead of its lookup tables (for comparisons);
``--profile N`` then prints the N most expensive torch operators of one more keyframe. The
keyframes run inside :func:`gmld_logs.memory.kept_heap`, as in the describe stage;
``--default-heap`` leaves glibc's defaults (page faults: see the printed minor faults).
``--stage-batches 1,2,4`` then times the whole describe stage on the same keyframes for each
``--batch`` value (``--rounds`` passes, alternating). ``--yaw-average K`` times the describer
of ``describe.yaw_average: K`` (K passes of the model over each keyframe, then the average).
"""

from __future__ import annotations

import argparse
import contextlib
import resource
import shutil
import tempfile
import time
from pathlib import Path

import numpy as np
import polars as pl
import torch

from gmld_logs.ingest.session import ingest_log
from gmld_logs.memory import kept_heap
from gmld_logs.model.describer import GmldDescriber
from gmld_logs.model.pairs import crop_cloud
from gmld_logs.sim.simulate import SimulateOptions, simulate
from gmld_logs.stages.describe import describe_session, descriptors_path, read_descriptions
from gmld_logs.stages.yaw_search import averaged_over_yaws


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--model", type=Path, default=None)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--keyframes", type=int, default=8)
    parser.add_argument(
        "--crop-radius",
        type=float,
        default=40.0,
        help="Describe points within this radius (m; the describe stage's default); 0: all.",
    )
    parser.add_argument("--repeat", type=int, default=1, help="Passes over the keyframes.")
    parser.add_argument("--embedding", choices=["lookup", "exact"], default="lookup")
    parser.add_argument("--profile", type=int, default=0, help="Top operators to print.")
    parser.add_argument("--default-heap", action="store_true", help="No kept_heap().")
    parser.add_argument(
        "--stage-batches",
        default="",
        help="Then time the whole describe stage with each of these --batch values (e.g. 1,2,4).",
    )
    parser.add_argument("--rounds", type=int, default=2, help="Stage passes per batch value.")
    parser.add_argument(
        "--yaw-average",
        type=int,
        default=1,
        help="Time the descriptors averaged over this many yaws (describe.yaw_average).",
    )
    args = parser.parse_args()
    if args.yaw_average < 1:
        parser.error(f"--yaw-average {args.yaw_average}: need at least 1")
    if args.yaw_average > 1 and (args.profile or args.stage_batches):
        parser.error(
            "--yaw-average times single keyframes only: leave out --profile/--stage-batches"
        )
    torch.set_num_threads(args.threads)
    with tempfile.TemporaryDirectory() as tmp:
        run(args, Path(tmp))


def run(args: argparse.Namespace, tmp: Path) -> None:
    """Simulate and ingest the keyframes into ``tmp``, then time them."""
    options = SimulateOptions(
        trajectory="procedural",
        seed=5,
        procedural_length_m=400,
        sessions=1,
        max_keyframes=args.keyframes + 1,
        keyframe_spacing_m=10.0,
        sensor="hdl64",
        workers=1,
    )
    (out,) = simulate(options, tmp / "sim")
    ingest_log(out.log, tmp / "work")
    kf = pl.read_parquet(tmp / "work" / "keyframes" / "session_0.parquet")
    clouds = [np.asarray(p, np.float32) for p in kf["points"].to_list()]
    describer = GmldDescriber(args.model, args.device, crop_radius=args.crop_radius or None)
    describer.model.transformer.embedding.lookup_table = args.embedding == "lookup"
    timed = averaged_over_yaws(describer, args.yaw_average)
    times, keypoints, faults = [], [], []
    with contextlib.nullcontext() if args.default_heap else kept_heap():
        timed.describe(clouds[0])  # warm-up
        for _ in range(args.repeat):
            for cloud in clouds[1:]:
                faults0 = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
                t0 = time.perf_counter()
                found = timed.describe(cloud)
                if args.device == "cuda":
                    torch.cuda.synchronize()
                times.append(time.perf_counter() - t0)
                faults.append(resource.getrusage(resource.RUSAGE_SELF).ru_minflt - faults0)
                keypoints.append(len(found.keypoints))
    voxelised = [
        len(describer.model.prepare(crop_cloud(cloud, None, args.crop_radius or None)).points[0])
        for cloud in clouds[1:]
    ]
    peak_mb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    print(
        "| device | threads | raw points | 0.3 m voxels | keypoints | time per keyframe (s) "
        "| minor faults per keyframe | peak RSS (MB) |"
    )
    print("|---|---|---|---|---|---|---|---|")
    print(
        f"| {args.device} | {args.threads} | {np.mean([len(c) for c in clouds]):.0f} | "
        f"{np.mean(voxelised):.0f} | {np.mean(keypoints):.0f} | {np.median(times):.2f} | "
        f"{np.median(faults):.0f} | {peak_mb:.0f} |"
    )
    if args.profile:
        with torch.profiler.profile() as prof:
            describer.describe(clouds[1])
        print(prof.key_averages().table(sort_by="self_cpu_time_total", row_limit=args.profile))
    if args.stage_batches:
        batches = [int(b) for b in args.stage_batches.split(",")]
        stage_times(tmp, describer, batches, args.rounds, len(clouds))


def stage_times(
    tmp: Path, describer: GmldDescriber, batches: list[int], rounds: int, keyframes: int
) -> None:
    """Seconds per keyframe of `describe_session` (cloud decoding, Scan Context, model, Parquet)
    on a fresh copy of the work directory for each batch value in turn, ``rounds`` times
    alternating; checks every batch wrote the descriptors of the first."""
    seconds: dict[int, list[float]] = {b: [] for b in batches}
    reference = None
    for r in range(rounds):
        for b in batches:
            work = tmp / f"stage-{r}-{b}"
            shutil.copytree(tmp / "work", work)
            t0 = time.perf_counter()
            describe_session(work, "session_0", describer, batch=b)
            seconds[b].append((time.perf_counter() - t0) / keyframes)
            found = read_descriptions(descriptors_path(work, "session_0", "gmld"))
            reference = reference or found
            for (_, x), (_, y) in zip(reference, found, strict=True):
                if not np.allclose(x.descriptors, y.descriptors, atol=1e-5):
                    raise SystemExit(f"batch {b}: descriptors differ from the first batch's")
            shutil.rmtree(work)
    print(
        "\n| stage batch | threads | keyframes | rounds | seconds per keyframe (median) "
        "| each round |"
    )
    print("|---|---|---|---|---|---|")
    threads = torch.get_num_threads()
    for b in batches:
        each = ", ".join(f"{x:.3f}" for x in seconds[b])
        print(
            f"| {b} | {threads} | {keyframes} | {rounds} | {np.median(seconds[b]):.3f} | {each} |"
        )


if __name__ == "__main__":
    main()
