"""Builders of the ROS 2 message objects (rosbags) the project writes: poses, paths, TF, markers.

Transforms are ``(4, 4)`` float64 matrices ``T_parent_child``; stamps are integer nanoseconds.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from gmld_logs.geometry.se3 import to_translation_quaternion
from gmld_logs.io.pointcloud2 import make_header
from gmld_logs.io.typestore import ros2_typestore

MARKER_LINE_LIST = 5
MARKER_ADD = 0


def _types() -> Any:
    return ros2_typestore().types


def _poses(T: ArrayLike) -> list[Any]:
    """``geometry_msgs/msg/Pose`` objects for ``(N, 4, 4)`` transforms (vectorised conversion)."""
    types = _types()
    point, quat, pose = (
        types["geometry_msgs/msg/Point"],
        types["geometry_msgs/msg/Quaternion"],
        types["geometry_msgs/msg/Pose"],
    )
    trans, quats = to_translation_quaternion(np.asarray(T, dtype=np.float64).reshape(-1, 4, 4))
    return [
        pose(
            position=point(x=t[0], y=t[1], z=t[2]), orientation=quat(x=q[0], y=q[1], z=q[2], w=q[3])
        )
        for t, q in zip(trans.tolist(), quats.tolist(), strict=True)
    ]


def pose_message(T: ArrayLike) -> Any:
    """A ``geometry_msgs/msg/Pose`` from one ``(4, 4)`` transform."""
    return _poses(T)[0]


def _covariance(cov: ArrayLike | None) -> NDArray[np.float64]:
    if cov is None:
        return np.zeros(36, dtype=np.float64)
    out = np.asarray(cov, dtype=np.float64)
    if out.size != 36:
        raise ValueError(f"covariance must be 6x6 (36 values), got shape {out.shape}")
    return out.reshape(36).copy()


def pose_stamped(stamp_ns: int, frame_id: str, T: ArrayLike) -> Any:
    """A ``geometry_msgs/msg/PoseStamped``."""
    return _types()["geometry_msgs/msg/PoseStamped"](
        header=make_header(stamp_ns, frame_id), pose=pose_message(T)
    )


def pose_with_covariance_stamped(
    stamp_ns: int, frame_id: str, T: ArrayLike, covariance6x6: ArrayLike | None = None
) -> Any:
    """A ``geometry_msgs/msg/PoseWithCovarianceStamped`` (covariance row-major, x y z rx ry rz)."""
    types = _types()
    return types["geometry_msgs/msg/PoseWithCovarianceStamped"](
        header=make_header(stamp_ns, frame_id),
        pose=types["geometry_msgs/msg/PoseWithCovariance"](
            pose=pose_message(T), covariance=_covariance(covariance6x6)
        ),
    )


def path_message(
    stamps_ns: ArrayLike, T_frame_sensor: ArrayLike, frame_id: str, stamp_ns: int
) -> Any:
    """A ``nav_msgs/msg/Path``: one stamped pose per row of ``(N, 4, 4)`` ``T_frame_sensor``."""
    stamps = np.asarray(stamps_ns, dtype=np.int64).reshape(-1)
    poses = _poses(T_frame_sensor)
    if len(poses) != stamps.size:
        raise ValueError(f"{stamps.size} stamps for {len(poses)} poses")
    ps = _types()["geometry_msgs/msg/PoseStamped"]
    stamped = [
        ps(header=make_header(s, frame_id), pose=p)
        for s, p in zip(stamps.tolist(), poses, strict=True)
    ]
    return _types()["nav_msgs/msg/Path"](header=make_header(stamp_ns, frame_id), poses=stamped)


def transform_stamped(stamp_ns: int, parent: str, child: str, T: ArrayLike) -> Any:
    """A ``geometry_msgs/msg/TransformStamped`` carrying ``T_parent_child``."""
    types = _types()
    trans, quat = to_translation_quaternion(np.asarray(T, dtype=np.float64))
    t, q = trans.tolist(), quat.tolist()
    transform = types["geometry_msgs/msg/Transform"](
        translation=types["geometry_msgs/msg/Vector3"](x=t[0], y=t[1], z=t[2]),
        rotation=types["geometry_msgs/msg/Quaternion"](x=q[0], y=q[1], z=q[2], w=q[3]),
    )
    return types["geometry_msgs/msg/TransformStamped"](
        header=make_header(stamp_ns, parent), child_frame_id=child, transform=transform
    )


def tf_message(transforms: Sequence[Any]) -> Any:
    """A ``tf2_msgs/msg/TFMessage`` of ``TransformStamped`` objects."""
    return _types()["tf2_msgs/msg/TFMessage"](transforms=list(transforms))


def odometry_message(
    stamp_ns: int,
    frame_id: str,
    child_frame_id: str,
    T: ArrayLike,
    covariance6x6: ArrayLike | None = None,
) -> Any:
    """A ``nav_msgs/msg/Odometry`` with pose ``T_frame_child``, zero twist."""
    types = _types()
    vec = types["geometry_msgs/msg/Vector3"]
    twist = types["geometry_msgs/msg/Twist"](
        linear=vec(x=0.0, y=0.0, z=0.0), angular=vec(x=0.0, y=0.0, z=0.0)
    )
    return types["nav_msgs/msg/Odometry"](
        header=make_header(stamp_ns, frame_id),
        child_frame_id=child_frame_id,
        pose=types["geometry_msgs/msg/PoseWithCovariance"](
            pose=pose_message(T), covariance=_covariance(covariance6x6)
        ),
        twist=types["geometry_msgs/msg/TwistWithCovariance"](
            twist=twist, covariance=np.zeros(36, dtype=np.float64)
        ),
    )


def line_marker(
    stamp_ns: int,
    frame_id: str,
    segments: ArrayLike,
    *,
    ns: str,
    marker_id: int = 0,
    color: Sequence[float] = (0.0, 1.0, 0.0, 1.0),
    width: float = 0.05,
) -> Any:
    """One ``visualization_msgs/msg/Marker`` LINE_LIST (action ADD) of ``(M, 2, 3)`` segments."""
    types = _types()
    seg = np.asarray(segments, dtype=np.float64)
    if seg.ndim != 3 or seg.shape[1:] != (2, 3):
        raise ValueError(f"segments must be (M, 2, 3), got shape {seg.shape}")
    point = types["geometry_msgs/msg/Point"]
    points = [point(x=x, y=y, z=z) for x, y, z in seg.reshape(-1, 3).tolist()]
    r, g, b, a = (float(c) for c in color)
    vec = types["geometry_msgs/msg/Vector3"]
    header = make_header(stamp_ns, frame_id)
    return types["visualization_msgs/msg/Marker"](
        header=header,
        ns=ns,
        id=int(marker_id),
        type=MARKER_LINE_LIST,
        action=MARKER_ADD,
        pose=pose_message(np.eye(4)),
        scale=vec(x=float(width), y=0.0, z=0.0),
        color=types["std_msgs/msg/ColorRGBA"](r=r, g=g, b=b, a=a),
        lifetime=types["builtin_interfaces/msg/Duration"](sec=0, nanosec=0),
        frame_locked=False,
        points=points,
        colors=[],
        texture_resource="",
        texture=types["sensor_msgs/msg/CompressedImage"](
            header=header, format="", data=np.zeros(0, dtype=np.uint8)
        ),
        uv_coordinates=[],
        text="",
        mesh_resource="",
        mesh_file=types["visualization_msgs/msg/MeshFile"](
            filename="", data=np.zeros(0, dtype=np.uint8)
        ),
        mesh_use_embedded_materials=False,
    )


def marker_array(markers: Sequence[Any]) -> Any:
    """A ``visualization_msgs/msg/MarkerArray`` of ``Marker`` objects."""
    return _types()["visualization_msgs/msg/MarkerArray"](markers=list(markers))


def line_markers(
    stamp_ns: int,
    frame_id: str,
    segments: ArrayLike,
    ns: str,
    *,
    color: Sequence[float] = (0.0, 1.0, 0.0, 1.0),
    width: float = 0.05,
    marker_id: int = 0,
) -> Any:
    """A ``MarkerArray`` holding one LINE_LIST marker of ``(M, 2, 3)`` segments."""
    return marker_array(
        [
            line_marker(
                stamp_ns, frame_id, segments, ns=ns, marker_id=marker_id, color=color, width=width
            )
        ]
    )
