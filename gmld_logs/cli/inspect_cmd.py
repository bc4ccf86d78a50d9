"""``gmld inspect``: what each log holds and what ingest would pick."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Annotated, Any

import typer
from rich.console import Console
from rich.table import Table

from gmld_logs.errors import GmldError


def _show(console: Console, report: dict[str, Any]) -> None:
    head = (
        f"[bold]{report['path']}[/]  format {report['format']}, "
        f"{report['message_count']} messages, {report['duration_s']:.1f} s"
    )
    console.print(head + ("  [yellow](empty)[/]" if report["empty"] else ""))
    if report["topics"]:
        table = Table(show_header=True, header_style="bold", box=None, pad_edge=False)
        for col in ("topic", "type", "count"):
            table.add_column(col, justify="right" if col == "count" else "left")
        for t in report["topics"]:
            table.add_row(t["name"], t["type"], str(t["count"]))
        console.print(table)
    pick = report["ingest"]
    if pick:
        tf = ", ".join(pick["tf_topics"]) or "none"
        console.print(
            f"  ingest picks: clouds {pick['points_topic']}, poses {pick['pose_topic']} "
            f"({pick['pose_type']}), tf {tf}"
        )
    elif report["note"]:
        console.print(f"  ingest: {report['note']}", markup=False)


def inspect(
    logs: Annotated[
        list[Path], typer.Argument(help="Logs: .mcap files, .bag files, ROS 2 bag dirs.")
    ],
    as_json: Annotated[bool, typer.Option("--json", help="Print a JSON list for scripts.")] = False,
) -> int:
    """Show each log's format, duration, topics with types and counts, and what ingest would pick.

    Example: gmld inspect session_a.mcap session_b/ --json
    """
    from gmld_logs.ingest.inspect import inspect_log

    console = Console(highlight=False)
    err_console = Console(stderr=True, highlight=False, soft_wrap=True)
    reports, failed = [], 0
    for path in logs:
        try:
            reports.append(inspect_log(path))
        except GmldError as err:
            failed += 1
            err_console.print(f"gmld: error: {err}", markup=False)
            reports.append({"path": str(path), "error": str(err)})
    if as_json:
        typer.echo(json.dumps(reports, indent=2))
    else:
        for report in reports:
            if "error" not in report:
                _show(console, report)
    return 2 if failed else 0
