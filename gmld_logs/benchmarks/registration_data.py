"""The registration benchmark's data: keyframes with true poses, their pairs, and perturbations.

A data set is a table of keyframes (``session``, ``points``, ``T_world_sensor``) from a data root
(:mod:`gmld_logs.model.data_roots`: simulated, or your own logs with their ground truth), from
the real BALM pair, or from a raw real recording (:mod:`gmld_logs.benchmarks.real_scan_pairs`).
Its pairs are every keyframe pair within 5 m in the ground truth (inter-session, plus revisits
inside a session at least 30 keyframes apart), sampled with a fixed seed, so every tool that
uses these pairs measures the same ones.
"""

from __future__ import annotations

import tempfile
from pathlib import Path

import numpy as np
import polars as pl
from scipy.spatial.transform import Rotation

from gmld_logs.benchmarks.defaults import ORIENTATIONS
from gmld_logs.benchmarks.real_scan_pairs import recording_pairs
from gmld_logs.ingest.session import ingest_log
from gmld_logs.model.data_roots import TRUTH_FILES, find_roots, root_keyframes, truth_file
from gmld_logs.model.pairs import (
    BALM_SESSIONS,
    attach_ground_truth,
    clouds_of,
    load_ground_truth,
    load_keyframes,
    mine_pairs,
    transforms_of,
)
from gmld_logs.tables import points_column, transforms_column

PAIR_RADIUS_M, MIN_INDEX_GAP = 5.0, 30


def data_sets(roots: list[Path], balm: Path | None) -> list[tuple[str, pl.DataFrame]]:
    """``(name, keyframes with T_world_sensor)`` per data root under ``roots`` and, when
    ``balm`` is given, the real BALM pair (ingested into a temporary directory)."""
    out = []
    for root in find_roots(roots) if roots else []:
        simulated = truth_file(root) == root / TRUTH_FILES[0]
        out.append((f"sim {root.name}" if simulated else root.name, root_keyframes(root)))
    if balm is not None:
        with tempfile.TemporaryDirectory(prefix="gmld-eval-balm-") as tmp:
            work = Path(tmp)
            ingest_log(balm / "session_a.mcap", work)
            ingest_log(balm / "session_b", work)
            keyframes = attach_ground_truth(
                load_keyframes(work), load_ground_truth(balm / "ground_truth.csv", BALM_SESSIONS)
            )
        out.append(("BALM (real)", keyframes))
    return out


def real_sets(
    paths: list[Path], min_distance: float
) -> list[tuple[str, pl.DataFrame, pl.DataFrame, int]]:
    """``(name, keyframes, reference pairs, pairs dropped)`` per raw recording (a file, or a
    directory: its ``*.mcap``), pairs at least ``min_distance`` apart."""
    files = sorted(f for p in paths for f in (sorted(p.glob("*.mcap")) if p.is_dir() else [p]))
    out = []
    for path in files:
        keyframes, pairs, dropped = recording_pairs(path, min_distance)
        out.append((f"real {path.stem} (>= {min_distance:g} m)", keyframes, pairs, dropped))
    return out


def benchmark_pairs(keyframes: pl.DataFrame) -> pl.DataFrame:
    """Every keyframe pair within 5 m in the ground truth: inter-session, plus revisits inside
    a session at least 30 keyframes apart."""
    return mine_pairs(
        transforms_of(keyframes["T_world_sensor"]),
        keyframes["session"].to_numpy(),
        max_distance=PAIR_RADIUS_M,
        clouds=None,
        min_index_gap=MIN_INDEX_GAP,
    )


def sample_pairs(pairs: pl.DataFrame, max_pairs: int, seed: int = 0) -> pl.DataFrame:
    """At most ``max_pairs`` of them, a fixed random sample (the same in every tool)."""
    return pairs.sample(max_pairs, seed=seed) if pairs.height > max_pairs else pairs


def add_noise(clouds: list[np.ndarray], sigma: float, seed: int = 0) -> list[np.ndarray]:
    """Every point moved by Gaussian noise of ``sigma`` metres per axis (seeded per cloud)."""
    return [
        (c + np.random.default_rng([seed, k]).normal(0.0, sigma, c.shape)).astype(np.float32)
        for k, c in enumerate(clouds)
    ]


def _level(R_world_sensor: np.ndarray) -> np.ndarray:
    """The smallest rotation that turns the world's up, seen from the sensor, into z."""
    up = R_world_sensor.T @ np.array([0.0, 0.0, 1.0])
    turn, _ = Rotation.align_vectors([[0.0, 0.0, 1.0]], [up])
    return np.asarray(turn.as_matrix())


def reorient(keyframes: pl.DataFrame, orientation: str, seed: int = 0) -> pl.DataFrame:
    """Every cloud turned about its sensor by ``R`` (``ORIENTATIONS``), its pose by ``R^-1``, so
    the world points and the pairs stay the same and only the clouds' orientation changes."""
    if orientation not in ORIENTATIONS:
        raise ValueError(f"orientation {orientation!r}: use one of {', '.join(ORIENTATIONS)}")
    if orientation == "sensor":
        return keyframes
    rng = np.random.default_rng(seed)
    poses = transforms_of(keyframes["T_world_sensor"])
    clouds, moved = [], []
    for cloud, T in zip(clouds_of(keyframes["points"]), poses, strict=True):
        R_ws = T[:3, :3]
        if orientation == "random-yaw":
            R = Rotation.from_euler("z", rng.uniform(-np.pi, np.pi)).as_matrix()
        elif orientation == "true-yaw":  # about the sensor's z, until its x heads along the world's
            phi = float(np.arctan2(-R_ws[1, 0], R_ws[1, 1]))
            if R_ws[0, 0] * np.cos(phi) + R_ws[0, 1] * np.sin(phi) < 0:
                phi += np.pi
            R = Rotation.from_euler("z", -phi).as_matrix()
        elif orientation == "true-level":
            R = _level(R_ws)
        else:  # true-world
            R = R_ws
        clouds.append((cloud @ R.T).astype(np.float32))
        turned = T.copy()
        turned[:3, :3] = R_ws @ R.T
        moved.append(turned)
    return keyframes.with_columns(
        points=pl.Series(points_column(clouds)),
        T_world_sensor=pl.Series(transforms_column(np.stack(moved))),
    )
