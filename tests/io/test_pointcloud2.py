"""PointCloud2 decoding over layouts that real drivers publish."""

from __future__ import annotations

import numpy as np
import pytest

from gmld_logs.io.pointcloud2 import (
    CloudDecodeError,
    decode_pointcloud2,
    encode_pointcloud2,
    header_stamp_ns,
)
from gmld_logs.io.typestore import ros2_typestore

TYPES = ros2_typestore().types
RNG = np.random.default_rng(7)


def _cloud(
    layout: np.dtype,
    values: np.ndarray,
    height: int,
    width: int,
    row_pad: int,
    big: bool,
    names_types: list[tuple[str, int]],
) -> object:
    """A PointCloud2 built by hand from a structured array, with optional row padding."""
    rows = values.reshape(height, width).view(np.uint8).reshape(height, -1)
    padded = np.zeros((height, rows.shape[1] + row_pad), np.uint8)
    padded[:, : rows.shape[1]] = rows
    fields = [
        TYPES["sensor_msgs/msg/PointField"](name=n, offset=layout.fields[n][1], datatype=t, count=1)
        for n, t in names_types
    ]
    header = TYPES["std_msgs/msg/Header"](
        stamp=TYPES["builtin_interfaces/msg/Time"](sec=3, nanosec=5), frame_id="lidar"
    )
    return TYPES["sensor_msgs/msg/PointCloud2"](
        header=header,
        height=height,
        width=width,
        fields=fields,
        is_bigendian=big,
        point_step=layout.itemsize,
        row_step=padded.shape[1],
        data=padded.reshape(-1),
        is_dense=False,
    )


@pytest.mark.parametrize("big", [False, True])
@pytest.mark.parametrize("ftype", [np.float32, np.float64])
def test_organized_cloud_with_padding_extra_fields_and_nan(big: bool, ftype: type) -> None:
    order = ">" if big else "<"
    f = np.dtype(ftype).newbyteorder(order)
    # ring first, intensity in the middle, x/y/z not at offset 0, 3 bytes padding per point
    layout = np.dtype(
        {
            "names": ["ring", "x", "y", "z", "intensity"],
            "formats": [
                np.dtype("u2").newbyteorder(order),
                f,
                f,
                f,
                np.dtype("f4").newbyteorder(order),
            ],
            "offsets": [0, 4, 4 + f.itemsize, 4 + 2 * f.itemsize, 4 + 3 * f.itemsize],
            "itemsize": 4 + 3 * f.itemsize + 4 + 3,
        }
    )
    height, width = 4, 50
    values = np.zeros(height * width, layout)
    xyz = RNG.normal(size=(height * width, 3)) * 20
    for i, k in enumerate("xyz"):
        values[k] = xyz[:, i]
    values["intensity"] = np.arange(height * width)
    values["ring"] = np.repeat(np.arange(height), width)
    no_return = RNG.random(height * width) < 0.2
    values["x"][no_return] = np.nan
    values["z"][np.flatnonzero(~no_return)[:3]] = np.inf
    bad = no_return | np.isinf(values["z"])
    pf = 7 if ftype is np.float32 else 8
    msg = _cloud(
        layout,
        values,
        height,
        width,
        row_pad=13,
        big=big,
        names_types=[("ring", 4), ("x", pf), ("y", pf), ("z", pf), ("intensity", 7)],
    )
    cloud = decode_pointcloud2(msg)
    assert cloud.n_nonfinite == int(bad.sum())
    assert cloud.xyz.dtype == np.dtype(ftype)
    np.testing.assert_allclose(cloud.xyz, xyz[~bad].astype(ftype))
    assert cloud.intensity is not None
    np.testing.assert_array_equal(cloud.intensity, np.arange(height * width)[~bad])
    assert header_stamp_ns(msg) == 3_000_000_005


def test_encode_decode_round_trip_keeps_points_and_order() -> None:
    xyz = RNG.normal(size=(1200, 3)).astype(np.float32)
    msg = encode_pointcloud2(
        xyz,
        stamp_ns=1,
        frame_id="a",
        intensity=np.ones(1200),
        height=8,
        big_endian=True,
        pad_bytes=5,
    )
    cloud = decode_pointcloud2(msg)
    np.testing.assert_array_equal(cloud.xyz, xyz)
    assert msg.point_step == 21


def test_empty_cloud_decodes_to_no_points() -> None:
    msg = encode_pointcloud2(np.zeros((0, 3), np.float32), stamp_ns=1, frame_id="a")
    cloud = decode_pointcloud2(msg)
    assert cloud.xyz.shape == (0, 3)
    assert cloud.n_nonfinite == 0


def test_cloud_without_z_is_an_error() -> None:
    msg = encode_pointcloud2(np.ones((4, 3), np.float32), stamp_ns=1, frame_id="a")
    msg.fields = msg.fields[:2]
    with pytest.raises(CloudDecodeError, match="no field z"):
        decode_pointcloud2(msg)


def test_short_buffer_is_an_error() -> None:
    msg = encode_pointcloud2(np.ones((10, 3), np.float32), stamp_ns=1, frame_id="a")
    msg.data = msg.data[:-1]
    with pytest.raises(CloudDecodeError, match="layout needs"):
        decode_pointcloud2(msg)


def test_field_beyond_point_step_is_an_error() -> None:
    msg = encode_pointcloud2(np.ones((10, 3), np.float32), stamp_ns=1, frame_id="a")
    msg.fields[2].offset = 10
    with pytest.raises(CloudDecodeError, match="exceeds point_step"):
        decode_pointcloud2(msg)
