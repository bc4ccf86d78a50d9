"""``gmld weights export | validate | progress``: a training run's weights and figures."""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Annotated

import typer

app = typer.Typer(
    help="Export a training run's weights, validate a weights file, tabulate a run's progress.",
    no_args_is_help=True,
)


@app.command("export")
def export(
    run: Annotated[Path, typer.Argument(help="Run directory of gmld train.")],
    checkpoints: Annotated[
        list[Path] | None,
        typer.Argument(
            help="Checkpoints of the run to export; several: their average (default: the "
            "run's latest, RUN/checkpoint.pt).",
            show_default=False,
        ),
    ] = None,
    out: Annotated[
        Path | None, typer.Option(help="Weights file to write (default: the shipped file).")
    ] = None,
) -> int:
    """A run's checkpoint, or the uniform average of several, as a weights file with its card.

    The card holds the configuration, steps, training time, hardware, the validation figures
    of the exported step (measured here for an average) and the figures on the fixed reference
    sample that the shipped-weights test reproduces.
    Example: gmld weights export runs/cpu RUN/validated/*.pt --out my.pt
    """
    from gmld_logs.model.describer import default_weights
    from gmld_logs.training.weights_export import export_run

    target = out or default_weights()
    card = export_run(run, checkpoints or [], target)
    print(json.dumps({k: v for k, v in card.items() if k != "config"}, indent=2))
    print(f"{target}: {target.stat().st_size / 1e6:.1f} MB")
    return 0


@app.command("validate")
def validate(
    weights: Annotated[Path, typer.Argument(help="Weights file.")],
    config: Annotated[Path, typer.Option(help="Training configuration.")] = Path(
        "pipelines/train.yaml"
    ),
) -> int:
    """A weights file on the held-out pairs that gmld train validates on (as one JSON line).

    Runs the trainer's own validation (the configuration's val_data and val_pairs, sampled with
    its seed): recall (RE < 5 deg, TE < 2 m), mean TE / RE of the recalled pairs, inlier ratio
    (0.6 m). Example: gmld weights validate my.pt --config pipelines/train.yaml
    """
    from gmld_logs.config import load_stage_config
    from gmld_logs.errors import ConfigError
    from gmld_logs.model.config import TrainConfig
    from gmld_logs.model.train import validate_weights

    if not weights.is_file():
        raise ConfigError(f"{weights}: no such weights file")
    cfg = load_stage_config(config, "train", TrainConfig, {})
    print(json.dumps({"weights": str(weights)} | validate_weights(weights, cfg)))
    return 0


def _cell(value: object, fmt: str) -> str:
    if value is None or (isinstance(value, float) and math.isnan(value)):
        return "-"
    return format(value, fmt)


@app.command("progress")
def progress(
    run: Annotated[Path, typer.Argument(help="Run directory of gmld train.")],
    window: Annotated[int, typer.Option(help="Steps per row.", min=1)] = 250,
) -> int:
    """A training run's progress as a Markdown table, one row per window of steps.

    The mean circle, transformation and Chamfer losses, the median seconds per step, and the
    validation figures logged at the window's last step. Example: gmld weights progress runs/cpu
    """
    from gmld_logs.training.progress import progress_table

    table = progress_table(run, window)
    print(
        "| steps up to | steps logged | circle | transformation | Chamfer | s / step "
        "| val recall | val TE (m) | val RE (deg) | val inlier ratio |"
    )
    print("|---|---|---|---|---|---|---|---|---|---|")
    for row in table.iter_rows(named=True):
        recall, inliers = row.get("recall"), row.get("inlier_ratio")
        print(
            f"| {row['until']} | {row['steps']} | {_cell(row['circle'], '.2f')} | "
            f"{_cell(row['transformation'], '.0f')} | {_cell(row['chamfer'], '.2f')} | "
            f"{_cell(row['s_per_step'], '.2f')} | "
            f"{_cell(None if recall is None else 100 * recall, '.1f')} | "
            f"{_cell(row.get('te_m_mean'), '.2f')} | {_cell(row.get('re_deg_mean'), '.2f')} | "
            f"{_cell(None if inliers is None else 100 * inliers, '.1f')} |"
        )
    return 0
