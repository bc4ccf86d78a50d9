"""A weights file on the held-out validation pairs that `gmld train` validates on.

Usage: .venv/bin/python tools/validate_weights.py WEIGHTS [--config pipelines/train.yaml]
Runs the trainer's own validation (the configuration's ``val_data`` and ``val_pairs``, sampled
with its seed) on WEIGHTS, so an exported or shipped file compares with a run's logged figures:
recall (RE < 5 deg, TE < 2 m), mean TE / RE of the recalled pairs, inlier ratio (0.6 m).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from gmld_logs.config import load_stage_config
from gmld_logs.model.config import TrainConfig
from gmld_logs.model.train import validate_weights

ROOT = Path(__file__).resolve().parents[1]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("weights", type=Path)
    parser.add_argument("--config", type=Path, default=ROOT / "pipelines" / "train.yaml")
    args = parser.parse_args()
    cfg = load_stage_config(args.config, "train", TrainConfig, {})
    print(json.dumps({"weights": str(args.weights)} | validate_weights(args.weights, cfg)))


if __name__ == "__main__":
    main()
