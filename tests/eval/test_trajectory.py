"""ATE against evo (``evo_ape tum GT EST -a``) on TUM files, multi-session figures, plots."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pyarrow as pa
import pytest
from evo.core import metrics, sync  # type: ignore[import-untyped]
from evo.main_ape import ape  # type: ignore[import-untyped]
from evo.tools import file_interface  # type: ignore[import-untyped]
from numpy.typing import NDArray
from scipy.spatial.transform import Rotation

from gmld_logs.errors import StageError
from gmld_logs.eval.plots import plot_error_along_trajectory, plot_trajectories
from gmld_logs.eval.trajectory import (
    DegenerateAlignmentError,
    associate,
    ate,
    ate_tum,
    multi_session_ate,
    poses_by_session,
    umeyama_se3,
)
from gmld_logs.geometry import se3
from gmld_logs.sim.trajectory import Trajectory, write_tum

T0_NS = 1_700_000_000 * 10**9
PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


def _pose(yaw_deg: float, t: tuple[float, float, float], roll_deg: float = 0.0) -> NDArray:
    T = np.eye(4)
    T[:3, :3] = Rotation.from_euler("zx", [yaw_deg, roll_deg], degrees=True).as_matrix()
    T[:3, 3] = t
    return T


def _path(n: int, rng: np.random.Generator, centre: tuple[float, float] = (0.0, 0.0)) -> NDArray:
    """A wiggly 3-D drive of ``n`` poses, ``(n, 4, 4)``."""
    s = np.linspace(0.0, 2.0 * np.pi, n)
    xyz = np.column_stack(
        [centre[0] + 40 * np.cos(s), centre[1] + 25 * np.sin(2 * s), 2 * np.sin(3 * s)]
    )
    yaw = np.arctan2(np.gradient(xyz[:, 1]), np.gradient(xyz[:, 0]))
    rot = Rotation.from_euler("z", yaw[:, None]) * Rotation.from_rotvec(rng.normal(0, 0.02, (n, 3)))
    T = np.tile(np.eye(4), (n, 1, 1))
    T[:, :3, :3] = rot.as_matrix()
    T[:, :3, 3] = xyz
    return T


def _noisy(T: NDArray, rng: np.random.Generator, sigma: float) -> NDArray:
    out = T.copy()
    out[:, :3, 3] += rng.normal(0.0, sigma, (len(T), 3))
    out[:, :3, :3] = (
        Rotation.from_rotvec(rng.normal(0, 0.01, (len(T), 3))) * Rotation.from_matrix(T[:, :3, :3])
    ).as_matrix()
    return out


def _evo_rmse(gt_file: Path, est_file: Path) -> tuple[float, NDArray]:
    """RMSE and per-pose errors the way ``evo_ape tum gt est -a`` computes them."""
    ref = file_interface.read_tum_trajectory_file(str(gt_file))
    est = file_interface.read_tum_trajectory_file(str(est_file))
    ref, est = sync.associate_trajectories(ref, est)
    result = ape(ref, est, metrics.PoseRelation.translation_part, align=True, correct_scale=False)
    return float(result.stats["rmse"]), np.asarray(result.np_arrays["error_array"])


def test_single_session_ate_equals_evo(tmp_path: Path) -> None:
    rng = np.random.default_rng(1)
    n = 300
    stamps = T0_NS + np.arange(n, dtype=np.int64) * 100_000_000
    gt = _path(n, rng)
    est = se3.inverse(_pose(35.0, (5.0, -3.0, 1.0), roll_deg=4.0))[None] @ _noisy(gt, rng, 0.3)
    # the estimate misses some poses and is a few ms off on others (nearest-stamp association)
    keep = np.sort(rng.choice(n, 250, replace=False))
    est_stamps = stamps[keep] + rng.integers(-4_000_000, 4_000_000, len(keep))
    write_tum(Trajectory(stamps, gt, "gt"), tmp_path / "gt.tum")
    write_tum(Trajectory(est_stamps, est[keep], "est"), tmp_path / "est.tum")

    ours = ate_tum(tmp_path / "gt.tum", tmp_path / "est.tum")
    evo_rmse, evo_errors = _evo_rmse(tmp_path / "gt.tum", tmp_path / "est.tum")

    assert ours.poses == 250
    assert ours.rmse_m == pytest.approx(evo_rmse, abs=1e-6)
    np.testing.assert_allclose(ours.errors_m, evo_errors, atol=1e-6)
    # the noise was 0.3 m per axis: the ATE must be close to sqrt(3) * 0.3 after alignment
    assert 0.4 < ours.rmse_m < 0.65
    # the alignment recovered the frame change
    np.testing.assert_allclose(ours.T_gt_est, _pose(35.0, (5.0, -3.0, 1.0), 4.0), atol=0.05)
    # without alignment the error is the frame offset, tens of metres
    assert ate_tum(tmp_path / "gt.tum", tmp_path / "est.tum", align=False).rmse_m > 10


def test_multi_session_joint_and_own_alignment_equal_evo(tmp_path: Path) -> None:
    rng = np.random.default_rng(2)
    names = ["s0", "s1", "s2"]
    n = 120
    T_map_world = _pose(-70.0, (100.0, 20.0, -3.0))
    gt, est, lines_gt, lines_est = {}, {}, [], []
    for k, name in enumerate(names):
        stamps = T0_NS + k * 10**12 + np.arange(n, dtype=np.int64) * 100_000_000
        poses = _path(n, rng, centre=(10.0 * k, 5.0 * k))
        e = T_map_world[None] @ _noisy(poses, rng, 0.05)
        if name == "s2":  # a session merged 3 m off
            e = _pose(0.0, (3.0, 0.0, 0.0))[None] @ e
        gt[name], est[name] = (stamps, poses), (stamps, e)
        lines_gt.append(Trajectory(stamps, poses, name))
        lines_est.append(Trajectory(stamps, e, name))
        write_tum(lines_gt[-1], tmp_path / f"gt_{name}.tum")
        write_tum(lines_est[-1], tmp_path / f"est_{name}.tum")
    # evo on all sessions at once: one file with the sessions one after another in time
    cat = [
        Trajectory(
            np.concatenate([t.stamps_ns for t in ts]), np.concatenate([t.T_world_base for t in ts])
        )
        for ts in (lines_gt, lines_est)
    ]
    write_tum(cat[0], tmp_path / "gt_all.tum")
    write_tum(cat[1], tmp_path / "est_all.tum")

    res = multi_session_ate(gt, est)
    evo_joint, evo_errors = _evo_rmse(tmp_path / "gt_all.tum", tmp_path / "est_all.tum")
    assert res.joint.rmse_m == pytest.approx(evo_joint, abs=1e-6)
    assert res.joint.poses == 3 * n
    for k, name in enumerate(names):
        joint_s = res.per_session_joint[name]
        seg = evo_errors[k * n : (k + 1) * n]
        assert joint_s.rmse_m == pytest.approx(float(np.sqrt(np.mean(seg**2))), abs=1e-6)
        own = res.per_session_own[name]
        assert own is not None
        evo_own, _ = _evo_rmse(tmp_path / f"gt_{name}.tum", tmp_path / f"est_{name}.tum")
        assert own.rmse_m == pytest.approx(evo_own, abs=1e-6)
        assert own.rmse_m < 0.15  # 0.05 m noise per axis
    # the misplaced session shows in the joint figures, not in its own alignment
    assert res.per_session_joint["s2"].rmse_m > 1.0
    assert res.joint.rmse_m > 0.8
    rows = res.metrics()
    assert {r["metric"] for r in rows} >= {"ate_rmse", "ate_joint_rmse", "ate_own_rmse"}
    assert [r["session"] for r in rows if r["metric"] == "ate_own_rmse"] == names


def test_umeyama_recovers_transform_and_rejects_degenerate() -> None:
    rng = np.random.default_rng(3)
    src = rng.normal(0, 10, (50, 3))
    T = _pose(123.0, (1.0, 2.0, 3.0), roll_deg=20.0)
    np.testing.assert_allclose(umeyama_se3(src, se3.transform_points(T, src)), T, atol=1e-9)
    line = np.outer(np.arange(10.0), [1.0, 2.0, 0.5])
    with pytest.raises(DegenerateAlignmentError, match="collinear"):
        umeyama_se3(line, line)
    with pytest.raises(DegenerateAlignmentError, match="at least 3"):
        umeyama_se3(src[:2], src[:2])


def test_association_and_errors() -> None:
    ref = np.array([0, 100, 200, 300], dtype=np.int64)
    est = np.array([2, 98, 101, 250, 1000], dtype=np.int64)
    ir, ie = associate(ref, est, max_diff_ns=10)
    assert ir.tolist() == [0, 1] and ie.tolist() == [0, 2]  # 101 is closer to 100 than 98
    pos = np.random.default_rng(0).normal(size=(4, 3))
    with pytest.raises(StageError, match="same clock"):
        ate(ref, pos, ref + 10**9, pos)


def test_poses_by_session_reads_pose_tables() -> None:
    T = np.stack([_pose(10.0 * i, (i, 2.0 * i, 0.0)) for i in range(4)])
    t, q = se3.to_translation_quaternion(T)
    table = pa.table(
        {
            "session": ["b", "a", "b", "a"],
            "keyframe": [1, 0, 0, 1],
            "stamp_ns": [20, 5, 10, 6],
            **{c: t[:, i] for i, c in enumerate("xyz")},
            **{c: q[:, i] for i, c in enumerate(["qx", "qy", "qz", "qw"])},
        }
    )
    out = poses_by_session(table)
    assert sorted(out) == ["a", "b"]
    assert out["b"][0].tolist() == [10, 20]
    np.testing.assert_allclose(out["b"][1], T[[2, 0]], atol=1e-12)
    with pytest.raises(StageError, match="lacks column"):
        poses_by_session(table.drop(["qw"]))


def test_plots_write_png(tmp_path: Path) -> None:
    rng = np.random.default_rng(4)
    a, b = _path(60, rng), _path(50, rng, centre=(5.0, 5.0))
    before = {"a": a, "b": se3.inverse(_pose(40.0, (20.0, 0.0, 0.0)))[None] @ b}
    out = plot_trajectories(
        before,
        {"a": a, "b": b},
        tmp_path / "figs" / "merge.png",
        loop_closures=[("a", 3, "b", 4), ("a", 30, "b", 25)],
        ground_truth={"a": a, "b": b},
    )
    res = ate(np.arange(60), a, np.arange(60), _noisy(a, rng, 0.2))
    err = plot_error_along_trajectory(
        {"a": (res.gt_positions, res.errors_m)}, tmp_path / "figs" / "ate.png"
    )
    for p in (out, err):
        data = p.read_bytes()
        assert data.startswith(PNG_MAGIC) and len(data) > 20_000
    assert sorted(x.name for x in (tmp_path / "figs").iterdir()) == ["ate.png", "merge.png"]
