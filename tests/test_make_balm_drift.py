"""tools/make_balm_drift.py: BALM's real clouds and stamps, odometry drifting from its truth."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest

from gmld_logs.geometry.se3 import inverse
from gmld_logs.ingest.session import ingest_log
from gmld_logs.stages.evaluate import load_truth
from gmld_logs.tables import matrices_from_column, points_of

ROOT = Path(__file__).resolve().parents[1]


@pytest.mark.slow
def test_drifted_balm_keeps_the_clouds_and_drifts_the_poses(
    shared_data: Path, tmp_path: Path
) -> None:
    balm = shared_data / "balm_realworld"
    out = tmp_path / "balm-drift"
    subprocess.run(
        [sys.executable, str(ROOT / "tools" / "make_balm_drift.py"), "--balm", str(balm),
         "-o", str(out)],
        check=True, capture_output=True,
    )  # fmt: skip
    truth = load_truth(balm / "ground_truth.csv", "balm", sessions=["session_a", "session_b"])
    for session, original in (("session_a", "session_a.mcap"), ("session_b", "session_b")):
        ingest_log(out / f"{session}.mcap", tmp_path / "new", session=session)
        ingest_log(balm / original, tmp_path / "old", session=session)
        new = pq.read_table(tmp_path / "new" / "keyframes" / f"{session}.parquet")
        old = pq.read_table(tmp_path / "old" / "keyframes" / f"{session}.parquet")
        assert new["stamp_ns"].to_pylist() == old["stamp_ns"].to_pylist()
        for a, b in zip(new["points"][::20], old["points"][::20], strict=True):
            np.testing.assert_allclose(points_of(a), points_of(b), atol=1e-6)
        stamps, T_gt = truth[session]
        T_gt = T_gt[np.searchsorted(stamps, np.asarray(new["stamp_ns"].to_numpy()))]
        rel_gt = inverse(T_gt[0]) @ T_gt
        T_new = matrices_from_column(new["T_odom_sensor"])
        err = np.linalg.norm(T_new[:, :3, 3] - rel_gt[:, :3, 3], axis=1)
        assert err[0] < 1e-9  # each session's odometry starts at its first keyframe
        assert 1e-3 < err.max() < 1.0  # drifted, by what the default model gives over ~40 m
