"""Speed and peak memory of `describe` on 0.3 m-voxelised HDL-64E keyframes (simulated).

Usage: .venv/bin/python tools/bench_describe.py [--model PATH] [--threads 2] [--device cpu]
    [--keyframes 8] [--repeat 1] [--embedding lookup|exact] [--profile 0] [--default-heap]
    [--crop-radius 40] [--stage-batches 1,2,4 [--rounds 2]] [--stage-workers 1,2]
    [--yaw-average K] [--breakdown]
Prints per-keyframe time (median and minimum of the runs after one warm-up; ``--repeat`` passes
over the keyframes), the process's CPU seconds per keyframe (all its threads), points,
keypoints, the process's peak resident memory and the machine's load averages (the timings of a
shared machine depend on them). ``--breakdown`` then times each step of the same keyframes:
crop and voxelisation, the neighbour pyramid, the KPConv-FPN backbone, keypoint selection,
keypoint covariances and normals, the transformer's geometric embedding and its attention
layers (wall median / minimum and CPU median per keyframe). ``--embedding exact`` runs
the transformer's exact geometric embedding instead of its lookup tables (for comparisons);
``--profile N`` then prints the N most expensive torch operators of one more keyframe. The
keyframes run inside :func:`gmld_logs.memory.kept_heap`, as in the describe stage;
``--default-heap`` leaves glibc's defaults (page faults: see the printed minor faults).
``--stage-batches 1,2,4`` then times the whole describe stage on the same keyframes for each
``--batch`` value (``--rounds`` passes, alternating), and ``--stage-workers 1,2`` for each
``describe.workers`` value (worker processes sharing ``--threads``, started and warmed up
before the clock); both include decoding the clouds, the Scan Context table and writing
Parquet. ``--yaw-average K`` times the describer of ``describe.yaw_average: K`` (K passes of
the model over each keyframe, then the average).
"""

from __future__ import annotations

import argparse
import contextlib
import os
import resource
import shutil
import tempfile
import time
from pathlib import Path

import numpy as np
import polars as pl
import torch

from gmld_logs.geometry.voxel import voxel_downsample
from gmld_logs.ingest.session import ingest_log
from gmld_logs.memory import kept_heap
from gmld_logs.model.describer import GmldDescriber
from gmld_logs.model.pairs import crop_cloud
from gmld_logs.model.pyramid import build_pyramid
from gmld_logs.sim.simulate import SimulateOptions, simulate
from gmld_logs.stages.describe import (
    KeyframeDescription,
    describe_session,
    descriptors_path,
    read_descriptions,
)
from gmld_logs.stages.describe_workers import DescriberSpec, DescribeWorkers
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
    parser.add_argument(
        "--stage-workers",
        default="",
        help="Then time the whole describe stage with each of these describe.workers values.",
    )
    parser.add_argument("--rounds", type=int, default=2, help="Stage passes per value.")
    parser.add_argument("--breakdown", action="store_true", help="Time each step too.")
    parser.add_argument(
        "--yaw-average",
        type=int,
        default=1,
        help="Time the descriptors averaged over this many yaws (describe.yaw_average).",
    )
    args = parser.parse_args()
    if args.yaw_average < 1:
        parser.error(f"--yaw-average {args.yaw_average}: need at least 1")
    if args.yaw_average > 1 and (
        args.profile or args.stage_batches or args.stage_workers or args.breakdown
    ):
        parser.error(
            "--yaw-average times single keyframes only: leave out --profile, --stage-batches, "
            "--stage-workers and --breakdown"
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
    load0 = _load()
    times, cpu, keypoints, faults = [], [], [], []
    with contextlib.nullcontext() if args.default_heap else kept_heap():
        timed.describe(clouds[0])  # warm-up
        for _ in range(args.repeat):
            for cloud in clouds[1:]:
                faults0 = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
                t0, c0 = time.perf_counter(), time.process_time()
                found = timed.describe(cloud)
                if args.device == "cuda":
                    torch.cuda.synchronize()
                times.append(time.perf_counter() - t0)
                cpu.append(time.process_time() - c0)
                faults.append(resource.getrusage(resource.RUSAGE_SELF).ru_minflt - faults0)
                keypoints.append(len(found.keypoints))
    voxelised = [
        len(describer.model.prepare(crop_cloud(cloud, None, args.crop_radius or None)).points[0])
        for cloud in clouds[1:]
    ]
    peak_mb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    print(f"load averages before the timings {load0}, after {_load()}")
    print(
        "| device | threads | raw points | 0.3 m voxels | keypoints | time per keyframe (s), "
        "median / min | CPU s per keyframe | minor faults per keyframe | peak RSS (MB) |"
    )
    print("|---|---|---|---|---|---|---|---|---|")
    print(
        f"| {args.device} | {args.threads} | {np.mean([len(c) for c in clouds]):.0f} | "
        f"{np.mean(voxelised):.0f} | {np.mean(keypoints):.0f} | {np.median(times):.3f} / "
        f"{np.min(times):.3f} | {np.median(cpu):.3f} | {np.median(faults):.0f} | {peak_mb:.0f} |"
    )
    if args.breakdown:
        with contextlib.nullcontext() if args.default_heap else kept_heap():
            breakdown(describer, clouds[1:], args.repeat, args.device)
    if args.profile:
        with torch.profiler.profile() as prof:
            describer.describe(clouds[1])
        print(prof.key_averages().table(sort_by="self_cpu_time_total", row_limit=args.profile))
    if args.stage_batches:
        batches = [int(b) for b in args.stage_batches.split(",")]
        stage_times(tmp, describer, batches, args.rounds, len(clouds))
    if args.stage_workers:
        spec = DescriberSpec("gmld", args.model, args.device, args.crop_radius or None)
        workers = [int(w) for w in args.stage_workers.split(",")]
        worker_times(tmp, describer, spec, workers, args.rounds, len(clouds), clouds[0])
    print(f"load averages at the end {_load()}")


def _load() -> str:
    return ", ".join(f"{x:.2f}" for x in os.getloadavg())


STEPS = (
    "crop + voxelise",
    "neighbour pyramid",
    "backbone (KPConv-FPN)",
    "keypoint selection",
    "keypoint covariances, normals",
    "transformer embedding",
    "transformer attention",
)


def breakdown(describer: GmldDescriber, clouds: list[np.ndarray], repeat: int, device: str) -> None:
    """Wall and CPU seconds of each step of the describer on each cloud (``STEPS``); the model's
    steps are timed by forward hooks on its modules, the covariances and normals as the rest
    of the forward."""
    model = describer.model
    marks: dict[str, tuple[float, float]] = {}

    def now() -> tuple[float, float]:
        if device == "cuda":
            torch.cuda.synchronize()
        return time.perf_counter(), time.process_time()

    def hooks(module: torch.nn.Module, name: str) -> list[torch.utils.hooks.RemovableHandle]:
        def pre(*_: object) -> None:
            marks[name + ">"] = now()

        def post(*_: object) -> None:
            marks[name + "<"] = now()

        return [module.register_forward_pre_hook(pre), module.register_forward_hook(post)]

    handles = [
        *hooks(model.backbone, "backbone"),
        *hooks(model.keypoints, "keypoints"),
        *hooks(model.transformer, "transformer"),
        *hooks(model.transformer.embedding, "embedding"),
    ]
    seconds: dict[str, list[tuple[float, float]]] = {step: [] for step in STEPS}

    def span(a: tuple[float, float], b: tuple[float, float]) -> tuple[float, float]:
        return b[0] - a[0], b[1] - a[1]

    try:
        for _ in range(repeat):
            for cloud in clouds:
                t0 = now()
                cropped = crop_cloud(cloud, None, describer.crop_radius)
                voxelised = voxel_downsample(np.asarray(cropped, np.float32), model.cfg.voxel)[0]
                t1 = now()
                pyramid = build_pyramid(
                    voxelised,
                    voxel=model.cfg.voxel,
                    num_stages=model.cfg.num_stages,
                    neighbor_limits=list(model.cfg.neighbor_limits),
                    radius_factor=model.cfg.radius_factor,
                )
                t2 = now()
                describer.run(pyramid)
                seconds["crop + voxelise"].append(span(t0, t1))
                seconds["neighbour pyramid"].append(span(t1, t2))
                seconds["backbone (KPConv-FPN)"].append(
                    span(marks["backbone>"], marks["backbone<"])
                )
                seconds["keypoint selection"].append(span(marks["keypoints>"], marks["keypoints<"]))
                seconds["keypoint covariances, normals"].append(
                    span(marks["keypoints<"], marks["transformer>"])
                )
                seconds["transformer embedding"].append(
                    span(marks["embedding>"], marks["embedding<"])
                )
                attention = span(marks["embedding<"], marks["transformer<"])
                seconds["transformer attention"].append(attention)
    finally:
        for handle in handles:
            handle.remove()
    print("\n| step | wall s per keyframe, median / min | CPU s per keyframe (median) |")
    print("|---|---|---|")
    for step in STEPS:
        wall, cpu = np.asarray(seconds[step]).T
        print(f"| {step} | {np.median(wall):.4f} / {np.min(wall):.4f} | {np.median(cpu):.4f} |")


Descriptions = list[tuple[int, KeyframeDescription]]


def _same_descriptions(work: Path, reference: Descriptions | None, what: str) -> Descriptions:
    """The descriptions of ``work``; a :class:`SystemExit` where they differ from ``reference``."""
    found = read_descriptions(descriptors_path(work, "session_0", "gmld"))
    for (_, x), (_, y) in zip(reference or found, found, strict=True):
        if not np.allclose(x.descriptors, y.descriptors, atol=1e-5):
            raise SystemExit(f"{what}: descriptors differ from the first run's")
    return reference or found


def worker_times(
    tmp: Path,
    describer: GmldDescriber,
    spec: DescriberSpec,
    workers: list[int],
    rounds: int,
    keyframes: int,
    warm_up: np.ndarray,
) -> None:
    """Seconds per keyframe of `describe_session` with each ``describe.workers`` value (1: this
    process), ``rounds`` times alternating; a pool's processes are started and have described
    ``warm_up`` once each before the clock starts (start-up is not counted)."""
    seconds: dict[int, list[float]] = {w: [] for w in workers}
    reference = None
    for r in range(rounds):
        for w in workers:
            work = tmp / f"workers-{r}-{w}"
            shutil.copytree(tmp / "work", work)
            if w == 1:
                t0 = time.perf_counter()
                describe_session(work, "session_0", describer)
            else:
                with DescribeWorkers.sharing_threads(spec, w) as pool:
                    # start every worker and load its model before the clock
                    for job in [pool.submit(warm_up) for _ in range(w)]:
                        job.result()
                    t0 = time.perf_counter()
                    describe_session(work, "session_0", describer, workers=pool)
            seconds[w].append((time.perf_counter() - t0) / keyframes)
            reference = _same_descriptions(work, reference, f"workers {w}")
            shutil.rmtree(work)
    print(
        "\n| describe.workers | threads | keyframes | rounds | seconds per keyframe, median / "
        "min | each round |"
    )
    print("|---|---|---|---|---|---|")
    threads = torch.get_num_threads()
    for w in workers:
        each = ", ".join(f"{x:.3f}" for x in seconds[w])
        print(
            f"| {w} | {threads} | {keyframes} | {rounds} | {np.median(seconds[w]):.3f} / "
            f"{np.min(seconds[w]):.3f} | {each} |"
        )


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
            reference = _same_descriptions(work, reference, f"batch {b}")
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
