"""tools/scan_rings.py: the beams of a spinning sensor show as rings in the elevation angles."""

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
    return importlib.import_module("scan_rings")


def _cones(elevations_deg: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Points on one cone per beam, at ranges of 5-40 m, with 2 cm of range noise."""
    el = np.radians(np.repeat(elevations_deg, 400))
    az = rng.uniform(-np.pi, np.pi, len(el))
    r = rng.uniform(5.0, 40.0, len(el)) + rng.normal(0, 0.02, len(el))
    return (
        np.column_stack([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)]) * r[:, None]
    )


def test_rings_count_the_beams_and_their_spacing(tool: ModuleType) -> None:
    beams = np.linspace(-45.0, 45.0, 64)  # 1.43 deg apart
    cloud = _cones(beams, np.random.default_rng(0))
    counts, centres = tool.elevation_histogram([cloud], 12.0, 30.0)
    found = tool.rings(counts, centres)
    assert len(found) == 64
    assert np.median(np.diff(found)) == pytest.approx(90.0 / 63, abs=0.1)


def test_scattered_elevations_show_no_regular_rings(tool: ModuleType) -> None:
    rng = np.random.default_rng(1)
    cloud = _cones(rng.uniform(-45.0, 45.0, 5000), rng)  # a beam per point: no rings
    counts, centres = tool.elevation_histogram([cloud], 12.0, 30.0)
    found = tool.rings(counts, centres)
    assert not (60 <= len(found) <= 70 and abs(np.median(np.diff(found)) - 1.43) < 0.1)
