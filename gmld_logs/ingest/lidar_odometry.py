"""LiDAR odometry (KISS-ICP) for logs whose clouds come without any pose source.

A raw recording (a driver's ``/velodyne_points`` and nothing else) has no poses to place its
clouds. ``gmld ingest`` then runs KISS-ICP (Vizzo et al. 2023, ``kiss-icp`` on PyPI) over every
cloud of the points topic in stamp order and uses its poses as the session's odometry: the
sensor's pose in the frame of its first scan (``lidar_odom``). Keyframes are then selected and
written exactly as for a pose topic.

Odometry that cannot follow the scans is refused, not written: a log with too few scans, a scan
with too few points left after KISS-ICP's voxel filter, a scan that after registration hardly
overlaps the one before it (too few correspondences), or a registered motion whose velocity jumps
between consecutive scans by more than a vehicle or a hand-held scanner can accelerate. Each gives
one :class:`LogContentError` line naming the log, the topic and the scan. What the checks cannot
see is a degenerate scene (a long featureless corridor or tunnel) where the registration slides
smoothly along its free direction.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from gmld_logs.errors import LogContentError
from gmld_logs.ingest.options import IngestOptions
from gmld_logs.io.pointcloud2 import CloudDecodeError, decode_pointcloud2, header_stamp_ns
from gmld_logs.io.ros_poses import frame_name
from gmld_logs.io.source import LogSource, MessageDecodeError
from gmld_logs.records import PoseTrack, RawMessage, TransformRecord

KISS_ICP = "lidar odometry (kiss-icp)"  # the pose source recorded in the sessions table
ODOM_FRAME = "lidar_odom"  # the odometry frame: the sensor's pose at the first scan
BOOTSTRAP_SCANS = 2  # scans read ahead: the motion between the first two seeds the odometry
START_THRESHOLD = 0.5  # KISS-ICP's first correspondence scale (voxels) once the velocity is seeded
SEED_RESOLUTION = 0.25  # GICP seed: downsampling, in voxels
SEED_THREADS = 2
OVERLAP_POINTS = 15_000  # points of the previous scan kept for the overlap check (a stride)

Announce = Callable[[str], None]


@dataclass
class OdometryRun:
    """What KISS-ICP made of one points topic: a pose per scan and how close it came to a check.

    ``fewest_points``, ``least_overlap``, ``jump`` and ``jump_turn`` (the largest departure from
    the constant-velocity prediction, as a share of what the check allows) are the worst values
    met over the scans: how close the log came to a refusal.
    """

    track: PoseTrack
    scans: int
    seconds: float
    voxel_size: float
    fewest_points: int
    least_overlap: float
    jump: float
    jump_turn: float
    seed_fit: float | None = None  # GICP inlier share of the seed; None: KISS-ICP's own start
    skipped: int = 0
    notes: list[str] = field(default_factory=list)

    @property
    def ms_per_scan(self) -> float:
        return 1000.0 * self.seconds / max(self.scans, 1)

    def summary(self) -> str:
        """One line for the session's notes."""
        start = (
            f"started from a GICP seed ({self.seed_fit:.0%} inliers)"
            if self.seed_fit is not None
            else "started at rest (no GICP seed)"
        )
        return (
            f"poses from KISS-ICP LiDAR odometry: {self.scans} scans, "
            f"{self.ms_per_scan:.0f} ms a scan, voxel {self.voxel_size:g} m, {start}; worst scan: "
            f"{self.fewest_points} points after the voxel filter, {self.least_overlap:.0%} "
            f"overlap with the scan before, jumps {self.jump:.0%} (translation) and "
            f"{self.jump_turn:.0%} (rotation) of the allowed"
        )


def voxel_size(options: IngestOptions) -> float:
    """KISS-ICP's map voxel (m): the option, else KISS-ICP's own rule (max range / 100)."""
    if options.lidar_odometry_voxel is not None:
        return options.lidar_odometry_voxel
    return options.lidar_odometry_max_range / 100.0


def _kiss(options: IngestOptions, initial_threshold: float | None = None) -> object:
    """A fresh KISS-ICP pipeline for ``options`` (no deskewing: clouds carry no point times);
    ``initial_threshold`` replaces KISS-ICP's first correspondence scale (2 m)."""
    try:
        from kiss_icp.config import KISSConfig
        from kiss_icp.kiss_icp import KissICP
    except ImportError as err:  # pragma: no cover - a dependency of the package
        raise LogContentError(
            f"LiDAR odometry needs the kiss-icp package ({err}); pip install kiss-icp"
        ) from err
    config = KISSConfig()
    config.data.max_range = options.lidar_odometry_max_range
    config.data.min_range = options.lidar_odometry_min_range
    config.data.deskew = False
    config.mapping.voxel_size = voxel_size(options)
    if initial_threshold is not None:
        config.adaptive_threshold.initial_threshold = initial_threshold
    return KissICP(config)


def moved_by_tf(frame: str, transforms: list[TransformRecord]) -> bool:
    """True when /tf moves ``frame``: it, or a frame it hangs from by static transforms, is the
    child of a non-static transform (a pose source that ingest does not read)."""
    moving = {frame_name(t.child) for t in transforms if not t.is_static}
    parent = {frame_name(t.child): frame_name(t.parent) for t in transforms if t.is_static}
    seen: set[str] = set()
    current: str | None = frame
    while current is not None and current not in seen:
        if current in moving:
            return True
        seen.add(current)
        current = parent.get(current)
    return False


def _scans(
    source: LogSource, clouds: Iterable[RawMessage], counter: list[int]
) -> Iterator[tuple[int, str, NDArray[np.float64]]]:
    """``(stamp, frame, xyz)`` of every decodable, non-empty cloud in increasing stamp order.

    A cloud stamped at or before the one before it is left out (``counter[0]`` counts them);
    ingest pairs it with the odometry by interpolation later, or counts it as without a pose.
    """
    last = None
    for raw in clouds:
        try:
            msg = source.decode(raw)
            stamp = header_stamp_ns(msg)
            if last is not None and stamp <= last:
                counter[0] += 1
                continue
            cloud = decode_pointcloud2(msg)
        except (MessageDecodeError, CloudDecodeError):
            continue  # counted (and its error kept) when ingest reads the keyframes
        if len(cloud.xyz) == 0:
            continue
        last = stamp
        yield stamp, frame_name(msg.header.frame_id), np.asarray(cloud.xyz, dtype=np.float64)


class _Follow:
    """KISS-ICP run scan by scan, with the checks that it follows the scans."""

    def __init__(self, options: IngestOptions, where: str) -> None:
        self.options = options
        self.where = where
        self.kiss: object = _kiss(options)
        self.voxel = voxel_size(options)
        self.previous: tuple[int, NDArray[np.float64]] | None = None  # (stamp, points in odom)
        self.velocity: tuple[NDArray[np.float64], NDArray[np.float64]] | None = None
        self.last: tuple[int, NDArray[np.float64]] | None = None  # (stamp, pose) of the scan before
        self.index = 0
        self.seed_delta: NDArray[np.float64] | None = None  # the motion start_moving found
        self.seed_fit = 0.0  # its GICP inlier share
        # the worst seen: fewest points, least overlap, largest accelerations
        self.worst = [np.inf, np.inf, 0.0, 0.0]

    def start_moving(self, head: list[tuple[int, str, NDArray[np.float64]]]) -> None:
        """Seed the constant-velocity model with the motion between the first two scans.

        KISS-ICP starts at rest and with a wide correspondence scale (2 m): on a moving
        vehicle its first registrations, against a map of a scan or two, stick to the rings
        the sensor draws on the ground and fall short (on simulated 10 Hz drives by up to 2 m
        in all over the first ten scans). The motion from the first scan to the second is
        registered by GICP (small_gicp), started from the identity and from KISS-ICP's own
        first registration; the better fit seeds the velocity, and the correspondence scale
        starts at ``START_THRESHOLD`` voxels. Without a fit that keeps at least
        ``lidar_odometry_min_overlap`` of its points, KISS-ICP starts on its own.
        """
        if len(head) < 2:
            return
        import small_gicp

        probe = _kiss(self.options)
        for _, _, xyz in head[:2]:
            probe.register_frame(xyz, np.zeros(0))  # type: ignore[attr-defined]
        resolution = SEED_RESOLUTION * self.voxel
        target, tree = small_gicp.preprocess_points(
            head[0][2], resolution, num_threads=SEED_THREADS
        )
        source, _ = small_gicp.preprocess_points(head[1][2], resolution, num_threads=SEED_THREADS)
        best: tuple[float, float, NDArray[np.float64]] | None = None
        for init in (np.eye(4), np.array(probe.last_delta)):  # type: ignore[attr-defined]
            fit = small_gicp.align(
                target,
                source,
                tree,
                init_T_target_source=init,
                registration_type="GICP",
                max_correspondence_distance=self.voxel,
                num_threads=SEED_THREADS,
            )
            share = fit.num_inliers / max(1, source.size())
            error = fit.error / max(1, fit.num_inliers)
            fits = fit.converged and share >= self.options.lidar_odometry_min_overlap
            if fits and (best is None or error < best[0]):
                best = (error, share, np.array(fit.T_target_source, dtype=np.float64))
        if best is None:
            return
        self.seed_fit, self.seed_delta = best[1], best[2]
        self.kiss = _kiss(self.options, START_THRESHOLD * self.voxel)

    def _fail(self, stamp: int, why: str, hint: str) -> LogContentError:
        return LogContentError(
            f"{self.where}: LiDAR odometry (KISS-ICP) cannot follow scan {self.index} "
            f"(stamp {stamp}): {why}; {hint}"
        )

    def register(self, stamp: int, xyz: NDArray[np.float64]) -> NDArray[np.float64]:
        """The sensor pose of this scan in the odometry frame; raises when it cannot follow."""
        kiss = self.kiss
        o = self.options
        frame, source = kiss.register_frame(xyz, np.zeros(0))  # type: ignore[attr-defined]
        self.worst[0] = min(self.worst[0], len(source))
        if len(source) < o.lidar_odometry_min_points:
            raise self._fail(
                stamp,
                f"{len(source)} points left after KISS-ICP's voxel filter ({1.5 * self.voxel:g} m"
                f"), at least {o.lidar_odometry_min_points} needed",
                "a sparse or small scene wants a smaller lidar_odometry_voxel (or "
                "lidar_odometry_max_range)",
            )
        T = np.array(kiss.last_pose, dtype=np.float64)  # type: ignore[attr-defined]
        self._check_overlap(stamp, T, np.asarray(source), np.asarray(frame))
        self._check_velocity(stamp, T)
        if self.index == 0 and self.seed_delta is not None:  # the first scan is the origin
            kiss.last_delta = self.seed_delta  # type: ignore[attr-defined]
        self.index += 1
        return T

    def _check_overlap(
        self,
        stamp: int,
        T: NDArray[np.float64],
        source: NDArray[np.float64],
        frame: NDArray[np.float64],
    ) -> None:
        from scipy.spatial import cKDTree

        world = source @ T[:3, :3].T + T[:3, 3]
        if self.previous is not None:
            tree = cKDTree(self.previous[1], balanced_tree=False, compact_nodes=False)
            dist, _ = tree.query(world, distance_upper_bound=self.voxel)
            overlap = float(np.mean(np.isfinite(dist)))
            self.worst[1] = min(self.worst[1], overlap)
            if overlap < self.options.lidar_odometry_min_overlap:
                raise self._fail(
                    stamp,
                    f"after registration only {overlap:.0%} of its points lie within "
                    f"{self.voxel:g} m of the previous scan (at least "
                    f"{self.options.lidar_odometry_min_overlap:.0%} expected): too few "
                    "correspondences",
                    "the scans do not overlap (a gap in the recording, or motion too fast for "
                    "the scan rate)",
                )
        step = max(1, len(frame) // OVERLAP_POINTS)
        kept = frame[::step]
        self.previous = (stamp, kept @ T[:3, :3].T + T[:3, 3])

    def _check_velocity(self, stamp: int, T: NDArray[np.float64]) -> None:
        from scipy.spatial.transform import Rotation

        if self.last is None:
            self.last = (stamp, T)
            return
        t0, T0 = self.last
        dt = (stamp - t0) * 1e-9
        rel = np.linalg.inv(T0) @ T
        v = rel[:3, 3] / dt
        w = Rotation.from_matrix(rel[:3, :3]).as_rotvec() / dt
        self.last = (stamp, T)
        if self.velocity is not None:  # the first velocity has nothing to compare with
            v0, w0 = self.velocity
            # how far the registration lands from the constant-velocity prediction
            off_m = float(np.linalg.norm(v - v0)) * dt
            off_deg = float(np.rad2deg(np.linalg.norm(w - w0))) * dt
            o = self.options
            max_m = o.lidar_odometry_max_acceleration * dt**2 + o.lidar_odometry_jump_margin
            max_deg = (
                o.lidar_odometry_max_angular_acceleration * dt**2 + o.lidar_odometry_jump_margin_deg
            )
            self.worst[2:] = [
                max(self.worst[2], off_m / max_m),
                max(self.worst[3], off_deg / max_deg),
            ]
            if off_m > max_m or off_deg > max_deg:
                raise self._fail(
                    stamp,
                    f"its registration jumps: {off_m:.2f} m and {off_deg:.1f} deg from where the "
                    f"velocity of the scan before puts it {dt:.3f} s later (at most {max_m:.2f} m "
                    f"and {max_deg:.1f} deg: lidar_odometry_max_acceleration "
                    f"{o.lidar_odometry_max_acceleration:g} m/s^2, _max_angular_acceleration "
                    f"{o.lidar_odometry_max_angular_acceleration:g} deg/s^2 and the jump margins)",
                    "the registration lost track (scans from elsewhere, a gap, or a scene it "
                    "cannot hold on to)",
                )
        self.velocity = (v, w)


def lidar_odometry(
    source: LogSource,
    clouds: Iterable[RawMessage],
    topic: str,
    total: int,
    transforms: list[TransformRecord],
    options: IngestOptions,
    announce: Announce | None = None,
    progress: Callable[[int, int], None] | None = None,
) -> OdometryRun:
    """KISS-ICP poses of the clouds on ``topic``: ``T_lidar_odom_sensor`` at each cloud stamp.

    ``total`` is the number of messages on the topic (for the early too-few-scans check and the
    progress); ``transforms`` the log's tf, checked (in ``odometry: auto``) for a moving frame that
    would be a pose source ingest does not read.
    """
    where = f"{source.path}: {topic}"
    if options.pose_frame is not None:
        raise LogContentError(
            f"{source.path}: --pose-frame {options.pose_frame} given, but the log has no pose "
            "topic (LiDAR odometry gives the sensor's pose)"
        )
    need = options.lidar_odometry_min_scans
    too_few = (
        f"{where}: {{n}} scans, too few for LiDAR odometry (at least {need}, "
        "lidar_odometry_min_scans); record a pose topic with the clouds, or a longer log"
    )
    if total < need:
        raise LogContentError(too_few.format(n=total))
    out_of_order = [0]
    scans = _scans(source, clouds, out_of_order)
    head = [s for _, s in zip(range(BOOTSTRAP_SCANS), scans, strict=False)]
    if not head:
        raise LogContentError(too_few.format(n=0))
    frame = head[0][1]
    moved = moved_by_tf(frame, transforms)
    if options.odometry == "auto" and moved:
        raise LogContentError(
            f"{where}: no pose topic, but /tf moves the clouds' frame {frame}; ingest reads "
            "poses from a pose topic only: record one, or pass --odometry kiss-icp to use "
            "LiDAR odometry instead"
        )
    if announce is not None:
        why = (
            f"no pose source found (no pose topic, no tf moving frame {frame})"
            if options.odometry == "auto"
            else "--odometry kiss-icp (pose topics ignored)"
        )
        announce(f"{source.path}: {topic}: {why}; using KISS-ICP LiDAR odometry")
    follow = _Follow(options, where)
    start = time.perf_counter()
    follow.start_moving(head)
    stamps: list[int] = []
    poses: list[NDArray[np.float64]] = []
    for stamp, cloud_frame, xyz in [*head, *scans]:
        if cloud_frame != frame:
            raise LogContentError(
                f"{where}: clouds in frames {frame} and {cloud_frame}; LiDAR odometry needs one "
                "sensor frame per points topic"
            )
        poses.append(follow.register(stamp, xyz))
        stamps.append(stamp)
        if progress is not None:
            progress(len(stamps), total)
    seconds = time.perf_counter() - start
    if len(stamps) < need:
        raise LogContentError(too_few.format(n=len(stamps)))
    track = PoseTrack(
        topic=topic,
        msgtype="kiss-icp",
        frame=ODOM_FRAME,
        body_frame=frame,
        stamps_ns=np.asarray(stamps, dtype=np.int64),
        T_frame_body=np.stack(poses),
        frames_seen=(ODOM_FRAME,),
    )
    fewest, least, acc, ang = follow.worst
    run = OdometryRun(
        track,
        len(stamps),
        seconds,
        follow.voxel,
        int(fewest),
        float(least) if np.isfinite(least) else 1.0,
        acc,
        ang,
        seed_fit=follow.seed_fit if follow.seed_delta is not None else None,
        skipped=out_of_order[0],
    )
    if out_of_order[0]:
        run.notes.append(
            f"{out_of_order[0]} clouds stamped at or before the cloud before them: left out of "
            "the odometry"
        )
    return run
