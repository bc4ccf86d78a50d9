"""Options of ingest (pydantic, typos fail loudly)."""

from __future__ import annotations

from pathlib import Path
from typing import Literal

from pydantic import BaseModel, ConfigDict, Field, model_validator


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
    odometry: Literal["auto", "kiss-icp", "none"] = Field(
        "auto",
        description="Where poses come from: auto (the pose topic; LiDAR odometry with KISS-ICP "
        "when the log has no pose source: no pose topic and no tf moving the clouds' frame), "
        "kiss-icp (LiDAR odometry, pose topics ignored) or none (a pose topic is required).",
    )
    lidar_odometry_min_scans: int = Field(
        10, ge=2, description="LiDAR odometry: fewest usable scans; a shorter log is refused."
    )
    lidar_odometry_max_range: float = Field(
        100.0, gt=0, description="LiDAR odometry: points farther than this are left out (m)."
    )
    lidar_odometry_min_range: float = Field(
        0.0, ge=0, description="LiDAR odometry: points nearer than this are left out (m)."
    )
    lidar_odometry_voxel: float | None = Field(
        None,
        gt=0,
        description="LiDAR odometry: KISS-ICP's map voxel (m; null: max range / 100, "
        "KISS-ICP's rule); scans are registered at 1.5 voxels.",
    )
    lidar_odometry_min_points: int = Field(
        100,
        ge=1,
        description="LiDAR odometry: fewest points a scan keeps after KISS-ICP's voxel filter; "
        "a scan with fewer is refused.",
    )
    lidar_odometry_min_overlap: float = Field(
        0.5,
        ge=0,
        le=1,
        description="LiDAR odometry: least share of a registered scan's points within one "
        "voxel of the previous scan (its correspondences); a scan with less is refused.",
    )
    lidar_odometry_max_acceleration: float = Field(
        10.0,
        gt=0,
        description="LiDAR odometry: largest acceleration taken for real motion (m/s^2). A scan "
        "registered farther from where the velocity of the scan before puts it than this "
        "acceleration explains (plus lidar_odometry_jump_margin) is refused.",
    )
    lidar_odometry_jump_margin: float = Field(
        0.3, ge=0, description="LiDAR odometry: registration noise allowed on top of that (m)."
    )
    lidar_odometry_max_angular_acceleration: float = Field(
        200.0,
        gt=0,
        description="LiDAR odometry: the same for turning: largest angular acceleration taken "
        "for real motion (deg/s^2).",
    )
    lidar_odometry_jump_margin_deg: float = Field(
        2.0, ge=0, description="LiDAR odometry: registration noise allowed in turning (deg)."
    )
    lidar_odometry_sigma_translation: float = Field(
        0.05, gt=0, description="Sigma of a LiDAR-odometry edge (m), every edge."
    )
    lidar_odometry_sigma_rotation_deg: float = Field(
        0.5, gt=0, description="Sigma of a LiDAR-odometry edge (deg), every edge."
    )
    batch_keyframes: int = Field(
        1,
        gt=0,
        description="Keyframes per Parquet row group (1: later stages read keyframes at random).",
    )

    @model_validator(mode="after")
    def _odometry_without_pose_topic(self) -> IngestOptions:
        if self.odometry == "kiss-icp":
            for name in ("pose_topic", "pose_frame"):
                if getattr(self, name) is not None:
                    flag = "--" + name.replace("_", "-")
                    raise ValueError(
                        f"{flag} belongs to poses from a topic; --odometry kiss-icp ignores pose "
                        "topics (give one or the other)"
                    )
        return self

    @property
    def selects_keyframes(self) -> bool:
        """True when keyframes are selected from raw scans by motion."""
        return self.keyframe_distance is not None or self.keyframe_angle is not None
