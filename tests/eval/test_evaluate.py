"""``gmld eval`` on a tiny synthetic merge output whose answers are known.

Scene: a world of boxes on a ground plane and random "landmarks" with their own descriptors.
Sessions ``session_a`` and ``session_b`` drive the same L-shaped path (12 keyframes, 3 m apart;
b offset by (0.3, 0.3) m and turned 20 deg), ``session_c`` (6 keyframes) drives elsewhere and is
left unconnected. Keypoints are the landmarks a keyframe sees, their descriptors the landmark's
(so the s best correspondences of a true pair are exact). Merged poses = ground truth moved by one
rigid transform (ATE 0); before scan matching, session b is off by 0.5 m; odometry drifts in yaw
(a: 1 deg a step, b: 0.2, c: 3). Loop closures: two true (one 0.3 m off), one false (~20 m).
Candidates: every (a_k, b_k) at 0.1 + 0.01 k plus a false (a_0, b_6) at 0.05, the best of both.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
from scipy.spatial.transform import Rotation

from gmld_logs.cli import main as cli_main
from gmld_logs.errors import ConfigError, StageError
from gmld_logs.geometry import se3
from gmld_logs.sim.trajectory import Trajectory, write_tum
from gmld_logs.stages.evaluate import EvalSummary, evaluate
from gmld_logs.tables import points_column, read_table, transforms_column, write_table

METHOD = "fake"
DIM = 32
N_AB = 12
N_C = 8
SESSIONS = ("session_a", "session_b", "session_c")
RANGE_M = 30.0


def pose(t: tuple[float, float, float], yaw_deg: float) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = Rotation.from_euler("z", yaw_deg, degrees=True).as_matrix()
    T[:3, 3] = t
    return T


def path_points(n: int, origin: tuple[float, float]) -> list[tuple[float, float, float]]:
    """An L: 5 steps of 3 m along x, then along y."""
    out = []
    for k in range(n):
        x, y = (3.0 * k, 0.0) if k <= 5 else (15.0, 3.0 * (k - 5))
        out.append((origin[0] + x, origin[1] + y, 1.8))
    return out


def yaw_of(k: int) -> float:
    return 0.0 if k < 5 else 45.0 if k == 5 else 90.0


def world_cloud(rng: np.random.Generator) -> np.ndarray:
    """Ground plus the walls of 25 boxes over [-40, 60] x [-40, 60], and a ground patch at c."""
    ground = np.c_[rng.uniform(-40, 60, (12_000, 2)), np.zeros(12_000)]
    walls = []
    for cx, cy in rng.uniform(-35, 55, (25, 2)):
        w, d, h = rng.uniform(3, 8), rng.uniform(3, 8), rng.uniform(3, 8)
        for sign in (-0.5, 0.5):
            u, v = rng.uniform(-0.5, 0.5, (2, 150)), rng.uniform(0, h, (2, 150))
            walls.append(np.c_[np.full(150, cx + sign * w), cy + u[0] * d, v[0]])
            walls.append(np.c_[cx + u[1] * w, np.full(150, cy + sign * d), v[1]])
    patch = np.c_[rng.uniform(180, 230, (3000, 2)), rng.uniform(0, 0.2, 3000)]
    return np.concatenate([ground, *walls, patch])


@dataclass
class Scene:
    out: Path
    truth: Path  # ground_truth.parquet
    W: dict[str, np.ndarray]  # T_world_sensor per session
    stamps: dict[str, np.ndarray]
    odometry: dict[str, np.ndarray]


def _odometry(W: np.ndarray, bias_deg: float) -> np.ndarray:
    """Odometry from the true steps with a yaw error of ``bias_deg`` a step."""
    out = [np.eye(4)]
    for k in range(1, len(W)):
        step = se3.inverse(W[k - 1]) @ W[k]
        out.append(out[-1] @ step @ pose((0.0, 0.0, 0.0), bias_deg))
    return np.stack(out)


def _merged_table(
    poses: dict[str, np.ndarray], stamps: dict[str, np.ndarray], connected: dict[str, bool]
) -> pa.Table:
    cols: dict[str, list[object]] = {c: [] for c in ("session", "keyframe", "stamp_ns")}
    t_all, q_all = [], []
    for s, T in poses.items():
        t, q = se3.to_translation_quaternion(T)
        cols["session"] += [s] * len(T)
        cols["keyframe"] += list(range(len(T)))
        cols["stamp_ns"] += stamps[s].tolist()
        t_all.append(t)
        q_all.append(q)
    t, q = np.concatenate(t_all), np.concatenate(q_all)
    return pa.table(
        {
            "session": cols["session"],
            "keyframe": pa.array(cols["keyframe"], pa.int32()),
            "stamp_ns": pa.array(cols["stamp_ns"], pa.int64()),
            **{name: t[:, i] for i, name in enumerate("xyz")},
            **{name: q[:, i] for i, name in enumerate(("qx", "qy", "qz", "qw"))},
            "connected": [connected[s] for s in poses for _ in range(len(poses[s]))],
        }
    )


def build_scene(root: Path) -> Scene:
    rng = np.random.default_rng(0)
    world = world_cloud(rng)
    landmarks = np.c_[rng.uniform(-40, 60, (3000, 2)), rng.uniform(0, 5, 3000)]
    land_desc = rng.normal(size=(3000, DIM)).astype(np.float32)
    land_desc /= np.linalg.norm(land_desc, axis=1, keepdims=True)
    W = {
        "session_a": np.stack(
            [pose(p, yaw_of(k)) for k, p in enumerate(path_points(N_AB, (0, 0)))]
        ),
        "session_b": np.stack(
            [pose(p, yaw_of(k) + 20.0) for k, p in enumerate(path_points(N_AB, (0.3, 0.3)))]
        ),
        "session_c": np.stack(
            [pose(p, yaw_of(k)) for k, p in enumerate(path_points(N_C, (190.0, 10.0)))]
        ),
    }
    stamps = {
        s: np.int64(10**9 * (1 + 4 * i)) + 100_000_000 * np.arange(len(W[s]), dtype=np.int64)
        for i, s in enumerate(SESSIONS)
    }
    odometry = {s: _odometry(W[s], bias) for s, bias in zip(SESSIONS, (1.0, 0.2, 3.0), strict=True)}
    out = root / "out"
    work = out / "work"
    for s in SESSIONS:
        clouds, kps, descs = [], [], []
        for T in W[s]:
            near = world[np.linalg.norm(world[:, :2] - T[:2, 3], axis=1) < RANGE_M]
            clouds.append(se3.transform_points(se3.inverse(T), near).astype(np.float32))
            seen = np.linalg.norm(landmarks[:, :2] - T[:2, 3], axis=1) < RANGE_M
            kps.append(se3.transform_points(se3.inverse(T), landmarks[seen]).astype(np.float32))
            descs.append(land_desc[seen])
        n = len(clouds)
        write_table(
            "keyframes",
            pa.table(
                {
                    "session": [s] * n,
                    "keyframe": pa.array(range(n), pa.int32()),
                    "stamp_ns": pa.array(stamps[s], pa.int64()),
                    "sensor_frame": ["lidar"] * n,
                    "T_odom_sensor": transforms_column(odometry[s]),
                    "num_points": pa.array([len(c) for c in clouds], pa.int32()),
                    "points": points_column(clouds),
                    "intensity": pa.nulls(n, pa.list_(pa.float32())),
                }
            ),
            work / "keyframes" / f"{s}.parquet",
        )
        counts = [len(k) for k in kps]
        flat = [d.reshape(-1) for d in descs]
        write_table(
            "descriptors",
            pa.table(
                {
                    "session": [s] * n,
                    "keyframe": pa.array(range(n), pa.int32()),
                    "stamp_ns": pa.array(stamps[s], pa.int64()),
                    "method": [METHOD] * n,
                    "model_id": ["fake-1"] * n,
                    "num_keypoints": pa.array(counts, pa.int32()),
                    "descriptor_dim": pa.array([DIM] * n, pa.int32()),
                    "keypoints": points_column(kps),
                    "descriptors": pa.array([f.tolist() for f in flat], pa.list_(pa.float32())),
                    "covariances": pa.array(
                        [np.tile(np.eye(3).reshape(-1), (c, 1)).tolist() for c in counts],
                        pa.list_(pa.list_(pa.float32(), 9)),
                    ),
                    "normals": points_column(
                        [np.tile([0, 0, 1], (c, 1)).astype(np.float32) for c in counts]
                    ),
                }
            ),
            work / "descriptors" / f"{s}-{METHOD}.parquet",
        )
    # candidates: (a_k, b_k) true, (a_0, b_6) false and best; an intra-session file is ignored
    pairs = [(k, k, 0.1 + 0.01 * k) for k in range(N_AB)] + [(0, 6, 0.05)]

    def cand_table(sa: str, sb: str, rows: list[tuple[int, int, float]]) -> pa.Table:
        m = len(rows)
        return pa.table(
            {
                "session_a": [sa] * m,
                "keyframe_a": pa.array([r[0] for r in rows], pa.int32()),
                "session_b": [sb] * m,
                "keyframe_b": pa.array([r[1] for r in rows], pa.int32()),
                "method": [METHOD] * m,
                "model_id": ["fake-1"] * m,
                "global_distance": pa.array([np.nan] * m, pa.float32()),
                "inter_scan_distance": pa.array([r[2] for r in rows], pa.float32()),
                "scan_context_distance": pa.array([np.nan] * m, pa.float32()),
                "selected": [(r[0], r[1]) in {(2, 2), (5, 5), (0, 6)} for r in rows],
                "selected_by": [
                    "gmld" if (r[0], r[1]) in {(2, 2), (5, 5), (0, 6)} else None for r in rows
                ],
            }
        )

    cdir = work / "candidates"
    write_table(
        "candidates",
        cand_table("session_a", "session_b", pairs),
        cdir / f"session_a__session_b-{METHOD}.parquet",
    )
    write_table(
        "candidates",
        cand_table("session_a", "session_a", [(1, 3, 0.01)]),
        cdir / f"session_a__session_a-{METHOD}.parquet",
    )
    # merged map: truth moved by G; c unconnected (its odometry)
    G = pose((5.0, -3.0, 0.5), 33.0)
    merged = {s: G @ W[s] for s in SESSIONS[:2]} | {"session_c": odometry["session_c"]}
    connected = {"session_a": True, "session_b": True, "session_c": False}
    write_table(
        "merged_poses", _merged_table(merged, stamps, connected), out / "merged_poses.parquet"
    )
    shifted = dict(merged)
    shifted["session_b"] = pose((0.5, 0.0, 0.0), 0.0) @ merged["session_b"]
    write_table(
        "merged_poses",
        _merged_table(shifted, stamps, connected),
        work / "optimize" / "poses_without_scan_matching.parquet",
    )
    # loop closures: (2, 2) exact, (5, 5) 0.3 m off, (0, 9) false (identity)
    Wa, Wb = W["session_a"], W["session_b"]
    lcs = [(2, 2, se3.inverse(Wa[2]) @ Wb[2])]
    lcs.append((5, 5, se3.inverse(Wa[5]) @ Wb[5] @ pose((0.0, 0.3, 0.0), 0.0)))
    lcs.append((0, 9, np.eye(4)))
    m = len(lcs)
    # plain Parquet without the back end's weight / status columns: eval reads it by column
    pq.write_table(
        pa.table(
            {
                "session_a": ["session_a"] * m,
                "keyframe_a": pa.array([r[0] for r in lcs], pa.int32()),
                "stamp_ns_a": pa.array([stamps["session_a"][r[0]] for r in lcs], pa.int64()),
                "session_b": ["session_b"] * m,
                "keyframe_b": pa.array([r[1] for r in lcs], pa.int32()),
                "stamp_ns_b": pa.array([stamps["session_b"][r[1]] for r in lcs], pa.int64()),
                "T_a_b": transforms_column(np.stack([r[2] for r in lcs])),
                "information": pa.FixedSizeListArray.from_arrays(
                    pa.array(np.tile(np.eye(6).reshape(-1), m)), 36
                ),
                "inter_scan_distance": pa.array([0.1] * m, pa.float32()),
                "inlier_ratio": [0.9] * m,
                "gicp_error": [0.1] * m,
            }
        ),
        out / "loop_closures.parquet",
    )
    # ground truth in the simulator's format
    truth_dir = root / "ground_truth"
    truth_dir.mkdir()
    tables = []
    for s in SESSIONS:
        t, q = se3.to_translation_quaternion(W[s])
        n = len(t)
        tables.append(
            pa.table(
                {
                    "session": [s] * n,
                    "keyframe": pa.array(np.arange(n), pa.int32()),
                    "stamp_ns": pa.array(stamps[s], pa.int64()),
                    **{name: t[:, i] for i, name in enumerate("xyz")},
                    **{name: q[:, i] for i, name in enumerate(("qx", "qy", "qz", "qw"))},
                }
            )
        )
    truth = truth_dir / "ground_truth.parquet"
    pq.write_table(pa.concat_tables(tables), truth)
    return Scene(out, truth, W, stamps, odometry)


@pytest.fixture(scope="module")
def scene(tmp_path_factory: pytest.TempPathFactory) -> Scene:
    return build_scene(tmp_path_factory.mktemp("eval"))


@pytest.fixture(scope="module")
def result(scene: Scene) -> EvalSummary:
    return evaluate(scene.out, scene.truth, method=METHOD, max_pairs=6)


def expected_pr(dist: list[float], tp: list[bool], positives: int) -> tuple[float, float]:
    """F1-max and AP by a plain sweep (one sweep point per distinct distance)."""
    order = np.argsort(dist, kind="stable")
    d, t = np.asarray(dist)[order], np.asarray(tp)[order]
    f1, ap, prev_r = 0.0, 0.0, 0.0
    for i in range(len(d)):
        if i + 1 < len(d) and d[i + 1] == d[i]:
            continue
        p, r = t[: i + 1].sum() / (i + 1), t[: i + 1].sum() / positives
        f1 = max(f1, 2 * p * r / (p + r) if p + r else 0.0)
        ap += (r - prev_r) * p
        prev_r = r
    return f1, ap


def test_merged_map_ate(scene: Scene, result: EvalSummary) -> None:
    assert result.value("ate_rmse") < 1e-6
    assert result.value("ate_poses") == 2 * N_AB  # session_c (unconnected) is left out
    for s in SESSIONS[:2]:
        assert result.value("ate_joint_rmse", s) < 1e-6
        assert result.value("ate_own_rmse", s) < 1e-6
    with pytest.raises(KeyError):
        result.value("ate_joint_rmse", "session_c")
    assert any("session_c" in n for n in result.notes)
    assert result.value("sessions") == 3
    assert result.value("sessions_evaluated") == 2


def test_ate_without_scan_matching_matches_evo(scene: Scene, result: EvalSummary) -> None:
    """One joint alignment of both sessions (b off by 0.5 m), checked against evo_ape -a."""
    from evo.core import metrics, sync  # type: ignore[import-untyped]
    from evo.core.trajectory import PoseTrajectory3D  # type: ignore[import-untyped]

    G = read_table(
        "merged_poses", scene.out / "work" / "optimize" / "poses_without_scan_matching.parquet"
    )
    rows = [i for i, s in enumerate(G["session"].to_pylist()) if s != "session_c"]
    G = G.take(rows)
    est = PoseTrajectory3D(
        positions_xyz=np.c_[G["x"], G["y"], G["z"]],
        orientations_quat_wxyz=np.c_[G["qw"], G["qx"], G["qy"], G["qz"]],
        timestamps=np.asarray(G["stamp_ns"].to_numpy()) / 1e9,
    )
    W = np.concatenate([scene.W["session_a"], scene.W["session_b"]])
    stamps = np.concatenate([scene.stamps["session_a"], scene.stamps["session_b"]])
    ref = PoseTrajectory3D(poses_se3=list(W), timestamps=stamps / 1e9)
    ref, est = sync.associate_trajectories(ref, est)
    est.align(ref)
    ape = metrics.APE(metrics.PoseRelation.translation_part)
    ape.process_data((ref, est))
    expected = ape.get_statistic(metrics.StatisticsType.rmse)
    assert 0.1 < expected < 0.5
    assert result.value("ate_rmse/without_scan_matching") == pytest.approx(expected, rel=1e-6)


def test_odometry_ate(scene: Scene, result: EvalSummary) -> None:
    a = result.value("ate_rmse_odometry", "session_a")
    b = result.value("ate_rmse_odometry", "session_b")
    c = result.value("ate_rmse_odometry", "session_c")
    assert a > b > 0.01
    assert c > b
    assert result.value("ate_rmse_odometry_best", "session_b") == b


def test_loop_closures(scene: Scene, result: EvalSummary) -> None:
    Wa, Wb = scene.W["session_a"], scene.W["session_b"]
    false_distance = float(np.linalg.norm(Wa[0, :3, 3] - Wb[9, :3, 3]))
    assert false_distance > 5.0
    assert result.value("loop_closures") == 3
    assert result.value("loop_closures_evaluated") == 3
    assert result.value("loop_closures_false") == 1
    assert result.value("loop_closures_recalled") == 2
    assert result.value("loop_closures_wrong") == 1  # the false one; 0.3 m off is within 1 m
    assert result.value("loop_closures_wrong_ratio") == pytest.approx(1 / 3)
    assert result.value("lc_te_mean_true") == pytest.approx(0.15, abs=1e-9)
    assert result.value("lc_re_mean_true") == pytest.approx(0.0, abs=1e-4)
    # identity estimate of the false one: its TE is the whole ground-truth offset
    assert result.value("lc_te_max") == pytest.approx(false_distance, abs=1e-9)
    assert result.value("lc_gt_distance_max") == pytest.approx(false_distance, abs=1e-9)


def test_stitching(result: EvalSummary) -> None:
    # merged = truth moved by one rigid transform: a and b stitched exactly; c far and unconnected
    assert result.value("stitching_pairs", "session_a+session_b") == N_AB  # a_k with b_k
    assert result.value("stitching_te_p95") == pytest.approx(0.0, abs=1e-9)
    assert result.value("pair_merged_correctly", "session_a+session_b") == 1
    assert result.value("pair_merged", "session_a+session_c") == 0
    assert result.value("session_pairs_merged") == 1
    assert result.value("sessions_linked_without_overlap") == 0


def test_place_recognition_prefiltered(scene: Scene, result: EvalSummary) -> None:
    # queries a_k and b_k: top-1 the partner at 0.1 + 0.01 k, except a_0 and b_6 (false, 0.05)
    dist, tp = [], []
    for k in range(N_AB):
        for side in ("a", "b"):
            false = (side, k) in (("a", 0), ("b", 6))
            dist.append(0.05 if false else 0.1 + 0.01 * k)
            tp.append(not false)
    f1, ap = expected_pr(dist, tp, positives=2 * N_AB)
    assert f1 == pytest.approx(22 / 24)
    assert result.value("pr_f1_max") == pytest.approx(f1, rel=1e-6)
    assert result.value("pr_ap") == pytest.approx(ap, rel=1e-6)
    assert result.value("pr_queries") == 2 * N_AB + N_C
    assert result.value("pr_positives") == 2 * N_AB
    assert result.value("pr_f1_max", "session_a") == pytest.approx(11 / 12, rel=1e-6)
    assert result.value("pr_positives", "session_c") == 0
    # selected: (2, 2), (5, 5) true, (0, 6) false
    assert result.value("candidates_pairs") == N_AB + 1
    assert result.value("candidates_selected") == 3
    assert result.value("candidates_selected_true") == 2


def test_registration(scene: Scene, result: EvalSummary) -> None:
    pa_, pb = scene.W["session_a"][:, :3, 3], scene.W["session_b"][:, :3, 3]
    within = int((np.linalg.norm(pa_[:, None] - pb[None], axis=-1) < 5.0).sum())
    assert result.value("reg_pairs_within") == within
    assert result.value("reg_pairs") == 6
    for suffix in ("", "/svd", "/svd_clique"):
        assert result.value(f"reg_recall{suffix}") == 1.0
        assert result.value(f"reg_te_mean{suffix}") < 0.05
        assert result.value(f"reg_re_mean{suffix}") < 0.5
    assert result.value("reg_accepted") == 1.0  # exact clouds of true overlaps: all pass verify
    assert result.value("reg_seconds") > 0


def test_outputs_written(scene: Scene, result: EvalSummary) -> None:
    table = read_table("metrics", scene.out / "eval" / "metrics.parquet")
    assert set(table["stage"].to_pylist()) == {"eval"}
    assert table.num_rows == len(result.metrics.rows)
    for name in ("pr_curves.png", "trajectories.png", "ate_along_trajectory.png"):
        path = scene.out / "eval" / name
        assert path.stat().st_size > 1000
        assert path.read_bytes()[:4] == b"\x89PNG"
    names = [r[0] for r in result.summary_rows()]
    assert "ate_rmse" in names
    assert "pr_f1_max" in names


def test_tum_and_balm_truth_give_the_same_figures(
    scene: Scene, result: EvalSummary, tmp_path: Path
) -> None:
    tum = tmp_path / "tum"
    tum.mkdir()
    for s in SESSIONS:
        write_tum(Trajectory(scene.stamps[s], scene.W[s], s), tum / f"{s}.tum")
    by_tum = evaluate(scene.out, tum, method=METHOD, max_pairs=0, plots=False)
    for metric in ("ate_rmse", "ate_rmse/without_scan_matching", "pr_f1_max", "lc_te_max"):
        assert by_tum.value(metric) == pytest.approx(result.value(metric), abs=1e-9)
    # BALM csv: sessions "a" and "b" (session_c has no truth there)
    lines = ["session,frame,stamp_ns,x,y,z,qx,qy,qz,qw"]
    for s in SESSIONS[:2]:
        tt, qq = se3.to_translation_quaternion(scene.W[s])
        for k, (st, p, q) in enumerate(zip(scene.stamps[s], tt, qq, strict=True)):
            values = ",".join(repr(float(v)) for v in (*p, *q))
            lines.append(f"{s[-1]},{k},{st},{values}")
    csv = tmp_path / "ground_truth.csv"
    csv.write_text("\n".join(lines) + "\n")
    by_balm = evaluate(scene.out, csv, method=METHOD, max_pairs=0, plots=False)
    assert by_balm.value("ate_rmse") < 1e-6
    assert by_balm.value("loop_closures_false") == 1
    assert any("session_c" in n and "ground truth" in n for n in by_balm.notes)
    with pytest.raises(KeyError):
        by_balm.value("ate_rmse_odometry", "session_c")


def test_user_errors(scene: Scene, tmp_path: Path) -> None:
    with pytest.raises(StageError, match=r"merged_poses\.parquet.*gmld merge"):
        evaluate(tmp_path, scene.truth)
    with pytest.raises(ConfigError, match=r"nope\.parquet: no such ground truth"):
        evaluate(scene.out, tmp_path / "nope.parquet")
    bad = tmp_path / "bad.parquet"
    bad.write_bytes(b"not parquet at all")
    with pytest.raises(ConfigError, match=r"bad\.parquet"):
        evaluate(scene.out, bad)
    other = tmp_path / "other.parquet"
    t = pq.read_table(scene.truth)
    other_sessions = pa.array(["x"] * t.num_rows)
    pq.write_table(t.set_column(0, "session", other_sessions), other)
    with pytest.raises(StageError, match=r"other\.parquet: none of its sessions \(x\)"):
        evaluate(scene.out, other)
    with pytest.raises(ConfigError, match="--truth-format"):
        evaluate(scene.out, scene.truth, truth_format="kitti")  # type: ignore[arg-type]


def test_cli(scene: Scene, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """``gmld eval OUT`` is ``gmld eval merge OUT``: one line for a user's mistake."""
    code = cli_main.main(
        [
            "eval",
            str(scene.out),
            "--truth",
            str(scene.truth),
            "--max-pairs",
            "0",
            "--method",
            METHOD,
        ]
    )
    captured = capsys.readouterr()
    assert code == 0, captured.err
    assert "ate_rmse" in captured.out
    assert (scene.out / "eval" / "metrics.parquet").is_file()
    code = cli_main.main(["eval", str(tmp_path), "--truth", str(scene.truth)])
    err = capsys.readouterr().err
    assert code == 2
    assert err.count("\n") == 1
    assert "merged_poses.parquet" in err
    code = cli_main.main(
        ["eval", "merge", str(scene.out), "--truth", str(scene.truth), "--truth-format", "x"]
    )
    assert code == 2
    assert "--truth-format x" in capsys.readouterr().err


@pytest.mark.slow
def test_baselines(scene: Scene) -> None:
    res = evaluate(scene.out, scene.truth, method=METHOD, max_pairs=3, baselines=True, plots=False)
    # noise-free clouds of one world a few metres apart: Scan Context finds every true match
    assert res.value("pr_f1_max/scan_context") == pytest.approx(1.0)
    assert res.value("pr_ap/scan_context") == pytest.approx(1.0)
    assert res.value("pr_queries/scan_context") == 2 * N_AB + N_C
    for baseline in ("fpfh_ransac", "kiss_matcher"):  # and both global registrations fit them
        assert res.value(f"reg_recall/{baseline}") == 1.0
        assert res.value(f"reg_te_mean/{baseline}") < 0.05
        assert res.value(f"reg_seconds/{baseline}") > 0


def test_one_straight_session_in_the_map_has_no_ate(tmp_path: Path) -> None:
    """A merge that left one straight session in the map (the others unconnected): the merged
    ATE is undefined (no rigid alignment fits a line), which is a note, not an error."""
    n = 12
    line = {
        s: np.stack([pose((2.0 * k, dy, 0.0), 0.0) for k in range(n)])
        for s, dy in (("a", 0.0), ("b", 50.0))
    }
    stamps = {s: 1_000_000_000 * (np.arange(n) + 100 * i) for i, s in enumerate(line)}
    out = tmp_path / "out"
    write_table(
        "merged_poses",
        _merged_table(line, stamps, {"a": True, "b": False}),
        out / "merged_poses.parquet",
    )
    rows = []
    for s, T in line.items():
        t, q = se3.to_translation_quaternion(T)
        for k in range(n):
            rows.append(
                {
                    "session": s,
                    "keyframe": k,
                    "stamp_ns": int(stamps[s][k]),
                    **dict(zip("xyz", t[k].tolist(), strict=True)),
                    **dict(zip(("qx", "qy", "qz", "qw"), q[k].tolist(), strict=True)),
                }
            )
    truth = tmp_path / "ground_truth.parquet"
    pq.write_table(pa.Table.from_pylist(rows), truth)
    summary = evaluate(out, truth, max_pairs=0)
    names = [r[0] for r in summary.summary_rows()]
    assert "ate_rmse" not in names
    assert any("merged ATE not defined" in note for note in summary.notes)
    assert summary.value("session_pairs_merged") == 0
