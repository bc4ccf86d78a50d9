"""Pose and tf messages to arrays: Odometry, PoseStamped, PoseWithCovariance, Path, TFMessage."""

from __future__ import annotations

from typing import Any

import numpy as np
from numpy.typing import NDArray

from gmld_logs.geometry.se3 import from_translation_quaternion
from gmld_logs.io.pointcloud2 import header_stamp_ns
from gmld_logs.records import TransformRecord

POSE_TYPES = (
    "nav_msgs/msg/Odometry",
    "geometry_msgs/msg/PoseStamped",
    "geometry_msgs/msg/PoseWithCovarianceStamped",
    "nav_msgs/msg/Path",
)
TF_TYPES = ("tf2_msgs/msg/TFMessage", "tf/msg/tfMessage")
TF_TOPICS = ("/tf", "/tf_static", "tf", "tf_static")
CLOUD_TYPE = "sensor_msgs/msg/PointCloud2"


def frame_name(frame_id: str) -> str:
    """ROS 1 frames may carry a leading slash; ``/base_link`` and ``base_link`` are one frame."""
    return frame_id.lstrip("/")


class InvalidPoseError(ValueError):
    """A pose or transform that is no rigid motion (zero or non-finite quaternion, NaN position)."""


def _matrix(translation: NDArray[np.float64], quat: NDArray[np.float64]) -> NDArray[np.float64]:
    norm = float(np.linalg.norm(quat))
    if not (np.isfinite(translation).all() and np.isfinite(norm) and norm > 1e-6):
        raise InvalidPoseError(f"not a rigid pose: translation {translation}, quaternion {quat}")
    return from_translation_quaternion(translation, quat)


def _pose_matrix(pose: Any) -> NDArray[np.float64]:
    p, q = pose.position, pose.orientation
    return _matrix(np.array([p.x, p.y, p.z]), np.array([q.x, q.y, q.z, q.w]))


def _covariance(values: Any) -> NDArray[np.float64]:
    return np.asarray(values, dtype=np.float64).reshape(6, 6)


def pose_samples(
    msgtype: str, msg: Any
) -> list[tuple[int, str, str, NDArray[np.float64], NDArray[np.float64] | None]]:
    """``(stamp_ns, frame, body_frame, T_frame_body, covariance | None)`` for each pose in ``msg``.

    ``body_frame`` is empty where the type does not name it (all but Odometry). A Path gives all
    its poses; the caller keeps the last message of a growing path.
    """
    if msgtype == "nav_msgs/msg/Odometry":
        return [
            (
                header_stamp_ns(msg),
                frame_name(msg.header.frame_id),
                frame_name(msg.child_frame_id),
                _pose_matrix(msg.pose.pose),
                _covariance(msg.pose.covariance),
            )
        ]
    if msgtype == "geometry_msgs/msg/PoseWithCovarianceStamped":
        return [
            (
                header_stamp_ns(msg),
                frame_name(msg.header.frame_id),
                "",
                _pose_matrix(msg.pose.pose),
                _covariance(msg.pose.covariance),
            )
        ]
    if msgtype == "geometry_msgs/msg/PoseStamped":
        return [
            (
                header_stamp_ns(msg),
                frame_name(msg.header.frame_id),
                "",
                _pose_matrix(msg.pose),
                None,
            )
        ]
    if msgtype == "nav_msgs/msg/Path":
        path_frame = frame_name(msg.header.frame_id)
        return [
            (
                header_stamp_ns(p),
                frame_name(p.header.frame_id) or path_frame,
                "",
                _pose_matrix(p.pose),
                None,
            )
            for p in msg.poses
        ]
    raise ValueError(f"not a pose type: {msgtype}")


def transform_records(msg: Any, is_static: bool) -> list[TransformRecord]:
    """Every ``TransformStamped`` of a TFMessage as records."""
    out = []
    for tf in msg.transforms:
        t, q = tf.transform.translation, tf.transform.rotation
        T = _matrix(np.array([t.x, t.y, t.z]), np.array([q.x, q.y, q.z, q.w]))
        out.append(
            TransformRecord(
                header_stamp_ns(tf),
                frame_name(tf.header.frame_id),
                frame_name(tf.child_frame_id),
                T,
                is_static,
            )
        )
    return out
