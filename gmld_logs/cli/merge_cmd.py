"""``gmld merge``: several session logs in, one merged map out."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Any

import typer
from rich import box
from rich.console import Console
from rich.table import Table

from gmld_logs.cli.progress import labelled_reporter, progress_bar


def load_merge_config(path: Path | None, overrides: dict[str, dict[str, Any]]) -> Any:
    """``MergeConfig`` from ``path`` (section ``merge``) with per-section overrides."""
    from pydantic import ValidationError

    from gmld_logs.config import read_section, validation_message
    from gmld_logs.errors import ConfigError
    from gmld_logs.stages.merge_config import MergeConfig

    values = read_section(path, "merge") if path is not None else {}
    for section, given in overrides.items():
        chosen = {k: v for k, v in given.items() if v is not None}
        if chosen:
            values[section] = {**(values.get(section) or {}), **chosen}
    try:
        return MergeConfig(**values)
    except ValidationError as err:
        raise ConfigError(validation_message(err, str(path) if path else "options")) from err


def merge(
    logs: Annotated[list[Path], typer.Argument(help="Session logs: .mcap, .bag, ROS 2 bag dirs.")],
    out: Annotated[Path, typer.Option("--out", "-o", help="Output directory (work dir inside).")],
    config: Annotated[
        Path | None, typer.Option(help="Pipeline configuration (pipelines/merge.yaml).")
    ] = None,
    method: Annotated[str | None, typer.Option(help="Descriptors: gmld or fpfh.")] = None,
    model: Annotated[Path | None, typer.Option(help="Weights file (default: shipped).")] = None,
    device: Annotated[str | None, typer.Option(help="auto, cpu, cuda or cuda:N.")] = None,
    scan_matching: Annotated[
        bool | None,
        typer.Option("--scan-matching/--no-scan-matching", help="Scan-matching cost factors."),
    ] = None,
    with_inputs: Annotated[
        bool | None,
        typer.Option("--with-inputs/--no-inputs", help="Copy the input channels to merged.mcap."),
    ] = None,
    engine: Annotated[
        str | None,
        typer.Option(help="Where describe, candidates and verify run: local or ray."),
    ] = None,
    address: Annotated[
        str | None,
        typer.Option(
            help="Ray cluster to join (host:port, ray://host:port, auto); default: a local one."
        ),
    ] = None,
) -> int:
    """Merge the sessions of several logs into one map: loop closures, factor graph, outputs.

    Writes OUT/merged.mcap, merged_poses.parquet, loop_closures.parquet, candidates.parquet,
    verification.parquet, placements.parquet, session_summary.parquet, metrics.parquet,
    merged.g2o, tum/, report.png and config.json. A session whose loop closures disagree (as
    in places that repeat) is left unmerged and reported as ambiguous.
    Running again with one more log reuses everything computed for the others.

    Example: gmld merge session_a.mcap session_b/ -o merged
    """
    from gmld_logs.stages.merge import run_merge

    cfg = load_merge_config(
        config,
        {
            "describe": {"method": method, "model": model, "device": device},
            "optimize": {"scan_matching": scan_matching},
            "output": {"with_inputs": with_inputs},
            "engine": {"name": engine, "address": address},
        },
    )
    console = Console(highlight=False)
    with progress_bar(console) as bar:
        report = labelled_reporter(bar)

        def say(line: str) -> None:
            bar.console.print(line, markup=False, soft_wrap=True)

        summary = run_merge(logs, out, cfg, progress=report, announce=say)
    print_merge_summary(console, summary, out)
    return 0


_WHY_UNCONNECTED = {
    "ambiguous": "ambiguous: competing placements, see placements.parquet",
    "alone": "no loop closure",
    "rejected": "its loop closures were rejected by the robust optimisation",
}


def print_merge_summary(console: Console, summary: Any, out: Path) -> None:
    """Sessions and whether they are connected, loop-closure fates, time per stage."""
    table = Table(box=box.SIMPLE, title=f"gmld merge -> {out}")
    table.add_column("session")
    table.add_column("keyframes", justify="right")
    table.add_column("connected")
    for s in summary.sessions:
        ref = " (reference)" if s == summary.reference else ""
        state = "yes" + ref if s in summary.connected else "NO: left in its own frame"
        why = _WHY_UNCONNECTED.get(summary.states.get(s, ""))
        if why and s not in summary.connected:
            state += f" ({why})"
        if s in summary.bent:
            state += "; its odometry was BENT (see session_summary.parquet)"
        table.add_row(s, str(summary.keyframes[s]), state)
    console.print(table)
    for note in summary.notes:
        console.print(f"note: {note}")
    reasons = ", ".join(f"{k} {v}" for k, v in summary.reasons.items() if v and k != "accepted")
    guesses = ", ".join(f"from {k} {v}" for k, v in summary.accepted_by.items() if v)
    console.print(
        f"loop closures: {summary.accepted} accepted of {summary.candidates} candidates"
        + (f" ({guesses})" if guesses else "")
        + (f"; rejected: {reasons}" if reasons else "")
        + f"; scan-matching factors: {summary.scan_factors}"
    )
    console.print(
        "time: "
        + ", ".join(f"{k} {v:.1f} s" for k, v in summary.seconds.items())
        + f" (total {sum(summary.seconds.values()):.1f} s)"
    )
