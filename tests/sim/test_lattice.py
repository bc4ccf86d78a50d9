"""Lattice worlds (blocks that repeat exactly) and the chained, crossing and disjoint layouts."""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
from functools import cache
from pathlib import Path

import numpy as np
import open3d as o3d
import polars as pl
import pytest

from gmld_logs.errors import ConfigError
from gmld_logs.sim.lattice import (
    BLOCK_M,
    build_lattice_world,
    landmark_sites,
    period_m,
    template_index,
)
from gmld_logs.sim.layouts import DISJOINT_CLEARANCE_M, SessionLayout
from gmld_logs.sim.lidar import scan
from gmld_logs.sim.sensors import hdl64
from gmld_logs.sim.sessions import overlap_graph_connected, session_overlaps
from gmld_logs.sim.simulate import SimulateOptions, session_layout, simulate
from gmld_logs.sim.world import LABELS, World

EXACT = dataclasses.replace(hdl64, range_sigma=0.0, dropout=0.0)
#: A street along y = 0 long enough to hold a place and its twins two periods away.
STREET = np.column_stack([np.linspace(-10.0, 3 * period_m(3) + 10.0, 200), np.zeros(200)])
LATTICE = {"world": "lattice", "trajectory": "procedural", "sensor": "vlp16", "workers": 1}
TINY = {**LATTICE, "procedural_length_m": 300.0, "sessions": 3, "overlap_m": 40.0}


@cache
def street_world(templates: int = 2, landmarks: int = 0, terrain: bool = False) -> World:
    return build_lattice_world(
        7, [STREET], templates=templates, landmarks=landmarks, terrain=terrain, margin_m=60.0
    )


@cache
def layout(**changes: object) -> SessionLayout:
    return session_layout(SimulateOptions(**{**TINY, **changes}))  # type: ignore[arg-type]


def sensor_pose(w: World, xy: tuple[float, float], yaw: float = 0.4) -> np.ndarray:
    T = np.eye(4)
    T[:2, :2] = [[math.cos(yaw), -math.sin(yaw)], [math.sin(yaw), math.cos(yaw)]]
    T[:2, 3] = xy
    T[2, 3] = w.ground_height(np.array([xy]))[0] + 1.73
    return T


def ranges(w: World, xy: tuple[float, float]) -> tuple[np.ndarray, np.ndarray]:
    """Exact ranges of every HDL-64E ray from ``xy``, cropped to 40 m (inf beyond, or none),
    and the intensities of the returns (NaN where none)."""
    s = scan(w, sensor_pose(w, xy), EXACT, np.random.default_rng(0), organized=True)
    r = np.linalg.norm(s.xyz, axis=-1)
    return np.where(r < 40.0, r, np.inf), s.intensity


def same_fraction(w: World, a: tuple[float, float], b: tuple[float, float]) -> float:
    """Share of the rays with a return within 40 m at ``a`` or ``b`` whose ranges agree within
    1 mm and intensities within 1e-4."""
    (ra, ia), (rb, ib) = ranges(w, a), ranges(w, b)
    seen = np.isfinite(ra) | np.isfinite(rb)
    ra, rb, ia, ib = ra[seen], rb[seen], ia[seen], ib[seen]
    return float(np.mean((np.abs(ra - rb) < 1e-3) & (np.abs(ia - ib) < 1e-4)))


# ---------------------------------------------------------------------------- world


def test_template_index_is_a_checkerboard_and_repeats_by_the_period() -> None:
    i, j = np.meshgrid(np.arange(-4, 5), np.arange(-4, 5))
    assert np.all(template_index(i, j, 1) == 0)
    two = template_index(i, j, 2)
    assert np.all(two == (i + j) % 2) and np.all(two != template_index(i + 1, j, 2))
    three = template_index(i, j, 3)
    assert set(np.unique(three)) == {0, 1, 2}
    for n in (1, 2, 3):  # a period along x, along y, and one block along both
        p = round(period_m(n) / BLOCK_M)
        for di, dj in ((p, 0), (0, p), (1, 1)):
            assert np.all(template_index(i + di, j + dj, n) == template_index(i, j, n))
    assert np.all(three != template_index(i + 1, j, 3))  # no two blocks side by side alike
    assert np.all(three != template_index(i, j + 1, 3))


@pytest.mark.parametrize("templates", [1, 2, 3])
def test_places_a_period_apart_scan_the_same(templates: int) -> None:
    w = street_world(templates)
    here = (period_m(3) / 2 + 13.0, 1.5)  # mid-block, in a lane
    twin = (here[0] + period_m(templates), here[1])
    assert w.counts["buildings"] > 20 * w.counts["blocks"] - 1
    assert same_fraction(w, here, twin) > 0.995
    if templates > 1:  # one block along: the other template
        assert same_fraction(w, here, (here[0] + BLOCK_M, here[1])) < 0.6


def test_the_mesh_of_a_block_is_a_translated_copy() -> None:
    w = street_world(2)

    def block(i: int) -> np.ndarray:
        """Vertices (relative to the block's corner) of triangles inside block (i, 0)."""
        centre = w.vertices[w.triangles].mean(axis=1)
        inside = (np.floor(centre[:, 0] / BLOCK_M) == i) & (np.floor(centre[:, 1] / BLOCK_M) == 0)
        inside &= w.labels >= LABELS["building"]  # objects, not the ground grid
        v = w.vertices[w.triangles[inside]].reshape(-1, 3).astype(np.float64)
        v[:, 0] -= i * BLOCK_M
        return v[np.lexsort(v.T.round(3))]

    a, b, c = block(0), block(2), block(1)
    assert len(a) > 1000
    np.testing.assert_allclose(a, b, atol=1e-3)
    assert a.shape != c.shape or not np.allclose(a, c, atol=1e-3)


def test_a_landmark_tells_twin_places_apart() -> None:
    (site,) = landmark_sites(7, [STREET], 1)
    assert abs(abs(site[1]) - 9.0) < 1e-9  # beside the street y = 0, off the road
    here = (float(site[0]), 1.5)
    twin = (here[0] + period_m(2) * (1 if here[0] < 2 * period_m(2) else -1), here[1])
    assert same_fraction(street_world(2), here, twin) > 0.995
    w = street_world(2, landmarks=1)
    assert w.counts["landmarks"] == 1
    assert w.road_distance(site[None])[0] > w.road_half_width
    assert same_fraction(w, here, twin) < 0.99


def test_terrain_does_not_repeat_and_keeps_objects_on_the_ground() -> None:
    w = street_world(2, terrain=True)
    xy = np.array([[40.0, 20.0], [40.0 + period_m(2), 20.0], [40.0 + 2 * period_m(2), 20.0]])
    heights = w.ground_height(xy)
    assert np.ptp(heights) > 0.1
    assert same_fraction(w, (50.0, 1.5), (50.0 + period_m(2), 1.5)) < 0.95
    # every vertex is the flat world's, lifted by the ground under it: walls stay vertical and
    # objects stand as deep in the ground as on the flat (nothing floats)
    flat = street_world(2)
    assert w.vertices.shape == flat.vertices.shape
    np.testing.assert_array_equal(w.vertices[:, :2], flat.vertices[:, :2])
    lift = (w.vertices[:, 2] - flat.vertices[:, 2]).astype(np.float64)
    # (the ground mesh follows the terrain on a 3 m grid: a few cm off between its nodes)
    assert np.abs(lift - w.ground_height(w.vertices[:, :2])).max() < 0.1
    assert np.ptp(lift) > 0.5


def test_the_lattice_grid_covers_every_session_and_nothing_stands_on_the_road() -> None:
    lay = layout(disjoint_sessions=1)
    w = build_lattice_world(0, [p.trajectory.positions for p in lay.plans])
    xmin, ymin, xmax, ymax = w.bounds
    for plan in lay.plans:
        xy = plan.trajectory.positions[:, :2]
        assert xy.min(axis=0) @ [1, 0] > xmin + 40 and xy.max(axis=0) @ [1, 0] < xmax - 40
        assert xy[:, 1].min() > ymin + 40 and xy[:, 1].max() < ymax - 40
        assert w.road_distance(xy).max() < 3.6  # on the streets, in a lane
    # straight down onto every driven point: the road surface, not an object
    xy = np.vstack([p.trajectory.positions[::5, :2] for p in lay.plans])
    rays = np.zeros((len(xy), 6), np.float32)
    rays[:, :2], rays[:, 2], rays[:, 5] = xy, 30.0, -1.0
    hit = w.scene.cast_rays(o3d.core.Tensor(rays))
    labels = w.labels[hit["primitive_ids"].numpy()]
    assert np.all(labels == LABELS["road"])
    np.testing.assert_allclose(30.0 - hit["t_hit"].numpy(), w.ground_height(xy), atol=1e-4)


def test_bad_lattice_arguments_are_config_errors() -> None:
    with pytest.raises(ConfigError, match="templates must be 1 to 3"):
        build_lattice_world(0, [STREET], templates=4)
    with pytest.raises(ConfigError, match="landmarks must be >= 0"):
        build_lattice_world(0, [STREET], landmarks=-1)


# ---------------------------------------------------------------------------- layouts


def test_chained_sessions_overlap_their_neighbours_only_and_one_is_reversed() -> None:
    lay = layout()
    m = session_overlaps(lay.plans, radius_m=5.0)
    assert overlap_graph_connected(m)
    assert m[0, 1] > 0 and m[1, 2] > 0 and m[0, 2] == 0 == m[2, 0]
    assert any(p.reversed for p in lay.plans)
    alternate = layout(reverse="alternate", sessions=4, procedural_length_m=360.0)
    assert [p.reversed for p in alternate.plans] == [False, True, False, True]
    assert not any(p.reversed for p in layout(reverse="none").plans)


@pytest.mark.parametrize("templates", [1, 2, 3])
def test_disjoint_sessions_overlap_none_and_lie_a_whole_period_away(templates: int) -> None:
    lay = layout(disjoint_sessions=2, lattice_templates=templates)
    assert lay.disjoint == ("session_3", "session_4") and len(lay.plans) == 5
    for shift in lay.disjoint_offsets_m:
        assert shift > 0 and shift % period_m(templates) == 0
    near = session_overlaps(lay.plans, radius_m=DISJOINT_CLEARANCE_M)
    np.fill_diagonal(near, 0)
    assert near[3:].sum() == 0 and near[:, 3:].sum() == 0
    assert overlap_graph_connected(near[:3, :3])  # the chain stays connected
    # a disjoint session drives the same kind of route: on the streets, as long as the others
    lengths = [p.trajectory.length_m for p in lay.plans]
    assert min(lengths[3:]) > 0.8 * np.mean(lengths[:3])


def test_crossing_sessions_meet_at_right_angles_and_share_no_stretch() -> None:
    lay = layout(layout="crossing", procedural_length_m=450.0, disjoint_sessions=1)
    main = lay.plans[:3]
    m = session_overlaps(main, radius_m=5.0)
    for a, b in ((0, 1), (1, 2)):
        assert 0 < m[a, b] < 20  # a crossing: a few metres of each, at 10 Hz
        pa, pb = main[a].trajectory, main[b].trajectory
        d = np.linalg.norm(pa.positions[:, None, :2] - pb.positions[None, :, :2], axis=-1)
        ia, ib = np.unravel_index(np.argmin(d), d.shape)
        turn = np.degrees(abs(np.angle(np.exp(1j * (pa.yaw[ia] - pb.yaw[ib])))))
        assert 80.0 < turn < 100.0
        # about midway between the two ends of neither session: in from both ends
        for traj, k in ((pa, ia), (pb, ib)):
            s = traj.distances()
            assert 15.0 < s[k] < s[-1] - 15.0
    assert m[0, 2] == 0 == m[2, 0]
    for plan in main:
        assert plan.trajectory.length_m == pytest.approx(150.0, abs=3.0)


def test_crossing_works_on_a_road_world_too() -> None:
    lay = session_layout(
        SimulateOptions(
            world="urban", trajectory="procedural", layout="crossing", sessions=3,
            procedural_length_m=450.0,
        )
    )  # fmt: skip
    m = session_overlaps(lay.plans, radius_m=5.0)
    assert m[0, 1] > 0 and m[1, 2] > 0 and len(lay.pieces) == 3


def test_layout_is_deterministic_in_the_seed() -> None:
    a = session_layout(SimulateOptions(**{**TINY, "disjoint_sessions": 1}))  # type: ignore[arg-type]
    b = layout(disjoint_sessions=1)
    c = layout(disjoint_sessions=1, seed=1)
    for pa, pb in zip(a.plans, b.plans, strict=True):
        assert np.array_equal(pa.trajectory.T_world_base, pb.trajectory.T_world_base)
    assert not np.array_equal(
        a.plans[0].trajectory.T_world_base, c.plans[0].trajectory.T_world_base
    )


# ---------------------------------------------------------------------------- simulate and CLI


def _digest(root: Path) -> dict[str, str]:
    return {
        str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest()
        for p in sorted(root.rglob("*"))
        if p.is_file() and p.name != "simulation.json"
    }


def test_simulate_a_lattice_with_a_disjoint_session(tmp_path: Path) -> None:
    options = {**TINY, "disjoint_sessions": 1, "max_keyframes": 3, "lattice_landmarks": 2}
    simulate(SimulateOptions(**options), tmp_path / "a")  # type: ignore[arg-type]
    simulate(SimulateOptions(**{**options, "workers": 2}), tmp_path / "b")  # type: ignore[arg-type]
    simulate(SimulateOptions(**{**options, "seed": 1}), tmp_path / "c")  # type: ignore[arg-type]
    da, db, dc = _digest(tmp_path / "a"), _digest(tmp_path / "b"), _digest(tmp_path / "c")
    assert da == db
    assert da["session_3.mcap"] != dc["session_3.mcap"]
    truth = pl.read_parquet(tmp_path / "a" / "ground_truth" / "ground_truth.parquet")
    assert sorted(truth["session"].unique()) == [f"session_{k}" for k in range(4)]
    xy = {s: g.select("x", "y").to_numpy() for (s,), g in truth.group_by("session")}
    others = np.vstack([xy[f"session_{k}"] for k in range(3)])
    gap = np.linalg.norm(xy["session_3"][:, None] - others[None], axis=-1).min()
    assert gap > DISJOINT_CLEARANCE_M  # in the one world frame, far from the rest
    manifest = json.loads((tmp_path / "a" / "simulation.json").read_text())
    assert [s["disjoint"] for s in manifest["sessions"]] == [False, False, False, True]
    assert manifest["layout"]["disjoint_sessions"] == ["session_3"]
    assert manifest["lattice"]["period_m"] == period_m(2)
    assert manifest["world"]["landmarks"] == 2
    assert np.asarray(manifest["overlap_poses_within_5m"])[3, :3].sum() == 0


def test_cli_lattice_flags(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    from gmld_logs.cli.main import main

    args = ["simulate", "--world", "lattice", "--trajectory", "procedural"]
    args += ["--lattice-templates", "3", "--lattice-terrain", "--lattice-landmarks", "1"]
    args += ["--layout", "crossing", "--procedural-length", "420", "--sessions", "3"]
    args += ["--disjoint-sessions", "1", "--max-keyframes", "2", "--sensor", "vlp16"]
    assert main([*args, "--workers", "1", "-o", str(tmp_path / "sim")]) == 0
    assert "session_3" in capsys.readouterr().out
    options = json.loads((tmp_path / "sim" / "simulation.json").read_text())["options"]
    assert options["lattice_templates"] == 3 and options["lattice_terrain"] is True
    assert options["layout"] == "crossing" and options["disjoint_sessions"] == 1
    assert options["procedural_length_m"] == 420.0 and options["lattice_landmarks"] == 1


@pytest.mark.parametrize(
    ("flags", "says"),
    [
        (["--world", "lattice", "--lattice-templates", "4"], "lattice_templates"),
        (["--world", "lattice", "--lattice-templates", "0"], "lattice_templates"),
        (["--world", "lattice", "--lattice-landmarks", "-1"], "lattice_landmarks"),
        (["--world", "lattice", "--disjoint-sessions", "-2"], "disjoint_sessions"),
        (["--world", "lattice", "--layout", "zigzag"], "layout"),
        (["--world", "lattice", "--reverse", "backwards"], "reverse"),
        (["--world", "urban", "--disjoint-sessions", "1"], "needs --world lattice"),
        (["--world", "urban", "--lattice-templates", "3"], "needs --world lattice"),
        (["--world", "lattice", "--trajectory", "kitti00"], "--trajectory procedural"),
        (["--world", "lattice", "--aliasing"], "--aliasing"),
        (["--world", "lattice", "--layout", "crossing", "--procedural-length", "300"], "124 m"),
    ],
)
def test_cli_bad_lattice_values_give_one_line(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], flags: list[str], says: str
) -> None:
    from gmld_logs.cli.main import main

    base = ["simulate", "--trajectory", "procedural", "--sessions", "3"]
    code = main([*base, *flags, "--max-keyframes", "2", "-o", str(tmp_path / "sim")])
    out, err = capsys.readouterr()
    assert code == 2, err
    assert "Traceback" not in out + err
    lines = err.splitlines()
    assert len(lines) == 1 and lines[0].startswith("gmld: error: "), err
    assert says in lines[0], err
    assert not (tmp_path / "sim").exists()
