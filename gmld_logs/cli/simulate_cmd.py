"""``gmld simulate``: multi-session LiDAR field logs with ground truth."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer
from rich.console import Console
from rich.table import Table

from gmld_logs.cli.progress import progress_bar


def simulate(
    out: Annotated[Path, typer.Option("--out", "-o", help="New directory for logs and truth.")],
    world: Annotated[
        str, typer.Option(help="urban, suburban, forest, campus, arcade or lattice.")
    ] = "urban",
    aliasing: Annotated[bool, typer.Option(help="Repeat identical blocks along roads.")] = False,
    lattice_templates: Annotated[
        int, typer.Option(help="--world lattice: blocks copy 1-3 templates (2: checkerboard).")
    ] = 2,
    lattice_terrain: Annotated[
        bool, typer.Option(help="--world lattice: add a smooth terrain that does not repeat.")
    ] = False,
    lattice_landmarks: Annotated[
        int, typer.Option(help="--world lattice: unique objects beside the driven streets.")
    ] = 0,
    trajectory: Annotated[
        str, typer.Option(help="kitti00, procedural, or a TUM/KITTI pose file.")
    ] = "kitti00",
    procedural_length: Annotated[
        float, typer.Option(help="Procedural drive length (m; for crossing: all sessions).")
    ] = 3000.0,
    sessions: Annotated[int, typer.Option(help="Number of overlapping sessions.")] = 4,
    layout: Annotated[
        str, typer.Option(help="chain (overlapping neighbours) or crossing (meet at crossings).")
    ] = "chain",
    overlap: Annotated[float, typer.Option(help="chain: metres of road neighbours share.")] = 80.0,
    reverse: Annotated[
        str, typer.Option(help="chain: sessions driven backwards: some, alternate or none.")
    ] = "some",
    disjoint_sessions: Annotated[
        int, typer.Option(help="--world lattice: further sessions far away, overlapping none.")
    ] = 0,
    sensor: Annotated[str, typer.Option(help="hdl64, os0_64, os0_128, os1_64 or vlp16.")] = "hdl64",
    fmt: Annotated[
        str, typer.Option("--format", help="mcap, ros2-sqlite3, ros2-mcap or ros1.")
    ] = "mcap",
    seed: Annotated[int, typer.Option(help="World, split, noise and drift seed.")] = 0,
    keyframe_spacing: Annotated[float, typer.Option(help="Metres between keyframes.")] = 2.0,
    all_scans: Annotated[
        bool, typer.Option(help="Write every 10 Hz scan, not only keyframes.")
    ] = False,
    organized: Annotated[bool, typer.Option(help="One row per beam, NaN for no return.")] = False,
    voxel: Annotated[float | None, typer.Option(help="Voxel-average clouds (m).")] = None,
    max_keyframes: Annotated[int | None, typer.Option(help="Cap per session.")] = None,
    drift: Annotated[
        float, typer.Option(help="Odometry translation noise per axis, fraction of each step.")
    ] = 0.007,
    drift_yaw: Annotated[
        float, typer.Option(help="Heading random walk of the odometry, deg per sqrt(m).")
    ] = 0.06,
    sensor_tilt: Annotated[
        float, typer.Option(help="Hand-held: median random roll/pitch tilt per keyframe (deg).")
    ] = 0.0,
    sweeps: Annotated[
        int,
        typer.Option(
            help="Hand-held: 10 Hz sweeps accumulated into each cloud (a de-skewed scan)."
        ),
    ] = 1,
    sweep_wobble: Annotated[
        float, typer.Option(help="With --sweeps: random turn of each earlier sweep (deg sigma).")
    ] = 1.0,
    workers: Annotated[int, typer.Option(help="Processes.")] = 2,
) -> int:
    """Ray-cast a LiDAR along a drive through a procedural world and write one log per session.

    Example: gmld simulate --world urban --trajectory kitti00 --sessions 4 --sensor hdl64
    --format mcap -o sim

    A city of repeated blocks with a fourth session far away: gmld simulate --world lattice
    --trajectory procedural --procedural-length 300 --sessions 3 --overlap 40
    --disjoint-sessions 1 --max-keyframes 80 -o sim
    """
    from pydantic import ValidationError

    from gmld_logs.config import validation_message
    from gmld_logs.errors import ConfigError
    from gmld_logs.sim.simulate import SimulateOptions
    from gmld_logs.sim.simulate import simulate as run

    try:
        options = SimulateOptions(
            world=world,
            aliasing=aliasing,
            lattice_templates=lattice_templates,
            lattice_terrain=lattice_terrain,
            lattice_landmarks=lattice_landmarks,
            trajectory=trajectory,
            procedural_length_m=procedural_length,
            sessions=sessions,
            layout=layout,
            overlap_m=overlap,
            reverse=reverse,
            disjoint_sessions=disjoint_sessions,
            sensor=sensor,
            format=fmt,
            seed=seed,
            keyframe_spacing_m=keyframe_spacing,
            all_scans=all_scans,
            organized=organized,
            voxel_m=voxel,
            max_keyframes=max_keyframes,
            drift_translation_frac=drift,
            drift_yaw_deg_per_sqrt_m=drift_yaw,
            sensor_tilt_deg=sensor_tilt,
            sweeps=sweeps,
            sweep_wobble_deg=sweep_wobble,
            workers=workers,
        )
    except ValidationError as err:
        raise ConfigError(validation_message(err, "options")) from err
    console = Console(highlight=False)
    with progress_bar(console) as bar:
        task = bar.add_task("simulate", total=None)
        outputs = run(
            options, out, progress=lambda done, total: bar.update(task, completed=done, total=total)
        )
    table = Table(title=f"simulated into {out}", header_style="bold")
    for col in ("session", "log", "clouds", "points/cloud", "length (m)"):
        table.add_column(col, justify="left" if col in ("session", "log") else "right")
    for o in outputs:
        table.add_row(
            o.name,
            o.log.name,
            str(o.clouds),
            f"{o.points / max(o.clouds, 1):.0f}",
            f"{o.length_m:.0f}",
        )
    console.print(table)
    return 0
