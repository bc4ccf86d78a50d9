"""Exporting checkpoints as a weights file: one copied, several averaged."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import pytest
import torch

from gmld_logs.errors import ConfigError
from gmld_logs.model.describer import (
    average_checkpoints,
    default_weights,
    export_weights,
    load_weights,
)


def _checkpoint(path: Path, model: dict[str, torch.Tensor], config: dict[str, Any]) -> Path:
    torch.save({"model": model, "model_config": config, "step": 0}, path)
    return path


@pytest.fixture(scope="module")
def shipped() -> dict[str, Any]:
    return dict(torch.load(default_weights(), map_location="cpu", weights_only=False))


def test_average_of_checkpoints_is_the_mean_of_their_weights(
    tmp_path: Path, shipped: dict[str, Any]
) -> None:
    model, config = shipped["model"], shipped["model_config"]
    shifted = {k: v + 1 if v.is_floating_point() else v.clone() for k, v in model.items()}
    a = _checkpoint(tmp_path / "a.pt", model, config)
    b = _checkpoint(tmp_path / "b.pt", shifted, config)
    out = tmp_path / "avg.pt"
    export_weights([a, b], out, {"averaged_steps": [0, 0]})
    net, card = load_weights(out)
    assert card == {"averaged_steps": [0, 0]}
    loaded = net.state_dict()
    for name, value in model.items():
        assert loaded[name].dtype == value.dtype
        expected = value + 0.5 if value.is_floating_point() else value
        torch.testing.assert_close(loaded[name], expected, rtol=0, atol=1e-6)


def test_one_checkpoint_is_exported_as_it_is(tmp_path: Path, shipped: dict[str, Any]) -> None:
    a = _checkpoint(tmp_path / "a.pt", shipped["model"], shipped["model_config"])
    averaged = average_checkpoints([a])
    for name, value in shipped["model"].items():
        assert torch.equal(averaged["model"][name], value)


def test_checkpoints_of_another_configuration_are_refused(
    tmp_path: Path, shipped: dict[str, Any]
) -> None:
    other = shipped["model_config"] | {"init_dim": 32}
    a = _checkpoint(tmp_path / "a.pt", shipped["model"], shipped["model_config"])
    b = _checkpoint(tmp_path / "b.pt", shipped["model"], other)
    with pytest.raises(ConfigError, match="another model configuration"):
        average_checkpoints([a, b])
