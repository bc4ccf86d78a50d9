"""Options of ingest (pydantic, typos fail loudly)."""

from __future__ import annotations

from pathlib import Path

from pydantic import BaseModel, ConfigDict, Field


class IngestOptions(BaseModel):
    """How logs become keyframes; every field has a command-line flag of the same name."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    points_topic: str | None = Field(None, description="PointCloud2 topic (default: auto).")
    pose_topic: str | None = Field(None, description="Pose topic (default: auto).")
    pose_frame: str | None = Field(
        None,
        description="Frame whose pose the pose topic gives (default: Odometry's "
        "child_frame_id; for PoseStamped/Path the sensor's).",
    )
    sensor_frame: str | None = Field(
        None,
        description="Sensor frame name for clouds published in the odometry frame "
        "(default: the pose frame, else 'sensor').",
    )
    pose_tolerance_s: float = Field(
        0.1,
        gt=0,
        description="A cloud without an exactly stamped pose is interpolated between "
        "the bracketing poses when both lie within this many seconds of its stamp.",
    )
    keyframe_distance: float | None = Field(
        None,
        gt=0,
        description="Select keyframes from raw scans: a new one after moving this far (m).",
    )
    keyframe_angle: float | None = Field(
        None, gt=0, description="... or after turning this much (deg)."
    )
    pose_graph: Path | None = Field(None, description="g2o file with the session's pose graph.")
    sigma_translation: float = Field(
        0.05, gt=0, description="Default odometry edge sigma (m) when poses carry no covariance."
    )
    sigma_rotation_deg: float = Field(
        0.5, gt=0, description="Default odometry edge sigma (deg) when poses carry no covariance."
    )
    batch_keyframes: int = Field(
        1,
        gt=0,
        description="Keyframes per Parquet row group (1: later stages read keyframes at random).",
    )

    @property
    def selects_keyframes(self) -> bool:
        """True when keyframes are selected from raw scans by motion."""
        return self.keyframe_distance is not None or self.keyframe_angle is not None
