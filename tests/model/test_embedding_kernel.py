"""The fused CPU kernel of the lookup-table embedding against the torch operators it replaces."""

from __future__ import annotations

import numba
import numpy as np
import pytest
import torch

from gmld_logs.model.embedding_kernel import (
    ATAN_COEFFICIENTS,
    MAX_NEIGHBORS,
    PairTerms,
    _angle,
    lookup_embedding,
)
from gmld_logs.model.transformer import GeometricEmbedding, keypoint_geometry


def _pair(emb: GeometricEmbedding) -> tuple[GeometricEmbedding, GeometricEmbedding]:
    """``emb`` (fused) and a twin with the same weights on the torch operators."""
    twin = GeometricEmbedding(
        emb.dim,
        sin_dim=emb.sin_dim,
        use_plane=emb.use_plane,
        angle_k=emb.angle_k,
        table_size=emb.table_size,
        fused=False,
    )
    twin.load_state_dict(emb.state_dict())
    return emb, twin


def _far_cloud(ns: int) -> tuple[torch.Tensor, ...]:
    """``ns`` keypoints on a noisy ground plane and wall (thin covariances, so many Mahalanobis
    distances lie past the default table) plus far ones; their covariances and normals."""
    g = torch.Generator().manual_seed(4)
    ground = torch.rand(1500, 3, generator=g) * torch.tensor([40.0, 40.0, 0.02])
    wall = torch.rand(500, 3, generator=g) * torch.tensor([0.02, 40.0, 4.0]) + torch.tensor(
        [20.0, 0.0, 0.0]
    )
    dense = torch.cat([ground, wall])
    kp = dense[torch.randperm(2000, generator=g)[: max(ns - 2, 1)]]
    kp = torch.cat([kp, torch.tensor([[70.0, -5.0, 8.0], [-30.0, 45.0, -6.0]])])[-ns:]
    cov, nrm = keypoint_geometry(kp, dense)
    return kp, cov, nrm


def test_polynomial_angle_matches_atan2() -> None:
    rng = np.random.default_rng(0)
    y = np.abs(rng.standard_normal(20000)).astype(np.float32) * 10.0 ** rng.integers(-3, 3, 20000)
    x = rng.standard_normal(20000).astype(np.float32) * 10.0 ** rng.integers(-3, 3, 20000)
    y[:4], x[:4] = [0.0, 0.0, 1.0, 2.0], [0.0, -3.0, 0.0, 2.0]  # 0, pi, pi/2, pi/4
    got = np.array([_angle(a, b, ATAN_COEFFICIENTS) for a, b in zip(y, x, strict=True)])
    want = np.arctan2(y.astype(np.float64), x.astype(np.float64))
    assert np.abs(got - want).max() < 1e-6
    assert got[0] == 0.0


@pytest.mark.parametrize("use_plane", [True, False])
@pytest.mark.parametrize("table_size", [1 << 16, 64])
@pytest.mark.parametrize("ns", [1, 2, 3, 50])
def test_fused_matches_torch_operators(use_plane: bool, table_size: int, ns: int) -> None:
    """Same tables and formulas: equal to float rounding, also with fewer keypoints than triplet
    neighbours and with most pairs past a small distance table (exact tails)."""
    torch.manual_seed(2)
    kp, cov, nrm = _far_cloud(ns)
    fused, twin = _pair(
        GeometricEmbedding(32, sin_dim=16, use_plane=use_plane, table_size=table_size)
    )
    with torch.no_grad():
        got, want = fused(kp, cov, nrm), twin(kp, cov, nrm)
    scale = float(want.abs().max())
    assert got.shape == want.shape == (ns, ns, 32)
    assert float((got - want).abs().max()) <= 1e-5 * scale


def test_fused_writes_into_the_buffer_and_keeps_numba_threads() -> None:
    kp, cov, nrm = _far_cloud(20)
    emb = GeometricEmbedding(16, sin_dim=16)
    before = numba.get_num_threads()
    with torch.no_grad():
        buf = torch.full((20, 20, 16), float("nan"))
        assert emb(kp, cov, nrm, out=buf) is buf
    assert not bool(buf.isnan().any())
    assert numba.get_num_threads() == before


@pytest.mark.skipif(
    numba.config.NUMBA_NUM_THREADS < 2, reason="needs numba to default to 2+ threads (2+ cores)"
)
def test_fused_keeps_torch_threads() -> None:
    """A one-thread caller stays on one thread: numba's OpenMP layer shares torch's runtime,
    and restoring numba's own (larger) count used to raise torch's."""
    kp, cov, nrm = _far_cloud(20)
    emb = GeometricEmbedding(16, sin_dim=16)
    saved = torch.get_num_threads()
    try:
        torch.set_num_threads(1)
        with torch.no_grad():
            emb(kp, cov, nrm)
        assert torch.get_num_threads() == 1
    finally:
        torch.set_num_threads(saved)


def test_more_triplet_neighbours_than_the_kernel_takes() -> None:
    """angle_k above the kernel's slots runs the torch operators; the kernel itself refuses."""
    kp, cov, nrm = _far_cloud(12)
    emb = GeometricEmbedding(16, sin_dim=16, angle_k=MAX_NEIGHBORS + 1)
    with torch.no_grad():
        assert emb(kp, cov, nrm).shape == (12, 12, 16)
    terms = PairTerms(
        kinds=np.zeros(1, np.int64),
        offsets=np.zeros(1, np.int64),
        rows=np.full(1, 4, np.int64),
        inv_steps=np.ones(1, np.float32),
        bounded=np.ones(1, np.int64),
        weights=np.zeros((1, 2, 4), np.float32),
        freqs=np.zeros((1, 2), np.float32),
        phase=np.zeros(2, np.float32),
    )
    with pytest.raises(ValueError, match="at most"):
        lookup_embedding(
            np.zeros((5, 3), np.float32),
            np.zeros((5, 3, 3), np.float32),
            np.zeros((1, 1), np.float32),
            np.zeros((5, MAX_NEIGHBORS + 1), np.int64),
            np.zeros((4, 4), np.float32),
            terms,
            np.zeros((4, 4), np.float32),
            1.0,
            1e-3,
            np.zeros((5, 5, 4), np.float32),
            1,
        )
