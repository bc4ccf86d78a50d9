"""Make the simulated training and validation data: simulate, then ingest, per (world, seed).

Usage: .venv/bin/python tools/make_training_data.py --out data/train [--split train|val]
       [--sensor hdl64|os0_64|os0_128|os1_64|vlp16] [--sensor-tilt DEG]
       [--sweeps N [--sweep-wobble DEG]]
Each entry lands in OUT/<world>-<seed>/{sim,work} (OUT/<world>-<seed>-<sensor> for a sensor other
than the HDL-64E): the logs with their ground truth, and the ingested tables that `gmld train`
reads. Validation uses worlds and seeds not trained on.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

from gmld_logs.ingest.session import ingest_log
from gmld_logs.sim.sensors import SENSORS
from gmld_logs.sim.simulate import SimulateOptions, simulate

SPLITS = {
    "train": [("urban", 1), ("urban", 2), ("suburban", 3), ("forest", 4), ("urban", 5)],
    "val": [("urban", 101), ("suburban", 102)],
    "tiny": [("urban", 201)],
    # Wide-field training worlds (session 13, with --sensor os0_128): new seeds, one per world kind.
    "train-wide": [("urban", 11), ("suburban", 12), ("forest", 13)],
    # Short-range campus worlds (session 13): training and held-out validation.
    "train-campus": [("campus", 21), ("campus", 22)],
    "val-campus": [("campus", 121)],
    # Campus worlds with covered walkways (session 14): ceilings overhead, as in BALM.
    "train-arcade": [("arcade", 31), ("arcade", 32)],
    "val-arcade": [("arcade", 131)],
}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, required=True)
    parser.add_argument("--split", choices=sorted(SPLITS), default="train")
    parser.add_argument("--length", type=float, default=1000.0, help="procedural drive (m)")
    parser.add_argument("--sessions", type=int, default=2)
    parser.add_argument("--max-keyframes", type=int, default=None)
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--sensor", choices=sorted(SENSORS), default="hdl64")
    parser.add_argument(
        "--sensor-tilt", type=float, default=0.0, help="hand-held median tilt (deg)"
    )
    parser.add_argument("--sweeps", type=int, default=1, help="sweeps accumulated per cloud")
    parser.add_argument(
        "--sweep-wobble", type=float, default=1.0, help="with --sweeps: shake per sweep (deg)"
    )
    args = parser.parse_args()
    suffix = "" if args.sensor == "hdl64" else f"-{args.sensor}"
    suffix += f"-tilt{args.sensor_tilt:g}" if args.sensor_tilt else ""
    suffix += f"-sweeps{args.sweeps}-wobble{args.sweep_wobble:g}" if args.sweeps > 1 else ""
    for world, seed in SPLITS[args.split]:
        root = args.out / f"{world}-{seed}{suffix}"
        if (root / "work" / "sessions").is_dir():
            print(f"{root}: done already")
            continue
        t0 = time.perf_counter()
        options = SimulateOptions(
            world=world,
            seed=seed,
            trajectory="procedural",  # type: ignore[arg-type]
            procedural_length_m=args.length,
            sessions=args.sessions,
            sensor=args.sensor,
            sensor_tilt_deg=args.sensor_tilt,
            sweeps=args.sweeps,
            sweep_wobble_deg=args.sweep_wobble,
            voxel_m=0.3,
            max_keyframes=args.max_keyframes,
            workers=args.workers,
        )
        outputs = simulate(options, root / "sim")
        for out in outputs:
            ingest_log(out.log, root / "work")
        n = sum(o.clouds for o in outputs)
        print(f"{root}: {n} keyframes in {time.perf_counter() - t0:.0f} s", flush=True)


if __name__ == "__main__":
    main()
