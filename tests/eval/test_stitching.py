"""``gmld eval``: wrong loop closures, stitching error and session-pair verdicts (known answers).

Scene (ground truth, 10 keyframes a session, 2 m apart along x, heights 1.8 / 2.0 m by turns):
``a`` at y = 0, ``b`` at y = 0.5 turned 10 deg, ``c`` at y = -1 turned -5 deg, ``d`` 200 m away
along x (no overlap with anyone), ``e`` 300 m away along y. The merged map is the truth moved by
one rigid ``MOVE``, except: ``b`` shifted by 0.3 m (world y) before it, ``c`` turned 3 deg about
the world origin before it, ``e`` unconnected (left in its own frame). No work directory: only
merged poses, loop closures and truth are read.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
from rich.console import Console
from scipy.spatial.transform import Rotation

from gmld_logs.cli.eval_cmd import print_eval_summary
from gmld_logs.geometry import se3
from gmld_logs.stages.evaluate import EvalSummary, evaluate
from gmld_logs.tables import transforms_column, write_table

N = 10
SHIFT_B_M = 0.3
TURN_C_DEG = 3.0


def pose(t: tuple[float, float, float], yaw_deg: float) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = Rotation.from_euler("z", yaw_deg, degrees=True).as_matrix()
    T[:3, 3] = t
    return T


def line(origin: tuple[float, float], yaw_deg: float) -> np.ndarray:
    """``N`` poses 2 m apart along world x from ``origin`` (height 1.8 / 2.0 m by turns: not
    collinear, so one session alone has an ATE alignment)."""
    return np.stack(
        [pose((origin[0] + 2.0 * k, origin[1], 1.8 + 0.2 * (k % 2)), yaw_deg) for k in range(N)]
    )


TRUTH = {
    "a": line((0.0, 0.0), 0.0),
    "b": line((0.0, 0.5), 10.0),
    "c": line((0.0, -1.0), -5.0),
    "d": line((200.0, 0.0), 0.0),
    "e": line((0.0, 300.0), 0.0),
}
STAMPS = {
    s: np.int64(10**9 * (1 + 100 * i)) + 10**8 * np.arange(N, dtype=np.int64)
    for i, s in enumerate(TRUTH)
}
MOVE = pose((5.0, -3.0, 0.5), 33.0)


def merged_map() -> dict[str, np.ndarray]:
    """Truth moved by ``MOVE``; b shifted, c turned; e in its own frame."""
    out = {s: MOVE @ W for s, W in TRUTH.items()}
    out["b"] = MOVE @ pose((0.0, SHIFT_B_M, 0.0), 0.0) @ TRUTH["b"]
    out["c"] = MOVE @ pose((0.0, 0.0, 0.0), TURN_C_DEG) @ TRUTH["c"]
    out["e"] = se3.inverse(TRUTH["e"][0]) @ TRUTH["e"]
    return out


def write_merged(path: Path, poses: dict[str, np.ndarray], connected: dict[str, bool]) -> None:
    names = list(poses)
    T = np.concatenate([poses[s] for s in names])
    t, q = se3.to_translation_quaternion(T)
    table = pa.table(
        {
            "session": [s for s in names for _ in range(N)],
            "keyframe": pa.array(np.tile(np.arange(N), len(names)), pa.int32()),
            "stamp_ns": pa.array(np.concatenate([STAMPS[s] for s in names]), pa.int64()),
            **{name: t[:, i] for i, name in enumerate("xyz")},
            **{name: q[:, i] for i, name in enumerate(("qx", "qy", "qz", "qw"))},
            "connected": [connected[s] for s in names for _ in range(N)],
        }
    )
    write_table("merged_poses", table, path)


def write_truth(path: Path) -> None:
    tables = []
    for s, W in TRUTH.items():
        t, q = se3.to_translation_quaternion(W)
        tables.append(
            pa.table(
                {
                    "session": [s] * N,
                    "keyframe": pa.array(np.arange(N), pa.int32()),
                    "stamp_ns": pa.array(STAMPS[s], pa.int64()),
                    **{name: t[:, i] for i, name in enumerate("xyz")},
                    **{name: q[:, i] for i, name in enumerate(("qx", "qy", "qz", "qw"))},
                }
            )
        )
    pq.write_table(pa.concat_tables(tables), path)


def true_relative(sa: str, ka: int, sb: str, kb: int) -> np.ndarray:
    return se3.inverse(TRUTH[sa][ka]) @ TRUTH[sb][kb]


#: (session_a, keyframe_a, session_b, keyframe_b, T_a_b, wrong, status when a status is given)
LOOP_CLOSURES = [
    ("a", 2, "b", 2, true_relative("a", 2, "b", 2), False, "used"),
    # 0.5 m apart, 10 deg off: wrong (not false)
    ("a", 3, "b", 3, true_relative("a", 3, "b", 3) @ pose((0, 0, 0), 10.0), True, "rejected"),
    # exact, but 18 m apart in truth: false, so wrong
    ("a", 0, "c", 9, true_relative("a", 0, "c", 9), True, "used"),
    ("a", 4, "b", 4, true_relative("a", 4, "b", 4) @ pose((1.5, 0, 0), 0.0), True, "used"),
    # within the tolerances (0.8 m, 1.5 deg)
    ("a", 5, "b", 5, true_relative("a", 5, "b", 5) @ pose((0.8, 0, 0), 1.5), False, "dropped"),
]


def write_loop_closures(path: Path, with_status: bool) -> None:
    """Plain Parquet (the back end's ``weight`` / ``status`` columns with ``with_status``)."""
    rows = LOOP_CLOSURES
    m = len(rows)
    columns: dict[str, object] = {
        "session_a": [r[0] for r in rows],
        "keyframe_a": pa.array([r[1] for r in rows], pa.int32()),
        "stamp_ns_a": pa.array([STAMPS[r[0]][r[1]] for r in rows], pa.int64()),
        "session_b": [r[2] for r in rows],
        "keyframe_b": pa.array([r[3] for r in rows], pa.int32()),
        "stamp_ns_b": pa.array([STAMPS[r[2]][r[3]] for r in rows], pa.int64()),
        "T_a_b": transforms_column(np.stack([r[4] for r in rows])),
        "information": pa.FixedSizeListArray.from_arrays(
            pa.array(np.tile(np.eye(6).reshape(-1), m)), 36
        ),
        "inter_scan_distance": pa.array([0.1] * m, pa.float32()),
        "inlier_ratio": [0.9] * m,
        "gicp_error": [0.1] * m,
    }
    if with_status:
        columns["weight"] = [1.0 if r[6] == "used" else 0.0 for r in rows]
        columns["status"] = [r[6] for r in rows]
    pq.write_table(pa.table(columns), path)


def run_eval(
    root: Path,
    connected: dict[str, bool] | None = None,
    sessions: tuple[str, ...] = tuple(TRUTH),
    with_status: bool = False,
) -> EvalSummary:
    out = root / "out"
    poses = {s: T for s, T in merged_map().items() if s in sessions}
    links = {s: s != "e" for s in sessions} | (connected or {})
    write_merged(out / "merged_poses.parquet", poses, links)
    write_loop_closures(out / "loop_closures.parquet", with_status)
    truth = root / "ground_truth.parquet"
    write_truth(truth)
    return evaluate(out, truth, max_pairs=0, plots=False)


@pytest.fixture(scope="module")
def result(tmp_path_factory: pytest.TempPathFactory) -> EvalSummary:
    return run_eval(tmp_path_factory.mktemp("stitching"))


def test_wrong_loop_closures_without_status(result: EvalSummary) -> None:
    assert result.value("loop_closures") == 5
    assert result.value("loop_closures_false") == 1
    assert result.value("loop_closures_wrong") == 3
    assert result.value("loop_closures_wrong_ratio") == pytest.approx(3 / 5)
    assert result.value("loop_closures_rejected") == 0
    assert result.value("loop_closures_wrong_rejected") == 0


def test_wrong_loop_closures_with_status(tmp_path: Path) -> None:
    res = run_eval(tmp_path, with_status=True)
    # used: (a2, b2) right, (a0, c9) false, (a4, b4) 1.5 m off; rejected: (a3, b3) wrong
    assert res.value("loop_closures") == 3
    assert res.value("loop_closures_evaluated") == 3
    assert res.value("loop_closures_false") == 1
    assert res.value("loop_closures_wrong") == 2
    assert res.value("loop_closures_wrong_ratio") == pytest.approx(2 / 3)
    assert res.value("loop_closures_rejected") == 2
    assert res.value("loop_closures_wrong_rejected") == 1


def test_stitching_error_is_the_planted_offset(result: EvalSummary) -> None:
    ab = "a+b"
    assert result.value("stitching_pairs", ab) == N  # each a_k with b_k
    assert result.value("stitching_te_median", ab) == pytest.approx(SHIFT_B_M, abs=1e-9)
    assert result.value("stitching_te_p95", ab) == pytest.approx(SHIFT_B_M, abs=1e-9)
    assert result.value("stitching_re_p95", ab) == pytest.approx(0.0, abs=1e-5)
    # c turned 3 deg about the world origin: RE 3 deg, TE 2 sin(1.5 deg) |(x, y)| of c_k
    ac = "a+c"
    assert result.value("stitching_re_median", ac) == pytest.approx(TURN_C_DEG, abs=1e-6)
    chord = 2 * math.sin(math.radians(TURN_C_DEG / 2))
    expected = chord * (math.hypot(8.0, 1.0) + math.hypot(10.0, 1.0)) / 2  # median of k = 4, 5
    assert result.value("stitching_te_median", ac) == pytest.approx(expected, abs=1e-9)
    assert result.value("stitching_pairs", "b+c") == N
    # overall: the three overlapping pairs, 10 keyframe pairs each; RE 0 on a+b, 3 deg on the rest
    assert result.value("stitching_pairs") == 3 * N
    assert result.value("stitching_re_median") == pytest.approx(TURN_C_DEG, abs=1e-6)
    with pytest.raises(KeyError):
        result.value("stitching_pairs", "a+d")  # no overlap: placement instead


def test_session_pair_verdicts(result: EvalSummary) -> None:
    def flags(pair: str) -> tuple[float, float, float]:
        return (
            result.value("pair_overlaps_in_truth", pair),
            result.value("pair_merged", pair),
            result.value("pair_merged_correctly", pair),
        )

    assert flags("a+b") == (1, 1, 1)  # 0.3 m off: within 1 m
    assert flags("a+c") == (1, 1, 0)  # 3 deg off
    assert flags("b+c") == (1, 1, 0)
    assert flags("a+d") == (0, 1, 1)  # no overlap, placed as in truth
    assert flags("b+d") == (0, 1, 1)
    assert flags("c+d") == (0, 1, 0)  # 3 deg about the origin puts d ~10 m off
    for other in "abcd":
        assert flags(f"{other}+e") == (0, 0, 0)  # e unconnected: not merged
    # a+d: a_k with d_0 and a_9 with d_k (a_9, d_0 once)
    assert result.value("placement_pairs", "a+d") == 2 * N - 1
    assert result.value("placement_te_p95", "a+d") == pytest.approx(0.0, abs=1e-6)
    assert result.value("placement_te_p95", "b+d") == pytest.approx(SHIFT_B_M, abs=1e-6)
    assert result.value("session_pairs") == 10
    assert result.value("session_pairs_overlapping") == 3
    assert result.value("session_pairs_merged") == 6
    assert result.value("session_pairs_merged_wrongly") == 3
    # d overlaps no session yet is in the map; e overlaps none and is not
    assert result.value("sessions_linked_without_overlap") == 1
    assert result.value("session_linked", "d") == 1
    assert result.value("session_overlaps_in_truth", "d") == 0
    assert result.value("session_linked", "e") == 0
    assert any("linked to the map without any overlap in truth: d" in n for n in result.notes)


def test_unconnected_sessions_are_not_merged(tmp_path: Path) -> None:
    res = run_eval(tmp_path, connected={"b": False, "d": False}, sessions=("a", "b", "d"))
    assert res.value("pair_overlaps_in_truth", "a+b") == 1
    assert res.value("pair_merged", "a+b") == 0
    assert res.value("pair_merged_correctly", "a+b") == 0
    assert res.value("session_pairs_merged") == 0
    assert res.value("session_pairs_merged_wrongly") == 0
    assert res.value("stitching_pairs") == 0
    # a alone in the map: not linked, and d (no overlap) is not connected
    assert res.value("session_linked", "a") == 0
    assert res.value("sessions_linked_without_overlap") == 0


def test_summary_prints_the_verdicts(result: EvalSummary) -> None:
    names = [r[0] for r in result.summary_rows()]
    for name in (
        "loop_closures_wrong",
        "stitching_te_median",
        "stitching_te_p95",
        "stitching_re_p95",
        "session_pairs_merged",
        "session_pairs_merged_wrongly",
        "sessions_linked_without_overlap",
    ):
        assert name in names
    pairs = {r[0]: r[1:] for r in result.pair_rows()}
    assert set(pairs) == {"a+b", "a+c", "b+c", "a+d", "b+d", "c+d"}  # overlapping or merged
    assert pairs["a+b"][:3] == (True, True, True)
    assert pairs["a+b"][3] == pytest.approx(SHIFT_B_M, abs=1e-9)
    console = Console(record=True, width=120)
    print_eval_summary(console, result, Path("out"))
    text = console.export_text()
    assert "session pairs" in text
    assert "a+c" in text
    assert "a+e" not in text
