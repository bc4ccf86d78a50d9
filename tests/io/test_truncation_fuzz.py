"""Truncated and corrupted logs of every format: a clean ``GmldError`` naming the file, or a
consistent partial result; never another exception, and the input bytes are left untouched.

Each log is generated here (bare MCAP, ROS 2 bag with sqlite3 and with MCAP storage, ROS 1 bag
uncompressed and lz4) with small chunks, so the cuts land in chunks, on chunk boundaries, in the
indexes and in the summary. Both ``inspect_log`` and ``ingest_log`` read every cut copy.
"""

from __future__ import annotations

import hashlib
import random
import shutil
import struct
import zlib
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest

from gmld_logs.errors import GmldError
from gmld_logs.geometry.se3 import from_translation_quaternion
from gmld_logs.ingest.inspect import inspect_log
from gmld_logs.ingest.session import ingest_log
from gmld_logs.io.log_writer import LogWriter
from gmld_logs.io.mcap_log import MCAP_MAGIC
from gmld_logs.io.messages import odometry_message, tf_message, transform_stamped
from gmld_logs.io.pointcloud2 import encode_pointcloud2
from gmld_logs.tables import points_of

T0 = 1_700_000_000_000_000_000
N_CLOUDS = 10
N_POINTS = 300
PC2 = "sensor_msgs/msg/PointCloud2"
ODOM = "nav_msgs/msg/Odometry"
TF = "tf2_msgs/msg/TFMessage"

_RNG = np.random.default_rng(20240607)
CLOUDS = [_RNG.uniform(-20, 20, size=(N_POINTS, 3)).astype(np.float32) for _ in range(N_CLOUDS)]
STAMPS = [T0 + i * 100_000_000 for i in range(N_CLOUDS)]
_QUATS = np.tile([0.0, 0.0, 0.0, 1.0], (N_CLOUDS, 1)) + _RNG.normal(0, 0.05, size=(N_CLOUDS, 4))
POSES = from_translation_quaternion(
    np.column_stack([np.arange(N_CLOUDS, dtype=np.float64), np.zeros((N_CLOUDS, 2))]), _QUATS
)
T_BASE_LIDAR = from_translation_quaternion(np.array([0.1, 0.0, 0.3]), np.array([0, 0, 0, 1.0]))
CLOUD_BY_STAMP = dict(zip(STAMPS, CLOUDS, strict=True))
ORIGINAL_COUNTS = {"/points": N_CLOUDS, "/odom": N_CLOUDS, "/tf_static": 1}

# name -> (LogWriter format, compression, file or directory name)
VARIANTS: dict[str, tuple[str, str | None, str]] = {
    "mcap": ("mcap", "zstd", "log.mcap"),
    "mcap-none": ("mcap", "none", "log.mcap"),
    "ros2-sqlite3": ("ros2-sqlite3", None, "log_bag"),
    "ros2-mcap": ("ros2-mcap", None, "log_bag"),
    "ros1": ("ros1", None, "log.bag"),
    "ros1-lz4": ("ros1", "lz4", "log.bag"),
}
CHUNK_THRESHOLD = 4096  # a cloud is ~3.6 kB: about one chunk per cloud


def write_log(path: Path, fmt: str, compression: str | None) -> None:
    """A small valid session: clouds in ``lidar``, Odometry odom->base, static base->lidar."""
    with LogWriter(path, fmt, compression=compression, chunk_threshold=CHUNK_THRESHOLD) as w:
        static = tf_message([transform_stamped(T0, "base", "lidar", T_BASE_LIDAR)])
        w.write("/tf_static", TF, static, T0 - 1)
        for stamp, cloud, pose in zip(STAMPS, CLOUDS, POSES, strict=True):
            w.write("/odom", ODOM, odometry_message(stamp, "odom", "base", pose), stamp)
            w.write(
                "/points", PC2, encode_pointcloud2(cloud, stamp_ns=stamp, frame_id="lidar"), stamp
            )


def storage_file(log: Path) -> Path:
    """The file whose bytes are cut: the log itself, or a bag directory's one storage file."""
    if log.is_file():
        return log
    (store,) = [p for p in log.iterdir() if p.name != "metadata.yaml"]
    return store


@dataclass(frozen=True)
class Original:
    """A generated log and what reading it whole gives."""

    variant: str
    path: Path
    data: bytes  # bytes of the storage file
    keyframes: int


@pytest.fixture(scope="module")
def originals(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Original]:
    out: dict[str, Original] = {}
    for name, (fmt, compression, filename) in VARIANTS.items():
        root = tmp_path_factory.mktemp(f"orig-{name}")
        path = root / filename
        write_log(path, fmt, compression)
        result = ingest_log(path, root / "work")
        assert result.counts.keyframes == N_CLOUDS, name
        report = inspect_log(path)
        counts = {t["name"]: t["count"] for t in report["topics"]}
        assert counts == ORIGINAL_COUNTS, name
        out[name] = Original(name, path, storage_file(path).read_bytes(), N_CLOUDS)
    return out


def damaged_copy(orig: Original, dest: Path, data: bytes) -> Path:
    """A copy of ``orig`` whose storage file holds ``data`` (metadata.yaml kept as it was)."""
    dest.mkdir(parents=True)
    if orig.path.is_file():
        target = dest / orig.path.name
        target.write_bytes(data)
        return target
    target = dest / orig.path.name
    target.mkdir()
    shutil.copy2(orig.path / "metadata.yaml", target / "metadata.yaml")
    (target / storage_file(orig.path).name).write_bytes(data)
    return target


def _digest(path: Path) -> str:
    h = hashlib.sha256()
    files = sorted(p for p in path.rglob("*") if p.is_file()) if path.is_dir() else [path]
    for p in files:
        h.update(p.name.encode())
        h.update(p.read_bytes())
    return h.hexdigest()


def _listing(path: Path) -> list[str]:
    return sorted(str(p.relative_to(path.parent)) for p in [path, *path.rglob("*")])


def check_contract(orig: Original, log: Path, work: Path, *, check_points: bool = True) -> str:
    """Read ``log`` with inspect and ingest; returns 'ok'/'error' per reader, for the stats.

    Each call either raises a ``GmldError`` naming the log, or returns a result consistent
    with the original: no more messages or keyframes, and only the original points.
    """
    before, files = _digest(log), _listing(log)
    outcome = []
    try:
        report = inspect_log(log)
    except GmldError as err:
        assert str(log) in str(err), f"error does not name the file: {err}"
        assert "\n" not in str(err), f"error is not one line: {err!r}"
        outcome.append("error")
    else:
        assert report["path"] == str(log)
        if check_points:  # a corrupted (not cut) bag index may claim any count
            for topic in report["topics"]:
                assert topic["count"] <= ORIGINAL_COUNTS.get(topic["name"], 0), topic
        outcome.append("ok")
    try:
        result = ingest_log(log, work, session="s")
    except GmldError as err:
        assert str(log) in str(err), f"error does not name the file: {err}"
        assert "\n" not in str(err), f"error is not one line: {err!r}"
        assert not (work / "keyframes" / "s.parquet").exists()
        outcome.append("error")
    else:
        assert 0 < result.counts.keyframes <= orig.keyframes
        table = pq.read_table(work / "keyframes" / "s.parquet")
        assert table.num_rows == result.counts.keyframes
        if check_points:
            for stamp, cell in zip(table["stamp_ns"].to_pylist(), table["points"], strict=True):
                assert stamp in CLOUD_BY_STAMP
                np.testing.assert_array_equal(points_of(cell), CLOUD_BY_STAMP[stamp])
        outcome.append("ok")
    if work.exists():  # failed or not, no temporary or partial table is left behind
        leftovers = [p.name for p in work.rglob(".*")]
        assert not leftovers, leftovers
    assert _digest(log) == before, "the input log was modified by reading it"
    assert _listing(log) == files, "reading the log created or removed files next to it"
    return "/".join(outcome)


def cut_offsets(size: int, n_random: int, seed: int) -> list[int]:
    """Edge cases (empty, magic, around the end, the middle) plus a seeded random sample."""
    edges = {0, 1, 2, 4, len(MCAP_MAGIC) - 1, len(MCAP_MAGIC), len(MCAP_MAGIC) + 1, 13, 14}
    edges |= {size // 2, size // 3, size - 1, size - 2, size - 8, size - 9, size - 64, size - 512}
    rng = random.Random(seed)
    sample = set(rng.sample(range(1, size), min(n_random, size - 1)))
    return sorted(o for o in edges | sample if 0 <= o < size)


def mcap_chunk_payloads(data: bytes) -> list[tuple[int, int]]:
    """``(start, end)`` of every Chunk record's compressed payload in an MCAP file."""
    spans, pos = [], len(MCAP_MAGIC)
    while pos + 9 <= len(data):
        op, length = data[pos], struct.unpack_from("<Q", data, pos + 1)[0]
        body = pos + 9
        if op == 0x06:  # Chunk: start, end, uncompressed size, crc, compression, records
            (clen,) = struct.unpack_from("<I", data, body + 28)
            rec_len_at = body + 32 + clen
            (rlen,) = struct.unpack_from("<Q", data, rec_len_at)
            spans.append((rec_len_at + 8, rec_len_at + 8 + rlen))
        if op == 0x02:  # Footer
            break
        pos = body + length
    return spans


FAST_CUTS = 40  # random cuts per variant in the default run (plus ~15 edge cases)


@pytest.mark.parametrize("variant", list(VARIANTS))
def test_truncated_logs(originals: dict[str, Original], variant: str, tmp_path: Path) -> None:
    orig = originals[variant]
    stats: dict[str, int] = {}
    for cut in cut_offsets(len(orig.data), FAST_CUTS, seed=zlib.crc32(variant.encode())):
        log = damaged_copy(orig, tmp_path / f"cut{cut}", orig.data[:cut])
        outcome = check_contract(orig, log, tmp_path / f"work{cut}")
        stats[outcome] = stats.get(outcome, 0) + 1
    # The edge cases alone guarantee that some cuts are refused.
    assert stats.get("error/error", 0) > 0, stats


@pytest.mark.slow
@pytest.mark.parametrize("variant", list(VARIANTS))
def test_truncated_logs_exhaustive(
    originals: dict[str, Original], variant: str, tmp_path: Path
) -> None:
    orig = originals[variant]
    step = max(1, len(orig.data) // 600)
    for cut in range(0, len(orig.data), step):
        log = damaged_copy(orig, tmp_path / f"cut{cut}", orig.data[:cut])
        check_contract(orig, log, tmp_path / f"work{cut}")
        shutil.rmtree(tmp_path / f"cut{cut}")
        shutil.rmtree(tmp_path / f"work{cut}", ignore_errors=True)


def _flip(data: bytes, at: int, n: int = 4) -> bytes:
    buf = bytearray(data)
    for i in range(at, min(at + n, len(buf))):
        buf[i] ^= 0xA5
    return bytes(buf)


@pytest.mark.parametrize("variant", ["mcap", "mcap-none"])
def test_corrupted_mcap_chunks(
    originals: dict[str, Original], variant: str, tmp_path: Path
) -> None:
    """A flipped byte inside a chunk's payload fails its CRC: an error, never wrong points."""
    orig = originals[variant]
    spans = mcap_chunk_payloads(orig.data)
    assert len(spans) >= 3, "the log should have several chunks"
    rng = random.Random(7)
    picks = [spans[len(spans) // 2], spans[0], spans[-1], *rng.sample(spans, 3)]
    for i, (start, end) in enumerate(picks):
        at = rng.randrange(start, end)
        log = damaged_copy(orig, tmp_path / f"flip{i}", _flip(orig.data, at, 1))
        outcome = check_contract(orig, log, tmp_path / f"work{i}")
        assert outcome.endswith("error"), f"corrupted chunk at byte {at} was ingested"


@pytest.mark.parametrize("variant", list(VARIANTS))
def test_corrupted_bytes(originals: dict[str, Original], variant: str, tmp_path: Path) -> None:
    """Bytes flipped in the middle and elsewhere: a clean error or a partial result.

    Only MCAP chunks carry CRCs, so elsewhere a flipped payload byte may change a point
    unnoticed: the points are not compared, only counts and the error contract.
    """
    orig = originals[variant]
    size = len(orig.data)
    rng = random.Random(11)
    spots = [size // 2, size // 2 + 37, size // 4, 3 * size // 4, *rng.sample(range(size), 8)]
    for i, at in enumerate(spots):
        log = damaged_copy(orig, tmp_path / f"flip{i}", _flip(orig.data, at))
        check_contract(orig, log, tmp_path / f"work{i}", check_points=False)
