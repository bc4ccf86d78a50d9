"""The learned model as a describer for the describe stage, loading weights from a local file.

The default weights ship inside the package (``gmld_logs/weights/gmld-cpu.pt``); nothing is ever
downloaded. A weights file holds ``model`` (state dict), ``model_config`` and ``card`` (what it
was trained on and its validation figures).
"""

from __future__ import annotations

from collections.abc import Sequence
from importlib.resources import files
from pathlib import Path
from typing import Any, Literal

import numpy as np
import torch
from numpy.typing import NDArray

from gmld_logs.errors import ConfigError
from gmld_logs.model.config import ModelConfig
from gmld_logs.model.gmld_net import GmldNet, model_id
from gmld_logs.model.interfaces import Pyramid
from gmld_logs.model.pairs import crop_cloud
from gmld_logs.stages.describe import KeyframeDescription

DEFAULT_WEIGHTS = "gmld-cpu.pt"
TRAINING_CROP = "training"  # crop_radius: the radius the weights were trained with


def default_weights() -> Path:
    """The weights shipped with the package."""
    return Path(str(files("gmld_logs.weights") / DEFAULT_WEIGHTS))


def resolve_device(device: str) -> str:
    """The torch device that ``describe.device`` names: ``auto`` (a CUDA device where torch sees
    one, else the CPU), ``cpu``, ``cuda`` or ``cuda:N``. A CUDA device that torch does not see is
    a :class:`ConfigError`, never the CPU instead."""
    if device == "auto":
        return "cuda" if torch.cuda.is_available() else "cpu"
    try:
        kind = torch.device(device).type
    except RuntimeError:
        kind = ""
    if kind not in ("cpu", "cuda"):
        raise ConfigError(f"device {device!r}: choose auto, cpu, cuda or cuda:N")
    if kind == "cuda" and not torch.cuda.is_available():
        raise ConfigError(
            f"device {device}: this torch ({torch.__version__}) sees no CUDA device; use "
            "--device cpu (or auto), or install a CUDA build of torch"
        )
    if kind == "cuda" and torch.device(device).index is not None:
        index, count = torch.device(device).index, torch.cuda.device_count()
        if index >= count:
            raise ConfigError(f"device {device}: torch sees {count} CUDA device(s)")
    return device


def load_weights(path: Path, device: str = "cpu") -> tuple[GmldNet, dict[str, Any]]:
    """Model (strict load, eval mode) and the file's card, on ``device`` (see
    :func:`resolve_device`)."""
    if not path.is_file():
        raise ConfigError(
            f"{path}: no such weights file; train one with `gmld train` or pass "
            "--model to a weights file"
        )
    device = resolve_device(device)
    try:
        state = torch.load(path, map_location=device, weights_only=False)
        model = GmldNet(ModelConfig(**state["model_config"]))
        model.load_state_dict(state["model"], strict=True)
    except (KeyError, RuntimeError, ValueError, OSError) as err:
        raise ConfigError(
            f"{path}: not a gmld weights file ({type(err).__name__}: "
            f"{' '.join(str(err).split())[:200]})"
        ) from err
    return model.to(device).eval(), dict(state.get("card", {}))


def average_checkpoints(checkpoints: Sequence[Path]) -> dict[str, Any]:
    """The uniform average of the model weights of training checkpoints of one configuration.

    Returns ``{"model": state dict, "model_config": ...}``; one checkpoint gives its own weights.
    The model has no batch statistics (group and layer norms only), so an average of weights
    along one training run is a usable model as it stands.
    """
    if not checkpoints:
        raise ValueError("no checkpoints to average")
    total: dict[str, torch.Tensor] = {}
    config: Any = None
    for path in checkpoints:
        state = torch.load(path, map_location="cpu", weights_only=False)
        if config is None:
            config = state["model_config"]
            total = {k: v.detach().clone().double() for k, v in state["model"].items()}
            dtypes = {k: v.dtype for k, v in state["model"].items()}
            continue
        if state["model_config"] != config:
            raise ConfigError(f"{path}: a checkpoint of another model configuration")
        if state["model"].keys() != total.keys():
            raise ConfigError(f"{path}: other parameters than {checkpoints[0]}")
        for k, v in state["model"].items():
            total[k] += v.double()
    model = {k: (v / len(checkpoints)).to(dtypes[k]) for k, v in total.items()}
    return {"model": model, "model_config": config}


def export_weights(checkpoints: Sequence[Path], out: Path, card: dict[str, Any]) -> None:
    """Training checkpoints -> a small weights file (no optimiser state), with its card.

    Several checkpoints are averaged (:func:`average_checkpoints`).
    """
    torch.save(average_checkpoints(checkpoints) | {"card": card}, out)


class GmldDescriber:
    """Keypoints and 256-d descriptors from the learned model.

    ``crop_radius`` keeps only the points within that distance of the sensor (m) before the
    model sees them; ``"training"`` takes the radius the weights were trained with (their
    card's ``config.crop_radius``; all points when the card names none). The radius is part of
    ``model_id``, so a work directory described with another radius is described again.

    ``device``: ``auto``, ``cpu``, ``cuda`` or ``cuda:N`` (:func:`resolve_device`; the resolved
    one is :attr:`device`). On a CUDA device the model runs there; the crop, voxelisation and
    neighbour pyramid stay on the CPU (``describe.batch`` prepares keyframes ahead of it).
    """

    method = "gmld"

    def __init__(
        self,
        weights: Path | None = None,
        device: str = "cpu",
        crop_radius: float | Literal["training"] | None = None,
    ) -> None:
        path = weights or default_weights()
        if isinstance(crop_radius, str) and crop_radius != TRAINING_CROP:
            raise ConfigError(f"describe crop radius {crop_radius!r}: a distance (m) or 'training'")
        if isinstance(crop_radius, float | int) and not crop_radius > 0:
            raise ConfigError(f"describe crop radius {crop_radius}: must be positive (metres)")
        device = resolve_device(device)
        self.model, self.card = load_weights(path, device)
        radius: float | None
        if isinstance(crop_radius, str):  # "training"
            trained = self.card.get("config", {}).get("crop_radius")
            radius = float(trained) if trained else None
        else:
            radius = None if crop_radius is None else float(crop_radius)
        self.device = torch.device(device)
        self.crop_radius = radius
        weights_id = model_id(self.model)
        self.model_id = weights_id if radius is None else f"{weights_id}-r{radius:g}"

    def prepare(self, points: NDArray[np.float32]) -> Pyramid:
        """The cropped, voxelised cloud and its neighbour pyramid (numpy/scipy; thread-safe)."""
        if self.crop_radius is not None:
            points = crop_cloud(points, None, self.crop_radius)
        return self.model.prepare(points)

    @torch.no_grad()
    def run(self, pyramid: Pyramid) -> KeyframeDescription:
        """Run the model on a prepared keyframe."""
        out = self.model(pyramid.to(self.device))
        return KeyframeDescription(
            out.keypoints.cpu().numpy().astype(np.float32),
            out.descriptors.cpu().numpy().astype(np.float32),
            out.covariances.cpu().numpy().astype(np.float32),
            out.normals.cpu().numpy().astype(np.float32),
        )

    def describe(self, points: NDArray[np.float32]) -> KeyframeDescription:
        """Run the model on one keyframe's points (sensor frame)."""
        return self.run(self.prepare(points))
