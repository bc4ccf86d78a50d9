"""Vectorised ``sensor_msgs/PointCloud2`` decoding and encoding over the raw byte buffer.

Any field layout is accepted: float32 or float64 x/y/z, extra fields, padding (``point_step``
larger than the fields), row padding (``row_step`` larger than ``width * point_step``), organized
clouds with NaN/inf where there was no return, and the big-endian flag.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Literal

import numpy as np
from numpy.typing import NDArray

from gmld_logs.io.typestore import ros2_typestore

# sensor_msgs/PointField datatype constants -> numpy type codes.
POINTFIELD_TYPES: dict[int, str] = {
    1: "i1",
    2: "u1",
    3: "i2",
    4: "u2",
    5: "i4",
    6: "u4",
    7: "f4",
    8: "f8",
}
_NUMPY_TO_POINTFIELD = {np.dtype(code).str[1:]: key for key, code in POINTFIELD_TYPES.items()}
INTENSITY_FIELDS = ("intensity", "i", "reflectivity")


class CloudDecodeError(ValueError):
    """One PointCloud2 message cannot be decoded (its layout contradicts its buffer)."""


@dataclass(frozen=True)
class DecodedCloud:
    """Finite points of one cloud, in the cloud's own frame.

    ``xyz`` is ``(N, 3)`` in the message's float type (float32 or float64), ``intensity``
    ``(N,)`` float32 or ``None``; ``n_nonfinite`` counts the dropped NaN/inf points.
    """

    xyz: NDArray[np.floating[Any]]
    intensity: NDArray[np.float32] | None
    n_nonfinite: int


def _field_dtype(datatype: int, count: int, big_endian: bool) -> np.dtype[Any]:
    code = POINTFIELD_TYPES.get(int(datatype))
    if code is None:
        raise CloudDecodeError(f"unknown PointField datatype {datatype}")
    base = np.dtype(code).newbyteorder(">" if big_endian else "<")
    return base if count <= 1 else np.dtype((base, (int(count),)))


def decode_pointcloud2(msg: Any) -> DecodedCloud:
    """Decode a deserialised PointCloud2 (rosbags message object) into finite x/y/z (+ intensity).

    Raises ``CloudDecodeError`` when x, y or z is missing or the buffer is shorter than the layout.
    """
    fields = {f.name: f for f in msg.fields}
    missing = [name for name in ("x", "y", "z") if name not in fields]
    if missing:
        raise CloudDecodeError(f"PointCloud2 has no field {', '.join(missing)}")
    height, width = int(msg.height), int(msg.width)
    point_step, row_step = int(msg.point_step), int(msg.row_step)
    big = bool(msg.is_bigendian)
    n = height * width
    data = np.asarray(msg.data, dtype=np.uint8)
    if n == 0:
        return DecodedCloud(np.zeros((0, 3), np.float32), None, 0)
    if point_step <= 0 or row_step < width * point_step:
        raise CloudDecodeError(
            f"point_step {point_step} / row_step {row_step} do not fit width {width}"
        )
    needed = (height - 1) * row_step + width * point_step
    if data.size < needed:
        raise CloudDecodeError(f"data has {data.size} bytes, layout needs {needed}")

    xyz_dtypes = {fields[k].datatype for k in "xyz"}
    if len(xyz_dtypes) != 1 or next(iter(xyz_dtypes)) not in (7, 8):
        raise CloudDecodeError("x, y, z must share one float type (FLOAT32 or FLOAT64)")
    names, formats, offsets = [], [], []
    wanted = ["x", "y", "z", *[name for name in INTENSITY_FIELDS if name in fields][:1]]
    for name in wanted:
        field = fields[name]
        dt = _field_dtype(field.datatype, 1, big)
        if field.offset + dt.itemsize > point_step:
            raise CloudDecodeError(f"field {name!r} at offset {field.offset} exceeds point_step")
        names.append(name)
        formats.append(dt)
        offsets.append(int(field.offset))
    layout = np.dtype(
        {"names": names, "formats": formats, "offsets": offsets, "itemsize": point_step}
    )
    rows = np.ndarray(
        shape=(height, width), dtype=layout, buffer=data, offset=0, strides=(row_step, point_step)
    ).reshape(-1)

    native = np.dtype(formats[0]).newbyteorder("=")
    xyz = np.empty((n, 3), dtype=native)
    xyz[:, 0] = rows["x"]
    xyz[:, 1] = rows["y"]
    xyz[:, 2] = rows["z"]
    finite = np.isfinite(xyz).all(axis=1)
    n_bad = int(n - np.count_nonzero(finite))
    intensity = None
    if len(names) == 4:
        intensity = rows[names[3]].astype(np.float32)
    if n_bad:
        xyz = xyz[finite]
        intensity = intensity[finite] if intensity is not None else None
    return DecodedCloud(xyz, intensity, n_bad)


def encode_pointcloud2(
    xyz: NDArray[np.floating[Any]],
    *,
    stamp_ns: int,
    frame_id: str,
    intensity: NDArray[np.floating[Any]] | None = None,
    height: int = 1,
    big_endian: bool = False,
    pad_bytes: int = 0,
) -> Any:
    """Build a ``sensor_msgs/msg/PointCloud2`` (rosbags object) from ``(N, 3)`` points.

    The float type of ``xyz`` (float32 or float64) is kept. ``height > 1`` writes an organized
    cloud (``N`` must be divisible by it); ``pad_bytes`` adds unused bytes per point.
    """
    types = ros2_typestore().types
    xyz = np.asarray(xyz)
    if xyz.dtype not in (np.float32, np.float64):
        xyz = xyz.astype(np.float32)
    n = xyz.shape[0]
    if height < 1 or n % height:
        raise ValueError(f"{n} points do not form {height} rows")
    order: Literal[">", "<"] = ">" if big_endian else "<"
    fdt = xyz.dtype.newbyteorder(order)
    names = ["x", "y", "z"]
    formats: list[np.dtype[Any]] = [fdt, fdt, fdt]
    if intensity is not None:
        names.append("intensity")
        formats.append(np.dtype(np.float32).newbyteorder(order))
    offsets = list(np.cumsum([0] + [f.itemsize for f in formats])[:-1])
    point_step = int(sum(f.itemsize for f in formats)) + pad_bytes
    layout = np.dtype(
        {"names": names, "formats": formats, "offsets": offsets, "itemsize": point_step}
    )
    buf = np.zeros(n, dtype=layout)
    buf["x"], buf["y"], buf["z"] = xyz[:, 0], xyz[:, 1], xyz[:, 2]
    if intensity is not None:
        buf["intensity"] = intensity
    pf = types["sensor_msgs/msg/PointField"]
    fields = [
        pf(name=name, offset=int(off), datatype=_NUMPY_TO_POINTFIELD[np.dtype(f).str[1:]], count=1)
        for name, off, f in zip(names, offsets, formats, strict=True)
    ]
    width = n // height
    return types["sensor_msgs/msg/PointCloud2"](
        header=make_header(stamp_ns, frame_id),
        height=height,
        width=width,
        fields=fields,
        is_bigendian=big_endian,
        point_step=point_step,
        row_step=point_step * width,
        data=buf.view(np.uint8).reshape(-1),
        is_dense=bool(np.isfinite(xyz).all()),
    )


def make_header(stamp_ns: int, frame_id: str) -> Any:
    """A ``std_msgs/msg/Header`` with the stamp split into seconds and nanoseconds."""
    types = ros2_typestore().types
    sec, nanosec = divmod(int(stamp_ns), 1_000_000_000)
    return types["std_msgs/msg/Header"](
        stamp=types["builtin_interfaces/msg/Time"](sec=sec, nanosec=nanosec), frame_id=frame_id
    )


def header_stamp_ns(msg: Any) -> int:
    """The header stamp of a stamped message in integer nanoseconds."""
    return int(msg.header.stamp.sec) * 1_000_000_000 + int(msg.header.stamp.nanosec)
