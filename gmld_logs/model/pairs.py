"""Training and evaluation pairs from ingested work directories with ground truth.

``load_keyframes`` reads ``work/keyframes/*.parquet``; ``load_ground_truth`` reads the
simulator's ``ground_truth.parquet`` or the BALM ``ground_truth.csv`` (sensor pose in the world);
``attach_ground_truth`` joins them by ``(session, stamp_ns)``; ``mine_pairs`` finds keyframe pairs
near each other (sensor distance) whose clouds overlap; ``PairDataset`` yields
``(points_a, points_b, T_b_a)`` for training, optionally cropped and augmented.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import polars as pl
import pyarrow as pa
import torch
from numpy.typing import NDArray
from scipy.spatial import cKDTree

from gmld_logs.errors import SchemaError, StageError
from gmld_logs.geometry.se3 import from_translation_quaternion, inverse
from gmld_logs.geometry.voxel import voxel_downsample
from gmld_logs.model.augment import augment_pair
from gmld_logs.tables import matrices_from_column, read_table, transforms_column

F64 = NDArray[np.float64]
F32 = NDArray[np.float32]

#: Sessions of the BALM ground-truth csv -> ingested session ids (the logs' names).
BALM_SESSIONS: dict[str, str] = {"a": "session_a", "b": "session_b"}
_POSE = ("x", "y", "z", "qx", "qy", "qz", "qw")


def load_keyframes(work_dir: Path, sessions: Sequence[str] | None = None) -> pl.DataFrame:
    """Keyframes of a work directory: ``session, keyframe, stamp_ns, T_odom_sensor, points``,
    sorted by session and keyframe. ``StageError`` when no keyframe table (or session) is found."""
    files = sorted((Path(work_dir) / "keyframes").glob("*.parquet"))
    if sessions is not None:
        wanted = set(sessions)
        files = [f for f in files if f.stem in wanted]
        missing = wanted - {f.stem for f in files}
        if missing:
            raise StageError(f"{work_dir}: no keyframes for session(s) {sorted(missing)}")
    if not files:
        raise StageError(f"{work_dir}: no keyframes/*.parquet; run `gmld ingest` first")
    cols = ["session", "keyframe", "stamp_ns", "T_odom_sensor", "points"]
    tables = [read_table("keyframes", f).select(cols) for f in files]
    frame = pl.from_arrow(pa.concat_tables(tables))
    if not isinstance(frame, pl.DataFrame):  # pragma: no cover - from_arrow of a table
        raise SchemaError(f"{work_dir}: keyframes did not read as a table")
    return frame.sort("session", "keyframe")


def clouds_of(column: pl.Series | pa.Array | pa.ChunkedArray) -> list[F32]:
    """A ``points`` column (``list<float32[3]>``) -> one ``(n_i, 3)`` float32 array per row."""
    arr: Any = column.to_arrow() if isinstance(column, pl.Series) else column
    if isinstance(arr, pa.ChunkedArray):
        arr = arr.combine_chunks()
    offsets = np.asarray(arr.offsets, dtype=np.int64)
    offsets = offsets - offsets[0]
    values = np.asarray(arr.flatten().flatten().to_numpy(zero_copy_only=False), np.float32)
    values = values.reshape(-1, 3)
    return [values[offsets[k] : offsets[k + 1]] for k in range(len(offsets) - 1)]


def transforms_of(column: pl.Series) -> F64:
    """A ``float64[16]`` column -> ``(N, 4, 4)``."""
    return matrices_from_column(column.to_arrow())


def load_ground_truth(path: Path, session_map: Mapping[str, str] | None = None) -> pl.DataFrame:
    """Sensor poses in the world: ``session, stamp_ns, T_world_sensor (float64[16])``.

    Reads the simulator's ``ground_truth.parquet`` or a csv with ``session, frame, stamp_ns, x, y,
    z, qx, qy, qz, qw`` (the BALM file; pass ``session_map=BALM_SESSIONS`` to name its sessions
    "a"/"b" like the ingested logs). Unmapped session names are kept.
    """
    path = Path(path)
    try:
        if path.suffix == ".csv":
            raw = pl.read_csv(path, schema_overrides={"session": pl.String, "stamp_ns": pl.Int64})
        else:
            raw = pl.read_parquet(path)
    except (OSError, pl.exceptions.PolarsError) as err:
        raise SchemaError(f"{path}: cannot read ground truth ({err})") from err
    missing = [c for c in ("session", "stamp_ns", *_POSE) if c not in raw.columns]
    if missing:
        raise SchemaError(f"{path}: ground truth lacks column(s) {missing}")
    pose = raw.select(_POSE).to_numpy().astype(np.float64)
    T = from_translation_quaternion(pose[:, :3], pose[:, 3:])
    session = raw["session"].cast(pl.String)
    if session_map:
        session = session.replace(dict(session_map))
    out = pl.DataFrame(
        {"session": session, "stamp_ns": raw["stamp_ns"].cast(pl.Int64)}
    ).with_columns(pl.from_arrow(transforms_column(T)).alias("T_world_sensor"))  # type: ignore[union-attr]
    return out.sort("session", "stamp_ns")


def attach_ground_truth(
    keyframes: pl.DataFrame, truth: pl.DataFrame, tolerance_ns: int = 0
) -> pl.DataFrame:
    """Keyframes with a ``T_world_sensor`` column, joined by ``(session, stamp_ns)``: exact with
    ``tolerance_ns == 0``, else the nearest stamp within the tolerance. Keyframes without ground
    truth are dropped; ``StageError`` when none is left."""
    if tolerance_ns <= 0:
        joined = keyframes.join(truth, on=["session", "stamp_ns"], how="inner")
    else:
        right = truth.rename({"stamp_ns": "gt_stamp_ns"}).sort("gt_stamp_ns")
        joined = (
            keyframes.sort("stamp_ns")
            .join_asof(
                right,
                left_on="stamp_ns",
                right_on="gt_stamp_ns",
                by="session",
                strategy="nearest",
                tolerance=tolerance_ns,
                check_sortedness=False,  # both sorted by stamp, hence within each session
            )
            .filter(pl.col("T_world_sensor").is_not_null())
            .drop("gt_stamp_ns")
        )
    if joined.height == 0:
        raise StageError("no keyframe has a ground-truth pose with the same session and stamp")
    return joined.sort("session", "keyframe")


def cloud_overlap(
    points_i: NDArray[np.floating],
    tree_j: cKDTree,
    T_j_i: F64,
    radius: float,
) -> float:
    """Share of ``points_i`` (moved by ``T_j_i``) with a point of ``tree_j`` within ``radius``."""
    if len(points_i) == 0:
        return 0.0
    pts = np.asarray(points_i, dtype=np.float64) @ T_j_i[:3, :3].T + T_j_i[:3, 3]
    dist, _ = tree_j.query(pts, k=1, distance_upper_bound=radius, workers=-1)
    return float(np.isfinite(dist).mean())


def mine_pairs(
    T_world_sensor: F64,
    session_ids: Sequence[str] | NDArray[Any],
    *,
    max_distance: float = 10.0,
    min_overlap: float = 0.3,
    clouds: Sequence[NDArray[np.floating]] | None = None,
    include_intra_session: bool = True,
    min_index_gap: int = 1,
    voxel: float = 0.3,
    overlap_radius: float = 0.5,
) -> pl.DataFrame:
    """Pairs ``i < j`` with sensors within ``max_distance`` (m) and, when ``clouds`` (sensor-frame
    points) are given, a cloud overlap ``>= min_overlap``.

    The overlap is the smaller of both directions of "share of voxelised points (``voxel``) of
    one cloud within ``overlap_radius`` of the other's after the ground-truth transform". Pairs in
    one session need ``j - i >= min_index_gap`` (indices into the arrays). Returns ``i, j,
    session_i, session_j, T_j_i (float64[16]), distance, overlap`` (overlap null without clouds).
    """
    T = np.asarray(T_world_sensor, dtype=np.float64).reshape(-1, 4, 4)
    sessions = np.asarray(session_ids).astype(str)
    if len(sessions) != len(T):
        raise ValueError(f"{len(T)} poses but {len(sessions)} session ids")
    if clouds is not None and len(clouds) != len(T):
        raise ValueError(f"{len(T)} poses but {len(clouds)} clouds")
    pos = T[:, :3, 3]
    pairs = cKDTree(pos).query_pairs(max_distance, output_type="ndarray").astype(np.int64)
    pairs = pairs.reshape(-1, 2)
    pairs = pairs[np.lexsort((pairs[:, 1], pairs[:, 0]))]
    i, j = pairs[:, 0], pairs[:, 1]
    same = sessions[i] == sessions[j]
    keep = ~same | ((j - i >= min_index_gap) if include_intra_session else False)
    i, j = i[keep], j[keep]
    T_j_i = inverse(T[j]) @ T[i]
    distance = np.linalg.norm(pos[i] - pos[j], axis=1)
    overlap: NDArray[np.float64] | None = None
    if clouds is not None:
        vox: dict[int, F32] = {}
        trees: dict[int, cKDTree] = {}
        for k in np.unique(np.concatenate([i, j])).tolist():
            vox[k] = voxel_downsample(np.asarray(clouds[k]), voxel)[0]
            trees[k] = cKDTree(vox[k]) if len(vox[k]) else cKDTree(np.zeros((0, 3)))
        overlap = np.array(
            [
                min(
                    cloud_overlap(vox[a], trees[b], T_ba, overlap_radius),
                    cloud_overlap(vox[b], trees[a], inverse(T_ba), overlap_radius),
                )
                if len(vox[a]) and len(vox[b])
                else 0.0
                for a, b, T_ba in zip(i.tolist(), j.tolist(), T_j_i, strict=True)
            ],
            dtype=np.float64,
        ).reshape(-1)
        good = overlap >= min_overlap
        i, j, T_j_i, distance, overlap = (
            i[good],
            j[good],
            T_j_i[good],
            distance[good],
            overlap[good],
        )
    frame = pl.DataFrame(
        {
            "i": pl.Series(i, dtype=pl.Int64),
            "j": pl.Series(j, dtype=pl.Int64),
            "session_i": pl.Series(sessions[i].tolist(), dtype=pl.String),
            "session_j": pl.Series(sessions[j].tolist(), dtype=pl.String),
        }
    )
    T_col = pl.from_arrow(transforms_column(T_j_i.reshape(-1, 4, 4)))
    return frame.with_columns(
        T_col.alias("T_j_i"),  # type: ignore[union-attr]
        pl.Series("distance", distance, dtype=pl.Float64),
        pl.Series("overlap", overlap if overlap is not None else [None] * len(i), dtype=pl.Float64),
    )


def evaluation_pairs(
    T_world_sensor: F64,
    session_ids: Sequence[str] | NDArray[Any],
    max_distance: float = 5.0,
    inter_session_only: bool = True,
) -> pl.DataFrame:
    """Registration benchmark pairs: sensors within ``max_distance`` (5 m), no overlap test."""
    return mine_pairs(
        T_world_sensor,
        session_ids,
        max_distance=max_distance,
        clouds=None,
        include_intra_session=not inter_session_only,
    )


def crop_cloud(
    points: NDArray[np.floating],
    rng: np.random.Generator | None,
    crop_radius: float | None = None,
    max_points: int | None = None,
) -> F32:
    """Keep points within ``crop_radius`` of the sensor origin, then at most ``max_points``
    (a random subset, order kept; the first points without ``rng``)."""
    pts = np.asarray(points, dtype=np.float32).reshape(-1, 3)
    if crop_radius is not None:
        pts = pts[np.einsum("ij,ij->i", pts, pts) <= crop_radius**2]
    if max_points is not None and len(pts) > max_points:
        idx = (
            np.arange(max_points)
            if rng is None
            else np.sort(rng.permutation(len(pts))[:max_points])
        )
        pts = pts[idx]
    return pts


class PairDataset(torch.utils.data.Dataset[tuple[torch.Tensor, torch.Tensor, torch.Tensor]]):
    """``(points_a (Na, 3), points_b (Nb, 3), T_b_a (4, 4))`` float32 tensors for each pair.

    ``clouds`` are sensor-frame points, ``pairs`` a ``mine_pairs`` table (a = i, b = j,
    ``T_b_a = T_j_i``). Clouds are cropped around the sensor origin (``crop_radius``,
    ``max_points``) before augmentation; with ``crop_radius_min`` each pair's radius is drawn
    uniformly from ``[crop_radius_min, crop_radius]`` (short-range scenes), but never below 1.5 x
    the distance between the two sensors, so the crops still overlap; ``augment`` applies a
    random rigid motion (roll and pitch within ``roll_pitch_deg``), point drop and jitter to
    each cloud and composes the motions into
    ``T_b_a``. Item k of epoch e is deterministic: its generator is seeded with ``(seed, e, k)``
    (``set_epoch``).
    """

    def __init__(
        self,
        clouds: Sequence[NDArray[np.floating]],
        pairs: pl.DataFrame,
        *,
        augment: bool = False,
        seed: int = 0,
        crop_radius: float | None = None,
        max_points: int | None = None,
        crop_radius_min: float | None = None,
        drop: float = 0.1,
        jitter_sigma: float = 0.01,
        roll_pitch_deg: float = 3.0,
    ) -> None:
        self.clouds = clouds
        self.i = pairs["i"].to_numpy().astype(np.int64)
        self.j = pairs["j"].to_numpy().astype(np.int64)
        self.T = transforms_of(pairs["T_j_i"])
        self.augment = augment
        self.seed = seed
        self.epoch = 0
        if crop_radius_min is not None and (crop_radius is None or crop_radius_min > crop_radius):
            raise ValueError(f"crop_radius_min {crop_radius_min} needs crop_radius >= it")
        self.crop_radius = crop_radius
        self.crop_radius_min = crop_radius_min
        self.max_points = max_points
        self.drop = drop
        self.jitter_sigma = jitter_sigma
        self.roll_pitch_deg = roll_pitch_deg

    def set_epoch(self, epoch: int) -> None:
        """Draw new augmentations (and subsets) for ``epoch``."""
        self.epoch = epoch

    def __len__(self) -> int:
        return len(self.i)

    def __getitem__(self, k: int) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        if not 0 <= k < len(self):
            raise IndexError(f"pair {k} out of range (0..{len(self) - 1})")
        rng = np.random.default_rng([self.seed, self.epoch, k])
        T = self.T[k]
        radius = self.crop_radius
        if self.crop_radius_min is not None and radius is not None:
            drawn = rng.uniform(self.crop_radius_min, radius)
            radius = min(radius, max(drawn, 1.5 * float(np.linalg.norm(T[:3, 3]))))
        a = crop_cloud(self.clouds[self.i[k]], rng, radius, self.max_points)
        b = crop_cloud(self.clouds[self.j[k]], rng, radius, self.max_points)
        if self.augment:
            a, b, T = augment_pair(
                a,
                b,
                T,
                rng,
                drop=self.drop,
                jitter_sigma=self.jitter_sigma,
                roll_pitch_deg=self.roll_pitch_deg,
            )
        return (
            torch.from_numpy(np.ascontiguousarray(a, dtype=np.float32)),
            torch.from_numpy(np.ascontiguousarray(b, dtype=np.float32)),
            torch.from_numpy(T.astype(np.float32)),
        )


def training_pairs(
    work_dir: Path,
    truth_path: Path,
    *,
    session_map: Mapping[str, str] | None = None,
    sessions: Sequence[str] | None = None,
    tolerance_ns: int = 0,
    **mine_options: Any,
) -> tuple[pl.DataFrame, list[F32], pl.DataFrame]:
    """``(keyframes with T_world_sensor, their clouds, mine_pairs table)`` for a work directory.

    ``mine_options`` go to ``mine_pairs`` (``max_distance``, ``min_overlap``, ...).
    """
    keyframes = attach_ground_truth(
        load_keyframes(work_dir, sessions), load_ground_truth(truth_path, session_map), tolerance_ns
    )
    clouds = clouds_of(keyframes["points"])
    pairs = mine_pairs(
        transforms_of(keyframes["T_world_sensor"]),
        keyframes["session"].to_numpy(),
        clouds=clouds,
        **mine_options,
    )
    return keyframes, clouds, pairs
