"""``gmld ingest``: logs -> Parquet tables in a work directory."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer
from rich import box
from rich.console import Console
from rich.progress import TaskID
from rich.table import Table

from gmld_logs.cli.progress import progress_bar
from gmld_logs.errors import ConfigError

# IngestOptions fields whose command-line flag is not the field name.
FLAGS = {"pose_tolerance_s": "--pose-tolerance"}


def ingest(
    logs: Annotated[list[Path], typer.Argument(help="Session logs: .mcap, .bag, ROS 2 bag dirs.")],
    out: Annotated[Path, typer.Option("--out", "-o", help="Work directory for the tables.")],
    points_topic: Annotated[
        str | None, typer.Option(help="PointCloud2 topic (default: auto).")
    ] = None,
    pose_topic: Annotated[str | None, typer.Option(help="Pose topic (default: auto).")] = None,
    pose_frame: Annotated[
        str | None,
        typer.Option(
            help="Frame whose pose the pose topic gives (default: Odometry's child frame, "
            "else the sensor's)."
        ),
    ] = None,
    sensor_frame: Annotated[
        str | None,
        typer.Option(help="Sensor frame name for clouds published in the odometry frame."),
    ] = None,
    pose_tolerance: Annotated[
        float | None,
        typer.Option(help="Seconds within which bracketing poses are interpolated [0.1]."),
    ] = None,
    keyframe_distance: Annotated[
        float | None,
        typer.Option(help="Select keyframes from raw scans: after moving this far (m)."),
    ] = None,
    keyframe_angle: Annotated[
        float | None, typer.Option(help="... or after turning this much (deg).")
    ] = None,
    pose_graph: Annotated[
        Path | None, typer.Option(help="g2o pose graph of the session (one log only).")
    ] = None,
    odometry: Annotated[
        str | None,
        typer.Option(
            help="Poses: auto (the pose topic; KISS-ICP LiDAR odometry when the log has no "
            "pose source; the default), kiss-icp (LiDAR odometry, pose topics ignored) or none."
        ),
    ] = None,
    config: Annotated[
        Path | None,
        typer.Option(help="Stage configuration (pipelines/ingest.yaml); flags given win."),
    ] = None,
) -> int:
    """Read keyframe clouds, poses and tf from each log into WORK/{sessions,keyframes,edges,tf}/.

    Example: gmld ingest session_a.mcap session_b/ -o work
    """
    from pydantic import ValidationError

    from gmld_logs.config import read_section, validation_message
    from gmld_logs.ingest.options import IngestOptions
    from gmld_logs.ingest.session import ingest_log, session_id

    flags = {
        "points_topic": points_topic,
        "pose_topic": pose_topic,
        "pose_frame": pose_frame,
        "sensor_frame": sensor_frame,
        "pose_tolerance_s": pose_tolerance,
        "keyframe_distance": keyframe_distance,
        "keyframe_angle": keyframe_angle,
        "pose_graph": pose_graph,
        "odometry": odometry,
    }
    given = {k: v for k, v in flags.items() if v is not None}
    from_file = read_section(config, "ingest") if config is not None else {}
    try:
        options = IngestOptions(**{**from_file, **given})
    except ValidationError as err:
        first = err.errors()[0]
        field = str(first["loc"][0]) if first["loc"] else ""
        if not field:  # options that exclude each other
            raise ConfigError(str(first["msg"]).removeprefix("Value error, ")) from err
        if field not in given and config is not None:
            raise ConfigError(validation_message(err, f"{config} [ingest]")) from err
        flag = FLAGS.get(field, "--" + field.replace("_", "-"))
        raise ConfigError(
            f"{flag} {first['input']}: {first['msg'].lower()}; see 'gmld ingest --help'"
        ) from err
    pose_graph = options.pose_graph
    if pose_graph is not None and len(logs) != 1:
        raise ConfigError("--pose-graph belongs to one session: ingest that log on its own")
    names = [session_id(p.absolute()) for p in logs]
    dupes = sorted({n for n in names if names.count(n) > 1})
    if dupes:
        raise ConfigError(
            f"several logs would be session {', '.join(dupes)}; sessions are named "
            "after their log, so rename one"
        )
    console = Console(highlight=False)
    if not console.is_terminal:
        console.width = 160  # a pipe or a log file: no need to squeeze the summary
    results = []
    with progress_bar(console) as bar:
        for path, name in zip(logs, names, strict=True):
            task = bar.add_task(f"ingest {name}", total=None)

            def step(done: int, total: int, task: TaskID = task) -> None:
                bar.update(task, completed=done, total=total or None)

            def say(line: str) -> None:
                bar.console.print(line, markup=False, soft_wrap=True)

            results.append(ingest_log(path, out, options, progress=step, announce=say))
    table = Table(title=f"ingested into {out}", header_style="bold", box=box.SIMPLE)
    table.add_column("session", no_wrap=True)
    table.add_column("fmt", no_wrap=True)
    for col in ("clouds", "keyframes", "no pose", "bad", "empty", "unselected", "NaN", "edges"):
        table.add_column(col, justify="right", no_wrap=True)
    for r in results:
        c = r.counts
        table.add_row(
            r.session,
            r.format,
            str(c.clouds_read),
            str(c.keyframes),
            str(c.skipped_no_pose),
            str(c.skipped_undecodable),
            str(c.skipped_empty),
            str(c.skipped_by_selection),
            str(c.nonfinite_points_dropped),
            str(r.n_edges),
        )
    console.print(table)
    for r in results:
        for note in r.notes:
            console.print(f"  {r.session}: {note}", markup=False)
    return 0
