"""``report.png`` of ``gmld merge``: a top view of the merged map, trajectories and loop closures.

Drawn with matplotlib's object API (``matplotlib.figure.Figure`` on the Agg canvas, never
``pyplot``), so it needs no display and leaves no global state. matplotlib is imported inside
:func:`plot_report` only: importing this module stays cheap.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any, Protocol

import numpy as np
import pyarrow as pa
from numpy.typing import NDArray

from gmld_logs.errors import OutputError, StageError
from gmld_logs.tables import atomic_path

F64 = NDArray[np.float64]

MAP_COLOR = "#c8c8c8"
LOOP_COLOR = "#d62728"
#: Most map points drawn (a deterministic stride subsample above this).
MAX_PLOT_POINTS = 200_000


class SessionTrack(Protocol):
    """What the plot needs of a merged session (``export.MergedSession`` fits)."""

    @property
    def name(self) -> str:
        """Session id."""
        ...

    @property
    def connected(self) -> bool:
        """Tied to the reference session (false: poses in the session's own frame)."""
        ...

    @property
    def keyframes(self) -> NDArray[np.int64]:
        """``(n,)`` keyframe ids."""
        ...

    @property
    def T_map_sensor(self) -> F64:
        """``(n, 4, 4)`` keyframe poses."""
        ...


def keyframe_rows(session: SessionTrack, keyframes: NDArray[np.integer[Any]]) -> NDArray[np.int64]:
    """Row index in ``session``'s arrays of each keyframe id; ``StageError`` for an unknown one."""
    ids = np.asarray(session.keyframes, dtype=np.int64)
    wanted = np.asarray(keyframes, dtype=np.int64).reshape(-1)
    order = np.argsort(ids, kind="stable")
    pos = np.searchsorted(ids[order], wanted)
    pos = np.clip(pos, 0, max(len(ids) - 1, 0))
    found = ids[order][pos] == wanted if len(ids) else np.zeros(len(wanted), dtype=bool)
    if not found.all():
        bad = wanted[~found][:5].tolist()
        raise StageError(
            f"session {session.name}: keyframes {bad} are not among its {len(ids)} keyframes; "
            "the loop closures or edges do not belong to these merged poses"
        )
    rows: NDArray[np.int64] = order[pos].astype(np.int64)
    return rows


def loop_segments(
    sessions: Sequence[SessionTrack], loop_closures: pa.Table
) -> tuple[F64, NDArray[np.bool_]]:
    """Map positions of both keyframes of each loop closure.

    Returns ``(segments (M, 2, 3), drawable (M,))``: ``segments[k]`` holds the sensor positions
    of keyframe a and keyframe b in ``map`` (from ``T_map_sensor``); ``drawable`` is true when
    both sessions are connected (an unconnected session's poses are in its own frame, so a line
    to it would mean nothing). ``StageError`` for a session or keyframe not in ``sessions``.
    """
    by_name = {s.name: s for s in sessions}
    m = loop_closures.num_rows
    segments = np.zeros((m, 2, 3))
    drawable = np.ones(m, dtype=bool)
    if m == 0:
        return segments, drawable
    for end, (s_col, k_col) in enumerate(
        (("session_a", "keyframe_a"), ("session_b", "keyframe_b"))
    ):
        names = np.asarray(loop_closures[s_col].to_pylist(), dtype=object)
        kfs = np.asarray(loop_closures[k_col].to_numpy(), dtype=np.int64)
        connected = np.ones(m, dtype=bool)
        for name in sorted(set(names.tolist())):
            session = by_name.get(name)
            if session is None:
                raise StageError(
                    f"loop closure names session {name!r}, which is not among the merged "
                    f"sessions ({', '.join(sorted(by_name))}); pass the same sessions"
                )
            sel = names == name
            rows = keyframe_rows(session, kfs[sel])
            segments[sel, end] = np.asarray(session.T_map_sensor)[rows, :3, 3]
            connected[sel] = session.connected
        drawable &= connected
    return segments, drawable


def _frame_on_trajectories(
    ax: Any, sessions: Sequence[SessionTrack], pts: NDArray[np.floating[Any]], margin: float = 30.0
) -> None:
    """Limit the view to the trajectories plus ``margin`` metres and the bulk (1-99 %) of the
    map, so that a few far returns do not shrink the picture."""
    xy = [np.asarray(s.T_map_sensor)[:, :2, 3] for s in sessions if len(s.T_map_sensor)]
    if len(pts) > 100:
        xy.append(np.percentile(np.asarray(pts)[:, :2], [1, 99], axis=0))
    if not xy:
        return
    every = np.concatenate(xy)
    lo, hi = every.min(axis=0) - margin, every.max(axis=0) + margin
    ax.set_xlim(lo[0], hi[0])
    ax.set_ylim(lo[1], hi[1])


def _subsample(points_xy: NDArray[np.floating[Any]], limit: int) -> NDArray[np.floating[Any]]:
    pts = np.asarray(points_xy).reshape(-1, 2)
    if len(pts) <= limit:
        return pts
    stride = int(np.ceil(len(pts) / limit))
    return pts[::stride]


def plot_report(
    path: Path,
    sessions: Sequence[SessionTrack],
    loop_closures: pa.Table,
    map_points_xy: NDArray[np.floating[Any]],
    *,
    title: str = "gmld merge",
    dpi: int = 150,
) -> Path:
    """Write a PNG top view (x/y in ``map``) to ``path`` atomically; return ``path``.

    Map points (already subsampled by the caller; thinned further above ``MAX_PLOT_POINTS``)
    are light grey; each session's sensor trajectory has its own colour, solid when connected,
    dashed and labelled "not connected (own frame)" otherwise; loop closures between connected
    sessions are red lines. Raises ``OutputError`` when matplotlib is missing or the file cannot
    be written.
    """
    try:
        from matplotlib.figure import Figure
    except ImportError as err:
        raise OutputError(
            f"cannot draw {path}: matplotlib is not installed; pip install matplotlib"
        ) from err

    fig = Figure(figsize=(9.0, 8.0), layout="constrained")
    ax = fig.add_subplot()
    pts = _subsample(map_points_xy, MAX_PLOT_POINTS)
    if len(pts):
        ax.scatter(
            pts[:, 0],
            pts[:, 1],
            s=2.0 if len(pts) < 50_000 else 0.4,
            c=MAP_COLOR,
            marker=".",
            linewidths=0,
            rasterized=True,
        )
    colors = [f"C{k % 10}" for k in range(len(sessions))]
    for session, color in zip(sessions, colors, strict=True):
        xyz = np.asarray(session.T_map_sensor)[:, :3, 3]
        state = "connected" if session.connected else "not connected (own frame)"
        ax.plot(
            xyz[:, 0],
            xyz[:, 1],
            color=color,
            linestyle="-" if session.connected else "--",
            linewidth=1.4,
            label=f"{session.name}: {len(xyz)} keyframes, {state}",
        )
        if len(xyz):
            ax.plot(xyz[:1, 0], xyz[:1, 1], marker="o", color=color, markersize=4)
    segments, drawable = loop_segments(sessions, loop_closures)
    seg = segments[drawable]
    if len(seg):
        xs = np.stack([seg[:, 0, 0], seg[:, 1, 0], np.full(len(seg), np.nan)], 1).reshape(-1)
        ys = np.stack([seg[:, 0, 1], seg[:, 1, 1], np.full(len(seg), np.nan)], 1).reshape(-1)
        ax.plot(xs, ys, color=LOOP_COLOR, linewidth=0.8, label=f"{len(seg)} loop closures")
    _frame_on_trajectories(ax, sessions, pts)
    ax.set_aspect("equal", adjustable="box")
    ax.set_xlabel("x in map [m]")
    ax.set_ylabel("y in map [m]")
    n_conn = sum(1 for s in sessions if s.connected)
    ax.set_title(f"{title}: {n_conn}/{len(sessions)} sessions connected")
    ax.grid(True, linewidth=0.3, alpha=0.5)
    if sessions or len(seg):
        ax.legend(loc="best", fontsize="small")
    try:
        with atomic_path(Path(path)) as tmp:
            fig.savefig(tmp, format="png", dpi=dpi)
    except OSError as err:
        raise OutputError(f"cannot write {path} ({err}); check the output directory") from err
    return Path(path)
