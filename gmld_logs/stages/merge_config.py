"""Configuration of ``gmld merge`` (``pipelines/merge.yaml``): one section per stage."""

from __future__ import annotations

from pathlib import Path
from typing import Literal

from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator

from gmld_logs.ingest.options import IngestOptions
from gmld_logs.stages.candidates import CandidatesConfig
from gmld_logs.stages.optimize import OptimizeConfig
from gmld_logs.stages.session_consistency import SessionConsistencyConfig
from gmld_logs.stages.verify import VerifyConfig


class DescribeConfig(BaseModel):
    """Which descriptors the merge uses."""

    model_config = ConfigDict(extra="forbid")

    method: Literal["gmld", "fpfh"] = Field("gmld", description="Learned model or FPFH.")
    model: Path | None = Field(None, description="Weights file (default: the shipped weights).")
    device: str = Field("cpu", description="cpu or cuda.")
    batch: int = Field(
        1,
        ge=1,
        description="Keyframes prepared (voxelised, neighbour pyramid built) ahead of the model "
        "by as many threads; 1: one at a time.",
    )
    workers: int = Field(
        1,
        ge=1,
        description="Processes describing keyframes at once on the CPU, each with its share of "
        "torch's threads (1: the stage's own process with all of them). On 2 cores, 2 workers "
        "of one thread described kitti00-all keyframes 13-15 % faster (0.31-0.34 s against "
        "0.37-0.39 s a keyframe) after a start of about 4 s.",
    )
    crop_radius: float | Literal["training"] | None = Field(
        "training",
        description="Describe only the points within this distance of the sensor (m); "
        "training: the radius the weights were trained with (40 m for the shipped ones); null: "
        "all points. tools/eval_registration.py, 30 pairs per set: SVD recall 63/83/3 % "
        "uncropped, 93/90/13 % at 40 m (suburban-102, urban-101, BALM), and 0.33 s a HDL-64E "
        "keyframe instead of 0.80 s.",
    )

    yaw_average: int = Field(
        1,
        ge=1,
        le=36,
        description="Describe every keyframe at this many headings about its sensor and give "
        "each keypoint of the cloud as logged the mean of its descriptors over them (learned "
        "descriptors only; the stage then runs the model this many times a keyframe). BALM, "
        "all 677 pairs (tools/eval_registration.py --yaw-average 8): SVD recall 56.3 % against "
        "38.4 % with 1, clique-SVD 82.3 % against 75.5 %.",
    )

    @field_validator("crop_radius")
    @classmethod
    def _positive_radius(cls, value: float | str | None) -> float | str | None:
        if isinstance(value, float | int) and value <= 0:
            raise ValueError("must be positive (metres), 'training' or null")
        return value

    @model_validator(mode="after")
    def _average_learned_only(self) -> DescribeConfig:
        if self.method == "fpfh" and self.yaw_average > 1:
            raise ValueError(
                "yaw_average applies to the learned descriptors (method gmld); FPFH's do not "
                "depend on the cloud's heading: set yaw_average to 1"
            )
        return self


class OutputConfig(BaseModel):
    """What goes into OUT besides the tables."""

    model_config = ConfigDict(extra="forbid")

    map_voxel: float = Field(0.5, gt=0, description="Voxel of the merged map cloud (m).")
    with_inputs: bool = Field(False, description="Copy the input channels into merged.mcap.")


class MergeConfig(BaseModel):
    """Every stage's options; each section may be left out for its defaults."""

    model_config = ConfigDict(extra="forbid")

    ingest: IngestOptions = Field(default_factory=IngestOptions)
    describe: DescribeConfig = Field(default_factory=DescribeConfig)
    candidates: CandidatesConfig = Field(default_factory=CandidatesConfig)
    verify: VerifyConfig = Field(default_factory=VerifyConfig)
    consistency: SessionConsistencyConfig = Field(default_factory=SessionConsistencyConfig)
    optimize: OptimizeConfig = Field(default_factory=OptimizeConfig)
    output: OutputConfig = Field(default_factory=OutputConfig)
