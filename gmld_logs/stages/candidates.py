"""The candidates stage (`gmld merge`, stage 1): keyframe pairs of two sessions that look alike.

Inter-scan distance (GMLD III-D): keyframes with local descriptors ``F`` (n_a x D) and ``G``
(n_b x D) have the distance matrix ``D_ij = |f_i - g_j|``; their inter-scan distance is the mean of
the ``s`` smallest entries of ``D`` (of all entries when ``n_a * n_b < s``).

Per session pair (``session_a < session_b``; ``session_a == session_b`` for intra-session pairs):

1. Both descriptor files are streamed once: a pooled global descriptor per keyframe is computed
   and the local descriptors are copied to a temporary raw float32 file, so later access to a
   block of keyframes is one plain read (no Parquet decoding) and memory stays bounded.
2. Prefilter: ``global`` retrieves the ``top_k`` nearest keyframes by global-descriptor distance
   for every keyframe of either session (both directions, union); ``exhaustive`` takes all pairs.
3. Exact inter-scan distance of every retrieved pair (see ``_Scorer``): blocks of
   ``block_keyframes`` keyframes of each session are held in memory as zero-padded bfloat16
   tensors; a batch of pairs with similar keypoint counts gets its similarity matrices ``F G^T``
   from one batched matmul (padding scores 0, below every threshold used, so padded rows and
   columns never enter the top ``s``, like ``+inf`` distances). Maxima over groups of 16 rows
   and column maxima give a provable bound on the s-th best entry; only entries that can still
   be among the ``s`` best (the bfloat16 rounding error is bounded rigorously) are recomputed
   exactly from the float32 descriptors, and the ``s`` smallest exact distances are averaged.
   The result equals a brute-force float64 computation to about 1e-7. On CPU, ``threads``
   batches run in parallel, each single-threaded.
4. Selection (see ``selection``): the paper's rule on the inter-scan distance
   (``select_candidates``), and with ``scan_context_select`` the same rule on the Scan Context
   distance of the pair's clouds (:mod:`.scan_contexts`), whose rotation-invariant matching
   finds the revisits that today's weakly trained descriptors rank poorly.

Memory: two blocks per session pair (float32 + bfloat16, about 0.6 GB each for 256 keyframes of
1,500 x 256) plus per-thread batch buffers; disk: the temporary raw files, as large as the
descriptors, under ``WORK/candidates/.tmp-*`` (removed at the end).

Output ``WORK/candidates/<a>__<b>-<method>.parquet`` (table ``candidates``): every retrieved pair
with its exact distance and ``selected`` flag. The Parquet schema metadata ``gmld.key`` holds a
hash of both sessions' descriptor model ids, keyframe ids and keypoint counts and of the
distance-relevant configuration; a file with the same key is reused. ``gmld.threshold`` and
``gmld.scan_context_threshold`` hold the thresholds its selection was made with: a changed
threshold only re-selects.
"""

from __future__ import annotations

import hashlib
import itertools
import json
import math
import tempfile
import threading
import time
from collections.abc import Callable, Iterable, Iterator
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import torch
from numpy.typing import NDArray
from pydantic import BaseModel, ConfigDict, Field

from gmld_logs.errors import OutputError, SchemaError, StageError
from gmld_logs.stages.describe import descriptors_path
from gmld_logs.stages.scan_contexts import SCAN_CONTEXT, read_scan_contexts, ring_keys
from gmld_logs.tables import (
    atomic_path,
    check_table,
    read_table,
    table_schema,
    writer_options,
)

#: ``progress(label, done, total)``: keyframe pairs scored so far for the session pair ``label``.
Progress = Callable[[str, int, int], None]
Pooling = Literal["mean", "gem", "mean_max"]

#: Bump when the output of an unchanged configuration changes (invalidates cached files).
STAGE_VERSION = 2
KEY_META = b"gmld.key"
THRESHOLD_META = b"gmld.threshold"
SC_THRESHOLD_META = b"gmld.scan_context_threshold"
#: Config fields that change the retrieved pairs or their distances (the cache key).
_KEY_FIELDS = {
    "method",
    "s",
    "prefilter",
    "pooling",
    "top_k",
    "intra_session",
    "min_index_gap",
    "scan_context_select",
}
#: Unit roundoff of bfloat16 (8-bit significand) and float32.
_U_BF16 = 2.0**-8
_U_F32 = 2.0**-24
#: Rows per row group of the similarity matrix (the first, full-matrix reduction).
_GROUP = 16
_SC_CHUNK = 4096  # pairs per batched Scan Context distance
#: Descriptors whose squared norms all lie within this of 1 take the similarity path.
_UNIT_TOL = 1e-2


class CandidatesConfig(BaseModel):
    """Configuration of the candidates stage.

    ``threshold`` is on the inter-scan distance (distances of L2-normalised descriptors lie in
    [0, 2]). The default 0.5 is provisional, to be calibrated on simulated sessions with ground
    truth for each trained model (it only changes ``selected``; a new value re-selects without
    rescoring). It lies between the training loss's positive (0.1) and negative (1.4) margins;
    measured on simulated data (two HDL-64E sessions of a procedural drive, 120 x 155
    keyframes, shipped weights gmld-cpu.pt): true pairs (< 5 m) median 0.50, other pairs median
    0.58 and 1 % quantile 0.20, so the shipped model cannot be calibrated: it does not separate.

    ``prefilter``: which keyframe pairs get the exact score. ``scan_context`` retrieves by the
    ring keys of Scan Context (Kim and Kim 2018: mean height per range ring, rotation
    invariant) computed from the keyframe clouds, then ranks the retrieved pairs by the exact
    score; ``global`` retrieves by pooled learned descriptors; ``exhaustive`` scores every pair.

    ``scan_context_select``: each keyframe also keeps its retrieved pair of smallest Scan Context
    distance below ``scan_context_threshold`` (``selected_by`` says which rule picked a pair).
    On the session-4 KITTI 00 benchmark the 695 pairs only the GMLD rule picked gave 1 loop
    closure, the 82 only Scan Context picked 24, the 25 both picked 15: with today's weakly
    trained descriptors the Scan Context rule finds the revisits, the learned descriptors then
    register them (``docs/benchmarks.md``). ``false`` keeps the paper's rule alone.

    ``pooling`` (global descriptor of the ``global`` prefilter): on the same data ``gem`` kept the
    exhaustive best match of 98.3 % of session_a keyframes at ``top_k`` 10 (``mean`` 97.5 %,
    ``mean_max`` 97.5 %; all 100 % at 20); measure larger sessions with
    ``tools/bench_candidates.py --work WORK``.
    """

    model_config = ConfigDict(extra="forbid", frozen=True)

    method: str = Field("gmld", description="Descriptor method (gmld or fpfh).")
    s: int = Field(256, ge=1, description="Smallest descriptor distances averaged.")
    threshold: float = Field(
        0.5, gt=0, description="Inter-scan distance below which a pair can be a candidate."
    )
    prefilter: Literal["scan_context", "global", "exhaustive"] = Field(
        "scan_context",
        description="scan_context: top_k by Scan Context ring keys of the clouds; global: "
        "top_k by pooled local descriptors; exhaustive: every pair.",
    )
    pooling: Pooling = Field(
        "gem", description="Global descriptor: mean, gem (sign-split GeM p=3) or mean_max."
    )
    top_k: int = Field(10, ge=1, description="Keyframes retrieved per keyframe and direction.")
    scan_context_select: bool = Field(
        True,
        description="Also select, per keyframe, its retrieved pair of smallest Scan Context "
        "distance (below scan_context_threshold); false: the paper's rule alone.",
    )
    scan_context_threshold: float = Field(
        0.55,
        gt=0,
        description="Scan Context distance below which a pair can be selected by "
        "scan_context_select (`gmld calibrate` calibrates it on training worlds); verify "
        "checks every pair selected.",
    )
    intra_session: bool = Field(False, description="Also pairs within each session.")
    min_index_gap: int = Field(
        50, ge=1, description="Intra-session pairs: keyframe indices at least this far apart."
    )
    batch_pairs: int = Field(8, ge=1, description="Keyframe pairs per batched matmul.")
    block_keyframes: int = Field(
        256, ge=1, description="Keyframes per session held in memory at once (bfloat16)."
    )
    matmul_dtype: Literal["bfloat16", "float32"] = Field(
        "bfloat16", description="Similarity matmul precision (results are exact either way)."
    )
    device: str = Field("cpu", description="torch device of the matmuls (cpu or cuda).")
    threads: int | None = Field(
        None,
        ge=1,
        description="Batches scored in parallel, each single-threaded on CPU "
        "(default: torch's thread count).",
    )


@dataclass(frozen=True)
class PairSummary:
    """What the stage did for one session pair."""

    session_a: str
    session_b: str
    path: Path
    rows: int
    selected: int
    status: Literal["computed", "reused", "reselected"]
    seconds: float
    #: seconds by step: load (stream descriptor files), prefilter, score (exact distances)
    timings: dict[str, float] = field(default_factory=dict)
    #: selected pairs by rule: gmld, scan_context, both
    selected_by: dict[str, int] = field(default_factory=dict)


@dataclass(frozen=True)
class CandidatesSummary:
    """Counts and seconds of one run of the stage."""

    pairs: tuple[PairSummary, ...]
    seconds: float

    @property
    def rows(self) -> int:
        """Keyframe pairs scored (all files)."""
        return sum(p.rows for p in self.pairs)

    @property
    def selected(self) -> int:
        """Loop-closure candidates (all files)."""
        return sum(p.selected for p in self.pairs)

    @property
    def selected_by(self) -> dict[str, int]:
        """Loop-closure candidates by selection rule (gmld, scan_context, both)."""
        total = {"gmld": 0, "scan_context": 0, "both": 0}
        for p in self.pairs:
            for rule, n in p.selected_by.items():
                total[rule] = total.get(rule, 0) + n
        return total

    @property
    def reused(self) -> list[tuple[str, str]]:
        """Session pairs whose file was reused (possibly re-selected), not recomputed."""
        return [(p.session_a, p.session_b) for p in self.pairs if p.status != "computed"]

    @property
    def computed(self) -> list[tuple[str, str]]:
        """Session pairs computed in this run."""
        return [(p.session_a, p.session_b) for p in self.pairs if p.status == "computed"]


def candidates_path(work: Path, session_a: str, session_b: str, method: str) -> Path:
    """Where the candidates of a session pair live (sessions in sorted order)."""
    a, b = sorted((session_a, session_b))
    return work / "candidates" / f"{a}__{b}-{method}.parquet"


# --------------------------------------------------------------------------------------------
# Descriptor files
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class _Meta:
    """The cheap columns of a descriptors file (what the cache key needs)."""

    path: Path
    keyframes: NDArray[np.int64]
    counts: NDArray[np.int64]
    model_id: str

    def fingerprint(self) -> dict[str, object]:
        digest = hashlib.sha256()
        digest.update(self.keyframes.astype("<i8").tobytes())
        digest.update(self.counts.astype("<i8").tobytes())
        return {
            "model_id": self.model_id,
            "keyframes": len(self.keyframes),
            "rows": digest.hexdigest(),
        }


def _existing(work: Path, session: str, method: str) -> Path:
    path = descriptors_path(work, session, method)
    if not path.is_file():
        raise StageError(
            f"{path}: no descriptors for session {session} ({method}); run `gmld describe {work}`"
        )
    return path


def _read_meta(work: Path, session: str, method: str) -> _Meta:
    path = _existing(work, session, method)
    try:
        table = pq.read_table(path, columns=["keyframe", "model_id", "num_keypoints"])
    except (OSError, pa.ArrowInvalid, KeyError) as err:
        raise SchemaError(f"{path}: cannot read ({err}); run `gmld merge` again") from err
    models = sorted(set(table["model_id"].to_pylist()))
    if len(models) > 1:
        raise StageError(
            f"{path}: keyframes described by several models {models}; run `gmld describe {work}`"
        )
    return _Meta(
        path,
        table["keyframe"].to_numpy().astype(np.int64),
        table["num_keypoints"].to_numpy().astype(np.int64),
        models[0] if models else "",
    )


def pool_descriptors(desc: NDArray[np.float32], pooling: Pooling) -> NDArray[np.float32]:
    """Global descriptor of one keyframe from its ``(n, D)`` local descriptors (L2-normalised).

    ``mean``: the mean. ``gem``: generalised mean (p = 3) of the positive and of the negative
    parts, concatenated (``2D``). ``mean_max``: normalised mean and normalised per-dimension max,
    concatenated (``2D``).
    """
    x = np.asarray(desc, np.float32)
    if len(x) == 0:
        return np.zeros(x.shape[1] * (1 if pooling == "mean" else 2), np.float32)
    if pooling == "mean":
        out = x.mean(0)
    elif pooling == "gem":
        cube = x * x * x  # sign-preserving; x ** 3 is ten times slower in numpy
        pos = np.cbrt(np.maximum(cube, 0).mean(0))
        neg = np.cbrt(np.maximum(-cube, 0).mean(0))
        out = np.concatenate([pos, neg])
    else:
        out = np.concatenate([_normalised(x.mean(0)), _normalised(x.max(0))])
    return _normalised(out)


def _normalised(v: NDArray[np.float32]) -> NDArray[np.float32]:
    norm = float(np.linalg.norm(v))
    return np.asarray(v / norm if norm > 0 else v, np.float32)


@dataclass
class _Session:
    """One session's descriptors: memory-mapped local descriptors and global descriptors."""

    name: str
    meta: _Meta
    dim: int
    keyframes: NDArray[np.int64]  # (N,) in file order
    counts: NDArray[np.int64]  # (N,) keypoints
    starts: NDArray[np.int64]  # (N,) first row in ``raw``
    global_desc: torch.Tensor  # (N, Dg) float32, unit rows
    scan_context: NDArray[np.float32] | None  # (N, rings, sectors) when the config uses them
    raw_path: Path  # (rows, D) float32, row-major
    max_norm: float
    norm_dev: float  # max | |f|^2 - 1 |

    @property
    def unit(self) -> bool:
        return self.norm_dev <= _UNIT_TOL

    def read(self, lo: int, hi: int) -> NDArray[np.float32]:
        """Local descriptors of the keyframes at file positions ``lo:hi``, stacked."""
        if hi <= lo:
            return np.zeros((0, self.dim), np.float32)
        start = int(self.starts[lo])
        rows = int(self.starts[hi - 1] + self.counts[hi - 1]) - start
        flat = np.fromfile(
            self.raw_path, np.float32, count=rows * self.dim, offset=start * self.dim * 4
        )
        return flat.reshape(rows, self.dim)


def _load_session(
    work: Path, session: str, cfg: CandidatesConfig, tmp: Path, meta: _Meta | None = None
) -> _Session:
    """Stream one descriptors file: global descriptors, local descriptors to a raw file."""
    meta = meta or _read_meta(work, session, cfg.method)
    path = meta.path
    columns = ["keyframe", "num_keypoints", "descriptor_dim", "descriptors"]
    raw_path = tmp / f"{session}.f32"
    keyframes: list[NDArray[np.int64]] = []
    counts: list[NDArray[np.int64]] = []
    pooled: list[NDArray[np.float32]] = []
    dims: set[int] = set()
    max_norm = norm_dev = 0.0
    try:
        out = raw_path.open("wb")
    except OSError as err:
        raise OutputError(f"{raw_path}: cannot write ({err}); check {tmp.parent}") from err
    with out:
        for batch in _batches(path, columns):
            n = batch["num_keypoints"].to_numpy().astype(np.int64)
            dim = batch["descriptor_dim"].to_numpy().astype(np.int64)
            dims.update(dim.tolist())
            flat = np.ascontiguousarray(batch["descriptors"].flatten().to_numpy(), np.float32)
            if len(dims) > 1 or len(flat) != int((n * dim).sum()):
                raise StageError(
                    f"{path}: descriptor lengths do not match num_keypoints x "
                    f"descriptor_dim; run `gmld describe {work}` again"
                )
            try:
                out.write(flat.data)
            except OSError as err:
                raise OutputError(f"{raw_path}: cannot write ({err}); check free disk") from err
            local = flat.reshape(-1, int(dim[0]) if len(dim) else 1)
            sq = np.einsum("ij,ij->i", local, local)
            if len(sq):
                max_norm = max(max_norm, float(np.sqrt(sq.max())))
                norm_dev = max(norm_dev, float(np.abs(sq - 1).max()))
            pooled += [pool_descriptors(x, cfg.pooling) for x in np.split(local, np.cumsum(n)[:-1])]
            keyframes.append(batch["keyframe"].to_numpy().astype(np.int64))
            counts.append(n)
    dim = dims.pop() if dims else 1
    count = np.concatenate(counts) if counts else np.zeros(0, np.int64)
    kf = np.concatenate(keyframes) if keyframes else np.zeros(0, np.int64)
    global_desc = torch.from_numpy(np.stack(pooled)) if pooled else torch.zeros(0, 1)
    places = None
    if cfg.prefilter == "scan_context" or cfg.scan_context_select:
        places = read_scan_contexts(work, session, kf)
    if cfg.prefilter == "scan_context":
        assert places is not None
        global_desc = torch.from_numpy(ring_keys(places))
    return _Session(
        name=session,
        meta=meta,
        dim=dim,
        keyframes=kf,
        counts=count,
        starts=np.concatenate([[0], np.cumsum(count)[:-1]]).astype(np.int64),
        global_desc=global_desc,
        scan_context=places,
        raw_path=raw_path,
        max_norm=max_norm,
        norm_dev=norm_dev,
    )


def _batches(path: Path, columns: list[str]) -> Iterator[pa.RecordBatch]:
    """Record batches of a descriptors file; ``SchemaError`` naming the file when unreadable."""
    try:
        # pre_buffer (pyarrow's default) would hold every column chunk read so far: the whole
        # file in memory, and three times the decoding time
        reader = pq.ParquetFile(path, pre_buffer=False, buffer_size=1 << 20)
        yield from reader.iter_batches(batch_size=16, columns=columns)
    except (OSError, pa.ArrowInvalid, KeyError) as err:
        raise SchemaError(f"{path}: cannot read ({err}); run `gmld merge` again") from err


def _check_compatible(a: _Session, b: _Session, work: Path) -> None:
    if a.meta.model_id != b.meta.model_id and len(a.keyframes) and len(b.keyframes):
        raise StageError(
            f"{b.meta.path}: described by model {b.meta.model_id}, but {a.meta.path} by "
            f"{a.meta.model_id}; run `gmld describe {work}` so all sessions use one model"
        )
    if a.dim != b.dim and len(a.keyframes) and len(b.keyframes):
        raise StageError(
            f"{b.meta.path}: descriptor length {b.dim} != {a.dim} of {a.meta.path}; "
            f"run `gmld describe {work}` again"
        )


# --------------------------------------------------------------------------------------------
# Prefilter
# --------------------------------------------------------------------------------------------


def _allowed(a: _Session, b: _Session, intra: bool, gap: int, ia: torch.Tensor) -> torch.Tensor:
    """``(len(ia), N_b)`` mask of the b keyframes a pair with rows ``ia`` may use."""
    if not intra:
        return torch.ones(len(ia), len(b.keyframes), dtype=torch.bool)
    ka = torch.from_numpy(a.keyframes)[ia]
    kb = torch.from_numpy(b.keyframes)
    return (ka[:, None] - kb[None, :]).abs() >= gap


def _top_pairs(
    a: _Session, b: _Session, cfg: CandidatesConfig, intra: bool, chunk: int = 1024
) -> tuple[NDArray[np.int64], NDArray[np.int64]]:
    """Positions of the top_k nearest b (global descriptors) of every a keyframe."""
    out_a, out_b = [], []
    for lo in range(0, len(a.keyframes), chunk):
        ia = torch.arange(lo, min(lo + chunk, len(a.keyframes)))
        dist = torch.cdist(a.global_desc[ia], b.global_desc)
        dist.masked_fill_(~_allowed(a, b, intra, cfg.min_index_gap, ia), math.inf)
        k = min(cfg.top_k, dist.shape[1])
        if k == 0:
            continue
        vals, idx = torch.topk(dist, k, dim=1, largest=False)
        keep = torch.isfinite(vals)
        out_a.append(ia[:, None].expand_as(idx)[keep].numpy())
        out_b.append(idx[keep].numpy())
    if not out_a:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    return np.concatenate(out_a).astype(np.int64), np.concatenate(out_b).astype(np.int64)


def _unique_pairs(
    ia: NDArray[np.int64], ib: NDArray[np.int64], nb: int
) -> tuple[NDArray[np.int64], NDArray[np.int64]]:
    code = np.unique(ia * max(nb, 1) + ib)
    return code // max(nb, 1), code % max(nb, 1)


def retrieve_pairs(
    a: _Session, b: _Session, cfg: CandidatesConfig
) -> tuple[NDArray[np.int64], NDArray[np.int64], NDArray[np.float32]]:
    """Keyframe pairs (file positions in a and b) to score, and their global distances.

    Intra-session (``a is b``): pairs ``i < j`` by keyframe index, at least ``min_index_gap``
    apart. Exhaustive: every such pair, global distance NaN.
    """
    intra = a is b
    na, nb = len(a.keyframes), len(b.keyframes)
    if na == 0 or nb == 0:
        return np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros(0, np.float32)
    if cfg.prefilter == "exhaustive":
        ia = np.repeat(np.arange(na, dtype=np.int64), nb)
        ib = np.tile(np.arange(nb, dtype=np.int64), na)
        if intra:
            keep = a.keyframes[ib] - a.keyframes[ia] >= cfg.min_index_gap
            ia, ib = ia[keep], ib[keep]
        return ia, ib, np.full(len(ia), np.nan, np.float32)
    fa, fb = _top_pairs(a, b, cfg, intra)
    rb, ra = _top_pairs(b, a, cfg, intra)
    ia, ib = np.concatenate([fa, ra]), np.concatenate([fb, rb])
    if intra:  # unordered: keyframe_a < keyframe_b
        swap = a.keyframes[ia] > a.keyframes[ib]
        ia, ib = np.where(swap, ib, ia), np.where(swap, ia, ib)
    ia, ib = _unique_pairs(ia, ib, nb)
    gdist = (a.global_desc[torch.from_numpy(ia)] - b.global_desc[torch.from_numpy(ib)]).norm(dim=1)
    return ia, ib, gdist.numpy().astype(np.float32)


# --------------------------------------------------------------------------------------------
# Exact inter-scan distances
# --------------------------------------------------------------------------------------------


@dataclass
class _Block:
    """Keyframes ``lo:hi`` of a session as a padded matmul operand."""

    lo: int
    hi: int
    data: torch.Tensor  # (K, n_max, D') matmul operand, zero rows as padding
    exact: torch.Tensor  # (rows, D) the float32 descriptors of the keyframes, stacked
    offsets: NDArray[np.int64]  # (K,) first row of each keyframe in ``exact``
    counts: NDArray[np.int64]  # (K,) keypoints
    bounds: _Bounds


def _segment_first(seg: torch.Tensor, key: torch.Tensor, k: int) -> torch.Tensor:
    """Mask of the ``k`` elements with the largest ``key`` within each segment id ``seg``."""
    if len(seg) == 0:
        return torch.zeros(0, dtype=torch.bool, device=seg.device)
    if not bool((seg[1:] >= seg[:-1]).all()):
        order = torch.argsort(seg, stable=True)
        mask = torch.zeros(len(seg), dtype=torch.bool, device=seg.device)
        mask[order] = _segment_first(seg[order], key[order], k)
        return mask
    # sorted segments: pad each to the longest, take the top k per row
    counts = torch.bincount(seg)
    start = torch.cumsum(counts, 0) - counts
    pos = torch.arange(len(seg), device=seg.device) - start[seg]
    padded = torch.full((len(counts), int(counts.max())), -math.inf, dtype=key.dtype)
    padded[seg, pos] = key
    top = torch.topk(padded, min(k, padded.shape[1]), dim=1).indices
    chosen = top < counts[:, None]
    mask = torch.zeros(len(seg), dtype=torch.bool, device=seg.device)
    mask[(start[:, None] + top)[chosen]] = True
    return mask


def _exact_d2(
    fa: torch.Tensor, fb: torch.Tensor, rows_a: NDArray[np.int64], rows_b: NDArray[np.int64]
) -> torch.Tensor:
    """Squared distances of rows ``fa[rows_a[e]]`` and ``fb[rows_b[e]]`` (float32, ``(R, D)``).

    Float32 differences, float64 sums: relative error about 1e-7.
    """
    out = torch.empty(len(rows_a), dtype=torch.float64)
    step = 1 << 14
    for lo in range(0, len(rows_a), step):
        ia = torch.from_numpy(rows_a[lo : lo + step])
        ib = torch.from_numpy(rows_b[lo : lo + step])
        out[lo : lo + step] = torch.linalg.vector_norm(fa[ia] - fb[ib], dim=1).double().square()
    return out


def dense_inter_scan_distance(f: NDArray[np.float32], g: NDArray[np.float32], s: int) -> float:
    """Mean of the ``s`` smallest entries of ``|f_i - g_j|`` (float64, the whole matrix)."""
    if len(f) == 0 or len(g) == 0:
        return math.inf
    fa, gb = torch.from_numpy(np.asarray(f)).double(), torch.from_numpy(np.asarray(g)).double()
    d2 = fa.square().sum(1)[:, None] + gb.square().sum(1)[None, :] - 2 * fa @ gb.T
    flat = d2.clamp(min=0).reshape(-1)
    k = min(s, len(flat))
    return float(torch.topk(flat, k, largest=False).values.sqrt().mean())


@dataclass(frozen=True)
class _Precision:
    """A matmul precision: operand/output dtype, its integer view and unit roundoff."""

    dtype: torch.dtype
    key: torch.dtype
    u: float


_BF16 = _Precision(torch.bfloat16, torch.int16, _U_BF16)
_F32 = _Precision(torch.float32, torch.int32, _U_F32)


@dataclass(frozen=True)
class _Bounds:
    """Per side inputs of the error bound: max norm, max rounding-error norm, norm deviation."""

    max_norm: float
    round_err: float
    norm_dev: float


class _Scorer:
    """Exact inter-scan distances of keyframe pairs of two sessions, batched.

    Similarity path (both sessions' descriptors L2-normalised): the score is ``S = f.g`` from a
    bfloat16 (or float32) batched matmul. General path (e.g. FPFH): ``S = c - |f - g|^2`` from a
    float32 matmul of augmented vectors ``[2f, -|f|^2, 1] . [g, 1, c - |g|^2]`` with
    ``c = (max|f| + max|g|)^2``, so that ``S >= 0``. ``P`` is the exact score (``1 - d^2/2``
    resp. ``c - d^2``, from the exact distance) and ``|P - S| <= eta`` is a rigorous bound of
    the rounding error (see ``eta``). Positive floats order like their bit patterns, so the
    full-matrix reductions run on the integer view of ``S`` (several times faster on CPU than
    float reductions of bfloat16). For a batch of pairs:

    1. ``u`` = s-th largest column maximum: ``s`` entries have ``S >= u``, so the s-th best
       exact score is ``>= u - eta`` and every entry of the true top ``s`` has ``S >= u - 2 eta``;
    2. maxima over groups of 16 rows find those entries without a full-matrix ``nonzero``;
    3. the ``s`` entries with the largest ``S`` are recomputed exactly; ``L`` = their smallest
       exact ``P`` bounds the s-th best from below, so only entries with ``S >= L - eta`` remain;
    4. those are recomputed exactly and the ``s`` smallest exact distances averaged.

    A pair with too many surviving entries (near-identical descriptors make bfloat16 bounds
    loose) is redone with a float32 matmul, whose bound is ~1e-5; pairs with fewer than ``s``
    keypoints in b, a non-positive bound or still too many entries are computed densely in
    float64.
    """

    def __init__(self, a: _Session, b: _Session, cfg: CandidatesConfig) -> None:
        self.a, self.b, self.cfg = a, b, cfg
        self.device = torch.device(cfg.device)
        self.similarity = a.unit and b.unit
        self.offset = 0.0 if self.similarity else (a.max_norm + b.max_norm) ** 2
        use_bf16 = self.similarity and cfg.matmul_dtype == "bfloat16"
        self.precision = _BF16 if use_bf16 and self._bf16_bound_holds() else _F32
        self.block_cap = 64 * cfg.s  # row groups with a candidate, per pair
        self.entry_cap = 16 * cfg.s  # exact recomputations, per pair
        self.redone = 0  # pairs redone in float32
        self.fallbacks = 0  # pairs computed densely
        self._local = threading.local()
        self._lock = threading.Lock()

    def _bf16_bound_holds(self) -> bool:
        """Check once that this machine's bfloat16 matmul stays within the bound ``eta``."""
        gen = torch.Generator().manual_seed(0)
        f = torch.nn.functional.normalize(torch.randn(256, self.a.dim, generator=gen), dim=1)
        g = torch.nn.functional.normalize(torch.randn(256, self.a.dim, generator=gen), dim=1)
        g[:128] = torch.nn.functional.normalize(f[:128] + 0.1 * g[:128], dim=1)
        fb, gb = f.to(self.device, torch.bfloat16), g.to(self.device, torch.bfloat16)
        approx = torch.bmm(fb[None], gb[None].transpose(1, 2))[0].double().cpu()
        exact = f.double() @ g.double().T
        bounds = [
            _Bounds(1.0, float((x.to(torch.bfloat16).float() - x).norm(dim=1).max()), 1e-6)
            for x in (f, g)
        ]
        eta = self.eta(bounds[0], bounds[1], self.a.dim, _BF16, torch.tensor([1.0]))
        return float((approx - exact).abs().max()) <= 0.8 * float(eta[0])

    def _buffer(self, name: str, shape: tuple[int, ...], dtype: torch.dtype) -> torch.Tensor:
        """A reused per-thread scratch tensor (fresh large allocations cost page faults)."""
        buffers: dict[str, torch.Tensor] = self._local.__dict__.setdefault("buffers", {})
        numel = math.prod(shape)
        buf = buffers.get(name)
        if buf is None or buf.numel() < numel or buf.dtype != dtype:
            buf = torch.empty(numel, dtype=dtype, device=self.device)
            buffers[name] = buf
        return buf[:numel].view(shape)

    def _operand(
        self, f: torch.Tensor, side: Literal["a", "b"], precision: _Precision
    ) -> tuple[torch.Tensor, _Bounds]:
        """Matmul operand of one keyframe's ``(n, D)`` float32 descriptors and its bounds."""
        sq = f.square().sum(1)
        if not len(f):
            return f.to(precision.dtype), _Bounds(0.0, 0.0, 0.0)
        max_norm = float(sq.max().sqrt())
        norm_dev = float((sq - 1).abs().max())
        one = torch.ones_like(sq)[:, None]
        round_err = 0.0
        if self.similarity:
            op = f.to(precision.dtype)
            round_err = float((op.float() - f).norm(dim=1).max())
        elif side == "a":
            op = torch.cat([2 * f, -sq[:, None], one], 1)
        else:
            op = torch.cat([f, one, self.offset - sq[:, None]], 1)
        return op, _Bounds(max_norm, round_err, norm_dev)

    def block(self, session: _Session, lo: int, hi: int, side: Literal["a", "b"]) -> _Block:
        """Keyframes ``lo:hi`` of ``session`` as matmul operands (zero rows pad to n_max)."""
        counts = session.counts[lo:hi]
        n_max = max(int(counts.max()) if len(counts) else 0, 1)
        n_max = -(-n_max // _GROUP) * _GROUP
        dim = session.dim + (0 if self.similarity else 2)
        data = torch.zeros((hi - lo, n_max, dim), dtype=self.precision.dtype)
        exact = torch.from_numpy(session.read(lo, hi))
        bounds = _Bounds(0.0, 0.0, 0.0)
        for k, f in enumerate(torch.split(exact, counts.tolist())):
            op, b = self._operand(f, side, self.precision)
            data[k, : len(op)] = op
            bounds = _Bounds(
                max(bounds.max_norm, b.max_norm),
                max(bounds.round_err, b.round_err),
                max(bounds.norm_dev, b.norm_dev),
            )
        offsets = session.starts[lo:hi] - (session.starts[lo] if hi > lo else 0)
        return _Block(lo, hi, data.to(self.device), exact, offsets, counts.copy(), bounds)

    def eta(
        self, ba: _Bounds, bb: _Bounds, dim: int, precision: _Precision, magnitude: torch.Tensor
    ) -> torch.Tensor:
        """Per pair bound of ``|P - S|`` for the entries that matter (``|S| <= magnitude``).

        ``c`` bounds everything but the output rounding: input rounding (Cauchy-Schwarz on the
        rows' actual rounding-error vectors), float32 accumulation (``2 K u`` times the sum of
        the products' magnitudes) and, on the similarity path, half the deviation of squared
        norms from 1. The output rounding adds at most ``u 2^floor(log2 M)`` for results
        ``|x| <= M`` where ``M = magnitude + eta' + c`` with ``eta'`` the cruder bound from
        ``u |x|``; times 1.1 for safety.
        """
        ma, mb, ra, rb = ba.max_norm, bb.max_norm, ba.round_err, bb.round_err
        gamma = 2 * dim * _U_F32
        if self.similarity:
            inputs = ma * rb + ra * mb + ra * rb
            accum = gamma * (ma + ra) * (mb + rb)
            c = inputs + accum + 0.5 * (ba.norm_dev + bb.norm_dev) + 1e-6
        else:
            c = 2 * gamma * 2 * self.offset + 1e-12
        u = precision.u
        crude = (c * (1 + u) + u * magnitude) / (1 - 2 * u)
        top = (magnitude + crude + c).clamp(min=1e-30)
        return 1.1 * (c + u * torch.exp2(torch.floor(torch.log2(top))))

    def _key_floor(self, value: torch.Tensor, precision: _Precision) -> torch.Tensor:
        """Integer key of the largest representable score ``<= value`` (``value > 0``)."""
        rounded = value.to(precision.dtype)
        key = rounded.view(precision.key).clone()
        return torch.where(rounded.double() > value, key - 1, key)

    def score(
        self,
        ia: NDArray[np.int64],
        ib: NDArray[np.int64],
        progress: Callable[[int], None] | None = None,
    ) -> NDArray[np.float32]:
        """Inter-scan distances of the pairs at file positions ``(ia[p], ib[p])``."""
        out = np.full(len(ia), np.inf, np.float32)
        if not len(ia):
            return out
        precision = torch.get_float32_matmul_precision()
        torch.set_float32_matmul_precision("highest")  # no silent bf16/tf32 in float32 matmuls
        try:
            self._score_into(out, ia, ib, progress)
        finally:
            torch.set_float32_matmul_precision(precision)
        return out

    def _score_into(
        self,
        out: NDArray[np.float32],
        ia: NDArray[np.int64],
        ib: NDArray[np.int64],
        progress: Callable[[int], None] | None,
    ) -> None:
        kblock = self.cfg.block_keyframes
        ga, gb = ia // kblock, ib // kblock
        # serpentine order over b-blocks so consecutive a-blocks share the b-block in memory;
        # within a block pair, similar keypoint counts share a batch (it pads to its largest)
        gb_order = np.where(ga % 2 == 0, gb, -gb)
        count_a, count_b = self.a.counts[ia], self.b.counts[ib]
        order = np.lexsort((ib, ia, count_b, count_a // 64, gb_order, ga))
        done = 0
        cache: dict[tuple[str, int], _Block] = {}
        cpu = self.device.type == "cpu"
        streams = (self.cfg.threads or torch.get_num_threads()) if cpu else 1
        threads = torch.get_num_threads()
        # CPU: parallel single-threaded batches (no barrier waits when a core is busy elsewhere)
        if streams > 1:
            torch.set_num_threads(1)
        try:
            with ThreadPoolExecutor(max_workers=streams) as pool:
                for group in _runs(ga[order] * (int(gb.max()) + 1) + gb[order]):
                    sel = order[group]
                    ba = bb = None  # let a replaced block go before its successor loads
                    ba = self._cached(cache, "a", int(ga[sel[0]]))
                    bb = self._cached(cache, "b", int(gb[sel[0]]))
                    parts = [
                        sel[lo : lo + self.cfg.batch_pairs]
                        for lo in range(0, len(sel), self.cfg.batch_pairs)
                    ]
                    jobs = [
                        pool.submit(self._batch, ba, bb, ia[part] - ba.lo, ib[part] - bb.lo)
                        for part in parts
                    ]
                    for part, job in zip(parts, jobs, strict=True):
                        out[part] = job.result()
                        done += len(part)
                        if progress is not None:
                            progress(done)
        finally:
            torch.set_num_threads(threads)

    def _cached(
        self, cache: dict[tuple[str, int], _Block], side: Literal["a", "b"], blk: int
    ) -> _Block:
        key = (side, blk)
        if key not in cache:
            for old in [k for k in cache if k[0] == side]:
                del cache[old]
            session = self.a if side == "a" else self.b
            lo = blk * self.cfg.block_keyframes
            hi = min(lo + self.cfg.block_keyframes, len(session.keyframes))
            cache[key] = self.block(session, lo, hi, side)
        return cache[key]

    def _batch(
        self, ba: _Block, bb: _Block, ka: NDArray[np.int64], kb: NDArray[np.int64]
    ) -> NDArray[np.float32]:
        n_pairs = len(ka)
        ka_t = torch.from_numpy(ka).to(self.device)
        kb_t = torch.from_numpy(kb).to(self.device)
        na, nb = ba.counts[ka], bb.counts[kb]
        na_max = max(-(-int(na.max()) // _GROUP) * _GROUP, _GROUP)
        nb_max = max(-(-int(nb.max()) // _GROUP) * _GROUP, _GROUP)
        dtype = self.precision.dtype
        op_a = self._buffer("a", (n_pairs, na_max, ba.data.shape[2]), dtype)
        op_b = self._buffer("b", (n_pairs, nb_max, bb.data.shape[2]), dtype)
        torch.index_select(ba.data[:, :na_max], 0, ka_t, out=op_a)
        torch.index_select(bb.data[:, :nb_max], 0, kb_t, out=op_b)
        # zero padding rows/columns score 0: below every threshold used (all are > 0), so they
        # never enter the top s, like +inf distances
        sim = self._buffer("sim", (n_pairs, na_max, nb_max), dtype)
        torch.bmm(op_a, op_b.transpose(1, 2), out=sim)
        rows_a, rows_b = ba.offsets[ka], bb.offsets[kb]
        result = self._solve(
            sim,
            na,
            nb,
            (ba.exact, rows_a),
            (bb.exact, rows_b),
            ba.bounds,
            bb.bounds,
            self.precision,
        )
        for p in np.flatnonzero(np.isnan(result)).tolist():
            f = ba.exact[int(rows_a[p]) : int(rows_a[p] + na[p])]
            g = bb.exact[int(rows_b[p]) : int(rows_b[p] + nb[p])]
            result[p] = self._redo(f, g)
        return result.astype(np.float32)

    def _redo(self, f: torch.Tensor, g: torch.Tensor) -> float:
        """One pair again: float32 matmul (similarity path), else dense float64."""
        if self.similarity and self.precision is _BF16:
            with self._lock:
                self.redone += 1
            op_a, bounds_a = self._operand(f, "a", _F32)
            op_b, bounds_b = self._operand(g, "b", _F32)
            pad_a = -(-max(len(f), 1) // _GROUP) * _GROUP
            sim = torch.zeros((1, pad_a, len(g)), dtype=torch.float32, device=self.device)
            sim[0, : len(f)] = op_a.to(self.device) @ op_b.to(self.device).T
            result = self._solve(
                sim,
                np.array([len(f)]),
                np.array([len(g)]),
                (f, np.zeros(1, np.int64)),
                (g, np.zeros(1, np.int64)),
                bounds_a,
                bounds_b,
                _F32,
            )
            if not np.isnan(result[0]):
                return float(result[0])
        with self._lock:
            self.fallbacks += 1
        return dense_inter_scan_distance(f.numpy(), g.numpy(), self.cfg.s)

    def _solve(
        self,
        sim: torch.Tensor,
        na: NDArray[np.int64],
        nb: NDArray[np.int64],
        exact_a: tuple[torch.Tensor, NDArray[np.int64]],
        exact_b: tuple[torch.Tensor, NDArray[np.int64]],
        bounds_a: _Bounds,
        bounds_b: _Bounds,
        precision: _Precision,
    ) -> NDArray[np.float64]:
        """Inter-scan distances of the pairs of ``sim``; NaN where this precision cannot tell.

        ``exact_a``/``exact_b``: float32 descriptor rows and the first row of each pair's keyframe.
        """
        s = self.cfg.s
        n_pairs, na_max, nb_max = sim.shape
        n_grp = na_max // _GROUP
        keys = sim.view(precision.key).view(n_pairs, n_grp, _GROUP, nb_max)
        gmax = keys.amax(dim=2)  # (P, n_grp, nb_max): maxima over groups of 16 rows
        cmax = gmax.amax(dim=1)  # (P, nb_max): column maxima

        def value(key: torch.Tensor) -> torch.Tensor:
            return key.contiguous().view(precision.dtype).double().cpu()

        u = value(torch.topk(cmax, min(s, nb_max), dim=1).values[:, -1])
        peak = value(cmax.amax(dim=1))
        magnitude = torch.maximum(peak.abs(), u.abs()).nan_to_num(posinf=0.0)
        dim = self.a.dim + (0 if self.similarity else 2)
        eta = self.eta(bounds_a, bounds_b, dim, precision, magnitude)
        thr = u - 2 * eta
        na_t, nb_t = torch.from_numpy(na), torch.from_numpy(nb)
        dense = (nb_t < s) | (na_t == 0) | ~(thr > 0) | ~torch.isfinite(thr)
        redo = torch.zeros(n_pairs, dtype=torch.bool)
        thr_key = self._key_floor(torch.where(dense, 1.0, thr).to(self.device), precision)
        # columns, then groups of 16 rows, that hold an entry >= thr
        cols = (cmax >= thr_key[:, None]).nonzero()
        cols = cols[~dense.to(self.device)[cols[:, 0]]]
        col_p, col_j = cols[:, 0], cols[:, 1]
        hit = (gmax[col_p, :, col_j] >= thr_key[col_p][:, None]).nonzero()
        p_i, grp, col = col_p[hit[:, 0]], hit[:, 1], col_j[hit[:, 0]]
        over = torch.bincount(p_i, minlength=n_pairs).cpu() > self.block_cap
        if bool(over.any()):
            redo |= over
            keep = ~over.to(self.device)[p_i]
            p_i, grp, col = p_i[keep], grp[keep], col[keep]
        result = torch.full((n_pairs,), math.nan, dtype=torch.float64)
        if len(p_i):
            hits = (p_i, grp, col)
            sparse, too_many = self._sparse(sim, hits, thr_key, eta, exact_a, exact_b, precision)
            redo |= too_many
            ok = ~dense & ~redo
            result[ok] = sparse[ok]
        for p in torch.nonzero(dense & ~redo).reshape(-1).tolist():
            with self._lock:
                self.fallbacks += 1
            start_a, start_b = int(exact_a[1][p]), int(exact_b[1][p])
            result[p] = dense_inter_scan_distance(
                exact_a[0][start_a : start_a + int(na[p])].numpy(),
                exact_b[0][start_b : start_b + int(nb[p])].numpy(),
                s,
            )
        return result.numpy()

    def _sparse(
        self,
        sim: torch.Tensor,
        hits: tuple[torch.Tensor, torch.Tensor, torch.Tensor],
        thr_key: torch.Tensor,
        eta: torch.Tensor,
        exact_a: tuple[torch.Tensor, NDArray[np.int64]],
        exact_b: tuple[torch.Tensor, NDArray[np.int64]],
        precision: _Precision,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Exact distances from the candidate entries; also which pairs had too many."""
        s = self.cfg.s
        n_pairs, na_max, nb_max = sim.shape
        p_i, grp, col = hits
        rows = grp[:, None] * _GROUP + torch.arange(_GROUP, device=sim.device)[None, :]
        flat = (p_i[:, None] * na_max + rows) * nb_max + col[:, None]
        vals = sim.reshape(-1)[flat]  # (hits, _GROUP)
        ent = (vals.view(precision.key) >= thr_key[p_i][:, None]).nonzero()
        e_hit, e_r = ent[:, 0], ent[:, 1]
        pair = p_i[e_hit].cpu()
        row_e = rows[e_hit, e_r].cpu()
        col_e = col[e_hit].cpu()
        approx = vals[e_hit, e_r].double().cpu()
        fa, fb = exact_a[0], exact_b[0]
        raw_a = (torch.from_numpy(exact_a[1])[pair] + row_e).numpy()
        raw_b = (torch.from_numpy(exact_b[1])[pair] + col_e).numpy()
        # stage 1: the s best by the approximate score, exactly
        first = _segment_first(pair, approx, s)
        d2 = torch.full((len(pair),), math.nan, dtype=torch.float64)
        sel = first.numpy()
        d2[first] = _exact_d2(fa, fb, raw_a[sel], raw_b[sel])
        low = torch.full((n_pairs,), math.inf, dtype=torch.float64)
        low.scatter_reduce_(0, pair[first], self._score_of(d2[first]), reduce="amin")
        # stage 2: whatever can still beat the s-th best
        rest = ~first & (approx >= low[pair] - eta[pair])
        too_many = torch.bincount(pair[rest], minlength=n_pairs) > self.entry_cap
        rest &= ~too_many[pair]
        sel = rest.numpy()
        d2[rest] = _exact_d2(fa, fb, raw_a[sel], raw_b[sel])
        known = first | rest
        pair_k, d2_k = pair[known], d2[known].clamp(min=0)
        top = _segment_first(pair_k, -d2_k, s)
        sums = torch.zeros(n_pairs, dtype=torch.float64)
        sums.scatter_add_(0, pair_k[top], d2_k[top].sqrt())
        cnt = torch.bincount(pair_k[top], minlength=n_pairs).double()
        return sums / cnt.clamp(min=1), too_many

    def _score_of(self, d2: torch.Tensor) -> torch.Tensor:
        return 1 - d2 / 2 if self.similarity else self.offset - d2


def _runs(codes: NDArray[np.int64]) -> Iterator[slice]:
    """Slices of equal consecutive values."""
    if not len(codes):
        return
    cuts = np.flatnonzero(np.diff(codes)) + 1
    bounds = [0, *cuts.tolist(), len(codes)]
    for lo, hi in itertools.pairwise(bounds):
        yield slice(lo, hi)


# --------------------------------------------------------------------------------------------
# Selection, tables, cache
# --------------------------------------------------------------------------------------------


def select_candidates(
    node_a: NDArray[np.int64],
    node_b: NDArray[np.int64],
    distance: NDArray[np.floating],
    threshold: float,
) -> NDArray[np.bool_]:
    """The selection rule: below ``threshold`` and the minimum of one of its keyframes.

    ``node_a``/``node_b`` identify each pair's keyframes; a keyframe's pairs are all rows that
    contain it (on either side: for intra-session pairs the same keyframe can be a or b). A pair
    is selected when its distance is below the threshold and it is the (tied) smallest among the
    pairs of keyframe a, or among those of keyframe b: each keyframe of session_a keeps its best
    b, each keyframe of session_b its best a.
    """
    d = np.asarray(distance, np.float64)
    if not len(d):
        return np.zeros(0, bool)
    n_nodes = int(max(node_a.max(), node_b.max())) + 1
    best = np.full(n_nodes, np.inf)
    np.minimum.at(best, node_a, d)
    np.minimum.at(best, node_b, d)
    return np.asarray((d < threshold) & ((d <= best[node_a]) | (d <= best[node_b])), bool)


def _nodes(
    keyframe_a: NDArray[np.int64], keyframe_b: NDArray[np.int64], intra: bool
) -> tuple[NDArray[np.int64], NDArray[np.int64]]:
    both = np.concatenate([keyframe_a, keyframe_b])
    if not intra:
        both = np.concatenate([keyframe_a * 2, keyframe_b * 2 + 1])
    _, inverse = np.unique(both, return_inverse=True)
    inverse = inverse.astype(np.int64)
    return inverse[: len(keyframe_a)], inverse[len(keyframe_a) :]


def selection(
    node_a: NDArray[np.int64],
    node_b: NDArray[np.int64],
    distance: NDArray[np.floating],
    scan_context_distance: NDArray[np.floating],
    cfg: CandidatesConfig,
) -> tuple[NDArray[np.bool_], list[str | None]]:
    """``selected`` and ``selected_by`` of a pair table: the paper's rule on the inter-scan
    distance, and (``scan_context_select``) the same rule on the Scan Context distance."""
    by_gmld = select_candidates(node_a, node_b, distance, cfg.threshold)
    by_sc = np.zeros(len(by_gmld), bool)
    sc = np.asarray(scan_context_distance, np.float64)
    if cfg.scan_context_select and len(sc):
        by_sc = select_candidates(
            node_a, node_b, np.where(np.isnan(sc), np.inf, sc), cfg.scan_context_threshold
        )
    names = np.array([None, "gmld", "scan_context", "both"], dtype=object)
    return by_gmld | by_sc, names[by_gmld.astype(int) + 2 * by_sc.astype(int)].tolist()


def _reselect(table: pa.Table, cfg: CandidatesConfig) -> pa.Table:
    """``table`` with its selection columns recomputed from its stored distances."""
    ka = table["keyframe_a"].to_numpy().astype(np.int64)
    kb = table["keyframe_b"].to_numpy().astype(np.int64)
    intra = table.num_rows > 0 and table["session_a"][0] == table["session_b"][0]
    node_a, node_b = _nodes(ka, kb, bool(intra))
    selected, selected_by = selection(
        node_a,
        node_b,
        table["inter_scan_distance"].to_numpy(zero_copy_only=False),
        table["scan_context_distance"].to_numpy(zero_copy_only=False),
        cfg,
    )
    columns = {"selected": pa.array(selected), "selected_by": pa.array(selected_by, pa.string())}
    for name, values in columns.items():
        table = table.set_column(table.schema.get_field_index(name), name, values)
    return table


def _pair_key(meta_a: _Meta, meta_b: _Meta, cfg: CandidatesConfig) -> str:
    text = json.dumps(
        {
            "version": STAGE_VERSION,
            "a": meta_a.fingerprint(),
            "b": meta_b.fingerprint(),
            "cfg": cfg.model_dump(include=_KEY_FIELDS),
        },
        sort_keys=True,
    )
    return hashlib.sha256(text.encode()).hexdigest()


def _write(table: pa.Table, path: Path, key: str, cfg: CandidatesConfig) -> None:
    table = check_table("candidates", table)
    meta = dict(table.schema.metadata or {})
    meta[KEY_META] = key.encode()
    meta[THRESHOLD_META] = repr(float(cfg.threshold)).encode()
    meta[SC_THRESHOLD_META] = repr(float(cfg.scan_context_threshold)).encode()
    table = table.replace_schema_metadata(meta)
    with atomic_path(path) as tmp:
        pq.write_table(table, tmp, **writer_options("candidates"))


def _stored(path: Path) -> tuple[str, tuple[float, float]] | None:
    """``(key, (threshold, scan_context_threshold))`` of an existing candidates file, None when
    absent or unreadable."""
    if not path.is_file():
        return None
    try:
        meta = pq.read_schema(path).metadata or {}
    except (OSError, pa.ArrowInvalid):
        return None
    if any(k not in meta for k in (KEY_META, THRESHOLD_META, SC_THRESHOLD_META)):
        return None
    thresholds = float(meta[THRESHOLD_META].decode()), float(meta[SC_THRESHOLD_META].decode())
    return meta[KEY_META].decode(), thresholds


def _scan_context_distances(
    a: _Session, b: _Session, ia: NDArray[np.int64], ib: NDArray[np.int64], cfg: CandidatesConfig
) -> NDArray[np.float32]:
    """Scan Context distance of every retrieved pair (NaN when ``scan_context_select`` is off)."""
    out = np.full(len(ia), np.nan, np.float32)
    if not cfg.scan_context_select or a.scan_context is None or b.scan_context is None:
        return out
    for lo in range(0, len(ia), _SC_CHUNK):
        sl = slice(lo, lo + _SC_CHUNK)
        out[sl] = SCAN_CONTEXT.paired_distances(a.scan_context[ia[sl]], b.scan_context[ib[sl]])[0]
    return out


def _pair_table(
    a: _Session,
    b: _Session,
    cfg: CandidatesConfig,
    progress: Progress | None = None,
    timings: dict[str, float] | None = None,
) -> pa.Table:
    label = f"{a.name}__{b.name}"
    t0 = time.perf_counter()
    ia, ib, gdist = retrieve_pairs(a, b, cfg)
    t1 = time.perf_counter()
    scorer = _Scorer(a, b, cfg)
    report = None if progress is None else (lambda done: progress(label, done, len(ia)))
    if progress is not None:
        progress(label, 0, len(ia))
    dist = scorer.score(ia, ib, report)
    if timings is not None:
        timings.update(prefilter=t1 - t0, score=time.perf_counter() - t1)
    sc_dist = _scan_context_distances(a, b, ia, ib, cfg)
    ka, kb = a.keyframes[ia], b.keyframes[ib]
    order = np.lexsort((kb, ka))
    ka, kb, gdist, dist, sc_dist = ka[order], kb[order], gdist[order], dist[order], sc_dist[order]
    node_a, node_b = _nodes(ka, kb, a is b)
    selected, selected_by = selection(node_a, node_b, dist, sc_dist, cfg)
    n = len(ka)
    table = pa.table(
        {
            "session_a": pa.array([a.name] * n, pa.string()),
            "keyframe_a": pa.array(ka.astype(np.int32)),
            "session_b": pa.array([b.name] * n, pa.string()),
            "keyframe_b": pa.array(kb.astype(np.int32)),
            "method": pa.array([cfg.method] * n, pa.string()),
            "model_id": pa.array([a.meta.model_id or b.meta.model_id] * n, pa.string()),
            "global_distance": pa.array(gdist.astype(np.float32)),
            "inter_scan_distance": pa.array(dist.astype(np.float32)),
            "scan_context_distance": pa.array(sc_dist.astype(np.float32)),
            "selected": pa.array(selected),
            "selected_by": pa.array(selected_by, pa.string()),
        }
    )
    return check_table("candidates", table)


@dataclass
class _Loaded:
    """Sessions streamed in one run (their raw files live in ``tmp``)."""

    work: Path
    cfg: CandidatesConfig
    tmp: Path
    sessions: dict[str, _Session] = field(default_factory=dict)

    def get(self, name: str, meta: _Meta) -> _Session:
        if name not in self.sessions:
            self.sessions[name] = _load_session(self.work, name, self.cfg, self.tmp, meta)
        return self.sessions[name]

    def pair(self, a: str, b: str, metas: dict[str, _Meta]) -> tuple[_Session, _Session]:
        """Both sessions, streamed in parallel when neither is loaded (Parquet decoding and
        pooling release the GIL)."""
        missing = [n for n in dict.fromkeys((a, b)) if n not in self.sessions]
        if len(missing) == 2:
            with ThreadPoolExecutor(max_workers=2) as pool:
                jobs = {n: pool.submit(self.get, n, metas[n]) for n in missing}
                for job in jobs.values():
                    job.result()
        return self.get(a, metas[a]), self.get(b, metas[b])

    def drop(self, keep: Iterable[str]) -> None:
        keep = set(keep)
        for name in [n for n in self.sessions if n not in keep]:
            session = self.sessions.pop(name)
            del session
            (self.tmp / f"{name}.f32").unlink(missing_ok=True)


def _temp_dir(work: Path) -> tempfile.TemporaryDirectory[str]:
    root = work / "candidates"
    root.mkdir(parents=True, exist_ok=True)
    return tempfile.TemporaryDirectory(prefix=".tmp-", dir=root)


def candidates_for_pair(
    work: Path,
    session_a: str,
    session_b: str,
    cfg: CandidatesConfig | None = None,
    progress: Progress | None = None,
) -> pa.Table:
    """The candidates table of one session pair (computed, not cached; sessions get sorted).

    ``session_a == session_b`` scores intra-session pairs.
    """
    cfg = cfg or CandidatesConfig()
    session_a, session_b = sorted((session_a, session_b))
    meta_a = _read_meta(work, session_a, cfg.method)
    meta_b = meta_a if session_a == session_b else _read_meta(work, session_b, cfg.method)
    with _temp_dir(work) as tmp:
        loaded = _Loaded(work, cfg, Path(tmp))
        a, b = loaded.pair(session_a, session_b, {session_a: meta_a, session_b: meta_b})
        _check_compatible(a, b, work)
        table = _pair_table(a, b, cfg, progress)
        loaded.sessions.clear()
    return table


def prefilter_pairs(
    work: Path, session_a: str, session_b: str, cfg: CandidatesConfig | None = None
) -> tuple[NDArray[np.int64], NDArray[np.int64], NDArray[np.float32]]:
    """The keyframe pairs the prefilter retrieves, without scoring them.

    Returns keyframe ids of session_a and session_b (sorted names) and the global distances.
    """
    cfg = cfg or CandidatesConfig()
    session_a, session_b = sorted((session_a, session_b))
    with _temp_dir(work) as tmp:
        loaded = _Loaded(work, cfg, Path(tmp))
        metas = {n: _read_meta(work, n, cfg.method) for n in (session_a, session_b)}
        a, b = loaded.pair(session_a, session_b, metas)
        ia, ib, gdist = retrieve_pairs(a, b, cfg)
        result = a.keyframes[ia], b.keyframes[ib], gdist
        loaded.sessions.clear()
    return result


def _rules(table: pa.Table) -> dict[str, int]:
    """Selected rows of a candidates table by selection rule."""
    rules = [r for r in table["selected_by"].to_pylist() if r is not None]
    return {rule: rules.count(rule) for rule in ("gmld", "scan_context", "both")}


def session_pairs(sessions: Iterable[str], intra_session: bool) -> list[tuple[str, str]]:
    """Unordered session pairs (sorted), plus ``(s, s)`` when ``intra_session``."""
    names = sorted(set(sessions))
    pairs = [(a, b) for i, a in enumerate(names) for b in names[i + 1 :]]
    if intra_session:
        pairs += [(a, a) for a in names]
    return sorted(pairs)


def run_candidates(
    work: Path,
    sessions: Iterable[str],
    cfg: CandidatesConfig | None = None,
    progress: Progress | None = None,
    pairs: Iterable[tuple[str, str]] | None = None,
) -> CandidatesSummary:
    """Write ``WORK/candidates/<a>__<b>-<method>.parquet`` for every session pair.

    A file whose key (descriptor model ids, keyframe ids and keypoint counts of both sessions,
    distance-relevant config) matches is reused; when only the threshold changed, its
    ``selected`` column is recomputed from the stored distances.

    ``pairs``: only these session pairs (of ``sessions``; default every pair, as
    :func:`session_pairs` lists them), e.g. one block of a distributed run.
    """
    cfg = cfg or CandidatesConfig()
    t_start = time.perf_counter()
    names = sorted(set(sessions))
    if pairs is None:
        chosen = session_pairs(names, cfg.intra_session)
    else:
        chosen = sorted({(min(a, b), max(a, b)) for a, b in pairs})
        strangers = sorted({s for pair in chosen for s in pair} - set(names))
        if strangers:
            raise StageError(f"candidates: pairs of sessions {strangers} not among {names}")
        names = sorted({s for pair in chosen for s in pair})
    metas = {name: _read_meta(work, name, cfg.method) for name in names}
    results: list[PairSummary] = []
    todo: list[tuple[str, str, Path, str]] = []
    for a, b in chosen:
        t0 = time.perf_counter()
        path = candidates_path(work, a, b, cfg.method)
        key = _pair_key(metas[a], metas[b], cfg)
        stored = _stored(path)
        if stored is not None and stored[0] == key:
            table = read_table("candidates", path)
            status: Literal["reused", "reselected"] = "reused"
            if stored[1] != (cfg.threshold, cfg.scan_context_threshold):
                table = _reselect(table, cfg)
                _write(table, path, key, cfg)
                status = "reselected"
            selected = int(np.count_nonzero(table["selected"].to_numpy(zero_copy_only=False)))
            seconds = time.perf_counter() - t0
            results.append(
                PairSummary(
                    a, b, path, table.num_rows, selected, status, seconds, {}, _rules(table)
                )
            )
        else:
            todo.append((a, b, path, key))
    if todo:
        with _temp_dir(work) as tmp:
            loaded = _Loaded(work, cfg, Path(tmp))
            for i, (a, b, path, key) in enumerate(todo):
                t0 = time.perf_counter()
                loaded.drop({x for pair in todo[i:] for x in pair[:2]})
                sa, sb = loaded.pair(a, b, metas)
                timings = {"load": time.perf_counter() - t0}
                _check_compatible(sa, sb, work)
                table = _pair_table(sa, sb, cfg, progress, timings)
                _write(table, path, key, cfg)
                selected = int(np.count_nonzero(table["selected"].to_numpy(zero_copy_only=False)))
                seconds = time.perf_counter() - t0
                results.append(
                    PairSummary(
                        a,
                        b,
                        path,
                        table.num_rows,
                        selected,
                        "computed",
                        seconds,
                        timings,
                        _rules(table),
                    )
                )
            loaded.sessions.clear()
    results.sort(key=lambda r: (r.session_a, r.session_b))
    return CandidatesSummary(tuple(results), time.perf_counter() - t_start)


def read_candidates(
    work: Path, sessions: Iterable[str], method: str = "gmld", *, intra_session: bool = False
) -> pa.Table:
    """The selected rows of every session pair's candidates file, concatenated."""
    tables = []
    for a, b in session_pairs(sessions, intra_session):
        path = candidates_path(work, a, b, method)
        if not path.is_file():
            raise StageError(
                f"{path}: no candidates for sessions {a} and {b}; run the candidates stage "
                f"(`gmld merge {work}`)"
            )
        table = read_table("candidates", path)
        tables.append(table.filter(table["selected"]))
    if not tables:
        return table_schema("candidates").empty_table()
    return check_table("candidates", pa.concat_tables(tables))
