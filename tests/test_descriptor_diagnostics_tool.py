"""tools/descriptor_diagnostics.py: the ceiling share counts overhead horizontal surfaces only."""

from __future__ import annotations

import importlib
from pathlib import Path
from types import ModuleType

import numpy as np
import pytest

TOOLS = Path(__file__).resolve().parents[1] / "tools"


@pytest.fixture
def tool(monkeypatch: pytest.MonkeyPatch) -> ModuleType:
    monkeypatch.syspath_prepend(str(TOOLS))
    return importlib.import_module("descriptor_diagnostics")


def _plane(rng: np.random.Generator, n: int, fixed_axis: int, value: float) -> np.ndarray:
    pts = rng.uniform(-10.0, 10.0, (n, 3))
    pts[:, fixed_axis] = value
    return pts


def test_ceiling_share_counts_overhead_horizontal_surfaces(tool: ModuleType) -> None:
    rng = np.random.default_rng(0)
    floor = _plane(rng, 6000, 2, -1.7)
    ceiling = _plane(rng, 6000, 2, 3.0)
    wall = _plane(rng, 6000, 0, 6.0)  # vertical: never a ceiling, even above the sensor
    wall[:, 2] = np.abs(wall[:, 2]) * 0.5 - 1.7

    def share(*parts: np.ndarray) -> float:
        return float(tool.ceiling_share(np.concatenate(parts).astype(np.float32), 40.0))

    assert share(floor) == 0.0
    assert share(floor, wall) == 0.0
    assert 0.3 < share(floor, ceiling) < 0.7
    assert share(floor, ceiling) > share(floor, ceiling, wall) > 0.1
