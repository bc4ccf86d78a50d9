"""The describer's crop: only points near the sensor reach the model, and the cache key says so."""

from __future__ import annotations

import numpy as np
import pytest

from gmld_logs.errors import ConfigError
from gmld_logs.model.describer import GmldDescriber


def _street(rng: np.random.Generator, extent: float = 70.0) -> np.ndarray:
    """Ground, two facades and scattered poles along a straight street, out to ``extent``."""
    x = rng.uniform(-extent, extent, 30000)
    ground = np.stack([x, rng.uniform(-8, 8, x.size), np.full(x.size, -1.7)], axis=1)
    xs = rng.uniform(-extent, extent, 20000)
    facades = np.stack(
        [xs, np.where(rng.random(xs.size) < 0.5, -8.0, 8.0), rng.uniform(-1.7, 6, xs.size)], axis=1
    )
    poles = np.repeat(np.arange(-extent, extent, 7.0), 200)
    poles = np.stack(
        [
            poles + rng.normal(0, 0.1, poles.size),
            rng.normal(5.0, 0.1, poles.size),
            rng.uniform(-1.7, 3.0, poles.size),
        ],
        axis=1,
    )
    return np.concatenate([ground, facades, poles]).astype(np.float32)


def test_crop_keeps_keypoints_near_the_sensor() -> None:
    cloud = _street(np.random.default_rng(3))
    full = GmldDescriber().describe(cloud)
    cropped_describer = GmldDescriber(crop_radius=25.0)
    cropped = cropped_describer.describe(cloud)
    assert np.linalg.norm(full.keypoints, axis=1).max() > 40.0
    # a keypoint is a weighted mean of dense points, all within the radius
    assert np.linalg.norm(cropped.keypoints, axis=1).max() <= 25.0 + 1e-4
    assert 0 < len(cropped.keypoints) < len(full.keypoints)
    assert cropped.descriptors.shape == (len(cropped.keypoints), 256)


def test_crop_is_part_of_the_model_id() -> None:
    plain, cropped = GmldDescriber(), GmldDescriber(crop_radius=40.0)
    assert cropped.model_id == f"{plain.model_id}-r40"
    assert GmldDescriber(crop_radius=30.0).model_id != cropped.model_id


def test_training_crop_is_the_radius_the_weights_were_trained_with() -> None:
    describer = GmldDescriber(crop_radius="training")
    assert describer.crop_radius == describer.card["config"]["crop_radius"] == 40.0
    assert describer.model_id == GmldDescriber(crop_radius=40.0).model_id


@pytest.mark.parametrize("radius", [0.0, -5.0, "train"])
def test_bad_crop_radius_is_refused(radius: float | str) -> None:
    with pytest.raises(ConfigError, match="crop radius"):
        GmldDescriber(crop_radius=radius)  # type: ignore[arg-type]


def test_merge_config_crop_radius() -> None:
    from pydantic import ValidationError

    from gmld_logs.stages.merge_config import MergeConfig

    assert MergeConfig().describe.crop_radius == "training"
    assert (
        MergeConfig.model_validate({"describe": {"crop_radius": None}}).describe.crop_radius is None
    )
    assert MergeConfig.model_validate({"describe": {"crop_radius": 30}}).describe.crop_radius == 30
    for bad in (0, -1, "far"):
        with pytest.raises(ValidationError):
            MergeConfig.model_validate({"describe": {"crop_radius": bad}})
