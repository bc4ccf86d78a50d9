"""KPConv-FPN backbone: grid pyramid, kernel point convolution and the FPN's output contract."""

from __future__ import annotations

import itertools

import numpy as np
import pytest
import torch

from gmld_logs.model.interfaces import BackboneOutput, Pyramid
from gmld_logs.model.kpconv import KPConv, KPConvFPN, kernel_points
from gmld_logs.model.pyramid import (
    build_pyramid,
    calibrate_neighbor_limits,
    grid_subsample,
    radius_neighbors,
)

VOXEL = 0.25  # a power of two: translations by whole coarse voxels are exact in float
STAGES = 4


def _scene(seed: int = 0, n: int = 4000) -> np.ndarray:
    """A ground plane, two walls and a box, voxelised at VOXEL, on a 1/1024 m grid."""
    rng = np.random.default_rng(seed)
    k = n // 4
    ground = np.c_[rng.uniform(-10, 10, (k, 2)), rng.normal(0, 0.02, k)]
    wall_a = np.c_[rng.uniform(-10, 10, k), np.full(k, 6.0), rng.uniform(0, 4, k)]
    wall_b = np.c_[np.full(k, -7.0), rng.uniform(-10, 10, k), rng.uniform(0, 3, k)]
    box = rng.uniform([1, 1, 0], [3, 2.5, 1.5], (k, 3))
    pts = np.round(np.vstack([ground, wall_a, wall_b, box]) * 1024) / 1024
    return grid_subsample(pts, VOXEL)


@pytest.fixture(scope="module")
def cloud() -> np.ndarray:
    return _scene()


@pytest.fixture(scope="module")
def limits(cloud: np.ndarray) -> list[int]:
    return calibrate_neighbor_limits([cloud], voxel=VOXEL, num_stages=STAGES)


@pytest.fixture(scope="module")
def pyramid(cloud: np.ndarray, limits: list[int]) -> Pyramid:
    return build_pyramid(cloud, voxel=VOXEL, num_stages=STAGES, neighbor_limits=limits)


def _model(init_dim: int = 8) -> KPConvFPN:
    torch.manual_seed(0)
    return KPConvFPN(
        1,
        init_dim,
        32,
        15,
        init_radius=4.25 * VOXEL,
        init_sigma=2.0 * VOXEL,
        group_norm=4,
        num_stages=STAGES,
    )


def test_grid_subsample_is_the_per_voxel_mean() -> None:
    rng = np.random.default_rng(1)
    pts = rng.uniform(-1, 1, (60, 3))
    got = grid_subsample(pts, 0.5)
    keys = np.floor(pts / 0.5).astype(int)
    expect = {tuple(k): pts[(keys == k).all(1)].mean(0) for k in np.unique(keys, axis=0)}
    assert len(got) == len(expect)
    for p in got:
        ref = expect[tuple(np.floor(p / 0.5).astype(int))]
        np.testing.assert_allclose(p, ref, atol=1e-6)


def test_radius_neighbors_nearest_first_within_radius_padded() -> None:
    rng = np.random.default_rng(2)
    sup, qry = rng.uniform(0, 4, (500, 3)), rng.uniform(0, 4, (50, 3))
    idx = radius_neighbors(qry, sup, 0.6, 12)
    assert idx.shape == (50, 12) and idx.dtype == np.int64
    assert idx.min() >= 0 and idx.max() <= len(sup)
    d = np.linalg.norm(sup[None] - qry[:, None], axis=2)  # (50, 500)
    for i in range(len(qry)):
        valid = idx[i][idx[i] < len(sup)]
        assert np.all(idx[i][len(valid) :] == len(sup))  # padding only at the end
        dist = d[i, valid]
        assert np.all(np.diff(dist) >= -1e-12) and np.all(dist <= 0.6 + 1e-6)
        inside = np.sort(d[i][d[i] <= 0.6])
        np.testing.assert_allclose(dist, inside[:12])  # the nearest ones are kept


def test_pyramid_structure(pyramid: Pyramid, limits: list[int]) -> None:
    sizes = [len(p) for p in pyramid.points]
    assert all(a > b for a, b in itertools.pairwise(sizes))
    assert len(pyramid.neighbors) == STAGES
    assert len(pyramid.subsampling) == len(pyramid.upsampling) == STAGES - 1
    for level in range(STAGES):
        pts = pyramid.points[level]
        nb = pyramid.neighbors[level]
        assert pts.dtype == torch.float32 and nb.dtype == torch.int64
        assert nb.shape == (sizes[level], limits[level])
        assert int(nb.min()) >= 0 and int(nb.max()) <= sizes[level]
        assert torch.equal(nb[:, 0], torch.arange(sizes[level]))  # self first
        radius = 4.25 * VOXEL * 2**level
        valid = nb < sizes[level]
        padded = torch.cat([pts, torch.full((1, 3), 1e9)])
        d = (padded[nb] - pts[:, None]).norm(dim=2)
        assert bool((d[valid] <= radius * (1 + 1e-5)).all())
        if level + 1 < STAGES:
            sub, up = pyramid.subsampling[level], pyramid.upsampling[level]
            assert sub.shape == (sizes[level + 1], limits[level])
            assert int(sub.max()) <= sizes[level] and bool((sub[:, 0] < sizes[level]).all())
            assert up.shape[0] == sizes[level]
            assert bool((up[:, 0] < sizes[level + 1]).all())  # every point has a parent
            assert int(up.max()) <= sizes[level + 1]


def test_kernel_points_are_fixed_and_in_the_ball() -> None:
    k = kernel_points(15, 2.0)
    assert k.shape == (15, 3)
    assert torch.equal(k, kernel_points(15, 2.0))
    assert float(k[0].norm()) == 0.0 and float(k.norm(dim=1).max()) <= 2.0
    d = torch.cdist(k[1:], k[1:]) + 10 * torch.eye(14)
    assert float(d.min()) > 0.5  # well spread


def _kpconv_inputs(pyramid: Pyramid) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    pts = pyramid.points[0]
    torch.manual_seed(3)
    return pts, torch.randn(len(pts), 6), pyramid.neighbors[0]


def test_kpconv_shape_and_gradients(pyramid: Pyramid) -> None:
    pts, feats, nb = _kpconv_inputs(pyramid)
    conv = KPConv(6, 10, 15, radius=4.25 * VOXEL, sigma=2.0 * VOXEL)
    conv.chunk_elements = 15 * nb.shape[1] * 97  # several chunks
    feats.requires_grad_(True)
    out = conv(pts, pts, feats, nb)
    assert out.shape == (len(pts), 10) and out.dtype == torch.float32
    out.square().mean().backward()
    assert conv.weights.grad is not None and float(conv.weights.grad.abs().sum()) > 0
    assert feats.grad is not None and float(feats.grad.abs().sum()) > 0
    whole = KPConv(6, 10, 15, radius=4.25 * VOXEL, sigma=2.0 * VOXEL)
    whole.load_state_dict(conv.state_dict())
    torch.testing.assert_close(whole(pts, pts, feats, nb), out)  # chunking changes nothing


def test_kpconv_shared_correlation_gives_the_same_features(pyramid: Pyramid) -> None:
    pts, feats, nb = _kpconv_inputs(pyramid)
    a = KPConv(6, 10, 15, radius=4.25 * VOXEL, sigma=2.0 * VOXEL)
    b = KPConv(6, 10, 15, radius=4.25 * VOXEL, sigma=2.0 * VOXEL)  # other weights, same kernel
    a.chunk_elements = b.chunk_elements = 15 * nb.shape[1] * 97
    corr = a.correlation(pts, pts, nb)
    assert len(corr) > 1 and not any(c.requires_grad for c in corr)
    assert torch.equal(a(pts, pts, feats, nb, corr), a(pts, pts, feats, nb))
    assert torch.equal(b(pts, pts, feats, nb, corr), b(pts, pts, feats, nb))
    with pytest.raises(ValueError, match="chunks"):
        a(pts, pts, feats, nb, corr[:-1])


def test_kpconv_padding_contributes_nothing(pyramid: Pyramid) -> None:
    pts, feats, nb = _kpconv_inputs(pyramid)
    conv = KPConv(6, 10, 15, radius=4.25 * VOXEL, sigma=2.0 * VOXEL)
    wider = torch.cat([nb, torch.full((len(nb), 7), len(pts))], dim=1)
    torch.testing.assert_close(conv(pts, pts, feats, wider), conv(pts, pts, feats, nb))
    lonely = torch.full((3, 5), len(pts))  # no neighbour at all: zero output
    with torch.no_grad():
        assert float(conv(pts[:3], pts, feats, lonely).abs().max()) == 0.0


def test_kpconv_rejects_bad_shapes(pyramid: Pyramid) -> None:
    pts, feats, nb = _kpconv_inputs(pyramid)
    conv = KPConv(6, 10, 15, radius=1.0, sigma=0.5)
    with pytest.raises(ValueError, match="support_feats"):
        conv(pts, pts, feats[:, :5], nb)
    with pytest.raises(ValueError, match="neighbor_idx"):
        conv(pts, pts, feats, nb[:-1])
    with pytest.raises(ValueError, match="query_points"):
        conv(pts[:, :2], pts, feats, nb)


def test_fpn_output_contract(pyramid: Pyramid) -> None:
    model = _model()
    feats = torch.ones(len(pyramid.points[0]), 1)
    out = model(feats, pyramid)
    assert isinstance(out, BackboneOutput)
    n1, nl = len(pyramid.points[1]), len(pyramid.points[-1])
    assert out.dense_feats.shape == (n1, 32) and out.dense_feats.dtype == torch.float32
    assert out.sparse_feats.shape == (nl, 8 * 2**STAGES)
    assert torch.equal(out.dense_points, pyramid.points[1])
    assert torch.equal(out.sparse_points, pyramid.points[-1])
    assert bool(torch.isfinite(out.dense_feats).all() & torch.isfinite(out.sparse_feats).all())
    (out.dense_feats.mean() + out.sparse_feats.mean()).backward()
    assert all(p.grad is not None for p in model.parameters())
    with pytest.raises(ValueError, match="feats"):
        model(torch.ones(len(feats) - 1, 1), pyramid)


def test_fpn_translation_invariance(cloud: np.ndarray) -> None:
    shift = np.array([8.0, -16.0, 4.0], np.float32)  # whole multiples of the coarsest voxel (2 m)
    # No truncation, so that ties in distance cannot pick different neighbours.
    lim = calibrate_neighbor_limits([cloud], voxel=VOXEL, num_stages=STAGES, quantile=1.0)
    a = build_pyramid(cloud, voxel=VOXEL, num_stages=STAGES, neighbor_limits=lim)
    b = build_pyramid(cloud + shift, voxel=VOXEL, num_stages=STAGES, neighbor_limits=lim)
    assert [len(p) for p in a.points] == [len(p) for p in b.points]
    model = _model().eval()
    feats = torch.ones(len(cloud), 1)
    with torch.no_grad():
        out_a, out_b = model(feats, a), model(feats, b)
    torch.testing.assert_close(out_b.dense_points, out_a.dense_points + torch.from_numpy(shift))
    torch.testing.assert_close(out_a.dense_feats, out_b.dense_feats, atol=1e-4, rtol=1e-4)
    torch.testing.assert_close(out_a.sparse_feats, out_b.sparse_feats, atol=1e-4, rtol=1e-4)


def test_calibrate_neighbor_limits(cloud: np.ndarray) -> None:
    lo = calibrate_neighbor_limits([cloud], voxel=VOXEL, num_stages=STAGES, quantile=0.5)
    hi = calibrate_neighbor_limits([cloud], voxel=VOXEL, num_stages=STAGES, quantile=0.8)
    assert len(hi) == STAGES and all(isinstance(v, int) and v >= 1 for v in hi)
    assert all(a <= b for a, b in zip(lo, hi, strict=True))
