"""KPConv (rigid kernel points) and the KPConv-FPN backbone (paper III-B).

Design after KPConv (Thomas et al. 2019) and GeoTransformer's ``modules/kpconv``: a kernel point
convolution with linear correlation ``max(0, 1 - |y - x_k| / sigma)``, bottleneck residual blocks,
strided blocks on the subsampling lists (shortcut max-pooled), and a feature-pyramid decoder with
nearest upsampling that stops at the first downsampled stage. Works on any device/dtype: all
tensors follow the inputs.

Shape:
    KPConv.forward: query_points (Q, 3), support_points (S, 3), support_feats (S, C_in),
    neighbor_idx (Q, K) int64 in [0, S] (S = padding) -> (Q, C_out).
    KPConvFPN.forward: feats (N_0, input_dim), pyramid with num_stages stages ->
    BackboneOutput(dense_points (N_1, 3), dense_feats (N_1, output_dim),
    sparse_points (N_L, 3), sparse_feats (N_L, init_dim * 2**num_stages)).
"""

from __future__ import annotations

import math
from typing import cast

import torch
from torch import nn

from gmld_logs.model.interfaces import BackboneOutput, Pyramid
from gmld_logs.model.kpconv_kernel import KernelCorrelation, kernel_correlation, kernel_sums

KERNEL_RATIO = 0.66  # kernel points (other than the centre) lie at this fraction of the radius


def kernel_points(kernel_size: int, radius: float) -> torch.Tensor:
    """A fixed, deterministic, well-spread kernel ``(kernel_size, 3)``: the centre plus
    ``kernel_size - 1`` points of a Fibonacci sphere of radius ``KERNEL_RATIO * radius``."""
    if kernel_size < 1:
        raise ValueError(f"kernel_size must be >= 1, got {kernel_size}")
    n = kernel_size - 1
    pts = [torch.zeros(1, 3, dtype=torch.float64)]
    if n > 0:
        i = torch.arange(n, dtype=torch.float64) + 0.5
        z = 1.0 - 2.0 * i / n
        r = torch.sqrt(torch.clamp(1.0 - z * z, min=0.0))
        phi = i * math.pi * (3.0 - math.sqrt(5.0))  # golden angle
        pts.append(torch.stack([r * torch.cos(phi), r * torch.sin(phi), z], dim=1))
    return (torch.cat(pts) * (KERNEL_RATIO * radius)).to(torch.float32)


def _gather(feats: torch.Tensor, idx: torch.Tensor, pad: float = 0.0) -> torch.Tensor:
    """``feats (S, C)`` rows at ``idx (Q, K)`` -> ``(Q, K, C)``, index S giving the row ``pad``."""
    padded = torch.cat([feats, feats.new_full((1, feats.shape[1]), pad)])
    return padded.index_select(0, idx.reshape(-1)).view(*idx.shape, feats.shape[1])


def _same_kernel(a: KPConv, b: KPConv) -> bool:
    """Whether two convolutions correlate neighbours identically (same kernel and sigma)."""
    return (
        a.sigma == b.sigma
        and a.kernel.shape == b.kernel.shape
        and bool(torch.equal(a.kernel, b.kernel))
    )


def _check_idx(name: str, idx: torch.Tensor, rows: int) -> None:
    if idx.ndim != 2 or idx.shape[0] != rows or idx.dtype != torch.int64:
        raise ValueError(f"{name} must be ({rows}, K) int64, got {tuple(idx.shape)} {idx.dtype}")


class KPConv(nn.Module):
    """Rigid kernel point convolution, normalised by the number of valid neighbours.

    Without gradients on float32 CPU tensors the correlations and the neighbour sums run as
    numba kernels over the non-zero correlations only (:mod:`gmld_logs.model.kpconv_kernel`;
    ``fused = False`` keeps the torch operators), equal to them to float rounding.
    """

    kernel: torch.Tensor
    chunk_elements = 1 << 20  # correlation entries (queries x K x P) per chunk
    fused = True

    def __init__(
        self,
        in_channels: int,
        out_channels: int,
        kernel_size: int = 15,
        *,
        radius: float,
        sigma: float,
        bias: bool = False,
    ) -> None:
        super().__init__()
        self.in_channels, self.out_channels = in_channels, out_channels
        self.kernel_size, self.radius, self.sigma = kernel_size, radius, sigma
        self.register_buffer("kernel", kernel_points(kernel_size, radius))
        self.weights = nn.Parameter(torch.empty(kernel_size, in_channels, out_channels))
        nn.init.kaiming_uniform_(self.weights, a=math.sqrt(5))
        self.bias = nn.Parameter(torch.zeros(out_channels)) if bias else None

    def _chunk(self, k: int) -> int:
        """Queries per chunk: the (chunk, K, P) intermediates stay cache-sized, which is much
        faster on CPU than one large allocation per layer."""
        return max(1, self.chunk_elements // max(k * self.kernel_size, 1))

    def fusable(self, feats: torch.Tensor) -> bool:
        """Whether :meth:`forward` on ``feats`` takes the fused kernels (and a
        :meth:`sparse_correlation`, not a :meth:`correlation`)."""
        return (
            self.fused
            and not torch.is_grad_enabled()
            and feats.device.type == "cpu"
            and feats.dtype == torch.float32
        )

    def sparse_correlation(
        self, query_points: torch.Tensor, support_points: torch.Tensor, neighbor_idx: torch.Tensor
    ) -> KernelCorrelation:
        """The non-zero kernel correlations for the fused kernels (CPU), shared as
        :meth:`correlation`'s."""
        _check_idx("neighbor_idx", neighbor_idx, query_points.shape[0])
        return kernel_correlation(
            query_points.detach().float().numpy(),
            support_points.detach().float().numpy(),
            neighbor_idx.numpy(),
            self.kernel.numpy(),
            self.sigma,
        )

    def correlation(
        self, query_points: torch.Tensor, support_points: torch.Tensor, neighbor_idx: torch.Tensor
    ) -> list[torch.Tensor]:
        """Kernel correlations ``max(0, 1 - |y - x_k| / sigma)`` of every neighbour ``y`` of
        every query, per chunk of queries: ``[(chunk, K, P), ...]`` (no gradients: the kernel is
        fixed and positions carry none). Convolutions with the same kernel (same size and
        radius), sigma, points and neighbour lists can share them (see :meth:`forward`)."""
        if query_points.ndim != 2 or query_points.shape[1] != 3:
            raise ValueError(f"query_points must be (Q, 3), got {tuple(query_points.shape)}")
        if support_points.ndim != 2 or support_points.shape[1] != 3:
            raise ValueError(f"support_points must be (S, 3), got {tuple(support_points.shape)}")
        _check_idx("neighbor_idx", neighbor_idx, query_points.shape[0])
        n_query, k = neighbor_idx.shape
        dtype = support_points.dtype
        # Shadow point far away: zero correlation with every kernel point.
        far = 1e6 * max(self.radius, 1.0)
        s_pad = torch.cat([support_points, support_points.new_full((1, 3), far)])
        kern = self.kernel.to(dtype)
        # |y - x_k|^2 = [y, |y|^2, 1] @ [-2 x_k; 1; |x_k|^2]: one small matmul per chunk.
        kmat = torch.cat([-2.0 * kern.T, kern.new_ones(1, len(kern)), (kern * kern).sum(1)[None]])
        chunk = self._chunk(k)
        out = []
        with torch.no_grad():
            for start in range(0, n_query, chunk):
                idx = neighbor_idx[start : start + chunk]
                n = len(idx)
                rel = s_pad.index_select(0, idx.reshape(-1)).view(n, k, 3)
                rel = rel - query_points[start : start + chunk, None]
                lifted = torch.cat(
                    [rel, (rel * rel).sum(-1, keepdim=True), rel.new_ones(n, k, 1)], -1
                )
                corr = (lifted.view(-1, 5) @ kmat).clamp_(min=0.0).sqrt_()
                out.append(corr.mul_(-1.0 / self.sigma).add_(1.0).clamp_(min=0.0).view(n, k, -1))
        return out

    def forward(
        self,
        query_points: torch.Tensor,
        support_points: torch.Tensor,
        support_feats: torch.Tensor,
        neighbor_idx: torch.Tensor,
        correlation: list[torch.Tensor] | KernelCorrelation | None = None,
    ) -> torch.Tensor:
        """``(Q, C_out)`` features at the query points (see the module's Shape section);
        ``correlation`` may pass :meth:`correlation` (or, where :meth:`fusable`,
        :meth:`sparse_correlation`) of the same points and neighbours."""
        n_support = support_points.shape[0]
        if support_feats.shape != (n_support, self.in_channels):
            raise ValueError(
                f"support_feats must be ({n_support}, {self.in_channels}), "
                f"got {tuple(support_feats.shape)}"
            )
        _check_idx("neighbor_idx", neighbor_idx, query_points.shape[0])
        dtype = support_feats.dtype
        if isinstance(correlation, KernelCorrelation) or (
            correlation is None and self.fusable(support_feats)
        ):
            if correlation is None:
                correlation = self.sparse_correlation(query_points, support_points, neighbor_idx)
            if len(correlation.start) != query_points.shape[0] + 1:
                raise ValueError(
                    f"correlation of {len(correlation.start) - 1} queries; "
                    f"{query_points.shape[0]} given"
                )
            sums = kernel_sums(correlation, support_feats.detach().numpy())
            flat = torch.from_numpy(sums).view(len(sums), self.kernel_size * self.in_channels)
            return self._normalised(
                flat @ self.weights.view(-1, self.out_channels), neighbor_idx, n_support
            )
        if correlation is None:
            correlation = self.correlation(
                query_points.to(dtype), support_points.to(dtype), neighbor_idx
            )
        n_query, k = neighbor_idx.shape
        chunk = self._chunk(k)
        chunks = -(-n_query // chunk)
        if len(correlation) != chunks:
            raise ValueError(
                f"correlation has {len(correlation)} chunks; {n_query} queries make {chunks}"
            )
        f_pad = torch.cat([support_feats, support_feats.new_zeros(1, self.in_channels)])
        weights = self.weights.reshape(-1, self.out_channels)
        outs = []
        for corr, start in zip(correlation, range(0, n_query, chunk), strict=True):
            flat = neighbor_idx[start : start + chunk].reshape(-1)
            gathered = f_pad.index_select(0, flat).view(len(corr), k, self.in_channels)
            outs.append(torch.bmm(corr.transpose(1, 2), gathered).reshape(len(corr), -1) @ weights)
        if not outs:
            return support_feats.new_zeros(0, self.out_channels)
        return self._normalised(
            outs[0] if len(outs) == 1 else torch.cat(outs), neighbor_idx, n_support
        )

    def _normalised(
        self, out: torch.Tensor, neighbor_idx: torch.Tensor, n_support: int
    ) -> torch.Tensor:
        """The sums over each query's neighbours divided by their number (at least 1), biased."""
        valid = (neighbor_idx < n_support).sum(dim=1, keepdim=True).clamp(min=1)
        out = out / valid.to(out.dtype)
        return out if self.bias is None else out + self.bias


class GroupNorm(nn.Module):
    """Group normalisation of ``(N, C)`` point features, the whole cloud as one sample (as
    ``nn.GroupNorm`` on ``(1, C, N)``, computed in the contiguous ``(N, C)`` layout)."""

    def __init__(self, groups: int, channels: int, eps: float = 1e-5) -> None:
        super().__init__()
        self.groups, self.eps = math.gcd(groups, channels), eps
        self.weight = nn.Parameter(torch.ones(channels))
        self.bias = nn.Parameter(torch.zeros(channels))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """``(N, C) -> (N, C)``."""
        n, c = x.shape
        per = c // self.groups
        # two passes of column sums: var_mean over dims (0, 2) of (N, groups, per) reduces
        # strided and is several times slower on the CPU
        count = n * per
        mean = x.sum(dim=0).view(self.groups, per).sum(dim=1) / count
        centred = x.view(n, self.groups, per) - mean.view(1, self.groups, 1)
        var = centred.square().sum(dim=0).sum(dim=1) / count
        scale = self.weight.view(self.groups, per) * torch.rsqrt(var + self.eps).view(-1, 1)
        return torch.addcmul(self.bias, centred.view(n, c), scale.view(c))


class UnaryBlock(nn.Module):
    """Linear + GroupNorm + LeakyReLU(0.1) (``activation=False`` drops the activation)."""

    def __init__(self, in_dim: int, out_dim: int, group_norm: int, *, activation: bool = True):
        super().__init__()
        self.linear = nn.Linear(in_dim, out_dim, bias=False)
        self.norm = GroupNorm(group_norm, out_dim)
        self.act: nn.Module = nn.LeakyReLU(0.1) if activation else nn.Identity()

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """``(N, in_dim) -> (N, out_dim)``."""
        return self.act(self.norm(self.linear(x)))


class ConvBlock(nn.Module):
    """KPConv + GroupNorm + LeakyReLU(0.1)."""

    def __init__(
        self,
        in_dim: int,
        out_dim: int,
        kernel_size: int,
        radius: float,
        sigma: float,
        group_norm: int,
    ) -> None:
        super().__init__()
        self.conv = KPConv(in_dim, out_dim, kernel_size, radius=radius, sigma=sigma)
        self.norm = GroupNorm(group_norm, out_dim)
        self.act = nn.LeakyReLU(0.1)

    def forward(
        self,
        q_points: torch.Tensor,
        s_points: torch.Tensor,
        s_feats: torch.Tensor,
        idx: torch.Tensor,
        correlation: list[torch.Tensor] | KernelCorrelation | None = None,
    ) -> torch.Tensor:
        """``(Q, out_dim)`` features at ``q_points`` (``correlation``: see KPConv.forward)."""
        return self.act(self.norm(self.conv(q_points, s_points, s_feats, idx, correlation)))


def max_pool(feats: torch.Tensor, idx: torch.Tensor, chunk_elements: int = 1 << 20) -> torch.Tensor:
    """Max of ``feats (S, C)`` over the valid neighbours ``idx (Q, K)`` (0 where none)."""
    padded = torch.cat([feats, feats.new_full((1, feats.shape[1]), -math.inf)])
    q, k = idx.shape
    chunk = max(1, chunk_elements // max(k * feats.shape[1], 1))
    outs = [
        padded.index_select(0, idx[a : a + chunk].reshape(-1))
        .view(-1, k, feats.shape[1])
        .amax(dim=1)
        for a in range(0, q, chunk)
    ]
    if not outs or k == 0:
        return feats.new_zeros(q, feats.shape[1])
    pooled = outs[0] if len(outs) == 1 else torch.cat(outs)
    return torch.where(torch.isfinite(pooled), pooled, torch.zeros_like(pooled))


class ResidualBlock(nn.Module):
    """Bottleneck KPConv ResNet block (unary -> KPConv at ``out_dim // 4`` -> unary, plus a
    shortcut); ``strided`` blocks go from one stage to the next, max-pooling the shortcut."""

    def __init__(
        self,
        in_dim: int,
        out_dim: int,
        kernel_size: int,
        radius: float,
        sigma: float,
        group_norm: int,
        *,
        strided: bool = False,
    ) -> None:
        super().__init__()
        mid = max(out_dim // 4, 1)
        self.strided = strided
        self.unary1: nn.Module = (
            UnaryBlock(in_dim, mid, group_norm) if in_dim != mid else nn.Identity()
        )
        self.conv = KPConv(mid, mid, kernel_size, radius=radius, sigma=sigma)
        self.norm = GroupNorm(group_norm, mid)
        self.act = nn.LeakyReLU(0.1)
        self.unary2 = UnaryBlock(mid, out_dim, group_norm, activation=False)
        self.shortcut: nn.Module = (
            UnaryBlock(in_dim, out_dim, group_norm, activation=False)
            if in_dim != out_dim
            else nn.Identity()
        )

    def forward(
        self,
        q_points: torch.Tensor,
        s_points: torch.Tensor,
        s_feats: torch.Tensor,
        idx: torch.Tensor,
        correlation: list[torch.Tensor] | KernelCorrelation | None = None,
    ) -> torch.Tensor:
        """``(Q, out_dim)`` features at ``q_points`` (Q = S unless strided; ``correlation``:
        see KPConv.forward)."""
        x = self.unary1(s_feats)
        x = self.act(self.norm(self.conv(q_points, s_points, x, idx, correlation)))
        x = self.unary2(x)
        short = max_pool(s_feats, idx) if self.strided else s_feats
        return self.act(x + self.shortcut(short))


class KPConvFPN(nn.Module):
    """KPConv-FPN backbone: encoder over all stages, decoder up to stage 1 (the first
    downsampled layer). Stage ``l`` has ``init_dim * 2**(l+1)`` channels, radius
    ``init_radius * 2**l`` and sigma ``init_sigma * 2**l``."""

    def __init__(
        self,
        input_dim: int = 1,
        init_dim: int = 64,
        output_dim: int = 256,
        kernel_size: int = 15,
        *,
        init_radius: float,
        init_sigma: float,
        group_norm: int = 8,
        num_stages: int = 4,
    ) -> None:
        super().__init__()
        if num_stages < 2:
            raise ValueError(f"KPConvFPN needs num_stages >= 2, got {num_stages}")
        self.input_dim, self.output_dim, self.num_stages = input_dim, output_dim, num_stages
        dims = [init_dim * 2 ** (level + 1) for level in range(num_stages)]
        self.stage_dims = dims
        gn, k = group_norm, kernel_size
        self.encoder = nn.ModuleList()
        for level in range(num_stages):
            r, s = init_radius * 2**level, init_sigma * 2**level
            if level == 0:
                blocks: list[nn.Module] = [
                    ConvBlock(input_dim, init_dim, k, r, s, gn),
                    ResidualBlock(init_dim, dims[0], k, r, s, gn),
                ]
            else:
                prev = dims[level - 1]
                blocks = [
                    ResidualBlock(prev, prev, k, r / 2, s / 2, gn, strided=True),
                    ResidualBlock(prev, dims[level], k, r, s, gn),
                    ResidualBlock(dims[level], dims[level], k, r, s, gn),
                ]
            self.encoder.append(nn.ModuleList(blocks))
        # decoder[i] merges stage (num_stages - 1 - i) into stage (num_stages - 2 - i), down to 1.
        self.decoder = nn.ModuleList()
        for level in range(num_stages - 2, 0, -1):
            in_dim = dims[level + 1] + dims[level]  # upsampled features + skip connection
            if level == 1:
                self.decoder.append(nn.Linear(in_dim, output_dim))
            else:
                self.decoder.append(UnaryBlock(in_dim, dims[level], gn))
        self.head: nn.Module = nn.Linear(dims[1], output_dim) if num_stages == 2 else nn.Identity()

    def forward(self, feats: torch.Tensor, pyramid: Pyramid) -> BackboneOutput:
        """Dense (stage 1) and sparse (last stage) points and features of one cloud."""
        L = self.num_stages
        if len(pyramid.points) != L or len(pyramid.neighbors) != L:
            raise ValueError(f"pyramid must have {L} stages, got {len(pyramid.points)}")
        if len(pyramid.subsampling) != L - 1 or len(pyramid.upsampling) < L - 1:
            raise ValueError(f"pyramid needs {L - 1} subsampling and upsampling lists")
        n0 = pyramid.points[0].shape[0]
        if feats.ndim != 2 or feats.shape != (n0, self.input_dim):
            raise ValueError(f"feats must be ({n0}, {self.input_dim}), got {tuple(feats.shape)}")
        pts = [p.to(feats.dtype) for p in pyramid.points]
        skips: list[torch.Tensor] = []
        x = feats
        for level, blocks in enumerate(self.encoder):
            p, nb = pts[level], pyramid.neighbors[level]
            # the stage's own correlations
            shared: list[tuple[KPConv, list[torch.Tensor] | KernelCorrelation]] = []
            for j, block in enumerate(cast(nn.ModuleList, blocks)):
                if level > 0 and j == 0:
                    x = block(p, pts[level - 1], x, pyramid.subsampling[level - 1])
                    continue
                conv = cast(KPConv, block.conv)
                fused = conv.fusable(x)
                corr = next(
                    (
                        c
                        for other, c in shared
                        if _same_kernel(conv, other) and isinstance(c, KernelCorrelation) == fused
                    ),
                    None,
                )
                if corr is None:
                    corr = (
                        conv.sparse_correlation(p, p, nb) if fused else conv.correlation(p, p, nb)
                    )
                    shared.append((conv, corr))
                x = block(p, p, x, nb, correlation=corr)
            skips.append(x)
        sparse = x
        for i, block in enumerate(self.decoder):
            level = L - 2 - i
            up = _gather(x, pyramid.upsampling[level][:, :1]).squeeze(1)  # nearest upsampling
            x = block(torch.cat([up, skips[level]], dim=1))
        dense = self.head(x) if L == 2 else x
        return BackboneOutput(
            dense_points=pts[1], dense_feats=dense, sparse_points=pts[-1], sparse_feats=sparse
        )
