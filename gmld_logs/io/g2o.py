"""Read and write 3-D pose graphs in the g2o text format (``VERTEX_SE3:QUAT``/``EDGE_SE3:QUAT``).

Supported lines::

    VERTEX_SE3:QUAT id x y z qx qy qz qw
    EDGE_SE3:QUAT   i j x y z qx qy qz qw  <21 information values>
    FIX id [id ...]

Blank lines and lines starting with ``#`` are skipped; any other tag is refused.

Information convention. g2o stores the upper triangle (row-major, 21 values) of the 6x6
information matrix over the perturbation ``(x, y, z, qx, qy, qz)``, where ``q_xyz`` is the vector
part of the unit quaternion. This project stores information over ``[tx, ty, tz, rx, ry, rz]``
with ``r`` the rotation vector (ROS covariance order). For small rotations ``q_xyz ≈ r / 2``, so
with ``J = diag(1, 1, 1, 0.5, 0.5, 0.5)`` (``δq = J δr``)::

    info_r = Jᵀ info_q J        (reading)
    info_q = J⁻ᵀ info_r J⁻¹     (writing, J⁻¹ = diag(1, 1, 1, 2, 2, 2))

Both scalings are by powers of two, so a read/write round trip is exact up to text formatting.
"""

from __future__ import annotations

import os
import tempfile
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from gmld_logs.errors import LogReadError, OutputError
from gmld_logs.geometry import se3

__all__ = ["PoseGraph", "read_g2o", "write_g2o"]

F64 = NDArray[np.float64]
I64 = NDArray[np.int64]

VERTEX_TAG = "VERTEX_SE3:QUAT"
EDGE_TAG = "EDGE_SE3:QUAT"
FIX_TAG = "FIX"

_VERTEX_FIELDS = ("id", "x", "y", "z", "qx", "qy", "qz", "qw")
_EDGE_FIELDS = (
    "from id",
    "to id",
    "x",
    "y",
    "z",
    "qx",
    "qy",
    "qz",
    "qw",
    *(f"information[{i}]" for i in range(21)),
)
_TRIU = np.triu_indices(6)
_J = np.array([1.0, 1.0, 1.0, 0.5, 0.5, 0.5])  # diagonal of dq/dr
_SUPPORTED = "only 3-D SE3:QUAT graphs are supported (VERTEX_SE3:QUAT, EDGE_SE3:QUAT, FIX)"


@dataclass(frozen=True, eq=False)
class PoseGraph:
    """A 3-D pose graph.

    ``vertex_ids`` are sorted ascending (possibly non-contiguous) and ``poses[k]`` is
    ``T_world_vertex`` of ``vertex_ids[k]``. Edges keep file order; ``edges_from``/``edges_to``
    hold vertex *ids* (see :meth:`indices`), ``T_from_to`` the measured ``inv(T_w_from) @ T_w_to``
    and ``information`` the 6x6 information over ``[tx, ty, tz, rx, ry, rz]`` (rotation vector).
    """

    vertex_ids: I64
    poses: F64
    edges_from: I64
    edges_to: I64
    T_from_to: F64
    information: F64
    fixed: frozenset[int] = field(default_factory=frozenset)

    def indices(self, ids: Iterable[int] | NDArray[np.integer]) -> I64:
        """Row indices into ``vertex_ids``/``poses`` of ``ids``; ``KeyError`` if one is absent."""
        wanted = np.asarray(ids if isinstance(ids, np.ndarray) else list(ids), dtype=np.int64)
        missing = wanted[~np.isin(wanted, self.vertex_ids)]
        if missing.size:
            raise KeyError(f"vertex ids not in graph: {missing[:10].tolist()}")
        return np.searchsorted(self.vertex_ids, wanted).astype(np.int64)


def _error(path: Path, lineno: int | None, what: str, todo: str) -> LogReadError:
    where = f"{path}:{lineno}" if lineno is not None else f"{path}"
    return LogReadError(f"{where}: {what}; {todo}")


def _first_bad_token(
    path: Path,
    rows: Sequence[Sequence[str]],
    linenos: Sequence[int],
    *,
    names: Sequence[str],
    tag: str,
    int_cols: int,
) -> LogReadError:
    """Find the first token that does not parse, one value at a time (only on the error path)."""
    for row, lineno in zip(rows, linenos, strict=True):
        for col, token in enumerate(row):
            try:
                if col < int_cols:
                    if not -(2**63) <= int(token) < 2**63:
                        raise ValueError(token)
                else:
                    float(token)
            except ValueError:
                kind = "a 64-bit integer" if col < int_cols else "a number"
                return _error(
                    path,
                    lineno,
                    f"{tag} field '{names[col]}' is {token!r}, not {kind}",
                    "fix or remove this line",
                )
    return _error(path, None, f"cannot parse {tag} lines", "check the file is a g2o pose graph")


def _parse_block(
    path: Path,
    rows: list[list[str]],
    linenos: list[int],
    *,
    names: Sequence[str],
    tag: str,
    int_cols: int,
) -> tuple[I64, F64]:
    """Convert equal-length token rows into integer id columns and a float value block, in bulk."""
    if not rows:
        return np.zeros((0, int_cols), dtype=np.int64), np.zeros((0, len(names) - int_cols))
    try:
        ids = np.array([r[:int_cols] for r in rows]).astype(np.int64)
        values = np.array([r[int_cols:] for r in rows], dtype=np.float64)
    except (ValueError, OverflowError):
        error = _first_bad_token(path, rows, linenos, names=names, tag=tag, int_cols=int_cols)
        raise error from None
    finite = np.isfinite(values).all(axis=1)
    if not finite.all():
        k = int(np.argmin(finite))
        raise _error(
            path,
            linenos[k],
            f"{tag} has a non-finite value (nan or inf)",
            "fix or remove this line",
        )
    return ids, values


def _to_pose(path: Path, values: F64, linenos: list[int], tag: str) -> F64:
    """Build transforms from ``[x y z qx qy qz qw]`` rows, rejecting zero quaternions."""
    norms = np.linalg.norm(values[:, 3:7], axis=1)
    bad = norms < 1e-12
    if bad.any():
        k = int(np.argmax(bad))
        raise _error(
            path,
            linenos[k],
            f"{tag} has a zero quaternion",
            "write a unit quaternion (qx qy qz qw)",
        )
    return se3.from_translation_quaternion(values[:, :3], values[:, 3:7] / norms[:, None])


def read_g2o(path: str | os.PathLike[str]) -> PoseGraph:
    """Read a 3-D g2o pose graph; raise :class:`LogReadError` naming file and line on bad input.

    Information is converted from g2o's quaternion parametrisation to the rotation-vector one
    (``info_r = Jᵀ info_q J``, ``J = diag(1, 1, 1, 0.5, 0.5, 0.5)``; see the module docstring).
    """
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise _error(p, None, "file not found", "check the path to the g2o pose graph") from None
    except UnicodeDecodeError:
        raise _error(
            p, None, "not a text file (not UTF-8)", "pass a g2o pose graph in text format"
        ) from None
    except OSError as exc:
        raise _error(
            p, None, f"cannot read ({exc.strerror or exc})", "check the path and its permissions"
        ) from None

    v_rows: list[list[str]] = []
    v_lines: list[int] = []
    e_rows: list[list[str]] = []
    e_lines: list[int] = []
    fixed_rows: list[tuple[int, list[str]]] = []
    for lineno, line in enumerate(text.splitlines(), start=1):
        tokens = line.split()
        if not tokens or tokens[0].startswith("#"):
            continue
        tag, rest = tokens[0], tokens[1:]
        if tag == VERTEX_TAG:
            if len(rest) != len(_VERTEX_FIELDS):
                raise _error(
                    p,
                    lineno,
                    f"{tag} has {len(rest)} fields, expected "
                    f"{len(_VERTEX_FIELDS)} (id x y z qx qy qz qw)",
                    "fix or remove this line",
                )
            v_rows.append(rest)
            v_lines.append(lineno)
        elif tag == EDGE_TAG:
            if len(rest) != len(_EDGE_FIELDS):
                raise _error(
                    p,
                    lineno,
                    f"{tag} has {len(rest)} fields, expected "
                    f"{len(_EDGE_FIELDS)} (i j x y z qx qy qz qw + 21 information values)",
                    "fix or remove this line",
                )
            e_rows.append(rest)
            e_lines.append(lineno)
        elif tag == FIX_TAG:
            if not rest:
                raise _error(
                    p,
                    lineno,
                    "FIX line names no vertex id",
                    "list vertex ids after FIX or remove the line",
                )
            fixed_rows.append((lineno, rest))
        else:
            raise _error(
                p,
                lineno,
                f"unsupported g2o tag {tag!r}: {_SUPPORTED}",
                "convert the graph to 3-D SE3:QUAT or remove those lines",
            )

    if not v_rows and not e_rows:
        raise _error(
            p,
            None,
            "empty pose graph (no VERTEX_SE3:QUAT or EDGE_SE3:QUAT lines)",
            "pass a non-empty g2o pose graph",
        )

    v_ids2, v_vals = _parse_block(
        p, v_rows, v_lines, names=_VERTEX_FIELDS, tag=VERTEX_TAG, int_cols=1
    )
    e_ids, e_vals = _parse_block(p, e_rows, e_lines, names=_EDGE_FIELDS, tag=EDGE_TAG, int_cols=2)
    v_ids = v_ids2[:, 0]

    order = np.argsort(v_ids, kind="stable")
    sorted_ids = v_ids[order]
    dup = np.flatnonzero(sorted_ids[1:] == sorted_ids[:-1])
    if dup.size:
        dup_id = int(sorted_ids[dup[0]])
        lines = [v_lines[k] for k in np.flatnonzero(v_ids == dup_id)]
        raise _error(
            p,
            lines[1],
            f"vertex id {dup_id} is defined twice (first on line {lines[0]})",
            "give each vertex a unique id",
        )
    poses = _to_pose(p, v_vals[order], [v_lines[k] for k in order], VERTEX_TAG)

    e_from = e_ids[:, 0].copy()
    e_to = e_ids[:, 1].copy()
    known = np.isin(e_from, sorted_ids) & np.isin(e_to, sorted_ids)
    if not known.all():
        k = int(np.argmin(known))
        missing = int(e_from[k]) if e_from[k] not in sorted_ids else int(e_to[k])
        raise _error(
            p,
            e_lines[k],
            f"EDGE_SE3:QUAT references vertex {missing}, which is not "
            "defined by any VERTEX_SE3:QUAT line",
            "add the vertex or remove the edge",
        )
    T_from_to = _to_pose(p, e_vals[:, :7], e_lines, EDGE_TAG)
    info_q = np.zeros((len(e_rows), 6, 6))
    info_q[:, _TRIU[0], _TRIU[1]] = e_vals[:, 7:]
    info_q[:, _TRIU[1], _TRIU[0]] = e_vals[:, 7:]
    information = info_q * _J[None, :, None] * _J[None, None, :]

    fixed: set[int] = set()
    known_ids = set(sorted_ids.tolist())
    for lineno, rest in fixed_rows:
        for token in rest:
            try:
                vid = int(token)
            except ValueError:
                raise _error(
                    p,
                    lineno,
                    f"FIX vertex id {token!r} is not an integer",
                    "fix or remove this line",
                ) from None
            if vid not in known_ids:
                raise _error(
                    p,
                    lineno,
                    f"FIX names vertex {vid}, which is not defined",
                    "add the vertex or remove it from the FIX line",
                )
            fixed.add(vid)

    return PoseGraph(
        vertex_ids=sorted_ids.astype(np.int64),
        poses=poses,
        edges_from=e_from.astype(np.int64),
        edges_to=e_to.astype(np.int64),
        T_from_to=T_from_to,
        information=information,
        fixed=frozenset(fixed),
    )


def _format_lines(graph: PoseGraph) -> Iterable[str]:
    """Yield the g2o text lines of ``graph`` (vertices, FIX, edges)."""
    t, q = se3.to_translation_quaternion(np.asarray(graph.poses, dtype=np.float64))
    vfmt = VERTEX_TAG + " %d" + " %.17g" * 7 + "\n"
    for vid, tv, qv in zip(graph.vertex_ids.tolist(), t.tolist(), q.tolist(), strict=True):
        yield vfmt % (vid, *tv, *qv)
    if graph.fixed:
        yield FIX_TAG + "".join(f" {v}" for v in sorted(graph.fixed)) + "\n"
    et, eq = se3.to_translation_quaternion(np.asarray(graph.T_from_to, dtype=np.float64))
    inv_j = 1.0 / _J
    info = np.asarray(graph.information, dtype=np.float64)
    info_q = info * inv_j[None, :, None] * inv_j[None, None, :]
    upper = info_q[:, _TRIU[0], _TRIU[1]]
    efmt = EDGE_TAG + " %d %d" + " %.17g" * 28 + "\n"
    rows = zip(
        graph.edges_from.tolist(),
        graph.edges_to.tolist(),
        et.tolist(),
        eq.tolist(),
        upper.tolist(),
        strict=True,
    )
    for i, j, tv, qv, uv in rows:
        yield efmt % (i, j, *tv, *qv, *uv)


def write_g2o(path: str | os.PathLike[str], graph: PoseGraph) -> None:
    """Write ``graph`` as a g2o text file atomically (temp file in the same folder, then replace).

    Information is converted back to g2o's quaternion parametrisation
    (``info_q = J⁻ᵀ info_r J⁻¹``). Raises :class:`OutputError` when the file cannot be written.
    """
    n, m = len(graph.vertex_ids), len(graph.edges_from)
    if (
        graph.poses.shape != (n, 4, 4)
        or graph.T_from_to.shape != (m, 4, 4)
        or graph.information.shape != (m, 6, 6)
        or graph.edges_to.shape != (m,)
    ):
        raise ValueError("PoseGraph arrays have inconsistent shapes")
    p = Path(path)
    lines = list(_format_lines(graph))
    try:
        fd, tmp_name = tempfile.mkstemp(prefix=f".{p.name}.", suffix=".tmp", dir=p.parent)
    except OSError as exc:
        raise OutputError(
            f"{p}: cannot create a file in {p.parent} ({exc.strerror or exc}); "
            "check the folder exists and is writable"
        ) from None
    tmp = Path(tmp_name)
    try:
        tmp.chmod(0o644)  # mkstemp creates 0600; a pose graph is not secret
        with os.fdopen(fd, "w", encoding="utf-8") as fh:
            fh.writelines(lines)
            fh.flush()
            os.fsync(fh.fileno())
        tmp.replace(p)  # os.replace: atomic within one file system
    except OSError as exc:
        tmp.unlink(missing_ok=True)
        raise OutputError(
            f"{p}: cannot write the pose graph ({exc.strerror or exc}); "
            "check free space and permissions"
        ) from None
