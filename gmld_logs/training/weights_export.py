"""A training run's checkpoint (or the average of several) as a weights file with its card.

The card records the run's configuration, the steps, the training time up to the exported step,
the hardware, the validation figures of that step and the figures on the fixed reference sample
(:mod:`gmld_logs.model.reference`), which the shipped-weights test reproduces. Several
checkpoints export the uniform average of their weights; the card names the steps averaged, and
its validation figures are those of the averaged weights, measured here by the trainer's own
validation (the run's ``val_data`` and ``val_pairs``), since the run logged none for them.
"""

from __future__ import annotations

import json
import os
import platform
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import polars as pl
import torch

from gmld_logs.errors import ConfigError
from gmld_logs.model.config import TrainConfig
from gmld_logs.model.describer import GmldDescriber, export_weights
from gmld_logs.model.reference import reference_figures
from gmld_logs.model.train import validate_weights


def _checkpoint_step(path: Path) -> int:
    if not path.is_file():
        raise ConfigError(f"{path}: no such checkpoint; give a .pt file the run wrote")
    return int(torch.load(path, map_location="cpu", weights_only=False)["step"])


def _run_metrics(run: Path) -> pl.DataFrame:
    files = sorted((run / "metrics").glob("*.parquet"))
    if not (run / "config.json").is_file() or not files:
        raise ConfigError(
            f"{run}: no config.json or metrics/*.parquet; give a `gmld train --out` directory"
        )
    return pl.read_parquet(files)


def export_run(
    run: Path, checkpoints: Sequence[Path], out: Path, note: Any = print
) -> dict[str, Any]:
    """Write ``out`` (atomically) from ``checkpoints`` of ``run`` (none: its latest,
    ``checkpoint.pt``) and return its card. ``note`` gets what the card lacks."""
    chosen = list(checkpoints) or [run / "checkpoint.pt"]
    metrics = _run_metrics(run)
    steps = [_checkpoint_step(c) for c in chosen]
    step = max(steps)
    run_config = json.loads((run / "config.json").read_text())
    train = metrics.filter((pl.col("split") == "train") & (pl.col("step") <= step))
    card: dict[str, Any] = {
        "trained_steps": step,
        "training_seconds": float(train.filter(pl.col("metric") == "seconds")["value"].sum()),
        "hardware": f"{platform.machine()}, {os.cpu_count()} CPU cores, torch {torch.__version__}",
        "config": run_config,
    }
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(out.name + ".tmp")
    try:
        if len(chosen) > 1:
            card["averaged_steps"] = sorted(steps)
            export_weights(chosen, tmp, card)
            validation = validate_weights(tmp, TrainConfig(**run_config))
            card["last_validation"] = validation | {"step": step}
        else:
            val = metrics.filter((pl.col("split") == "val") & (pl.col("step") == step))
            last_val: dict[str, Any] = {r["metric"]: r["value"] for r in val.iter_rows(named=True)}
            if last_val:
                last_val["step"] = step
            else:
                note(f"note: {run} has no validation at step {step}; the card records none")
            card["last_validation"] = last_val
        export_weights(chosen, tmp, card)
        card["reference_sample"] = reference_figures(GmldDescriber(tmp))
        export_weights(chosen, tmp, card)
        tmp.replace(out)
    finally:
        tmp.unlink(missing_ok=True)
    return card
