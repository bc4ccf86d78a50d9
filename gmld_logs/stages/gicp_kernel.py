"""Fused CPU kernel of the scan-matching factor's GICP expansion (numba, one pass).

:func:`gmld_logs.stages.scan_factor.gicp_quadratic` expands the GICP cost with fixed
correspondences into ``E0``, ``G`` (3, 4) and ``Q`` (12, 12) from a chain of numpy operators over
(m, 3, 3) arrays: the fused covariances ``C_t + R C_s R^T``, their inverses, the residuals and
``Q = sum M (x) p p^T``. Each streams the whole set through memory, and the factors redo it at
every linearisation. :func:`quadratic_terms` computes the same sums one correspondence at a time
with the symmetric parts only (6 entries of ``M``, 10 of ``p p^T``), in float64 as the numpy path,
so the two agree to rounding.

Shape:
    source (n, 3), source_covariances (n, 3, 3), target (N, 3), target_covariances (N, 3, 3),
    index (n,) (target of each source point, -1: none), X0 (3, 4)
    -> E0, G (3, 4), Q (12, 12), inliers
"""

from __future__ import annotations

import numpy as np
from numba import njit
from numpy.typing import NDArray

F64 = NDArray[np.float64]
I64 = NDArray[np.int64]

_SYM = ((0, 0), (0, 1), (0, 2), (1, 1), (1, 2), (2, 2))  # upper triangle of M
_PAIRS = ((0, 0), (0, 1), (0, 2), (0, 3), (1, 1), (1, 2), (1, 3), (2, 2), (2, 3), (3, 3))


@njit(cache=True, nogil=True)
def _accumulate(
    source: F64, source_cov: F64, target: F64, target_cov: F64, index: I64, X0: F64
) -> tuple[float, F64, F64, int]:
    """Sums over the correspondences: ``E0``, ``G`` (3, 4), ``S`` (6, 10) of M (x) p p^T, count."""
    R = X0[:, :3]
    energy = 0.0
    G = np.zeros((3, 4))
    S = np.zeros((6, 10))
    C = np.empty((3, 3))
    tmp = np.empty((3, 3))
    m = np.empty(6)
    p = np.empty(4)
    res = np.empty(3)
    mr = np.empty(3)
    pp = np.empty(10)
    count = 0
    for k in range(source.shape[0]):
        c = index[k]
        if c < 0:
            continue
        count += 1
        # tmp = R C_s, C = C_t + tmp R^T (symmetric: upper triangle)
        for a in range(3):
            for b in range(3):
                tmp[a, b] = (
                    R[a, 0] * source_cov[k, 0, b]
                    + R[a, 1] * source_cov[k, 1, b]
                    + R[a, 2] * source_cov[k, 2, b]
                )
        for a in range(3):
            for b in range(a, 3):
                C[a, b] = target_cov[c, a, b] + (
                    tmp[a, 0] * R[b, 0] + tmp[a, 1] * R[b, 1] + tmp[a, 2] * R[b, 2]
                )
        # M = C^-1 by the adjugate (C symmetric positive definite)
        c00 = C[1, 1] * C[2, 2] - C[1, 2] * C[1, 2]
        c01 = C[0, 2] * C[1, 2] - C[0, 1] * C[2, 2]
        c02 = C[0, 1] * C[1, 2] - C[0, 2] * C[1, 1]
        c11 = C[0, 0] * C[2, 2] - C[0, 2] * C[0, 2]
        c12 = C[0, 1] * C[0, 2] - C[0, 0] * C[1, 2]
        c22 = C[0, 0] * C[1, 1] - C[0, 1] * C[0, 1]
        inv_det = 1.0 / (C[0, 0] * c00 + C[0, 1] * c01 + C[0, 2] * c02)
        m[0] = c00 * inv_det
        m[1] = c01 * inv_det
        m[2] = c02 * inv_det
        m[3] = c11 * inv_det
        m[4] = c12 * inv_det
        m[5] = c22 * inv_det
        p[0] = source[k, 0]
        p[1] = source[k, 1]
        p[2] = source[k, 2]
        p[3] = 1.0
        for a in range(3):
            res[a] = target[c, a] - (X0[a, 0] * p[0] + X0[a, 1] * p[1] + X0[a, 2] * p[2] + X0[a, 3])
        mr[0] = m[0] * res[0] + m[1] * res[1] + m[2] * res[2]
        mr[1] = m[1] * res[0] + m[3] * res[1] + m[4] * res[2]
        mr[2] = m[2] * res[0] + m[4] * res[1] + m[5] * res[2]
        energy += 0.5 * (mr[0] * res[0] + mr[1] * res[1] + mr[2] * res[2])
        for a in range(3):
            for b in range(4):
                G[a, b] += mr[a] * p[b]
        pp[0] = p[0] * p[0]
        pp[1] = p[0] * p[1]
        pp[2] = p[0] * p[2]
        pp[3] = p[0]
        pp[4] = p[1] * p[1]
        pp[5] = p[1] * p[2]
        pp[6] = p[1]
        pp[7] = p[2] * p[2]
        pp[8] = p[2]
        pp[9] = 1.0
        for i in range(6):
            mi = m[i]
            for j in range(10):
                S[i, j] += mi * pp[j]
    return energy, G, S, count


def _symmetric_index(n: int, pairs: tuple[tuple[int, int], ...]) -> I64:
    """``(n, n)`` position of each entry in the packed upper triangle ``pairs``."""
    out = np.zeros((n, n), np.int64)
    for k, (i, j) in enumerate(pairs):
        out[i, j] = out[j, i] = k
    return out


_M_AT = _symmetric_index(3, _SYM)
_P_AT = _symmetric_index(4, _PAIRS)


def quadratic_terms(
    source: F64, source_cov: F64, target: F64, target_cov: F64, index: I64, X0: F64
) -> tuple[float, F64, F64, int]:
    """``(E0, G (3, 4), Q (12, 12), inliers)`` of the GICP cost around ``X0 = T[:3, :4]``:
    ``E0 = sum 0.5 r^T M r``, ``G = sum M r p^T``, ``Q[(a, b), (c, d)] = sum M_ac p_b p_d``,
    ``r = mu_t - X0 p``, ``M = (C_t + R C_s R^T)^-1``, over the points with ``index >= 0``."""
    energy, G, S, count = _accumulate(
        np.ascontiguousarray(source, np.float64),
        np.ascontiguousarray(source_cov, np.float64),
        np.ascontiguousarray(target, np.float64),
        np.ascontiguousarray(target_cov, np.float64),
        np.ascontiguousarray(index, np.int64),
        np.ascontiguousarray(X0, np.float64),
    )
    # Q[a, b, c, d] = S[M_ac, P_bd]
    Q = S[_M_AT[:, None, :, None], _P_AT[None, :, None, :]].reshape(12, 12)
    return float(energy), G, Q, int(count)
