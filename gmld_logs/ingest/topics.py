"""Which topics of a log hold the clouds, the poses and tf: auto-detected or given."""

from __future__ import annotations

from dataclasses import dataclass

from gmld_logs.errors import LogContentError
from gmld_logs.io.ros_poses import CLOUD_TYPE, POSE_TYPES, TF_TYPES
from gmld_logs.records import LogInfo, TopicInfo


@dataclass(frozen=True)
class TopicSelection:
    """The topics ingest reads."""

    points_topic: str
    pose_topic: str  # empty: no pose topic (LiDAR odometry gives the poses)
    pose_type: str
    tf_topics: tuple[str, ...]


def _pick(
    info: LogInfo, types: tuple[str, ...], given: str | None, what: str, flag: str, hint: str
) -> TopicInfo:
    if given is not None:
        topic = info.topic(given)
        if topic is None or topic.msgtype not in types:
            have = ", ".join(f"{t.name} ({t.msgtype})" for t in info.topics if t.msgtype in types)
            state = "is not in the log" if topic is None else f"has type {topic.msgtype}"
            raise LogContentError(
                f"{info.path}: {flag} {given} {state}; {what} topics: {have or 'none'}"
            )
        return topic
    candidates = [t for t in info.topics if t.msgtype in types and t.count > 0]
    if not candidates:
        raise LogContentError(f"{info.path}: no {what} messages ({hint})")
    most = max(t.count for t in candidates)
    best = [t for t in candidates if t.count == most]
    if len(best) > 1:
        names = ", ".join(f"{t.name} ({t.msgtype})" for t in best)
        raise LogContentError(
            f"{info.path}: several {what} topics with {most} messages: {names}; "
            f"choose one with {flag}"
        )
    return best[0]


def select_topics(
    info: LogInfo,
    points_topic: str | None = None,
    pose_topic: str | None = None,
    odometry: str = "none",
) -> TopicSelection:
    """Auto-detect (the topic of each needed type with most messages) or check the given topics.

    ``odometry`` (``IngestOptions.odometry``): ``none`` needs a pose topic; ``auto`` gives an
    empty ``pose_topic`` when the log has no pose messages (ingest then runs LiDAR odometry);
    ``kiss-icp`` always gives an empty one.
    """
    clouds = _pick(
        info,
        (CLOUD_TYPE,),
        points_topic,
        "sensor_msgs/PointCloud2",
        "--points-topic",
        "gmld needs keyframe or scan clouds",
    )
    tf_topics = tuple(t.name for t in info.topics if t.msgtype in TF_TYPES and t.count > 0)
    has_poses = any(t.msgtype in POSE_TYPES and t.count > 0 for t in info.topics)
    if odometry == "kiss-icp" or (odometry == "auto" and pose_topic is None and not has_poses):
        return TopicSelection(clouds.name, "", "", tf_topics)
    poses = _pick(
        info,
        POSE_TYPES,
        pose_topic,
        "pose (Odometry, PoseStamped, PoseWithCovarianceStamped, Path)",
        "--pose-topic",
        "clouds without poses cannot be placed by a pose topic; record odometry or keyframe "
        "poses, or let ingest run LiDAR odometry on the clouds (--odometry auto, the default)",
    )
    return TopicSelection(clouds.name, poses.name, poses.msgtype, tf_topics)
