"""Registration from descriptors (paper III-D, III-F): top-s correspondences, the inter-scan
distance and a differentiable weighted SVD (Kabsch/Umeyama without scale).

Transforms are named ``T_target_source``: ``register_from_descriptors`` returns ``T_b_a``, which
maps points of cloud a into cloud b's frame. Everything runs on the inputs' device and dtype.
"""

from __future__ import annotations

import torch


def weighted_kabsch(
    src: torch.Tensor, dst: torch.Tensor, weights: torch.Tensor | None = None, eps: float = 1e-9
) -> torch.Tensor:
    """Rigid transform minimising ``sum_i w_i |R src_i + t - dst_i|^2`` (differentiable SVD).

    The reflection case is fixed by flipping the last singular vector (``det(R) = +1``). Weights
    are normalised to sum to one; ``None`` means uniform.

    Shape:
        src, dst: ``(..., N, 3)``; weights: ``(..., N)`` or None; returns ``(..., 4, 4)``
        (``T_dst_src``), with the same dtype and device as ``src``.
    """
    if src.shape != dst.shape or src.shape[-1] != 3:
        raise ValueError(f"src and dst must both be (..., N, 3), got {src.shape} and {dst.shape}")
    if weights is None:
        weights = torch.ones(src.shape[:-1], dtype=src.dtype, device=src.device)
    if weights.shape != src.shape[:-1]:
        raise ValueError(f"weights must be {tuple(src.shape[:-1])}, got {tuple(weights.shape)}")
    w = weights / (weights.sum(dim=-1, keepdim=True) + eps)
    w3 = w.unsqueeze(-1)
    src_c = (w3 * src).sum(dim=-2, keepdim=True)
    dst_c = (w3 * dst).sum(dim=-2, keepdim=True)
    cov = (src - src_c).transpose(-1, -2) @ (w3 * (dst - dst_c))  # (..., 3, 3)
    U, _, Vh = torch.linalg.svd(cov)
    V = Vh.transpose(-1, -2)
    sign = torch.sign(torch.linalg.det(V @ U.transpose(-1, -2)))
    sign = torch.where(sign == 0, torch.ones_like(sign), sign)
    diag = torch.ones((*sign.shape, 3), dtype=src.dtype, device=src.device)
    diag = torch.cat([diag[..., :2], sign.unsqueeze(-1)], dim=-1)
    R = (V * diag.unsqueeze(-2)) @ U.transpose(-1, -2)
    t = dst_c.squeeze(-2) - (R @ src_c.transpose(-1, -2)).squeeze(-1)
    bottom = torch.zeros((*R.shape[:-2], 1, 4), dtype=src.dtype, device=src.device)
    bottom[..., 0, 3] = 1.0
    return torch.cat([torch.cat([R, t.unsqueeze(-1)], dim=-1), bottom], dim=-2)


def top_correspondences(
    desc_a: torch.Tensor, desc_b: torch.Tensor, s: int = 256
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """The ``s`` smallest entries of the descriptor distance matrix ``D_ij = |a_i - b_j|``.

    Shape:
        desc_a: ``(Na, D)``; desc_b: ``(Nb, D)``; returns ``idx_a (k,)``, ``idx_b (k,)`` (int64)
        and ``distances (k,)`` sorted ascending, ``k = min(s, Na * Nb)``.
    """
    if desc_a.ndim != 2 or desc_b.ndim != 2 or desc_a.shape[1] != desc_b.shape[1]:
        raise ValueError(
            f"descriptors must be (Na, D) and (Nb, D), got {desc_a.shape}, {desc_b.shape}"
        )
    if s < 1:
        raise ValueError(f"s must be >= 1, got {s}")
    nb = desc_b.shape[0]
    dist = torch.cdist(desc_a, desc_b)
    k = min(s, dist.numel())
    values, flat = torch.topk(dist.reshape(-1), k, largest=False, sorted=True)
    return flat // nb, flat % nb, values


def inter_scan_distance(desc_a: torch.Tensor, desc_b: torch.Tensor, s: int = 256) -> torch.Tensor:
    """Mean of the ``s`` smallest descriptor distances between two scans (scalar tensor).

    Shape:
        desc_a: ``(Na, D)``; desc_b: ``(Nb, D)``; returns ``()``.
    """
    return top_correspondences(desc_a, desc_b, s)[2].mean()


def register_from_descriptors(
    kp_a: torch.Tensor,
    desc_a: torch.Tensor,
    kp_b: torch.Tensor,
    desc_b: torch.Tensor,
    s: int = 256,
    temperature: float | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """``(T_b_a, inter_scan_distance)`` from SVD over the ``s`` best descriptor correspondences.

    Uniform weights by default (gradients then reach the keypoints only); with ``temperature`` the
    weights are ``softmax(-distance / temperature)`` so that gradients also reach the descriptors.

    Shape:
        kp_a: ``(Na, 3)``; desc_a: ``(Na, D)``; kp_b: ``(Nb, 3)``; desc_b: ``(Nb, D)``;
        returns ``(4, 4)`` and ``()``.
    """
    if kp_a.shape[0] != desc_a.shape[0] or kp_b.shape[0] != desc_b.shape[0]:
        raise ValueError("keypoints and descriptors must have the same number of rows")
    idx_a, idx_b, dist = top_correspondences(desc_a, desc_b, s)
    weights = None if temperature is None else torch.softmax(-dist / temperature, dim=0)
    T_b_a = weighted_kabsch(kp_a[idx_a], kp_b[idx_b], weights)
    return T_b_a, dist.mean()


def correspondence_inlier_ratio(
    src: torch.Tensor, dst: torch.Tensor, T_dst_src: torch.Tensor, radius: float = 0.6
) -> float:
    """Share of correspondences ``src_i -> dst_i`` that the true ``T_dst_src`` maps within
    ``radius`` of each other (GeoTransformer's inlier ratio; 0.6 m, its KITTI radius).

    Shape:
        src, dst: ``(N, 3)``; T_dst_src: ``(4, 4)``; NaN when N is 0.
    """
    if src.shape != dst.shape or src.ndim != 2 or src.shape[1] != 3:
        raise ValueError(f"src and dst must both be (N, 3), got {src.shape} and {dst.shape}")
    if len(src) == 0:
        return float("nan")
    T = T_dst_src.to(src.dtype)
    moved = src @ T[:3, :3].T + T[:3, 3]
    return float(((moved - dst).norm(dim=1) < radius).to(torch.float64).mean())
