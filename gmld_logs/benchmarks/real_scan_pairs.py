"""Registration pairs of raw real recordings (clouds only: no odometry, no ground truth).

For each recording (a log whose only cloud topic is a ``sensor_msgs/PointCloud2`` one, such as
``../shared/data/real_scans/*.mcap``):

1. every cloud in log order; KISS-ICP odometry (``kiss-icp``, its default configuration
   without deskewing: the clouds carry no per-point time) gives each one a pose;
2. the pairs ``(i, j)``, ``i < j``, whose odometry positions lie at least ``min_distance``
   apart (the KITTI registration protocol takes scans at least 10 m apart);
3. each pair's relative pose refined by GICP (small_gicp, :data:`VOXEL` clouds, correspondence
   distances 2, 1 and 0.5 m in turn) from the odometry's; the refined pose is the pair's
   reference, kept only when the refinement agrees with the odometry (moves it by at most
   :data:`MAX_SHIFT_M` and :data:`MAX_TURN_DEG`) and fits (at least :data:`MIN_INLIER_RATIO`
   of the source points within 0.5 m of the target).

The reference is the project's own estimate, not a ground truth: its errors (about 0.1 m and
0.2 deg: what the refinement changes in the odometry) are part of every TE and RE measured on it.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import polars as pl
from numpy.typing import NDArray

from gmld_logs.errors import LogContentError
from gmld_logs.geometry import se3
from gmld_logs.geometry.gicp import GicpCloud, gicp_align, preprocess
from gmld_logs.geometry.se3 import rotation_angle
from gmld_logs.io.formats import open_log
from gmld_logs.io.pointcloud2 import decode_pointcloud2
from gmld_logs.tables import points_column, transforms_column

F32 = NDArray[np.float32]
F64 = NDArray[np.float64]
CLOUD = "sensor_msgs/msg/PointCloud2"
VOXEL = 0.25
DISTANCES = (2.0, 1.0, 0.5)
MAX_SHIFT_M, MAX_TURN_DEG, MIN_INLIER_RATIO = 0.5, 1.0, 0.3


def read_clouds(path: Path) -> list[F32]:
    """The clouds of the recording's one PointCloud2 topic, in log order."""
    with open_log(path) as source:
        topics = [t.name for t in source.info().topics if t.msgtype == CLOUD]
        if len(topics) != 1:
            raise LogContentError(
                f"{path}: {len(topics)} PointCloud2 topics; a raw recording has exactly one"
            )
        return [
            np.asarray(decode_pointcloud2(source.decode(m)).xyz, np.float32)
            for m in source.messages(topics)
        ]


def odometry(clouds: list[F32]) -> F64:
    """``(n, 4, 4)`` KISS-ICP poses of the clouds (the first is the identity)."""
    from kiss_icp.config import load_config
    from kiss_icp.kiss_icp import KissICP

    config = load_config(None)
    config.data.deskew = False
    odom = KissICP(config)
    poses = []
    for cloud in clouds:
        odom.register_frame(np.asarray(cloud, np.float64), np.zeros(0))
        poses.append(np.array(odom.last_pose, np.float64))
    return np.stack(poses)


def refine(target: GicpCloud, source: GicpCloud, T_init: F64) -> tuple[F64, float]:
    """GICP from ``T_init`` (``T_target_source``), coarse to fine: the pose and inlier ratio."""
    T, ratio = T_init, 0.0
    for distance in DISTANCES:
        res = gicp_align(target, source, T, distance, 50, 2)
        T, ratio = res.T_target_source, res.inlier_ratio
    return T, ratio


def recording_pairs(path: Path, min_distance: float) -> tuple[pl.DataFrame, pl.DataFrame, int]:
    """``(keyframes, pairs, dropped)`` of one recording: keyframes ``session, points,
    T_world_sensor`` (the odometry), pairs as :func:`gmld_logs.model.pairs.mine_pairs` gives
    them (``T_j_i`` the refined reference) and the number of pairs the checks dropped."""
    clouds = read_clouds(path)
    poses = odometry(clouds)
    pos = poses[:, :3, 3]
    gicp: dict[int, GicpCloud] = {}

    def cloud(k: int) -> GicpCloud:
        if k not in gicp:
            gicp[k] = preprocess(clouds[k], VOXEL, 20, 2)
        return gicp[k]

    rows: list[tuple[int, int, float, F64]] = []
    dropped = 0
    for i in range(len(clouds)):
        for j in range(i + 1, len(clouds)):
            distance = float(np.linalg.norm(pos[i] - pos[j]))
            if distance < min_distance:
                continue
            T_odom = se3.inverse(poses[j]) @ poses[i]
            T, ratio = refine(cloud(j), cloud(i), T_odom)
            change = se3.inverse(T_odom) @ T
            agrees = (
                float(np.linalg.norm(change[:3, 3])) <= MAX_SHIFT_M
                and float(np.degrees(rotation_angle(change))) <= MAX_TURN_DEG
            )
            if agrees and ratio >= MIN_INLIER_RATIO:
                rows.append((i, j, distance, T))
            else:
                dropped += 1
    session = path.stem
    keyframes = pl.DataFrame(
        {
            "session": [session] * len(clouds),
            "points": pl.Series(points_column(clouds)),
            "T_world_sensor": pl.Series(transforms_column(poses)),
        }
    )
    T_j_i = np.stack([r[3] for r in rows]) if rows else np.zeros((0, 4, 4))
    pairs = pl.DataFrame(
        {
            "i": pl.Series([r[0] for r in rows], dtype=pl.Int64),
            "j": pl.Series([r[1] for r in rows], dtype=pl.Int64),
            "session_i": pl.Series([session] * len(rows), dtype=pl.String),
            "session_j": pl.Series([session] * len(rows), dtype=pl.String),
            "T_j_i": pl.Series(transforms_column(T_j_i)),
            "distance": pl.Series([r[2] for r in rows], dtype=pl.Float64),
            "overlap": pl.Series([None] * len(rows), dtype=pl.Float64),
        }
    )
    return keyframes, pairs, dropped
