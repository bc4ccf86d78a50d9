"""Export a training checkpoint as the package's shipped weights, with its model card data.

Usage: .venv/bin/python tools/export_weights.py runs/cpu-default [--out WEIGHTS.pt]
The card records the configuration, steps, training time, the last validation figures from the
run's metrics, and the figures on the fixed reference sample (gmld_logs/model/reference.py).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
from pathlib import Path

import polars as pl
import torch

from gmld_logs.model.describer import GmldDescriber, export_weights
from gmld_logs.model.reference import reference_figures

ROOT = Path(__file__).resolve().parents[1]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("run", type=Path)
    parser.add_argument("--out", type=Path, default=ROOT / "gmld_logs" / "weights" / "gmld-cpu.pt")
    args = parser.parse_args()
    metrics = pl.read_parquet(args.run / "metrics" / "*.parquet")
    train = metrics.filter(pl.col("split") == "train")
    val = metrics.filter(pl.col("split") == "val")
    last_val = {}
    if val.height:
        step = val["step"].max()
        last_val = {
            r["metric"]: r["value"]
            for r in val.filter(pl.col("step") == step).iter_rows(named=True)
        } | {"step": step}
    state = torch.load(args.run / "checkpoint.pt", map_location="cpu", weights_only=False)
    card = {
        "trained_steps": int(state["step"]),
        "training_seconds": float(train.filter(pl.col("metric") == "seconds")["value"].sum()),
        "hardware": f"{platform.machine()}, {os.cpu_count()} CPU cores, torch {torch.__version__}",
        "config": json.loads((args.run / "config.json").read_text()),
        "last_validation": last_val,
    }
    tmp = args.out.with_suffix(".tmp")
    export_weights(args.run / "checkpoint.pt", tmp, card)
    card["reference_sample"] = reference_figures(GmldDescriber(tmp))
    export_weights(args.run / "checkpoint.pt", tmp, card)
    tmp.replace(args.out)
    print(json.dumps({k: v for k, v in card.items() if k != "config"}, indent=2))
    print(f"{args.out}: {args.out.stat().st_size / 1e6:.1f} MB")


if __name__ == "__main__":
    main()
