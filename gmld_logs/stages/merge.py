"""``gmld merge``: logs -> ingest -> describe -> candidates -> verify -> optimize -> outputs.

Every stage reads and writes Parquet in ``OUT/work`` and reuses what an earlier run computed with
the same inputs and configuration, so adding one more session to a finished merge only computes
what involves it. The outputs go to ``OUT`` (see :mod:`gmld_logs.stages.export`).
"""

from __future__ import annotations

import json
from collections import Counter
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq
from numpy.typing import NDArray

from gmld_logs.config import package_versions
from gmld_logs.errors import ConfigError
from gmld_logs.ingest.session import ingest_log, session_id
from gmld_logs.stages.describe import Describer
from gmld_logs.stages.engine import open_engine
from gmld_logs.stages.export import MergedSession, write_merged_outputs
from gmld_logs.stages.ingest_cache import is_ingested, record_ingested
from gmld_logs.stages.merge_config import MergeConfig
from gmld_logs.stages.metrics import Metrics
from gmld_logs.stages.optimize import OptimizeResult, optimize
from gmld_logs.stages.session_consistency import (
    SessionCheck,
    SessionOdometry,
    check_sessions,
    loop_closure_covariance,
    with_fates,
)
from gmld_logs.stages.verify import REASONS, VerifySummary, verification_path
from gmld_logs.tables import (
    atomic_path,
    check_table,
    matrices_from_column,
    points_of,
    read_table,
    table_schema,
    write_table,
)

F64 = NDArray[np.float64]
Pair = tuple[str, str]
# progress(stage, done, total): a stage's own bar; total None while unknown
Progress = Callable[[str, int, int | None], None]


@dataclass
class MergeSummary:
    """What ``gmld merge`` did: figures for the summary table and the metrics file."""

    sessions: list[str]
    connected: list[str]
    unconnected: list[str]
    reference: str
    keyframes: dict[str, int]
    candidates: int
    accepted: int
    reasons: dict[str, int]
    scan_factors: int
    seconds: dict[str, float]
    reused: dict[str, list[str]] = field(default_factory=dict)
    outputs: dict[str, Path] = field(default_factory=dict)
    accepted_by: dict[str, int] = field(default_factory=dict)  # loop closures by initial guess
    states: dict[str, str] = field(default_factory=dict)  # session -> session_summary.state
    bent: list[str] = field(default_factory=list)  # sessions whose odometry the merge bent
    notes: list[str] = field(default_factory=list)


def _session_names(logs: Sequence[Path]) -> list[str]:
    names = [session_id(Path(p).absolute()) for p in logs]
    seen: dict[str, Path] = {}
    for name, log in zip(names, logs, strict=True):
        if name in seen:
            raise ConfigError(
                f"{log}: its session name {name!r} is the same as that of {seen[name]}; "
                "rename one of the logs (the session is the file or directory name)"
            )
        seen[name] = log
    return names


def verification_tables(work: Path, sessions: Sequence[str], method: str) -> dict[Pair, pa.Table]:
    """Every session pair's verification table, as the verify stage wrote it."""
    names = sorted(sessions)
    return {
        (a, b): read_table("verification", verification_path(work, a, b, method))
        for i, a in enumerate(names)
        for b in names[i + 1 :]
    }


def session_odometry(work: Path, sessions: Sequence[str]) -> dict[str, SessionOdometry]:
    """Keyframe poses and distance travelled of every session (sorted by keyframe)."""
    out = {}
    for s in sessions:
        t = pq.read_table(
            work / "keyframes" / f"{s}.parquet", columns=["keyframe", "T_odom_sensor"]
        )
        order = np.argsort(t["keyframe"].to_numpy(), kind="stable")
        T = matrices_from_column(t["T_odom_sensor"], 4)[order]
        steps = np.linalg.norm(np.diff(T[:, :3, 3], axis=0), axis=1)
        out[s] = SessionOdometry(T, np.concatenate([[0.0], np.cumsum(steps)]))
    return out


def _sorted_keyframes(work: Path, session: str) -> NDArray[np.int64]:
    t = pq.read_table(work / "keyframes" / f"{session}.parquet", columns=["keyframe"])
    return np.sort(np.asarray(t["keyframe"].to_numpy(), np.int64))


def loop_closure_table(
    work: Path, sessions: Sequence[str], tables: Mapping[Pair, pa.Table], cfg: MergeConfig
) -> pa.Table:
    """Accepted rows of every pair's verification, as a ``loop_closures`` table with stamps.

    The GICP Hessian treats every point as an independent measurement and is far too confident;
    the information used is ``(H^-1 + diag(floor^2))^-1`` with the verify stage's PCM floors
    (``pcm_floor_t`` metres, ``pcm_floor_r_deg`` degrees) as the loop closure's smallest sigma.
    Every row starts as ``used`` with weight 1; the optimize stage says which it rejected.
    """
    stamps = {s: _stamps(work, s) for s in sessions}
    rows = [t.filter(pc.equal(t["accepted"], True)) for _, t in sorted(tables.items())]
    table = pa.concat_tables(rows) if rows else None
    if table is None or table.num_rows == 0:
        return pa.Table.from_pylist([], schema=_lc_schema())
    info = matrices_from_column(table["information"], 6)
    cov = loop_closure_covariance(
        info, cfg.verify.pcm_floor_t, float(np.deg2rad(cfg.verify.pcm_floor_r_deg))
    )
    inv = np.linalg.inv(cov)
    info = np.asarray(0.5 * (inv + inv.transpose(0, 2, 1)), np.float64)
    ka = table["keyframe_a"].to_numpy()
    kb = table["keyframe_b"].to_numpy()
    sa = table["session_a"].to_pylist()
    sb = table["session_b"].to_pylist()
    out = {
        "session_a": sa,
        "keyframe_a": ka,
        "stamp_ns_a": [stamps[s][k] for s, k in zip(sa, ka.tolist(), strict=True)],
        "session_b": sb,
        "keyframe_b": kb,
        "stamp_ns_b": [stamps[s][k] for s, k in zip(sb, kb.tolist(), strict=True)],
        "T_a_b": table["T_a_b"],
        "information": pa.array(list(info.reshape(-1, 36)), pa.list_(pa.float64(), 36)),
        "inter_scan_distance": table["inter_scan_distance"],
        "inlier_ratio": table["inlier_ratio"],
        "gicp_error": table["gicp_error"],
        "weight": np.ones(table.num_rows),
        "status": ["used"] * table.num_rows,
    }
    return pa.table(out).cast(_lc_schema())


def with_back_end(loop_closures: pa.Table, result: OptimizeResult) -> pa.Table:
    """The loop closures with the weight and status the optimize stage gave them."""
    weight = pa.array(np.asarray(result.loop_weights, np.float64))
    status = pa.array(result.loop_status, pa.string())
    table = loop_closures.set_column(
        loop_closures.schema.get_field_index("weight"), "weight", weight
    )
    return table.set_column(table.schema.get_field_index("status"), "status", status)


def rejected_by_back_end(
    tables: Mapping[Pair, pa.Table], loop_closures: pa.Table
) -> dict[Pair, pa.Table]:
    """Verification tables with the loop closures the back end rejected marked ``back_end``."""
    out = dict(tables)
    back = loop_closures.filter(pc.equal(loop_closures["status"], "back_end"))
    for sa, ka, sb, kb in zip(
        back["session_a"].to_pylist(),
        back["keyframe_a"].to_pylist(),
        back["session_b"].to_pylist(),
        back["keyframe_b"].to_pylist(),
        strict=True,
    ):
        t = out[(sa, sb)]
        hit = (
            (np.asarray(t["keyframe_a"].to_numpy()) == ka)
            & (np.asarray(t["keyframe_b"].to_numpy()) == kb)
            & np.asarray(t["accepted"].to_numpy(zero_copy_only=False))
        )
        reasons = np.asarray(t["reason"].to_pylist(), dtype=object)
        reasons[hit] = "back_end"
        out[(sa, sb)] = with_fates(t, reasons)
    return out


def session_summary_table(
    names: Sequence[str],
    keyframes: Mapping[str, int],
    check: SessionCheck,
    result: OptimizeResult,
) -> pa.Table:
    """One row per session: its state in the merge, its support and how far it was bent."""
    rows = []
    for s in names:
        r = result.sessions[s]
        verdict = check.selection.sessions.get(s)
        state = verdict.state if verdict is not None else ("placed" if r.connected else "alone")
        if s == result.reference_session:
            state = "reference"
        elif state == "placed" and not r.connected:
            state = "rejected"  # its placing loop closures fell to the back end
        rows.append(
            {
                "session": s,
                "keyframes": keyframes[s],
                "state": state,
                "connected": r.connected,
                "support": verdict.support if verdict else 0,
                "competitor": verdict.competitor if verdict else 0,
                "bend_t_max": r.bend_t_max,
                "bend_r_max": r.bend_r_max,
                "bent": r.bent,
            }
        )
    return check_table(
        "session_summary", pa.Table.from_pylist(rows, schema=table_schema("session_summary"))
    )


def _lc_schema() -> pa.Schema:
    return table_schema("loop_closures")


def _stamps(work: Path, session: str) -> dict[int, int]:
    t = pq.read_table(work / "keyframes" / f"{session}.parquet", columns=["keyframe", "stamp_ns"])
    return dict(zip(t["keyframe"].to_pylist(), t["stamp_ns"].to_pylist(), strict=True))


def _session_frames(work: Path, session: str) -> tuple[str, str, Path]:
    t = read_table("sessions", work / "sessions" / f"{session}.parquet")
    return (
        t["odom_frame"][0].as_py(),
        t["sensor_frame"][0].as_py(),
        Path(t["source_path"][0].as_py()),
    )


def _odometry(work: Path, session: str) -> F64:
    t = pq.read_table(work / "keyframes" / f"{session}.parquet", columns=["T_odom_sensor"])
    return matrices_from_column(t["T_odom_sensor"], 4)


def cloud_source(work: Path) -> Callable[[str], Iterator[tuple[int, NDArray[np.float32]]]]:
    """``session -> (keyframe, points)`` streamed from ``WORK/keyframes`` in row batches."""

    def clouds(session: str) -> Iterator[tuple[int, NDArray[np.float32]]]:
        f = pq.ParquetFile(work / "keyframes" / f"{session}.parquet")
        for batch in f.iter_batches(columns=["keyframe", "points"], batch_size=16):
            for k, pts in zip(batch["keyframe"].to_pylist(), batch["points"], strict=True):
                yield int(k), points_of(pts)

    return clouds


def merged_sessions(
    work: Path, result: OptimizeResult, sessions: Sequence[str]
) -> list[MergedSession]:
    """Export view of the optimised sessions."""
    out = []
    for s in sessions:
        r = result.sessions[s]
        odom, sensor, source = _session_frames(work, s)
        out.append(
            MergedSession(
                name=s,
                odom_frame=odom,
                sensor_frame=sensor,
                keyframes=r.keyframes,
                stamps_ns=r.stamps_ns,
                T_map_sensor=r.poses,
                T_odom_sensor=_odometry(work, s),
                connected=r.connected,
                source_path=source,
            )
        )
    return out


def write_effective_config(out: Path, cfg: MergeConfig, logs: Sequence[Path]) -> Path:
    """``OUT/config.json``: the configuration every stage ran with, the logs and versions."""
    path = out / "config.json"
    body = {
        "logs": [str(Path(p).absolute()) for p in logs],
        "merge": json.loads(cfg.model_dump_json()),
        "versions": package_versions(),
    }
    with atomic_path(path) as tmp:
        tmp.write_text(json.dumps(body, indent=2) + "\n")
    return path


def run_merge(
    logs: Sequence[Path],
    out: Path,
    cfg: MergeConfig,
    progress: Progress | None = None,
    overwrite: bool = True,
    describer: Describer | None = None,
    announce: Callable[[str], None] | None = None,
) -> MergeSummary:
    """Merge the sessions of ``logs`` into ``out`` (work directory ``out/work``).

    ``describer`` replaces the one the configuration names (its ``method`` must match it);
    ``announce`` is told in one line when a session's poses come from LiDAR odometry.
    Describe, candidates and verify run on the engine ``cfg.engine`` names.
    """
    if not logs:
        raise ConfigError("gmld merge: give at least one log")
    out = Path(out)
    work = out / "work"
    names = _session_names(logs)
    engine = open_engine(cfg.engine)
    metrics = Metrics()
    reused: dict[str, list[str]] = {"ingest": [], "describe": []}

    def report(stage: str) -> Callable[[int, int], None]:
        def call(done: int, total: int) -> None:
            if progress is not None:
                progress(stage, done, total)

        return call

    with metrics.timed("ingest"):
        for log, name in zip(logs, names, strict=True):
            if is_ingested(work, name, Path(log), cfg.ingest):
                reused["ingest"].append(name)
                continue
            ingest_log(
                Path(log),
                work,
                cfg.ingest,
                progress=report(f"ingest {name}"),
                session=name,
                announce=announce,
            )
            record_ingested(work, name, Path(log))
    keyframes = {s: len(_stamps(work, s)) for s in names}
    for s, n in keyframes.items():
        metrics.add("ingest", "keyframes", n, "count", session=s)

    method = cfg.describe.method
    count = cfg.verify.yaw_hypotheses  # descriptions per keyframe: 1 plain, count - 1 turned
    with metrics.timed("describe"):
        described = engine.describe(work, names, cfg, describer, progress)
        for s in names:
            metrics.add("describe", "described", described[s].new, "count", session=s)
            if count > 1:  # the further headings
                metrics.add("describe", "described_turned", described[s].turned, "count", session=s)
            if described[s].new + described[s].turned == 0:
                reused["describe"].append(s)

    cand_cfg = cfg.candidates.model_copy(update={"method": method})
    with metrics.timed("candidates"):
        cand = engine.candidates(work, names, cand_cfg, progress)
    metrics.add("candidates", "pairs_scored", cand.rows, "count")
    metrics.add("candidates", "selected", cand.selected, "count")
    for rule, n in cand.selected_by.items():
        metrics.add("candidates", f"selected_by/{rule}", n, "count")
    reused["candidates"] = [f"{a}+{b}" for a, b in cand.reused]

    with metrics.timed("verify"):
        ver: VerifySummary = engine.verify(work, names, cfg.verify, method, progress)
    engine.close()
    metrics.add("verify", "accepted", ver.accepted, "count")
    for reason, n in ver.reasons.items():
        metrics.add("verify", f"reason/{reason}", n, "count")
    for guess, n in ver.accepted_by.items():
        metrics.add("verify", f"accepted_by/{guess}", n, "count")
    reused["verify"] = [] if ver.pairs_reused == 0 else [f"{ver.pairs_reused} pairs"]

    with metrics.timed("consistency"):
        check = check_sessions(
            verification_tables(work, names, method),
            session_odometry(work, names),
            {s: _sorted_keyframes(work, s) for s in names},
            cfg.verify.pcm_noise(),
            cfg.consistency,
        )
    metrics.add("consistency", "placements", len(check.hypotheses), "count")
    metrics.add("consistency", "chosen", len(check.selection.chosen), "count")
    for v in check.selection.sessions.values():
        metrics.add("consistency", "support", v.support, "count", session=v.session)
        metrics.add("consistency", "competitor", v.competitor, "count", session=v.session)
        metrics.add(
            "consistency", "ambiguous", float(v.state == "ambiguous"), "bool", session=v.session
        )

    loop_closures = loop_closure_table(work, names, check.tables, cfg)
    with metrics.timed("optimize"):
        result = optimize(work, names, loop_closures, cfg.optimize, progress=report("optimize"))
    loop_closures = with_back_end(loop_closures, result)
    final_tables = rejected_by_back_end(check.tables, loop_closures)
    metrics.add("optimize", "rejected_by_back_end", result.loop_status.count("back_end"), "count")
    metrics.add("optimize", "scan_factors", result.num_scan_factors, "count")
    metrics.add("optimize", "iterations", result.iterations, "count")
    metrics.add("optimize", "error_initial", result.initial_error, "cost")
    metrics.add(
        "optimize", "error_without_scan_matching", result.error_without_scan_matching, "cost"
    )
    metrics.add("optimize", "error_final", result.final_error, "cost")
    for phase, phase_s in result.seconds.items():  # load, build, optimize, overlap, ...
        metrics.add("optimize", f"seconds/{phase}", phase_s, "s")
    for s, r in result.sessions.items():
        metrics.add("optimize", "connected", float(r.connected), "bool", session=s)
        metrics.add("optimize", "bend_t_max", r.bend_t_max, "m", session=s)
        metrics.add("optimize", "bend_r_max", r.bend_r_max, "deg", session=s)
        metrics.add("optimize", "bent", float(r.bent), "bool", session=s)
    summary_table = session_summary_table(names, keyframes, check, result)

    with metrics.timed("export"):
        sessions = merged_sessions(work, result, names)
        edges = {s: read_table("edges", work / "edges" / f"{s}.parquet") for s in names}
        outputs = write_merged_outputs(
            out,
            sessions,
            loop_closures,
            cloud_source(work),
            edges,
            map_voxel=cfg.output.map_voxel,
            with_inputs=cfg.output.with_inputs,
            overwrite=overwrite,
        )
    outputs["config.json"] = write_effective_config(out, cfg, logs)
    pieces = [
        read_table("candidates", p)
        for p in sorted((work / "candidates").glob(f"*-{method}.parquet"))
    ]
    finals = {
        "candidates": pieces,
        "verification": [t for _, t in sorted(final_tables.items())],
        "placements": [check.placements],
        "session_summary": [summary_table],
    }
    for name, parts in finals.items():
        if parts:
            table = pa.concat_tables([p.replace_schema_metadata(None) for p in parts])
            write_table(name, table, out / f"{name}.parquet")
            outputs[f"{name}.parquet"] = out / f"{name}.parquet"
    seconds = {
        st: metrics.seconds(st)
        for st in (
            "ingest",
            "describe",
            "candidates",
            "verify",
            "consistency",
            "optimize",
            "export",
        )
    }
    metrics.add("merge", "seconds", sum(seconds.values()), "s")
    metrics.write(out / "metrics.parquet")
    outputs["metrics.parquet"] = out / "metrics.parquet"
    return MergeSummary(
        sessions=names,
        connected=[s for s in names if result.sessions[s].connected],
        unconnected=list(result.unconnected),
        reference=result.reference_session,
        keyframes=keyframes,
        candidates=ver.candidates,
        accepted=result.loop_status.count("used"),
        reasons=_reasons(final_tables),
        accepted_by=ver.accepted_by,
        scan_factors=result.num_scan_factors,
        seconds=seconds,
        reused=reused,
        outputs=outputs,
        states=dict(
            zip(
                summary_table["session"].to_pylist(),
                summary_table["state"].to_pylist(),
                strict=True,
            )
        ),
        bent=[s for s, r in result.sessions.items() if r.bent],
        notes=check.selection.notes + result.notes,
    )


def _reasons(tables: Mapping[Pair, pa.Table]) -> dict[str, int]:
    """How many candidates ended with each reason."""
    counts = Counter(r for t in tables.values() for r in t["reason"].to_pylist())
    return {r: counts.get(r, 0) for r in REASONS}
