"""Fused CPU kernel of the attention's geometric logits (no gradients).

:class:`gmld_logs.model.transformer.GeometricSelfAttention` adds ``q_i . (W_E e_ij)`` to its
logits as ``(W_E^T q_i) . e_ij``: for every query row ``i`` a ``(heads, E) @ (E, Ns)`` product
with the row's ``(Ns, E)`` embedding block read transposed, which torch runs as a batched matrix
product of many small matrices. :func:`geometric_logits` computes the same dot products reading
each embedding row once, contiguous, for all heads (numba; the sums over the E channels in
vectorised partial sums, so they agree with torch's to float rounding): about half the time
of torch's batched product for 788 keypoints on one thread.

Shape:
    qe (Ns, H, E), embedding (Ns, Ns, E), rows r0:r1 -> out (r1 - r0, H, Ns)
"""

from __future__ import annotations

import numpy as np
from numba import njit
from numpy.typing import NDArray

__all__ = ["geometric_logits"]


def geometric_logits(
    qe: NDArray[np.float32], embedding: NDArray[np.float32], r0: int, r1: int
) -> NDArray[np.float32]:
    """``out[i - r0, h, j] = qe[i, h] . embedding[i, j]`` for the rows ``r0 <= i < r1``."""
    n, heads, dim = qe.shape
    if embedding.shape != (n, n, dim) or not 0 <= r0 <= r1 <= n:
        raise ValueError(f"embedding {embedding.shape} / rows {r0}:{r1} do not match qe {qe.shape}")
    out = np.empty((r1 - r0, heads, n), np.float32)
    _logits(
        np.ascontiguousarray(qe, dtype=np.float32),
        np.ascontiguousarray(embedding, dtype=np.float32),
        r0,
        out,
    )
    return out


@njit(cache=True, nogil=True, fastmath={"contract", "reassoc"})
def _logits(
    qe: NDArray[np.float32], embedding: NDArray[np.float32], r0: int, out: NDArray[np.float32]
) -> None:
    heads, dim = qe.shape[1], qe.shape[2]
    n = embedding.shape[1]
    for r in range(out.shape[0]):
        q, row, o = qe[r0 + r], embedding[r0 + r], out[r]
        for j in range(n):
            e_ij = row[j]
            for h in range(heads):
                acc = np.float32(0.0)
                for e in range(dim):
                    acc += q[h, e] * e_ij[e]
                o[h, j] = acc
