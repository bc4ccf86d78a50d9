"""Scan Context place descriptors of every keyframe, in ``WORK/scan_context/<session>.parquet``.

The describe stage writes them in its pass over the clouds (:class:`ScanContextWriter`; a
keyframe whose stamp is unchanged keeps its row). The candidates stage reads them for its
ring-key prefilter and Scan Context selection, verify for its yaw guess.
:func:`ensure_scan_contexts` fills a missing or stale table from the keyframe clouds (work
directories described before the table existed, stages run on their own).
"""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
from numpy.typing import NDArray

from gmld_logs.baselines.scan_context import ScanContext
from gmld_logs.errors import SchemaError, StageError
from gmld_logs.tables import TableWriter, check_table, points_of, read_table

#: The descriptor every stage uses: 20 rings x 60 sectors out to 80 m (the table's fixed size).
SCAN_CONTEXT = ScanContext()
_ROWS = 64  # rows per written batch


def scan_context_path(work: Path, session: str) -> Path:
    """Where the Scan Context descriptors of ``session`` live."""
    return work / "scan_context" / f"{session}.parquet"


def keyframes_path(work: Path, session: str) -> Path:
    """A session's keyframes table; ``StageError`` (run ingest) when it is missing."""
    path = work / "keyframes" / f"{session}.parquet"
    if not path.is_file():
        raise StageError(f"{path}: no such keyframes table; run `gmld ingest` first")
    return path


def _stored(path: Path) -> dict[int, tuple[int, NDArray[np.float32]]]:
    """``keyframe -> (stamp_ns, descriptor (rings, sectors))`` of an existing table ({} if none)."""
    if not path.is_file():
        return {}
    try:
        table = read_table("scan_context", path)
    except SchemaError:
        return {}  # an older or damaged table: recomputed
    flat = np.asarray(table["descriptor"].combine_chunks().flatten().to_numpy(), np.float32)
    descs = flat.reshape(-1, SCAN_CONTEXT.rings, SCAN_CONTEXT.sectors)
    return {
        int(k): (int(t), descs[i])
        for i, (k, t) in enumerate(
            zip(table["keyframe"].to_pylist(), table["stamp_ns"].to_pylist(), strict=True)
        )
    }


class ScanContextWriter:
    """Streams one session's table; rows of unchanged keyframes are carried over."""

    def __init__(self, work: Path, session: str) -> None:
        self.session = session
        self.path = scan_context_path(work, session)
        self._previous = _stored(self.path)
        self._writer = TableWriter("scan_context", self.path)
        self._rows: list[tuple[int, int, NDArray[np.float32]]] = []
        self.computed = 0

    def has(self, keyframe: int, stamp_ns: int) -> bool:
        """True when the previous table holds this keyframe with this stamp (then it is kept)."""
        kept = self._previous.get(keyframe)
        if kept is None or kept[0] != stamp_ns:
            return False
        self._add(keyframe, stamp_ns, kept[1])
        return True

    def add(self, keyframe: int, stamp_ns: int, points: NDArray[np.floating]) -> None:
        """Describe one keyframe cloud (sensor frame)."""
        self._add(keyframe, stamp_ns, SCAN_CONTEXT.describe(points)[0].astype(np.float32))
        self.computed += 1

    def _add(self, keyframe: int, stamp_ns: int, desc: NDArray[np.float32]) -> None:
        self._rows.append((keyframe, stamp_ns, desc))
        if len(self._rows) >= _ROWS:
            self._flush()

    def _flush(self) -> None:
        if not self._rows:
            return
        flat = np.concatenate([d.reshape(-1) for _, _, d in self._rows]).astype(np.float32)
        size = SCAN_CONTEXT.rings * SCAN_CONTEXT.sectors
        self._writer.write(
            pa.table(
                {
                    "session": pa.array([self.session] * len(self._rows), pa.string()),
                    "keyframe": pa.array([k for k, _, _ in self._rows], pa.int32()),
                    "stamp_ns": pa.array([t for _, t, _ in self._rows], pa.int64()),
                    "descriptor": pa.FixedSizeListArray.from_arrays(pa.array(flat), size),
                }
            )
        )
        self._rows.clear()

    def close(self, ok: bool = True) -> None:
        """Finish the table (``ok``) or discard it."""
        if ok:
            self._flush()
        self._writer.close(ok)


def keyframe_stamps(path: Path) -> dict[int, int]:
    """``keyframe -> stamp_ns`` of a table with those two columns (keyframes, descriptors,
    Scan Contexts); only they are read."""
    table = pq.read_table(path, columns=["keyframe", "stamp_ns"])
    return dict(zip(table["keyframe"].to_pylist(), table["stamp_ns"].to_pylist(), strict=True))


def keyframe_clouds(path: Path) -> Iterator[tuple[int, int, Any]]:
    """``(keyframe, stamp_ns, points cell)`` of every row of a keyframes table, streamed (decode
    a cell with :func:`~gmld_logs.tables.points_of` only when it is needed)."""
    for batch in pq.ParquetFile(path).iter_batches(
        columns=["keyframe", "stamp_ns", "points"], batch_size=16
    ):
        yield from zip(
            batch["keyframe"].to_pylist(),
            batch["stamp_ns"].to_pylist(),
            batch["points"],
            strict=True,
        )


def scan_contexts_in_step(work: Path, session: str) -> bool:
    """Whether ``session``'s table holds exactly its keyframes, with their stamps (reads the
    keyframe and stamp columns only)."""
    path = scan_context_path(work, session)
    if not path.is_file():
        return False
    try:
        check_table("scan_context", pq.read_schema(path).empty_table())
        stored = keyframe_stamps(path)
    except (OSError, pa.ArrowInvalid, SchemaError):
        return False  # an older or damaged table: recomputed
    return stored == keyframe_stamps(keyframes_path(work, session))


def ensure_scan_contexts(work: Path, session: str) -> int:
    """Bring ``session``'s table in step with its keyframes; returns how many were computed."""
    return _ensure(work, session)[0]


def _ensure(work: Path, session: str) -> tuple[int, dict[int, tuple[int, NDArray[np.float32]]]]:
    """:func:`ensure_scan_contexts`, also returning the table as ``keyframe -> (stamp_ns,
    descriptor)`` (read once when it is already in step)."""
    kf_path = keyframes_path(work, session)
    path = scan_context_path(work, session)
    stored = _stored(path)
    wanted = keyframe_stamps(kf_path)
    if stored.keys() == wanted.keys() and all(stored[k][0] == t for k, t in wanted.items()):
        return 0, stored
    writer = ScanContextWriter(work, session)
    try:
        for k, t, pts in keyframe_clouds(kf_path):
            if not writer.has(int(k), int(t)):
                writer.add(int(k), int(t), points_of(pts))
    except BaseException:
        writer.close(ok=False)
        raise
    writer.close()
    return writer.computed, _stored(path)


def read_scan_contexts(
    work: Path, session: str, keyframes: NDArray[np.int64]
) -> NDArray[np.float32]:
    """Descriptors ``(N, rings, sectors)`` of ``keyframes`` (in that order), computing any that
    are missing or stale first."""
    stored = _ensure(work, session)[1]
    missing = [int(k) for k in keyframes if int(k) not in stored]
    if missing:
        raise StageError(
            f"{keyframes_path(work, session)}: keyframe {missing[0]} has no cloud; run "
            "`gmld merge` again (ingest and the later stages are out of step)"
        )
    out = np.zeros((len(keyframes), SCAN_CONTEXT.rings, SCAN_CONTEXT.sectors), np.float32)
    for i, k in enumerate(np.asarray(keyframes).tolist()):
        out[i] = stored[int(k)][1]
    return out


def ring_keys(descriptors: NDArray[np.floating]) -> NDArray[np.float32]:
    """Rotation-invariant ring keys ``(N, rings)`` of descriptors ``(N, rings, sectors)``."""
    return np.asarray(SCAN_CONTEXT.ring_key(descriptors), np.float32)
