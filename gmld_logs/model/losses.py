"""Training losses of GMLD (paper III-F and the supplementary): keypoint-patch overlap (the ground
truth of positives and negatives), the overlap-aware circle loss, the transformation loss through
the differentiable SVD, the Chamfer loss between keypoints and their weighted sum ``GmldLoss``.

``T_b_a`` maps points of cloud a into cloud b's frame (``T_target_source``). Tensors keep their
device and dtype; the patch overlap (no gradients) is computed with ``cKDTree`` on the CPU.
"""

from __future__ import annotations

import numpy as np
import torch
from numpy.typing import NDArray
from scipy.spatial import cKDTree
from torch import nn

from gmld_logs.model.interfaces import Descriptors
from gmld_logs.model.registration import register_from_descriptors

I64 = NDArray[np.int64]


def transform(T: torch.Tensor, points: torch.Tensor) -> torch.Tensor:
    """Apply a rigid transform to points.

    Shape:
        T: ``(..., 4, 4)``; points: ``(..., N, 3)``; returns ``(..., N, 3)``.
    """
    return points @ T[..., :3, :3].transpose(-1, -2) + T[..., None, :3, 3]


def _memberships(centers: NDArray[np.float64], tree: cKDTree, radius: float) -> tuple[I64, I64]:
    """``(center_index, point_index)`` of every point within ``radius`` of each center."""
    lists = tree.query_ball_point(centers, radius)
    counts = np.fromiter((len(x) for x in lists), dtype=np.int64, count=len(lists))
    rows = np.repeat(np.arange(len(lists), dtype=np.int64), counts)
    cols = np.fromiter((i for x in lists for i in x), dtype=np.int64, count=int(counts.sum()))
    return rows, cols


def _csr(rows: I64, cols: I64, n_rows: int) -> tuple[I64, I64]:
    """CSR ``(indptr, indices)`` of the pairs ``(rows, cols)`` grouped by row."""
    order = np.argsort(rows, kind="stable")
    indptr = np.zeros(n_rows + 1, dtype=np.int64)
    np.cumsum(np.bincount(rows, minlength=n_rows), out=indptr[1:])
    return indptr, cols[order]


def _expand(query_rows: I64, indptr: I64, indices: I64) -> tuple[I64, I64]:
    """For each query row, all its CSR entries: ``(position in query_rows, entry)``."""
    starts = indptr[query_rows]
    counts = indptr[query_rows + 1] - starts
    owner = np.repeat(np.arange(len(query_rows), dtype=np.int64), counts)
    offsets = np.arange(int(counts.sum()), dtype=np.int64) - np.repeat(
        np.cumsum(counts) - counts, counts
    )
    return owner, indices[np.repeat(starts, counts) + offsets]


def _np(x: torch.Tensor) -> NDArray[np.float64]:
    return np.asarray(x.detach().cpu().numpy(), dtype=np.float64).reshape(-1, 3)


@torch.no_grad()
def keypoint_patch_overlap(
    kp_a: torch.Tensor,
    dense_a: torch.Tensor,
    kp_b: torch.Tensor,
    dense_b: torch.Tensor,
    T_b_a: torch.Tensor,
    radius: float,
    overlap_threshold_m: float,
) -> torch.Tensor:
    """Overlap ratio of keypoint patches: share of patch-i points of a (moved by ``T_b_a``) with a
    point of patch j of b within ``overlap_threshold_m``.

    A patch is every dense point within ``radius`` of its keypoint. Only pairs whose keypoints are
    within ``2 * radius`` after the transform get a value; all others are 0. Empty patches give 0.

    Shape:
        kp_a: ``(Na, 3)``; dense_a: ``(Ma, 3)``; kp_b: ``(Nb, 3)``; dense_b: ``(Mb, 3)``;
        T_b_a: ``(4, 4)``; returns ``(Na, Nb)`` in ``kp_a``'s dtype and device.
    """
    if radius <= 0 or overlap_threshold_m <= 0:
        raise ValueError("radius and overlap_threshold_m must be > 0")
    na, nb = int(kp_a.shape[0]), int(kp_b.shape[0])
    out = np.zeros((na, nb), dtype=np.float64)
    T = T_b_a.detach().cpu().to(torch.float64)
    ka = _np(transform(T, kp_a.detach().cpu().to(torch.float64)))
    da = _np(transform(T, dense_a.detach().cpu().to(torch.float64)))
    kb, db = _np(kp_b), _np(dense_b)
    if na and nb and len(da) and len(db):
        tree_da, tree_db = cKDTree(da), cKDTree(db)
        patch_a, point_a = _memberships(ka, tree_da, radius)  # (i, p)
        patch_b, point_b = _memberships(kb, tree_db, radius)  # (j, q)
        size_a = np.bincount(patch_a, minlength=na)
        # dense pairs (p, q) closer than the threshold
        close = tree_da.sparse_distance_matrix(tree_db, overlap_threshold_m, output_type="ndarray")
        p, q = close["i"].astype(np.int64), close["j"].astype(np.int64)
        # (p, j): p has a point of patch j within the threshold (unique per pair)
        ptr_b, patches_of_q = _csr(point_b, patch_b, len(db))
        owner, j = _expand(q, ptr_b, patches_of_q)
        pj = np.unique(p[owner] * nb + j)
        p_u, j_u = pj // nb, pj % nb
        # (i, j): every patch i that holds p; counts are distinct p per (i, j)
        ptr_a, patches_of_p = _csr(point_a, patch_a, len(da))
        owner, i = _expand(p_u, ptr_a, patches_of_p)
        counts = np.bincount(i * nb + j_u[owner], minlength=na * nb).reshape(na, nb)
        with np.errstate(divide="ignore", invalid="ignore"):
            ratio = np.where(size_a[:, None] > 0, counts / np.maximum(size_a[:, None], 1), 0.0)
        near = cKDTree(ka).sparse_distance_matrix(cKDTree(kb), 2 * radius, output_type="ndarray")
        ii, jj = near["i"].astype(np.int64), near["j"].astype(np.int64)
        out[ii, jj] = ratio[ii, jj]
    return torch.as_tensor(out, dtype=kp_a.dtype, device=kp_a.device)


def descriptor_distances(desc_a: torch.Tensor, desc_b: torch.Tensor) -> torch.Tensor:
    """Euclidean distances with a gradient that stays finite at zero distance.

    Shape:
        desc_a: ``(Na, D)``; desc_b: ``(Nb, D)``; returns ``(Na, Nb)``.
    """
    sq = (
        desc_a.pow(2).sum(-1, keepdim=True)
        + desc_b.pow(2).sum(-1).unsqueeze(0)
        - 2.0 * desc_a @ desc_b.transpose(0, 1)
    )
    return sq.clamp_min(1e-12).sqrt()


def _circle_rows(
    dist: torch.Tensor,
    pos: torch.Tensor,
    neg: torch.Tensor,
    pos_scale: torch.Tensor,
    pos_margin: float,
    neg_margin: float,
    pos_optimal: float,
    neg_optimal: float,
    log_scale: float,
    detach_weights: bool,
) -> tuple[torch.Tensor, int]:
    """Mean over valid anchors (rows with a positive and a negative) and their number."""
    valid = pos.any(dim=1) & neg.any(dim=1)
    n = int(valid.sum())
    if n == 0:
        return dist.sum() * 0.0, 0
    d, pos, neg, pos_scale = dist[valid], pos[valid], neg[valid], pos_scale[valid]
    alpha_p = (d - pos_optimal).clamp_min(0.0) * pos_scale
    alpha_n = (neg_optimal - d).clamp_min(0.0)
    if detach_weights:
        alpha_p, alpha_n = alpha_p.detach(), alpha_n.detach()
    logit_p = (log_scale * alpha_p * (d - pos_margin)).masked_fill(~pos, float("-inf"))
    logit_n = (log_scale * alpha_n * (neg_margin - d)).masked_fill(~neg, float("-inf"))
    loss = torch.nn.functional.softplus(
        torch.logsumexp(logit_p, dim=1) + torch.logsumexp(logit_n, dim=1)
    )
    return loss.mean(), n


def overlap_aware_circle_loss(
    desc_a: torch.Tensor,
    desc_b: torch.Tensor,
    overlap: torch.Tensor,
    pos_threshold: float = 0.1,
    pos_margin: float = 0.1,
    neg_margin: float = 1.4,
    pos_optimal: float = 0.1,
    neg_optimal: float = 1.4,
    log_scale: float = 24.0,
    normalize: bool = False,
    detach_weights: bool = True,
) -> torch.Tensor:
    """The supplementary's overlap-aware circle loss, averaged over both directions.

    Per anchor i: ``log[1 + sum_p exp(g a_p (d_ip - m_p)) * sum_n exp(g a_n (m_n - d_in))]`` with
    ``a_p = max(0, d_ip - o_p) * sqrt(overlap_ip)`` and ``a_n = max(0, o_n - d_in)`` (circle-loss
    weights, detached by default), evaluated as ``softplus(logsumexp + logsumexp)``. Positives have
    ``overlap >= pos_threshold``, negatives ``overlap == 0``; anchors without both are skipped; no
    valid anchor gives 0. ``normalize`` divides by ``log_scale`` as GeoTransformer does. With all
    pairs past their optima the loss is its floor ``log(1 + n_pos * n_neg)`` with zero gradient.

    Shape:
        desc_a: ``(Na, D)``; desc_b: ``(Nb, D)``; overlap: ``(Na, Nb)``; returns ``()``.
    """
    if overlap.shape != (desc_a.shape[0], desc_b.shape[0]):
        raise ValueError(
            f"overlap must be ({desc_a.shape[0]}, {desc_b.shape[0]}), got {tuple(overlap.shape)}"
        )
    overlap = overlap.detach().to(desc_a.dtype)
    dist = descriptor_distances(desc_a, desc_b)
    pos = overlap >= pos_threshold
    neg = overlap <= 0.0
    scale = overlap.clamp_min(0.0).sqrt()
    args = (pos_margin, neg_margin, pos_optimal, neg_optimal, log_scale, detach_weights)
    loss_a, n_a = _circle_rows(dist, pos, neg, scale, *args)
    loss_b, n_b = _circle_rows(dist.t(), pos.t(), neg.t(), scale.t(), *args)
    terms = [loss for loss, n in ((loss_a, n_a), (loss_b, n_b)) if n > 0]
    loss = torch.stack(terms).mean() if terms else dist.sum() * 0.0
    return loss / log_scale if normalize else loss


def transformation_loss(
    T_pred: torch.Tensor, T_gt: torch.Tensor, points: torch.Tensor
) -> torch.Tensor:
    """``mean_i |(T_gt - T_pred) [p_i; 1]|^2`` (paper III-F).

    Shape:
        T_pred, T_gt: ``(..., 4, 4)``; points: ``(..., N, 3)``; returns ``(...)``.
    """
    diff = (T_gt - T_pred)[..., :3, :]
    residual = points @ diff[..., :3].transpose(-1, -2) + diff[..., None, :, 3]
    return residual.pow(2).sum(-1).mean(-1)


def _nearest_sq(x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
    """Squared distance of each row of ``x`` to its nearest row of ``y`` (exact differences)."""
    with torch.no_grad():
        nn_idx = torch.cdist(x, y).argmin(dim=1)
    return (x - y[nn_idx]).pow(2).sum(-1)


def chamfer_loss(kp_a: torch.Tensor, kp_b: torch.Tensor, T_b_a: torch.Tensor) -> torch.Tensor:
    """Symmetric Chamfer loss: half the mean squared nearest distance each way, after moving the
    keypoints of a into b's frame with the ground-truth ``T_b_a``.

    Shape:
        kp_a: ``(Na, 3)``; kp_b: ``(Nb, 3)``; T_b_a: ``(4, 4)``; returns ``()``.
    """
    if kp_a.shape[0] == 0 or kp_b.shape[0] == 0:
        raise ValueError("chamfer_loss needs at least one keypoint in each set")
    moved = transform(T_b_a.to(kp_a.dtype), kp_a)
    return 0.5 * _nearest_sq(moved, kp_b).mean() + 0.5 * _nearest_sq(kp_b, moved).mean()


class GmldLoss(nn.Module):
    """``beta_circle L_circle + beta_t L_t + beta_c L_c`` (all weights 1.0 in the paper).

    ``patch_radius`` and ``overlap_threshold_m`` define the keypoint-patch overlap (training
    passes ``TrainConfig.positive_radius``, 0.6 m, and 0.3 m, about the input voxel); ``s``
    correspondences feed the SVD.
    ``forward`` returns ``circle``, ``transformation``, ``chamfer``, ``total`` and detached
    diagnostics ``inter_scan_distance``, ``positives`` (positive keypoint pairs).
    """

    def __init__(
        self,
        circle_weight: float = 1.0,
        transformation_weight: float = 1.0,
        chamfer_weight: float = 1.0,
        patch_radius: float = 2.0,
        overlap_threshold_m: float = 0.3,
        s: int = 256,
        pos_threshold: float = 0.1,
        pos_margin: float = 0.1,
        neg_margin: float = 1.4,
        pos_optimal: float = 0.1,
        neg_optimal: float = 1.4,
        log_scale: float = 24.0,
        normalize_circle: bool = False,
        svd_temperature: float | None = None,
    ) -> None:
        super().__init__()
        self.circle_weight = circle_weight
        self.transformation_weight = transformation_weight
        self.chamfer_weight = chamfer_weight
        self.patch_radius = patch_radius
        self.overlap_threshold_m = overlap_threshold_m
        self.s = s
        self.pos_threshold = pos_threshold
        self.margins = (pos_margin, neg_margin)
        self.optima = (pos_optimal, neg_optimal)
        self.log_scale = log_scale
        self.normalize_circle = normalize_circle
        self.svd_temperature = svd_temperature

    def forward(
        self,
        out_a: Descriptors,
        out_b: Descriptors,
        T_b_a: torch.Tensor,
        points_a: torch.Tensor | None = None,
    ) -> dict[str, torch.Tensor]:
        """Loss terms for one pair; ``points_a`` (default: a's dense points) for ``L_t``.

        Shape:
            T_b_a: ``(4, 4)`` ground truth; points_a: ``(N, 3)``; every returned value ``()``.
        """
        T_gt = T_b_a.to(out_a.keypoints.dtype)
        overlap = keypoint_patch_overlap(
            out_a.keypoints,
            out_a.dense_points,
            out_b.keypoints,
            out_b.dense_points,
            T_gt,
            self.patch_radius,
            self.overlap_threshold_m,
        )
        circle = overlap_aware_circle_loss(
            out_a.descriptors,
            out_b.descriptors,
            overlap,
            pos_threshold=self.pos_threshold,
            pos_margin=self.margins[0],
            neg_margin=self.margins[1],
            pos_optimal=self.optima[0],
            neg_optimal=self.optima[1],
            log_scale=self.log_scale,
            normalize=self.normalize_circle,
        )
        T_pred, distance = register_from_descriptors(
            out_a.keypoints,
            out_a.descriptors,
            out_b.keypoints,
            out_b.descriptors,
            self.s,
            self.svd_temperature,
        )
        pts = out_a.dense_points if points_a is None else points_a
        trans = transformation_loss(T_pred, T_gt, pts.to(T_gt.dtype))
        chamfer = chamfer_loss(out_a.keypoints, out_b.keypoints, T_gt)
        total = (
            self.circle_weight * circle
            + self.transformation_weight * trans
            + self.chamfer_weight * chamfer
        )
        positives = (overlap >= self.pos_threshold).sum()
        return {
            "circle": circle,
            "transformation": trans,
            "chamfer": chamfer,
            "total": total,
            "inter_scan_distance": distance.detach(),
            "positives": positives.to(circle.dtype),
        }
