"""tools/training_progress.py: a run's loss means per window and its validation figures."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import polars as pl

TOOL = Path(__file__).resolve().parents[1] / "tools" / "training_progress.py"


def _run(run: Path, *args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, str(TOOL), str(run), *args], check=False, capture_output=True, text=True
    )


def test_windows_average_the_losses_and_join_the_validation(tmp_path: Path) -> None:
    rows = []
    for step in range(1, 9):
        for metric, value in (("circle", float(step)), ("transformation", 0.0), ("chamfer", 1.0)):
            rows.append({"step": step, "split": "train", "metric": metric, "value": value})
        rows.append({"step": step, "split": "train", "metric": "seconds", "value": 2.0})
    rows += [
        {"step": 4, "split": "val", "metric": "recall", "value": 0.25},
        {"step": 4, "split": "val", "metric": "inlier_ratio", "value": 0.5},
    ]
    (tmp_path / "metrics").mkdir()
    pl.DataFrame(rows).write_parquet(tmp_path / "metrics" / "part-00000008.parquet")
    out = _run(tmp_path, "--window", "4")
    assert out.returncode == 0, out.stderr
    lines = out.stdout.splitlines()
    assert lines[2].startswith("| 4 | 4 | 2.50 |")  # mean of circle 1..4
    assert "| 25.0 |" in lines[2] and lines[2].endswith("| 50.0 |")
    assert lines[3].startswith("| 8 | 4 | 6.50 |") and lines[3].endswith("| - |")


def test_a_directory_without_metrics_is_a_one_line_error(tmp_path: Path) -> None:
    out = _run(tmp_path)
    assert out.returncode != 0
    assert out.stderr.strip().startswith("error:") and "metrics" in out.stderr
    assert "Traceback" not in out.stderr
