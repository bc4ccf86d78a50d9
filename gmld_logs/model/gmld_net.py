"""The GMLD descriptor network: KPConv-FPN -> keypoint-aware downsampling -> plane transformer.

Shape:
    prepare(points (N, 3) numpy, sensor frame) -> Pyramid (voxelised at ``cfg.voxel``)
    forward(pyramid) -> Descriptors: keypoints (Ns, 3), descriptors (Ns, 256) L2-normalised,
    covariances (Ns, 3, 3), normals (Ns, 3), dense_points (Nd, 3)
"""

from __future__ import annotations

import numpy as np
import torch
from numpy.typing import NDArray
from torch import nn
from torch.nn import functional

from gmld_logs.geometry.voxel import voxel_downsample
from gmld_logs.model.config import ModelConfig
from gmld_logs.model.interfaces import Descriptors, Pyramid
from gmld_logs.model.keypoints import KeypointDownsampling
from gmld_logs.model.kpconv import KPConvFPN
from gmld_logs.model.pyramid import build_pyramid
from gmld_logs.model.transformer import PlaneTransformer, keypoint_geometry


class GmldNet(nn.Module):
    """Keypoints and local descriptors of one point cloud (see the module docstring)."""

    def __init__(self, cfg: ModelConfig) -> None:
        super().__init__()
        self.cfg = cfg
        self.backbone = KPConvFPN(
            input_dim=1,
            init_dim=cfg.init_dim,
            output_dim=cfg.dense_dim,
            kernel_size=cfg.kernel_size,
            init_radius=cfg.radius_factor * cfg.voxel,
            init_sigma=cfg.sigma_factor * cfg.voxel,
            num_stages=cfg.num_stages,
        )
        sparse_dim = cfg.init_dim * 2**cfg.num_stages
        self.keypoints = KeypointDownsampling(
            dense_dim=cfg.dense_dim,
            sparse_dim=sparse_dim,
            out_dim=cfg.descriptor_dim,
            k=cfg.keypoint_k,
            dilation=cfg.keypoint_dilation,
            enabled=cfg.use_keypoints,
        )
        self.transformer = PlaneTransformer(
            dim=cfg.descriptor_dim, heads=cfg.heads, layers=cfg.layers, use_plane=cfg.use_plane
        )

    def prepare(self, points: NDArray[np.floating]) -> Pyramid:
        """Voxelise and build the neighbourhood pyramid (numpy, no gradients)."""
        voxelised = voxel_downsample(np.asarray(points, np.float32), self.cfg.voxel)[0]
        return build_pyramid(
            voxelised,
            voxel=self.cfg.voxel,
            num_stages=self.cfg.num_stages,
            neighbor_limits=list(self.cfg.neighbor_limits),
            radius_factor=self.cfg.radius_factor,
        )

    def forward(self, pyramid: Pyramid, generator: torch.Generator | None = None) -> Descriptors:
        """Descriptors of the cloud the pyramid was built from."""
        points0 = pyramid.points[0]
        feats = torch.ones((points0.shape[0], 1), dtype=points0.dtype, device=points0.device)
        out = self.backbone(feats, pyramid)
        kp = self.keypoints(out, generator=generator)
        cov, normals = keypoint_geometry(kp.points, out.dense_points, k=self.cfg.covariance_k)
        desc = self.transformer(kp.points, kp.feats, cov, normals)
        desc = functional.normalize(desc, dim=1)
        return Descriptors(kp.points, desc, cov, normals, out.dense_points)


def model_id(model: GmldNet) -> str:
    """A short hash of the weights and the configuration."""
    import hashlib

    h = hashlib.sha256(model.cfg.model_dump_json().encode())
    for name, tensor in sorted(model.state_dict().items()):
        h.update(name.encode())
        h.update(tensor.detach().cpu().numpy().tobytes())
    return h.hexdigest()[:16]
