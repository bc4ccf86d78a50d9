"""Plane-based geometric transformer (paper III-C): self-attention over the keypoints of one cloud
with a pairwise geometric embedding (Mahalanobis distance, normal angle, Euclidean distance,
triplet angle).

Shapes: Ns keypoints, Nd dense points, C feature channels, E geometric-embedding channels,
H heads.

Choices the paper leaves open (see docs/method-notes.md):

* Normals are oriented toward the sensor origin (consistent orientation), **and** the normal angle
  of a pair is ``arccos(|n_i . n_j|)`` in degrees (0..90), so the embedding does not depend on the
  sign of either normal.
* The geometric scalars (distances, angles) carry no gradient (as in GeoTransformer); only the
  projections of their sinusoidal embeddings are learned.
* Memory: the (Ns, Ns, E) embedding is computed once per cloud and shared by all layers, with a
  small E (default 32, from a 16-channel sinusoid) that each layer projects per head; the
  attention uses ``q_i . (W_E e_ij) = (W_E^T q_i) . e_ij`` so the (Ns, Ns, C) tensor is never
  built. Rows are computed in chunks (with activation checkpointing when gradients are on).
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch
from torch import nn
from torch.nn import functional
from torch.utils.checkpoint import checkpoint

from gmld_logs.model.keypoints import knn

__all__ = [
    "GeometricEmbedding",
    "GeometricSelfAttention",
    "PlaneTransformer",
    "keypoint_geometry",
    "mahalanobis_sq",
    "sinusoidal_embedding",
]


def keypoint_geometry(
    keypoints: torch.Tensor,
    dense_points: torch.Tensor,
    k: int = 20,
    sensor_origin: Sequence[float] = (0.0, 0.0, 0.0),
) -> tuple[torch.Tensor, torch.Tensor]:
    """Covariance and normal of the ``k`` nearest dense points of each keypoint (no gradients).

    The covariance is the population covariance (divided by k) of the neighbours about their mean;
    the normal is the eigenvector of its smallest eigenvalue (``torch.linalg.eigh``, in float64),
    flipped so that ``n . (sensor_origin - keypoint) >= 0`` (it faces the sensor).

    Shape:
        keypoints (Ns, 3), dense_points (Nd, 3) -> covariances (Ns, 3, 3), normals (Ns, 3).
    """
    if keypoints.ndim != 2 or keypoints.shape[1] != 3:
        raise ValueError(f"keypoints must be (Ns, 3), got {tuple(keypoints.shape)}")
    if dense_points.ndim != 2 or dense_points.shape[1] != 3 or dense_points.shape[0] < 3:
        raise ValueError(f"dense_points must be (Nd >= 3, 3), got {tuple(dense_points.shape)}")
    with torch.no_grad():
        kp = keypoints.detach()
        _, idx = knn(kp, dense_points, min(k, dense_points.shape[0]))
        nb = dense_points[idx].double()  # (Ns, k, 3)
        centred = nb - nb.mean(dim=1, keepdim=True)
        cov = centred.transpose(1, 2) @ centred / nb.shape[1]
        _, vecs = torch.linalg.eigh(cov)
        normals = vecs[..., 0]
        origin = torch.as_tensor(sensor_origin, dtype=normals.dtype, device=normals.device)
        facing = ((origin - kp.double()) * normals).sum(dim=-1, keepdim=True)
        normals = torch.where(facing < 0, -normals, normals)
    return cov.to(keypoints.dtype), normals.to(keypoints.dtype)


def sinusoidal_embedding(x: torch.Tensor, dim: int, beta: float) -> torch.Tensor:
    """``out[..., 2k] = sin(beta x / 10000^(2k/dim))``, ``out[..., 2k+1] = cos(...)``.

    Shape:
        x (...) -> (..., dim); ``dim`` even.
    """
    if dim <= 0 or dim % 2:
        raise ValueError(f"dim={dim} must be positive and even")
    two_k = torch.arange(0, dim, 2, dtype=x.dtype, device=x.device)
    freq = torch.exp(two_k * (-math.log(10000.0) / dim))
    ang = (beta * x)[..., None] * freq
    return torch.stack([ang.sin(), ang.cos()], dim=-1).flatten(-2)


def _sinusoid_into(out: torch.Tensor, x: torch.Tensor, beta: float) -> None:
    """:func:`sinusoidal_embedding` written into ``out`` (..., dim) in two passes
    (``cos(a) = sin(a + pi/2)``); equal to it up to float rounding of the phase shift."""
    dim = out.shape[-1]
    two_k = torch.arange(0, dim, 2, dtype=x.dtype, device=x.device)
    freq = (beta * torch.exp(two_k * (-math.log(10000.0) / dim))).repeat_interleave(2)
    phase = torch.zeros(dim, dtype=x.dtype, device=x.device)
    phase[1::2] = math.pi / 2
    torch.addcmul(phase, x[..., None], freq, out=out)
    out.sin_()


def mahalanobis_sq(
    p_i: torch.Tensor,
    p_j: torch.Tensor,
    cov_i: torch.Tensor,
    cov_j: torch.Tensor,
    reg: float = 1e-3,
) -> torch.Tensor:
    """All-pairs ``(p_i - p_j)^T (S_i + S_j + reg I)^-1 (p_i - p_j)`` (closed-form 3x3 inverse).

    Shape:
        p_i (A, 3), p_j (B, 3), cov_i (A, 3, 3), cov_j (B, 3, 3) -> (A, B).
    """

    def entry(r: int, c: int) -> torch.Tensor:
        return cov_i[:, r, c, None] + cov_j[None, :, r, c] + (reg if r == c else 0.0)

    a, b, c, d, e, f = entry(0, 0), entry(0, 1), entry(0, 2), entry(1, 1), entry(1, 2), entry(2, 2)
    # adjugate of the symmetric matrix [[a, b, c], [b, d, e], [c, e, f]]
    a00, a01, a02 = d * f - e * e, c * e - b * f, b * e - c * d
    a11, a12, a22 = a * f - c * c, b * c - a * e, a * d - b * b
    det = a * a00 + b * a01 + c * a02
    v = p_i[:, None, :] - p_j[None, :, :]
    x, y, z = v[..., 0], v[..., 1], v[..., 2]
    quad = a00 * x * x + a11 * y * y + a22 * z * z + 2 * (a01 * x * y + a02 * x * z + a12 * y * z)
    return quad / det


class GeometricEmbedding(nn.Module):
    """Pairwise geometric embedding ``eps_M W_M + eps_E W_E + eps_N W_N + eps_A W_A``.

    Scalars, each embedded with :func:`sinusoidal_embedding` of ``sin_dim`` channels and projected
    to ``dim``: Mahalanobis distance (``beta_m``), normal angle in degrees ``arccos(|n_i . n_j|)``
    (``beta_n``), Euclidean distance (beta ``1 / sigma_d``) and GeoTransformer's triplet angles in
    degrees between ``p_j - p_i`` and ``p_x - p_i`` for the ``angle_k`` nearest keypoints x of
    p_i (beta ``1 / sigma_a``; projected, then max over x). ``use_plane=False`` drops the
    Mahalanobis and normal terms (the paper's "without plane embedding" ablation).

    Shape:
        forward(points (Ns, 3), covariances (Ns, 3, 3), normals (Ns, 3)) -> (Ns, Ns, dim);
        row i holds the embeddings e_ij of keypoint i.
    """

    def __init__(
        self,
        dim: int,
        sigma_d: float = 4.8,
        sigma_a: float = 15.0,
        angle_k: int = 3,
        beta_m: float = 1.0 / 4.8,
        beta_n: float = 1.0 / 15.0,
        use_plane: bool = True,
        sin_dim: int | None = None,
        reg: float = 1e-3,
        chunk_pairs: int = 1 << 16,
        use_checkpoint: bool = True,
    ) -> None:
        super().__init__()
        self.dim, self.sin_dim = dim, sin_dim or dim
        if self.sin_dim % 2:
            raise ValueError(f"sin_dim={self.sin_dim} must be even")
        self.sigma_d, self.sigma_a, self.angle_k = sigma_d, sigma_a, angle_k
        self.beta_m, self.beta_n, self.use_plane, self.reg = beta_m, beta_n, use_plane, reg
        self.chunk_pairs, self.use_checkpoint = chunk_pairs, use_checkpoint
        self.proj_e = nn.Linear(self.sin_dim, dim)
        self.proj_a = nn.Linear(self.sin_dim, dim)
        self.proj_m = nn.Linear(self.sin_dim, dim) if use_plane else None
        self.proj_n = nn.Linear(self.sin_dim, dim) if use_plane else None

    def _rows(
        self,
        start: int,
        end: int,
        points: torch.Tensor,
        covariances: torch.Tensor,
        normals: torch.Tensor,
        nb_idx: torch.Tensor,
    ) -> torch.Tensor:
        """Rows ``start:end`` of the embedding: (end - start, Ns, dim)."""
        s = self.sin_dim
        with torch.no_grad():
            p_i = points[start:end]
            c, n = p_i.shape[0], points.shape[0]
            diff = points[None, :, :] - p_i[:, None, :]  # (c, Ns, 3): p_j - p_i
            sins = points.new_empty((c, n, (3 if self.use_plane else 1) * s))
            _sinusoid_into(sins[..., :s], diff.norm(dim=-1), 1.0 / self.sigma_d)
            if self.use_plane:
                d_m = mahalanobis_sq(p_i, points, covariances[start:end], covariances, self.reg)
                _sinusoid_into(sins[..., s : 2 * s], d_m, self.beta_m)
                cos_n = (normals[start:end] @ normals.T).abs().clamp(max=1.0)
                _sinusoid_into(sins[..., 2 * s :], torch.rad2deg(torch.arccos(cos_n)), self.beta_n)
            ref = (points[nb_idx[start:end]] - p_i[:, None, :]).transpose(0, 1)  # (ka, c, 3)
            cross = torch.linalg.cross(diff[None], ref[:, :, None, :].expand(-1, -1, n, -1))
            dot = torch.einsum("cnd,kcd->kcn", diff, ref)
            ang = torch.rad2deg(torch.atan2(cross.norm(dim=-1), dot))  # (ka, c, Ns)
            sin_a = points.new_empty((*ang.shape, s))
            _sinusoid_into(sin_a, ang, 1.0 / self.sigma_a)  # (ka, c, Ns, s)
        projs = [self.proj_e] + ([self.proj_m, self.proj_n] if self.use_plane else [])
        weight = torch.cat([m.weight for m in projs if m is not None], dim=1)
        bias = torch.stack([m.bias for m in projs if m is not None]).sum(dim=0)
        out = torch.addmm(bias, sins.view(c * n, -1), weight.T).view(c, n, self.dim)
        tri = functional.linear(sin_a.view(-1, s), self.proj_a.weight).view(-1, c, n, self.dim)
        tri_max = tri[0]
        for x in range(1, tri.shape[0]):
            tri_max = torch.maximum(tri_max, tri[x])
        return out + tri_max + self.proj_a.bias

    def forward(
        self,
        points: torch.Tensor,
        covariances: torch.Tensor | None = None,
        normals: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """The (Ns, Ns, dim) embedding (covariances/normals required iff ``use_plane``)."""
        if points.ndim != 2 or points.shape[1] != 3:
            raise ValueError(f"points must be (Ns, 3), got {tuple(points.shape)}")
        n = points.shape[0]
        points = points.detach()
        if self.use_plane:
            if covariances is None or normals is None:
                raise ValueError("use_plane=True needs covariances and normals")
            if covariances.shape != (n, 3, 3) or normals.shape != (n, 3):
                raise ValueError(
                    f"covariances {tuple(covariances.shape)} / normals "
                    f"{tuple(normals.shape)} do not match {n} points"
                )
            covariances, normals = covariances.detach(), normals.detach()
        else:
            covariances = normals = points.new_zeros((n, 3, 3))
        if n == 0:
            return points.new_zeros((0, 0, self.dim))
        ka = min(self.angle_k, n - 1)
        if ka > 0:
            nb_idx = knn(points, points, ka + 1)[1][:, 1:]
        else:  # a single point: one degenerate "neighbour" (itself), angle 0
            nb_idx = torch.zeros((n, 1), dtype=torch.long, device=points.device)
        rows = max(1, self.chunk_pairs // n)
        grad = torch.is_grad_enabled() and self.use_checkpoint
        chunks = []
        for start in range(0, n, rows):
            end = min(n, start + rows)
            if grad:
                chunk = checkpoint(
                    self._rows,
                    start,
                    end,
                    points,
                    covariances,
                    normals,
                    nb_idx,
                    use_reentrant=False,
                )
            else:
                chunk = self._rows(start, end, points, covariances, normals, nb_idx)
            chunks.append(chunk)
        return torch.cat(chunks, dim=0)


class GeometricSelfAttention(nn.Module):
    """Self-attention with the geometric embedding in the keys, then a feed-forward block.

    ``a_ij = softmax_j(q_i . (k_j + W_E e_ij) / sqrt(d_head))`` per head, ``o_i = sum_j a_ij v_j``;
    ``x = LN(x + W_O o)``, ``x = LN(x + FFN(x))`` (post-norm, as GeoTransformer).

    Shape:
        forward(feats (Ns, dim), embedding (Ns, Ns, embed_dim)) -> (Ns, dim).
    """

    def __init__(
        self, dim: int, heads: int, embed_dim: int | None = None, ffn_mult: int = 2
    ) -> None:
        super().__init__()
        if dim % heads:
            raise ValueError(f"dim={dim} is not divisible by heads={heads}")
        self.dim, self.heads, self.embed_dim = dim, heads, embed_dim or dim
        self.q, self.k, self.v = nn.Linear(dim, dim), nn.Linear(dim, dim), nn.Linear(dim, dim)
        # a bias on W_E e_ij would add q_i . b, constant over j: cancelled by the softmax
        self.w_e = nn.Linear(self.embed_dim, dim, bias=False)
        self.out = nn.Linear(dim, dim)
        self.norm1, self.norm2 = nn.LayerNorm(dim), nn.LayerNorm(dim)
        self.ffn = nn.Sequential(
            nn.Linear(dim, ffn_mult * dim), nn.ReLU(), nn.Linear(ffn_mult * dim, dim)
        )

    def forward(self, feats: torch.Tensor, embedding: torch.Tensor) -> torch.Tensor:
        """Updated features (see class doc)."""
        n, h = feats.shape[0], self.heads
        if feats.shape != (n, self.dim) or embedding.shape != (n, n, self.embed_dim):
            raise ValueError(
                f"feats {tuple(feats.shape)} / embedding {tuple(embedding.shape)} "
                f"do not match dim={self.dim}, embed_dim={self.embed_dim}"
            )
        dh = self.dim // h
        q = self.q(feats).view(n, h, dh)
        k = self.k(feats).view(n, h, dh)
        v = self.v(feats).view(n, h, dh)
        logits = torch.einsum("ihd,jhd->hij", q, k)
        qe = torch.einsum("ihd,hde->ihe", q, self.w_e.weight.view(h, dh, self.embed_dim))
        logits = logits + torch.bmm(qe, embedding.transpose(1, 2)).transpose(0, 1)
        attn = torch.softmax(logits / math.sqrt(dh), dim=-1)
        o = torch.einsum("hij,jhd->ihd", attn, v).reshape(n, self.dim)
        x = self.norm1(feats + self.out(o))
        return self.norm2(x + self.ffn(x))


class PlaneTransformer(nn.Module):
    """``layers`` plane-based geometric self-attention layers sharing one geometric embedding.

    Optional input projection (``in_dim``) and a final linear output projection; the output is not
    normalised (the caller L2-normalises the descriptors).

    Shape:
        forward(keypoints (Ns, 3), feats (Ns, in_dim or dim), covariances (Ns, 3, 3),
        normals (Ns, 3)) -> (Ns, dim).
    """

    def __init__(
        self,
        dim: int = 256,
        heads: int = 4,
        layers: int = 3,
        use_plane: bool = True,
        in_dim: int | None = None,
        embed_dim: int = 32,
        sin_dim: int | None = 16,
        sigma_d: float = 4.8,
        sigma_a: float = 15.0,
        angle_k: int = 3,
        beta_m: float = 1.0 / 4.8,
        beta_n: float = 1.0 / 15.0,
        reg: float = 1e-3,
    ) -> None:
        super().__init__()
        self.dim, self.in_dim = dim, in_dim or dim
        self.in_proj = nn.Linear(self.in_dim, dim) if self.in_dim != dim else nn.Identity()
        self.embedding = GeometricEmbedding(
            embed_dim,
            sigma_d=sigma_d,
            sigma_a=sigma_a,
            angle_k=angle_k,
            beta_m=beta_m,
            beta_n=beta_n,
            use_plane=use_plane,
            sin_dim=sin_dim,
            reg=reg,
        )
        self.layers = nn.ModuleList(
            GeometricSelfAttention(dim, heads, embed_dim) for _ in range(layers)
        )
        self.out_proj = nn.Linear(dim, dim)

    def forward(
        self,
        keypoints: torch.Tensor,
        feats: torch.Tensor,
        covariances: torch.Tensor | None,
        normals: torch.Tensor | None,
    ) -> torch.Tensor:
        """Geometric-context-aware keypoint features (see class doc)."""
        if feats.shape != (keypoints.shape[0], self.in_dim):
            raise ValueError(f"feats {tuple(feats.shape)} != ({keypoints.shape[0]}, {self.in_dim})")
        emb = self.embedding(keypoints, covariances, normals)
        x = self.in_proj(feats)
        for layer in self.layers:
            x = layer(x, emb)
        return self.out_proj(x)
