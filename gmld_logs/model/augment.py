"""Training augmentation (method notes, "Losses"): a random rigid motion (yaw +-180 deg,
roll/pitch +-3 deg, translation +-2/+-2/+-1 m), dropping 10 % of the points and Gaussian jitter
(sigma 0.01 m). Deterministic given a ``numpy.random.Generator``.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray
from scipy.spatial.transform import Rotation

from gmld_logs.geometry.se3 import inverse

F64 = NDArray[np.float64]


def random_rigid(
    rng: np.random.Generator,
    yaw_deg: float = 180.0,
    roll_pitch_deg: float = 3.0,
    translation: tuple[float, float, float] = (2.0, 2.0, 1.0),
) -> F64:
    """A ``(4, 4)`` rigid transform: yaw, pitch, roll uniform in ``+-yaw_deg``/``+-roll_pitch_deg``
    (``R = Rz(yaw) Ry(pitch) Rx(roll)``), translation uniform in ``+-translation`` per axis."""
    yaw = rng.uniform(-yaw_deg, yaw_deg)
    pitch, roll = rng.uniform(-roll_pitch_deg, roll_pitch_deg, size=2)
    T = np.eye(4)
    T[:3, :3] = Rotation.from_euler("ZYX", [yaw, pitch, roll], degrees=True).as_matrix()
    T[:3, 3] = rng.uniform(-1.0, 1.0, size=3) * np.asarray(translation, dtype=np.float64)
    return T


def augment_cloud(
    points: NDArray[np.floating],
    rng: np.random.Generator,
    drop: float = 0.1,
    jitter_sigma: float = 0.01,
) -> NDArray[np.float32]:
    """Drop ``round(drop * n)`` random points (order of the rest kept) and add Gaussian jitter.

    ``(n, 3)`` -> ``(m, 3)`` float32.
    """
    if not 0.0 <= drop < 1.0:
        raise ValueError(f"drop must be in [0, 1), got {drop}")
    pts = np.asarray(points, dtype=np.float32).reshape(-1, 3)
    keep = len(pts) - round(drop * len(pts))
    idx = np.sort(rng.permutation(len(pts))[:keep])
    out = pts[idx]
    if jitter_sigma > 0:
        out = out + rng.normal(0.0, jitter_sigma, size=out.shape).astype(np.float32)
    return out


def transform_cloud(T: F64, points: NDArray[np.floating]) -> NDArray[np.float32]:
    """Apply a ``(4, 4)`` transform to ``(n, 3)`` points (computed in float64, float32 out)."""
    pts = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    return (pts @ T[:3, :3].T + T[:3, 3]).astype(np.float32)


def augment_pair(
    points_a: NDArray[np.floating],
    points_b: NDArray[np.floating],
    T_b_a: F64,
    rng: np.random.Generator,
    rigid: bool = True,
    drop: float = 0.1,
    jitter_sigma: float = 0.01,
    roll_pitch_deg: float = 3.0,
) -> tuple[NDArray[np.float32], NDArray[np.float32], F64]:
    """Augment both clouds and keep the ground truth exact.

    With rigid motions ``A`` and ``B`` (``a' = A a``, ``b' = B b``) the new ground truth is
    ``T_b'a' = B T_b_a A^-1``. Returns ``(points_a', points_b', T_b'a')``.
    """
    A = random_rigid(rng, roll_pitch_deg=roll_pitch_deg) if rigid else np.eye(4)
    B = random_rigid(rng, roll_pitch_deg=roll_pitch_deg) if rigid else np.eye(4)
    a = transform_cloud(A, augment_cloud(points_a, rng, drop, jitter_sigma))
    b = transform_cloud(B, augment_cloud(points_b, rng, drop, jitter_sigma))
    return a, b, B @ np.asarray(T_b_a, dtype=np.float64) @ inverse(A)
