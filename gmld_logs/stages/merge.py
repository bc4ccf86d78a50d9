"""``gmld merge``: logs -> ingest -> describe -> candidates -> verify -> optimize -> outputs.

Every stage reads and writes Parquet in ``OUT/work`` and reuses what an earlier run computed with
the same inputs and configuration, so adding one more session to a finished merge only computes
what involves it. The outputs go to ``OUT`` (see :mod:`gmld_logs.stages.export`).
"""

from __future__ import annotations

import json
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field
from functools import partial
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq
from numpy.typing import NDArray

from gmld_logs.config import package_versions
from gmld_logs.errors import ConfigError
from gmld_logs.ingest.session import ingest_log, session_id
from gmld_logs.stages.candidates import run_candidates
from gmld_logs.stages.describe import Describer, describe_session
from gmld_logs.stages.describe_workers import DescriberSpec, DescribeWorkers
from gmld_logs.stages.export import MergedSession, write_merged_outputs
from gmld_logs.stages.ingest_cache import is_ingested, record_ingested
from gmld_logs.stages.merge_config import MergeConfig
from gmld_logs.stages.metrics import Metrics
from gmld_logs.stages.optimize import OptimizeResult, optimize
from gmld_logs.stages.verify import VerifySummary, run_verify, verification_path
from gmld_logs.stages.yaw_search import describe_session_turned
from gmld_logs.tables import atomic_path, matrices_from_column, points_of, read_table

F64 = NDArray[np.float64]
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


def _turned_stage(
    report: Callable[[str], Callable[[int, int], None]], session: str, count: int, h: int
) -> Callable[[int, int], None]:
    """The progress callback of yaw hypothesis ``h`` of ``count`` of a session's describe."""
    return report(f"describe {session} yaw {h}/{count}")


def describer_spec(cfg: MergeConfig) -> DescriberSpec:
    """The describer the configuration asks for, as the describe workers build it."""
    d = cfg.describe
    return DescriberSpec(d.method, d.model, d.device, d.crop_radius, d.yaw_average)


def make_describer(cfg: MergeConfig) -> Describer:
    """The describer the configuration asks for."""
    return describer_spec(cfg).build()


def describe_workers(cfg: MergeConfig) -> DescribeWorkers:
    """The pool of ``describe.workers`` processes, torch's threads shared among them."""
    return DescribeWorkers.sharing_threads(describer_spec(cfg), cfg.describe.workers)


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


def loop_closure_table(
    work: Path, sessions: Sequence[str], method: str, cfg: MergeConfig
) -> pa.Table:
    """Accepted rows of every pair's verification, as a ``loop_closures`` table with stamps.

    The GICP Hessian treats every point as an independent measurement and is far too confident;
    the information used is ``(H^-1 + diag(floor^2))^-1`` with the verify stage's PCM floors
    (``pcm_floor_t`` metres, ``pcm_floor_r_deg`` degrees) as the loop closure's smallest sigma.
    """
    stamps = {s: _stamps(work, s) for s in sessions}
    rows: list[pa.Table] = []
    names = sorted(sessions)
    for i, a in enumerate(names):
        for b in names[i + 1 :]:
            path = verification_path(work, a, b, method)
            table = read_table("verification", path)
            rows.append(table.filter(pc.equal(table["accepted"], True)))
    table = pa.concat_tables(rows) if rows else None
    if table is None or table.num_rows == 0:
        return pa.Table.from_pylist([], schema=_lc_schema())
    floor = np.concatenate(
        [
            np.full(3, cfg.verify.pcm_floor_t**2),
            np.full(3, np.deg2rad(cfg.verify.pcm_floor_r_deg) ** 2),
        ]
    )
    info = matrices_from_column(table["information"], 6)
    cov = np.linalg.inv(info + 1e-9 * np.eye(6)) + np.diag(floor)
    info = np.linalg.inv(cov)
    info = 0.5 * (info + info.transpose(0, 2, 1))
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
    }
    return pa.table(out).cast(_lc_schema())


def _lc_schema() -> pa.Schema:
    from gmld_logs.tables import table_schema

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
) -> MergeSummary:
    """Merge the sessions of ``logs`` into ``out`` (work directory ``out/work``).

    ``describer`` replaces the one the configuration names (its ``method`` must match it).
    """
    if not logs:
        raise ConfigError("gmld merge: give at least one log")
    out = Path(out)
    work = out / "work"
    names = _session_names(logs)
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
            ingest_log(Path(log), work, cfg.ingest, progress=report(f"ingest {name}"), session=name)
            record_ingested(work, name, Path(log))
    keyframes = {s: len(_stamps(work, s)) for s in names}
    for s, n in keyframes.items():
        metrics.add("ingest", "keyframes", n, "count", session=s)

    method = cfg.describe.method
    count = cfg.verify.yaw_hypotheses  # descriptions per keyframe: 1 plain, count - 1 turned
    with metrics.timed("describe"):
        workers = None
        if describer is None:
            describer = make_describer(cfg)
            if cfg.describe.workers > 1:
                workers = describe_workers(cfg)
        elif describer.method != method:
            raise ConfigError(f"describer method {describer.method} != describe.method {method}")
        elif cfg.describe.workers > 1:
            raise ConfigError("describe.workers > 1 needs the describer the configuration names")
        try:
            for s in names:
                new, _kept = describe_session(
                    work,
                    s,
                    describer,
                    progress=report(f"describe {s}"),
                    batch=cfg.describe.batch,
                    workers=workers,
                )
                metrics.add("describe", "described", new, "count", session=s)
                if count > 1:  # the further headings, in this process
                    turned, _ = describe_session_turned(
                        work,
                        s,
                        describer,
                        count,
                        partial(_turned_stage, report, s, count),
                    )
                    metrics.add("describe", "described_turned", turned, "count", session=s)
                    new += turned
                if new == 0:
                    reused["describe"].append(s)
        finally:
            if workers is not None:
                workers.close()

    cand_cfg = cfg.candidates.model_copy(update={"method": method})
    with metrics.timed("candidates"):
        cand = run_candidates(
            work,
            names,
            cand_cfg,
            progress=None
            if progress is None
            else (lambda pair, d, t: progress(f"candidates {pair}", d, t)),
        )
    metrics.add("candidates", "pairs_scored", cand.rows, "count")
    metrics.add("candidates", "selected", cand.selected, "count")
    for rule, n in cand.selected_by.items():
        metrics.add("candidates", f"selected_by/{rule}", n, "count")
    reused["candidates"] = [f"{a}+{b}" for a, b in cand.reused]

    with metrics.timed("verify"):
        ver: VerifySummary = run_verify(work, names, cfg.verify, method, progress=report("verify"))
    metrics.add("verify", "accepted", ver.accepted, "count")
    for reason, n in ver.reasons.items():
        metrics.add("verify", f"reason/{reason}", n, "count")
    for guess, n in ver.accepted_by.items():
        metrics.add("verify", f"accepted_by/{guess}", n, "count")
    reused["verify"] = [] if ver.pairs_reused == 0 else [f"{ver.pairs_reused} pairs"]

    loop_closures = loop_closure_table(work, names, method, cfg)
    with metrics.timed("optimize"):
        result = optimize(work, names, loop_closures, cfg.optimize, progress=report("optimize"))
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
    for name in ("candidates", "verification"):
        pieces = [read_table(name, p) for p in sorted((work / name).glob(f"*-{method}.parquet"))]
        if pieces:
            table = pa.concat_tables([p.replace_schema_metadata(None) for p in pieces])
            from gmld_logs.tables import write_table

            write_table(name, table, out / f"{name}.parquet")
            outputs[f"{name}.parquet"] = out / f"{name}.parquet"
    seconds = {
        st: metrics.seconds(st)
        for st in ("ingest", "describe", "candidates", "verify", "optimize", "export")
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
        accepted=ver.accepted,
        reasons=ver.reasons,
        accepted_by=ver.accepted_by,
        scan_factors=result.num_scan_factors,
        seconds=seconds,
        reused=reused,
        outputs=outputs,
    )
