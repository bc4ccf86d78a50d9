"""Simulated training and validation data: per (world, seed) of a split, simulate, then ingest.

Each entry lands in ``OUT/<world>-<seed>[-<sensor>][-tilt<deg>][-sweeps<n>-wobble<deg>]/``:
``sim/`` (the logs with their ground truth) and ``work/`` (the ingested tables that
``gmld train`` reads). The validation splits use worlds and seeds never trained on.
"""

from __future__ import annotations

import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

from gmld_logs.ingest.session import ingest_log
from gmld_logs.sim.simulate import SimulateOptions, simulate

#: (world, seed) per split.
SPLITS: dict[str, list[tuple[str, int]]] = {
    "train": [("urban", 1), ("urban", 2), ("suburban", 3), ("forest", 4), ("urban", 5)],
    "val": [("urban", 101), ("suburban", 102)],
    "tiny": [("urban", 201)],
    # wide-field training worlds (for --sensor os0_128): one seed per world kind
    "train-wide": [("urban", 11), ("suburban", 12), ("forest", 13)],
    # short-range campus worlds: training and held-out validation
    "train-campus": [("campus", 21), ("campus", 22)],
    "val-campus": [("campus", 121)],
    # campus worlds with covered walkways: ceilings overhead
    "train-arcade": [("arcade", 31), ("arcade", 32)],
    "val-arcade": [("arcade", 131)],
}


@dataclass(frozen=True)
class DataOptions:
    """How each world of a split is driven and scanned."""

    length_m: float = 1000.0
    sessions: int = 2
    max_keyframes: int | None = None
    workers: int = 2
    sensor: str = "hdl64"
    sensor_tilt_deg: float = 0.0
    sweeps: int = 1
    sweep_wobble_deg: float = 1.0

    def suffix(self) -> str:
        """What a root's name adds to ``<world>-<seed>`` for these options."""
        out = "" if self.sensor == "hdl64" else f"-{self.sensor}"
        out += f"-tilt{self.sensor_tilt_deg:g}" if self.sensor_tilt_deg else ""
        out += f"-sweeps{self.sweeps}-wobble{self.sweep_wobble_deg:g}" if self.sweeps > 1 else ""
        return out


@dataclass(frozen=True)
class RootMade:
    """One data root: where, its keyframes (None: it was there already) and the seconds taken."""

    root: Path
    keyframes: int | None
    seconds: float


def make_simulated_data(out: Path, split: str, options: DataOptions) -> Iterator[RootMade]:
    """Simulate and ingest every world of ``split`` under ``out``, one root after another; a
    root whose ``work/sessions`` exists is kept as it is."""
    for world, seed in SPLITS[split]:
        root = out / f"{world}-{seed}{options.suffix()}"
        if (root / "work" / "sessions").is_dir():
            yield RootMade(root, None, 0.0)
            continue
        t0 = time.perf_counter()
        sim = SimulateOptions(
            world=world,
            seed=seed,
            trajectory="procedural",
            procedural_length_m=options.length_m,
            sessions=options.sessions,
            sensor=options.sensor,
            sensor_tilt_deg=options.sensor_tilt_deg,
            sweeps=options.sweeps,
            sweep_wobble_deg=options.sweep_wobble_deg,
            voxel_m=0.3,
            max_keyframes=options.max_keyframes,
            workers=options.workers,
        )
        outputs = simulate(sim, root / "sim")
        for output in outputs:
            ingest_log(output.log, root / "work")
        yield RootMade(root, sum(o.clouds for o in outputs), time.perf_counter() - t0)
