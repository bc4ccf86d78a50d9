"""Ray-cast LiDAR scans of a ``World``: one vectorised ``cast_rays`` call per scan.

Measured range = true range + N(0, sigma) along the ray; a return is kept when the ray hits
the mesh, survives random dropout and its measured range is within [min_range, max_range].

Intensity (float32 in [0, 1]) is a simple Lambertian model with range fall-off::

    intensity = reflectance * |cos(incidence)| / (1 + (range / INTENSITY_R0)**2)

with ``reflectance`` the per-triangle value of the world (set by the surface class).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import open3d as o3d
from numpy.typing import NDArray

from gmld_logs.sim.sensors import LidarSensor, ray_directions
from gmld_logs.sim.world import World

__all__ = ["INTENSITY_R0", "Scan", "scan"]

INTENSITY_R0 = 60.0


@dataclass(frozen=True)
class Scan:
    """One LiDAR sweep in the sensor frame.

    Organised: ``xyz`` (beams, columns, 3) with NaN where there is no return and ``intensity``,
    ``ring``, ``column``, ``label`` of shape (beams, columns) (intensity NaN, label 0 there).
    Unorganised: only returns, ordered by ring then column; ``xyz`` (N, 3), the rest (N,).
    ``label`` is the ``LABELS`` code of the surface hit (exact ground truth).
    """

    xyz: NDArray[np.float32]
    intensity: NDArray[np.float32]
    ring: NDArray[np.int16]
    column: NDArray[np.int16]
    label: NDArray[np.uint8]
    organized: bool

    @property
    def valid(self) -> NDArray[np.bool_]:
        """Mask of real returns (all True for an unorganised scan)."""
        return np.asarray(np.isfinite(self.xyz[..., 0]))

    @property
    def n_points(self) -> int:
        """Number of returns."""
        return int(self.valid.sum())


def _rays(T_world_sensor: NDArray[np.floating], dirs: NDArray[np.float32]) -> NDArray[np.float32]:
    """(N, 6) float32 rays: sensor origin and world-frame unit directions."""
    T = np.asarray(T_world_sensor, dtype=np.float64)
    if T.shape != (4, 4):
        raise ValueError(f"T_world_sensor must be 4x4, got {T.shape}")
    rays = np.empty((len(dirs), 6), dtype=np.float32)
    rays[:, :3] = T[:3, 3]
    R = T[:3, :3].astype(np.float32)
    # Element-wise on purpose: a BLAS matmul here stalls behind open3d's worker threads.
    for a in range(3):
        rays[:, 3 + a] = dirs[:, 0] * R[a, 0] + dirs[:, 1] * R[a, 1] + dirs[:, 2] * R[a, 2]
    return rays


def scan(
    world: World,
    T_world_sensor: NDArray[np.floating],
    sensor: LidarSensor,
    rng: np.random.Generator,
    *,
    organized: bool = False,
) -> Scan:
    """Simulate one sweep of ``sensor`` at pose ``T_world_sensor``; points in the sensor frame."""
    dirs = ray_directions(sensor).reshape(-1, 3)
    rays = _rays(T_world_sensor, dirs)
    hit = world.scene.cast_rays(o3d.core.Tensor.from_numpy(rays))
    t_hit = hit["t_hit"].numpy()
    n = len(dirs)
    measured = t_hit + rng.standard_normal(n, dtype=np.float32) * np.float32(sensor.range_sigma)
    keep = rng.random(n, dtype=np.float32) >= np.float32(sensor.dropout)
    keep &= (measured >= sensor.min_range) & (measured <= sensor.max_range)  # False for inf
    idx = np.flatnonzero(keep)
    r = measured[idx]
    tri = hit["primitive_ids"].numpy()[idx]
    normals = np.take(hit["primitive_normals"].numpy(), idx, axis=0)
    ray_dir = np.take(rays, idx, axis=0)
    cos_inc = np.abs(
        normals[:, 0] * ray_dir[:, 3]
        + normals[:, 1] * ray_dir[:, 4]
        + normals[:, 2] * ray_dir[:, 5]
    )
    inten = world.reflectance[tri] * cos_inc / (1.0 + (r * np.float32(1.0 / INTENSITY_R0)) ** 2)
    xyz = np.empty((len(idx), 3), dtype=np.float32)
    for c in range(3):  # column-wise: much faster than a broadcast over a fancy-indexed (n, 3)
        np.multiply(dirs[:, c][idx], r, out=xyz[:, c])
    label = world.labels[tri]
    if not organized:
        ring, column = np.divmod(idx.astype(np.int32), np.int32(sensor.columns))
        return Scan(
            xyz,
            inten.astype(np.float32),
            ring.astype(np.int16),
            column.astype(np.int16),
            label,
            False,
        )
    return _organize(sensor, idx, xyz, inten, label)


def _organize(
    sensor: LidarSensor,
    idx: NDArray[np.intp],
    xyz: NDArray[np.float32],
    inten: NDArray[np.float32],
    label: NDArray[np.uint8],
) -> Scan:
    """Scatter returns into (beams, columns) images."""
    shape = (sensor.beams, sensor.columns)
    n = shape[0] * shape[1]
    grid_xyz = np.full((n, 3), np.nan, dtype=np.float32)
    grid_xyz[idx] = xyz
    grid_i = np.full(n, np.nan, dtype=np.float32)
    grid_i[idx] = inten
    grid_l = np.zeros(n, dtype=np.uint8)
    grid_l[idx] = label
    ring, column = np.indices(shape, dtype=np.int16)
    return Scan(
        grid_xyz.reshape(*shape, 3),
        grid_i.reshape(shape),
        ring,
        column,
        grid_l.reshape(shape),
        True,
    )
