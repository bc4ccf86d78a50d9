"""Reuse of an ingested session: a log is read again only when it or the ingest options changed.

``ingest_log`` records the options in ``WORK/config/ingest-<session>.json``; this module adds the
log's identity (absolute path, size and modification time of every file of the log) beside it,
so that ``gmld merge`` can skip logs it has already read.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from gmld_logs.ingest.options import IngestOptions
from gmld_logs.tables import atomic_path


def log_identity(path: Path) -> dict[str, Any]:
    """Absolute path plus size and mtime of each file of the log (a file or a bag directory)."""
    path = Path(path).absolute()
    files = sorted(p for p in path.rglob("*") if p.is_file()) if path.is_dir() else [path]
    return {
        "path": str(path),
        "files": [
            [str(p.relative_to(path.parent)), p.stat().st_size, p.stat().st_mtime_ns] for p in files
        ],
    }


def _identity_path(work: Path, session: str) -> Path:
    return work / "config" / f"ingest-{session}.source.json"


def is_ingested(work: Path, session: str, log: Path, options: IngestOptions) -> bool:
    """True when ``session`` in ``work`` was ingested from this very log with these options."""
    config = work / "config" / f"ingest-{session}.json"
    identity = _identity_path(work, session)
    tables = [work / t / f"{session}.parquet" for t in ("sessions", "keyframes", "edges")]
    if not (config.is_file() and identity.is_file() and all(t.is_file() for t in tables)):
        return False
    try:
        recorded = json.loads(config.read_text()).get("ingest")
        source = json.loads(identity.read_text())
    except (OSError, json.JSONDecodeError):
        return False
    return bool(recorded == json.loads(options.model_dump_json()) and source == log_identity(log))


def record_ingested(work: Path, session: str, log: Path) -> None:
    """Remember which log ``session`` came from (after a successful ``ingest_log``)."""
    with atomic_path(_identity_path(work, session)) as tmp:
        tmp.write_text(json.dumps(log_identity(log), indent=2) + "\n")
