"""Fused CPU kernel of the geometric embedding's lookup-table path (no gradients).

:meth:`GeometricEmbedding._lookup_rows` builds the (Ns, Ns, E) embedding from a chain of torch
operators that each stream (rows, Ns) planes through memory: the whole chain is memory-bound.
:func:`lookup_embedding` computes the same thing one pair at a time (numba, parallel over the
rows): the geometric scalars, the interpolated table rows, the exact values past a distance
table and the triplet max, written once into the output. Same tables and the same float32
formulas for the scalars, so it agrees with the torch path to float rounding: the sums of the
table rows use fused multiply-adds, and the triplet angle is ``atan2(|a x b|, a . b)`` from a
fitted polynomial (within 3e-7 rad of float64, less than the torch path's own 5e-4 degree).

Shape:
    points (Ns, 3), covariances (Ns, 3, 3), normal_angles (Ns, Ns), nb_idx (Ns, ka)
    -> out (Ns, Ns, E)
"""

from __future__ import annotations

import os
from typing import NamedTuple

import numba
import numpy as np
import torch
from numba import njit, prange
from numpy.typing import NDArray

__all__ = [
    "EUCLIDEAN",
    "MAHALANOBIS",
    "MAX_NEIGHBORS",
    "NORMAL_ANGLE",
    "PairTerms",
    "lookup_embedding",
]

if "NUMBA_THREADING_LAYER_PRIORITY" not in os.environ:
    # OpenMP as torch, else numba's own pool, TBB last: probing it first warns about the older
    # TBB that other wheels bring (and then it is not used anyway).
    numba.config.THREADING_LAYER_PRIORITY = ["omp", "workqueue", "tbb"]  # type: ignore[attr-defined]

EUCLIDEAN, MAHALANOBIS, NORMAL_ANGLE = 0, 1, 2
MAX_NEIGHBORS = 3  # triplet neighbours (and pair terms) the kernel takes: the model's default


class PairTerms(NamedTuple):
    """The pair terms of one forward, in the order of their stacked table's rows.

    ``kinds[t]``: which scalar (:data:`EUCLIDEAN`, :data:`MAHALANOBIS`, :data:`NORMAL_ANGLE`,
    the latter in radians); table rows ``offsets[t] .. offsets[t] + rows[t] - 1``; a scalar
    ``r`` sits at grid position ``r * inv_steps[t]``; past the last row of an unbounded term
    (``bounded[t] == 0``) the term is ``sin(phase + r * freqs[t]) @ weights[t]`` exactly.
    """

    kinds: NDArray[np.int64]  # (T,)
    offsets: NDArray[np.int64]  # (T,)
    rows: NDArray[np.int64]  # (T,)
    inv_steps: NDArray[np.float32]  # (T,)
    bounded: NDArray[np.int64]  # (T,) 1 / 0
    weights: NDArray[np.float32]  # (T, S, E) projections (no bias), transposed
    freqs: NDArray[np.float32]  # (T, S): beta times the sinusoid frequencies, each twice
    phase: NDArray[np.float32]  # (S,): 0, pi / 2, 0, pi / 2, ...


def lookup_embedding(
    points: NDArray[np.float32],
    covariances: NDArray[np.float32],
    normal_angles: NDArray[np.float32],
    nb_idx: NDArray[np.int64],
    pair_table: NDArray[np.float32],
    terms: PairTerms,
    angle_table: NDArray[np.float32],
    angle_inv_step: float,
    reg: float,
    out: NDArray[np.float32],
    threads: int,
) -> None:
    """Write the embedding of ``points`` into ``out`` (see the module docstring) with at most
    ``threads`` threads. ``normal_angles`` (Ns, Ns): ``arccos |n_i . n_j|`` in radians (from
    the caller's matmul, as the torch path: near 0 that angle magnifies 1-ulp differences of
    the dot product a thousandfold; unused without a normal term). ``angle_table`` (rows, E)
    holds the triplet term plus every bias; a triplet angle (radians) sits at grid position
    ``angle * angle_inv_step``. At most :data:`MAX_NEIGHBORS` triplet neighbours and three
    pair terms."""
    n = points.shape[0]
    if nb_idx.shape[1] > MAX_NEIGHBORS or len(terms.kinds) > MAX_NEIGHBORS:
        raise ValueError(f"at most {MAX_NEIGHBORS} triplet neighbours and pair terms")
    if out.shape != (n, n, pair_table.shape[1]) or out.dtype != np.float32:
        raise ValueError(f"out must be float32 ({n}, {n}, {pair_table.shape[1]}), got {out.shape}")
    cov6 = np.ascontiguousarray(covariances.reshape(n, 9)[:, [0, 1, 2, 4, 5, 8]], dtype=np.float32)
    torch_threads = torch.get_num_threads()  # first: launching numba's OpenMP layer sets it
    previous = numba.get_num_threads()
    limit = numba.config.NUMBA_NUM_THREADS  # type: ignore[attr-defined]
    numba.set_num_threads(max(1, min(threads, limit)))
    try:
        _embed(
            np.ascontiguousarray(points, dtype=np.float32),
            cov6,
            np.ascontiguousarray(normal_angles, dtype=np.float32),
            np.ascontiguousarray(nb_idx, dtype=np.int64),
            np.ascontiguousarray(pair_table, dtype=np.float32),
            *terms,
            np.ascontiguousarray(angle_table, dtype=np.float32),
            np.float32(angle_inv_step),
            np.float32(reg),
            ATAN_COEFFICIENTS,
            out,
        )
    finally:
        numba.set_num_threads(previous)
        # numba's OpenMP layer shares torch's OpenMP runtime: launching it and setting numba's
        # count set the calling thread's OpenMP count too, which torch's operators then use
        # (one-thread describe workers and training runs found themselves on two threads).
        if torch.get_num_threads() != torch_threads:
            torch.set_num_threads(torch_threads)


def _atan_coefficients(terms: int = 8) -> NDArray[np.float32]:
    """Coefficients ``c`` with ``atan(t) ~ t * sum_k c_k t^(2k)`` on ``[0, 1]``: a least-squares
    fit at Chebyshev nodes (max error 4e-8 in float64; evaluated in float32 by :func:`_angle`,
    within 3e-7 rad of float64 ``atan2``). Replaces libm's ``atan2``, which is not vectorised:
    three calls per pair cost about 0.1 s of 0.6 s on a HDL-64E keyframe (one thread)."""
    nodes = 0.5 + 0.5 * np.cos(np.pi * (np.arange(512) + 0.5) / 512)
    powers = nodes[:, None] ** (2 * np.arange(terms) + 1)
    coef, *_ = np.linalg.lstsq(powers, np.arctan(nodes), rcond=None)
    return coef.astype(np.float32)


ATAN_COEFFICIENTS = _atan_coefficients()


@njit(cache=True, inline="always")
def _angle(y: np.float32, x: np.float32, coef: NDArray[np.float32]) -> np.float32:
    """``atan2(y, x)`` for ``y >= 0`` (0..pi, radians) from the polynomial of
    :func:`_atan_coefficients`; ``_angle(0, 0) == 0``."""
    ax = abs(x)
    hi, lo = max(y, ax), min(y, ax)
    t = lo / hi if hi > np.float32(0.0) else np.float32(0.0)
    t2 = t * t
    poly = coef[coef.shape[0] - 1]
    for k in range(coef.shape[0] - 2, -1, -1):
        poly = poly * t2 + coef[k]
    a = poly * t
    if y > ax:
        a = np.float32(np.pi / 2) - a
    if x < np.float32(0.0):
        a = np.float32(np.pi) - a
    return a


@njit(cache=True, fastmath={"contract"})
def _phase(phase: np.float32, r: np.float32, freq: np.float32) -> np.float32:
    """``phase + r * freq`` as one fused multiply-add, as torch's ``addcmul`` kernel computes it
    (at the large arguments past a distance table one rounding more changes the sine)."""
    return phase + r * freq


@njit(parallel=True, cache=True, nogil=True)
def _embed(
    points: NDArray[np.float32],
    cov6: NDArray[np.float32],
    normal_angles: NDArray[np.float32],
    nb_idx: NDArray[np.int64],
    pair_table: NDArray[np.float32],
    kinds: NDArray[np.int64],
    offsets: NDArray[np.int64],
    rows: NDArray[np.int64],
    inv_steps: NDArray[np.float32],
    bounded: NDArray[np.int64],
    weights: NDArray[np.float32],
    freqs: NDArray[np.float32],
    phase: NDArray[np.float32],
    angle_table: NDArray[np.float32],
    angle_inv_step: np.float32,
    reg: np.float32,
    coef: NDArray[np.float32],
    out: NDArray[np.float32],
) -> None:
    """Row by row (in parallel): every pair's scalars and table positions (loops over the
    columns), then the interpolated rows and the triplet max (:func:`_combine`), then the exact
    tails. Fewer than 3 triplet neighbours repeat the first (the max is unchanged); fewer than 3
    pair terms get zero weights."""
    n, ka, n_terms = points.shape[0], nb_idx.shape[1], kinds.shape[0]
    zero, one, two = np.float32(0.0), np.float32(1.0), np.float32(2.0)
    a_last = angle_table.shape[0] - 2
    for i in prange(n):
        # triplet: table row, weights of it and of the next row; pair terms: the same
        a_row = np.empty((MAX_NEIGHBORS, n), np.int64)
        a_w = np.empty((MAX_NEIGHBORS, 2, n), np.float32)
        p_row = np.zeros((MAX_NEIGHBORS, n), np.int64)  # rows of the stacked table
        p_w = np.zeros((MAX_NEIGHBORS, 2, n), np.float32)
        tail_j = np.empty(n_terms * n, np.int64)  # pairs past a distance table, and their term
        tail_t = np.empty(n_terms * n, np.int64)
        tail_r = np.empty(n_terms * n, np.float32)
        tails = 0
        px, py, pz = points[i, 0], points[i, 1], points[i, 2]
        for x in range(ka):
            k = nb_idx[i, x]
            bx, by, bz = points[k, 0] - px, points[k, 1] - py, points[k, 2] - pz
            for j in range(n):
                dx, dy, dz = points[j, 0] - px, points[j, 1] - py, points[j, 2] - pz
                cx, cy, cz = dy * bz - dz * by, dz * bx - dx * bz, dx * by - dy * bx
                dot = dx * bx + dy * by + dz * bz
                u = _angle(np.sqrt(cx * cx + cy * cy + cz * cz), dot, coef) * angle_inv_step
                r0 = min(max(np.int64(u), 0), a_last)
                fr = u - np.float32(r0)  # type: ignore[arg-type]
                a_row[x, j], a_w[x, 0, j], a_w[x, 1, j] = r0, one - fr, fr  # type: ignore[assignment]
        for x in range(ka, MAX_NEIGHBORS):
            a_row[x], a_w[x] = a_row[0], a_w[0]
        c0, c1, c2 = cov6[i, 0], cov6[i, 1], cov6[i, 2]
        c3, c4, c5 = cov6[i, 3], cov6[i, 4], cov6[i, 5]
        for t in range(n_terms):
            kind, inv, last = kinds[t], inv_steps[t], rows[t] - 2
            for j in range(n):
                if kind == 0:
                    dx, dy, dz = points[j, 0] - px, points[j, 1] - py, points[j, 2] - pz
                    r = np.sqrt(dx * dx + dy * dy + dz * dz)
                elif kind == 1:
                    dx, dy, dz = points[j, 0] - px, points[j, 1] - py, points[j, 2] - pz
                    # (S_i + S_j + reg I): [[a, b, c], [b, d, f], [c, f, g]], then its adjugate
                    a, b, c = (c0 + cov6[j, 0]) + reg, c1 + cov6[j, 1], c2 + cov6[j, 2]
                    d, f, g = (c3 + cov6[j, 3]) + reg, c4 + cov6[j, 4], (c5 + cov6[j, 5]) + reg
                    a00, a01, a02 = d * g - f * f, c * f - b * g, b * f - c * d
                    a11, a12, a22 = a * g - c * c, b * c - a * f, a * d - b * b
                    det = a * a00 + b * a01 + c * a02
                    quad = a00 * dx * dx + a11 * dy * dy + a22 * dz * dz
                    cross = a01 * dx * dy + a02 * dx * dz + a12 * dy * dz
                    r = (quad + cross * two) / det
                else:
                    r = normal_angles[i, j]
                u = r * inv
                r0 = min(max(np.int64(u), 0), last)
                fr = u - np.float32(r0)  # type: ignore[arg-type]
                p_row[t, j] = r0 + offsets[t]
                if bounded[t] == 0 and fr > one:  # past the table (u > rows - 1): exact, later
                    tail_j[tails], tail_t[tails], tail_r[tails] = j, t, r
                    tails += 1
                    p_w[t, 0, j], p_w[t, 1, j] = zero, zero
                else:
                    p_w[t, 0, j], p_w[t, 1, j] = one - fr, fr
        _combine(a_row, a_w, angle_table, p_row, p_w, pair_table, out[i])
        if tails:
            _add_tails(
                tail_j[:tails], tail_t[:tails], tail_r[:tails], weights, freqs, phase, out[i]
            )


@njit(cache=True, fastmath={"contract"})
def _combine(
    a_row: NDArray[np.int64],
    a_w: NDArray[np.float32],
    angle_table: NDArray[np.float32],
    p_row: NDArray[np.int64],
    p_w: NDArray[np.float32],
    pair_table: NDArray[np.float32],
    out_row: NDArray[np.float32],
) -> None:
    """``out_row[j] = max_x lerp(angle_table, x) + sum_t lerp(pair_table, t)``: one loop over
    the channels per pair, the twelve table rows read once (fused multiply-adds, as the
    ``embedding_bag`` kernels)."""
    for j in range(out_row.shape[0]):
        a0, a1, a2 = angle_table[a_row[0, j]], angle_table[a_row[1, j]], angle_table[a_row[2, j]]
        b0 = angle_table[a_row[0, j] + 1]
        b1, b2 = angle_table[a_row[1, j] + 1], angle_table[a_row[2, j] + 1]
        p0, p1, p2 = pair_table[p_row[0, j]], pair_table[p_row[1, j]], pair_table[p_row[2, j]]
        q0 = pair_table[p_row[0, j] + 1]
        q1, q2 = pair_table[p_row[1, j] + 1], pair_table[p_row[2, j] + 1]
        wa0, va0, wa1, va1 = a_w[0, 0, j], a_w[0, 1, j], a_w[1, 0, j], a_w[1, 1, j]
        wa2, va2 = a_w[2, 0, j], a_w[2, 1, j]
        wp0, vp0, wp1, vp1 = p_w[0, 0, j], p_w[0, 1, j], p_w[1, 0, j], p_w[1, 1, j]
        wp2, vp2 = p_w[2, 0, j], p_w[2, 1, j]
        o = out_row[j]
        for e in range(o.shape[0]):
            best = max(  # noqa: PLW3301 - numba's max takes two arguments
                max(wa0 * a0[e] + va0 * b0[e], wa1 * a1[e] + va1 * b1[e]),
                wa2 * a2[e] + va2 * b2[e],
            )
            pair = wp0 * p0[e] + vp0 * q0[e] + wp1 * p1[e] + vp1 * q1[e]
            o[e] = best + (pair + wp2 * p2[e] + vp2 * q2[e])


@njit(cache=True)
def _add_tails(
    tail_j: NDArray[np.int64],
    tail_t: NDArray[np.int64],
    tail_r: NDArray[np.float32],
    weights: NDArray[np.float32],
    freqs: NDArray[np.float32],
    phase: NDArray[np.float32],
    out_row: NDArray[np.float32],
) -> None:
    """Add the exact pair terms past their tables: ``sin(phase + r * freq) @ weights[t]``."""
    sin_dim, dim = weights.shape[1], weights.shape[2]
    sins = np.empty(sin_dim, np.float32)
    exact = np.empty(dim, np.float32)
    for k in range(tail_j.shape[0]):
        t, r, o = tail_t[k], tail_r[k], out_row[tail_j[k]]
        for s in range(sin_dim):
            sins[s] = np.sin(_phase(phase[s], r, freqs[t, s]))
        for e in range(dim):  # weights (T, S, E): vectorised over the channels
            exact[e] = weights[t, 0, e] * sins[0]
        for s in range(1, sin_dim):
            for e in range(dim):
                exact[e] += weights[t, s, e] * sins[s]
        for e in range(dim):
            o[e] += exact[e]
