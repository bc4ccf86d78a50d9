"""``gmld simulate``: sessions of a drive through a procedural world, written as field logs.

Per session: one log (clouds on ``/lidar/points`` in frame ``lidar``, odometry of ``base_link`` in
the session's own ``odom`` frame on ``/odometry``, the extrinsic on ``/tf_static``), and beside the
logs, never in them, the ground truth: ``ground_truth/ground_truth.parquet`` (sensor pose in the
world frame at every cloud stamp) and ``ground_truth/<session>.tum``, plus ``simulation.json``
(seed, options, world statistics, versions).
"""

from __future__ import annotations

import json
import math
import os
import shutil
from collections.abc import Callable
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any, Literal

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
from numpy.typing import NDArray
from pydantic import BaseModel, ConfigDict, Field
from scipy.spatial.transform import Rotation

from gmld_logs.config import package_versions
from gmld_logs.errors import ConfigError, OutputError
from gmld_logs.geometry import se3
from gmld_logs.geometry.se3 import to_translation_quaternion
from gmld_logs.geometry.voxel import voxel_downsample
from gmld_logs.io.log_writer import LogWriter
from gmld_logs.io.messages import odometry_message, tf_message, transform_stamped
from gmld_logs.io.pointcloud2 import encode_pointcloud2
from gmld_logs.sim.lattice import BLOCK_M as LATTICE_BLOCK_M
from gmld_logs.sim.lattice import MAX_TEMPLATES, build_lattice_world
from gmld_logs.sim.lattice import period_m as lattice_period_m
from gmld_logs.sim.layouts import (
    DISJOINT_CLEARANCE_M,
    SessionLayout,
    add_disjoint,
    chain_layout,
    crossing_layout,
    grid_source,
)
from gmld_logs.sim.odometry import DriftModel, simulate_odometry
from gmld_logs.sim.sensors import LidarSensor
from gmld_logs.sim.sessions import SessionPlan, session_overlaps
from gmld_logs.sim.trajectory import (
    DriveStyle,
    Trajectory,
    load_kitti_poses,
    load_pose_file,
    procedural_road_network,
    resample_by_distance,
    resample_by_time,
    road_polylines,
    street_grid,
)
from gmld_logs.sim.world import World, build_world

POINTS_TOPIC = "/lidar/points"
ODOM_TOPIC = "/odometry"
SENSOR_FRAME, BASE_FRAME, ODOM_FRAME = "lidar", "base_link", "odom"
KITTI00_ENV = "GMLD_KITTI00"
SUFFIX = {"mcap": ".mcap", "ros1": ".bag", "ros2-sqlite3": "", "ros2-mcap": ""}


class SimulateOptions(BaseModel):
    """Everything that determines a simulation; the same options and seed give the same bytes."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    world: Literal["urban", "suburban", "forest", "campus", "arcade", "lattice"] = "urban"
    aliasing: bool = Field(False, description="Repeated identical blocks along the roads.")
    lattice_templates: int = Field(
        2,
        ge=1,
        le=MAX_TEMPLATES,
        description="--world lattice: blocks are exact copies of this many templates "
        "(2: a checkerboard).",
    )
    lattice_terrain: bool = Field(
        False, description="--world lattice: a smooth terrain that does not repeat."
    )
    lattice_landmarks: int = Field(
        0, ge=0, description="--world lattice: unique objects beside the driven streets."
    )
    layout: Literal["chain", "crossing"] = Field(
        "chain",
        description="chain: sessions cut from one drive, overlapping their neighbours; "
        "crossing: each session crosses the one before at a crossing, no street shared.",
    )
    reverse: Literal["some", "alternate", "none"] = Field(
        "some",
        description="chain: at least one session driven backwards, every odd one, or none.",
    )
    disjoint_sessions: int = Field(
        0,
        ge=0,
        description="--world lattice: further sessions a whole number of template periods "
        "away that overlap no other session.",
    )
    trajectory: str = Field("kitti00", description="kitti00, procedural, or a TUM/KITTI file.")
    sessions: int = Field(4, ge=1)
    sensor: Literal["hdl64", "os0_64", "os0_128", "os1_64", "vlp16"] = "hdl64"
    format: Literal["mcap", "ros2-sqlite3", "ros2-mcap", "ros1"] = "mcap"
    seed: int = 0
    keyframe_spacing_m: float = Field(2.0, gt=0, description="Distance between keyframes.")
    all_scans: bool = Field(False, description="Every scan at 10 Hz instead of keyframes only.")
    organized: bool = Field(False, description="One row per beam, NaN where no return.")
    voxel_m: float | None = Field(
        None,
        gt=0,
        description="Voxel-average clouds before writing (smaller logs; not with organized).",
    )
    max_keyframes: int | None = Field(None, gt=1, description="Cap per session (small demos).")
    procedural_length_m: float = Field(
        3000.0,
        gt=100,
        description="Procedural drive length (at least; on a lattice or with crossing sessions "
        "exactly, shared among the sessions for crossing).",
    )
    sensor_height_m: float = Field(1.73, gt=0)
    sensor_tilt_deg: float = Field(
        0.0,
        ge=0,
        lt=60,
        description="Hand-held sensor: median tilt (deg) of a random roll and pitch per keyframe.",
    )
    sweeps: int = Field(
        1,
        ge=1,
        le=20,
        description="Sweeps accumulated into each cloud: the keyframe's and the ones before it at "
        "10 Hz, registered into its sensor frame by their true poses (a de-skewed scan).",
    )
    sweep_wobble_deg: float = Field(
        1.0,
        ge=0,
        lt=30,
        description="With sweeps > 1: each earlier sweep's sensor also turns by random roll, "
        "pitch and yaw of this sigma (deg; a hand-held scanner's shake).",
    )
    overlap_m: float = Field(80.0, gt=0)
    drift_translation_frac: float = Field(0.007, ge=0)
    drift_yaw_deg_per_sqrt_m: float = Field(0.06, ge=0)
    workers: int = Field(2, ge=1)


@dataclass(frozen=True)
class SessionOutput:
    """What was written for one session."""

    name: str
    log: Path
    clouds: int
    points: int
    length_m: float


def kitti00_path() -> Path:
    """KITTI 00 ground truth: ``$GMLD_KITTI00``, else ``../shared/data/kitti`` of the checkout."""
    env = os.environ.get(KITTI00_ENV)
    candidates = [Path(env)] if env else []
    candidates.append(
        Path(__file__).resolve().parents[2].parent / "shared" / "data" / "kitti" / "KITTI_00_gt.txt"
    )
    for path in candidates:
        if path.is_file():
            return path
    raise ConfigError(
        f"--trajectory kitti00 needs KITTI_00_gt.txt: set {KITTI00_ENV} to its path, "
        "or pass --trajectory procedural or a TUM/KITTI pose file"
    )


# Procedural street grids per world kind where they differ from the default (100 m blocks at
# 8-12 m/s): the campus (and the arcade, a campus with covered walkways) is walked along paths
# between small blocks.
_WALKED: dict[str, Any] = {
    "size": 200.0,
    "block_m": 40.0,
    "corner_m": 6.0,
    "min_turn_radius_m": 4.0,
    "speed_range_mps": (1.0, 1.8),
}
_PROCEDURAL_LAYOUT: dict[str, dict[str, Any]] = {"campus": _WALKED, "arcade": _WALKED}


def check_options(options: SimulateOptions) -> None:
    """Raise :class:`ConfigError` for options that exclude each other."""
    pairs = (
        (options.organized and options.sweeps > 1,
         "--organized and --sweeps above 1 exclude each other: accumulated sweeps have no rows"),
        (options.organized and options.voxel_m is not None,
         "--organized and --voxel exclude each other: a voxelised cloud has no rows"),
        (options.world == "lattice" and options.trajectory != "procedural",
         "--world lattice drives its own street grid: pass --trajectory procedural"),
        (options.layout == "crossing" and options.trajectory != "procedural",
         "--layout crossing lays routes on the procedural street grid: pass --trajectory "
         "procedural"),
        (options.world == "lattice" and options.aliasing,
         "--aliasing is for the road worlds; --world lattice repeats its blocks already "
         "(see --lattice-templates)"),
        (options.layout == "crossing" and options.reverse != "some",
         "--reverse is for --layout chain; crossing sessions take random directions"),
        (options.disjoint_sessions > 0 and options.world != "lattice",
         "--disjoint-sessions needs --world lattice (a world that repeats)"),
    )  # fmt: skip
    for bad, message in pairs:
        if bad:
            raise ConfigError(message)
    lattice_only = {
        "lattice_templates": "--lattice-templates",
        "lattice_terrain": "--lattice-terrain",
        "lattice_landmarks": "--lattice-landmarks",
    }
    defaults = SimulateOptions()
    for name, flag in lattice_only.items():
        if options.world != "lattice" and getattr(options, name) != getattr(defaults, name):
            raise ConfigError(f"{flag} needs --world lattice")


def _grid_layout(options: SimulateOptions) -> SessionLayout:
    """Sessions on a street grid: the lattice's, or a procedural one for a road world (jittered,
    some streets bowed; roads and objects only where the sessions drive)."""
    lattice = options.world == "lattice"
    walked = _PROCEDURAL_LAYOUT.get(options.world, {})
    block = LATTICE_BLOCK_M if lattice else float(walked.get("block_m", 100.0))
    style = DriveStyle(**{k: v for k, v in walked.items() if k not in ("size", "block_m")})
    # room for every route from the centre (an even number of blocks: nodes on whole blocks)
    streets = math.ceil(options.procedural_length_m / block) + 2 * options.sessions + 2
    grid = street_grid(
        np.random.default_rng([options.seed, 23]),
        size=2 * streets * block,
        block_m=block,
        curved_fraction=0.0 if lattice else 0.3,
        node_jitter=0.0 if lattice else 0.05,
    )
    name = f"{options.world}_{options.layout}_{options.seed}"
    if options.layout == "crossing":
        out = crossing_layout(
            grid,
            options.sessions,
            options.seed,
            options.procedural_length_m / options.sessions,
            style,
            name=name,
        )
    else:
        rng = np.random.default_rng([options.seed, 20])
        source = grid_source(grid, rng, options.procedural_length_m, style, name)
        out = chain_layout(
            source, options.sessions, options.seed, overlap_m=options.overlap_m,
            reverse=options.reverse,
        )  # fmt: skip
    return add_disjoint(
        out,
        grid,
        options.disjoint_sessions,
        options.seed,
        style,
        period_m=lattice_period_m(options.lattice_templates),
    )


def session_layout(options: SimulateOptions) -> SessionLayout:
    """The sessions of ``options`` and the drive they come from."""
    if options.world == "lattice" or options.layout == "crossing":
        check_options(options)
        return _grid_layout(options)
    return chain_layout(
        source_trajectory(options),
        options.sessions,
        options.seed,
        overlap_m=options.overlap_m,
        reverse=options.reverse,
    )


def simulation_world(options: SimulateOptions, layout: SessionLayout) -> World:
    """The world the sessions drive through (deterministic, the same in every worker)."""
    if options.world == "lattice":
        return build_lattice_world(
            options.seed,
            [p.trajectory.positions for p in layout.plans],
            templates=options.lattice_templates,
            terrain=options.lattice_terrain,
            landmarks=options.lattice_landmarks,
        )
    roads = [line for k in range(len(layout.pieces)) for line in road_polylines(layout.piece(k))]
    return build_world(options.world, roads, options.seed, aliasing=options.aliasing)


def source_trajectory(options: SimulateOptions) -> Trajectory:
    """The drive that the sessions are cut from (every separate drive, one after another)."""
    if options.world == "lattice" or options.layout == "crossing":
        return session_layout(options).source
    if options.trajectory == "procedural":
        layout = _PROCEDURAL_LAYOUT.get(options.world, {})
        return procedural_road_network(options.seed, length=options.procedural_length_m, **layout)
    if options.trajectory == "kitti00":
        path = kitti00_path()
        times = path.with_name("KITTI_00_gt_times.txt")
        return load_kitti_poses(path, times if times.is_file() else None, name="kitti00")
    path = Path(options.trajectory)
    if not path.is_file():
        raise ConfigError(
            f"--trajectory {path}: no such file; give kitti00, procedural or a TUM/KITTI pose file"
        )
    return load_pose_file(path)


def sensor_extrinsic(height_m: float) -> NDArray[np.float64]:
    """``T_base_sensor``: the LiDAR on the roof, 0.3 m behind the base origin, level."""
    T = np.eye(4)
    T[:3, 3] = (-0.3, 0.0, height_m)
    return T


def on_ground(world: World, T_world_base: NDArray[np.float64]) -> NDArray[np.float64]:
    """Base poses with z set to the world's ground height under them."""
    out = T_world_base.copy()
    out[:, 2, 3] = world.ground_height(T_world_base[:, :2, 3])
    return out


def tilted(
    T_world_base: NDArray[np.float64],
    T_base_sensor: NDArray[np.float64],
    median_deg: float,
    rng: np.random.Generator,
) -> NDArray[np.float64]:
    """Base poses turned about the sensor by a random roll and pitch per pose.

    Roll and pitch are independent normals whose tilt (the angle of the sensor's z axis from the
    level one) has median ``median_deg`` (a Rayleigh distribution). The sensor stays where it was
    and the base turns with it, so the static extrinsic still holds: a hand-held scanner.
    """
    if median_deg == 0:
        return T_world_base
    sigma = median_deg / np.sqrt(2.0 * np.log(2.0))
    roll_pitch = rng.normal(0.0, sigma, (len(T_world_base), 2))
    return turned_about_sensor(
        T_world_base, T_base_sensor, Rotation.from_euler("xy", roll_pitch, degrees=True)
    )


def turned_about_sensor(
    T_world_base: NDArray[np.float64], T_base_sensor: NDArray[np.float64], turn: Rotation
) -> NDArray[np.float64]:
    """Base poses after turning each sensor in place by ``turn`` (in the sensor frame)."""
    T_sensor_turn = np.tile(np.eye(4), (len(T_world_base), 1, 1))
    T_sensor_turn[:, :3, :3] = turn.as_matrix()
    T_world_sensor = T_world_base @ T_base_sensor @ T_sensor_turn
    return T_world_sensor @ np.linalg.inv(T_base_sensor)


SWEEP_PERIOD_NS = 100_000_000  # 10 Hz


def sweep_poses(
    world: World,
    drive: Trajectory,
    T_world_base: NDArray[np.float64],
    stamp_ns: int,
    T_base_sensor: NDArray[np.float64],
    options: SimulateOptions,
    rng: np.random.Generator,
) -> NDArray[np.float64]:
    """``T_world_sensor`` of the sweeps accumulated into the cloud at ``stamp_ns``.

    The first is the keyframe's own pose ``T_world_base`` (tilt included); the earlier ones
    (10 Hz back in time, not before the drive's start) move with the drive, keep the
    keyframe's tilt and add a random shake of ``options.sweep_wobble_deg`` each.
    """
    n = options.sweeps
    back = stamp_ns - SWEEP_PERIOD_NS * np.arange(n, dtype=np.int64)
    back = np.maximum(back, drive.stamps_ns[0])
    level = on_ground(world, se3.interpolate(drive.stamps_ns, drive.T_world_base, back))
    # the keyframe's tilt: its base pose relative to the level one at the same stamp
    T_tilt = np.linalg.inv(level[0]) @ T_world_base
    T_sweeps = level @ T_tilt
    T_sweeps[0] = T_world_base
    shake = rng.normal(0.0, options.sweep_wobble_deg, (n, 3))
    shake[0] = 0.0
    T_sweeps = turned_about_sensor(
        T_sweeps, T_base_sensor, Rotation.from_euler("xyz", shake, degrees=True)
    )
    return T_sweeps @ T_base_sensor


def session_poses(plan: SessionPlan, options: SimulateOptions) -> Trajectory:
    """The session's ground-truth base poses at keyframes (or every 10 Hz scan)."""
    traj = plan.trajectory
    traj = (
        resample_by_time(traj, 10.0)
        if options.all_scans
        else resample_by_distance(traj, options.keyframe_spacing_m)
    )
    if options.max_keyframes is not None and len(traj.stamps_ns) > options.max_keyframes:
        traj = Trajectory(
            traj.stamps_ns[: options.max_keyframes],
            traj.T_world_base[: options.max_keyframes],
            traj.name,
        )
    return traj


def _write_session(
    task: tuple[SimulateOptions, int, Path, Any],
) -> tuple[SessionOutput, dict[str, Any]]:
    """Worker: build the world (deterministic), ray-cast the session and write its log."""
    options, index, out, progress = task
    from gmld_logs.sim.lidar import scan
    from gmld_logs.sim.sensors import SENSORS

    layout = session_layout(options)
    world = simulation_world(options, layout)
    plan = layout.plans[index]
    traj = session_poses(plan, options)
    T_base_sensor = sensor_extrinsic(options.sensor_height_m)
    T_world_base = tilted(
        on_ground(world, traj.T_world_base),
        T_base_sensor,
        options.sensor_tilt_deg,
        np.random.default_rng([options.seed, index, 3]),
    )
    T_world_sensor = T_world_base @ T_base_sensor
    drift = DriftModel(
        translation_frac=options.drift_translation_frac,
        yaw_rw_deg_per_sqrt_m=options.drift_yaw_deg_per_sqrt_m,
    )
    odom = simulate_odometry(T_world_base, drift, np.random.default_rng([options.seed, index, 1]))
    sensor = SENSORS[options.sensor]
    log = out / f"{plan.name}{SUFFIX[options.format]}"
    points = 0
    with LogWriter(log, options.format) as writer:
        t0 = int(traj.stamps_ns[0])
        writer.write(
            "/tf_static",
            "tf2_msgs/msg/TFMessage",
            tf_message([transform_stamped(t0, BASE_FRAME, SENSOR_FRAME, T_base_sensor)]),
            t0,
        )
        for k, stamp in enumerate(traj.stamps_ns.tolist()):
            cov = odom.covariance[k - 1] if k else np.diag([1e-8] * 6)
            writer.write(
                ODOM_TOPIC,
                "nav_msgs/msg/Odometry",
                odometry_message(stamp, ODOM_FRAME, BASE_FRAME, odom.T_odom_base[k], cov),
                stamp,
            )
            sweep = scan(
                world,
                T_world_sensor[k],
                sensor,
                np.random.default_rng([options.seed, index, 2, k]),
                organized=options.organized,
            )
            xyz, intensity = sweep.xyz.reshape(-1, 3), sweep.intensity.reshape(-1)
            if options.sweeps > 1:
                T_sweeps = sweep_poses(
                    world,
                    plan.trajectory,
                    T_world_base[k],
                    int(stamp),
                    T_base_sensor,
                    options,
                    np.random.default_rng([options.seed, index, 4, k]),
                )
                xyz, intensity = _accumulated(
                    world, sensor, T_sweeps, (xyz, intensity), [options.seed, index, 5, k]
                )
            if options.voxel_m is not None:
                xyz, intensity = voxel_downsample(xyz, options.voxel_m, intensity)
            points += int(np.count_nonzero(np.isfinite(xyz[:, 0])))
            cloud = encode_pointcloud2(
                xyz,
                stamp_ns=stamp,
                frame_id=SENSOR_FRAME,
                intensity=intensity,
                height=sweep.xyz.shape[0] if options.organized else 1,
            )
            writer.write(POINTS_TOPIC, "sensor_msgs/msg/PointCloud2", cloud, stamp)
            if progress is not None:
                progress.put(1)
    stats = {k: v for k, v in world.stats().items() if k != "build_seconds"}  # keep bytes stable
    truth = {
        "session": plan.name,
        "stamp_ns": traj.stamps_ns,
        "T_world_sensor": T_world_sensor,
        "world_stats": stats,
    }
    length = float(np.linalg.norm(np.diff(T_world_base[:, :3, 3], axis=0), axis=1).sum())
    return SessionOutput(plan.name, log, len(traj.stamps_ns), points, length), truth


def _accumulated(
    world: World,
    sensor: LidarSensor,
    T_sweeps: NDArray[np.float64],
    first: tuple[NDArray[np.float32], NDArray[np.float32]],
    seed: list[int],
) -> tuple[NDArray[np.float32], NDArray[np.float32]]:
    """The keyframe's sweep ``first`` (cast from ``T_sweeps[0]``) and the others of
    ``T_sweeps``, cast now (random streams ``seed + [j]``), all in the keyframe's sensor frame."""
    from gmld_logs.sim.lidar import scan

    T_key_world = np.linalg.inv(T_sweeps[0])
    xyz, intensity = [first[0]], [first[1]]
    for j in range(1, len(T_sweeps)):
        earlier = scan(world, T_sweeps[j], sensor, np.random.default_rng([*seed, j]))
        T = (T_key_world @ T_sweeps[j]).astype(np.float32)
        moved = np.empty_like(earlier.xyz)
        for a in range(3):  # element-wise, as in lidar._rays: a BLAS matmul stalls behind open3d
            moved[:, a] = (
                earlier.xyz[:, 0] * T[a, 0]
                + earlier.xyz[:, 1] * T[a, 1]
                + earlier.xyz[:, 2] * T[a, 2]
                + T[a, 3]
            )
        xyz.append(moved)
        intensity.append(earlier.intensity)
    return np.concatenate(xyz), np.concatenate(intensity)


def simulate(
    options: SimulateOptions, out: Path, progress: Callable[[int, int], None] | None = None
) -> list[SessionOutput]:
    """Simulate every session into ``out``, a new or empty directory.

    Everything is written into a hidden sibling directory first and renamed onto ``out`` at the
    end, so an interrupted simulation leaves nothing that looks complete.
    """
    check_options(options)
    if out.exists() and (not out.is_dir() or any(out.iterdir())):
        raise OutputError(f"{out}: exists and is not empty; choose a new output directory")
    layout = session_layout(options)
    final, out = out, out.with_name(f".{out.name}.partial-{os.getpid()}")
    shutil.rmtree(out, ignore_errors=True)
    out.mkdir(parents=True)
    try:
        results = _simulate_into(options, out, layout, progress)
    except BaseException:
        shutil.rmtree(out, ignore_errors=True)
        raise
    if final.exists():
        final.rmdir()
    out.rename(final)
    return [replace(r, log=final / r.log.name) for r in results]


def _simulate_into(
    options: SimulateOptions,
    out: Path,
    layout: SessionLayout,
    progress: Callable[[int, int], None] | None,
) -> list[SessionOutput]:
    plans = layout.plans
    total = sum(len(session_poses(p, options).stamps_ns) for p in plans)
    tasks = list(range(len(plans)))
    results: list[tuple[SessionOutput, dict[str, Any]]] = []
    if options.workers == 1 or len(plans) == 1:
        done = 0
        for i in tasks:
            results.append(_write_session((options, i, out, None)))
            done += len(session_poses(plans[i], options).stamps_ns)
            if progress:
                progress(done, total)
    else:
        results = _run_parallel(options, out, tasks, total, progress)
    _write_truth(out, [r[1] for r in results])
    _write_manifest(out, options, layout, [r[0] for r in results], results[0][1])
    return [r[0] for r in results]


def _run_parallel(
    options: SimulateOptions,
    out: Path,
    tasks: list[int],
    total: int,
    progress: Callable[[int, int], None] | None,
) -> list[tuple[SessionOutput, dict[str, Any]]]:
    import multiprocessing as mp

    ctx = mp.get_context("spawn")
    with ctx.Manager() as manager:
        queue = manager.Queue()
        with ProcessPoolExecutor(
            max_workers=min(options.workers, len(tasks)), mp_context=ctx
        ) as pool:
            futures = [pool.submit(_write_session, (options, i, out, queue)) for i in tasks]
            done = 0
            while done < total and not all(f.done() for f in futures):
                try:
                    done += queue.get(timeout=0.2)
                except Exception:  # queue.Empty: poll the futures again
                    continue
                if progress:
                    progress(done, total)
            return [f.result() for f in futures]


def _write_truth(out: Path, truths: list[dict[str, Any]]) -> None:
    gt_dir = out / "ground_truth"
    gt_dir.mkdir(exist_ok=True)
    tables = []
    for truth in truths:
        t, q = to_translation_quaternion(truth["T_world_sensor"])
        n = len(truth["stamp_ns"])
        tables.append(
            pa.table(
                {
                    "session": pa.array([truth["session"]] * n),
                    "keyframe": pa.array(np.arange(n), pa.int32()),
                    "stamp_ns": pa.array(truth["stamp_ns"], pa.int64()),
                    "x": t[:, 0],
                    "y": t[:, 1],
                    "z": t[:, 2],
                    "qx": q[:, 0],
                    "qy": q[:, 1],
                    "qz": q[:, 2],
                    "qw": q[:, 3],
                }
            )
        )
        lines = [
            f"{s / 1e9:.9f} " + " ".join(f"{v:.9f}" for v in (*tt, *qq))
            for s, tt, qq in zip(truth["stamp_ns"].tolist(), t, q, strict=True)
        ]
        _atomic_text(
            gt_dir / f"{truth['session']}.tum",
            "# timestamp x y z qx qy qz qw (lidar in world)\n" + "\n".join(lines) + "\n",
        )
    tmp = gt_dir / ".ground_truth.parquet.tmp"
    pq.write_table(pa.concat_tables(tables), tmp)
    tmp.replace(gt_dir / "ground_truth.parquet")


def _atomic_text(path: Path, text: str) -> None:
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.write_text(text)
    tmp.replace(path)


def _write_manifest(
    out: Path,
    options: SimulateOptions,
    layout: SessionLayout,
    outputs: list[SessionOutput],
    truth: dict[str, Any],
) -> None:
    plans = layout.plans
    overlaps = session_overlaps(plans, radius_m=5.0)
    written = [replace(p, trajectory=session_poses(p, options)) for p in plans]
    source = layout.source
    manifest = {
        "seed": options.seed,
        "options": json.loads(options.model_dump_json()),
        "source_trajectory": {
            "name": source.name,
            "poses": len(source.stamps_ns),
            "length_m": float(sum(layout.piece(k).length_m for k in range(len(layout.pieces)))),
            "drives": len(layout.pieces),
        },
        "sessions": [
            {
                "name": o.name,
                "log": o.log.name,
                "clouds": o.clouds,
                "points": o.points,
                "length_m": o.length_m,
                "reversed": p.reversed,
                "lateral_offset_m": p.lateral_offset_m,
                "disjoint": p.name in layout.disjoint,
            }
            for o, p in zip(outputs, plans, strict=True)
        ],
        "overlap_poses_within_5m": overlaps.tolist(),
        "overlap_keyframes_within_5m": session_overlaps(written, radius_m=5.0).tolist(),
        "layout": {
            "kind": options.layout,
            "disjoint_sessions": list(layout.disjoint),
            "disjoint_offsets_m": list(layout.disjoint_offsets_m),
            "disjoint_clearance_m": DISJOINT_CLEARANCE_M if layout.disjoint else None,
        },
        "world": truth["world_stats"],
        "frames": {"odom": ODOM_FRAME, "base": BASE_FRAME, "sensor": SENSOR_FRAME},
        "topics": {"points": POINTS_TOPIC, "odometry": ODOM_TOPIC, "tf_static": "/tf_static"},
        "versions": package_versions(),
    }
    if options.world == "lattice":
        manifest["lattice"] = {
            "block_m": LATTICE_BLOCK_M,
            "templates": options.lattice_templates,
            "period_m": lattice_period_m(options.lattice_templates),
            "template_of_block": "(i + (templates - 1) * j) mod templates",
        }
    _atomic_text(out / "simulation.json", json.dumps(manifest, indent=2) + "\n")
