"""Every stage configuration shipped in pipelines/ loads with its stage's settings class."""

from __future__ import annotations

from pathlib import Path

import pytest

from gmld_logs.cli.merge_cmd import load_merge_config
from gmld_logs.config import load_stage_config
from gmld_logs.model.config import TrainConfig

PIPELINES = Path(__file__).resolve().parents[1] / "pipelines"


@pytest.mark.parametrize("path", sorted(PIPELINES.glob("train*.yaml")), ids=lambda p: p.name)
def test_training_configurations_load(path: Path) -> None:
    cfg = load_stage_config(path, "train", TrainConfig, {})
    assert cfg.steps >= 1


@pytest.mark.parametrize(
    "path",
    [PIPELINES / "merge.yaml", *sorted((PIPELINES / "bench").glob("*.yaml"))],
    ids=lambda p: p.name,
)
def test_merge_configurations_load(path: Path) -> None:
    cfg = load_merge_config(path, {})
    assert cfg.candidates.s >= 1
