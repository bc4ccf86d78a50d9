"""``gmld train`` and ``gmld describe``: the learned descriptors."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Literal

import typer
from rich.console import Console
from rich.progress import TaskID, TextColumn

from gmld_logs.cli.progress import progress_bar


def train(
    config: Annotated[Path, typer.Option(help="Training configuration.")] = Path(
        "pipelines/train.yaml"
    ),
    out: Annotated[Path | None, typer.Option(help="Run directory (default: the config's).")] = None,
    steps: Annotated[
        int | None, typer.Option(help="Train this many more steps, then stop.")
    ] = None,
    device: Annotated[str | None, typer.Option(help="auto, cpu, cuda or cuda:N.")] = None,
) -> int:
    """Train the descriptor model; resumes exactly from the run's checkpoint when it has one.

    Example: gmld train --config pipelines/train.yaml --steps 500
    """
    import torch

    from gmld_logs.config import load_stage_config
    from gmld_logs.model.config import TrainConfig
    from gmld_logs.model.train import Trainer

    cfg = load_stage_config(config, "train", TrainConfig, {"out": out, "device": device})
    if cfg.threads is None:
        torch.set_num_threads(max(1, torch.get_num_threads()))
    trainer = Trainer(cfg)
    console = Console(highlight=False)
    console.print(f"training in {cfg.out} from step {trainer.step}")
    with progress_bar(console, TextColumn("{task.fields[loss]}"), transient=False) as bar:
        task = bar.add_task("train", total=cfg.steps, completed=trainer.step, loss="")

        def report(step: int, end: int, values: dict[str, float]) -> None:
            bar.update(task, completed=step, loss=f"loss {values['total']:.3f}")

        trainer.run(steps, report, announce=bar.console.print)
    return 0


def _crop_radius(text: str) -> float | Literal["training"] | None:
    """``--crop-radius``: 'training', 0 (no crop) or a positive distance."""
    from gmld_logs.errors import ConfigError

    if text == "training":
        return "training"
    try:
        value = float(text)
    except ValueError:
        value = -1.0
    if not value >= 0:
        raise ConfigError(f"--crop-radius {text}: a distance (m), 0 (all points) or 'training'")
    return value or None


def describe(
    work: Annotated[Path, typer.Argument(help="Work directory written by gmld ingest.")],
    method: Annotated[str, typer.Option(help="gmld (learned) or fpfh (classical).")] = "gmld",
    model: Annotated[Path | None, typer.Option(help="Weights file (default: shipped).")] = None,
    device: Annotated[str, typer.Option(help="auto, cpu, cuda or cuda:N.")] = "cpu",
    crop_radius: Annotated[
        str,
        typer.Option(
            help="Describe points within this distance of the sensor (m); 'training': the "
            "radius the weights were trained with; 0: all points."
        ),
    ] = "training",
    batch: Annotated[
        int,
        typer.Option(help="Keyframes prepared ahead of the model, by as many threads.", min=1),
    ] = 1,
    workers: Annotated[
        int,
        typer.Option(
            help="Processes describing keyframes at once (CPU), sharing torch's threads.", min=1
        ),
    ] = 1,
    yaws: Annotated[
        int,
        typer.Option(
            help="Also describe every keyframe turned to this many headings about its sensor, "
            "for verify.yaw_hypotheses (each further heading costs a plain pass, in this "
            "process).",
            min=1,
            max=36,
        ),
    ] = 1,
    yaw_average: Annotated[
        int,
        typer.Option(
            help="Average each keypoint's learned descriptor over this many headings of its "
            "cloud (describe.yaw_average; the model runs this many times a keyframe).",
            min=1,
            max=36,
        ),
    ] = 1,
) -> int:
    """Keypoints and local descriptors for every keyframe -> WORK/descriptors/.

    Keyframes already described by the same model are kept. Example: gmld describe work
    """
    from gmld_logs.errors import ConfigError, StageError
    from gmld_logs.model.describer import GmldDescriber
    from gmld_logs.stages.describe import Describer, Progress, describe_session
    from gmld_logs.stages.fpfh import FpfhDescriber
    from gmld_logs.stages.yaw_search import averaged_over_yaws, describe_session_turned

    if method not in ("gmld", "fpfh"):
        raise ConfigError(f"--method {method}: choose gmld or fpfh")
    if method == "fpfh" and yaw_average > 1:
        raise ConfigError(
            "--yaw-average applies to the learned descriptors (--method gmld); FPFH's do not "
            "depend on the cloud's heading"
        )
    radius = _crop_radius(crop_radius)
    sessions = sorted(p.stem for p in (work / "keyframes").glob("*.parquet"))
    if not sessions:
        raise StageError(f"{work}: no keyframes tables; run `gmld ingest LOG... -o {work}` first")
    gmld = GmldDescriber(model, device, crop_radius=radius)
    describer: Describer = (
        averaged_over_yaws(gmld, yaw_average) if method == "gmld" else FpfhDescriber(gmld)
    )
    pool = None
    if workers > 1:
        from gmld_logs.stages.describe_workers import DescriberSpec, DescribeWorkers

        kind: Literal["gmld", "fpfh"] = "gmld" if method == "gmld" else "fpfh"
        spec = DescriberSpec(kind, model, device, radius, yaw_average)
        pool = DescribeWorkers.sharing_threads(spec, workers)
    console = Console(highlight=False)
    try:
        with progress_bar(console) as bar:
            for session in sessions:
                task = bar.add_task(f"describe {session}", total=None)

                def report(done: int, total: int, task: TaskID = task) -> None:
                    bar.update(task, completed=done, total=total)

                new, kept = describe_session(
                    work, session, describer, progress=report, batch=batch, workers=pool
                )
                console.print(
                    f"{session}: {new} keyframes described, {kept} kept ({method}, "
                    f"model {describer.model_id})"
                )
                if yaws > 1:

                    def turned_report(h: int, session: str = session) -> Progress:
                        task = bar.add_task(f"describe {session} yaw {h}/{yaws}", total=None)
                        return lambda done, total: bar.update(task, completed=done, total=total)

                    new, kept = describe_session_turned(
                        work, session, describer, yaws, turned_report
                    )
                    console.print(
                        f"{session}: {yaws - 1} further headings, {new} descriptions made, "
                        f"{kept} kept"
                    )
    finally:
        if pool is not None:
            pool.close()
    return 0
