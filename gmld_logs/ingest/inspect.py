"""What a log holds and what ingest would pick from it, as plain data for the CLI and scripts."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from gmld_logs.errors import LogContentError
from gmld_logs.ingest.topics import select_topics
from gmld_logs.io.formats import FORMATS, open_log


def _empty_file_report(path: Path) -> dict[str, Any]:
    fmt = next((f.name for f in FORMATS if f.matches(path)), "unknown")
    return {
        "path": str(path),
        "format": fmt,
        "empty": True,
        "duration_s": 0.0,
        "message_count": 0,
        "topics": [],
        "ingest": None,
        "note": "zero-byte file: nothing was recorded",
    }


def inspect_log(path: Path) -> dict[str, Any]:
    """Format, duration, topics with types and counts, and ingest's pick (or why it has none).

    Raises ``LogReadError`` for a log that cannot be read; a zero-byte file is reported empty.
    """
    path = Path(path)
    if path.is_file() and path.stat().st_size == 0:
        return _empty_file_report(path)
    with open_log(path) as source:
        info = source.info()
    report: dict[str, Any] = {
        "path": str(path),
        "format": info.format,
        "empty": info.message_count == 0,
        "start_ns": info.start_ns,
        "end_ns": info.end_ns,
        "duration_s": info.duration_ns / 1e9,
        "message_count": info.message_count,
        "topics": [
            {"name": t.name, "type": t.msgtype, "count": t.count, "encoding": t.encoding}
            for t in info.topics
        ],
        "ingest": None,
        "note": "",
    }
    if info.message_count == 0:
        report["note"] = "the log holds no messages"
        return report
    try:
        sel = select_topics(info)
    except LogContentError as err:
        report["note"] = str(err).removeprefix(f"{path}: ")
    else:
        report["ingest"] = {
            "points_topic": sel.points_topic,
            "pose_topic": sel.pose_topic,
            "pose_type": sel.pose_type,
            "tf_topics": list(sel.tf_topics),
        }
    return report
