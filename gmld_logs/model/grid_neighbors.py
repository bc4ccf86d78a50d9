"""Radius-bounded nearest neighbours on a uniform grid (numba): the neighbour lists of the
KPConv pyramid.

The pyramid asks, at every stage, for the at most ``limit`` nearest support points within a
radius of each query, nearest first, padded with ``len(support)``. :class:`SupportGrid` sorts
the support points into cubic cells as large as the radius, so that every neighbour of a query
lies in the 27 cells around the query's own: the candidates are those cells' points, their
squared distances are computed in float64 as ``scipy.spatial.cKDTree`` computes them, a point
is a neighbour when its squared distance is below the squared bound (as cKDTree's
``distance_upper_bound``), and the ``limit`` nearest are kept by insertion (of equal distances,
the first met, in cell and then support order). On voxelised LiDAR clouds this is about twice
as fast as cKDTree's k-nearest query with a distance bound, and gives the same lists but for
the order of exactly equal distances.

Shape:
    SupportGrid(support (S, 3), cell) ; .neighbors(queries (Q, 3), radius <= cell, limit)
    -> (Q, limit) int64
"""

from __future__ import annotations

import numpy as np
from numba import njit
from numpy.typing import NDArray

__all__ = ["SupportGrid"]

MAX_CELLS = 1 << 22  # cells of the dense cell index (32 MB of int64 offsets)


class SupportGrid:
    """Support points sorted into cubic cells of side ``cell`` (see the module docstring); a
    cloud that would need more than :data:`MAX_CELLS` cells gets cells twice as large (or four
    times, ...): still correct for radii up to ``cell``, with more candidates per query."""

    def __init__(self, support: NDArray[np.floating], cell: float) -> None:
        pts = np.ascontiguousarray(support, dtype=np.float64).reshape(-1, 3)
        if not cell > 0:
            raise ValueError(f"cell must be positive, got {cell}")
        if not np.isfinite(pts).all():
            raise ValueError("support points must be finite")
        self.radius = float(cell)  # the largest radius searched
        self.n_support = len(pts)
        self.origin = pts.min(axis=0) if len(pts) else np.zeros(3)
        extent = np.ptp(pts, axis=0) if len(pts) else np.zeros(3)
        self.cell = float(cell)
        while np.prod(np.floor(extent / self.cell) + 1) > MAX_CELLS:
            self.cell *= 2
        coords = np.floor((pts - self.origin) / self.cell).astype(np.int64)
        self.shape = (coords.max(axis=0) + 1) if len(pts) else np.ones(3, np.int64)
        cells = int(np.prod(self.shape))
        key = (coords[:, 2] * self.shape[1] + coords[:, 1]) * self.shape[0] + coords[:, 0]
        self.order = np.argsort(key, kind="stable")
        self.points = pts[self.order]
        self.start = np.zeros(cells + 1, np.int64)
        np.cumsum(np.bincount(key, minlength=cells), out=self.start[1:])

    def neighbors(
        self, queries: NDArray[np.floating], radius: float, limit: int
    ) -> NDArray[np.int64]:
        """Indices ``(Q, limit)`` of the at most ``limit`` nearest support points with squared
        distance below ``radius**2``, nearest first, padded with ``len(support)``."""
        if not 0 < radius <= self.radius * (1 + 1e-9):
            raise ValueError(f"radius {radius} must be in (0, {self.radius}] (the grid's cell)")
        if limit < 1:
            raise ValueError(f"neighbour limit must be >= 1, got {limit}")
        q = np.ascontiguousarray(queries, dtype=np.float64).reshape(-1, 3)
        if not np.isfinite(q).all():
            raise ValueError("queries must be finite")
        out = np.full((len(q), limit), self.n_support, np.int64)
        if self.n_support and len(q):
            _neighbors(
                q,
                self.points,
                self.order,
                self.start,
                self.origin,
                np.asarray(self.shape, np.int64),
                self.cell,
                radius * radius,
                out,
            )
        return out


@njit(cache=True, nogil=True)
def _neighbors(
    queries: NDArray[np.float64],
    points: NDArray[np.float64],
    order: NDArray[np.int64],
    start: NDArray[np.int64],
    origin: NDArray[np.float64],
    shape: NDArray[np.int64],
    cell: float,
    bound_sq: float,
    out: NDArray[np.int64],
) -> None:
    limit = out.shape[1]
    best = np.empty(limit, np.float64)
    nx, ny, nz = shape[0], shape[1], shape[2]
    for i in range(queries.shape[0]):
        qx, qy, qz = queries[i, 0], queries[i, 1], queries[i, 2]
        # the query's cell, clamped to one cell outside the grid (no neighbours further out)
        cx = int(min(max(np.floor((qx - origin[0]) / cell), -2.0), nx + 1.0))
        cy = int(min(max(np.floor((qy - origin[1]) / cell), -2.0), ny + 1.0))
        cz = int(min(max(np.floor((qz - origin[2]) / cell), -2.0), nz + 1.0))
        found = 0
        for z in range(max(cz - 1, 0), min(cz + 2, nz)):
            for y in range(max(cy - 1, 0), min(cy + 2, ny)):
                row = (z * ny + y) * nx
                x0, x1 = max(cx - 1, 0), min(cx + 2, nx)
                if x0 >= x1:
                    continue
                for s in range(start[row + x0], start[row + x1]):  # cells x0..x1-1 are contiguous
                    dx = queries[i, 0] - points[s, 0]
                    dy = queries[i, 1] - points[s, 1]
                    dz = queries[i, 2] - points[s, 2]
                    d = dx * dx + dy * dy + dz * dz
                    if d >= bound_sq or (found == limit and d >= best[limit - 1]):
                        continue
                    j = found if found < limit else limit - 1
                    while j > 0 and best[j - 1] > d:  # insertion: equal distances keep order
                        best[j] = best[j - 1]
                        out[i, j] = out[i, j - 1]
                        j -= 1
                    best[j] = d
                    out[i, j] = order[s]
                    if found < limit:
                        found += 1
