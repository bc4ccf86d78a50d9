"""A small two-session merge end to end: loop closures are found, and the merged map is better
than each session's odometry (FPFH descriptors, no model)."""

from __future__ import annotations

from pathlib import Path

from gmld_logs.cli.merge_cmd import load_merge_config
from gmld_logs.eval.trajectory import multi_session_ate
from gmld_logs.sim.simulate import SimulateOptions, simulate
from gmld_logs.stages.evaluate import evaluate, load_truth, read_odometry
from gmld_logs.stages.fpfh import FpfhDescriber
from gmld_logs.stages.merge import run_merge

ROOT = Path(__file__).resolve().parents[2]

#: Seed 23: the second session drives the first one's 6 keyframes (3 m apart) backwards, in
#: another lane, so every keyframe of one has a keyframe of the other within 5 m.
OVERLAPPING = SimulateOptions(
    trajectory="procedural",
    procedural_length_m=150,
    sessions=2,
    max_keyframes=6,
    keyframe_spacing_m=3.0,
    sensor="hdl64",
    voxel_m=0.3,
    seed=23,
    workers=1,
)


def test_two_overlapping_sessions_are_merged_better_than_their_odometry(tmp_path: Path) -> None:
    outs = simulate(OVERLAPPING, tmp_path / "sim")
    truth = tmp_path / "sim" / "ground_truth" / "ground_truth.parquet"
    cfg = load_merge_config(ROOT / "pipelines" / "merge.yaml", {"describe": {"method": "fpfh"}})
    out = tmp_path / "out"
    summary = run_merge([o.log for o in outs], out, cfg, describer=FpfhDescriber())  # type: ignore[arg-type]
    assert summary.accepted >= 8  # of the 16 keyframe pairs within 5 m (36 in all)
    assert sorted(summary.connected) == ["session_0", "session_1"] and not summary.unconnected

    result = evaluate(out, truth, max_pairs=0, method="fpfh", plots=False)
    assert result.value("loop_closures") == summary.accepted
    assert result.value("loop_closures_wrong") == 0  # none off the truth by > 1 m or 2 deg
    merged = result.value("ate_rmse")
    # better than the best session's own odometry, each aligned to the truth on its own ...
    assert merged < min(result.value("ate_rmse_odometry", s) for s in summary.connected)
    # ... than the merge before its scan-matching factors ...
    assert merged < result.value("ate_rmse/without_scan_matching")
    # ... and far better than the sessions left where their odometry puts them
    sessions = {s: read_odometry(out / "work", s) for s in summary.connected}
    unmerged = multi_session_ate(
        load_truth(truth, sessions=list(sessions)),
        {s: (stamps, T) for s, (_, stamps, T) in sessions.items()},
    ).joint.rmse_m
    assert merged < 0.01 * unmerged
