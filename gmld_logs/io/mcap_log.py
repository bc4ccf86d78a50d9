"""Reader for bare MCAP files (ros2 profile, CDR messages) on the ``mcap`` library.

Messages are deserialised with rosbags from the ``ros2msg``/``ros2idl`` schemas embedded in the
file; a channel without a schema falls back to the ROS 2 Humble definitions of its type name.
"""

from __future__ import annotations

import io
import os
import struct
import zlib
from collections.abc import Collection, Iterator
from pathlib import Path
from typing import IO, Any

from mcap.exceptions import EndOfFile
from mcap.reader import NonSeekingReader, SeekingReader
from mcap.records import Schema
from mcap.summary import Summary
from rosbags.typesys import Stores, get_types_from_idl, get_types_from_msg, get_typestore
from rosbags.typesys.store import Typestore

from gmld_logs.errors import LogReadError
from gmld_logs.io.source import LIBRARY_READ_ERRORS, MessageDecodeError, describe
from gmld_logs.io.typestore import ros2_typestore
from gmld_logs.records import LogInfo, RawMessage, TopicInfo

MCAP_MAGIC = b"\x89MCAP0\r\n"
FOOTER_RECORD_SIZE = 1 + 8 + 8 + 8 + 4  # opcode, length, summary_start, summary_offset_start, crc
READ_HINT = "the file may be truncated or corrupted; `mcap recover` can salvage what is readable"


def ros2_type_name(name: str) -> str:
    """``pkg/Type`` -> ``pkg/msg/Type``; other names unchanged."""
    parts = name.split("/")
    return f"{parts[0]}/msg/{parts[1]}" if len(parts) == 2 else name


class _BoundedFile(io.BufferedReader):
    """A read-only file that refuses reads past its end instead of allocating for them.

    The mcap library reads a record with ``read(length)`` for the length the record declares;
    a corrupted length (up to 2**64) would otherwise allocate that much memory before failing.
    """

    def __init__(self, path: Path) -> None:
        super().__init__(io.FileIO(path, "r"))
        self._size = os.fstat(self.fileno()).st_size

    def read(self, size: int | None = -1, /) -> bytes:
        if size is not None and size > self._size - self.tell():
            raise EndOfFile(f"a record of {size} bytes runs past the end of the file")
        return super().read(size)


class McapLog:
    """An MCAP file opened read-only."""

    format_name = "mcap"

    def __init__(self, path: Path) -> None:
        self.path = path
        self._file: IO[bytes] = _BoundedFile(path)
        try:
            if self._file.read(len(MCAP_MAGIC)) != MCAP_MAGIC:
                raise LogReadError(f"{path}: not an MCAP file (bad magic bytes); check the path")
            self._file.seek(0)
            self._summary = self._read_summary()
        except BaseException:
            self._file.close()
            raise
        self._typestore: Typestore | None = None
        self._info: LogInfo | None = None

    def _summary_crc_ok(self) -> bool:
        """Whether the footer's summary CRC matches (mcap does not check it); True when unset.

        The CRC covers the summary section and the footer up to its ``summary_crc`` field.
        """
        size = os.fstat(self._file.fileno()).st_size
        footer_at = size - len(MCAP_MAGIC) - FOOTER_RECORD_SIZE
        if footer_at < len(MCAP_MAGIC):
            return True  # too short for a footer: the reader reports that
        self._file.seek(footer_at)
        footer = self._file.read(FOOTER_RECORD_SIZE)
        summary_start, _, crc = struct.unpack_from("<QQI", footer, 9)
        if crc == 0 or not len(MCAP_MAGIC) <= summary_start <= footer_at:
            return crc == 0 or summary_start == 0
        self._file.seek(summary_start)
        covered = self._file.read(size - len(MCAP_MAGIC) - 4 - summary_start)
        return zlib.crc32(covered) == crc

    def _read_summary(self) -> Summary | None:
        """The summary section if the file has a complete one, else ``None`` (then we stream)."""
        try:
            if not self._summary_crc_ok():
                return None  # a corrupted summary: stream the (chunk-CRC-checked) data instead
            self._file.seek(0)
            summary = SeekingReader(self._file, validate_crcs=True).get_summary()
        except LIBRARY_READ_ERRORS:
            return None  # no footer or summary: messages are read by streaming the data section
        finally:
            self._file.seek(0)
        if summary is None:
            return None
        indexed = {cid for ci in summary.chunk_indexes for cid in ci.message_index_offsets}
        return summary if indexed <= set(summary.channels) else None

    def _fail(self, err: BaseException) -> LogReadError:
        return LogReadError(f"{self.path}: cannot read MCAP data ({describe(err)}); {READ_HINT}")

    def info(self) -> LogInfo:
        """Topics with types and counts: from the summary statistics, else by scanning the file."""
        if self._info is None:
            self._info = self._scan_info()
        return self._info

    def _scan_info(self) -> LogInfo:
        summary = self._summary
        if (
            summary is not None
            and summary.statistics is not None
            and set(summary.statistics.channel_message_counts) <= set(summary.channels)
        ):
            stats = summary.statistics
            counts = dict(stats.channel_message_counts)
            channels = summary.channels
            schemas = summary.schemas
            start, end = stats.message_start_time, stats.message_end_time
        else:
            counts, channels, schemas = {}, {}, {}
            start, end = 0, 0
            try:
                reader = NonSeekingReader(self._file, validate_crcs=True)
                for schema, channel, message in reader.iter_messages():
                    channels.setdefault(channel.id, channel)
                    if schema is not None:
                        schemas.setdefault(schema.id, schema)
                    counts[channel.id] = counts.get(channel.id, 0) + 1
                    t = message.log_time
                    start = t if not start or t < start else start
                    end = max(end, t)
            except LIBRARY_READ_ERRORS as err:
                raise self._fail(err) from err
            finally:
                self._file.seek(0)
        by_topic: dict[str, TopicInfo] = {}
        for cid, channel in sorted(channels.items()):
            schema = schemas.get(channel.schema_id)
            msgtype = ros2_type_name(schema.name) if schema is not None else "<no schema>"
            old = by_topic.get(channel.topic)
            count = counts.get(cid, 0) + (old.count if old else 0)
            by_topic[channel.topic] = TopicInfo(
                channel.topic, old.msgtype if old else msgtype, count, channel.message_encoding
            )
        return LogInfo(self.path, self.format_name, start, end, tuple(by_topic.values()))

    def messages(self, topics: Collection[str]) -> Iterator[RawMessage]:
        """Messages of ``topics``: in log-time order when indexed, else in file order."""
        wanted = set(topics)
        try:
            if self._summary is not None:
                reader: SeekingReader | NonSeekingReader = SeekingReader(
                    self._file, validate_crcs=True
                )
            else:
                reader = NonSeekingReader(self._file, validate_crcs=True)
            for schema, channel, message in reader.iter_messages(topics=list(wanted)):
                if channel.message_encoding != "cdr":
                    raise LogReadError(
                        f"{self.path}: topic {channel.topic} is encoded as "
                        f"{channel.message_encoding!r}; only CDR (ros2 profile) is supported"
                    )
                self._register(schema)
                msgtype = ros2_type_name(schema.name) if schema is not None else "<no schema>"
                yield RawMessage(channel.topic, msgtype, message.log_time, message.data)
        except LIBRARY_READ_ERRORS as err:
            raise self._fail(err) from err
        finally:
            if not self._file.closed:  # an abandoned generator is closed after the log
                self._file.seek(0)

    def _register(self, schema: Schema | None) -> None:
        if self._typestore is None:
            self._typestore = get_typestore(Stores.EMPTY)
        if schema is None:
            return
        name = ros2_type_name(schema.name)
        if name in self._typestore.fielddefs:
            return
        text = schema.data.decode("utf-8", errors="replace")
        try:
            if schema.encoding == "ros2msg":
                types = get_types_from_msg(text, name)
            elif schema.encoding == "ros2idl":
                types = get_types_from_idl(text)
            else:
                return
            self._typestore.register(types)
        except LIBRARY_READ_ERRORS:
            return  # an unparsable schema: decode() then falls back to the Humble definitions

    def decode(self, message: RawMessage) -> Any:
        """Deserialise a CDR message with the file's own schema (Humble's when it has none)."""
        store = self._typestore
        if store is None or message.msgtype not in store.fielddefs:
            store = ros2_typestore()
        try:
            return store.deserialize_cdr(bytes(message.data), message.msgtype)
        except LIBRARY_READ_ERRORS as err:
            raise MessageDecodeError(describe(err)) from err

    def close(self) -> None:
        """Close the file."""
        self._file.close()
