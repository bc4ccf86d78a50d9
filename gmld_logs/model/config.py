"""Model and training configurations (pydantic, ``extra="forbid"``), read from pipelines/*.yaml."""

from __future__ import annotations

from pathlib import Path

from pydantic import BaseModel, ConfigDict, Field


class ModelConfig(BaseModel):
    """Architecture of the descriptor network; stored inside every checkpoint."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    voxel: float = Field(0.3, gt=0, description="Input voxel size (m).")
    num_stages: int = Field(4, ge=2, description="Backbone stages (voxel doubles per stage).")
    init_dim: int = Field(32, ge=4, description="Backbone width of the first stage.")
    dense_dim: int = Field(64, ge=4, description="Decoder feature width at stage 1.")
    kernel_size: int = Field(15, description="KPConv kernel points.")
    radius_factor: float = Field(4.25, gt=0, description="Conv radius / stage voxel.")
    sigma_factor: float = Field(2.0, gt=0, description="Kernel extent / stage voxel.")
    neighbor_limits: list[int] = Field(
        default_factory=lambda: [24, 24, 24, 24],
        description="Neighbours kept per point, one per stage (the nearest within the radius).",
    )
    keypoint_k: int = Field(64, ge=4, description="Dense neighbours per sparse point.")
    keypoint_dilation: int = Field(2, ge=1, description="Training: k of dilation*k at random.")
    descriptor_dim: int = Field(256, ge=8, description="Length of each keypoint's descriptor.")
    heads: int = Field(4, ge=1, description="Attention heads per self-attention layer.")
    layers: int = Field(3, ge=0, description="Self-attention layers.")
    use_keypoints: bool = Field(True, description="False: the 'without keypoints' ablation.")
    use_plane: bool = Field(True, description="False: GeoTransformer embeddings only.")
    covariance_k: int = Field(20, ge=3, description="Dense points per keypoint covariance.")


class TrainConfig(BaseModel):
    """A training run: data, schedule, losses, checkpoints."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    model: ModelConfig = Field(
        default_factory=ModelConfig,
        description="Architecture; must match init_from's and the run's checkpoint.",
    )
    train_data: list[Path] = Field(
        default_factory=lambda: [Path("data/train")],
        description="Data roots to train on: folders with work/ and their ground truth, or "
        "folders of such folders.",
    )
    train_data_repeats: list[int] | None = Field(
        None,
        description="One per train_data path: its pairs are drawn this many times as often "
        "(default 1 each).",
    )
    val_data: list[Path] = Field(
        default_factory=lambda: [Path("data/val")],
        description="Data roots to validate on (as train_data).",
    )
    out: Path = Field(
        Path("runs/default"), description="Run directory: checkpoints, metrics, validated weights."
    )
    init_from: Path | None = Field(
        None,
        description="Start from these weights (e.g. the shipped ones) when out/ has no "
        "checkpoint; the optimiser starts fresh.",
    )
    seed: int = Field(
        0, description="Seed of initialisation, pair order, augmentation, validation pairs."
    )
    steps: int = Field(20000, ge=1, description="Total training steps (one pair a step).")
    lr: float = Field(3e-4, gt=0, description="Initial Adam learning rate.")
    lr_decay: float = Field(0.95, gt=0, le=1, description="Exponential decay factor ...")
    lr_decay_every: int = Field(1000, ge=1, description="... applied every this many steps.")
    pair_max_distance: float = Field(10.0, gt=0, description="Training pairs: sensors this close.")
    pair_min_overlap: float = Field(
        0.3, ge=0, le=1, description="Training pairs: clouds overlapping at least this share."
    )
    pair_min_turn_deg: float = Field(
        0.0,
        ge=0,
        le=180,
        description="Training pairs: keep only those whose true rotation is at least this "
        "(deg); 0 keeps all. Walked revisits turn between the scans where driven ones mostly "
        "do not.",
    )
    crop_radius: float | None = Field(40.0, description="Train on points within this radius.")
    max_points: int | None = Field(12000, description="... and at most this many (random).")
    crop_radius_min: float | None = Field(
        None,
        gt=0,
        description="Draw each pair's crop radius from [crop_radius_min, crop_radius] "
        "(short-range scenes; never below 1.5 x the sensors' distance); None: always crop_radius.",
    )
    augment: bool = Field(True, description="Random rotation, translation, dropout, jitter.")
    augment_roll_pitch_deg: float = Field(
        3.0,
        ge=0,
        le=90,
        description="Augmentation tilts each cloud by roll and pitch uniform in +- this (deg); "
        "handheld and vehicle-mounted sensors tilt more than the paper's 3 deg.",
    )
    positive_radius: float = Field(0.6, gt=0, description="Keypoint patch radius r (m).")
    overlap_threshold: float = Field(0.3, gt=0, description="Patch points this close overlap.")
    num_correspondences: int = Field(256, ge=3, description="s: correspondences for SVD.")
    loss_circle: float = Field(1.0, description="Weight of the overlap-aware circle loss.")
    loss_transform: float = Field(1.0, description="Weight of the transformation loss.")
    loss_chamfer: float = Field(1.0, description="Weight of the keypoint Chamfer loss.")
    transform_warmup_steps: int = Field(
        2000, ge=0, description="Steps before the transformation loss joins the total."
    )
    checkpoint_every: int = Field(100, ge=1, description="Steps between checkpoints.")
    val_every: int = Field(500, ge=1, description="Steps between validations.")
    keep_validated: bool = Field(
        True, description="Keep the weights of each validated step in <out>/validated/."
    )
    val_pairs: int = Field(100, ge=1, description="Validation pairs (drawn once with the seed).")
    device: str = Field("cpu", description="cpu or cuda.")
    threads: int | None = Field(None, description="torch CPU threads (default: all cores).")
