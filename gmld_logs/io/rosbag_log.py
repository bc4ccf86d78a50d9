"""Reader for ROS 2 bag directories (sqlite3 or MCAP storage, split) and ROS 1 bags, on rosbags."""

from __future__ import annotations

from collections.abc import Collection, Iterator
from pathlib import Path
from typing import Any

from rosbags.highlevel import AnyReader

from gmld_logs.errors import LogReadError
from gmld_logs.io.source import LIBRARY_READ_ERRORS, MessageDecodeError
from gmld_logs.io.typestore import ros2_typestore
from gmld_logs.records import LogInfo, RawMessage, TopicInfo

HINTS = {
    "ros1": "the bag may be truncated or corrupted; `rosbag reindex` can repair an unindexed bag",
    "ros2": "the bag may be truncated or corrupted; check metadata.yaml against its storage files",
}


class RosbagLog:
    """A ROS 1 bag or ROS 2 bag directory opened read-only through ``rosbags.highlevel``."""

    def __init__(self, path: Path, format_name: str) -> None:
        self.path = path
        self.format_name = format_name
        self._reader = AnyReader([path], default_typestore=ros2_typestore())
        self._reader.open()
        self._info: LogInfo | None = None

    def _fail(self, err: BaseException) -> LogReadError:
        return LogReadError(
            f"{self.path}: cannot read messages ({type(err).__name__}: {err}); "
            f"{HINTS[self.format_name]}"
        )

    def info(self) -> LogInfo:
        """Topics, types and counts from the bag's index or metadata."""
        if self._info is None:
            topics = tuple(
                TopicInfo(
                    name,
                    t.msgtype or "<mixed types>",
                    t.msgcount,
                    "ros1" if self.format_name == "ros1" else "cdr",
                )
                for name, t in sorted(self._reader.topics.items())
            )
            count = sum(t.count for t in topics)
            start = self._reader.start_time if count else 0
            end = self._reader.end_time - 1 if count else 0  # rosbags: end is exclusive
            self._info = LogInfo(self.path, self.format_name, start, end, topics)
        return self._info

    def messages(self, topics: Collection[str]) -> Iterator[RawMessage]:
        """Messages of ``topics`` in log-time order."""
        wanted = set(topics)
        connections = [c for c in self._reader.connections if c.topic in wanted]
        if not connections:
            return
        try:
            for connection, stamp, data in self._reader.messages(connections=connections):
                yield RawMessage(connection.topic, connection.msgtype, stamp, data)
        except LIBRARY_READ_ERRORS as err:
            raise self._fail(err) from err

    def decode(self, message: RawMessage) -> Any:
        """Deserialise with the bag's embedded definitions (Humble's when it has none)."""
        try:
            return self._reader.deserialize(bytes(message.data), message.msgtype)
        except LIBRARY_READ_ERRORS as err:
            raise MessageDecodeError(f"{type(err).__name__}: {err}") from err

    def close(self) -> None:
        """Close the bag."""
        self._reader.close()
