"""Procedural worlds and ray-cast LiDAR: determinism, geometry ground truth, sensor models."""

from __future__ import annotations

import dataclasses
import itertools
import math
from functools import cache

import numpy as np
import open3d as o3d
import pytest

from gmld_logs.sim.lidar import scan
from gmld_logs.sim.sensors import (
    SENSORS,
    LidarSensor,
    hdl64,
    os0_64,
    os0_128,
    os1_64,
    ray_directions,
    vlp16,
)
from gmld_logs.sim.world import ALIAS_PERIOD, LABELS, WORLD_KINDS, World, build_world

SQUARE = np.array([[0.0, 0.0], [120.0, 0.0], [120.0, 100.0], [0.0, 100.0], [0.0, 0.0]])
STRAIGHT = np.array([[-150.0, 0.0], [350.0, 0.0]])
EXACT = dataclasses.replace(hdl64, range_sigma=0.0, dropout=0.0)


@cache
def world(
    kind: str = "urban", seed: int = 3, aliasing: bool = False, road: str = "square"
) -> World:
    line = SQUARE if road == "square" else STRAIGHT
    return build_world(kind, [line], seed, aliasing=aliasing, margin=40.0)


def pose(w: World, xy: tuple[float, float], yaw: float = 0.3) -> np.ndarray:
    T = np.eye(4)
    T[:2, :2] = [[math.cos(yaw), -math.sin(yaw)], [math.sin(yaw), math.cos(yaw)]]
    T[:2, 3] = xy
    T[2, 3] = w.ground_height(np.array([xy]))[0] + 1.73
    return T


def to_world(T: np.ndarray, xyz: np.ndarray) -> np.ndarray:
    return np.asarray(xyz, np.float64) @ T[:3, :3].T + T[:3, 3]


def mesh_distance(w: World, pts: np.ndarray) -> np.ndarray:
    q = o3d.core.Tensor.from_numpy(np.ascontiguousarray(pts, dtype=np.float32))
    return w.scene.compute_distance(q).numpy()


def test_world_is_deterministic_in_seed() -> None:
    a, b = world(), build_world("urban", [SQUARE], 3, margin=40.0)
    assert np.array_equal(a.vertices, b.vertices)
    assert np.array_equal(a.triangles, b.triangles)
    c = build_world("urban", [SQUARE], 4, margin=40.0)
    assert a.vertices.shape != c.vertices.shape or not np.array_equal(a.vertices, c.vertices)


def test_world_does_not_depend_on_road_order() -> None:
    cross = np.array([[-20.0, 50.0], [140.0, 47.0]])
    a = build_world("suburban", [SQUARE, cross], 1, margin=30.0)
    b = build_world("suburban", [cross, SQUARE], 1, margin=30.0)
    assert np.array_equal(a.vertices, b.vertices)
    assert np.array_equal(a.triangles, b.triangles)


def test_scan_is_deterministic_in_rng() -> None:
    w = world()
    T = pose(w, (60.0, 0.0))
    s1 = scan(w, T, hdl64, np.random.default_rng(7))
    s2 = scan(w, T, hdl64, np.random.default_rng(7))
    s3 = scan(w, T, hdl64, np.random.default_rng(8))
    assert np.array_equal(s1.xyz, s2.xyz) and np.array_equal(s1.intensity, s2.intensity)
    assert s1.xyz.shape != s3.xyz.shape or not np.array_equal(s1.xyz, s3.xyz)


@pytest.mark.parametrize("kind", WORLD_KINDS)
def test_exact_points_lie_on_the_mesh(kind: str) -> None:
    w = world(kind)
    T = pose(w, (120.0, 40.0), yaw=1.2)
    s = scan(w, T, EXACT, np.random.default_rng(0))
    assert s.n_points > 50_000
    dist = mesh_distance(w, to_world(T, s.xyz))
    # compute_distance itself is off by up to a few mm on a handful of sliver faces (box faces of
    # pilasters, railings): allow 1e-4 of the points there, the rest must be exact.
    assert np.mean(dist < 1e-3) > 0.9999 and dist.max() < 1e-2


def test_noisy_points_lie_on_the_mesh_within_noise() -> None:
    w = world()
    T = pose(w, (30.0, 100.0), yaw=-2.0)
    s = scan(w, T, hdl64, np.random.default_rng(0))
    dist = mesh_distance(w, to_world(T, s.xyz))
    assert np.mean(dist < 4 * hdl64.range_sigma) > 0.999
    assert np.median(dist) > 0.1 * hdl64.range_sigma  # the noise is really there
    moved = T.copy()
    moved[0, 3] += 0.5  # a wrong pose must not pass
    assert np.mean(mesh_distance(w, to_world(moved, s.xyz)) < 4 * hdl64.range_sigma) < 0.9


@pytest.mark.parametrize("kind", WORLD_KINDS)
def test_nothing_is_placed_on_the_road(kind: str) -> None:
    w = world(kind)
    t = np.linspace(0.0, 1.0, 400)[:, None]
    centre = np.vstack([a + t * (b - a) for a, b in itertools.pairwise(SQUARE)])
    # from high above; in the arcade from under its roofs (at least 4 m up), which span the road
    top = w.ground_height(centre) + 3.5 if kind == "arcade" else np.full(len(centre), 500.0)
    rays = np.zeros((len(centre), 6), np.float32)
    rays[:, :2], rays[:, 2], rays[:, 5] = centre, top, -1.0
    hit = w.scene.cast_rays(o3d.core.Tensor.from_numpy(rays))
    z = top - hit["t_hit"].numpy()
    assert np.allclose(z, w.ground_height(centre), atol=1e-3)
    assert np.all(w.labels[hit["primitive_ids"].numpy()] == LABELS["road"])


def test_road_is_smoother_than_offroad_ground() -> None:
    w = world("forest")
    x = np.linspace(10.0, 110.0, 200)
    on = w.ground_height(np.column_stack([x, np.zeros_like(x)]))
    off = w.ground_height(np.column_stack([x, np.full_like(x, -25.0)]))
    assert np.std(np.diff(on, 2)) < 0.3 * np.std(np.diff(off, 2))


def test_organized_scan_shape_and_nan_pattern() -> None:
    w = world()
    T = pose(w, (60.0, 100.0))
    org = scan(w, T, hdl64, np.random.default_rng(5), organized=True)
    flat = scan(w, T, hdl64, np.random.default_rng(5))
    assert org.xyz.shape == (64, 2083, 3) and org.intensity.shape == (64, 2083)
    nan = np.isnan(org.xyz)
    assert np.array_equal(nan.any(-1), nan.all(-1))
    assert np.array_equal(nan[..., 0], np.isnan(org.intensity))
    assert np.array_equal(org.label[nan[..., 0]], np.zeros(int(nan[..., 0].sum()), np.uint8))
    assert 0 < nan[..., 0].sum() < nan[..., 0].size
    assert nan[0].mean() > nan[-1].mean()  # upward beams miss more often than downward ones
    assert np.array_equal(org.xyz[org.valid], flat.xyz)
    assert np.array_equal(org.ring[org.valid], flat.ring)
    assert np.all(np.isfinite(flat.xyz))


@pytest.mark.parametrize("name", sorted(SENSORS))
def test_points_within_range_limits(name: str) -> None:
    sensor = dataclasses.replace(SENSORS[name], max_range=25.0, min_range=4.0)
    w = world()
    s = scan(w, pose(w, (0.0, 50.0)), sensor, np.random.default_rng(1))
    r = np.linalg.norm(s.xyz, axis=1)
    assert s.n_points > 0
    assert r.min() >= sensor.min_range and r.max() <= sensor.max_range
    full = scan(w, pose(w, (0.0, 50.0)), SENSORS[name], np.random.default_rng(1))
    assert np.linalg.norm(full.xyz, axis=1).max() > 25.0  # the limit really cut something


def test_intensity_in_unit_range_and_varies() -> None:
    w = world()
    s = scan(w, pose(w, (60.0, 0.0)), hdl64, np.random.default_rng(2))
    assert s.intensity.dtype == np.float32
    assert s.intensity.min() >= 0.0 and s.intensity.max() <= 1.0
    assert np.std(s.intensity) > 0.02


def _ranges(w: World, x: float) -> np.ndarray:
    s = scan(w, pose(w, (x, 0.0), yaw=0.0), EXACT, np.random.default_rng(0), organized=True)
    r = np.linalg.norm(s.xyz, axis=-1)
    return np.where(r < 30.0, r, np.inf)


@pytest.mark.parametrize("kind", ["urban", "suburban"])
def test_aliasing_world_repeats_along_the_road(kind: str) -> None:
    def same_fraction(w: World) -> float:
        a, b = _ranges(w, 100.0), _ranges(w, 100.0 + ALIAS_PERIOD)
        near = np.isfinite(a) | np.isfinite(b)
        return float(np.mean(np.abs(a[near] - b[near]) < 1e-3))

    alias = world(kind, aliasing=True, road="straight")
    assert alias.counts.get("buildings", 0) + alias.counts.get("houses", 0) > 0
    assert same_fraction(alias) > 0.98
    assert same_fraction(world(kind, aliasing=False, road="straight")) < 0.5


def test_world_kinds_have_their_objects() -> None:
    urban, suburban, forest, campus, arcade = (world(k).counts for k in WORLD_KINDS)
    for key in ("buildings", "trees", "poles", "cars", "walls", "fences", "signs"):
        assert urban.get(key, 0) > 0, key
    for key in ("houses", "trees", "hedges", "cars"):
        assert suburban.get(key, 0) > 0, key
    for key in ("buildings", "trees", "bushes", "poles", "walls", "fences"):
        assert campus.get(key, 0) > 0, key
    assert "cars" not in campus
    assert arcade["canopies"] > 0 and "canopies" not in campus
    assert forest["trees"] > 5 * forest.get("huts", 0) and forest["trees"] > urban["trees"]
    assert 10_000 < len(world().triangles) < 400_000
    with pytest.raises(ValueError, match="unknown world kind"):
        build_world("moon", [SQUARE], 0)


def _free_range(w: World) -> np.ndarray:
    """Horizontal distance to the first surface, from 1.73 m above the road centre of SQUARE."""
    t = np.linspace(0.05, 0.95, 12)[:, None]
    centre = np.vstack([a + t * (b - a) for a, b in itertools.pairwise(SQUARE)])
    az = np.linspace(0.0, 2.0 * np.pi, 90, endpoint=False)
    rays = np.zeros((len(centre), len(az), 6), np.float32)
    rays[..., :2] = centre[:, None, :]
    rays[..., 2] = (w.ground_height(centre) + 1.73)[:, None]
    rays[..., 3], rays[..., 4] = np.cos(az), np.sin(az)
    hit = w.scene.cast_rays(o3d.core.Tensor.from_numpy(rays.reshape(-1, 6)))
    return np.minimum(hit["t_hit"].numpy(), 200.0)


def test_campus_is_a_short_range_world() -> None:
    campus, urban = np.median(_free_range(world("campus"))), np.median(_free_range(world()))
    assert campus < 20.0 and campus < 0.7 * urban


def _overhead(w: World) -> np.ndarray:
    """Distance straight up to the first surface, from 1.73 m above the road centre of SQUARE."""
    t = np.linspace(0.02, 0.98, 50)[:, None]
    centre = np.vstack([a + t * (b - a) for a, b in itertools.pairwise(SQUARE)])
    rays = np.zeros((len(centre), 6), np.float32)
    rays[:, :2] = centre
    rays[:, 2] = w.ground_height(centre) + 1.73
    rays[:, 5] = 1.0
    hit = w.scene.cast_rays(o3d.core.Tensor.from_numpy(rays))
    return hit["t_hit"].numpy()


def test_arcade_walkways_are_covered_and_the_campus_is_not() -> None:
    arcade, campus = _overhead(world("arcade")), _overhead(world("campus"))
    covered = arcade < 12.0
    assert 0.4 < covered.mean() < 0.95 and (campus < 12.0).mean() < 0.1
    assert np.all(arcade[covered] > 2.0)  # ceilings are well above a walker's sensor


def test_urban_facades_are_not_flat() -> None:
    w = world()
    s = scan(w, pose(w, (60.0, 0.0)), EXACT, np.random.default_rng(0))
    pts = to_world(pose(w, (60.0, 0.0)), s.xyz)[s.label == LABELS["building"]]
    assert len(pts) > 5_000
    normals_z = np.abs(
        w.scene.compute_closest_points(o3d.core.Tensor.from_numpy(pts.astype(np.float32)))[
            "primitive_normals"
        ].numpy()[:, 2]
    )
    vertical = pts[normals_z < 0.1]
    # Road-distance of points on walls facing the road: recesses/pilasters give several levels.
    depth = np.round(w.road_distance(vertical[:, :2]) / 0.35)
    assert len(np.unique(depth)) > 10


@pytest.mark.parametrize(
    ("sensor", "beams", "top", "bottom", "columns"),
    [
        (hdl64, 64, 2.0, -24.9, 2083),
        (os1_64, 64, 16.6, -16.6, 1024),
        (os0_64, 64, 45.0, -45.0, 1024),
        (os0_128, 128, 45.0, -45.0, 1024),
        (vlp16, 16, 15.0, -15.0, 1800),
    ],
)
def test_sensor_beams_and_elevations(
    sensor: LidarSensor, beams: int, top: float, bottom: float, columns: int
) -> None:
    assert sensor.beams == beams and sensor.columns == columns
    assert max(sensor.elevations_deg) == pytest.approx(top)
    assert min(sensor.elevations_deg) == pytest.approx(bottom)
    dirs = ray_directions(sensor)
    assert dirs.shape == (beams, columns, 3)
    assert np.allclose(np.linalg.norm(dirs, axis=-1), 1.0, atol=1e-6)
    elev = np.rad2deg(np.arcsin(dirs[:, 0, 2]))
    assert np.allclose(elev, sensor.elevations_deg, atol=1e-4)
    assert sensor.with_columns(2048).columns == 2048


def test_hdl64_upper_block_is_denser_than_lower() -> None:
    step = -np.diff(hdl64.elevations_deg)
    assert np.allclose(step[:31], 1 / 3, atol=0.01) and np.allclose(step[32:], 0.52, atol=0.02)
