"""Geometric consistency: Kabsch SVD, maximum cliques, correspondence and loop-closure (PCM) tests.

* ``kabsch``: the least-squares rigid transform between matched points (the paper's SVD).
* ``length_consistency_graph`` + ``max_clique``: keypoint correspondences whose pairwise lengths
  agree (a rigid motion preserves them) — the inlier set before the SVD, as in TEASER++'s or
  3DMAC's max-clique outlier pruning.
* ``pcm_mahalanobis`` / ``pcm_adjacency``: pairwise consistency maximisation between loop
  closures of one session pair (Mangelson et al., ICRA 2018), through each session's odometry.

Maximum clique (``max_clique``): a degeneracy (core-number) greedy heuristic gives a lower bound
``L`` for every graph; vertices with core number below ``L`` cannot belong to a larger clique and
are pruned (the PMC idea of Rossi et al.). When at most ``exact_limit`` vertices remain, an exact
branch and bound (Tomita's MCQ: greedy colouring bound, Python-int bitsets) finishes the search,
seeded with ``L``; it stops after ``max_steps`` expansions and then returns the best clique so far
(``exact=False``). Above ``exact_limit`` the heuristic clique is returned (``exact=False``).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numba import njit
from numpy.typing import NDArray
from scipy.spatial.transform import Rotation
from scipy.stats import chi2

from gmld_logs.geometry import se3

F64 = NDArray[np.float64]
BoolArray = NDArray[np.bool_]
IntArray = NDArray[np.int64]


# --------------------------------------------------------------------------- Kabsch SVD
def kabsch(
    src: NDArray[np.floating], dst: NDArray[np.floating], min_spread: float = 1e-3
) -> F64 | None:
    """``T`` (4x4) minimising ``sum |dst_i - (R src_i + t)|^2``; None when degenerate.

    Degenerate: fewer than 3 pairs, or either point set (nearly) collinear — the second
    singular value of its centred coordinates below ``min_spread`` metres (RMS).
    """
    p = np.asarray(src, dtype=np.float64).reshape(-1, 3)
    q = np.asarray(dst, dtype=np.float64).reshape(-1, 3)
    if len(p) < 3 or len(p) != len(q):
        return None
    pc, qc = p.mean(0), q.mean(0)
    P, Q = p - pc, q - qc
    scale = np.sqrt(len(p))
    for X in (P, Q):
        if np.linalg.svd(X, compute_uv=False)[1] / scale < min_spread:
            return None
    U, _, Vt = np.linalg.svd(P.T @ Q)
    d = np.sign(np.linalg.det(Vt.T @ U.T))
    R = Vt.T @ np.diag([1.0, 1.0, d if d != 0 else 1.0]) @ U.T
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = qc - R @ pc
    return T


# --------------------------------------------------------------------------- max clique
@dataclass(frozen=True)
class Clique:
    """Members (sorted vertex indices) of the clique found, and whether it is proven maximum."""

    members: IntArray
    exact: bool


class _BudgetExceededError(Exception):
    pass


def core_numbers(adj: BoolArray) -> tuple[IntArray, IntArray]:
    """Core number of every vertex and the degeneracy (min-degree removal) order."""
    n = len(adj)
    deg = adj.sum(1).astype(np.int64)
    removed = np.zeros(n, dtype=bool)
    core = np.zeros(n, dtype=np.int64)
    order = np.zeros(n, dtype=np.int64)
    big = np.iinfo(np.int64).max
    k = 0
    for step in range(n):  # one step per vertex (graph algorithm, not a per-point loop)
        v = int(np.argmin(np.where(removed, big, deg)))
        k = max(k, int(deg[v]))
        core[v] = k
        order[step] = v
        removed[v] = True
        deg -= adj[v]
    return core, order


@njit(cache=True, nogil=True)
def _grow_cliques(adj: BoolArray, core: IntArray, rank: IntArray, starts: IntArray) -> IntArray:
    """Greedy cliques from ``starts`` in turn (each adds the candidate of highest ``rank``,
    the first on ties); the largest, padded with -1 (the loop of :func:`_greedy_clique`)."""
    n = adj.shape[0]
    best = np.full(n + 1, -1, np.int64)
    best_size = 0
    clique = np.empty(n + 1, np.int64)
    cand = np.empty(n, np.bool_)
    for v in starts:
        if core[v] + 1 <= best_size:
            break  # sorted by core: no later start can do better
        size = 1
        clique[0] = v
        for w in range(n):
            cand[w] = adj[v, w] and core[w] >= best_size
        while True:
            u = -1
            for w in range(n):
                if cand[w] and (u < 0 or rank[w] > rank[u]):
                    u = w
            if u < 0:
                break
            clique[size] = u
            size += 1
            for w in range(n):
                cand[w] = cand[w] and adj[u, w]
        if size > best_size:
            best_size = size
            best[:size] = clique[:size]
    return best[:best_size]


def _greedy_clique(adj: BoolArray, core: IntArray, max_starts: int = 64) -> list[int]:
    """Best of greedy cliques grown from the ``max_starts`` vertices of highest core number."""
    n = len(adj)
    deg = adj.sum(1)
    rank = (core * (n + 1) + deg).astype(np.int64)  # prefer deep cores, then degree
    starts = np.argsort(-rank, kind="stable")[:max_starts].astype(np.int64)
    grown = _grow_cliques(np.ascontiguousarray(adj, np.bool_), core.astype(np.int64), rank, starts)
    return [int(v) for v in grown]


def _bitsets(adj: BoolArray) -> list[int]:
    packed = np.packbits(adj, axis=1, bitorder="little")
    return [int.from_bytes(row.tobytes(), "little") for row in packed]


class _Mcq:
    """Tomita-Seki MCQ branch and bound on bitsets (vertices pre-sorted by degree)."""

    def __init__(self, nbrs: list[int], lower_bound: int, max_steps: int) -> None:
        self.nbrs = nbrs
        self.size = lower_bound  # only cliques larger than this are of interest
        self.best: list[int] | None = None
        self.max_steps = max_steps
        self.steps = 0

    def _colour(self, P: int) -> tuple[list[int], list[int]]:
        order: list[int] = []
        colours: list[int] = []
        c = 0
        while P:
            c += 1
            Q = P
            while Q:
                low = Q & -Q
                v = low.bit_length() - 1
                Q &= ~self.nbrs[v]
                Q &= ~low
                P &= ~low
                order.append(v)
                colours.append(c)
        return order, colours

    def expand(self, clique: list[int], P: int) -> None:
        self.steps += 1
        if self.steps > self.max_steps:
            raise _BudgetExceededError
        order, colours = self._colour(P)
        for v, c in zip(reversed(order), reversed(colours), strict=True):
            if len(clique) + c <= self.size:
                return
            clique.append(v)
            sub = P & self.nbrs[v]
            if sub:
                self.expand(clique, sub)
            elif len(clique) > self.size:
                self.best = list(clique)
                self.size = len(clique)
            clique.pop()
            P &= ~(1 << v)


def max_clique(adj: BoolArray, exact_limit: int = 100, max_steps: int = 200_000) -> Clique:
    """Maximum clique of a boolean adjacency matrix (symmetrised with AND, diagonal ignored).

    See the module docstring for the method; ``exact`` tells whether optimality is proven.
    """
    a = np.asarray(adj, dtype=bool)
    if a.ndim != 2 or a.shape[0] != a.shape[1]:
        raise ValueError(f"adjacency must be square, got shape {a.shape}")
    n = len(a)
    if n == 0:
        return Clique(np.zeros(0, np.int64), True)
    a = a & a.T
    np.fill_diagonal(a, False)
    core, _ = core_numbers(a)
    best = np.asarray(_greedy_clique(a, core), np.int64)
    keep = np.flatnonzero(core >= len(best))  # a larger clique needs core >= len(best)
    if len(keep) > exact_limit:
        return Clique(np.sort(best), False)
    sub = a[np.ix_(keep, keep)]
    by_degree = np.argsort(-sub.sum(1), kind="stable")
    labels = keep[by_degree]
    search = _Mcq(_bitsets(sub[np.ix_(by_degree, by_degree)]), len(best), max_steps)
    exact = True
    try:
        if len(labels):
            search.expand([], (1 << len(labels)) - 1)
    except _BudgetExceededError:
        exact = False
    if search.best is not None:
        best = labels[np.asarray(search.best, np.int64)]
    return Clique(np.sort(best), exact)


# --------------------------------------------------------------------------- correspondences
def length_consistency_graph(
    src: NDArray[np.floating], dst: NDArray[np.floating], tau: float
) -> BoolArray:
    """``|‖src_i - src_j‖ - ‖dst_i - dst_j‖| < tau`` for every pair (diagonal False)."""
    p = np.asarray(src, dtype=np.float64).reshape(-1, 3)
    q = np.asarray(dst, dtype=np.float64).reshape(-1, 3)
    dp = np.linalg.norm(p[:, None] - p[None], axis=-1)
    dq = np.linalg.norm(q[:, None] - q[None], axis=-1)
    adj = np.abs(dp - dq) < tau
    np.fill_diagonal(adj, False)
    return adj


def consistent_correspondences(
    src: NDArray[np.floating],
    dst: NDArray[np.floating],
    tau: float,
    exact_limit: int = 100,
    max_steps: int = 200_000,
) -> Clique:
    """The largest set of correspondences that agree pairwise in length (max clique)."""
    return max_clique(length_consistency_graph(src, dst, tau), exact_limit, max_steps)


# --------------------------------------------------------------------------- PCM
@dataclass(frozen=True)
class PcmNoise:
    """Noise model of the PCM test (standard deviations, per axis).

    Odometry between two keyframes ``d`` metres apart along the trajectory:
    ``sigma_t * d`` (m) and ``sigma_r * d`` (rad), each session separately. Every loop closure:
    ``floor_t`` (m) and ``floor_r`` (rad), plus its own covariance when given.
    """

    sigma_t: float = 0.02
    sigma_r: float = np.radians(0.02)
    floor_t: float = 0.2
    floor_r: float = np.radians(0.5)


def adjoint(T: F64) -> F64:
    """Adjoint ``(..., 6, 6)`` of ``(..., 4, 4)``, ``[t, r]`` order: ``T exp(x) = exp(Ad x) T``."""
    R = T[..., :3, :3]
    t = T[..., :3, 3]
    tx = np.zeros((*t.shape[:-1], 3, 3))
    tx[..., 0, 1], tx[..., 0, 2] = -t[..., 2], t[..., 1]
    tx[..., 1, 0], tx[..., 1, 2] = t[..., 2], -t[..., 0]
    tx[..., 2, 0], tx[..., 2, 1] = -t[..., 1], t[..., 0]
    out = np.zeros((*T.shape[:-2], 6, 6))
    out[..., :3, :3] = R
    out[..., :3, 3:] = tx @ R
    out[..., 3:, 3:] = R
    return out


def _tangent(E: F64) -> F64:
    """``[t, rotvec]`` of ``(..., 4, 4)`` (first-order se(3) log, exact for the rotation)."""
    rv = Rotation.from_matrix(E[..., :3, :3].reshape(-1, 3, 3)).as_rotvec()
    return np.concatenate([E[..., :3, 3], rv.reshape(*E.shape[:-2], 3)], axis=-1)


def _sandwich(J: F64, S: F64) -> F64:
    return np.einsum("nij,njk,nlk->nil", J, S, J)


def pcm_mahalanobis(
    Z: F64,
    T_odom_a: F64,
    T_odom_b: F64,
    path_a: NDArray[np.floating],
    path_b: NDArray[np.floating],
    noise: PcmNoise,
    Z_cov: F64 | None = None,
    chunk: int = 20_000,
) -> F64:
    """Squared Mahalanobis norm ``(m, m)`` of the PCM residual of every pair of loop closures.

    Loop closure ``k`` links keyframe ``i_k`` of session A to ``j_k`` of B with
    ``Z[k] = T_{i_k j_k}`` (B's sensor in A's sensor frame); ``T_odom_a[k]`` / ``T_odom_b[k]`` are
    the odometry poses ``T_odom_sensor`` of ``i_k`` / ``j_k`` and ``path_a[k]`` / ``path_b[k]``
    their positions (m) along each session's trajectory. For a pair ``(k, l)`` the residual is
    ``E = (Z_k T^B_{j_k j_l})^-1 T^A_{i_k i_l} Z_l`` (identity when consistent); its covariance
    is propagated to first order through the right-perturbation adjoints of the four factors,
    and the *inverse* covariance is applied (``xi^T Sigma^-1 xi`` via a linear solve).
    ``Z_cov`` (m, 6, 6) in ``[t, r]`` adds each loop closure's own covariance to the floor.
    """
    Z = np.asarray(Z, np.float64)
    m = len(Z)
    out = np.zeros((m, m))
    if m < 2:
        return out
    floor = np.diag([noise.floor_t**2] * 3 + [noise.floor_r**2] * 3)
    cov_z = np.broadcast_to(floor, (m, 6, 6)).copy()
    if Z_cov is not None:
        cov_z += np.asarray(Z_cov, np.float64)
    unit = np.array([noise.sigma_t**2] * 3 + [noise.sigma_r**2] * 3)
    inv_a, inv_b = se3.inverse(np.asarray(T_odom_a)), se3.inverse(np.asarray(T_odom_b))
    ii, jj = np.triu_indices(m, 1)
    for start in range(0, len(ii), chunk):
        p, q = ii[start : start + chunk], jj[start : start + chunk]
        TA = inv_a[p] @ np.asarray(T_odom_a)[q]
        TB = inv_b[p] @ np.asarray(T_odom_b)[q]
        dA = np.abs(np.asarray(path_a)[q] - np.asarray(path_a)[p])
        dB = np.abs(np.asarray(path_b)[q] - np.asarray(path_b)[p])
        E = se3.inverse(Z[p] @ TB) @ TA @ Z[q]
        xi = _tangent(E)
        cov_TA = unit[None] * (dA**2)[:, None]
        cov_TB = unit[None] * (dB**2)[:, None]
        J_TA = adjoint(se3.inverse(Z[q]))
        J_Zk = adjoint(se3.inverse(Z[q]) @ se3.inverse(TA) @ Z[p])
        J_TB = adjoint(se3.inverse(E))
        S = (
            cov_z[q]
            + np.einsum("nij,nj,nkj->nik", J_TA, cov_TA, J_TA)
            + _sandwich(J_Zk, cov_z[p])
            + np.einsum("nij,nj,nkj->nik", J_TB, cov_TB, J_TB)
        )
        d2 = np.einsum("ni,ni->n", xi, np.linalg.solve(S, xi[..., None])[..., 0])
        out[p, q] = d2
        out[q, p] = d2
    return out


def pcm_threshold(quantile: float, dof: int = 6) -> float:
    """Chi-square quantile for the squared Mahalanobis norm (e.g. 16.81 for 99 %, 6 dof)."""
    return float(chi2.ppf(quantile, dof))


def pcm_adjacency(d2: F64, quantile: float = 0.99) -> BoolArray:
    """Consistency graph: pairs whose squared Mahalanobis norm passes the chi-square test."""
    adj = np.asarray(d2) < pcm_threshold(quantile)
    np.fill_diagonal(adj, False)
    return adj


# --------------------------------------------------------------------------- cycles
def chain_covariance(factors: F64, covariances: F64) -> F64:
    """First-order covariance ``(c, 6, 6)`` of the products ``X_1 ... X_n`` of ``(c, n, 4, 4)``.

    Each factor is perturbed on the right, ``X_i exp(d_i)`` with ``cov(d_i) = covariances[:, i]``
    (``[t, r]`` order); the product's perturbation is ``sum_i Ad((X_{i+1} ... X_n)^-1) d_i``.
    """
    c, n = factors.shape[:2]
    total = np.zeros((c, 6, 6))
    tail = np.tile(np.eye(4), (c, 1, 1))  # X_{i+1} ... X_n
    for i in range(n - 1, -1, -1):
        J = adjoint(se3.inverse(tail))
        total += _sandwich(J, covariances[:, i])
        tail = factors[:, i] @ tail
    return total


def cycle_mahalanobis(factors: F64, covariances: F64) -> F64:
    """Squared Mahalanobis norm ``(c,)`` of ``Log(X_1 ... X_n)`` for each of ``c`` cycles.

    ``factors`` ``(c, n, 4, 4)`` are the transforms met walking around a cycle (identity when
    consistent), ``covariances`` ``(c, n, 6, 6)`` theirs, ``[t, r]`` order.
    """
    E = factors[:, 0]
    for i in range(1, factors.shape[1]):
        E = E @ factors[:, i]
    xi = _tangent(E)
    S = chain_covariance(factors, covariances)
    return np.asarray(np.einsum("ni,ni->n", xi, np.linalg.solve(S, xi[..., None])[..., 0]))


def odometry_covariance(path_m: F64, noise: PcmNoise) -> F64:
    """``(c, 6, 6)`` covariance of odometry segments ``path_m`` metres long (PCM's model)."""
    unit = np.array([noise.sigma_t**2] * 3 + [noise.sigma_r**2] * 3)
    return np.asarray(
        unit[None, :, None] * np.eye(6)[None] * (np.asarray(path_m) ** 2)[:, None, None]
    )


def inverse_covariance(T: F64, cov: F64) -> F64:
    """Covariance of ``T^-1`` for ``T exp(d)``, ``cov(d) = cov``: ``Ad(T) cov Ad(T)^T``."""
    return _sandwich(adjoint(T), cov)
