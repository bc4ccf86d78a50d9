"""Data roots for training and evaluation: an ingested work directory beside its ground truth.

A root is a folder holding ``work/`` (the tables of ``gmld ingest``) and one ground-truth file,
found in this order:

- ``sim/ground_truth/ground_truth.parquet``: what ``gmld simulate`` writes
  (``gmld dataset sim`` makes such roots);
- ``ground_truth.parquet`` or ``ground_truth.csv``: a user's own logs, with columns ``session,
  stamp_ns, x, y, z, qx, qy, qz, qw`` (the sensor's pose in one world frame; sessions named as
  the ingested ones, i.e. after their logs). ``gmld dataset logs`` makes one.

Keyframes are matched to the nearest ground-truth stamp within ``TRUTH_TOLERANCE_NS``; keyframes
without one are left out of the pairs.
"""

from __future__ import annotations

import math
import os
import shutil
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import polars as pl
from numpy.typing import NDArray

from gmld_logs.errors import StageError
from gmld_logs.geometry.se3 import to_translation_quaternion
from gmld_logs.ingest.session import ingest_log
from gmld_logs.model.pairs import attach_ground_truth, load_ground_truth, load_keyframes
from gmld_logs.tables import atomic_path, matrices_from_column

TRUTH_FILES = (
    Path("sim") / "ground_truth" / "ground_truth.parquet",
    Path("ground_truth.parquet"),
    Path("ground_truth.csv"),
)
#: Largest gap (ns) between a keyframe's stamp and its ground-truth pose's.
TRUTH_TOLERANCE_NS = 10_000_000


def truth_file(root: Path) -> Path:
    """The ground-truth file of a data root; ``StageError`` naming what was looked for."""
    root = Path(root)
    for name in TRUTH_FILES:
        if (root / name).is_file():
            return root / name
    names = ", ".join(str(n) for n in TRUTH_FILES)
    raise StageError(f"{root}: has work/ but no ground truth; put one of {names} beside it")


def find_roots(paths: Sequence[Path]) -> list[Path]:
    """Each path that is a root (has ``work/``), else its sub-folders that are, sorted."""
    roots: list[Path] = []
    for given in paths:
        path = Path(given)
        if (path / "work").is_dir():
            roots.append(path)
        elif path.is_dir():
            roots += sorted(p for p in path.iterdir() if (p / "work").is_dir())
    if not roots:
        raise StageError(
            f"no data under {', '.join(map(str, paths))}: a data root is a folder with work/ and "
            "its ground truth; make one with `gmld dataset sim` (simulated) or "
            "`gmld dataset logs` (your logs)"
        )
    return roots


def root_keyframes(root: Path) -> pl.DataFrame:
    """Keyframes of a root with their ground-truth ``T_world_sensor`` (``attach_ground_truth``)."""
    root = Path(root)
    truth = load_ground_truth(truth_file(root))
    return attach_ground_truth(load_keyframes(root / "work"), truth, TRUTH_TOLERANCE_NS)


@dataclass(frozen=True)
class Region:
    """An axis-aligned box of the ground truth's world frame (m; open ends with +-inf)."""

    x_min: float = -math.inf
    x_max: float = math.inf
    y_min: float = -math.inf
    y_max: float = math.inf

    def contains(self, xy: NDArray[np.floating]) -> NDArray[np.bool_]:
        """Which ``(n, 2)`` positions lie inside (bounds included)."""
        x, y = xy[:, 0], xy[:, 1]
        return (x >= self.x_min) & (x <= self.x_max) & (y >= self.y_min) & (y <= self.y_max)


def make_log_root(
    logs: Sequence[Path],
    truth: Path,
    out: Path,
    *,
    session_map: Mapping[str, str] | None = None,
    region: Region | None = None,
) -> tuple[int, int]:
    """A new data root ``out`` from a user's logs and their ground truth.

    Ingests each log into ``out/work`` and writes ``out/ground_truth.parquet``: the poses of
    ``truth`` (sessions renamed by ``session_map``) whose sensor lies in ``region``, so keyframes
    outside it are left out of every pair. The root is built beside ``out`` and renamed onto it
    once complete; the inputs are only read. Returns ``(keyframes ingested, keyframes with
    ground truth)``. ``StageError`` when ``out`` exists, no pose lies in the region or no keyframe
    gets a pose."""
    out = Path(out)
    if out.exists():
        raise StageError(f"{out}: exists already; choose a new --out")
    poses = load_ground_truth(truth, session_map)
    if region is not None:
        T = matrices_from_column(poses["T_world_sensor"].to_arrow())
        poses = poses.filter(pl.Series(region.contains(T[:, :2, 3])))
        if poses.height == 0:
            raise StageError(f"{truth}: no sensor pose lies in {region}; widen the bounds")
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(f".{out.name}.tmp-{os.getpid()}")
    try:
        for log in logs:
            ingest_log(Path(log), tmp / "work")
        keyframes = load_keyframes(tmp / "work")
        if not set(poses["session"].unique()) & set(keyframes["session"].unique()):
            raise StageError(
                f"{truth}: its sessions {sorted(poses['session'].unique())} (in the region) name "
                f"none of the logs' sessions {sorted(keyframes['session'].unique())}; "
                "map them with --truth-sessions"
            )
        _write_truth(poses, tmp / "ground_truth.parquet")
        matched = root_keyframes(tmp).height
        tmp.rename(out)
    finally:
        if tmp.exists():
            shutil.rmtree(tmp)
    return keyframes.height, matched


def _write_truth(poses: pl.DataFrame, path: Path) -> None:
    """``load_ground_truth``'s frame -> a ``ground_truth.parquet`` it reads back."""
    T = matrices_from_column(poses["T_world_sensor"].to_arrow())
    translation, quaternion = to_translation_quaternion(T)
    columns = {
        "session": poses["session"],
        "stamp_ns": poses["stamp_ns"],
        **{axis: translation[:, k] for k, axis in enumerate("xyz")},
        **{axis: quaternion[:, k] for k, axis in enumerate(("qx", "qy", "qz", "qw"))},
    }
    with atomic_path(path) as tmp:
        pl.DataFrame(columns).write_parquet(tmp)
