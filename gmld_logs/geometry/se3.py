"""SE(3) helpers on 4x4 matrices and (x, y, z, w) quaternions, vectorised over leading axes.

Transforms are named ``T_target_source`` so that ``T_map_sensor @ p_sensor`` reads right.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray
from scipy.spatial.transform import Rotation, Slerp

F64 = NDArray[np.float64]


def from_translation_quaternion(translation: F64, quaternion_xyzw: F64) -> F64:
    """Build ``(..., 4, 4)`` transforms from ``(..., 3)`` translations and ``(..., 4)`` quaternions.

    Quaternions are normalised; a zero quaternion raises ``ValueError``.
    """
    translation = np.asarray(translation, dtype=np.float64)
    quaternion_xyzw = np.asarray(quaternion_xyzw, dtype=np.float64)
    lead = translation.shape[:-1]
    out = np.zeros((*lead, 4, 4))
    rot = Rotation.from_quat(quaternion_xyzw.reshape(-1, 4)).as_matrix()
    out[..., :3, :3] = rot.reshape(*lead, 3, 3)
    out[..., :3, 3] = translation
    out[..., 3, 3] = 1.0
    return out


def to_translation_quaternion(T: F64) -> tuple[F64, F64]:
    """Split ``(..., 4, 4)`` transforms into translations and (x, y, z, w) quaternions (w >= 0)."""
    T = np.asarray(T, dtype=np.float64)
    lead = T.shape[:-2]
    quat = Rotation.from_matrix(T[..., :3, :3].reshape(-1, 3, 3)).as_quat()
    quat = np.where(quat[:, 3:4] < 0, -quat, quat)
    return T[..., :3, 3].copy(), quat.reshape(*lead, 4)


def inverse(T: F64) -> F64:
    """Invert rigid transforms ``(..., 4, 4)`` exactly (transpose rotation, rotate translation)."""
    T = np.asarray(T, dtype=np.float64)
    out = np.zeros_like(T)
    rot_t = np.swapaxes(T[..., :3, :3], -1, -2)
    out[..., :3, :3] = rot_t
    out[..., :3, 3] = -np.einsum("...ij,...j->...i", rot_t, T[..., :3, 3])
    out[..., 3, 3] = 1.0
    return out


def transform_points(T: F64, points: NDArray[np.floating]) -> F64:
    """Apply one ``(4, 4)`` transform to ``(N, 3)`` points, in float64."""
    pts = np.asarray(points, dtype=np.float64)
    return pts @ T[:3, :3].T + T[:3, 3]


def rotation_angle(T: F64) -> F64:
    """Rotation angle in radians of ``(..., 4, 4)`` transforms."""
    trace = np.trace(np.asarray(T)[..., :3, :3], axis1=-2, axis2=-1)
    return np.arccos(np.clip((trace - 1.0) / 2.0, -1.0, 1.0))


def interpolate(stamps_ns: NDArray[np.int64], poses: F64, query_ns: NDArray[np.int64]) -> F64:
    """Interpolate poses at ``query_ns``: SLERP for rotation, linear for translation.

    ``stamps_ns`` must be strictly increasing and bracket every query.
    """
    stamps = np.asarray(stamps_ns, dtype=np.int64)
    query = np.asarray(query_ns, dtype=np.int64)
    base = stamps[0]
    t = (stamps - base).astype(np.float64)
    tq = (query - base).astype(np.float64)
    slerp = Slerp(t, Rotation.from_matrix(poses[:, :3, :3]))
    out = np.zeros((len(query), 4, 4))
    out[:, :3, :3] = slerp(tq).as_matrix()
    for axis in range(3):
        out[:, axis, 3] = np.interp(tq, t, poses[:, axis, 3])
    out[:, 3, 3] = 1.0
    return out
