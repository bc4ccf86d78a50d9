"""Small synthetic field logs for the ingest tests: known trajectories, clouds and extrinsics.

Transforms are built here with scipy (not with ``gmld_logs.geometry``) so that expected values in
the tests do not come from the code under test.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray
from scipy.spatial.transform import Rotation

from gmld_logs.io.log_writer import LogWriter
from gmld_logs.io.messages import (
    odometry_message,
    path_message,
    pose_stamped,
    pose_with_covariance_stamped,
    tf_message,
    transform_stamped,
)
from gmld_logs.io.pointcloud2 import encode_pointcloud2

T0 = 1_700_000_000_000_000_000
PERIOD = 100_000_000  # 10 Hz
PC2 = "sensor_msgs/msg/PointCloud2"
ODOM = "nav_msgs/msg/Odometry"
POSE = "geometry_msgs/msg/PoseStamped"
POSE_COV = "geometry_msgs/msg/PoseWithCovarianceStamped"
PATH = "nav_msgs/msg/Path"
TF = "tf2_msgs/msg/TFMessage"

F64 = NDArray[np.float64]
F32 = NDArray[np.float32]


def make_T(rotvec: Iterable[float], translation: Iterable[float]) -> F64:
    """A 4x4 rigid transform from a rotation vector (rad) and a translation."""
    T = np.eye(4)
    T[:3, :3] = Rotation.from_rotvec(np.asarray(list(rotvec), dtype=np.float64)).as_matrix()
    T[:3, 3] = np.asarray(list(translation), dtype=np.float64)
    return T


def inv(T: F64) -> F64:
    """Inverse of one rigid transform (numpy's general inverse, independent of gmld)."""
    return np.asarray(np.linalg.inv(T), dtype=np.float64)


def apply(T: F64, points: NDArray[Any]) -> F64:
    """``T @ p`` for ``(N, 3)`` points, in float64."""
    p = np.asarray(points, dtype=np.float64)
    return p @ T[:3, :3].T + T[:3, 3]


# The lidar's extrinsic on the robot (T_base_lidar): offset and tilted.
T_BASE_LIDAR = make_T([0.02, -0.15, 1.2], [0.4, -0.1, 0.9])


def trajectory(n: int, rng: np.random.Generator, step: float = 0.5, turn: float = 0.15) -> F64:
    """``(n, 4, 4)`` poses of a random walk: steps up to ``step`` m, turns up to ``turn`` rad."""
    out = np.empty((n, 4, 4))
    T = make_T(rng.normal(scale=0.3, size=3), rng.normal(scale=1.0, size=3))
    for k in range(n):
        out[k] = T
        delta = make_T(
            rng.uniform(-turn, turn, size=3),
            [rng.uniform(0.3, 1.0) * step, rng.normal(scale=0.1 * step), 0.05 * rng.normal()],
        )
        T = T @ delta
    return out


def cloud(rng: np.random.Generator, n: int = 200) -> tuple[F32, F32]:
    """Random float32 points (within ~15 m) and intensities."""
    xyz = rng.uniform(-15.0, 15.0, size=(n, 3)).astype(np.float32)
    intensity = rng.uniform(0.0, 255.0, size=n).astype(np.float32)
    return xyz, intensity


def spd(rng: np.random.Generator, scale: float = 1e-3) -> F64:
    """A random symmetric positive-definite 6x6 covariance."""
    A = rng.normal(size=(6, 6))
    return scale * (A @ A.T + 6 * np.eye(6))


def log_path(tmp_path: Path, fmt: str, name: str = "sess") -> Path:
    """Where a log of ``fmt`` named ``name`` goes (its session id is ``name``)."""
    return tmp_path / {"mcap": f"{name}.mcap", "ros1": f"{name}.bag"}.get(fmt, name)


@dataclass
class LogBuilder:
    """Messages collected for one log, written in log-time order by :meth:`write`."""

    messages: list[tuple[int, int, str, str, Any]] = field(default_factory=list)

    def add(self, topic: str, msgtype: str, msg: Any, time_ns: int) -> None:
        self.messages.append((int(time_ns), len(self.messages), topic, msgtype, msg))

    def cloud(self, topic: str, xyz: NDArray[Any], stamp: int, frame: str, **kwargs: Any) -> None:
        self.add(
            topic, PC2, encode_pointcloud2(xyz, stamp_ns=stamp, frame_id=frame, **kwargs), stamp
        )

    def odometry(
        self,
        topic: str,
        stamp: int,
        T: F64,
        cov: F64 | None = None,
        frame: str = "odom",
        child: str = "base_link",
    ) -> None:
        self.add(topic, ODOM, odometry_message(stamp, frame, child, T, cov), stamp)

    def pose(self, topic: str, stamp: int, T: F64, frame: str = "odom") -> None:
        self.add(topic, POSE, pose_stamped(stamp, frame, T), stamp)

    def pose_cov(self, topic: str, stamp: int, T: F64, cov: F64, frame: str = "odom") -> None:
        self.add(topic, POSE_COV, pose_with_covariance_stamped(stamp, frame, T, cov), stamp)

    def path(self, topic: str, stamps: NDArray[np.int64], T: F64, stamp: int) -> None:
        self.add(topic, PATH, path_message(stamps, T, "odom", stamp), stamp)

    def static_tf(
        self, stamp: int, parent: str = "base_link", child: str = "lidar", T: F64 = T_BASE_LIDAR
    ) -> None:
        self.add("/tf_static", TF, tf_message([transform_stamped(stamp, parent, child, T)]), stamp)

    def write(self, path: Path, fmt: str, compression: str | None = None) -> Path:
        with LogWriter(path, fmt, compression=compression) as w:
            for time_ns, _, topic, msgtype, msg in sorted(self.messages, key=lambda m: m[:2]):
                w.write(topic, msgtype, msg, time_ns)
        return path


@dataclass
class OdomLog:
    """A log of Odometry (base_link in odom), /tf_static base_link->lidar and lidar clouds."""

    stamps: NDArray[np.int64]
    T_odom_base: F64
    clouds: list[F32]
    intensities: list[F32]
    covariances: list[F64 | None]
    builder: LogBuilder

    @property
    def T_odom_lidar(self) -> F64:
        return np.asarray(self.T_odom_base @ T_BASE_LIDAR, dtype=np.float64)


def odom_log(rng: np.random.Generator, n: int = 8, points: int = 150) -> OdomLog:
    """Odometry with a covariance on odd messages only (zeros otherwise); clouds at pose stamps."""
    stamps = T0 + np.arange(n, dtype=np.int64) * PERIOD
    T = trajectory(n, rng)
    b = LogBuilder()
    b.static_tf(int(stamps[0]) - 1)
    clouds, intens, covs = [], [], []
    for k, s in enumerate(stamps.tolist()):
        cov = spd(rng) if k % 2 else None
        covs.append(cov)
        b.odometry("/odom", s, T[k], cov)
        xyz, inten = cloud(rng, points)
        clouds.append(xyz)
        intens.append(inten)
        b.cloud("/lidar/points", xyz, s, "lidar", intensity=inten)
    return OdomLog(stamps, T, clouds, intens, covs, b)


def clouds_only(
    log: Path, out: Path, topic: str = "/lidar/points", keep: slice = slice(None)
) -> Path:
    """A copy of ``log`` (any format) holding only the clouds of ``topic`` (``keep`` of them): a
    raw recording, without odometry and tf. Written as bare MCAP to ``out``."""
    from gmld_logs.io.formats import open_log

    with open_log(log) as source, LogWriter(out, "mcap") as writer:
        raws = list(source.messages([topic]))[keep]
        for raw in raws:
            writer.write(topic, PC2, source.decode(raw), raw.log_time_ns)
    return out
