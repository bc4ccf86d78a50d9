"""The attention's fused geometric logits against torch's batched product."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from gmld_logs.model.attention_kernel import geometric_logits
from gmld_logs.model.transformer import GeometricSelfAttention


def test_geometric_logits_match_the_batched_product() -> None:
    g = torch.Generator().manual_seed(0)
    qe, emb = torch.randn(50, 4, 32, generator=g), torch.randn(50, 50, 32, generator=g)
    got = geometric_logits(qe.numpy(), emb.numpy(), 7, 31)
    want = torch.bmm(qe[7:31], emb[7:31].transpose(1, 2)).numpy()
    assert got.shape == (24, 4, 50)
    np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-5)
    with pytest.raises(ValueError, match="rows"):
        geometric_logits(qe.numpy(), emb.numpy(), 10, 60)


@pytest.mark.parametrize("n", [1, 37, 300])
def test_fused_attention_matches_torch_operators(n: int) -> None:
    torch.manual_seed(n)
    layer = GeometricSelfAttention(64, 4, 16).eval()
    twin = GeometricSelfAttention(64, 4, 16, fused=False).eval()
    twin.load_state_dict(layer.state_dict())
    feats, emb = torch.randn(n, 64), torch.randn(n, n, 16)
    with torch.no_grad():
        got, want = layer(feats, emb), twin(feats, emb)
    torch.testing.assert_close(got, want, atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(layer(feats, emb), got, atol=1e-5, rtol=1e-5)  # with gradients
