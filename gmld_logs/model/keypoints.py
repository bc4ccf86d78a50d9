"""Keypoint-aware downsampling (paper III-B): shift each sparse point to a learned convex
combination of its dense neighbours and fuse the sparse and dense features.

Shapes: Nd dense points (first decoder layer), Ns sparse points (last encoder stage), Cd / Cs their
feature channels, k neighbours per sparse point, C output channels.
"""

from __future__ import annotations

import itertools
from typing import Literal

import torch
from torch import nn
from torch.nn import functional

from gmld_logs.model.interfaces import BackboneOutput, Keypoints

__all__ = ["KeypointDownsampling", "knn"]


def knn(
    query: torch.Tensor,
    support: torch.Tensor,
    k: int,
    chunk: int = 512,
    backend: Literal["auto", "torch", "kdtree"] = "auto",
) -> tuple[torch.Tensor, torch.Tensor]:
    """The ``k`` nearest ``support`` points of every ``query`` point, nearest first (no gradients).

    ``backend="torch"``: brute force (``torch.cdist`` + ``topk``) over chunks of ``chunk`` query
    rows, so the distance block is at most ``chunk x S`` floats; any device. ``"kdtree"``: scipy's
    cKDTree (CPU; about 10x faster for 1500 x 30000 points on 2 cores). ``"auto"``: kdtree for CPU
    tensors, torch otherwise. Ties may be ordered differently by the two backends.

    Shape:
        query (Q, D), support (S, D) with S >= k -> distances (Q, k), indices (Q, k) int64.
    """
    if query.ndim != 2 or support.ndim != 2 or query.shape[1] != support.shape[1]:
        raise ValueError(
            f"knn expects (Q, D) and (S, D), got {tuple(query.shape)}, {tuple(support.shape)}"
        )
    if not 0 < k <= support.shape[0]:
        raise ValueError(f"k={k} must be in [1, {support.shape[0]}] (the support size)")
    if query.shape[0] == 0:
        empty = query.new_zeros((0, k))
        return empty, empty.long()
    if backend == "kdtree" or (backend == "auto" and query.device.type == "cpu"):
        from scipy.spatial import cKDTree

        tree = cKDTree(support.detach().double().numpy())
        d_np, i_np = tree.query(query.detach().double().numpy(), k=k, workers=-1)
        d_t = torch.from_numpy(d_np).reshape(-1, k).to(query.dtype)
        return d_t, torch.from_numpy(i_np).reshape(-1, k).long()
    dists, idx = [], []
    with torch.no_grad():
        for start in range(0, query.shape[0], chunk):
            block = torch.cdist(query[start : start + chunk], support)
            d, i = block.topk(k, dim=1, largest=False, sorted=True)
            dists.append(d)
            idx.append(i)
    return torch.cat(dists), torch.cat(idx)


def _mlp(sizes: list[int], last_act: bool) -> nn.Sequential:
    """Linear -> LayerNorm -> LeakyReLU blocks (the last block plain Linear unless ``last_act``)."""
    layers: list[nn.Module] = []
    for i, (a, b) in enumerate(itertools.pairwise(sizes)):
        layers.append(nn.Linear(a, b))
        if i < len(sizes) - 2 or last_act:
            # in place: LayerNorm's backward needs its input, not its output
            layers += [nn.LayerNorm(b), nn.LeakyReLU(0.1, inplace=True)]
    return nn.Sequential(*layers)


class KeypointDownsampling(nn.Module):
    """Learned keypoints: softmax-weighted sums of the k nearest dense points of each sparse point.

    Per sparse point p_i: its k nearest dense points (in training k drawn at random among the
    ``dilation * k`` nearest, "random dilation"); neighbour feature ``[f~_j, p~_j - p_i, |p~_j -
    p_i|]``; ``weight_mlp`` -> max-pool over the k neighbours concatenated back to each neighbour ->
    ``logit_mlp`` -> softmax over k = weights w; keypoint ``sum_j w_j p~_j`` (inside the convex hull
    of the neighbours); feature ``feat_mlp([f^_i, sum_j w_j f~_j])``.

    ``enabled=False`` is the paper's "without keypoint module" ablation: keypoints = sparse points,
    feature = ``feat_mlp(f^_i)``, weights an empty (Ns, 0) tensor.

    Shape:
        forward(BackboneOutput(dense_points (Nd, 3), dense_feats (Nd, Cd), sparse_points (Ns, 3),
        sparse_feats (Ns, Cs))) -> Keypoints(points (Ns, 3), feats (Ns, out_dim),
        weights (Ns, min(k, Nd))).
    """

    def __init__(
        self,
        dense_dim: int,
        sparse_dim: int,
        out_dim: int,
        k: int = 64,
        dilation: int = 2,
        hidden: int = 64,
        enabled: bool = True,
        chunk: int = 512,
    ) -> None:
        super().__init__()
        if k < 1 or dilation < 1:
            raise ValueError(f"k={k} and dilation={dilation} must be >= 1")
        self.dense_dim, self.sparse_dim, self.out_dim = dense_dim, sparse_dim, out_dim
        self.k, self.dilation, self.enabled, self.chunk = k, dilation, enabled, chunk
        if enabled:
            self.weight_mlp = _mlp([dense_dim + 4, hidden, hidden], last_act=True)
            self.logit_mlp = _mlp([2 * hidden, hidden, 1], last_act=False)
            self.feat_mlp = _mlp([sparse_dim + dense_dim, out_dim, out_dim], last_act=False)
        else:
            self.feat_mlp = _mlp([sparse_dim, out_dim, out_dim], last_act=False)

    def _check(self, out: BackboneOutput) -> None:
        dp, df, sp, sf = out.dense_points, out.dense_feats, out.sparse_points, out.sparse_feats
        if dp.ndim != 2 or dp.shape[1] != 3 or sp.ndim != 2 or sp.shape[1] != 3:
            raise ValueError(
                f"points must be (N, 3), got dense {tuple(dp.shape)}, sparse {tuple(sp.shape)}"
            )
        if df.shape != (dp.shape[0], self.dense_dim):
            raise ValueError(f"dense_feats {tuple(df.shape)} != ({dp.shape[0]}, {self.dense_dim})")
        if sf.shape != (sp.shape[0], self.sparse_dim):
            raise ValueError(
                f"sparse_feats {tuple(sf.shape)} != ({sp.shape[0]}, {self.sparse_dim})"
            )
        if self.enabled and dp.shape[0] == 0:
            raise ValueError("no dense points")

    def neighbours(
        self, sparse: torch.Tensor, dense: torch.Tensor, generator: torch.Generator | None = None
    ) -> torch.Tensor:
        """Indices of the dense neighbours of each sparse point (random dilation in training).

        Shape:
            sparse (Ns, 3), dense (Nd, 3) -> (Ns, min(k, Nd)) int64 into ``dense``.
        """
        k = min(self.k, dense.shape[0])
        if not self.training or self.dilation == 1:
            return knn(sparse, dense, k, self.chunk)[1]
        kd = min(self.dilation * self.k, dense.shape[0])
        _, idx = knn(sparse, dense, kd, self.chunk)
        noise = torch.rand(idx.shape, generator=generator, device=idx.device)
        pick = noise.topk(k, dim=1).indices
        return idx.gather(1, pick)

    def forward(self, out: BackboneOutput, generator: torch.Generator | None = None) -> Keypoints:
        """Keypoints, their features and the neighbour weights of one cloud (see class doc)."""
        self._check(out)
        sp, sf = out.sparse_points, out.sparse_feats
        if not self.enabled:
            return Keypoints(points=sp, feats=self.feat_mlp(sf), weights=sp.new_zeros((len(sp), 0)))
        dp, df = out.dense_points, out.dense_feats
        idx = self.neighbours(sp, dp, generator)  # (Ns, k)
        nb_pts = dp[idx]  # (Ns, k, 3)
        rel = nb_pts - sp[:, None, :]
        dist = rel.norm(dim=-1, keepdim=True)
        first = self.weight_mlp[0]
        assert isinstance(first, nn.Linear)
        w_f, w_g = first.weight[:, : self.dense_dim], first.weight[:, self.dense_dim :]
        if idx.numel() > dp.shape[0]:  # cheaper to project every dense point, then gather
            h0 = functional.linear(df, w_f)[idx]
        else:
            h0 = functional.linear(df[idx], w_f)
        h0 = h0 + functional.linear(torch.cat([rel, dist], dim=-1), w_g, first.bias)
        h = self.weight_mlp[1:](h0)  # (Ns, k, H): weight_mlp on [f~_j, rel, dist]
        # logit_mlp on [h_j, max_j h_j]: its first layer split, so the pooled half is projected
        # once per sparse point instead of concatenated to every neighbour
        lin = self.logit_mlp[0]
        assert isinstance(lin, nn.Linear)
        hid = h.shape[-1]
        pooled = functional.linear(h.max(dim=1, keepdim=True).values, lin.weight[:, hid:], lin.bias)
        logits = self.logit_mlp[1:](functional.linear(h, lin.weight[:, :hid]).add_(pooled))
        weights = torch.softmax(logits.squeeze(-1), dim=1)  # (Ns, k)
        points = (weights[..., None] * nb_pts).sum(dim=1)
        # sum_j w_j f~_j without gathering the (Ns, k, Cd) neighbour features
        agg = functional.embedding_bag(idx, df, per_sample_weights=weights, mode="sum")
        feats = self.feat_mlp(torch.cat([sf, agg], dim=-1))
        return Keypoints(points=points, feats=feats, weights=weights)
