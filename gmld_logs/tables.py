"""Arrow schemas of the work-directory tables, built from ``schemas/tables.yaml``, and their I/O."""

from __future__ import annotations

import os
import re
from collections.abc import Iterator
from contextlib import contextmanager
from functools import cache
from importlib.resources import files
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import yaml
from numpy.typing import NDArray

from gmld_logs.errors import OutputError, SchemaError

_SCALARS = {
    "string": pa.string(),
    "bool": pa.bool_(),
    "int32": pa.int32(),
    "int64": pa.int64(),
    "float32": pa.float32(),
    "float64": pa.float64(),
}
PARQUET_COMPRESSION = "lz4"


def parse_type(text: str) -> pa.DataType:
    """``list<float32[3]>`` and friends -> an Arrow type."""
    text = text.strip()
    if text.startswith("list<") and text.endswith(">"):
        return pa.list_(parse_type(text[5:-1]))
    if m := re.fullmatch(r"(\w+)\[(\d+)\]", text):
        return pa.list_(parse_type(m.group(1)), int(m.group(2)))
    if text in _SCALARS:
        return _SCALARS[text]
    raise SchemaError(f"schemas/tables.yaml: unknown column type {text!r}")


@cache
def table_definitions() -> dict[str, Any]:
    """The parsed ``tables.yaml`` (version and tables)."""
    text = (files("gmld_logs.schemas") / "tables.yaml").read_text()
    return dict(yaml.safe_load(text))


def schema_version() -> int:
    """Version of the table schemas."""
    return int(table_definitions()["version"])


@cache
def table_schema(name: str) -> pa.Schema:
    """Arrow schema of table ``name``, with the schema version in its metadata."""
    table = table_definitions()["tables"][name]
    fields = [
        pa.field(c["name"], parse_type(c["type"]), nullable=bool(c.get("nullable", False)))
        for c in table["columns"]
    ]
    meta = {"gmld.table": name, "gmld.schema_version": str(schema_version())}
    return pa.schema(fields, metadata=meta)


def transforms_column(T: NDArray[np.float64]) -> pa.FixedSizeListArray:
    """``(N, 4, 4)`` -> a ``float64[16]`` column, zero-copy."""
    flat = np.ascontiguousarray(T, dtype=np.float64).reshape(-1)
    return pa.FixedSizeListArray.from_arrays(pa.array(flat), 16)


def matrices_from_column(column: Any, size: int = 4) -> NDArray[np.float64]:
    """A ``float64[size*size]`` column (Arrow or polars) -> ``(N, size, size)``."""
    arr = column.combine_chunks() if isinstance(column, pa.ChunkedArray) else column
    if isinstance(arr, pa.Array):
        values = arr.flatten().to_numpy(zero_copy_only=False)
    else:
        values = np.asarray(column.to_list(), dtype=np.float64)
    return np.asarray(values, dtype=np.float64).reshape(-1, size, size)


def points_column(clouds: list[NDArray[np.float32]]) -> pa.ListArray:
    """List of ``(n_i, 3)`` float32 arrays -> a ``list<float32[3]>`` column."""
    counts = np.array([len(c) for c in clouds], dtype=np.int64)
    offsets = np.concatenate([[0], np.cumsum(counts)]).astype(np.int32)
    flat = np.concatenate([c.reshape(-1) for c in clouds]) if clouds else np.zeros(0, np.float32)
    xyz = pa.FixedSizeListArray.from_arrays(pa.array(flat.astype(np.float32, copy=False)), 3)
    return pa.ListArray.from_arrays(pa.array(offsets), xyz)


def points_of(row_points: Any) -> NDArray[np.float32]:
    """One ``points`` cell (Arrow list scalar) -> ``(n, 3)`` float32."""
    return np.asarray(row_points.values.flatten().to_numpy(), dtype=np.float32).reshape(-1, 3)


def check_table(name: str, table: pa.Table) -> pa.Table:
    """Cast ``table`` to the schema of ``name``; ``SchemaError`` when columns differ."""
    schema = table_schema(name)
    if table.schema.names != schema.names:
        raise SchemaError(f"table {name}: columns {table.schema.names} != schema {schema.names}")
    return table.cast(schema)


@contextmanager
def atomic_path(path: Path) -> Iterator[Path]:
    """Yield a temporary sibling of ``path``; rename it onto ``path`` only on success."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    try:
        yield tmp
        tmp.replace(path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


def writer_options(name: str) -> dict[str, Any]:
    """Parquet options: dictionaries for strings, statistics for scalars only (points are noise)."""
    schema = table_schema(name)
    strings = [f.name for f in schema if pa.types.is_string(f.type)]
    scalars = [f.name for f in schema if not pa.types.is_nested(f.type)]
    return {
        "compression": PARQUET_COMPRESSION,
        "use_dictionary": strings,
        "write_statistics": scalars,
    }


class TableWriter:
    """Streams row groups of one table to Parquet, atomically (temp file, then rename)."""

    def __init__(self, name: str, path: Path) -> None:
        self.name = name
        self.path = path
        self._ctx = atomic_path(path)
        self._tmp = self._ctx.__enter__()
        try:
            self._writer = pq.ParquetWriter(self._tmp, table_schema(name), **writer_options(name))
        except OSError as err:
            self._ctx.__exit__(type(err), err, None)
            raise OutputError(f"{path}: cannot write ({err}); check the output directory") from err

    def write(self, table: pa.Table, row_group_size: int | None = None) -> None:
        """Append a batch of rows (in row groups of ``row_group_size`` rows; None: one group)."""
        self._writer.write_table(check_table(self.name, table), row_group_size=row_group_size)

    def close(self, ok: bool = True) -> None:
        """Finish: rename into place when ``ok``, else discard the temporary file."""
        self._writer.close()
        if ok:
            self._ctx.__exit__(None, None, None)
        else:
            err = RuntimeError("aborted")
            self._ctx.__exit__(RuntimeError, err, None)


def write_table(name: str, table: pa.Table, path: Path) -> None:
    """Write a whole table atomically."""
    writer = TableWriter(name, path)
    try:
        writer.write(table)
    except BaseException:
        writer.close(ok=False)
        raise
    writer.close()


def read_table(name: str, path: Path) -> pa.Table:
    """Read a table and check it against its schema (``SchemaError`` naming the file)."""
    try:
        table = pq.read_table(path)
    except (OSError, pa.ArrowInvalid) as err:
        raise SchemaError(f"{path}: cannot read Parquet ({err})") from err
    try:
        return check_table(name, table)
    except SchemaError as err:
        raise SchemaError(f"{path}: {err}") from err
