"""``gmld dataset logs | sim`` make data roots; ``gmld eval registration`` reads them."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import polars as pl
import pytest

from gmld_logs.cli.main import main
from gmld_logs.geometry.se3 import to_translation_quaternion
from tests.ingest.synthetic_logs import log_path, odom_log


@pytest.fixture(scope="module")
def drive(tmp_path_factory: pytest.TempPathFactory) -> tuple[list[Path], Path, np.ndarray]:
    """The same generated log under two session names, its truth CSV and sensor positions."""
    tmp = tmp_path_factory.mktemp("drive")
    log = odom_log(np.random.default_rng(7), n=10, points=400)
    paths = [log.builder.write(log_path(tmp, "mcap", name), "mcap") for name in ("a", "b")]
    t, q = to_translation_quaternion(log.T_odom_lidar)
    columns = {k: np.tile(t[:, i], 2) for i, k in enumerate("xyz")}
    columns |= {k: np.tile(q[:, i], 2) for i, k in enumerate(("qx", "qy", "qz", "qw"))}
    stamps = np.tile(log.stamps, 2)
    truth = tmp / "truth.csv"
    pl.DataFrame({"session": ["a"] * 10 + ["b"] * 10, "stamp_ns": stamps, **columns}).write_csv(
        truth
    )
    return paths, truth, t


def test_two_regions_of_one_log(
    drive: tuple[list[Path], Path, np.ndarray],
    tmp_path: Path,
    capsys: pytest.CaptureFixture[str],
) -> None:
    (path, _), truth, t = drive
    cut = float(np.median(t[:, 0]))
    west, east = tmp_path / "west", tmp_path / "east"
    args = ["dataset", "logs", str(path), "--truth", str(truth)]
    assert main([*args, "--x-max", str(cut), "--out", str(west)]) == 0
    assert (
        capsys.readouterr()
        .out.strip()
        .endswith(f"10 keyframes, {(t[:, 0] <= cut).sum()} of them with ground truth")
    )
    assert main([*args, "--x-min", str(cut + 1e-6), "--out", str(east)]) == 0
    assert (
        capsys.readouterr()
        .out.strip()
        .endswith(f"10 keyframes, {(t[:, 0] > cut).sum()} of them with ground truth")
    )
    assert main([*args, "--out", str(west)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "exists already" in err
    assert main([*args, "--truth-sessions", "a", "--out", str(tmp_path / "x")]) == 2
    assert "NAME_IN_FILE=LOG_SESSION" in capsys.readouterr().err


def test_registration_reads_a_root_of_two_sessions(
    drive: tuple[list[Path], Path, np.ndarray],
    tmp_path: Path,
    capsys: pytest.CaptureFixture[str],
) -> None:
    paths, truth, _ = drive
    root = tmp_path / "root"
    assert (
        main(["dataset", "logs", *map(str, paths), "--truth", str(truth), "--out", str(root)]) == 0
    )
    pairs_out = tmp_path / "pairs.parquet"
    code = main(
        ["eval", "registration", str(root), "--methods", "fpfh", "--balm", "none", "--real",
         "none", "--max-pairs", "3", "--pairs-out", str(pairs_out)]
    )  # fmt: skip
    out = capsys.readouterr().out
    assert code == 0, out
    rows = [line for line in out.splitlines() if line.startswith(f"| {root.name} |")]
    assert [r.split(" | ")[1:4] for r in rows] == [
        ["fpfh", "svd", "3"],
        ["fpfh", "svd+clique", "3"],
    ]
    table = pl.read_parquet(pairs_out)
    assert table.height == 6 and set(table["data"]) == {root.name}
    assert set(zip(table["session_i"], table["session_j"], strict=True)) == {("a", "b")}
    assert (table["distance_m"] < 5.0).all()
    assert main(["eval", "registration", str(root), "--methods", "sift"]) == 2
    assert "--methods sift: choose among gmld, fpfh" in capsys.readouterr().err


def test_sim_makes_a_root_per_world_of_the_split(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    args = ["dataset", "sim", "--out", str(tmp_path), "--split", "tiny", "--length", "150"]
    args += ["--sessions", "1", "--max-keyframes", "2", "--sensor", "vlp16", "--workers", "1"]
    assert main(args) == 0
    root = tmp_path / "urban-201-vlp16"
    assert capsys.readouterr().out.startswith(f"{root}: 2 keyframes in ")
    assert sorted(p.name for p in (root / "work" / "keyframes").iterdir()) == ["session_0.parquet"]
    assert (root / "sim" / "ground_truth" / "ground_truth.parquet").is_file()
    assert main(args) == 0
    assert capsys.readouterr().out.strip() == f"{root}: done already"
    assert main([*args[:4], "--split", "huge"]) == 2
    assert "--split huge: choose among train, val" in capsys.readouterr().err
