"""Pose tracks from a log and the pose of each cloud: exact stamp, else SLERP + linear."""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from gmld_logs.errors import LogContentError
from gmld_logs.geometry.se3 import interpolate
from gmld_logs.io.ros_poses import InvalidPoseError, pose_samples, transform_records
from gmld_logs.io.source import LogSource, MessageDecodeError
from gmld_logs.records import PoseTrack, RawMessage, TransformRecord

EXACT, INTERPOLATED, NO_POSE = 1, 2, 0


@dataclass
class PoseReading:
    """What the first pass over a log found: the pose track, tf, and decode failures."""

    track: PoseTrack
    transforms: list[TransformRecord]
    pose_undecodable: int
    first_error: str


def read_poses(
    source: LogSource, messages: Iterable[RawMessage], pose_topic: str, pose_type: str
) -> PoseReading:
    """Poses and tf from ``messages`` (the pose topic and tf topics of ``source``).

    An empty ``pose_topic`` reads tf only and gives an empty track (LiDAR odometry fills it).
    """
    samples: list[tuple[int, str, str, NDArray[np.float64], NDArray[np.float64] | None]] = []
    transforms: list[TransformRecord] = []
    bad, first_error = 0, ""
    last_path: list[tuple[int, str, str, NDArray[np.float64], NDArray[np.float64] | None]] = []
    for raw in messages:
        try:
            msg = source.decode(raw)
        except MessageDecodeError as err:
            bad += 1
            first_error = first_error or f"{raw.topic} at {raw.log_time_ns}: {err}"
            continue
        try:
            if raw.topic == pose_topic:
                found = pose_samples(pose_type, msg)
                if pose_type == "nav_msgs/msg/Path":
                    last_path = found  # a growing path: the last message holds all poses
                else:
                    samples.extend(found)
            else:
                is_static = raw.topic.endswith("tf_static")
                transforms.extend(transform_records(msg, is_static=is_static))
        except InvalidPoseError as err:
            bad += 1
            first_error = first_error or f"{raw.topic} at {raw.log_time_ns}: {err}"
    if pose_type == "nav_msgs/msg/Path":
        samples = last_path
    if not pose_topic:
        empty = PoseTrack("", "", "", "", np.zeros(0, np.int64), np.zeros((0, 4, 4)))
        return PoseReading(empty, transforms, bad, first_error)
    if not samples:
        raise LogContentError(
            f"{source.path}: pose topic {pose_topic} has no decodable pose; "
            "choose another with --pose-topic"
        )
    return PoseReading(_track(source, pose_topic, pose_type, samples), transforms, bad, first_error)


def _track(
    source: LogSource,
    topic: str,
    msgtype: str,
    samples: list[tuple[int, str, str, NDArray[np.float64], NDArray[np.float64] | None]],
) -> PoseTrack:
    stamps = np.array([s[0] for s in samples], dtype=np.int64)
    frames = tuple(sorted({s[1] for s in samples}))
    if len(frames) > 1:
        raise LogContentError(
            f"{source.path}: pose topic {topic} mixes frames {', '.join(frames)}; "
            "ingest needs one odometry frame per session"
        )
    bodies = sorted({s[2] for s in samples})
    order = np.argsort(stamps, kind="stable")
    stamps = stamps[order]
    keep = np.concatenate([[True], np.diff(stamps) > 0])
    order = order[keep]
    T = np.stack([samples[i][3] for i in order])
    covs = None
    if samples[0][4] is not None:
        covs = np.stack([samples[i][4] for i in order])
    return PoseTrack(
        topic,
        msgtype,
        frames[0],
        bodies[0] if len(bodies) == 1 else "",
        stamps[keep],
        T,
        covs,
        int(np.count_nonzero(~keep)),
        frames,
    )


def pose_at(
    track: PoseTrack, stamp_ns: int, tolerance_ns: int
) -> tuple[int, NDArray[np.float64] | None, int]:
    """``(status, T_frame_body, nearest sample index)`` of the pose at ``stamp_ns``.

    Status is ``EXACT`` for a pose with the same stamp, ``INTERPOLATED`` when both bracketing
    poses lie within ``tolerance_ns``, else ``NO_POSE``.
    """
    stamps = track.stamps_ns
    i = int(np.searchsorted(stamps, stamp_ns))
    if i < len(stamps) and stamps[i] == stamp_ns:
        return EXACT, track.T_frame_body[i], i
    if (
        0 < i < len(stamps)
        and stamp_ns - stamps[i - 1] <= tolerance_ns
        and stamps[i] - stamp_ns <= tolerance_ns
    ):
        T = interpolate(
            stamps[i - 1 : i + 1],
            track.T_frame_body[i - 1 : i + 1],
            np.array([stamp_ns], dtype=np.int64),
        )[0]
        nearest = i - 1 if stamp_ns - stamps[i - 1] <= stamps[i] - stamp_ns else i
        return INTERPOLATED, T, nearest
    return NO_POSE, None, -1
