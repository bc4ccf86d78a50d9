"""Evaluation figures as PNG files: PR curves, merged trajectories, error along the trajectory.

Each function takes plain arrays (or the results of :mod:`gmld_logs.eval`) and an output path,
draws with matplotlib's object API (no pyplot state, no display needed) and writes the PNG
atomically (temporary sibling, then rename). matplotlib is imported on first use; without it the
functions raise :class:`gmld_logs.errors.OutputError` saying what to install.
"""

from __future__ import annotations

import os
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import NDArray

from gmld_logs.errors import OutputError
from gmld_logs.eval.place_recognition import PrResult
from gmld_logs.tables import atomic_path

if TYPE_CHECKING:
    from matplotlib.axes import Axes
    from matplotlib.figure import Figure

F64 = NDArray[np.float64]
#: ``(session_a, keyframe_a, session_b, keyframe_b)``: one loop closure between keyframe rows.
LoopClosure = tuple[str, int, str, int]

DPI = 120


def _new_figure(path: Path, width: float, height: float) -> Figure:
    try:
        from matplotlib.figure import Figure
    except ImportError as err:
        raise OutputError(
            f"{path}: cannot draw plots, matplotlib is not installed; "
            "install it (pip install 'matplotlib>=3.8')"
        ) from err
    return Figure(figsize=(width, height), layout="constrained")


def _save(fig: Figure, path: str | os.PathLike[str]) -> Path:
    out = Path(path)
    try:
        with atomic_path(out) as tmp:
            fig.savefig(tmp, format="png", dpi=DPI)
    except OSError as err:
        raise OutputError(f"{out}: cannot write the plot ({err}); check the directory") from err
    return out


def _positions(poses: NDArray[np.floating]) -> F64:
    """``(N, 2|3)`` positions of poses ``(N, 4, 4)`` or positions ``(N, 2|3)``."""
    arr = np.asarray(poses, dtype=np.float64)
    if arr.ndim == 3 and arr.shape[1:] == (4, 4):
        return arr[:, :3, 3]
    if arr.ndim == 2 and arr.shape[1] in (2, 3):
        return arr
    raise ValueError(f"poses must be (N, 4, 4) or (N, 2|3) positions, got {arr.shape}")


def _xy(poses: NDArray[np.floating]) -> F64:
    """``(N, 2)`` x/y of poses ``(N, 4, 4)`` or positions ``(N, 2|3)``."""
    return _positions(poses)[:, :2]


def _colours(names: Sequence[str]) -> dict[str, Any]:
    from matplotlib import colormaps

    cmap = colormaps["tab10" if len(names) <= 10 else "tab20"]
    return {n: cmap(i % cmap.N) for i, n in enumerate(names)}


def plot_pr_curves(
    curves: Mapping[str, PrResult | tuple[NDArray[np.floating], NDArray[np.floating]]],
    path: str | os.PathLike[str],
    *,
    title: str = "Place recognition",
) -> Path:
    """Precision over recall, one curve per method (``PrResult`` or ``(precision, recall)``).

    Methods given a ``PrResult`` carry F1-max and AP in the legend.
    """
    fig = _new_figure(Path(path), 5.5, 4.5)
    ax = fig.add_subplot()
    for name, curve in curves.items():
        if isinstance(curve, PrResult):
            p, r = curve.precision, curve.recall
            label = f"{name} (F1max {curve.f1_max:.3f}, AP {curve.ap:.3f})"
        else:
            p, r = np.asarray(curve[0], np.float64), np.asarray(curve[1], np.float64)
            label = name
        ax.plot(r, p, label=label, linewidth=1.5)
    ax.set(xlabel="Recall", ylabel="Precision", xlim=(0.0, 1.02), ylim=(0.0, 1.02), title=title)
    ax.grid(True, alpha=0.3)
    if curves:
        ax.legend(loc="lower left", fontsize="small")
    return _save(fig, path)


def _draw_sessions(
    ax: Axes,
    poses: Mapping[str, NDArray[np.floating]],
    colours: Mapping[str, Any],
    loop_closures: Sequence[LoopClosure],
    title: str,
) -> None:
    xy = {s: _xy(p) for s, p in poses.items()}
    for s, pts in xy.items():
        ax.plot(pts[:, 0], pts[:, 1], color=colours[s], linewidth=1.2, label=s)
        if len(pts):
            ax.plot(pts[0, 0], pts[0, 1], marker="o", color=colours[s], markersize=4)
    segs = [
        (xy[sa][ka], xy[sb][kb])
        for sa, ka, sb, kb in loop_closures
        if sa in xy and sb in xy and 0 <= ka < len(xy[sa]) and 0 <= kb < len(xy[sb])
    ]
    if segs:
        from matplotlib.collections import LineCollection

        lines = LineCollection(
            [np.asarray(seg) for seg in segs],
            colors="k",
            linewidths=0.6,
            alpha=0.6,
            label="loop closures",
        )
        ax.add_collection(lines)
    ax.set(title=title, xlabel="x (m)", ylabel="y (m)")
    ax.set_aspect("equal", adjustable="box")
    ax.grid(True, alpha=0.3)


def plot_trajectories(
    before: Mapping[str, NDArray[np.floating]],
    after: Mapping[str, NDArray[np.floating]],
    path: str | os.PathLike[str],
    *,
    loop_closures: Sequence[LoopClosure] = (),
    ground_truth: Mapping[str, NDArray[np.floating]] | None = None,
    title: str = "Sessions before and after merging",
) -> Path:
    """Top views (x/y) per session: ``before`` (e.g. odometry frames), ``after`` (merged map).

    Poses are ``(N, 4, 4)`` or positions, row ``k`` = keyframe ``k``; ``loop_closures`` are drawn
    as black segments between their keyframes in both panels; ``ground_truth`` (optional) is a
    third panel.
    """
    names = sorted({*before, *after, *(ground_truth or {})})
    colours = _colours(names)
    panels: list[tuple[str, Mapping[str, NDArray[np.floating]]]] = [
        ("before", before),
        ("after", after),
    ]
    if ground_truth is not None:
        panels.append(("ground truth", ground_truth))
    fig = _new_figure(Path(path), 5.0 * len(panels), 5.0)
    axes = fig.subplots(1, len(panels), squeeze=False)[0]
    for ax, (name, poses) in zip(axes, panels, strict=True):
        _draw_sessions(ax, poses, colours, loop_closures, name)
    handles, labels = axes[1].get_legend_handles_labels()
    if handles:
        fig.legend(handles, labels, loc="outside right upper", fontsize="small")
    fig.suptitle(title)
    return _save(fig, path)


def plot_error_along_trajectory(
    series: Mapping[str, tuple[NDArray[np.floating], NDArray[np.floating]]],
    path: str | os.PathLike[str],
    *,
    title: str = "Absolute trajectory error",
    unit: str = "m",
) -> Path:
    """Per session ``(positions (N, 2|3) or poses, errors (N,))``: top view coloured by error,
    and error over travelled distance (e.g. ``AteResult.gt_positions``, ``.errors_m``)."""
    fig = _new_figure(Path(path), 11.0, 4.8)
    ax_map, ax_line = fig.subplots(1, 2)
    names = sorted(series)
    colours = _colours(names)
    errs = [np.asarray(series[s][1], np.float64) for s in names]
    finite = np.concatenate(errs) if errs else np.zeros(0)
    finite = finite[np.isfinite(finite)]
    vmax = float(finite.max()) if len(finite) and finite.max() > 0 else 1.0
    scatter = None
    for s, err in zip(names, errs, strict=True):
        pos = _positions(series[s][0])
        xy = pos[:, :2]
        if len(xy) != len(err):
            raise ValueError(f"session {s}: {len(xy)} positions but {len(err)} errors")
        ax_map.plot(xy[:, 0], xy[:, 1], color="0.8", linewidth=0.8, zorder=1)
        scatter = ax_map.scatter(
            xy[:, 0], xy[:, 1], c=err, cmap="viridis", vmin=0.0, vmax=vmax, s=6, zorder=2
        )
        steps = np.linalg.norm(np.diff(pos, axis=0), axis=1)
        travelled = np.concatenate([[0.0], np.cumsum(steps)])
        ax_line.plot(travelled, err, color=colours[s], linewidth=1.2, label=s)
    if scatter is not None:
        fig.colorbar(scatter, ax=ax_map, label=f"error ({unit})")
    ax_map.set(title="top view", xlabel="x (m)", ylabel="y (m)")
    ax_map.set_aspect("equal", adjustable="box")
    ax_line.set(title="along the trajectory", xlabel="travelled (m)", ylabel=f"error ({unit})")
    ax_line.grid(True, alpha=0.3)
    if names:
        ax_line.legend(fontsize="small")
    fig.suptitle(title)
    return _save(fig, path)
