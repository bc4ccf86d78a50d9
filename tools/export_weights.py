"""Export a training checkpoint as the package's shipped weights, with its model card data.

Usage: .venv/bin/python tools/export_weights.py runs/cpu-default [--checkpoint CKPT.pt ...]
    [--out WEIGHTS.pt]
The card records the configuration, steps, training time up to the checkpoint's step, the
validation figures of that step from the run's metrics, and the figures on the fixed reference
sample (gmld_logs/model/reference.py). ``--checkpoint`` exports a copy of an earlier checkpoint
of the run (default: the run's latest, ``checkpoint.pt``). Several checkpoints export the
uniform average of their weights; its card names the steps averaged, and its validation figures
are those of the averaged weights, measured here by the trainer's own validation (the run's
``val_data`` and ``val_pairs``), since the run logged none for them.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
from pathlib import Path
from typing import Any

import polars as pl
import torch

from gmld_logs.model.config import TrainConfig
from gmld_logs.model.describer import GmldDescriber, export_weights
from gmld_logs.model.reference import reference_figures
from gmld_logs.model.train import validate_weights

ROOT = Path(__file__).resolve().parents[1]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("run", type=Path)
    parser.add_argument("--out", type=Path, default=ROOT / "gmld_logs" / "weights" / "gmld-cpu.pt")
    parser.add_argument("--checkpoint", type=Path, nargs="+", default=None)
    args = parser.parse_args()
    checkpoints = args.checkpoint or [args.run / "checkpoint.pt"]
    steps = [
        int(torch.load(c, map_location="cpu", weights_only=False)["step"]) for c in checkpoints
    ]
    step = max(steps)
    run_config = json.loads((args.run / "config.json").read_text())
    metrics = pl.read_parquet(args.run / "metrics" / "*.parquet")
    train = metrics.filter((pl.col("split") == "train") & (pl.col("step") <= step))
    card: dict[str, Any] = {
        "trained_steps": step,
        "training_seconds": float(train.filter(pl.col("metric") == "seconds")["value"].sum()),
        "hardware": f"{platform.machine()}, {os.cpu_count()} CPU cores, torch {torch.__version__}",
        "config": run_config,
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    tmp = args.out.with_suffix(".tmp")
    if len(checkpoints) > 1:
        card["averaged_steps"] = sorted(steps)
        export_weights(checkpoints, tmp, card)
        card["last_validation"] = validate_weights(tmp, TrainConfig(**run_config)) | {"step": step}
    else:
        val = metrics.filter((pl.col("split") == "val") & (pl.col("step") == step))
        last_val = {r["metric"]: r["value"] for r in val.iter_rows(named=True)}
        if last_val:
            last_val["step"] = step
        else:
            print(f"note: {args.run} has no validation at step {step}; the card records none")
        card["last_validation"] = last_val
    export_weights(checkpoints, tmp, card)
    card["reference_sample"] = reference_figures(GmldDescriber(tmp))
    export_weights(checkpoints, tmp, card)
    tmp.replace(args.out)
    print(json.dumps({k: v for k, v in card.items() if k != "config"}, indent=2))
    print(f"{args.out}: {args.out.stat().st_size / 1e6:.1f} MB")


if __name__ == "__main__":
    main()
