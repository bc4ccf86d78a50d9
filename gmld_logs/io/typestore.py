"""The rosbags typestore used to (de)serialise ROS 2 messages when a log embeds no definitions."""

from __future__ import annotations

from functools import cache

from rosbags.typesys import Stores, get_typestore
from rosbags.typesys.store import Typestore


@cache
def ros2_typestore() -> Typestore:
    """ROS 2 Humble message types (std, geometry, sensor, nav, tf2, visualization msgs)."""
    return get_typestore(Stores.ROS2_HUMBLE)
