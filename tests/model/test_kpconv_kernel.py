"""The fused CPU kernels of KPConv and the column-sum GroupNorm against the operators they
replace."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from gmld_logs.model.interfaces import Pyramid
from gmld_logs.model.kpconv import GroupNorm, KPConv, KPConvFPN
from gmld_logs.model.kpconv_kernel import kernel_correlation, kernel_sums
from gmld_logs.model.pyramid import build_pyramid, calibrate_neighbor_limits, grid_subsample

VOXEL = 0.25


@pytest.fixture(scope="module")
def pyramid() -> Pyramid:
    rng = np.random.default_rng(4)
    ground = np.c_[rng.uniform(-8, 8, (2000, 2)), rng.normal(0, 0.02, 2000)]
    wall = np.c_[rng.uniform(-8, 8, 1000), np.full(1000, 5.0), rng.uniform(0, 3, 1000)]
    cloud = grid_subsample(np.vstack([ground, wall]), VOXEL)
    limits = calibrate_neighbor_limits([cloud], voxel=VOXEL, num_stages=4)
    return build_pyramid(cloud, voxel=VOXEL, num_stages=4, neighbor_limits=limits)


def _torch_twin(fused: KPConv) -> KPConv:
    torch_ops = KPConv(
        fused.in_channels,
        fused.out_channels,
        fused.kernel_size,
        radius=fused.radius,
        sigma=fused.sigma,
        bias=fused.bias is not None,
    )
    torch_ops.load_state_dict(fused.state_dict())
    torch_ops.fused = False
    return torch_ops


@pytest.mark.parametrize(("c_in", "c_out", "bias"), [(1, 16, False), (7, 5, True)])
def test_fused_kpconv_matches_the_torch_operators(
    pyramid: Pyramid, c_in: int, c_out: int, bias: bool
) -> None:
    torch.manual_seed(1)
    conv = KPConv(c_in, c_out, 15, radius=4.25 * VOXEL, sigma=2.0 * VOXEL, bias=bias)
    if bias:
        torch.nn.init.normal_(conv.bias)  # type: ignore[arg-type]
    twin = _torch_twin(conv)
    pts, sub = pyramid.points[0], pyramid.points[1]
    feats = torch.randn(len(pts), c_in)
    with torch.no_grad():
        assert conv.fusable(feats) and not twin.fusable(feats)
        for q, idx in ((pts, pyramid.neighbors[0]), (sub, pyramid.subsampling[0])):
            got, want = conv(q, pts, feats, idx), twin(q, pts, feats, idx)
            assert got.shape == want.shape == (len(q), c_out)
            torch.testing.assert_close(got, want, atol=1e-5, rtol=1e-5)
            shared = conv.sparse_correlation(q, pts, idx)
            assert torch.equal(conv(q, pts, feats, idx, shared), got)


def test_fused_kpconv_is_for_no_grad_float32_cpu_only(pyramid: Pyramid) -> None:
    conv = KPConv(3, 4, 15, radius=1.0, sigma=0.5)
    feats = torch.randn(len(pyramid.points[0]), 3)
    assert not conv.fusable(feats)  # gradients on: the torch operators
    with torch.no_grad():
        assert not conv.fusable(feats.double())
        assert conv.fusable(feats)
        leaf = feats.clone().requires_grad_(True)  # a leaf that asks for gradients: no matter
        torch.testing.assert_close(
            conv(pyramid.points[0], pyramid.points[0], leaf, pyramid.neighbors[0]),
            conv(pyramid.points[0], pyramid.points[0], feats, pyramid.neighbors[0]),
        )


def test_kernel_sums_skip_padding_and_far_kernel_points() -> None:
    kernel = np.array([[0, 0, 0], [1, 0, 0]], np.float32)
    support = np.array([[0.1, 0, 0], [0.9, 0, 0], [5, 5, 5]], np.float32)
    feats = np.array([[1.0], [10.0], [100.0]], np.float32)
    query = np.zeros((2, 3), np.float32)
    idx = np.array([[0, 1, 2, 3], [3, 3, 3, 3]])  # 3: padding
    corr = kernel_correlation(query, support, idx, kernel, 0.5)
    assert corr.start.tolist() == [0, 2, 2]  # (0, centre) and (1, x-kernel point) only
    sums = kernel_sums(corr, feats)
    np.testing.assert_allclose(sums[0, :, 0], [0.8 * 1.0, 0.8 * 10.0], rtol=1e-6)
    assert not sums[1].any()
    with pytest.raises(ValueError, match="support points"):
        kernel_sums(corr, feats[:2])


def test_fpn_fused_matches_torch_operators(pyramid: Pyramid) -> None:
    torch.manual_seed(0)
    model = KPConvFPN(
        1, 8, 32, 15, init_radius=4.25 * VOXEL, init_sigma=2.0 * VOXEL, group_norm=4, num_stages=4
    ).eval()
    feats = torch.ones(len(pyramid.points[0]), 1)
    with torch.no_grad():
        got = model(feats, pyramid)
        KPConv.fused = False
        try:
            want = model(feats, pyramid)
        finally:
            KPConv.fused = True
    torch.testing.assert_close(got.dense_feats, want.dense_feats, atol=1e-4, rtol=1e-4)
    torch.testing.assert_close(got.sparse_feats, want.sparse_feats, atol=1e-4, rtol=1e-4)


@pytest.mark.parametrize(("n", "groups", "channels"), [(500, 8, 32), (3, 8, 8), (200, 4, 64)])
def test_group_norm_matches_torch_group_norm(n: int, groups: int, channels: int) -> None:
    torch.manual_seed(n)
    ours = GroupNorm(groups, channels)
    torch.nn.init.uniform_(ours.weight, 0.5, 2.0)
    torch.nn.init.normal_(ours.bias)
    ref = torch.nn.GroupNorm(ours.groups, channels)
    ref.load_state_dict(ours.state_dict())
    x = (torch.randn(n, channels) * 3 + 5).requires_grad_()
    got, want = ours(x), ref(x.T[None]).squeeze(0).T
    torch.testing.assert_close(got, want, atol=1e-5, rtol=1e-5)
    (g_got,) = torch.autograd.grad(got.square().sum(), x)
    (g_want,) = torch.autograd.grad(want.square().sum(), x)
    torch.testing.assert_close(g_got, g_want, atol=1e-4, rtol=1e-4)
