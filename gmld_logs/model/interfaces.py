"""Tensors passed between the parts of the model (one point cloud per forward pass).

Shapes: N0 input points (voxelised at ``voxel``), N_l points of stage l (grid subsampling with
voxel ``voxel * 2**l``), C channels. Neighbour index tensors are padded with the index N (one past
the last point); the consumer appends a "shadow" zero row before gathering.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch


@dataclass
class Pyramid:
    """Multi-stage grid subsampling of one cloud, built once per cloud (no gradients).

    ``points[l]`` (N_l, 3) float32; ``neighbors[l]`` (N_l, K_l) int64 indices into ``points[l]``
    (radius search, padded with N_l); ``subsampling[l]`` (N_{l+1}, K_l) indices into ``points[l]``
    for pooling/strided convolution from stage l to l+1 (padded with N_l); ``upsampling[l]``
    (N_l, K'_l) indices into ``points[l+1]`` (nearest neighbours for the decoder, padded with
    N_{l+1}).
    """

    points: list[torch.Tensor]
    neighbors: list[torch.Tensor]
    subsampling: list[torch.Tensor]
    upsampling: list[torch.Tensor]

    def to(self, device: torch.device | str) -> Pyramid:
        """The same pyramid on ``device``."""
        return Pyramid(
            *[
                [t.to(device) for t in group]
                for group in (self.points, self.neighbors, self.subsampling, self.upsampling)
            ]
        )


@dataclass
class BackboneOutput:
    """KPConv-FPN output: decoder features at the first downsampled layer (the paper's dense
    points P~ with F~) and encoder features at the last stage (sparse points P^ with F^)."""

    dense_points: torch.Tensor  # (Nd, 3)
    dense_feats: torch.Tensor  # (Nd, Cd)
    sparse_points: torch.Tensor  # (Ns, 3)
    sparse_feats: torch.Tensor  # (Ns, Cs)


@dataclass
class Keypoints:
    """Keypoint-aware downsampling output (before the transformer)."""

    points: torch.Tensor  # (Ns, 3) weighted sums of dense neighbours
    feats: torch.Tensor  # (Ns, C)
    weights: torch.Tensor  # (Ns, k) softmax weights over the k dense neighbours


@dataclass
class Descriptors:
    """The model's output for one cloud: keypoints, 256-d descriptors and keypoint geometry."""

    keypoints: torch.Tensor  # (Ns, 3)
    descriptors: torch.Tensor  # (Ns, D), L2-normalised
    covariances: torch.Tensor  # (Ns, 3, 3) of the 20 nearest dense points
    normals: torch.Tensor  # (Ns, 3) smallest-eigenvalue eigenvector, oriented toward the sensor
    dense_points: torch.Tensor  # (Nd, 3)
