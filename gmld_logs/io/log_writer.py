"""Write a field log in any format the readers accept: bare MCAP, ROS 2 bag (sqlite3 / mcap), ROS 1.

For tests and the simulator. Outputs appear atomically: files are written under a temporary
sibling name and bag directories inside a temporary sibling directory, then renamed into place
only when the writer closes without error.
"""

from __future__ import annotations

import os
import shutil
from contextlib import suppress
from functools import cache
from pathlib import Path
from types import TracebackType
from typing import Literal, cast

from rosbags.interfaces import Connection
from rosbags.rosbag1 import Writer as Bag1Writer
from rosbags.rosbag2 import StoragePlugin
from rosbags.rosbag2 import Writer as Bag2Writer
from rosbags.rosbag2.enums import CompressionFormat, CompressionMode
from rosbags.typesys import Stores, get_typestore
from rosbags.typesys.store import Typestore

from gmld_logs.errors import OutputError
from gmld_logs.io.mcap_writer import (
    Compression,
    Ros2McapWriter,
    check_output_path,
    temp_path_for,
)
from gmld_logs.io.typestore import ros2_typestore

LogFormat = Literal["mcap", "ros2-sqlite3", "ros2-mcap", "ros1"]
LOG_FORMATS: tuple[str, ...] = ("mcap", "ros2-sqlite3", "ros2-mcap", "ros1")

# Accepted ``compression`` values per format (None always means the format's default).
COMPRESSIONS: dict[str, tuple[str, ...]] = {
    "mcap": ("zstd", "lz4", "none"),
    "ros2-sqlite3": ("none", "zstd-file", "zstd-message"),
    "ros2-mcap": ("none", "zstd-file", "zstd-message", "zstd-storage"),
    "ros1": ("none", "lz4", "bz2"),
}
_BAG2_MODES = {
    "zstd-file": CompressionMode.FILE,
    "zstd-message": CompressionMode.MESSAGE,
    "zstd-storage": CompressionMode.STORAGE,
}
_BAG1_FORMATS = {"lz4": Bag1Writer.CompressionFormat.LZ4, "bz2": Bag1Writer.CompressionFormat.BZ2}


@cache
def ros1_typestore() -> Typestore:
    """The ROS 2 types with the ROS 1 ``std_msgs/Header`` (with ``seq``), for ROS 1 definitions.

    Message definitions and md5 sums generated from it match ROS 1 for the common types.
    """
    store = get_typestore(Stores.EMPTY)
    header = get_typestore(Stores.ROS1_NOETIC).fielddefs["std_msgs/msg/Header"]
    store.register({**ros2_typestore().fielddefs, "std_msgs/msg/Header": header})
    return store


class LogWriter:
    """Context manager writing ROS 2 message objects to a new log of format ``fmt``.

    ``fmt`` is one of ``LOG_FORMATS``; ``compression`` one of ``COMPRESSIONS[fmt]``.
    ``chunk_threshold`` (bytes per chunk, ROS 1 and bare MCAP) lets tests make multi-chunk logs.
    """

    def __init__(
        self,
        path: str | os.PathLike[str],
        fmt: str,
        *,
        compression: str | None = None,
        overwrite: bool = False,
        chunk_threshold: int | None = None,
    ) -> None:
        if fmt not in LOG_FORMATS:
            raise OutputError(f"unknown log format {fmt!r}; use one of {', '.join(LOG_FORMATS)}")
        if compression is not None and compression not in COMPRESSIONS[fmt]:
            raise OutputError(
                f"compression {compression!r} is not available for {fmt}; "
                f"use one of {', '.join(COMPRESSIONS[fmt])}"
            )
        self.path = Path(path)
        self.fmt = fmt
        if fmt == "ros1" and self.path.suffix != ".bag":
            raise OutputError(f"ROS 1 bag {self.path} must have the .bag suffix; rename it")
        self._overwrite = overwrite
        self._closed = False
        self._mcap: Ros2McapWriter | None = None
        self._bag: Bag1Writer | Bag2Writer | None = None
        self._connections: dict[str, tuple[str, Connection]] = {}
        if fmt == "mcap":
            self._mcap = Ros2McapWriter(
                self.path,
                overwrite=overwrite,
                compression=cast(Compression, compression or "zstd"),
                chunk_size=chunk_threshold or 1 << 20,
            )
            return
        self._check_target()
        if fmt == "ros1":
            self._tmp = temp_path_for(self.path)
            self._bag = self._open_bag1(compression, chunk_threshold)
        else:
            # The bag's storage file is named after its directory: write inside a temp parent.
            self._tmp = temp_path_for(self.path) / self.path.name
            self._tmp.parent.mkdir()
            self._bag = self._open_bag2(compression)

    def _check_target(self) -> None:
        if self.fmt == "ros1":
            check_output_path(self.path, overwrite=self._overwrite)
            return
        if not self.path.parent.is_dir():
            raise OutputError(
                f"cannot write {self.path}: directory {self.path.parent} does not exist; create it"
            )
        if self.path.exists() and not self._overwrite:
            raise OutputError(
                f"{self.path} exists already; remove it or pass overwrite=True (--overwrite)"
            )

    def _open_bag1(self, compression: str | None, chunk_threshold: int | None) -> Bag1Writer:
        bag = Bag1Writer(self._tmp)
        if compression in _BAG1_FORMATS:
            bag.set_compression(_BAG1_FORMATS[compression])
        if chunk_threshold is not None:
            bag.chunk_threshold = int(chunk_threshold)
        bag.open()
        return bag

    def _open_bag2(self, compression: str | None) -> Bag2Writer:
        plugin = StoragePlugin.SQLITE3 if self.fmt == "ros2-sqlite3" else StoragePlugin.MCAP
        bag = Bag2Writer(self._tmp, version=Bag2Writer.VERSION_LATEST, storage_plugin=plugin)
        if compression in _BAG2_MODES:
            bag.set_compression(_BAG2_MODES[compression], CompressionFormat.ZSTD)
        try:
            bag.open()
        except BaseException:
            shutil.rmtree(self._tmp.parent, ignore_errors=True)
            raise
        return bag

    def _connection(self, topic: str, msgtype: str) -> Connection:
        known = self._connections.get(topic)
        if known is not None:
            if known[0] != msgtype:
                raise OutputError(
                    f"topic {topic!r} in {self.path} already carries {known[0]}, not {msgtype}; "
                    "write each type to its own topic"
                )
            return known[1]
        if isinstance(self._bag, Bag1Writer):
            msgdef, md5 = ros1_typestore().generate_msgdef(msgtype)
            conn = self._bag.add_connection(topic, msgtype, msgdef=msgdef, md5sum=md5)
        else:
            assert self._bag is not None
            conn = self._bag.add_connection(topic, msgtype, typestore=ros2_typestore())
        self._connections[topic] = (msgtype, conn)
        return conn

    def write(self, topic: str, msgtype: str, msg: object, time_ns: int) -> None:
        """Append one ROS 2 message object (rosbags) to ``topic`` at log time ``time_ns``."""
        if self._closed:
            raise OutputError(f"log writer for {self.path} is already closed")
        if self._mcap is not None:
            self._mcap.write(topic, msgtype, msg, int(time_ns))
            return
        store = ros2_typestore()
        if msgtype not in store.types:
            raise OutputError(f"unknown message type {msgtype!r} for {self.path}")
        conn = self._connection(topic, msgtype)
        data = store.serialize_cdr(msg, msgtype, little_endian=True)
        if isinstance(self._bag, Bag1Writer):
            data = store.cdr_to_ros1(data, msgtype)
        assert self._bag is not None
        self._bag.write(conn, int(time_ns), data)

    def close(self) -> None:
        """Finish the log and move it into place."""
        if self._closed:
            return
        self._closed = True
        if self._mcap is not None:
            self._mcap.close()
            return
        assert self._bag is not None
        try:
            self._bag.close()
            self._install()
        except BaseException as exc:
            self._discard()
            if isinstance(exc, OSError):
                raise OutputError(f"cannot write {self.path}: {exc}") from exc
            raise

    def _install(self) -> None:
        if self.path.exists():
            if not self._overwrite:
                raise OutputError(f"{self.path} appeared while writing; not overwriting it")
            if self.path.is_dir() and not self.path.is_symlink():
                shutil.rmtree(self.path)
            elif self.fmt != "ros1":
                self.path.unlink()
        self._tmp.replace(self.path)
        if self.fmt != "ros1":
            self._tmp.parent.rmdir()

    def _discard(self) -> None:
        if self.fmt == "ros1":
            self._tmp.unlink(missing_ok=True)
        else:
            shutil.rmtree(self._tmp.parent, ignore_errors=True)

    def abort(self) -> None:
        """Discard everything written; no output and no temporary file remain."""
        if self._closed:
            return
        self._closed = True
        if self._mcap is not None:
            self._mcap.abort()
            return
        assert self._bag is not None
        try:
            self._bag.abort()
        finally:
            self._discard()

    def __del__(self) -> None:
        # A writer dropped without close() must not leave its temporary output behind.
        if getattr(self, "_bag", None) is not None and not getattr(self, "_closed", True):
            with suppress(Exception):
                self.abort()

    def __enter__(self) -> LogWriter:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        if exc_type is None:
            self.close()
        else:
            self.abort()
