"""Keypoint-aware downsampling and the plane-based geometric transformer (synthetic inputs)."""

from __future__ import annotations

import math

import pytest
import torch

from gmld_logs.model import transformer
from gmld_logs.model.interfaces import BackboneOutput
from gmld_logs.model.keypoints import KeypointDownsampling, knn
from gmld_logs.model.transformer import (
    GeometricEmbedding,
    GeometricSelfAttention,
    PlaneTransformer,
    _mahalanobis_planes,
    _sinusoid_into,
    _triplet_angles,
    keypoint_geometry,
    mahalanobis_sq,
    sinusoidal_embedding,
)

CD, CS, C = 8, 12, 16


def backbone_output(nd: int = 400, ns: int = 30, seed: int = 0) -> BackboneOutput:
    g = torch.Generator().manual_seed(seed)
    dense = torch.rand(nd, 3, generator=g) * 10
    sparse = dense[torch.randperm(nd, generator=g)[:ns]] + 0.1 * torch.randn(ns, 3, generator=g)
    return BackboneOutput(
        dense, torch.randn(nd, CD, generator=g), sparse, torch.randn(ns, CS, generator=g)
    )


def plane_points(n_side: int = 30, spacing: float = 0.3, z: float = 2.0) -> torch.Tensor:
    """A grid on the plane z = ``z``, centred on (0, 0)."""
    r = (torch.arange(n_side, dtype=torch.float32) - (n_side - 1) / 2) * spacing
    x, y = torch.meshgrid(r, r, indexing="ij")
    return torch.stack([x.flatten(), y.flatten(), torch.full((n_side * n_side,), z)], dim=1)


def random_rotation(seed: int) -> torch.Tensor:
    q, r = torch.linalg.qr(torch.randn(3, 3, generator=torch.Generator().manual_seed(seed)))
    q = q * torch.sign(torch.diagonal(r))
    if torch.det(q) < 0:
        q[:, 0] = -q[:, 0]
    return q


def geometry_inputs(ns: int = 40, seed: int = 0) -> tuple[torch.Tensor, ...]:
    g = torch.Generator().manual_seed(seed)
    dense = torch.rand(2000, 3, generator=g) * torch.tensor([20.0, 20.0, 3.0])
    kp = dense[:ns] + 0.05 * torch.randn(ns, 3, generator=g)
    cov, nrm = keypoint_geometry(kp, dense)
    return dense, kp, cov, nrm


# --- keypoint-aware downsampling ------------------------------------------------------------


def test_knn_matches_brute_force() -> None:
    q, s = torch.rand(50, 3), torch.rand(300, 3)
    d_ref, i_ref = torch.cdist(q, s).topk(7, largest=False)
    for backend in ("torch", "kdtree", "auto"):
        d, i = knn(q, s, 7, chunk=16, backend=backend)
        assert torch.equal(i, i_ref), backend
        assert torch.allclose(d, d_ref, atol=1e-4), backend
    with pytest.raises(ValueError):
        knn(q, s, 301)


def test_keypoint_shapes_and_convex_weights() -> None:
    out = backbone_output()
    m = KeypointDownsampling(CD, CS, C, k=16).eval()
    kp = m(out)
    assert kp.points.shape == (30, 3)
    assert kp.feats.shape == (30, C)
    assert kp.weights.shape == (30, 16)
    assert (kp.weights >= 0).all()
    assert torch.allclose(kp.weights.sum(dim=1), torch.ones(30))
    nb = out.dense_points[m.neighbours(out.sparse_points, out.dense_points)]  # (Ns, k, 3)
    assert torch.allclose((kp.weights[..., None] * nb).sum(1), kp.points, atol=1e-5)
    assert (kp.points >= nb.min(dim=1).values - 1e-5).all()
    assert (kp.points <= nb.max(dim=1).values + 1e-5).all()


def test_keypoint_input_checks() -> None:
    out = backbone_output()
    m = KeypointDownsampling(CD + 1, CS, C, k=16)
    with pytest.raises(ValueError, match="dense_feats"):
        m(out)
    bad = BackboneOutput(
        out.dense_points[:, :2], out.dense_feats, out.sparse_points, out.sparse_feats
    )
    with pytest.raises(ValueError, match="points"):
        KeypointDownsampling(CD, CS, C, k=16)(bad)


def test_keypoint_small_dense_cloud_clamps_k() -> None:
    out = backbone_output(nd=10, ns=5)
    kp = KeypointDownsampling(CD, CS, C, k=64).train()(out)
    assert kp.weights.shape == (5, 10)


def test_random_dilation_train_vs_eval() -> None:
    out = backbone_output()
    m = KeypointDownsampling(CD, CS, C, k=16, dilation=2)
    m.train()
    a = m.neighbours(out.sparse_points, out.dense_points, torch.Generator().manual_seed(1))
    b = m.neighbours(out.sparse_points, out.dense_points, torch.Generator().manual_seed(2))
    a2 = m.neighbours(out.sparse_points, out.dense_points, torch.Generator().manual_seed(1))
    assert not torch.equal(a.sort(1).values, b.sort(1).values)
    assert torch.equal(a, a2)
    # the picks are among the 2k nearest
    _, near = knn(out.sparse_points, out.dense_points, 32)
    assert all(set(a[i].tolist()) <= set(near[i].tolist()) for i in range(len(a)))
    assert not torch.allclose(m(out).points, m(out).points)
    m.eval()
    assert torch.equal(m(out).points, m(out).points)
    assert torch.equal(
        m.neighbours(out.sparse_points, out.dense_points).sort(1).values,
        near[:, :16].sort(1).values,
    )


def test_keypoint_gradients_reach_all_parameters() -> None:
    out = backbone_output()
    m = KeypointDownsampling(CD, CS, C, k=16).train()
    kp = m(out)
    (kp.feats.square().sum() + kp.points.square().sum()).backward()
    for name, p in m.named_parameters():
        assert p.grad is not None and p.grad.abs().sum() > 0, name


def test_keypoint_ablation() -> None:
    out = backbone_output()
    full = KeypointDownsampling(CD, CS, C, k=16)
    off = KeypointDownsampling(CD, CS, C, k=16, enabled=False)
    names_full = {n.split(".")[0] for n, _ in full.named_parameters()}
    names_off = {n.split(".")[0] for n, _ in off.named_parameters()}
    assert names_full == {"weight_mlp", "logit_mlp", "feat_mlp"}
    assert names_off == {"feat_mlp"}
    kp = off(out)
    assert torch.equal(kp.points, out.sparse_points)
    assert kp.feats.shape == (30, C)
    assert kp.weights.shape == (30, 0)
    kp.feats.sum().backward()
    assert all(p.grad is not None for p in off.parameters())


# --- geometry ------------------------------------------------------------------------------


def test_plane_normals_point_to_sensor() -> None:
    dense = plane_points(z=2.0)
    kp = dense[::37] + torch.tensor([0.01, -0.02, 0.0])
    cov, nrm = keypoint_geometry(kp, dense, k=20)
    assert cov.shape == (len(kp), 3, 3)
    assert torch.allclose(cov, cov.transpose(1, 2))
    assert (nrm[:, 2].abs() > 0.99).all()
    assert (nrm[:, 2] < 0).all()  # the sensor (origin) is below the plane z = 2
    _, nrm_up = keypoint_geometry(kp, dense, sensor_origin=(0.0, 0.0, 5.0))
    assert (nrm_up[:, 2] > 0.99).all()
    # a tilted plane through a rotation
    rot = random_rotation(3)
    _, nrm_rot = keypoint_geometry(kp @ rot.T, dense @ rot.T)
    assert ((nrm_rot @ rot[:, 2]).abs() > 0.99).all()
    assert ((nrm_rot * (0 - kp @ rot.T)).sum(1) >= 0).all()


def test_mahalanobis_along_normal_is_larger() -> None:
    dense = plane_points(n_side=40, z=0.0)
    kp = torch.tensor([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    cov, _ = keypoint_geometry(kp[:1], dense)
    cov = cov.expand(3, 3, 3)
    d = mahalanobis_sq(kp, kp, cov, cov)
    assert d.shape == (3, 3)
    assert torch.allclose(torch.diagonal(d), torch.zeros(3))
    assert torch.allclose(d, d.T)
    assert d[0, 2] > 100 * d[0, 1]
    # the closed form matches an explicit inverse
    a = torch.rand(5, 3, 3)
    s = a @ a.transpose(1, 2)
    p = torch.randn(5, 3)
    ref = torch.stack(
        [
            torch.stack(
                [
                    (p[i] - p[j])
                    @ torch.linalg.inv(s[i] + s[j] + 1e-3 * torch.eye(3))
                    @ (p[i] - p[j])
                    for j in range(5)
                ]
            )
            for i in range(5)
        ]
    )
    assert torch.allclose(mahalanobis_sq(p, p, s, s), ref, rtol=1e-3, atol=1e-4)


def test_sinusoidal_embedding_values() -> None:
    x = torch.tensor([0.0, 1.0, 2.5])
    e = sinusoidal_embedding(x, 4, beta=2.0)
    assert e.shape == (3, 4)
    for i, v in enumerate(x.tolist()):
        expect = [math.sin(2 * v), math.cos(2 * v), math.sin(2 * v / 100), math.cos(2 * v / 100)]
        assert torch.allclose(e[i], torch.tensor(expect), atol=1e-6)
    assert sinusoidal_embedding(torch.zeros(2, 5), 6, 1.0).shape == (2, 5, 6)
    with pytest.raises(ValueError):
        sinusoidal_embedding(x, 5, 1.0)
    y = torch.rand(7, 9) * 100
    out = torch.empty(7, 9, 16)
    _sinusoid_into(out, y, 0.3)
    assert torch.allclose(out, sinusoidal_embedding(y, 16, 0.3), atol=1e-4)


# --- geometric embedding and transformer -----------------------------------------------------


def test_embedding_shapes_and_ablation() -> None:
    _, kp, cov, nrm = geometry_inputs()
    full = GeometricEmbedding(16, chunk_pairs=100)
    e = full(kp, cov, nrm)
    assert e.shape == (40, 40, 16)
    # chunking does not change the result
    whole = GeometricEmbedding(16, chunk_pairs=1 << 20)
    whole.load_state_dict(full.state_dict())
    assert torch.allclose(whole(kp, cov, nrm), e, atol=1e-5)
    no_plane = GeometricEmbedding(16, use_plane=False)
    assert {n for n, _ in full.named_parameters()} - {
        n for n, _ in no_plane.named_parameters()
    } == {"proj_m.weight", "proj_m.bias", "proj_n.weight", "proj_n.bias"}
    e2 = no_plane(kp)
    assert e2.shape == (40, 40, 16)
    # without plane terms the embedding ignores the covariances and normals
    assert torch.equal(no_plane(kp, cov * 2, -nrm), e2)
    assert not torch.allclose(full(kp, cov * 2, nrm), e)
    with pytest.raises(ValueError):
        full(kp)


def test_embedding_rigid_motion_invariance() -> None:
    dense, kp, cov, nrm = geometry_inputs(seed=4)
    rot, t = random_rotation(5), torch.tensor([3.0, -7.0, 1.5])
    dense2, kp2 = dense @ rot.T + t, kp @ rot.T + t
    cov2, nrm2 = keypoint_geometry(kp2, dense2)  # normals face the same (moved) sensor origin
    assert torch.allclose(cov2, rot @ cov @ rot.T, atol=1e-4)
    emb = GeometricEmbedding(16, sin_dim=16)
    with torch.no_grad():
        e1, e2 = emb(kp, cov, nrm), emb(kp2, cov2, nrm2)
    assert (e1 - e2).abs().max() < 5e-3 * e1.abs().max()


def test_embedding_sign_invariant_in_normals() -> None:
    _, kp, cov, nrm = geometry_inputs()
    emb = GeometricEmbedding(8)
    flip = torch.where(torch.rand(40, 1) > 0.5, -nrm, nrm)
    assert torch.allclose(emb(kp, cov, nrm), emb(kp, cov, flip), atol=1e-5)


def test_attention_bias_free_embedding_projection_matches_definition() -> None:
    torch.manual_seed(0)
    att = GeometricSelfAttention(16, heads=2, embed_dim=8)
    x, e = torch.randn(5, 16), torch.randn(5, 5, 8)
    q, k, v = att.q(x).view(5, 2, 8), att.k(x).view(5, 2, 8), att.v(x).view(5, 2, 8)
    ke = k[None] + att.w_e(e).view(5, 5, 2, 8)  # (i, j, h, d): k_j + W_E e_ij
    logits = torch.einsum("ihd,ijhd->hij", q, ke) / math.sqrt(8)
    o = torch.einsum("hij,jhd->ihd", logits.softmax(-1), v).reshape(5, 16)
    y = att.norm1(x + att.out(o))
    ref = att.norm2(y + att.ffn(y))
    assert torch.allclose(att(x, e), ref, atol=1e-5)


def test_transformer_shapes_gradients_and_permutation_equivariance() -> None:
    _, kp, cov, nrm = geometry_inputs(ns=50)
    feats = torch.randn(50, 24)
    m = PlaneTransformer(dim=32, heads=4, layers=3, in_dim=24, embed_dim=16)
    y = m(kp, feats, cov, nrm)
    assert y.shape == (50, 32)
    y.square().sum().backward()
    for name, p in m.named_parameters():
        assert p.grad is not None and p.grad.abs().sum() > 0, name
    perm = torch.randperm(50)
    with torch.no_grad():
        y = m(kp, feats, cov, nrm)
        yp = m(kp[perm], feats[perm], cov[perm], nrm[perm])
    assert torch.allclose(yp, y[perm], atol=1e-4)


def test_transformer_ablation_and_geometry_dependence() -> None:
    _, kp, cov, nrm = geometry_inputs(ns=30)
    feats = torch.randn(30, 32)
    full = PlaneTransformer(dim=32, heads=2, layers=2, embed_dim=8).eval()
    off = PlaneTransformer(dim=32, heads=2, layers=2, embed_dim=8, use_plane=False).eval()
    assert sum(p.numel() for p in full.parameters()) > sum(p.numel() for p in off.parameters())
    with torch.no_grad():
        base = full(kp, feats, cov, nrm)
        assert not torch.allclose(
            full(kp + torch.tensor([0.0, 0.0, 0.5]) * torch.rand(30, 1), feats, cov, nrm), base
        )
        assert off(kp, feats, None, None).shape == (30, 32)


# --- lookup tables, chunk buffers and blocked attention ------------------------------------


def _exact_twin(emb: GeometricEmbedding) -> GeometricEmbedding:
    twin = GeometricEmbedding(
        emb.dim, sin_dim=emb.sin_dim, use_plane=emb.use_plane, lookup_table=False
    )
    twin.load_state_dict(emb.state_dict())
    return twin


@pytest.mark.parametrize("fused", [True, False])
@pytest.mark.parametrize("use_plane", [True, False])
@pytest.mark.parametrize("table_size", [1 << 16, 64])
def test_lookup_embedding_matches_exact_within_bound(
    use_plane: bool, table_size: int, fused: bool
) -> None:
    torch.manual_seed(1)
    _, kp, cov, nrm = geometry_inputs(ns=60, seed=2)
    # a few far keypoints off the plane of the others: long distances, large Mahalanobis ones
    kp = torch.cat([kp, torch.tensor([[60.0, -5.0, 8.0], [-30.0, 40.0, -6.0]])])
    cov = torch.cat([cov, cov[:2]])
    nrm = torch.cat([nrm, nrm[:2]])
    lut = GeometricEmbedding(
        32, sin_dim=16, use_plane=use_plane, table_size=table_size, fused=fused
    )
    assert lut.lookup_table  # the default
    exact = _exact_twin(lut)
    with torch.no_grad():
        e_lut, e_exact = lut(kp, cov, nrm), exact(kp, cov, nrm)
    scale = float(e_exact.abs().max())
    bound = lut.table_error_bound()
    assert bound <= 1e-3 * scale  # at the default betas and table step
    err = float((e_lut - e_exact).abs().max())
    assert err <= bound + 1e-5 * scale
    assert err > 0  # the tables were used


def test_lookup_tail_is_exact() -> None:
    """Values past a 2-row distance table are computed exactly: same as the exact path up to the
    (then tiny) interpolation error of the angle terms."""
    _, kp, cov, nrm = geometry_inputs(ns=30)
    lut = GeometricEmbedding(16, sin_dim=16, table_size=2, table_step=0.001)
    with torch.no_grad():
        e_lut, e_exact = lut(kp, cov, nrm), _exact_twin(lut)(kp, cov, nrm)
    assert float((e_lut - e_exact).abs().max()) < 1e-4


@pytest.mark.parametrize("lookup_table", [True, False])
@pytest.mark.parametrize("use_checkpoint", [True, False])
def test_embedding_gradients_reach_projections(lookup_table: bool, use_checkpoint: bool) -> None:
    torch.manual_seed(0)
    _, kp, cov, nrm = geometry_inputs(ns=40)
    emb = GeometricEmbedding(
        16, sin_dim=16, chunk_pairs=300, lookup_table=lookup_table, use_checkpoint=use_checkpoint
    )
    upstream = torch.randn(40, 40, 16, generator=torch.Generator().manual_seed(3))
    (emb(kp, cov, nrm) * upstream).sum().backward()
    grads = {}
    for name, p in emb.named_parameters():
        assert p.grad is not None and p.grad.abs().sum() > 0, name
        grads[name] = p.grad
    if not lookup_table:
        return
    exact = _exact_twin(emb)
    (exact(kp, cov, nrm) * upstream).sum().backward()
    for name, p in exact.named_parameters():
        assert p.grad is not None
        # the tables move values by < 1e-3 of their scale; a channel whose max over the triplet
        # neighbours flips sends its gradient to another neighbour: a little more for proj_a
        assert (grads[name] - p.grad).norm() <= 2e-3 * p.grad.norm(), name


def test_embedding_out_buffer() -> None:
    _, kp, cov, nrm = geometry_inputs(ns=20)
    emb = GeometricEmbedding(8, chunk_pairs=50)
    with torch.no_grad():
        ref = emb(kp, cov, nrm)
        buf = torch.full((20, 20, 8), float("nan"))
        assert emb(kp, cov, nrm, out=buf) is buf
        assert torch.equal(buf, ref)
        with pytest.raises(ValueError, match="out must be"):
            emb(kp, cov, nrm, out=torch.empty(20, 20, 7))
    with pytest.raises(ValueError, match="no-grad"):
        emb(kp, cov, nrm, out=buf)


def test_fast_mahalanobis_is_the_reference() -> None:
    _, kp, cov, _ = geometry_inputs(ns=30)
    v = kp[:10, None, :] - kp[None, :, :]
    fast = _mahalanobis_planes(v[..., 0], v[..., 1], v[..., 2], cov[:10], cov, 1e-3)
    assert torch.equal(fast, mahalanobis_sq(kp[:10], kp, cov[:10], cov))
    # either sign of the difference
    neg = _mahalanobis_planes(-v[..., 0], -v[..., 1], -v[..., 2], cov[:10], cov, 1e-3)
    assert torch.equal(neg, fast)


def test_triplet_angles_near_0_and_180_degrees() -> None:
    """The |a|^2 |b|^2 - (a.b)^2 identity loses precision for (anti)parallel vectors (0.02 degrees
    here); those take the cross product, so the angles stay within 5e-4 degrees of float64 (the
    float32 cross product everywhere: 1e-5)."""
    g = torch.Generator().manual_seed(0)
    b = torch.randn(4, 2, 3, generator=g) * 10  # ref (c, ka, 3)
    tilt = torch.tensor([0.0, 1e-5, 1e-3, 0.02, 0.5, 1.0])  # relative offsets
    a = [b[:, 0] * s + t * torch.randn(4, 3, generator=g) for s in (1.0, -2.0) for t in tilt]
    a = torch.stack(a, dim=1)  # (c, Ns, 3): near +-b[:, 0]
    a[:, 0] = 0.0  # j = i: angle 0
    dx, dy, dz = a.unbind(-1)
    ang = _triplet_angles(dx, dy, dz, a.square().sum(-1), b)
    a64, b64 = a.double(), b.double()
    cross = torch.linalg.cross(a64[:, None], b64[:, :, None].expand(-1, -1, a.shape[1], -1))
    ref = torch.atan2(cross.norm(dim=-1), torch.einsum("cnd,ckd->ckn", a64, b64))
    assert (torch.rad2deg(ang.double() - ref)).abs().max() < 5e-4
    dot = torch.einsum("cnd,ckd->ckn", a, b)
    identity = torch.atan2(
        (a.square().sum(-1)[:, None] * b.square().sum(-1)[..., None] - dot**2).clamp(min=0).sqrt(),
        dot,
    )
    assert (torch.rad2deg(identity.double() - ref)).abs().max() > 1e-2  # what it avoids
    assert torch.equal(ang[:, :, 0], torch.zeros(4, 2))


def test_plane_transformer_workspace_follows_the_cloud_size() -> None:
    _, kp, cov, nrm = geometry_inputs(ns=50)
    feats = torch.randn(50, 32)
    m = PlaneTransformer(dim=32, heads=2, layers=2, embed_dim=8).eval()
    with torch.no_grad():
        small, big = m(kp[:30], feats[:30], cov[:30], nrm[:30]), m(kp, feats, cov, nrm)
        assert m._workspace is not None and m._workspace.numel() >= 50 * 50 * 8
        assert torch.equal(m(kp[:30], feats[:30], cov[:30], nrm[:30]), small)
        m.release_workspace()
        assert m._workspace is None
        assert torch.equal(m(kp, feats, cov, nrm), big)
    assert torch.allclose(m(kp, feats, cov, nrm), big, atol=1e-5)  # autograd: no workspace


def test_attention_blocks_do_not_change_the_result(monkeypatch: pytest.MonkeyPatch) -> None:
    torch.manual_seed(0)
    att = GeometricSelfAttention(16, heads=2, embed_dim=8)
    x, e = torch.randn(30, 16), torch.randn(30, 30, 8)
    whole = att(x, e)
    monkeypatch.setattr(transformer, "_ATTENTION_BLOCK", 2 * 30 * 4)  # blocks of 4 query rows
    assert torch.allclose(att(x, e), whole, atol=1e-6)
