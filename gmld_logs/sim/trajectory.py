"""Vehicle trajectories for the simulator: pose files (KITTI, TUM) and procedural road drives.

Every trajectory is the pose of the vehicle *base* frame (x forward, y left, z up) in a z-up
world, ``T_world_base``, with int64 nanosecond stamps.

KITTI odometry ground truth is the left camera (x right, y down, z forward) in the first camera
frame; :func:`load_kitti_poses` turns it into base poses with the fixed axis change
``C`` (``x_v = z_c, y_v = -x_c, z_v = -y_c``): ``T_base = C @ T_cam @ Cᵀ``.
"""

from __future__ import annotations

import itertools
import os
from collections.abc import Sequence
from dataclasses import dataclass
from decimal import Decimal, InvalidOperation
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from gmld_logs.errors import ConfigError, LogReadError
from gmld_logs.geometry import se3

F64 = NDArray[np.float64]
I64 = NDArray[np.int64]

#: Camera axes -> vehicle axes: ``x_v = z_c``, ``y_v = -x_c``, ``z_v = -y_c``.
C_BASE_CAM: F64 = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])

_KITTI_COLS = 12
_TUM_COLS = 8
_ORTHO_TOL = 1e-3


@dataclass(frozen=True)
class Trajectory:
    """Base poses ``T_world_base (N, 4, 4)`` at strictly increasing stamps ``stamps_ns (N,)``."""

    stamps_ns: I64
    T_world_base: F64
    name: str = "trajectory"

    def __post_init__(self) -> None:
        stamps = np.asarray(self.stamps_ns, dtype=np.int64)
        poses = np.asarray(self.T_world_base, dtype=np.float64)
        if stamps.ndim != 1 or poses.shape != (len(stamps), 4, 4):
            raise ValueError(
                f"trajectory {self.name!r}: stamps {stamps.shape} and poses {poses.shape} "
                "must be (N,) and (N, 4, 4)"
            )
        if len(stamps) > 1 and not np.all(np.diff(stamps) > 0):
            raise ValueError(f"trajectory {self.name!r}: stamps must be strictly increasing")
        object.__setattr__(self, "stamps_ns", stamps)
        object.__setattr__(self, "T_world_base", poses)

    def __len__(self) -> int:
        return len(self.stamps_ns)

    @property
    def positions(self) -> F64:
        """Base positions ``(N, 3)``."""
        return self.T_world_base[:, :3, 3]

    @property
    def yaw(self) -> F64:
        """Heading of the base x axis in the world x/y plane, radians ``(N,)``."""
        return np.arctan2(self.T_world_base[:, 1, 0], self.T_world_base[:, 0, 0])

    def distances(self) -> F64:
        """Travelled path length at each pose, metres ``(N,)`` (0 at the first pose)."""
        steps = np.linalg.norm(np.diff(self.positions, axis=0), axis=1)
        return np.concatenate([[0.0], np.cumsum(steps)])

    @property
    def length_m(self) -> float:
        """Total travelled path length in metres."""
        return float(self.distances()[-1]) if len(self) else 0.0


# --------------------------------------------------------------------------------------------
# Pose files
# --------------------------------------------------------------------------------------------


def _error(path: Path, lineno: int | None, what: str, todo: str) -> LogReadError:
    where = f"{path}:{lineno}" if lineno is not None else f"{path}"
    return LogReadError(f"{where}: {what}; {todo}")


def _read_rows(path: Path, kind: str) -> tuple[list[list[str]], list[int]]:
    """Whitespace-split data lines of a text file (blank and ``#`` lines skipped)."""
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise _error(path, None, "file not found", f"check the path to the {kind}") from None
    except UnicodeDecodeError:
        raise _error(path, None, "not a text file (not UTF-8)", f"pass a {kind}") from None
    except OSError as exc:
        raise _error(
            path, None, f"cannot read ({exc.strerror or exc})", "check the path and permissions"
        ) from None
    rows: list[list[str]] = []
    linenos: list[int] = []
    for lineno, line in enumerate(text.splitlines(), start=1):
        tokens = line.replace(",", " ").split()
        if tokens and not tokens[0].startswith("#"):
            rows.append(tokens)
            linenos.append(lineno)
    if not rows:
        raise _error(path, None, "no data lines", f"pass a non-empty {kind}")
    return rows, linenos


def _to_floats(
    path: Path, rows: Sequence[Sequence[str]], linenos: Sequence[int], ncols: int, layout: str
) -> F64:
    """Parse rows of exactly ``ncols`` finite floats; the first bad line raises."""
    for row, lineno in zip(rows, linenos, strict=True):
        if len(row) != ncols:
            raise _error(
                path,
                lineno,
                f"{len(row)} values, expected {ncols} ({layout})",
                "fix or remove this line",
            )
    try:
        values = np.array(rows, dtype=np.float64)
    except ValueError:
        for row, lineno in zip(rows, linenos, strict=True):
            for token in row:
                try:
                    float(token)
                except ValueError:
                    raise _error(
                        path, lineno, f"{token!r} is not a number", "fix or remove this line"
                    ) from None
        raise  # pragma: no cover - numpy and float() disagree
    bad = ~np.isfinite(values).all(axis=1)
    if bad.any():
        lineno = linenos[int(np.argmax(bad))]
        raise _error(path, lineno, "value is NaN or infinite", "fix or remove this line")
    return values


def _seconds_to_ns(path: Path, tokens: Sequence[str], linenos: Sequence[int]) -> I64:
    """Exact decimal seconds -> int64 ns; stamps must be strictly increasing."""
    out = np.empty(len(tokens), dtype=np.int64)
    for k, (token, lineno) in enumerate(zip(tokens, linenos, strict=True)):
        try:
            out[k] = int((Decimal(token) * 1_000_000_000).to_integral_value())
        except (InvalidOperation, ValueError, OverflowError):
            raise _error(
                path, lineno, f"time {token!r} is not a finite number", "fix or remove this line"
            ) from None
    bad = np.diff(out) <= 0
    if bad.any():
        lineno = linenos[int(np.argmax(bad)) + 1]
        raise _error(
            path, lineno, "time is not after the previous line's", "sort or deduplicate the times"
        )
    return out


def _rate_stamps(n: int, rate_hz: float, start_ns: int = 0) -> I64:
    return start_ns + np.round(np.arange(n) * (1e9 / rate_hz)).astype(np.int64)


def kitti_to_base(T_cam: F64) -> F64:
    """KITTI camera poses ``(N, 4, 4)`` in the first camera frame -> z-up base poses."""
    C = np.eye(4)
    C[:3, :3] = C_BASE_CAM
    out: F64 = C @ np.asarray(T_cam, dtype=np.float64) @ C.T
    return out


def base_to_kitti(T_base: F64) -> F64:
    """Inverse of :func:`kitti_to_base`."""
    C = np.eye(4)
    C[:3, :3] = C_BASE_CAM
    out: F64 = C.T @ np.asarray(T_base, dtype=np.float64) @ C
    return out


def _orthonormalise(path: Path, linenos: Sequence[int], R: F64) -> F64:
    """Project near-rotations onto SO(3); a line far from a rotation raises."""
    err = np.abs(np.swapaxes(R, -1, -2) @ R - np.eye(3)).max(axis=(1, 2))
    bad = (err > _ORTHO_TOL) | (np.linalg.det(R) <= 0)
    if bad.any():
        raise _error(
            path,
            linenos[int(np.argmax(bad))],
            "the 3x3 block is not a rotation matrix",
            "write a row-major 3x4 [R|t] pose with orthonormal R",
        )
    U, _, Vt = np.linalg.svd(R)
    out: F64 = U @ Vt
    return out


def load_kitti_poses(
    path: str | os.PathLike[str],
    times_path: str | os.PathLike[str] | None = None,
    *,
    rate_hz: float = 10.0,
    name: str | None = None,
) -> Trajectory:
    """Read KITTI odometry poses (12 values a line, 3x4 row-major, camera) as base poses.

    Stamps come from ``times_path`` (seconds, one a line) when given, else ``rate_hz``.
    """
    p = Path(path)
    rows, linenos = _read_rows(p, "KITTI pose file")
    values = _to_floats(p, rows, linenos, _KITTI_COLS, "3x4 row-major pose r11 .. r33 tz")
    T_cam = np.tile(np.eye(4), (len(values), 1, 1))
    T_cam[:, :3, :] = values.reshape(-1, 3, 4)
    T_cam[:, :3, :3] = _orthonormalise(p, linenos, T_cam[:, :3, :3])
    if times_path is None:
        stamps = _rate_stamps(len(values), rate_hz)
    else:
        tp = Path(times_path)
        t_rows, t_lines = _read_rows(tp, "KITTI times file")
        for row, lineno in zip(t_rows, t_lines, strict=True):
            if len(row) != 1:
                raise _error(tp, lineno, f"{len(row)} values, expected 1 (seconds)", "fix it")
        if len(t_rows) != len(values):
            raise _error(
                tp,
                None,
                f"{len(t_rows)} times for {len(values)} poses in {p}",
                "pass the times file that belongs to this pose file",
            )
        stamps = _seconds_to_ns(tp, [r[0] for r in t_rows], t_lines)
    return Trajectory(stamps, kitti_to_base(T_cam), name or p.stem)


def load_tum(path: str | os.PathLike[str], *, name: str | None = None) -> Trajectory:
    """Read a TUM trajectory (``t x y z qx qy qz qw`` a line) as base poses in a z-up world."""
    p = Path(path)
    rows, linenos = _read_rows(p, "TUM trajectory")
    values = _to_floats(p, rows, linenos, _TUM_COLS, "t x y z qx qy qz qw")
    norms = np.linalg.norm(values[:, 4:8], axis=1)
    bad = norms < 1e-9
    if bad.any():
        raise _error(p, linenos[int(np.argmax(bad))], "zero quaternion", "write a unit qx qy qz qw")
    stamps = _seconds_to_ns(p, [r[0] for r in rows], linenos)
    poses = se3.from_translation_quaternion(values[:, 1:4], values[:, 4:8] / norms[:, None])
    return Trajectory(stamps, poses, name or p.stem)


def load_pose_file(
    path: str | os.PathLike[str], times_path: str | os.PathLike[str] | None = None
) -> Trajectory:
    """Read a TUM (8 columns) or KITTI (12 columns) pose file, told apart by its first line."""
    p = Path(path)
    rows, linenos = _read_rows(p, "pose file")
    ncols = len(rows[0])
    if ncols == _TUM_COLS:
        if times_path is not None:
            raise ConfigError(
                f"{times_path}: a TUM file carries its own times; drop the times file"
            )
        return load_tum(p)
    if ncols == _KITTI_COLS:
        return load_kitti_poses(p, times_path)
    raise _error(
        p,
        linenos[0],
        f"{ncols} values, expected 8 (TUM: t x y z qx qy qz qw) or 12 (KITTI: 3x4 pose)",
        "pass a TUM or KITTI pose file",
    )


def _ns_to_seconds(stamps_ns: I64) -> list[str]:
    return [f"{'-' if s < 0 else ''}{abs(s) // 10**9}.{abs(s) % 10**9:09d}" for s in stamps_ns]


def write_tum(traj: Trajectory, path: str | os.PathLike[str]) -> None:
    """Write ``traj`` as a TUM file (exact nanosecond times, round-trip float precision)."""
    t, q = se3.to_translation_quaternion(traj.T_world_base)
    lines = ["# t x y z qx qy qz qw"]
    for stamp, row in zip(_ns_to_seconds(traj.stamps_ns), np.hstack([t, q]), strict=True):
        lines.append(stamp + " " + " ".join(repr(float(v)) for v in row))
    Path(path).write_text("\n".join(lines) + "\n", encoding="utf-8")


def write_kitti_poses(
    traj: Trajectory,
    path: str | os.PathLike[str],
    times_path: str | os.PathLike[str] | None = None,
) -> None:
    """Write ``traj`` as KITTI camera poses (and its times, in seconds, when asked)."""
    rows = base_to_kitti(traj.T_world_base)[:, :3, :].reshape(-1, 12)
    text = "\n".join(" ".join(repr(float(v)) for v in row) for row in rows)
    Path(path).write_text(text + "\n", encoding="utf-8")
    if times_path is not None:
        Path(times_path).write_text("\n".join(_ns_to_seconds(traj.stamps_ns)) + "\n")


# --------------------------------------------------------------------------------------------
# Resampling and road centre lines
# --------------------------------------------------------------------------------------------


def _query_times(traj: Trajectory, marks_m: F64) -> I64:
    """Stamps at which the base has travelled ``marks_m`` metres (linear within each step)."""
    s = traj.distances()
    seg = np.clip(np.searchsorted(s, marks_m, side="right") - 1, 0, len(s) - 2)
    ds = s[seg + 1] - s[seg]
    alpha = np.divide(marks_m - s[seg], ds, out=np.zeros_like(marks_m), where=ds > 0)
    t0 = traj.stamps_ns[seg]
    dt = (traj.stamps_ns[seg + 1] - t0).astype(np.float64)
    stamps: I64 = np.unique(t0 + np.round(np.clip(alpha, 0.0, 1.0) * dt).astype(np.int64))
    return stamps


def resample_by_distance(traj: Trajectory, spacing_m: float) -> Trajectory:
    """Poses every ``spacing_m`` metres of travelled path (SLERP / linear, stamps interpolated)."""
    if not spacing_m > 0:
        raise ConfigError(f"spacing_m must be > 0, got {spacing_m}")
    if len(traj) < 2:
        return traj
    marks = np.arange(0.0, traj.length_m + 1e-9, spacing_m)
    stamps = _query_times(traj, marks)
    return Trajectory(stamps, se3.interpolate(traj.stamps_ns, traj.T_world_base, stamps), traj.name)


def resample_by_time(traj: Trajectory, rate_hz: float) -> Trajectory:
    """Poses at ``rate_hz`` from the first stamp (SLERP / linear)."""
    if not rate_hz > 0:
        raise ConfigError(f"rate_hz must be > 0, got {rate_hz}")
    span = int(traj.stamps_ns[-1] - traj.stamps_ns[0])
    stamps = traj.stamps_ns[0] + np.round(np.arange(0.0, span + 1, 1e9 / rate_hz)).astype(np.int64)
    stamps = stamps[stamps <= traj.stamps_ns[-1]]
    return Trajectory(stamps, se3.interpolate(traj.stamps_ns, traj.T_world_base, stamps), traj.name)


def road_polylines(traj: Trajectory, *, spacing_m: float = 2.0, gap_m: float = 20.0) -> list[F64]:
    """Road centre lines ``(M, 2)`` under ``traj``: its x/y path every ``spacing_m`` metres.

    The path is split where consecutive poses jump more than ``gap_m`` (no road in between).
    Revisited stretches appear once per pass; they coincide, so a road builder may overlay them.
    """
    if len(traj) < 2:
        return [traj.positions[:, :2].copy()]
    cuts = np.flatnonzero(np.linalg.norm(np.diff(traj.positions[:, :2], axis=0), axis=1) > gap_m)
    pieces: list[F64] = []
    for idx in np.split(np.arange(len(traj)), cuts + 1):
        if len(idx) < 2:
            continue
        sub = Trajectory(traj.stamps_ns[idx], traj.T_world_base[idx], traj.name)
        xy = resample_by_distance(sub, spacing_m).positions[:, :2]
        end = sub.positions[-1, :2]
        if np.linalg.norm(xy[-1] - end) > 1e-6:
            xy = np.vstack([xy, end])
        pieces.append(xy)
    return pieces


# --------------------------------------------------------------------------------------------
# Procedural road network
# --------------------------------------------------------------------------------------------


def _smooth1d(v: F64, sigma_pts: float) -> F64:
    """Gaussian-smooth a 1-D signal, ends padded with their edge values."""
    half = int(np.ceil(3 * sigma_pts))
    k = np.exp(-0.5 * (np.arange(-half, half + 1) / sigma_pts) ** 2)
    out: F64 = np.convolve(np.pad(v, half, mode="edge"), k / k.sum(), mode="valid")
    return out


def _unit(v: F64) -> F64:
    out: F64 = v / np.linalg.norm(v)
    return out


def _round_corners(xy: F64, corners: I64, tangent_m: float, min_radius_m: float) -> F64:
    """Replace each corner ``xy[c]`` by a near-circular cubic Bézier fillet (G1 continuous).

    The fillet starts and ends on the streets ``T`` metres of path before and after the corner,
    ``T = max(tangent_m, min_radius_m * tan(θ/2))`` for a turn of θ (capped at 40 % of the
    shorter street), so a turn's radius is about ``T / tan(θ/2)``. Outside the fillets the
    path is the streets themselves: every pass over a street lies on the same line.
    """
    s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(xy, axis=0), axis=1))])
    bounds = np.concatenate([[0], corners, [len(xy) - 1]])
    keep_from = 0
    out: list[F64] = []
    for n, c in enumerate(corners):
        cos = float(_unit(xy[c] - xy[c - 1]) @ _unit(xy[c + 1] - xy[c]))
        theta = float(np.arccos(np.clip(cos, -1.0, 1.0)))
        room = 0.4 * float(min(s[c] - s[bounds[n]], s[bounds[n + 2]] - s[c]))
        T = min(max(tangent_m, min_radius_m * float(np.tan(min(theta, 3.0) / 2))), room)
        i1 = max(int(np.searchsorted(s, s[c] - T)), 1)
        i2 = min(int(np.searchsorted(s, s[c] + T)), len(xy) - 2)
        p1, p2 = xy[i1], xy[i2]
        d1, d2 = _unit(xy[i1] - xy[i1 - 1]), _unit(xy[i2 + 1] - xy[i2])
        turn = float(np.arccos(np.clip(float(d1 @ d2), -1.0, 1.0)))
        chord = float(np.linalg.norm(p2 - p1))
        # handle of a Bézier approximating a circular arc of this turn through p1, p2
        handle = (
            chord / 3 if turn < 1e-6 else chord / 2 / np.sin(turn / 2) * 4 / 3 * np.tan(turn / 4)
        )
        u = np.linspace(0.0, 1.0, max(int(np.ceil(2 * T)), 2) + 1)[:-1, None]
        ctrl = (p1, p1 + handle * d1, p2 - handle * d2, p2)
        bez = (
            (1 - u) ** 3 * ctrl[0]
            + 3 * (1 - u) ** 2 * u * ctrl[1]
            + 3 * (1 - u) * u**2 * ctrl[2]
            + u**3 * ctrl[3]
        )
        out.extend([xy[keep_from:i1], bez])
        keep_from = i2
    out.append(xy[keep_from:])
    return np.vstack(out)


def _grid_walk(
    rng: np.random.Generator, nodes: F64, edges: dict[tuple[int, int], float], length: float
) -> list[int]:
    """Random no-U-turn walk favouring less-driven streets, long enough and with revisits.

    Stops once ``length`` metres are driven *and* some street was driven twice in the same
    direction and some street in both directions.
    """
    neighbours: dict[int, list[int]] = {i: [] for i in range(len(nodes))}
    for a, b in edges:
        neighbours[a].append(b)
        neighbours[b].append(a)
    visits: dict[tuple[int, int], int] = {}
    route = [int(rng.integers(len(nodes)))]
    route.append(int(rng.choice(neighbours[route[0]])))
    driven = 0.0
    same = opposite = False
    max_steps = 100 * len(edges)
    for _ in range(max_steps):
        a, b = route[-2], route[-1]
        same = same or visits.get((a, b), 0) > 0
        opposite = opposite or visits.get((b, a), 0) > 0
        visits[(a, b)] = visits.get((a, b), 0) + 1
        driven += float(np.linalg.norm(nodes[b] - nodes[a]))
        if driven >= length and same and opposite:
            break
        options = [n for n in neighbours[b] if n != a] or [a]
        count = np.array([visits.get((b, n), 0) + visits.get((n, b), 0) for n in options])
        weights = 1.0 / (1.0 + count)
        route.append(int(rng.choice(options, p=weights / weights.sum())))
    return route


@dataclass(frozen=True)
class StreetGrid:
    """Streets between the nodes of an ``n`` x ``n`` grid.

    Node ``i * n + j`` (column ``i``, row ``j``) lies at ``nodes[i * n + j]``; ``bows`` maps each
    street ``(a, b)`` (``a < b``, neighbouring nodes) to its sideways bow as a fraction of its
    length (0: straight). ``block_m`` is the nominal distance between neighbouring nodes.
    """

    n: int
    nodes: F64
    bows: dict[tuple[int, int], float]
    block_m: float

    def ij(self, node: int) -> tuple[int, int]:
        """Column and row of ``node``."""
        i, j = divmod(node, self.n)
        return i, j

    def node(self, i: int, j: int) -> int | None:
        """The node at column ``i``, row ``j``; None outside the grid."""
        return i * self.n + j if 0 <= i < self.n and 0 <= j < self.n else None

    def step(self, node: int, direction: tuple[int, int]) -> int | None:
        """The neighbour of ``node`` one street along ``direction`` (di, dj); None off the grid."""
        i, j = self.ij(node)
        return self.node(i + direction[0], j + direction[1])

    def direction(self, a: int, b: int) -> tuple[int, int]:
        """The grid direction (di, dj) of the street from ``a`` to its neighbour ``b``."""
        (ia, ja), (ib, jb) = self.ij(a), self.ij(b)
        return ib - ia, jb - ja

    def neighbours(self, node: int) -> list[int]:
        """Nodes one street away, in the order +i, -i, +j, -j."""
        steps = (self.step(node, d) for d in ((1, 0), (-1, 0), (0, 1), (0, -1)))
        return [s for s in steps if s is not None]

    def centre(self) -> int:
        """The node nearest the middle of the grid."""
        return self.n // 2 * self.n + self.n // 2


def street_grid(
    rng: np.random.Generator,
    *,
    size: float,
    block_m: float,
    curved_fraction: float = 0.3,
    node_jitter: float = 0.05,
) -> StreetGrid:
    """A grid of ``block_m`` blocks over ``size`` metres square, centred on the origin.

    Nodes move by up to ``node_jitter`` of a block each way; ``curved_fraction`` of the streets
    bow sideways by 5-10 % of their length. With both 0 the grid is regular: node ``(i, j)`` at
    ``(i, j) * step - size / 2``, which for an even number of blocks puts every node on a whole
    multiple of the block size.
    """
    if size < 2 * block_m or block_m <= 0:
        raise ConfigError(
            f"a street grid needs size >= 2 * block_m > 0 (got size={size}, block_m={block_m})"
        )
    n = round(size / block_m) + 1
    step = size / (n - 1)
    gx, gy = np.meshgrid(np.arange(n), np.arange(n), indexing="ij")
    nodes = np.stack([gx.ravel(), gy.ravel()], axis=1) * step - size / 2
    nodes = nodes + rng.uniform(-node_jitter, node_jitter, nodes.shape) * step
    bows: dict[tuple[int, int], float] = {}
    for i in range(n):
        for j in range(n):
            here = i * n + j
            for there in ((i + 1) * n + j if i + 1 < n else -1, here + 1 if j + 1 < n else -1):
                if there >= 0:
                    bow = rng.uniform(0.05, 0.1) * rng.choice([-1.0, 1.0])
                    bows[(here, there)] = bow if rng.random() < curved_fraction else 0.0
    return StreetGrid(n=n, nodes=nodes, bows=bows, block_m=step)


@dataclass(frozen=True)
class DriveStyle:
    """How a route is driven: speed band, corner fillets and the pose rate."""

    speed_range_mps: tuple[float, float] = (8.0, 12.0)
    corner_m: float = 15.0
    min_turn_radius_m: float = 12.0
    rate_hz: float = 10.0


def route_drive(
    grid: StreetGrid,
    route: Sequence[int],
    rng: np.random.Generator,
    style: DriveStyle,
    name: str,
) -> Trajectory:
    """Drive ``route`` (a node sequence, each step one street of ``grid``) in ``style``.

    Corners are circular-like fillets starting ``corner_m`` metres before a crossing, wider where
    needed to keep the turn radius at least ``min_turn_radius_m`` (where the streets leave
    room); speed varies smoothly in ``speed_range_mps`` (slower in turns, its phase drawn from
    ``rng``); stamps at ``rate_hz`` from 0; the base on the plane z = 0.
    """
    v_lo, v_hi = style.speed_range_mps
    if not 0 < v_lo <= v_hi:
        raise ConfigError(f"speed_range_mps must be 0 < low <= high, got {style.speed_range_mps}")
    # dense centre line (<= 1 m spacing), each street the same geometry in both directions
    nodes = grid.nodes
    pieces: list[F64] = []
    for a, b in itertools.pairwise(route):
        lo, hi = min(a, b), max(a, b)
        d = nodes[hi] - nodes[lo]
        seg_len = float(np.linalg.norm(d))
        u = np.linspace(0.0, 1.0, max(int(np.ceil(seg_len)), 2) + 1)
        bow = grid.bows[(lo, hi)] * seg_len * np.sin(np.pi * u)
        pts = nodes[lo] + u[:, None] * d + bow[:, None] * (np.array([-d[1], d[0]]) / seg_len)
        pieces.append((pts if a == lo else pts[::-1])[:-1])
    corners = np.cumsum([0] + [len(p) for p in pieces])[1:-1]
    pieces.append(nodes[route[-1]][None, :])
    xy = _round_corners(np.vstack(pieces), corners, style.corner_m, style.min_turn_radius_m)
    s0 = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(xy, axis=0), axis=1))])
    grid_s = np.arange(0.0, s0[-1], 1.0)
    xy = np.stack([np.interp(grid_s, s0, xy[:, a]) for a in range(2)], axis=1)

    # heading, curvature and speed along the rounded path
    dxy = np.gradient(xy, axis=0)
    yaw = np.unwrap(np.arctan2(dxy[:, 1], dxy[:, 0]))
    ds = np.linalg.norm(dxy, axis=1)
    s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(xy, axis=0), axis=1))])
    kappa = np.abs(np.gradient(yaw)) / np.maximum(ds, 1e-9)
    phase = rng.uniform(0, 2 * np.pi, 2)
    cruise = (v_lo + v_hi) / 2 + (v_hi - v_lo) / 4 * (
        np.sin(2 * np.pi * s / 700.0 + phase[0]) + np.sin(2 * np.pi * s / 260.0 + phase[1])
    )
    v = np.minimum(cruise, np.sqrt(3.0 / np.maximum(kappa, 1e-9)))
    v = np.clip(_smooth1d(v, 15.0), v_lo, v_hi)
    t = np.concatenate([[0.0], np.cumsum(np.diff(s) / (0.5 * (v[1:] + v[:-1])))])

    stamps = _rate_stamps(int(np.floor(t[-1] * style.rate_hz)) + 1, style.rate_hz)
    tq = stamps / 1e9
    sq = np.interp(tq, t, s)
    yq = np.interp(sq, s, yaw)
    poses = np.tile(np.eye(4), (len(stamps), 1, 1))
    poses[:, 0, 0] = poses[:, 1, 1] = np.cos(yq)
    poses[:, 1, 0] = np.sin(yq)
    poses[:, 0, 1] = -poses[:, 1, 0]
    poses[:, 0, 3] = np.interp(sq, s, xy[:, 0])
    poses[:, 1, 3] = np.interp(sq, s, xy[:, 1])
    return Trajectory(stamps, poses, name)


def procedural_road_network(
    seed: int,
    *,
    size: float = 400.0,
    length: float = 3000.0,
    block_m: float = 100.0,
    curved_fraction: float = 0.3,
    speed_range_mps: tuple[float, float] = (8.0, 12.0),
    corner_m: float = 15.0,
    min_turn_radius_m: float = 12.0,
    rate_hz: float = 10.0,
    name: str | None = None,
) -> Trajectory:
    """A drive over a procedural street grid (``size`` metres square) with revisits.

    Streets form a jittered grid of ``block_m`` blocks; ``curved_fraction`` of them bow sideways
    (:func:`street_grid`). The route is a random walk without U-turns that runs at least
    ``length`` metres and drives some street twice in the same direction and some street in the
    opposite direction, driven as :func:`route_drive` says. Deterministic from ``seed``.
    """
    if size < 2 * block_m or length <= 0 or block_m <= 0:
        raise ConfigError(
            f"procedural road network needs size >= 2 * block_m and length > 0 "
            f"(got size={size}, block_m={block_m}, length={length})"
        )
    style = DriveStyle(speed_range_mps, corner_m, min_turn_radius_m, rate_hz)
    v_lo, v_hi = speed_range_mps
    if not 0 < v_lo <= v_hi:
        raise ConfigError(f"speed_range_mps must be 0 < low <= high, got {speed_range_mps}")
    rng = np.random.default_rng(seed)
    grid = street_grid(rng, size=size, block_m=block_m, curved_fraction=curved_fraction)
    route = _grid_walk(rng, grid.nodes, grid.bows, length)
    return route_drive(grid, route, rng, style, name or f"procedural_{seed}")
