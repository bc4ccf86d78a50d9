"""FPFH descriptors (open3d) as a describer: the classical baseline beside the learned model.

FPFH is computed on the 0.3 m-voxelised cloud and read off at the keypoints, which come from
another describer (the learned model's keypoints, so both are compared on the same points) or,
without one, from a 2.4 m grid subsampling.
"""

from __future__ import annotations

import hashlib

import numpy as np
import open3d as o3d
from numpy.typing import NDArray

from gmld_logs.geometry.voxel import voxel_downsample
from gmld_logs.stages.describe import Describer, KeyframeDescription

FPFH_DIM = 33


def _covariances(
    points: NDArray[np.float64], centres: NDArray[np.float64], k: int = 20
) -> tuple[NDArray[np.float32], NDArray[np.float32]]:
    from scipy.spatial import cKDTree

    _, idx = cKDTree(points).query(centres, k=min(k, len(points)))
    nb = points[idx.reshape(len(centres), -1)]
    centred = nb - nb.mean(axis=1, keepdims=True)
    cov = np.einsum("nki,nkj->nij", centred, centred) / max(nb.shape[1] - 1, 1)
    _, vecs = np.linalg.eigh(cov)
    normals = vecs[:, :, 0]
    flip = np.einsum("ni,ni->n", normals, -centres) < 0  # toward the sensor at the origin
    normals[flip] *= -1
    return cov.astype(np.float32), normals.astype(np.float32)


class FpfhDescriber:
    """FPFH (33-d) at the keypoints of ``keypoints_from`` (or of a coarse grid)."""

    method = "fpfh"

    def __init__(
        self,
        keypoints_from: Describer | None = None,
        *,
        voxel: float = 0.3,
        normal_radius: float = 1.0,
        feature_radius: float = 2.5,
        grid: float = 2.4,
    ) -> None:
        self.keypoints_from = keypoints_from
        self.voxel, self.grid = voxel, grid
        self.normal_radius, self.feature_radius = normal_radius, feature_radius
        source = keypoints_from.model_id if keypoints_from is not None else f"grid{grid}"
        text = f"fpfh:{voxel}:{normal_radius}:{feature_radius}:{source}"
        self.model_id = hashlib.sha256(text.encode()).hexdigest()[:16]

    def describe(self, points: NDArray[np.float32]) -> KeyframeDescription:
        """FPFH at the keypoints; covariances and normals from the 20 nearest points."""
        dense = voxel_downsample(points, self.voxel)[0].astype(np.float64)
        if self.keypoints_from is not None:
            keypoints = self.keypoints_from.describe(points).keypoints.astype(np.float64)
        else:
            keypoints = voxel_downsample(dense, self.grid)[0].astype(np.float64)
        cloud = o3d.geometry.PointCloud(
            o3d.utility.Vector3dVector(np.concatenate([keypoints, dense]))
        )
        cloud.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(self.normal_radius, 30))
        cloud.orient_normals_towards_camera_location(np.zeros(3))
        fpfh = o3d.pipelines.registration.compute_fpfh_feature(
            cloud,
            o3d.geometry.KDTreeSearchParamHybrid(self.feature_radius, 100),
            list(range(len(keypoints))),
        )  # the keypoints only
        feats = np.asarray(fpfh.data).T.astype(np.float32)
        cov, normals = _covariances(dense, keypoints)
        return KeyframeDescription(keypoints.astype(np.float32), feats, cov, normals)
