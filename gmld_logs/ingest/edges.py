"""Pose-graph edges of a session: the odometry chain, or a g2o file's edges."""

from __future__ import annotations

from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from gmld_logs.errors import LogContentError
from gmld_logs.geometry.se3 import inverse


def default_information(sigma_translation: float, sigma_rotation_deg: float) -> NDArray[np.float64]:
    """Diagonal 6x6 information for the given sigmas (order tx, ty, tz, rx, ry, rz)."""
    sr = np.deg2rad(sigma_rotation_deg)
    return np.diag([sigma_translation**-2] * 3 + [sr**-2] * 3)


def information_from_covariance(cov: NDArray[np.float64] | None) -> NDArray[np.float64] | None:
    """Inverse of a message covariance; `None` when absent, zero or not positive-definite."""
    if cov is None or not np.any(cov):
        return None
    sym = 0.5 * (cov + cov.T)
    try:
        np.linalg.cholesky(sym)
    except np.linalg.LinAlgError:
        return None
    return np.asarray(np.linalg.inv(sym), dtype=np.float64)


def odometry_edges(
    T_odom_sensor: NDArray[np.float64],
    covariances: list[NDArray[np.float64] | None],
    default_info: NDArray[np.float64],
) -> tuple[NDArray[np.float64], NDArray[np.float64], int]:
    """Between-edges over consecutive keyframes: ``(T_from_to, information, n_from_covariance)``.

    The information of edge i -> i+1 is the inverse of the covariance carried by the pose message
    of keyframe i+1 (read as the covariance of that step) when it is positive-definite, else the
    default.
    """
    n = len(T_odom_sensor)
    if n < 2:
        return np.zeros((0, 4, 4)), np.zeros((0, 6, 6)), 0
    T_from_to = inverse(T_odom_sensor[:-1]) @ T_odom_sensor[1:]
    infos = []
    from_cov = 0
    for cov in covariances[1:]:
        info = information_from_covariance(cov)
        from_cov += info is not None
        infos.append(default_info if info is None else info)
    return T_from_to, np.stack(infos), from_cov


def g2o_edges(
    path: Path, n_keyframes: int
) -> tuple[NDArray[np.int64], NDArray[np.int64], NDArray[np.float64], NDArray[np.float64]]:
    """Edges of a g2o file whose vertices are the session's keyframes in stamp order."""
    from gmld_logs.io.g2o import read_g2o

    graph = read_g2o(path)
    if len(graph.vertex_ids) != n_keyframes:
        raise LogContentError(
            f"{path}: {len(graph.vertex_ids)} vertices but the log gave "
            f"{n_keyframes} keyframes; the g2o vertices must be the keyframes"
        )
    return (
        graph.indices(graph.edges_from),
        graph.indices(graph.edges_to),
        graph.T_from_to,
        graph.information,
    )
