"""Fused CPU kernels of the KPConv neighbour sums (no gradients).

:meth:`gmld_logs.model.kpconv.KPConv.forward` correlates every neighbour with every kernel point
(a dense ``(Q, K, P)`` tensor, nine tenths zeros: a neighbour lies within ``sigma`` of a few
kernel points only) and multiplies it into the gathered ``(Q, K, C)`` features, as many small
batched matrix products. Here :func:`kernel_correlation` keeps only the non-zero correlations,
query by query (:class:`KernelCorrelation`, shared by the convolutions of a stage as the torch
path shares its dense one), and :func:`kernel_sums` adds up the weighted features into the
``(Q, P, C)`` sums (numba); the caller applies the ``(P * C, C_out)`` weights as one matrix
product. The kernels run on the calling thread: numba's OpenMP pool is another copy of libgomp
than torch's, and on two cores each pool's spinning threads slow the other down (a 2-thread
describe on a loaded 2-core machine took 7.2 s a keyframe with these kernels parallel, 1.8 s
with them serial, 2.0 s with the torch operators). The correlation
``max(0, 1 - |y - x_k| / sigma)`` is computed from ``y - x_k`` directly (the torch path
expands the square), so the two agree to float rounding.

Shape:
    query (Q, 3), support (S, 3), neighbor_idx (Q, K) in [0, S] (S = padding), kernel (P, 3)
    -> KernelCorrelation of Q queries; with feats (S, C) -> sums (Q, P, C)
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
from numba import njit
from numpy.typing import NDArray

__all__ = ["KernelCorrelation", "kernel_correlation", "kernel_sums"]

# index of a power of two below 2**32 from its de Bruijn product (the lowest set bit of a mask)
_BIT_INDEX = np.zeros(32, np.int64)
for _bit in range(32):
    _BIT_INDEX[(((1 << _bit) * 0x077CB531) & 0xFFFFFFFF) >> 27] = _bit


class KernelCorrelation(NamedTuple):
    """The non-zero correlations of every query's neighbours with the kernel points: those of
    query ``q`` are entries ``start[q] .. start[q + 1] - 1``, each a support point, a kernel
    point and its weight."""

    start: NDArray[np.int64]  # (Q + 1,)
    support: NDArray[np.int32]  # (E,) support point of each entry
    kernel: NDArray[np.int32]  # (E,) kernel point of each entry
    weight: NDArray[np.float32]  # (E,) max(0, 1 - |y - x_k| / sigma), |y - x_k| < sigma
    n_support: int
    n_kernel: int


def kernel_correlation(
    query: NDArray[np.float32],
    support: NDArray[np.float32],
    neighbor_idx: NDArray[np.int64],
    kernel: NDArray[np.float32],
    sigma: float,
) -> KernelCorrelation:
    """The non-zero kernel correlations of the valid neighbours of each query (see the module
    docstring)."""
    if neighbor_idx.ndim != 2 or neighbor_idx.shape[0] != len(query):
        raise ValueError(f"neighbor_idx {neighbor_idx.shape} does not match {len(query)} queries")
    q = np.ascontiguousarray(query, dtype=np.float32)
    s = np.ascontiguousarray(support, dtype=np.float32)
    idx = np.ascontiguousarray(neighbor_idx, dtype=np.int64)
    kern = np.ascontiguousarray(np.asarray(kernel, dtype=np.float32).T)  # (3, P)
    if kern.shape[1] > 31:
        raise ValueError(f"at most 31 kernel points, got {kern.shape[1]}")
    inv_sigma = np.float32(1.0 / sigma)
    counts = np.zeros(len(q) + 1, np.int64)
    near = np.empty(idx.shape, np.int32)
    _count(q, s, idx, kern, inv_sigma, near, counts[1:])
    start = np.cumsum(counts)
    entries = int(start[-1])
    support_of = np.empty(entries, np.int32)
    kernel_of = np.empty(entries, np.int32)
    weight = np.empty(entries, np.float32)
    _fill(q, s, idx, kern, inv_sigma, near, start, support_of, kernel_of, weight)
    return KernelCorrelation(start, support_of, kernel_of, weight, len(s), kern.shape[1])


def kernel_sums(corr: KernelCorrelation, feats: NDArray[np.float32]) -> NDArray[np.float32]:
    """``out[q, p] = sum of weight * feats[support]`` over the entries of query ``q`` with kernel
    point ``p``: ``(Q, P, C)`` float32."""
    if feats.ndim != 2 or feats.shape[0] != corr.n_support:
        raise ValueError(f"feats {feats.shape} do not match {corr.n_support} support points")
    out = np.zeros((len(corr.start) - 1, corr.n_kernel, feats.shape[1]), np.float32)
    _sums(
        corr.start,
        corr.support,
        corr.kernel,
        corr.weight,
        np.ascontiguousarray(feats, dtype=np.float32),
        out,
    )
    return out


@njit(cache=True, nogil=True)
def _count(
    query: NDArray[np.float32],
    support: NDArray[np.float32],
    neighbor_idx: NDArray[np.int64],
    kern: NDArray[np.float32],
    inv_sigma: np.float32,
    near: NDArray[np.int32],
    counts: NDArray[np.int64],
) -> None:
    """``near[q, n]``: bit ``p`` set where neighbour ``n`` of query ``q`` lies within sigma of
    kernel point ``p`` (squared distances only); ``counts[q]``: the bits set."""
    n_query, k = neighbor_idx.shape
    n_support, n_kernel = support.shape[0], kern.shape[1]
    sigma_sq = np.float32(1.0) / (inv_sigma * inv_sigma)
    for q in range(n_query):
        found = 0
        for n in range(k):
            j = neighbor_idx[q, n]
            mask = 0
            if j < n_support:  # else padding: no point, no features
                rx = support[j, 0] - query[q, 0]
                ry = support[j, 1] - query[q, 1]
                rz = support[j, 2] - query[q, 2]
                for p in range(n_kernel):
                    dx, dy, dz = rx - kern[0, p], ry - kern[1, p], rz - kern[2, p]
                    if dx * dx + dy * dy + dz * dz < sigma_sq:
                        mask |= 1 << p
                        found += 1
            near[q, n] = mask
        counts[q] = found


@njit(cache=True, nogil=True)
def _fill(
    query: NDArray[np.float32],
    support: NDArray[np.float32],
    neighbor_idx: NDArray[np.int64],
    kern: NDArray[np.float32],
    inv_sigma: np.float32,
    near: NDArray[np.int32],
    start: NDArray[np.int64],
    support_of: NDArray[np.int32],
    kernel_of: NDArray[np.int32],
    weight: NDArray[np.float32],
) -> None:
    """The entries of the pairs :func:`_count` marked, with their weights (a weight that
    rounds to 0 is kept: it adds nothing)."""
    n_query, k = neighbor_idx.shape
    for q in range(n_query):
        e = start[q]
        for n in range(k):
            mask = near[q, n]
            if mask == 0:
                continue
            j = neighbor_idx[q, n]
            rx = support[j, 0] - query[q, 0]
            ry = support[j, 1] - query[q, 1]
            rz = support[j, 2] - query[q, 2]
            while mask:  # the set bits, lowest first
                low = mask & -mask
                p = _BIT_INDEX[((low * 0x077CB531) & 0xFFFFFFFF) >> 27]
                mask ^= low
                dx, dy, dz = rx - kern[0, p], ry - kern[1, p], rz - kern[2, p]
                w = np.float32(1.0) - np.sqrt(dx * dx + dy * dy + dz * dz) * inv_sigma
                support_of[e], kernel_of[e], weight[e] = j, p, max(w, np.float32(0.0))
                e += 1


@njit(cache=True, nogil=True)
def _sums(
    start: NDArray[np.int64],
    support_of: NDArray[np.int32],
    kernel_of: NDArray[np.int32],
    weight: NDArray[np.float32],
    feats: NDArray[np.float32],
    out: NDArray[np.float32],
) -> None:
    channels = feats.shape[1]
    for q in range(len(start) - 1):
        for e in range(start[q], start[q + 1]):
            j, p, w = support_of[e], kernel_of[e], weight[e]
            for c in range(channels):
                out[q, p, c] += w * feats[j, c]
