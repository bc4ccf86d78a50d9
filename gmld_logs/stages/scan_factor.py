"""GICP scan-matching cost between two keyframes as a gtsam factor (paper III-G).

The cost of a pair (target keyframe ``i``, source keyframe ``j``) is small_gicp's GICP cost of the
source cloud brought into the target frame by ``delta = T_i^-1 T_j``:

    E(delta) = sum_k 0.5 r_k^T M_k r_k,  r_k = mu_t[c_k] - delta p_k,
    M_k = (C_t[c_k] + R C_s[k] R^T)^-1,

over the source points whose nearest target point ``c_k`` lies within ``max_distance``. Its
Gauss-Newton system ``H = sum J_k^T M_k J_k``, ``b = sum J_k^T M_k r_k`` with
``J_k = [R hat(p_k), -R]`` is the one small_gicp linearises, in its tangent order
``[rx, ry, rz, tx, ty, tz]`` (a right perturbation ``delta exp(xi)``, also gtsam's Pose3 order).

``gtsam.CustomFactor`` wants a residual vector and its Jacobians. A 7-row whitened residual
reproduces the quadratic model exactly: with ``H = V diag(l) V^T``, rows ``sqrt(l) V^T`` for the
source pose, ``r_1..6 = V^T b / sqrt(l)`` and ``r_7 = sqrt(2 E - b^T H^+ b)`` give
``J^T J = H``, ``J^T r = b`` and ``0.5 |r|^2 = E``. The target pose's Jacobian is
``-J Ad(delta^-1)`` because ``(T_i exp(xi))^-1 T_j = delta exp(-Ad(delta^-1) xi)``. Everything is
scaled by ``scale`` (0.01 in the paper). Correspondences and Mahalanobis matrices are refreshed
at every linearisation; the error evaluations between two linearisations (Levenberg-Marquardt
trying steps) keep them, as gtsam_points' factors do with a fused-covariance cache. With them
fixed the cost is an exact quadratic in ``T[:3, :4]`` (:class:`GicpQuadratic`), so those
evaluations cost nothing per point. The factors build it in one numba pass over the
correspondences (:func:`gicp_expansion`); :func:`find_correspondences` and
:func:`gicp_quadratic` are the same computation in numpy, kept as its reference.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import gtsam
import numpy as np
import small_gicp
from numpy.typing import NDArray

from gmld_logs.geometry.se3 import inverse
from gmld_logs.geometry.voxel import voxel_downsample
from gmld_logs.stages.gicp_kernel import quadratic_terms

F64 = NDArray[np.float64]
I64 = NDArray[np.int64]


@dataclass(frozen=True)
class GicpCloud:
    """A voxelised keyframe cloud with GICP covariances and a kd-tree, in the sensor frame."""

    points: F64  # (n, 3)
    covariances: F64  # (n, 3, 3)
    tree: Any  # small_gicp.KdTree over ``points``

    @classmethod
    def from_points(
        cls,
        points: NDArray[np.floating],
        voxel: float | None,
        num_neighbors: int = 20,
        num_threads: int = 1,
    ) -> GicpCloud:
        """Voxelise ``points`` (mean per voxel; ``None``: as given) and estimate small_gicp's
        regularised covariances.

        small_gicp sets each covariance to its plane-like form (eigenvalues 1e-3, 1, 1) and to the
        identity where fewer than 5 neighbours exist.
        """
        pts = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        if voxel is not None:
            (down,) = voxel_downsample(pts, voxel)
            pts = down.astype(np.float64)
        cloud = small_gicp.PointCloud(pts)
        tree = small_gicp.KdTree(cloud, num_threads=num_threads)
        if len(pts):
            small_gicp.estimate_covariances(
                cloud, tree, num_neighbors=num_neighbors, num_threads=num_threads
            )
            covs = np.asarray(cloud.covs(), dtype=np.float64)[:, :3, :3].copy()
            # A tree of the points alone: the first one keeps ``cloud`` and its 4 x 4
            # covariances (128 bytes a point, copied above) alive.
            tree = small_gicp.KdTree(pts, num_threads=num_threads)
        else:
            covs = np.zeros((0, 3, 3))
        return cls(pts, covs, tree)

    def __len__(self) -> int:
        return len(self.points)


@dataclass(frozen=True)
class Correspondences:
    """Source points with a target neighbour and their Mahalanobis matrices (target frame)."""

    source: I64  # (m,) indices into the source cloud
    target: I64  # (m,) indices into the target cloud
    mahalanobis: F64  # (m, 3, 3)


@dataclass(frozen=True)
class GicpLinearization:
    """small_gicp's ``H``, ``b`` (order rx, ry, rz, tx, ty, tz) and ``error`` (0.5 r^T M r)."""

    H: F64  # (6, 6)
    b: F64  # (6,)
    error: float
    num_inliers: int


def _hat(v: F64) -> F64:
    """Skew matrices ``(n, 3, 3)`` of ``(n, 3)`` vectors."""
    out = np.zeros((*v.shape[:-1], 3, 3))
    out[..., 0, 1] = -v[..., 2]
    out[..., 0, 2] = v[..., 1]
    out[..., 1, 0] = v[..., 2]
    out[..., 1, 2] = -v[..., 0]
    out[..., 2, 0] = -v[..., 1]
    out[..., 2, 1] = v[..., 0]
    return out


def adjoint(T: F64) -> F64:
    """Adjoint ``(6, 6)`` of a 4x4 transform in the tangent order ``[rx, ry, rz, tx, ty, tz]``.

    ``T exp(xi) T^-1 = exp(Ad(T) xi)``; the same matrix as gtsam's ``Pose3.AdjointMap``.
    """
    R = T[:3, :3]
    out = np.zeros((6, 6))
    out[:3, :3] = R
    out[3:, 3:] = R
    out[3:, :3] = _hat(T[:3, 3]) @ R
    return out


def nearest_neighbors(
    tree: Any, queries: F64, max_distance: float, num_threads: int = 1
) -> tuple[I64, F64]:
    """Nearest neighbour of each query in ``tree``: ``(index or -1, squared distance)``.

    Neighbours farther than ``max_distance`` get index -1.
    """
    if len(queries) == 0:
        return np.zeros(0, np.int64), np.zeros(0)
    idx, sq = tree.batch_knn_search(np.ascontiguousarray(queries), 1, num_threads=num_threads)
    index = np.asarray(idx, dtype=np.uint64)[:, 0]
    sq_dist = np.asarray(sq, dtype=np.float64)[:, 0]
    valid = (index != np.iinfo(np.uint64).max) & (sq_dist < max_distance**2)
    out = np.where(valid, index, 0).astype(np.int64)
    out[~valid] = -1
    return out, sq_dist


def _inverse_sym3(S: F64) -> F64:
    """Inverses of symmetric positive-definite ``(n, 3, 3)`` matrices (adjugate / determinant)."""
    a, b, c = S[:, 0, 0], S[:, 0, 1], S[:, 0, 2]
    d, e, f = S[:, 1, 1], S[:, 1, 2], S[:, 2, 2]
    c00, c01, c02 = d * f - e * e, c * e - b * f, b * e - c * d
    c11, c12, c22 = a * f - c * c, b * c - a * e, a * d - b * b
    inv_det = 1.0 / (a * c00 + b * c01 + c * c02)
    out = np.empty_like(S)
    out[:, 0, 0], out[:, 0, 1], out[:, 0, 2] = c00, c01, c02
    out[:, 1, 0], out[:, 1, 1], out[:, 1, 2] = c01, c11, c12
    out[:, 2, 0], out[:, 2, 1], out[:, 2, 2] = c02, c12, c22
    return out * inv_det[:, None, None]


def _rotate_covariances(R: F64, C: F64) -> F64:
    """``R C_k R^T`` for symmetric ``(n, 3, 3)`` ``C`` with two plain matrix products."""
    n = len(C)
    CRt = (C.reshape(-1, 3) @ R.T).reshape(n, 3, 3)  # C R^T; its transpose is R C
    return (np.swapaxes(CRt, 1, 2).reshape(-1, 3) @ R.T).reshape(n, 3, 3)


def find_correspondences(
    target: GicpCloud,
    source: GicpCloud,
    T_target_source: F64,
    max_distance: float,
    num_threads: int = 1,
) -> Correspondences:
    """Nearest target point of every source point under ``T_target_source``, within range,
    with the Mahalanobis matrices ``(C_t + R C_s R^T)^-1`` at that pose."""
    R = T_target_source[:3, :3]
    moved = source.points @ R.T + T_target_source[:3, 3]
    index, _ = nearest_neighbors(target.tree, moved, max_distance, num_threads)
    src = np.flatnonzero(index >= 0)
    tgt = index[src]
    fused = target.covariances[tgt] + _rotate_covariances(R, source.covariances[src])
    return Correspondences(src, tgt, _inverse_sym3(fused))


def gicp_error(
    target: GicpCloud, source: GicpCloud, T_target_source: F64, corr: Correspondences
) -> float:
    """GICP cost ``sum 0.5 r^T M r`` with the given correspondences and Mahalanobis matrices."""
    R = T_target_source[:3, :3]
    moved = source.points[corr.source] @ R.T + T_target_source[:3, 3]
    res = target.points[corr.target] - moved
    return float(0.5 * np.einsum("ni,nij,nj->", res, corr.mahalanobis, res))


@dataclass(frozen=True)
class GicpQuadratic:
    """The GICP cost with fixed correspondences and Mahalanobis matrices, exactly.

    With ``X = T[:3, :4]`` the residuals ``mu_t - X [p; 1]`` are linear in ``X``, so the cost is
    ``E(X) = E0 - <G, X - X0> + 0.5 vec(X - X0)^T Q vec(X - X0)`` (``Q = sum M (x) p p^T``):
    evaluating it at another pose costs nothing per point, and its Gauss-Newton system in the
    tangent ``xi`` of ``T exp(xi)`` is ``H = D^T Q D``, ``b = -D^T vec(G)`` with
    ``D = d vec(X) / d xi``: the same ``H``, ``b`` as the per-point sums.
    """

    X0: F64  # (3, 4)
    E0: float
    G: F64  # (3, 4)
    Q: F64  # (12, 12), row-major vec of (3, 4)
    num_inliers: int

    def error(self, T_target_source: F64) -> float:
        """The cost at another pose (never below zero)."""
        d = (T_target_source[:3, :4] - self.X0).reshape(12)
        return max(self.E0 - float(self.G.reshape(12) @ d) + 0.5 * float(d @ self.Q @ d), 0.0)

    def linearization(self) -> GicpLinearization:
        """``H``, ``b`` (order rx, ry, rz, tx, ty, tz) and error at ``X0``."""
        R = self.X0[:, :3]
        dX = np.zeros((3, 4, 6))  # d X / d xi: [R hat(w), R v]
        dX[:, :3, :3] = np.einsum("ij,kjl->ilk", R, _hat(np.eye(3)))
        dX[:, 3, 3:] = R
        D = dX.reshape(12, 6)
        H = D.T @ self.Q @ D
        return GicpLinearization(
            0.5 * (H + H.T), -D.T @ self.G.reshape(12), self.E0, self.num_inliers
        )


def gicp_quadratic(
    target: GicpCloud, source: GicpCloud, T_target_source: F64, corr: Correspondences
) -> GicpQuadratic:
    """The exact quadratic form of the GICP cost around ``T_target_source`` (fixed ``corr``)."""
    X0 = np.array(T_target_source[:3, :4], dtype=np.float64)
    n = len(corr.source)
    p = np.ones((n, 4))
    p[:, :3] = source.points[corr.source]
    res = target.points[corr.target] - p @ X0.T
    Mr = np.einsum("nij,nj->ni", corr.mahalanobis, res)
    G = Mr.T @ p
    outer = (p[:, :, None] * p[:, None, :]).reshape(n, 16)
    S = (corr.mahalanobis.reshape(n, 9).T @ outer).reshape(3, 3, 4, 4)  # (a, c, b, d)
    Q = S.transpose(0, 2, 1, 3).reshape(12, 12)
    return GicpQuadratic(X0, 0.5 * float(np.sum(Mr * res)), G, 0.5 * (Q + Q.T), n)


def gicp_expansion(
    target: GicpCloud,
    source: GicpCloud,
    T_target_source: F64,
    max_distance: float,
    num_threads: int = 1,
) -> GicpQuadratic:
    """:func:`find_correspondences` then :func:`gicp_quadratic` in one pass over the
    correspondences (:mod:`gmld_logs.stages.gicp_kernel`): the same expansion to rounding,
    without the (m, 3, 3) intermediates."""
    X0 = np.array(T_target_source[:3, :4], dtype=np.float64)
    moved = source.points @ X0[:, :3].T + X0[:, 3]
    index, _ = nearest_neighbors(target.tree, moved, max_distance, num_threads)
    E0, G, Q, n = quadratic_terms(
        source.points, source.covariances, target.points, target.covariances, index, X0
    )
    return GicpQuadratic(X0, E0, G, Q, n)


def gicp_linearize(
    target: GicpCloud, source: GicpCloud, T_target_source: F64, corr: Correspondences
) -> GicpLinearization:
    """Gauss-Newton ``H``, ``b`` and error at ``T_target_source`` (small_gicp's conventions)."""
    return gicp_quadratic(target, source, T_target_source, corr).linearization()


def whitened_system(lin: GicpLinearization, scale: float = 1.0) -> tuple[F64, F64]:
    """``(J (7, 6), r (7,))`` with ``J^T J = s H``, ``J^T r = s b`` and ``0.5 |r|^2 = s E``.

    Directions of ``H`` with eigenvalue below ``1e-12 * max`` carry no information and get zero
    rows (``b`` has no component there, being a sum of the same per-point rows).
    """
    J = np.zeros((7, 6))
    r = np.zeros(7)
    if lin.num_inliers == 0:
        return J, r
    H = scale * lin.H
    b = scale * lin.b
    eig, V = np.linalg.eigh(H)
    keep = eig > 1e-12 * max(float(eig[-1]), 1e-300)
    sq = np.sqrt(np.where(keep, eig, 1.0))
    proj = V.T @ b
    J[:6] = np.where(keep, sq, 0.0)[:, None] * V.T
    r[:6] = np.where(keep, proj / sq, 0.0)
    r[6] = np.sqrt(max(2.0 * scale * lin.error - float(r[:6] @ r[:6]), 0.0))
    return J, r


class ScanMatchingFactor:
    """Callback state of one GICP factor: clouds, keys, settings, the current correspondences.

    Correspondences and Mahalanobis matrices are searched afresh at every linearisation (the
    Jacobian call). An error-only call (Levenberg-Marquardt trying a step) reuses those of the
    last linearisation, so the error it sees is the cost whose quadratic model it solved; before
    the first linearisation an error-only call searches them at its own pose.
    """

    def __init__(
        self,
        key_target: int,
        key_source: int,
        target: GicpCloud,
        source: GicpCloud,
        max_distance: float = 1.0,
        scale: float = 0.01,
        num_threads: int = 1,
    ) -> None:
        self.key_target = key_target
        self.key_source = key_source
        self.target = target
        self.source = source
        self.max_distance = max_distance
        self.scale = scale
        self.num_threads = num_threads
        self._corr_at: bytes = b""
        self._quadratic: GicpQuadratic | None = None
        self.linearizations = 0

    @property
    def inliers(self) -> int:
        """Correspondences found at the last search (0 before any)."""
        return 0 if self._quadratic is None else self._quadratic.num_inliers

    def refresh(self, delta: F64) -> GicpQuadratic:
        """Search correspondences at ``delta`` (kept when already searched at this very pose)
        and expand the cost around it. Only the expansion is kept (12 x 12 figures, where the
        correspondences and their Mahalanobis matrices take about 90 bytes each)."""
        tag = delta.tobytes()
        if self._quadratic is None or tag != self._corr_at:
            self._corr_at = tag
            self._quadratic = gicp_expansion(
                self.target, self.source, delta, self.max_distance, self.num_threads
            )
        return self._quadratic

    def evaluate(self, pose_target: F64, pose_source: F64) -> tuple[F64, F64, F64]:
        """Linearise at the two poses (4x4, map frame), refreshing the correspondences:
        ``(r (7,), J_target (7, 6), J_source (7, 6))``."""
        delta = inverse(pose_target) @ pose_source
        lin = self.refresh(delta).linearization()
        self.linearizations += 1
        J, r = whitened_system(lin, self.scale)
        return r, -J @ adjoint(inverse(delta)), J

    def error_vector(self, pose_target: F64, pose_source: F64) -> F64:
        """A residual with the right norm only, ``[0, ..., sqrt(2 s E)]``, with the
        correspondences of the last linearisation."""
        delta = inverse(pose_target) @ pose_source
        quadratic = self._quadratic if self._quadratic is not None else self.refresh(delta)
        r = np.zeros(7)
        r[6] = np.sqrt(2.0 * self.scale * quadratic.error(delta))
        return r

    def __call__(self, this: Any, values: Any, jacobians: Any) -> F64:
        """The ``gtsam.CustomFactor`` callback."""
        pose_t = values.atPose3(self.key_target).matrix()
        pose_s = values.atPose3(self.key_source).matrix()
        if jacobians is None:
            return self.error_vector(pose_t, pose_s)
        r, J_t, J_s = self.evaluate(pose_t, pose_s)
        jacobians[0] = J_t
        jacobians[1] = J_s
        return r

    def factor(self) -> Any:
        """The ``gtsam.CustomFactor`` (unit noise: the residual is already whitened)."""
        return gtsam.CustomFactor(
            gtsam.noiseModel.Unit.Create(7), [self.key_target, self.key_source], self
        )


def scan_matching_factor(
    key_target: int,
    key_source: int,
    target: GicpCloud,
    source: GicpCloud,
    max_distance: float = 1.0,
    scale: float = 0.01,
    num_threads: int = 1,
) -> tuple[Any, ScanMatchingFactor]:
    """A ``gtsam.CustomFactor`` for the GICP cost of ``source`` against ``target``, and its state.

    Keys are the gtsam keys of the target and source keyframe poses (T_map_sensor).
    """
    state = ScanMatchingFactor(
        key_target, key_source, target, source, max_distance, scale, num_threads
    )
    return state.factor(), state
