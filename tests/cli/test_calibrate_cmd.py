"""``gmld calibrate``: Scan Context best matches of two sessions against their truth."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import polars as pl
import pytest

from gmld_logs.cli.main import main
from gmld_logs.geometry.se3 import to_translation_quaternion
from gmld_logs.ingest.session import ingest_log
from tests.ingest.synthetic_logs import log_path, odom_log


def _world(root: Path) -> Path:
    """Two sessions driving the same 10 keyframes (a few metres): every best match is true."""
    root.mkdir()
    log = odom_log(np.random.default_rng(3), n=10, points=600)
    t, q = to_translation_quaternion(log.T_odom_lidar)
    for session in ("session_0", "session_1"):
        ingest_log(log.builder.write(log_path(root, "mcap", session), "mcap"), root / "work")
    truth = root / "sim" / "ground_truth" / "ground_truth.parquet"
    truth.parent.mkdir(parents=True)
    columns = {k: np.tile(t[:, i], 2) for i, k in enumerate("xyz")}
    columns |= {k: np.tile(q[:, i], 2) for i, k in enumerate(("qx", "qy", "qz", "qw"))}
    sessions = ["session_0"] * 10 + ["session_1"] * 10
    pl.DataFrame(
        {"session": sessions, "stamp_ns": np.tile(log.stamps, 2), **columns}
    ).write_parquet(truth)
    return root


def test_identical_sessions_match_at_distance_zero(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    _world(tmp_path / "twin")
    assert main(["calibrate", "twin", "--data", str(tmp_path), "--every", "2"]) == 0
    out = capsys.readouterr().out.splitlines()
    assert out[0] == "queries 10: true best matches 10, false 0"  # 5 a session, both ways
    assert out[1].startswith("true  quantiles 5/25/50/75/95 %: 0.000 0.000 0.000")
    assert "recommended scan_context_threshold: 0.05" in out  # rounded up from ~0
    assert "| 0.25 | 10 (100%) | 0 (-) | 1.00 |" in out


def test_a_missing_world_is_a_one_line_error(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    assert main(["calibrate", "urban-1", "--data", str(tmp_path)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "urban-1" in err and "gmld dataset sim" in err
