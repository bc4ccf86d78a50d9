"""Speed of the candidates stage (synthetic descriptors) and the prefilter's recall (real ones).

Synthetic mode (default), SYNTHETIC DATA: writes descriptor files for two sessions x N keyframes
(default 2000) of 1,400-1,600 random unit vectors x 256 each into a temporary work directory,
with the Scan Context table the describe stage would have left beside them (random 20 x 60
height grids; keyframes tables with one-point clouds, so nothing is recomputed from clouds).
Every 4th keyframe j of session_b is a planted revisit of keyframe j of session_a (70 % of its
keypoints again with small noise, the rest new; its Scan Context turned by a random number of
sectors, heights with 0.2 m noise); all other keyframes are unrelated. It times the stage with
the default configuration (``--prefilter`` scan_context, Scan Context selection on) on all
keyframes and exhaustively on a subset (--subset, both sessions' first keyframes), reports the
planted matches found and the prefilter's agreement with exhaustive search on the subset, and
prints Markdown rows with seconds. Random unit vectors are not real descriptors: the recall
figures of this mode say little about real data.

Real mode: --work DIR holding WORK/descriptors/<session>-<method>.parquet (from `gmld describe`).
For two sessions (--sessions, default the first two) it scores exhaustively every keyframe of
session_b against a sample of session_a (evenly spaced, at most --max-pairs pairs; all of
session_a when that fits), runs the prefilter on the full sessions and reports, for each pooling
and top_k, over the sampled session_a keyframes: the share whose exhaustive best b is also the
prefilter's best b, the share whose exhaustive best b is retrieved at all, and the overlap of
the a-side candidate sets (best b per a, below the threshold). When all of session_a was scored
it also compares the full selection rule (best for either side). --save writes the exhaustive
table for further analysis (e.g. against ground truth).

Usage:
  .venv/bin/python tools/bench_candidates.py [--keyframes 2000] [--subset 100] [--threads 2]
  .venv/bin/python tools/bench_candidates.py --work WORK [--sessions A B] [--max-pairs 50000]
"""

from __future__ import annotations

import argparse
import resource
import tempfile
import time
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq
import torch
from numpy.typing import NDArray

from gmld_logs.stages.candidates import (
    CandidatesConfig,
    Pooling,
    candidates_for_pair,
    candidates_path,
    prefilter_pairs,
    run_candidates,
    select_candidates,
)
from gmld_logs.stages.describe import descriptors_path
from gmld_logs.stages.scan_contexts import SCAN_CONTEXT, scan_context_path
from gmld_logs.tables import TableWriter, points_column, read_table, write_table

DIM = 256
POOLINGS: tuple[Pooling, ...] = ("mean", "gem", "mean_max")


# ------------------------------------------------------------------------------------------
# synthetic descriptors
# ------------------------------------------------------------------------------------------


def _unit(x: NDArray[np.float32]) -> NDArray[np.float32]:
    return x / np.linalg.norm(x, axis=1, keepdims=True)


def _keyframe(seed: int, session: int, index: int) -> NDArray[np.float32]:
    rng = np.random.default_rng([seed, session, index])
    n = int(rng.integers(1400, 1601))
    return _unit(rng.standard_normal((n, DIM), dtype=np.float32))


def _revisit(seed: int, index: int) -> NDArray[np.float32]:
    source = _keyframe(seed, 0, index)
    rng = np.random.default_rng([seed, 2, index])
    keep = source[rng.permutation(len(source))[: int(0.7 * len(source))]]
    noise = rng.standard_normal(keep.shape, dtype=np.float32) * np.float32(0.3 / np.sqrt(DIM))
    extra = rng.standard_normal((len(source) - len(keep), DIM), dtype=np.float32)
    return _unit(np.concatenate([keep + noise, extra]))


def _rows(session: str, start: int, descs: list[NDArray[np.float32]]) -> pa.Table:
    n = [len(d) for d in descs]
    zeros = [np.zeros((k, 3), np.float32) for k in n]
    offsets = pa.array(np.concatenate([[0], np.cumsum(n)]).astype(np.int32) * DIM)
    cov_offsets = pa.array(np.concatenate([[0], np.cumsum(n)]).astype(np.int32))
    eye = np.tile(np.eye(3, dtype=np.float32).reshape(-1), sum(n))
    return pa.table(
        {
            "session": [session] * len(n),
            "keyframe": pa.array(np.arange(start, start + len(n)), pa.int32()),
            "stamp_ns": pa.array(np.arange(start, start + len(n)) * 10**8, pa.int64()),
            "method": ["gmld"] * len(n),
            "model_id": ["synthetic"] * len(n),
            "num_keypoints": pa.array(n, pa.int32()),
            "descriptor_dim": pa.array([DIM] * len(n), pa.int32()),
            "keypoints": points_column(zeros),
            "descriptors": pa.ListArray.from_arrays(
                offsets, pa.array(np.concatenate([d.reshape(-1) for d in descs]))
            ),
            "covariances": pa.ListArray.from_arrays(
                cov_offsets, pa.FixedSizeListArray.from_arrays(pa.array(eye), 9)
            ),
            "normals": points_column(zeros),
        }
    )


def _place(seed: int, session: int, index: int) -> NDArray[np.float32]:
    """A synthetic Scan Context: heights 0-10 m in a random 60 % of the cells."""
    rng = np.random.default_rng([seed, 10 + session, index])
    shape = (SCAN_CONTEXT.rings, SCAN_CONTEXT.sectors)
    return (rng.uniform(0, 10, shape) * (rng.random(shape) < 0.6)).astype(np.float32)


def _place_revisit(seed: int, index: int) -> NDArray[np.float32]:
    """Keyframe ``index`` of sa's Scan Context seen again: turned by a random whole number of
    sectors, heights with 0.2 m noise where occupied."""
    rng = np.random.default_rng([seed, 12, index])
    source = _place(seed, 0, index)
    turned = np.roll(source, int(rng.integers(SCAN_CONTEXT.sectors)), axis=1)
    return np.where(turned > 0, turned + rng.normal(0, 0.2, turned.shape), 0).astype(np.float32)


def write_synthetic_places(work: Path, name: str, index: int, keyframes: int, seed: int) -> None:
    """Keyframes (a one-point cloud each) and their Scan Context table, in step, as the describe
    stage leaves them, so the stage reads the synthetic descriptors instead of recomputing."""
    planted = index == 1
    places = [
        _place_revisit(seed, k) if planted and k % 4 == 0 else _place(seed, index, k)
        for k in range(keyframes)
    ]
    stamps = pa.array([10**9 * (k + 1) for k in range(keyframes)], pa.int64())
    ids = pa.array(range(keyframes), pa.int32())
    write_table(
        "keyframes",
        pa.table(
            {
                "session": [name] * keyframes,
                "keyframe": ids,
                "stamp_ns": stamps,
                "sensor_frame": ["lidar"] * keyframes,
                "T_odom_sensor": pa.array(
                    list(np.tile(np.eye(4).reshape(-1), (keyframes, 1))), pa.list_(pa.float64(), 16)
                ),
                "num_points": pa.array([1] * keyframes, pa.int32()),
                "points": points_column([np.zeros((1, 3), np.float32)] * keyframes),
                "intensity": pa.nulls(keyframes, pa.list_(pa.float32())),
            }
        ),
        work / "keyframes" / f"{name}.parquet",
    )
    flat = pa.array(np.concatenate([p.reshape(-1) for p in places]))
    write_table(
        "scan_context",
        pa.table(
            {
                "session": [name] * keyframes,
                "keyframe": ids,
                "stamp_ns": stamps,
                "descriptor": pa.FixedSizeListArray.from_arrays(flat, places[0].size),
            }
        ),
        scan_context_path(work, name),
    )


def write_synthetic(work: Path, keyframes: int, seed: int = 0) -> set[tuple[int, int]]:
    """Two sessions ``sa``/``sb``; returns the planted (keyframe_a, keyframe_b) pairs."""
    planted = {(j, j) for j in range(0, keyframes, 4)}
    for index, name in enumerate(("sa", "sb")):
        write_synthetic_places(work, name, index, keyframes, seed)
        writer = TableWriter("descriptors", descriptors_path(work, name, "gmld"))
        for k in range(keyframes):  # one row group per keyframe, as `gmld describe` writes
            revisit = index == 1 and (k, k) in planted
            writer.write(
                _rows(name, k, [_revisit(seed, k) if revisit else _keyframe(seed, index, k)])
            )
        writer.close()
    return planted


# ------------------------------------------------------------------------------------------
# comparing the prefilter with exhaustive search
# ------------------------------------------------------------------------------------------


def _best_b(ka: NDArray[np.int64], kb: NDArray[np.int64], d: NDArray[np.float32]) -> dict[int, int]:
    order = np.lexsort((kb, d, ka))  # by a, then distance
    first = np.concatenate([[True], np.diff(ka[order]) != 0]) if len(order) else order
    return dict(zip(ka[order][first].tolist(), kb[order][first].tolist(), strict=True))


def compare(
    exhaustive: pa.Table,
    ka: NDArray[np.int64],
    kb: NDArray[np.int64],
    threshold: float,
    full: bool,
) -> dict[str, float]:
    """Prefilter (pairs ``ka, kb``) against exhaustive search (exact distances of all pairs of
    the sampled a keyframes); ``full``: every a keyframe was sampled (compare the selection)."""
    ex_a = exhaustive["keyframe_a"].to_numpy().astype(np.int64)
    ex_b = exhaustive["keyframe_b"].to_numpy().astype(np.int64)
    dist = exhaustive["inter_scan_distance"].to_numpy()
    width = int(max(ex_b.max(), kb.max() if len(kb) else 0)) + 1
    retrieved = np.isin(ex_a * width + ex_b, ka * width + kb)
    best_ex = _best_b(ex_a, ex_b, dist)
    best_pf = _best_b(ex_a[retrieved], ex_b[retrieved], dist[retrieved])
    dist_of = dict(zip(zip(ex_a.tolist(), ex_b.tolist(), strict=True), dist.tolist(), strict=True))
    same = np.mean([best_pf.get(a) == b for a, b in best_ex.items()])
    found = set(zip(ex_a[retrieved].tolist(), ex_b[retrieved].tolist(), strict=True))
    recall = np.mean([(a, b) in found for a, b in best_ex.items()])
    cand_ex = {(a, b) for a, b in best_ex.items() if dist_of[(a, b)] < threshold}
    cand_pf = {(a, b) for a, b in best_pf.items() if dist_of[(a, b)] < threshold}
    out = {
        "pairs_per_a": float(retrieved.sum()) / max(len(best_ex), 1),
        "best_same": float(same),
        "best_retrieved": float(recall),
        "cand_ex": float(len(cand_ex)),
        "cand_pf": float(len(cand_pf)),
        "cand_recall": len(cand_ex & cand_pf) / len(cand_ex) if cand_ex else float("nan"),
        "cand_precision": len(cand_ex & cand_pf) / len(cand_pf) if cand_pf else float("nan"),
    }
    if full:
        sel_ex = _selected(ex_a, ex_b, dist, threshold)
        sel_pf = _selected(ex_a[retrieved], ex_b[retrieved], dist[retrieved], threshold)
        out["sel_ex"], out["sel_pf"] = float(len(sel_ex)), float(len(sel_pf))
        out["sel_recall"] = len(sel_ex & sel_pf) / len(sel_ex) if sel_ex else float("nan")
    return out


def _selected(
    ka: NDArray[np.int64], kb: NDArray[np.int64], d: NDArray[np.float32], threshold: float
) -> set[tuple[int, int]]:
    _, node_a = np.unique(ka, return_inverse=True)
    _, node_b = np.unique(kb, return_inverse=True)
    node_b = node_b + (node_a.max() + 1 if len(node_a) else 0)
    sel = select_candidates(node_a, node_b, d, threshold)
    return set(zip(ka[sel].tolist(), kb[sel].tolist(), strict=True))


def _subset(work: Path, out: Path, session: str, method: str, keep: NDArray[np.int64]) -> None:
    """Copy the descriptor, keyframe and Scan Context rows of keyframes ``keep`` to ``out``."""
    wanted = pa.array(keep, pa.int32())
    tables = [
        (
            "descriptors",
            descriptors_path(work, session, method),
            descriptors_path(out, session, method),
        ),
        (
            "keyframes",
            work / "keyframes" / f"{session}.parquet",
            out / "keyframes" / f"{session}.parquet",
        ),
        ("scan_context", scan_context_path(work, session), scan_context_path(out, session)),
    ]
    for name, src, dst in tables:
        if not src.exists():
            continue
        reader = pq.ParquetFile(src, pre_buffer=False)
        writer = TableWriter(name, dst)
        for batch in reader.iter_batches(batch_size=16):
            part = pa.Table.from_batches([batch])
            part = part.filter(pc.is_in(part["keyframe"], wanted))
            if part.num_rows:
                writer.write(part)
        writer.close()


def _row(cells: Sequence[object]) -> str:
    return "| " + " | ".join(str(c) for c in cells) + " |"


def real_mode(args: argparse.Namespace) -> None:
    work: Path = args.work
    files = sorted((work / "descriptors").glob(f"*-{args.method}.parquet"))
    names = args.sessions or [f.name.removesuffix(f"-{args.method}.parquet") for f in files][:2]
    if len(names) != 2:
        raise SystemExit(f"{work}/descriptors: need two sessions with {args.method} descriptors")
    a, b = sorted(names)
    base = CandidatesConfig(method=args.method, threshold=args.threshold)
    kf_a, kf_b = (
        np.sort(
            pq.read_table(descriptors_path(work, n, args.method), columns=["keyframe"])[
                "keyframe"
            ].to_numpy()
        ).astype(np.int64)
        for n in (a, b)
    )
    n_sample = max(1, min(len(kf_a), args.max_pairs // max(len(kf_b), 1)))
    sample = kf_a[np.linspace(0, len(kf_a) - 1, n_sample).round().astype(int)]
    sample = np.unique(sample)
    full = len(sample) == len(kf_a)
    with tempfile.TemporaryDirectory() as tmp:
        sub = Path(tmp)
        _subset(work, sub, a, args.method, sample)
        _subset(work, sub, b, args.method, kf_b)
        t0 = time.perf_counter()
        exhaustive = candidates_for_pair(
            sub, a, b, base.model_copy(update={"prefilter": "exhaustive"})
        )
        seconds = time.perf_counter() - t0
    if args.save is not None:
        pq.write_table(exhaustive, args.save)
    dist = exhaustive["inter_scan_distance"].to_numpy()
    print(
        f"{a} ({len(kf_a)} keyframes, {len(sample)} sampled) x {b} ({len(kf_b)}): "
        f"{exhaustive.num_rows} pairs scored exhaustively in {seconds:.1f} s "
        f"({1000 * seconds / max(exhaustive.num_rows, 1):.2f} ms per pair, {args.threads} "
        f"threads); inter-scan distance min/median {dist.min():.3f}/{np.median(dist):.3f}; "
        f"threshold {args.threshold}\n"
    )
    head = [
        "pooling",
        "top_k",
        "pairs per a",
        "best b same",
        "best b retrieved",
        "a-side candidates (exh / pf)",
        "recall",
        "precision",
    ]
    if full:
        head += ["selected (exh / pf)", "selected recall"]
    print(_row(head))
    print(_row(["---"] * len(head)))
    for pooling in args.pooling:
        for top_k in args.top_k:
            cfg = base.model_copy(update={"pooling": pooling, "top_k": top_k})
            ka, kb, _ = prefilter_pairs(work, a, b, cfg)
            m = compare(exhaustive, ka.astype(np.int64), kb.astype(np.int64), args.threshold, full)
            cells: list[object] = [
                pooling,
                top_k,
                f"{m['pairs_per_a']:.1f}",
                f"{m['best_same']:.1%}",
                f"{m['best_retrieved']:.1%}",
                f"{int(m['cand_ex'])} / {int(m['cand_pf'])}",
                f"{m['cand_recall']:.1%}",
                f"{m['cand_precision']:.1%}",
            ]
            if full:
                cells += [f"{int(m['sel_ex'])} / {int(m['sel_pf'])}", f"{m['sel_recall']:.1%}"]
            print(_row(cells))


def _cpu_seconds() -> float:
    usage = resource.getrusage(resource.RUSAGE_SELF)
    return usage.ru_utime + usage.ru_stime


def synthetic_mode(args: argparse.Namespace) -> None:
    n = args.keyframes
    head = [
        "run",
        "keyframes",
        "pairs scored",
        "wall s",
        "CPU s",
        "load / prefilter / score s",
        "ms per pair",
        "selected",
        "planted found",
        "peak RSS (MB)",
    ]
    rows: list[list[object]] = []
    with tempfile.TemporaryDirectory(dir=args.tmp) as tmp:
        work = Path(tmp)
        t0 = time.perf_counter()
        planted = write_synthetic(work, n)
        gen = time.perf_counter() - t0
        for top_k in args.top_k:
            cfg = CandidatesConfig(threshold=args.threshold, prefilter=args.prefilter, top_k=top_k)
            t0, c0 = time.perf_counter(), _cpu_seconds()
            summary = run_candidates(work, ["sa", "sb"], cfg)
            stage, cpu = time.perf_counter() - t0, _cpu_seconds() - c0
            steps = summary.pairs[0].timings
            table = read_table("candidates", candidates_path(work, "sa", "sb", "gmld"))
            chosen = table.filter(table["selected"])
            sel = set(
                zip(chosen["keyframe_a"].to_pylist(), chosen["keyframe_b"].to_pylist(), strict=True)
            )
            rows.append(
                [
                    f"{args.prefilter} top_k={top_k}, {args.threads} threads",
                    f"2 x {n}",
                    summary.rows,
                    f"{stage:.1f}",
                    f"{cpu:.0f}",
                    " / ".join(f"{steps.get(k, 0):.1f}" for k in ("load", "prefilter", "score")),
                    f"{1000 * stage / max(summary.rows, 1):.2f}",
                    summary.selected,
                    f"{len(planted & sel)}/{len(planted)}",
                    f"{resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024:.0f}",
                ]
            )
        t1 = time.perf_counter()
        again = run_candidates(work, ["sa", "sb"], cfg)
        reuse = time.perf_counter() - t1
        rows.append(
            [
                "second run (file reused)",
                f"2 x {n}",
                again.rows,
                f"{reuse:.2f}",
                "-",
                "-",
                "-",
                again.selected,
                "-",
                "-",
            ]
        )

        n_sub = min(args.subset, n)
        sub = work / "subset"
        for name in ("sa", "sb"):
            _subset(work, sub, name, "gmld", np.arange(n_sub))
        t2, c2 = time.perf_counter(), _cpu_seconds()
        exhaustive = candidates_for_pair(
            sub, "sa", "sb", cfg.model_copy(update={"prefilter": "exhaustive"})
        )
        ex_s, ex_cpu = time.perf_counter() - t2, _cpu_seconds() - c2
        ka, kb, _ = prefilter_pairs(sub, "sa", "sb", cfg)
        m = compare(exhaustive, ka.astype(np.int64), kb.astype(np.int64), args.threshold, True)
        per_pair = ex_s / max(exhaustive.num_rows, 1)
        rows.append(
            [
                f"exhaustive subset, {args.threads} threads",
                f"2 x {n_sub}",
                exhaustive.num_rows,
                f"{ex_s:.1f}",
                f"{ex_cpu:.0f}",
                "-",
                f"{1000 * per_pair:.2f}",
                "-",
                "-",
                "-",
            ]
        )
        rows.append(
            [
                "exhaustive, extrapolated",
                f"2 x {n}",
                n * n,
                f"{per_pair * n * n:.0f}",
                "-",
                "-",
                f"{1000 * per_pair:.2f}",
                "-",
                "-",
                "-",
            ]
        )

    print(f"synthetic descriptors written in {gen:.0f} s (not part of the stage)\n")
    print(_row(head))
    print(_row(["---"] * len(head)))
    for row in rows:
        print(_row(row))
    print(
        f"\nprefilter (top_k={cfg.top_k}) vs exhaustive on the subset: best b same for "
        f"{m['best_same']:.1%} of session_a keyframes (random keyframes have no true match), "
        f"selected recall {m['sel_recall']:.1%} ({int(m['sel_ex'])} exhaustive / "
        f"{int(m['sel_pf'])} prefilter)"
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--work", type=Path, default=None, help="Real mode: an existing WORK.")
    parser.add_argument("--sessions", nargs=2, default=None)
    parser.add_argument("--method", default="gmld")
    parser.add_argument(
        "--max-pairs", type=int, default=50000, help="Real mode: exhaustive pairs at most."
    )
    parser.add_argument("--save", type=Path, default=None, help="Real mode: exhaustive table.")
    parser.add_argument("--keyframes", type=int, default=2000, help="Synthetic: per session.")
    parser.add_argument("--subset", type=int, default=100, help="Synthetic: exhaustive subset.")
    parser.add_argument("--top-k", type=int, nargs="+", default=None)
    parser.add_argument("--pooling", nargs="+", default=list(POOLINGS), choices=POOLINGS)
    parser.add_argument("--threshold", type=float, default=CandidatesConfig().threshold)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--tmp", type=Path, default=None, help="Synthetic: temp folder root.")
    parser.add_argument(
        "--prefilter",
        default=CandidatesConfig().prefilter,
        choices=["scan_context", "global"],
        help="Synthetic: the prefilter timed (default: the stage's).",
    )
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    if args.work is not None:
        args.top_k = args.top_k or [1, 5, 10, 20]
        real_mode(args)
    else:
        args.top_k = args.top_k or [CandidatesConfig().top_k]
        synthetic_mode(args)


if __name__ == "__main__":
    main()
