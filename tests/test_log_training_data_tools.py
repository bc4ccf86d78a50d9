"""tools/make_log_training_data.py on a generated log."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import polars as pl

from gmld_logs.geometry.se3 import to_translation_quaternion
from tests.ingest.synthetic_logs import log_path, odom_log

TOOLS = Path(__file__).resolve().parents[1] / "tools"


def _tool(name: str, *args: object) -> subprocess.CompletedProcess[str]:
    cmd = [sys.executable, str(TOOLS / name), *map(str, args)]
    return subprocess.run(cmd, check=False, capture_output=True, text=True, timeout=300)


def test_two_regions_of_one_log(tmp_path: Path) -> None:
    log = odom_log(np.random.default_rng(7), n=10, points=400)
    path = log.builder.write(log_path(tmp_path, "mcap", "drive"), "mcap")
    t, q = to_translation_quaternion(log.T_odom_lidar)
    truth = tmp_path / "truth.csv"
    columns = {**{k: t[:, i] for i, k in enumerate("xyz")}}
    columns |= {k: q[:, i] for i, k in enumerate(("qx", "qy", "qz", "qw"))}
    pl.DataFrame({"session": ["drive"] * 10, "stamp_ns": log.stamps, **columns}).write_csv(truth)
    cut = float(np.median(t[:, 0]))

    west = _tool(
        "make_log_training_data.py",
        path,
        "--truth",
        truth,
        "--x-max",
        cut,
        "--out",
        tmp_path / "west",
    )
    assert west.returncode == 0, west.stderr
    assert west.stdout.strip().endswith(
        f"10 keyframes, {(t[:, 0] <= cut).sum()} of them with ground truth"
    )
    east = _tool(
        "make_log_training_data.py",
        path,
        "--truth",
        truth,
        "--x-min",
        cut + 1e-6,
        "--out",
        tmp_path / "east",
    )
    assert east.returncode == 0, east.stderr
    assert east.stdout.strip().endswith(
        f"10 keyframes, {(t[:, 0] > cut).sum()} of them with ground truth"
    )

    again = _tool("make_log_training_data.py", path, "--truth", truth, "--out", tmp_path / "west")
    assert again.returncode == 2
    assert again.stderr.strip().count("\n") == 0 and "exists already" in again.stderr
    assert "Traceback" not in again.stderr
