"""Lattice worlds: a regular street grid whose blocks are exact copies of one to three templates.

Street centre lines run along ``x = i * BLOCK_M`` and ``y = j * BLOCK_M`` (10 m wide, straight,
no jitter). Block ``(i, j)`` is the square ``[i, i + 1] x [j, j + 1] * BLOCK_M`` between four
streets; its buildings, trees, poles, cars, walls and fences are those of template
``template_index(i, j, n)``, built once by the urban placement functions of
:mod:`gmld_logs.sim.world` around one block and copied to every block of that template at the
same offsets from the block's corner. With 2 templates the blocks form a checkerboard, with 3
no two blocks side by side are alike. Two places a whole ``period_m(n)`` apart along x or y
(or ``BLOCK_M`` along both) see the same scene, ground included, up to sensor noise.

Optional, both deterministic from the seed: ``terrain`` lifts everything by a smooth terrain
that does not repeat (vertices move up by the height under them, so walls stay vertical), and
``landmarks`` adds that many unique objects beside the driven streets, which tell places apart.
Blocks are built only within ``margin_m`` of the driven paths; the street grid and the flat
ground cover the rectangle around them.
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Sequence

import numpy as np
from numpy.typing import NDArray

from gmld_logs.errors import ConfigError
from gmld_logs.sim.world import (
    _SPECS,
    GROUND_RES,
    World,
    _add_trees,
    _cars,
    _Ctx,
    _GroundGrid,
    _hash_uniform,
    _lamps,
    _linear,
    _Mesh,
    _Roads,
    _signs,
    _stack,
    _Terrain,
    _urban_buildings,
    assemble_world,
    blob_mesh,
    box_mesh,
    frustum_mesh,
    gable_mesh,
    grid_triangles,
)

__all__ = [
    "BLOCK_M",
    "MAX_TEMPLATES",
    "build_lattice_world",
    "landmark_sites",
    "period_m",
    "template_index",
]

F64 = NDArray[np.float64]
F32 = NDArray[np.float32]
I64 = NDArray[np.int64]

#: Street centre line to street centre line: 74 m of block between 10 m streets, so a scan
#: cropped to 40 m sees the facades on both sides and reaches into the neighbouring blocks.
BLOCK_M = 84.0
MAX_TEMPLATES = 3
#: Blocks stand within this of every driven point: the longest range of the simulated LiDARs,
#: so two driven places a period apart return the same points at every range.
MARGIN_M = 120.0
_SPEC = _SPECS["urban"]
_CELLS = round(BLOCK_M / GROUND_RES)  # ground cells per block side
assert _CELLS * GROUND_RES == BLOCK_M


def template_index(i: I64 | int, j: I64 | int, templates: int) -> I64:
    """Template of block ``(i, j)``: ``(i + (n - 1) * j) mod n`` (a checkerboard for 2)."""
    return np.asarray((np.asarray(i) + (templates - 1) * np.asarray(j)) % templates, np.int64)


def period_m(templates: int) -> float:
    """Shortest shift along x (or y) that maps every block onto a copy of the same template."""
    return templates * BLOCK_M


def _check_templates(templates: int) -> None:
    if not 1 <= templates <= MAX_TEMPLATES:
        raise ConfigError(f"lattice templates must be 1 to {MAX_TEMPLATES}, got {templates}")


# --------------------------------------------------------------------------- templates


def _build_block(ctx: _Ctx) -> None:
    """One city block: the urban street furniture of ``_build_urban`` and a continuous
    frontage of buildings 11-13 m from each street centre, a courtyard left in the middle."""
    hw = ctx.spec.half_width
    _urban_buildings(
        ctx,
        setback=(6.0, 2.0),
        depth=10.0,
        clear=3.0,
        spacing=14.0,
        width=(9.0, 5.0),
        length=(9.0, 6.0),
        snap=True,
    )
    xy, u, _, _ = ctx.band(12.0, 31, 19, (hw + 3.6, hw + 4.3))
    sel = u[:, 18] < 0.6
    _add_trees(ctx, xy[sel], u[sel], np.zeros(int(sel.sum()), dtype=bool), 1.0)
    _lamps(ctx, 24.0, hw + 2.6, 32)
    _signs(ctx, 48.0, hw + 2.2, 33)
    _cars(ctx, 8.0, hw + 1.1, 0.5, 34)
    _linear(ctx, 24.0, hw + 4.9, 0.35, 35, "wall")
    _linear(ctx, 24.0, hw + 5.2, 0.3, 36, "fence")


@dataclasses.dataclass(frozen=True)
class _Template:
    """One block's objects relative to its corner: float64 vertices and per-triangle data."""

    verts: F64
    tris: I64
    labels: NDArray[np.uint8]
    refl: F32
    counts: dict[str, int]


def _template(seed: int, index: int) -> _Template:
    """Template ``index`` of a world of ``seed``: the block ``[0, BLOCK_M]^2`` between its four
    streets (extended past the corners, so they cross there), on flat ground."""
    b = BLOCK_M
    lines = [np.array([[-b / 2, y], [1.5 * b, y]]) for y in (0.0, b)]
    lines += [np.array([[x, -b / 2], [x, 1.5 * b]]) for x in (0.0, b)]
    flat = dataclasses.replace(_SPEC, base_amp=0.0, bump_amp=0.0)
    terrain = _Terrain(np.random.default_rng(0), flat, 0.0, False)
    ctx = _Ctx(
        "lattice",
        MAX_TEMPLATES * seed + index,
        _SPEC,
        _Roads(lines, angle=0.0),
        terrain,
        np.zeros(2),
        np.full(2, b),
        False,
    )
    _build_block(ctx)
    ctx.boxes.flush(ctx.mesh)
    mesh = ctx.mesh
    return _Template(
        verts=np.vstack(mesh.verts),
        tris=np.vstack(mesh.tris),
        labels=np.concatenate(mesh.labels),
        refl=np.concatenate(mesh.refl),
        counts=dict(ctx.counts),
    )


# --------------------------------------------------------------------------- layout of blocks


def _blocks_near(paths: Sequence[F64], margin_m: float) -> I64:
    """Blocks ``(i, j)`` (k, 2) whose square comes within about ``margin_m`` of a path point."""
    from scipy.spatial import cKDTree

    pts = np.vstack([np.asarray(p, dtype=np.float64)[:, :2] for p in paths])
    lo = np.floor((pts.min(axis=0) - margin_m) / BLOCK_M).astype(np.int64)
    hi = np.floor((pts.max(axis=0) + margin_m) / BLOCK_M).astype(np.int64)
    gi, gj = np.meshgrid(np.arange(lo[0], hi[0] + 1), np.arange(lo[1], hi[1] + 1))
    ij = np.stack([gi.ravel(), gj.ravel()], 1)
    centre = (ij + 0.5) * BLOCK_M
    dist, _ = cKDTree(pts).query(centre)
    return ij[np.asarray(dist) <= margin_m + BLOCK_M / np.sqrt(2.0)]


def _street_lines(lo: I64, hi: I64) -> list[F64]:
    """Centre lines of every street of the block rectangle ``lo..hi`` (block indices, inclusive
    of the streets on its far sides)."""
    x0, y0 = lo * BLOCK_M
    x1, y1 = (hi + 1) * BLOCK_M
    lines = [np.array([[x, y0], [x, y1]]) for x in np.arange(lo[0], hi[0] + 2) * BLOCK_M]
    lines += [np.array([[x0, y], [x1, y]]) for y in np.arange(lo[1], hi[1] + 2) * BLOCK_M]
    return lines


def _street_distance(xy: F64) -> F64:
    """Distance to the nearest street centre line of the (unbounded) grid."""
    off = np.abs(xy - BLOCK_M * np.round(xy / BLOCK_M))
    return np.asarray(off.min(axis=1), dtype=np.float64)


# --------------------------------------------------------------------------- ground


def _lattice_ground(
    mesh: _Mesh, seed: int, lo: I64, hi: I64, terrain: _Terrain | None
) -> _GroundGrid:
    """Ground grid over blocks ``lo..hi`` that repeats every block: road labels and reflectance
    depend only on a cell's place within its block (integer arithmetic, no ties)."""
    res = GROUND_RES
    i0, j0 = lo * _CELLS
    i1, j1 = (hi + 1) * _CELLS
    gi, gj = np.meshgrid(np.arange(i0, i1 + 1), np.arange(j0, j1 + 1))
    xy = np.column_stack([gi.ravel(), gj.ravel()]).astype(np.float64) * res
    h = np.zeros(len(xy)) if terrain is None else terrain.height(xy, _street_distance(xy))
    ny, nx = gi.shape
    tris = grid_triangles(ny, nx)
    cells = (ny - 1) * (nx - 1)
    ci = np.tile(np.arange(i0, i1), ny - 1)
    cj = np.repeat(np.arange(j0, j1), nx - 1)
    # centroids in thirds of a cell: lower triangles (2, 1), upper ones (1, 2) into the cell
    third_x = np.concatenate([3 * ci + 2, 3 * ci + 1])
    third_y = np.concatenate([3 * cj + 1, 3 * cj + 2])
    period = 3 * _CELLS
    dx = np.minimum(third_x % period, period - third_x % period)
    dy = np.minimum(third_y % period, period - third_y % period)
    is_road = np.minimum(dx, dy) * res < 3.0 * _SPEC.half_width
    half = np.repeat([0, 1], cells)
    key = np.column_stack([np.tile(ci, 2) % _CELLS, (np.tile(cj, 2) % _CELLS) * 2 + half])
    variation = 0.85 + 0.3 * _hash_uniform(seed, 98, key.astype(np.int64), 1)[:, 0]
    verts = np.column_stack([xy, h])
    for mask, label in ((is_road, "road"), (~is_road, "ground")):
        mesh.add((verts, tris[mask]), label, variation[mask])
    return _GroundGrid(float(i0 * res), float(j0 * res), res, h.reshape(ny, nx))


# --------------------------------------------------------------------------- landmarks


def landmark_sites(seed: int, paths: Sequence[F64], count: int) -> F64:
    """Where the ``count`` landmarks of a world stand (count, 2): each beside the street under a
    path point drawn from ``seed``, 9 m from its centre line on a random side and at least
    15 m from a crossing."""
    if count == 0:
        return np.zeros((0, 2))
    rng = np.random.default_rng([seed, 11])
    pts = np.vstack([np.asarray(p, dtype=np.float64)[:, :2] for p in paths])
    pick = pts[rng.integers(0, len(pts), count)]
    side = rng.choice([-1.0, 1.0], count)
    off = pick - BLOCK_M * np.round(pick / BLOCK_M)  # from the nearest street of each axis
    along_x = np.abs(off[:, 1]) <= np.abs(off[:, 0])  # on a street along x (y = j * BLOCK_M)
    keep = _SPEC.half_width + 10.0
    sites = np.empty((count, 2))
    for axis, mask in ((0, along_x), (1, ~along_x)):
        other = 1 - axis
        base = BLOCK_M * np.floor(pick[mask, axis] / BLOCK_M)
        inside = np.clip(pick[mask, axis] - base, keep, BLOCK_M - keep)
        sites[mask, axis] = base + inside
        street = BLOCK_M * np.round(pick[mask, other] / BLOCK_M)
        sites[mask, other] = street + side[mask] * (_SPEC.half_width + 4.0)
    return sites


def _add_landmarks(mesh: _Mesh, seed: int, sites: F64, ground: F64) -> None:
    """A tower, a kiosk or a sculpture at each site, sizes and kinds drawn from ``seed``."""
    rng = np.random.default_rng([seed, 12])
    for xy, z in zip(sites, ground, strict=True):
        bottom = np.array([[xy[0], xy[1], z - 0.2]])
        kind = int(rng.integers(3))
        yaw = rng.uniform(0.0, np.pi, 1)
        if kind == 0:
            mesh.add(
                frustum_mesh(bottom, rng.uniform(0.8, 1.4, 1), rng.uniform(0.2, 0.5, 1),
                             rng.uniform(8.0, 14.0, 1), sides=8),
                "pole",
            )  # fmt: skip
        elif kind == 1:
            size = np.array([[rng.uniform(2.5, 4.0), rng.uniform(2.5, 4.0), rng.uniform(2.6, 3.4)]])
            mesh.add(box_mesh(bottom, size, yaw), "building")
            roof = bottom + np.array([[0.0, 0.0, size[0, 2]]])
            mesh.add(gable_mesh(roof, size[:, :2] + 0.4, rng.uniform(1.0, 2.0, 1), yaw), "building")
        else:
            mesh.add(box_mesh(bottom, np.array([[1.6, 1.6, 1.2]]), yaw), "wall")
            r = rng.uniform(1.0, 2.0)
            centre = bottom + np.array([[0.0, 0.0, 1.2 + r]])
            radii = np.array([[r, r * rng.uniform(0.7, 1.2), r * rng.uniform(0.8, 1.3)]])
            mesh.add(blob_mesh(centre, radii, rng.uniform(0.75, 1.15, (1, 12))), "rock")


# --------------------------------------------------------------------------- world


def build_lattice_world(
    seed: int,
    paths: Sequence[NDArray[np.floating]],
    *,
    templates: int = 2,
    terrain: bool = False,
    landmarks: int = 0,
    margin_m: float = MARGIN_M,
) -> World:
    """The lattice world of ``seed`` around the driven ``paths`` ((N, 2+) points each).

    Deterministic in its arguments; ``templates`` in 1..3; ``terrain`` and ``landmarks`` as in
    the module docstring.
    """
    _check_templates(templates)
    if landmarks < 0:
        raise ConfigError(f"lattice landmarks must be >= 0, got {landmarks}")
    if not paths or not any(len(p) for p in paths):
        raise ValueError("need at least one driven path")
    start = time.perf_counter()
    xy_paths = [np.asarray(p, dtype=np.float64)[:, :2] for p in paths if len(p)]
    blocks = _blocks_near(xy_paths, margin_m)
    lo, hi = blocks.min(axis=0), blocks.max(axis=0)
    roads = _Roads(_street_lines(lo, hi), angle=0.0)
    hills = _Terrain(np.random.default_rng(seed), _SPEC, 0.0, False) if terrain else None
    mesh = _Mesh()
    grid = _lattice_ground(mesh, seed, lo, hi, hills)
    which = template_index(blocks[:, 0], blocks[:, 1], templates)
    counts: dict[str, int] = {"blocks": len(blocks), "templates": templates}
    for t in range(templates):
        tpl = _template(seed, t)
        corners = blocks[which == t].astype(np.float64) * BLOCK_M
        if len(corners) == 0:
            continue
        origin = np.column_stack([corners, np.zeros(len(corners))])
        k = len(origin)
        verts, tris = _stack(np.broadcast_to(tpl.verts, (k, *tpl.verts.shape)), origin, tpl.tris)
        if hills is not None:
            verts[:, 2] += hills.height(verts[:, :2], _street_distance(verts[:, :2]))
        mesh.add_labelled(verts, tris, np.tile(tpl.labels, k), np.tile(tpl.refl, k))
        for name, n in tpl.counts.items():
            counts[name] = counts.get(name, 0) + n * k
    sites = landmark_sites(seed, xy_paths, landmarks)
    _add_landmarks(mesh, seed, sites, grid.interpolate(sites))
    counts["landmarks"] = len(sites)
    return assemble_world("lattice", seed, True, mesh, grid, roads, _SPEC.half_width, counts, start)
