"""The geometric embedding keeps its lookup tables between calls only for the same weights."""

from __future__ import annotations

import torch

from gmld_logs.model.transformer import GeometricEmbedding, keypoint_geometry


def _cloud(seed: int, scale: float) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    dense = torch.rand(600, 3, generator=g) * torch.tensor([scale, scale, 2.0])
    kp = dense[:80]
    cov, nrm = keypoint_geometry(kp, dense)
    return kp, cov, nrm


def _fresh(emb: GeometricEmbedding) -> GeometricEmbedding:
    twin = GeometricEmbedding(emb.dim, sin_dim=emb.sin_dim)
    twin.load_state_dict(emb.state_dict())
    return twin


def test_kept_tables_give_the_fresh_embedding_and_follow_the_weights() -> None:
    torch.manual_seed(0)
    emb = GeometricEmbedding(32, sin_dim=16)
    small, large = _cloud(1, 10.0), _cloud(2, 60.0)  # other extents: other Euclidean tables
    with torch.no_grad():
        for cloud in (small, large, small):
            assert torch.equal(emb(*cloud), _fresh(emb)(*cloud))
        assert emb._table_cache  # kept
        before = emb(*small)
        emb.proj_m.weight.mul_(1.5)  # type: ignore[union-attr]  # in place: a new version
        after = emb(*small)
        assert not torch.allclose(before, after)
        assert torch.equal(after, _fresh(emb)(*small))
        emb.load_state_dict(_fresh(GeometricEmbedding(32, sin_dim=16)).state_dict())
        assert torch.equal(emb(*large), _fresh(emb)(*large))


def test_tables_with_gradients_match_no_grad_ones() -> None:
    torch.manual_seed(1)
    emb = GeometricEmbedding(32, sin_dim=16, use_checkpoint=False)
    cloud = _cloud(3, 20.0)
    with torch.no_grad():
        want = emb(*cloud)
    got = emb(*cloud)
    got.square().mean().backward()
    assert emb.proj_e.weight.grad is not None
    torch.testing.assert_close(got.detach(), want, atol=1e-5, rtol=1e-5)
