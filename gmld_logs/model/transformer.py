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
* Speed: each embedding term is a smooth function of one scalar, so it is evaluated on a fine 1-D
  grid per forward and linearly interpolated for the Ns^2 pairs (``GeometricEmbedding``'s
  ``lookup_table``, the default; bounded error, gradients reach the projections);
  ``lookup_table=False`` is the exact reference. Without gradients on the CPU the lookup runs as
  one fused numba kernel (:mod:`gmld_logs.model.embedding_kernel`, ``fused``; equal to the torch
  operators to float rounding). The attention runs over blocks of query rows, and
  ``PlaneTransformer`` reuses its embedding buffer between no-grad calls.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from functools import partial
from typing import Any, NamedTuple

import numpy as np
import torch
from torch import nn
from torch.nn import functional
from torch.utils.checkpoint import checkpoint

from gmld_logs.model.attention_kernel import geometric_logits
from gmld_logs.model.embedding_kernel import (
    EUCLIDEAN,
    MAHALANOBIS,
    MAX_NEIGHBORS,
    NORMAL_ANGLE,
    PairTerms,
    lookup_embedding,
)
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


def _sinusoid_phases(
    dim: int, beta: float, like: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """``(freq, phase)`` (dim,) with ``sin(phase + x freq)`` = :func:`sinusoidal_embedding`
    (``cos(a) = sin(a + pi/2)``), in ``like``'s dtype and device."""
    two_k = torch.arange(0, dim, 2, dtype=like.dtype, device=like.device)
    freq = (beta * torch.exp(two_k * (-math.log(10000.0) / dim))).repeat_interleave(2)
    phase = torch.zeros(dim, dtype=like.dtype, device=like.device)
    phase[1::2] = math.pi / 2
    return freq, phase


def _sinusoid_into(out: torch.Tensor, x: torch.Tensor, beta: float) -> None:
    """:func:`sinusoidal_embedding` written into ``out`` (..., dim) in two passes
    (``cos(a) = sin(a + pi/2)``); equal to it up to float rounding of the phase shift."""
    freq, phase = _sinusoid_phases(out.shape[-1], beta, x)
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


def normal_angles(n_i: torch.Tensor, n_j: torch.Tensor) -> torch.Tensor:
    """Angles (radians, 0..pi/2) between the lines of unit normals, ``(Ni, Nj)``.

    ``atan2(|n_i x n_j|, |n_i . n_j|)`` equals ``arccos |n_i . n_j|`` but stays well-conditioned
    for (nearly) parallel normals, where arccos turns one float32 rounding of the dot product
    into ~0.02 deg; a self-pair is exactly 0 whatever the matrix product's rounding."""
    dot = (n_i @ n_j.T).abs()
    cross = torch.linalg.cross(n_i[:, None, :], n_j[None, :, :].expand(len(n_i), -1, -1))
    return torch.atan2(cross.norm(dim=-1), dot)


def _mahalanobis_planes(
    x: torch.Tensor,
    y: torch.Tensor,
    z: torch.Tensor,
    cov_i: torch.Tensor,
    cov_j: torch.Tensor,
    reg: float,
) -> torch.Tensor:
    """:func:`mahalanobis_sq` from the components of ``p_i - p_j`` (either sign), with the same
    floating-point operations (so the same values) on contiguous planes, mostly in place (no
    autograd).

    Shape:
        x, y, z (A, B), cov_i (A, 3, 3), cov_j (B, 3, 3) -> (A, B).
    """
    ci, cj = cov_i.reshape(-1, 9).T.contiguous(), cov_j.reshape(-1, 9).T.contiguous()

    def entry(r: int, c: int) -> torch.Tensor:
        out = ci[3 * r + c, :, None] + cj[3 * r + c, None, :]
        return out.add_(reg) if r == c else out

    a, b, c, d, e, f = entry(0, 0), entry(0, 1), entry(0, 2), entry(1, 1), entry(1, 2), entry(2, 2)
    t = torch.empty_like(a)

    def minor(p: torch.Tensor, q: torch.Tensor, r: torch.Tensor, s: torch.Tensor) -> torch.Tensor:
        return torch.mul(p, q).sub_(torch.mul(r, s, out=t))  # p q - r s

    a00, a01, a02 = minor(d, f, e, e), minor(c, e, b, f), minor(b, e, c, d)
    a11, a12, a22 = minor(a, f, c, c), minor(b, c, a, e), minor(a, d, b, b)
    det = torch.mul(a, a00).add_(torch.mul(b, a01, out=t)).add_(torch.mul(c, a02, out=t))
    quad = torch.mul(a00, x).mul_(x)
    quad.add_(torch.mul(a11, y, out=t).mul_(y)).add_(torch.mul(a22, z, out=t).mul_(z))
    cross = torch.mul(a01, x).mul_(y)
    cross.add_(torch.mul(a02, x, out=t).mul_(z)).add_(torch.mul(a12, y, out=t).mul_(z))
    return quad.add_(cross.mul_(2)).div_(det)


_ATTENTION_BLOCK = 1 << 21  # attention logits per block of query rows (floats, 8 MB)


class _Grid(NamedTuple):
    """A term's lookup table: rows ``offset .. offset + rows - 1`` of a stacked table hold the
    term at ``x = g * step`` (g < rows, ``x`` in the table's unit); a raw value ``r`` sits at
    grid position ``u = r * inv_step`` (``inv_step`` includes any unit change)."""

    offset: int
    rows: int
    step: float
    inv_step: float
    bounded: bool  # spans every value (angles; distances within the cloud); else: exact tail


def _grid_sins(beta: float, step: float, rows: int, dim: int, like: torch.Tensor) -> torch.Tensor:
    """:func:`sinusoidal_embedding` at ``x = g * step``, ``g < rows``, in float64.

    Shape:
        -> (rows, dim), on ``like``'s device.
    """
    x = torch.arange(rows, dtype=torch.float64, device=like.device) * step
    return sinusoidal_embedding(x, dim, beta)


class _Tables(NamedTuple):
    """The lookup tables of one forward; the last four only when gradients are on."""

    pair: torch.Tensor  # (pair rows, E): the pair terms' tables, stacked
    angle: torch.Tensor  # (angle rows, E): the triplet-angle table plus the sum of all biases
    pair_sins: torch.Tensor | None  # (pair rows, terms * S): their sinusoids, block-diagonal
    angle_sins: torch.Tensor | None  # (angle rows, S + 1): sinusoids and a column of ones
    pair_weight: torch.Tensor | None  # (E, terms * S): the pair projections, side by side
    angle_weight: torch.Tensor | None  # (E, S + 1): the angle projection and the bias sum


class _TableLookup(torch.autograd.Function):
    """``embedding_bag(index, table, lerp)`` for a table equal to ``sins @ weight.T``: the
    gradient goes straight to ``weight`` as ``grad^T embedding_bag(index, sins, lerp)`` (one GEMM)
    instead of being scattered into the table rows and multiplied back. With ``groups = (c, ka,
    Ns)`` the bags are laid out (c, ka, Ns) and their max over ka is returned; its gradient goes
    to the maximum (the first of equal ones)."""

    @staticmethod
    def forward(
        ctx: Any,
        index: torch.Tensor,
        lerp: torch.Tensor,
        table: torch.Tensor,
        sins: torch.Tensor,
        weight: torch.Tensor,
        groups: tuple[int, int, int] | None,
    ) -> torch.Tensor:
        rows = functional.embedding_bag(index, table, per_sample_weights=lerp, mode="sum")
        wins = []  # wins[x - 1]: where bag x beats the max of bags < x
        if groups is not None:
            c, ka, n = groups
            tri = rows.view(c, ka, n, -1)
            rows = tri[:, 0]
            for x in range(1, ka):
                wins.append(torch.sub(tri[:, x], rows).gt_(0.0))  # 1.0 / 0.0 (float: faster)
                rows = torch.maximum(rows, tri[:, x])
        ctx.groups = groups
        ctx.save_for_backward(index, lerp, sins, *wins)
        return rows.contiguous()

    @staticmethod
    def backward(ctx: Any, grad: torch.Tensor) -> tuple[torch.Tensor | None, ...]:
        if not ctx.needs_input_grad[4]:
            return None, None, None, None, None, None
        index, lerp, sins, *wins = ctx.saved_tensors
        if ctx.groups is not None:  # to the winning bag of each (pair, channel)
            c, ka, n = ctx.groups
            full = grad.new_empty((c, ka, n, grad.shape[-1]))
            rest = grad.clone()
            for x in range(ka - 1, 0, -1):
                torch.mul(rest, wins[x - 1], out=full[:, x])
                rest.sub_(full[:, x])
            full[:, 0] = rest
            grad = full
        feats = functional.embedding_bag(index, sins, per_sample_weights=lerp, mode="sum")
        return None, None, None, None, grad.reshape(-1, grad.shape[-1]).T @ feats, None


def _lerp_entries(
    index: torch.Tensor, weight: torch.Tensor, col: int, u: torch.Tensor, grid: _Grid
) -> torch.Tensor | None:
    """Fill ``index[:, col:col + 2]`` / ``weight[:, col:col + 2]`` with the two rows and the
    linear-interpolation weights of grid positions ``u >= 0`` (P,). Positions past the last row
    (only for unbounded grids) get weight 0; their flat indices are returned (None when there are
    none), for the caller to compute exactly."""
    last = grid.rows - 1
    i0 = u.int().clamp_(0, last - 1)  # floor (u >= 0; a rounding -0 gives 0)
    frac = u - i0
    tail = None
    if not grid.bounded:
        beyond = u > last
        tail = beyond.nonzero().squeeze(1)
        if tail.numel():
            frac.masked_fill_(beyond, 0.0)
            weight[:, col].copy_((1 - frac).masked_fill_(beyond, 0.0))
        else:
            tail = None
    if tail is None:
        weight[:, col].copy_(1 - frac)
    weight[:, col + 1].copy_(frac)
    torch.add(i0, grid.offset, out=index[:, col])
    torch.add(i0, grid.offset + 1, out=index[:, col + 1])
    return tail


class GeometricEmbedding(nn.Module):
    """Pairwise geometric embedding ``eps_M W_M + eps_E W_E + eps_N W_N + eps_A W_A``.

    Scalars, each embedded with :func:`sinusoidal_embedding` of ``sin_dim`` channels and projected
    to ``dim``: Mahalanobis distance (``beta_m``), normal angle in degrees ``arccos(|n_i . n_j|)``
    (``beta_n``), Euclidean distance (beta ``1 / sigma_d``) and GeoTransformer's triplet angles in
    degrees between ``p_j - p_i`` and ``p_x - p_i`` for the ``angle_k`` nearest keypoints x of
    p_i (beta ``1 / sigma_a``; projected, then max over x). ``use_plane=False`` drops the
    Mahalanobis and normal terms (the paper's "without plane embedding" ablation).

    Lookup tables (``lookup_table=True``, the default): each term is a smooth function
    ``g(x) = W sinusoid(beta x) + b`` of one scalar, so each forward evaluates it (in float64) on
    a uniform grid of step ``table_step / beta`` and the Ns^2 pairs interpolate it linearly (two
    rows per term, one ``embedding_bag`` for the pair terms, one for the triplets; all biases
    folded into the triplet table). Gradients go to ``W`` and ``b`` directly (a GEMM of the
    output gradient with the interpolated sinusoids, :class:`_TableLookup`). The error is at most
    ``step^2 / 8 max|g''|`` per channel, :meth:`table_error_bound`; at the default
    ``table_step=0.05`` about 1e-4 of the embedding's largest value (3.2e-4 measured against a
    bound of 3.6e-4 for values up to 3.3 on a 1,735-keypoint HDL-64E keyframe). The angle tables
    span 0..90 / 0..180 degrees, the Euclidean one the cloud's bounding-box diagonal; a distance
    table has at most ``table_size`` rows and values past it (Mahalanobis distances above about
    15,700 at the defaults, about 8 % of a keyframe's pairs) are computed exactly.
    ``lookup_table=False`` computes every term exactly (the reference path). ``fused`` (default):
    no-grad float32 CPU calls with at most ``MAX_NEIGHBORS`` triplet neighbours build the
    lookup-table embedding in one numba pass instead of the chain of torch operators (the same
    tables and formulas; about half the time on a HDL-64E keyframe); ``fused=False`` keeps the
    operators.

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
        lookup_table: bool = True,
        table_step: float = 0.05,
        table_size: int = 1 << 16,
        fused: bool = True,
    ) -> None:
        super().__init__()
        self.dim, self.sin_dim = dim, sin_dim or dim
        if self.sin_dim % 2:
            raise ValueError(f"sin_dim={self.sin_dim} must be even")
        if not table_step > 0 or table_size < 2:
            raise ValueError(f"table_step={table_step} must be > 0, table_size={table_size} >= 2")
        self.sigma_d, self.sigma_a, self.angle_k = sigma_d, sigma_a, angle_k
        self.beta_m, self.beta_n, self.use_plane, self.reg = beta_m, beta_n, use_plane, reg
        self.chunk_pairs, self.use_checkpoint = chunk_pairs, use_checkpoint
        self.lookup_table, self.table_step, self.table_size = lookup_table, table_step, table_size
        self.fused = fused
        # each term's table for the weights of ``_table_key``, by (term, rows, step): see _block
        self._table_cache: dict[tuple[Any, ...], torch.Tensor] = {}
        self._table_key: tuple[Any, ...] = ()
        self.proj_e = nn.Linear(self.sin_dim, dim)
        self.proj_a = nn.Linear(self.sin_dim, dim)
        self.proj_m = nn.Linear(self.sin_dim, dim) if use_plane else None
        self.proj_n = nn.Linear(self.sin_dim, dim) if use_plane else None

    # --- the exact path --------------------------------------------------------------------

    def _rows(
        self,
        start: int,
        end: int,
        points: torch.Tensor,
        covariances: torch.Tensor,
        normals: torch.Tensor,
        nb_idx: torch.Tensor,
    ) -> torch.Tensor:
        """Rows ``start:end`` of the embedding: (end - start, Ns, dim), every term exact."""
        s = self.sin_dim
        with torch.no_grad():
            p_i = points[start:end]
            c, n = p_i.shape[0], points.shape[0]
            diff = points[None, :, :] - p_i[:, None, :]  # (c, Ns, 3): p_j - p_i
            sins = points.new_empty((c, n, (3 if self.use_plane else 1) * s))
            _sinusoid_into(sins[..., :s], diff.norm(dim=-1), 1.0 / self.sigma_d)
            if self.use_plane:
                vx, vy, vz = (-diff[..., k] for k in range(3))
                cov_i = covariances[start:end]
                d_m = _mahalanobis_planes(vx, vy, vz, cov_i, covariances, self.reg)
                _sinusoid_into(sins[..., s : 2 * s], d_m, self.beta_m)
                angle_n = normal_angles(normals[start:end], normals)
                _sinusoid_into(sins[..., 2 * s :], torch.rad2deg(angle_n), self.beta_n)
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

    # --- the lookup-table path -------------------------------------------------------------

    def _grids(self, points: torch.Tensor) -> tuple[list[_Grid], _Grid]:
        """Grids of the pair terms (Euclidean [, Mahalanobis, normal angle]) and of the triplet
        angle, for this call's points."""
        deg = 180.0 / math.pi

        def distance(offset: int, beta: float, extent: float) -> _Grid:
            """[0, extent] (+ one step), or fewer rows (``table_size``) and an exact tail."""
            step = self.table_step / beta
            need = math.ceil(min(extent / step, 2**40)) + 2
            rows = max(2, min(self.table_size, need))
            return _Grid(offset, rows, step, 1.0 / step, bounded=rows == need)

        def angle(offset: int, beta: float, extent_deg: float) -> _Grid:
            rows = math.ceil(extent_deg * beta / self.table_step) + 1
            step = extent_deg / (rows - 1)
            return _Grid(offset, rows, step, deg / step, bounded=True)

        diagonal = float((points.amax(dim=0) - points.amin(dim=0)).norm()) if len(points) else 0.0
        pair = [distance(0, 1.0 / self.sigma_d, diagonal)]
        if self.use_plane:
            pair.append(distance(pair[0].rows, self.beta_m, math.inf))
            pair.append(angle(pair[0].rows + pair[1].rows, self.beta_n, 90.0))
        return pair, angle(0, 1.0 / self.sigma_a, 180.0)

    def _pair_terms(self) -> list[tuple[nn.Linear, float]]:
        """(projection, beta) of the pair terms, in the order of :meth:`_grids`."""
        terms = [(self.proj_e, 1.0 / self.sigma_d)]
        if self.proj_m is not None and self.proj_n is not None:
            terms += [(self.proj_m, self.beta_m), (self.proj_n, self.beta_n)]
        return terms

    def _block(self, key: tuple[Any, ...], make: Callable[[], torch.Tensor]) -> torch.Tensor:
        """One term's table (no gradients), kept between calls: the same weights (the
        parameters' storage and in-place version: an optimiser step or a load changes it),
        dtype, device and grid give the same table. The Mahalanobis table alone has
        ``table_size`` rows (34 ms of CPU a call to evaluate, with the others, on one thread).
        At most 64 tables are kept (a cloud of another extent needs another Euclidean one).
        Weights written through ``.data`` (which bumps no version) are not seen."""
        weights = tuple((p.data_ptr(), p._version, p.dtype, p.device) for p in self.parameters())
        if weights != self._table_key or len(self._table_cache) >= 64:
            self._table_cache.clear()
            self._table_key = weights
        table = self._table_cache.get(key)
        if table is None:
            table = self._table_cache[key] = make()
        return table

    def _tables(self, pair_grids: list[_Grid], angle_grid: _Grid) -> _Tables:
        """The tables of the pair terms (stacked) and of the triplet angle, evaluated in float64;
        all biases are folded into the latter (every pair takes one max of it). With gradients
        on, also what :class:`_TableLookup` needs to send them to the projections."""
        s, terms = self.sin_dim, self._pair_terms()
        ref = self.proj_e.weight
        bias = torch.stack([self.proj_a.bias, *(proj.bias for proj, _ in terms)]).sum(dim=0)

        def pair_table(proj: nn.Linear, beta: float, grid: _Grid) -> Callable[[], torch.Tensor]:
            sins = partial(_grid_sins, beta, grid.step, grid.rows, s, ref)
            return lambda: (sins() @ proj.weight.double().T).to(ref.dtype)

        def angle_table() -> torch.Tensor:
            sins = _grid_sins(1.0 / self.sigma_a, angle_grid.step, angle_grid.rows, s, ref)
            return (sins @ self.proj_a.weight.double().T + bias.double()).to(ref.dtype)

        with torch.no_grad():
            blocks = [
                self._block(("pair", t, grid.rows, grid.step), pair_table(proj, beta, grid))
                for t, ((proj, beta), grid) in enumerate(zip(terms, pair_grids, strict=True))
            ]
            pair = torch.cat(blocks)
            angle = self._block(("angle", angle_grid.rows, angle_grid.step), angle_table)
        if not torch.is_grad_enabled():
            return _Tables(pair, angle, None, None, None, None)
        sins = [
            _grid_sins(beta, grid.step, grid.rows, s, ref)
            for (_, beta), grid in zip(terms, pair_grids, strict=True)
        ]
        sins_a = _grid_sins(1.0 / self.sigma_a, angle_grid.step, angle_grid.rows, s, ref)
        pair_sins = ref.new_zeros((pair.shape[0], len(terms) * s))
        for t, (x, grid) in enumerate(zip(sins, pair_grids, strict=True)):
            pair_sins[grid.offset : grid.offset + grid.rows, t * s : (t + 1) * s] = x
        angle_sins = torch.cat([sins_a.to(ref.dtype), ref.new_ones((angle_grid.rows, 1))], dim=1)
        pair_weight = torch.cat([proj.weight for proj, _ in terms], dim=1)
        angle_weight = torch.cat([self.proj_a.weight, bias[:, None]], dim=1)
        return _Tables(pair, angle, pair_sins, angle_sins, pair_weight, angle_weight)

    def _lookup_rows(
        self,
        start: int,
        end: int,
        points: torch.Tensor,
        covariances: torch.Tensor,
        normals: torch.Tensor,
        nb_idx: torch.Tensor,
        tables: _Tables,
        pair_grids: list[_Grid],
        angle_grid: _Grid,
        out: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """Rows ``start:end`` of the embedding from the tables (written into ``out`` if given)."""
        with torch.no_grad():
            c, n = end - start, points.shape[0]
            p_t = points.T  # (3, Ns)
            dx, dy, dz = (p_t[k, None, :] - p_t[k, start:end, None] for k in range(3))  # p_j - p_i
            sq = torch.mul(dx, dx).addcmul_(dy, dy).addcmul_(dz, dz)  # (c, Ns)
            index = torch.empty((c * n, 2 * len(pair_grids)), dtype=torch.int32, device=p_t.device)
            weight = points.new_empty(index.shape)
            raw = [sq.sqrt().view(-1)]
            if self.use_plane:
                cov_i = covariances[start:end]
                raw.append(_mahalanobis_planes(dx, dy, dz, cov_i, covariances, self.reg).view(-1))
                raw.append(normal_angles(normals[start:end], normals).view(-1))  # radians
            tails = [
                _lerp_entries(index, weight, 2 * t, r * g.inv_step, g)
                for t, (r, g) in enumerate(zip(raw, pair_grids, strict=True))
            ]
            ref = points[nb_idx[start:end]] - points[start:end, None, :]  # (c, ka, 3): p_x - p_i
            ang = _triplet_angles(dx, dy, dz, sq, ref)
            a_index = torch.empty((ang.numel(), 2), dtype=torch.int32, device=p_t.device)
            a_weight = points.new_empty(a_index.shape)
            _lerp_entries(a_index, a_weight, 0, ang.view(-1) * angle_grid.inv_step, angle_grid)
        exact = []  # pairs past a distance table: (flat pair indices, exact projected term)
        for (proj, beta), r, tail in zip(self._pair_terms(), raw, tails, strict=True):
            if tail is not None:
                sins = r.new_empty((len(tail), self.sin_dim))
                _sinusoid_into(sins, r[tail], beta)
                exact.append((tail, functional.linear(sins, proj.weight)))
        ka = ang.shape[1]
        if out is None:  # autograd
            pair = _TableLookup.apply(
                index, weight, tables.pair, tables.pair_sins, tables.pair_weight, None
            )
            for tail, value in exact:
                pair = pair.index_add(0, tail, value)
            best = _TableLookup.apply(
                a_index, a_weight, tables.angle, tables.angle_sins, tables.angle_weight, (c, ka, n)
            )
            return pair.view(c, n, self.dim) + best
        pair = functional.embedding_bag(index, tables.pair, per_sample_weights=weight, mode="sum")
        for tail, value in exact:
            pair.index_add_(0, tail, value)
        tri = functional.embedding_bag(
            a_index, tables.angle, per_sample_weights=a_weight, mode="sum"
        ).view(c, ka, n, self.dim)
        torch.amax(tri, dim=1, out=out)
        return out.add_(pair.view(c, n, self.dim))

    def _fused_lookup(
        self,
        points: torch.Tensor,
        covariances: torch.Tensor,
        normals: torch.Tensor,
        nb_idx: torch.Tensor,
        tables: _Tables,
        pair_grids: list[_Grid],
        angle_grid: _Grid,
        out: torch.Tensor,
    ) -> None:
        """The no-grad lookup-table embedding on the CPU in one fused pass
        (:mod:`gmld_logs.model.embedding_kernel`), written into ``out``."""
        terms = self._pair_terms()
        kinds = [EUCLIDEAN, MAHALANOBIS, NORMAL_ANGLE][: len(terms)]
        phases = [_sinusoid_phases(self.sin_dim, beta, points) for _, beta in terms]
        pair_terms = PairTerms(
            kinds=np.asarray(kinds, np.int64),
            offsets=np.asarray([g.offset for g in pair_grids], np.int64),
            rows=np.asarray([g.rows for g in pair_grids], np.int64),
            inv_steps=np.asarray([g.inv_step for g in pair_grids], np.float32),
            bounded=np.asarray([int(g.bounded) for g in pair_grids], np.int64),
            weights=torch.stack([proj.weight.detach().T for proj, _ in terms])
            .float()
            .contiguous()
            .numpy(),
            freqs=torch.stack([freq for freq, _ in phases]).numpy(),
            phase=phases[0][1].numpy(),
        )
        # as _lookup_rows computes them; unused without the plane terms
        angles = normal_angles(normals, normals) if self.use_plane else points.new_zeros((1, 1))
        lookup_embedding(
            points.float().numpy(),
            covariances.float().numpy(),
            angles.numpy(),
            nb_idx.numpy(),
            tables.pair.detach().float().numpy(),
            pair_terms,
            tables.angle.detach().float().numpy(),
            angle_grid.inv_step,
            self.reg,
            out.numpy(),
            torch.get_num_threads(),
        )

    def table_error_bound(self) -> float:
        """Upper bound on the max abs difference between the lookup-table and the exact
        embedding, from the current weights: ``sum over terms of step^2 / 8 max|g''|``, with
        ``|g''| <= sum_k (beta f_k)^2 sqrt(W_sin,k^2 + W_cos,k^2)`` per channel (frequencies
        ``f_k`` of :func:`sinusoidal_embedding`); the max over x of the triplet term moves by at
        most its own bound. Float rounding comes on top (about 1e-6 of the values)."""
        pair_grids, angle_grid = self._grids(torch.zeros((0, 3)))
        terms = [
            (*term, grid.step) for term, grid in zip(self._pair_terms(), pair_grids, strict=True)
        ]
        terms.append((self.proj_a, 1.0 / self.sigma_a, angle_grid.step))
        total = torch.zeros(self.dim, dtype=torch.float64)
        for proj, beta, step in terms:
            w = proj.weight.detach().double().cpu()
            amp = w.view(self.dim, -1, 2).norm(dim=-1)  # (dim, sin_dim / 2)
            two_k = torch.arange(0, self.sin_dim, 2, dtype=torch.float64)
            omega = beta * torch.exp(two_k * (-math.log(10000.0) / self.sin_dim))
            total += step**2 / 8 * (amp * omega.square()).sum(dim=1)
        return float(total.max())

    def forward(
        self,
        points: torch.Tensor,
        covariances: torch.Tensor | None = None,
        normals: torch.Tensor | None = None,
        *,
        out: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """The (Ns, Ns, dim) embedding (covariances/normals required iff ``use_plane``), written
        into ``out`` if given (no-grad calls only: a reused buffer skips the page faults of a
        fresh Ns^2 dim allocation)."""
        if points.ndim != 2 or points.shape[1] != 3:
            raise ValueError(f"points must be (Ns, 3), got {tuple(points.shape)}")
        n = points.shape[0]
        if out is not None and (
            torch.is_grad_enabled()
            or out.shape != (n, n, self.dim)
            or out.dtype != points.dtype
            or out.device != points.device
            or not out.is_contiguous()
        ):
            raise ValueError(
                f"out must be a contiguous ({n}, {n}, {self.dim}) {points.dtype} tensor on "
                f"{points.device}, in a no-grad call; got {tuple(out.shape)} {out.dtype}"
            )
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
            return points.new_zeros((0, 0, self.dim)) if out is None else out
        ka = min(self.angle_k, n - 1)
        if ka > 0:
            nb_idx = knn(points, points, ka + 1)[1][:, 1:]
        else:  # a single point: one degenerate "neighbour" (itself), angle 0
            nb_idx = torch.zeros((n, 1), dtype=torch.long, device=points.device)
        rows = max(1, self.chunk_pairs // n)
        grad = torch.is_grad_enabled()
        if self.lookup_table:
            grids = pair_grids, angle_grid = self._grids(points)
            fn: Callable[..., torch.Tensor] = partial(
                self._lookup_rows, pair_grids=pair_grids, angle_grid=angle_grid
            )
            args: tuple[Any, ...] = (
                points,
                covariances,
                normals,
                nb_idx,
                self._tables(pair_grids, angle_grid),
            )
        else:
            fn, args = self._rows, (points, covariances, normals, nb_idx)
        if grad:  # chunks joined by cat (slice assignment would copy the whole gradient per chunk)
            chunks = []
            for start in range(0, n, rows):
                end = min(n, start + rows)
                if self.use_checkpoint:
                    chunks.append(checkpoint(fn, start, end, *args, use_reentrant=False))
                else:
                    chunks.append(fn(start, end, *args))
            return torch.cat(chunks)
        if out is None:
            out = points.new_empty((n, n, self.dim))
        fusable = out.device.type == "cpu" and out.dtype == torch.float32 and ka <= MAX_NEIGHBORS
        if self.lookup_table and self.fused and fusable:
            self._fused_lookup(points, covariances, normals, nb_idx, args[-1], *grids, out)
            return out
        for start in range(0, n, rows):
            end = min(n, start + rows)
            if self.lookup_table:
                fn(start, end, *args, out=out[start:end])
            else:
                out[start:end] = fn(start, end, *args)
        return out


def _triplet_angles(
    dx: torch.Tensor, dy: torch.Tensor, dz: torch.Tensor, sq: torch.Tensor, ref: torch.Tensor
) -> torch.Tensor:
    """Angles (radians, 0..pi) between ``a = (dx, dy, dz)[i, j]`` and ``b = ref[i, x]``, from
    ``|a x b|^2 = |a|^2 |b|^2 - (a . b)^2``; pairs within about 1.8 degrees of 0 or 180 (where
    that identity loses precision, up to 0.03 degrees in float32) take the cross product: errors
    stay below about 5e-4 degrees (the float32 cross product everywhere: about 1e-5).

    Shape:
        dx, dy, dz, sq = |a|^2 (c, Ns), ref (c, ka, 3) -> (c, ka, Ns).
    """
    bx, by, bz = (ref[:, :, k, None] for k in range(3))  # (c, ka, 1)
    dot = (dx[:, None, :] * bx).addcmul_(dy[:, None, :], by).addcmul_(dz[:, None, :], bz)
    dot.add_(0.0)  # no -0: atan2(0, -0) would be 180 degrees for a = 0 (j = i)
    ab = sq[:, None, :] * ref.square().sum(dim=-1)[:, :, None]  # |a|^2 |b|^2
    sin_sq = torch.addcmul(ab, dot, dot, value=-1.0)  # |a x b|^2
    near = (sin_sq < ab.mul_(1e-3)).view(-1).nonzero().squeeze(1)
    sin = sin_sq.clamp_(min=0.0).sqrt_()
    if near.numel():
        ka, n = ref.shape[1], dx.shape[1]
        row, col, x = near // (ka * n), near % n, (near // n) % ka
        a = torch.stack([dx[row, col], dy[row, col], dz[row, col]], dim=-1)
        sin.view(-1)[near] = torch.linalg.cross(a, ref[row, x]).norm(dim=-1)
    return torch.atan2(sin, dot)


class GeometricSelfAttention(nn.Module):
    """Self-attention with the geometric embedding in the keys, then a feed-forward block.

    ``a_ij = softmax_j(q_i . (k_j + W_E e_ij) / sqrt(d_head))`` per head, ``o_i = sum_j a_ij v_j``;
    ``x = LN(x + W_O o)``, ``x = LN(x + FFN(x))`` (post-norm, as GeoTransformer). Without
    gradients on float32 CPU tensors the geometric logits come from a numba kernel
    (:mod:`gmld_logs.model.attention_kernel`; ``fused=False``: torch's batched product).

    Shape:
        forward(feats (Ns, dim), embedding (Ns, Ns, embed_dim)) -> (Ns, dim).
    """

    def __init__(
        self,
        dim: int,
        heads: int,
        embed_dim: int | None = None,
        ffn_mult: int = 2,
        fused: bool = True,
    ) -> None:
        super().__init__()
        if dim % heads:
            raise ValueError(f"dim={dim} is not divisible by heads={heads}")
        self.dim, self.heads, self.embed_dim = dim, heads, embed_dim or dim
        self.fused = fused  # no-grad float32 CPU calls: geometric logits by a numba kernel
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
        q = (self.q(feats) * (1.0 / math.sqrt(dh))).view(n, h, dh)  # the softmax scale, folded in
        k = self.k(feats).view(n, h, dh).permute(1, 2, 0)  # (h, dh, Ns)
        v = self.v(feats).view(n, h, dh).transpose(0, 1)  # (h, Ns, dh)
        qe = torch.einsum("ihd,hde->ihe", q, self.w_e.weight.view(h, dh, self.embed_dim))
        q = q.transpose(0, 1)  # (h, Ns, dh)
        rows = max(1, _ATTENTION_BLOCK // (h * n))
        fused = (
            self.fused
            and not torch.is_grad_enabled()
            and embedding.device.type == "cpu"
            and embedding.dtype == qe.dtype == torch.float32
        )
        parts = []
        for r0 in range(0, n, rows):  # blocks of query rows: the (h, rows, Ns) logits stay small
            r1 = min(n, r0 + rows)
            if fused:  # (rows, h, Ns)
                logits = torch.from_numpy(
                    geometric_logits(qe.detach().numpy(), embedding.detach().numpy(), r0, r1)
                )
            else:
                logits = torch.bmm(qe[r0:r1], embedding[r0:r1].transpose(1, 2))
            # q_i . k_j added in place through the (h, rows, Ns) view, so no (h, rows, Ns) copy
            # of the geometric logits; the softmax runs on the contiguous (rows, h, Ns) block
            logits.transpose(0, 1).baddbmm_(q[:, r0:r1], k)
            attention = torch.softmax(logits, dim=-1).transpose(0, 1)  # (h, rows, Ns)
            parts.append(torch.bmm(attention, v))  # (h, rows, dh)
        o = torch.cat(parts, dim=1).transpose(0, 1).reshape(n, self.dim)
        x = self.norm1(feats + self.out(o))
        return self.norm2(x + self.ffn(x))


class PlaneTransformer(nn.Module):
    """``layers`` plane-based geometric self-attention layers sharing one geometric embedding.

    Optional input projection (``in_dim``) and a final linear output projection; the output is not
    normalised (the caller L2-normalises the descriptors).

    Without gradients the (Ns, Ns, embed_dim) embedding is written into a buffer kept between
    calls (grown by 10 % when a cloud needs more; 385 MB for 1,735 keypoints), which saves the
    page faults of a fresh allocation each call; :meth:`release_workspace` frees it.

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
        self._workspace: torch.Tensor | None = None

    def _embedding_buffer(self, like: torch.Tensor) -> torch.Tensor:
        """A (Ns, Ns, embed_dim) view of the kept workspace, grown (by 10 %) when too small."""
        n, dim = like.shape[0], self.embedding.dim
        size, ws = n * n * dim, self._workspace
        if ws is None or ws.numel() < size or ws.dtype != like.dtype or ws.device != like.device:
            self._workspace = ws = None  # freed before the new one is made
            ws = self._workspace = like.new_empty(int(size * 1.1))
        return ws[:size].view(n, n, dim)

    def release_workspace(self) -> None:
        """Free the embedding buffer kept between no-grad calls."""
        self._workspace = None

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
        if torch.is_grad_enabled():
            emb = self.embedding(keypoints, covariances, normals)
        else:
            buffer = self._embedding_buffer(keypoints)
            emb = self.embedding(keypoints, covariances, normals, out=buffer)
        x = self.in_proj(feats)
        for layer in self.layers:
            x = layer(x, emb)
        return self.out_proj(x)
