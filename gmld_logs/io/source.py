"""The ``LogSource`` protocol every format reader implements, and the library errors it maps."""

from __future__ import annotations

import sqlite3
import struct
import sys
from collections.abc import Collection, Iterator
from pathlib import Path
from typing import Any, Protocol

import apsw
import zstandard
from mcap.exceptions import McapError
from rosbags.highlevel import AnyReaderError
from rosbags.rosbag1 import ReaderError as Ros1ReaderError
from rosbags.rosbag2 import ReaderError as Ros2ReaderError
from rosbags.serde import SerdeError
from rosbags.typesys import TypesysError

from gmld_logs.records import LogInfo, RawMessage

if sys.version_info >= (3, 14):
    from compression.zstd import ZstdError
else:
    from backports.zstd import ZstdError

# What the parsing libraries raise on broken bytes: truncation, bad chunks, bad CRCs, bad SQL.
LIBRARY_READ_ERRORS: tuple[type[BaseException], ...] = (
    McapError,
    AnyReaderError,
    Ros1ReaderError,
    Ros2ReaderError,
    SerdeError,
    TypesysError,
    sqlite3.Error,
    apsw.Error,  # rosbags reads ROS 2 sqlite3 storage with apsw, not sqlite3
    zstandard.ZstdError,  # mcap's zstd chunks
    ZstdError,  # rosbags' zstd (ROS 2 bag file/message compression, MCAP storage chunks)
    struct.error,
    EOFError,
    OSError,
    ValueError,
    OverflowError,  # a corrupted size passed to a C decompressor
    MemoryError,  # a corrupted record length: rosbags' readers try to allocate it in one piece
    KeyError,
    IndexError,
    RuntimeError,
    AssertionError,
)


MAX_DETAIL = 160


def describe(err: BaseException) -> str:
    """``Type: message`` of a library error on one short line (some quote whole schemas)."""
    text = " ".join(str(err).split())
    if len(text) > MAX_DETAIL:
        text = text[: MAX_DETAIL - 3] + "..."
    return f"{type(err).__name__}: {text}" if text else type(err).__name__


class MessageDecodeError(Exception):
    """One message cannot be deserialised; ingest skips and counts it."""


class LogSource(Protocol):
    """An opened log: its summary, its messages in log-time order, and their decoding."""

    path: Path
    format_name: str

    def info(self) -> LogInfo:
        """Topics, types, counts and time span."""
        ...

    def messages(self, topics: Collection[str]) -> Iterator[RawMessage]:
        """Serialised messages of ``topics``."""
        ...

    def decode(self, message: RawMessage) -> Any:
        """Deserialise one message (raises ``MessageDecodeError``)."""
        ...

    def close(self) -> None:
        """Release the file handles."""
        ...
