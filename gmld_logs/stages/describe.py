"""The describe stage: keypoints and local descriptors for every keyframe of a work directory.

Reads ``WORK/keyframes/<session>.parquet``, writes ``WORK/descriptors/<session>-<method>.parquet``
and, in the same pass over the clouds, the Scan Context table (:mod:`.scan_contexts`).
A keyframe already described by the same model (``model_id``) is kept, not recomputed; a row is
kept only for the same keyframe index and cloud stamp (a re-ingested log may renumber them).
"""

from __future__ import annotations

from collections import deque
from collections.abc import Callable, Iterable
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, Protocol, runtime_checkable

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq
from numpy.typing import NDArray

from gmld_logs.errors import ConfigError, SchemaError, StageError
from gmld_logs.memory import kept_heap
from gmld_logs.stages.scan_contexts import (
    ScanContextWriter,
    keyframe_clouds,
    keyframe_stamps,
    scan_contexts_in_step,
)
from gmld_logs.tables import (
    TableWriter,
    check_table,
    points_column,
    points_of,
    read_table,
)

if TYPE_CHECKING:
    from gmld_logs.stages.describe_workers import DescribeWorkers

Progress = Callable[[int, int], None]


@dataclass(frozen=True)
class KeyframeDescription:
    """What a describer finds in one keyframe (sensor frame)."""

    keypoints: NDArray[np.float32]  # (n, 3)
    descriptors: NDArray[np.float32]  # (n, D)
    covariances: NDArray[np.float32]  # (n, 3, 3)
    normals: NDArray[np.float32]  # (n, 3)


class Describer(Protocol):
    """A descriptor method: the learned model or a classical baseline."""

    method: str
    model_id: str

    def describe(self, points: NDArray[np.float32]) -> KeyframeDescription:
        """Keypoints and descriptors of one keyframe's points."""
        ...


@runtime_checkable
class PreparingDescriber(Protocol):
    """A describer whose CPU work on a cloud (``prepare``) can run ahead of its model (``run``):
    ``describe(points) == run(prepare(points))``."""

    def prepare(self, points: NDArray[np.float32]) -> Any:
        """The model's input for one keyframe's points (CPU, thread-safe)."""
        ...

    def run(self, prepared: Any) -> KeyframeDescription:
        """The description of a prepared keyframe."""
        ...


def descriptors_path(work: Path, session: str, method: str) -> Path:
    """Where the descriptors of ``session`` by ``method`` live."""
    return work / "descriptors" / f"{session}-{method}.parquet"


def _in_step(path: Path, keyframes: Path, model_id: str) -> bool:
    """Whether a descriptors table holds exactly the keyframes of ``keyframes``, with their
    stamps, all described by ``model_id`` (reads three columns only)."""
    if not path.is_file():
        return False
    try:
        check_table("descriptors", pq.read_schema(path).empty_table())
        models = pq.read_table(path, columns=["model_id"])["model_id"]
        done = keyframe_stamps(path)
    except (OSError, pa.ArrowInvalid, SchemaError):
        return False
    if len(done) != len(models) or set(models.to_pylist()) - {model_id}:
        return False  # a keyframe twice, or rows of another model
    return done == keyframe_stamps(keyframes)


def _previous(path: Path, model_id: str) -> dict[int, pa.Table]:
    if not path.exists():
        return {}
    table = read_table("descriptors", path)
    same = table.filter(pc.equal(table["model_id"], model_id))
    return {int(k): same.slice(i, 1) for i, k in enumerate(same["keyframe"].to_pylist())}


def _row(
    session: str, keyframe: int, stamp: int, describer: Describer, found: KeyframeDescription
) -> pa.Table:
    n, dim = found.descriptors.shape
    flat = pa.array(found.descriptors.astype(np.float32).reshape(-1))
    return pa.table(
        {
            "session": [session],
            "keyframe": pa.array([keyframe], pa.int32()),
            "stamp_ns": pa.array([stamp], pa.int64()),
            "method": [describer.method],
            "model_id": [describer.model_id],
            "num_keypoints": pa.array([n], pa.int32()),
            "descriptor_dim": pa.array([dim], pa.int32()),
            "keypoints": points_column([found.keypoints.astype(np.float32)]),
            "descriptors": pa.ListArray.from_arrays(pa.array([0, len(flat)], pa.int32()), flat),
            "covariances": pa.ListArray.from_arrays(
                pa.array([0, n], pa.int32()),
                pa.FixedSizeListArray.from_arrays(
                    pa.array(found.covariances.astype(np.float32).reshape(-1)), 9
                ),
            ),
            "normals": points_column([found.normals.astype(np.float32)]),
        }
    )


def describe_session(
    work: Path,
    session: str,
    describer: Describer,
    progress: Progress | None = None,
    batch: int = 1,
    workers: DescribeWorkers | None = None,
) -> tuple[int, int]:
    """Describe every keyframe of ``session``; returns ``(described now, reused)``.

    With ``workers`` (a pool of processes holding the same describer) up to twice as many
    keyframes as workers are described at once, in the worker processes; the rows are the same,
    in the same order (``batch`` is then ignored).

    With ``batch`` > 1 and a :class:`PreparingDescriber`, up to ``batch`` keyframes are prepared
    ahead of the model by as many threads (voxelisation and neighbour search overlap the model);
    the rows are the same, in the same order."""
    if batch < 1:
        raise ConfigError(f"describe batch {batch}: must be at least 1")
    kf_path = work / "keyframes" / f"{session}.parquet"
    if not kf_path.exists():
        raise StageError(f"{kf_path}: no such keyframes table; run `gmld ingest` first")
    out = descriptors_path(work, session, describer.method)
    total = pq.ParquetFile(kf_path).metadata.num_rows
    if _in_step(out, kf_path, describer.model_id) and scan_contexts_in_step(work, session):
        if progress is not None:
            progress(total, total)
        return 0, total  # nothing to describe: the tables are left as they are
    previous = _previous(out, describer.model_id)
    writer = TableWriter("descriptors", out)
    places = ScanContextWriter(work, session)
    preparer = (
        describer
        if workers is None and batch > 1 and isinstance(describer, PreparingDescriber)
        else None
    )
    pool = ThreadPoolExecutor(max_workers=batch) if preparer is not None else None
    window = 2 * workers.workers if workers is not None else batch if pool is not None else 0
    # keyframes in order: (keyframe, stamp, kept row or None, prepared-input future or points)
    pending: deque[tuple[int, int, pa.Table | None, Any]] = deque()
    done = new = 0

    def finish() -> None:
        nonlocal done, new
        keyframe, stamp, kept, job = pending.popleft()
        if kept is None:
            if workers is not None and isinstance(job, Future):
                found = workers.result(job, f"{kf_path}: keyframe {keyframe}")
            elif preparer is not None and isinstance(job, Future):
                found = preparer.run(job.result())
            else:
                found = describer.describe(job)
            kept = _row(session, keyframe, stamp, describer, found)
            new += 1
        writer.write(kept)
        done += 1
        if progress is not None:
            progress(done, total)

    with kept_heap():  # each keyframe frees and reallocates the same large tensors
        try:
            for keyframe, stamp, pts in keyframe_clouds(kf_path):
                kept = previous.get(keyframe)
                if kept is None or kept["stamp_ns"][0].as_py() != stamp:
                    kept = None
                placed = places.has(keyframe, stamp)
                job: Any = None
                if kept is None or not placed:  # decode the cloud only when it is needed
                    points = points_of(pts)
                    if not placed:
                        places.add(keyframe, stamp, points)
                    if kept is None:
                        job = points
                        if workers is not None:
                            job = workers.submit(points)
                        elif pool is not None and preparer is not None:
                            job = pool.submit(preparer.prepare, points)
                pending.append((keyframe, stamp, kept, job))
                while len(pending) > window:
                    finish()
            while pending:
                finish()
        except BaseException:
            for *_, job in pending:
                if isinstance(job, Future):
                    job.cancel()
            if pool is not None:
                pool.shutdown(wait=True, cancel_futures=True)
            writer.close(ok=False)
            places.close(ok=False)
            raise
    if pool is not None:
        pool.shutdown()
    writer.close()
    places.close()
    return new, done - new


def read_descriptions(
    path: Path, keyframes: Iterable[int] | None = None
) -> list[tuple[int, KeyframeDescription]]:
    """``(keyframe, description)`` for every row of a descriptors table (only the rows of
    ``keyframes`` when given: the others are not decoded)."""
    if keyframes is None:
        table = read_table("descriptors", path)
    else:
        wanted = sorted({int(k) for k in keyframes})
        if not wanted:
            return []
        try:
            table = pq.read_table(path, filters=[("keyframe", "in", wanted)])
        except (OSError, pa.ArrowInvalid) as err:
            raise SchemaError(
                f"{path}: cannot read descriptors ({err}); re-run `gmld describe`"
            ) from err
        table = check_table("descriptors", table)
    out = []
    for row in range(table.num_rows):
        n = table["num_keypoints"][row].as_py()
        dim = table["descriptor_dim"][row].as_py()

        def values(col: str, row: int = row) -> NDArray[np.float32]:
            values = table[col][row].values
            while pa.types.is_nested(values.type):
                values = values.flatten()
            return np.asarray(values.to_numpy(), np.float32)

        out.append(
            (
                table["keyframe"][row].as_py(),
                KeyframeDescription(
                    values("keypoints").reshape(n, 3),
                    values("descriptors").reshape(n, dim),
                    values("covariances").reshape(n, 3, 3),
                    values("normals").reshape(n, 3),
                ),
            )
        )
    return out
