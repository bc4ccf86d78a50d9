"""The ros2msg schema text of each channel type the project writes (packaged .msg files)."""

from __future__ import annotations

from functools import cache
from importlib.resources import files

from gmld_logs.errors import OutputError

KNOWN_CHANNEL_TYPES: tuple[str, ...] = (
    "sensor_msgs/msg/PointCloud2",
    "nav_msgs/msg/Path",
    "nav_msgs/msg/Odometry",
    "geometry_msgs/msg/PoseStamped",
    "geometry_msgs/msg/PoseWithCovarianceStamped",
    "tf2_msgs/msg/TFMessage",
    "visualization_msgs/msg/MarkerArray",
)


def schema_filename(msgtype: str) -> str:
    """``sensor_msgs/msg/PointCloud2`` -> ``sensor_msgs__PointCloud2.msg``."""
    pkg, _, name = msgtype.split("/")
    return f"{pkg}__{name}.msg"


@cache
def channel_schema(msgtype: str) -> str:
    """The ros2msg definition (with ``MSG:`` sections) of a known channel type.

    Raises ``OutputError`` for a type the project does not write or a missing schema file.
    """
    if msgtype not in KNOWN_CHANNEL_TYPES:
        raise OutputError(
            f"no channel schema for message type {msgtype!r}; "
            f"known types: {', '.join(KNOWN_CHANNEL_TYPES)}"
        )
    resource = files("gmld_logs.schemas") / "channels" / schema_filename(msgtype)
    try:
        return resource.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise OutputError(
            f"channel schema file {schema_filename(msgtype)} is missing from gmld_logs.schemas; "
            "run python tools/gen_channel_schemas.py and reinstall the package"
        ) from None
