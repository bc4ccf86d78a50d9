"""The tools/ scripts that other files still name run their gmld command."""

from __future__ import annotations

import runpy
import sys
from pathlib import Path

import pytest

TOOLS = Path(__file__).resolve().parents[2] / "tools"


def _run(monkeypatch: pytest.MonkeyPatch, script: str, *args: str) -> int:
    monkeypatch.setattr(sys, "argv", [script, *args])
    with pytest.raises(SystemExit) as done:
        runpy.run_path(str(TOOLS / script), run_name="__main__")
    return int(done.value.code or 0)


@pytest.mark.parametrize(
    ("script", "command"),
    [
        ("make_training_data.py", "gmld dataset sim"),
        ("make_log_training_data.py", "gmld dataset logs"),
        ("export_weights.py", "gmld weights export"),
        ("calibrate_scan_context.py", "gmld calibrate"),
    ],
)
def test_wrapper_is_its_command(
    script: str, command: str, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    assert _run(monkeypatch, script, "--help") == 0
    assert f"Usage: {command} " in capsys.readouterr().out


def test_former_list_options_become_arguments(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    a, b = str(tmp_path / "a.pt"), str(tmp_path / "b.pt")
    assert _run(monkeypatch, "export_weights.py", str(tmp_path), "--checkpoint", a, b) == 2
    assert "gmld train --out" in capsys.readouterr().err  # the run is checked, not the option
    args = ("--data", str(tmp_path), "--worlds", "w1", "w2")
    assert _run(monkeypatch, "calibrate_scan_context.py", *args) == 2
    assert f"{tmp_path / 'w1'}: no work/keyframes" in capsys.readouterr().err
