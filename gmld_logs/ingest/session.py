"""Ingest one log: pick topics, read poses and tf, pair clouds with poses, write the tables."""

from __future__ import annotations

import json
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
from numpy.typing import NDArray

from gmld_logs import __version__
from gmld_logs.errors import LogContentError
from gmld_logs.geometry.se3 import inverse, rotation_angle, transform_points
from gmld_logs.ingest.edges import default_information, g2o_edges, odometry_edges
from gmld_logs.ingest.lidar_odometry import KISS_ICP, Announce, lidar_odometry
from gmld_logs.ingest.options import IngestOptions
from gmld_logs.ingest.poses import EXACT, NO_POSE, PoseReading, pose_at, read_poses
from gmld_logs.ingest.topics import TopicSelection, select_topics
from gmld_logs.io.formats import open_log
from gmld_logs.io.pointcloud2 import CloudDecodeError, decode_pointcloud2, header_stamp_ns
from gmld_logs.io.ros_poses import frame_name
from gmld_logs.io.source import LogSource, MessageDecodeError
from gmld_logs.io.tf_tree import TfTree
from gmld_logs.records import RawMessage
from gmld_logs.tables import (
    TableWriter,
    atomic_path,
    points_column,
    schema_version,
    transforms_column,
    write_table,
)

TABLES = ("sessions", "keyframes", "edges", "tf")
Progress = Callable[[int, int], None]


def session_id(path: Path) -> str:
    """The log's file or directory name without extension."""
    return path.name[: -len(path.suffix)] if path.suffix in (".mcap", ".bag") else path.name


def table_path(work: Path, table: str, session: str) -> Path:
    """Where table ``table`` of ``session`` lives in a work directory."""
    return work / table / f"{session}.parquet"


def _partial_path(work: Path, table: str, session: str) -> Path:
    """Where table ``table`` of ``session`` is staged until every table of it is written."""
    final = table_path(work, table, session)
    return final.with_name(f".{final.name}.partial")


READ_ONCE_BUDGET_BYTES = 1 << 29
WRITE_KEYFRAMES = 32  # keyframes (rounded up to whole row groups) buffered per Parquet write


class CloudBuffer:
    """Cloud messages met in the pose pass, kept while they fit a memory budget.

    A log whose clouds fit is read once; a larger one is read a second time for its clouds, so
    memory stays bounded whatever the log's size.
    """

    def __init__(self, topic: str, budget_bytes: int = READ_ONCE_BUDGET_BYTES) -> None:
        self.topic = topic
        self.budget = budget_bytes
        self.kept: list[RawMessage] | None = []
        self.size = 0

    def keep_clouds(self, messages: Iterable[RawMessage]) -> Iterator[RawMessage]:
        """Pass on every message but the clouds, which are kept (or dropped over budget)."""
        for raw in messages:
            if raw.topic != self.topic:
                yield raw
            elif self.kept is not None:
                self.size += len(raw.data)
                if self.size > self.budget:
                    self.kept = None
                else:
                    self.kept.append(raw)

    def clouds(self, source: LogSource) -> Iterable[RawMessage]:
        """The kept clouds, or a second read of the cloud topic when they did not fit."""
        if self.kept is not None:
            return self.kept
        return source.messages([self.topic])


@dataclass
class Counts:
    """What happened to the clouds of one session."""

    clouds_read: int = 0
    keyframes: int = 0
    exact_poses: int = 0
    interpolated_poses: int = 0
    skipped_no_pose: int = 0
    skipped_undecodable: int = 0
    skipped_empty: int = 0
    skipped_by_selection: int = 0
    nonfinite_points_dropped: int = 0
    first_errors: list[str] = field(default_factory=list)


@dataclass
class _Frames:
    """Frames of a session and the extrinsics resolved per cloud frame."""

    odom: str
    body: str
    sensor_default: str
    tf: TfTree
    resolved: dict[str, tuple[str, NDArray[np.float64]]] = field(default_factory=dict)

    def sensor_of(self, source: LogSource, cloud_frame: str) -> tuple[str, NDArray[np.float64]]:
        """``(sensor frame, T_body_sensor)`` for a cloud published in ``cloud_frame``."""
        if cloud_frame not in self.resolved:
            sensor = self.sensor_default if cloud_frame == self.odom else cloud_frame
            body = self.body or sensor
            T = self.tf.lookup(body, sensor)
            if T is None:
                raise LogContentError(
                    f"{source.path}: no tf between {body} (the poses' frame) and {sensor} (the "
                    f"clouds' frame) in the log; record the extrinsic on /tf_static, or pass "
                    f"--pose-frame {sensor} if the poses are the sensor's"
                )
            self.resolved[cloud_frame] = (sensor, T)
        return self.resolved[cloud_frame]


@dataclass
class SessionResult:
    """Summary of one ingested session."""

    session: str
    path: Path
    format: str
    topics: TopicSelection
    counts: Counts
    n_edges: int
    notes: list[str]


def _frames(reading: PoseReading, options: IngestOptions) -> _Frames:
    body = options.pose_frame or reading.track.body_frame
    sensor_default = options.sensor_frame or body or "sensor"
    return _Frames(reading.track.frame, body, sensor_default, TfTree(reading.transforms))


class _KeyframeBatch:
    """Keyframe rows collected until they are written as one row group."""

    def __init__(self, session: str) -> None:
        self.session = session
        self.clear()

    def clear(self) -> None:
        self.index: list[int] = []
        self.stamps: list[int] = []
        self.frames: list[str] = []
        self.poses: list[NDArray[np.float64]] = []
        self.points: list[NDArray[np.float32]] = []
        self.intensity: list[NDArray[np.float32] | None] = []

    def add(
        self,
        index: int,
        stamp: int,
        frame: str,
        T: NDArray[np.float64],
        points: NDArray[np.float32],
        intensity: NDArray[np.float32] | None,
    ) -> None:
        self.index.append(index)
        self.stamps.append(stamp)
        self.frames.append(frame)
        self.poses.append(T)
        self.points.append(points)
        self.intensity.append(intensity)

    def table(self) -> pa.Table:
        inten = pa.array(
            [None if i is None else i for i in self.intensity], type=pa.list_(pa.float32())
        )
        return pa.table(
            {
                "session": pa.array([self.session] * len(self.index)),
                "keyframe": pa.array(self.index, pa.int32()),
                "stamp_ns": pa.array(self.stamps, pa.int64()),
                "sensor_frame": pa.array(self.frames),
                "T_odom_sensor": transforms_column(np.stack(self.poses)),
                "num_points": pa.array([len(p) for p in self.points], pa.int32()),
                "points": points_column(self.points),
                "intensity": inten,
            }
        )


def _moved_enough(
    options: IngestOptions, last: NDArray[np.float64] | None, T: NDArray[np.float64]
) -> bool:
    if last is None or not options.selects_keyframes:
        return True
    step = inverse(last) @ T
    far = (
        options.keyframe_distance is not None
        and float(np.linalg.norm(step[:3, 3])) > options.keyframe_distance
    )
    turned = (
        options.keyframe_angle is not None
        and float(np.rad2deg(rotation_angle(step))) > options.keyframe_angle
    )
    return far or turned


def _read_keyframes(
    source: LogSource,
    clouds: Iterable[RawMessage],
    session: str,
    topics: TopicSelection,
    reading: PoseReading,
    frames: _Frames,
    options: IngestOptions,
    writer: TableWriter,
    progress: Progress | None,
) -> tuple[Counts, NDArray[np.float64], list[NDArray[np.float64] | None], str]:
    counts = Counts()
    track = reading.track
    tol = round(options.pose_tolerance_s * 1e9)
    total = source.info().topic(topics.points_topic)
    total_n = total.count if total else 0
    batch = _KeyframeBatch(session)
    # Keyframes buffered per write (whole row groups): one Arrow table, check and write call
    # a keyframe cost 14 % of ingest time with one-keyframe row groups.
    buffered = options.batch_keyframes * max(1, -(-WRITE_KEYFRAMES // options.batch_keyframes))
    poses: list[NDArray[np.float64]] = []
    covs: list[NDArray[np.float64] | None] = []
    last_T: NDArray[np.float64] | None = None
    first_sensor = ""
    for raw in clouds:
        counts.clouds_read += 1
        if progress is not None:
            progress(counts.clouds_read, total_n)
        try:
            msg = source.decode(raw)
        except MessageDecodeError as err:
            counts.skipped_undecodable += 1
            counts.first_errors.append(f"cloud at log time {raw.log_time_ns}: {err}")
            continue
        stamp = header_stamp_ns(msg)
        status, T_odom_body, nearest = pose_at(track, stamp, tol)
        if status == NO_POSE or T_odom_body is None:
            counts.skipped_no_pose += 1
            continue
        cloud_frame = frame_name(msg.header.frame_id)
        sensor, T_body_sensor = frames.sensor_of(source, cloud_frame)
        T_odom_sensor = T_odom_body @ T_body_sensor
        if not _moved_enough(options, last_T, T_odom_sensor):
            counts.skipped_by_selection += 1
            continue
        try:
            cloud = decode_pointcloud2(msg)
        except CloudDecodeError as err:
            counts.skipped_undecodable += 1
            counts.first_errors.append(f"cloud stamped {stamp}: {err}")
            continue
        counts.nonfinite_points_dropped += cloud.n_nonfinite
        if len(cloud.xyz) == 0:
            counts.skipped_empty += 1
            continue
        if cloud_frame == frames.odom:  # registered cloud: bring it back to the sensor frame
            points = transform_points(inverse(T_odom_sensor), cloud.xyz).astype(np.float32)
        else:
            points = cloud.xyz.astype(np.float32, copy=False)
        first_sensor = first_sensor or sensor
        batch.add(counts.keyframes, stamp, sensor, T_odom_sensor, points, cloud.intensity)
        counts.keyframes += 1
        counts.exact_poses += status == EXACT
        counts.interpolated_poses += status != EXACT
        poses.append(T_odom_sensor)
        covs.append(track.covariances[nearest] if track.covariances is not None else None)
        last_T = T_odom_sensor
        if len(batch.index) >= buffered:
            writer.write(batch.table(), row_group_size=options.batch_keyframes)
            batch.clear()
    if batch.index:
        writer.write(batch.table(), row_group_size=options.batch_keyframes)
    stacked = np.stack(poses) if poses else np.zeros((0, 4, 4))
    return counts, stacked, covs, first_sensor


def ingest_log(
    path: Path,
    work: Path,
    options: IngestOptions | None = None,
    progress: Progress | None = None,
    session: str | None = None,
    announce: Announce | None = None,
) -> SessionResult:
    """Ingest one log into ``work``; every table of the session is written atomically.

    A log without a pose source gets its poses from LiDAR odometry (``options.odometry``);
    ``announce`` is told so in one line before it runs.
    """
    options = options or IngestOptions()
    path = Path(path)
    session = session or session_id(path.absolute())
    with open_log(path) as source:
        info = source.info()
        if info.message_count == 0:
            raise LogContentError(f"{path}: the log holds no messages; nothing to ingest")
        topics = select_topics(info, options.points_topic, options.pose_topic, options.odometry)
        buffer = CloudBuffer(topics.points_topic)
        pose = [topics.pose_topic] if topics.pose_topic else []
        first_pass = source.messages([*pose, *topics.tf_topics, topics.points_topic])
        reading = read_poses(
            source, buffer.keep_clouds(first_pass), topics.pose_topic, topics.pose_type
        )
        odometry_notes: list[str] = []
        if not topics.pose_topic:  # no pose source: LiDAR odometry over every cloud
            cloud_topic = info.topic(topics.points_topic)
            run = lidar_odometry(
                source,
                buffer.clouds(source),
                topics.points_topic,
                cloud_topic.count if cloud_topic else 0,
                reading.transforms,
                options,
                announce,
                progress,
            )
            reading = replace(reading, track=run.track)
            odometry_notes = [run.summary(), *run.notes]
        frames = _frames(reading, options)
        writer = TableWriter("keyframes", _partial_path(work, "keyframes", session))
        try:
            counts, T_odom_sensor, covs, sensor = _read_keyframes(
                source,
                buffer.clouds(source),
                session,
                topics,
                reading,
                frames,
                options,
                writer,
                progress,
            )
        except BaseException:
            writer.close(ok=False)
            raise
        writer.close()
    try:
        if counts.keyframes == 0:
            raise LogContentError(_no_keyframes_message(path, topics, counts))
        notes = [*odometry_notes, *_notes(reading, frames, counts)]
        lidar = not topics.pose_topic
        n_edges = _write_edges(path, work, session, options, T_odom_sensor, covs, notes, lidar)
        _write_tf(work, session, reading)
        _write_session(
            work,
            session,
            path.absolute(),
            info.format,
            topics,
            reading,
            frames,
            sensor,
            counts,
            options,
            notes,
        )
        for table in TABLES:  # staged tables go into place only once all of them are written
            _partial_path(work, table, session).replace(table_path(work, table, session))
    finally:
        for table in TABLES:
            _partial_path(work, table, session).unlink(missing_ok=True)
    _write_config(work, session, options)
    return SessionResult(session, path, info.format, topics, counts, n_edges, notes)


def _no_keyframes_message(path: Path, topics: TopicSelection, counts: Counts) -> str:
    why = (
        f"{counts.clouds_read} clouds on {topics.points_topic}: {counts.skipped_no_pose} "
        f"without a pose on {topics.pose_topic}, {counts.skipped_undecodable} undecodable, "
        f"{counts.skipped_empty} empty"
    )
    return (
        f"{path}: no keyframe could be made ({why}); check the topics, or widen "
        "--pose-tolerance if clouds and poses are stamped apart"
    )


def _notes(reading: PoseReading, frames: _Frames, counts: Counts) -> list[str]:
    notes = [f"undecodable: {e}" for e in counts.first_errors[:5]]
    if reading.pose_undecodable:
        notes.append(
            f"{reading.pose_undecodable} pose/tf messages undecodable, first: {reading.first_error}"
        )
    if reading.track.n_duplicates:
        notes.append(f"{reading.track.n_duplicates} pose messages repeat a stamp; first kept")
    if not frames.body:
        notes.append(
            f"{reading.track.msgtype} does not name its frame: taken as the pose of the "
            "sensor (pass --pose-frame if it is another frame's)"
        )
    return notes


def _write_edges(
    path: Path,
    work: Path,
    session: str,
    options: IngestOptions,
    T_odom_sensor: NDArray[np.float64],
    covs: list[NDArray[np.float64] | None],
    notes: list[str],
    lidar: bool = False,
) -> int:
    n = len(T_odom_sensor)
    if options.pose_graph is not None:
        src, dst, T, info = g2o_edges(options.pose_graph, n)
        source = "g2o"
    elif lidar:  # LiDAR odometry: no covariance, the stated sigma on every edge
        sigmas = (
            options.lidar_odometry_sigma_translation,
            options.lidar_odometry_sigma_rotation_deg,
        )
        T, info, _ = odometry_edges(T_odom_sensor, [None] * n, default_information(*sigmas))
        src = np.arange(max(n - 1, 0))
        dst = src + 1
        source = "kiss-icp"
        if len(T):
            notes.append(f"LiDAR-odometry edges: sigma {sigmas[0]:g} m, {sigmas[1]:g} deg")
    else:
        default = default_information(options.sigma_translation, options.sigma_rotation_deg)
        T, info, from_cov = odometry_edges(T_odom_sensor, covs, default)
        src = np.arange(max(n - 1, 0))
        dst = src + 1
        source = "odometry"
        if len(T) and from_cov < len(T):
            notes.append(
                f"{len(T) - from_cov} of {len(T)} edges use the default information "
                f"(sigma {options.sigma_translation} m, {options.sigma_rotation_deg} deg)"
            )
    table = pa.table(
        {
            "session": pa.array([session] * len(T)),
            "from_keyframe": pa.array(src, pa.int32()),
            "to_keyframe": pa.array(dst, pa.int32()),
            "T_from_to": transforms_column(T),
            "information": pa.FixedSizeListArray.from_arrays(pa.array(info.reshape(-1)), 36),
            "source": pa.array([source] * len(T)),
        }
    )
    write_table("edges", table, _partial_path(work, "edges", session))
    return len(T)


def _write_tf(work: Path, session: str, reading: PoseReading) -> None:
    recs = reading.transforms
    table = pa.table(
        {
            "session": pa.array([session] * len(recs), pa.string()),
            "stamp_ns": pa.array([r.stamp_ns for r in recs], pa.int64()),
            "parent_frame": pa.array([r.parent for r in recs], pa.string()),
            "child_frame": pa.array([r.child for r in recs], pa.string()),
            "is_static": pa.array([r.is_static for r in recs], pa.bool_()),
            "T_parent_child": transforms_column(
                np.stack([r.T_parent_child for r in recs]) if recs else np.zeros((0, 4, 4))
            ),
        }
    )
    write_table("tf", table, _partial_path(work, "tf", session))


def _write_session(
    work: Path,
    session: str,
    path: Path,
    fmt: str,
    topics: TopicSelection,
    reading: PoseReading,
    frames: _Frames,
    sensor: str,
    counts: Counts,
    options: IngestOptions,
    notes: list[str],
) -> None:
    T_body_sensor = next((T for s, T in frames.resolved.values() if s == sensor), np.eye(4))
    edges_source = "odometry" if topics.pose_topic else KISS_ICP
    row: dict[str, Any] = {
        "session": session,
        "source_path": str(path),
        "format": fmt,
        "points_topic": topics.points_topic,
        "pose_topic": topics.pose_topic,
        "pose_type": topics.pose_type,
        "tf_topics": list(topics.tf_topics),
        "odom_frame": frames.odom,
        "body_frame": frames.body,
        "sensor_frame": sensor,
        "registered_clouds": frames.odom in frames.resolved,
        "T_body_sensor": T_body_sensor.reshape(-1).tolist(),
        "clouds_read": counts.clouds_read,
        "keyframes": counts.keyframes,
        "exact_poses": counts.exact_poses,
        "interpolated_poses": counts.interpolated_poses,
        "skipped_no_pose": counts.skipped_no_pose,
        "skipped_undecodable": counts.skipped_undecodable,
        "skipped_empty": counts.skipped_empty,
        "skipped_by_selection": counts.skipped_by_selection,
        "nonfinite_points_dropped": counts.nonfinite_points_dropped,
        "pose_messages": len(reading.track.stamps_ns) + reading.track.n_duplicates,
        "pose_undecodable": reading.pose_undecodable,
        "pose_source": f"pose topic {topics.pose_topic}" if topics.pose_topic else KISS_ICP,
        "edges_source": str(options.pose_graph) if options.pose_graph else edges_source,
        "notes": notes,
    }
    table = pa.Table.from_pylist([row])
    write_table("sessions", table, _partial_path(work, "sessions", session))


def _write_config(work: Path, session: str, options: IngestOptions) -> None:
    config = {
        "session": session,
        "gmld_logs": __version__,
        "schema_version": schema_version(),
        "ingest": json.loads(options.model_dump_json()),
    }
    target = work / "config" / f"ingest-{session}.json"
    with atomic_path(target) as tmp:
        tmp.write_text(json.dumps(config, indent=2) + "\n")
