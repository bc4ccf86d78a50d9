"""The explicit registry of log formats, chosen from the path and checked by magic bytes."""

from __future__ import annotations

from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

from gmld_logs.errors import LogReadError
from gmld_logs.io.mcap_log import MCAP_MAGIC, McapLog
from gmld_logs.io.rosbag_log import HINTS, SQLITE_MAGIC, RosbagLog
from gmld_logs.io.source import LIBRARY_READ_ERRORS, LogSource, describe

ROS1_MAGIC = b"#ROSBAG V2.0\n"


def _magic(path: Path, size: int = 16) -> bytes:
    with path.open("rb") as f:
        return f.read(size)


@dataclass(frozen=True)
class LogFormat:
    """One readable format: how a path is recognised and how it is opened."""

    name: str
    description: str
    matches: Callable[[Path], bool]
    opener: Callable[[Path], LogSource]
    magic: bytes | None = None


FORMATS: tuple[LogFormat, ...] = (
    LogFormat(
        "ros2",
        "ROS 2 bag directory (metadata.yaml with sqlite3 or MCAP storage)",
        lambda p: p.is_dir() and (p / "metadata.yaml").is_file(),
        lambda p: RosbagLog(p, "ros2"),
    ),
    LogFormat(
        "ros1",
        "ROS 1 bag (.bag: uncompressed, lz4 or bz2 chunks)",
        lambda p: p.is_file() and p.suffix == ".bag",
        lambda p: RosbagLog(p, "ros1"),
        ROS1_MAGIC,
    ),
    LogFormat(
        "mcap",
        "bare MCAP file (.mcap, ros2 profile, CDR)",
        lambda p: p.is_file() and p.suffix == ".mcap",
        McapLog,
        MCAP_MAGIC,
    ),
)

WHAT_WE_READ = "a .mcap file, a ROS 1 .bag file or a ROS 2 bag directory with metadata.yaml"


def detect_format(path: Path) -> LogFormat:
    """The format of ``path``; a one-line ``LogReadError`` when it is none we read."""
    if not path.exists():
        raise LogReadError(f"{path}: no such file or directory; check the path")
    if path.is_dir():
        fmt = next((f for f in FORMATS if f.matches(path)), None)
        if fmt is None:
            raise LogReadError(
                f"{path}: a directory without metadata.yaml is no ROS 2 bag; pass {WHAT_WE_READ}"
            )
        return fmt
    if path.stat().st_size == 0:
        raise LogReadError(
            f"{path}: zero-byte file, nothing was recorded in it; "
            "check that the recording finished and was copied whole"
        )
    head = _magic(path)
    by_suffix = next((f for f in FORMATS if f.matches(path)), None)
    if by_suffix is not None:
        if by_suffix.magic is not None and not head.startswith(by_suffix.magic):
            raise LogReadError(
                f"{path}: not a {by_suffix.description} (bad magic bytes); "
                "the file is damaged or mislabelled"
            )
        return by_suffix
    if head.startswith(SQLITE_MAGIC):
        raise LogReadError(
            f"{path}: a ROS 2 storage file; pass its bag directory "
            "(the folder with metadata.yaml) instead"
        )
    by_magic = next((f for f in FORMATS if f.magic and head.startswith(f.magic)), None)
    if by_magic is None:
        raise LogReadError(f"{path}: not a log gmld can read; pass {WHAT_WE_READ}")
    return by_magic


def open_source(path: Path) -> LogSource:
    """Open ``path`` read-only with the reader of its format."""
    path = Path(path)
    fmt = detect_format(path)
    try:
        return fmt.opener(path)
    except LogReadError:
        raise
    except LIBRARY_READ_ERRORS as err:
        hint = HINTS.get(fmt.name, "the file may be truncated or corrupted")
        raise LogReadError(
            f"{path}: cannot open as {fmt.description} ({describe(err)}); {hint}"
        ) from err


@contextmanager
def open_log(path: Path) -> Iterator[LogSource]:
    """Context manager around :func:`open_source` that always closes the log."""
    source = open_source(path)
    try:
        yield source
    finally:
        source.close()
