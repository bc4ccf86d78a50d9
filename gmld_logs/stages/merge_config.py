"""Configuration of ``gmld merge`` (``pipelines/merge.yaml``): one section per stage."""

from __future__ import annotations

from pathlib import Path
from typing import Literal

from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator

from gmld_logs.ingest.options import IngestOptions
from gmld_logs.stages.candidates import CandidatesConfig
from gmld_logs.stages.engine import EngineConfig
from gmld_logs.stages.optimize import OptimizeConfig
from gmld_logs.stages.session_consistency import SessionConsistencyConfig
from gmld_logs.stages.verify import VerifyConfig


class DescribeConfig(BaseModel):
    """Which descriptors the merge uses."""

    model_config = ConfigDict(extra="forbid")

    method: Literal["gmld", "fpfh"] = Field("gmld", description="Learned model or FPFH.")
    model: Path | None = Field(None, description="Weights file (default: the shipped weights).")
    device: str = Field("cpu", description="auto, cpu, cuda or cuda:N.")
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
        "torch's threads (1: the stage's own process with all of them). Each worker loads "
        "its own copy of the model before its first keyframe.",
    )
    crop_radius: float | Literal["training"] | None = Field(
        "training",
        description="Describe only the points within this distance of the sensor (m); "
        "training: the radius the weights were trained with (crop_radius in the weights' "
        "card; 40 m for the shipped ones); null: all points.",
    )

    yaw_average: int = Field(
        1,
        ge=1,
        le=36,
        description="Describe every keyframe at this many headings about its sensor and give "
        "each keypoint of the cloud as logged the mean of its descriptors over them (learned "
        "descriptors only; the stage then runs the model this many times a keyframe).",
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
    engine: EngineConfig = Field(default_factory=EngineConfig)
