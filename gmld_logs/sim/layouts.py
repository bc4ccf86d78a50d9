"""Session layouts on a street grid: chained, crossing and disjoint sessions.

- chain: one drive cut into sessions that overlap their neighbours
  (:func:`gmld_logs.sim.sessions.split_sessions`); on a grid the drive is a route that never
  comes back to a crossing (:func:`grid_source`), so only neighbouring sessions share road.
- crossing (:func:`crossing_layout`): every session drives its own route; session ``k`` crosses
  session ``k - 1`` at one crossing, at right angles, and no two sessions drive the same street,
  so sessions meet at crossings and share no longer stretch.
- disjoint (:func:`add_disjoint`): further sessions, each on its own route moved along x by a
  whole multiple of ``period_m`` beyond every other session, so that on a lattice world they see
  the very same repeated blocks while no pose comes within ``clearance_m`` of another session.

Every layout keeps all sessions in one world frame: the plans' poses are ground truth.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from gmld_logs.errors import ConfigError
from gmld_logs.sim.sessions import SessionPlan, make_plan, session_overlaps, split_sessions
from gmld_logs.sim.trajectory import DriveStyle, StreetGrid, Trajectory, route_drive

__all__ = [
    "CROSSING_MARGIN_MIN_M",
    "DISJOINT_CLEARANCE_M",
    "SessionLayout",
    "add_disjoint",
    "chain_layout",
    "crossing_layout",
    "grid_route",
    "grid_source",
]

F64 = NDArray[np.float64]
I64 = NDArray[np.int64]
Direction = tuple[int, int]

#: A crossing session drives at least this far before and after its crossings.
CROSSING_MARGIN_MIN_M = 20.0
#: No pose of a disjoint session comes this close to a pose of another session: over twice the
#: 120 m range of the longest-range simulated LiDAR, so no surface is in range of both.
DISJOINT_CLEARANCE_M = 250.0
_PIECE_GAP_NS = 10 * 10**9
_TRIES = 64


@dataclass(frozen=True)
class SessionLayout:
    """Sessions and the drive they come from.

    ``source`` holds every separate drive (``pieces``: its pose index ranges ``[start, stop)``)
    one after another, stamps continuing; each plan's ``indices`` point into it. ``disjoint``
    names the sessions that must overlap no other; ``disjoint_offsets_m`` their shifts along x.
    """

    source: Trajectory
    pieces: tuple[tuple[int, int], ...]
    plans: list[SessionPlan]
    disjoint: tuple[str, ...] = ()
    disjoint_offsets_m: tuple[float, ...] = ()

    def piece(self, k: int) -> Trajectory:
        """Drive ``k`` of ``source`` on its own."""
        a, b = self.pieces[k]
        src = self.source
        return Trajectory(src.stamps_ns[a:b], src.T_world_base[a:b], src.name)


# --------------------------------------------------------------------------- routes


def _street(a: int, b: int) -> tuple[int, int]:
    return (a, b) if a < b else (b, a)


def grid_route(
    rng: np.random.Generator,
    grid: StreetGrid,
    streets: int,
    start: int,
    *,
    first: Direction | None = None,
    straight: int = 0,
    blocked_nodes: frozenset[int] = frozenset(),
    blocked_streets: frozenset[tuple[int, int]] = frozenset(),
) -> list[int] | None:
    """A random route of ``streets`` streets from ``start`` that never visits a node twice.

    The first street goes along ``first`` when given and the ``straight`` after it straight on;
    the others turn at random. No node of ``blocked_nodes`` and no street of ``blocked_streets``
    is used. None when ``_TRIES`` random attempts all get stuck.
    """
    for _ in range(_TRIES):
        route = [start]
        for step in range(streets):
            here = route[-1]
            if step == 0 and first is not None:
                ahead = [grid.step(here, first)]
            elif 0 < step <= straight:
                ahead = [grid.step(here, grid.direction(route[-2], here))]
            else:
                ahead = list(grid.neighbours(here))
            options = [
                node
                for node in ahead
                if node is not None
                and node not in route
                and node not in blocked_nodes
                and _street(here, node) not in blocked_streets
            ]
            if not options:
                break
            route.append(options[int(rng.integers(len(options)))])
        if len(route) == streets + 1:
            return route
    return None


def _window(traj: Trajectory, start_m: float, end_m: float) -> Trajectory:
    """The poses of ``traj`` between ``start_m`` and ``end_m`` metres of its path."""
    s = traj.distances()
    keep = (s >= start_m) & (s <= end_m)
    return Trajectory(traj.stamps_ns[keep], traj.T_world_base[keep], traj.name)


def _distance_at(traj: Trajectory, xy: F64) -> float:
    """Path distance of the pose of ``traj`` nearest ``xy``."""
    nearest = int(np.argmin(np.linalg.norm(traj.positions[:, :2] - xy, axis=1)))
    return float(traj.distances()[nearest])


def grid_source(
    grid: StreetGrid, rng: np.random.Generator, length_m: float, style: DriveStyle, name: str
) -> Trajectory:
    """A drive of ``length_m`` metres from the grid's centre that never returns to a crossing."""
    streets = math.ceil(length_m / grid.block_m) + 1
    route = grid_route(rng, grid, streets, grid.centre())
    if route is None:
        raise ConfigError(f"no route of {length_m:.0f} m fits the street grid; drive less")
    return _window(route_drive(grid, route, rng, style, name), 0.0, length_m)


def _concatenate(drives: Sequence[Trajectory], name: str) -> tuple[Trajectory, list[range]]:
    """The drives one after another (each later one's stamps moved past the previous end)."""
    stamps, poses, ranges = [], [], []
    offset, count = 0, 0
    for drive in drives:
        moved = drive.stamps_ns - drive.stamps_ns[0] + offset
        stamps.append(moved)
        poses.append(drive.T_world_base)
        ranges.append(range(count, count + len(drive)))
        offset = int(moved[-1]) + _PIECE_GAP_NS
        count += len(drive)
    return Trajectory(np.concatenate(stamps), np.concatenate(poses), name), ranges


def _lane_offsets(rng: np.random.Generator, n: int, lateral_m: tuple[float, float]) -> F64:
    """Sideways shifts for ``n`` sessions on roads of their own: either side of the centre."""
    return rng.uniform(*lateral_m, n) * rng.choice([-1.0, 1.0], n)


# --------------------------------------------------------------------------- layouts


def chain_layout(
    source: Trajectory,
    sessions: int,
    seed: int,
    *,
    overlap_m: float,
    reverse: str = "some",
) -> SessionLayout:
    """``source`` cut into overlapping sessions; ``reverse``: "some" (at least one session
    driven backwards), "alternate" (every odd one) or "none"."""
    if reverse not in ("some", "alternate", "none"):
        raise ConfigError(f"reverse must be some, alternate or none, got {reverse!r}")
    plans = split_sessions(
        source,
        sessions,
        seed,
        overlap_m=overlap_m,
        reverse_some=reverse != "none",
        reverse_alternate=reverse == "alternate",
    )
    return SessionLayout(source, ((0, len(source)),), plans)


def _perpendicular(rng: np.random.Generator, e: Direction) -> list[Direction]:
    """The two grid directions at right angles to ``e``, in random order."""
    options = [(-e[1], e[0]), (e[1], -e[0])]
    return options if rng.random() < 0.5 else options[::-1]


def _crossing_route(
    rng: np.random.Generator,
    grid: StreetGrid,
    x: int,
    d: Direction,
    arms: tuple[int, int],
    nodes: frozenset[int],
    streets: frozenset[tuple[int, int]],
) -> list[int] | None:
    """A route straight through ``x`` along ``d`` and straight on through the next crossing:
    ``arms[0]`` streets before ``x``, ``arms[1]`` after it, avoiding ``nodes`` and ``streets``."""
    back = grid_route(
        rng, grid, arms[0], x, first=(-d[0], -d[1]), blocked_nodes=nodes, blocked_streets=streets
    )
    if back is None:
        return None
    ahead = grid_route(
        rng,
        grid,
        arms[1],
        x,
        first=d,
        straight=1,
        blocked_nodes=nodes | frozenset(back),
        blocked_streets=streets,
    )
    return None if ahead is None else back[::-1] + ahead[1:]


def crossing_layout(
    grid: StreetGrid,
    sessions: int,
    seed: int,
    session_length_m: float,
    style: DriveStyle,
    *,
    name: str = "crossing",
    lateral_offset_m: tuple[float, float] = (1.5, 3.5),
) -> SessionLayout:
    """Sessions of ``session_length_m`` metres, each crossing the one before at right angles.

    Session ``k`` drives straight through two crossings one block apart, ``(L - block) / 2``
    metres in from either end of its ``L`` metres; session ``k + 1`` crosses it at the second.
    Routes (beyond the driven part too) never share a street, nor a crossing other than these.
    Directions are random; sessions other than session 0 keep to a lane 1.5-3.5 m to one side.
    """
    block = grid.block_m
    margin = (session_length_m - block) / 2
    if margin < CROSSING_MARGIN_MIN_M:
        raise ConfigError(
            f"crossing sessions need at least {block + 2 * CROSSING_MARGIN_MIN_M:.0f} m each "
            f"(two crossings one {block:.0f} m block apart, {CROSSING_MARGIN_MIN_M:.0f} m "
            f"around them), got {session_length_m:.0f} m; drive longer or use fewer sessions"
        )
    rng = np.random.default_rng([seed, 21])
    arms = (math.ceil(margin / block) + 1, math.ceil(margin / block) + 2)
    x, d = grid.centre(), [(1, 0), (-1, 0), (0, 1), (0, -1)][int(rng.integers(4))]
    nodes: frozenset[int] = frozenset()
    streets: frozenset[tuple[int, int]] = frozenset()
    windows: list[Trajectory] = []
    for k in range(sessions):
        directions = [d] if k == 0 else _perpendicular(rng, d)
        route = None
        for blocked in (nodes - {x}, frozenset()):  # then only streets, if crossings run out
            for option in directions:
                route = _crossing_route(rng, grid, x, option, arms, blocked, streets)
                if route is not None:
                    d = option
                    break
            if route is not None:
                break
        if route is None:
            raise ConfigError(
                f"cannot lay out {sessions} crossing sessions of {session_length_m:.0f} m on "
                f"the street grid; use fewer sessions or shorter ones"
            )
        drive = route_drive(grid, route, rng, style, name)
        y = route[route.index(x) + 1]
        s_x, s_y = _distance_at(drive, grid.nodes[x]), _distance_at(drive, grid.nodes[y])
        windows.append(_window(drive, s_x - margin, s_y + margin))
        nodes |= frozenset(route)
        streets |= frozenset(_street(a, b) for a, b in itertools.pairwise(route))
        x = y
    source, ranges = _concatenate(windows, name)
    flips = rng.random(sessions) < 0.5
    flips[0] = False
    offsets = _lane_offsets(rng, sessions, lateral_offset_m)
    offsets[0] = 0.0
    plans = [
        make_plan(
            source,
            k,
            np.arange(r.start, r.stop, dtype=np.int64),
            reversed_=bool(flips[k]),
            lateral_offset_m=float(offsets[k]),
        )
        for k, r in enumerate(ranges)
    ]
    return SessionLayout(source, tuple((r.start, r.stop) for r in ranges), plans)


def _shifted(traj: Trajectory, dx: float) -> Trajectory:
    poses = traj.T_world_base.copy()
    poses[:, 0, 3] += dx
    return Trajectory(traj.stamps_ns, poses, traj.name)


def add_disjoint(
    layout: SessionLayout,
    grid: StreetGrid,
    count: int,
    seed: int,
    style: DriveStyle,
    *,
    period_m: float,
    clearance_m: float = DISJOINT_CLEARANCE_M,
    lateral_offset_m: tuple[float, float] = (1.5, 3.5),
) -> SessionLayout:
    """``layout`` and ``count`` disjoint sessions after its sessions.

    Each drives its own route from the grid's centre, as long as the layout's sessions on
    average, moved along +x by the least multiple of ``period_m`` that leaves ``clearance_m``
    between it and every session before it. Raises :class:`ConfigError` if some pose of a
    disjoint session still comes within ``clearance_m`` of another session's.
    """
    if count == 0:
        return layout
    if not period_m > 0:
        raise ConfigError(f"disjoint sessions need a lattice period > 0, got {period_m}")
    rng = np.random.default_rng([seed, 22])
    length = float(np.mean([p.trajectory.length_m for p in layout.plans]))
    plans = list(layout.plans)
    drives = [layout.piece(k) for k in range(len(layout.pieces))]
    offsets = _lane_offsets(rng, count, lateral_offset_m)
    shifts: list[float] = []
    for k in range(count):
        drive = grid_source(grid, rng, length, style, layout.source.name)
        reach = max(float(p.trajectory.positions[:, 0].max()) for p in plans)
        start = float(drive.positions[:, 0].min()) - float(np.abs(offsets).max())
        shift = period_m * math.ceil((reach - start + clearance_m) / period_m)
        drives.append(_shifted(drive, shift))
        shifts.append(shift)
        # the drives before keep their index ranges: plans made so far stay valid
        source, ranges = _concatenate(drives, layout.source.name)
        idx = np.arange(ranges[-1].start, ranges[-1].stop, dtype=np.int64)
        plans.append(make_plan(source, len(plans), idx, lateral_offset_m=float(offsets[k])))
    out = SessionLayout(
        source,
        tuple((r.start, r.stop) for r in ranges),
        plans,
        tuple(p.name for p in plans[len(layout.plans) :]),
        tuple(shifts),
    )
    check_disjoint(out, clearance_m)
    return out


def check_disjoint(layout: SessionLayout, clearance_m: float = DISJOINT_CLEARANCE_M) -> None:
    """Raise :class:`ConfigError` unless no pose of a disjoint session is within
    ``clearance_m`` of a pose of any other session."""
    near = session_overlaps(layout.plans, radius_m=clearance_m)
    np.fill_diagonal(near, 0)
    for k, plan in enumerate(layout.plans):
        if plan.name not in layout.disjoint:
            continue
        others = np.flatnonzero((near[k] > 0) | (near[:, k] > 0))
        if len(others):
            raise ConfigError(
                f"disjoint {plan.name} comes within {clearance_m:.0f} m of "
                f"{layout.plans[int(others[0])].name}; the layout cannot keep it apart"
            )
