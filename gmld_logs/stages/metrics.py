"""Figures of a run in long format (table ``metrics``): stage, metric, session, value, unit."""

from __future__ import annotations

import resource
import sys
import time
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path

import pyarrow as pa

from gmld_logs.memory import release_freed_memory, resident_bytes
from gmld_logs.tables import write_table


def peak_rss_bytes() -> int:
    """Peak resident memory of this process so far (bytes)."""
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return int(peak if sys.platform == "darwin" else peak * 1024)


@dataclass
class Metrics:
    """Rows of the ``metrics`` table, collected while a run goes."""

    rows: list[tuple[str, str, str | None, float, str]] = field(default_factory=list)

    def add(
        self, stage: str, metric: str, value: float, unit: str, session: str | None = None
    ) -> None:
        """One figure."""
        self.rows.append((stage, metric, session, float(value), unit))

    @contextmanager
    def timed(self, stage: str) -> Iterator[None]:
        """Record ``seconds``, the process's ``peak_rss`` after ``stage`` ran and its resident
        memory once the stage's freed memory is handed back (``rss_after``)."""
        t0 = time.perf_counter()
        yield
        self.add(stage, "seconds", time.perf_counter() - t0, "s")
        self.add(stage, "peak_rss", peak_rss_bytes(), "bytes")
        release_freed_memory()
        self.add(stage, "rss_after", resident_bytes(), "bytes")

    def seconds(self, stage: str) -> float:
        """Seconds recorded for ``stage`` (0 when none)."""
        return sum(r[3] for r in self.rows if r[0] == stage and r[1] == "seconds")

    def table(self) -> pa.Table:
        """The rows as a ``metrics`` table."""
        names = ["stage", "metric", "session", "value", "unit"]
        return pa.table({n: [row[i] for row in self.rows] for i, n in enumerate(names)})

    def write(self, path: Path) -> None:
        """Write ``metrics.parquet`` atomically."""
        write_table("metrics", self.table(), path)
