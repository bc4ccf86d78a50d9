"""Record types shared by readers, ingest and the CLI (frozen dataclasses)."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from numpy.typing import NDArray


@dataclass(frozen=True)
class TopicInfo:
    """One topic of a log: its name, message type (ROS 2 style name), count and encoding."""

    name: str
    msgtype: str
    count: int
    encoding: str = "cdr"


@dataclass(frozen=True)
class LogInfo:
    """What a log holds, as its summary or a scan of it tells."""

    path: Path
    format: str
    start_ns: int
    end_ns: int
    topics: tuple[TopicInfo, ...]
    note: str = ""

    @property
    def message_count(self) -> int:
        """Messages over all topics."""
        return sum(t.count for t in self.topics)

    @property
    def duration_ns(self) -> int:
        """Time between the first and the last message (0 for an empty log)."""
        return max(0, self.end_ns - self.start_ns) if self.message_count else 0

    def topic(self, name: str) -> TopicInfo | None:
        """The topic called ``name``, if the log has it."""
        return next((t for t in self.topics if t.name == name), None)


@dataclass(frozen=True)
class RawMessage:
    """One serialised message as it lies in the log."""

    topic: str
    msgtype: str
    log_time_ns: int
    data: bytes | memoryview


@dataclass(frozen=True)
class TransformRecord:
    """One ``geometry_msgs/TransformStamped``: ``T_parent_child`` at ``stamp_ns``."""

    stamp_ns: int
    parent: str
    child: str
    T_parent_child: NDArray[np.float64]
    is_static: bool


@dataclass
class PoseTrack:
    """A pose stream: ``T_frame_body`` at increasing stamps, with optional 6x6 covariances.

    Covariances are in ROS order (x, y, z, rotation about x, y, z); ``None`` when the message
    type has none. ``body_frame`` is empty when the message type does not name it.
    """

    topic: str
    msgtype: str
    frame: str
    body_frame: str
    stamps_ns: NDArray[np.int64]
    T_frame_body: NDArray[np.float64]
    covariances: NDArray[np.float64] | None = None
    n_duplicates: int = 0
    frames_seen: tuple[str, ...] = field(default_factory=tuple)
