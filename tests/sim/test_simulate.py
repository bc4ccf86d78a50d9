"""``simulate`` end to end: every format ingests, same seed gives the same bytes, truth is true."""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import numpy as np
import polars as pl
import pytest

from gmld_logs.errors import ConfigError, OutputError
from gmld_logs.geometry.se3 import from_translation_quaternion, inverse
from gmld_logs.ingest.options import IngestOptions
from gmld_logs.ingest.session import ingest_log
from gmld_logs.sim.sensors import SENSORS
from gmld_logs.sim.simulate import SimulateOptions, simulate
from gmld_logs.sim.trajectory import procedural_road_network, road_polylines
from gmld_logs.sim.world import build_world

SMALL = {
    "trajectory": "procedural",
    "procedural_length_m": 400.0,
    "sessions": 2,
    "max_keyframes": 6,
    "sensor": "vlp16",
    "workers": 1,
}


def _digest(root: Path) -> dict[str, str]:
    return {
        str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest()
        for p in sorted(root.rglob("*"))
        if p.is_file()
    }


def _truth(out: Path) -> pl.DataFrame:
    return pl.read_parquet(out / "ground_truth" / "ground_truth.parquet")


@pytest.mark.parametrize("fmt", ["mcap", "ros2-sqlite3", "ros2-mcap", "ros1"])
def test_every_format_ingests_and_matches_truth(tmp_path: Path, fmt: str) -> None:
    options = SimulateOptions(**SMALL, format=fmt)  # type: ignore[arg-type]
    outputs = simulate(options, tmp_path / "sim")
    truth = _truth(tmp_path / "sim")
    for out in outputs:
        result = ingest_log(out.log, tmp_path / "work", IngestOptions())
        assert result.counts.keyframes == out.clouds == 6
        kf = pl.read_parquet(tmp_path / "work" / "keyframes" / f"{out.name}.parquet")
        gt = truth.filter(pl.col("session") == out.name).sort("keyframe")
        assert kf["stamp_ns"].to_list() == gt["stamp_ns"].to_list()
        T = np.asarray(kf["T_odom_sensor"].to_list()).reshape(-1, 4, 4)
        T_gt = from_translation_quaternion(
            gt.select("x", "y", "z").to_numpy(), gt.select("qx", "qy", "qz", "qw").to_numpy()
        )
        # odometry drifts, but a 2 m step is within a few cm of the true one
        step_err = inverse(inverse(T_gt[:-1]) @ T_gt[1:]) @ (inverse(T[:-1]) @ T[1:])
        assert np.linalg.norm(step_err[:, :3, 3], axis=1).max() < 0.1
        # the odom frame starts at the first base pose: the first sensor pose is the extrinsic
        assert np.linalg.norm(T[0][:3, 3] - [-0.3, 0.0, 1.73]) < 1e-6


def test_same_seed_same_bytes_other_seed_other_bytes(tmp_path: Path) -> None:
    a = simulate(SimulateOptions(**SMALL), tmp_path / "a")  # type: ignore[arg-type]
    b = simulate(SimulateOptions(**{**SMALL, "workers": 2}), tmp_path / "b")  # type: ignore[arg-type]
    simulate(SimulateOptions(**{**SMALL, "seed": 1}), tmp_path / "c")  # type: ignore[arg-type]
    logs = [o.log.name for o in a]
    da, db, dc = _digest(tmp_path / "a"), _digest(tmp_path / "b"), _digest(tmp_path / "c")
    for name in [*logs, "ground_truth/ground_truth.parquet", "ground_truth/session_0.tum"]:
        assert da[name] == db[name]
        assert da[name] != dc[name]
    assert [o.clouds for o in a] == [o.clouds for o in b]


def _distances_to_the_world(
    tmp_path: Path, options: SimulateOptions
) -> tuple[np.ndarray, list[np.ndarray]]:
    """Session 0's true sensor poses, and per keyframe its points' distances to the world's
    surfaces once placed by them."""
    outputs = simulate(options, tmp_path / "sim")
    ingest_log(outputs[0].log, tmp_path / "work")
    kf = pl.read_parquet(tmp_path / "work" / "keyframes" / "session_0.parquet")
    gt = _truth(tmp_path / "sim").filter(pl.col("session") == "session_0").sort("keyframe")
    source = procedural_road_network(options.seed, length=options.procedural_length_m)
    world = build_world(options.world, road_polylines(source), options.seed)
    import open3d as o3d

    T = from_translation_quaternion(
        gt.select("x", "y", "z").to_numpy(), gt.select("qx", "qy", "qz", "qw").to_numpy()
    )
    distances = []
    for row, pts in enumerate(kf["points"].to_list()):
        p = np.asarray(pts) @ T[row, :3, :3].T + T[row, :3, 3]
        distances.append(
            world.scene.compute_distance(o3d.core.Tensor(p.astype(np.float32))).numpy()
        )
    return T, distances


def test_points_placed_by_truth_land_on_the_world(tmp_path: Path) -> None:
    options = SimulateOptions(**{**SMALL, "sensor": "hdl64", "max_keyframes": 2})  # type: ignore[arg-type]
    _, distances = _distances_to_the_world(tmp_path, options)
    for d in distances:
        assert len(d) > 50_000
        assert np.quantile(d, 0.99) < 0.08  # range noise sigma 0.02 m along the ray


def test_sessions_overlap_and_manifest(tmp_path: Path) -> None:
    simulate(
        SimulateOptions(
            **{
                **SMALL,
                "max_keyframes": None,
                "sessions": 3,  # type: ignore[arg-type]
                "keyframe_spacing_m": 10.0,
            }
        ),
        tmp_path / "sim",
    )
    manifest = json.loads((tmp_path / "sim" / "simulation.json").read_text())
    overlaps = np.asarray(manifest["overlap_poses_within_5m"])
    assert overlaps.shape == (3, 3)
    off = overlaps + overlaps.T
    np.fill_diagonal(off, 0)
    assert (off.sum(axis=1) > 0).all()  # each session overlaps another
    assert any(s["reversed"] for s in manifest["sessions"])


def test_refuses_existing_simulation_and_bad_options(tmp_path: Path) -> None:
    simulate(SimulateOptions(**SMALL), tmp_path / "sim")  # type: ignore[arg-type]
    with pytest.raises(OutputError, match="exists and is not empty"):
        simulate(SimulateOptions(**SMALL), tmp_path / "sim")  # type: ignore[arg-type]
    with pytest.raises(ConfigError, match="exclude each other"):
        simulate(
            SimulateOptions(**{**SMALL, "organized": True, "voxel_m": 0.2}),  # type: ignore[arg-type]
            tmp_path / "other",
        )
    with pytest.raises(ConfigError, match="no such file"):
        simulate(
            SimulateOptions(**{**SMALL, "trajectory": str(tmp_path / "none.txt")}),  # type: ignore[arg-type]
            tmp_path / "third",
        )


def test_all_scans_at_10hz_then_ingest_selects_keyframes(tmp_path: Path) -> None:
    options = SimulateOptions(
        **{
            **SMALL,
            "all_scans": True,
            "max_keyframes": 40,  # type: ignore[arg-type]
            "sessions": 1,
        }
    )
    (out,) = simulate(options, tmp_path / "sim")
    truth = _truth(tmp_path / "sim")
    assert np.all(np.diff(truth["stamp_ns"].to_numpy()) == 100_000_000)  # every 10 Hz scan
    result = ingest_log(out.log, tmp_path / "work", IngestOptions(keyframe_distance=2.0))
    assert result.counts.clouds_read == 40
    kf = pl.read_parquet(tmp_path / "work" / "keyframes" / "session_0.parquet")
    T = np.asarray(kf["T_odom_sensor"].to_list()).reshape(-1, 4, 4)
    steps = np.linalg.norm(np.diff(T[:, :3, 3], axis=0), axis=1)
    assert 2 <= len(kf) < 40
    assert steps.min() > 2.0
    assert result.counts.skipped_by_selection == 40 - len(kf)


def test_cli_simulate_then_inspect(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    from gmld_logs.cli.main import main

    code = main(
        [
            "simulate",
            "--trajectory",
            "procedural",
            "--sessions",
            "2",
            "--max-keyframes",
            "3",
            "--sensor",
            "vlp16",
            "--format",
            "ros2-sqlite3",
            "--workers",
            "1",
            "-o",
            str(tmp_path / "sim"),
        ]
    )
    assert code == 0
    assert "session_1" in capsys.readouterr().out
    assert main(["inspect", "--json", str(tmp_path / "sim" / "session_0")]) == 0
    report = json.loads(capsys.readouterr().out)[0]
    assert report["ingest"]["points_topic"] == "/lidar/points"
    assert {t["name"]: t["count"] for t in report["topics"]}["/odometry"] == 3


def test_tilted_poses_keep_the_sensor_in_place_and_tilt_by_the_median_asked() -> None:
    from gmld_logs.sim.simulate import sensor_extrinsic, tilted

    rng = np.random.default_rng(0)
    base = np.tile(np.eye(4), (4000, 1, 1))
    base[:, :2, 3] = rng.uniform(-50, 50, (4000, 2))
    extrinsic = sensor_extrinsic(1.73)
    out = tilted(base, extrinsic, 10.0, np.random.default_rng(1))
    sensor_before, sensor_after = base @ extrinsic, out @ extrinsic
    np.testing.assert_allclose(sensor_after[:, :3, 3], sensor_before[:, :3, 3], atol=1e-9)
    tilt = np.degrees(np.arccos(np.clip(sensor_after[:, 2, 2], -1, 1)))
    assert 9.5 < np.median(tilt) < 10.5
    assert tilted(base, extrinsic, 0.0, np.random.default_rng(1)) is base


def test_a_hand_held_sensor_scans_from_its_tilted_pose(tmp_path: Path) -> None:
    options = SimulateOptions(  # type: ignore[arg-type]
        **{**SMALL, "sensor": "os0_64", "max_keyframes": 3, "sensor_tilt_deg": 15.0}
    )
    T, distances = _distances_to_the_world(tmp_path, options)
    assert np.degrees(np.arccos(T[:, 2, 2])).max() > 5.0  # the truth carries the tilt ...
    for d in distances:
        assert np.quantile(d, 0.99) < 0.12  # ... and the points placed by it land on the world


def test_accumulated_sweeps_land_on_the_world_and_fill_in_the_rings(tmp_path: Path) -> None:
    base = {**SMALL, "sensor": "os0_64", "max_keyframes": 3, "sensor_tilt_deg": 10.0}
    one = SimulateOptions(**base)  # type: ignore[arg-type]
    many = SimulateOptions(**{**base, "sweeps": 4, "sweep_wobble_deg": 1.5})  # type: ignore[arg-type]
    T_one, single = _distances_to_the_world(tmp_path / "one", one)
    T_many, accumulated = _distances_to_the_world(tmp_path / "many", many)
    # the keyframe poses are the same; only the clouds gather the earlier sweeps
    np.testing.assert_allclose(T_many, T_one, atol=1e-9)
    for d1, d4 in zip(single, accumulated, strict=True):
        assert len(d4) > 2.5 * len(d1)  # earlier sweeps add returns that one sweep lacks
        assert np.quantile(d4, 0.99) < 0.12  # registered by their true poses: on the surfaces
    # one sweep's far points lie on the beams' elevations; the shaken earlier sweeps fill between
    beams = np.sort(np.asarray(SENSORS["os0_64"].elevations_deg))
    for name, share_min, share_max in (("one", 0.95, 1.0), ("many", 0.0, 0.6)):
        kf = pl.read_parquet(tmp_path / name / "work" / "keyframes" / "session_0.parquet")
        for pts in kf["points"].to_list():
            p = np.asarray(pts)
            p = p[np.linalg.norm(p, axis=1) > 5.0]
            elevation = np.degrees(np.arctan2(p[:, 2], np.linalg.norm(p[:, :2], axis=1)))
            nearest = np.abs(elevation[:, None] - beams[None, :]).min(axis=1)
            assert share_min <= np.mean(nearest < 0.05) <= share_max


def test_sweep_poses_move_back_along_the_drive_and_shake() -> None:
    from gmld_logs.sim.simulate import sensor_extrinsic, sweep_poses
    from gmld_logs.sim.trajectory import Trajectory

    stamps = np.arange(0, 11) * 1_000_000_000  # 1 m/s along x for 10 s
    T = np.tile(np.eye(4), (11, 1, 1))
    T[:, 0, 3] = np.arange(11.0)
    drive = Trajectory(stamps, T)
    world = build_world("urban", road_polylines(drive), 0)
    extrinsic = sensor_extrinsic(1.73)
    key = T[5].copy()
    key[2, 3] = world.ground_height(key[None, :2, 3])[0]
    options = SimulateOptions(sweeps=5, sweep_wobble_deg=2.0)
    out = sweep_poses(
        world, drive, key, 5_000_000_000, extrinsic, options, np.random.default_rng(0)
    )
    np.testing.assert_allclose(out[0], key @ extrinsic)
    np.testing.assert_allclose(out[:, 0, 3], 5.0 - 0.1 * np.arange(5) - 0.3, atol=1e-6)
    turns = np.degrees(
        np.arccos(np.clip((np.trace(out[1:, :3, :3], axis1=1, axis2=2) - 1) / 2, -1, 1))
    )
    assert np.all(turns > 0.05) and np.all(turns < 10.0)
    with pytest.raises(ConfigError, match="--organized and --sweeps"):
        simulate(SimulateOptions(**{**SMALL, "sweeps": 2, "organized": True}), Path("unused"))  # type: ignore[arg-type]
