"""The ``LogSource`` protocol every format reader implements, and the library errors it maps."""

from __future__ import annotations

import sqlite3
import struct
from collections.abc import Collection, Iterator
from pathlib import Path
from typing import Any, Protocol

from mcap.exceptions import McapError
from rosbags.highlevel import AnyReaderError
from rosbags.rosbag1 import ReaderError as Ros1ReaderError
from rosbags.rosbag2 import ReaderError as Ros2ReaderError
from rosbags.serde import SerdeError
from rosbags.typesys import TypesysError

from gmld_logs.records import LogInfo, RawMessage

# What the parsing libraries raise on broken bytes: truncation, bad chunks, bad CRCs, bad SQL.
LIBRARY_READ_ERRORS: tuple[type[BaseException], ...] = (
    McapError,
    AnyReaderError,
    Ros1ReaderError,
    Ros2ReaderError,
    SerdeError,
    TypesysError,
    sqlite3.Error,
    struct.error,
    EOFError,
    OSError,
    ValueError,
    KeyError,
    IndexError,
    RuntimeError,
    AssertionError,
)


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
