"""Reader for ROS 2 bag directories (sqlite3 or MCAP storage, split) and ROS 1 bags, on rosbags."""

from __future__ import annotations

import struct
from collections.abc import Collection, Iterator
from pathlib import Path
from typing import Any

import yaml
from rosbags.highlevel import AnyReader

from gmld_logs.errors import LogReadError
from gmld_logs.io.source import LIBRARY_READ_ERRORS, MessageDecodeError, describe
from gmld_logs.io.typestore import ros2_typestore
from gmld_logs.records import LogInfo, RawMessage, TopicInfo

HINTS = {
    "ros1": "the bag may be truncated or corrupted; `rosbag reindex` can repair an unindexed bag",
    "ros2": "the bag may be truncated or corrupted; check metadata.yaml against its storage files",
}

SQLITE_MAGIC = b"SQLite format 3\x00"
# rosbags' MCAP storage calls ord() on what it read: a TypeError where the file is cut.
ROSBAGS_READ_ERRORS: tuple[type[BaseException], ...] = (*LIBRARY_READ_ERRORS, TypeError)


def check_sqlite_complete(db: Path, bag: Path) -> None:
    """Refuse a cut sqlite3 storage file: SQLite reads its missing pages as zeros, silently.

    The header gives the page size and, when valid, the page count; a whole database is
    ``page_size * page_count`` bytes (at least a whole number of pages).
    """
    with db.open("rb") as f:
        head = f.read(100)
    if len(head) < 100 or not head.startswith(SQLITE_MAGIC):
        return  # not a database at all: the reader reports that
    (page_size,) = struct.unpack_from(">H", head, 16)
    page_size = 65536 if page_size == 1 else page_size
    change_counter, page_count = struct.unpack_from(">II", head, 24)
    (valid_for,) = struct.unpack_from(">I", head, 92)
    size = db.stat().st_size
    expected = page_count * page_size if valid_for == change_counter else 0
    if size < expected or (page_size and size % page_size):
        whole = f"{expected} bytes" if expected else f"whole pages of {page_size} bytes"
        raise LogReadError(
            f"{bag}: storage file {db.name} is cut short ({size} bytes, a whole database has "
            f"{whole}); the recording did not finish or the copy is incomplete"
        )


def ros2_storage_files(bag: Path) -> list[Path]:
    """The storage files metadata.yaml lists (none when it cannot be parsed: rosbags says why)."""
    try:
        meta = yaml.safe_load((bag / "metadata.yaml").read_text())
        names = meta["rosbag2_bagfile_information"]["relative_file_paths"]
        return [bag / Path(str(name)).name for name in names]
    except (OSError, yaml.YAMLError, TypeError, KeyError):
        return []


class RosbagLog:
    """A ROS 1 bag or ROS 2 bag directory opened read-only through ``rosbags.highlevel``."""

    def __init__(self, path: Path, format_name: str) -> None:
        self.path = path
        self.format_name = format_name
        if format_name == "ros2":
            for db in ros2_storage_files(path):
                if db.suffix == ".db3" and db.is_file():
                    check_sqlite_complete(db, path)
        self._reader = AnyReader([path], default_typestore=ros2_typestore())
        try:
            self._reader.open()
        except TypeError as err:  # rosbags' MCAP storage: ord() of an empty read at a cut
            raise LogReadError(
                f"{path}: cannot open as a {format_name} bag ({describe(err)}); "
                f"{HINTS[format_name]}"
            ) from err
        self._info: LogInfo | None = None

    def _fail(self, err: BaseException) -> LogReadError:
        return LogReadError(
            f"{self.path}: cannot read messages ({describe(err)}); {HINTS[self.format_name]}"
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
        except ROSBAGS_READ_ERRORS as err:
            raise self._fail(err) from err

    def decode(self, message: RawMessage) -> Any:
        """Deserialise with the bag's embedded definitions (Humble's when it has none)."""
        try:
            return self._reader.deserialize(bytes(message.data), message.msgtype)
        except LIBRARY_READ_ERRORS as err:
            raise MessageDecodeError(describe(err)) from err

    def close(self) -> None:
        """Close the bag."""
        self._reader.close()
