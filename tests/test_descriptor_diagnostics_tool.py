"""tools/descriptor_diagnostics.py: ceiling share, surface variation, bands, rotation angles."""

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


def test_surface_variation_tells_a_plane_from_scattered_points(tool: ModuleType) -> None:
    rng = np.random.default_rng(1)
    floor = _plane(rng, 20000, 2, -1.7)
    bush = rng.uniform(-1.5, 1.5, (4000, 3)) + np.array([5.0, 5.0, 0.0])
    cloud = np.concatenate([floor, bush]).astype(np.float32)
    v = tool.surface_variation(cloud, np.array([[-5.0, -5.0, -1.7], [5.0, 5.0, 0.0]]))
    assert v[0] < 0.002  # a plane: no spread along its normal
    assert v[1] > 0.2  # a volume of points: about 1/3


def test_banded_splits_rows_into_half_open_bands_closed_at_the_top(tool: ModuleType) -> None:
    values = np.array([0.0, 4.9, 5.0, 9.0, 10.0, 12.0])
    outcomes = np.array([[1, 0.1], [1, 0.2], [0, 3.0], [1, 0.3], [0, 5.0], [1, 0.0]], float)
    rows = tool.banded(values, outcomes, [0.0, 5.0, 10.0])
    assert [(lo, hi) for lo, hi, *_ in rows] == [(0.0, 5.0), (5.0, 10.0)]
    assert rows[0][2:] == (2 / 6, 1.0, pytest.approx(0.15))
    assert rows[1][2] == 3 / 6 and rows[1][3] == pytest.approx(1 / 3)  # 10.0 in the last band
    assert rows[1][4] == 3.0  # median error of 3.0, 0.3, 5.0


def test_turn_deg_is_the_rotation_angle(tool: ModuleType) -> None:
    from scipy.spatial.transform import Rotation

    T = np.eye(4)
    T[:3, :3] = Rotation.from_rotvec(np.radians(70.0) * np.array([0.6, 0.0, 0.8])).as_matrix()
    assert tool.turn_deg(T) == pytest.approx(70.0)
    assert tool.turn_deg(np.eye(4)) == 0.0


def test_sequential_pairs_stay_in_their_session_in_time_order(tool: ModuleType) -> None:
    import polars as pl

    T = np.tile(np.eye(4), (7, 1, 1))
    T[:, 0, 3] = np.arange(7.0)  # sensor k at x = k
    keyframes = pl.DataFrame(
        {
            "session": ["b", "a", "a", "b", "a", "b", "a"],
            "stamp_ns": [30, 40, 10, 10, 20, 20, 30],
            "T_world_sensor": T.reshape(7, 16),
        },
        schema_overrides={"T_world_sensor": pl.Array(pl.Float64, 16)},
    )
    pairs = tool.sequential_pairs(keyframes, 1)
    # session a in time order: rows 2, 4, 6, 1; session b: rows 3, 5, 0
    assert list(zip(pairs["i"], pairs["j"], strict=True)) == [
        (2, 4),
        (4, 6),
        (6, 1),
        (3, 5),
        (5, 0),
    ]
    T_j_i = np.asarray(pairs["T_j_i"].to_list()).reshape(-1, 4, 4)
    np.testing.assert_allclose(T_j_i[0][:3, 3], [2 - 4, 0, 0])  # x_i - x_j in j's frame
    assert tool.sequential_pairs(keyframes, 3).height == 1  # only a: 2 -> 1
