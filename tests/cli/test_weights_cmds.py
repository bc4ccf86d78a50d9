"""``gmld weights progress | export | validate``: a training run's figures and weights."""

from __future__ import annotations

from pathlib import Path

import polars as pl
import pytest

from gmld_logs.cli.main import main


def test_progress_windows_average_the_losses_and_join_the_validation(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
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
    assert main(["weights", "progress", str(tmp_path), "--window", "4"]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert lines[2].startswith("| 4 | 4 | 2.50 |")  # mean of circle 1..4
    assert "| 25.0 |" in lines[2] and lines[2].endswith("| 50.0 |")
    assert lines[3].startswith("| 8 | 4 | 6.50 |") and lines[3].endswith("| - |")


def test_a_directory_without_a_run_is_a_one_line_error(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    for command in (["progress"], ["export", "--out", str(tmp_path / "w.pt")]):
        assert main(["weights", *command[:1], str(tmp_path), *command[1:]]) == 2
        err = capsys.readouterr().err
        assert err.startswith("gmld: error:") and err.count("\n") == 1
        assert "metrics" in err and "gmld train --out" in err
    assert not (tmp_path / "w.pt").exists()
    assert main(["weights", "validate", str(tmp_path / "none.pt")]) == 2
    assert "none.pt: no such weights file" in capsys.readouterr().err


def test_export_writes_the_checkpoint_with_its_card(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    import json

    import torch

    from gmld_logs.model.describer import default_weights, load_weights
    from gmld_logs.training import weights_export

    shipped = torch.load(default_weights(), map_location="cpu", weights_only=False)
    run = tmp_path / "run"
    (run / "metrics").mkdir(parents=True)
    (run / "config.json").write_text(json.dumps(shipped["card"]["config"]))
    checkpoint = run / "step4.pt"
    torch.save(
        {"model": shipped["model"], "model_config": shipped["model_config"], "step": 4}, checkpoint
    )
    rows = [{"step": s, "split": "train", "metric": "seconds", "value": 1.5} for s in range(1, 9)]
    rows += [{"step": 4, "split": "val", "metric": "recall", "value": 0.75}]
    pl.DataFrame(rows).write_parquet(run / "metrics" / "part-00000008.parquet")
    # the reference sample costs a minute; the shipped-weights test measures it
    monkeypatch.setattr(weights_export, "reference_figures", lambda describer: {"recall": 0.5})
    out = tmp_path / "w.pt"
    assert main(["weights", "export", str(run), str(checkpoint), "--out", str(out)]) == 0
    assert f"{out}: " in capsys.readouterr().out
    _, card = load_weights(out)
    assert card["trained_steps"] == 4 and card["training_seconds"] == pytest.approx(6.0)
    assert card["last_validation"] == {"recall": 0.75, "step": 4}
    assert card["reference_sample"] == {"recall": 0.5}
    assert card["config"] == shipped["card"]["config"]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["run", "w.pt"]  # no temporary left
