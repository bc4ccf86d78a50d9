"""``gmld merge`` end to end on small simulated sessions (FPFH on grid keypoints, no model)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import polars as pl
import pytest

from gmld_logs.cli.main import main
from gmld_logs.cli.merge_cmd import load_merge_config
from gmld_logs.errors import ConfigError
from gmld_logs.sim.simulate import SimulateOptions, simulate
from gmld_logs.stages.fpfh import FpfhDescriber
from gmld_logs.stages.merge import run_merge
from gmld_logs.stages.verify import REASONS

ROOT = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="module")
def logs(tmp_path_factory: pytest.TempPathFactory) -> list[Path]:
    root = tmp_path_factory.mktemp("merge-sim")
    outs = simulate(
        SimulateOptions(
            trajectory="procedural",
            procedural_length_m=300,
            sessions=3,
            max_keyframes=8,
            keyframe_spacing_m=4.0,
            sensor="vlp16",
            seed=3,
            workers=1,
        ),
        root / "sim",
    )
    return [o.log for o in outs]


def _config(**verify: object) -> object:
    cfg = load_merge_config(ROOT / "pipelines" / "merge.yaml", {"describe": {"method": "fpfh"}})
    return cfg.model_copy(update={"verify": cfg.verify.model_copy(update=verify)})


def test_merge_writes_every_output_and_reuses_work(logs: list[Path], tmp_path: Path) -> None:
    out = tmp_path / "out"
    cfg = _config()
    first = run_merge(logs[:2], out, cfg, describer=FpfhDescriber())  # type: ignore[arg-type]
    for name in (
        "merged.mcap",
        "merged_poses.parquet",
        "loop_closures.parquet",
        "candidates.parquet",
        "verification.parquet",
        "metrics.parquet",
        "merged.g2o",
        "report.png",
        "config.json",
    ):
        assert (out / name).is_file(), name
    poses = pl.read_parquet(out / "merged_poses.parquet")
    assert poses.height == sum(first.keyframes.values())
    assert set(poses["session"]) == set(first.sessions)
    q = poses.select("qx", "qy", "qz", "qw").to_numpy()
    np.testing.assert_allclose(np.linalg.norm(q, axis=1), 1.0, atol=1e-9)
    metrics = pl.read_parquet(out / "metrics.parquet")
    stages = set(metrics.filter(pl.col("metric") == "seconds")["stage"])
    assert {"ingest", "describe", "candidates", "verify", "optimize", "export"} <= stages
    phases = metrics.filter(pl.col("metric").str.starts_with("seconds/"))
    assert {"seconds/load", "seconds/optimize", "seconds/scan_matching"} <= set(phases["metric"])
    assert (phases["stage"] == "optimize").all()
    assert (
        phases["value"].sum()
        <= metrics.filter((pl.col("stage") == "optimize") & (pl.col("metric") == "seconds"))[
            "value"
        ].sum()
    )
    verification = pl.read_parquet(out / "verification.parquet")
    assert verification.height == first.candidates
    assert set(verification["reason"]) <= set(REASONS)
    assert "hypothesis" in verification.columns
    assert json.loads((out / "config.json").read_text())["merge"]["describe"]["method"] == "fpfh"
    # one more session: the first pair's work is reused, only pairs with the new one computed
    second = run_merge(logs, out, cfg, describer=FpfhDescriber())  # type: ignore[arg-type]
    assert sorted(second.reused["ingest"]) == sorted(first.sessions)
    assert sorted(second.reused["describe"]) == sorted(first.sessions)
    a, b = sorted(first.sessions)
    assert f"{a}+{b}" in second.reused["candidates"]
    assert pl.read_parquet(out / "merged_poses.parquet").height == sum(second.keyframes.values())


def test_yaw_hypotheses_describe_every_keyframe_at_each_heading(
    logs: list[Path], tmp_path: Path
) -> None:
    from gmld_logs.stages.describe import descriptors_path, read_descriptions
    from gmld_logs.stages.yaw_search import turned_method

    out = tmp_path / "out"
    summary = run_merge(logs[:2], out, _config(yaw_hypotheses=3), describer=FpfhDescriber())  # type: ignore[arg-type]
    metrics = pl.read_parquet(out / "metrics.parquet")
    turned = metrics.filter(pl.col("metric") == "described_turned")
    assert dict(zip(turned["session"], turned["value"], strict=True)) == {
        s: 2.0 * n for s, n in summary.keyframes.items()
    }
    for s, n in summary.keyframes.items():
        for h in (1, 2):
            rows = read_descriptions(descriptors_path(out / "work", s, turned_method("fpfh", h, 3)))
            assert [k for k, _ in rows] == list(range(n))
    assert pl.read_parquet(out / "verification.parquet").height == summary.candidates


def test_unconnected_session_is_reported_and_kept_in_its_frame(
    logs: list[Path], tmp_path: Path
) -> None:
    # a GICP error no registration can reach: nothing is accepted, nothing is forced in
    cfg = _config(max_gicp_error=1e-9)
    summary = run_merge(logs[:2], tmp_path / "out", cfg, describer=FpfhDescriber())  # type: ignore[arg-type]
    assert summary.accepted == 0
    assert len(summary.connected) == 1 and len(summary.unconnected) == 1
    poses = pl.read_parquet(tmp_path / "out" / "merged_poses.parquet")
    lost = poses.filter(pl.col("session") == summary.unconnected[0])
    assert not lost["connected"].any()


def test_cli_merge_bad_input_is_one_line(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    code = main(["merge", str(tmp_path / "missing.mcap"), "-o", str(tmp_path / "out")])
    err = capsys.readouterr().err
    assert code == 2
    assert "missing.mcap" in err and len(err.strip().splitlines()) == 1
    bad = tmp_path / "bad.yaml"
    bad.write_text("merge:\n  verify:\n    min_inliers: 3\n")
    with pytest.raises(ConfigError, match="min_inliers"):
        load_merge_config(bad, {})


def test_same_session_names_are_refused(logs: list[Path], tmp_path: Path) -> None:
    other = tmp_path / "elsewhere"
    other.mkdir()
    twin = other / logs[0].name
    twin.symlink_to(logs[0])
    with pytest.raises(ConfigError, match="rename one of the logs"):
        run_merge([logs[0], twin], tmp_path / "out", _config())  # type: ignore[arg-type]


def test_describe_workers_need_the_configured_describer(logs: list[Path], tmp_path: Path) -> None:
    cfg = _config()
    cfg = cfg.model_copy(update={"describe": cfg.describe.model_copy(update={"workers": 2})})  # type: ignore[attr-defined]
    with pytest.raises(ConfigError, match="workers"):
        run_merge(logs[:2], tmp_path / "out", cfg, describer=FpfhDescriber())  # type: ignore[arg-type]


def test_yaw_average_builds_an_averaging_describer_for_the_learned_model_only() -> None:
    from gmld_logs.stages.engine import describer_spec, make_describer
    from gmld_logs.stages.yaw_search import YawAveragedDescriber

    cfg = load_merge_config(ROOT / "pipelines" / "merge.yaml", {"describe": {"yaw_average": 3}})
    assert describer_spec(cfg).yaw_average == 3  # the describe workers build the same
    built = make_describer(cfg)
    assert isinstance(built, YawAveragedDescriber) and built.count == 3
    assert built.method == "gmld"
    with pytest.raises(ConfigError, match="yaw_average"):
        load_merge_config(
            ROOT / "pipelines" / "merge.yaml", {"describe": {"method": "fpfh", "yaw_average": 2}}
        )
