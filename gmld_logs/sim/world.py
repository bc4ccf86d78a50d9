"""Procedural static worlds (one merged triangle mesh) built around road centre polylines.

Objects are drawn from candidate sites on a global lattice whose random parameters come from a
hash of (seed, layer, cell index), so the world does not depend on the order in which a
trajectory visits a place: overlapping passes see the same objects. The lattice is aligned with
the dominant road direction. Sites are kept only beside a road (kerb band for furniture, set back
for buildings) and never on it. With ``aliasing=True`` the cell parameters repeat every
``ALIAS_PERIOD`` metres of the lattice (and the ground bump is periodic too), so a straight road
shows identical blocks every ``ALIAS_PERIOD`` metres.

Heights come from an analytic terrain (slow slope + bump, the bump faded out on the road); the
ground mesh is a ``GROUND_RES`` grid of it and ``World.ground_height`` interpolates that mesh
exactly (same triangulation), so a vertical ray on the road hits ``ground_height``.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
import open3d as o3d
from numpy.typing import NDArray
from scipy.spatial import cKDTree

__all__ = [
    "ALIAS_PERIOD",
    "GROUND_RES",
    "LABELS",
    "WORLD_KINDS",
    "World",
    "build_world",
]

F64 = NDArray[np.float64]
F32 = NDArray[np.float32]
I64 = NDArray[np.int64]

WORLD_KINDS = ("urban", "suburban", "forest", "campus", "arcade")
GROUND_RES = 3.0
ALIAS_PERIOD = 48.0
LABELS: dict[str, int] = {
    "none": 0,
    "ground": 1,
    "road": 2,
    "building": 3,
    "trunk": 4,
    "foliage": 5,
    "pole": 6,
    "car": 7,
    "wall": 8,
    "fence": 9,
    "hedge": 10,
    "rock": 11,
}
_REFLECTANCE = np.array(
    [0.0, 0.35, 0.12, 0.5, 0.3, 0.45, 0.6, 0.7, 0.45, 0.55, 0.4, 0.35], dtype=np.float32
)


# --------------------------------------------------------------------------- hashing


_M1 = np.uint64(0x9E3779B97F4A7C15)
_M2 = np.uint64(0xBF58476D1CE4E5B9)
_M3 = np.uint64(0x94D049BB133111EB)
_S30, _S27, _S31, _S11 = np.uint64(30), np.uint64(27), np.uint64(31), np.uint64(11)


def _mix(z: NDArray[np.uint64]) -> NDArray[np.uint64]:
    """SplitMix64 finaliser (wrapping uint64 arithmetic)."""
    z = z + _M1
    z = (z ^ (z >> _S30)) * _M2
    z = (z ^ (z >> _S27)) * _M3
    return z ^ (z >> _S31)


def _hash_uniform(seed: int, salt: int, ij: I64, k: int) -> F64:
    """``k`` uniforms in [0, 1) per integer cell ``ij`` (n, 2), a pure function of its inputs."""
    head = np.array([(seed * 0x632BE59BD9B4E019 + salt * 0x8CB92BA72F3D8DD7) % 2**64], np.uint64)
    key = _mix(ij[:, 0].astype(np.uint64) ^ _mix(head))
    key = _mix(key ^ _mix(ij[:, 1].astype(np.uint64) + _M3))
    cols = np.arange(1, k + 1, dtype=np.uint64)[None, :] * _M2
    out = _mix(key[:, None] ^ cols)
    return (out >> _S11).astype(np.float64) * (1.0 / 2**53)


# --------------------------------------------------------------------------- roads


def _resample(line: F64, step: float) -> tuple[F64, F64]:
    """Points every ``step`` metres along a polyline and the unit tangent at each."""
    if len(line) < 2:
        raise ValueError("a road polyline needs at least two points")
    seg_all = np.diff(line, axis=0)
    keep = np.hypot(seg_all[:, 0], seg_all[:, 1]) > 1e-9
    pts = np.vstack([line[:1], line[1:][keep]])
    seg = np.diff(pts, axis=0)
    seg_len = np.hypot(seg[:, 0], seg[:, 1])
    if len(seg) == 0:
        raise ValueError("a road polyline has zero length")
    cum = np.concatenate([[0.0], np.cumsum(seg_len)])
    s = np.linspace(0.0, cum[-1], max(2, math.ceil(cum[-1] / step) + 1))
    idx = np.clip(np.searchsorted(cum, s, side="right") - 1, 0, len(seg) - 1)
    frac = (s - cum[idx]) / seg_len[idx]
    return pts[idx] + seg[idx] * frac[:, None], seg[idx] / seg_len[idx, None]


class _Roads:
    """Road centre lines resampled densely, with nearest-point queries."""

    def __init__(self, roads: list[F64], step: float = 0.5, angle: float | None = None) -> None:
        """``angle``: the dominant road direction (radians), measured from the lines when None."""
        parts = [_resample(np.asarray(r, dtype=np.float64)[:, :2], step) for r in roads]
        self.points = np.vstack([p for p, _ in parts])
        tangents = np.vstack([t for _, t in parts])
        # Undirected: a street driven both ways (or listed reversed) gets the same tangent.
        flip = (tangents[:, 0] < 0) | ((tangents[:, 0] == 0) & (tangents[:, 1] < 0))
        self.tangents = np.where(flip[:, None], -tangents, tangents)
        self.tree = cKDTree(self.points)
        lines = [np.asarray(r, dtype=np.float64)[:, :2] for r in roads]
        seg = np.vstack([np.diff(line, axis=0) for line in lines])
        phi2 = 2.0 * np.arctan2(seg[:, 1], seg[:, 0])
        w = np.hypot(seg[:, 0], seg[:, 1])
        c, s = float(np.sum(w * np.cos(phi2))), float(np.sum(w * np.sin(phi2)))
        self.angle = 0.5 * math.atan2(s, c) if math.hypot(c, s) > 1e-6 * w.sum() else 0.0
        if angle is not None:
            self.angle = angle

    def query(self, xy: F64) -> tuple[F64, F64, F64]:
        """(distance to the nearest road, nearest centre point (n, 2), unit tangent there)."""
        if len(xy) == 0:
            return np.zeros(0), np.zeros((0, 2)), np.zeros((0, 2))
        dist, idx = self.tree.query(xy)
        return np.asarray(dist, dtype=np.float64), self.points[idx], self.tangents[idx]

    def distance(self, xy: F64) -> F64:
        """Distance from each point to the nearest road centre line."""
        return self.query(xy)[0]


# --------------------------------------------------------------------------- kind parameters


@dataclass(frozen=True)
class _Spec:
    """Per-kind layout constants (metres)."""

    half_width: float
    base_amp: float
    bump_amp: float
    noise_amp: float


_SPECS = {
    "urban": _Spec(half_width=5.0, base_amp=1.5, bump_amp=0.15, noise_amp=0.05),
    "suburban": _Spec(half_width=4.0, base_amp=2.5, bump_amp=0.3, noise_amp=0.08),
    "forest": _Spec(half_width=3.0, base_amp=4.0, bump_amp=0.6, noise_amp=0.2),
    # Narrow paths between buildings and trees a few metres away: short-range scenes, as in a
    # courtyard walked with a hand-held scanner.
    "campus": _Spec(half_width=2.0, base_amp=1.0, bump_amp=0.1, noise_amp=0.04),
    "arcade": _Spec(half_width=2.0, base_amp=1.0, bump_amp=0.1, noise_amp=0.04),
}


# --------------------------------------------------------------------------- terrain


class _Terrain:
    """Analytic height: slow plane waves + a bump that fades out on the road."""

    def __init__(self, rng: np.random.Generator, spec: _Spec, angle: float, alias: bool) -> None:
        self.spec = spec
        base_k = rng.uniform(2 * np.pi / 420, 2 * np.pi / 180, 3)
        base_dir = rng.uniform(0, 2 * np.pi, 3)
        self.base_kxy = np.stack([base_k * np.cos(base_dir), base_k * np.sin(base_dir)], 1)
        self.base_phase = rng.uniform(0, 2 * np.pi, 3)
        self.base_amp = spec.base_amp * rng.uniform(0.5, 1.0, 3) / 2.0
        n = 4
        if alias:
            ab = rng.integers(1, 4, (n, 2)) * rng.choice([-1, 1], (n, 2))
            kl = 2 * np.pi * ab / ALIAS_PERIOD
            ca, sa = math.cos(angle), math.sin(angle)
            self.bump_kxy = np.stack(
                [kl[:, 0] * ca - kl[:, 1] * sa, kl[:, 0] * sa + kl[:, 1] * ca], 1
            )
            self.base_amp = self.base_amp * 0.0
        else:
            bk = rng.uniform(2 * np.pi / 40, 2 * np.pi / 12, n)
            bd = rng.uniform(0, 2 * np.pi, n)
            self.bump_kxy = np.stack([bk * np.cos(bd), bk * np.sin(bd)], 1)
        self.bump_phase = rng.uniform(0, 2 * np.pi, n)
        self.bump_amp = spec.bump_amp * rng.uniform(0.5, 1.0, n) / 2.0
        self.alias = alias

    def offroad(self, dist: F64) -> F64:
        """Weight of the bump: 0 on the road, smoothly 1 from 6 m beyond its edge."""
        t = np.clip((dist - self.spec.half_width) / 6.0, 0.0, 1.0)
        return t * t * (3.0 - 2.0 * t)

    def height(self, xy: F64, dist: F64) -> F64:
        """Smooth terrain height at ``xy`` given each point's distance to the road."""
        base = np.sin(xy @ self.base_kxy.T + self.base_phase) @ self.base_amp
        bump = np.sin(xy @ self.bump_kxy.T + self.bump_phase) @ self.bump_amp
        return np.asarray(base + self.offroad(dist) * bump, dtype=np.float64)


@dataclass(frozen=True)
class _GroundGrid:
    """Regular height grid; row ``j`` is y = y0 + j*res, column ``i`` is x = x0 + i*res."""

    x0: float
    y0: float
    res: float
    heights: F64  # (ny, nx)

    def interpolate(self, xy: F64) -> F64:
        """Height of the grid mesh (cells split along the (0,0)-(1,1) diagonal)."""
        ny, nx = self.heights.shape
        gx = np.clip((xy[:, 0] - self.x0) / self.res, 0.0, nx - 1 - 1e-9)
        gy = np.clip((xy[:, 1] - self.y0) / self.res, 0.0, ny - 1 - 1e-9)
        i, j = np.floor(gx).astype(np.int64), np.floor(gy).astype(np.int64)
        fx, fy = gx - i, gy - j
        h = self.heights
        h00, h10, h01, h11 = h[j, i], h[j, i + 1], h[j + 1, i], h[j + 1, i + 1]
        lower = h00 + fx * (h10 - h00) + fy * (h11 - h10)
        upper = h00 + fy * (h01 - h00) + fx * (h11 - h01)
        return np.where(fx >= fy, lower, upper)


# --------------------------------------------------------------------------- primitives


_BOX_CORNERS = np.array(
    [[x, y, z] for z in (0.0, 1.0) for y in (-0.5, 0.5) for x in (-0.5, 0.5)], dtype=np.float64
)
_BOX_FACES = np.array(
    [
        [0, 2, 3], [0, 3, 1], [4, 5, 7], [4, 7, 6], [0, 1, 5], [0, 5, 4],
        [2, 6, 7], [2, 7, 3], [0, 4, 6], [0, 6, 2], [1, 3, 7], [1, 7, 5],
    ],
    dtype=np.int64,
)  # fmt: skip


def _icosahedron() -> tuple[F64, I64]:
    p = (1.0 + math.sqrt(5.0)) / 2.0
    v = np.array(
        [[-1, p, 0], [1, p, 0], [-1, -p, 0], [1, -p, 0], [0, -1, p], [0, 1, p],
         [0, -1, -p], [0, 1, -p], [p, 0, -1], [p, 0, 1], [-p, 0, -1], [-p, 0, 1]],
        dtype=np.float64,
    )  # fmt: skip
    f = np.array(
        [[0, 11, 5], [0, 5, 1], [0, 1, 7], [0, 7, 10], [0, 10, 11], [1, 5, 9], [5, 11, 4],
         [11, 10, 2], [10, 7, 6], [7, 1, 8], [3, 9, 4], [3, 4, 2], [3, 2, 6], [3, 6, 8],
         [3, 8, 9], [4, 9, 5], [2, 4, 11], [6, 2, 10], [8, 6, 7], [9, 8, 1]],
        dtype=np.int64,
    )  # fmt: skip
    return v / np.linalg.norm(v, axis=1, keepdims=True), f


_ICO_V, _ICO_F = _icosahedron()


def _rotate_xy(local: F64, yaw: F64) -> F64:
    """Rotate (n, m, 3) local offsets about z by per-object ``yaw`` (n,)."""
    c, s = np.cos(yaw)[:, None], np.sin(yaw)[:, None]
    out = local.copy()
    out[..., 0] = c * local[..., 0] - s * local[..., 1]
    out[..., 1] = s * local[..., 0] + c * local[..., 1]
    return out


def _stack(local: F64, origin: F64, faces: I64) -> tuple[F64, I64]:
    """Vertices (n*m, 3) and faces (n*f, 3) of ``n`` copies of a template already placed."""
    n, m = local.shape[:2]
    verts = (local + origin[:, None, :]).reshape(-1, 3)
    tris = (faces[None, :, :] + m * np.arange(n)[:, None, None]).reshape(-1, 3)
    return verts, tris


def box_mesh(bottom: F64, size: F64, yaw: F64) -> tuple[F64, I64]:
    """Boxes standing on ``bottom`` centres (n, 3) with ``size`` (n, 3), rotated by ``yaw``."""
    local = _rotate_xy(_BOX_CORNERS[None] * size[:, None, :], yaw)
    return _stack(local, bottom, _BOX_FACES)


def frustum_mesh(
    bottom: F64, r0: F64, r1: F64, height: F64, sides: int = 6, max_segment: float = 4.0
) -> tuple[F64, I64]:
    """Vertical ``sides``-gon frusta (poles, trunks, cones) without a bottom cap, split into
    segments of at most ``max_segment`` metres so no triangle is a long sliver."""
    segments = np.maximum(1, np.ceil(height / max_segment)).astype(np.int64)
    verts: list[F64] = []
    tris: list[I64] = []
    offset = 0
    for m in np.unique(segments):
        sel = segments == m
        v, f = _frustum_group(bottom[sel], r0[sel], r1[sel], height[sel], sides, int(m))
        verts.append(v)
        tris.append(f + offset)
        offset += len(v)
    if not verts:
        return np.zeros((0, 3)), np.zeros((0, 3), dtype=np.int64)
    return np.vstack(verts), np.vstack(tris)


def _frustum_group(
    bottom: F64, r0: F64, r1: F64, height: F64, sides: int, m: int
) -> tuple[F64, I64]:
    """Frusta that all have ``m`` segments."""
    ang = 2 * np.pi * np.arange(sides) / sides
    t = np.linspace(0.0, 1.0, m + 1)
    radius = r0[:, None] + (r1 - r0)[:, None] * t[None, :]  # (n, m+1)
    ring_xy = np.stack([np.cos(ang), np.sin(ang)], 1)  # (sides, 2)
    xy = radius[:, :, None, None] * ring_xy[None, None]  # (n, m+1, sides, 2)
    z = np.broadcast_to((height[:, None] * t[None, :])[:, :, None, None], (*xy.shape[:3], 1))
    local = np.concatenate([xy, z], -1).reshape(len(bottom), -1, 3)
    k = np.arange(sides)
    k1 = (k + 1) % sides
    quad = np.concatenate(
        [np.stack([k, k1, k1 + sides], 1), np.stack([k, k1 + sides, k + sides], 1)]
    )
    side = np.concatenate([quad + j * sides for j in range(m)])
    top = m * sides
    cap = np.stack([np.full(sides - 2, top), top + k[1:-1], top + k[2:]], 1)
    return _stack(local, bottom, np.concatenate([side, cap]))


def blob_mesh(centre: F64, radii: F64, jitter: F64) -> tuple[F64, I64]:
    """Low-poly icosahedral blobs (crowns, bushes, rocks); ``jitter`` (n, 12) scales vertices."""
    local = _ICO_V[None] * radii[:, None, :] * jitter[:, :, None]
    return _stack(local, centre, _ICO_F)


def gable_mesh(bottom: F64, size: F64, ridge: F64, yaw: F64) -> tuple[F64, I64]:
    """Gable roofs on ``size`` (n, 2) footprints, ridge along local x, ``ridge`` high."""
    v = np.array(
        [[-0.5, -0.5, 0], [0.5, -0.5, 0], [0.5, 0.5, 0], [-0.5, 0.5, 0], [-0.5, 0, 1], [0.5, 0, 1]],
        dtype=np.float64,
    )
    scale = np.stack([size[:, 0], size[:, 1], ridge], 1)
    local = _rotate_xy(v[None] * scale[:, None, :], yaw)
    faces = np.array([[0, 1, 5], [0, 5, 4], [2, 3, 4], [2, 4, 5], [1, 2, 5], [3, 0, 4]])
    return _stack(local, bottom, faces)


# --------------------------------------------------------------------------- mesh assembly


@dataclass
class _Mesh:
    """Accumulates mesh parts with per-triangle label and reflectance."""

    verts: list[F64] = field(default_factory=list)
    tris: list[I64] = field(default_factory=list)
    labels: list[NDArray[np.uint8]] = field(default_factory=list)
    refl: list[F32] = field(default_factory=list)
    count: int = 0

    def add(self, part: tuple[F64, I64], label: str, refl_scale: F64 | None = None) -> None:
        """Append a part; ``refl_scale`` (per object) multiplies the label's reflectance."""
        verts, tris = part
        if len(tris) == 0:
            return
        self.verts.append(verts)
        self.tris.append(tris + self.count)
        self.count += len(verts)
        code = LABELS[label]
        self.labels.append(np.full(len(tris), code, dtype=np.uint8))
        refl = np.full(len(tris), _REFLECTANCE[code], dtype=np.float32)
        if refl_scale is not None and len(refl_scale):
            if len(tris) % len(refl_scale):
                raise ValueError("refl_scale needs the same triangle count per object")
            refl *= np.repeat(refl_scale, len(tris) // len(refl_scale)).astype(np.float32)
        self.refl.append(refl)

    def add_labelled(self, verts: F64, tris: I64, labels: NDArray[np.uint8], refl: F32) -> None:
        """Append a finished part that carries its own per-triangle labels and reflectance."""
        if len(tris) == 0:
            return
        self.verts.append(verts)
        self.tris.append(tris + self.count)
        self.count += len(verts)
        self.labels.append(labels)
        self.refl.append(refl)

    def arrays(self) -> tuple[F32, NDArray[np.int32], NDArray[np.uint8], F32]:
        """Merged (vertices, triangles, labels, reflectance)."""
        return (
            np.vstack(self.verts).astype(np.float32),
            np.vstack(self.tris).astype(np.int32),
            np.concatenate(self.labels),
            np.clip(np.concatenate(self.refl), 0.0, 1.0).astype(np.float32),
        )


@dataclass
class _Boxes:
    """Box parameters gathered per label before one vectorised mesh call."""

    rows: dict[str, list[F64]] = field(default_factory=dict)

    def add(self, label: str, params: F64) -> None:
        """``params`` (n, 8): bottom xyz, size xyz, yaw, reflectance scale."""
        self.rows.setdefault(label, []).append(np.atleast_2d(params))

    def flush(self, mesh: _Mesh) -> None:
        """Emit all boxes into ``mesh``."""
        for label, parts in self.rows.items():
            p = np.vstack(parts)
            mesh.add(box_mesh(p[:, 0:3], p[:, 3:6], p[:, 6]), label, p[:, 7])


# --------------------------------------------------------------------------- placement context


@dataclass
class _Ctx:
    """Everything the placement functions share."""

    kind: str
    seed: int
    spec: _Spec
    roads: _Roads
    terrain: _Terrain
    lo: F64  # xy min of the area
    hi: F64  # xy max of the area
    aliasing: bool
    mesh: _Mesh = field(default_factory=_Mesh)
    boxes: _Boxes = field(default_factory=_Boxes)
    counts: dict[str, int] = field(default_factory=dict)

    def z(self, xy: F64) -> F64:
        """Analytic terrain height at ``xy``."""
        return self.terrain.height(xy, self.roads.distance(xy))

    def lattice(self, spacing: float, salt: int, k: int, jitter: float = 0.8) -> tuple[F64, F64]:
        """Jittered lattice sites over the area and ``k`` hashed uniforms per site."""
        ca, sa = math.cos(self.roads.angle), math.sin(self.roads.angle)
        corners = np.array(
            [[a, b] for a in (self.lo[0], self.hi[0]) for b in (self.lo[1], self.hi[1])]
        )
        uv = corners @ np.array([[ca, -sa], [sa, ca]])
        imin = np.floor(uv.min(0) / spacing).astype(np.int64)
        imax = np.ceil(uv.max(0) / spacing).astype(np.int64)
        gi, gj = np.meshgrid(np.arange(imin[0], imax[0]), np.arange(imin[1], imax[1]))
        ij = np.stack([gi.ravel(), gj.ravel()], 1)
        key = ij % round(ALIAS_PERIOD / spacing) if self.aliasing else ij
        u = _hash_uniform(self.seed, salt, key, k + 2)
        luv = (ij + 0.5 + jitter * (u[:, :2] - 0.5)) * spacing
        xy = luv @ np.array([[ca, sa], [-sa, ca]])
        inside = np.all((xy >= self.lo) & (xy <= self.hi), axis=1)
        return xy[inside], u[inside, 2:]

    def band(
        self, spacing: float, salt: int, k: int, offset: tuple[float, float], jitter: float = 0.8
    ) -> tuple[F64, F64, F64, F64]:
        """Sites moved onto a band ``offset`` metres from the centre line, one per ``spacing``
        per side on average. Returns (xy, uniforms, unit tangent, unit normal away from road)."""
        xy, u = self.lattice(spacing, salt, k + 1, jitter)
        dist, near, tan = self.roads.query(xy)
        keep = dist < spacing
        xy, u, dist, near, tan = xy[keep], u[keep], dist[keep], near[keep], tan[keep]
        normal = np.where(
            dist[:, None] > 1e-6,
            (xy - near) / np.maximum(dist, 1e-6)[:, None],
            np.stack([-tan[:, 1], tan[:, 0]], 1),
        )
        off = offset[0] + (offset[1] - offset[0]) * u[:, -1]
        pos = near + normal * off[:, None]
        ok = self.roads.distance(pos) >= offset[0] - 0.05
        return pos[ok], u[ok, :-1], tan[ok], normal[ok]

    def tally(self, name: str, n: int) -> None:
        """Add ``n`` to the object count ``name``."""
        self.counts[name] = self.counts.get(name, 0) + int(n)


def _keep_clear(ctx: _Ctx, corners: F64, clearance: float) -> NDArray[np.bool_]:
    """Objects (n, m, 2 corner points) whose every corner is ``clearance`` from all roads."""
    n, m = corners.shape[:2]
    if n == 0:
        return np.zeros(0, dtype=bool)
    d = ctx.roads.distance(corners.reshape(-1, 2)).reshape(n, m)
    return np.asarray(d.min(axis=1) >= clearance)


def _local_to_world(centre: F64, yaw: float, local: F64) -> F64:
    """Transform local box rows (m, 8) of one object to world rows."""
    c, s = math.cos(yaw), math.sin(yaw)
    out = local.copy()
    out[:, 0] = centre[0] + c * local[:, 0] - s * local[:, 1]
    out[:, 1] = centre[1] + s * local[:, 0] + c * local[:, 1]
    out[:, 2] = centre[2] + local[:, 2]
    out[:, 6] = yaw + local[:, 6]
    return out


def _row(x: float, y: float, z: float, sx: float, sy: float, sz: float, r: float = 1.0) -> F64:
    return np.array([x, y, z, sx, sy, sz, 0.0, r])


def _facing_yaw(normal: F64) -> F64:
    """Yaw whose local +y axis points along ``normal`` (away from the road)."""
    return np.asarray(np.arctan2(normal[:, 1], normal[:, 0]) - np.pi / 2, dtype=np.float64)


def _frame_sites(ctx: _Ctx, xy: F64) -> tuple[F64, F64]:
    """(distance to road, unit normal from the road towards each site)."""
    dist, near, tan = ctx.roads.query(xy)
    normal = np.where(
        dist[:, None] > 1e-6,
        (xy - near) / np.maximum(dist, 1e-6)[:, None],
        np.stack([-tan[:, 1], tan[:, 0]], 1),
    )
    return dist, normal


def _footprint_corners(xy: F64, yaw: F64, x: tuple[F64, F64], y: tuple[F64, F64]) -> F64:
    """World corners (n, 4, 2) of local rectangles [x0, x1] x [y0, y1] per object."""
    lx = np.stack([x[0], x[1], x[1], x[0]], 1)
    ly = np.stack([y[0], y[0], y[1], y[1]], 1)
    c, s = np.cos(yaw)[:, None], np.sin(yaw)[:, None]
    return np.stack([xy[:, :1] + c * lx - s * ly, xy[:, 1:] + s * lx + c * ly], -1)


# --------------------------------------------------------------------------- buildings


_FLOOR_H = 3.0


def _facade_rows(W: float, D: float, H: float, floors: int, u: F64) -> list[F64]:
    """Recessed body, pilasters and floor bands: window recesses on the road-side facade."""
    rec = 0.35
    fy = -D / 2 + rec / 2
    rows = [_row(0.0, rec / 2, 0.0, W, D - rec, H, 0.85 + 0.3 * u[0])]
    npil = max(2, round(W / 3.2) + 1)
    pil_x = np.linspace(-W / 2 + 0.25, W / 2 - 0.25, npil)
    rows += [_row(float(x), fy, 0.0, 0.5, rec, H) for x in pil_x]
    rows += [_row(0.0, fy, k * _FLOOR_H, W, rec, 0.9) for k in range(floors)]
    rows.append(_row(0.0, fy, floors * _FLOOR_H, W, rec, H - floors * _FLOOR_H))
    rows.append(_row(0.0, -D / 2 + 0.4, H, W + 0.6, 1.2, 0.5))  # cornice
    if u[1] < 0.45 and floors > 1:  # balconies in one or two bays
        bays = [int(u[2] * (npil - 1))] + ([int(u[3] * (npil - 1))] if u[4] < 0.5 else [])
        for b in sorted(set(bays)):
            bx, bw = float((pil_x[b] + pil_x[b + 1]) / 2), float(pil_x[b + 1] - pil_x[b]) - 0.5
            for k in range(1, floors):
                rows.append(_row(bx, -D / 2 - 0.6, k * _FLOOR_H, bw, 1.2, 0.15))
                rows.append(_row(bx, -D / 2 - 1.175, k * _FLOOR_H + 0.15, bw, 0.05, 1.0))
    return rows


def _massing_rows(W: float, D: float, H: float, floors: int, u: F64) -> list[F64]:
    """Rear wing (L-shape) and a set-back top storey."""
    rows = []
    if u[5] < 0.4:
        wx, wd = W * (0.35 + 0.25 * u[6]), D * (0.4 + 0.5 * u[7])
        side = 1.0 if u[8] < 0.5 else -1.0
        wh = max(_FLOOR_H * 2, H - _FLOOR_H * int(u[9] * 3))
        rows.append(_row(side * (W - wx) / 2, D / 2 + wd / 2 - 0.05, 0.0, wx, wd, wh))
    if u[10] < 0.35 and floors > 2:
        rows.append(_row(0.0, D * 0.1, H, W * 0.7, D * 0.6, _FLOOR_H))
    return rows


def _urban_buildings(
    ctx: _Ctx,
    salt: int = 11,
    setback: tuple[float, float] = (6.5, 2.5),
    depth: float = 16.0,
    clear: float = 5.5,
    floors_min: int = 3,
    spacing: float = 16.0,
    width: tuple[float, float] = (9.5, 5.5),
    length: tuple[float, float] = (10.0, 12.0),
    snap: bool = False,
) -> None:
    """Terraced blocks with varied footprints, heights, set-backs and facade detail.

    Fronts lie ``setback[0] + setback[1] * u`` beyond the road edge, within ``depth`` of it;
    no corner comes closer than ``clear`` to any road edge. Sites every ``spacing`` metres,
    footprints ``width`` and ``length`` (deep) as (least, spread); ``snap`` moves the sites of
    the row nearest the road out onto the set-back line (a continuous frontage)."""
    hw = ctx.spec.half_width
    xy, u = ctx.lattice(spacing, salt, 16, jitter=0.5)
    W, D = width[0] + width[1] * u[:, 0], length[0] + length[1] * u[:, 1]
    floors = floors_min + np.floor(5.0 * u[:, 2]).astype(np.int64)
    H = floors * _FLOOR_H + 0.6 + 0.4
    dist, normal = _frame_sites(ctx, xy)
    front = dist - D / 2
    back = hw + setback[0] + setback[1] * u[:, 3]
    if snap:  # the row of sites just short of the set-back moves out onto it
        shift = np.where((front < back) & (front >= back - spacing), back - front, 0.0)
        xy = xy + normal * shift[:, None]
        front = front + shift
    yaw = _facing_yaw(normal)
    x_ext = (-W / 2 - 0.3, W / 2 + 0.3)
    y_ext = (-D / 2 - 1.25, D / 2 + 0.95 * D)
    corners = _footprint_corners(xy, yaw, x_ext, y_ext)
    keep = (front >= back) & (front < back + depth) & _keep_clear(ctx, corners, hw + clear)
    for i in np.flatnonzero(keep):
        ui = u[i, 4:]
        base = float(ctx.z(corners[i]).min()) - 0.4
        args = (float(W[i]), float(D[i]), float(H[i]), int(floors[i]), ui)
        rows = _facade_rows(*args) + _massing_rows(*args)
        centre = np.array([xy[i, 0], xy[i, 1], base])
        ctx.boxes.add("building", _local_to_world(centre, float(yaw[i]), np.vstack(rows)))
    ctx.tally("buildings", int(keep.sum()))


def _suburban_houses(ctx: _Ctx) -> F64:
    """Detached houses with gable roofs, garages and chimneys; returns (n, 3) x, y, radius."""
    hw = ctx.spec.half_width
    xy, u = ctx.lattice(24.0, 21, 12, jitter=0.5)
    W, D = 8.0 + 4.0 * u[:, 0], 7.0 + 3.0 * u[:, 1]
    H = np.where(u[:, 2] < 0.5, 3.3, 6.2) + 0.4
    dist, normal = _frame_sites(ctx, xy)
    front = dist - D / 2
    setback = hw + 7.0 + 5.0 * u[:, 3]
    yaw = _facing_yaw(normal)
    garage = u[:, 4] < 0.5
    side = np.where(u[:, 5] < 0.5, 1.0, -1.0)
    gx = np.where(garage, 3.6, 0.0)
    x_ext = (-W / 2 - 0.4 - gx * (side < 0), W / 2 + 0.4 + gx * (side > 0))
    corners = _footprint_corners(xy, yaw, x_ext, (-D / 2 - 0.4, D / 2 + 0.4))
    keep = (front >= setback) & (front < setback + 24.0) & _keep_clear(ctx, corners, hw + 5.0)
    roofs = []
    for i in np.flatnonzero(keep):
        base = float(ctx.z(corners[i]).min()) - 0.4
        w, d, h = float(W[i]), float(D[i]), float(H[i])
        rows = [_row(0.0, 0.0, 0.0, w, d, h, 0.8 + 0.4 * u[i, 6])]
        if garage[i]:
            rows.append(_row(float(side[i]) * (w / 2 + 1.8), 0.5, 0.0, 3.6, 6.0, 3.2))
        along = u[i, 7] < 0.6
        ridge = 1.8 + 1.7 * u[i, 8]
        if u[i, 9] < 0.5:
            rows.append(_row(w * 0.25, d * 0.15, h, 0.6, 0.6, ridge + 0.8))
        centre = np.array([xy[i, 0], xy[i, 1], base])
        ctx.boxes.add("building", _local_to_world(centre, float(yaw[i]), np.vstack(rows)))
        roof_yaw = float(yaw[i]) + (0.0 if along else np.pi / 2)
        size = (w + 0.8, d + 0.8) if along else (d + 0.8, w + 0.8)
        roofs.append([xy[i, 0], xy[i, 1], base + h, *size, ridge, roof_yaw])
    if roofs:
        r = np.array(roofs)
        ctx.mesh.add(gable_mesh(r[:, 0:3], r[:, 3:5], r[:, 5], r[:, 6]), "building")
    ctx.tally("houses", len(roofs))
    radius = 0.5 * np.hypot(W + 2 * gx, D) + 0.5
    return np.column_stack([xy[keep], radius[keep]])


# --------------------------------------------------------------------------- vegetation


def _add_trees(ctx: _Ctx, xy: F64, u: F64, conifer: NDArray[np.bool_], scale: float) -> None:
    """Trees at ``xy`` with 18 uniforms each; crowns never reach over the road."""
    if len(xy) == 0:
        return
    room = ctx.roads.distance(xy) - ctx.spec.half_width - 0.3
    z = ctx.z(xy) - 0.3
    bottom = np.column_stack([xy, z])
    jit = 0.8 + 0.35 * u[:, 6:18]
    # Broadleaf: short trunk, round crown.
    b = ~conifer
    trunk_h = scale * (2.5 + 2.0 * u[:, 0])
    radius = np.minimum(scale * (1.5 + 2.0 * u[:, 1]), room)
    tr = 0.12 + 0.15 * u[:, 2] * scale
    crown_z = z + trunk_h + 0.3 + radius * (0.6 + 0.3 * u[:, 3])
    radii = np.column_stack(
        [radius, radius * (0.85 + 0.3 * u[:, 4]), radius * (0.8 + 0.4 * u[:, 5])]
    )
    ctx.mesh.add(frustum_mesh(bottom[b], tr[b], tr[b] * 0.7, trunk_h[b] + radius[b]), "trunk")
    centre = np.column_stack([xy, crown_z])
    ctx.mesh.add(blob_mesh(centre[b], radii[b], jit[b]), "foliage", 0.8 + 0.4 * u[b, 3])
    # Conifer: tall thin trunk, cone crown.
    c = conifer
    total = scale * (8.0 + 14.0 * u[:, 0])
    cone_r = np.minimum(0.9 + 2.2 * u[:, 1] * scale, room)
    cone_z = z + total * (0.2 + 0.15 * u[:, 3])
    visible = (cone_z - z + 1.5)[c]  # the rest of the trunk is hidden inside the cone
    ctx.mesh.add(frustum_mesh(bottom[c], tr[c], tr[c] * 0.6, visible), "trunk")
    cone_bottom = np.column_stack([xy, cone_z])[c]
    ctx.mesh.add(
        frustum_mesh(
            cone_bottom, cone_r[c], cone_r[c] * 0.04, (z + total - cone_z)[c], 7, max_segment=1e3
        ),
        "foliage",
        0.8 + 0.4 * u[c, 3],
    )
    ctx.tally("trees", len(xy))


def _avoid(xy: F64, obstacles: F64) -> NDArray[np.bool_]:
    """Sites outside every obstacle circle (m, 3: x, y, radius)."""
    if len(obstacles) == 0 or len(xy) == 0:
        return np.ones(len(xy), dtype=bool)
    dist, idx = cKDTree(obstacles[:, :2]).query(xy, k=min(4, len(obstacles)))
    dist, idx = np.atleast_2d(dist.T).T, np.atleast_2d(idx.T).T
    return np.asarray(np.all(dist > obstacles[idx, 2], axis=1))


def _blobs(ctx: _Ctx, xy: F64, u: F64, size: tuple[float, float], label: str, sink: float) -> None:
    """Bushes or rocks: flattened icosahedral blobs sitting on the ground."""
    if len(xy) == 0:
        return
    r = size[0] + (size[1] - size[0]) * u[:, 0]
    radii = np.column_stack([r, r * (0.7 + 0.5 * u[:, 1]), r * (0.5 + 0.3 * u[:, 2])])
    centre = np.column_stack([xy, ctx.z(xy) + radii[:, 2] * (1.0 - sink)])
    ctx.mesh.add(blob_mesh(centre, radii, 0.75 + 0.4 * u[:, 3:15]), label, 0.8 + 0.4 * u[:, 15])
    ctx.tally(label + "s" if label == "rock" else "bushes", len(xy))


# --------------------------------------------------------------------------- street furniture


def _lamps(ctx: _Ctx, spacing: float, offset: float, salt: int) -> None:
    """Street lamps: tapered pole with an arm reaching towards the road."""
    xy, u, _, normal = ctx.band(spacing, salt, 3, (offset, offset + 0.2))
    h = 7.0 + 2.0 * u[:, 0]
    z = ctx.z(xy) - 0.2
    ctx.mesh.add(
        frustum_mesh(np.column_stack([xy, z]), np.full(len(xy), 0.12), np.full(len(xy), 0.07), h),
        "pole",
    )
    arm = np.column_stack([xy - 0.8 * normal, z + h - 0.25])
    yaw = _facing_yaw(normal)
    ones = np.ones(len(xy))
    ctx.boxes.add("pole", np.column_stack([arm, 0.12 * ones, 1.7 * ones, 0.12 * ones, yaw, ones]))
    head = np.column_stack([xy - 1.6 * normal, z + h - 0.45])
    ctx.boxes.add("pole", np.column_stack([head, 0.35 * ones, 0.6 * ones, 0.2 * ones, yaw, ones]))
    ctx.tally("poles", len(xy))


def _signs(ctx: _Ctx, spacing: float, offset: float, salt: int) -> None:
    """Traffic signs: thin post and a plate facing the road."""
    xy, u, _, normal = ctx.band(spacing, salt, 2, (offset, offset + 0.3))
    z = ctx.z(xy) - 0.2
    n = len(xy)
    ctx.mesh.add(
        frustum_mesh(np.column_stack([xy, z]), np.full(n, 0.04), np.full(n, 0.04), np.full(n, 2.9)),
        "pole",
    )
    size = 0.5 + 0.3 * u[:, 0]
    plate = np.column_stack([xy - 0.06 * normal, z + 2.2 + 0.2 * u[:, 1]])
    rows = np.column_stack(
        [plate, size, np.full(n, 0.04), size, _facing_yaw(normal), np.full(n, 1.3)]
    )
    ctx.boxes.add("pole", rows)
    ctx.tally("signs", n)


def _cars(ctx: _Ctx, spacing: float, offset: float, keep: float, salt: int) -> None:
    """Parked cars in a lane beside the road, aligned with it."""
    xy, u, tan, _ = ctx.band(spacing, salt, 4, (offset, offset + 0.3), jitter=0.15)
    sel = u[:, 0] < keep
    xy, u, tan = xy[sel], u[sel], tan[sel]
    length = 3.9 + 1.0 * u[:, 1]
    yaw = np.arctan2(tan[:, 1], tan[:, 0])
    z = ctx.z(xy)
    paint = 0.4 + 1.0 * u[:, 2]
    parts = [  # (x offset / length, size x / length, size y, z0, size z)
        (0.0, 0.8, 1.7, -0.05, 0.4),
        (0.0, 1.0, 1.8, 0.3, 0.75),
        (-0.05, 0.5, 1.6, 1.05, 0.6),
    ]
    for dx, sx, sy, z0, sz in parts:
        centre = xy + (dx * length)[:, None] * tan
        ones = np.ones(len(xy))
        ctx.boxes.add(
            "car",
            np.column_stack([centre, z + z0, sx * length, sy * ones, sz * ones, yaw, paint]),
        )
    ctx.tally("cars", len(xy))


def _linear(ctx: _Ctx, spacing: float, offset: float, keep: float, salt: int, kind: str) -> None:
    """Walls, fences and hedges: straight runs along the road (fences get posts)."""
    xy, u, tan, _ = ctx.band(spacing, salt, 4, (offset, offset + 0.2), jitter=0.3)
    length = spacing * (0.3 + 0.5 * u[:, 1])
    ends = np.stack([xy - tan * (length / 2)[:, None], xy + tan * (length / 2)[:, None]], 1)
    sel = (u[:, 0] < keep) & _keep_clear(ctx, ends, offset - 0.3)
    xy, u, tan, length = xy[sel], u[sel], tan[sel], length[sel]
    yaw = np.arctan2(tan[:, 1], tan[:, 0])
    z = ctx.z(xy) - 0.3
    n = len(xy)
    height = {
        "wall": 1.1 + 1.4 * u[:, 2],
        "fence": 1.5 + 0.6 * u[:, 2],
        "hedge": 1.3 + 0.9 * u[:, 2],
    }
    thick = {"wall": 0.3, "fence": 0.05, "hedge": 0.8}[kind]
    rows = np.column_stack(
        [xy, z, length, np.full(n, thick), height[kind], yaw, 0.8 + 0.4 * u[:, 3]]
    )
    ctx.boxes.add(kind, rows)
    if kind == "fence":
        for i in range(n):
            k = max(2, int(length[i] / 2.5) + 1)
            t = np.linspace(-length[i] / 2, length[i] / 2, k)[:, None]
            posts = np.column_stack([xy[i] + t * tan[i], np.full(k, z[i]), np.full((k, 2), 0.1)])
            posts = np.column_stack(
                [posts, np.full(k, height[kind][i] + 0.1), np.full(k, yaw[i]), np.ones(k)]
            )
            ctx.boxes.add("fence", posts)
    ctx.tally(kind + "s", n)


def _logs(ctx: _Ctx, spacing: float, keep: float, salt: int) -> None:
    """Fallen logs lying on the forest floor."""
    xy, u = ctx.lattice(spacing, salt, 4)
    dist = ctx.roads.distance(xy)
    sel = (u[:, 0] < keep) & (dist > ctx.spec.half_width + 6.0) & (dist < 45.0)
    xy, u = xy[sel], u[sel]
    n = len(xy)
    d = 0.3 + 0.3 * u[:, 2]
    rows = np.column_stack(
        [xy, ctx.z(xy) - 0.15, 4.0 + 5.0 * u[:, 1], d, d, 2 * np.pi * u[:, 3], np.ones(n)]
    )
    ctx.boxes.add("trunk", rows)
    ctx.tally("logs", n)


# --------------------------------------------------------------------------- kinds


def _lattice_in_band(
    ctx: _Ctx, spacing: float, salt: int, k: int, keep: float, dist_range: tuple[float, float]
) -> tuple[F64, F64]:
    """Lattice sites kept with probability ``keep`` whose road distance is in ``dist_range``."""
    xy, u = ctx.lattice(spacing, salt, k + 1, jitter=0.9)
    dist = ctx.roads.distance(xy)
    sel = (u[:, -1] < keep) & (dist >= dist_range[0]) & (dist < dist_range[1])
    return xy[sel], u[sel, :-1]


def _build_urban(ctx: _Ctx) -> None:
    hw = ctx.spec.half_width
    _urban_buildings(ctx)
    xy, u, _, _ = ctx.band(12.0, 31, 19, (hw + 3.6, hw + 4.3))
    sel = u[:, 18] < 0.6
    _add_trees(ctx, xy[sel], u[sel], np.zeros(int(sel.sum()), dtype=bool), 1.0)
    _lamps(ctx, 24.0, hw + 2.6, 32)
    _signs(ctx, 48.0, hw + 2.2, 33)
    _cars(ctx, 8.0, hw + 1.1, 0.5, 34)
    _linear(ctx, 24.0, hw + 4.9, 0.35, 35, "wall")
    _linear(ctx, 24.0, hw + 5.2, 0.3, 36, "fence")


def _build_suburban(ctx: _Ctx) -> None:
    hw = ctx.spec.half_width
    houses = _suburban_houses(ctx)
    xy, u = _lattice_in_band(ctx, 8.0, 41, 18, 0.55, (hw + 2.5, 60.0))
    sel = _avoid(xy, houses + np.array([0.0, 0.0, 1.5]))
    _add_trees(ctx, xy[sel], u[sel], u[sel, 17] < 0.25, 1.1)
    xy, u = _lattice_in_band(ctx, 12.0, 42, 16, 0.4, (hw + 3.0, 50.0))
    sel = _avoid(xy, houses)
    _blobs(ctx, xy[sel], u[sel], (0.5, 1.3), "hedge", 0.3)
    _linear(ctx, 12.0, hw + 2.3, 0.55, 43, "hedge")
    _linear(ctx, 24.0, hw + 3.3, 0.3, 44, "fence")
    _lamps(ctx, 48.0, hw + 1.2, 45)
    _cars(ctx, 16.0, hw + 1.0, 0.35, 46)


def _forest_huts(ctx: _Ctx) -> F64:
    """A few small cabins near the track; returns obstacle circles (n, 3)."""
    hw = ctx.spec.half_width
    xy, u = _lattice_in_band(ctx, 48.0, 51, 6, 0.35, (hw + 6.0, hw + 25.0))
    _, normal = _frame_sites(ctx, xy)
    yaw = _facing_yaw(normal)
    w, d = 4.0 + 2.0 * u[:, 0], 3.0 + 2.0 * u[:, 1]
    corners = _footprint_corners(xy, yaw, (-w / 2 - 0.3, w / 2 + 0.3), (-d / 2 - 0.3, d / 2 + 0.3))
    sel = _keep_clear(ctx, corners, hw + 3.0)
    xy, yaw, w, d, corners = xy[sel], yaw[sel], w[sel], d[sel], corners[sel]
    n = len(xy)
    base = ctx.z(corners.reshape(-1, 2)).reshape(n, 4).min(axis=1) - 0.3 if n else np.zeros(0)
    ctx.boxes.add("building", np.column_stack([xy, base, w, d, np.full(n, 2.9), yaw, np.ones(n)]))
    bottom = np.column_stack([xy, base + 2.9])
    ctx.mesh.add(
        gable_mesh(bottom, np.column_stack([w + 0.6, d + 0.6]), 1.6 + 0 * w, yaw), "building"
    )
    ctx.tally("huts", n)
    return np.column_stack([xy, 0.5 * np.hypot(w, d) + 1.0])


def _build_forest(ctx: _Ctx) -> None:
    hw = ctx.spec.half_width
    huts = _forest_huts(ctx)
    xy, u = _lattice_in_band(ctx, 6.0, 52, 18, 0.9, (hw + 1.5, 36.0))
    sel = _avoid(xy, huts)
    _add_trees(ctx, xy[sel], u[sel], u[sel, 17] < 0.6, 1.3)
    xy, u = _lattice_in_band(ctx, 8.0, 53, 16, 0.35, (hw + 1.5, 36.0))
    sel = _avoid(xy, huts)
    _blobs(ctx, xy[sel], u[sel], (0.4, 1.1), "hedge", 0.3)
    xy, u = _lattice_in_band(ctx, 24.0, 54, 16, 0.5, (hw + 2.0, 45.0))
    _blobs(ctx, xy, u, (0.4, 1.6), "rock", 0.4)
    _logs(ctx, 24.0, 0.4, 55)


def _build_campus(ctx: _Ctx) -> None:
    hw = ctx.spec.half_width
    _urban_buildings(
        ctx,
        salt=61,
        setback=(2.0, 1.5),
        depth=60.0,
        clear=1.8,
        floors_min=2,
        spacing=10.0,
        width=(7.0, 5.0),
        length=(6.0, 5.0),
        snap=True,
    )
    xy, u, _, _ = ctx.band(9.0, 62, 19, (hw + 1.6, hw + 2.6))
    sel = u[:, 18] < 0.7
    _add_trees(ctx, xy[sel], u[sel], u[sel, 17] < 0.2, 0.9)
    xy, u = _lattice_in_band(ctx, 6.0, 63, 16, 0.35, (hw + 0.8, hw + 2.5))
    _blobs(ctx, xy, u, (0.4, 0.9), "hedge", 0.3)
    _lamps(ctx, 18.0, hw + 0.6, 64)
    _signs(ctx, 40.0, hw + 0.5, 65)
    _linear(ctx, 16.0, hw + 1.6, 0.4, 66, "wall")
    _linear(ctx, 20.0, hw + 2.4, 0.3, 67, "fence")


def _canopies(ctx: _Ctx, spacing: float, salt: int) -> None:
    """Covered walkways: roof slabs 4-6 m above stretches of the path, on four columns each;
    a third of them under a second, wider slab 4-5 m higher (an upper storey's underside), so a
    walker sees ceilings overhead as well as walls and ground."""
    hw = ctx.spec.half_width
    xy, u, _, normal = ctx.band(spacing, salt, 7, (0.0, 0.05))
    keep = u[:, 0] < 0.7
    xy, u, normal = xy[keep], u[keep], normal[keep]
    n = len(xy)
    if n == 0:
        return
    tangent = np.column_stack([normal[:, 1], -normal[:, 0]])
    z = ctx.z(xy)
    length = spacing * (0.8 + 0.4 * u[:, 1])
    width = 2.0 * hw + 2.0 + 2.0 * u[:, 2]
    low = 4.0 + 2.0 * u[:, 3]
    yaw = _facing_yaw(normal)
    ones = np.ones(n)
    slab = np.column_stack([xy, z + low, length, width, 0.4 * ones, yaw, ones])
    ctx.boxes.add("building", slab)
    upper = u[:, 4] < 0.35
    high = slab[upper].copy()
    high[:, 2] += 4.0 + u[upper, 5]
    high[:, 3] += 4.0
    high[:, 4] += 4.0
    high[:, 5] = 0.6
    ctx.boxes.add("building", high)
    for along in (-0.45, 0.45):
        for across in (-1.0, 1.0):
            foot = (
                xy
                + along * length[:, None] * tangent
                + across * (0.5 * width[:, None] - 0.3) * normal
            )
            size = np.column_stack([0.35 * ones, 0.35 * ones, low + 0.2])
            ctx.boxes.add("pole", np.column_stack([foot, z - 0.2, size, yaw, ones]))
    ctx.tally("canopies", n)


def _build_arcade(ctx: _Ctx) -> None:
    """The campus with covered walkways over most of its paths."""
    _build_campus(ctx)
    _canopies(ctx, 12.0, 68)


_BUILDERS = {
    "urban": _build_urban,
    "suburban": _build_suburban,
    "forest": _build_forest,
    "campus": _build_campus,
    "arcade": _build_arcade,
}


# --------------------------------------------------------------------------- ground


def grid_triangles(ny: int, nx: int) -> I64:
    """Triangles of a row-major ``ny`` x ``nx`` vertex grid: first every cell's lower triangle
    (split along its (0,0)-(1,1) diagonal, as ``_GroundGrid.interpolate`` assumes), then every
    upper one, cells in row-major order."""
    v00 = (np.arange(ny - 1)[:, None] * nx + np.arange(nx - 1)[None, :]).ravel()
    v10, v01, v11 = v00 + 1, v00 + nx, v00 + nx + 1
    return np.concatenate([np.stack([v00, v10, v11], 1), np.stack([v00, v11, v01], 1)])


def _ground(ctx: _Ctx) -> _GroundGrid:
    """Height-field grid mesh over the area; road triangles get their own label."""
    res = GROUND_RES
    i0, j0 = np.floor(ctx.lo / res).astype(np.int64)
    i1, j1 = np.ceil(ctx.hi / res).astype(np.int64)
    gi, gj = np.meshgrid(np.arange(i0, i1 + 1), np.arange(j0, j1 + 1))
    xy = np.column_stack([gi.ravel(), gj.ravel()]).astype(np.float64) * res
    dist = ctx.roads.distance(xy)
    h = ctx.terrain.height(xy, dist)
    if not ctx.aliasing:
        ij = np.column_stack([gi.ravel(), gj.ravel()])
        noise = _hash_uniform(ctx.seed, 99, ij, 1)[:, 0] - 0.5
        h = h + 2.0 * ctx.spec.noise_amp * noise * ctx.terrain.offroad(dist)
    ny, nx = gi.shape
    verts = np.column_stack([xy, h])
    tris = grid_triangles(ny, nx)
    centroid = verts[tris].mean(axis=1)[:, :2]
    is_road = ctx.roads.distance(centroid) < ctx.spec.half_width
    variation = 0.85 + 0.3 * _hash_uniform(ctx.seed, 98, tris[:, :2].astype(np.int64), 1)[:, 0]
    for mask, label in ((is_road, "road"), (~is_road, "ground")):
        ctx.mesh.add((verts, tris[mask]), label, variation[mask])
    return _GroundGrid(float(i0 * res), float(j0 * res), res, h.reshape(ny, nx))


# --------------------------------------------------------------------------- world


@dataclass(frozen=True, eq=False)
class World:
    """A static triangle-mesh world with a ray-casting scene.

    ``labels`` (F,) holds a ``LABELS`` code and ``reflectance`` (F,) a value in [0, 1] per
    triangle; ``bounds`` is (xmin, ymin, xmax, ymax) of the ground area.
    """

    kind: str
    seed: int
    aliasing: bool
    vertices: F32
    triangles: NDArray[np.int32]
    labels: NDArray[np.uint8]
    reflectance: F32
    scene: o3d.t.geometry.RaycastingScene
    bounds: tuple[float, float, float, float]
    road_half_width: float
    counts: dict[str, int]
    build_seconds: float
    _grid: _GroundGrid
    _roads: _Roads

    def ground_height(self, xy: NDArray[np.floating]) -> F64:
        """Height of the ground mesh at ``xy`` (N, 2) (clamped to the ground area)."""
        return self._grid.interpolate(np.asarray(xy, dtype=np.float64).reshape(-1, 2))

    def road_distance(self, xy: NDArray[np.floating]) -> F64:
        """Distance from ``xy`` (N, 2) to the nearest road centre line."""
        return self._roads.distance(np.asarray(xy, dtype=np.float64).reshape(-1, 2))

    def stats(self) -> dict[str, float]:
        """Object counts plus mesh size and build time."""
        out: dict[str, float] = {k: float(v) for k, v in sorted(self.counts.items())}
        out["vertices"] = float(len(self.vertices))
        out["triangles"] = float(len(self.triangles))
        out["build_seconds"] = self.build_seconds
        return out


def build_world(
    kind: str,
    roads: Sequence[NDArray[np.floating]],
    seed: int,
    *,
    aliasing: bool = False,
    margin: float = 60.0,
) -> World:
    """Build a ``kind`` world (one of ``WORLD_KINDS``) around road centre polylines (N, 2) in
    metres; deterministic in ``seed``. ``margin`` pads the roads' bounding box."""
    import time

    if kind not in _BUILDERS:
        raise ValueError(f"unknown world kind {kind!r}; expected one of {WORLD_KINDS}")
    if not roads:
        raise ValueError("need at least one road polyline")
    start = time.perf_counter()
    lines = [np.asarray(r, dtype=np.float64)[:, :2] for r in roads]
    net = _Roads(lines)
    spec = _SPECS[kind]
    terrain = _Terrain(np.random.default_rng(seed), spec, net.angle, aliasing)
    allpts = np.vstack(lines)
    lo, hi = allpts.min(axis=0) - margin, allpts.max(axis=0) + margin
    ctx = _Ctx(kind, seed, spec, net, terrain, lo, hi, aliasing)
    grid = _ground(ctx)
    _BUILDERS[kind](ctx)
    ctx.boxes.flush(ctx.mesh)
    return assemble_world(
        kind, seed, aliasing, ctx.mesh, grid, net, spec.half_width, ctx.counts, start
    )


def assemble_world(
    kind: str,
    seed: int,
    aliasing: bool,
    mesh: _Mesh,
    grid: _GroundGrid,
    roads: _Roads,
    road_half_width: float,
    counts: dict[str, int],
    start: float,
) -> World:
    """The ``World`` of a finished mesh (ground included) with its ray-casting scene;
    ``start`` is the ``time.perf_counter()`` at which building began."""
    import time

    verts, tris, labels, refl = mesh.arrays()
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(
        o3d.core.Tensor.from_numpy(verts), o3d.core.Tensor.from_numpy(tris.astype(np.uint32))
    )
    bounds = (grid.x0, grid.y0, grid.x0 + grid.res * (grid.heights.shape[1] - 1),
              grid.y0 + grid.res * (grid.heights.shape[0] - 1))  # fmt: skip
    return World(
        kind=kind,
        seed=seed,
        aliasing=aliasing,
        vertices=verts,
        triangles=tris,
        labels=labels,
        reflectance=refl,
        scene=scene,
        bounds=bounds,
        road_half_width=road_half_width,
        counts=dict(counts),
        build_seconds=time.perf_counter() - start,
        _grid=grid,
        _roads=roads,
    )
