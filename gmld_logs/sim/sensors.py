"""Spinning LiDAR sensor models: beam elevations, azimuth resolution, range limits and noise.

Sensor frame: x forward, y left, z up. Column ``j`` of a scan points at azimuth ``2*pi*j/columns``
(counter-clockwise from +x); beam ``i`` has elevation ``elevations_deg[i]`` (beam 0 is the highest).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from functools import lru_cache

import numpy as np
from numpy.typing import NDArray

__all__ = [
    "SENSORS",
    "LidarSensor",
    "hdl64",
    "os0_64",
    "os0_128",
    "os1_64",
    "ray_directions",
    "vlp16",
]


@dataclass(frozen=True)
class LidarSensor:
    """A spinning multi-beam LiDAR; all angles in degrees, ranges in metres."""

    name: str
    elevations_deg: tuple[float, ...]
    columns: int
    min_range: float
    max_range: float
    range_sigma: float
    dropout: float
    rate_hz: float = 10.0

    @property
    def beams(self) -> int:
        """Number of beams (rows of an organised scan)."""
        return len(self.elevations_deg)

    @property
    def vertical_fov_deg(self) -> float:
        """Span from the lowest to the highest beam."""
        return max(self.elevations_deg) - min(self.elevations_deg)

    @property
    def azimuth_step_deg(self) -> float:
        """Horizontal angle between two columns."""
        return 360.0 / self.columns

    def with_columns(self, columns: int) -> LidarSensor:
        """The same sensor run at another horizontal resolution (e.g. an OS1 in 2048 mode)."""
        return dataclasses.replace(self, columns=columns)


def _linspace(start: float, stop: float, num: int) -> tuple[float, ...]:
    return tuple(float(v) for v in np.linspace(start, stop, num))


hdl64 = LidarSensor(
    name="hdl64",
    # Upper block of 32 lasers spaced ~1/3 deg, lower block of 32 spaced ~1/2 deg (HDL-64E S2).
    elevations_deg=_linspace(2.0, -8.33, 32) + _linspace(-8.83, -24.9, 32),
    columns=2083,
    min_range=0.9,
    max_range=120.0,
    range_sigma=0.02,
    dropout=0.02,
)

os1_64 = LidarSensor(
    name="os1_64",
    elevations_deg=_linspace(16.6, -16.6, 64),
    columns=1024,
    min_range=0.3,
    max_range=120.0,
    range_sigma=0.03,
    dropout=0.02,
)

# Wide vertical field of view (90 deg, an OS0-128 class sensor): sees walls and canopies up close,
# as a hand-held or walking-robot scanner in a courtyard does (the real BALM scans span +-46 deg).
os0_128 = LidarSensor(
    name="os0_128",
    elevations_deg=_linspace(45.0, -45.0, 128),
    columns=1024,
    min_range=0.3,
    max_range=75.0,
    range_sigma=0.03,
    dropout=0.02,
)

# The same field with half the beams (an OS0-64 class sensor, 1.43 deg apart): the real BALM
# scans taken standing show rings 1.5 deg apart (tools/scan_rings.py).
os0_64 = dataclasses.replace(os0_128, name="os0_64", elevations_deg=_linspace(45.0, -45.0, 64))

vlp16 = LidarSensor(
    name="vlp16",
    elevations_deg=_linspace(15.0, -15.0, 16),
    columns=1800,
    min_range=0.5,
    max_range=100.0,
    range_sigma=0.03,
    dropout=0.01,
)

SENSORS: dict[str, LidarSensor] = {
    "hdl64": hdl64,
    "os0_64": os0_64,
    "os0_128": os0_128,
    "os1_64": os1_64,
    "vlp16": vlp16,
}


@lru_cache(maxsize=16)
def ray_directions(sensor: LidarSensor) -> NDArray[np.float32]:
    """Unit ray directions in the sensor frame, shape (beams, columns, 3), read-only."""
    elev = np.deg2rad(np.asarray(sensor.elevations_deg, dtype=np.float64))[:, None]
    azim = (2.0 * np.pi / sensor.columns) * np.arange(sensor.columns, dtype=np.float64)[None, :]
    dirs = np.stack(
        np.broadcast_arrays(
            np.cos(elev) * np.cos(azim), np.cos(elev) * np.sin(azim), np.sin(elev) + 0.0 * azim
        ),
        axis=-1,
    ).astype(np.float32)
    dirs.setflags(write=False)
    return dirs
