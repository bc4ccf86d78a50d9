"""``gmld dataset sim | logs``: data roots for training and evaluation."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

app = typer.Typer(
    help="Make data roots (ingested tables + ground truth) for gmld train and gmld eval "
    "registration.",
    no_args_is_help=True,
)


@app.command("sim")
def sim(
    out: Annotated[Path, typer.Option(help="Folder of the split's data roots.")],
    split: Annotated[
        str,
        typer.Option(
            help="train, val, tiny, train-wide, train-campus, val-campus, train-arcade or "
            "val-arcade."
        ),
    ] = "train",
    length: Annotated[float, typer.Option(help="Procedural drive (m).", min=100)] = 1000.0,
    sessions: Annotated[int, typer.Option(help="Sessions per world.", min=1)] = 2,
    max_keyframes: Annotated[
        int | None, typer.Option(help="Cap per session.", min=2, show_default=False)
    ] = None,
    workers: Annotated[int, typer.Option(help="Simulation processes.", min=1)] = 2,
    sensor: Annotated[str, typer.Option(help="hdl64, os0_64, os0_128, os1_64 or vlp16.")] = "hdl64",
    sensor_tilt: Annotated[float, typer.Option(help="Hand-held median tilt (deg).")] = 0.0,
    sweeps: Annotated[int, typer.Option(help="Sweeps accumulated per cloud.", min=1)] = 1,
    sweep_wobble: Annotated[
        float, typer.Option(help="With --sweeps: shake per sweep (deg).")
    ] = 1.0,
) -> int:
    """Simulate, then ingest, every (world, seed) of a split: OUT/<world>-<seed>/{sim,work}.

    A sensor other than the HDL-64E, a tilt or sweeps add to the root's name (e.g.
    OUT/urban-1-os0_128). A root already made is kept. The validation splits use worlds and
    seeds never trained on. Example: gmld dataset sim --out data/val --split val --length 600
    """
    from gmld_logs.errors import ConfigError
    from gmld_logs.sim.sensors import SENSORS
    from gmld_logs.training.simulated_data import SPLITS, DataOptions, make_simulated_data

    if split not in SPLITS:
        raise ConfigError(f"--split {split}: choose among {', '.join(SPLITS)}")
    if sensor not in SENSORS:
        raise ConfigError(f"--sensor {sensor}: choose among {', '.join(sorted(SENSORS))}")
    options = DataOptions(
        length_m=length,
        sessions=sessions,
        max_keyframes=max_keyframes,
        workers=workers,
        sensor=sensor,
        sensor_tilt_deg=sensor_tilt,
        sweeps=sweeps,
        sweep_wobble_deg=sweep_wobble,
    )
    for made in make_simulated_data(out, split, options):
        if made.keyframes is None:
            print(f"{made.root}: done already")
        else:
            print(f"{made.root}: {made.keyframes} keyframes in {made.seconds:.0f} s", flush=True)
    return 0


def _session_map(text: str) -> dict[str, str]:
    from gmld_logs.errors import ConfigError

    pairs = [item.split("=", 1) for item in text.split(",") if item]
    if not pairs or any(len(p) != 2 or not all(p) for p in pairs):
        raise ConfigError(f"--truth-sessions {text!r}: give NAME_IN_FILE=LOG_SESSION,...")
    return {p[0]: p[1] for p in pairs}


@app.command("logs")
def logs(
    log_paths: Annotated[
        list[Path], typer.Argument(metavar="LOG...", help="Logs (MCAP, ROS 2 bag dir, ROS 1 bag).")
    ],
    truth: Annotated[
        Path,
        typer.Option(
            help="CSV or Parquet of session, stamp_ns, x, y, z, qx, qy, qz, qw: the sensor's "
            "pose in one world frame."
        ),
    ],
    out: Annotated[Path, typer.Option(help="Data root to make (must not exist).")],
    truth_sessions: Annotated[
        str | None,
        typer.Option(help="Rename the truth file's sessions: NAME_IN_FILE=LOG_SESSION,..."),
    ] = None,
    x_min: Annotated[float | None, typer.Option(help="Region bound (m).")] = None,
    x_max: Annotated[float | None, typer.Option(help="Region bound (m).")] = None,
    y_min: Annotated[float | None, typer.Option(help="Region bound (m).")] = None,
    y_max: Annotated[float | None, typer.Option(help="Region bound (m).")] = None,
) -> int:
    """A data root from your own logs and their ground truth: OUT/work and OUT/ground_truth.

    Ingests the logs into OUT/work (default ingest options; for others run `gmld ingest LOG -o
    OUT/work` and put the ground truth beside it as OUT/ground_truth.parquet or .csv) and keeps
    the poses whose sensor lies in the box of the bounds (a bound not given is open), so one log
    can give a training root and a held-out one. Sessions are named after their logs. The logs
    and the truth file are only read.
    Example: gmld dataset logs run1.mcap run2/ --truth poses.csv --x-max 0 --out data/west
    """
    from gmld_logs.model.data_roots import Region, make_log_root

    bounds = {"x_min": x_min, "x_max": x_max, "y_min": y_min, "y_max": y_max}
    given = {side: value for side, value in bounds.items() if value is not None}
    ingested, matched = make_log_root(
        log_paths,
        truth,
        out,
        session_map=_session_map(truth_sessions) if truth_sessions is not None else None,
        region=Region(**given) if given else None,
    )
    print(f"{out}: {ingested} keyframes, {matched} of them with ground truth")
    return 0
